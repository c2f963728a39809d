"""Emulator configuration (configs/emulator.toml): the drives' identity and hardware data, the
encoders' power-on offsets and noise, the mechanism's integration and start pose, the calibration
error between the emulated mechanism and the controller's model, and a fault script."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.validate import ConfigError, Table
from rtcontrol.drivers.emulator.faults import FaultSpec, parse_faults
from rtcontrol.runtime.tomlfile import read_toml

Vec2 = tuple[float, float]


@dataclass(frozen=True)
class Deviation:
    """Geometry errors of the emulated mechanism relative to robot.toml (added, m)."""

    drive_axes: tuple[Vec2, Vec2, Vec2, Vec2] = ((0.0, 0.0),) * 4
    proximal_length: tuple[float, float, float, float] = (0.0,) * 4
    distal_length: tuple[float, float, float, float] = (0.0,) * 4
    attachments: tuple[Vec2, Vec2, Vec2, Vec2] = ((0.0, 0.0),) * 4

    @property
    def is_zero(self) -> bool:
        return (all(v == 0.0 for p in self.drive_axes + self.attachments for v in p)
                and all(v == 0.0 for v in self.proximal_length + self.distal_length))

    def apply(self, params: RobotParams) -> RobotParams:
        """The mechanism's true parameters: the model's plus these deviations."""
        if self.is_zero:
            return params
        add2 = lambda a, b: (a[0] + b[0], a[1] + b[1])  # noqa: E731
        return params.with_deviation(
            drive_axes=tuple(add2(a, d) for a, d in zip(params.drive_axes, self.drive_axes, strict=True)),
            l1=tuple(a + d for a, d in zip(params.l1, self.proximal_length, strict=True)),
            l2=tuple(a + d for a, d in zip(params.l2, self.distal_length, strict=True)),
            attachments=tuple(add2(a, d) for a, d in zip(params.attachments, self.attachments, strict=True)),
        )


@dataclass(frozen=True)
class EmulatorConfig:
    interface: str = "virtual"
    channel: str = "rtcontrol"
    node_ids: tuple[int, int, int, int] = (1, 2, 3, 4)
    vendor_id: int | None = None                 # None: the profile's (0 for rtdrive)
    product_code: int | None = None              # None: the profile's (0x402 for rtdrive)
    profile: str = "rtdrive"                     # configs/drives/NAME.toml the drives impersonate
    revision: int = 0x00010000
    serial_base: int = 1
    rated_torque_mNm: int | None = None          # None: robot.toml drive.rated_torque_motor
    rated_current_mA: int = 3000
    power_on_offset: tuple[int, int, int, int] | None = None   # None: robot.toml encoder.zero_counts
    noise_counts: float = 0.0
    seed: int = 1
    substeps: int = 2
    friction: bool = True
    start_pose: tuple[float, float, float] | None = None       # None: robot.toml workspace.home
    default_period_us: int = 2000                 # physics step per SYNC while 0x1006 = 0
    deviation: Deviation = field(default_factory=Deviation)
    faults: tuple[FaultSpec, ...] = ()
    source: str = "emulator.toml"

    @staticmethod
    def from_toml(path: str | Path) -> EmulatorConfig:
        data, _ = read_toml(path)
        return EmulatorConfig.from_dict(data, str(path))

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str = "emulator.toml") -> EmulatorConfig:
        root = Table(data, "", source)
        known = {"bus", "nodes", "drive", "encoder", "mechanism", "timing", "deviation", "fault"}
        unknown = set(data) - known
        if unknown:
            raise ConfigError(sorted(unknown)[0], f"unknown table (expected one of {sorted(known)})", source)
        bus = root.table("bus", {})
        nodes = root.table("nodes", {})
        ids_raw = nodes.raw("ids", [1, 2, 3, 4])
        if (not isinstance(ids_raw, list) or len(ids_raw) != 4 or len(set(ids_raw)) != 4
                or any(isinstance(i, bool) or not isinstance(i, int) or not 1 <= i <= 127 for i in ids_raw)):
            raise nodes.error("ids", f"expected four distinct node ids 1..127, got {ids_raw!r}")
        drive = root.table("drive", {})
        rated = drive.raw("rated_torque_mNm", "robot")
        if rated != "robot":
            rated = drive.integer("rated_torque_mNm", min=1, max=0xFFFFFFFF)
        enc = root.table("encoder", {})
        offset = enc.raw("power_on_offset", "robot")
        if offset != "robot":
            if (not isinstance(offset, list) or len(offset) != 4
                    or any(isinstance(o, bool) or not isinstance(o, int) for o in offset)):
                raise enc.error("power_on_offset", f'expected "robot" or four integers, got {offset!r}')
        mech = root.table("mechanism", {})
        pose = mech.raw("start_pose", "home")
        if pose != "home":
            pose = tuple(mech.vector("start_pose", 3))
        timing = root.table("timing", {})
        dev = root.table("deviation", {})
        deviation = Deviation(
            drive_axes=_points(dev, "drive_axes"),
            proximal_length=tuple(dev.vector("proximal_length", 4, broadcast=True,  # type: ignore[arg-type]
                                             default=[0.0] * 4)),
            distal_length=tuple(dev.vector("distal_length", 4, broadcast=True,  # type: ignore[arg-type]
                                           default=[0.0] * 4)),
            attachments=_points(dev, "attachments"),
        )
        cfg = EmulatorConfig(
            interface=bus.string("interface", "virtual"),
            channel=bus.string("channel", "rtcontrol"),
            node_ids=tuple(ids_raw),  # type: ignore[arg-type]
            vendor_id=drive.integer("vendor_id", min=0, max=0xFFFFFFFF) if drive.has("vendor_id") else None,
            product_code=(drive.integer("product_code", min=0, max=0xFFFFFFFF)
                          if drive.has("product_code") else None),
            profile=_profile_name(drive, source),
            revision=drive.integer("revision", 0x00010000, min=0, max=0xFFFFFFFF),
            serial_base=drive.integer("serial_base", 1, min=0, max=0xFFFFFFFF - 4),
            rated_torque_mNm=None if rated == "robot" else int(rated),
            rated_current_mA=drive.integer("rated_current_mA", 3000, min=1, max=0xFFFFFFFF),
            power_on_offset=None if offset == "robot" else tuple(offset),  # type: ignore[arg-type]
            noise_counts=enc.number("noise_counts", 0.0, nonnegative=True),
            seed=enc.integer("seed", 1),
            substeps=mech.integer("substeps", 2, min=1, max=1000),
            friction=mech.boolean("friction", True),
            start_pose=None if pose == "home" else pose,  # type: ignore[arg-type]
            default_period_us=timing.integer("default_period_us", 2000, min=1, max=10_000_000),
            deviation=deviation,
            faults=tuple(parse_faults(data.get("fault"), source)),
            source=source,
        )
        for t in (bus, nodes, drive, enc, mech, timing, dev):
            extra = t.unknown_keys()
            if extra:
                raise ConfigError(extra[0], "unknown key", source)
        return cfg

    def identity(self) -> tuple[int, int]:
        """0x1018 vendor id and product code: emulator.toml's, else the profile's match."""
        from rtcontrol.drivers.profile import load_profile  # noqa: PLC0415

        prof = load_profile(self.profile, Path(self.source).parent if self.source else None)
        vendor = self.vendor_id if self.vendor_id is not None else (prof.vendor_id or 0)
        default_product = 0x402 if prof.name == "rtdrive" else 0
        product = self.product_code if self.product_code is not None else (
            prof.product_code if prof.product_code is not None else default_product)
        return vendor, product

    def rated_torque_for(self, params: RobotParams) -> int:
        if self.rated_torque_mNm is not None:
            return self.rated_torque_mNm
        return int(round(params.drive.rated_torque_motor * 1000.0))

    def offsets_for(self, params: RobotParams) -> tuple[int, int, int, int]:
        if self.power_on_offset is not None:
            return self.power_on_offset
        return params.drive.zero_counts


def _profile_name(t: Table, source: str) -> str:
    from rtcontrol.drivers.profile import load_profile  # noqa: PLC0415

    name = t.string("profile", "rtdrive")
    try:
        load_profile(name, Path(source).parent if source else None)
    except ConfigError as exc:
        raise t.error("profile", str(exc)) from None
    return name


def _points(t: Table, name: str) -> tuple[Vec2, Vec2, Vec2, Vec2]:
    raw = t.raw(name, [[0.0, 0.0]] * 4)
    if not isinstance(raw, list) or len(raw) != 4:
        raise t.error(name, "expected a list of four [dx, dy] offsets (m)")
    out = []
    for i, p in enumerate(raw):
        if not isinstance(p, list) or len(p) != 2:
            raise t.error(f"{name}[{i}]", "expected [dx, dy]")
        sub = Table({"p": p}, t.key(f"{name}[{i}]"), t.source)
        out.append(tuple(sub.vector("p", 2)))
    return tuple(out)  # type: ignore[return-value]
