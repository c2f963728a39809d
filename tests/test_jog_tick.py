"""`ctl jog` in the tick: deadman, refusals, limits ahead, stop and pause, restore.

The plant is the emulator's mechanism driven directly (as in test_tick), the tick sees quantised
encoder angles; commands come at fixed cycles, so every run repeats bit for bit.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_tick import APP, LINE_ARC, TS, _drives_after, _inputs, _same

from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.trajectory_check import POSE_ARM_COLLISION, POSE_WORKSPACE, pose_violation
from rtcontrol.drivers.emulator.mechanism import Mechanism
from rtcontrol.runtime.events import Command, EventCode, Flag, Reason, State
from rtcontrol.runtime.io import DriveRequest, DriveState
from rtcontrol.runtime.jog import JOG_PHASE
from rtcontrol.runtime.record import TickIO, io_to_record
from rtcontrol.runtime.tick import Tick
from rtcontrol.trajectory_file import load_trajectory

JOG = APP.controller.jog
SAFETY = APP.controller.safety
WINDOW = round(JOG.deadman_s / TS)
RENEW = 25                        # cycles between renewals (50 ms), well inside the window
ENABLED_AT = 3


def simulate(n, script, app=APP, traj=None, flags=None):
    """Tick + mechanism for n cycles. script: cycle -> Command or (Command.JOG, (vx, vy, w)).
    Returns (tick, records, replies by cycle, events as (cycle, code, value), true poses)."""
    tick = Tick(app.robot, app.controller)
    mech = Mechanism(app.robot, app.robot.home)
    io = TickIO()
    states = [DriveState.SWITCH_ON_DISABLED] * 4
    tau = [0.0] * 4
    recs, replies, events, true = [], {}, [], []
    for k in range(1, n + 1):
        cmd = script.get(k, 0)
        io.jog_request[:] = [0.0, 0.0, 0.0]
        io.payload = None
        if isinstance(cmd, tuple):
            cmd, v = cmd
            io.jog_request[:] = list(v)
        if cmd == Command.LOAD:
            io.payload = traj
        elif cmd == Command.START:
            io.payload = tick.plan_move(tick.s.x_hold, tick.s.loaded.start)
        _inputs(io, k, mech, states, cmd, flags=(flags or {}).get(k, 0))
        tick.step(io)
        if cmd:
            replies[k] = tick.reply
        events += [(k, ev[1], ev[3]) for ev in tick.events]
        recs.append(io_to_record(io))
        states = _drives_after(DriveRequest(io.request), states)
        mech.step(tau, TS)
        true.append([float(c) for c in mech.X])
        tau = list(io.tau_cmd) if states[0] == DriveState.OPERATION_ENABLED else [0.0] * 4
    return tick, np.array(recs), replies, events, np.array(true)


def jog_script(v, start, renewals, every=RENEW):
    script = {ENABLED_AT: Command.ENABLE}
    for i in range(renewals):
        script[start + i * every] = (Command.JOG, v)
    return script


def _codes(events, code):
    return [(k, value) for k, c, value in events if c == code]


@pytest.fixture(scope="module")
def deadman_run():
    v = JOG.speed
    start = 40
    script = jog_script((v, 0.0, 0.0), start, renewals=20)
    last = start + 19 * RENEW
    n = last + WINDOW + 400
    return v, last, simulate(n, script)


def test_jog_stops_within_the_braking_distance_when_renewals_stop(deadman_run):
    v, last, (_, recs, replies, events, true) = deadman_run
    assert all(ok for ok, _ in replies.values()), replies
    a = SAFETY.braking_deceleration
    # from the reference before the last renewal: the deadman window at v, then the braking ramp
    bound = WINDOW * v * TS + v * v / (2 * a)
    x_before = recs["x_ref"][last - 2][0]        # record index k-1 is cycle k
    moving = np.flatnonzero(recs["state"] == State.MOVING)
    end = int(moving[-1]) + 1            # the cycle the reference comes to rest ends the jog
    travel = recs["x_ref"][end][0] - x_before
    assert bound - 1e-9 <= travel <= bound + a * TS * TS / 8 + 1e-9, (travel, bound)
    # the reference came to rest where it ends, then holds there
    assert recs["state"][end] == State.HOLDING and recs["reason"][-1] == Reason.NONE
    assert np.all(recs["xd_ref"][end] == 0.0)
    np.testing.assert_array_equal(recs["x_hold"][-1], recs["x_ref"][end])
    # deceleration at the braking ramp, no faster
    xd = recs["xd_ref"][last - 1:end + 1, 0]
    assert xd[0] == v
    assert np.all(np.diff(xd) >= -a * TS * (1 + 1e-9))
    # the platform itself (the mechanism's true pose) comes to rest within the bound plus what
    # the controller lags behind, which the following-error limit bounds
    x_true_before = true[last - 2][0]
    assert true[-1][0] - x_true_before <= bound + SAFETY.max_following_error
    assert np.max(np.abs(true[-50:, 0] - true[-1, 0])) < 2e-5          # at rest
    assert [c for c in (EventCode.JOG_STARTED, EventCode.JOG_DEADMAN, EventCode.JOG_DONE)
            if not _codes(events, c)] == []
    k_lapse = _codes(events, EventCode.JOG_DEADMAN)[0][0]
    assert k_lapse == last + WINDOW


def test_jog_record_fields_and_renewal_events(deadman_run):
    _, last, (_, recs, replies, events, _) = deadman_run
    moving = recs["state"] == State.MOVING
    assert np.all(recs["traj_phase"][moving] == JOG_PHASE)
    np.testing.assert_array_equal(recs["jog_x"][moving], recs["x_ref"][moving])
    np.testing.assert_array_equal(recs["jog_v"][moving], recs["xd_ref"][moving])
    jogs = recs["command"] == Command.JOG
    assert jogs.sum() == 20
    np.testing.assert_array_equal(recs["jog_request"][jogs], [[JOG.speed, 0.0, 0.0]] * 20)
    assert np.all(recs["jog_request"][~jogs] == 0.0)
    # renewals that repeat the request are not events: one COMMAND_ACCEPTED for the jog
    accepted = [k for k, value in _codes(events, EventCode.COMMAND_ACCEPTED) if value == Command.JOG]
    assert accepted == [min(k for k in replies if replies[k][1].startswith("jogging"))]


def test_restore_mid_jog_continues_bit_identically(deadman_run):
    _, last, (_, recs, _, _, _) = deadman_run
    for start in (60, last + WINDOW + 5):     # running, and braking after the deadman lapsed
        tick = Tick(APP.robot, APP.controller)
        tick.restore(recs[start - 1])
        out = [io_to_record(tick.rerun_step(rec)) for rec in recs[start:]]
        _same(recs[start:], np.array(out))


def test_jog_refused_outside_holding():
    traj = load_trajectory(LINE_ARC, TS)
    v = (0.01, 0.0, 0.0)
    script = {2: (Command.JOG, v), ENABLED_AT: Command.ENABLE, 30: Command.LOAD, 32: Command.START,
              40: (Command.JOG, v), 50: Command.PAUSE, 200: (Command.JOG, v), 210: Command.STOP,
              600: (Command.JOG, (0.5, 0.0, 0.0)), 601: (Command.JOG, (math.nan, 0.0, 0.0)),
              602: (Command.JOG, (0.0, 0.0, 0.5)), 603: (Command.JOG, (0.0, 0.0, 0.0))}
    _, recs, replies, _, _ = simulate(620, script, traj=traj)
    assert replies[2] == (False, "jog needs HOLDING (or a jog in progress), state is IDLE")
    assert not replies[40][0] and "trajectory is running" in replies[40][1]
    assert replies[200] == (False, "jog needs HOLDING (or a jog in progress), state is PAUSED")
    assert recs["state"][598] == State.HOLDING
    assert not replies[600][0] and "above the jog speed cap" in replies[600][1]
    assert not replies[601][0] and "finite" in replies[601][1]
    assert not replies[602][0] and "above the jog rate cap" in replies[602][1]
    assert replies[603] == (True, "no jog in progress, holding")
    assert np.all(recs["state"][599:] == State.HOLDING) and recs["reason"][-1] == Reason.NONE


def _edge_run(app, v, seconds):
    start = 40
    renewals = int(seconds / (RENEW * TS))
    script = jog_script(v, start, renewals)
    n = start + renewals * RENEW + WINDOW + 300
    return simulate(n, script, app=app)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_jog_toward_the_workspace_edge_stops_before_it_without_a_fault(axis):
    lim = APP.robot.limits
    box = (lim.x, lim.y, lim.psi)[axis]
    speed = JOG.rate if axis == 2 else JOG.speed
    v = [0.0, 0.0, 0.0]
    v[axis] = speed
    # long enough to reach the edge from home and push against it for a while
    _, recs, replies, events, true = _edge_run(APP, v, (box[1] - APP.robot.home[axis]) / speed + 0.5)
    assert all(ok for ok, _ in replies.values())
    ref = recs["x_ref"][:, axis]
    assert ref.max() <= box[1]
    assert box[1] - ref.max() <= speed * TS            # it got to the edge, not short of it
    assert _codes(events, EventCode.JOG_LIMITED)[0][1] == POSE_WORKSPACE
    assert not _codes(events, EventCode.SAFE_STOP) and np.all(recs["reason"] == Reason.NONE)
    assert recs["state"][-1] == State.HOLDING
    assert abs(true[-1][axis] - ref.max()) < 1e-3


def test_jog_stops_before_an_arm_collision():
    """With a wide arm clearance the binding limit inside the box is the distal arms' distance:
    the jog brakes before it, the pose it rests at passes every check."""
    robot = dataclasses.replace(APP.robot, limits=dataclasses.replace(APP.robot.limits, arm_clearance=0.07))
    app = dataclasses.replace(APP, robot=robot)
    kin = Kinematics(robot)
    assert pose_violation(kin, *robot.home)[0] == 0
    assert pose_violation(kin, 0.0, robot.limits.y[1], 0.0)[0] == POSE_ARM_COLLISION
    _, recs, replies, events, _ = _edge_run(app, (0.0, JOG.speed, 0.0), 5.0)
    assert all(ok for ok, _ in replies.values())
    assert _codes(events, EventCode.JOG_LIMITED)[0][1] == POSE_ARM_COLLISION
    moving = recs["state"] == State.MOVING
    for x in recs["x_ref"][moving][::50]:
        assert pose_violation(kin, *x)[0] == 0
    final = recs["x_ref"][moving][-1]
    assert final[1] < robot.limits.y[1] - 0.005
    # one cycle's travel further would collide: it stopped at the limit, not short of it
    assert pose_violation(kin, final[0], final[1] + 2 * JOG.speed * TS, final[2])[0] == POSE_ARM_COLLISION
    assert np.all(recs["reason"] == Reason.NONE) and recs["state"][-1] == State.HOLDING


def test_changing_axis_while_jogging_is_acceleration_limited():
    s = JOG.speed
    script = jog_script((s, 0.0, 0.0), 40, renewals=8)
    for i in range(8):
        script[40 + 8 * RENEW + i * RENEW] = (Command.JOG, (0.0, -s, 0.0))
    _, recs, replies, events, _ = simulate(40 + 16 * RENEW + WINDOW + 200, script)
    assert all(ok for ok, _ in replies.values())
    moving = np.flatnonzero(recs["state"] == State.MOVING)
    assert recs["state"][moving[0]:moving[-1]].min() == State.MOVING     # one jog, never held
    xd = recs["xd_ref"][moving[0] - 1:moving[-1] + 1]
    dv = np.hypot(np.diff(xd[:, 0]), np.diff(xd[:, 1]))
    a_max = max(JOG.acceleration, SAFETY.braking_deceleration)
    assert dv.max() <= a_max * TS * (1 + 1e-9)
    # while the request is in force, changes go at the jog acceleration
    switch = 40 + 8 * RENEW
    assert np.all(dv[switch - moving[0]:switch - moving[0] + 100] <= JOG.acceleration * TS * (1 + 1e-9))
    assert recs["xd_ref"][switch + 150][1] == pytest.approx(-s)
    assert len(_codes(events, EventCode.JOG_STARTED)) == 1


def test_stop_and_pause_brake_a_jog_like_a_trajectory():
    v = (JOG.speed, 0.0, 0.0)
    script = jog_script(v, 40, renewals=6)
    k = 40 + 5 * RENEW + 3
    script[k] = Command.STOP
    script[k + 2] = (Command.JOG, v)
    _, recs, replies, events, _ = simulate(40 + 6 * RENEW + 200, script)
    assert replies[k] == (True, "stopping")
    # a renewal while stopping is refused
    assert replies[k + 2] == (False, "jog needs HOLDING (or a jog in progress), state is STOPPING")
    stopping = np.flatnonzero(recs["state"] == State.STOPPING)
    assert stopping[0] == k - 1                    # record k - 1 is cycle k
    xd = recs["xd_ref"][stopping[0] - 1:stopping[-1] + 2, 0]   # to the cycle it rests (HOLDING)
    a = SAFETY.braking_deceleration
    assert xd[0] == v[0] and xd[-1] == 0.0
    assert len(stopping) + 1 == math.ceil(v[0] / (a * TS) - 1e-9)
    assert np.allclose(np.diff(xd), -a * TS, rtol=1e-9, atol=1e-15)
    assert recs["state"][stopping[-1] + 1] == State.HOLDING and recs["reason"][-1] == Reason.NONE

    script = jog_script(v, 40, renewals=6)
    p = 40 + 5 * RENEW + 3
    script[p] = Command.PAUSE
    script[p + 100] = Command.RESUME
    _, recs, replies, _, _ = simulate(p + 200, script)
    assert replies[p] == (True, "pausing") and replies[p + 100] == (True, "resuming")
    assert recs["state"][p + 98] == State.PAUSED and np.all(recs["xd_ref"][p + 50:p + 99] == 0.0)
    # resumed without a new request: nothing to continue, the jog ends holding where it rests
    assert recs["state"][-1] == State.HOLDING
    np.testing.assert_array_equal(recs["x_hold"][-1], recs["x_ref"][p + 98])


def test_safe_stops_during_a_jog():
    """A shutdown (feedback valid) brakes the jog at the braking ramp, then disables; an EMCY
    fault (feedback not trusted) quick-stops at once, as during a trajectory."""
    v = (JOG.speed, 0.0, 0.0)
    k = 40 + 5 * RENEW + 3
    script = jog_script(v, 40, renewals=6)
    script[k] = Command.SHUTDOWN
    _, recs, replies, events, _ = simulate(k + 400, script)
    assert replies[k] == (True, "stopping")
    st = recs["state"]
    stopping = np.flatnonzero(st == State.STOPPING)
    assert stopping[0] == k - 1 and recs["reason"][k - 1] == Reason.SIGNAL
    a = SAFETY.braking_deceleration
    xd = recs["xd_ref"][k - 2:stopping[-1] + 2, 0]
    assert np.allclose(np.diff(xd), -a * TS, rtol=1e-9, atol=1e-15) and xd[-1] == 0.0
    assert st[stopping[-1] + 1] == State.DISABLING
    assert st[-1] in (State.IDLE, State.SAFE_STOPPED) and recs["request"][-1] == DriveRequest.DISABLE

    flags = {k: int(Flag.EMCY)}
    _, recs, _, events, _ = simulate(k + 100, jog_script(v, 40, renewals=6), flags=flags)
    assert recs["reason"][k - 1] == Reason.EMCY_FAULT and recs["state"][k - 1] == State.DISABLING
    assert recs["quick"][k - 1] == 1 and not np.any(recs["state"][k - 1:] == State.STOPPING)
    assert recs["state"][-1] == State.SAFE_STOPPED
