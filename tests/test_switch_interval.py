"""The loop's interpreter switch interval (RealtimeSettings): with `cycle_switch_interval_s` it is
the short one while the loop sleeps and the long one while its cycle runs, and the short one once
the loop has ended; without, one interval throughout. The real Loop, Tick and NullTransport; the
clock is a fake one that records what the interval is whenever the loop goes to sleep."""

from __future__ import annotations

import sys

import pytest

from rtcontrol.config import load_config_dir
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.runtime.loop import FakeClock, Loop, RealtimeSettings
from rtcontrol.runtime.null_transport import NullTransport
from rtcontrol.runtime.tick import Tick
from rtcontrol.scripted_run import PACKAGE_CONFIGS
from rtcontrol.system import INLINE_ASLEEP_SWITCH_S, System

PERIOD_NS = 1_000_000
CYCLES = 30


class _Clock(FakeClock):
    def __init__(self) -> None:
        super().__init__()
        self.asleep: list[float] = []
        self.loop: Loop | None = None

    def sleep_until(self, t_ns: int) -> None:
        self.asleep.append(sys.getswitchinterval())
        if len(self.asleep) > CYCLES and self.loop is not None:
            self.loop.request_stop()
        super().sleep_until(t_ns)


class _Transport(NullTransport):
    def __init__(self, q: list[float]) -> None:
        super().__init__(q)
        self.in_cycle: list[float] = []

    def start_cycle(self, cycle: int, t_ns: int) -> None:
        self.in_cycle.append(sys.getswitchinterval())
        super().start_cycle(cycle, t_ns)

    def send(self, *args, **kwargs) -> None:
        self.in_cycle.append(sys.getswitchinterval())
        super().send(*args, **kwargs)


@pytest.fixture
def restore_interval():
    before = sys.getswitchinterval()
    yield
    sys.setswitchinterval(before)


def _run(rt: RealtimeSettings) -> tuple[_Clock, _Transport]:
    cfg = load_config_dir(PACKAGE_CONFIGS)
    tick = Tick(cfg.robot, cfg.controller)
    transport = _Transport(list(Kinematics(cfg.robot).ik(*cfg.robot.home)))
    clock = _Clock()
    loop = Loop(tick, transport, clock, PERIOD_NS, PERIOD_NS // 2, rt=rt)
    clock.loop = loop
    loop.run()
    assert loop.cycles >= CYCLES
    return clock, transport


def test_short_while_asleep_long_while_the_cycle_runs(restore_interval):
    sys.setswitchinterval(0.005)
    clock, transport = _run(RealtimeSettings(freeze_gc=False, switch_interval_s=40e-6,
                                             cycle_switch_interval_s=800e-6))
    assert clock.asleep and all(v == pytest.approx(40e-6) for v in clock.asleep)
    assert transport.in_cycle and all(v == pytest.approx(800e-6) for v in transport.in_cycle)
    assert sys.getswitchinterval() == pytest.approx(40e-6)   # not left at the cycle's


def test_one_interval_without_a_cycle_interval(restore_interval):
    sys.setswitchinterval(0.005)
    clock, transport = _run(RealtimeSettings(freeze_gc=False, switch_interval_s=300e-6))
    assert all(v == pytest.approx(300e-6) for v in clock.asleep + transport.in_cycle)


def test_no_switch_interval_leaves_the_interpreter_alone(restore_interval):
    """Lockstep runs pass switch_interval_s = 0: nothing is set, also with a cycle interval."""
    sys.setswitchinterval(0.004)
    clock, transport = _run(RealtimeSettings(freeze_gc=False, switch_interval_s=0.0,
                                             cycle_switch_interval_s=800e-6))
    assert all(v == pytest.approx(0.004) for v in clock.asleep + transport.in_cycle)


def test_the_inline_emulator_gets_the_two_intervals(tmp_path, restore_interval):
    """System in real time with the emulator answered inline: short asleep, the period in a
    cycle (the rule lives in System.start; the loop runs a few cycles, drives disabled)."""
    app = load_config_dir(PACKAGE_CONFIGS)
    system = System(app, emulator=True, lockstep=False, record=False,
                    realtime=RealtimeSettings(freeze_gc=False))
    system.start()
    try:
        rt = system.loop.rt
        assert rt.switch_interval_s == pytest.approx(min(RealtimeSettings().switch_interval_s,
                                                         INLINE_ASLEEP_SWITCH_S))
        assert rt.cycle_switch_interval_s == pytest.approx(app.bus.period_ns * 1e-9)
    finally:
        system.shutdown()
