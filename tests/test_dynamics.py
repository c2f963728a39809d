"""Operational-space dynamics (robot.md 5) checked against independent computations:
body kinetic energy from finite-difference velocities, Lagrange's equations by finite differences,
the unfused kinematics path, and closed forms of friction and the null space."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol.core.dynamics import Dynamics
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.smallmath import null_jt

ROOT = Path(__file__).resolve().parents[1]


def load_params() -> RobotParams:
    with open(ROOT / "configs" / "robot.toml", "rb") as f:
        return RobotParams.from_dict(tomllib.load(f), "configs/robot.toml")


PARAMS = load_params()
KIN = Kinematics(PARAMS)
DYN = Dynamics(PARAMS, KIN)

pose = st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-0.2, 0.2))
vel = st.tuples(st.floats(-0.4, 0.4), st.floats(-0.4, 0.4), st.floats(-2.0, 2.0))


# -- an independent kinetic energy: every body's COM and angle as a function of X -------------
def body_coordinates(p: RobotParams, X: np.ndarray, q_ref: list[float] | None = None) -> list[tuple]:
    """(m, I_com, x_com, y_com, angle) of all 9 bodies plus the 4 rotors (angle N q)."""
    kin = Kinematics(p)
    x, y, psi = X
    q = kin.ik(x, y, psi, q_ref)
    C = kin.attachment_points(x, y, psi)
    ine = p.inertia
    out = []
    for i in range(4):
        ax, ay = p.drive_axes[i]
        l1 = p.l1[i]
        bx, by = ax + l1 * math.cos(q[i]), ay + l1 * math.sin(q[i])
        beta = math.atan2(C[i][1] - by, C[i][0] - bx)
        c1 = ine.proximal_com
        out.append((ine.proximal_mass, ine.proximal_inertia_com,
                    ax + c1 * math.cos(q[i]), ay + c1 * math.sin(q[i]), q[i]))
        c2 = ine.distal_com
        out.append((ine.distal_mass, ine.distal_inertia_com,
                    bx + c2 * math.cos(beta), by + c2 * math.sin(beta), beta))
        # rotor: pure rotation at the motor, N times the joint angle
        out.append((0.0, p.drive.rotor_inertia, ax, ay, p.drive.gear_ratio * q[i]))
    out.append((ine.platform_mass, ine.platform_inertia, x, y, psi))
    return out


def kinetic_energy_fd(p: RobotParams, X: np.ndarray, Xd: np.ndarray, eps: float = 1e-6) -> float:
    q0 = Kinematics(p).ik(*X)
    plus = body_coordinates(p, X + eps * Xd, q0)
    minus = body_coordinates(p, X - eps * Xd, q0)
    T = 0.0
    for (m, Ic, xp, yp, ap), (_, _, xm, ym, am) in zip(plus, minus, strict=True):
        vx, vy, w = (xp - xm) / (2 * eps), (yp - ym) / (2 * eps), (ap - am) / (2 * eps)
        T += 0.5 * m * (vx * vx + vy * vy) + 0.5 * Ic * w * w
    return T


def mass_matrix_from_energy(p: RobotParams, X: np.ndarray) -> np.ndarray:
    """Polarisation of T(v) = 1/2 v^T M v."""
    E = np.eye(3)
    M = np.zeros((3, 3))
    for j in range(3):
        M[j, j] = 2.0 * kinetic_energy_fd(p, X, E[j])
    for j in range(3):
        for k in range(j + 1, 3):
            M[j, k] = M[k, j] = (kinetic_energy_fd(p, X, E[j] + E[k])
                                 - 0.5 * M[j, j] - 0.5 * M[k, k])
    return M


@settings(max_examples=40, deadline=None)
@given(pose)
def test_mass_matrix_symmetric_positive_definite(X):
    M = DYN.mass_matrix(X)
    assert np.array_equal(M, M.T)
    eig = np.linalg.eigvalsh(M)
    assert eig.min() > 0.0
    # lower bound: the platform alone (arms and rotors only add kinetic energy)
    ine = PARAMS.inertia
    assert eig.min() >= min(ine.platform_mass, ine.platform_inertia) * (1 - 1e-12)


@settings(max_examples=25, deadline=None)
@given(pose)
def test_mass_matrix_equals_kinetic_energy_of_all_bodies(X):
    X = np.array(X)
    M_fd = mass_matrix_from_energy(PARAMS, X)
    M = DYN.mass_matrix(X)
    assert np.allclose(M, M_fd, rtol=1e-6, atol=1e-8 * np.abs(M).max())


def test_mass_matrix_with_deviated_geometry_matches_energy():
    p = PARAMS.with_deviation(l1=(0.301, 0.2995, 0.30, 0.3002), l2=(0.2990, 0.30, 0.3007, 0.30),
                              drive_axes=((0.301, 0.30), (-0.30, 0.2995), (-0.30, -0.30), (0.30, -0.301)))
    X = np.array([0.04, -0.03, 0.12])
    assert np.allclose(Dynamics(p).mass_matrix(X), mass_matrix_from_energy(p, X), rtol=1e-6, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(pose, vel)
def test_velocity_terms_satisfy_lagrange(X, Xd):
    """C Xd = dMx/dt Xd - 1/2 d(Xd^T Mx Xd)/dX (Lagrange; finite differences of Mx only)."""
    X, Xd = np.array(X), np.array(Xd)
    eps = 1e-6
    dM_dt = (DYN.mass_matrix(X + eps * Xd) - DYN.mass_matrix(X - eps * Xd)) / (2 * eps)
    grad = np.zeros(3)
    for j in range(3):
        e = np.zeros(3)
        e[j] = eps
        grad[j] = (Xd @ DYN.mass_matrix(X + e) @ Xd - Xd @ DYN.mass_matrix(X - e) @ Xd) / (2 * eps)
    expected = dM_dt @ Xd - 0.5 * grad
    got = DYN.velocity_terms(X, Xd)
    scale = max(1.0, float(np.abs(expected).max()))
    assert np.allclose(got, expected, rtol=1e-5, atol=1e-7 * scale)


def test_velocity_terms_quadratic_in_velocity():
    X = [0.03, -0.02, 0.1]
    v = np.array([0.2, -0.1, 0.7])
    assert np.allclose(DYN.velocity_terms(X, 3.0 * v), 9.0 * DYN.velocity_terms(X, v), rtol=1e-12)
    assert np.array_equal(DYN.velocity_terms(X, [0.0, 0.0, 0.0]), np.zeros(3))


@settings(max_examples=40, deadline=None)
@given(pose, vel)
def test_fused_evaluation_matches_kinematics_solution(X, Xd):
    """`evaluate` fuses IK; the same terms from Kinematics.solve must agree."""
    sol = KIN.solve(*X)
    a = DYN.evaluate(*X, *Xd)
    b = DYN.terms(sol, Xd)
    assert np.allclose(a.q, sol.q, atol=1e-12)
    assert np.allclose(a.J1, sol.J1, rtol=1e-11, atol=1e-12)
    assert np.allclose(a.M, b.M, rtol=1e-11, atol=1e-14)
    assert np.allclose(a.h, b.h, rtol=1e-10, atol=1e-13)
    assert np.allclose(a.qd, KIN.rates(sol, *Xd)[0], rtol=1e-11, atol=1e-13)
    assert a.min_abs_sin == pytest.approx(sol.min_abs_sin, rel=1e-11)


@settings(max_examples=40, deadline=None)
@given(pose, vel, st.lists(st.floats(-2.0, 2.0), min_size=4, max_size=4), st.booleans())
def test_forward_and_inverse_are_consistent(X, Xd, tau, friction):
    sol = KIN.solve(*X)
    Xdd = DYN.forward(sol, Xd, tau, friction=friction)
    F = DYN.inverse(sol, Xd, Xdd, friction=False)
    J1 = np.array(sol.J1)
    tf = DYN.friction_torque(J1 @ np.array(Xd)) if friction else np.zeros(4)
    assert np.allclose(F, J1.T @ (np.array(tau) - tf), rtol=1e-9, atol=1e-10)
    # with friction the inverse adds J1^T tau_f: the torque J1 (J1^T J1)^-1 F reproduces Xdd
    F_f = DYN.inverse(X, Xd, Xdd, friction=True)
    tau_mn = J1 @ np.linalg.solve(J1.T @ J1, F_f)
    assert np.allclose(DYN.forward(X, Xd, tau_mn, friction=True), Xdd, rtol=1e-8, atol=1e-9)


def test_forward_matches_direct_linear_algebra():
    X, Xd, tau = [0.05, 0.02, -0.15], [0.1, -0.3, 1.0], [0.3, -0.2, 0.5, 0.1]
    sol = KIN.solve(*X)
    J1 = np.array(sol.J1)
    M = DYN.mass_matrix(sol)
    h = DYN.velocity_terms(sol, Xd)
    qd = J1 @ np.array(Xd)
    f = PARAMS.friction
    tf = f.viscous * qd + f.coulomb * np.tanh(qd / f.smoothing_velocity)
    expected = np.linalg.solve(M, J1.T @ (np.array(tau) - tf) - h)
    assert np.allclose(DYN.forward(X, Xd, tau), expected, rtol=1e-12)
    assert np.allclose(Dynamics(PARAMS, friction=False).forward(X, Xd, tau),
                       np.linalg.solve(M, J1.T @ np.array(tau) - h), rtol=1e-12)


def test_friction_closed_form_and_slope():
    f = PARAMS.friction
    qd = np.array([-1.0, -0.004, 0.0, 0.02])
    expected = f.viscous * qd + f.coulomb * np.tanh(qd / f.smoothing_velocity)
    assert np.allclose(DYN.friction_torque(qd), expected, rtol=1e-14)
    h = 1e-7
    fd = (DYN.friction_torque(qd + h) - DYN.friction_torque(qd - h)) / (2 * h)
    assert np.allclose(DYN.friction_slope(qd), fd, rtol=1e-6)
    # at rest the slope is b_v + tau_c / v_s
    assert DYN.friction_slope([0.0] * 4)[0] == pytest.approx(f.viscous + f.coulomb / f.smoothing_velocity)


@settings(max_examples=30, deadline=None)
@given(pose, st.floats(-3.0, 3.0))
def test_null_space_torque_produces_no_acceleration(X, lam):
    sol = KIN.solve(*X)
    n = np.array(null_jt(sol.J1))
    Xdd = DYN.forward(sol, [0.0, 0.0, 0.0], lam * n)
    assert np.abs(Xdd).max() < 1e-12 * max(1.0, abs(lam))


def test_kinetic_energy_matches_quadratic_form():
    X, Xd = [0.02, 0.07, 0.05], np.array([0.3, 0.1, -0.8])
    M = DYN.mass_matrix(X)
    assert DYN.kinetic_energy(X, Xd) == pytest.approx(0.5 * Xd @ M @ Xd, rel=1e-13)
    assert DYN.kinetic_energy(X, Xd) == pytest.approx(kinetic_energy_fd(PARAMS, np.array(X), Xd), rel=1e-6)


def test_linearisation_input_matrix_and_first_order_accuracy():
    z0 = np.array([0.03, -0.02, 0.1, 0.15, -0.1, 0.6])
    tau0 = np.array([0.2, -0.1, 0.3, 0.05])
    A, B, f0 = DYN.linearise(z0, tau0)
    assert np.allclose(f0, DYN.state_derivative(z0, tau0), rtol=1e-13)
    # B exactly linear in tau: compare with a finite difference of the full model
    for j in range(4):
        d = np.zeros(4)
        d[j] = 1e-3
        col = (DYN.state_derivative(z0, tau0 + d) - DYN.state_derivative(z0, tau0 - d)) / 2e-3
        assert np.allclose(B[:, j], col, rtol=1e-9, atol=1e-12)
    # residual of the linear model shrinks quadratically with the step
    rng = np.random.default_rng(1)
    dz = rng.normal(size=6) * np.array([1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2])
    errs = []
    for s in (1.0, 0.5, 0.25):
        exact = DYN.state_derivative(z0 + s * dz, tau0)
        errs.append(np.linalg.norm(exact - f0 - A @ (s * dz)))
    assert errs[1] < 0.3 * errs[0] and errs[2] < 0.3 * errs[1]


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="tau"):
        DYN.forward([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="Xd"):
        DYN.inverse([0.0, 0.0, 0.0], [0.0, 0.0], [0.0, 0.0, 0.0])
    from rtcontrol.core.kinematics import Unreachable

    with pytest.raises(Unreachable):
        DYN.mass_matrix([0.5, 0.0, 0.0])


def test_inverse_with_friction_at_another_velocity():
    """Friction taken at Xd itself gives the ordinary inverse dynamics; at zero velocity, none."""
    import tomllib
    from pathlib import Path

    from rtcontrol.core.dynamics import Dynamics
    from rtcontrol.core.geometry import RobotParams

    p = RobotParams.from_dict(tomllib.loads((Path(__file__).resolve().parents[1] /
                                             "configs/robot.toml").read_text()))
    d = Dynamics(p)
    X, Xd, Xdd = [0.03, -0.02, 0.1], [0.1, -0.2, 0.5], [1.0, 0.5, -2.0]
    F, J = d.inverse_friction_at(X, Xd, Xdd, Xd)
    np.testing.assert_allclose(F, d.inverse(X, Xd, Xdd, friction=True), rtol=1e-12, atol=1e-12)
    F0, _ = d.inverse_friction_at(X, Xd, Xdd, None)
    np.testing.assert_allclose(F0, d.inverse(X, Xd, Xdd, friction=False), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(J, d.terms(X, Xd).J1, rtol=1e-12)
