"""The jog inside the tick: MOVING with traj_phase JOG_PHASE, driven by core.jog.

A JOG command (`ctl jog AXIS SPEED`) in HOLDING starts a jog from the held pose; in a jog it
renews or changes the request (acceleration-limited). STOP, PAUSE and safe stops act on a jog as
on a trajectory: it brakes to rest at the braking deceleration. The jog ends, holding where it
came to rest, once its request lapsed (deadman) or was withdrawn (`jog stop`, a zero velocity)
and the reference is at rest. Its state is five fields of the tick's TickState (jog_x, jog_v,
jog_target, jog_left, jog_limited: runtime.record.CARRIED), written to and restored from the
record with the rest of it, and the request is the record's input `jog_request`: a log with a jog
re-runs bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from rtcontrol.core import jog as core_jog
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.trajectory_check import pose_violation
from rtcontrol.runtime.controller_config import ControllerConfig
from rtcontrol.runtime.events import EventCode, Level

JOG_PHASE = 3   # traj_phase of a jog (record field; TRAJ_PHASE_JOG in the log schema)


def request_vector(arg: Any) -> list[float]:
    """A JOG command's argument as the three floats the record holds; NaN for anything that is
    not three numbers (the tick then refuses it with the reason)."""
    try:
        v = [float(c) for c in arg]
    except (TypeError, ValueError, OverflowError):
        return [math.nan] * 3
    return v if len(v) == 3 else [math.nan] * 3


def jog_limits(cfg: ControllerConfig, max_platform_speed: float, max_platform_rate: float
               ) -> core_jog.JogLimits:
    j, s = cfg.jog, cfg.safety
    return core_jog.JogLimits(
        Ts=cfg.period_s, speed=min(j.speed, max_platform_speed), rate=min(j.rate, max_platform_rate),
        acceleration=j.acceleration, angular_acceleration=j.angular_acceleration,
        braking=s.braking_deceleration, angular_braking=s.braking_angular_deceleration,
        deadman_cycles=max(1, round(j.deadman_s / cfg.period_s)))


class TickJog:
    """The jog of one tick: its per-cycle step over the jog fields (`jog_x`, `jog_v`,
    `jog_target`, `jog_left`, `jog_limited`) of the tick's carried state `s`, which the record
    carries with the rest of it (runtime.record.CARRIED)."""

    def __init__(self, kin: Kinematics, cfg: ControllerConfig,
                 event: Callable[[int, int, int, int], None]) -> None:
        lim = kin.params.limits
        self.limits = jog_limits(cfg, lim.max_platform_speed, lim.max_platform_rate)
        self._event = event
        self.repeat = False    # the last request repeated the one in force (no event for it)
        self.started = False   # the last request started a jog (the tick enters MOVING)

        def check(x: Sequence[float], v: Sequence[float]) -> tuple[int, float]:
            return pose_violation(kin, x[0], x[1], x[2], v)

        self.check = check

    def request(self, s: core_jog.JogStateLike, v: Sequence[float], hold: Sequence[float] | None
                ) -> tuple[bool, str]:
        """A JOG command: `hold` is the held pose when no jog is in progress (None in a jog)."""
        self.repeat = False
        self.started = False
        why = core_jog.request_error(self.limits, v)
        if why:
            return False, why
        v = [float(c) for c in v]
        stop = v[0] == 0.0 and v[1] == 0.0 and v[2] == 0.0
        if hold is not None:
            if stop:
                return True, "no jog in progress, holding"
            core_jog.begin(s, hold)
            self.started = True
            self._event(Level.INFO, EventCode.JOG_STARTED, 0, 0)
        if stop:
            s.jog_target = [0.0, 0.0, 0.0]
            s.jog_left = 0
            return True, "jog stopping"
        self.repeat = hold is None and s.jog_left > 0 and s.jog_target == v
        core_jog.renew(s, self.limits, v)
        return True, (f"jogging at ({v[0]:+.4g} m/s, {v[1]:+.4g} m/s, {v[2]:+.4g} rad/s), deadman "
                      f"{self.limits.deadman_cycles * self.limits.Ts:g} s")

    def step(self, s: core_jog.JogStateLike, stopping: bool
             ) -> tuple[list[float], list[float], list[float]]:
        t = s.jog_target
        lapses = s.jog_left == 0 and not stopping and (t[0] != 0.0 or t[1] != 0.0 or t[2] != 0.0)
        limited_before = s.jog_limited
        ref = core_jog.step(s, self.limits, self.check, stopping)
        if lapses:
            self._event(Level.INFO, EventCode.JOG_DEADMAN, 0, 0)
        if s.jog_limited and s.jog_limited != limited_before:
            self._event(Level.WARNING, EventCode.JOG_LIMITED, 0, s.jog_limited)
        return ref

    def done(self) -> None:
        self._event(Level.INFO, EventCode.JOG_DONE, 0, 0)
