"""candump logs decoded and checked cycle by cycle, without the project's codec.

Byte layouts (design.md section 3, little-endian, CiA 301 / CiA 402):
  SYNC   0x080     1 byte: counter 1..overflow (0x1019), then back to 1
  TPDO1  0x180+n   8 bytes: statusword u16 (0x6041), position actual i32 (0x6064), torque actual i16 (0x6077)
  RPDO1  0x200+n   4 bytes: controlword u16 (0x6040), target torque i16 (0x6071)
  TPDO2  0x280+n   7 bytes: velocity actual i32 (0x606C), error code u16 (0x603F), mode display i8 (0x6061)
  NMT    0x000     2 bytes: command, node (0 = all)
  heartbeat 0x700+n  1 byte: NMT state (0x00 boot-up, 0x04 stopped, 0x05 operational, 0x7F pre-operational)

Order: frames are put in the order of their kernel timestamps (taken when a frame enters the
stack, i.e. when it is sent on vcan). The order of delivery to one socket is not enough: on a
multi-CPU machine a drive's answer, sent from another CPU, can reach candump's socket before the
SYNC it answers. Timestamps only order frames here; no check measures a time.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field

SYNC_ID = 0x080
NMT_ID = 0x000
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
EMCY_BASE = 0x080
SDO_TX_BASE = 0x580
HEARTBEAT_BASE = 0x700
NMT_STATES = {0x00, 0x04, 0x05, 0x7F}
MODE_CST = 10

_LINE = re.compile(r"^\((\d+\.\d+)\)\s+(\S+)\s+([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(R\d?|[0-9A-Fa-f]*)$")


@dataclass(frozen=True)
class Frame:
    index: int            # line in the capture (delivery order to candump)
    t: float              # kernel timestamp: orders frames, never judged as a time
    can_id: int
    extended: bool
    remote: bool
    dlc: int
    data: bytes

    def is_std(self, can_id: int, dlc: int | None = None) -> bool:
        """A standard-ID data frame with this ID (and length, if given)."""
        return (not self.extended and not self.remote and self.can_id == can_id
                and (dlc is None or self.dlc == dlc))

    def __str__(self) -> str:
        ident = f"{self.can_id:08X}" if self.extended else f"{self.can_id:03X}"
        body = f"R{self.dlc}" if self.remote else self.data.hex().upper()
        return f"#{self.index} {ident}#{body}"


@dataclass
class Capture:
    frames: list[Frame]
    drops: list[str] = field(default_factory=list)   # candump -d reports


def parse_candump(text: str) -> Capture:
    """Frames of a `candump -L -d` log. Lines that are neither frames nor drop reports fail."""
    frames: list[Frame] = []
    drops: list[str] = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        if "DROPCOUNT" in line or "dropped" in line:
            drops.append(line)
            continue
        m = _LINE.match(line)
        if m is None:
            raise ValueError(f"unexpected candump line: {line!r}")
        t, _, ident, body = m.groups()
        extended = len(ident) == 8
        if body.startswith("R"):
            dlc = int(body[1:]) if len(body) > 1 else 0
            frames.append(Frame(len(frames), float(t), int(ident, 16), extended, True, dlc, b""))
        else:
            data = bytes.fromhex(body)
            frames.append(Frame(len(frames), float(t), int(ident, 16), extended, False, len(data), data))
    frames.sort(key=lambda f: (f.t, f.index))
    return Capture(frames, drops)


# -- CiA 402 statusword, decoded from the standard's bit patterns --------------------------------

def cia402_state(statusword: int) -> str:
    """The drive state a statusword shows (CiA 402 table; bits 0-3, 5, 6)."""
    if statusword & 0x4F == 0x00:
        return "NOT_READY_TO_SWITCH_ON"
    if statusword & 0x4F == 0x40:
        return "SWITCH_ON_DISABLED"
    if statusword & 0x6F == 0x21:
        return "READY_TO_SWITCH_ON"
    if statusword & 0x6F == 0x23:
        return "SWITCHED_ON"
    if statusword & 0x6F == 0x27:
        return "OPERATION_ENABLED"
    if statusword & 0x6F == 0x07:
        return "QUICK_STOP_ACTIVE"
    if statusword & 0x4F == 0x0F:
        return "FAULT_REACTION_ACTIVE"
    if statusword & 0x4F == 0x08:
        return "FAULT"
    return f"INVALID(0x{statusword:04X})"


def is_enable_operation(controlword: int) -> bool:
    """Controlword 'enable operation' (xxxx 1111 with bit 7 clear)."""
    return controlword & 0x8F == 0x0F


@dataclass(frozen=True)
class Tpdo1:
    statusword: int
    position: int
    torque: int


@dataclass(frozen=True)
class Rpdo1:
    controlword: int
    target_torque: int


def decode_tpdo1(data: bytes) -> Tpdo1:
    sw = struct.unpack("<H", data[0:2])[0]
    pos = struct.unpack("<i", data[2:6])[0]
    tq = struct.unpack("<h", data[6:8])[0]
    return Tpdo1(sw, pos, tq)


def decode_rpdo1(data: bytes) -> Rpdo1:
    cw = struct.unpack("<H", data[0:2])[0]
    tq = struct.unpack("<h", data[2:4])[0]
    return Rpdo1(cw, tq)


# -- the cycle view ---------------------------------------------------------------------------------

@dataclass
class Cycle:
    """What the bus carried from one SYNC up to the next."""

    sync: Frame
    frames: list[Frame]


@dataclass
class CycleReport:
    cycles: list[Cycle]
    tpdo1: dict[int, list[tuple[int, Tpdo1]]]     # node -> [(cycle index, decoded)]
    rpdo1: dict[int, list[tuple[int, Rpdo1]]]
    late_tpdo1: int                               # answers that came after the next SYNC
    first_answered: dict[int, int]                # node -> first cycle index with its TPDO1


def split_cycles(frames: list[Frame]) -> tuple[list[Frame], list[Cycle]]:
    """(frames before the first SYNC, cycles)."""
    before: list[Frame] = []
    cycles: list[Cycle] = []
    for f in frames:
        if f.can_id == SYNC_ID and not f.extended and not f.remote:
            cycles.append(Cycle(f, []))
        elif cycles:
            cycles[-1].frames.append(f)
        else:
            before.append(f)
    return before, cycles


def check_sync_counters(cycles: list[Cycle], overflow: int) -> None:
    assert cycles, "no SYNC on the bus"
    prev = None
    for k, c in enumerate(cycles):
        assert c.sync.dlc == 1, f"cycle {k}: SYNC without a counter byte: {c.sync}"
        value = c.sync.data[0]
        assert 1 <= value <= overflow, f"cycle {k}: SYNC counter {value} outside 1..{overflow}"
        if prev is not None:
            want = prev % overflow + 1
            assert value == want, f"cycle {k}: SYNC counter {value} after {prev}, expected {want}"
        prev = value


def check_cycles(capture: Capture, nodes: tuple[int, ...], overflow: int,
                 emulator_killed: bool = False, end: int | None = None) -> CycleReport:
    """Assert the per-cycle structure of a controller + drives run and return the decoded PDOs.

    - every SYNC carries the counter, counting 1..overflow and around;
    - in every cycle but the last the controller sends exactly one RPDO1 (4 bytes) to each node
      (one thread sends SYNC, then the RPDOs, then sleeps: their order is the loop's own);
    - each node answers every SYNC from its first answer on with exactly one TPDO1 (8 bytes):
      matched in order, so an answer that comes after the next SYNC still counts for its own SYNC,
      but no SYNC goes unanswered and none is answered twice (unless the emulator was killed, when
      answers stop and only the "never twice" part holds).
    `end` limits the check to the frames before that index (the loop's run, before the shut-down
    sequence); the last cycle before it may be cut short.
    """
    assert not capture.drops, f"candump lost frames: {capture.drops}"
    _, cycles = split_cycles([f for f in capture.frames if end is None or f.index < end])
    check_sync_counters(cycles, overflow)
    tpdo1: dict[int, list[tuple[int, Tpdo1]]] = {n: [] for n in nodes}
    rpdo1: dict[int, list[tuple[int, Rpdo1]]] = {n: [] for n in nodes}
    for k, c in enumerate(cycles):
        seen_rpdo = {n: 0 for n in nodes}
        for f in c.frames:
            for n in nodes:
                if f.is_std(TPDO1_BASE + n, 8):
                    tpdo1[n].append((k, decode_tpdo1(f.data)))
                elif f.is_std(RPDO1_BASE + n, 4):
                    rpdo1[n].append((k, decode_rpdo1(f.data)))
                    seen_rpdo[n] += 1
                elif f.is_std(RPDO1_BASE + n):
                    raise AssertionError(f"cycle {k}: RPDO1 of node {n} with {f.dlc} bytes: {f}")
        last = k == len(cycles) - 1
        for n, count in seen_rpdo.items():
            if last:
                assert count <= 1, f"last cycle {k}: {count} RPDO1 to node {n}"
            else:
                assert count == 1, (f"cycle {k} (SYNC {c.sync}): {count} RPDO1 to node {n}; "
                                    f"frames {[str(f) for f in c.frames]}")
    late = 0
    first: dict[int, int] = {}
    for n in nodes:
        answers = [k for k, _ in tpdo1[n]]
        assert answers, f"node {n} never sent a TPDO1"
        k0 = answers[0]
        first[n] = k0
        # The j-th answer belongs to SYNC k0 + j: it can come in that cycle or later, never earlier.
        for j, k in enumerate(answers):
            assert k >= k0 + j, (f"node {n}: TPDO1 number {j} in cycle {k}, before SYNC {k0 + j} "
                                 "was sent: some SYNC was answered twice")
            if k > k0 + j:
                late += 1
        if not emulator_killed:
            want = {len(cycles) - k0} if end is None else {len(cycles) - k0, len(cycles) - k0 - 1}
            assert len(answers) in want, (
                f"node {n}: {len(answers)} TPDO1 for the {len(cycles) - k0} SYNCs from cycle {k0} on")
    return CycleReport(cycles, tpdo1, rpdo1, late, first)


def controller_sent(frame: Frame, nodes: tuple[int, ...], controller_id: int) -> bool:
    """Frames only the controller sends (SYNC, NMT, RPDO1/2, SDO requests, its heartbeat)."""
    if frame.extended:
        return False
    i = frame.can_id
    return (i in (SYNC_ID, NMT_ID, HEARTBEAT_BASE + controller_id)
            or any(i in (RPDO1_BASE + n, 0x300 + n, 0x600 + n) for n in nodes))


def is_drive_frame(frame: Frame, nodes: tuple[int, ...]) -> bool:
    """A frame as the configured drives send it: EMCY (8 B), TPDO1 (8 B), TPDO2 (7 B), heartbeat
    (1 B), SDO response (8 B); standard ID, data frame."""
    if frame.extended or frame.remote:
        return False
    for n in nodes:
        if frame.can_id == EMCY_BASE + n:
            return frame.dlc == 8
        if frame.can_id == TPDO1_BASE + n:
            return frame.dlc == 8
        if frame.can_id == TPDO2_BASE + n:
            return frame.dlc == 7
        if frame.can_id == HEARTBEAT_BASE + n:
            return frame.dlc == 1
        if frame.can_id == SDO_TX_BASE + n:
            return frame.dlc == 8
    return False


def passes_drive_filter(frame: Frame, nodes: tuple[int, ...]) -> bool:
    """Would a kernel CAN_RAW filter on the drives' standard COB-IDs (EMCY, TPDO1, TPDO2,
    heartbeat, SDO response; mask 0x7FF plus the EFF flag) let this frame through? The RTR flag
    is not in the mask, so remote frames with those IDs pass (can(7): can_filter semantics)."""
    if frame.extended:
        return False
    bases = (EMCY_BASE, TPDO1_BASE, TPDO2_BASE, HEARTBEAT_BASE, SDO_TX_BASE)
    ids = {base + n for n in nodes for base in bases}
    return frame.can_id in ids
