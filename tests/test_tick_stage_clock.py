"""The tick's stage clock: `stage_end_ns[i]` is read right after stage i + 1, so the loop's
"estimate" and "control + safety" phases (record phase_ns[2], phase_ns[3]) are the stages' own
times, not one number written twice.

A fake clock advances by one per reading; the estimator and the controller each advance it by
a known amount while they run (the stand-in for their work). Lockstep, with the emulator's
mechanism as the plant, as in test_tick_safety.py.
"""

from __future__ import annotations

import math
from pathlib import Path

from rtcontrol.config import load_config_dir
from rtcontrol.drivers.emulator.mechanism import Mechanism
from rtcontrol.runtime.events import Command, Reason, State
from rtcontrol.runtime.io import DriveRequest, DriveState
from rtcontrol.runtime.record import TickIO
from rtcontrol.runtime.tick import Stage, Tick

ROOT = Path(__file__).resolve().parents[1]
APP = load_config_dir(ROOT / "configs")
TS = APP.controller.period_s
RAD_PER_COUNT = 2 * math.pi / APP.robot.drive.counts_per_rev
EST_NS, CTL_NS = 1_000, 50_000


class FakeClock:
    def __init__(self) -> None:
        self.t = 0

    def __call__(self) -> int:
        self.t += 1
        return self.t


class TimedController:
    """Delegates to the tick's controller; its call takes CTL_NS on the fake clock."""

    def __init__(self, inner, clock: FakeClock) -> None:
        self.inner, self.clock = inner, clock

    def torques(self, *args):
        self.clock.t += CTL_NS
        return self.inner.torques(*args)

    def reset(self) -> None:
        self.inner.reset()


def test_each_stage_end_is_read_after_that_stage_alone():
    clock = FakeClock()
    tick = Tick(APP.robot, APP.controller)
    tick.stage_clock = clock
    real_step = tick.estimator.step

    def timed_step(*args):
        clock.t += EST_NS
        return real_step(*args)
    tick.estimator.step = timed_step
    tick.controller = TimedController(tick.controller, clock)
    mech = Mechanism(APP.robot, APP.robot.home)
    states = [DriveState.SWITCH_ON_DISABLED] * 4
    tau = [0.0] * 4
    holding = 0
    for k in range(1, 200):
        io = TickIO()
        io.cycle, io.t_ns = k, k * round(TS * 1e9)
        io.q1M[:] = [round(q / RAD_PER_COUNT) * RAD_PER_COUNT for q in mech.q]
        io.fresh[:] = [1, 1, 1, 1]
        io.drive_state[:] = [int(s) for s in states]
        io.command = int(Command.ENABLE) if k == 3 else 0
        initialised = tick.s.initialised
        start = clock.t
        tick.step(io)
        ends = tick.stage_end_ns
        assert len(ends) == len(Stage)
        own = [ends[0] - start] + [ends[i] - ends[i - 1] for i in range(1, len(ends))]
        est = EST_NS if initialised else 0          # the estimator runs once a pose is known
        ctl = CTL_NS if io.state == State.HOLDING and k > 5 else 0
        if ctl:
            holding += 1
        want = [1] * len(Stage)
        want[Stage.ESTIMATE - 1] += est
        if ctl:
            want[Stage.CONTROL - 1] += ctl
            assert own == want, (k, own)
        else:   # enabling: whether the controller ran this cycle depends on the state at control
            assert own[:Stage.CONTROL - 1] == want[:Stage.CONTROL - 1] and own[Stage.CONTROL:] == \
                want[Stage.CONTROL:], (k, own)
        assert clock.t == ends[-1]                   # nothing timed after the output stage
        states = [DriveState.OPERATION_ENABLED] * 4 if io.request == DriveRequest.ENABLE else states
        mech.step(tau, TS)
        tau = list(io.tau_cmd) if states[0] == DriveState.OPERATION_ENABLED else [0.0] * 4
    assert holding > 100


def test_a_failing_stage_ends_every_later_stage_at_the_same_reading():
    """A stage that raises: its end and every later one are one reading taken after the safe
    stop's outputs are written (no stale reading of an earlier cycle is left in the list)."""
    clock = FakeClock()
    tick = Tick(APP.robot, APP.controller)
    tick.stage_clock = clock

    def broken(*args):
        raise RuntimeError("injected")
    tick.estimator.step = broken
    q_home = [round(q / RAD_PER_COUNT) * RAD_PER_COUNT for q in tick.kin.ik(*APP.robot.home)]
    for k in range(1, 6):
        io = TickIO()
        io.cycle, io.t_ns = k, k * round(TS * 1e9)
        io.q1M[:] = q_home
        io.fresh[:] = [1, 1, 1, 1]
        before = clock.t
        tick.step(io)
        ends = tick.stage_end_ns
        if k == 1:   # the start-up pose: the estimator is not called yet
            assert tick.s.initialised and ends[-1] - before == len(Stage)
            continue
        # from the estimate on: one reading, after the stage failure's outputs
        assert ends[0] == before + 1
        assert ends[Stage.ESTIMATE - 1:] == [clock.t] * (len(Stage) - Stage.ESTIMATE + 1)
        assert clock.t == before + 2 and tick.s.verdict == int(Reason.STAGE_ERROR)
        assert "estimate" in tick.s.last_error
