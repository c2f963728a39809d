"""Late TPDOs over SocketCAN: a sample is fresh only for the SYNC that triggered it.

`rtcontrol emulate` (its own process) answers two windows of SYNCs late: LATE_US after the SYNC,
past the controller's feedback deadline but inside the drives' sync window, so the frames do
reach the bus, before the next SYNC. The controller (`rtcontrol run`, another process) compares
the kernel's receive timestamps with its SYNC's send time: such a frame belongs to the previous
SYNC and must never become the next cycle's fresh sample. Checked from the MCAP log:

- in both windows no cycle has a fresh drive, except where that cycle's own deadline ran past
  the late answer (the deadline counts from the SYNC actually sent: a loop that woke, or sent its
  SYNC, more than LATE_US - feedback_deadline late waits long enough for its own late answer,
  which is then rightly its fresh sample). Without the attribution every cycle after the first
  of a window would be fresh, with the previous SYNC's sample. That includes a cycle whose SYNC
  went out less than the drives' sync window after the previous SYNC (a late cycle followed by
  one on time): an answer to the previous SYNC may then legally arrive after this one, and the
  transport, which tracks per drive the SYNC its last frame answered, does not take it as fresh
  (docs/safety.md);
- short window (SHORT cycles < max_missed_feedback): its misses are counted (`missed` climbs),
  nothing stops (the loop bridges them), and feedback is fresh again afterwards;
- long window (LONG cycles): once the misses in cycles the loop woke on time exceed
  max_missed_feedback (or the misses exceed max_stall_s), the controller stops with
  FEEDBACK_LOST in that cycle, with the event "feedback lost" in the log, and nothing else
  stopped it first. The first stop after the window began is FEEDBACK_LOST.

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
from socketcan_frames import Capture, split_cycles
from socketcan_rig import PROFILE, RigRun

pytestmark = pytest.mark.socketcan

SHORT_AT, SHORT = 250, 3      # 50 s into the loop at 200 ms: enabled and holding by then
LONG_AT, LONG = 330, 60       # 60 cycles = 12 s: far longer than max_missed_feedback, max_stall_s
LATE_US = 165_000             # feedback_deadline_us 150 000 < LATE_US < sync_window_us 190 000
REASON_NONE = 0               # rtcontrol.runtime.events.Reason, as stored in /cycle
REASON_FEEDBACK_LOST = 3
STATE_HOLDING = 2             # rtcontrol.runtime.events.State


def _profile() -> dict[str, Any]:
    from rtcontrol.runtime.controller_config import ControllerConfig

    cfg = tomllib.loads((PROFILE / "controller.toml").read_text())
    bus = tomllib.loads((PROFILE / "bus.toml").read_text())
    safety = ControllerConfig.from_dict(cfg).safety   # with the defaults the profile leaves out
    return {"max_missed": int(cfg["safety"]["max_missed_feedback"]),
            "miss_window": int(safety.miss_window_cycles),
            "max_window_misses": int(safety.max_misses_in_window),
            "stall_cycles": round(cfg["safety"]["max_stall_s"] / cfg["loop"]["period_s"]),
            "deadline_us": int(bus["timing"]["feedback_deadline_us"]),
            "late_wake_ns": int(round(float(cfg["safety"]["late_wake_s"]) * 1e9)),
            "window_us": int(bus["timing"]["sync_window_us"])}


class Records:
    """Per cycle from the MCAP files, read with the mcap readers: /cycle (state, reason, missed)
    and /drives (fresh)."""

    def __init__(self, paths: list[Path]) -> None:
        from mcap.reader import NonSeekingReader
        from mcap_ros2.decoder import DecoderFactory

        # cycle -> state, reason, missed, lateness, SYNC sent (ns from wake), missed on time
        self.cycle: dict[int, tuple[int, int, int, int, int, int]] = {}
        self.fresh: dict[int, tuple[int, ...]] = {}
        self.sync_ns: dict[int, int] = {}    # cycle -> wall clock of its SYNC's send
        self.events: list[str] = []
        for path in paths:
            with path.open("rb") as f:
                reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
                try:
                    for _, channel, _, decoded in reader.iter_decoded_messages(
                            topics=["/cycle", "/drives"], log_time_order=False):
                        if channel.topic == "/cycle":
                            self.cycle[int(decoded.cycle)] = (
                                int(decoded.state), int(decoded.reason), int(decoded.missed),
                                int(decoded.lateness_ns), int(decoded.phase_ns[0]),
                                int(decoded.missed_on_time))
                            self.sync_ns[int(decoded.cycle)] = (int(decoded.wall_ns)
                                                                + int(decoded.phase_ns[0]))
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

    def stretched(self, k: int) -> bool:
        """The deadline of cycle k ran past a late answer to its own SYNC."""
        _, _, _, late, sync_sent, _ = self.cycle[k]
        return late + sync_sent > (LATE_US - _profile()["deadline_us"]) * 1000

    def window_misses(self, k: int, window: int, late_wake_ns: int) -> int:
        """The most on-time misses of one drive in the `window` cycles up to k (a cycle is on
        time when the loop woke at most late_wake_ns late)."""
        ks = [j for j in range(k - window + 1, k + 1)
              if j in self.fresh and j in self.cycle and self.cycle[j][3] <= late_wake_ns]
        return max(sum(1 for j in ks if not self.fresh[j][n]) for n in range(4))

    def stale_fresh(self, ks: range,
                    beyond: set[tuple[int, int]]) -> list[tuple[int, tuple[int, ...], int, int | None]]:
        """Cycles of `ks` with a fresh drive that no late answer of their own SYNC explains, nor a
        drive answering an earlier SYNC past its window after this one (`beyond`: (cycle, node)
        pairs); with the wake lateness and the interval to the previous SYNC."""
        out = []
        for k in ks:
            fresh = self.fresh.get(k, ())
            if self.no_fresh(k) or self.stretched(k):
                continue
            if all((k, n + 1) in beyond for n, f in enumerate(fresh) if f):
                continue
            out.append((k, fresh, self.cycle[k][3], self.interval_ns(k)))
        return out

    def interval_ns(self, k: int) -> int | None:
        """SYNC k's send time after SYNC k - 1's (shorter than the sync window after a late cycle)."""
        prev, now = self.sync_ns.get(k - 1), self.sync_ns.get(k)
        return None if prev is None or now is None else now - prev


def beyond_window(capture: Capture) -> set[tuple[int, int]]:
    """(cycle, node) where the bus carried two TPDO1s of the node between SYNC cycle and the next:
    one of them answers an earlier SYNC after this one was sent. A drive never sends that (it
    drops an answer past its sync window, 0x1007 < the period); an emulator process starved in a
    software-emulated guest does, and the controller cannot tell it by its timestamp. Capture
    cycle i follows the i-th SYNC since candump started, before the controller's first: log
    cycle i + 1."""
    _, cycles = split_cycles(capture.frames)
    out = set()
    for i, c in enumerate(cycles):
        for n in range(1, 5):
            if sum(1 for f in c.frames if f.is_std(0x180 + n, 8)) > 1:
                out.add((i + 1, n))
    return out


@dataclass
class LateRun:
    rig: RigRun
    holding: dict[str, Any] = field(default_factory=dict)
    stopped: dict[str, Any] = field(default_factory=dict)
    daemon_rc: int | None = None
    records: Records | None = None
    beyond: set[tuple[int, int]] = field(default_factory=set)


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
    out.beyond = beyond_window(rig.capture())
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
    seen = sum(int(frames.get(k) or 0) for k in ("late_frames", "unattributed_frames", "ambiguous_frames"))
    assert seen > 0, f"no late frame reached the controller: {frames}\n{late.rig.describe()}"


def test_short_late_window_is_counted_missing_and_bridged(late: LateRun) -> None:
    rec = late.records
    assert rec is not None and rec.cycle, f"no /cycle records in {late.rig.logs}"
    k0 = _first_blind(rec, SHORT_AT)
    window = range(k0, k0 + SHORT)
    # the late answers of SYNC k are never taken as the sample of SYNC k + 1
    assert not rec.stale_fresh(window, late.beyond), rec.stale_fresh(window, late.beyond)
    blind = [k for k in window if rec.no_fresh(k)]
    assert [rec.cycle[k][2] for k in blind] == list(range(1, len(blind) + 1)) or \
        all(rec.cycle[k][2] >= 1 for k in blind), [(k, rec.cycle[k]) for k in window]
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
    k0 = _first_blind(rec, LONG_AT)
    stops = [k for k in sorted(rec.cycle) if k >= k0 and rec.cycle[k][1] != REASON_NONE]
    assert stops, "no stop after the long window began"
    stop = stops[0]
    assert stop < k0 + LONG, "the stop came only after the fault had ended"
    # no stale sample up to the stop
    blind = range(k0, stop + 1)
    assert not rec.stale_fresh(blind, late.beyond), rec.stale_fresh(blind, late.beyond)
    # the designed limit: more on-time misses than max_missed_feedback, more misses than
    # max_stall_s allows, or, per drive, more on-time misses than max_misses_in_window in the last
    # miss_window_cycles (counted here from the fresh flags and the wake lateness); the stop is
    # FEEDBACK_LOST, in the cycle that first exceeds one of them
    over = [k for k in range(k0, stop + 1)
            if rec.cycle[k][5] > p["max_missed"] or rec.cycle[k][2] > p["stall_cycles"]
            or rec.window_misses(k, p["miss_window"], p["late_wake_ns"]) > p["max_window_misses"]]
    assert over and over[0] == stop, [(k, rec.cycle[k]) for k in range(k0, stop + 1)]
    assert rec.cycle[stop][1] == REASON_FEEDBACK_LOST, rec.cycle[stop]
    assert late.stopped["reason"] == "FEEDBACK_LOST", late.stopped
    # bridged up to the limit first: no stop within the window's first max_missed_feedback cycles
    assert stop >= k0 + p["max_missed"], (stop, k0)
    assert any("feedback lost" in t for t in rec.events), rec.events[-10:]
    assert late.daemon_rc == 0, f"daemon exit {late.daemon_rc}\n{late.rig.describe()}"
