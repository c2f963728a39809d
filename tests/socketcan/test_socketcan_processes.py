"""The controller and the drive emulator as separate processes on a real SocketCAN interface.

One run per module: candump records the bus; `rtcontrol emulate --interface socketcan` plays the
four drives; `rtcontrol run` is the controller daemon, driven over its control socket. The
operator's sequence: load a trajectory, enable, start; while the robot moves another node
(cansend) puts foreign frames on the bus; the trajectory ends, then SIGTERM stops the daemon
(staged stop, log closed) and the emulator.

VM profile (vm_profile/): a 200 ms period with deadlines and supervision scaled to it, because
under software emulation frame round trips take 1-100 ms. These tests check behaviour (frame
sets per cycle, decoded contents, states, counters, exit codes), never timing.
"""

from __future__ import annotations

import math
import os
import signal
from dataclasses import dataclass, field
from typing import Any

import pytest
from socketcan_frames import (
    HEARTBEAT_BASE,
    MODE_CST,
    NMT_ID,
    NMT_STATES,
    RPDO1_BASE,
    TPDO1_BASE,
    TPDO2_BASE,
    Capture,
    CycleReport,
    check_cycles,
    cia402_state,
    controller_sent,
    decode_rpdo1,
    decode_tpdo1,
    is_drive_frame,
    is_enable_operation,
    passes_drive_filter,
    split_cycles,
)
from socketcan_rig import (
    CONTROLLER_ID,
    NODES,
    RECEIVE_BUFFER_BYTES,
    SYNC_OVERFLOW,
    LogContents,
    RigRun,
    cansend,
    find_key,
)

pytestmark = pytest.mark.socketcan

# Frames another node puts on the bus while the robot moves (cansend syntax). The kernel filter
# for the drives' COB-IDs drops the first group; the second passes it and the controller must
# recognise the frames as malformed and ignore them.
FOREIGN_FILTERED = ("123#DEADBEEF", "00000181#0102030405060708", "00000701#R", "77E#05")
FOREIGN_PASSING = ("181#R", "182#0102", "701#0505")

CONTROLLER_HEARTBEAT_MS = 500
PERIOD_MS = 200


@dataclass
class NormalRun:
    rig: RigRun
    replies: dict[str, str] = field(default_factory=dict)
    status_holding: dict[str, Any] = field(default_factory=dict)
    status_done: dict[str, Any] = field(default_factory=dict)
    status_after_foreign: dict[str, Any] = field(default_factory=dict)
    daemon_rc: int | None = None
    emulator_rc: int | None = None
    sigterm_mark: int = 0          # capture index when SIGTERM was sent to the daemon
    capture: Capture | None = None
    log: LogContents | None = None


@pytest.fixture(scope="module")
def run(rig_factory) -> NormalRun:
    rig = rig_factory("normal_run")
    out = NormalRun(rig)
    rig.start_candump()
    rig.start_emulator()
    rig.start_daemon()
    trajectory = rig.config / "trajectories" / "out_and_back.toml"
    out.replies["load"] = rig.load_ok(trajectory)
    out.replies["enable"] = rig.enable()
    out.status_holding = rig.wait_state("HOLDING")
    # Accepted by the loop at a cycle boundary: the reply comes once the state is MOVING.
    out.replies["start"] = rig.ctl_ok("start")
    for frame in FOREIGN_FILTERED + FOREIGN_PASSING:
        cansend(rig.channel, frame)
    out.status_done = rig.wait_state("HOLDING")
    # A few more cycles so that every foreign frame has been drained by the loop.
    out.status_after_foreign = rig.wait_cycles(3)
    out.sigterm_mark = rig.capture_mark()
    out.daemon_rc = rig.stop(rig.daemon)
    out.emulator_rc = rig.stop(rig.emulator)
    rig.stop(rig.candump)
    out.capture = rig.capture()
    out.log = LogContents(rig.mcap_files())
    return out


def test_trajectory_completes_and_both_processes_exit_cleanly(run: NormalRun) -> None:
    rig = run.rig
    assert run.daemon_rc == 0, f"daemon exit {run.daemon_rc}\n{rig.describe()}"
    assert run.emulator_rc == 0, f"emulator exit {run.emulator_rc}\n{rig.describe()}"
    assert run.status_holding["reason"] in ("NONE", None), run.status_holding
    assert run.status_done["reason"] in ("NONE", None), run.status_done
    assert run.status_done["cycle"] > run.status_holding["cycle"]
    assert "READY=1" in rig.notifications and "STOPPING=1" in rig.notifications, rig.notifications
    assert run.log is not None and run.log.paths, f"no MCAP file in {rig.logs}"
    texts = run.log.event_texts()
    assert any("trajectory started" in t for t in texts), texts
    assert any("trajectory done" in t for t in texts), texts
    assert not any("safe stop" in t and "signal" not in t for t in texts), texts


def _states(report: CycleReport, node: int) -> list[tuple[int, str, int, int]]:
    return [(k, cia402_state(p.statusword), p.position, p.torque) for k, p in report.tpdo1[node]]


def test_every_cycle_carries_sync_four_tpdo1_four_rpdo1_and_heartbeats(run: NormalRun) -> None:
    assert run.capture is not None
    capture = run.capture
    # The loop's run up to SIGTERM; the shut-down sequence after it is checked separately below.
    report = check_cycles(capture, NODES, SYNC_OVERFLOW, end=run.sigterm_mark)
    cycles = report.cycles
    assert len(cycles) > 40, f"only {len(cycles)} cycles recorded"
    before, _ = split_cycles(capture.frames)

    # NMT start (0x01) for each node (or all, node 0) before that node's first TPDO1.
    for n in NODES:
        first_sync = cycles[report.first_answered[n]].sync
        starts = [f for f in capture.frames[:capture.frames.index(first_sync)]
                  if f.is_std(NMT_ID, 2) and f.data[0] == 0x01 and f.data[1] in (0, n)]
        assert starts, f"node {n}: no NMT start before its first TPDO1"

    for n in NODES:
        states = _states(report, n)
        names = [s for _, s, _, _ in states]
        assert all(not s.startswith("INVALID") for s in names), names
        assert "FAULT" not in names and "FAULT_REACTION_ACTIVE" not in names, names
        assert "OPERATION_ENABLED" in names, f"node {n} never enabled: {sorted(set(names))}"
        # A drive applies no torque unless enabled (or braking in quick stop).
        for k, s, _, tq in states:
            if s in ("SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON", "SWITCHED_ON", "NOT_READY_TO_SWITCH_ON"):
                assert tq == 0, f"node {n} cycle {k}: torque actual {tq} in {s}"
        # OPERATION_ENABLED only after the controller sent 'enable operation' in an earlier cycle.
        first_enabled = next(k for k, s, _, _ in states if s == "OPERATION_ENABLED")
        asked = [k for k, r in report.rpdo1[n] if is_enable_operation(r.controlword)]
        assert asked and asked[0] < first_enabled, (n, asked[:3], first_enabled)

        # Controlwords: only CiA 402 command bits (0-3, 7, 8), the enable sequence 0x06 -> 0x07
        # -> 0x0F in order, torque only with 'enable operation', and disabled at the end (SIGTERM).
        words = [r.controlword for _, r in report.rpdo1[n]]
        assert all(w & ~0x018F == 0 for w in words), sorted({hex(w) for w in words})
        distinct = [w for i, w in enumerate(words) if i == 0 or w != words[i - 1]]
        seq = [w & 0x8F for w in distinct]
        i06 = seq.index(0x06)
        i07 = seq.index(0x07, i06)
        seq.index(0x0F, i07)
        for k, r in report.rpdo1[n]:
            if not is_enable_operation(r.controlword):
                assert r.target_torque == 0, (
                    f"node {n} cycle {k}: torque {r.target_torque} with cw 0x{r.controlword:04X}")
        # After SIGTERM: the staged stop ends with the drive disabled (last RPDO1, last statusword).
        last_rpdo = [f for f in capture.frames if f.is_std(RPDO1_BASE + n, 4)][-1]
        last_tpdo = [f for f in capture.frames if f.is_std(TPDO1_BASE + n, 8)][-1]
        cw = decode_rpdo1(last_rpdo.data).controlword
        assert not is_enable_operation(cw), f"node {n}: still enabled at the end (0x{cw:04X})"
        assert cia402_state(decode_tpdo1(last_tpdo.data).statusword) != "OPERATION_ENABLED", last_tpdo
        assert any(r.target_torque != 0 for _, r in report.rpdo1[n]), f"node {n}: never a torque"

    # The platform went out and came back: joint positions (0x6064) moved and returned.
    excursion, offset = {}, {}
    for n in NODES:
        states = _states(report, n)
        p0 = states[0][2]
        enabled = [p for _, s, p, _ in states if s == "OPERATION_ENABLED"]
        excursion[n] = max(abs(p - p0) for _, _, p, _ in states)
        offset[n] = abs(enabled[-1] - p0)
    biggest = max(excursion.values())
    # 2 cm along x turns drives 1 and 3 by ~0.07 rad, ~870 counts at 80 000 counts/rev.
    assert biggest > 300, f"the joints hardly moved: {excursion}"
    # Back at the start within a third of the way out (a 5 Hz loop tracks loosely).
    assert all(offset[n] <= biggest / 3 for n in NODES), (offset, excursion)

    # Heartbeats: the controller's (0x77F) from the loop, with at most ceil(500 ms / 200 ms) + 1
    # cycles between two; each drive's, operational once started.
    frames_in_cycles = [(k, f) for k, c in enumerate(cycles) for f in c.frames]
    hb = [k for k, f in frames_in_cycles if f.is_std(HEARTBEAT_BASE + CONTROLLER_ID, 1)]
    assert hb, "no controller heartbeat"
    values = {f.data[0] for _, f in frames_in_cycles if f.is_std(HEARTBEAT_BASE + CONTROLLER_ID, 1)}
    assert values <= NMT_STATES and 0x05 in values, values
    max_gap = math.ceil(CONTROLLER_HEARTBEAT_MS / PERIOD_MS) + 1
    gaps = [b - a for a, b in zip(hb, hb[1:], strict=False)]
    assert max(gaps, default=0) <= max_gap, f"controller heartbeat gaps (cycles): {gaps}"
    assert hb[0] <= max_gap and hb[-1] >= len(cycles) - 1 - max_gap, (hb[:3], hb[-3:], len(cycles))
    for n in NODES:
        states = [f.data[0] for f in before + [f for _, f in frames_in_cycles]
                  if f.is_std(HEARTBEAT_BASE + n, 1)]
        assert set(states) <= NMT_STATES, (n, states)
        assert 0x05 in states, f"node {n} never reported operational: {states}"

    # TPDO2 (every 10th SYNC): 7 bytes, mode display 10 (cyclic synchronous torque).
    for n in NODES:
        tpdo2 = [f for _, f in frames_in_cycles if f.is_std(TPDO2_BASE + n)]
        assert all(f.dlc == 7 for f in tpdo2), [str(f) for f in tpdo2 if f.dlc != 7]
        modes = {int.from_bytes(f.data[6:7], "little", signed=True) for f in tpdo2}
        assert modes <= {MODE_CST}, (n, modes)


def test_foreign_frames_are_ignored_and_counted(run: NormalRun) -> None:
    assert run.capture is not None
    frames = run.capture.frames
    # Every injected frame is on the bus (so the test really sent them).
    texts = {str(f).split(" ", 1)[1] for f in frames}
    for sent in ("123#DEADBEEF", "00000181#0102030405060708", "181#R0", "182#0102", "701#0505", "77E#05"):
        assert sent in texts, f"{sent} not in the capture"
    # The loop kept running through them: trajectory done, no safe stop (checked above too).
    assert run.status_done["state"] == "HOLDING" and run.status_done["reason"] in ("NONE", None)
    assert run.status_after_foreign["state"] == "HOLDING"
    # What the controller's socket received but could not use, computed from the capture:
    # frames of others after the loop started that pass the kernel filter and are not well-formed
    # drive frames.
    _, cycles = split_cycles(frames)
    start = frames.index(cycles[0].sync)
    expected = sum(1 for f in frames[start:]
                   if not controller_sent(f, NODES, CONTROLLER_ID) and passes_drive_filter(f, NODES)
                   and not is_drive_frame(f, NODES))
    assert expected == len(FOREIGN_PASSING)
    counted = find_key(run.status_after_foreign, "foreign_frames")
    assert counted is not None, ("the daemon's status reply reports no 'foreign_frames' counter: "
                                 f"{sorted(run.status_after_foreign)}")
    assert int(counted) == expected


def test_receive_buffer_is_raised_and_read_back(run: NormalRun) -> None:
    assert run.log is not None
    sources: list[Any] = [run.status_holding, run.log.metadata]
    granted = next((find_key(s, "receive_buffer_granted") for s in sources
                    if find_key(s, "receive_buffer_granted") is not None), None)
    assert granted is not None, ("neither the status reply nor the log's metadata reports "
                                 "'receive_buffer_granted' (the SO_RCVBUF read back at start-up)")
    requested = next(find_key(s, "receive_buffer_requested") for s in sources
                     if find_key(s, "receive_buffer_requested") is not None)
    assert int(requested) == RECEIVE_BUFFER_BYTES
    # socket(7): the kernel doubles the value; SO_RCVBUFFORCE (root here) is not capped by rmem_max.
    rmem_max = int(open("/proc/sys/net/core/rmem_max").read())
    if os.geteuid() == 0:
        assert int(granted) == 2 * RECEIVE_BUFFER_BYTES
    else:
        assert int(granted) == 2 * min(RECEIVE_BUFFER_BYTES, rmem_max)


def test_sigterm_of_both_processes_is_the_clean_path(run: NormalRun) -> None:
    # Exit codes: 0 for both (signal.SIGTERM handled, not a kill by signal, which shows as < 0).
    assert run.daemon_rc == 0 and run.emulator_rc == 0
    assert run.log is not None and all(run.log.with_summary), (
        f"an MCAP file without summary (not closed cleanly): {run.log.paths}")
    assert signal.SIGTERM  # the signal both were stopped with
