"""Every shipped drive profile, end to end in lockstep over python-can's virtual bus: the emulator
impersonates the profile (its EDS and nothing else, its units and quirks), the master starts the
drives up from EDS + profile, the paper trajectory runs for a while, and the supervision the drives
hold afterwards is read from the emulator's object dictionary and compared with what the profile
and the EDS say (computed here from the files, not from the plan)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import canopen
import numpy as np
import pytest

from rtcontrol.config import load_config_dir
from rtcontrol.drivers.emulator.drive import EMCY_SYNC_LENGTH
from rtcontrol.drivers.profile import load_profile, shipped_profiles
from rtcontrol.runtime.events import Reason, State
from rtcontrol.runtime.replay import read_log
from rtcontrol.runtime.tick import Command
from rtcontrol.system import System

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
PAPER = CONFIGS / "trajectories/paper_spiral_arc.toml"
APP = load_config_dir(CONFIGS)
MOVING_CYCLES = 400          # 0.8 s of the paper trajectory: enough to move every joint


def _wait(system, pred, timeout=60.0):
    end = time.monotonic() + timeout
    while not pred(system.loop.io):
        assert system.thread.is_alive(), "control loop ended"
        assert time.monotonic() < end, "timed out"
        time.sleep(0.002)


def _eds_entry(od, index, sub=0):
    if index not in od:
        return None
    obj = od[index]
    if isinstance(obj, canopen.objectdictionary.ODVariable):
        return obj if sub == 0 else None
    return obj[sub] if sub in obj else None


def expected_supervision(name: str) -> dict[tuple[int, int], int]:
    """What the drive must hold after start-up, from the profile file and its EDS alone: the first
    method of the profile whose objects exist and whose value the EDS limits admit, then the RPDO
    event timer when listed."""
    prof = load_profile(name)
    od = canopen.import_od(str(prof.eds), 1)
    bus = APP.bus
    hb_value = (bus.controller_id << 16) | bus.controller_heartbeat_timeout_ms
    out: dict[tuple[int, int], int] = {}
    for m in prof.supervision.methods:
        if m == "heartbeat":
            var = _eds_entry(od, 0x1016, 1)
            if var is not None and (var.max is None or hb_value <= var.max):
                out[(0x1016, 1)] = hb_value
                break
        if m == "guarding" and _eds_entry(od, 0x100C) is not None:
            # never shorter than a cycle; the life time at least the controller heartbeat timeout
            guard = max(prof.supervision.guard_time_ms, math.ceil(bus.period_us / 1000))
            out[(0x100C, 0)] = guard
            out[(0x100D, 0)] = max(prof.supervision.life_time_factor,
                                   math.ceil(bus.controller_heartbeat_timeout_ms / guard))
            out[(0x1017, 0)] = 0            # heartbeat producer off: the drive answers guarding
            break
    if "rpdo_timer" in prof.supervision.methods and _eds_entry(od, 0x1400, 5) is not None:
        out[(0x1400, 5)] = bus.rpdo_timeout_ms
    return out


def run_profile(name: str, tmp_path: Path):
    system = System(APP, emulator=True, lockstep=True, log_dir=tmp_path, drive_profile=name)
    system.start()
    emu = system.emulator
    try:
        held = {d.node_id: {k: d.value(*k) for k in expected_supervision(name)} for d in emu.drives}
        _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est))
        traj = system.load_trajectory(PAPER)
        assert system.loop.submit(Command.ENABLE, timeout=30)[0]
        _wait(system, lambda io: io.state == State.HOLDING)
        assert system.loop.submit(Command.LOAD, traj, timeout=30)[0]
        assert system.loop.submit(Command.START, system.start_arg(), timeout=30)[0]
        _wait(system, lambda io: io.state == State.MOVING)
        c0 = system.loop.io.cycle
        _wait(system, lambda io: io.cycle >= c0 + MOVING_CYCLES or io.state != State.MOVING)
        sync_errors = [(d.node_id, d.sync_rejected, EMCY_SYNC_LENGTH in d._errors) for d in emu.drives]
        report = system.startup_report
        report.comm_writes = [s.comm_writes for s in system.master.setups]
    finally:
        problems = system.shutdown()
    assert not problems, problems
    files = sorted(Path(tmp_path).glob("*.mcap"))
    assert len(files) == 1
    return read_log(files[0]).records, report, held, sync_errors


@pytest.mark.parametrize("name", shipped_profiles())
def test_profile_starts_up_and_runs_the_paper_trajectory(name, tmp_path):
    recs, report, held, sync_errors = run_profile(name, tmp_path)
    want = expected_supervision(name)
    assert want, f"profile {name} configures no supervision"
    for nid, values in held.items():
        assert values == want, (nid, values, want)
    # every SYNC the loop sent was one the drives accept (counter byte only where all have 0x1019)
    assert all(rejected == 0 and not flagged for _, rejected, flagged in sync_errors), sync_errors
    moving = recs[recs["state"] == State.MOVING]
    assert len(moving) >= MOVING_CYCLES - 1
    assert moving["fresh"].all()
    # no stop of its own: the only reason is the shutdown that ended the run
    assert set(np.unique(recs["reason"])) <= {0, int(Reason.SIGNAL)}
    assert (moving["reason"] == 0).all()
    # position scaling and zero offset right for this drive: the estimate is the true pose
    # (quantisation-level error), and the robot follows the reference
    err = np.abs(moving["x_est"][:, :2] - moving["x_true"][:, :2])
    assert err.max() < 1e-4
    track = np.abs(moving["x_true"][:, :2] - moving["x_ref"][:, :2])
    assert track.max() < 2e-3
    assert np.ptp(moving["x_true"][:, 0]) > 1e-3 or np.ptp(moving["x_true"][:, 1]) > 1e-3
    assert set(report.supervision) == {1, 2, 3, 4}
    # a communication reset replays the set-up, including the producer switched off for guarding
    for writes in report.comm_writes:
        keys = [(i, s) for i, s, _ in writes]
        assert (0x1016, 1) in keys or (0x100C, 0) in keys
        if (0x100C, 0) in want:
            assert writes[-1] == (0x1017, 0, b"\x00\x00")
