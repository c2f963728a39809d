"""Reading trajectory files (TOML, format in docs/trajectory.md) into planned trajectories."""

from __future__ import annotations

import tomllib
from pathlib import Path

from rtcontrol.core.trajectory import Trajectory, trajectory_from_dict
from rtcontrol.core.validate import ConfigError


def read_trajectory_toml(path: str | Path) -> tuple[dict, str]:
    """(parsed dict, file text); unreadable files and TOML syntax errors become ConfigError."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("<file>", f"cannot read: {exc.strerror or exc}", str(p)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError("<file>", f"not UTF-8 text: {exc}", str(p)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("<syntax>", f"invalid TOML: {exc}", str(p)) from None
    return data, text


def load_trajectory(path: str | Path, Ts: float = 0.002) -> Trajectory:
    """Plan the trajectory in a TOML file at sampling period Ts (s)."""
    data, _ = read_trajectory_toml(path)
    return trajectory_from_dict(data, str(path), Ts)
