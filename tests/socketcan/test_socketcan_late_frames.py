"""Late TPDOs over SocketCAN: a sample is fresh only for the SYNC that triggered it.

`rtcontrol emulate` (its own process) answers two windows of SYNCs late: LATE_US after the SYNC,
past the controller's feedback deadline but inside the drives' sync window, so the frames do
reach the bus, before the next SYNC. The controller (`rtcontrol run`, another process) compares
the kernel's receive timestamps with its SYNC's send time: such a frame belongs to the previous
SYNC and must never become the next cycle's fresh sample. Checked from the MCAP log:

- short window (SHORT cycles < max_missed_feedback): every cycle of the window has no fresh
  drive, its misses are counted (`missed` climbs to the window's length), nothing stops (the
  loop bridges them), and feedback is fresh again afterwards;
- long window (LONG cycles, longer than any bridging limit): the same, until the controller
  stops with FEEDBACK_LOST after bridging at least max_missed_feedback cycles, with the event
  "feedback lost" in the log.

The emulator counts SYNCs from its start and the controller sends one SYNC per loop cycle from
cycle 1, so the emulator's SYNC k is the log's cycle k. The test checks behaviour, never timing.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from socketcan_rig import PROFILE, RigRun

pytestmark = pytest.mark.socketcan

SHORT_AT, SHORT = 150, 3      # 30 s into the loop at 200 ms: enabled and holding by then
LONG_AT, LONG = 200, 30       # 30 cycles = 6 s: longer than max_missed_feedback and max_stall_s
LATE_US = 165_000             # feedback_deadline_us 150 000 < LATE_US < sync_window_us 190 000
REASON_NONE = 0               # rtcontrol.runtime.events.Reason, as stored in /cycle
REASON_FEEDBACK_LOST = 3
STATE_HOLDING = 2             # rtcontrol.runtime.events.State


def _profile() -> dict[str, Any]:
    cfg = tomllib.loads((PROFILE / "controller.toml").read_text())
    bus = tomllib.loads((PROFILE / "bus.toml").read_text())
    return {"max_missed": int(cfg["safety"]["max_missed_feedback"]),
            "stall_cycles": round(cfg["safety"]["max_stall_s"] / cfg["loop"]["period_s"]),
            "deadline_us": int(bus["timing"]["feedback_deadline_us"]),
            "window_us": int(bus["timing"]["sync_window_us"])}


class Records:
    """Per cycle from the MCAP files, read with the mcap readers: /cycle (state, reason, missed)
    and /drives (fresh)."""

    def __init__(self, paths: list[Path]) -> None:
        from mcap.reader import NonSeekingReader
        from mcap_ros2.decoder import DecoderFactory

        self.cycle: dict[int, tuple[int, int, int, int]] = {}   # cycle -> state, reason, missed, lateness
        self.fresh: dict[int, tuple[int, ...]] = {}
        self.events: list[str] = []
        for path in paths:
            with path.open("rb") as f:
                reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
                try:
                    for _, channel, _, decoded in reader.iter_decoded_messages(
                            topics=["/cycle", "/drives"], log_time_order=False):
                        if channel.topic == "/cycle":
                            self.cycle[int(decoded.cycle)] = (int(decoded.state), int(decoded.reason),
                                                              int(decoded.missed), int(decoded.lateness_ns))
                        else:
                            self.fresh[int(decoded.cycle)] = tuple(int(v) for v in decoded.fresh)
                except Exception:   # a file cut short: what was read counts
                    pass
            with path.open("rb") as f:
                try:
                    for _, _, message in NonSeekingReader(f).iter_messages(topics=["/events"],
                                                                           log_time_order=False):
                        self.events.append(str(json.loads(message.data).get("message", "")))
                except Exception:
                    pass

    def no_fresh(self, k: int) -> bool:
        return not any(self.fresh.get(k, (1,)))


@dataclass
class LateRun:
    rig: RigRun
    holding: dict[str, Any] = field(default_factory=dict)
    stopped: dict[str, Any] = field(default_factory=dict)
    daemon_rc: int | None = None
    records: Records | None = None


@pytest.fixture(scope="module")
def late(rig_factory) -> LateRun:
    p = _profile()
    assert p["deadline_us"] < LATE_US < p["window_us"], "the fault must land between deadline and window"
    assert SHORT < p["max_missed"] and LONG > max(p["max_missed"], p["stall_cycles"]) + 5
    rig = rig_factory("late_frames")
    out = LateRun(rig)
    rig.start_candump()
    rig.start_emulator(
        "--fault", f"late_response:node=0,cycle={SHORT_AT},cycles={SHORT},delay_us={LATE_US}",
        "--fault", f"late_response:node=0,cycle={LONG_AT},cycles={LONG},delay_us={LATE_US}")
    rig.start_daemon()
    rig.enable()
    out.holding = rig.wait_state("HOLDING")
    assert int(out.holding["cycle"]) < SHORT_AT - 5, (
        f"enabled only at cycle {out.holding['cycle']}, after the fault window {SHORT_AT}: "
        f"this machine is too slow for the profile\n{rig.describe()}")
    out.stopped = rig.wait_state("SAFE_STOPPED")
    rig.wait_cycles(3)
    out.daemon_rc = rig.stop(rig.daemon)
    rig.stop(rig.candump)
    out.records = Records(rig.mcap_files())
    return out


def _first_blind(rec: Records, at: int) -> int:
    """The first cycle from `at` - 1 on without any fresh drive (the fault's first SYNC)."""
    for k in range(at - 1, at + 3):
        if rec.no_fresh(k):
            return k
    raise AssertionError(f"no cycle without fresh feedback near {at}: "
                         f"{[(k, rec.fresh.get(k)) for k in range(at - 2, at + 4)]}")


def test_late_frames_were_on_the_bus_and_counted(late: LateRun) -> None:
    frames = late.stopped.get("frames", {})
    seen = int(frames.get("late_frames") or 0) + int(frames.get("unattributed_frames") or 0)
    assert seen > 0, f"no late frame reached the controller: {frames}\n{late.rig.describe()}"


def test_short_late_window_is_counted_missing_and_bridged(late: LateRun) -> None:
    rec = late.records
    assert rec is not None and rec.cycle, f"no /cycle records in {late.rig.logs}"
    k0 = _first_blind(rec, SHORT_AT)
    window = range(k0, k0 + SHORT)
    # the late answers of SYNC k are never taken as the sample of SYNC k + 1
    assert all(rec.no_fresh(k) for k in window), [(k, rec.fresh.get(k)) for k in window]
    assert [rec.cycle[k][2] for k in window] == list(range(1, SHORT + 1)), \
        [(k, rec.cycle[k]) for k in window]
    # bridged: no stop, still holding, during the window and after it
    after = range(k0, k0 + SHORT + 10)
    assert all(rec.cycle[k][1] == REASON_NONE and rec.cycle[k][0] == STATE_HOLDING for k in after), \
        [(k, rec.cycle[k]) for k in after]
    # and the drives' answers are fresh again once the fault ends
    assert any(not rec.no_fresh(k) for k in range(k0 + SHORT, k0 + SHORT + 5))


def test_long_late_window_ends_in_feedback_lost(late: LateRun) -> None:
    rec = late.records
    assert rec is not None
    p = _profile()
    assert late.stopped["reason"] == "FEEDBACK_LOST", late.stopped
    k0 = _first_blind(rec, LONG_AT)
    stops = [k for k in sorted(rec.cycle) if k >= k0 and rec.cycle[k][1] == REASON_FEEDBACK_LOST]
    assert stops, "no FEEDBACK_LOST record after the long window began"
    stop = stops[0]
    assert all(rec.cycle[k][1] == REASON_NONE for k in range(k0, stop)), "another stop came first"
    # every cycle up to the stop without a fresh sample, each one counted
    blind = range(k0, stop + 1)
    assert all(rec.no_fresh(k) for k in blind), [(k, rec.fresh.get(k)) for k in blind]
    assert [rec.cycle[k][2] for k in range(k0, stop + 1)] == list(range(1, stop - k0 + 2))
    # bridged up to max_missed_feedback first (more when the loop woke late: max_stall_s), and
    # stopped within the longer of the two limits (+1: the cycle that exceeds it)
    assert p["max_missed"] <= stop - k0 <= max(p["max_missed"], p["stall_cycles"]) + 1, (k0, stop, p)
    assert stop < k0 + LONG, "the stop came only after the fault had ended"
    assert any("feedback lost" in t for t in rec.events), rec.events[-10:]
    assert late.daemon_rc == 0, f"daemon exit {late.daemon_rc}\n{late.rig.describe()}"
