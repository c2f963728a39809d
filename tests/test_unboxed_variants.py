"""The tick's fused and short-cut variants give bit for bit what their general forms give (same
IEEE operations in the same order; a libm call skipped only where its result is known exactly),
and raise what those raise. Each is checked against the general composition it replaces."""

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rtcontrol.core.direct_kinematics import normal_inverse6, normal_inverse_rows
from rtcontrol.core.dynamics import TANH_ONE, Dynamics
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.safety import hypot_above, leg_sin_rows, legs_clear12, legs_clear_rows
from rtcontrol.core.smallmath import null_jt4_12, null_jt_rows, pinv_apply2_rows, pinv_apply2_sym12

ROOT = Path(__file__).resolve().parents[1]
PARAMS = RobotParams.from_dict(tomllib.loads((ROOT / "configs/robot.toml").read_text()))
KIN = Kinematics(PARAMS)
DYN = Dynamics(PARAMS, KIN)
DYN_NO_FRICTION = Dynamics(PARAMS, KIN, friction=False)

vec3 = arrays(np.float64, (3,), elements=st.floats(-50, 50))
# poses inside and beyond the workspace (the latter reach Unreachable in both forms)
poses = st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-3.2, 3.2))
# rates from rest (tanh's smooth part) to fast (|qd| / v_s far beyond 22: tanh exactly +-1)
rates = st.tuples(*[st.floats(-3.0, 3.0) | st.floats(-1e-3, 1e-3) for _ in range(3)])


def _j12(rows):  # type: ignore[no-untyped-def]
    return tuple(float(v) for r in rows for v in r)


def outcome(f, *args):  # type: ignore[no-untyped-def]
    """f's value as bytes, or the type of what it raises."""
    try:
        return np.asarray(f(*args), dtype=np.float64).tobytes()
    except (ArithmeticError, ValueError) as exc:
        return type(exc)


@settings(max_examples=400, deadline=None)
@given(poses, rates, vec3, st.booleans())
@example((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), np.zeros(3), True)
@example((0.0, 0.0, 0.0), (-0.0, 0.0, -0.0), np.array([-0.0, 0.0, -0.0]), True)
@example((0.01, -0.02, 0.1), (0.3, -0.2, 1.0), np.array([5.0, -3.0, 0.1]), True)
def test_accel_at_is_accel_from_wrench_of_evaluate(X, V, F, friction):
    dyn = DYN if friction else DYN_NO_FRICTION

    def general(*a):  # type: ignore[no-untyped-def]
        t = dyn.evaluate(a[0], a[1], a[2], a[3], a[4], a[5], need_q=False)
        return dyn.accel_from_wrench(t, [a[6], a[7], a[8]])

    args = (*X, *V, float(F[0]), float(F[1]), float(F[2]))
    assert outcome(dyn.accel_at, *args) == outcome(general, *args)


def test_accel_at_raises_where_the_mass_matrix_is_not_positive_definite():
    # a platform of negative mass: Mx is not positive definite at home; both forms refuse it
    ine = dataclasses.replace(PARAMS.inertia, platform_mass=-1e3, platform_inertia=-1e3)
    dyn = Dynamics(dataclasses.replace(PARAMS, inertia=ine))
    args = (0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0)
    t = dyn.evaluate(*args[:6], need_q=False)
    assert outcome(dyn.accel_at, *args) is ZeroDivisionError
    assert outcome(dyn.accel_from_wrench, t, list(args[6:])) is ZeroDivisionError


@settings(max_examples=300, deadline=None)
@given(poses, rates)
def test_accel_at_in_a_stretch_of_motion_matches_finite_model(X, V):
    """Independent of the general form: at zero wrench and no friction, Mx a + C Xd = 0."""
    try:
        a = DYN_NO_FRICTION.accel_at(*X, *V, 0.0, 0.0, 0.0)
    except (ArithmeticError, ValueError):
        return
    t = DYN_NO_FRICTION.evaluate(*X, *V, need_q=False)
    M = np.array(t.M)
    resid = M @ np.array(a) + np.array(t.h)
    assert np.all(np.abs(resid) <= 1e-9 * (1.0 + np.abs(t.h).max() + np.abs(M).max() * np.abs(a).max()))
    assert all(math.isfinite(v) for v in a)


@settings(max_examples=1000, deadline=None)
@given(st.floats(TANH_ONE, 1e300) | st.floats(allow_nan=False).filter(lambda u: abs(u) > TANH_ONE))
@example(math.nextafter(TANH_ONE, math.inf))
@example(math.inf)
def test_tanh_beyond_the_short_cut_is_exactly_one(u):
    assert math.tanh(u) == math.copysign(1.0, u)
    assert math.tanh(-u) == -math.copysign(1.0, u)


finite = st.floats(allow_nan=False, allow_infinity=False)
anyfloat = st.floats() | st.sampled_from([0.0, -0.0, 5e-324, 1e-160, 1e160, math.inf, math.nan])


def _near(v: float):  # type: ignore[no-untyped-def]
    """Thresholds at v and a few ulps either side (where the short cut must give way)."""
    out = [v]
    for direction in (math.inf, -math.inf):
        w = v
        for _ in range(3):
            w = math.nextafter(w, direction)
            out.append(w)
    return out


@settings(max_examples=600, deadline=None)
@given(anyfloat, anyfloat, anyfloat | st.floats(1e-3, 10.0))
def test_hypot_above_is_the_comparison_of_math_hypot(a, b, limit):
    for lim in [limit, *(_near(math.hypot(a, b)) if math.isfinite(math.hypot(a, b)) else [])]:
        assert hypot_above(a, b, lim) == (math.hypot(a, b) > lim), (a, b, lim)


rows = arrays(np.float64, (4, 3),
              elements=st.floats(-1e3, 1e3) | st.sampled_from([0.0, 1e-170, 1e170, 5e-324]))


@settings(max_examples=600, deadline=None)
@given(rows, st.floats(0.0, 2.0) | st.sampled_from([0.0, -1.0, 1e-200, math.inf, math.nan]),
       st.sampled_from([list(KIN.l1), [1e-60, 0.1, 0.2, 1e60], [0.2] * 4]))
def test_legs_clear_rows_is_the_verdict_of_leg_sin_rows(J, t, l1):
    J1 = J.tolist()
    try:
        m = leg_sin_rows(J1, l1)
    except ArithmeticError as exc:
        try:
            legs_clear_rows(J1, l1, t)
        except ArithmeticError as exc2:
            assert type(exc2) is type(exc)
            return
        raise AssertionError("leg_sin_rows raised, legs_clear_rows did not") from exc
    thresholds = [t, *(_near(m) if math.isfinite(m) else [])]
    for th in thresholds:
        assert legs_clear_rows(J1, l1, th) == (not m < th), (J1, l1, th)


def test_legs_clear_rows_refuses_a_leg_count_mismatch():
    J1 = [[1.0, 0.0, 0.0]] * 3
    for f in (leg_sin_rows, lambda J, l: legs_clear_rows(J, l, 0.1)):
        try:
            f(J1, KIN.l1)
        except ValueError:
            continue
        raise AssertionError("no error")


mats = arrays(np.float64, (4, 3), elements=st.floats(-5, 5) | st.sampled_from([0.0, -0.0, 1e-160]))
vec4 = arrays(np.float64, (4,), elements=st.floats(-50, 50))


@settings(max_examples=400, deadline=None)
@given(mats, vec4, vec4, st.floats(0.0, 1.0))
@example(np.eye(4, 3), np.ones(4), -np.ones(4), 0.5)
def test_sym6_and_tuple_variants_equal_the_row_forms(J, v, w, min_sigma):
    rows = J.tolist()
    assert outcome(null_jt4_12, _j12(rows)) == outcome(null_jt_rows, rows)
    full = outcome(normal_inverse_rows, rows, min_sigma)
    six = outcome(normal_inverse6, rows, min_sigma)
    if isinstance(full, type) or isinstance(six, type):
        assert full == six
        return
    M6 = normal_inverse6(rows, min_sigma)
    M = normal_inverse_rows(rows, min_sigma)
    assert np.asarray(M).tobytes() == np.asarray(
        [[M6[0], M6[1], M6[2]], [M6[1], M6[3], M6[4]], [M6[2], M6[4], M6[5]]]).tobytes()
    a, b = pinv_apply2_rows(rows, M, v.tolist(), w.tolist())
    a6, b6 = pinv_apply2_sym12(_j12(rows), M6, v.tolist(), w.tolist())
    assert np.asarray([a, b]).tobytes() == np.asarray([a6, b6]).tobytes()


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-0.3, 0.3))
def test_null_jt4_12_spans_the_null_space_of_j1_transpose(x, y, psi):
    """Independent of the row form: J1^T n = 0, |n| = 1, n[0] >= 0 (numpy's SVD as the second method)."""
    J = KIN.jacobian(x, y, psi)
    n = np.array(null_jt4_12(_j12(J)))
    np.testing.assert_allclose(np.array(J).T @ n, 0.0, atol=1e-9 * np.abs(J).max())
    assert abs(np.linalg.norm(n) - 1.0) < 1e-12 and n[0] >= 0.0
    u = np.linalg.svd(np.array(J).T)[2][-1]
    np.testing.assert_allclose(abs(u @ n), 1.0, atol=1e-9)


def _sample_lists(tab, t):  # type: ignore[no-untyped-def]
    """RefTable.sample as it was written before sample9 (per-coordinate list comprehensions)."""
    X, Xd, Xdd = tab.X, tab.Xd, tab.Xdd
    if t <= 0.0:
        return [X[0], X[1], X[2]], [Xd[0], Xd[1], Xd[2]], [Xdd[0], Xdd[1], Xdd[2]]
    if t >= tab.duration:
        return list(tab.end), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    u = t / tab.Ts
    k = int(u)
    f = u - k
    if f > 1.0 - 1e-9:
        k, f = k + 1, 0.0
    if f < 1e-9 or k + 1 >= tab.n:
        i = 3 * min(k, tab.n - 1)
        return [X[i], X[i + 1], X[i + 2]], [Xd[i], Xd[i + 1], Xd[i + 2]], [Xdd[i], Xdd[i + 1], Xdd[i + 2]]
    i = 3 * k
    h = tab.Ts
    f2, f3 = f * f, f * f * f
    h00, h10, h01, h11 = 2 * f3 - 3 * f2 + 1, f3 - 2 * f2 + f, -2 * f3 + 3 * f2, f3 - f2
    Xo = [h00 * X[i + j] + h10 * h * Xd[i + j] + h01 * X[i + 3 + j] + h11 * h * Xd[i + 3 + j]
          for j in range(3)]
    V = [Xd[i + j] + f * (Xd[i + 3 + j] - Xd[i + j]) for j in range(3)]
    A = [Xdd[i + j] + f * (Xdd[i + 3 + j] - Xdd[i + j]) for j in range(3)]
    return Xo, V, A


@settings(max_examples=300, deadline=None)
@given(st.integers(2, 12), st.data())
def test_reference_sample9_is_the_list_form(n, data):
    from types import SimpleNamespace

    from rtcontrol.runtime.tick import RefTable

    Ts = 0.002
    tab_rows = arrays(np.float64, (n, 3), elements=st.floats(-2.0, 2.0))
    X, Xd, Xdd = (data.draw(tab_rows) for _ in range(3))
    traj = SimpleNamespace(Ts=Ts, X=X, Xd=Xd, Xdd=Xdd, duration=(n - 1) * Ts, start=X[0], end=X[-1])
    tab = RefTable(traj)
    ts = [data.draw(st.floats(-0.01, n * Ts + 0.01)), data.draw(st.integers(0, n - 1)) * Ts]
    for t in ts:
        ref = _sample_lists(tab, t)
        assert np.asarray(tab.sample9(t)).tobytes() == np.asarray(ref).reshape(-1).tobytes()
        assert np.asarray(tab.sample(t)).tobytes() == np.asarray(ref).tobytes()
    # on the grid: the table's own row (independent of the interpolation)
    k = data.draw(st.integers(0, n - 2))
    x = tab.sample9(k * Ts)
    assert list(x[:3]) == X[k].tolist() and list(x[3:6]) == Xd[k].tolist()


@settings(max_examples=300, deadline=None)
@given(poses, vec3, vec3, vec3, st.floats(-1.0, 1.0), st.sampled_from([0.05, 0.5, 5.0]), st.booleans())
def test_p_torques_lists_is_torques(X, dx, v, vr, preload, limit, with_null):
    """The tick's P call against the protocol's (update, then the distribution of its wrench),
    also where the wrench is scaled to fit the limit."""
    from types import SimpleNamespace

    from rtcontrol.core.control import PGains, ProportionalController

    try:
        J1 = KIN.jacobian(*X)
    except ValueError:
        return
    ctl = ProportionalController(PGains((8000.0, 8000.0, 33.0), (250.0, 250.0, 1.0)))
    x = list(X)
    ref_x = [x[j] + 1e-3 * float(dx[j]) for j in range(3)]
    xd, ref_xd = (v * 0.01).tolist(), (vr * 0.01).tolist()
    n = null_jt_rows(J1) if with_null else None
    ref = SimpleNamespace(x=ref_x, xd=ref_xd, xdd=[0.0, 0.0, 0.0])
    try:
        a = ctl.torques(x, xd, J1, n, [0.0] * 4, ref, preload, limit)   # type: ignore[arg-type]
    except ArithmeticError as exc:
        try:
            ctl.torques_lists(x, xd, J1, n, ref_x, ref_xd, preload, limit)
        except ArithmeticError as exc2:
            assert type(exc2) is type(exc)
            return
        raise
    b = ctl.torques_lists(x, xd, J1, n, ref_x, ref_xd, preload, limit)
    assert np.asarray([*a.tau, *a.wrench, a.preload, a.scale]).tobytes() == \
        np.asarray([*b.tau, *b.wrench, b.preload, b.scale]).tobytes()
    assert a.saturated == b.saturated


@settings(max_examples=400, deadline=None)
@given(mats, vec4, vec4, vec3, st.floats(0.0, 1.0), st.floats(-1.0, 1.0), st.sampled_from([0.05, 5.0]))
def test_j12_variants_equal_the_row_forms(J, v, w, F, t, preload, limit):
    from rtcontrol.core.direct_kinematics import normal_inverse6_12
    from rtcontrol.core.distribution import distribute12, distribute_rows
    from rtcontrol.core.smallmath import (
        jtj6,
        jtj6_12,
        min_norm43_12,
        min_norm43_rows,
        rows12,
        sigma_min_at_least43_12,
        sigma_min_at_least43_rows,
    )

    rows = J.tolist()
    j = _j12(rows)
    assert rows12(j) == rows
    assert np.asarray(jtj6_12(j)).tobytes() == np.asarray(jtj6(rows)).tobytes()
    assert sigma_min_at_least43_12(j, t) == sigma_min_at_least43_rows(rows, t)
    assert outcome(null_jt4_12, j) == outcome(null_jt_rows, rows)
    assert outcome(normal_inverse6_12, j, t) == outcome(normal_inverse6, rows, t)
    f = (float(F[0]), float(F[1]), float(F[2]))
    assert outcome(min_norm43_12, j, *f) == outcome(min_norm43_rows, rows, *f)
    M = (1.5, -0.25, 0.125, 2.0, 0.5, 3.0)
    Mrows = [[M[0], M[1], M[2]], [M[1], M[3], M[4]], [M[2], M[4], M[5]]]
    a = pinv_apply2_rows(rows, Mrows, v.tolist(), w.tolist())
    b = pinv_apply2_sym12(j, M, v.tolist(), w.tolist())
    assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    for null in (None, [0.5, -0.5, 0.5, -0.5]):
        d_rows = outcome(lambda n=null: distribute_rows(rows, *f, preload, limit, n).tau)
        d_12 = outcome(lambda n=null: distribute12(j, *f, preload, limit, n).tau)
        assert d_rows == d_12
    assert outcome(legs_clear12, j, KIN.l1, t) == outcome(legs_clear_rows, rows, KIN.l1, t)


@settings(max_examples=300, deadline=None)
@given(poses, arrays(np.float64, (4,), elements=st.floats(-20.0, 20.0)), st.booleans())
def test_ik_jacobian12_is_ik_jacobian_list(X, q_ref, with_ref):
    ref = q_ref.tolist() if with_ref else None

    def rows_form(*a):  # type: ignore[no-untyped-def]
        q, J = KIN.ik_jacobian_list(*a)
        return [*q, *(v for r in J for v in r)]

    def tuple_form(*a):  # type: ignore[no-untyped-def]
        q, J = KIN.ik_jacobian12(*a)
        return [*q, *J]

    assert outcome(tuple_form, *X, ref) == outcome(rows_form, *X, ref)


@settings(max_examples=100, deadline=None)
@given(st.floats(-0.08, 0.08), st.floats(-0.08, 0.08), st.floats(-0.3, 0.3),
       arrays(np.float64, (20, 4), elements=st.floats(-0.02, 0.02)))
def test_feedback_consistent_keeps_what_the_row_form_gave(x, y, psi, steps):
    """The estimator's per-step outputs against a step written on the row forms (the estimator
    as it was: _linearise with row lists, pinv_apply2_rows), over a stretch of samples."""
    from rtcontrol.core.direct_kinematics import DKFault, FeedbackConsistent
    from rtcontrol.core.smallmath import pinv_apply2_rows

    est = FeedbackConsistent(KIN, 100.0, 0.002, [x, y, psi])
    xr = [x, y, psi]
    q0 = KIN.ik(x, y, psi)
    qprev = None
    q = list(q0)
    for dq in steps:
        qm = [q[i] + float(dq[i]) for i in range(4)]
        qdot = [(qm[i] - q[i]) / 0.002 for i in range(4)]
        qp = qprev if qprev is not None else [qm[i] - qdot[i] * 0.002 for i in range(4)]
        try:
            qq, J = KIN.ik_jacobian_list(xr[0], xr[1], xr[2], qp)
            M = normal_inverse_rows(J, est.min_sigma)
            e = [qp[i] - qq[i] for i in range(4)]
            xd, c = pinv_apply2_rows(J, M, qdot, [100.0 * e[i] for i in range(4)])
            ref = [xr[j] + (xd[j] + c[j]) * 0.002 for j in range(3)]
        except (ValueError, ArithmeticError):
            ref = None
        try:
            out = est.step(qm, qdot)
        except DKFault:
            assert ref is None or not KIN.params.limits.in_workspace(*ref)
            return
        assert ref is not None
        assert np.asarray(out).tobytes() == np.asarray(ref).tobytes()
        assert np.asarray(est.xd).tobytes() == np.asarray(xd).tobytes()
        assert np.asarray(est.residual).tobytes() == np.asarray(e).tobytes()
        n = null_jt_rows(J)
        per_rad = 1.0 / KIN.params.drive.rad_per_count
        counts = (n[0] * e[0] + n[1] * e[1] + n[2] * e[2] + n[3] * e[3]) * per_rad
        assert est.residual_n == counts
        lin = est.at_estimate()
        assert lin is not None
        q_at, J_at = KIN.ik_jacobian_list(out[0], out[1], out[2], qm)
        assert lin == (q_at, J_at)
        xr, qprev, q = out, qm, qm
