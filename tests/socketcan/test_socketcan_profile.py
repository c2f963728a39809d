"""A non-default drive profile end to end on SocketCAN: `rtcontrol scan` and then `rtcontrol run`
against `rtcontrol emulate` impersonating the Technosoft iPOS profile (no SYNC counter, node
guarding instead of a heartbeat consumer, no 0x6076/0x6072/0x6073, no factor group), in separate
processes with candump recording the bus.

Checked on the recorded frames: the scan put only SDO upload requests (and no NMT command) on the
bus; the controller's SYNC carries no counter byte; it sends node-guarding requests to every
drive, which answer them; the trajectory runs with the drives enabled and both processes exit 0.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass, field
from typing import Any

import pytest
from socketcan_frames import Capture
from socketcan_rig import NODES, RigRun

pytestmark = pytest.mark.socketcan

PROFILE = "ipos"


@dataclass
class ProfileRun:
    rig: RigRun
    scan: dict[str, Any] = field(default_factory=dict)
    scan_rc: int | None = None
    scan_span: tuple[int, int] = (0, 0)
    status_done: dict[str, Any] = field(default_factory=dict)
    daemon_rc: int | None = None
    emulator_rc: int | None = None
    capture: Capture | None = None


@pytest.fixture(scope="module")
def run(rig_factory) -> ProfileRun:
    rig = rig_factory("profile_run")
    with (rig.config / "bus.toml").open("a") as f:
        f.write(f'\n[drives]\nprofile = "{PROFILE}"\n')
    with (rig.config / "emulator.toml").open("a") as f:
        f.write(f'\n[drive]\nprofile = "{PROFILE}"\n')
    out = ProfileRun(rig)
    rig.start_candump()
    rig.start_emulator()
    start = rig.capture_mark()
    proc = subprocess.run(rig.rtcontrol("scan", "--interface", "socketcan", "--channel", rig.channel,
                                        "--nodes", "1-8", "--json", "--listen", "1", "--sdo-timeout", "2",
                                        "--config", str(rig.config)),
                          capture_output=True, text=True, timeout=600, env=rig.env())
    out.scan_rc = proc.returncode
    out.scan = json.loads(proc.stdout) if proc.stdout.strip() else {"stderr": proc.stderr}
    out.scan_span = (start, rig.capture_mark())
    rig.start_daemon()
    trajectory = rig.config / "trajectories" / "out_and_back.toml"
    rig.load_ok(trajectory)
    rig.enable()
    rig.wait_state("HOLDING")
    rig.ctl_ok("start")
    out.status_done = rig.wait_state("HOLDING")
    rig.wait_cycles(3)
    out.daemon_rc = rig.stop(rig.daemon)
    out.emulator_rc = rig.stop(rig.emulator)
    rig.stop(rig.candump)
    out.capture = rig.capture()
    return out


def test_scan_finds_the_ipos_drives_and_writes_nothing(run: ProfileRun) -> None:
    assert run.scan_rc == 0, run.scan
    nodes = run.scan["nodes"]
    assert [n["node"] for n in nodes] == list(NODES)
    assert all(n["profile"] == PROFILE and n["verdict"] == "ok" for n in nodes), nodes
    assert all(any(s["object"] == "0x100C:00" for s in n["steps"]) for n in nodes)
    assert run.capture is not None
    a, b = run.scan_span
    during = run.capture.frames[a:b]
    requests = [f for f in during if not f.extended and 0x600 < f.can_id <= 0x67F]
    assert requests and all(f.data[0] == 0x40 for f in requests), [str(f) for f in requests[:5]]
    assert not [f for f in during if f.is_std(0x000)], "scan sent an NMT command"


def test_profile_runs_end_to_end_without_sync_counter_and_with_guarding(run: ProfileRun) -> None:
    rig = run.rig
    assert run.daemon_rc == 0, f"daemon exit {run.daemon_rc}\n{rig.describe()}"
    assert run.emulator_rc == 0, f"emulator exit {run.emulator_rc}\n{rig.describe()}"
    assert run.status_done["reason"] in ("NONE", None), run.status_done
    assert run.capture is not None
    frames = run.capture.frames[run.scan_span[1]:]
    syncs = [f for f in frames if not f.extended and not f.remote and f.can_id == 0x080]
    assert len(syncs) > 20 and all(f.dlc == 0 for f in syncs), sorted({f.dlc for f in syncs})
    for n in NODES:
        requests = [f for f in frames if f.remote and f.can_id == 0x700 + n]
        answers = [f for f in frames if f.is_std(0x700 + n, 1)]
        assert len(requests) > 5, f"node {n}: {len(requests)} guard requests"
        toggles = {f.data[0] & 0x80 for f in answers if f.data[0] & 0x7F == 0x05}
        assert toggles == {0x00, 0x80}, f"node {n}: guard answers {toggles}"
        enabled = [f for f in frames if f.is_std(0x180 + n, 8) and f.data[0] & 0x6F == 0x27]
        assert enabled, f"node {n} never operation enabled"
