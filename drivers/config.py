"""Bus configuration (configs/bus.toml): interface, node ids, timing and drive-side supervision.

Every time the master and the transport use comes from here, so a slow-bus profile (an emulated
VM with a 100-200 ms period) is just another config: `BusConfig.scaled(period_us)`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from rtcontrol.core.validate import ConfigError, Table
from rtcontrol.runtime.tomlfile import read_toml


@dataclass(frozen=True)
class NodeDrive:
    """bus.toml [drives]: which drive sits at a node. eds "" = the profile's own EDS file; match:
    refuse to start when 0x1018 does not fit the profile's vendor/product code."""

    node_id: int
    profile: str = "rtdrive"
    eds: str = ""
    match: bool = True


@dataclass(frozen=True)
class BusConfig:
    # [bus]
    interface: str
    channel: str
    bitrate: int
    receive_buffer_bytes: int
    min_txqueuelen: int
    hardware_filters: bool
    # [nodes]
    node_ids: tuple[int, int, int, int]
    controller_id: int
    device_type: int
    vendor_id: int
    product_code: int
    # [timing]
    period_us: int
    feedback_deadline_us: int
    sync_window_us: int
    sync_counter_overflow: int
    interpolation_period_ms: int
    tpdo2_every: int
    drive_heartbeat_ms: int
    drive_heartbeat_timeout_ms: int
    controller_heartbeat_ms: int
    controller_heartbeat_timeout_ms: int
    rpdo_timeout_ms: int
    sdo_timeout_s: float
    sdo_retries: int
    boot_timeout_s: float
    mode_confirm_timeout_s: float
    enable_step_timeout_ms: int
    lockstep_grace_ms: int
    # [supervision]
    abort_connection_option: int
    quick_stop_option: int
    max_torque_permille: int
    max_current_permille: int
    drives: tuple[NodeDrive, ...] = ()
    source: str = "bus.toml"

    def drive(self, node_id: int) -> NodeDrive:
        """The drive description of a node (the rtdrive profile when bus.toml names none)."""
        for d in self.drives:
            if d.node_id == node_id:
                return d
        return NodeDrive(node_id)

    def with_profile(self, profile: str) -> BusConfig:
        """Every node described by `profile` with its own EDS (demo/tests against the emulator)."""
        return replace(self, drives=tuple(NodeDrive(n, profile, "", True) for n in self.node_ids))

    @property
    def period_ns(self) -> int:
        return self.period_us * 1000

    @property
    def feedback_deadline_ns(self) -> int:
        return self.feedback_deadline_us * 1000

    @staticmethod
    def from_toml(path: str | Path) -> BusConfig:
        data, _ = read_toml(path)
        return BusConfig.from_dict(data, str(path))

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str = "bus.toml") -> BusConfig:
        root = Table(data, "", source)
        b = root.table("bus")
        n = root.table("nodes")
        t = root.table("timing")
        s = root.table("supervision")
        ids_raw = n.raw("ids")
        if (not isinstance(ids_raw, list) or len(ids_raw) != 4
                or any(isinstance(i, bool) or not isinstance(i, int) or not 1 <= i <= 127 for i in ids_raw)):
            raise n.error("ids", f"expected four node ids in 1..127, got {ids_raw!r}")
        if len(set(ids_raw)) != 4:
            raise n.error("ids", f"node ids must be distinct, got {ids_raw!r}")
        cfg = BusConfig(
            interface=b.string("interface"),
            channel=b.string("channel"),
            bitrate=b.integer("bitrate", min=10_000, max=1_000_000),
            receive_buffer_bytes=b.integer("receive_buffer_bytes", 0, min=0),
            min_txqueuelen=b.integer("min_txqueuelen", 100, min=0),
            hardware_filters=b.boolean("hardware_filters", True),
            node_ids=(ids_raw[0], ids_raw[1], ids_raw[2], ids_raw[3]),
            controller_id=n.integer("controller_id", min=1, max=127),
            device_type=n.integer("device_type", min=0, max=0xFFFFFFFF),
            vendor_id=n.integer("vendor_id", 0, min=0, max=0xFFFFFFFF),
            product_code=n.integer("product_code", 0, min=0, max=0xFFFFFFFF),
            period_us=t.integer("period_us", min=100, max=1_000_000),
            feedback_deadline_us=t.integer("feedback_deadline_us", min=1),
            sync_window_us=t.integer("sync_window_us", min=0),
            sync_counter_overflow=t.integer("sync_counter_overflow", min=2, max=240),
            interpolation_period_ms=t.integer("interpolation_period_ms", min=1, max=255),
            tpdo2_every=t.integer("tpdo2_every", 10, min=1, max=240),
            drive_heartbeat_ms=t.integer("drive_heartbeat_ms", min=1, max=65535),
            drive_heartbeat_timeout_ms=t.integer("drive_heartbeat_timeout_ms", min=1),
            controller_heartbeat_ms=t.integer("controller_heartbeat_ms", min=1, max=65535),
            controller_heartbeat_timeout_ms=t.integer("controller_heartbeat_timeout_ms", min=1, max=65535),
            rpdo_timeout_ms=t.integer("rpdo_timeout_ms", 0, min=0, max=65535),
            sdo_timeout_s=t.number("sdo_timeout_s", positive=True),
            sdo_retries=t.integer("sdo_retries", min=1, max=100),
            boot_timeout_s=t.number("boot_timeout_s", positive=True),
            mode_confirm_timeout_s=t.number("mode_confirm_timeout_s", 1.0, positive=True),
            enable_step_timeout_ms=t.integer("enable_step_timeout_ms", min=1),
            lockstep_grace_ms=t.integer("lockstep_grace_ms", 0, min=0),
            abort_connection_option=s.integer("abort_connection_option", min=0, max=3),
            quick_stop_option=s.integer("quick_stop_option", min=0, max=8),
            max_torque_permille=s.integer("max_torque_permille", min=1, max=32767),
            max_current_permille=s.integer("max_current_permille", min=1, max=65535),
            drives=_drives(root, ids_raw, source),
            source=source,
        )
        for table in (root, b, n, t, s):
            unknown = table.unknown_keys()
            if unknown:
                raise ConfigError(unknown[0], "unknown key (misspelt?)", source)
        cfg.check()
        return cfg

    def check(self) -> None:
        """Cross-field rules; each error names the key that has to change."""
        def err(key: str, msg: str) -> ConfigError:
            return ConfigError(key, msg, self.source)

        if self.controller_id in self.node_ids:
            raise err("nodes.controller_id", f"{self.controller_id} is also a drive's node id")
        if self.feedback_deadline_us >= self.period_us:
            raise err("timing.feedback_deadline_us",
                      f"must be shorter than the period ({self.period_us} us), "
                      f"got {self.feedback_deadline_us}")
        if self.sync_window_us > self.period_us:
            raise err("timing.sync_window_us",
                      f"must not exceed the period ({self.period_us} us), got {self.sync_window_us}")
        if self.sync_window_us and self.sync_window_us < self.feedback_deadline_us:
            raise err("timing.sync_window_us",
                      "must be at least feedback_deadline_us, or the drives drop PDOs the loop still accepts")
        period_ms = self.period_us / 1000.0
        # The loop produces the heartbeat, so it cannot come more often than once per cycle.
        hb_interval_ms = max(float(self.controller_heartbeat_ms), period_ms)
        if self.controller_heartbeat_timeout_ms <= hb_interval_ms:
            raise err("timing.controller_heartbeat_timeout_ms",
                      f"must exceed the controller's heartbeat interval ({hb_interval_ms:g} ms)")
        if self.drive_heartbeat_timeout_ms <= max(float(self.drive_heartbeat_ms), period_ms):
            raise err("timing.drive_heartbeat_timeout_ms",
                      f"must exceed drive_heartbeat_ms ({self.drive_heartbeat_ms}) and the period")
        if self.rpdo_timeout_ms and self.rpdo_timeout_ms <= period_ms:
            raise err("timing.rpdo_timeout_ms", f"must exceed the period ({period_ms:g} ms) or be 0")
        if self.interpolation_period_ms * 1000 != self.period_us:
            raise err("timing.interpolation_period_ms",
                      f"0x60C2 must equal the period ({period_ms:g} ms), got {self.interpolation_period_ms}")
        if self.enable_step_timeout_ms < 2 * period_ms:
            raise err("timing.enable_step_timeout_ms",
                      f"a CiA 402 step takes at least two cycles ({2 * period_ms:g} ms)")

    def scaled(self, period_us: int) -> BusConfig:
        """The same configuration at another period, with every cycle-bound time scaled with it
        (the profile for a slow bus such as SocketCAN in an emulated VM)."""
        f = period_us / self.period_us

        def ms(v: int, cap: int = 65535) -> int:
            return min(cap, max(1, math.ceil(v * f)))

        cfg = replace(
            self,
            period_us=period_us,
            feedback_deadline_us=max(1, round(self.feedback_deadline_us * f)),
            sync_window_us=min(period_us, round(self.sync_window_us * f)),
            interpolation_period_ms=min(255, max(1, round(period_us / 1000))),
            drive_heartbeat_ms=ms(self.drive_heartbeat_ms),
            drive_heartbeat_timeout_ms=ms(self.drive_heartbeat_timeout_ms, 1 << 30),
            controller_heartbeat_ms=ms(self.controller_heartbeat_ms),
            controller_heartbeat_timeout_ms=ms(self.controller_heartbeat_timeout_ms),
            rpdo_timeout_ms=ms(self.rpdo_timeout_ms) if self.rpdo_timeout_ms else 0,
            enable_step_timeout_ms=ms(self.enable_step_timeout_ms, 1 << 30),
            sdo_timeout_s=self.sdo_timeout_s * max(1.0, f),
            boot_timeout_s=self.boot_timeout_s * max(1.0, f),
            mode_confirm_timeout_s=self.mode_confirm_timeout_s * max(1.0, f),
        )
        cfg.check()
        return cfg


def _drives(root: Table, ids: list[int], source: str) -> tuple[NodeDrive, ...]:
    """[drives] profile/eds/match for every node, [drives.nodes] "<id>" = {...} per node."""
    from rtcontrol.drivers.profile import load_profile  # noqa: PLC0415

    d = root.table("drives", {})
    base = NodeDrive(0, d.string("profile", "rtdrive"), d.string("eds", ""), d.boolean("match", True))
    per = d.table("nodes", {})
    raw_nodes = d.raw("nodes", {})
    out = []
    for key in raw_nodes:
        if not key.isdigit() or int(key) not in ids:
            raise per.error(key, f"not one of the node ids {ids}")
    search = Path(source).parent if source else None
    for nid in ids:
        spec = replace(base, node_id=nid)
        if str(nid) in raw_nodes:
            t = per.table(str(nid))
            spec = NodeDrive(nid, t.string("profile", base.profile), t.string("eds", base.eds),
                             t.boolean("match", base.match))
            extra = t.unknown_keys()
            if extra:
                raise ConfigError(extra[0], "unknown key (misspelt?)", source)
        try:
            load_profile(spec.profile, search)
        except ConfigError as exc:
            raise ConfigError(d.key("profile") if str(nid) not in raw_nodes else per.key(f"{nid}.profile"),
                              exc.args[0] if exc.args else str(exc), source) from None
        if spec.eds and not _eds_path(spec.eds, search).is_file():
            raise ConfigError(d.key("eds"), f"node {nid}: no EDS/DCF file {spec.eds!r}", source)
        out.append(spec)
    extra = [k for k in d.unknown_keys() if k != "nodes"]
    if extra:
        raise ConfigError(extra[0], "unknown key (misspelt?)", source)
    return tuple(out)


def _eds_path(name: str, search: Path | None) -> Path:
    p = Path(name)
    if not p.is_absolute() and search is not None and (search / p).is_file():
        return search / p
    return p


def eds_path(bus: BusConfig, node_id: int) -> Path:
    """The EDS/DCF file that describes a node: bus.toml's, else the profile's."""
    from rtcontrol.drivers.profile import load_profile  # noqa: PLC0415

    spec = bus.drive(node_id)
    search = Path(bus.source).parent if bus.source else None
    if spec.eds:
        return _eds_path(spec.eds, search)
    return load_profile(spec.profile, search).eds
