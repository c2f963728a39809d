"""The controller and the drive emulator as separate processes at a 1 ms period over SocketCAN.

The VM profile scaled to 1 ms by `rtcontrol.scripted_run.write_period_config` (the same scaling
as tests/test_period_1ms.py: feedback deadline, sync window, interpolation period, bridged
cycles, late-wake threshold). Under software emulation neither process keeps a 1 ms period (a
frame takes 1-100 ms there), so this checks behaviour that must hold at any speed, never timing:
the drives are configured for 1 ms over SDO, the loop runs and the drives answer its SYNCs, no
RPDO1 enables a drive or carries torque (nothing was enabled), both processes exit cleanly on
SIGTERM and the log is complete and says 1 ms. No trajectory is loaded or followed here: planning
and checking one at 1 ms takes the emulated guest minutes (the motion at 1 ms is covered in
lockstep by tests/test_period_1ms.py and in real time by `tools/bench pairs`).
"""

from __future__ import annotations

import json
import shutil
import struct
import tomllib
from dataclasses import dataclass, field
from typing import Any

import pytest
from socketcan_frames import (
    RPDO1_BASE,
    SYNC_ID,
    TPDO1_BASE,
    Capture,
    decode_rpdo1,
    is_enable_operation,
)
from socketcan_rig import NODES, LogContents, RigRun

from rtcontrol.scripted_run import write_period_config

pytestmark = pytest.mark.socketcan

PERIOD_US = 1000


@dataclass
class Run1ms:
    rig: RigRun
    status: dict[str, Any] = field(default_factory=dict)
    daemon_rc: int | None = None
    emulator_rc: int | None = None
    sigterm_mark: int = 0
    capture: Capture | None = None
    log: LogContents | None = None


@pytest.fixture(scope="module")
def run(rig_factory) -> Run1ms:
    rig = rig_factory("period_1ms")
    scaled = write_period_config(rig.config, rig.workdir / "config-1ms", PERIOD_US)
    shutil.rmtree(rig.config)
    scaled.rename(rig.config)
    out = Run1ms(rig)
    rig.start_candump()
    rig.start_emulator()
    rig.start_daemon()
    out.status = rig.wait_cycles(40)
    out.sigterm_mark = rig.capture_mark()
    out.daemon_rc = rig.stop(rig.daemon)
    out.emulator_rc = rig.stop(rig.emulator)
    rig.stop(rig.candump)
    out.capture = rig.capture()
    out.log = LogContents(rig.mcap_files())
    return out


def _sdo_writes(capture: Capture, node: int, index: int, sub: int) -> list[int]:
    """Values of expedited SDO downloads of (index, sub) to a node (4-byte: command 0x23)."""
    values = []
    for f in capture.frames:
        if f.is_std(0x600 + node, 8) and f.data[0] == 0x23 and f.data[1:4] == struct.pack("<HB", index, sub):
            values.append(struct.unpack("<I", f.data[4:8])[0])
    return values


def test_the_drives_are_configured_for_1ms(run: Run1ms) -> None:
    assert run.capture is not None
    bus = tomllib.loads((run.rig.config / "bus.toml").read_text())["timing"]
    assert bus["period_us"] == PERIOD_US
    for n in NODES:
        assert _sdo_writes(run.capture, n, 0x1006, 0)[-1:] == [PERIOD_US], f"node {n}: 0x1006"
        assert _sdo_writes(run.capture, n, 0x1007, 0)[-1:] == [bus["sync_window_us"]], f"node {n}: 0x1007"


def test_the_loop_runs_and_every_drive_answers_its_syncs(run: Run1ms) -> None:
    assert run.capture is not None
    frames = run.capture.frames[:run.sigterm_mark]
    syncs = [f for f in frames if f.is_std(SYNC_ID)]
    assert len(syncs) >= 40, len(syncs)
    first_sync = syncs[0].index
    for n in NODES:
        answers = [f for f in frames if f.is_std(TPDO1_BASE + n, 8) and f.index > first_sync]
        assert answers, f"node {n} never answered a SYNC"


def test_nothing_enables_a_drive_or_drives_torque(run: Run1ms) -> None:
    assert run.status.get("state") in ("IDLE", "SAFE_STOPPED"), run.status
    assert run.capture is not None
    for n in NODES:
        rpdo = [decode_rpdo1(f.data) for f in run.capture.frames if f.is_std(RPDO1_BASE + n, 4)]
        assert rpdo, f"node {n}: no RPDO1"
        assert all(r.target_torque == 0 and not is_enable_operation(r.controlword) for r in rpdo), \
            f"node {n}: {[r for r in rpdo if r.target_torque or is_enable_operation(r.controlword)][:3]}"


def test_both_processes_exit_cleanly_and_the_log_says_1ms(run: Run1ms) -> None:
    assert run.daemon_rc == 0, f"daemon exit {run.daemon_rc}\n{run.rig.describe()}"
    assert run.emulator_rc == 0, f"emulator exit {run.emulator_rc}\n{run.rig.describe()}"
    log = run.log
    assert log is not None and log.paths and all(log.with_summary), log and log.paths
    # metadata values are JSON (log version 2): the file's text as a JSON string
    controller = tomllib.loads(json.loads(log.metadata["config"]["controller.toml"]))
    assert controller["loop"]["period_s"] == PERIOD_US * 1e-6
    cycles = [c for c, _, _ in log.cycles]
    assert len(cycles) >= 40 and all(b > a for a, b in zip(cycles, cycles[1:], strict=False))
    dropped = [s.get("dropped", 0) for s in log.stats]
    assert all(d == 0 for d in dropped), f"the writer dropped records: {dropped}"
