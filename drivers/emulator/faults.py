"""Fault injection for the drive emulator, scripted from TOML (`[[fault]]` tables) or the command
line (`kind:key=value,key=value`).

Cycles are SYNCs counted by the emulator since it started (1-based, the same k as
`Emulator.wait_answered(k)`). A windowed fault acts at the SYNCs `cycle .. cycle + cycles - 1` and
then stops by itself; an event fault (encoder jump, drive fault) happens once at `cycle`.

Kinds, their keys (defaults) and effects:
- tpdo_drop: node, cycle, cycles=1, pdo=[1, 2]. The drive does not send these TPDOs.
- tpdo_delay: node, cycle, cycles=1, delay=1, pdo=[1, 2]. TPDOs are held back `delay` SYNCs,
  then sent right after that SYNC (before its own TPDOs), like frames stuck in a queue.
- late_response: node=0 (all), cycle, cycles=1, delay_us. TPDOs leave `delay_us` after the SYNC;
  beyond the sync window 0x1007 the drive drops them (CiA 301).
- encoder_jump: node, cycle, counts. The encoder slips by `counts` increments (permanent).
- encoder_freeze: node, cycle, cycles=1. The position value stays at its last sample.
- drive_fault: node, cycle, code=0x2310, info=0, cycles=0. Fault with EMCY; the cause persists
  `cycles` SYNCs, fault reset is refused meanwhile.
- heartbeat_stop: node, cycle, cycles=0 (to the end). The drive's heartbeat producer falls silent.
- bus_silence: cycle, cycles=1. No drive transmits anything (frames are lost, not queued).
- torque_limit: node, cycle, cycles=1, permille. The drive limits its torque to `permille`
  (derating), statusword bit 11 while it saturates.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rtcontrol.core.validate import ConfigError
from rtcontrol.runtime.tomlfile import read_toml

if TYPE_CHECKING:
    from rtcontrol.drivers.emulator.drive import Drive

KINDS: dict[str, dict[str, Any]] = {
    # key -> default (... = required)
    "tpdo_drop": {"node": ..., "cycle": ..., "cycles": 1, "pdo": [1, 2]},
    "tpdo_delay": {"node": ..., "cycle": ..., "cycles": 1, "delay": 1, "pdo": [1, 2]},
    "late_response": {"node": 0, "cycle": ..., "cycles": 1, "delay_us": ...},
    "encoder_jump": {"node": ..., "cycle": ..., "counts": ...},
    "encoder_freeze": {"node": ..., "cycle": ..., "cycles": 1},
    "drive_fault": {"node": ..., "cycle": ..., "code": 0x2310, "info": 0, "cycles": 0},
    "heartbeat_stop": {"node": ..., "cycle": ..., "cycles": 0},
    "bus_silence": {"cycle": ..., "cycles": 1},
    "torque_limit": {"node": ..., "cycle": ..., "cycles": 1, "permille": ...},
}
_FOREVER = {"heartbeat_stop"}      # cycles = 0 means "until the end"


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    cycle: int
    cycles: int = 1
    node: int = 0
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def end(self) -> int | None:
        """First SYNC at which the fault no longer acts (None: never ends)."""
        if self.kind in _FOREVER and self.cycles == 0:
            return None
        if self.kind in ("encoder_jump",):
            return self.cycle + 1
        if self.kind == "drive_fault":
            return self.cycle + max(self.cycles, 1)
        return self.cycle + self.cycles

    def active(self, k: int) -> bool:
        end = self.end
        return self.cycle <= k and (end is None or k < end)

    @staticmethod
    def from_dict(data: Mapping[str, Any], where: str, source: str) -> FaultSpec:
        if not isinstance(data, Mapping):
            raise ConfigError(where, "expected a table", source)
        kind = data.get("kind")
        if kind not in KINDS:
            raise ConfigError(f"{where}.kind", f"expected one of {', '.join(KINDS)}, got {kind!r}", source)
        schema = KINDS[kind]
        unknown = set(data) - set(schema) - {"kind"}
        if unknown:
            raise ConfigError(where, f"unknown key(s) for {kind}: {', '.join(sorted(unknown))}", source)
        values: dict[str, Any] = {}
        for key, default in schema.items():
            if key not in data:
                if default is ...:
                    raise ConfigError(f"{where}.{key}", f"missing required key for {kind}", source)
                values[key] = default
                continue
            value = data[key]
            if key == "pdo":
                pdos = [value] if isinstance(value, int) else value
                if (not isinstance(pdos, list) or not pdos
                        or any(isinstance(p, bool) or p not in (1, 2) for p in pdos)):
                    raise ConfigError(f"{where}.pdo", f"expected 1, 2 or a list of them, got {value!r}",
                                      source)
                values[key] = sorted(set(pdos))
                continue
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{where}.{key}", f"expected an integer, got {value!r}", source)
            values[key] = value
        cycle, cycles = values.pop("cycle"), values.pop("cycles", 1)
        node = values.pop("node", 0)
        if cycle < 1:
            raise ConfigError(f"{where}.cycle", f"must be >= 1 (SYNCs are counted from 1), got {cycle}",
                              source)
        minimum = 0 if kind in ("drive_fault", "heartbeat_stop") else 1
        if cycles < minimum:
            raise ConfigError(f"{where}.cycles", f"must be >= {minimum}, got {cycles}", source)
        if not 0 <= node <= 127 or (node == 0 and "node" in schema and kind != "late_response"):
            raise ConfigError(f"{where}.node", f"expected a drive's node id 1..127, got {node}", source)
        if kind == "tpdo_delay" and values["delay"] < 1:
            raise ConfigError(f"{where}.delay", "must be >= 1 SYNC", source)
        if kind == "late_response" and values["delay_us"] < 0:
            raise ConfigError(f"{where}.delay_us", "must be >= 0", source)
        if kind == "torque_limit" and not 0 <= values["permille"] <= 0x7FFF:
            raise ConfigError(f"{where}.permille", "must be in 0..32767", source)
        if kind == "drive_fault" and not 0x1000 <= values["code"] <= 0xFFFF:
            raise ConfigError(f"{where}.code", "must be an EMCY error code 0x1000..0xFFFF", source)
        return FaultSpec(kind=kind, cycle=cycle, cycles=cycles, node=node, params=values)


def parse_faults(items: Any, source: str = "faults", where: str = "fault") -> list[FaultSpec]:
    """`[[fault]]` tables (a list of dicts) -> fault specs."""
    if items is None:
        return []
    if not isinstance(items, list):
        raise ConfigError(where, "expected an array of tables ([[fault]])", source)
    return [FaultSpec.from_dict(item, f"{where}[{i}]", source) for i, item in enumerate(items)]


def load_fault_file(path: str | Path) -> list[FaultSpec]:
    data, _ = read_toml(path)
    return parse_faults(data.get("fault", []), str(path))


def parse_cli_fault(text: str) -> FaultSpec:
    """`kind:key=value,key=value` (integers in any Python base; pdo=1+2 for a list)."""
    kind, _, rest = text.partition(":")
    data: dict[str, Any] = {"kind": kind.strip()}
    for part in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = part.partition("=")
        if not eq:
            raise ConfigError("--fault", f"expected key=value, got {part!r} in {text!r}", "command line")
        try:
            if key.strip() == "pdo":
                data["pdo"] = [int(v, 0) for v in value.split("+")]
            else:
                data[key.strip()] = int(value, 0)
        except ValueError:
            raise ConfigError("--fault", f"{key}: expected an integer, got {value!r}",
                              "command line") from None
    return FaultSpec.from_dict(data, "--fault", "command line")


class FaultScript:
    """Applies fault specs to the drives at every SYNC, before the drives sample and transmit."""

    def __init__(self, specs: Iterable[FaultSpec], node_ids: Sequence[int]) -> None:
        self.specs = [_with_defaults(s) for s in specs]
        for s in self.specs:
            if s.node and s.node not in node_ids:
                raise ConfigError(f"fault {s.kind}", f"node {s.node} is not one of the emulated drives "
                                  f"{list(node_ids)}", "faults")
        self.silent = False

    def extend(self, specs: Iterable[FaultSpec], node_ids: Sequence[int]) -> None:
        """Schedule more faults (checked like the initial ones); one rebinding, so the emulator
        thread sees the old list or the new one, never a half-built one."""
        more = FaultScript(specs, node_ids).specs
        self.specs = self.specs + more

    def finished(self, k: int) -> bool:
        """True when no fault acts at SYNC k or later."""
        return all(s.end is not None and s.end <= k for s in self.specs)

    def apply(self, k: int, drives: Mapping[int, Drive], t_ns: int) -> None:
        for d in drives.values():
            f = d.faults
            f.drop_tpdo = set()
            f.delay_tpdo = {}
            f.late_ns = 0
            f.encoder_frozen = False
            f.heartbeat_stopped = False
            f.torque_limit = None
            f.fault_cause = 0
        self.silent = False
        for s in self.specs:
            if not s.active(k):
                continue
            if s.kind == "bus_silence":
                self.silent = True
                continue
            targets = list(drives.values()) if s.node == 0 else [drives[s.node]]
            for d in targets:
                f = d.faults
                p = s.params
                if s.kind == "tpdo_drop":
                    f.drop_tpdo.update(p["pdo"])
                elif s.kind == "tpdo_delay":
                    for n in p["pdo"]:
                        f.delay_tpdo[n] = p["delay"]
                elif s.kind == "late_response":
                    f.late_ns = max(f.late_ns, p["delay_us"] * 1000)
                elif s.kind == "encoder_jump":
                    if k == s.cycle:
                        f.encoder_jump += p["counts"]
                elif s.kind == "encoder_freeze":
                    f.encoder_frozen = True
                elif s.kind == "drive_fault":
                    if s.cycles and k < s.cycle + s.cycles:
                        f.fault_cause = p["code"]
                    if k == s.cycle:
                        d.fault(p["code"], p["info"], t_ns)
                elif s.kind == "heartbeat_stop":
                    f.heartbeat_stopped = True
                elif s.kind == "torque_limit":
                    f.torque_limit = p["permille"]


def _with_defaults(s: FaultSpec) -> FaultSpec:
    """A spec built directly (not parsed) gets the defaults of its kind; required keys must be there."""
    if s.kind not in KINDS:
        raise ConfigError("fault.kind", f"expected one of {', '.join(KINDS)}, got {s.kind!r}", "faults")
    params = dict(s.params)
    for key, default in KINDS[s.kind].items():
        if key in ("node", "cycle", "cycles") or key in params:
            continue
        if default is ...:
            raise ConfigError(f"fault {s.kind}.{key}", "missing required key", "faults")
        params[key] = default
    return replace(s, params=params)
