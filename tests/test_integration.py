"""Full runs: controller and emulated drives on python-can's virtual bus, in lockstep.

Every frame crosses a real python-can bus; the emulator decodes them with its own object
dictionary. Lockstep (design.md 9): a fake clock advances one period per cycle and the transport
waits on "the emulator has answered SYNC k" instead of a deadline, so no outcome depends on the
machine's speed. The MCAP log the run wrote is read back and is what the assertions look at.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.config import load_config_dir
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.drivers.master import StartupError
from rtcontrol.runtime.events import Command, Reason, State
from rtcontrol.runtime.io import DriveState
from rtcontrol.runtime.replay import read_log
from rtcontrol.system import System

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
PAPER = CONFIGS / "trajectories/paper_spiral_arc.toml"
APP = load_config_dir(CONFIGS)
KIN = Kinematics(APP.robot)
HALF_COUNT = 0.5 * APP.robot.drive.rad_per_count


def _wait(system, pred, timeout=120.0):
    end = time.monotonic() + timeout
    while not pred(system.loop.io):
        assert system.thread.is_alive(), "control loop ended"
        assert time.monotonic() < end, "timed out"
        time.sleep(0.002)


def run(tmp_path, *, controller=None, faults=(), trajectory=PAPER, stop_after=None, emulator=None,
        app=None):
    """Enable, follow the trajectory, disable; returns (records, system)."""
    app = app or APP
    emu = dict(APP.emulator or {})
    emu.update(emulator or {})
    if faults:
        emu["fault"] = [dict(f) for f in faults]
    system = System(app, emulator=True, lockstep=True, log_dir=tmp_path, emulator_config=emu,
                    controller=controller)
    system.start()
    try:
        _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est), 30)
        traj = system.load_trajectory(trajectory)
        assert system.loop.submit(Command.ENABLE, timeout=30)[0]
        _wait(system, lambda io: io.state == State.HOLDING, 30)
        assert system.loop.submit(Command.LOAD, traj, timeout=30)[0]
        assert system.loop.submit(Command.START, system.start_arg(), timeout=30)[0]
        _wait(system, lambda io: io.state == State.MOVING, 30)
        _wait(system, lambda io: io.state in (State.HOLDING, State.SAFE_STOPPED)
              or (stop_after is not None and io.cycle >= stop_after))
        if system.loop.io.state == State.HOLDING:
            assert system.loop.submit(Command.DISABLE, timeout=30)[0]
            _wait(system, lambda io: io.state == State.IDLE, 30)
        else:
            _wait(system, lambda io: io.state == State.SAFE_STOPPED, 30)
            c = system.loop.io.cycle
            _wait(system, lambda io: io.cycle > c + 20, 30)   # a few cycles with the drives off
    finally:
        problems = system.shutdown()
    assert not problems, problems
    files = sorted(Path(tmp_path).glob("*.mcap"))
    assert len(files) == 1
    return read_log(files[0]).records, system


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    return run(tmp_path_factory.mktemp("paper"))[0]


def _moving(recs):
    return recs[recs["state"] == State.MOVING]


def test_paper_trajectory_completes(paper_run):
    recs = paper_run
    assert State.MOVING in recs["state"]
    assert (recs["reason"][:-1] == 0).all()           # only the final shutdown sets a reason
    assert recs["state"][-1] == State.SAFE_STOPPED and recs["reason"][-1] == Reason.SIGNAL
    assert recs["fresh"].all()                          # lockstep: no frame may be missing
    assert (recs["state"] == State.MOVING).sum() * APP.controller.period_s == pytest.approx(6.834, abs=0.01)


def test_estimate_matches_true_pose_within_quantisation_bound(paper_run):
    """Bound: each measured angle is within half a count of the true one, so the least-squares
    pose error is at most |J1^+|_inf-row-sums x half a count per coordinate (computed at the true
    pose); the estimator's own dynamics may add as much again (factor 2)."""
    m = _moving(paper_run)
    err = m["x_est"] - m["x_true"]
    for k in range(0, len(m), 25):
        J = np.array(KIN.jacobian(*m["x_true"][k]))
        P = np.linalg.pinv(J)
        bound = 2.0 * np.abs(P).sum(axis=1) * HALF_COUNT
        assert np.all(np.abs(err[k]) <= bound), (k, err[k], bound)
    # and on average well inside it (robot.md 6: ~6.4 um RMS floor)
    assert np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1))) < 12e-6


def test_torques_in_limits_and_wrench_reproduced(paper_run):
    recs = paper_run
    lim = APP.robot.drive.torque_limit
    assert np.abs(recs["tau_cmd"]).max() <= lim
    m = _moving(recs)
    for k in range(0, len(m), 50):
        J = np.array(KIN.jacobian(*m["x_est"][k]))
        np.testing.assert_allclose(J.T @ m["tau_cmd"][k], m["wrench"][k], atol=1e-9)
        if not m["saturated"][k]:
            assert m["preload"][k] == pytest.approx(APP.controller.preload)


def test_drives_apply_what_was_commanded(paper_run):
    """Cycle k's command is latched at SYNC k+1 and acts until SYNC k+2, so the torque actual the
    drive samples at SYNC k+2 is it, quantised to 1 per mille of the rated torque."""
    m = _moving(paper_run)
    step = APP.robot.drive.rated_torque_motor * APP.robot.drive.gear_ratio / 1000.0
    applied = m["tau_actual"][2:]
    commanded = m["tau_cmd"][:-2]
    assert np.abs(applied - commanded).max() <= 0.5 * step + 1e-9


def test_preload_as_configured(tmp_path):
    """Holding with a configured preload: the torques carry it along n, and nothing moves."""
    from dataclasses import replace

    app = replace(APP, controller=replace(APP.controller, preload=0.3))
    system = System(app, emulator=True, lockstep=True, log_dir=tmp_path, emulator_config=APP.emulator)
    system.start()
    try:
        _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est), 30)
        assert system.loop.submit(Command.ENABLE, timeout=30)[0]
        _wait(system, lambda io: io.state == State.HOLDING and io.state_cycles > 200, 30)
        io = system.loop.io
        J = np.array(KIN.jacobian(*io.x_est))
        n = np.linalg.svd(J.T)[2][-1]
        assert abs(n @ np.array(io.tau_cmd)) == pytest.approx(0.3, abs=1e-9)
        assert abs(io.x_est[0]) < 1e-4 and abs(io.x_est[1]) < 1e-4   # the preload moved nothing
    finally:
        system.shutdown()


FAULTS = [
    # (fault, expected reason, max cycles from the fault's first cycle to the stop)
    ({"kind": "tpdo_drop", "node": 2, "cycle": 1200, "cycles": 5}, Reason.FEEDBACK_LOST, 3),
    ({"kind": "bus_silence", "cycle": 1200, "cycles": 10}, Reason.FEEDBACK_LOST, 3),
    ({"kind": "late_response", "node": 3, "cycle": 1200, "cycles": 10, "delay_us": 1900},
     Reason.FEEDBACK_LOST, 3),
    ({"kind": "encoder_jump", "node": 1, "cycle": 1200, "counts": 40}, Reason.DK_RESIDUAL, 2),
    ({"kind": "drive_fault", "node": 4, "cycle": 1200, "code": 0x2310}, Reason.EMCY_FAULT, 2),
    ({"kind": "heartbeat_stop", "node": 1, "cycle": 1200},
     Reason.HEARTBEAT_LOST, 1 + APP.bus.drive_heartbeat_timeout_ms // 2 + APP.bus.drive_heartbeat_ms // 2),
]


@pytest.mark.parametrize("fault,reason,within", FAULTS, ids=[f[0]["kind"] for f in FAULTS])
def test_fault_leads_to_safe_stop(tmp_path, fault, reason, within):
    recs, _ = run(tmp_path, faults=[fault])
    stopped = np.flatnonzero(recs["reason"] != 0)
    assert len(stopped), "no safe stop"
    first = recs[stopped[0]]
    assert Reason(int(first["reason"])) == reason
    assert fault["cycle"] <= int(first["cycle"]) <= fault["cycle"] + within
    end = recs[-1]
    assert end["state"] == State.SAFE_STOPPED
    assert all(int(s) != DriveState.OPERATION_ENABLED for s in end["drive_state"])
    assert np.all(recs["tau_cmd"][stopped[0] + 1:] == 0.0) or reason not in (
        Reason.FEEDBACK_LOST, Reason.DK_RESIDUAL, Reason.EMCY_FAULT, Reason.HEARTBEAT_LOST)


def test_short_frame_loss_is_bridged(tmp_path):
    """Two missing TPDOs (max_missed_feedback) are predicted from the model, not a stop."""
    n = APP.controller.safety.max_missed_feedback
    recs, _ = run(tmp_path, faults=[{"kind": "tpdo_drop", "node": 2, "cycle": 1200, "cycles": n}])
    assert (recs["reason"][:-1] == 0).all()
    assert recs["missed"].max() == n


def test_drive_that_never_boots_is_a_clear_startup_error(tmp_path):
    emu = dict(APP.emulator or {})
    emu["nodes"] = {"ids": [1, 2, 3, 5]}
    system = System(APP, emulator=True, lockstep=True, log_dir=tmp_path, emulator_config=emu)
    with pytest.raises(StartupError) as exc:
        system.start()
    assert "node 4" in str(exc.value)
