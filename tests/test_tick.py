"""The tick as a pure function: determinism, restore from any record, state machine, faults.

The plant here is the emulator's mechanism driven directly (no CAN): these are unit tests of
the tick's logic. Drive states are set from the tick's request the way a CiA 402 drive would end
up after its sequence (that part is tested against the emulator over CAN elsewhere).
"""

import math
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.config import load_config_dir
from rtcontrol.drivers.emulator.mechanism import Mechanism
from rtcontrol.runtime.events import Command, Flag, Reason, State
from rtcontrol.runtime.io import DriveRequest, DriveState
from rtcontrol.runtime.record import OUTPUT_FIELDS, TickIO, io_to_record
from rtcontrol.runtime.tick import Tick
from rtcontrol.trajectory_file import load_trajectory

ROOT = Path(__file__).resolve().parents[1]
APP = load_config_dir(ROOT / "configs")
TS = APP.controller.period_s
CPR = APP.robot.drive.counts_per_rev
LINE_ARC = ROOT / "configs/trajectories/line_arc.toml"


def _inputs(io, k, mech, states, command=0, fresh=(1, 1, 1, 1), flags=0):
    io.cycle = k
    io.t_ns = k * round(TS * 1e9)
    io.q1M[:] = [round(q * CPR / (2 * math.pi)) * 2 * math.pi / CPR for q in mech.q]
    io.fresh[:] = list(fresh)
    io.drive_state[:] = [int(s) for s in states]
    io.fault_flags = flags
    io.command = int(command)


def _drives_after(request, states):
    if request == DriveRequest.ENABLE:
        return [DriveState.OPERATION_ENABLED] * 4
    if request in (DriveRequest.DISABLE, DriveRequest.QUICK_STOP):
        return [DriveState.SWITCH_ON_DISABLED] * 4
    return states


def simulate(n, script, traj=None, fault=None):
    """Run tick + mechanism for n cycles; script maps cycle -> command. Returns the records."""
    tick = Tick(APP.robot, APP.controller)
    mech = Mechanism(APP.robot, APP.robot.home)
    io = TickIO()
    states = [DriveState.SWITCH_ON_DISABLED] * 4
    tau = [0.0] * 4
    recs = []
    for k in range(1, n + 1):
        cmd = script.get(k, 0)
        io.payload = None   # a LOAD's trajectory, a START's move: only in their own cycle
        if cmd == Command.LOAD:
            io.payload = traj
        elif cmd == Command.START and tick.s.loaded is not None:
            io.payload = tick.plan_move(tick.s.x_hold, tick.s.loaded.start)
        fresh, flags, late = (1, 1, 1, 1), 0, 0
        if fault is not None:
            fresh, flags, *rest = fault(k)
            late = rest[0] if rest else 0
        _inputs(io, k, mech, states, cmd, fresh, flags)
        io.lateness_ns = late
        tick.step(io)
        recs.append(io_to_record(io))
        states = _drives_after(DriveRequest(io.request), states)
        mech.step(tau, TS)
        tau = list(io.tau_cmd) if states[0] == DriveState.OPERATION_ENABLED else [0.0] * 4
    return tick, np.array(recs)


@pytest.fixture(scope="module")
def run():
    traj = load_trajectory(LINE_ARC, TS)
    script = {3: Command.ENABLE, 10: Command.LOAD, 12: Command.START}
    from rtcontrol.core.trajectory import plan_point_to_point

    move = plan_point_to_point(APP.robot.home, traj.start, TS, APP.controller.move_speed,
                               APP.controller.move_rate)
    n = 12 + int((move.duration + traj.duration) / TS) + 400   # move-to-start, trajectory, hold
    tick, recs = simulate(n, script, traj)
    return traj, script, recs


def _replay(recs, traj, start=0):
    """A fresh tick fed the logged inputs (the LOAD replays the same trajectory)."""
    tick = Tick(APP.robot, APP.controller)
    tick.rerun_trajectory = traj
    if start:
        if recs[start - 1]["traj_phase"]:
            tick.s.loaded = traj   # what replay's rebuild from the log's trajectory text does
        tick.restore(recs[start - 1])
    out = []
    for rec in recs[start:]:
        io = tick.rerun_step(rec)
        out.append(io_to_record(io))
    return np.array(out)


def _same(a, b):
    for f in OUTPUT_FIELDS:
        x, y = np.asarray(a[f]), np.asarray(b[f])
        assert np.array_equal(x, y, equal_nan=True), f


def test_completes_trajectory_and_holds(run):
    traj, _, recs = run
    states = recs["state"]
    assert State.MOVING in states
    assert states[-1] == State.HOLDING and recs["reason"][-1] == 0
    np.testing.assert_allclose(recs["x_ref"][-1], traj.end, atol=1e-12)
    assert np.max(np.abs(recs["tau_cmd"])) <= APP.robot.drive.torque_limit


def test_same_inputs_same_outputs(run):
    traj, _, recs = run
    _same(recs, _replay(recs, traj))


def test_restore_from_any_record_continues_identically(run):
    traj, _, recs = run
    moving = np.flatnonzero(recs["state"] == State.MOVING)
    for start in (int(moving[0]) + 5, int(moving[len(moving) // 2])):
        _same(recs[start:], _replay(recs, traj, start))


def test_commands_out_of_state_are_refused():
    tick = Tick(APP.robot, APP.controller)
    mech = Mechanism(APP.robot, APP.robot.home)
    io = TickIO()
    states = [DriveState.SWITCH_ON_DISABLED] * 4
    for k, cmd in enumerate([Command.START, Command.PAUSE, Command.RESET, Command.DISABLE], start=1):
        _inputs(io, k, mech, states, cmd)
        tick.step(io)
        ok, msg = tick.reply
        assert not ok and "needs" in msg, (cmd, msg)
        assert io.state == State.IDLE and io.request == DriveRequest.DISABLE


def test_enable_refused_with_a_faulted_drive():
    tick = Tick(APP.robot, APP.controller)
    mech = Mechanism(APP.robot, APP.robot.home)
    io = TickIO()
    _inputs(io, 1, mech, [DriveState.SWITCH_ON_DISABLED] * 4)
    tick.step(io)
    _inputs(io, 2, mech, [DriveState.FAULT] + [DriveState.SWITCH_ON_DISABLED] * 3, Command.ENABLE)
    tick.step(io)
    assert not tick.reply[0]


@pytest.mark.parametrize("lost_at", [200, 450])
def test_lost_feedback_quick_stops_after_the_allowed_misses(lost_at):
    traj = load_trajectory(LINE_ARC, TS)
    n_miss = APP.controller.safety.max_missed_feedback

    def fault(k):
        return ((0, 1, 1, 1) if k >= lost_at else (1, 1, 1, 1)), 0

    _, recs = simulate(lost_at + 20, {3: Command.ENABLE, 10: Command.LOAD, 12: Command.START}, traj, fault)
    stop = int(np.flatnonzero(recs["reason"] != 0)[0]) + 1   # cycle numbers are 1-based
    assert recs["reason"][stop - 1] == Reason.FEEDBACK_LOST
    assert stop == lost_at + n_miss        # predicted for n_miss cycles, stopped on the next miss
    assert recs["request"][stop - 1] == DriveRequest.QUICK_STOP
    assert recs["state"][-1] == State.SAFE_STOPPED
    assert np.all(recs["tau_cmd"][stop - 1:] == 0.0)


def test_emcy_flag_stops_and_reset_returns_to_idle():
    def fault(k):
        return (1, 1, 1, 1), (int(Flag.EMCY) if 100 <= k < 110 else 0)

    tick, recs = simulate(200, {3: Command.ENABLE}, None, fault)
    assert recs["reason"][100 - 1] == Reason.EMCY_FAULT
    assert recs["state"][-1] == State.SAFE_STOPPED
    mech = Mechanism(APP.robot, APP.robot.home)
    io = TickIO()
    _inputs(io, 201, mech, [DriveState.SWITCH_ON_DISABLED] * 4, Command.RESET)
    tick.step(io)
    assert tick.reply[0] and io.state == State.IDLE and io.request == DriveRequest.FAULT_RESET


def test_misses_during_a_stall_are_bridged_until_the_stall_limit():
    """Frames missing in cycles the loop itself woke late are the process's stall, not lost
    frames: bridged up to max_stall_s, then stopped; on-time misses stop after max_missed."""
    late = round(2 * APP.controller.safety.late_wake_s * 1e9)
    limit = round(APP.controller.safety.max_stall_s / TS)

    def stall(k):
        return ((0, 0, 0, 0) if 300 <= k < 300 + n else (1, 1, 1, 1)), 0, (late if k >= 300 else 0)

    n = limit - 1
    _, recs = simulate(400, {3: Command.ENABLE}, None, stall)
    assert (recs["reason"] == 0).all() and recs["missed"].max() == n
    assert recs["state"][-1] == State.HOLDING
    n = limit + 5
    _, recs = simulate(400, {3: Command.ENABLE}, None, stall)
    stop = int(np.flatnonzero(recs["reason"] != 0)[0]) + 1
    assert recs["reason"][stop - 1] == Reason.FEEDBACK_LOST and stop == 300 + limit


def _drive(tick, mech, states, k, cmd=0, fresh=(1, 1, 1, 1), flags=0, late=0, arg=None):
    io = TickIO()
    if cmd == Command.LOAD:
        io.payload = arg
    _inputs(io, k, mech, states, cmd, fresh, flags)
    io.lateness_ns = late
    tick.step(io)
    return io


def test_enable_right_after_reset_is_refused_and_supervision_stays_on():
    tick = Tick(APP.robot, APP.controller)
    mech = Mechanism(APP.robot, APP.robot.home)
    off = [DriveState.SWITCH_ON_DISABLED] * 4
    on = [DriveState.OPERATION_ENABLED] * 4
    _drive(tick, mech, off, 1)
    _drive(tick, mech, off, 2, Command.ENABLE)
    _drive(tick, mech, on, 3)
    io = _drive(tick, mech, on, 4, flags=int(Flag.EMCY))
    assert io.reason == Reason.EMCY_FAULT
    k = 5
    while tick.s.state != State.SAFE_STOPPED:
        _drive(tick, mech, off, k)
        k += 1
    io = _drive(tick, mech, off, k, Command.RESET)
    assert tick.reply[0] and io.request == DriveRequest.FAULT_RESET
    _drive(tick, mech, off, k + 1, Command.ENABLE)
    assert not tick.reply[0] and "reset" in tick.reply[1]
    k += 2
    while tick.s.resetting:
        _drive(tick, mech, off, k)
        k += 1
    _drive(tick, mech, off, k, Command.ENABLE)
    assert tick.reply[0]
    _drive(tick, mech, on, k + 1)
    io = _drive(tick, mech, on, k + 2, flags=int(Flag.HEARTBEAT))
    assert io.reason == Reason.HEARTBEAT_LOST and io.request == DriveRequest.QUICK_STOP


def test_load_refused_while_paused_and_first_reason_kept():
    traj = load_trajectory(LINE_ARC, TS)
    tick, recs = simulate(300, {3: Command.ENABLE, 10: Command.LOAD, 12: Command.START,
                                200: Command.PAUSE}, traj)
    assert recs["state"][-1] == State.PAUSED
    mech = Mechanism(APP.robot, recs["x_true"][-1] if np.isfinite(recs["x_true"][-1]).all()
                     else APP.robot.home)
    on = [DriveState.OPERATION_ENABLED] * 4
    _drive(tick, mech, on, 301, Command.LOAD, arg=traj)
    assert not tick.reply[0]
    # a valid-feedback fault brakes; a later one does not replace the reason
    tick._safe_stop(Reason.FOLLOWING_ERROR)
    tick._safe_stop(Reason.SIGNAL)
    assert tick.s.reason == Reason.FOLLOWING_ERROR and tick.s.state == State.STOPPING and not tick.s.quick
    tick._safe_stop(Reason.FEEDBACK_LOST)          # but an untrusted feedback escalates
    assert tick.s.reason == Reason.FOLLOWING_ERROR and tick.s.quick and tick.s.state == State.DISABLING


def test_disable_during_enabling_never_enables():
    tick = Tick(APP.robot, APP.controller)
    mech = Mechanism(APP.robot, APP.robot.home)
    off = [DriveState.SWITCH_ON_DISABLED] * 4
    _drive(tick, mech, off, 1)
    _drive(tick, mech, off, 2, Command.ENABLE)
    on = [DriveState.SWITCHED_ON] * 4
    _drive(tick, mech, on, 3, Command.DISABLE)
    for k in range(4, 20):
        io = _drive(tick, mech, on, k)
        assert io.request != DriveRequest.ENABLE and io.tau_cmd == [0.0] * 4


def test_restore_from_every_record_with_misses_faults_and_reset():
    """Every record restores the tick exactly, also in the cycles around missing frames, a
    fault, the stop and the reset."""
    traj = load_trajectory(LINE_ARC, TS)

    def fault(k):
        if 120 <= k < 122:
            return (1, 0, 1, 1), 0
        if 300 <= k < 304:
            return (1, 1, 1, 1), int(Flag.EMCY)
        return (1, 1, 1, 1), 0

    script = {3: Command.ENABLE, 10: Command.LOAD, 12: Command.START, 360: Command.RESET}
    _, recs = simulate(420, script, traj, fault)
    assert Reason.EMCY_FAULT in recs["reason"] and State.SAFE_STOPPED in recs["state"]
    for k in range(1, len(recs)):
        tick = Tick(APP.robot, APP.controller)
        tick.rerun_trajectory = traj
        if (recs["command"][:k] == Command.LOAD).any():
            tick.s.loaded = traj
        tick.restore(recs[k - 1])
        io = tick.rerun_step(recs[k])
        _same(recs[k:k + 1], np.array([io_to_record(io)]))


def test_counters_saturate_instead_of_overflowing_the_record():
    """A drive silent for hours in SAFE_STOPPED must not overflow the u16 miss counters."""
    _, recs = simulate(20, {}, None)
    rec = recs[-1].copy()
    rec["missed"] = rec["missed_on_time"] = 65534
    rec["state"] = State.SAFE_STOPPED
    tick = Tick(APP.robot, APP.controller)
    tick.restore(rec)
    mech = Mechanism(APP.robot, APP.robot.home)
    for k in range(21, 24):
        io = _drive(tick, mech, [DriveState.SWITCH_ON_DISABLED] * 4, k, fresh=(0, 0, 0, 0))
        io_to_record(io)   # packs: no struct error
    assert io.missed == 65535 and io.missed_on_time == 65535
