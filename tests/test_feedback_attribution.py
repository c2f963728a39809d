"""A TPDO1 is fresh only for the SYNC it answers: late answers never become the next cycle's sample.

The transport compares each frame's timestamp with the time its SYNC was sent; the emulator
stamps a delayed frame with the time the drive sends it, whenever it is served. Checked on three
levels: the emulator's stamps, the transport with frames stamped by a test-side sender, and the
whole loop in lockstep on the paper trajectory against the emulator's true angles.
"""

from __future__ import annotations

import itertools
import math
import struct
import tomllib
from pathlib import Path

import can
import numpy as np
import pytest

from rtcontrol.core.geometry import RobotParams
from rtcontrol.drivers.cia402 import DriveScaling
from rtcontrol.drivers.config import BusConfig
from rtcontrol.drivers.emulator import Emulator, EmulatorConfig, FaultSpec
from rtcontrol.drivers.transport import CanTransport, NodeSetup
from rtcontrol.runtime.io import Feedback

ROOT = Path(__file__).resolve().parents[1]
PARAMS = RobotParams.from_dict(tomllib.loads((ROOT / "configs/robot.toml").read_text()))
_channels = itertools.count()
TS_NS = 2_000_000


class StillMechanism:
    """TEST DOUBLE for the emulator's mechanism: joint i moves 10 * (i + 1) counts per step."""

    def __init__(self) -> None:
        self.counts = [0.0, 0.0, 0.0, 0.0]
        self.X = [0.0] * 3
        self.Xd = [0.0] * 3

    @property
    def q(self):
        return [c * 2 * math.pi / PARAMS.drive.counts_per_rev for c in self.counts]

    @property
    def qd(self):
        return [0.0] * 4

    def step(self, tau, dt):
        self.counts = [c + 10 * (i + 1) for i, c in enumerate(self.counts)]

    def set_state(self, X, Xd):
        pass


def test_emulator_stamps_a_late_frame_with_the_time_the_drive_sends_it():
    """late_response 1500 us: the frame is served only when the (fake) clock has passed that
    instant, possibly much later, but carries SYNC time + 1500 us."""
    ch = f"attr-emu-{next(_channels)}"
    t = [5_000_000_000]
    emu = Emulator(PARAMS, EmulatorConfig(power_on_offset=(0, 0, 0, 0)),
                   lambda: can.Bus(interface="virtual", channel=ch), clock=lambda: t[0],
                   faults=[FaultSpec("late_response", cycle=2, cycles=1, params={"delay_us": 1500})],
                   mechanism_factory=lambda p, X0, Xd0: StillMechanism(), tx_stamps="clock")
    emu.start()
    bus = can.Bus(interface="virtual", channel=ch)
    try:
        n = emu.frames_rx
        bus.send(can.Message(arbitration_id=0x000, data=bytes([0x01, 0x00]), is_extended_id=False))
        assert emu.wait_received(n + 1, 10.0)
        while bus.recv(0) is not None:
            pass
        stamps = {}
        for k in (1, 2, 3):
            t_sync = t[0]
            bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
            assert emu.wait_answered(k, 10.0)
            t[0] += TS_NS                          # the clock jumps a whole period at once
            if k == 2:
                n = emu.frames_rx                  # a frame for nobody: lets the emulator poll
                bus.send(can.Message(arbitration_id=0x7E0, data=b"", is_extended_id=False))
                assert emu.wait_received(n + 1, 10.0)
            while (m := bus.recv(0.05)) is not None:
                if 0x181 <= m.arbitration_id <= 0x184:
                    stamps.setdefault(k, []).append(m.timestamp)
            stamps[k] = [s - t_sync * 1e-9 for s in stamps.get(k, [])]
        assert len(stamps[1]) == 4 and all(abs(s) < 1e-9 for s in stamps[1])
        assert len(stamps[2]) == 4 and all(abs(s - 1500e-6) < 1e-9 for s in stamps[2])
        assert len(stamps[3]) == 4 and all(abs(s) < 1e-9 for s in stamps[3])
    finally:
        bus.shutdown()
        emu.stop()


def _bus_config(channel: str) -> BusConfig:
    d = tomllib.loads((ROOT / "configs/bus.toml").read_text())
    d["bus"]["channel"] = channel
    return BusConfig.from_dict(d)


class StampingDrives:
    """Test-side drives: answer SYNC k inside the barrier with TPDO1 frames carrying explicit
    timestamps (a virtual bus that preserves them, as SocketCAN's kernel stamps would)."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self.now = 100.0                          # the frames' clock, s
        self.answers: dict[int, list[tuple[int, float, int]]] = {}   # k -> (node, stamp offset, pos)

    def barrier(self, k: int) -> None:
        while self.bus.recv(0) is not None:
            pass
        for node, offset, pos in self.answers.get(k, [(n, 50e-6, 1000 * k) for n in (1, 2, 3, 4)]):
            msg = can.Message(arbitration_id=0x180 + node, data=struct.pack("<Hih", 0x1237, pos, 0),
                              is_extended_id=False)
            msg.timestamp = self.now + offset
            self.bus.send(msg)


@pytest.fixture
def stamped():
    ch = f"attr-tr-{next(_channels)}"
    drives = StampingDrives(ch)
    bus = can.Bus(interface="virtual", channel=ch)
    scaling = DriveScaling(units_per_rev=80000.0, gear_ratio=10.0, rated_torque_mnm=500, max_permille=1000)
    tr = CanTransport(bus, _bus_config(ch), [NodeSetup(n, scaling) for n in (1, 2, 3, 4)],
                      barrier=drives.barrier, frame_clock=lambda: drives.now)
    yield drives, tr
    bus.shutdown()
    drives.bus.shutdown()


def _cycle(drives, tr, k, fb):
    tr.start_cycle(k, k * TS_NS)
    tr.collect(k * TS_NS + 1_000_000, fb)
    drives.now += TS_NS * 1e-9


def test_transport_takes_only_frames_stamped_after_their_sync(stamped):
    """Cycle 2: node 3's frame reaches the controller after SYNC 2 but is stamped 0.5 ms before
    it (an answer to SYNC 1, as the late_response fault produces): late, not fresh. Node 4's is
    stamped seconds after SYNC 2 (another time base): it cannot be attributed, not fresh either."""
    drives, tr = stamped
    drives.answers[2] = [(1, 10e-6, 2000), (2, 10e-6, 2000), (3, -500e-6, 1500), (4, 5.0, 2500)]
    fb = Feedback()
    _cycle(drives, tr, 1, fb)
    assert fb.fresh == [True] * 4 and fb.counts == [1000] * 4
    _cycle(drives, tr, 2, fb)
    assert fb.fresh == [True, True, False, False]
    assert fb.counts[:2] == [2000, 2000]
    assert tr.late_frames == 1 and tr.unattributed_frames == 1
    _cycle(drives, tr, 3, fb)
    assert fb.fresh == [True] * 4 and fb.counts == [3000] * 4


def test_first_sync_answers_are_fresh_behind_any_start_up_backlog(stamped):
    """A slow start-up (a loaded machine) queues thousands of heartbeats before the first SYNC,
    more than the per-cycle drains read: the first SYNC's answers are still this cycle's."""
    drives, tr = stamped
    hb = [can.Message(arbitration_id=0x700 + n, data=b"\x05", is_extended_id=False)
          for n in (1, 2, 3, 4)]
    for i in range(5000):
        msg = hb[i % 4]
        msg.timestamp = drives.now - 1.0
        drives.bus.send(msg)
    fb = Feedback()
    _cycle(drives, tr, 1, fb)
    assert fb.fresh == [True] * 4 and fb.counts == [1000] * 4
    assert tr.late_frames == 0
    _cycle(drives, tr, 2, fb)
    assert fb.fresh == [True] * 4 and fb.counts == [2000] * 4


def test_without_a_frame_clock_frames_are_attributed_by_order(stamped):
    drives, tr = stamped
    tr._frame_clock = None                      # an interface with stamps in another time base
    drives.answers[1] = [(n, -1e3, 1000) for n in (1, 2, 3, 4)]
    fb = Feedback()
    _cycle(drives, tr, 1, fb)
    assert fb.fresh == [True] * 4


# -- the whole loop in lockstep ----------------------------------------------------------------

def test_late_answers_are_missing_not_fresh_on_the_paper_trajectory(tmp_path):
    """late_response 1500 us (inside the 1800 us sync window, past the feedback deadline) for 5
    cycles on all drives, at speed: every sample marked fresh is the drive's answer to that
    cycle's SYNC (within half a count of the true angle then); the late ones are missing, bridged
    for max_missed_feedback cycles, then "feedback lost"."""
    from test_integration import APP, KIN, run

    from rtcontrol.runtime.events import Reason, State

    at, n = 1200, 5
    assert APP.bus.feedback_deadline_us < 1500 < APP.bus.sync_window_us
    recs, _ = run(tmp_path, faults=[{"kind": "late_response", "node": 0, "cycle": at, "cycles": n,
                                     "delay_us": 1500}])
    half = 0.5 * APP.robot.drive.rad_per_count
    q_true = np.array([KIN.ik(*x) for x in recs["x_true"]])
    fresh = recs["fresh"].astype(bool)
    err = np.abs(recs["q1M"] - q_true)
    assert np.all(err[fresh] <= half + 1e-9), np.argwhere((err > half + 1e-9) & fresh)[:5]
    i = int(np.flatnonzero(recs["cycle"] == at)[0])
    assert not fresh[i].any()
    # the trajectory is at speed there: a one-cycle-old sample would be many counts off
    assert np.abs(recs["q1M_dot"][i - 1]).max() * APP.controller.period_s > 5 * half
    m = APP.controller.safety.max_missed_feedback
    stop = int(np.flatnonzero(recs["reason"] != 0)[0])
    assert recs["reason"][stop] == Reason.FEEDBACK_LOST and stop == i + m
    assert recs["missed"][stop] == m + 1
    assert recs["state"][-1] == State.SAFE_STOPPED


# -- a SYNC sooner than the sync window after the previous one ---------------------------------

WINDOW_S = 1800e-6            # configs/bus.toml sync_window_us, asserted below
DEADLINE_S = 1000e-6          # configs/bus.toml feedback_deadline_us


def test_bus_config_is_what_the_window_tests_assume():
    cfg = _bus_config("x")
    assert cfg.sync_window_us * 1e-6 == WINDOW_S and cfg.feedback_deadline_us * 1e-6 == DEADLINE_S
    assert cfg.period_us == TS_NS // 1000


def test_late_answer_after_a_shortened_sync_interval_is_not_fresh(stamped):
    """The VM case at 2 ms: SYNC 2 goes out 1.2 ms late, SYNC 3 only 0.8 ms after it (less than
    the 1.8 ms window). Node 3 answers SYNC 2 1.5 ms after it: inside its window, after SYNC 3,
    so stamped after SYNC 3. That frame must not be cycle 3's sample; node 3's answer to SYNC 3
    (behind it in the drive's queue) is. Node 4 answers SYNC 2 the same way and then drops its
    answer to SYNC 3: nothing fresh in cycle 3, and in cycle 4 (a normal interval) its answer
    is fresh again."""
    drives, tr = stamped
    fb = Feedback()
    _cycle(drives, tr, 1, fb)
    assert fb.fresh == [True] * 4
    drives.now += 1.2e-3                               # cycle 2 wakes 1.2 ms late
    drives.answers[2] = [(1, 50e-6, 2000), (2, 50e-6, 2000)]   # 3 and 4 answer after SYNC 3
    tr.start_cycle(2, 2 * TS_NS)
    tr.collect(2 * TS_NS + 1_000_000, fb)
    assert fb.fresh == [True, True, False, False]
    drives.now += 0.8e-3                               # SYNC 3: 0.8 ms after SYNC 2
    drives.answers[3] = [(1, 50e-6, 3000), (2, 50e-6, 3000),
                         (3, 0.7e-3, 2000), (3, 0.75e-3, 3000),   # late answer to 2, then 3's
                         (4, 0.7e-3, 2000)]                       # late answer to 2, 3's dropped
    tr.start_cycle(3, 3 * TS_NS)
    tr.collect(3 * TS_NS + 1_000_000, fb)
    assert fb.fresh == [True, True, True, False]
    assert fb.counts[:3] == [3000, 3000, 3000]
    assert tr.ambiguous_frames == 2 and tr.late_frames == 0
    drives.now += TS_NS * 1e-9
    _cycle(drives, tr, 4, fb)
    assert fb.fresh == [True] * 4 and fb.counts == [4000] * 4


def test_a_second_answer_to_one_sync_withdraws_the_fresh_sample(stamped):
    """A drive that sends two TPDO1s after one SYNC (a frame held in its queue past its window):
    which one answers this SYNC is unknown, so the drive is not fresh in that cycle."""
    drives, tr = stamped
    fb = Feedback()
    _cycle(drives, tr, 1, fb)
    drives.answers[2] = [(1, 50e-6, 2000), (2, 50e-6, 1000), (2, 60e-6, 2000), (3, 50e-6, 2000),
                         (4, 50e-6, 2000)]
    _cycle(drives, tr, 2, fb)
    assert fb.fresh == [True, False, True, True] and tr.ambiguous_frames == 1
    _cycle(drives, tr, 3, fb)
    assert fb.fresh == [True] * 4 and fb.counts == [3000] * 4


class ScheduledDrives:
    """Test-side drives following a CiA 402 drive's rules for synchronous TPDOs: one TPDO1 per
    SYNC, in order through one transmit queue, not sent when it would leave later than the sync
    window after its SYNC. SYNC times, answer delays and drops are given per cycle. The bus
    delivers each frame when the controller would read it: before SYNC k if stamped before it,
    in cycle k if stamped before SYNC k + 1 and the feedback deadline of k."""

    def __init__(self, channel: str, sync_t: list[float], delays: list[list[float | None]],
                 window: float) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self.sync_t = sync_t
        self.queue: list[tuple[float, int, int]] = []      # (stamp, node, SYNC answered)
        busy = [0.0] * 4
        for k in range(1, len(sync_t)):
            for i in range(4):
                d = delays[k][i]
                if d is None:
                    continue
                t_send = max(sync_t[k] + d, busy[i])
                if t_send - sync_t[k] > window:
                    continue                              # past the window: not sent
                busy[i] = t_send
                self.queue.append((t_send, i + 1, k))
        self.queue.sort()
        self.now = sync_t[1]

    def send_until(self, t: float) -> None:
        while self.queue and self.queue[0][0] < t:
            stamp, node, k = self.queue.pop(0)
            msg = can.Message(arbitration_id=0x180 + node,
                              data=struct.pack("<Hih", 0x1237, 1000 * k + node, 0), is_extended_id=False)
            msg.timestamp = stamp
            self.bus.send(msg)

    def barrier(self, k: int) -> None:
        while self.bus.recv(0) is not None:               # the transport's SYNC and RPDOs
            pass
        end = self.sync_t[k] + DEADLINE_S
        if k + 1 < len(self.sync_t):
            end = min(end, self.sync_t[k + 1])
        self.send_until(end)


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_interval = st.one_of(st.floats(0.3e-3, 4e-3), st.just(2e-3))
_delay = st.one_of(st.none(), st.floats(0.0, 2.2e-3), st.floats(0.0, 0.2e-3))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(intervals=st.lists(_interval, min_size=3, max_size=14),
       delays=st.lists(st.lists(_delay, min_size=4, max_size=4), min_size=15, max_size=15),
       by_stamp=st.booleans())
def test_fresh_samples_answer_their_own_sync_for_any_spacing_and_delay(intervals, delays, by_stamp):
    """Any SYNC spacing (late cycles, compressed intervals) and any answer delays inside and
    outside the window, drops included: every sample marked fresh is the drive's answer to that
    cycle's SYNC; and a drive whose SYNC came at least a window after the previous one and whose
    answer arrived by the deadline is fresh (the bookkeeping never stays out of step). By
    stamp, and by order (frame_clock=None, the SYNC's send time as the frames' lower bound)."""
    sync_t = [0.0, 100.0]
    for dt in intervals:
        sync_t.append(sync_t[-1] + dt)
    delays = [[None] * 4] + delays
    ch = f"attr-model-{next(_channels)}"
    drives = ScheduledDrives(ch, sync_t, delays, WINDOW_S)
    bus = can.Bus(interface="virtual", channel=ch)
    d = tomllib.loads((ROOT / "configs/bus.toml").read_text())
    d["bus"]["channel"] = ch
    d["timing"]["lockstep_grace_ms"] = 0
    cfg = BusConfig.from_dict(d)
    scaling = DriveScaling(units_per_rev=80000.0, gear_ratio=10.0, rated_torque_mnm=500, max_permille=1000)
    clock = [sync_t[1]]
    tr = CanTransport(bus, cfg, [NodeSetup(n, scaling) for n in (1, 2, 3, 4)], barrier=drives.barrier,
                      frame_clock=(lambda: clock[0]) if by_stamp else None)
    if not by_stamp:
        tr._monotonic_ns = lambda: round(clock[0] * 1e9)  # the host clock at the SYNC's send
    sent = {(k, node): stamp for stamp, node, k in drives.queue}
    fb = Feedback()
    try:
        for k in range(1, len(sync_t)):
            clock[0] = sync_t[k]
            drives.send_until(sync_t[k])                 # what arrived before this SYNC
            tr.start_cycle(k, k * TS_NS)
            tr.collect(0, fb)
            for i in range(4):
                node = i + 1
                if fb.fresh[i]:
                    assert fb.counts[i] == 1000 * k + node, (k, node, fb.counts[i])
                stamp = sent.get((k, node))
                in_time = stamp is not None and stamp < sync_t[k] + DEADLINE_S and (
                    k + 1 >= len(sync_t) or stamp < sync_t[k + 1])
                if k > 1 and sync_t[k] - sync_t[k - 1] >= WINDOW_S and in_time:
                    assert fb.fresh[i], (k, node, sync_t[k] - sync_t[k - 1], stamp - sync_t[k])
    finally:
        bus.shutdown()
        drives.bus.shutdown()
