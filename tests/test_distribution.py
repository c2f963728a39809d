"""Torque distribution: J1^T tau = F, preload along the null space, limits, wrench scaling.

Independent references: scipy's LP solver for the largest feasible wrench scale, numpy's
least-squares solution for the minimum-norm torques, numpy SVD for the null space.
"""

import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from rtcontrol.core.distribution import distribute, max_scale, preload_interval
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics

ROOT = Path(__file__).resolve().parents[1]
PARAMS = RobotParams.from_dict(tomllib.loads((ROOT / "configs/robot.toml").read_text()))
KIN = Kinematics(PARAMS)
LIMIT = PARAMS.drive.torque_limit

poses = st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-0.2, 0.2))
wrenches = st.tuples(st.floats(-60, 60), st.floats(-60, 60), st.floats(-3, 3))


@settings(max_examples=200, deadline=None)
@given(poses, wrenches, st.floats(-2.0, 2.0))
def test_wrench_reproduced_or_scaled_and_limits_hold(X, F, preload):
    J = np.array(KIN.jacobian(*X))
    d = distribute(J.tolist(), list(F), preload, LIMIT)
    tau = np.array(d.tau)
    assert np.all(np.abs(tau) <= LIMIT * (1 + 1e-9))
    # J1^T tau equals the (possibly scaled) wrench: the direction is kept
    np.testing.assert_allclose(J.T @ tau, d.scale * np.array(F), atol=1e-9 * (1 + np.abs(F).max()))
    # the part of tau orthogonal to the null space is the least-squares minimum-norm solution
    n = np.linalg.svd(J.T)[2][-1]
    tau0 = np.linalg.lstsq(J.T, d.scale * np.array(F), rcond=None)[0]
    np.testing.assert_allclose(tau - n * (n @ tau), tau0, atol=1e-9)
    np.testing.assert_allclose(abs(n @ tau), abs(d.preload), atol=1e-9)
    if not d.saturated:
        assert d.scale == 1.0
        assert d.preload == pytest.approx(preload, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(poses, wrenches)
def test_scale_is_the_lp_optimum(X, F):
    J = np.array(KIN.jacobian(*X))
    tau0 = np.linalg.lstsq(J.T, np.array(F), rcond=None)[0]
    n = np.linalg.svd(J.T)[2][-1]
    # maximise s subject to |s tau0 + n lambda| <= L, 0 <= s <= 1
    A = np.vstack([np.c_[tau0, n], np.c_[-tau0, -n]])
    res = linprog([-1.0, 0.0], A_ub=A, b_ub=[LIMIT] * 8, bounds=[(0, 1), (None, None)])
    assert res.status == 0
    assert max_scale(tau0.tolist(), n.tolist(), LIMIT) == pytest.approx(res.x[0], abs=1e-7)


def test_preload_interval_closed_form():
    tau0 = [1.0, -2.0, 0.5, 3.0]
    n = [0.5, -0.5, 0.5, -0.5]
    lo, hi = preload_interval(tau0, n, 5.0)
    # by hand: drive 1: (-6, 8), drive 2: (-6, 14) as n<0 -> (-14... ) computed below
    bounds = []
    for t, ni in zip(tau0, n, strict=True):
        a, b = (-5 - t) / ni, (5 - t) / ni
        bounds.append((min(a, b), max(a, b)))
    assert lo == pytest.approx(max(b[0] for b in bounds))
    assert hi == pytest.approx(min(b[1] for b in bounds))
    for lam in np.linspace(lo, hi, 7):
        assert np.all(np.abs(np.array(tau0) + lam * np.array(n)) <= 5.0 + 1e-12)


def test_preload_moves_nothing_and_is_as_configured():
    J = KIN.jacobian(0.03, -0.02, 0.1)
    a = distribute(J, [1.0, 2.0, 0.1], 0.0, LIMIT)
    b = distribute(J, [1.0, 2.0, 0.1], 0.8, LIMIT)
    assert not b.saturated and b.preload == 0.8
    diff = np.array(b.tau) - np.array(a.tau)
    np.testing.assert_allclose(np.array(J).T @ diff, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(diff), 0.8, rtol=1e-12)


def test_unreachable_preload_is_clamped_and_flagged():
    J = KIN.jacobian(0.0, 0.0, 0.0)
    d = distribute(J, [0.0, 0.0, 0.0], 50.0, LIMIT)
    assert d.saturated and d.scale == 1.0
    assert max(abs(t) for t in d.tau) == pytest.approx(LIMIT)
    np.testing.assert_allclose(np.array(J).T @ np.array(d.tau), 0.0, atol=1e-9)
