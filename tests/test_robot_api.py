"""The scripting facade `rtcontrol.Robot`: shapes, units, round trips and clear errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol import Robot
from rtcontrol.core.direct_kinematics import DKFault

ROBOT_TOML = Path(__file__).resolve().parents[1] / "configs" / "robot.toml"
ROBOT = Robot.from_toml(ROBOT_TOML)
X = np.array([0.03, -0.02, 0.1])


def test_import_and_types() -> None:
    import rtcontrol

    assert rtcontrol.Robot is Robot
    q = ROBOT.inverse_kinematics(X)
    assert isinstance(q, np.ndarray) and q.shape == (4,) and q.dtype == float
    assert ROBOT.jacobian(X).shape == (4, 3)
    assert ROBOT.passive_jacobian(X).shape == (4, 3)
    assert ROBOT.jacobian_dot(X, [0.1, 0.0, 0.5]).shape == (4, 3)
    assert ROBOT.passive_angles(X).shape == (4,)
    assert ROBOT.null_vector(X).shape == (4,)
    m = ROBOT.singularity_measures(X)
    assert 0.0 < m.min_leg_sine <= 1.0 and m.sigma_min > 0.0
    assert ROBOT.kinematics.params is ROBOT.params


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-0.2, 0.2))
def test_ik_dk_round_trip(x: float, y: float, psi: float) -> None:
    q = ROBOT.inverse_kinematics([x, y, psi])
    res = ROBOT.direct_kinematics(q, x0=[0.0, 0.0, 0.0])
    assert res.converged and isinstance(res.x, np.ndarray) and res.x.shape == (3,)
    np.testing.assert_allclose(res.x, [x, y, psi], atol=1e-11)
    assert res.iterations >= 1 and res.residual < 1e-12
    assert res.drive_residual is not None and np.max(np.abs(res.drive_residual)) < 1e-12


def test_dk_without_prior_uses_the_startup_search() -> None:
    res = ROBOT.direct_kinematics(ROBOT.inverse_kinematics(X))
    assert res.converged
    np.testing.assert_allclose(res.x, X, atol=1e-11)


def test_jacobian_is_the_derivative_of_ik() -> None:
    h = 1e-6
    J = ROBOT.jacobian(X)
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        fd = (ROBOT.inverse_kinematics(X + d) - ROBOT.inverse_kinematics(X - d)) / (2 * h)
        np.testing.assert_allclose(J[:, j], fd, rtol=1e-6, atol=1e-7)
    n = ROBOT.null_vector(X)
    np.testing.assert_allclose(J.T @ n, 0.0, atol=1e-12)


def test_rates_from_drive_rates() -> None:
    V = np.array([0.1, -0.2, 0.4])
    qd = ROBOT.jacobian(X) @ V
    xd, xdd = ROBOT.direct_kinematics_rates(X, qd)
    np.testing.assert_allclose(xd, V, atol=1e-12)
    assert xdd is None
    A = np.array([1.0, 0.5, -2.0])
    qdd = ROBOT.jacobian(X) @ A + ROBOT.jacobian_dot(X, V) @ V
    _, xdd = ROBOT.direct_kinematics_rates(X, qd, qdd)
    assert xdd is not None
    np.testing.assert_allclose(xdd, A, atol=1e-10)


def test_estimator_tracks_a_moving_pose() -> None:
    """K = 100 I at 2 ms, exact drive angles of a straight 0.1 m/s move with differenced angles
    as rates: the estimate follows to below a micrometre (and 10 urad), the lag that the
    curvature of q1(x) over one sample leaves at k Ts = 0.2."""
    est = ROBOT.estimator("feedback_consistent", gain=100.0, Ts=0.002, x0=X)
    assert est.method == "feedback_consistent"
    V = np.array([0.1, 0.05, 0.2])
    q_prev = ROBOT.inverse_kinematics(X)
    for k in range(1, 201):
        x_true = X + V * 0.002 * k
        q = ROBOT.inverse_kinematics(x_true, q_ref=q_prev)
        x = est.step(q, (q - q_prev) / 0.002)
        q_prev = q
    assert isinstance(x, np.ndarray) and x.shape == (3,)
    np.testing.assert_allclose(x[:2], x_true[:2], atol=1e-6)
    assert abs(x[2] - x_true[2]) < 1e-5
    np.testing.assert_allclose(est.xd, V, rtol=1e-2)
    assert est.residual.shape == (4,) and abs(est.residual_n) < 0.01
    assert est.iterations == 1 and est.error_norm < 1e-5     # rad, the same lag in drive space


def test_estimator_reset_with_previous_measurement() -> None:
    est = ROBOT.estimator(x0=X)
    q = ROBOT.inverse_kinematics(X)
    est.reset(X, q1M_prev=q)
    np.testing.assert_allclose(est.step(q, np.zeros(4)), X, atol=1e-15)


@pytest.mark.parametrize("method", ["feedback_literal", "feedback_gn", "eq27", "newton"])
def test_every_method_through_the_facade(method: str) -> None:
    est = ROBOT.estimator(method, gain=50.0, Ts=0.002, x0=X)
    q = ROBOT.inverse_kinematics(X)
    np.testing.assert_allclose(est.step(q, np.zeros(4)), X, atol=1e-12)


def test_eq26_needs_the_desired_pose() -> None:
    est = ROBOT.estimator("eq26", x0=X)
    q = ROBOT.inverse_kinematics(X)
    with pytest.raises(ValueError, match="x_desired"):
        est.step(q, np.zeros(4))
    np.testing.assert_allclose(est.step(q, np.zeros(4), x_desired=X), X, atol=1e-15)


# -- bad input -------------------------------------------------------------------------------------

BAD_POSES = [[0.0, 0.0], [[0.0, 0.0, 0.0]], [0.0, math.nan, 0.0], "abc", None, [0, 0, 0, 0]]


@pytest.mark.parametrize("bad", BAD_POSES)
def test_bad_pose_inputs(bad: object) -> None:
    for f in (ROBOT.inverse_kinematics, ROBOT.jacobian, ROBOT.passive_angles, ROBOT.singularity_measures):
        with pytest.raises(ValueError, match="pose x"):
            f(bad)


def test_unreachable_and_singular_poses() -> None:
    with pytest.raises(ValueError, match="unreachable"):
        ROBOT.inverse_kinematics([0.5, 0.5, 0.0])
    with pytest.raises(ValueError, match="unreachable"):
        ROBOT.jacobian([-0.3, -0.3, 0.0])
    with pytest.raises(ValueError, match="xd"):
        ROBOT.jacobian_dot(X, [1.0, 2.0])


def test_direct_kinematics_bad_input() -> None:
    q = ROBOT.inverse_kinematics(X)
    with pytest.raises(ValueError, match="drive angles q"):
        ROBOT.direct_kinematics(q[:3])
    with pytest.raises(ValueError, match="finite"):
        ROBOT.direct_kinematics([q[0], math.nan, q[2], q[3]])
    with pytest.raises(ValueError, match="x0"):
        ROBOT.direct_kinematics(q, x0=[0.0, 0.0])
    # an impossible set of angles: a result that says so, with no pose
    away = np.arctan2([a[1] for a in ROBOT.params.drive_axes], [a[0] for a in ROBOT.params.drive_axes])
    res = ROBOT.direct_kinematics(away)
    assert not res.converged and res.reason and np.all(np.isnan(res.x))
    res = ROBOT.direct_kinematics(away, x0=[0.0, 0.0, 0.0])
    assert not res.converged and res.reason
    # an encoder 0.1 rad off: Newton converges to a least-squares pose that does not explain q
    res = ROBOT.direct_kinematics(q + [0.1, 0.0, 0.0, 0.0], x0=X)
    assert not res.converged and "counts" in res.reason


def test_estimator_bad_input() -> None:
    with pytest.raises(ValueError, match="gain"):
        ROBOT.estimator(gain=1500.0, Ts=0.002)
    with pytest.raises(ValueError, match="unknown estimator method"):
        ROBOT.estimator("ekf")
    with pytest.raises(ValueError, match="unreachable"):
        ROBOT.estimator(x0=[0.5, 0.5, 0.0])
    est = ROBOT.estimator(x0=X)
    q = ROBOT.inverse_kinematics(X)
    with pytest.raises(ValueError, match="q1M_dot"):
        est.step(q, np.zeros(3))
    with pytest.raises(ValueError, match="q1M"):
        est.step(np.r_[q[:3], np.inf], np.zeros(4))
    with pytest.raises(DKFault):
        est.step(q, np.full(4, 1e4))
    np.testing.assert_allclose(est.x, X)      # the failed step left the state alone
