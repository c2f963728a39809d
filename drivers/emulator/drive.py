"""One emulated CiA 402 servo drive in cyclic synchronous torque mode (CST, mode 10).

The object dictionary comes from `drivers/eds/rtdrive.eds` and is served by the `canopen`
package's `LocalNode` / `SdoServer`; everything else (NMT, SYNC, PDOs, EMCY, heartbeat, the
CiA 402 power state machine) is implemented here, because `LocalNode` sends nothing by itself.
The PDO layouts are compiled from this drive's own object dictionary as configured over SDO
(communication parameters 0x14xx/0x18xx, mappings 0x16xx/0x1Axx), never from a shared codec.

The drive is passive: the emulator owns the bus and the clock and calls `on_nmt`, `on_sdo`,
`on_rpdo`, `on_heartbeat`, the SYNC phases `sync_accept` -> `sample` -> `sync_transmit` ->
`sync_latch`, and `poll(t_ns)` for the timers. Times are monotonic nanoseconds of the emulator's
(injectable) clock.

Behaviour worth knowing (CiA 301 / CiA 402 where they leave a choice):
- Statusword: bit 4 (voltage enabled) and bit 9 (remote) are set in every state after
  initialisation; bit 12 is set in OPERATION_ENABLED in CST ("drive follows the command
  value"); bit 11 (internal limit active) when the target torque was saturated; bit 7 (warning)
  while a communication error is active that did not fault the drive.
- RTSO + "enable operation" (0x0F) performs transitions 3 + 4 (IEC 61800-7-201).
- Quick stop in CST removes the torque at once (no torque ramp; the joint is not braked by the
  drive). 0x605A = 0: straight to SWITCH_ON_DISABLED; 1..4: QUICK_STOP_ACTIVE for one SYNC, then
  SWITCH_ON_DISABLED; 5..8: stay in QUICK_STOP_ACTIVE (transition 16 back with 0x0F).
- Fault reaction: torque off at once; FAULT_REACTION_ACTIVE is reported by the TPDOs of the next
  SYNC (or lasts one period of the clock when the drive is not OPERATIONAL), then FAULT. Fault
  reset (rising edge of controlword bit 7) is refused while the cause persists.
- 0x6007 (abort connection) applies on heartbeat-consumer timeout, RPDO event-timer timeout and
  when NMT leaves OPERATIONAL while the power stage is enabled: 0 none, 1 (and manufacturer
  values < 0) fault, 2 disable voltage, 3 quick stop.
- SYNC with the wrong length for 0x1019 (no counter byte expected / counter expected): ignored,
  EMCY 0x8240. Synchronous RPDOs that arrive later than 0x1007 after the last SYNC are dropped;
  synchronous TPDOs that would leave later than 0x1007 after their SYNC are not sent; a late one
  inside the window is sent, also after the next SYNC, and that SYNC's TPDOs queue behind it.
- TPDO transmission types 1..240 (every n-th SYNC counted from NMT start or from enabling the
  PDO); RPDO types 0..240 (latched at the next SYNC) and 254/255 (applied on reception).
- EMCY: u16 code LE, u8 error register 0x1001, byte 3 = 0, bytes 4..7 = u32 info LE (for a reset
  EMCY 0x0000: the code that cleared). Faults and errors enter 0x1003 (newest at sub 1, 8 deep).
- 0x6064 = raw increments x factor group (0x6092 feed / (0x608F resolution x 0x6091 gear)) +
  0x607C, int32 wrap-around. 0x606C is in the same user units per second.

Impersonating a real drive (`profile`, configs/drives/NAME.toml): the object dictionary is that
profile's EDS and nothing else, so every object it lacks is refused with abort 0x06020000 (canopen's
SDO server), read-only objects with 0x06010002, values outside the EDS LowLimit/HighLimit with
0x06090031/0x06090032. Without a factor group 0x6064 counts encoder increments (times 0x6093
where the drive has the older position factor); without 0x607C the profile's home object (or
none) offsets it; 0x6076 is in the profile's unit; bits the profile says the drive forces are set
in every TPDO COB-ID it stores. A SYNC whose length does not fit 0x1019 (absent = 0) is ignored
with EMCY 0x8240, or taken anyway when the profile says length_error = "ignore". Without 0x1006
the physics step per SYNC is the interpolation period 0x60C2. Node guarding (0x100C/0x100D):
a remote frame on 0x700 + id is answered with the NMT state and the toggle bit; once the first
one came, life guarding runs while the heartbeat producer 0x1017 is 0, and a missing guard request
for 0x100C x 0x100D ms is EMCY 0x8130 and the 0x6007 reaction.
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from importlib import resources
from pathlib import Path
from typing import Final

import canopen
from canopen.objectdictionary import ObjectDictionary, ODVariable
from canopen.sdo import SdoAbortedError

from rtcontrol.drivers.emulator.errors import EmulatorFault  # noqa: F401 - part of this module's API
from rtcontrol.drivers.profile import DriveProfile

# through the package, not __file__: a compiled (mypyc) module's __file__ is not its source's path
EDS_PATH = Path(str(resources.files("rtcontrol.drivers") / "eds" / "rtdrive.eds"))

TWO_PI: Final = 2.0 * math.pi


class Nmt(IntEnum):
    """NMT states as carried in the heartbeat byte."""

    INITIALISING = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class PowerState(IntEnum):
    """CiA 402 power drive system states."""

    NOT_READY_TO_SWITCH_ON = 1
    SWITCH_ON_DISABLED = 2
    READY_TO_SWITCH_ON = 3
    SWITCHED_ON = 4
    OPERATION_ENABLED = 5
    QUICK_STOP_ACTIVE = 6
    FAULT_REACTION_ACTIVE = 7
    FAULT = 8


S = PowerState
# The members as module constants: a member looked up through its enum class costs ~100 ns in
# CPython 3.11 (the state machine compares a dozen per SYNC and drive); a Final module constant is
# one global lookup in pure Python and a C static when compiled.
NOT_READY_TO_SWITCH_ON: Final = PowerState.NOT_READY_TO_SWITCH_ON
SWITCH_ON_DISABLED: Final = PowerState.SWITCH_ON_DISABLED
READY_TO_SWITCH_ON: Final = PowerState.READY_TO_SWITCH_ON
SWITCHED_ON: Final = PowerState.SWITCHED_ON
OPERATION_ENABLED: Final = PowerState.OPERATION_ENABLED
QUICK_STOP_ACTIVE: Final = PowerState.QUICK_STOP_ACTIVE
FAULT_REACTION_ACTIVE: Final = PowerState.FAULT_REACTION_ACTIVE
FAULT: Final = PowerState.FAULT
NMT_INITIALISING: Final = Nmt.INITIALISING
NMT_STOPPED: Final = Nmt.STOPPED
NMT_OPERATIONAL: Final = Nmt.OPERATIONAL
NMT_PRE_OPERATIONAL: Final = Nmt.PRE_OPERATIONAL
# Statusword state bits (0, 1, 2, 3, 5, 6) per CiA 402 table 30.
STATE_BITS: Final = {
    NOT_READY_TO_SWITCH_ON: 0x0000,
    SWITCH_ON_DISABLED: 0x0040,
    READY_TO_SWITCH_ON: 0x0021,
    SWITCHED_ON: 0x0023,
    OPERATION_ENABLED: 0x0027,
    QUICK_STOP_ACTIVE: 0x0007,
    FAULT_REACTION_ACTIVE: 0x000F,
    FAULT: 0x0008,
}
SW_VOLTAGE_ENABLED: Final = 0x0010
SW_WARNING: Final = 0x0080
SW_REMOTE: Final = 0x0200
SW_INTERNAL_LIMIT: Final = 0x0800
SW_FOLLOWS_COMMAND: Final = 0x1000   # CST: target torque used as input of the control loop

MODE_CST: Final = 10
POWER_ON: Final = (READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE)

# EMCY error codes (CiA 301 / CiA 402)
EMCY_RESET: Final = 0x0000
EMCY_COMMUNICATION: Final = 0x8100
EMCY_HEARTBEAT: Final = 0x8130
EMCY_PDO_LENGTH: Final = 0x8210
EMCY_PDO_LENGTH_EXCEEDED: Final = 0x8220
EMCY_SYNC_LENGTH: Final = 0x8240
EMCY_RPDO_TIMEOUT: Final = 0x8250

# SDO abort codes (CiA 301 table 22)
ABORT_UNSUPPORTED_ACCESS: Final = 0x06010000
ABORT_NOT_MAPPABLE: Final = 0x06040041
ABORT_PDO_LENGTH: Final = 0x06040042
ABORT_PARAMETER_INCOMPATIBLE: Final = 0x06040043
ABORT_VALUE_RANGE: Final = 0x06090030
ABORT_VALUE_TOO_HIGH: Final = 0x06090031
ABORT_VALUE_TOO_LOW: Final = 0x06090032
ABORT_NOT_IN_OD: Final = 0x06020000
ABORT_DEVICE_STATE: Final = 0x08000022

FAULT_HISTORY_DEPTH: Final = 8

# struct codes of the mappable CANopen basic types (CiA 301 data type indices)
_STRUCT_CODE: Final = {0x01: "?", 0x02: "b", 0x03: "h", 0x04: "i", 0x05: "B", 0x06: "H", 0x07: "I"}

_I32: Final = 1 << 32


def wrap_i32(v: int) -> int:
    """Two's-complement int32 wrap-around of an unbounded integer."""
    v &= _I32 - 1
    return v - _I32 if v >= 1 << 31 else v


def error_register_bits(code: int) -> int:
    """0x1001 bits for an error code: bit 0 generic always, plus the class bit (CiA 301 7.5.2.2)."""
    bits = 0x01
    hi = code >> 12
    if hi == 0x2:
        bits |= 0x02    # current
    elif hi == 0x3:
        bits |= 0x04    # voltage
    elif hi == 0x4:
        bits |= 0x08    # temperature
    elif code >> 8 in (0x81, 0x82):
        bits |= 0x10    # communication
    elif hi == 0x8:
        bits |= 0x20    # device profile specific (monitoring, control)
    elif code >> 8 == 0xFF:
        bits |= 0x80    # manufacturer specific
    return bits


@dataclass(slots=True)
class DrivePhysics:
    """What the hardware of one drive is, independent of its object dictionary."""

    node_id: int
    increments_per_motor_rev: int      # encoder lines x quadrature
    gear_ratio: float                  # motor turns per joint turn (the true gear)
    rated_torque_mNm: int              # 0x6076
    rated_current_mA: int = 3000       # 0x6075
    power_on_offset: int = 0           # raw absolute encoder reading at q = 0, increments
    noise_counts: float = 0.0          # standard deviation of the encoder noise, increments
    seed: int = 0
    vendor_id: int = 0
    product_code: int = 0x00000402
    revision: int = 0x00010000
    serial: int = 0

    @property
    def increments_per_joint_rev(self) -> float:
        return self.increments_per_motor_rev * self.gear_ratio


@dataclass(slots=True)
class FaultState:
    """Fault-injection switches of one drive, set by the fault script at each SYNC."""

    drop_tpdo: set[int] = field(default_factory=set)      # TPDO numbers not sent this SYNC
    delay_tpdo: dict[int, int] = field(default_factory=dict)   # TPDO number -> SYNCs of delay
    late_ns: int = 0                                      # TPDOs leave this long after the SYNC
    encoder_jump: int = 0                                 # accumulated slip, increments
    encoder_frozen: bool = False
    heartbeat_stopped: bool = False
    torque_limit: int | None = None                       # extra per-mille limit (derating)
    fault_cause: int = 0                                  # error code whose cause persists, 0 none


@dataclass(slots=True)
class _Pdo:
    number: int                 # 1-based
    comm: int                   # 0x1400 + n - 1 / 0x1800 + n - 1
    mapping: int                # 0x1600 + n - 1 / 0x1A00 + n - 1
    tx: bool
    cob: int = 0
    valid: bool = False
    ttype: int = 1
    event_ms: int = 0
    fmt: struct.Struct = field(default_factory=lambda: struct.Struct("<"))
    entries: list[tuple[int, int]] = field(default_factory=list)
    getters: list[Callable[[], int]] = field(default_factory=list)
    sources: list[int] = field(default_factory=list)   # per getter: its live object or -1
    setters: list[Callable[[int], None]] = field(default_factory=list)
    sync_seen: int = 0
    pending: bytes | None = None
    last_rx_ns: int | None = None
    timed_out: bool = False
    held: list[tuple[int, bytes]] = field(default_factory=list)   # (due SYNC, data) for delay faults


class _SdoLink:
    """The only part of a canopen Network the SDO server uses: sending its responses."""

    def __init__(self, drive: Drive) -> None:
        self._drive = drive

    def send_message(self, can_id: int, data: bytes | bytearray, remote: bool = False) -> None:
        self._drive._tx(can_id, bytes(data))


Transmit = Callable[[int, bytes], None]


class Drive:
    """One CiA 402 drive. `tx(cob_id, data)` puts a frame on the bus (the emulator decides
    whether it really goes out, e.g. during an injected bus silence)."""

    def __init__(self, phys: DrivePhysics, tx: Transmit, eds: str | Path | None = None,
                 profile: DriveProfile | None = None) -> None:
        if not 1 <= phys.node_id <= 127:
            raise ValueError(f"node id must be 1..127, got {phys.node_id}")
        self.phys = phys
        self.profile = profile
        if eds is None:
            eds = profile.eds if profile is not None else EDS_PATH
        self.forced_cob_bits = profile.forced_cob_bits if profile is not None else 0
        self.sync_length_tolerant = profile is not None and profile.sync_length_error == "ignore"
        self._mnm_per_unit = profile.mnm_per_torque_unit if profile is not None else 1.0
        self.node_id = phys.node_id
        self._tx = tx
        od = canopen.import_od(str(eds), phys.node_id)
        self._set_factory_defaults(od)
        self.od: ObjectDictionary = od
        self.node = canopen.LocalNode(phys.node_id, od)
        # NMT and heartbeat are ours (LocalNode's NmtSlave would start its own periodic thread)
        self.node._write_callbacks.clear()
        self.node.sdo.network = _SdoLink(self)  # type: ignore[assignment]
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.faults = FaultState()
        self._rng = random.Random(phys.seed * 1000 + phys.node_id)
        self.routes_changed = True
        # statistics
        self.rpdo_window_drops = 0
        self.tpdo_window_drops = 0
        self.sync_rejected = 0
        self.sdo_writes = 0                # SDO download requests served (scan must send none)
        self.sdo_requests = 0
        self.apply_sync_window = True      # False: RPDOs are never judged late (lockstep)
        self.nmt = NMT_INITIALISING
        self._power_on_state()

    # -- construction / reset ------------------------------------------------------------------
    def _set_factory_defaults(self, od: ObjectDictionary) -> None:
        p = self.phys
        gear = _ratio(p.gear_ratio)
        feed = p.increments_per_motor_rev * gear[0]
        if feed % gear[1]:
            feed_num, feed_den = feed, gear[1]
        else:
            feed_num, feed_den = feed // gear[1], 1
        rated_units = round(p.rated_torque_mNm / self._mnm_per_unit)
        values = {
            (0x608F, 1): p.increments_per_motor_rev, (0x608F, 2): 1,
            (0x6091, 1): gear[0], (0x6091, 2): gear[1],
            (0x6092, 1): feed_num, (0x6092, 2): feed_den,
            (0x6075, 0): p.rated_current_mA, (0x6076, 0): rated_units,
            (0x1018, 1): p.vendor_id, (0x1018, 2): p.product_code,
            (0x1018, 3): p.revision, (0x1018, 4): p.serial,
        }
        prof = self.profile
        if prof is not None and prof.position_object is not None:
            values[prof.position_object] = p.increments_per_motor_rev
        for (index, sub), value in values.items():
            var = _od_var(od, index, sub)
            if var is not None:
                var.default = int(value)

    def _power_on_state(self) -> None:
        self.state = NOT_READY_TO_SWITCH_ON
        self._cw_last = 0
        self._target = 0
        self._applied = 0               # per mille, the torque applied until the next SYNC
        self._torque_actual = 0         # 0x6077 as sampled
        self._limited = False
        self._error_code = 0            # 0x603F
        self._errors: dict[int, int] = {}   # active error code -> error register bits
        self._history: list[int] = []
        self._fra_since: int | None = None
        self._qs_pending = False
        self._raw = 0
        self._frozen_raw = 0
        self._pos = 0
        self._vel = 0
        self._mode = 0
        self.tau_joint = 0.0
        self.node.data_store.clear()
        self._reset_comm_state()
        self.state = SWITCH_ON_DISABLED   # transition 1: self-test passed

    def _reset_comm_state(self) -> None:
        self._consumers: list[list[int | None]] = []   # [node, timeout_ns, last_ns, timed_out]
        self.rpdos: list[_Pdo] = []
        self.tpdos: list[_Pdo] = []
        self._hb_next: int | None = None
        self._last_sync_ns: int | None = None
        self._tx_queued_ns = 0             # the last late synchronous TPDO leaves then (FIFO)
        self._sync_len_error = False
        self._guard_last: int | None = None
        self._guard_lost = False
        self._guard_toggle = 0
        self._load_config()

    def _load_config(self, pdos: bool = True) -> None:
        """Re-read the cached configuration values (and the PDO layouts) from the object dictionary."""
        v = self._opt
        sync_cob = v(0x1005, 0, 0x80) & 0x7FF
        if sync_cob != getattr(self, "sync_cob", None):
            self.routes_changed = True       # the emulator routes SYNC by this COB-ID
        self.sync_cob = sync_cob
        self.emcy_cob = v(0x1014, 0, 0x80 + self.node_id) & 0x7FF
        self.emcy_enabled = not v(0x1014, 0, 0) & 0x80000000
        self.period_us = v(0x1006, 0, 0)
        if not self.has(0x1006) and self.has(0x60C2, 1):
            # no cycle period object: the interpolation period is the cycle
            self.period_us = round(v(0x60C2, 1, 0) * 10.0 ** (v(0x60C2, 2, -3) + 6))
        self.window_us = v(0x1007, 0, 0)
        self.sync_overflow = v(0x1019, 0, 0)
        self.hb_ms = v(0x1017, 0, 0)
        self.guard_ms = v(0x100C, 0, 0)
        self.life_factor = v(0x100D, 0, 0)
        self.abort_option = v(0x6007, 0, 1)
        self.qs_option = v(0x605A, 0, 2)
        self.max_torque = v(0x6072, 0, 0x7FFF)
        self.max_current = v(0x6073, 0, 0x7FFF)
        if self.has(0x6076) and (self.profile is None or self.profile.torque_unit != "config"):
            self.rated_torque_mNm = v(0x6076, 0, 0) * self._mnm_per_unit
        else:
            self.rated_torque_mNm = float(self.phys.rated_torque_mNm)
        home = self.profile.home_offset if self.profile is not None else (0x607C, 0)
        self.home_offset = v(home[0], home[1], 0) if home is not None else 0
        self._mode = v(0x6060, 0, 0)
        inc = self.phys.increments_per_motor_rev
        enc = (v(0x608F, 1, inc), v(0x608F, 2, 1))
        gear = (v(0x6091, 1, 1), v(0x6091, 2, 1))
        feed = (v(0x6092, 1, inc), v(0x6092, 2, 1))
        # user units per increment = feed/shaft rev / (increments/motor rev * motor revs/shaft rev);
        # the older position factor 0x6093 converts user units to increments (num / divisor)
        self._fac_num = feed[0] * enc[1] * gear[1] * v(0x6093, 2, 1)
        self._fac_den = feed[1] * enc[0] * gear[0] * v(0x6093, 1, 1)
        if not pdos:
            return
        old = {c[0]: c for c in self._consumers}
        consumers: list[list[int | None]] = []
        for sub in range(1, 5):
            if not self.has(0x1016, sub):
                continue
            raw = v(0x1016, sub, 0)
            node, ms = (raw >> 16) & 0xFF, raw & 0xFFFF
            if node and ms:
                prev = old.get(node)
                last = prev[2] if prev is not None and prev[1] == ms * 1_000_000 else None
                consumers.append([node, ms * 1_000_000, last, 0])
        self._consumers = consumers
        self.rpdos = [self._build_pdo(n, tx=False) for n in (1, 2) if self.has(0x1400 + n - 1, 1)]
        self.tpdos = [self._build_pdo(n, tx=True) for n in (1, 2) if self.has(0x1800 + n - 1, 1)]
        self.routes_changed = True
        # reconfiguring a supervision restarts it: its error is gone with it
        if not any(c[3] for c in consumers):
            self._clear_error(EMCY_HEARTBEAT)
        if not any(p.timed_out for p in self.rpdos):
            self._clear_error(EMCY_RPDO_TIMEOUT)

    def _build_pdo(self, n: int, tx: bool) -> _Pdo:
        comm = (0x1800 if tx else 0x1400) + n - 1
        mapping = (0x1A00 if tx else 0x1600) + n - 1
        old = None
        for p in self.tpdos if tx else self.rpdos:
            if p.number == n:
                old = p
        cob_raw = self._val(comm, 1)
        pdo = _Pdo(number=n, comm=comm, mapping=mapping, tx=tx, cob=cob_raw & 0x7FF,
                   valid=not cob_raw & 0x80000000, ttype=self._val(comm, 2),
                   event_ms=self._opt(comm, 5, 0))
        count = self._val(mapping, 0)
        codes = "<"
        for sub in range(1, count + 1):
            entry = self._val(mapping, sub)
            index, subindex = entry >> 16, (entry >> 8) & 0xFF
            try:
                var = self._mappable(index, subindex, entry & 0xFF, tx)
            except SdoAbortedError:
                # a factory mapping naming an object this dictionary lacks: the PDO is unusable
                pdo.valid = False
                break
            codes += _STRUCT_CODE[int(var.data_type or 0)]
            pdo.entries.append((index, subindex))
            if tx:
                pdo.getters.append(self._getter(index, subindex))
                pdo.sources.append(index if subindex == 0 and index in self._LIVE_GETTERS else -1)
            else:
                pdo.setters.append(self._setter(index, subindex))
        pdo.fmt = struct.Struct(codes)
        if old is not None and old.valid and pdo.valid and old.entries == pdo.entries:
            pdo.sync_seen, pdo.last_rx_ns, pdo.timed_out = old.sync_seen, old.last_rx_ns, old.timed_out
            pdo.pending, pdo.held = old.pending, old.held
        return pdo

    # -- object access ---------------------------------------------------------------------------
    def _var(self, index: int, sub: int = 0) -> ODVariable:
        obj = self.od[index]
        return obj if isinstance(obj, ODVariable) else obj[sub]

    def _val(self, index: int, sub: int = 0) -> int:
        var = self._var(index, sub)
        return int(var.decode_raw(self.node.get_data(index, sub)))  # type: ignore[arg-type]

    def has(self, index: int, sub: int = 0) -> bool:
        """True when this drive's object dictionary (its EDS) has the object."""
        return _od_var(self.od, index, sub) is not None

    def _opt(self, index: int, sub: int, default: int) -> int:
        """The object's value, or `default` when this drive has no such object."""
        return self._val(index, sub) if self.has(index, sub) else default

    def value(self, index: int, sub: int = 0) -> int:
        """Current value of an object (as an SDO read would return it)."""
        return self._val(index, sub)

    def _mappable(self, index: int, sub: int, bits: int, tx: bool) -> ODVariable:
        try:
            var = self._var(index, sub)
        except KeyError:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE) from None
        if not var.pdo_mappable or var.data_type not in _STRUCT_CODE:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        if (tx and not var.readable) or (not tx and not var.writable):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        if bits != len(var):
            raise SdoAbortedError(ABORT_PARAMETER_INCOMPATIBLE)
        return var

    _LIVE_GETTERS = {
        0x1001: "_error_register", 0x603F: "_error_code_value", 0x6041: "statusword",
        0x6061: "_mode_display", 0x6063: "_raw_value", 0x6064: "_pos_value",
        0x606C: "_vel_value", 0x6077: "_torque_actual_value", 0x6040: "_cw_value",
        0x6071: "_target_value",
    }

    def _live(self, index: int) -> int:
        """The value of the live object `index` (a key of _LIVE_GETTERS): what its getter
        returns, read here without a call through Python for every mapped entry."""
        if index == 0x6041:
            return self.statusword()
        if index == 0x6064:
            return self._pos
        if index == 0x6077:
            return self._torque_actual
        if index == 0x606C:
            return self._vel
        if index == 0x603F:
            return self._error_code
        if index == 0x6061:
            return self._mode
        if index == 0x6063:
            return self._raw
        if index == 0x1001:
            return self._error_register()
        if index == 0x6040:
            return self._cw_last
        return self._target     # 0x6071

    def _getter(self, index: int, sub: int) -> Callable[[], int]:
        name = self._LIVE_GETTERS.get(index) if sub == 0 else None
        if name is not None:
            return getattr(self, name)  # type: ignore[no-any-return]
        return lambda: self._val(index, sub)

    def _setter(self, index: int, sub: int) -> Callable[[int], None]:
        if (index, sub) == (0x6040, 0):
            return self._rx_controlword
        if (index, sub) == (0x6071, 0):
            return self._rx_target

        def write(value: int) -> None:
            var = self._var(index, sub)
            try:
                self.node.set_data(index, sub, var.encode_raw(value), check_writable=True)
            except SdoAbortedError:
                return
            self._load_config(pdos=False)
        return write

    # live values (read callbacks and TPDO getters)
    def _error_register(self) -> int:
        reg = 0
        for bits in self._errors.values():
            reg |= bits
        return reg

    def _error_code_value(self) -> int:
        return self._error_code

    def _mode_display(self) -> int:
        return self._mode

    def _raw_value(self) -> int:
        return self._raw

    def _pos_value(self) -> int:
        return self._pos

    def _vel_value(self) -> int:
        return self._vel

    def _torque_actual_value(self) -> int:
        return self._torque_actual

    def _cw_value(self) -> int:
        return self._cw_last

    def _target_value(self) -> int:
        return self._target

    def statusword(self) -> int:
        sw = STATE_BITS[self.state] | SW_REMOTE
        if self.state != NOT_READY_TO_SWITCH_ON:
            sw |= SW_VOLTAGE_ENABLED
        if self.state == OPERATION_ENABLED and self._mode == MODE_CST:
            sw |= SW_FOLLOWS_COMMAND
        if self._limited:
            sw |= SW_INTERNAL_LIMIT
        if self.state not in (FAULT, FAULT_REACTION_ACTIVE) and self._errors:
            sw |= SW_WARNING
        return sw

    def _on_read(self, index: int, subindex: int, od: ODVariable) -> int | None:
        if index == 0x1003:
            if subindex == 0:
                return len(self._history)
            if subindex <= len(self._history):
                return self._history[subindex - 1]
            raise SdoAbortedError(0x08000024)   # no data available
        name = self._LIVE_GETTERS.get(index)
        if name is not None:
            return int(getattr(self, name)())
        return None

    # -- SDO writes: validation happens before the value is stored -----------------------------
    def _on_write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        value = int(od.decode_raw(data))  # type: ignore[arg-type]
        if od.min is not None and value < od.min:
            raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
        if od.max is not None and value > od.max:
            raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
        if index == 0x1003:
            if subindex != 0 or value != 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self._history.clear()
        elif index in (0x1005, 0x1014):
            extended = value & 0x20000000
            producer = index == 0x1005 and value & 0x40000000   # this drive never produces SYNC
            if extended or producer:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == 0x1006:
            pass
        elif index == 0x1019:
            if self._opt(0x1006, 0, 0) != 0:
                raise SdoAbortedError(ABORT_DEVICE_STATE)
            if value == 1 or value > 240:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == 0x1016:
            node, ms = (value >> 16) & 0xFF, value & 0xFFFF
            if value >> 24 or node > 127:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if node and ms:
                for sub in range(1, 5):
                    other = self._opt(0x1016, sub, 0)
                    if sub != subindex and (other >> 16) & 0xFF == node and other & 0xFFFF:
                        raise SdoAbortedError(ABORT_PARAMETER_INCOMPATIBLE)
        elif index in (0x1400, 0x1401, 0x1800, 0x1801):
            self._check_pdo_comm(index, subindex, value)
        elif index in (0x1600, 0x1601, 0x1A00, 0x1A01):
            self._check_pdo_mapping(index, subindex, value)
        elif index == 0x6040:
            self._apply_controlword(value, None)
        elif index == 0x6060:
            if value not in (0, MODE_CST):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self._mode = value
        elif index == 0x6071:
            self._target = value
        elif index in (0x6072, 0x6073):
            if value > 0x7FFF:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
        elif index in (0x608F, 0x6091, 0x6092):
            if value == 0:
                raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
        elif index == 0x6007:
            if value > 3:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == 0x605A:
            if not 0 <= value <= 8:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        self._dirty = True

    def _pdo_of(self, index: int) -> _Pdo:
        tx = index >= 0x1800
        n = (index & 0xFF) + 1
        return (self.tpdos if tx else self.rpdos)[n - 1]

    def _check_pdo_comm(self, index: int, sub: int, value: int) -> None:
        pdo = self._pdo_of(index)
        if sub == 1:
            if value & 0x20000000:               # 29-bit identifiers not supported
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            new_valid = not value & 0x80000000
            if pdo.valid and new_valid and (value & 0x7FF) != pdo.cob:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if new_valid and not 0x80 < (value & 0x7FF) < 0x580:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif sub == 2:
            allowed = (1 <= value <= 240) if pdo.tx else (value <= 240 or value >= 254)
            if not allowed:
                raise SdoAbortedError(ABORT_VALUE_RANGE)

    def _check_pdo_mapping(self, index: int, sub: int, value: int) -> None:
        tx = index >= 0x1A00
        pdo = (self.tpdos if tx else self.rpdos)[(index & 0xFF)]
        if pdo.valid:
            raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)
        count = self._val(index, 0)
        if sub == 0:
            entries = sum(1 for s in range(1, 65) if self.has(index, s))
            if value > entries:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
            bits = 0
            for s in range(1, value + 1):
                entry = self._val(index, s)
                self._mappable(entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF, tx)
                bits += entry & 0xFF
            if bits > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
        else:
            if count != 0:
                raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)
            if value:
                self._mappable(value >> 16, (value >> 8) & 0xFF, value & 0xFF, tx)

    def on_sdo(self, data: bytes, t_ns: int) -> None:
        """An SDO request to this drive (COB-ID 0x600 + n)."""
        if self.nmt not in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL) or len(data) < 8:
            return
        self._dirty = False
        hb_before = self.hb_ms
        self.sdo_requests += 1
        if data[0] >> 5 == 1:               # initiate download (client command specifier 1)
            self.sdo_writes += 1
        self.node.sdo.on_request(0x600 + self.node_id, data, 0.0)
        if self._dirty:
            self._force_bits()
            self._load_config()
            if self.hb_ms != hb_before:      # a new producer time restarts the heartbeat timer
                self._hb_next = t_ns + self.hb_ms * 1_000_000 if self.hb_ms else None

    def _force_bits(self) -> None:
        """Bits the real drive forces in its TPDO COB-IDs (e.g. bit 30, no RTR)."""
        if not self.forced_cob_bits:
            return
        for comm in (0x1800, 0x1801, 0x1802, 0x1803):
            if self.has(comm, 1):
                raw = self._val(comm, 1)
                if raw & self.forced_cob_bits != self.forced_cob_bits:
                    self.node.data_store.setdefault(comm, {})[1] = struct.pack(
                        "<I", raw | self.forced_cob_bits)

    # -- NMT ----------------------------------------------------------------------------------------
    def boot(self, t_ns: int) -> None:
        """Power on: initialisation, boot-up message, PRE-OPERATIONAL."""
        self._power_on_state()
        self._enter_preop(t_ns)

    def _enter_preop(self, t_ns: int) -> None:
        self.nmt = NMT_PRE_OPERATIONAL
        self._tx(0x700 + self.node_id, b"\x00")
        self._hb_next = t_ns + self.hb_ms * 1_000_000 if self.hb_ms else None

    def on_nmt(self, command: int, t_ns: int) -> None:
        if command == 0x01:
            if self.nmt in (NMT_PRE_OPERATIONAL, NMT_STOPPED):
                self.nmt = NMT_OPERATIONAL
                for p in self.rpdos + self.tpdos:
                    p.sync_seen, p.pending, p.last_rx_ns, p.timed_out = 0, None, None, False
                    p.held.clear()
        elif command == 0x02:
            self._leave_operational(t_ns)
            self.nmt = NMT_STOPPED
        elif command == 0x80:
            self._leave_operational(t_ns)
            self.nmt = NMT_PRE_OPERATIONAL
        elif command == 0x81:
            self._leave_operational(t_ns)
            self.boot(t_ns)
        elif command == 0x82:
            self._leave_operational(t_ns)
            for index in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
                del self.node.data_store[index]
            self._clear_error(EMCY_HEARTBEAT)
            self._clear_error(EMCY_RPDO_TIMEOUT)
            self._clear_error(EMCY_SYNC_LENGTH)
            self._reset_comm_state()
            self._enter_preop(t_ns)

    def _leave_operational(self, t_ns: int) -> None:
        if self.nmt == NMT_OPERATIONAL and self.state in POWER_ON:
            self._abort_connection(t_ns, None)

    def on_guard(self, t_ns: int) -> None:
        """A node-guarding request (remote frame on 0x700 + id): NMT state with the toggle bit."""
        if self.nmt == NMT_INITIALISING:
            return
        self._tx(0x700 + self.node_id, bytes((int(self.nmt) | self._guard_toggle,)))
        self._guard_toggle ^= 0x80
        self._guard_last = t_ns
        if self._guard_lost:
            self._guard_lost = False
            if not any(c[3] for c in self._consumers):
                self._clear_error(EMCY_HEARTBEAT)

    def _guard_deadline(self) -> int | None:
        if (self._guard_last is None or self._guard_lost or self.hb_ms
                or not self.guard_ms or not self.life_factor):
            return None
        return self._guard_last + self.guard_ms * self.life_factor * 1_000_000

    def on_heartbeat(self, node: int, t_ns: int) -> None:
        for c in self._consumers:
            if c[0] == node:
                c[2] = t_ns
                if c[3]:
                    c[3] = 0
                    if not any(o[3] for o in self._consumers):
                        self._clear_error(EMCY_HEARTBEAT)

    # -- timers -----------------------------------------------------------------------------------
    def poll(self, t_ns: int) -> None:
        """Heartbeat producer, heartbeat consumers, RPDO event timers, fault reaction outside SYNC."""
        if self._hb_next is not None and t_ns >= self._hb_next:
            if not self.faults.heartbeat_stopped:
                self._tx(0x700 + self.node_id, bytes((int(self.nmt),)))
            step = self.hb_ms * 1_000_000
            self._hb_next += step
            if self._hb_next <= t_ns:
                self._hb_next = t_ns + step
        if self.nmt == NMT_INITIALISING:
            return
        for c in self._consumers:
            last, timeout = c[2], c[1]
            if last is not None and not c[3] and t_ns - last > timeout:  # type: ignore[operator]
                c[3] = 1
                self._add_error(EMCY_HEARTBEAT, c[0] or 0)  # type: ignore[arg-type]
                self._abort_connection(t_ns, EMCY_HEARTBEAT)
        guard_due = self._guard_deadline()
        if guard_due is not None and t_ns > guard_due:
            self._guard_lost = True                 # life guarding: the controller went silent
            self._add_error(EMCY_HEARTBEAT, 0)
            self._abort_connection(t_ns, EMCY_HEARTBEAT)
        if self.nmt == NMT_OPERATIONAL:
            for p in self.rpdos:
                if (p.valid and p.event_ms and p.last_rx_ns is not None and not p.timed_out
                        and t_ns - p.last_rx_ns > p.event_ms * 1_000_000):
                    p.timed_out = True
                    self._add_error(EMCY_RPDO_TIMEOUT, p.number)
                    self._abort_connection(t_ns, EMCY_RPDO_TIMEOUT)
        else:
            # without SYNC the automatic transitions run on the clock
            if self.state == FAULT_REACTION_ACTIVE and (
                    self._fra_since is None or t_ns - self._fra_since >= max(self.period_us, 2000) * 1000):
                self.state = FAULT
            elif self.state == QUICK_STOP_ACTIVE and self._qs_pending:
                self.state = SWITCH_ON_DISABLED
                self._qs_pending = False

    def next_timer_ns(self) -> int | None:
        """Earliest time poll() has something to do (for sleeping in real time)."""
        times = [self._hb_next] if self._hb_next is not None else []
        guard_due = self._guard_deadline()
        if guard_due is not None:
            times.append(guard_due + 1)
        for c in self._consumers:
            if c[2] is not None and not c[3]:
                times.append(c[2] + c[1])  # type: ignore[operator]
        for p in self.rpdos:
            if p.valid and p.event_ms and p.last_rx_ns is not None and not p.timed_out:
                times.append(p.last_rx_ns + p.event_ms * 1_000_000 + 1)
        return min(times) if times else None  # type: ignore[type-var]

    # -- errors and EMCY ------------------------------------------------------------------------------
    def _emcy(self, code: int, info: int) -> None:
        if self.emcy_enabled:
            self._tx(self.emcy_cob, struct.pack("<HBBI", code, self._error_register(), 0,
                                                info & 0xFFFFFFFF))

    def _add_error(self, code: int, info: int = 0) -> None:
        if code in self._errors:
            return
        self._errors[code] = error_register_bits(code)
        self._history.insert(0, (code & 0xFFFF) | ((info & 0xFFFF) << 16))
        del self._history[FAULT_HISTORY_DEPTH:]
        self._emcy(code, info)

    def _clear_error(self, code: int) -> None:
        if self._errors.pop(code, None) is not None:
            self._emcy(EMCY_RESET, code)

    def fault(self, code: int, info: int = 0, t_ns: int | None = None) -> None:
        """A drive fault (CiA 402 transition 13): EMCY, torque off, FAULT_REACTION_ACTIVE."""
        self._add_error(code, info)
        if self.state not in (FAULT_REACTION_ACTIVE, FAULT):
            self.state = FAULT_REACTION_ACTIVE
            self._fra_since = t_ns
            self._error_code = code
            self._torque_off()

    def _abort_connection(self, t_ns: int, code: int | None) -> None:
        option = self.abort_option
        if option == 0 or self.state not in POWER_ON:
            return
        if option == 1 or option < 0:
            self.fault(code if code is not None else EMCY_COMMUNICATION, 0, t_ns)
        elif option == 2:
            self.state = SWITCH_ON_DISABLED
            self._torque_off()
        elif option == 3:
            if self.state == OPERATION_ENABLED:
                self._enter_quick_stop()
            else:
                self.state = SWITCH_ON_DISABLED
                self._torque_off()

    def _torque_off(self) -> None:
        self._applied = 0
        self.tau_joint = 0.0

    def _enter_quick_stop(self) -> None:
        self._torque_off()
        if self.qs_option == 0:
            self.state = SWITCH_ON_DISABLED
        else:
            self.state = QUICK_STOP_ACTIVE
            self._qs_pending = self.qs_option <= 4

    # -- CiA 402 state machine ------------------------------------------------------------------------
    def _apply_controlword(self, cw: int, t_ns: int | None) -> None:
        prev, self._cw_last = self._cw_last, cw
        st = self.state
        if st == FAULT:
            if cw & 0x80 and not prev & 0x80:
                self._fault_reset()
            return
        if st in (NOT_READY_TO_SWITCH_ON, FAULT_REACTION_ACTIVE) or cw & 0x80:
            return
        disable_voltage = not cw & 0x02          # xxxx xx0x
        quick_stop = (cw & 0x06) == 0x02         # xxxx x01x
        shutdown = (cw & 0x07) == 0x06           # xxxx x110
        switch_on = (cw & 0x0F) == 0x07          # xxxx 0111 (also "disable operation")
        enable = (cw & 0x0F) == 0x0F             # xxxx 1111
        new = st
        if st == SWITCH_ON_DISABLED:
            if shutdown:
                new = READY_TO_SWITCH_ON                       # 2
        elif st == READY_TO_SWITCH_ON:
            if switch_on:
                new = SWITCHED_ON                              # 3
            elif enable:
                new = OPERATION_ENABLED                        # 3 + 4
            elif disable_voltage or quick_stop:
                new = SWITCH_ON_DISABLED                       # 7
        elif st == SWITCHED_ON:
            if shutdown:
                new = READY_TO_SWITCH_ON                       # 6
            elif enable:
                new = OPERATION_ENABLED                        # 4
            elif disable_voltage or quick_stop:
                new = SWITCH_ON_DISABLED                       # 10
        elif st == OPERATION_ENABLED:
            if switch_on:
                new = SWITCHED_ON                              # 5
            elif shutdown:
                new = READY_TO_SWITCH_ON                       # 8
            elif disable_voltage:
                new = SWITCH_ON_DISABLED                       # 9
            elif quick_stop:
                self._enter_quick_stop()                         # 11
                return
        elif st == QUICK_STOP_ACTIVE:
            if disable_voltage:
                new = SWITCH_ON_DISABLED                       # 12
            elif enable and self.qs_option >= 5:
                new = OPERATION_ENABLED                        # 16
        if new != st:
            self.state = new
            self._qs_pending = False
            if new != OPERATION_ENABLED:
                self._torque_off()

    def _fault_reset(self) -> None:
        if self.faults.fault_cause or self._guard_lost or any(c[3] for c in self._consumers) or any(
                p.timed_out for p in self.rpdos):
            return
        self.state = SWITCH_ON_DISABLED                        # 15
        code, self._error_code = self._error_code, 0
        self._fra_since = None
        if code:
            self._clear_error(code)

    # -- SYNC and PDOs -----------------------------------------------------------------------------
    def sync_accept(self, data: bytes, t_ns: int) -> bool:
        """First phase of a SYNC: length check against 0x1019 and the state of the drive.
        Returns True when the drive takes part in this SYNC (NMT OPERATIONAL, valid SYNC)."""
        if self.nmt != NMT_OPERATIONAL:
            return False
        expected = 1 if self.sync_overflow else 0
        if len(data) != expected and not (self.sync_length_tolerant and len(data) <= 1):
            self.sync_rejected += 1
            if not self._sync_len_error:
                self._sync_len_error = True
                self._add_error(EMCY_SYNC_LENGTH, len(data))
            return False
        if self._sync_len_error:
            self._sync_len_error = False
            self._clear_error(EMCY_SYNC_LENGTH)
        self._last_sync_ns = t_ns
        return True

    def sample(self, q: float, qd: float) -> None:
        """Sample the encoder and the drive's own values at the SYNC instant (q, qd joint side)."""
        f = self.faults
        cpr = self.phys.increments_per_joint_rev
        if f.encoder_frozen:
            raw = self._frozen_raw
        else:
            x = q * cpr / TWO_PI
            if self.phys.noise_counts:
                x += self._rng.gauss(0.0, self.phys.noise_counts)
            raw = math.floor(x + 0.5) + self.phys.power_on_offset + f.encoder_jump
            self._frozen_raw = raw
        num, den = self._fac_num, self._fac_den
        self._raw = wrap_i32(raw)
        self._pos = wrap_i32((2 * raw * num + den) // (2 * den) + self.home_offset)
        self._vel = wrap_i32(math.floor(qd * cpr / TWO_PI * num / den + 0.5))
        self._torque_actual = self._applied

    def sync_transmit(self, sync_index: int, t_sync_ns: int) -> list[tuple[int, int, bytes]]:
        """TPDOs due at this SYNC: a list of (send time ns, COB-ID, data). Delay faults hold
        frames back; the emulator sends the rest at their time."""
        out: list[tuple[int, int, bytes]] = []
        f = self.faults
        # one transmit queue, in order: an answer to this SYNC leaves after a late answer to the
        # previous one that is still queued (then judged against this SYNC's window, like it)
        t_send = max(t_sync_ns + f.late_ns, self._tx_queued_ns)
        window_ns = self.window_us * 1000
        for p in self.tpdos:
            if not p.valid:
                continue
            if p.held:
                for item in [h for h in p.held if h[0] <= sync_index]:
                    p.held.remove(item)
                    out.append((t_sync_ns, p.cob, item[1]))
            p.sync_seen += 1
            if p.sync_seen % p.ttype:
                continue
            if p.number in f.drop_tpdo:
                continue
            sources, getters = p.sources, p.getters
            data = p.fmt.pack(*[self._live(sources[i]) if sources[i] >= 0 else getters[i]()
                                for i in range(len(getters))])
            delay = f.delay_tpdo.get(p.number, 0)
            if delay:
                p.held.append((sync_index + delay, data))
                continue
            if window_ns and t_send - t_sync_ns > window_ns:
                self.tpdo_window_drops += 1
                continue
            out.append((t_send, p.cob, data))
            if t_send > t_sync_ns:
                self._tx_queued_ns = t_send
        return out

    def sync_latch(self) -> None:
        """Last phase of a SYNC: automatic transitions, then the RPDOs received since the previous
        SYNC take effect, then the torque for the next period is set."""
        if self.state == FAULT_REACTION_ACTIVE:
            self.state = FAULT
        elif self.state == QUICK_STOP_ACTIVE and self._qs_pending:
            self.state = SWITCH_ON_DISABLED
            self._qs_pending = False
        for p in self.rpdos:
            if p.pending is not None and p.ttype <= 240:
                data, p.pending = p.pending, None
                self._unpack(p, data)
        self._update_torque()

    def _unpack(self, p: _Pdo, data: bytes) -> None:
        # fmt and setters come from the same mapping entries (_build_pdo): one value per setter
        values = p.fmt.unpack_from(data)
        setters = p.setters
        for i in range(len(setters)):
            setters[i](values[i])

    def _rx_controlword(self, value: int) -> None:
        self._apply_controlword(value, None)

    def _rx_target(self, value: int) -> None:
        self._target = value

    def _update_torque(self) -> None:
        if self.state != OPERATION_ENABLED or self._mode != MODE_CST:
            self._applied = 0
            self._limited = False
            self.tau_joint = 0.0
            return
        limit = min(self.max_torque, self.max_current)
        if self.faults.torque_limit is not None:
            limit = min(limit, self.faults.torque_limit)
        target = self._target
        applied = max(-limit, min(limit, target))
        self._limited = applied != target
        self._applied = applied
        # per mille of the rated motor torque (mN m) -> N m at the motor -> joint side
        self.tau_joint = applied * self.rated_torque_mNm * 1e-6 * self.phys.gear_ratio

    def on_rpdo(self, p: _Pdo, data: bytes, t_ns: int) -> None:
        """An RPDO frame for this drive."""
        if self.nmt != NMT_OPERATIONAL or not p.valid:
            return
        size = p.fmt.size
        if len(data) < size:
            self._add_error(EMCY_PDO_LENGTH, len(data))
            return
        if len(data) > size:
            self._add_error(EMCY_PDO_LENGTH_EXCEEDED, len(data))
        else:
            self._clear_error(EMCY_PDO_LENGTH)
            self._clear_error(EMCY_PDO_LENGTH_EXCEEDED)
        if p.ttype <= 240:
            last = self._last_sync_ns
            if (self.window_us and self.apply_sync_window and last is not None
                    and t_ns - last > self.window_us * 1000):
                self.rpdo_window_drops += 1
                return
            # the frame's own bytes when they are the PDO's (immutable: nothing to copy)
            p.pending = data if type(data) is bytes and len(data) == size else bytes(data[:size])
        else:
            self._unpack(p, bytes(data[:size]))
            self._update_torque()
        p.last_rx_ns = t_ns
        if p.timed_out:
            p.timed_out = False
            self._clear_error(EMCY_RPDO_TIMEOUT)

    # -- routing helpers for the emulator ------------------------------------------------------------
    def routes(self) -> dict[int, Callable[[bytes, int], None]]:
        """COB-ID -> handler(data, t_ns) of the frames this drive consumes (except NMT, SYNC and
        heartbeats, which the emulator dispatches itself)."""
        self.routes_changed = False
        r: dict[int, Callable[[bytes, int], None]] = {0x600 + self.node_id: self.on_sdo}
        for p in self.rpdos:
            if p.valid:
                r[p.cob] = (lambda pdo: lambda d, t: self.on_rpdo(pdo, d, t))(p)
        return r

    def consumer_nodes(self) -> list[int]:
        return [int(c[0]) for c in self._consumers]  # type: ignore[arg-type]


def _od_var(od: ObjectDictionary, index: int, sub: int) -> ODVariable | None:
    """(index, sub) of an object dictionary, or None when absent."""
    if index not in od:
        return None
    obj = od[index]
    if isinstance(obj, ODVariable):
        return obj if sub == 0 else None
    try:
        var = obj[sub]
    except KeyError:
        return None
    return var if isinstance(var, ODVariable) else None


def _ratio(value: float) -> tuple[int, int]:
    """A float gear ratio as a fraction of two u32 (0x6091 motor revs : shaft revs)."""
    from fractions import Fraction

    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"gear ratio must be positive, got {value!r}")
    f = Fraction(value).limit_denominator(10000)
    if f.numerator > 0xFFFFFFFF:
        raise ValueError(f"gear ratio {value} does not fit 0x6091")
    return f.numerator, f.denominator
