"""Trajectory planning: the time law (eqs. 5-15), segment geometry, continuity, sampling, errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from rtcontrol.core.trajectory import (
    ArcPath,
    AxisLaw,
    LinePath,
    SpiralPath,
    SplinePath,
    plan_point_to_point,
    trajectory_from_dict,
)
from rtcontrol.core.validate import ConfigError
from rtcontrol.trajectory_file import load_trajectory

ROOT = Path(__file__).resolve().parents[1]
TRAJ_DIR = ROOT / "configs" / "trajectories"
FILES = sorted(TRAJ_DIR.glob("*.toml"))
TS = 0.002


def plan(segments, start=(0.0, 0.0, 0.0), Ts=TS, **top):
    return trajectory_from_dict({"start": list(start), "segments": segments, **top}, "test", Ts)


# ---------------------------------------------------------------------------------------------
# the time law of one axis
# ---------------------------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(T=st.floats(0.01, 10.0), D=st.floats(-1.0, 1.0), vi=st.floats(-1.0, 1.0), vf=st.floats(-1.0, 1.0))
def test_axis_law_boundary_conditions_10_and_14(T, D, vi, vf):
    law = AxisLaw.solve(T, D, vi, vf)
    p, v, a = law.eval(np.array([0.0, T]))
    scale = 1.0 + abs(D) + abs(vi) * T + abs(vf) * T
    assert p[0] == 0.0 and v[0] == pytest.approx(vi, abs=1e-15) and a[0] == 0.0
    assert p[1] == pytest.approx(D, abs=1e-12 * scale)
    assert v[1] == pytest.approx(vf, abs=1e-12 * scale / T)
    assert a[1] == pytest.approx(0.0, abs=1e-11 * scale / T ** 2)


@settings(max_examples=100, deadline=None)
@given(D=st.floats(0.01, 1.0), vi=st.floats(0.0, 1.0), vf=st.floats(0.0, 1.0))
def test_axis_law_reduces_to_the_paper_law_at_eq6_time(D, vi, vf):
    assume(vi + vf > 0.05)
    T = 2.0 * D / (vi + vf)                     # eq. (6)
    law = AxisLaw.solve(T, D, vi, vf)
    assert law.is_paper_law
    # eqs. (7)-(9) with a0 = 0, a1 = 6 dv / T^2, a2 = -6 dv / T^3 (the closed form)
    dv = vf - vi
    a1, a2 = 6.0 * dv / T ** 2, -6.0 * dv / T ** 3
    t = np.linspace(0.0, T, 41)
    p, v, a = law.eval(t)
    np.testing.assert_allclose(a, a1 * t + a2 * t ** 2, atol=1e-12 * (1 + abs(a1) * T))
    np.testing.assert_allclose(v, vi + a1 * t ** 2 / 2 + a2 * t ** 3 / 3, atol=1e-12)
    np.testing.assert_allclose(p, vi * t + a1 * t ** 3 / 6 + a2 * t ** 4 / 12, atol=1e-12)


def test_rest_to_rest_is_the_quintic():
    T, D = 1.7, 0.3
    law = AxisLaw.solve(T, D, 0.0, 0.0)
    tau = np.linspace(0, 1, 11)
    p, v, _ = law.eval(tau * T)
    np.testing.assert_allclose(p, D * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5), atol=1e-14)
    assert np.max(law.eval(np.linspace(0, T, 2001))[1]) == pytest.approx(15 / 8 * D / T, rel=1e-6)


@settings(max_examples=100, deadline=None)
@given(T=st.floats(0.05, 5.0), D=st.floats(-1.0, 1.0), vi=st.floats(-1.0, 1.0), vf=st.floats(-1.0, 1.0))
def test_axis_law_derivatives_and_min_rate(T, D, vi, vf):
    law = AxisLaw.solve(T, D, vi, vf)
    t = np.linspace(0.05 * T, 0.95 * T, 9)
    h = 1e-6 * T
    p1, v1, _ = law.eval(t + h)
    p0, v0, _ = law.eval(t - h)
    _, v, a = law.eval(t)
    scale = 1 + abs(D) / T + abs(vi) + abs(vf)
    np.testing.assert_allclose((p1 - p0) / (2 * h), v, atol=1e-6 * scale)
    np.testing.assert_allclose((v1 - v0) / (2 * h), a, atol=1e-5 * scale / T)
    dense = law.eval(np.linspace(0.0, T, 20001))[1]
    assert law.min_rate() == pytest.approx(float(np.min(dense)), abs=1e-6 * scale)
    for tk in (0.0, 0.3 * T, T):
        assert law.eval_scalar(tk) == pytest.approx(tuple(x[0] for x in law.eval(np.array([tk]))), abs=1e-12)


# ---------------------------------------------------------------------------------------------
# geometry against closed forms
# ---------------------------------------------------------------------------------------------
def polyline_length(P):
    return float(np.sum(np.hypot(*np.diff(P, axis=0).T)))


def test_arc_length_closed_form_and_unit_speed():
    arc = ArcPath((0.01, -0.02), 0.07, 0.3, -2.5)
    assert arc.length == pytest.approx(0.07 * 2.5, rel=1e-15)
    P = arc.eval(np.linspace(0, arc.length, 20001))[0]
    assert polyline_length(P) == pytest.approx(0.07 * 2.5, rel=1e-7)
    # start and end points from the angles
    np.testing.assert_allclose(P[0], (0.01 + 0.07 * math.cos(0.3), -0.02 + 0.07 * math.sin(0.3)), atol=1e-15)
    np.testing.assert_allclose(P[-1], (0.01 + 0.07 * math.cos(-2.2), -0.02 + 0.07 * math.sin(-2.2)),
                               atol=1e-14)


@pytest.mark.parametrize("r0,r1,sweep", [(0.0, 0.08, 4 * math.pi), (0.02, 0.09, -3.0), (0.1, 0.01, 7.0)])
def test_archimedean_spiral_length_closed_form(r0, r1, sweep):
    sp = SpiralPath((0.0, 0.0), r0, r1, 0.4, sweep, "linear")
    k = (r1 - r0) / abs(sweep)                       # r = r0 + k phi
    F = lambda r: r * math.sqrt(r * r + k * k) + k * k * math.asinh(r / abs(k))  # noqa: E731
    closed = abs((F(r1) - F(r0)) / (2 * k))
    assert sp.length == pytest.approx(closed, rel=1e-12)


@pytest.mark.parametrize("law", ["linear", "ease_out", "ease_in"])
def test_curve_arc_length_parametrisation(law):
    r0 = 0.02 if law == "ease_in" else 0.0
    sp = SpiralPath((0.01, 0.0), r0, 0.08, 0.0, 4 * math.pi, law)
    s = np.linspace(0.0, sp.length, 40001)
    P, T, K = sp.eval(s)
    # |dP/ds| = 1 and T = dP/ds
    ds = s[1] - s[0]
    tol = (float(np.max(np.hypot(*K.T))) * ds) ** 2      # chord vs tangent: second order in kappa ds
    dP = np.diff(P, axis=0) / np.diff(s)[:, None]
    np.testing.assert_allclose(np.hypot(*dP.T), 1.0, atol=tol)
    mid = 0.5 * (T[1:] + T[:-1])
    np.testing.assert_allclose(dP, mid, atol=tol)
    # K = dT/ds
    dT = np.diff(T, axis=0) / np.diff(s)[:, None]
    np.testing.assert_allclose(dT, 0.5 * (K[1:] + K[:-1]), atol=1e-4 * np.max(np.abs(K)))
    # chords fall short by ~kappa^2 ds^2 / 24
    assert polyline_length(P) == pytest.approx(sp.length, rel=1e-7)
    # the end point lies on the end radius at the end angle
    np.testing.assert_allclose(P[-1], (0.01 + 0.08, 0.0), atol=1e-13)
    # scalar path agrees with the vectorised one
    for si in (0.0, 0.123 * sp.length, sp.length):
        got = sp.eval_scalar(si)
        p, t, kk = (a[0] for a in sp.eval(np.array([si])))
        np.testing.assert_allclose(got, (*p, *t, *kk), atol=1e-10)


def test_ease_out_spiral_joins_its_circle_tangentially_with_equal_curvature():
    sp = SpiralPath((0.0, 0.0), 0.0, 0.08, 0.0, 4 * math.pi, "ease_out")
    arc = ArcPath((0.0, 0.0), 0.08, 0.0, math.pi)
    np.testing.assert_allclose(sp.tangent_at(sp.length), arc.tangent_at(0.0), atol=1e-12)
    np.testing.assert_allclose(sp.curvature_at(sp.length), arc.curvature_at(0.0), atol=1e-9)


def test_spline_passes_through_points_and_respects_tangents():
    pts = np.array([[0.0, 0.0], [0.03, 0.02], [0.05, -0.01], [0.08, 0.0]])
    t0 = np.array([1.0, 0.0])
    t1 = np.array([math.cos(0.5), math.sin(0.5)])
    sp = SplinePath(pts, t0, t1)
    s = np.linspace(0, sp.length, 30001)
    P, T, _ = sp.eval(s)
    for p in pts:
        assert np.min(np.hypot(*(P - p).T)) < 1e-5
    np.testing.assert_allclose(T[0], t0, atol=1e-12)
    np.testing.assert_allclose(T[-1], t1, atol=1e-12)
    assert polyline_length(P) == pytest.approx(sp.length, rel=1e-8)


@pytest.mark.parametrize("clamped", [True, False])
def test_spline_matches_scipy(clamped):
    from scipy.interpolate import CubicSpline

    pts = np.array([[0.0, 0.0], [0.03, 0.02], [0.05, -0.01], [0.06, 0.03], [0.08, 0.0]])
    t0 = np.array([0.6, 0.8]) if clamped else None
    t1 = np.array([1.0, 0.0]) if clamped else None
    sp = SplinePath(pts, t0, t1)
    u = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    bc = ((1, t0), (1, t1)) if clamped else "natural"
    ref = CubicSpline(u, pts, axis=0, bc_type=bc)
    uu = np.linspace(0.0, u[-1], 777)
    np.testing.assert_allclose(sp._p(uu), ref(uu), atol=1e-14)
    np.testing.assert_allclose(sp._dp(uu), ref(uu, 1), atol=1e-12)
    np.testing.assert_allclose(sp._ddp(uu), ref(uu, 2), atol=1e-9)


def test_line_length():
    ln = LinePath((0.0, 0.0), (0.03, 0.04))
    assert ln.length == pytest.approx(0.05)


# ---------------------------------------------------------------------------------------------
# whole trajectories: boundaries, continuity, sampling
# ---------------------------------------------------------------------------------------------
def check_segment_boundaries(traj):
    """Conditions (10) and (14) for every segment, and continuity across joins."""
    for seg in traj.segments:
        T = seg.duration
        assert seg.n * traj.Ts == pytest.approx(T, abs=1e-12)          # whole samples (eq. 15)
        if seg.s_law is not None:
            p, v, a = seg.s_law.eval(np.array([0.0, T]))
            assert p[0] == 0.0 and p[1] == pytest.approx(seg.length, abs=1e-12)
            assert v[0] == pytest.approx(seg.v_start, abs=1e-12)
            assert v[1] == pytest.approx(seg.v_end, abs=1e-12)
            assert abs(a[0]) < 1e-12 and abs(a[1]) < 1e-9
        if seg.psi_law is not None:
            p, w, a = seg.psi_law.eval(np.array([0.0, T]))
            assert seg.psi0 + p[1] == pytest.approx(seg.psi1, abs=1e-12)
            assert w[0] == pytest.approx(seg.w_start, abs=1e-12)
            assert w[1] == pytest.approx(seg.w_end, abs=1e-12)
            assert abs(a[0]) < 1e-12 and abs(a[1]) < 1e-9
        X0, _, _ = seg.eval([0.0])
        X1, _, _ = seg.eval([T])
        np.testing.assert_allclose(X1[0, :2], seg.path.p1, atol=1e-12)
        assert X1[0, 2] == pytest.approx(seg.psi1, abs=1e-12)
    for a, b in zip(traj.segments[:-1], traj.segments[1:], strict=True):
        Xa, Xda, Xdda = a.eval([a.duration])
        Xb, Xdb, Xddb = b.eval([0.0])
        np.testing.assert_allclose(Xa, Xb, atol=1e-12)
        np.testing.assert_allclose(Xda, Xdb, atol=1e-9)
        # only the centripetal part may jump (curvature change at speed), and it is reported
        j = next(j for j in traj.joins if j.before == a.index)
        assert float(np.hypot(*(Xddb[0, :2] - Xdda[0, :2]))) == pytest.approx(j.accel_jump, abs=1e-9)
        assert Xddb[0, 2] == pytest.approx(Xdda[0, 2], abs=1e-9)


def check_sampling(traj):
    Ts = traj.Ts
    n = traj.n_samples
    np.testing.assert_allclose(traj.t, np.arange(n) * Ts, atol=1e-12)
    assert traj.duration == pytest.approx(sum(s.duration for s in traj.segments), abs=1e-9)
    np.testing.assert_allclose(traj.X[0], traj.start, atol=1e-15)
    np.testing.assert_allclose(traj.Xd[[0, -1]], 0.0, atol=1e-12)
    # sampled velocities = numerical derivatives of the sampled positions (central, O(Ts^2) jerk)
    cd = (traj.X[2:] - traj.X[:-2]) / (2 * Ts)
    jerk_bound = float(np.max(np.abs(np.diff(traj.Xdd, axis=0)))) / Ts
    np.testing.assert_allclose(cd, traj.Xd[1:-1], atol=jerk_bound * Ts * Ts + 1e-9)
    # and accelerations = derivatives of velocities away from the acceleration steps at joins
    ca = (traj.Xd[2:] - traj.Xd[:-2]) / (2 * Ts)
    near_join = np.zeros(n - 2, dtype=bool)
    for j in traj.joins:
        k = int(round(j.time / Ts))
        near_join[max(0, k - 2):k + 1] = True
    err = np.abs(ca - traj.Xdd[1:-1])[~near_join]
    # central-difference error Ts^2/6 |d4X/dt4|; Ts^2 |d4X/dt4| ~ second difference of Xdd
    # (a jerk step at a spline knot makes it ~Ts |dJ| / 4, while the second difference next to it is ~Ts |dJ|)
    d2 = np.abs(traj.Xdd[2:] - 2 * traj.Xdd[1:-1] + traj.Xdd[:-2])
    d2 = np.maximum(d2, np.maximum(np.roll(d2, 1, axis=0), np.roll(d2, -1, axis=0)))[~near_join]
    assert float(np.max(err - 0.5 * d2)) < 1e-9
    # sample(t) is the time law: precise derivatives off the grid
    h = 1e-6
    joins = np.array([j.time for j in traj.joins])
    for t in np.linspace(0.0011, traj.duration - 0.0011, 37):
        Xp, Xdp, _ = traj.sample(t + h)
        Xm, Xdm, _ = traj.sample(t - h)
        _, Xd, Xdd = traj.sample(t)
        np.testing.assert_allclose((Xp - Xm) / (2 * h), Xd, atol=1e-6)
        if not len(joins) or np.min(np.abs(joins - t)) > 2 * h:
            np.testing.assert_allclose((Xdp - Xdm) / (2 * h), Xdd, atol=1e-4)
    # and agrees with the samples on the grid
    for k in range(0, n, max(1, n // 50)):
        X, Xd, Xdd = traj.sample(traj.t[k])
        np.testing.assert_allclose(X, traj.X[k], atol=1e-12)
        np.testing.assert_allclose(Xd, traj.Xd[k], atol=1e-10)


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
@pytest.mark.parametrize("Ts", [0.002, 0.02])
def test_shipped_trajectories(path, Ts):
    traj = load_trajectory(path, Ts)
    assert traj.duration > 0 and traj.segments
    check_segment_boundaries(traj)
    check_sampling(traj)
    # eq. (6) time rounded up to whole samples
    for seg in traj.segments:
        if seg.t_eq6 is not None:
            assert seg.t_eq6 - 1e-9 <= seg.duration


def test_paper_trajectory_shape():
    traj = load_trajectory(TRAJ_DIR / "paper_spiral_arc.toml", TS)
    np.testing.assert_allclose(traj.start, (0.0, 0.0, 0.0))
    assert [s.kind for s in traj.segments] == ["spiral", "arc"]
    assert np.max(np.abs(traj.X[:, :2])) <= 0.09               # inside x, y in [-0.1, 0.1] with margin
    assert np.max(np.abs(traj.X[:, 2])) <= 0.15
    assert 2.0 < traj.duration < 10.0
    # spiral joins the arc tangentially and with equal curvature: no acceleration step
    assert traj.joins[0].accel_jump < 1e-6
    # psi: one slow swing up and back
    k_top = int(np.argmax(traj.X[:, 2]))
    assert traj.X[k_top, 2] == pytest.approx(0.1, abs=1e-9)
    assert np.all(np.diff(traj.X[:k_top + 1, 2]) >= -1e-12) and np.all(np.diff(traj.X[k_top:, 2]) <= 1e-12)


def test_rounding_and_the_other_axis():
    # eq. (6): t1 = 2 * 0.15 / (0 + 0.3) = 1 s, a whole number of samples: the paper's law exactly;
    # the rotation (rest to rest) takes the translation's time
    traj = plan([
        {"type": "line", "to": [0.1, 0.0], "psi": 0.05, "v_end": 0.3},
        {"type": "line", "to": [0.1 + 0.1, 0.0], "psi": 0.0},
    ], start=(-0.05, 0.0, 0.0), Ts=TS)
    seg = traj.segments[0]
    assert seg.t_eq6 == pytest.approx(2 * 0.15 / 0.3)
    assert seg.n == math.ceil(seg.t_eq6 / TS - 1e-9)
    assert seg.s_law.is_paper_law and seg.duration == pytest.approx(1.0)
    assert seg.psi_law.T == seg.duration
    check_segment_boundaries(traj)
    # a case where the rounding is really needed: t1 = 2*0.1001/0.3 = 0.66733 s
    traj2 = plan([{"type": "line", "to": [0.1001, 0.0], "v_end": 0.3},
                  {"type": "line", "to": [0.2, 0.0]}], Ts=TS)
    s2 = traj2.segments[0]
    assert s2.duration > s2.t_eq6 and s2.duration - s2.t_eq6 < TS
    assert not s2.s_law.is_paper_law and abs(s2.s_law.C) < 1e-3
    check_segment_boundaries(traj2)


def test_rotation_time_dominates():
    # rotation: t2 = 2 * 0.2 / (0 + 0.1) = 4 s; translation alone would need 2*0.05/0.1 = 1 s but
    # ends at speed 0.1 -> stretched to 4 s the path speed would reverse: refused
    with pytest.raises(ConfigError, match=r"segment 1 \(line\) starting at t = 0\.000 s.*backwards"):
        plan([{"type": "line", "to": [0.05, 0.0], "psi": 0.2, "v_end": 0.1, "w_end": 0.1},
              {"type": "line", "to": [0.1, 0.0], "psi": 0.0}], Ts=TS)
    # with a rest-to-rest translation the rotation's eq. (6) time simply sets the duration
    traj = plan([{"type": "line", "to": [0.05, 0.0], "psi": 0.2, "w_end": 0.1},
                 {"type": "rotate", "psi": 0.25}], Ts=TS)
    assert traj.segments[0].duration == pytest.approx(4.0)
    check_segment_boundaries(traj)
    check_sampling(traj)


def test_rest_to_rest_needs_a_duration_or_limit():
    with pytest.raises(ConfigError, match=r"segment 1 \(line\) starting at t = 0\.000 s.*duration"):
        plan([{"type": "line", "to": [0.05, 0.0]}])
    traj = plan([{"type": "line", "to": [0.05, 0.0]}], v_max=0.1)
    T = traj.duration
    assert T >= 15 / 8 * 0.05 / 0.1 and T - 15 / 8 * 0.05 / 0.1 < TS
    assert np.max(np.hypot(traj.Xd[:, 0], traj.Xd[:, 1])) <= 0.1 + 1e-12
    traj = plan([{"type": "line", "to": [0.05, 0.0], "duration": 2.0}])
    assert traj.duration == pytest.approx(2.0)


def test_point_to_point():
    a, b = (0.01, -0.02, 0.05), (-0.06, 0.04, -0.1)
    traj = plan_point_to_point(a, b, TS, v_max=0.2, w_max=0.5)
    np.testing.assert_allclose(traj.X[0], a, atol=1e-15)
    np.testing.assert_allclose(traj.X[-1], b, atol=1e-12)
    np.testing.assert_allclose(traj.Xd[[0, -1]], 0.0, atol=1e-12)
    assert np.max(np.hypot(traj.Xd[:, 0], traj.Xd[:, 1])) <= 0.2 + 1e-12
    assert np.max(np.abs(traj.Xd[:, 2])) <= 0.5 + 1e-12
    d = math.hypot(b[0] - a[0], b[1] - a[1])
    T_need = max(15 / 8 * d / 0.2, 15 / 8 * 0.15 / 0.5)
    assert T_need <= traj.duration < T_need + TS
    check_sampling(traj)
    # pure rotation and no motion at all
    rot = plan_point_to_point(a, (a[0], a[1], 0.1), TS, 0.2, 0.5)
    assert rot.segments[0].kind == "rotate" and rot.end[2] == pytest.approx(0.1)
    hold = plan_point_to_point(a, a, TS, 0.2, 0.5)
    assert hold.duration == 0.0 and hold.n_samples == 1
    X, Xd, _ = hold.sample(1.0)
    np.testing.assert_allclose(X, a)
    np.testing.assert_allclose(Xd, 0.0)


pose = st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-0.2, 0.2))


@settings(max_examples=60, deadline=None)
@given(a=pose, b=pose, v_max=st.floats(0.01, 0.5), w_max=st.floats(0.05, 2.0),
       Ts=st.sampled_from([0.001, 0.002, 0.02]))
def test_point_to_point_limits_and_ends(a, b, v_max, w_max, Ts):
    traj = plan_point_to_point(a, b, Ts, v_max, w_max)
    np.testing.assert_allclose(traj.X[0], a, atol=1e-15)
    np.testing.assert_allclose(traj.X[-1], b, atol=1e-9)
    np.testing.assert_allclose(traj.Xd[-1], 0.0, atol=1e-12)
    if traj.segments:
        # the peaks lie between samples: evaluate the law densely
        X, Xd, _ = traj.segments[0].eval(np.linspace(0.0, traj.duration, 4001))
        assert np.max(np.hypot(Xd[:, 0], Xd[:, 1])) <= v_max * (1 + 1e-9)
        assert np.max(np.abs(Xd[:, 2])) <= w_max * (1 + 1e-9)
        # straight: every point on the segment a-b
        d = np.array(b[:2]) - np.array(a[:2])
        if np.hypot(*d) > 1e-9:
            cross = (X[:, 0] - a[0]) * d[1] - (X[:, 1] - a[1]) * d[0]
            assert np.max(np.abs(cross)) < 1e-12


def test_hold_before_and_after_and_window():
    traj = load_trajectory(TRAJ_DIR / "line_arc.toml", TS)
    X, Xd, Xdd = traj.sample(traj.duration + 5.0)
    np.testing.assert_allclose(X, traj.X[-1])
    assert not Xd.any() and not Xdd.any()
    X, Xd, _ = traj.sample(-1.0)
    np.testing.assert_allclose(X, traj.start)
    assert not Xd.any()
    n = traj.n_samples
    Xw, Xdw, _ = traj.window(n - 3, 10)
    np.testing.assert_allclose(Xw[:3], traj.X[n - 3:])
    np.testing.assert_allclose(Xw[3:], np.tile(traj.X[-1], (7, 1)))
    assert not Xdw[3:].any()
    pairs = traj.pairs()
    assert pairs.shape == (n, 10)
    np.testing.assert_allclose(pairs[:, 1:4], traj.X)


# random chains of tangent arcs and splines: the boundary conditions always hold
@st.composite
def chains(draw):
    segs = []
    n = draw(st.integers(1, 4))
    for i in range(n):
        common = {"psi": draw(st.floats(-0.1, 0.1)),
                  "v_end": 0.0 if i == n - 1 else draw(st.floats(0.0, 0.2))}
        if i == 0 or draw(st.booleans()):
            seg = {"type": "arc", "radius": draw(st.floats(0.02, 0.08)),
                   "sweep_deg": draw(st.sampled_from([-1, 1])) * draw(st.floats(20.0, 200.0))}
            if i == 0:
                seg["start_heading_deg"] = 0.0
        else:
            seg = {"type": "spline", "points": [[draw(st.floats(-0.05, 0.05)), draw(st.floats(-0.05, 0.05))]]}
        segs.append({**seg, **common})
    return segs


@settings(max_examples=40, deadline=None)
@given(segs=chains(), Ts=st.sampled_from([0.002, 0.005, 0.02]))
def test_random_chains_keep_the_boundary_conditions(segs, Ts):
    try:
        traj = plan(segs, Ts=Ts, v_max=0.2, w_max=0.5)
    except ConfigError as exc:
        # refusals must name a segment (backwards motion, repeated point, cusp)
        assert "segment" in str(exc)
        return
    check_segment_boundaries(traj)
    for a in traj.segments:
        if a.s_law is not None:
            assert a.s_law.min_rate() >= -1e-9


# ---------------------------------------------------------------------------------------------
# refusals name the segment, the key and (where it applies) the time
# ---------------------------------------------------------------------------------------------
def test_zero_length_zero_rotation_refused():
    with pytest.raises(ConfigError, match=r"segments\[1\].*segment 2 \(line\) starting at t = 1\.000 s "
                                          r"has zero length and zero rotation"):
        plan([{"type": "line", "to": [0.05, 0.0], "duration": 1.0}, {"type": "line", "to": [0.05, 0.0]}])
    with pytest.raises(ConfigError,
                       match=r"segment 1 \(rotate\) starting at t = 0\.000 s has zero length and zero rot"):
        plan([{"type": "rotate", "psi": 0.0}])


def test_corner_at_speed_refused_with_time():
    with pytest.raises(ConfigError,
                       match=r"segment 2 \(line\) starts with a corner of 90\.000 deg .* t = 1\.0000 s"):
        plan([{"type": "line", "to": [0.05, 0.0], "v_end": 0.1}, {"type": "line", "to": [0.05, 0.05]}])
    # the same corner at rest is fine
    traj = plan([{"type": "line", "to": [0.05, 0.0], "duration": 1.0},
                 {"type": "line", "to": [0.05, 0.05], "duration": 1.0}])
    assert traj.joins[0].kink == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("segments,match", [
    ([{"type": "circle"}], r"segments\[0\]\.type: must be one of"),
    ([{"type": "line"}], r"segments\[0\]\.to: missing required key"),
    ([{"type": "line", "to": [0.1, "a"], "duration": 1}], r"segments\[0\]\.to\[1\]: expected a number"),
    ([{"type": "line", "to": [0.1, 0.0], "speed": 1}],
     r"segments\[0\]\.speed: segment 1 \(line\): unknown key"),
    ([{"type": "line", "to": [0.1, 0.0], "v_end": -0.1}], r"segments\[0\]\.v_end: must be >= 0"),
    ([{"type": "line", "to": [0.1, 0.0], "v_end": 0.1}],
     r"segment 1 \(line\): the trajectory must end at rest"),
    ([{"type": "arc", "sweep_deg": 90, "radius": 0.05}],
     r"segments\[0\]\.radius: segment 1 \(arc\): a tangent arc"),
    ([{"type": "arc", "sweep_deg": 0, "centre": [0.1, 0]}],
     r"segments\[0\]\.sweep_deg: segment 1 \(arc\): must not be 0"),
    ([{"type": "spiral", "centre": [0, 0], "sweep_deg": 90, "radius_end": 0.05}],
     r"segments\[0\]\.start_angle_deg: segment 1 \(spiral\)"),
    ([{"type": "spiral", "centre": [0, 0], "sweep_deg": 90, "radius_end": 0.05, "start_angle_deg": 0,
       "radius_law": "ease_in"}], r"segments\[0\]\.radius_law: segment 1 \(spiral\): .* cusp"),
    ([{"type": "spline", "points": [[0, 0]]}], r"segments\[0\]\.points\[0\]: segment 1 \(spline\): repeats"),
    ([{"type": "rotate", "psi": 0.1, "v_end": 0.1}],
     r"segment 1 \(rotate\) starting at t = 0\.000 s has zero length"),
    ([{"type": "rotate", "psi": 0.1, "w_end": -0.1}, {"type": "rotate", "psi": 0.2}],
     r"segment 1 \(rotate\) starting at t = 0\.000 s: eq\. \(6\) gives a non-positive time"),
])
def test_invalid_segments(segments, match):
    with pytest.raises(ConfigError, match=match):
        plan(segments, v_max=0.1, w_max=0.5)


def test_invalid_top_level():
    with pytest.raises(ConfigError, match=r"start: missing required key"):
        trajectory_from_dict({"segments": [{"type": "rotate", "psi": 0.1}]}, "f", TS)
    with pytest.raises(ConfigError, match=r"segments: expected a non-empty array"):
        trajectory_from_dict({"start": [0, 0, 0], "segments": []}, "f", TS)
    with pytest.raises(ConfigError, match=r"f: Ts: must be > 0"):
        trajectory_from_dict({"start": [0, 0, 0], "segments": [{"type": "rotate", "psi": 0.1}]}, "f", 0.0)
    with pytest.raises(ConfigError, match=r"^f: speed: unknown key"):
        trajectory_from_dict({"start": [0, 0, 0], "speed": 1, "segments": [{"type": "rotate", "psi": 0.1}]},
                             "f", TS)


def test_bad_toml_files(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("start = [0, 0, 0\n[[segments]]\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: <syntax>: invalid TOML"):
        load_trajectory(p, TS)
    with pytest.raises(ConfigError, match=r"cannot read"):
        load_trajectory(tmp_path / "missing.toml", TS)
    p.write_text('start = [0, 0, 0]\n[[segments]]\ntype = "line"\nto = [0.1, 0.0]\nv_end = 0.1\n'
                 '[[segments]]\ntype = "line"\nto = [0.1, 0.1]\n')
    with pytest.raises(ConfigError,
                       match=r"bad\.toml: segments\[1\]: segment 2 \(line\) starts with a corner"):
        load_trajectory(p, TS)
