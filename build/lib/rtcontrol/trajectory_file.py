"""Reading trajectory files (TOML, format in docs/trajectory.md) into planned trajectories."""

from __future__ import annotations

from pathlib import Path

from rtcontrol.core.trajectory import Trajectory, trajectory_from_dict
from rtcontrol.runtime.tomlfile import read_toml


def read_trajectory_toml(path: str | Path) -> tuple[dict, str]:
    """(parsed dict, file text); unreadable files and TOML syntax errors become ConfigError."""
    return read_toml(path)


def load_trajectory(path: str | Path, Ts: float = 0.002) -> Trajectory:
    """Plan the trajectory in a TOML file at sampling period Ts (s)."""
    data, _ = read_trajectory_toml(path)
    return trajectory_from_dict(data, str(path), Ts)
