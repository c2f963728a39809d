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


JOG_AXES = ("x", "y", "psi")
JOG_UNITS = {"x": "m/s", "y": "m/s", "psi": "rad/s"}


def parse_jog(argument: str) -> tuple[str, float, tuple[float, float, float]]:
    """'AXIS SPEED' (x, y: m/s; psi: rad/s; signed) or 'stop' -> (axis, speed, (vx, vy, w));
    ValueError with a one-line reason otherwise. 'stop' is ('', 0.0, (0, 0, 0))."""
    parts = argument.split()
    if parts == ["stop"]:
        return "", 0.0, (0.0, 0.0, 0.0)
    if len(parts) != 2:
        raise ValueError("'jog' needs AXIS SPEED (AXIS x, y or psi; SPEED m/s or rad/s, signed) "
                         "or 'stop'")
    axis, text = parts[0].lower(), parts[1]
    if axis not in JOG_AXES:
        raise ValueError(f"'jog': unknown axis {parts[0]!r} (x, y or psi)")
    try:
        speed = float(text)
    except ValueError:
        raise ValueError(f"'jog': SPEED must be a number ({JOG_UNITS[axis]}), got {text!r}") from None
    if not math.isfinite(speed):
        raise ValueError(f"'jog': SPEED must be finite, got {text!r}")
    v = [0.0, 0.0, 0.0]
    v[JOG_AXES.index(axis)] = speed
    return axis, speed, (v[0], v[1], v[2])
