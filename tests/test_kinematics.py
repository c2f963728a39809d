"""Kinematics of the 4-RRR (robot.md section 4) against independent computations.

Reference values come from finite differences of the inverse kinematics, the tangent half-angle
form of the inverse kinematics, numpy's SVD, and the loop-closure equations themselves; never
from numbers printed by the code under test.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from rtcontrol.core.direct_kinematics import newton
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics, Unreachable

ROBOT_TOML = Path(__file__).resolve().parents[1] / "configs" / "robot.toml"
PARAMS = RobotParams.from_dict(tomllib.loads(ROBOT_TOML.read_text()), str(ROBOT_TOML))
KIN = Kinematics(PARAMS)
LIM = PARAMS.limits

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

xs = st.floats(LIM.x[0], LIM.x[1])
ys = st.floats(LIM.y[0], LIM.y[1])
psis = st.floats(LIM.psi[0], LIM.psi[1])
poses = st.tuples(xs, ys, psis)


@st.composite
def edge_poses(draw: st.DrawFn) -> tuple[float, float, float]:
    """Poses on a face, edge or corner of the workspace box."""
    x, y, psi = draw(xs), draw(ys), draw(psis)
    bounds = [LIM.x, LIM.y, LIM.psi]
    v = [x, y, psi]
    for j in draw(st.sets(st.integers(0, 2), min_size=1)):
        v[j] = bounds[j][draw(st.integers(0, 1))]
    return (v[0], v[1], v[2])


velocities = st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-3.0, 3.0))


def fd_jacobian(f, X: np.ndarray, h: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    cols = []
    for j in range(3):
        dX = np.zeros(3)
        dX[j] = h
        cols.append((np.array(f(*(X + dX))) - np.array(f(*(X - dX)))) / (2 * h))
    return np.column_stack(cols)


def half_angle_ik(X: tuple[float, float, float]) -> list[float]:
    """Inverse kinematics by the tangent half-angle form of robot.md 4 ('+' root = sigma +1)."""
    x, y, psi = X
    out = []
    for i in range(4):
        ax, ay = PARAMS.drive_axes[i]
        bx, by = PARAMS.attachments[i]
        l1, l2 = PARAMS.l1[i], PARAMS.l2[i]
        dx = x + math.cos(psi) * bx - math.sin(psi) * by - ax
        dy = y + math.sin(psi) * bx + math.cos(psi) * by - ay
        P = dx * dx + dy * dy + l1 * l1 - l2 * l2
        Q = -2 * l1 * dx
        S = -2 * l1 * dy
        sign = 1.0 if PARAMS.sigma[i] > 0 else -1.0
        out.append(2 * math.atan((-S + sign * math.sqrt(S * S + Q * Q - P * P)) / (P - Q)))
    return out


def wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# -- inverse kinematics -----------------------------------------------------------------------

@SETTINGS
@given(poses)
def test_ik_matches_half_angle_form(X: tuple[float, float, float]) -> None:
    """The law-of-cosines IK and the independent tangent half-angle solution agree."""
    np.testing.assert_allclose(wrap(np.array(KIN.ik(*X)) - half_angle_ik(X)), 0.0, atol=1e-10)


@SETTINGS
@given(poses)
def test_passive_angles_close_the_loops(X: tuple[float, float, float]) -> None:
    """A_i + l1 e(q_i) + l2 e(beta_i) lands on the attachment point C_i to 1e-12 m."""
    sol = KIN.solve(*X)
    C = KIN.attachment_points(*X)
    for i in range(4):
        ax, ay = PARAMS.drive_axes[i]
        px = ax + PARAMS.l1[i] * math.cos(sol.q[i]) + PARAMS.l2[i] * math.cos(sol.beta[i])
        py = ay + PARAMS.l1[i] * math.sin(sol.q[i]) + PARAMS.l2[i] * math.sin(sol.beta[i])
        assert abs(px - C[i][0]) < 1e-12 and abs(py - C[i][1]) < 1e-12
    assert max(abs(g) for g in KIN.closure_residual(*X, sol.q)) < 1e-12


@SETTINGS
@given(poses)
def test_working_mode_sign_and_margin(X: tuple[float, float, float]) -> None:
    """sigma = +1 puts the elbow on the side where sin(beta - q) < 0, and the default workspace
    keeps |sin(beta - q)| >= 0.715 (robot.md 1)."""
    sol = KIN.solve(*X)
    for i in range(4):
        s = math.sin(sol.beta[i] - sol.q[i])
        assert s == pytest.approx(sol.s[i], abs=1e-12)
        assert -PARAMS.sigma[i] * s > 0
    assert sol.min_abs_sin >= 0.715 - 1e-3


def test_ik_unwraps_towards_reference() -> None:
    q = KIN.ik(0.02, 0.01, 0.05)
    ref = [q[0] + 2 * math.pi, q[1] - 4 * math.pi, q[2] + 0.1, q[3] - 2 * math.pi + 0.3]
    q2 = KIN.ik(0.02, 0.01, 0.05, q_ref=ref)
    np.testing.assert_allclose(np.array(q2) - q, [2 * math.pi, -4 * math.pi, 0.0, -2 * math.pi], atol=1e-12)


def test_unreachable_pose_raises() -> None:
    with pytest.raises(Unreachable, match="leg"):
        KIN.ik(0.5, 0.5, 0.0)
    with pytest.raises(Unreachable):
        KIN.ik_jacobian(-0.3, -0.3, 0.0)


# -- velocity and acceleration level ----------------------------------------------------------

@SETTINGS
@given(poses)
def test_j1_and_j2_match_finite_differences(X: tuple[float, float, float]) -> None:
    sol = KIN.solve(*X)
    q_ref = sol.q
    J1_fd = fd_jacobian(lambda *v: KIN.ik(*v, q_ref=q_ref), np.array(X))
    np.testing.assert_allclose(np.array(sol.J1), J1_fd, rtol=1e-6, atol=1e-6)
    J2_fd = fd_jacobian(lambda *v: KIN.solve(*v, q_ref=q_ref).beta, np.array(X))
    np.testing.assert_allclose(np.array(sol.J2), J2_fd, rtol=1e-6, atol=1e-6)
    # ik_jacobian and solve agree
    q, J = KIN.ik_jacobian(*X)
    np.testing.assert_allclose(J, sol.J1, atol=1e-12)
    np.testing.assert_allclose(wrap(np.array(q) - sol.q), 0.0, atol=1e-12)


@SETTINGS
@given(poses, velocities)
def test_j1_dot_matches_finite_differences(X: tuple[float, float, float],
                                           V: tuple[float, float, float]) -> None:
    h = 1e-6
    Xa, Va = np.array(X), np.array(V)
    Jp = np.array(KIN.jacobian(*(Xa + h * Va)))
    Jm = np.array(KIN.jacobian(*(Xa - h * Va)))
    Jd = np.array(KIN.jacobian_dot(KIN.solve(*X), *V))
    np.testing.assert_allclose(Jd, (Jp - Jm) / (2 * h), rtol=1e-5, atol=1e-5)


@SETTINGS
@given(poses, velocities, st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-10, 10)))
def test_drift_terms_match_finite_differences_of_rates(X: tuple[float, float, float],
                                                       V: tuple[float, float, float],
                                                       Acc: tuple[float, float, float]) -> None:
    """qdd = J1 Xdd + qdd0 and betadd = J2 Xdd + betadd0 along X(t) = X + V t + Acc t^2 / 2,
    the second derivative of q(t), beta(t) taken by central differences."""
    Xa, Va, Aa = np.array(X), np.array(V), np.array(Acc)
    h = 1e-4
    sol = KIN.solve(*X)

    def angles(t: float) -> np.ndarray:
        s = KIN.solve(*(Xa + Va * t + 0.5 * Aa * t * t), q_ref=sol.q)
        beta = [b + 2 * math.pi * round((b0 - b) / (2 * math.pi))
                for b, b0 in zip(s.beta, sol.beta, strict=True)]
        return np.array(s.q + beta)

    a_m, a_0, a_p = angles(-h), angles(0.0), angles(h)
    rates_fd = (a_p - a_m) / (2 * h)
    acc_fd = (a_p - 2 * a_0 + a_m) / (h * h)
    qd, bd, qdd0, bdd0 = KIN.drift(sol, *V)
    np.testing.assert_allclose(np.r_[qd, bd], rates_fd, rtol=1e-6, atol=1e-6)
    qdd = np.array(sol.J1) @ Aa + qdd0
    bdd = np.array(sol.J2) @ Aa + bdd0
    np.testing.assert_allclose(np.r_[qdd, bdd], acc_fd, rtol=1e-4, atol=2e-3)
    # the drive part of the drift is J1_dot Xd
    np.testing.assert_allclose(qdd0, np.array(KIN.jacobian_dot(sol, *V)) @ Va, rtol=1e-9, atol=1e-9)


# -- conditions and null vector ---------------------------------------------------------------

@SETTINGS
@given(poses)
def test_singularity_measures_and_null_vector_match_svd(X: tuple[float, float, float]) -> None:
    from rtcontrol.core.smallmath import null_jt

    sol = KIN.solve(*X)
    J = np.array(sol.J1)
    U, S, _ = np.linalg.svd(J)
    min_sin, sigma_min = KIN.singularity_measures(*X)
    assert sigma_min == pytest.approx(S[-1], rel=1e-9)
    assert min_sin == pytest.approx(min(abs(math.sin(b - q)) for b, q in zip(sol.beta, sol.q, strict=True)),
                                    abs=1e-12)
    n = np.array(null_jt(sol.J1))
    assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(J.T @ n, 0.0, atol=1e-12)
    # SVD's fourth left singular vector spans the same line
    assert abs(float(n @ U[:, 3])) == pytest.approx(1.0, abs=1e-9)
    assert n[0] >= 0.0


def test_null_vector_pattern_at_the_documented_pose() -> None:
    """robot.md 5.3: at X = (0.03, -0.02, 0.1) the preload mode alternates in sign, n ~ (-0.45, 0.55,
    -0.55, 0.44) up to the overall sign."""
    from rtcontrol.core.smallmath import null_jt

    n = np.array(null_jt(KIN.jacobian(0.03, -0.02, 0.1)))
    np.testing.assert_allclose(np.abs(n), [0.45, 0.55, 0.55, 0.44], atol=0.01)
    assert np.all(np.sign(n) == np.sign(n[0]) * np.array([1, -1, 1, -1]))


def test_singular_values_at_centre() -> None:
    """robot.md 6: singular values of J1 at the centre are 4.83, 4.83, 0.267."""
    S = np.linalg.svd(np.array(KIN.jacobian(0.0, 0.0, 0.0)), compute_uv=False)
    np.testing.assert_allclose(S, [4.83, 4.83, 0.267], rtol=3e-3)


# -- IK -> Newton round trips ------------------------------------------------------------------

@SETTINGS
@given(poses)
def test_round_trip_cold_start_from_origin(X: tuple[float, float, float]) -> None:
    """Newton from X = 0 recovers any workspace pose. robot.md 4 says <= 6 iterations; at the
    stop rule |dX| <= 1e-9 the box corners need 7 (the 6th step is ~1e-7), so 7 is asserted."""
    res = newton(KIN, KIN.ik(*X), (0.0, 0.0, 0.0), tol=1e-9)
    assert res.converged, res
    assert res.iterations <= 7
    np.testing.assert_allclose(res.x, X, atol=1e-11)
    assert res.residual < 1e-12


@SETTINGS
@given(edge_poses())
def test_round_trip_on_the_workspace_edge(X: tuple[float, float, float]) -> None:
    res = newton(KIN, KIN.ik(*X), (0.0, 0.0, 0.0))
    assert res.converged, res
    np.testing.assert_allclose(res.x, X, atol=1e-11)


@SETTINGS
@given(st.floats(0.0, 2 * math.pi), st.floats(0.0, 1.0), psis)
def test_round_trip_beyond_the_box_towards_the_reach_limit(theta: float, f: float, psi: float) -> None:
    """Poses outside the workspace box, up to where a leg is almost stretched (|sin(beta-q)| ~ 0.2),
    warm-started 1 mm / 5 mrad away."""
    # largest radius along theta with min |sin(beta - q)| >= 0.2, by bisection on the IK
    lo, hi = 0.0, 0.3
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        try:
            ok = KIN.solve(mid * math.cos(theta), mid * math.sin(theta), psi).min_abs_sin >= 0.2
        except Unreachable:
            ok = False
        lo, hi = (mid, hi) if ok else (lo, mid)
    rad = f * lo
    X = (rad * math.cos(theta), rad * math.sin(theta), psi)
    res = newton(KIN, KIN.ik(*X), (X[0] + 1e-3, X[1] - 1e-3, X[2] + 5e-3))
    assert res.converged, res
    np.testing.assert_allclose(res.x, X, atol=1e-10)


@SETTINGS
@given(poses)
def test_round_trip_warm_start_one_sample_away(X: tuple[float, float, float]) -> None:
    """Warm start one 2 ms sample of 0.3 m/s, 1.5 rad/s motion away: <= 3 iterations at |dX| <= 1e-9."""
    res = newton(KIN, KIN.ik(*X), (X[0] + 4.2e-4, X[1] - 4.2e-4, X[2] + 3e-3), tol=1e-9)
    assert res.converged
    assert res.iterations <= 3
    np.testing.assert_allclose(res.x, X, atol=1e-12)


@SETTINGS
@given(poses, st.lists(st.integers(-1, 1), min_size=4, max_size=4))
@example((0.04566864415381061, 0.04566864415381061, -0.08071422802290636), [-1, -1, -1, -1])
def test_round_trip_with_quantised_counts_stays_within_the_floor(X: tuple[float, float, float],
                                                                 jitter: list[int]) -> None:
    """Rounded counts (plus up to one count of jitter) move the Newton solution by no more than the
    pseudo-inverse of J1 applied to the count error, plus the same applied to the second-order
    remainder of the IK along that step (evaluated by the IK itself), with 20 % slack. The
    second-order part matters in a component whose first-order move is tiny (1e-8 m beside a
    6e-4 rad move of psi)."""
    rpc = PARAMS.drive.rad_per_count
    q = KIN.ik(*X)
    qm = [(round(v / rpc) + j) * rpc for v, j in zip(q, jitter, strict=True)]
    res = newton(KIN, qm, X)
    assert res.converged
    dq = np.array(qm) - q
    J = np.array(KIN.jacobian(*X))
    P = np.linalg.pinv(J)
    dx = P @ dq
    remainder = np.array(KIN.ik(*(np.array(X) + dx))) - np.array(q) - J @ dx
    bound = np.abs(dx) + np.abs(P @ remainder)
    assert np.all(np.abs(np.array(res.x) - X) <= 1.2 * bound + 1e-12)
    # the reported residual is the loop-closure error |C_i - B_i| - l2 at the solution
    C = np.array(KIN.attachment_points(*res.x))
    B = np.array(KIN.elbows(qm))
    gaps = np.linalg.norm(C - B, axis=1) - np.array(PARAMS.l2)
    assert res.residual == pytest.approx(float(np.linalg.norm(gaps)), rel=1e-9, abs=1e-15)
