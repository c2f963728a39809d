"""The predictive controller's QP, solved by the fast path (scalar model loops, Kronecker-assembled
Hessian, Cholesky, active set), against an independent dense construction of the same problem:
moving references with friction, random estimates, torque limits that bind. The reference
builds the prediction by stepping the double integrator period by period (no Lam matrices, no
Kronecker products), the model with numpy (np.linalg.inv, an SVD null space, np.interp), and
solves the bounded least-squares problem with scipy's bvls; the KKT conditions are checked on
the dense Hessian and gradient."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from rtcontrol.core.dynamics import Dynamics
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.predictive import PredictiveController

ROOT = Path(__file__).resolve().parents[1]
TS = 0.002

with open(ROOT / "configs" / "robot.toml", "rb") as _f:
    PARAMS = RobotParams.from_dict(tomllib.load(_f), "configs/robot.toml")
KIN = Kinematics(PARAMS)
DYN = Dynamics(PARAMS, KIN)


def _null(J1: np.ndarray) -> np.ndarray:
    """Unit n with J1^T n = 0 from the SVD, sign n[0] >= 0 (the controller's convention)."""
    n = np.linalg.svd(J1.T)[2][-1]
    return -n if n[0] < 0 else n


def dense_problem(ctl: PredictiveController, X_est, Xd_est, tau_prev, RX, RV, RA, lam):
    """(A, b) with the controller's cost = ||A U - b||^2 (up to a constant), built by simulation."""
    N, nb = ctl.horizon, len(ctl.blocks)
    nu = 4 * nb
    nodes = ctl.nodes
    # the full model at the nodes
    per_node = []
    for j in nodes:
        t = DYN.evaluate(*RX[j], *RV[j], need_q=False)
        J1 = np.array(t.J1)
        Mi = np.linalg.inv(np.array(t.M))
        per_node.append((Mi, Mi @ J1.T, J1, np.array(t.h), _null(J1)))

    def interp(k: int, j: float) -> np.ndarray:
        vals = np.array([p[k].reshape(-1) for p in per_node])
        return np.array([np.interp(j, nodes, vals[:, c]) for c in range(vals.shape[1])])

    w = np.zeros((N, 3))
    for j in range(N):
        Mi = interp(0, j).reshape(3, 3)
        J1 = interp(2, j).reshape(4, 3)
        F = interp(3, j)
        if ctl.friction:
            qd = J1 @ RV[j]
            F = F + J1.T @ (DYN.b_v * qd + DYN.tau_c * np.tanh(qd / DYN.v_s))
        w[j] = Mi @ F + RA[j]
    G0 = per_node[0][1]
    G = 0.5 * (G0 + interp(1, 1.0).reshape(3, 4))
    n = 0.5 * (per_node[0][4] + interp(4, 1.0))
    n = n / np.linalg.norm(n)
    block_of = np.repeat(np.arange(nb), ctl.blocks)
    # the error at t_k against the reference extrapolated back, then tau_prev over one period
    e_x = np.asarray(X_est) - (RX[0] - RV[0] * TS + 0.5 * TS * TS * RA[0])
    e_v = np.asarray(Xd_est) + ctl.velocity_lag * TS * RA[0] - (RV[0] - RA[0] * TS)
    a = G0 @ np.asarray(tau_prev) - w[0]
    ep0, ev0 = e_x + TS * e_v + 0.5 * TS * TS * a, e_v + TS * a

    def predict(U: np.ndarray) -> np.ndarray:
        ep, ev = ep0.copy(), ev0.copy()
        out = []
        for i in range(N - 1):
            acc = G @ U[4 * block_of[i]:4 * block_of[i] + 4] - 0.5 * (w[i] + w[i + 1])
            ep, ev = ep + TS * ev + 0.5 * TS * TS * acc, ev + TS * acc
            out.append(np.concatenate([ep, ev]))
        return np.concatenate(out)

    c = predict(np.zeros(nu))
    S = np.column_stack([predict(np.eye(nu)[k]) - c for k in range(nu)])
    wq = np.tile(np.concatenate([ctl.position_weight, ctl.velocity_weight]), N - 1)
    rows, rhs = [wq[:, None] * S], [-wq * c]
    wdu = np.array(ctl.torque_change_weight)
    for b in range(nb):
        D = np.zeros((4, nu))
        D[:, 4 * b:4 * b + 4] = np.eye(4)
        if b > 0:
            D[:, 4 * (b - 1):4 * b] = -np.eye(4)
        rows.append(wdu[:, None] * D)
        rhs.append(wdu * np.asarray(tau_prev) if b == 0 else np.zeros(4))
        P = np.zeros((1, nu))
        P[0, 4 * b:4 * b + 4] = n
        s = math.sqrt(ctl.preload_weight * ctl.blocks[b])
        rows.append(s * P)
        rhs.append(np.array([s * lam]))
    return np.vstack(rows), np.concatenate(rhs)


def moving_reference(X0, V, A, N):
    t = TS * np.arange(1, N + 1)[:, None]
    return X0 + V * t + 0.5 * A * t * t, V + A * t, np.tile(A, (N, 1))


vec3 = st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))


@settings(max_examples=60, deadline=None)
@given(vec3, vec3, vec3, vec3, vec3, st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4),
       st.floats(0.1, 5.0), st.floats(-1.0, 1.0), st.booleans(), st.sampled_from([2, 3, 5]))
def test_fast_solve_equals_dense_bounded_least_squares(x0, v, acc, dx, dv, tp, limit, lam, friction, nodes):
    X0 = np.array([0.06 * x0[0], 0.06 * x0[1], 0.15 * x0[2]])
    V = np.array([0.3 * v[0], 0.3 * v[1], 0.5 * v[2]])
    A = np.array([3.0 * acc[0], 3.0 * acc[1], 5.0 * acc[2]])
    ctl = PredictiveController(PARAMS, DYN, KIN, TS, {"torque_limit": limit, "friction": friction,
                                                        "linearisation_nodes": nodes, "max_iterations": 200})
    RX, RV, RA = moving_reference(X0, V, A, ctl.horizon)
    X_est = RX[0] - V * TS + np.array([2e-3 * dx[0], 2e-3 * dx[1], 1e-2 * dx[2]])
    Xd_est = RV[0] + np.array([0.05 * dv[0], 0.05 * dv[1], 0.2 * dv[2]])
    tau_prev = np.array(tp) * limit
    tau = ctl.update(X_est, Xd_est, tau_prev, RX, RV, RA, lam)
    U = ctl.plan.reshape(-1)
    assert ctl.converged
    assert np.array_equal(tau, U[0:4])
    assert np.all(np.abs(U) <= limit)

    Ad, bd = dense_problem(ctl, X_est, Xd_est, tau_prev, RX, RV, RA, lam)
    H = Ad.T @ Ad
    g = -Ad.T @ bd
    ref = lsq_linear(Ad, bd, bounds=(-limit, limit), method="bvls", tol=1e-13).x
    scale = max(1.0, float(np.abs(ref).max()))
    assert np.allclose(U, ref, rtol=0.0, atol=1e-6 * scale), (U, ref)
    # KKT of the dense problem at the fast solution: zero gradient on free variables, the right
    # sign at the bounds
    grad = H @ U + g
    gtol = 1e-6 * max(1.0, float(np.abs(g).max()), float(np.abs(H).max()) * limit)
    at_hi = U >= limit * (1.0 - 1e-12)
    at_lo = U <= -limit * (1.0 - 1e-12)
    free = ~(at_hi | at_lo)
    assert np.all(np.abs(grad[free]) <= gtol)
    assert np.all(grad[at_hi] <= gtol)
    assert np.all(grad[at_lo] >= -gtol)


def test_limits_bind_in_the_generated_cases():
    """The domain above does reach the active-set path: a far estimate saturates."""
    ctl = PredictiveController(PARAMS, DYN, KIN, TS, {"torque_limit": 0.2})
    RX, RV, RA = moving_reference(np.zeros(3), np.array([0.3, 0.0, 0.0]), np.array([3.0, 0.0, 0.0]),
                                  ctl.horizon)
    ctl.update(RX[0] + [2e-3, -2e-3, 0.0], RV[0], np.zeros(4), RX, RV, RA, 0.0)
    assert ctl.iterations > 0 and ctl.saturated
    Ad, bd = dense_problem(ctl, RX[0] + [2e-3, -2e-3, 0.0], RV[0], np.zeros(4), RX, RV, RA, 0.0)
    ref = lsq_linear(Ad, bd, bounds=(-0.2, 0.2), method="bvls", tol=1e-13).x
    assert np.allclose(ctl.plan.reshape(-1), ref, atol=1e-7)
