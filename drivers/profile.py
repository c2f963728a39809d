"""Drive profiles (configs/drives/NAME.toml): what a drive's EDS cannot say.

An EDS lists which objects exist, their types, access and limits; a profile adds what only the
vendor's manual says: the unit of 0x6076 (or a configured rated torque), where the position
resolution comes from, the home-offset object, how the drive supervises the controller, the limit
objects, whether it accepts a SYNC counter, and vendor SDOs written at start-up. docs/drives.md
describes every key. Profiles are found in `configs/drives/` next to bus.toml first, then in the
package's own `configs/drives/`; an EDS path is relative to the profile file, then `drivers/eds/`.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtcontrol.core.validate import ConfigError, Table
from rtcontrol.runtime.tomlfile import read_toml

PACKAGE_PROFILES = Path(__file__).resolve().parent.parent / "configs" / "drives"
EDS_DIR = Path(__file__).resolve().parent / "eds"
DEFAULT_PROFILE = "rtdrive"

KINDS = ("u8", "i8", "u16", "i16", "u32", "i32")
SUPERVISION_METHODS = ("heartbeat", "guarding", "rpdo_timer", "vendor")
TORQUE_UNITS = {"mNm": 1.0, "uNm": 1e-3}          # 0x6076 unit -> mN m per unit
POSITION_SOURCES = ("factor_group", "vendor", "configured")
LIMIT_KINDS = ("cia402", "vendor", "none")
SYNC_LENGTH_ERRORS = ("emcy", "ignore")


@dataclass(frozen=True)
class VendorSdo:
    """One expedited SDO write of the profile (start-up list, vendor supervision or limits)."""

    index: int
    sub: int
    kind: str
    value: int
    comment: str = ""

    @property
    def key(self) -> str:
        return f"0x{self.index:04X}:{self.sub:02X}"


@dataclass(frozen=True)
class Supervision:
    """How the drive notices that the controller has gone silent, in order of preference."""

    methods: tuple[str, ...]
    guard_time_ms: int = 20
    life_time_factor: int = 5
    vendor: tuple[VendorSdo, ...] = ()
    waiver: str = ""          # non-empty: run without drive-side supervision, and why


@dataclass(frozen=True)
class DriveProfile:
    name: str
    title: str
    eds: Path
    path: Path
    vendor_id: int | None
    product_code: int | None
    torque_unit: str                        # "mNm", "uNm" (0x6076) or "config"
    rated_torque_mNm: int | None            # "config": None = robot.toml drive.rated_torque_motor
    position_source: str
    position_object: tuple[int, int] | None     # "vendor": increments per motor revolution (u32)
    counts_per_motor_rev: int | None        # "configured": None = robot.toml encoder
    home_offset: tuple[int, int] | None     # None: the zero offset is applied in drivers/
    limits: str
    limit_sdos: tuple[VendorSdo, ...]
    sync_counter: bool
    sync_length_error: str
    forced_cob_bits: int                    # bits the drive sets in every TPDO COB-ID it stores
    supervision: Supervision
    startup_sdos: tuple[VendorSdo, ...]

    @property
    def mnm_per_torque_unit(self) -> float:
        return TORQUE_UNITS.get(self.torque_unit, 1.0)

    def matches(self, vendor_id: int, product_code: int) -> bool:
        """True when the identity fits this profile (an unset id matches anything)."""
        return ((self.vendor_id is None or self.vendor_id == vendor_id)
                and (self.product_code is None or self.product_code == product_code))

    @property
    def has_match(self) -> bool:
        return self.vendor_id is not None or self.product_code is not None


def parse_object(text: Any, key: str, source: str) -> tuple[int, int]:
    """"0x607C" or "0x3000:05" -> (index, sub)."""
    if not isinstance(text, str):
        raise ConfigError(key, f'expected an object like "0x607C" or "0x3000:05", got {text!r}', source)
    head, _, tail = text.partition(":")
    try:
        index = int(head, 16)
        sub = int(tail, 16) if tail else 0
    except ValueError:
        raise ConfigError(key, f'expected an object like "0x607C" or "0x3000:05", got {text!r}',
                          source) from None
    if not (0x1000 <= index <= 0xFFFF and 0 <= sub <= 0xFF):
        raise ConfigError(key, f"object {text!r} out of range", source)
    return index, sub


def _sdo_list(raw: Any, key: str, source: str) -> tuple[VendorSdo, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ConfigError(key, "expected a list of {object, type, value} tables", source)
    out = []
    for n, item in enumerate(raw):
        if not isinstance(item, Mapping):
            raise ConfigError(f"{key}[{n}]", "expected a table {object, type, value}", source)
        t = Table(item, f"{key}[{n}]", source)
        index, sub = parse_object(t.raw("object"), t.key("object"), source)
        kind = t.string("type", choices=KINDS)
        bits = int(kind[1:])
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if kind[0] == "i" else (0, (1 << bits) - 1)
        value = t.integer("value", min=lo, max=hi)
        out.append(VendorSdo(index, sub, kind, value, t.string("comment", "")))
        extra = t.unknown_keys()
        if extra:
            raise ConfigError(extra[0], "unknown key (misspelt?)", source)
    return tuple(out)


def _optional_id(t: Table, name: str) -> int | None:
    if not t.has(name):
        return None
    return t.integer(name, min=0, max=0xFFFFFFFF)


def profile_from_dict(data: Mapping[str, Any], name: str, path: Path) -> DriveProfile:
    source = str(path)
    root = Table(data, "", source)
    d = root.table("drive")
    m = root.table("match", {})
    tq = root.table("torque", {})
    pos = root.table("position", {})
    home = root.table("home", {})
    lim = root.table("limits", {})
    sync = root.table("sync", {})
    pdo = root.table("pdo", {})
    sup = root.table("supervision")
    eds_name = d.string("eds")
    eds = (path.parent / eds_name) if (path.parent / eds_name).is_file() else EDS_DIR / eds_name
    if not eds.is_file():
        raise d.error("eds", f"no EDS file {eds_name!r} next to the profile or in {EDS_DIR}")
    unit = tq.string("rated_torque_unit", "mNm", choices=(*TORQUE_UNITS, "config"))
    rated_raw = tq.raw("rated_torque_mNm", "robot")
    rated = None if rated_raw == "robot" else tq.integer("rated_torque_mNm", min=1, max=0xFFFFFFFF)
    source_kind = pos.string("source", "factor_group", choices=POSITION_SOURCES)
    pos_obj = None
    if source_kind == "vendor":
        pos_obj = parse_object(pos.raw("object"), pos.key("object"), source)
    counts_raw = pos.raw("counts_per_motor_rev", "robot")
    counts = None if counts_raw == "robot" else pos.integer("counts_per_motor_rev", min=1)
    home_raw = home.string("object", "0x607C")
    home_obj = None if home_raw == "none" else parse_object(home_raw, home.key("object"), source)
    limits = lim.string("kind", "cia402", choices=LIMIT_KINDS)
    limit_sdos = _sdo_list(lim.raw("sdo", None), lim.key("sdo"), source)
    if limits == "vendor" and not limit_sdos:
        raise lim.error("sdo", 'kind = "vendor" needs the vendor limit objects as [[limits.sdo]]')
    methods_raw = sup.raw("methods")
    if (not isinstance(methods_raw, list)
            or any(not isinstance(x, str) or x not in SUPERVISION_METHODS for x in methods_raw)):
        raise sup.error("methods", f"expected a list of {', '.join(SUPERVISION_METHODS)}, "
                                   f"got {methods_raw!r}")
    vendor_sup = _sdo_list(sup.raw("sdo", None), sup.key("sdo"), source)
    if "vendor" in methods_raw and not vendor_sup:
        raise sup.error("sdo", 'method "vendor" needs its objects as [[supervision.sdo]]')
    waiver = sup.string("waive", "")
    if not methods_raw and not waiver:
        raise sup.error("methods", "no supervision method: name one, or state the waiver as waive = \"...\"")
    supervision = Supervision(
        methods=tuple(methods_raw),
        guard_time_ms=sup.integer("guard_time_ms", 20, min=1, max=65535),
        life_time_factor=sup.integer("life_time_factor", 5, min=1, max=255),
        vendor=vendor_sup, waiver=waiver)
    profile = DriveProfile(
        name=name, title=d.string("title", name), eds=eds, path=path,
        vendor_id=_optional_id(m, "vendor_id"), product_code=_optional_id(m, "product_code"),
        torque_unit=unit, rated_torque_mNm=rated,
        position_source=source_kind, position_object=pos_obj, counts_per_motor_rev=counts,
        home_offset=home_obj, limits=limits, limit_sdos=limit_sdos,
        sync_counter=sync.boolean("counter", False),
        sync_length_error=sync.string("length_error", "emcy", choices=SYNC_LENGTH_ERRORS),
        forced_cob_bits=pdo.integer("forced_cob_bits", 0, min=0, max=0x7FFFFFFF),
        supervision=supervision,
        startup_sdos=_sdo_list(data.get("sdo"), "sdo", source),
    )
    for t in (root, d, m, tq, pos, home, lim, sync, pdo, sup):
        extra = [k for k in t.unknown_keys() if k != "sdo"]
        if extra:
            raise ConfigError(extra[0], "unknown key (misspelt?)", source)
    return profile


def profile_path(name: str, search: Path | None = None) -> Path:
    """The profile file for `name` (a name or a path to a .toml file)."""
    if name.endswith(".toml"):
        p = Path(name)
        if not p.is_absolute() and search is not None and (search / p).is_file():
            return search / p
        return p
    for d in ((search / "drives") if search is not None else None, PACKAGE_PROFILES):
        if d is not None and (d / f"{name}.toml").is_file():
            return d / f"{name}.toml"
    return PACKAGE_PROFILES / f"{name}.toml"


@functools.lru_cache(maxsize=64)
def _load(path: Path, name: str, mtime: float) -> DriveProfile:
    data, _ = read_toml(path)
    return profile_from_dict(data, name, path)


def load_profile(name: str, search: Path | None = None) -> DriveProfile:
    """Load profile `name`; ConfigError naming the profile when it is missing or malformed."""
    path = profile_path(name, search)
    if not path.is_file():
        known = ", ".join(shipped_profiles())
        raise ConfigError("profile", f"no drive profile {name!r} (shipped: {known})", str(path))
    stem = path.stem
    return _load(path.resolve(), stem, path.stat().st_mtime)


def shipped_profiles() -> list[str]:
    return sorted(p.stem for p in PACKAGE_PROFILES.glob("*.toml"))


def match_profile(vendor_id: int, product_code: int, search: Path | None = None) -> DriveProfile | None:
    """The shipped profile whose 0x1018 identity fits (most specific first), or None."""
    best: DriveProfile | None = None
    for name in shipped_profiles():
        p = load_profile(name, search)
        if p.has_match and p.matches(vendor_id, product_code):
            if best is None or (p.product_code is not None and best.product_code is None):
                best = p
    return best
