"""The per-cycle variants (row lists, unrolled, no Python-level calls) give bit for bit what the
general forms give: the same IEEE operations in the same order. Checked against the general
functions (the composition min_norm43 = j_v . mat3_v . inv3 . jtj, friction_scalar, round)."""

import math
import tomllib
from pathlib import Path

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rtcontrol.core.distribution import distribute, distribute_rows, preload_interval
from rtcontrol.core.dynamics import Dynamics, _solve_sym3
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics, round_half_even, unwrap_to
from rtcontrol.core.safety import leg_sin_from_jacobian, leg_sin_rows
from rtcontrol.core.smallmath import (
    inv3,
    j_v,
    jtj,
    jtj6,
    mat3_v,
    min_norm43,
    min_norm43_rows,
    null_jt,
    null_jt_rows,
    sigma_min_at_least43,
    sigma_min_at_least43_rows,
)

mats = arrays(np.float64, (4, 3), elements=st.floats(-5, 5))
vec3 = arrays(np.float64, (3,), elements=st.floats(-50, 50))
ROOT = Path(__file__).resolve().parents[1]
PARAMS = RobotParams.from_dict(tomllib.loads((ROOT / "configs/robot.toml").read_text()))
KIN = Kinematics(PARAMS)
DYN = Dynamics(PARAMS, KIN)


def outcome(f, *args):  # type: ignore[no-untyped-def]
    """f's value, or the type of what it raises (denormal rows overflow 1 / (l1 g) in both)."""
    try:
        return f(*args)
    except ArithmeticError as exc:
        return type(exc)


def bits(v: object) -> bytes:
    return np.asarray(v, dtype=np.float64).tobytes()


@settings(max_examples=300, deadline=None)
@given(mats, vec3, st.floats(0.0, 3.0))
def test_row_variants_equal_the_general_forms(J, F, t):
    rows = J.tolist()
    a00, a01, a02, a11, a12, a22 = jtj6(rows)
    assert bits(jtj(rows)) == bits([[a00, a01, a02], [a01, a11, a12], [a02, a12, a22]])
    assert sigma_min_at_least43_rows(rows, t) == sigma_min_at_least43(J, t)
    try:
        n = null_jt(J)
    except ZeroDivisionError:
        n = None
    if n is not None:
        assert bits(null_jt_rows(rows)) == bits(n)
    try:
        ref = j_v(rows, mat3_v(inv3(jtj(rows)), F.tolist()))   # the general composition
    except ZeroDivisionError:
        ref = None
    if ref is not None:
        assert bits(min_norm43_rows(rows, float(F[0]), float(F[1]), float(F[2]))) == bits(ref)
        assert bits(min_norm43(J, F)) == bits(ref)
    assert outcome(leg_sin_rows, rows, KIN.l1) == outcome(leg_sin_from_jacobian, J, KIN.l1)


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.12, 0.12), st.floats(-0.12, 0.12), st.floats(-0.4, 0.4), vec3, st.floats(-2.0, 2.0))
def test_distribution_rows_equals_distribute_on_the_workspace(x, y, psi, F, preload):
    try:
        J = KIN.jacobian(x, y, psi)
    except ValueError:
        return
    limit = PARAMS.drive.torque_limit
    d = distribute(np.array(J), tuple(F), preload, limit)
    r = distribute_rows(J, float(F[0]), float(F[1]), float(F[2]), preload, limit)
    assert bits(d.tau) == bits(r.tau) and d.preload == r.preload and d.scale == r.scale
    assert d.saturated == r.saturated
    # the torques are the distribution's: J1^T tau = scale F, inside the limits
    np.testing.assert_allclose(np.array(J).T @ np.array(r.tau), r.scale * F, atol=1e-6 * (1 + abs(F).max()))
    lo, hi = preload_interval(r.tau, r.null, limit * (1 + 1e-9))
    assert lo <= 0.0 <= hi


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.12, 0.12), st.floats(-0.12, 0.12), st.floats(-0.4, 0.4), vec3, vec3)
def test_accel_from_wrench_unrolled_equals_friction_scalar_form(x, y, psi, v, F):
    try:
        t = DYN.evaluate(x, y, psi, v[0] * 0.01, v[1] * 0.01, v[2] * 0.01, need_q=False)
    except ValueError:
        return
    tf = DYN.friction_scalar(t.qd)
    J = t.J1
    rhs = [F[j] - (J[0][j] * tf[0] + J[1][j] * tf[1] + J[2][j] * tf[2] + J[3][j] * tf[3]) - t.h[j]
           for j in range(3)]
    assert bits(DYN.accel_from_wrench(t, F.tolist())) == bits(_solve_sym3(t.M, [float(r) for r in rhs]))


@settings(max_examples=500, deadline=None)
@given(st.floats(allow_nan=False, allow_infinity=False) | st.integers(-10**6, 10**6).map(lambda k: k + 0.5))
@example(0.5)
@example(-0.5)
@example(2.5)
@example(-2.5)
@example(0.49999999999999994)
@example(-0.5000000000000001)
@example(2.0 ** 52 + 1)
def test_round_half_even_is_round(u):
    assert round_half_even(u) == round(u)


def test_round_half_even_raises_as_round_does():
    for bad in (math.nan, math.inf, -math.inf):
        try:
            round(bad)
        except (ValueError, OverflowError) as exc:
            expected = type(exc)
        try:
            round_half_even(bad)
        except (ValueError, OverflowError) as exc:
            assert type(exc) is expected
        else:
            raise AssertionError(f"no error for {bad}")


@settings(max_examples=300, deadline=None)
@given(st.floats(-50.0, 50.0), st.floats(-50.0, 50.0))
def test_unwrap_to_is_the_closest_turn(angle, ref):
    out = unwrap_to(angle, ref)
    assert out == angle + 2.0 * math.pi * round((ref - angle) / (2.0 * math.pi))
    assert abs(out - ref) <= math.pi + 1e-9
