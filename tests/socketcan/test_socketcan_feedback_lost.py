"""Killing the emulator process mid-run: the controller stops safely with "feedback lost".

The drives vanish at once (SIGKILL to the emulator's process group: no EMCY, no last frame), as
when a cable comes off. The controller, a separate process on the same SocketCAN interface, must
notice the missing TPDO1s, stop with reason FEEDBACK_LOST (quick stop and disable: there is no
valid feedback to brake along the path), keep cycling in SAFE_STOPPED, and on SIGTERM close an
MCAP log that is complete: footer and summary written, every cycle from the first to the last
recorded, the stop in its events.

VM profile (vm_profile/): a 200 ms period, feedback lost after max_missed_feedback = 2 cycles.
The test checks behaviour, never timing.
"""

from __future__ import annotations

import os
import signal
import tomllib
from dataclasses import dataclass, field
from typing import Any

import pytest
from socketcan_frames import Capture, check_cycles, is_enable_operation
from socketcan_rig import NODES, PROFILE, SYNC_OVERFLOW, LogContents, RigRun

pytestmark = pytest.mark.socketcan

STATE_SAFE_STOPPED = 7     # rtcontrol.runtime.events.State, as stored in /cycle
REASON_FEEDBACK_LOST = 3   # rtcontrol.runtime.events.Reason


@dataclass
class KillRun:
    rig: RigRun
    state_at_kill: str = ""
    stopped: dict[str, Any] = field(default_factory=dict)
    after: dict[str, Any] = field(default_factory=dict)
    daemon_rc: int | None = None
    emulator_rc: int | None = None
    sigterm_mark: int = 0
    capture: Capture | None = None
    log: LogContents | None = None


@pytest.fixture(scope="module")
def killed(rig_factory) -> KillRun:
    rig = rig_factory("emulator_killed")
    out = KillRun(rig)
    rig.start_candump()
    rig.start_emulator()
    rig.start_daemon()
    rig.load_ok(rig.config / 'trajectories' / 'out_and_back.toml')
    rig.enable()
    rig.wait_state("HOLDING")
    rig.ctl_ok("start")
    assert rig.emulator is not None
    out.state_at_kill = rig.status()["state"]
    os.killpg(rig.emulator.pid, signal.SIGKILL)
    out.emulator_rc = rig.emulator.wait(60)
    out.stopped = rig.wait_state("SAFE_STOPPED")
    # The loop goes on cycling after the stop (watchdog, status): a few more cycles.
    out.after = rig.wait_cycles(3)
    out.sigterm_mark = rig.capture_mark()
    out.daemon_rc = rig.stop(rig.daemon)
    rig.stop(rig.candump)
    out.capture = rig.capture()
    out.log = LogContents(rig.mcap_files())
    return out


def test_controller_stops_with_feedback_lost(killed: KillRun) -> None:
    assert killed.emulator_rc == -signal.SIGKILL
    assert killed.state_at_kill in ("MOVING", "HOLDING"), killed.state_at_kill
    assert killed.stopped["reason"] == "FEEDBACK_LOST", killed.stopped
    assert killed.after["state"] == "SAFE_STOPPED" and killed.after["reason"] == "FEEDBACK_LOST"
    assert killed.after["cycle"] > killed.stopped["cycle"]
    assert killed.daemon_rc == 0, f"daemon exit {killed.daemon_rc}\n{killed.rig.describe()}"


def _profile_limit_cycles() -> int:
    """Cycles the loop bridges missing feedback before it stops: max_missed_feedback for frames
    missing while the loop woke on time, max_stall_s / period when it woke late (design.md 4)."""
    cfg = tomllib.loads((PROFILE / "controller.toml").read_text())
    period = cfg["loop"]["period_s"]
    safety = cfg["safety"]
    return max(safety["max_missed_feedback"], round(safety["max_stall_s"] / period))


def test_bus_shows_the_answers_stop_and_the_controller_disable(killed: KillRun) -> None:
    assert killed.capture is not None
    report = check_cycles(killed.capture, NODES, SYNC_OVERFLOW, emulator_killed=True,
                          end=killed.sigterm_mark)
    last_answer = max(k for n in NODES for k, _ in report.tpdo1[n])
    assert last_answer < len(report.cycles) - 3, "the drives went on answering"
    limit = _profile_limit_cycles()
    for n in NODES:
        rpdo = report.rpdo1[n]
        assert any(is_enable_operation(r.controlword) for _, r in rpdo), f"node {n} never enabled"
        # The last cycle with 'enable operation' comes within the bridging limit (+1 for the stop
        # cycle, +1 for an answer that came after the deadline); from then on to SIGTERM no
        # enable and no torque.
        last_enabled = max(k for k, r in rpdo if is_enable_operation(r.controlword))
        assert last_enabled <= last_answer + limit + 2, (n, last_answer, last_enabled, limit)
        tail = [r for k, r in rpdo if k > last_enabled]
        assert tail, f"node {n}: no RPDO1 after the stop"
        assert all(r.target_torque == 0 for r in tail), [(hex(r.controlword), r.target_torque) for r in tail]


def test_mcap_log_is_complete(killed: KillRun) -> None:
    log = killed.log
    assert log is not None and log.paths, f"no MCAP file in {killed.rig.logs}"
    assert all(log.with_summary), f"a file without footer/summary: {log.paths}"
    texts = log.event_texts()
    assert any("feedback lost" in t for t in texts), texts
    cycles = [c for c, _, _ in log.cycles]
    assert cycles, "no /cycle messages"
    assert cycles == list(range(cycles[0], cycles[0] + len(cycles))), "cycles missing from the log"
    # The log reaches past the stop: SAFE_STOPPED with FEEDBACK_LOST recorded, up to the cycle
    # the status reported after the stop.
    stopped = [c for c, state, reason in log.cycles
               if state == STATE_SAFE_STOPPED and reason == REASON_FEEDBACK_LOST]
    assert stopped, "no SAFE_STOPPED / FEEDBACK_LOST record"
    assert cycles[-1] >= int(killed.after["cycle"])
    dropped = [s.get("dropped", 0) for s in log.stats]
    assert all(d == 0 for d in dropped), f"the writer dropped records: {dropped}"
