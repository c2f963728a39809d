"""Moving the robot by hand (`ctl move X Y PSI`): a straight, rest-to-rest move from the held pose
to a target, expressed as a trajectory file so that it is planned, checked and logged like every
other trajectory (and a replay re-plans it from the log's text)."""

from __future__ import annotations

import math
from collections.abc import Sequence


def parse_target(argument: str) -> tuple[float, float, float]:
    """'X Y PSI' (m, m, rad) -> the target pose; ValueError with a one-line reason otherwise."""
    parts = argument.split()
    if len(parts) != 3:
        raise ValueError("'move' needs a target X Y PSI (m, m, rad)")
    try:
        x, y, psi = (float(v) for v in parts)
    except ValueError:
        raise ValueError(f"'move': X Y PSI must be numbers (m, m, rad), got {argument!r}") from None
    if not all(math.isfinite(v) for v in (x, y, psi)):
        raise ValueError(f"'move': the target must be finite, got {argument!r}")
    return x, y, psi


def move_toml(start: Sequence[float], target: Sequence[float], v_max: float, w_max: float) -> str:
    """The trajectory file of the move: one line segment (a rotation in place when x, y stay)."""
    s = [float(v) for v in start]
    t = [float(v) for v in target]
    return (f'name = "move to ({t[0]:.6f}, {t[1]:.6f}, {t[2]:.6f})"\n'
            f"start = [{s[0]!r}, {s[1]!r}, {s[2]!r}]\n"
            f"v_max = {float(v_max)!r}\n"
            f"w_max = {float(w_max)!r}\n\n"
            "[[segments]]\n"
            'type = "line"\n'
            f"to = [{t[0]!r}, {t[1]!r}]\n"
            f"psi = {t[2]!r}\n")
