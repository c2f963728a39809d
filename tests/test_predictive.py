"""Predictive controller: the unconstrained optimum against a dense least-squares solution of an
independently built prediction, the box-QP solver against scipy, limits, determinism, preload,
and closed-loop behaviour with the mechanism, quantised encoders and the feedback estimator."""

from __future__ import annotations

import importlib.util
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from rtcontrol.core.dynamics import Dynamics
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.predictive import PredictiveController, PredictiveError, _box_qp
from rtcontrol.core.smallmath import null_jt
from rtcontrol.core.validate import ConfigError

ROOT = Path(__file__).resolve().parents[1]
TS = 0.002

with open(ROOT / "configs" / "robot.toml", "rb") as _f:
    PARAMS = RobotParams.from_dict(tomllib.load(_f), "configs/robot.toml")
KIN = Kinematics(PARAMS)
DYN = Dynamics(PARAMS, KIN)


def _bench():
    name = "bench_predictive_for_tests"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / "benchmarks" / "bench_predictive.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def hold_reference(X, N):
    X = np.asarray(X, dtype=float)
    return np.tile(X, (N, 1)), np.zeros((N, 3)), np.zeros((N, 3))


# -- the unconstrained optimum is the least-squares solution of the linear model -------------
def dense_least_squares(ctl: PredictiveController, Xr, X_est, Xd_est, tau_prev, lam):
    """Build the stacked least-squares problem from scratch and solve it with lstsq.

    Model at a rest reference (Mx, J1 constant, C Xd = 0, friction zero at zero speed): per period
    a = Mx^-1 J1^T u, x+ = x + Ts v + Ts^2/2 a, v+ = v + Ts a. tau_prev acts over the first period,
    then the blocks of u; errors at samples 1..N-1 after the first period are weighted.
    """
    M = DYN.mass_matrix(Xr)
    J1 = np.array(KIN.jacobian(*Xr))
    B = np.linalg.solve(M, J1.T)
    n = np.array(null_jt(J1.tolist()))
    N = ctl.horizon
    blocks = ctl.blocks
    nu = 4 * len(blocks)
    per_interval = np.repeat(np.arange(len(blocks)), blocks)

    def predict(U):
        x = np.array(X_est, dtype=float) - Xr
        v = np.array(Xd_est, dtype=float)
        a = B @ np.asarray(tau_prev)
        x, v = x + TS * v + 0.5 * TS * TS * a, v + TS * a
        out = []
        for i in range(N - 1):
            a = B @ U[4 * per_interval[i]:4 * per_interval[i] + 4]
            x, v = x + TS * v + 0.5 * TS * TS * a, v + TS * a
            out.append(np.concatenate([x, v]))
        return np.concatenate(out)

    c = predict(np.zeros(nu))
    S = np.column_stack([predict(np.eye(nu)[k]) - c for k in range(nu)])
    wq = np.tile(np.concatenate([ctl.position_weight, ctl.velocity_weight]), N - 1)
    rows = [wq[:, None] * S]
    rhs = [-wq * c]
    wdu = np.array(ctl.torque_change_weight)
    for b in range(len(blocks)):
        D = np.zeros((4, nu))
        D[:, 4 * b:4 * b + 4] = np.eye(4)
        if b > 0:
            D[:, 4 * (b - 1):4 * b] = -np.eye(4)
        rows.append(wdu[:, None] * D)
        rhs.append(wdu * np.asarray(tau_prev) if b == 0 else np.zeros(4))
        P = np.zeros((1, nu))
        P[0, 4 * b:4 * b + 4] = n
        s = math.sqrt(ctl.preload_weight * blocks[b])
        rows.append(s * P)
        rhs.append(np.array([s * lam]))
    U, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return U


@pytest.mark.parametrize("friction", [True, False])
def test_unconstrained_solution_equals_dense_least_squares(friction):
    Xr = np.array([0.03, -0.02, 0.1])
    ctl = PredictiveController(PARAMS, DYN, KIN, TS, {"friction": friction})
    RX, RV, RA = hold_reference(Xr, ctl.horizon)
    cases = [
        (Xr + [20e-6, -10e-6, 1e-4], [1e-3, 2e-3, -0.01], [0.05, -0.02, 0.03, 0.01], 0.0),
        (Xr + [-5e-6, 30e-6, -2e-4], [0.0, -1e-3, 0.02], [0.0, 0.0, 0.0, 0.0], 0.3),
    ]
    for X_est, Xd_est, tau_prev, lam in cases:
        tau = ctl.update(X_est, Xd_est, tau_prev, RX, RV, RA, lam)
        assert ctl.iterations == 0          # unconstrained optimum feasible
        U = dense_least_squares(ctl, Xr, X_est, Xd_est, tau_prev, lam)
        assert np.allclose(ctl.plan.reshape(-1), U, rtol=1e-7, atol=1e-9 * np.abs(U).max())
        assert np.allclose(tau, U[0:4], rtol=1e-7, atol=1e-10)


# -- the box-constrained QP -----------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.integers(2, 24), st.floats(0.05, 3.0))
def test_box_qp_matches_bounded_least_squares(seed, n, limit):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n + 5, n))
    b = rng.normal(size=n + 5) * 3.0
    H = A.T @ A + 1e-3 * np.eye(n)
    g = -A.T @ b
    U, it, ok = _box_qp(H, g, -limit, limit, 100)
    A_aug = np.vstack([A, math.sqrt(1e-3) * np.eye(n)])
    b_aug = np.concatenate([b, np.zeros(n)])
    ref = lsq_linear(A_aug, b_aug, bounds=(-limit, limit), method="bvls", tol=1e-12).x
    assert np.all(np.abs(U) <= limit)
    assert ok
    cost = lambda x: 0.5 * x @ H @ x + g @ x  # noqa: E731
    assert cost(U) <= cost(ref) + 1e-9 * max(1.0, abs(cost(ref)))
    assert np.allclose(U, ref, atol=1e-6 * max(1.0, limit))


@settings(max_examples=40, deadline=None)
@given(st.tuples(st.floats(-0.09, 0.09), st.floats(-0.09, 0.09), st.floats(-0.18, 0.18)),
       st.tuples(st.floats(-0.02, 0.02), st.floats(-0.02, 0.02), st.floats(-0.1, 0.1)),
       st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-5.0, 5.0)),
       st.lists(st.floats(-5.0, 5.0), min_size=4, max_size=4))
def test_torque_limits_never_violated(Xr, offset, Xd, tau_prev):
    ctl = PredictiveController(PARAMS, DYN, KIN, TS, {"torque_limit": 1.0})
    RX, RV, RA = hold_reference(Xr, ctl.horizon)
    tau = ctl.update(np.array(Xr) + offset, Xd, np.clip(tau_prev, -1.0, 1.0), RX, RV, RA, 0.0)
    assert np.all(np.abs(tau) <= 1.0)
    assert np.all(np.abs(ctl.plan) <= 1.0)
    if np.abs(offset[:2]).max() > 0.01:     # centimetres away: the limits must bind
        assert ctl.saturated or ctl.iterations > 0


def test_deterministic_bit_for_bit():
    traj = _bench().load_trajectory("paper_spiral_arc")
    a = PredictiveController(PARAMS, DYN, KIN, TS, {})
    b = PredictiveController(PARAMS, Dynamics(PARAMS), Kinematics(PARAMS), TS, {})
    RX, RV, RA = traj.window(801, a.horizon)
    args = ([0.031, -0.052, 0.04], [0.2, 0.11, 0.1], [0.3, -0.2, 0.1, 0.25], RX, RV, RA, 0.1)
    t1 = a.update(*args)
    a.update([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0] * 4, *hold_reference([0, 0, 0], a.horizon), 0.0)
    t2 = a.update(*args)
    t3 = b.update(*args)
    assert t1.tobytes() == t2.tobytes() == t3.tobytes()
    assert a.wrench.tobytes() == b.wrench.tobytes()


def test_preload_inside_the_optimisation_moves_nothing():
    """At rest with a preload target the torques go along n and the wrench stays ~0."""
    Xr = [0.0, 0.0, 0.0]
    ctl = PredictiveController(PARAMS, DYN, KIN, TS, {})
    RX, RV, RA = hold_reference(Xr, ctl.horizon)
    tau = np.zeros(4)
    for _ in range(200):      # the torque-change penalty makes it approach over a few cycles
        tau = ctl.update(Xr, [0.0, 0.0, 0.0], tau, RX, RV, RA, 0.5)
    n = np.array(null_jt(KIN.jacobian(*Xr)))
    assert float(n @ tau) == pytest.approx(0.5, abs=1e-3)
    assert ctl.preload == pytest.approx(0.5, abs=1e-3)
    assert np.abs(ctl.wrench).max() < 1e-6
    assert np.allclose(ctl.wrench, np.array(KIN.jacobian(*Xr)).T @ tau)


def test_bad_input_and_config_refused():
    ctl = PredictiveController(PARAMS, DYN, KIN, TS, {})
    RX, RV, RA = hold_reference([0, 0, 0], ctl.horizon)
    with pytest.raises(PredictiveError, match="ref_X"):
        ctl.update([0, 0, 0], [0, 0, 0], [0] * 4, RX[:-1], RV, RA, 0.0)
    with pytest.raises(PredictiveError, match="tau_prev"):
        ctl.update([0, 0, 0], [0, 0, 0], [0] * 3, RX, RV, RA, 0.0)
    with pytest.raises(PredictiveError, match="X_est"):
        ctl.update([0, float("nan"), 0], [0, 0, 0], [0] * 4, RX, RV, RA, 0.0)
    bad = RV.copy()
    bad[3, 1] = float("inf")
    with pytest.raises(PredictiveError, match="ref_Xd"):
        ctl.update([0, 0, 0], [0, 0, 0], [0] * 4, RX, bad, RA, 0.0)
    far = RX.copy()
    far[:, 0] = 0.5
    with pytest.raises(PredictiveError, match="out of reach"):
        ctl.update([0, 0, 0], [0, 0, 0], [0] * 4, far, RV, RA, 0.0)
    with pytest.raises(ConfigError, match="controller.predictive.horizn"):
        PredictiveController(PARAMS, DYN, KIN, TS, {"horizn": 10})
    with pytest.raises(ConfigError, match="blocks"):
        PredictiveController(PARAMS, DYN, KIN, TS, {"horizon": 10, "blocks": [1, 2, 3]})
    with pytest.raises(ConfigError, match="torque_limit"):
        PredictiveController(PARAMS, DYN, KIN, TS, {"torque_limit": 50.0})
    with pytest.raises(ConfigError, match="position_weight"):
        PredictiveController(PARAMS, DYN, KIN, TS, {"position_weight": [1.0, 2.0]})


# -- closed loop: mechanism + quantised encoders + feedback estimator (no CAN) ---------------
def test_closed_loop_stable_at_rest_with_preload():
    bp = _bench()
    from rtcontrol.core.trajectory import plan_point_to_point

    X0 = [0.02, -0.01, 0.05]
    hold = plan_point_to_point(X0, X0, TS, 0.1, 0.5)
    ctl = PredictiveController(PARAMS, DYN, KIN, TS, {})
    r = bp.simulate(ctl, PARAMS, hold, n_cycles=400, preload=0.3, start_offset=(50e-6, -30e-6, 2e-4))
    late = r.err[200:]
    assert np.hypot(late[:, 0], late[:, 1]).max() < 30e-6      # ~2 counts through J1^+
    assert np.abs(late[:, 2]).max() < 1e-3
    assert np.abs(r.tau).max() < 1.0
    assert r.preload[-50:] == pytest.approx(np.full(50, 0.3), abs=0.03)


def test_closed_loop_tracks_the_paper_trajectory_better_than_pd_feedforward():
    """First 1.6 s of the paper's spiral (0 -> ~0.3 m/s), same estimator, model and delay."""
    bp = _bench()
    traj = bp.load_trajectory("paper_spiral_arc")
    mpc = bp.simulate(PredictiveController(PARAMS, DYN, KIN, TS, {}), PARAMS, traj, n_cycles=800)
    pd = bp.simulate(bp.PDFF(PARAMS, DYN), PARAMS, traj, n_cycles=800)
    rms_mpc = mpc.rms()[0]
    assert rms_mpc < 15e-6
    assert mpc.max()[0] < 60e-6
    assert rms_mpc < pd.rms()[0] / 1.5
    assert np.abs(mpc.tau).max() <= PARAMS.drive.torque_limit


@pytest.mark.slow
@pytest.mark.parametrize("calibration", [False, True])
def test_closed_loop_whole_paper_trajectory(calibration):
    bp = _bench()
    traj = bp.load_trajectory("paper_spiral_arc")
    true_p = bp.calibration_error(PARAMS) if calibration else PARAMS
    mpc = bp.simulate(PredictiveController(PARAMS, DYN, KIN, TS, {}), PARAMS, traj, true_p)
    pd = bp.simulate(bp.PDFF(PARAMS, DYN, 20.0), PARAMS, traj, true_p)     # its best tuning

    def rms_vs_estimate(r):
        e = r.err + r.est_err          # estimate - desired: what a controller acting on it controls
        return float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2)))

    assert rms_vs_estimate(mpc) < rms_vs_estimate(pd) / 1.5
    if calibration:
        # the estimator's bias (nominal geometry) dominates the true error of every controller
        assert mpc.rms()[0] < 1.05 * pd.rms()[0]
        assert mpc.max()[0] < pd.max()[0]
    else:
        assert mpc.rms()[0] < pd.rms()[0] / 1.5
        assert mpc.rms()[0] < 2 * 6.4e-6
