"""Trajectory feasibility checks: each refusal names the time, the segment and the reason."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.trajectory import plan_point_to_point, trajectory_from_dict
from rtcontrol.core.trajectory_check import (
    TrajectoryInfeasible,
    analyze_trajectory,
    arm_distances,
    check_trajectory,
    raise_on_violations,
    segment_distance,
    segment_distance_vec,
    torque_feasible,
)
from rtcontrol.trajectory_file import load_trajectory

ROOT = Path(__file__).resolve().parents[1]
TS = 0.002


@pytest.fixture(scope="module")
def params():
    with open(ROOT / "configs" / "robot.toml", "rb") as f:
        return RobotParams.from_dict(tomllib.load(f))


@pytest.fixture(scope="module")
def kin(params):
    return Kinematics(params)


def with_limits(params, **kw):
    return dataclasses.replace(params, limits=dataclasses.replace(params.limits, **kw))


def wide(params):
    """Workspace box opened up so that the other checks can be exercised on their own."""
    return with_limits(params, x=(-1.0, 1.0), y=(-1.0, 1.0), psi=(-3.0, 3.0))


def line(to, psi=0.0, start=(0.0, 0.0, 0.0), duration=1.0):
    return trajectory_from_dict({"start": list(start), "segments": [
        {"type": "line", "to": list(to), "psi": psi, "duration": duration}]}, "t", TS)


def dynamics_or_skip(params, kin):
    from rtcontrol.core.dynamics import Dynamics

    return Dynamics(params, kin)


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["paper_spiral_arc", "line_arc", "spline_points"])
def test_shipped_trajectories_are_feasible(name, params, kin):
    traj = load_trajectory(ROOT / "configs" / "trajectories" / f"{name}.toml", TS)
    dyn = dynamics_or_skip(params, kin)
    rep = analyze_trajectory(traj, kin, dyn)
    assert rep.ok, [str(v) for v in rep.violations]
    assert rep.torque_checked and rep.samples_checked == traj.n_samples
    assert rep.extremes["torque"].value < params.drive.torque_limit
    # in pinwheel mode the distal arms of neighbouring legs are the closest pair
    assert "distal arm of leg" in rep.extremes["arm_distance"].detail
    assert "proximal" not in rep.extremes["arm_distance"].detail


def test_outside_workspace_names_time_segment_and_axis(kin):
    traj = trajectory_from_dict({"start": [0.0, 0.0, 0.0], "segments": [
        {"type": "line", "to": [0.05, 0.0], "duration": 1.0},
        {"type": "line", "to": [0.15, 0.0], "duration": 1.0}]}, "t", TS)
    v = check_trajectory(traj, kin)
    ws = [x for x in v if x.kind == "workspace"]
    assert len(ws) == 1
    # x(t) crosses 0.1 in segment 2 at the time the quintic reaches half of its length
    tau = next(tt for tt in np.linspace(0, 1, 100001) if 10 * tt**3 - 15 * tt**4 + 6 * tt**5 > 0.5)
    assert ws[0].segment == 1
    assert ws[0].time == pytest.approx(1.0 + tau, abs=TS + 1e-6)
    assert ws[0].t_end == pytest.approx(2.0)
    text = str(ws[0])
    assert "segment 2" in text and f"t = {ws[0].time:.3f}" in text and "x = " in text and "workspace" in text
    with pytest.raises(TrajectoryInfeasible, match=r"refused.*\n  t = 1\.\d+ \.\. 2\.000 s, segment 2: x = "):
        raise_on_violations(v, "out")


def test_unreachable_pose(params, kin):
    traj = line((0.3, 0.3))
    v = check_trajectory(traj, kin, params=wide(params))
    reach = [x for x in v if x.kind == "reach"]
    assert reach and "unreachable pose" in reach[0].reason and "leg 3" in reach[0].reason
    # leg 3 sits at (-0.3, -0.3); its attachment point C3 = X + Rot(0) r e(225 deg) leaves reach
    # (|C3 - A3| > l1 + l2 = 0.6) at |X| = (0.6 + r) / sqrt(2) - 0.3 along the diagonal
    r = 0.05
    d_crit = (0.6 + r) / math.sqrt(2) - 0.3
    k = int(np.argmax(traj.X[:, 0] >= d_crit))
    assert reach[0].time == pytest.approx(traj.t[k], abs=TS + 1e-9)


def test_leg_singularity_and_sigma(params, kin):
    # towards the stretched leg 3: |sin(beta_3 - q_3)| -> 0 before the reach limit
    p = wide(params)
    traj = line((0.17, 0.17))
    v = check_trajectory(traj, kin, params=p)
    kinds = {x.kind for x in v}
    assert "leg_singularity" in kinds
    first = next(x for x in v if x.kind == "leg_singularity")
    assert "leg 3" in first.reason and first.value < p.limits.min_leg_singularity
    # independent: the first sample where |sin| of leg 3 falls below the limit
    k = next(k for k, X in enumerate(traj.X) if abs(kin.solve(*X).s[2]) < p.limits.min_leg_singularity)
    assert first.time == pytest.approx(traj.t[k], abs=1e-12)
    # a stricter sigma_min limit flags the platform-type measure too
    v2 = check_trajectory(line((0.02, 0.0)), kin, params=with_limits(params, min_jacobian_sigma=0.3))
    sig = [x for x in v2 if x.kind == "jacobian_sigma"]
    assert sig and sig[0].time == 0.0 and "sigma_min(J1)" in sig[0].reason


def test_arm_collision(params, kin):
    traj = load_trajectory(ROOT / "configs" / "trajectories" / "paper_spiral_arc.toml", TS)
    rep = analyze_trajectory(traj, kin)
    dmin = rep.extremes["arm_distance"].value
    v = check_trajectory(traj, kin, params=with_limits(params, arm_clearance=dmin + 0.002))
    col = [x for x in v if x.kind == "arm_collision"]
    assert col and all("distal arm of leg" in x.reason for x in col)
    assert any(x.time <= rep.extremes["arm_distance"].time <= x.t_end for x in col)
    assert min(x.value for x in col) == pytest.approx(dmin)


def test_arm_distances_against_brute_force(kin):
    X = (0.03, -0.04, 0.1)
    sol = kin.solve(*X)
    A, B, C = kin.A, kin.elbows(sol.q), kin.attachment_points(*X)
    arms = [((A[i], B[i]), (B[i], C[i])) for i in range(4)]
    s = np.linspace(0.0, 1.0, 801)
    for d, i, j, ai, aj in arm_distances(kin, *X, sol.q):
        a = arms[i][0 if ai == "proximal" else 1]
        b = arms[j][0 if aj == "proximal" else 1]
        pa = np.array(a[0]) + s[:, None] * (np.array(a[1]) - np.array(a[0]))
        pb = np.array(b[0]) + s[:, None] * (np.array(b[1]) - np.array(b[0]))
        brute = np.min(np.hypot(*(pa[:, None, :] - pb[None, :, :]).transpose(2, 0, 1)))
        assert d == pytest.approx(brute, abs=1e-3)
        assert d <= brute + 1e-12


pts = st.tuples(st.floats(-1, 1), st.floats(-1, 1))


@settings(max_examples=100, deadline=None)
@given(p1=pts, p2=pts, q1=pts, q2=pts)
def test_segment_distance_brute_force(p1, p2, q1, q2):
    d = segment_distance(p1, p2, q1, q2)
    dv = segment_distance_vec(*(np.array([v]) for v in (p1, p2, q1, q2)))
    assert float(dv[0]) == pytest.approx(d, abs=1e-12)
    s = np.linspace(0.0, 1.0, 401)
    pa = np.array(p1) + s[:, None] * (np.array(p2) - np.array(p1))
    pb = np.array(q1) + s[:, None] * (np.array(q2) - np.array(q1))
    brute = float(np.min(np.hypot(*(pa[:, None, :] - pb[None, :, :]).transpose(2, 0, 1))))
    step = 2.0 * 2.0 * math.sqrt(2) / 400          # grid spacing bound on both segments
    assert d <= brute + 1e-12
    assert d >= brute - step


@settings(max_examples=60, deadline=None)
@given(tau0=st.lists(st.floats(-6, 6), min_size=4, max_size=4),
       n=st.lists(st.floats(-1, 1), min_size=4, max_size=4), limit=st.floats(0.5, 5.0))
def test_torque_feasible_against_a_scan(tau0, n, limit):
    # n is a unit null vector in use: then max |n_i| >= 1/2 and any useful lambda lies within
    # (|tau0| + limit) / (1/2) < 30
    norm = math.sqrt(sum(v * v for v in n))
    if norm < 1e-3:
        return
    n = [v / norm for v in n]
    lam = np.linspace(-30.0, 30.0, 60001)
    tau = np.array(tau0)[None, :] + lam[:, None] * np.array(n)[None, :]
    slack = np.max(np.abs(tau), axis=1) - limit
    got = torque_feasible(tau0, n, limit)
    if got:
        # the exact interval may be narrower than the scan grid: allow the grid's resolution
        assert np.min(slack) <= 5e-3 * (1 + max(abs(v) for v in n))
    else:
        assert np.min(slack) > -1e-9


def test_torque_limit(params, kin):
    dyn = dynamics_or_skip(params, kin)
    traj = load_trajectory(ROOT / "configs" / "trajectories" / "paper_spiral_arc.toml", TS)
    rep = analyze_trajectory(traj, kin, dyn)
    peak = rep.extremes["torque"].value
    low = dataclasses.replace(params, drive=dataclasses.replace(params.drive, torque_limit=0.3 * peak))
    v = check_trajectory(traj, kin, dyn, params=low)
    tq = [x for x in v if x.kind == "torque"]
    assert tq and "torque limit" in tq[0].reason and "segment" in str(tq[0])
    # without a model the check is skipped and the report says so
    rep2 = analyze_trajectory(traj, kin, None, params=low)
    assert not rep2.torque_checked and not [x for x in rep2.violations if x.kind == "torque"]


def test_dynamics_with_only_inverse_is_accepted(params, kin):
    class Stub:
        """A model that needs a constant wrench: large enough to break a small limit."""

        def inverse(self, sol, Xd, Xdd):
            return np.array([300.0, 0.0, 0.0])

    traj = line((0.02, 0.0))
    v = check_trajectory(traj, kin, Stub())
    assert v and all(x.kind == "torque" for x in v)
    assert v[0].time == 0.0 and v[0].t_end == pytest.approx(traj.duration)


def test_speed_and_joint_velocity_limits(params, kin):
    traj = plan_point_to_point((-0.08, 0.0, -0.1), (0.08, 0.0, 0.1), TS, v_max=0.5, w_max=1.0)
    p = with_limits(params, max_platform_speed=0.2, max_platform_rate=0.3, max_joint_velocity=0.5)
    v = check_trajectory(traj, kin, params=p)
    kinds = {x.kind for x in v}
    assert {"platform_speed", "platform_rate", "joint_velocity"} <= kinds
    sp = next(x for x in v if x.kind == "platform_speed")
    speed = np.hypot(traj.Xd[:, 0], traj.Xd[:, 1])
    assert sp.time == pytest.approx(traj.t[int(np.argmax(speed > 0.2))])
    assert sp.value == pytest.approx(float(np.max(speed)))


def test_stride_and_hold(kin):
    hold = plan_point_to_point((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), TS, 0.1, 0.1)
    assert check_trajectory(hold, kin) == []
    traj = load_trajectory(ROOT / "configs" / "trajectories" / "line_arc.toml", TS)
    rep = analyze_trajectory(traj, kin, stride=10)
    assert rep.samples_checked == len(range(0, traj.n_samples, 10)) + (1 if (traj.n_samples - 1) % 10 else 0)
    with pytest.raises(ValueError):
        analyze_trajectory(traj, kin, stride=0)
