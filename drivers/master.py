"""CANopen master: start-up of the four CiA 402 drives through `canopen` (design.md section 3).

Every step is confirmed and read back; errors name the node and the object. After start-up the
loop takes over the bus (`transport()`): canopen's Notifier is stopped so no other thread holds the
GIL against the loop, and SDO is never used in the loop. Enabling is never done here.
"""

from __future__ import annotations

import functools
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can
import canopen
from canopen.objectdictionary import ObjectDictionary
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from rtcontrol.core.geometry import RobotParams
from rtcontrol.drivers import cia402 as c
from rtcontrol.drivers.bus import BusInfo, open_bus
from rtcontrol.drivers.config import BusConfig, eds_path
from rtcontrol.drivers.profile import DriveProfile, load_profile
from rtcontrol.drivers.startup_plan import (
    DEVICE_PROFILE_402,
    NodePlan,
    PlanError,
    StartupError,
    Step,
    build_plan,
    check_eds,
    guard_time_ms,
    read_key,
    required_reads,
    sync_counter_for,
)
from rtcontrol.drivers.transport import CanTransport, NodeSetup
from rtcontrol.runtime.io import DriveState

_FMT = {"u8": "<B", "i8": "<b", "u16": "<H", "i16": "<h", "u32": "<I", "i32": "<i"}
ABORT_NOT_IN_OD = 0x06020000
ABORT_NO_SUBINDEX = 0x06090011


ABORT_READ_ONLY = 0x06010002
ABORTS_ABSENT = (ABORT_NOT_IN_OD, ABORT_NO_SUBINDEX)
ABORTS_RANGE = (0x06090030, 0x06090031, 0x06090032, 0x06090036)


class _Refused(Exception):
    """An SDO write the drive aborted (the plan decides what that means)."""

    def __init__(self, error: SdoAbortedError) -> None:
        super().__init__(str(error))
        self.error = error
        self.code = int(error.code)


@functools.lru_cache(maxsize=32)
def _import_od_cached(path: str, node_id: int, mtime: float) -> ObjectDictionary:
    return canopen.import_od(path, node_id)


def _import_od(path: Path, node_id: int) -> ObjectDictionary:
    try:
        return _import_od_cached(str(path), node_id, path.stat().st_mtime)
    except Exception as exc:  # noqa: BLE001 - canopen raises many kinds for a bad file
        raise StartupError(node_id, 0, 0, f"EDS/DCF {path} not readable: {exc}") from None


def _configured_supervision(done: list[Step], plan: NodePlan) -> list[str]:
    keys = {(s.index, s.sub) for s in done}
    out = []
    if (0x1016, 1) in keys:
        out.append("heartbeat")
    if (0x100D, 0) in keys:
        out.append("guarding")
    if (0x1400, 5) in keys:
        out.append("rpdo_timer")
    vendor = plan.profile.supervision.vendor
    if vendor and all((v.index, v.sub) in keys for v in vendor):
        out.append("vendor")
    return out


@dataclass
class StartupReport:
    """What start-up found and configured, for the log's metadata."""

    identity: dict[int, dict[str, int]] = field(default_factory=dict)
    readback: dict[int, dict[str, int]] = field(default_factory=dict)
    unsupported: dict[int, list[str]] = field(default_factory=dict)   # optional objects the drive lacks
    scaling: dict[int, dict[str, float]] = field(default_factory=dict)
    bus: dict[str, object] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    plan: dict[int, list[str]] = field(default_factory=dict)
    supervision: dict[int, list[str]] = field(default_factory=dict)
    duration_s: float = 0.0
    sdo_requests: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "identity": {str(k): v for k, v in self.identity.items()},
            "sdo_readback": {str(k): v for k, v in self.readback.items()},
            "unsupported": {str(k): v for k, v in self.unsupported.items()},
            "scaling": {str(k): v for k, v in self.scaling.items()},
            "bus": self.bus, "warnings": self.warnings, "duration_s": self.duration_s,
            "plan": {str(k): v for k, v in self.plan.items()},
            "supervision": {str(k): v for k, v in self.supervision.items()},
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
        self.writes = 0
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

    def write(self, index: int, sub: int, kind: str, value: int, *, verify: bool = True,
              mask: int = 0xFFFFFFFF) -> None:
        """Write and read back (compared under `mask`); an SDO abort raises _Refused."""
        try:
            payload = struct.pack(_FMT[kind], value)
            self.remote.sdo.download(index, sub, payload)
        except SdoAbortedError as exc:
            raise _Refused(exc) from None
        except (SdoCommunicationError, can.CanError, struct.error) as exc:
            raise self._fail(index, sub, exc, f"write {value:#x}") from None
        self.writes += 1
        if index < 0x2000:
            self.comm_writes.append((index, sub, payload))
        if verify:
            back = self.must_read(index, sub, kind)
            if (back ^ value) & mask:
                raise StartupError(self.id, index, sub, f"read back {back:#x} after writing {value:#x}"
                                   + (f" (compared under mask 0x{mask:08X})" if mask != 0xFFFFFFFF else ""))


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
        self.plans: list[NodePlan] = []
        self._done: list[Step] = []        # steps carried out on the node being configured
        self.sync_counter = 0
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

    @property
    def effective_cfg(self) -> BusConfig:
        """bus.toml with the SYNC counter the drives accept (0: SYNC without a counter byte)."""
        return replace(self.cfg, sync_counter_overflow=self.sync_counter)

    def _startup(self, report: StartupReport) -> None:
        cfg = self.cfg
        net = self.network
        assert net is not None
        for nid in cfg.node_ids:
            self.nodes[nid] = _Node(nid, net.add_node(nid, ObjectDictionary()), cfg, report)
        self._check_node_list()
        # Everything is planned (and refused) before the first write on any node.
        self.plans = self.plan(report)
        for nid in cfg.node_ids:
            self._read_diagnostics(self.nodes[nid])
        for nid in cfg.node_ids:
            self._nmt(c.NMT_PRE_OPERATIONAL, nid)
        self.setups = []
        for plan in self.plans:
            self.setups.append(self._configure(plan, self.nodes[plan.node]))
        for nid in cfg.node_ids:
            self._nmt(c.NMT_START, nid)
        for plan in self.plans:
            if any(s.action == "wait_preop" for s in plan.steps):
                self._wait_nmt_state(plan.node, c.HB_OPERATIONAL, "NMT start")
            else:
                report.warnings.append(f"node {plan.node}: NMT start not confirmed (no heartbeat "
                                       "producer 0x1017); its first TPDOs confirm it")
        for plan in self.plans:
            node = self.nodes[plan.node]
            self._done = []
            for step in plan.post_start:
                self._run_step(plan, node, step)
        # what a communication reset has to replay includes the writes after NMT start
        self.setups = [replace(s, comm_writes=tuple(self.nodes[s.node_id].comm_writes))
                       for s in self.setups]
        report.bus["sync_counter_overflow"] = self.sync_counter

    def plan(self, report: StartupReport | None = None) -> list[NodePlan]:
        """EDS + profile + config + the read-only checks -> one plan per node. Writes nothing;
        PlanError (a StartupError) naming node and reason when a drive cannot be started."""
        cfg = self.cfg
        report = report if report is not None else self.report
        search = Path(cfg.source).parent if cfg.source else None
        profiles: list[DriveProfile] = []
        ods: list[ObjectDictionary] = []
        for nid in cfg.node_ids:
            spec = cfg.drive(nid)
            profile = load_profile(spec.profile, search)
            ident = report.identity.get(nid)
            if spec.match and ident is not None and profile.has_match and not profile.matches(
                    ident["vendor_id"], ident["product_code"]):
                raise PlanError(nid, 0x1018, 1,
                                f"identity vendor 0x{ident['vendor_id']:08X} product "
                                f"0x{ident['product_code']:08X} does not fit profile {profile.name} "
                                f"(bus.toml [drives]; match = false to override)")
            od = _import_od(eds_path(cfg, nid), nid)
            check_eds(nid, od, profile)
            profiles.append(profile)
            ods.append(od)
        self.sync_counter = sync_counter_for(ods, profiles, cfg)
        plans = []
        for i, nid in enumerate(cfg.node_ids):
            node = self.nodes[nid]
            readings = {read_key(index, sub): node.read(index, sub, kind, optional=True)
                        for index, sub, kind in required_reads(ods[i], profiles[i])}
            plans.append(build_plan(nid, i, ods[i], profiles[i], cfg, self.robot, readings,
                                    self.sync_counter))
        for p in plans:
            report.warnings.extend(p.warnings)
            report.plan[p.node] = p.lines()
        return plans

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
            # Only the low word is the device profile; the upper word is the vendor's to fill.
            if device_type & 0xFFFF != DEVICE_PROFILE_402:
                raise StartupError(nid, 0x1000, 0,
                                   f"device type 0x{device_type:08X}: device profile "
                                   f"{device_type & 0xFFFF} is not CiA 402")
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

    def _configure(self, plan: NodePlan, node: _Node) -> NodeSetup:
        nid = node.id
        self._done = []
        for step in plan.steps:
            self._run_step(plan, node, step)
        guarded = any(s.index == 0x100C and s.action == "write" for s in self._done)
        if guarded and not plan.guard_time_ms:
            # node guarding came in as the fallback of a refused method
            plan.guard_time_ms = guard_time_ms(plan.profile, self.cfg)
            plan.post_start.append(Step("write", 0x1017, 0, "u16", 0, why="heartbeat producer off "
                                        "so the drive answers node guarding"))
        plan.supervision = _configured_supervision(self._done, plan)
        if not plan.supervision and not plan.profile.supervision.waiver:
            raise StartupError(nid, 0, 0, "every drive-side supervision of the controller was refused "
                                          "by the drive: refusing to start")
        scaling = plan.scaling
        joint_limit = scaling.max_permille * scaling.nm_per_permille
        drive = self.robot.drive
        if joint_limit < drive.torque_limit * (1.0 - 1e-9):
            self.report.warnings.append(
                f"node {nid}: {'0x6072 = ' if plan.profile.limits == 'cia402' else 'a clamp of '}"
                f"{scaling.max_permille} per mille limits the joint torque to "
                f"{joint_limit:g} N m, below robot.toml drive.torque_limit = {drive.torque_limit:g} N m")
        self.report.scaling[nid] = {"units_per_rev": scaling.units_per_rev,
                                    "rad_per_unit": scaling.rad_per_unit,
                                    "nm_per_permille": scaling.nm_per_permille,
                                    "zero_units": scaling.zero_units}
        self.report.supervision[nid] = list(plan.supervision)
        window = next((s.value for s in self._done if s.index == 0x1007 and s.sub == 0), 0)
        return NodeSetup(node_id=nid, scaling=scaling, rpdo_timer="rpdo_timer" in plan.supervision,
                         comm_writes=tuple(node.comm_writes), guard_time_ms=plan.guard_time_ms,
                         tpdo2_error_code=plan.tpdo2_error_code,
                         sync_window_us=window)   # 0: none written, the drive has no window

    def _run_step(self, plan: NodePlan, node: _Node, step: Step) -> None:
        """One step, each SDO abort code on its own terms: object absent -> skip if optional;
        value out of range -> the step's fallback; read-only -> the value read back must be it."""
        if step.action == "skip":
            if step.index:
                node.unsupported.append(step.key)
            return
        if step.action == "wait_preop":
            self._wait_nmt_state(node.id, c.HB_PRE_OPERATIONAL, "NMT pre-operational")
            return
        if step.action == "wait_mode":
            self._wait_mode(node, step.value)
            return
        try:
            node.write(step.index, step.sub, step.kind, step.value, verify=step.verify, mask=step.mask)
            self._done.append(step)
        except _Refused as exc:
            code = exc.code
            if code in ABORTS_ABSENT and step.optional:
                node.unsupported.append(step.key)
                self.report.warnings.append(f"node {node.id}: {step.key} refused as absent "
                                            f"(0x{code:08X}) though in the EDS; skipped")
                return
            if code in ABORTS_RANGE and step.fallback:
                self.report.warnings.append(f"node {node.id}: {step.key} = {step.value:#x} refused "
                                            f"(0x{code:08X}, value range); using the fallback")
                for f in step.fallback:
                    self._run_step(plan, node, f)
                return
            if code == ABORT_READ_ONLY:
                back = node.must_read(step.index, step.sub, step.kind)
                if (back ^ step.value) & step.mask == 0:
                    self._done.append(step)
                    return
                if step.optional:
                    self.report.warnings.append(f"node {node.id}: {step.key} is read-only with "
                                                f"{back:#x} (wanted {step.value:#x}); skipped")
                    return
                raise StartupError(node.id, step.index, step.sub,
                                   f"read-only with {back:#x}, start-up needs {step.value:#x}") from None
            if code in ABORTS_RANGE and step.optional:
                self.report.warnings.append(f"node {node.id}: {step.key} = {step.value:#x} refused "
                                            f"(0x{code:08X}, value range); left as it is")
                return
            raise node._fail(step.index, step.sub, exc.error, f"write {step.value:#x}") from None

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
        self._transport = CanTransport(bus if bus is not None else self.bus, self.effective_cfg, self.setups,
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
                send(can.Message(arbitration_id=c.COB_SYNC, data=c.sync_frame(1 if self.sync_counter else 0),
                                 is_extended_id=False))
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
                for index, sub, fmt in ((0x1016, 1, "<I"), (0x100C, 0, "<H")):
                    if _key(index, sub) not in node.readback:
                        continue            # never configured: nothing to switch off
                    try:
                        node.remote.sdo.download(index, sub, struct.pack(fmt, 0))
                    except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
                        problems.append(f"node {nid}: 0x{index:04X}:{sub:02X} not cleared: {exc}")
            self._stop_notifier()
        return problems
