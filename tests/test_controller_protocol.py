"""One controller protocol (core.control.Controller) for P, PD + FF and predictive.

The torques each controller returns are checked against independent computations: the wrench
they apply (J1^T tau, numpy), the preload along the null direction of J1^T (numpy's SVD), the law
written out here from the gains, and which reference samples each controller reads.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol.config import load_config_dir
from rtcontrol.core.control import ControlOutput
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.drivers.emulator.mechanism import Mechanism
from rtcontrol.runtime.events import Command, State
from rtcontrol.runtime.io import DriveRequest, DriveState
from rtcontrol.runtime.record import TickIO
from rtcontrol.runtime.tick import Tick

ROOT = Path(__file__).resolve().parents[1]
APP = load_config_dir(ROOT / "configs")
TS = APP.controller.period_s
KIN = Kinematics(APP.robot)
HOME = [float(v) for v in APP.robot.home]


def _tick(controller: str, **changes) -> Tick:
    cfg = replace(APP.controller, controller=controller)
    if changes:
        cfg = replace(cfg, pd_ff=replace(cfg.pd_ff, **changes))
    return Tick(APP.robot, cfg)


class StubReference:
    """A core.control.Reference with fixed samples that records what the controller reads."""

    def __init__(self, x, xd, xdd, ahead=None, window=None) -> None:
        self.x, self.xd, self.xdd = list(x), list(xd), list(xdd)
        self._ahead = ahead
        self._window = window
        self.calls: list[tuple[str, float]] = []

    def ahead(self, lead):
        self.calls.append(("ahead", lead))
        return self._ahead

    def window(self, n):
        self.calls.append(("window", n))
        return self._window


def _null(J1) -> np.ndarray:
    n = np.linalg.svd(np.asarray(J1).T)[2][-1]
    return n / np.linalg.norm(n)


def _at(dx: float, dy: float, dpsi: float):
    x = [HOME[0] + dx, HOME[1] + dy, HOME[2] + dpsi]
    _, J1 = KIN.ik_jacobian(x[0], x[1], x[2])
    return x, J1


small = st.floats(-0.01, 0.01)


@settings(max_examples=40, deadline=None)
@given(small, small, st.floats(-0.05, 0.05), st.lists(small, min_size=6, max_size=6),
       st.floats(-0.2, 0.2))
def test_p_torques_apply_the_p_law_with_the_preload_target(dx, dy, dpsi, r, preload):
    ctl = _tick("p").controller
    x, J1 = _at(dx, dy, dpsi)
    xd = [r[3] * 0.1, r[4] * 0.1, r[5]]
    ref = StubReference([HOME[0] + r[0], HOME[1] + r[1], HOME[2] + r[2]], [0.01, -0.02, 0.03], [0.0] * 3)
    out = ctl.torques(x, xd, J1, None, [0.0] * 4, ref, preload, 1e6)
    assert isinstance(out, ControlOutput) and ref.calls == []
    kp, kd = np.array(APP.controller.p.stiffness), np.array(APP.controller.p.damping)
    law = kp * (np.array(ref.x) - x) + kd * (np.array(ref.xd) - xd)
    tau = np.array(out.tau)
    np.testing.assert_allclose(np.asarray(J1).T @ tau, law, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out.wrench, law, rtol=1e-9, atol=1e-9)
    assert out.scale == 1.0 and not out.saturated
    assert abs(abs(_null(J1) @ tau) - abs(preload)) < 1e-9 and math.isclose(abs(out.preload), abs(preload),
                                                                            abs_tol=1e-9)


def test_a_wrench_that_does_not_fit_is_scaled_keeping_its_direction():
    ctl = _tick("p").controller
    x, J1 = _at(0.0, 0.0, 0.0)
    ref = StubReference([HOME[0] + 0.05, HOME[1] - 0.03, HOME[2] + 0.1], [0.0] * 3, [0.0] * 3)
    limit = 0.5
    out = ctl.torques(x, [0.0] * 3, J1, None, [0.0] * 4, ref, 0.0, limit)
    law = np.array(APP.controller.p.stiffness) * (np.array(ref.x) - x)
    applied = np.asarray(J1).T @ np.array(out.tau)
    assert out.saturated and 0.0 < out.scale < 1.0
    assert max(abs(t) for t in out.tau) <= limit * (1.0 + 1e-9)
    np.testing.assert_allclose(applied, out.scale * law, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out.wrench, applied, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("delay", [True, False])
def test_pd_ff_reads_the_reference_one_period_ahead_only_with_delay_compensation(delay):
    ctl = _tick("pd_ff", delay_compensation=delay).controller
    x, J1 = _at(0.002, -0.001, 0.01)
    xd = [0.01, 0.0, -0.02]
    now = ([HOME[0], HOME[1], HOME[2]], [0.02, 0.0, 0.0], [0.1, 0.0, 0.0])
    ahead = ([HOME[0] + 4e-5, HOME[1], HOME[2]], [0.0205, 0.0, 0.0], [0.1, 0.0, 0.0])
    ref = StubReference(*now, ahead=ahead)
    out = ctl.torques(x, xd, J1, None, [0.0] * 4, ref, 0.0, 1e6)
    used = ahead if delay else now
    assert ref.calls == ([("ahead", TS)] if delay else [])
    want = ctl.update(x, xd, *used)        # the law itself is tested in test_control / test_dynamics
    np.testing.assert_allclose(np.asarray(J1).T @ np.array(out.tau), want, rtol=1e-9, atol=1e-9)
    other = ctl.update(x, xd, *(now if delay else ahead))
    assert not np.allclose(want, other)    # the two references give different wrenches


def test_predictive_torques_are_its_plan_over_the_window_it_asks_for():
    ctl = _tick("predictive").controller
    twin = _tick("predictive").controller
    N = ctl.horizon
    x, J1 = _at(0.001, 0.0, 0.0)
    RX = np.tile(HOME, (N, 1))
    win = (RX, np.zeros((N, 3)), np.zeros((N, 3)))
    ref = StubReference(HOME, [0.0] * 3, [0.0] * 3, window=win)
    tau_prev = [0.1, -0.1, 0.05, 0.0]
    out = ctl.torques(x, [0.0] * 3, J1, None, tau_prev, ref, 0.3, APP.robot.drive.torque_limit)
    assert ref.calls == [("window", N)]
    want = twin.update(x, [0.0] * 3, tau_prev, *win, 0.3)
    assert out.tau == [float(v) for v in want]
    assert out.wrench == [float(v) for v in twin.wrench] and out.scale == 1.0
    assert out.preload == float(twin.preload) and out.saturated == bool(twin.saturated)
    ctl.reset()
    assert ctl.iterations == 0


class Recording:
    """Any object with torques() and reset() is a controller to the tick: this one pushes a fixed
    wrench through a real one and records the calls."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.calls = 0
        self.resets = 0

    def torques(self, x, xd, J1, n_null, tau_prev, ref, preload, limit):
        self.calls += 1
        return self.inner.torques(x, xd, J1, n_null, tau_prev, ref, preload, limit)

    def reset(self):
        self.resets += 1


def test_the_tick_makes_one_controller_call_per_controlled_cycle_and_resets_it_on_restore():
    mech = Mechanism(APP.robot, APP.robot.home)
    tick = _tick("p")
    rec = Recording(tick.controller)
    tick.controller = rec
    io = TickIO()
    states = [DriveState.SWITCH_ON_DISABLED] * 4
    controlled = 0
    for k in range(1, 80):
        io.cycle, io.t_ns, io.command = k, k * round(TS * 1e9), int(Command.ENABLE if k == 3 else 0)
        cpr = APP.robot.drive.counts_per_rev
        io.q1M[:] = [round(q * cpr / (2 * math.pi)) * 2 * math.pi / cpr for q in mech.q]
        io.fresh[:] = [1, 1, 1, 1]
        io.drive_state[:] = [int(d) for d in states]
        before = rec.calls
        tick.step(io)
        controlled += tick.s.state == State.HOLDING
        assert rec.calls - before == (1 if tick.s.state == State.HOLDING else 0), k
        if io.request == DriveRequest.ENABLE:
            states = [DriveState.OPERATION_ENABLED] * 4
    assert controlled > 50
    tick.restore(io)
    assert rec.resets == 1
