"""Jogging in operational space: an acceleration-limited velocity reference with a deadman.

The operator asks for a velocity (vx, vy, w) and must renew the request within the deadman
window; once it lapses the reference brakes to rest at the braking deceleration. Each cycle the
reference pose is integrated from the velocity (trapezoidal), and before a new pose is used it
and the pose where a stop begun right then would come to rest are checked (`check(x, v)` ->
(kind, excess), e.g. `trajectory_check.pose_violation`): a step that fails is replaced by a
braking step, so the jog comes to rest before a limit (workspace, reach, singularity, arm
clearance, joint velocity) instead of running into it. Braking keeps the rest point where the
last accepted step put it, and that point was checked.

Pure: no I/O and no time; everything is counted in cycles of period Ts.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

Check = Callable[[Sequence[float], Sequence[float]], tuple[int, float]]


@dataclass(frozen=True, slots=True)
class JogLimits:
    Ts: float                  # s, cycle period
    speed: float               # m/s, cap on |(vx, vy)|
    rate: float                # rad/s, cap on |w|
    acceleration: float        # m/s^2 for changes of the commanded velocity
    angular_acceleration: float  # rad/s^2
    braking: float             # m/s^2 when the jog stops (deadman, stop, limit ahead)
    angular_braking: float     # rad/s^2
    deadman_cycles: int        # cycles a request stays in force without renewal


class JogStateLike(Protocol):
    """What a jog carries from one cycle to the next (the tick keeps it in its TickState, so it
    is in the log record; `JogState` is a stand-alone one)."""

    jog_x: list[float]        # reference pose
    jog_v: list[float]        # reference velocity
    jog_target: list[float]   # velocity requested and in force (zero once the deadman lapsed)
    jog_left: int             # cycles until the deadman lapses (0: lapsed, braking to rest)
    jog_limited: int          # kind of the check holding the jog back now (0: none)


@dataclass(slots=True)
class JogState:
    jog_x: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    jog_v: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    jog_target: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    jog_left: int = 0
    jog_limited: int = 0


def request_error(lim: JogLimits, v: Sequence[float]) -> str:
    """Why a requested jog velocity is refused ('' when it is acceptable)."""
    if len(v) != 3 or not all(math.isfinite(float(c)) for c in v):
        return f"jog velocity must be three finite numbers, got {list(v)}"
    speed = math.hypot(float(v[0]), float(v[1]))
    if speed > lim.speed * (1.0 + 1e-12):
        return f"jog speed {speed:g} m/s above the jog speed cap {lim.speed:g} m/s"
    if abs(float(v[2])) > lim.rate * (1.0 + 1e-12):
        return f"jog rate {abs(float(v[2])):g} rad/s above the jog rate cap {lim.rate:g} rad/s"
    return ""


def begin(state: JogStateLike, x: Sequence[float]) -> None:
    """A jog at rest at pose x (the held pose), no request in force."""
    state.jog_x = [float(c) for c in x]
    state.jog_v = [0.0, 0.0, 0.0]
    state.jog_target = [0.0, 0.0, 0.0]
    state.jog_left = 0
    state.jog_limited = 0


def start(x: Sequence[float]) -> JogState:
    """A stand-alone JogState at rest at x."""
    state = JogState()
    begin(state, x)
    return state


def renew(state: JogStateLike, lim: JogLimits, v: Sequence[float]) -> None:
    """A (new or repeated) request: this velocity for the next deadman window."""
    state.jog_target = [float(c) for c in v]
    state.jog_left = lim.deadman_cycles


def stop_distance(v: float, a: float, Ts: float) -> float:
    """Distance covered while braking from speed v >= 0 in steps of a Ts per cycle, integrated
    trapezoidally as `step` does: (v^2 - r^2) / (2 a) + r Ts / 2 with r = v mod a Ts. Never more
    than v^2 / (2 a) + a Ts^2 / 8."""
    if v <= 0.0:
        return 0.0
    dv = a * Ts
    n = math.floor(v / dv)
    r = v - n * dv
    return (v * v - r * r) / (2.0 * a) + r * Ts * 0.5


def _toward(v: Sequence[float], target: Sequence[float], dv_lin: float, dv_ang: float) -> list[float]:
    """v moved toward target by at most dv_lin in (vx, vy) (as a vector) and dv_ang in w."""
    ex, ey = target[0] - v[0], target[1] - v[1]
    d = math.hypot(ex, ey)
    f = 1.0 if d <= dv_lin else dv_lin / d
    ew = target[2] - v[2]
    w = target[2] if abs(ew) <= dv_ang else v[2] + math.copysign(dv_ang, ew)
    return [v[0] + f * ex, v[1] + f * ey, w]


def _brake(v: Sequence[float], dv_lin: float, dv_ang: float) -> list[float]:
    """v reduced by dv_lin in speed (direction kept) and by dv_ang in |w|."""
    s = math.hypot(v[0], v[1])
    # (a remainder of a few ulps left by the subtractions is rest, not one more cycle)
    f = 0.0 if s <= dv_lin * (1.0 + 1e-12) else (s - dv_lin) / s
    w = 0.0 if abs(v[2]) <= dv_ang * (1.0 + 1e-12) else v[2] - math.copysign(dv_ang, v[2])
    return [v[0] * f, v[1] * f, w]


_ROUNDING = 1e-9   # relative, on the rest distance: the braking steps sum in floating point


def rest_point(lim: JogLimits, x: Sequence[float], v: Sequence[float]) -> list[float]:
    """Where the reference comes to rest if it starts braking at (x, v) (a hair beyond, so the
    summed braking steps never end past the point that was checked)."""
    s = math.hypot(v[0], v[1])
    d = stop_distance(s, lim.braking, lim.Ts) * (1.0 + _ROUNDING) + (1e-15 if s > 0.0 else 0.0)
    ux, uy = (v[0] / s, v[1] / s) if s > 0.0 else (0.0, 0.0)
    dw = stop_distance(abs(v[2]), lim.angular_braking, lim.Ts) * (1.0 + _ROUNDING) + (
        1e-15 if v[2] != 0.0 else 0.0)
    return [x[0] + ux * d, x[1] + uy * d, x[2] + math.copysign(dw, v[2])]


def step(state: JogStateLike, lim: JogLimits, check: Check, stopping: bool = False
         ) -> tuple[list[float], list[float], list[float]]:
    """Advance one cycle; returns the reference (x, xd, xdd) of this cycle.

    The request in force (or rest, once the deadman lapsed or with `stopping`) is approached at
    the jog accelerations; rest is approached at the braking decelerations. A step is taken only
    if its pose (with its velocity) and its rest point pass `check`, or, when the current pose
    fails already, if they fail the same check by no more (so a jog can leave a marginal pose); otherwise
    the reference brakes and `state.jog_limited` names the check."""
    Ts = lim.Ts
    if stopping:
        state.jog_left = 0      # a stopped or paused jog goes on only when requested again
    active = state.jog_left > 0
    target = state.jog_target
    if active:
        state.jog_left -= 1
    elif target[0] != 0.0 or target[1] != 0.0 or target[2] != 0.0:
        state.jog_target = target = [0.0, 0.0, 0.0]   # lapsed (or stopped): nothing requested
    x, v = state.jog_x, state.jog_v
    zero = target[0] == 0.0 and target[1] == 0.0 and target[2] == 0.0
    if zero:
        v_new = _brake(v, lim.braking * Ts, lim.angular_braking * Ts)
        limited = 0
    else:
        v_new = _toward(v, target, lim.acceleration * Ts, lim.angular_acceleration * Ts)
        x_new = [x[j] + 0.5 * (v[j] + v_new[j]) * Ts for j in range(3)]
        kind, excess = check(x_new, v_new)
        if kind == 0:
            kind, excess = check(rest_point(lim, x_new, v_new), (0.0, 0.0, 0.0))
        limited = kind
        if kind:
            now_kind, now_excess = check(x, v)
            if now_kind == kind and excess <= now_excess:
                limited = 0     # already beyond a limit: moving is allowed while it gets no worse
        if limited:
            v_new = _brake(v, lim.braking * Ts, lim.angular_braking * Ts)
    x_new = [x[j] + 0.5 * (v[j] + v_new[j]) * Ts for j in range(3)]
    a = [(v_new[j] - v[j]) / Ts for j in range(3)]
    state.jog_x = x_new
    state.jog_v = v_new
    state.jog_limited = limited
    return list(x_new), list(v_new), a


def at_rest(state: JogStateLike) -> bool:
    """The deadman lapsed (or a stop) and the reference has come to rest: the jog is over."""
    v = state.jog_v
    return state.jog_left == 0 and v[0] == 0.0 and v[1] == 0.0 and v[2] == 0.0


def ahead(state: JogStateLike, lead: float) -> tuple[list[float], list[float], list[float]]:
    """The reference `lead` seconds ahead at the current velocity (for delay compensation and
    prediction horizons)."""
    x, v = state.jog_x, state.jog_v
    return [x[j] + v[j] * lead for j in range(3)], list(v), [0.0, 0.0, 0.0]
