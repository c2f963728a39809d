"""CANopen master: start-up of the four CiA 402 drives through `canopen` (design.md section 3).

Every step is confirmed and read back; errors name the node and the object. After start-up the
loop takes over the bus (`transport()`): canopen's Notifier is stopped so no other thread holds the
GIL against the loop, and SDO is never used in the loop. Enabling is never done here.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import can
import canopen
from canopen.objectdictionary import ObjectDictionary
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from rtcontrol.core.geometry import RobotParams
from rtcontrol.drivers import cia402 as c
from rtcontrol.drivers.bus import BusInfo, open_bus
from rtcontrol.drivers.config import BusConfig
from rtcontrol.drivers.transport import CanTransport, NodeSetup
from rtcontrol.runtime.io import DriveState

_FMT = {"u8": "<B", "i8": "<b", "u16": "<H", "i16": "<h", "u32": "<I", "i32": "<i"}
ABORT_NOT_IN_OD = 0x06020000
ABORT_NO_SUBINDEX = 0x06090011


class StartupError(RuntimeError):
    """A start-up step failed: which node, which object, what happened."""

    def __init__(self, node: int, index: int, subindex: int, text: str) -> None:
        self.node = node
        self.index = index
        self.subindex = subindex
        self.text = text
        where = f"node {node}" + (f", object 0x{index:04X}:{subindex:02X}" if index else "")
        super().__init__(f"{where}: {text}")


@dataclass
class StartupReport:
    """What start-up found and configured, for the log's metadata."""

    identity: dict[int, dict[str, int]] = field(default_factory=dict)
    readback: dict[int, dict[str, int]] = field(default_factory=dict)
    unsupported: dict[int, list[str]] = field(default_factory=dict)   # optional objects the drive lacks
    scaling: dict[int, dict[str, float]] = field(default_factory=dict)
    bus: dict[str, object] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    duration_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "identity": {str(k): v for k, v in self.identity.items()},
            "sdo_readback": {str(k): v for k, v in self.readback.items()},
            "unsupported": {str(k): v for k, v in self.unsupported.items()},
            "scaling": {str(k): v for k, v in self.scaling.items()},
            "bus": self.bus, "warnings": self.warnings, "duration_s": self.duration_s,
        }


def _key(index: int, sub: int) -> str:
    return f"0x{index:04X}:{sub:02X}"


class _Node:
    """SDO access to one drive with errors that name node and object."""

    def __init__(self, node_id: int, remote: canopen.RemoteNode, cfg: BusConfig,
                 report: StartupReport) -> None:
        self.remote = remote
        self.id = node_id
        self.cfg = cfg
        self.readback = report.readback.setdefault(self.id, {})
        self.comm_writes: list[tuple[int, int, bytes]] = []
        self.unsupported = report.unsupported.setdefault(self.id, [])
        remote.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
        remote.sdo.MAX_RETRIES = cfg.sdo_retries

    def _fail(self, index: int, sub: int, exc: Exception, action: str) -> StartupError:
        if isinstance(exc, SdoAbortedError):
            return StartupError(self.id, index, sub, f"{action} refused by the drive: {exc}")
        if isinstance(exc, SdoCommunicationError):
            return StartupError(self.id, index, sub,
                                f"{action}: no SDO response ({self.cfg.sdo_retries} tries, "
                                f"{self.cfg.sdo_timeout_s:g} s each): {exc}")
        return StartupError(self.id, index, sub, f"{action}: {exc}")

    def read(self, index: int, sub: int, kind: str, *, optional: bool = False) -> int | None:
        fmt = _FMT[kind]
        size = struct.calcsize(fmt)
        try:
            data = self.remote.sdo.upload(index, sub)
        except SdoAbortedError as exc:
            if optional and exc.code in (ABORT_NOT_IN_OD, ABORT_NO_SUBINDEX):
                self.unsupported.append(_key(index, sub))
                return None
            raise self._fail(index, sub, exc, "read") from None
        except (SdoCommunicationError, can.CanError) as exc:
            raise self._fail(index, sub, exc, "read") from None
        if len(data) < size:
            raise StartupError(self.id, index, sub, f"read: expected {size} bytes, got {len(data)}")
        value: int = struct.unpack_from(fmt, data)[0]
        self.readback[_key(index, sub)] = value
        return value

    def must_read(self, index: int, sub: int, kind: str) -> int:
        value = self.read(index, sub, kind)
        assert value is not None
        return value

    def write(self, index: int, sub: int, kind: str, value: int, *, optional: bool = False,
              verify: bool = True) -> bool:
        """Write and read back; -> False when optional and the drive lacks the object."""
        try:
            payload = struct.pack(_FMT[kind], value)
            self.remote.sdo.download(index, sub, payload)
        except SdoAbortedError as exc:
            if optional and exc.code in (ABORT_NOT_IN_OD, ABORT_NO_SUBINDEX):
                self.unsupported.append(_key(index, sub))
                return False
            raise self._fail(index, sub, exc, f"write {value:#x}") from None
        except (SdoCommunicationError, can.CanError, struct.error) as exc:
            raise self._fail(index, sub, exc, f"write {value:#x}") from None
        if index < 0x2000:
            self.comm_writes.append((index, sub, payload))
        if verify:
            back = self.must_read(index, sub, kind)
            if back != value:
                raise StartupError(self.id, index, sub, f"read back {back:#x} after writing {value:#x}")
        return True


class DriveMaster:
    """Start-up, cyclic transport and shut-down of the four drives on one python-can bus.

        master = DriveMaster(bus, bus_cfg, robot_params)
        report = master.startup()           # drives configured, NMT operational, not enabled
        transport = master.transport()      # the loop's DriveTransport
        ...
        master.shutdown()
    """

    def __init__(self, bus: can.BusABC, cfg: BusConfig, robot: RobotParams,
                 bus_info: BusInfo | None = None) -> None:
        self.bus = bus
        self.cfg = cfg
        self.robot = robot
        self.bus_info = bus_info
        self.network: canopen.Network | None = None
        self.nodes: dict[int, _Node] = {}
        self.setups: list[NodeSetup] = []
        self.report = StartupReport()
        self._transport: CanTransport | None = None

    @classmethod
    def open(cls, cfg: BusConfig, robot: RobotParams, **bus_kwargs: object) -> DriveMaster:
        """Open the bus named in `cfg` (socket options applied, see drivers.bus) and wrap it."""
        bus, info = open_bus(cfg, **bus_kwargs)
        return cls(bus, cfg, robot, info)

    # --- start-up ----------------------------------------------------------------------------
    def startup(self) -> StartupReport:
        t0 = time.monotonic()
        self.report = report = StartupReport()
        if self.bus_info is not None:
            report.bus = self.bus_info.as_dict()
            report.warnings.extend(self.bus_info.warnings)
        self.network = net = canopen.Network(self.bus)
        net.connect()
        try:
            self._startup(report)
        except BaseException:
            self._stop_notifier()
            raise
        report.duration_s = time.monotonic() - t0
        return report

    def _startup(self, report: StartupReport) -> None:
        cfg = self.cfg
        net = self.network
        assert net is not None
        for nid in cfg.node_ids:
            self.nodes[nid] = _Node(nid, net.add_node(nid, ObjectDictionary()), cfg, report)
        self._check_node_list()
        for nid in cfg.node_ids:
            self._read_diagnostics(self.nodes[nid])
        for nid in cfg.node_ids:
            self._nmt(c.NMT_PRE_OPERATIONAL, nid)
        self.setups = []
        for i, nid in enumerate(cfg.node_ids):
            self.setups.append(self._configure(i, self.nodes[nid]))
        for nid in cfg.node_ids:
            self._nmt(c.NMT_START, nid)
        for nid in cfg.node_ids:
            self._wait_nmt_state(nid, c.HB_OPERATIONAL, "NMT start")

    def _read_diagnostics(self, node: _Node) -> None:
        """Drive state and fault history as found (for the log; a fault is never reset here)."""
        sw = node.read(0x6041, 0, "u16", optional=True)
        if sw is not None and c.drive_state(sw) in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            err = node.read(0x603F, 0, "u16", optional=True)
            self.report.warnings.append(
                f"node {node.id}: drive in FAULT at start-up (statusword 0x{sw:04X}, error code "
                f"{'unknown' if err is None else f'0x{err:04X}'}); enabling needs an explicit fault reset")
        count = node.read(0x1003, 0, "u8", optional=True)
        for sub in range(1, min(count or 0, 8) + 1):
            node.read(0x1003, sub, "u32", optional=True)

    def _nmt(self, command: int, node_id: int) -> None:
        nmt = self.nodes[node_id].remote.nmt
        with nmt.state_update:
            nmt._state_received = None   # confirmation must come from a heartbeat after the command
        try:
            self.bus.send(can.Message(arbitration_id=c.COB_NMT, data=c.nmt_frame(command, node_id),
                                      is_extended_id=False))
        except can.CanError as exc:
            raise StartupError(node_id, 0, 0, f"NMT command 0x{command:02X} not sent: {exc}") from None

    def _check_node_list(self) -> None:
        """Every configured node must answer within boot_timeout_s (boot-up, heartbeat or SDO)."""
        cfg = self.cfg
        deadline = time.monotonic() + cfg.boot_timeout_s
        for nid in cfg.node_ids:
            node = self.nodes[nid]
            # Short SDO tries until the deadline: a drive that is still booting answers later, one
            # with its heartbeat disabled answers SDO only.
            while True:
                try:
                    node.remote.sdo.RESPONSE_TIMEOUT = min(cfg.sdo_timeout_s, 0.2)
                    node.remote.sdo.MAX_RETRIES = 1
                    data = node.remote.sdo.upload(0x1000, 0)
                    break
                except SdoCommunicationError:
                    if time.monotonic() >= deadline:
                        raise StartupError(
                            nid, 0x1000, 0,
                            f"drive never booted: no boot-up, heartbeat or SDO answer within "
                            f"{cfg.boot_timeout_s:g} s (check power, wiring, node id and bit rate)") from None
                except SdoAbortedError as exc:
                    raise StartupError(nid, 0x1000, 0, f"device type not readable: {exc}") from None
                finally:
                    node.remote.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
                    node.remote.sdo.MAX_RETRIES = cfg.sdo_retries
            if len(data) < 4:
                raise StartupError(nid, 0x1000, 0, f"device type: expected 4 bytes, got {len(data)}")
            device_type = struct.unpack_from("<I", data)[0]
            node.readback[_key(0x1000, 0)] = device_type
            if cfg.device_type and device_type != cfg.device_type:
                raise StartupError(nid, 0x1000, 0,
                                   f"device type 0x{device_type:08X}, expected 0x{cfg.device_type:08X}")
            ident = {"device_type": device_type,
                     "vendor_id": node.must_read(0x1018, 1, "u32"),
                     "product_code": node.must_read(0x1018, 2, "u32")}
            for sub, name in ((3, "revision"), (4, "serial")):
                v = node.read(0x1018, sub, "u32", optional=True)
                if v is not None:
                    ident[name] = v
            if cfg.vendor_id and ident["vendor_id"] != cfg.vendor_id:
                raise StartupError(nid, 0x1018, 1,
                                   f"vendor id 0x{ident['vendor_id']:08X}, expected 0x{cfg.vendor_id:08X}")
            if cfg.product_code and ident["product_code"] != cfg.product_code:
                raise StartupError(nid, 0x1018, 2, f"product code 0x{ident['product_code']:08X}, "
                                                   f"expected 0x{cfg.product_code:08X}")
            self.report.identity[nid] = ident

    def _map_pdo(self, node: _Node, comm: int, mapping: int, cob: int,
                 entries: tuple[tuple[int, int, int], ...], transmission: int) -> None:
        """CiA 301 mapping procedure: disable (bit 31), sub0 = 0, entries, sub0 = n, type, enable."""
        node.write(comm, 1, "u32", c.PDO_COB_INVALID | cob)
        node.write(mapping, 0, "u8", 0)
        for k, (index, sub, bits) in enumerate(entries, start=1):
            node.write(mapping, k, "u32", c.mapping_entry(index, sub, bits))
        node.write(mapping, 0, "u8", len(entries))
        node.write(comm, 2, "u8", transmission)
        node.write(comm, 1, "u32", cob)

    def _disable_pdo(self, node: _Node, comm: int) -> None:
        cob = node.read(comm, 1, "u32", optional=True)
        if cob is not None and not cob & c.PDO_COB_INVALID:
            node.write(comm, 1, "u32", cob | c.PDO_COB_INVALID)

    def _configure(self, i: int, node: _Node) -> NodeSetup:
        cfg = self.cfg
        drive = self.robot.drive
        nid = node.id
        # Communication cycle and SYNC counter: 0x1019 is writable only while 0x1006 = 0.
        node.write(0x1006, 0, "u32", 0)
        node.write(0x1019, 0, "u8", cfg.sync_counter_overflow)
        node.write(0x1006, 0, "u32", cfg.period_us)
        node.write(0x1007, 0, "u32", cfg.sync_window_us)
        node.write(0x60C2, 1, "u8", cfg.interpolation_period_ms)
        node.write(0x60C2, 2, "i8", -3)
        # PDOs: RPDO1 / TPDO1 / TPDO2 as design.md section 3; all others off (bus load).
        self._map_pdo(node, 0x1400, 0x1600, c.COB_RPDO1 + nid, c.RPDO1_MAP, 1)
        for comm in (0x1401, 0x1402, 0x1403):
            self._disable_pdo(node, comm)
        rpdo_timer = False
        if cfg.rpdo_timeout_ms:
            rpdo_timer = node.write(0x1400, 5, "u16", cfg.rpdo_timeout_ms, optional=True)
            if not rpdo_timer:
                self.report.warnings.append(
                    f"node {nid}: no RPDO event timer (0x1400:05); the drive stops on heartbeat loss only")
        self._map_pdo(node, 0x1800, 0x1A00, c.COB_TPDO1 + nid, c.TPDO1_MAP, 1)
        self._map_pdo(node, 0x1801, 0x1A01, c.COB_TPDO2 + nid, c.TPDO2_MAP, cfg.tpdo2_every)
        for comm in (0x1802, 0x1803):
            self._disable_pdo(node, comm)
        # Heartbeat producer, then the consumer of the controller's heartbeat.
        node.write(0x1017, 0, "u16", cfg.drive_heartbeat_ms)
        self._wait_nmt_state(nid, c.HB_PRE_OPERATIONAL, "NMT pre-operational")
        node.write(0x1016, 1, "u32", (cfg.controller_id << 16) | cfg.controller_heartbeat_timeout_ms)
        # Drive-side reactions and limits.
        node.write(0x6007, 0, "i16", cfg.abort_connection_option)
        node.write(0x605A, 0, "i16", cfg.quick_stop_option)
        node.write(0x6072, 0, "u16", cfg.max_torque_permille)
        node.write(0x6073, 0, "u16", cfg.max_current_permille)
        # Rated torque: what "rated" means differs by vendor, so it must match the model exactly.
        rated = node.must_read(0x6076, 0, "u32")
        want = round(drive.rated_torque_motor * 1000.0)
        if rated != want:
            raise StartupError(nid, 0x6076, 0,
                               f"rated torque {rated} mN m, but robot.toml drive.rated_torque_motor = "
                               f"{drive.rated_torque_motor:g} N m ({want} mN m): refusing to command torque")
        units_per_rev = self._check_factor_group(node)
        home = -round(drive.zero_counts[i] * units_per_rev / drive.counts_per_rev)
        node.write(0x607C, 0, "i32", home)
        # Cyclic synchronous torque, confirmed by the mode display.
        node.write(0x6060, 0, "i8", c.MODE_CST)
        self._wait_mode(node, c.MODE_CST)
        scaling = c.DriveScaling(units_per_rev=units_per_rev, gear_ratio=drive.gear_ratio,
                                 rated_torque_mnm=rated, max_permille=cfg.max_torque_permille)
        joint_limit = cfg.max_torque_permille * scaling.nm_per_permille
        if joint_limit < drive.torque_limit * (1.0 - 1e-9):
            self.report.warnings.append(
                f"node {nid}: 0x6072 = {cfg.max_torque_permille} per mille limits the joint torque to "
                f"{joint_limit:g} N m, below robot.toml drive.torque_limit = {drive.torque_limit:g} N m")
        self.report.scaling[nid] = {"units_per_rev": units_per_rev, "rad_per_unit": scaling.rad_per_unit,
                                    "nm_per_permille": scaling.nm_per_permille, "home_offset": home}
        return NodeSetup(node_id=nid, scaling=scaling, rpdo_timer=rpdo_timer,
                         comm_writes=tuple(node.comm_writes))

    def _check_factor_group(self, node: _Node) -> float:
        """0x608F / 0x6091 against robot.toml's encoder and gear; -> user units per joint revolution."""
        drive = self.robot.drive
        inc = node.must_read(0x608F, 1, "u32")
        motor_revs = node.must_read(0x608F, 2, "u32")
        if motor_revs == 0 or Fraction(inc, motor_revs) != drive.encoder_lines * drive.encoder_quadrature:
            raise StartupError(node.id, 0x608F, 1,
                               f"position encoder resolution {inc}/{motor_revs} increments per motor rev, "
                               f"robot.toml: {drive.encoder_lines * drive.encoder_quadrature}")
        g_motor = node.must_read(0x6091, 1, "u32")
        g_shaft = node.must_read(0x6091, 2, "u32")
        if g_shaft == 0 or not math.isclose(g_motor / g_shaft, drive.gear_ratio, rel_tol=1e-9):
            raise StartupError(node.id, 0x6091, 1,
                               f"gear ratio {g_motor}/{g_shaft}, "
                               f"robot.toml drive.gear_ratio = {drive.gear_ratio:g}")
        feed = node.must_read(0x6092, 1, "u32")
        shaft = node.must_read(0x6092, 2, "u32")
        if feed == 0 or shaft == 0:
            raise StartupError(node.id, 0x6092, 1, f"feed constant {feed}/{shaft} is not usable")
        return feed / shaft

    def _wait_mode(self, node: _Node, mode: int) -> None:
        deadline = time.monotonic() + self.cfg.mode_confirm_timeout_s
        while True:
            shown = node.must_read(0x6061, 0, "i8")
            if shown == mode:
                return
            if time.monotonic() >= deadline:
                raise StartupError(node.id, 0x6061, 0,
                                   f"mode display {shown}, expected {mode} (CST) within "
                                   f"{self.cfg.mode_confirm_timeout_s:g} s of writing 0x6060")
            time.sleep(0.01)

    def _wait_nmt_state(self, nid: int, state: int, step: str) -> None:
        """Wait for a heartbeat showing `state` (heartbeat period + SDO timeout, at least once)."""
        nmt = self.nodes[nid].remote.nmt
        timeout = 3 * self.cfg.drive_heartbeat_ms / 1000.0 + self.cfg.sdo_timeout_s
        deadline = time.monotonic() + timeout
        seen: int | None = None
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                what = "no heartbeat" if seen is None else f"heartbeat shows NMT state 0x{seen:02X}"
                raise StartupError(nid, 0x1017, 0, f"{step} not confirmed: {what} within {timeout:g} s")
            with nmt.state_update:
                got = nmt._state_received
                if got != state:
                    nmt.state_update.wait(left)
                    got = nmt._state_received
            if got is not None:
                seen = got
                if got == state:
                    return

    # --- the loop's side ------------------------------------------------------------------------
    def transport(self, barrier: Callable[[int], None] | None = None,
                  bus: can.BusABC | None = None, **options: Any) -> CanTransport:
        """The loop's DriveTransport. canopen's Notifier is stopped first: from here on only the loop
        thread reads the bus. `bus` gives the loop its own bus object instead; the master's bus is
        then read by nobody (a python-can virtual bus queues every frame for it without bound, so
        share the bus there)."""
        if not self.setups:
            raise RuntimeError("transport() before a successful startup()")
        self._stop_notifier()
        self._transport = CanTransport(bus if bus is not None else self.bus, self.cfg, self.setups,
                                       barrier=barrier, **options)
        return self._transport

    def _stop_notifier(self) -> None:
        net = self.network
        if net is not None and net.notifier is not None:
            net.notifier.stop(net.NOTIFIER_SHUTDOWN_TIMEOUT)
            net.notifier = None

    def shutdown(self) -> list[str]:
        """Zero torque and disable, NMT pre-operational, drive-side consumer off, no more SYNC or
        heartbeat. Best effort: returns the problems met instead of raising."""
        problems: list[str] = []
        if self._transport is not None:
            self._transport.close()
        send = self.bus.send
        try:
            for word in (c.CW_SHUTDOWN, c.CW_DISABLE_VOLTAGE):
                for nid in self.cfg.node_ids:
                    send(can.Message(arbitration_id=c.COB_RPDO1 + nid, data=c.encode_rpdo1(word, 0),
                                     is_extended_id=False))
                # Synchronous RPDOs are applied at the next SYNC.
                send(can.Message(arbitration_id=c.COB_SYNC, data=c.sync_frame(1), is_extended_id=False))
            for nid in self.cfg.node_ids:
                send(can.Message(arbitration_id=c.COB_NMT, data=c.nmt_frame(c.NMT_PRE_OPERATIONAL, nid),
                                 is_extended_id=False))
        except can.CanError as exc:
            problems.append(f"disable frames not sent: {exc}")
        net = self.network
        if net is not None and self.nodes:
            # The controller's heartbeat stops now; switch the drives' consumer off so a clean exit
            # does not leave them in a heartbeat fault.
            if net.notifier is None:
                net.notifier = can.Notifier(self.bus, net.listeners, net.NOTIFIER_CYCLE)
            for nid, node in self.nodes.items():
                if _key(0x1016, 1) not in node.readback:
                    continue            # never configured: nothing to switch off
                try:
                    node.remote.sdo.download(0x1016, 1, struct.pack("<I", 0))
                except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
                    problems.append(f"node {nid}: 0x1016:01 not cleared: {exc}")
            self._stop_notifier()
        return problems
