"""core.jog: the jog's velocity profile, deadman and look-ahead braking, against closed forms.

The check function is a half-space here (x <= limit), so where the jog must stop is known
exactly; the tick-level tests use the robot's own checks.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_integration import APP

from rtcontrol.core import jog
from rtcontrol.core import trajectory_check as tc
from rtcontrol.core.kinematics import Kinematics, Unreachable
from rtcontrol.core.smallmath import sigma_min43

TS = 0.002


def _limits(**kw):
    base = dict(Ts=TS, speed=0.02, rate=0.1, acceleration=0.2, angular_acceleration=1.0,
                braking=2.0, angular_braking=10.0, deadman_cycles=100)
    base.update(kw)
    return jog.JogLimits(**base)


def _free(x, v):
    return 0, 0.0


def _half_space(limit):
    def check(x, v):
        return (1, x[0] - limit) if x[0] > limit else (0, 0.0)
    return check


def _run_until_rest(state, lim, check=_free, max_cycles=1_000_000):
    xs = []
    for _ in range(max_cycles):
        xs.append(jog.step(state, lim, check))
        if jog.at_rest(state):
            return xs
    raise AssertionError("the jog did not come to rest")


@settings(max_examples=60, deadline=None)
@given(v=st.floats(0.001, 0.05), brake=st.floats(0.05, 5.0), window=st.integers(1, 200),
       accel=st.floats(0.05, 2.0))
def test_deadman_stop_within_the_braking_distance(v, brake, window, accel):
    """Renewed until it runs at speed v, then never again: it runs on for the deadman window and
    brakes at the braking deceleration, covering window v Ts + v^2 / (2 a) (+ at most a Ts^2 / 8
    from the discrete ramp) from the cycle of the last renewal."""
    lim = _limits(speed=v, braking=brake, acceleration=accel, deadman_cycles=window)
    state = jog.start([0.0, 0.0, 0.0])
    for _ in range(int(v / (accel * TS)) + 2):   # reach full speed, renewing every cycle
        jog.renew(state, lim, [v, 0.0, 0.0])
        jog.step(state, lim, _free)
    assert state.jog_v[0] == pytest.approx(v, rel=1e-12)
    jog.renew(state, lim, [v, 0.0, 0.0])          # the last renewal
    x0 = state.jog_x[0]
    xs = _run_until_rest(state, lim)
    travel = xs[-1][0][0] - x0
    bound = window * v * TS + v * v / (2 * brake)
    assert bound - 1e-12 <= travel <= bound + brake * TS * TS / 8 + 1e-12
    # it ran the whole window at v, then slowed by brake * Ts each cycle
    speeds = [r[1][0] for r in xs]
    assert all(s == pytest.approx(v, rel=1e-12) for s in speeds[:window])
    assert len(xs) == window + math.ceil(v / (brake * TS) - 1e-9)
    assert all(0.0 <= a - b <= brake * TS * (1 + 1e-9) for a, b in zip(speeds, speeds[1:], strict=False))


@settings(max_examples=40, deadline=None)
@given(requests=st.lists(st.tuples(st.floats(-0.02, 0.02), st.floats(-0.02, 0.02),
                                   st.floats(-0.1, 0.1), st.integers(1, 80)), min_size=1, max_size=6))
def test_requests_change_the_velocity_within_the_acceleration_limits(requests):
    lim = _limits()
    state = jog.start([0.0, 0.0, 0.0])
    prev = [0.0, 0.0, 0.0]
    for vx, vy, w, cycles in requests:
        scale = min(1.0, lim.speed / max(math.hypot(vx, vy), 1e-300))
        req = [vx * scale, vy * scale, w]
        assert jog.request_error(lim, req) == ""
        jog.renew(state, lim, req)
        for _ in range(cycles):
            x, v, a = jog.step(state, lim, _free)
            # toward a request at the jog accelerations; toward rest (a zero request) braking
            rest = req == [0.0, 0.0, 0.0]
            a_lin = lim.braking if rest else lim.acceleration
            a_ang = lim.angular_braking if rest else lim.angular_acceleration
            dv = math.hypot(v[0] - prev[0], v[1] - prev[1])
            assert dv <= a_lin * TS * (1 + 1e-9)
            assert abs(v[2] - prev[2]) <= a_ang * TS * (1 + 1e-9)
            assert math.hypot(v[0], v[1]) <= lim.speed * (1 + 1e-9) and abs(v[2]) <= lim.rate * (1 + 1e-9)
            # the acceleration reported is the finite difference of the velocity
            assert a == pytest.approx([(v[j] - prev[j]) / TS for j in range(3)], abs=1e-9)
            prev = v


@settings(max_examples=40, deadline=None)
@given(limit=st.floats(0.001, 0.05), v=st.floats(0.002, 0.02), brake=st.floats(0.2, 5.0))
def test_the_jog_stops_before_a_limit_ahead(limit, v, brake):
    lim = _limits(speed=v, braking=brake, deadman_cycles=10**6)
    state = jog.start([0.0, 0.0, 0.0])
    jog.renew(state, lim, [v, 0.0, 0.0])
    check = _half_space(limit)
    xs = [jog.step(state, lim, check)[0][0] for _ in range(int(2 * limit / (v * TS)) + 2000)]
    assert max(xs) <= limit
    assert state.jog_v == [0.0, 0.0, 0.0] and state.jog_limited == 1
    # at rest within one cycle's travel at full speed of the limit, not somewhere short of it
    assert limit - xs[-1] <= v * TS
    # pushing on does not move it; the opposite direction does, at once
    jog.renew(state, lim, [-v, 0.0, 0.0])
    jog.step(state, lim, check)
    assert state.jog_v[0] < 0.0 and state.jog_limited == 0


def test_a_jog_may_leave_a_pose_beyond_a_limit_but_not_go_further():
    lim = _limits()
    check = _half_space(0.0)
    out = jog.start([0.01, 0.0, 0.0])                # already 10 mm beyond
    jog.renew(out, lim, [0.02, 0.0, 0.0])
    jog.step(out, lim, check)
    assert out.jog_v == [0.0, 0.0, 0.0] and out.jog_x[0] == 0.01 and out.jog_limited == 1
    back = jog.start([0.01, 0.0, 0.0])
    jog.renew(back, lim, [-0.02, 0.0, 0.0])
    for _ in range(10):
        jog.step(back, lim, check)
    assert back.jog_v[0] < 0.0 and back.jog_x[0] < 0.01 and back.jog_limited == 0


def test_stopping_brakes_at_once_and_ends_the_request():
    lim = _limits()
    state = jog.start([0.0, 0.0, 0.0])
    for _ in range(200):
        jog.renew(state, lim, [0.0, 0.0, 0.1])
        jog.step(state, lim, _free)
    w = state.jog_v[2]
    assert w == pytest.approx(0.1)
    jog.step(state, lim, _free, stopping=True)
    assert state.jog_left == 0 and state.jog_v[2] == pytest.approx(w - lim.angular_braking * TS)
    xs = _run_until_rest(state, lim)
    assert len(xs) == math.ceil(w / (lim.angular_braking * TS) - 1e-9) - 1


@pytest.mark.parametrize(("v", "why"), [
    ([0.03, 0.0, 0.0], "speed"), ([0.015, 0.015, 0.0], "speed"), ([0.0, 0.0, -0.2], "rate"),
    ([math.nan, 0.0, 0.0], "finite"), ([0.0, math.inf, 0.0], "finite"), ([0.01, 0.0], "three"),
])
def test_requests_beyond_the_caps_or_not_finite_are_refused(v, why):
    assert why in jog.request_error(_limits(), v)


@given(v=st.floats(0.0, 1.0), a=st.floats(0.01, 10.0))
def test_stop_distance_closed_form_bounds(v, a):
    d = jog.stop_distance(v, a, TS)
    assert v * v / (2 * a) - 1e-12 <= d <= v * v / (2 * a) + a * TS * TS / 8 + 1e-12


# -- the single-pose check against the trajectory checker's own measures ----------------------
ROBOT = APP.robot
KIN = Kinematics(ROBOT)


@settings(max_examples=300, deadline=None)
@given(x=st.floats(-0.13, 0.13), y=st.floats(-0.13, 0.13), psi=st.floats(-0.3, 0.3),
       clearance=st.sampled_from([0.02, 0.05, 0.07]), leg=st.sampled_from([0.35, 0.6, 0.8]))
def test_pose_violation_agrees_with_the_trajectory_checks(x, y, psi, clearance, leg):
    """The kind reported is the first failing check, computed here from kin.solve, sigma_min43
    and arm_distances (what analyze_trajectory uses per sample)."""
    robot = dataclasses.replace(ROBOT, limits=dataclasses.replace(
        ROBOT.limits, arm_clearance=clearance, min_leg_singularity=leg))
    kin = Kinematics(robot)
    lim = robot.limits
    kind, excess = tc.pose_violation(kin, x, y, psi)
    if not (lim.x[0] <= x <= lim.x[1] and lim.y[0] <= y <= lim.y[1] and lim.psi[0] <= psi <= lim.psi[1]):
        assert kind == tc.POSE_WORKSPACE and excess > 0.0
        return
    try:
        sol = kin.solve(x, y, psi)
    except Unreachable:
        assert kind == tc.POSE_REACH
        return
    margins = [
        (tc.POSE_LEG_SINGULARITY, lim.min_leg_singularity - sol.min_abs_sin),
        (tc.POSE_JACOBIAN_SIGMA, lim.min_jacobian_sigma - sigma_min43(sol.J1)),
        (tc.POSE_ARM_COLLISION,
         lim.arm_clearance - min(d[0] for d in tc.arm_distances(kin, x, y, psi, sol.q))),
    ]
    expected = next(((k, m) for k, m in margins if m > 1e-12), (tc.POSE_OK, 0.0))
    if any(abs(m) <= 1e-12 for _, m in margins):
        return   # on a limit to rounding: either answer is right
    assert kind == expected[0]
    assert excess == pytest.approx(expected[1], abs=1e-9)


def test_joint_velocity_is_checked_with_the_velocity():
    J1 = KIN.ik_jacobian(0.0, 0.0, 0.0)[1]
    qd = max(abs(r[0]) for r in J1)           # joint speed per m/s along x
    ok = [0.99 * ROBOT.limits.max_joint_velocity / qd, 0.0, 0.0]
    bad = [1.01 * ROBOT.limits.max_joint_velocity / qd, 0.0, 0.0]
    assert tc.pose_violation(KIN, 0.0, 0.0, 0.0, ok)[0] == tc.POSE_OK
    assert tc.pose_violation(KIN, 0.0, 0.0, 0.0, bad)[0] == tc.POSE_JOINT_VELOCITY
