"""Everything the service loads from a configuration directory, validated in one place.

A directory holds robot.toml, controller.toml, bus.toml, service.toml and optionally
emulator.toml; `check-config`, `run` and `demo` all go through `load_config_dir`, so what the
check prints is exactly what the daemon would use.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.robot_config import parse_robot
from rtcontrol.core.validate import ConfigError, Table
from rtcontrol.drivers.config import BusConfig
from rtcontrol.runtime.controller_config import ControllerConfig
from rtcontrol.runtime.loop import RealtimeSettings
from rtcontrol.runtime.tomlfile import read_toml

REQUIRED = ("robot.toml", "controller.toml", "bus.toml")
OPTIONAL = ("service.toml", "emulator.toml")


@dataclass(frozen=True)
class LogConfig:
    directory: Path
    prefix: str
    chunk_s: float
    rotate_s: float | None
    rotate_bytes: int | None
    max_total_bytes: int | None
    ring_s: float
    scene_hz: float = 30.0          # Foxglove scene channels in the log (0 = none), see docs/foxglove.md
    live_hz: float = 50.0           # per-cycle channels on the live stream (`run --live`)
    writer_start_timeout_s: float = 60.0   # the writer process must answer within this at start


@dataclass(frozen=True)
class ServiceConfig:
    log: LogConfig
    socket_path: Path
    socket_mode: int
    realtime: RealtimeSettings
    spin_us: int

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str = "service.toml") -> ServiceConfig:
        root = Table(data, "", source)
        lg = root.table("log", {})
        sock = root.table("control_socket", {})
        rt = root.table("realtime", {})
        rot_s = lg.number("rotate_s", 3600.0, nonnegative=True)
        rot_mb = lg.number("rotate_mb", 512, nonnegative=True)
        cap_mb = lg.number("max_total_mb", 8192, nonnegative=True)
        cpus = rt.raw("cpus", [])
        if not isinstance(cpus, list) or any(isinstance(c, bool) or not isinstance(c, int) or c < 0
                                             for c in cpus):
            raise rt.error("cpus", f"expected a list of CPU numbers, got {cpus!r}")
        return ServiceConfig(
            log=LogConfig(directory=Path(lg.string("directory", "logs")),
                          prefix=lg.string("prefix", "rtcontrol"),
                          chunk_s=lg.number("chunk_s", 1.0, positive=True),
                          rotate_s=rot_s or None,
                          rotate_bytes=int(rot_mb * 2**20) or None,
                          max_total_bytes=int(cap_mb * 2**20) or None,
                          ring_s=lg.number("ring_s", 10.0, positive=True),
                          scene_hz=lg.number("scene_hz", 30.0, min=0.0, max=1000.0),
                          live_hz=lg.number("live_hz", 50.0, positive=True, max=1000.0),
                          writer_start_timeout_s=lg.number("writer_start_timeout_s", 60.0, positive=True,
                                                           max=3600.0)),
            socket_path=Path(sock.string("path", "/run/rtcontrol/control.sock")),
            socket_mode=sock.integer("mode", 0o660, min=0, max=0o777),
            realtime=RealtimeSettings(fifo_priority=rt.integer("fifo_priority", 0, min=0, max=99),
                                      cpus=tuple(cpus),
                                      lock_memory=rt.boolean("lock_memory", False)),
            spin_us=rt.integer("spin_us", 0, min=0, max=2000),
        )


@dataclass(frozen=True)
class AppConfig:
    directory: Path
    robot: RobotParams
    controller: ControllerConfig
    bus: BusConfig
    service: ServiceConfig
    emulator: dict[str, Any] | None
    texts: dict[str, str] = field(default_factory=dict)     # file name -> TOML text, for the log

    @property
    def hash(self) -> str:
        h = hashlib.sha256()
        for name in sorted(self.texts):
            h.update(name.encode() + b"\0" + self.texts[name].encode() + b"\0")
        return h.hexdigest()


def load_config_dir(directory: str | Path) -> AppConfig:
    d = Path(directory)
    if not d.is_dir():
        raise ConfigError(str(d), "configuration directory not found")
    texts: dict[str, str] = {}
    data: dict[str, dict[str, Any]] = {}
    for name in REQUIRED + OPTIONAL:
        p = d / name
        if name in OPTIONAL and not p.exists():
            continue
        data[name], texts[name] = read_toml(p)
    robot = parse_robot(data["robot.toml"], str(d / "robot.toml"))
    controller = ControllerConfig.from_dict(data["controller.toml"], str(d / "controller.toml"))
    bus = BusConfig.from_dict(data["bus.toml"], str(d / "bus.toml"))
    service = ServiceConfig.from_dict(data.get("service.toml", {}), str(d / "service.toml"))
    if abs(controller.period_s * 1e6 - bus.period_us) > 0.5:
        raise ConfigError("loop.period_s", f"{controller.period_s} s differs from bus.toml "
                          f"timing.period_us = {bus.period_us} us", str(d / "controller.toml"))
    return AppConfig(d, robot, controller, bus, service, data.get("emulator.toml"), texts)
