"""Fault x state matrix: every emulator fault kind while HOLDING and while MOVING at speed, and
pairs of faults on different drives, in lockstep over the virtual bus.

Each run places its fault(s) relative to a cycle it reaches (from the loop's own thread, so the
placement is exact), lets the reaction play out, shuts down and reads the MCAP log back. Every
case asserts:
- the stop: its reason and the cycle it comes by, counted from the fault's first cycle (or no stop
  when the design bridges the fault);
- no torque step above max_torque_rate between cycles that command torque;
- while the feedback is fresh and no check fails, the estimate stays within a bound of the
  emulator's true pose derived from the geometry (quantisation plus the largest encoder error the
  fourth-encoder residual can leave unnoticed);
- after a stop the drives are disabled, and a quick stop commands no torque from its first cycle;
- the log is complete: one record per cycle, no gap, and the stop's event.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.config import load_config_dir
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.smallmath import null_jt
from rtcontrol.drivers.emulator import FaultSpec
from rtcontrol.runtime.events import REASON_TEXT, Command, Reason, State
from rtcontrol.runtime.io import DriveRequest, DriveState
from rtcontrol.runtime.replay import read_log
from rtcontrol.runtime.tick import QUICK_STOP_REASONS
from rtcontrol.system import System

ROOT = Path(__file__).resolve().parents[1]
APP = load_config_dir(ROOT / "configs")
KIN = Kinematics(APP.robot)
TS = APP.controller.period_s
SAFETY = APP.controller.safety
RPC = APP.robot.drive.rad_per_count
MISS = SAFETY.max_missed_feedback
HB = 1 + APP.bus.drive_heartbeat_timeout_ms // 2 + APP.bus.drive_heartbeat_ms // 2

# A short fast trajectory from home: a line at up to 0.15 m/s, then a half circle to rest.
FAST = """name = "fault matrix: line and arc"
start = [0.0, 0.0, 0.0]

[[segments]]
type = "line"
to = [0.06, 0.0]
psi = 0.03
v_end = 0.15

[[segments]]
type = "arc"
radius = 0.04
sweep_deg = 180.0
psi = 0.0
v_end = 0.0
"""
MOVING_AT = 260      # cycles after START: on the line, above 0.1 m/s
HOLDING_AT = 60      # cycles after HOLDING was reached
HORIZON = 120        # cycles observed after the fault's first cycle

# kind-specific spec, expected reason per state (None = bridged, no stop), cycles allowed
CASES = {
    "tpdo_drop_bridged": ([("tpdo_drop", 2, 0, {"cycles": MISS})], None, None, 0),
    "tpdo_drop": ([("tpdo_drop", 2, 0, {"cycles": 6})], Reason.FEEDBACK_LOST, Reason.FEEDBACK_LOST, MISS),
    "tpdo_delay": ([("tpdo_delay", 3, 0, {"cycles": 1, "delay": 1})], None, None, 0),
    "late_response_in_time": ([("late_response", 0, 0, {"cycles": 10, "delay_us": 500})], None, None, 0),
    "late_response": ([("late_response", 3, 0, {"cycles": 5, "delay_us": 1500})],
                      Reason.FEEDBACK_LOST, Reason.FEEDBACK_LOST, MISS),
    "encoder_jump": ([("encoder_jump", 1, 0, {"counts": 40})], Reason.DK_RESIDUAL, Reason.DK_RESIDUAL, 0),
    # at rest a frozen encoder reads what it would read anyway; moving, the residual sees it
    "encoder_freeze": ([("encoder_freeze", 4, 0, {"cycles": 40})], None, Reason.DK_RESIDUAL, 10),
    "drive_fault": ([("drive_fault", 4, 0, {"code": 0x2310})], Reason.EMCY_FAULT, Reason.EMCY_FAULT, 2),
    "heartbeat_stop": ([("heartbeat_stop", 1, 0, {})], Reason.HEARTBEAT_LOST, Reason.HEARTBEAT_LOST, HB),
    "bus_silence": ([("bus_silence", 0, 0, {"cycles": 10})],
                    Reason.FEEDBACK_LOST, Reason.FEEDBACK_LOST, MISS),
    # derating to 0.5 N m: holding needs far less; moving, the others carry the rest of the
    # wrench and the following error stays inside its limit (nothing to stop for)
    "torque_limit": ([("torque_limit", 2, 0, {"cycles": 80, "permille": 100})], None, None, 0),
    # pairs on different drives
    "drop_during_late": ([("tpdo_drop", 1, 0, {"cycles": 2}), ("late_response", 3, 1, {"cycles": 2,
                                                                                       "delay_us": 1500})],
                         Reason.FEEDBACK_LOST, Reason.FEEDBACK_LOST, MISS),
    "jump_during_drop": ([("tpdo_drop", 4, 0, {"cycles": 1}), ("encoder_jump", 2, 0, {"counts": 40})],
                         Reason.DK_RESIDUAL, Reason.DK_RESIDUAL, 1),
    "heartbeat_during_late": ([("late_response", 2, 0, {"cycles": 2, "delay_us": 1500}),
                               ("heartbeat_stop", 3, 0, {})],
                              Reason.HEARTBEAT_LOST, Reason.HEARTBEAT_LOST, HB),
}


def _spec(kind, node, offset, extra, at):
    p = dict(extra)
    cycles = p.pop("cycles", 1 if kind not in ("heartbeat_stop", "drive_fault") else 0)
    return FaultSpec(kind, cycle=at + offset, cycles=cycles, node=node, params=p)


def _wait(system, pred, timeout=120.0):
    end = time.monotonic() + timeout
    while not pred(system.loop.io):
        assert system.thread.is_alive(), "control loop ended"
        assert time.monotonic() < end, "timed out"
        time.sleep(0.002)


def run_case(tmp_path, faults, moving):
    """Returns (records, events, first fault cycle)."""
    traj_file = tmp_path / "fast.toml"
    traj_file.write_text(FAST)
    system = System(APP, emulator=True, lockstep=True, log_dir=tmp_path, emulator_config=APP.emulator)
    system.start()
    placed: dict[str, int] = {}
    try:
        _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est), 30)
        traj = system.load_trajectory(traj_file)
        assert system.loop.submit(Command.ENABLE, timeout=30)[0]
        _wait(system, lambda io: io.state == State.HOLDING, 30)
        if moving:
            assert system.loop.submit(Command.LOAD, traj, timeout=30)[0]
            assert system.loop.submit(Command.START, system.start_arg(), timeout=30)[0]
            _wait(system, lambda io: io.state == State.MOVING, 30)
        offset = MOVING_AT if moving else HOLDING_AT
        emu, loop = system.emulator, system.loop

        def place():   # in the loop thread, between two cycles: exact placement
            at = loop.cycles + offset
            emu.add_faults([_spec(*f, at) for f in faults])
            placed["at"] = at
        loop.stall_hook = place
        _wait(system, lambda io: "at" in placed, 30)
        _wait(system, lambda io: io.cycle > placed["at"] + HORIZON, 60)
    finally:
        problems = system.shutdown()
    assert not problems, problems
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    log = read_log(files[0])
    first = placed["at"] + min(f[2] for f in faults)
    return log.records, log.events, first


def _estimate_bound(x):
    """Per coordinate: twice the least-squares image of half a count on every drive, plus the
    image of the largest single-drive encoder error the residual check lets pass
    (|n_i e_i| <= max_residual_counts)."""
    J = np.array(KIN.jacobian(*x))
    P = np.linalg.pinv(J)
    n = np.abs(np.array(null_jt(J.tolist())))
    hidden = SAFETY.max_residual_counts / n.min() * RPC
    return 2.0 * np.abs(P).sum(axis=1) * 0.5 * RPC + np.abs(P).max(axis=1) * hidden


@pytest.mark.parametrize("moving", [False, True], ids=["holding", "moving"])
@pytest.mark.parametrize("case", list(CASES))
def test_fault_in_state(tmp_path, case, moving):
    faults, when_holding, when_moving, within = CASES[case]
    expected = when_moving if moving else when_holding
    recs, events, first = run_case(tmp_path, faults, moving)
    cyc = recs["cycle"].astype(int)

    # the log: one record per cycle from the first, no gap
    assert cyc[0] == 1 and np.all(np.diff(cyc) == 1)
    i0 = int(np.flatnonzero(cyc == first)[0])
    state_before = recs["state"][i0 - 1]
    assert state_before == (State.MOVING if moving else State.HOLDING)
    if moving:   # at speed when the fault comes
        assert np.hypot(*recs["xd_ref"][i0 - 1][:2]) > 0.1

    stopped = np.flatnonzero((recs["reason"] != 0) & (recs["reason"] != Reason.SIGNAL))
    if expected is None:
        assert not len(stopped) or recs["reason"][stopped[0]] == Reason.SIGNAL, \
            Reason(int(recs["reason"][stopped[0]])).name
        end = len(recs)
    else:
        assert len(stopped), "no safe stop"
        s = int(stopped[0])
        reason = Reason(int(recs["reason"][s]))
        if expected != "any":
            assert reason == expected, reason.name
        assert 0 <= s - i0 <= within, (s - i0, within)
        assert any(e["message"] == f"safe stop: {REASON_TEXT[reason]}" and e["cycle"] == cyc[s]
                   for e in events)
        # drives off at the end; a quick stop commands no torque from its first cycle
        assert recs["state"][-1] == State.SAFE_STOPPED
        assert all(int(d) != DriveState.OPERATION_ENABLED for d in recs["drive_state"][-1])
        if int(reason) in QUICK_STOP_REASONS:
            assert np.all(recs["tau_cmd"][s:] == 0.0)
            assert np.all(recs["request"][s:] != DriveRequest.ENABLE)
        end = s

    # no torque step above the limit between two cycles that both command torque
    on = recs["request"] == DriveRequest.ENABLE
    both = on[1:] & on[:-1]
    step = np.abs(np.diff(recs["tau_cmd"], axis=0)).max(axis=1)
    assert np.all(step[both] <= SAFETY.max_torque_rate * TS * (1 + 1e-9)), step[both].max()

    # the estimate while the feedback is fresh and trusted, up to the stop
    ok = recs["fresh"].all(axis=1) & (recs["verdict"] == 0) & (recs["quick"] == 0)
    ok &= recs["state"] != State.IDLE
    for k in np.flatnonzero(ok[:end]):
        err = np.abs(recs["x_est"][k] - recs["x_true"][k])
        assert np.all(err <= _estimate_bound(recs["x_true"][k])), (int(cyc[k]), err)
