"""CiA 301 / CiA 402 codec of the controller side: frames, statusword/controlword, drive scaling.

Pure (stdlib + rtcontrol.runtime.io): no bus, no time. Every layout here is fixed by design.md
section 3 and tested against hand-computed bytes; the emulator has its own packing on purpose.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from rtcontrol.runtime.io import DriveRequest, DriveState

# --- COB-IDs (pre-defined connection set) -------------------------------------------------------
COB_NMT = 0x000
COB_SYNC = 0x080
COB_EMCY = 0x080      # + node id
COB_TPDO1 = 0x180
COB_RPDO1 = 0x200
COB_TPDO2 = 0x280
COB_SDO_TX = 0x580    # server -> client
COB_SDO_RX = 0x600    # client -> server
COB_HEARTBEAT = 0x700

PDO_COB_INVALID = 0x80000000   # COB-ID bit 31: PDO disabled

# --- NMT ------------------------------------------------------------------------------------------
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

HB_BOOTUP = 0x00
HB_STOPPED = 0x04
HB_OPERATIONAL = 0x05
HB_PRE_OPERATIONAL = 0x7F

# --- controlword (CiA 402, 0x6040) ----------------------------------------------------------------
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80

MODE_CST = 10   # 0x6060 / 0x6061: cyclic synchronous torque

# --- frame layouts --------------------------------------------------------------------------------
TPDO1 = struct.Struct("<Hih")    # 0x6041 statusword, 0x6064 position actual, 0x6077 torque actual
RPDO1 = struct.Struct("<Hh")     # 0x6040 controlword, 0x6071 target torque
TPDO2 = struct.Struct("<iHb")    # 0x606C velocity actual, 0x603F error code, 0x6061 mode display
EMCY = struct.Struct("<HB5s")    # error code, error register 0x1001, vendor bytes
NMT = struct.Struct("<BB")

# (index, subindex, bits) in frame order
TPDO1_MAP = ((0x6041, 0, 16), (0x6064, 0, 32), (0x6077, 0, 16))
RPDO1_MAP = ((0x6040, 0, 16), (0x6071, 0, 16))
TPDO2_MAP = ((0x606C, 0, 32), (0x603F, 0, 16), (0x6061, 0, 8))


def mapping_entry(index: int, subindex: int, bits: int) -> int:
    """A PDO mapping parameter entry (0x1600/0x1A00 sub n): index << 16 | subindex << 8 | length."""
    return (index << 16) | (subindex << 8) | bits


def sync_frame(counter: int) -> bytes:
    """SYNC payload with counter (0x1019 > 0): one byte, 1..overflow."""
    return bytes((counter,))


def next_sync_counter(counter: int, overflow: int) -> int:
    """CiA 301: the counter runs 1..overflow and starts again at 1."""
    return 1 if counter >= overflow else counter + 1


def nmt_frame(command: int, node_id: int) -> bytes:
    """NMT command to one node (node 0 = all)."""
    return NMT.pack(command, node_id)


def heartbeat_frame(nmt_state: int) -> bytes:
    return bytes((nmt_state,))


def decode_heartbeat(data: bytes | bytearray) -> int:
    """NMT state of a heartbeat (toggle bit masked; 0 = boot-up)."""
    return data[0] & 0x7F


def encode_rpdo1(controlword: int, torque_permille: int) -> bytes:
    return RPDO1.pack(controlword, torque_permille)


def decode_tpdo1(data: bytes | bytearray) -> tuple[int, int, int]:
    """-> (statusword, position actual in user units, torque actual in per mille)."""
    return TPDO1.unpack_from(data)  # type: ignore[return-value]


def decode_tpdo2(data: bytes | bytearray) -> tuple[int, int, int]:
    """-> (velocity actual in user units/s, error code 0x603F, mode display 0x6061)."""
    return TPDO2.unpack_from(data)  # type: ignore[return-value]


def decode_emcy(data: bytes | bytearray) -> tuple[int, int, bytes]:
    """-> (error code, error register, vendor bytes). Short frames are zero-padded."""
    if len(data) < 8:
        data = bytes(data) + bytes(8 - len(data))
    return EMCY.unpack_from(data)  # type: ignore[return-value]


# --- statusword -> state ---------------------------------------------------------------------------
def drive_state(statusword: int) -> DriveState:
    """CiA 402 state from the statusword (bits 0-3, 5, 6; bit 4 voltage-enabled is ignored)."""
    s = statusword & 0x6F
    if s == 0x21:
        return DriveState.READY_TO_SWITCH_ON
    if s == 0x23:
        return DriveState.SWITCHED_ON
    if s == 0x27:
        return DriveState.OPERATION_ENABLED
    if s == 0x07:
        return DriveState.QUICK_STOP_ACTIVE
    s = statusword & 0x4F
    if s == 0x00:
        return DriveState.NOT_READY_TO_SWITCH_ON
    if s == 0x40:
        return DriveState.SWITCH_ON_DISABLED
    if s == 0x0F:
        return DriveState.FAULT_REACTION_ACTIVE
    if s == 0x08:
        return DriveState.FAULT
    return DriveState.UNKNOWN


# --- request + state -> controlword ----------------------------------------------------------------
_ENABLE_STEP = {
    DriveState.SWITCH_ON_DISABLED: CW_SHUTDOWN,
    DriveState.READY_TO_SWITCH_ON: CW_SWITCH_ON,
    DriveState.SWITCHED_ON: CW_ENABLE_OPERATION,
    DriveState.OPERATION_ENABLED: CW_ENABLE_OPERATION,
}
# The state each enable word leads to (what confirms the step).
ENABLE_TARGET = {
    CW_SHUTDOWN: DriveState.READY_TO_SWITCH_ON,
    CW_SWITCH_ON: DriveState.SWITCHED_ON,
    CW_ENABLE_OPERATION: DriveState.OPERATION_ENABLED,
}


def enable_word(state: int, all_switched_on: bool) -> int:
    """Next word of 0x06 -> 0x07 -> 0x0F. Operation is enabled only once every drive is switched on,
    so the closed chain gets torque from all four at the same SYNC. A quick-stopped drive is first
    taken to switch-on disabled; a faulted one needs an explicit reset (never automatic)."""
    if state == DriveState.SWITCHED_ON and not all_switched_on:
        return CW_SWITCH_ON
    return _ENABLE_STEP.get(state, CW_DISABLE_VOLTAGE)  # type: ignore[call-overload, no-any-return]


def disable_word(state: int) -> int:
    """Shutdown (0x06) while the power stage is on, then disable voltage (0x00)."""
    if state == DriveState.OPERATION_ENABLED or state == DriveState.SWITCHED_ON:
        return CW_SHUTDOWN
    return CW_DISABLE_VOLTAGE


def quick_stop_word(state: int) -> int:
    """Quick stop (0x02) until the drive has left the powered states, then disable voltage."""
    if state in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE,
                 DriveState.SWITCHED_ON, DriveState.READY_TO_SWITCH_ON):
        return CW_QUICK_STOP
    return CW_DISABLE_VOLTAGE


def fault_reset_word(state: int, previous_word: int, held_cycles: int, hold_limit: int) -> int:
    """Rising edge of bit 7 while in FAULT: 0x00 -> 0x80, held up to `hold_limit` cycles, then
    released for one cycle so the next edge retries."""
    if state != DriveState.FAULT:
        return CW_DISABLE_VOLTAGE
    if previous_word & CW_FAULT_RESET and held_cycles < hold_limit:
        return CW_FAULT_RESET
    if previous_word & CW_FAULT_RESET:
        return CW_DISABLE_VOLTAGE
    return CW_FAULT_RESET


def controlword_for(request: int, state: int, all_switched_on: bool) -> int:
    """Controlword for DISABLE / ENABLE / QUICK_STOP (FAULT_RESET needs history: fault_reset_word)."""
    if request == DriveRequest.ENABLE:
        return enable_word(state, all_switched_on)
    if request == DriveRequest.QUICK_STOP:
        return quick_stop_word(state)
    return disable_word(state)


# --- positions ------------------------------------------------------------------------------------
def int32_delta(new: int, old: int) -> int:
    """new - old across int32 wrap-around (the shorter way round)."""
    return ((new - old + 0x80000000) & 0xFFFFFFFF) - 0x80000000


@dataclass(frozen=True)
class DriveScaling:
    """Drive units <-> SI at the joint, from the values read back from the drive.

    position: 0x6064 user units, `units_per_rev` per joint revolution (0x6092 feed / shaft revs);
    torque: per mille of the rated motor torque 0x6076 (mN m), times the gear ratio at the joint.
    """

    units_per_rev: float
    gear_ratio: float
    rated_torque_mnm: int
    max_permille: int

    @property
    def rad_per_unit(self) -> float:
        return 2.0 * math.pi / self.units_per_rev

    @property
    def nm_per_permille(self) -> float:
        """Joint N m per per mille of 0x6076."""
        return self.rated_torque_mnm * 1e-6 * self.gear_ratio

    def units_to_rad(self, units: int) -> float:
        return units * self.rad_per_unit

    def rad_to_units(self, q: float) -> int:
        return round(q / self.rad_per_unit)

    def permille_to_torque(self, permille: int) -> float:
        return permille * self.nm_per_permille

    def torque_to_permille(self, tau: float) -> int:
        """Rounded to the nearest per mille and clamped to +-max_permille (0x6072). NaN and +-inf
        -> 0: a non-finite torque is a fault upstream (the tick quick-stops), never full torque."""
        p = tau / self.nm_per_permille
        if p - p != 0.0:
            return 0
        lim = self.max_permille
        if p >= lim:
            return lim
        if p <= -lim:
            return -lim
        return round(p)


# --- expedited SDO (reconfiguration after NMT reset-communication, without canopen) ---------------
SDO_RESPONSE_DOWNLOAD = 0x60
SDO_ABORT = 0x80
_SDO = struct.Struct("<BHB4s")


def sdo_download_frame(index: int, subindex: int, data: bytes) -> bytes:
    """Expedited download request with size indicated (1..4 data bytes)."""
    n = len(data)
    if not 1 <= n <= 4:
        raise ValueError(f"expedited SDO carries 1..4 bytes, got {n}")
    command = 0x23 | ((4 - n) << 2)
    return _SDO.pack(command, index, subindex, bytes(data) + bytes(4 - n))


def decode_sdo_response(data: bytes | bytearray) -> tuple[int, int, int, int]:
    """-> (command byte, index, subindex, abort code or 0)."""
    if len(data) < 8:
        data = bytes(data) + bytes(8 - len(data))
    command, index, sub, payload = _SDO.unpack_from(data)
    abort = int.from_bytes(payload, "little") if command == SDO_ABORT else 0
    return command, index, sub, abort
