"""CanTransport on an in-process virtual bus, in lockstep (design.md section 9).

The drives here are a small test-side model written from CiA 402 independently of drivers/: its
own state-transition table, statuswords and frame bytes built with int.to_bytes. It runs inside
the barrier: `barrier(k)` reads what the transport sent (RPDOs of the last cycle, SYNC k) from its
own bus object and answers SYNC k, so no test waits on time. The loop clock is fake: t = k * Ts.
"""

from __future__ import annotations

import errno
import itertools
import math
import threading
import time
import tomllib
from pathlib import Path

import can
import pytest

from rtcontrol.drivers.cia402 import DriveScaling
from rtcontrol.drivers.config import BusConfig
from rtcontrol.drivers.transport import CanTransport, NodeSetup
from rtcontrol.runtime.io import DriveRequest, DriveState, Feedback

ROOT = Path(__file__).resolve().parent.parent
TS_NS = 2_000_000
_channel = itertools.count()

SOD, RTSO, SO, OE, QSA, FAULT = "SOD", "RTSO", "SO", "OE", "QSA", "FAULT"
STATUSWORD = {SOD: 0x0250, RTSO: 0x0231, SO: 0x0233, OE: 0x1237, QSA: 0x0217, FAULT: 0x0218}


def transition(state: str, cw: int, prev_cw: int) -> str:
    """CiA 402 device control (transitions 2-12, 15) for the commands the master uses."""
    if state == FAULT:
        return SOD if (cw & 0x80 and not prev_cw & 0x80) else FAULT
    if state == QSA:
        return SOD                                   # 0x605A = 2: ramp done, switch-on disabled
    if not cw & 0x02:
        return SOD                                   # disable voltage (7, 9, 10, 12)
    if not cw & 0x04:
        return QSA if state == OE else SOD           # quick stop (11; 7, 10)
    if cw & 0x0F == 0x06:
        return RTSO if state in (SOD, SO, OE, RTSO) else state   # shutdown (2, 6, 8)
    if cw & 0x0F == 0x07:
        return {RTSO: SO, OE: SO}.get(state, state)  # switch on (3), disable operation (5)
    if cw & 0x0F == 0x0F:
        return {SO: OE}.get(state, state)            # enable operation (4)
    return state


class Drives:
    """Four test drives behind their own bus object."""

    def __init__(self, channel: str, ids=(1, 2, 3, 4), interface: str = "virtual",
                 wait_s: float = 0.0, clock=None) -> None:
        # clock: the frames' stamps (s) on the virtual bus, the loop's fake time; None: the bus's
        self.clock = clock
        self.bus = can.Bus(interface=interface, channel=channel,
                           **({"preserve_timestamps": True} if clock is not None else {}))
        self.wait_s = wait_s                        # > 0 on SocketCAN: wait for SYNC k to arrive
        self.ids = ids
        self.state = {n: SOD for n in ids}
        self.cw = {n: 0 for n in ids}
        self.pending = {n: (0, 0) for n in ids}     # RPDO1 latched at the next SYNC
        self.torque_cmd = {n: 0 for n in ids}
        self.position = {n: 0 for n in ids}
        self.torque_actual = {n: 0 for n in ids}
        self.drop: set[tuple[int, int]] = set()     # (k, node): TPDO1 not sent
        self.ignore_cw: dict[int, int] = {}         # node -> number of RPDOs to ignore
        self.heartbeat_every = 0                    # in SYNCs; 0 = none
        self.silent: set[int] = set()
        self.received: list[can.Message] = []
        self.syncs: list[bytes] = []
        self.after_sync: list = []                  # callables(k) run after answering
        self.k = 0

    def frame(self, cob: int, data: bytes, **kw) -> None:
        if self.clock is not None:
            kw.setdefault("timestamp", self.clock() + 50e-6)   # sent 50 us after the SYNC
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=kw.pop("ext", False), **kw))

    def tpdo1(self, n: int) -> bytes:
        return (STATUSWORD[self.state[n]].to_bytes(2, "little")
                + self.position[n].to_bytes(4, "little", signed=True)
                + self.torque_actual[n].to_bytes(2, "little", signed=True))

    def barrier(self, k: int) -> None:
        while True:
            msg = self.bus.recv(0.0 if len(self.syncs) >= k else self.wait_s)
            if msg is None:
                break
            self.received.append(msg)
            cob = msg.arbitration_id
            if 0x201 <= cob <= 0x27F and cob - 0x200 in self.ids:
                n = cob - 0x200
                cw = int.from_bytes(msg.data[0:2], "little")
                tq = int.from_bytes(msg.data[2:4], "little", signed=True)
                if self.ignore_cw.get(n, 0) > 0:
                    self.ignore_cw[n] -= 1
                    continue
                self.pending[n] = (cw, tq)
            elif cob == 0x080:
                self.syncs.append(bytes(msg.data))
                self.on_sync()
        assert len(self.syncs) == k, "the barrier must see SYNC k"
        for fn in self.after_sync:
            fn(k)

    def on_sync(self) -> None:
        self.k += 1
        for n in self.ids:
            cw, tq = self.pending[n]
            self.state[n] = transition(self.state[n], cw, self.cw[n])
            self.cw[n] = cw
            self.torque_cmd[n] = tq if self.state[n] == OE else 0
            if (self.k, n) not in self.drop and n not in self.silent:
                self.frame(0x180 + n, self.tpdo1(n))
            if self.heartbeat_every and self.k % self.heartbeat_every == 0 and n not in self.silent:
                self.frame(0x700 + n, b"\x05")

    def close(self) -> None:
        self.bus.shutdown()


def bus_config(channel: str, **over) -> BusConfig:
    with open(ROOT / "configs" / "bus.toml", "rb") as f:
        d = tomllib.load(f)
    d["bus"]["channel"] = channel
    for key, value in over.items():
        section = next(s for s in ("bus", "nodes", "timing", "supervision") if key in d[s])
        d[section][key] = value
    return BusConfig.from_dict(d)


SCALING = DriveScaling(units_per_rev=80000.0, gear_ratio=10.0, rated_torque_mnm=500, max_permille=1000)
COMM = ((0x1006, 0, bytes.fromhex("00000000")), (0x1019, 0, bytes.fromhex("10")),
        (0x1017, 0, bytes.fromhex("3200")))


class Rig:
    def __init__(self, heartbeat_every: int = 25, channel: str | None = None, **cfg) -> None:
        from rtcontrol.drivers.bus import open_bus

        ch = channel or f"transport-{next(_channel)}"
        self.cfg = bus_config(ch, **cfg)
        self.t_ns = 0
        virtual = self.cfg.interface == "virtual"
        # on the virtual bus the drives stamp their frames on the loop's fake clock, SYNCs one
        # period apart; over SocketCAN the kernel stamps them (SYNCs as fast as the test runs)
        self.frame_clock = (lambda: self.t_ns * 1e-9) if virtual else "auto"
        self.drives = Drives(ch, interface=self.cfg.interface, wait_s=0.0 if virtual else 10.0,
                             clock=self.frame_clock if virtual else None)
        self.drives.heartbeat_every = heartbeat_every
        self.bus, self.info = open_bus(self.cfg)
        setups = [NodeSetup(n, SCALING, comm_writes=COMM) for n in (1, 2, 3, 4)]
        self.tr = CanTransport(self.bus, self.cfg, setups, barrier=self.drives.barrier,
                               frame_clock=self.frame_clock)
        self.fb = Feedback()
        self.k = 0

    def cycle(self, request=DriveRequest.DISABLE, tau=(0.0, 0.0, 0.0, 0.0)) -> Feedback:
        self.k += 1
        t = self.k * TS_NS
        self.t_ns = t
        self.tr.start_cycle(self.k, t)
        self.tr.collect(t + 1_000_000, self.fb)
        self.tr.send(list(tau), request, self.fb)
        return self.fb

    def sent(self, cob: int) -> list[bytes]:
        return [bytes(m.data) for m in self.drives.received if m.arbitration_id == cob]

    def close(self) -> None:
        self.tr.close()
        self.bus.shutdown()
        self.drives.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


# --- SYNC, heartbeat, TPDO1 ---------------------------------------------------------------------------
def test_sync_counter_and_controller_heartbeat(rig):
    for _ in range(21):
        rig.cycle()
    assert rig.drives.syncs == [bytes([k]) for k in list(range(1, 17)) + [1, 2, 3, 4, 5]]
    hb = [m for m in rig.drives.received if m.arbitration_id == 0x77F]
    assert [bytes(m.data) for m in hb] == [b"\x05"] * 3      # 20 ms at 2 ms: cycles 1, 11, 21
    assert rig.fb.sync_counter == 5


def test_tpdo1_into_feedback(rig):
    d = rig.drives
    d.position.update({1: 20000, 2: -40000, 3: 0, 4: 80000})
    d.torque_actual.update({1: 200, 2: -300, 3: 0, 4: 1})
    fb = rig.cycle()
    assert fb.fresh == [True] * 4
    assert fb.counts == [20000, -40000, 0, 80000]
    assert fb.q == pytest.approx([math.pi / 2, -math.pi, 0, 2 * math.pi], rel=1e-15, abs=1e-15)
    assert fb.tau_actual == pytest.approx([1.0, -1.5, 0.0, 0.005], rel=1e-15, abs=1e-15)
    assert fb.statusword == [0x0250] * 4 and fb.state == [DriveState.SWITCH_ON_DISABLED] * 4


def test_position_unwraps_across_int32(rig):
    d = rig.drives
    d.position[1] = 2147483600
    rig.cycle()
    d.position[1] = -2147483596              # +100 increments across the wrap
    fb = rig.cycle()
    assert fb.counts[0] == -2147483596
    assert math.isclose(fb.q[0], (2147483600 + 100) * 2 * math.pi / 80000, rel_tol=1e-15)


def test_missing_tpdo_is_not_fresh(rig):
    d = rig.drives
    d.position[2] = 111
    rig.cycle()
    d.drop.add((2, 2))
    d.position[2] = 999
    fb = rig.cycle()
    assert fb.fresh == [True, False, True, True]
    assert fb.counts[1] == 111                # last good value kept, marked stale
    fb = rig.cycle()
    assert fb.fresh == [True] * 4 and fb.counts[1] == 999


def test_late_tpdo_counts_as_late_not_fresh(rig):
    d = rig.drives
    rig.cycle()
    d.drop.add((2, 1))
    # a TPDO1 of node 1 that arrives after cycle 1's collect: it belongs to SYNC 1, not SYNC 2
    d.frame(0x181, bytes.fromhex("5002E80300000000"))
    fb = rig.cycle()
    assert fb.fresh == [False, True, True, True]
    assert rig.tr.late_frames == 1


# --- controlword sequencing -----------------------------------------------------------------------------
def test_enable_sequence_and_torque(rig):
    words = []
    taus = []
    for _ in range(6):
        fb = rig.cycle(DriveRequest.ENABLE, tau=(1.0, -1.0, 0.5, 10.0))
        words.append(list(fb.controlword))
        taus.append(list(fb.tau_raw))
    assert [w[0] for w in words] == [0x06, 0x07, 0x0F, 0x0F, 0x0F, 0x0F]
    assert all(w == [w[0]] * 4 for w in words)
    assert rig.drives.state == {n: OE for n in (1, 2, 3, 4)}
    # torque only once the drive reports OPERATION ENABLED, clamped to 0x6072
    assert taus[:3] == [[0, 0, 0, 0]] * 3
    assert taus[3] == [200, -200, 100, 1000]
    assert rig.sent(0x201)[3] == bytes.fromhex("0F00C800")
    assert rig.sent(0x202)[3] == bytes.fromhex("0F0038FF")
    assert not rig.fb.enable_failed


def test_enable_waits_for_all_switched_on(rig):
    rig.drives.ignore_cw[3] = 2               # node 3 misses the first two RPDOs (both 0x06)
    seq = [list(rig.cycle(DriveRequest.ENABLE).controlword) for _ in range(6)]
    # node 3 is ready at SYNC 4 and switched on at SYNC 5; the others wait at 0x07 until then
    assert [s[2] for s in seq] == [0x06, 0x06, 0x06, 0x07, 0x0F, 0x0F]
    assert [s[0] for s in seq] == [0x06, 0x07, 0x07, 0x07, 0x0F, 0x0F]
    assert not rig.fb.enable_failed


def test_enable_step_timeout_names_node(rig):
    rig.drives.ignore_cw[4] = 10**6           # node 4 never follows
    steps = rig.cfg.enable_step_timeout_ms * 1_000_000 // TS_NS    # 100 cycles
    for _ in range(steps + 1):
        fb = rig.cycle(DriveRequest.ENABLE)
        assert not fb.enable_failed
    fb = rig.cycle(DriveRequest.ENABLE)
    assert fb.enable_failed and fb.enable_timeout_node == 4
    # the others are switched on but never get 0x0F without node 4
    assert fb.controlword[:3] == [0x07, 0x07, 0x07] and fb.controlword[3] == 0x06


def test_disable_after_enable(rig):
    for _ in range(4):
        rig.cycle(DriveRequest.ENABLE, tau=(1.0,) * 4)
    seq = [(list(rig.cycle(DriveRequest.DISABLE, tau=(1.0,) * 4).controlword), list(rig.fb.tau_raw))
           for _ in range(3)]
    assert seq[0] == ([0x06] * 4, [0] * 4)    # shutdown, torque off at once
    assert seq[1][0] == [0x00] * 4            # then disable voltage
    assert rig.drives.state[1] == SOD


def test_quick_stop(rig):
    for _ in range(4):
        rig.cycle(DriveRequest.ENABLE)
    words = [list(rig.cycle(DriveRequest.QUICK_STOP).controlword)[0] for _ in range(4)]
    assert words == [0x02, 0x02, 0x00, 0x00]  # OE -> QSA -> SOD (0x605A = 2)
    assert rig.drives.state[1] == SOD


def test_fault_reset_edge(rig):
    rig.drives.state[2] = FAULT
    rig.cycle()
    assert rig.fb.state[1] == DriveState.FAULT
    words = [rig.cycle(DriveRequest.FAULT_RESET).controlword[1] for _ in range(3)]
    assert words == [0x80, 0x00, 0x00]        # rising edge, then the drive is switch-on disabled
    assert rig.fb.state[1] == DriveState.SWITCH_ON_DISABLED
    assert [rig.fb.controlword[i] for i in (0, 2, 3)] == [0x00] * 3


# --- supervision ----------------------------------------------------------------------------------------
def test_emcy_policy(rig):
    d = rig.drives
    rig.cycle()
    d.frame(0x082, bytes.fromhex("1023050000000000"))         # 0x2310 over-current: fault
    fb = rig.cycle()
    assert fb.emcy_fault == [0, 0x2310, 0, 0] and fb.emcy_count == 1
    d.frame(0x083, bytes.fromhex("2081000000000000"))         # 0x8120 error passive: warning
    fb = rig.cycle()
    assert fb.emcy_fault == [0, 0x2310, 0, 0] and rig.tr.emcy_warnings == 1
    d.frame(0x082, bytes.fromhex("0000000000000000"))         # error reset
    fb = rig.cycle()
    assert fb.emcy_fault == [0] * 4 and fb.emcy_count == 3
    assert [h[1:] for h in rig.tr.emcy_history] == [(2, 0x2310, 5), (3, 0x8120, 0), (2, 0, 0)]


def test_drive_heartbeat_lost(rig):
    # drives beat every 25 SYNCs (50 ms); timeout 150 ms = 75 cycles after the last beat
    for _ in range(50):
        fb = rig.cycle()
    assert fb.heartbeat_lost == [False] * 4
    rig.drives.silent.add(3)
    while rig.k < 50 + 75:
        fb = rig.cycle()
        assert not fb.heartbeat_lost[2]
    fb = rig.cycle()
    assert fb.heartbeat_lost == [False, False, True, False]
    assert fb.fresh == [True, True, False, True]


def test_drive_leaving_operational_is_a_comm_fault(rig):
    rig.cycle()
    rig.drives.frame(0x703, b"\x7f")                            # node 3 went pre-operational
    rig.cycle()
    assert rig.tr.comm_fault == [False, False, True, False] and rig.tr.nmt_state[2] == 0x7F
    rig.drives.frame(0x704, b"\x00")                            # node 4 rebooted on its own
    fb = rig.cycle()
    assert rig.tr.comm_fault[3] and fb.heartbeat_lost == [False, False, False, True]


def test_error_frames():
    # python-can's software filter (virtual bus) would drop error frames; SocketCAN filters in the
    # kernel, where error frames bypass CAN_RAW_FILTER. So this runs unfiltered.
    rig = Rig(hardware_filters=False)
    rig.cycle()
    rig.drives.frame(0x020, bytes(8), is_error_frame=True)      # no ACK: counted
    fb = rig.cycle()
    assert fb.error_frames == 1 and not fb.bus_off
    rig.drives.frame(0x004, bytes.fromhex("0004000000000000"), is_error_frame=True)  # rx warning
    fb = rig.cycle()
    assert fb.error_frames == 2 and not fb.bus_off
    rig.drives.frame(0x040, bytes(8), is_error_frame=True)      # bus-off: stop
    fb = rig.cycle()
    assert fb.error_frames == 3 and fb.bus_off
    assert rig.tr.error_classes[5] == 1 and rig.tr.error_classes[2] == 1 and rig.tr.error_classes[6] == 1
    rig.close()


def test_foreign_frames_without_filters():
    r = Rig(hardware_filters=False)
    try:
        r.cycle()
        d = r.drives
        d.frame(0x123, b"\x01")                                  # another id
        d.frame(0x181, bytes(8), ext=True)                       # extended id
        d.frame(0x181, b"", is_remote_frame=True, dlc=8)         # remote frame
        d.frame(0x185, bytes(8))                                 # node 5 is not ours
        d.frame(0x182, bytes(4))                                 # TPDO1 of the wrong length
        fb = r.cycle()
        assert fb.foreign_frames == 5
        assert fb.fresh == [True] * 4
    finally:
        r.close()


def test_filters_installed(rig):
    ids = sorted(f["can_id"] for f in rig.bus.filters)
    want = sorted(b + n for b in (0x080, 0x180, 0x280, 0x700, 0x580) for n in (1, 2, 3, 4))
    assert ids == want and all(f["can_mask"] == 0x7FF for f in rig.bus.filters)
    rig.cycle()
    rig.drives.frame(0x123, b"\x01")                             # dropped by the filter
    assert rig.cycle().foreign_frames == 0


class FailingBus(can.BusABC):
    """Sends fail with ENOBUFS (a full txqueue)."""

    def __init__(self) -> None:
        super().__init__(channel="x")

    def send(self, msg, timeout=None):
        raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)

    def _recv_internal(self, timeout):
        return None, False


def test_enobufs_counted():
    cfg = bus_config("unused")
    setups = [NodeSetup(n, SCALING) for n in (1, 2, 3, 4)]
    tr = CanTransport(FailingBus(), cfg, setups, barrier=lambda k: None)
    fb = Feedback()
    tr.start_cycle(1, TS_NS)          # SYNC + heartbeat
    tr.collect(TS_NS + 1_000_000, fb)
    tr.send([0.0] * 4, DriveRequest.DISABLE, fb)
    assert fb.tx_errors == 6 and "No buffer space" in tr.last_tx_error


# --- communication-fault recovery -----------------------------------------------------------------------
def test_comm_fault_reset_replays_configuration(rig):
    d = rig.drives
    for _ in range(30):
        rig.cycle()
    d.silent.add(2)
    for _ in range(80):
        fb = rig.cycle()
    assert fb.heartbeat_lost[1]
    d.silent.discard(2)
    d.received.clear()
    sdo_replies = []

    def drive2(k):
        for m in d.received:
            if m.arbitration_id == 0x000 and bytes(m.data) == b"\x82\x02":
                d.received.remove(m)
                d.frame(0x702, b"\x00")                        # boot-up after reset-communication
            elif m.arbitration_id == 0x602:
                sdo_replies.append(bytes(m.data))
                d.received.remove(m)
                d.frame(0x582, bytes([0x60]) + bytes(m.data[1:4]) + bytes(4))
            elif m.arbitration_id == 0x000 and bytes(m.data) == b"\x01\x02":
                d.received.remove(m)
                d.frame(0x702, b"\x05")
    d.after_sync.append(drive2)
    for _ in range(12):
        fb = rig.cycle(DriveRequest.FAULT_RESET)
    assert sdo_replies == [bytes.fromhex("2306100000000000"), bytes.fromhex("2F19100010000000"),
                           bytes.fromhex("2B17100032000000")]
    assert fb.heartbeat_lost == [False] * 4 and rig.tr.recovery_error == [""] * 4
    assert not rig.tr.comm_fault[1]


# --- deadline mode (no barrier): a responder thread, generous deadlines, no timing verdicts ---------------
def test_deadline_mode_collects_all_before_deadline():
    ch = f"transport-{next(_channel)}"
    cfg = bus_config(ch)
    drives = Drives(ch)
    stop = threading.Event()

    def respond():
        while not stop.is_set():
            msg = drives.bus.recv(0.05)
            if msg is not None and msg.arbitration_id == 0x080:
                for n in (1, 2, 4):                              # node 3 is silent
                    drives.frame(0x180 + n, drives.tpdo1(n))
    th = threading.Thread(target=respond, daemon=True)
    th.start()
    bus = can.Bus(interface="virtual", channel=ch)
    tr = CanTransport(bus, cfg, [NodeSetup(n, SCALING) for n in (1, 2, 3, 4)])
    fb = Feedback()
    try:
        t = time.monotonic_ns()
        tr.start_cycle(1, t)
        tr.collect(time.monotonic_ns() + 2_000_000_000, fb)     # generous: waits for node 3 only
        assert fb.fresh == [True, True, False, True]
    finally:
        stop.set()
        th.join()
        tr.close()
        bus.shutdown()
        drives.close()


# --- start-up + transport against the project's drive emulator, in lockstep ---------------------------
class SteppedClock:
    """Monotonic until `freeze()`, then advanced only by the test: the emulator's timers (heartbeat
    producer and consumer, RPDO event timer) follow the loop's fake clock."""

    def __init__(self) -> None:
        self.t: int | None = None

    def __call__(self) -> int:
        return time.monotonic_ns() if self.t is None else self.t

    def freeze(self) -> int:
        self.t = time.monotonic_ns()
        return self.t

    def advance(self, dt: int) -> int:
        assert self.t is not None
        self.t += dt
        return self.t


class EmulatorRig:
    def __init__(self, faults=(), **emu_cfg) -> None:
        from rtcontrol.core.geometry import RobotParams
        from rtcontrol.drivers.emulator.config import EmulatorConfig
        from rtcontrol.drivers.emulator.emulator import Emulator
        from rtcontrol.drivers.emulator.faults import FaultSpec
        from rtcontrol.drivers.master import DriveMaster

        ch = f"transport-emu-{next(_channel)}"
        with open(ROOT / "configs" / "robot.toml", "rb") as f:
            self.robot = RobotParams.from_dict(tomllib.load(f))
        self.cfg = bus_config(ch)
        self.clock = SteppedClock()
        specs = [FaultSpec(**f) for f in faults]
        # the emulator stamps its frames on the stepped clock and the transport attributes them on
        # it: SYNCs one period apart, as in the loop (on the wall clock they would follow each
        # other by far less than the sync window)
        self.emu = Emulator.from_config(self.robot, EmulatorConfig(channel=ch, **emu_cfg),
                                        clock=self.clock, faults=specs, tx_stamps="clock")
        self.emu.start()
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.master = DriveMaster(self.bus, self.cfg, self.robot)
        self.report = self.master.startup()
        self.t = self.clock.freeze()
        clock = self.clock
        self.tr = self.master.transport(barrier=self.barrier, frame_clock=lambda: clock() * 1e-9)
        self.fb = Feedback()
        self.k = 0

    def barrier(self, k: int) -> None:
        assert self.emu.wait_answered(k, 10.0), f"emulator did not answer SYNC {k}"

    def cycle(self, request=DriveRequest.DISABLE, tau=(0.0, 0.0, 0.0, 0.0)) -> Feedback:
        self.k += 1
        t = self.clock.advance(TS_NS)
        self.tr.start_cycle(self.k, t)
        self.tr.collect(t + 1_000_000, self.fb)
        self.tr.send(list(tau), request, self.fb)
        return self.fb

    def close(self) -> list[str]:
        try:
            return self.master.shutdown()
        finally:
            self.bus.shutdown()
            self.emu.stop()


@pytest.fixture
def emu_rig():
    r = EmulatorRig()
    yield r
    r.close()


def test_emulator_enable_feedback_and_torque(emu_rig):
    r = emu_rig
    fb = r.cycle()
    assert fb.fresh == [True] * 4
    assert fb.state == [DriveState.SWITCH_ON_DISABLED] * 4
    # positions: the emulator's joint angles quantised to 80 000 counts per revolution
    q_true = [float(v) for v in r.emu.mechanism.q]
    lsb = 2 * math.pi / 80000
    assert all(abs(a - b) <= 0.5 * lsb + 1e-12 for a, b in zip(fb.q, q_true, strict=True))
    n = 0
    while fb.state != [DriveState.OPERATION_ENABLED] * 4:
        fb = r.cycle(DriveRequest.ENABLE)
        n += 1
        assert n < 20 and not fb.enable_failed
    assert n >= 2
    fb = r.cycle(DriveRequest.ENABLE, tau=(0.1, -0.1, 0.1, -0.1))
    assert fb.tau_raw == [20, -20, 20, -20]        # 0.1 N m / (0.5 N m * 10 / 1000)
    fb = r.cycle(DriveRequest.ENABLE, tau=(0.1, -0.1, 0.1, -0.1))   # latched at this SYNC
    applied = [d.tau_joint for d in r.emu.drives]
    assert applied == pytest.approx([0.1, -0.1, 0.1, -0.1], abs=1e-12)
    words = []
    while fb.state != [DriveState.SWITCH_ON_DISABLED] * 4:
        words.append(r.cycle(DriveRequest.DISABLE).controlword[0])
        assert len(words) < 10
    # the drive reports a step one SYNC after latching it: 0x06 until ready, then 0x00
    assert words[0] == 0x06 and words[-1] == 0x00 and sorted(set(words)) == [0x00, 0x06]
    assert fb.tau_raw == [0] * 4
    assert fb.emcy_fault == [0] * 4 and fb.heartbeat_lost == [False] * 4 and fb.foreign_frames == 0
    # shutdown: drives pre-operational, their consumer of the controller heartbeat switched off
    assert r.master.shutdown() == []
    for d in r.emu.drives:
        assert d.nmt == 0x7F
        assert d.node.get_data(0x1016, 1) == bytes(4)


def test_emulator_faults_reach_feedback():
    r = EmulatorRig(faults=[
        {"kind": "tpdo_drop", "node": 2, "cycle": 5, "cycles": 1, "params": {"pdo": [1, 2]}},
        {"kind": "drive_fault", "node": 3, "cycle": 8, "params": {"code": 0x2310, "info": 0}},
        {"kind": "heartbeat_stop", "node": 4, "cycle": 10, "cycles": 0},
    ])
    try:
        seen_missing = None
        for _ in range(4):
            r.cycle()
        fb = r.cycle()
        seen_missing = list(fb.fresh)
        for _ in range(4):
            fb = r.cycle()
        assert seen_missing == [True, False, True, True]
        assert fb.emcy_fault[2] == 0x2310
        assert fb.state[2] in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE)
        for _ in range(120):
            fb = r.cycle()
        assert fb.heartbeat_lost == [False, False, False, True]
        assert fb.fresh == [True] * 4
    finally:
        r.close()


def test_emulator_comm_fault_reset():
    r = EmulatorRig(faults=[{"kind": "heartbeat_stop", "node": 2, "cycle": 3, "cycles": 100}])
    try:
        for _ in range(110):
            fb = r.cycle()
        assert fb.heartbeat_lost == [False, True, False, False]
        for _ in range(200):
            fb = r.cycle(DriveRequest.FAULT_RESET)
            if not r.tr.comm_fault[1] and not fb.heartbeat_lost[1]:
                break
        assert r.tr.recovery_error == [""] * 4
        assert fb.heartbeat_lost == [False] * 4
        reset = [m for m in r.tr.setups[1].comm_writes]
        assert reset and reset[0][0] == 0x1006           # the communication set-up was replayed
        for _ in range(3):
            fb = r.cycle()
        assert fb.fresh == [True] * 4                   # TPDO1 of node 2 mapped and sent again
        n = 0
        while fb.state != [DriveState.OPERATION_ENABLED] * 4:
            fb = r.cycle(DriveRequest.ENABLE)
            n += 1
            assert n < 20 and not fb.enable_failed
    finally:
        r.close()


# --- bus set-up --------------------------------------------------------------------------------------
def test_receive_buffer_raised_and_read_back():
    import socket

    from rtcontrol.drivers.bus import set_receive_buffer

    want = 8 * 1024 * 1024
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        before = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        forced, granted = set_receive_buffer(sock, want)
        assert granted == sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if forced:
            assert granted >= want              # Linux reports twice the requested size
        else:
            rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
            assert before <= granted <= 2 * max(rmem_max, want)


def test_open_virtual_bus_and_error():
    from rtcontrol.drivers.bus import BusError, open_bus

    cfg = bus_config(f"transport-{next(_channel)}")
    bus, info = open_bus(cfg)
    try:
        assert info.interface == "virtual" and info.txqueuelen is None and info.warnings == ()
        assert info.as_dict()["channel"] == cfg.channel
    finally:
        bus.shutdown()
    bad = bus_config("x", interface="no-such-interface")
    with pytest.raises(BusError) as err:
        open_bus(bad)
    assert "no-such-interface" in str(err.value)
