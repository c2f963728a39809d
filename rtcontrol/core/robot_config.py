"""Robot parameters from a parsed robot.toml, the home pose checked with the kinematics.

Its own module so that geometry (the parameters) and kinematics (which uses them) import in one
direction only: geometry <- kinematics <- robot_config.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics, Unreachable
from rtcontrol.core.validate import ConfigError


def check_home(p: RobotParams, source: str) -> None:
    """The home pose is reachable and far enough from a leg singularity (else ConfigError)."""
    x, y, psi = p.home
    try:
        sol = Kinematics(p).solve(x, y, psi)
    except Unreachable as exc:
        raise ConfigError("workspace.home", f"home pose is unreachable: {exc}", source) from None
    except ZeroDivisionError:
        raise ConfigError("workspace.home", "home pose is exactly at a leg singularity", source) from None
    if sol.min_abs_sin < p.limits.min_leg_singularity:
        raise ConfigError("workspace.home",
                          f"home pose is too close to a leg singularity (min |sin(beta-q)| = "
                          f"{sol.min_abs_sin:.3f} < {p.limits.min_leg_singularity})", source)


def parse_robot(data: Mapping[str, Any], source: str = "robot.toml") -> RobotParams:
    """`RobotParams.from_dict` plus the home pose check."""
    params = RobotParams.from_dict(data, source)
    check_home(params, source)
    return params
