"""The start-up plan of one drive, computed before the first write from its EDS, its profile and
the configuration (design.md section 3, docs/drives.md).

Three stages, all before any SDO write on any node:
1. `check_eds`: the objects without which the controller cannot run the drive (controlword,
   statusword, position actual, target torque, the CST bit in 0x6502, ...) and some drive-side
   supervision of the controller (or the profile's explicit waiver). A refusal is one line naming
   node and object.
2. `required_reads`: what must be read from the drive itself (0x6502, 0x6076, the position
   resolution); `build_plan` checks the values read (CST supported, rated torque and resolution
   as robot.toml says) and refuses otherwise.
3. `build_plan`: every step in order, each a write (with the read-back mask for bits a drive may
   force, and what to do instead when the drive refuses the value) or a skip with its reason.

Pure: no bus, no time. The master executes the plan; `rtcontrol scan` prints it as a dry run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

from canopen.objectdictionary import ObjectDictionary, ODVariable

from rtcontrol.core.geometry import RobotParams
from rtcontrol.drivers import cia402 as c
from rtcontrol.drivers.config import BusConfig
from rtcontrol.drivers.profile import DriveProfile, VendorSdo

FULL = 0xFFFFFFFF
COB_RESERVED_BIT30 = 0x40000000      # CiA 301: "no RTR allowed"; a drive may force it set
CST_BIT = 1 << 9                     # 0x6502 bit 9: cyclic synchronous torque
DEVICE_PROFILE_402 = 0x0192

SUPERVISION_OBJECT = {"heartbeat": (0x1016, 1), "guarding": (0x100C, 0), "rpdo_timer": (0x1400, 5)}

# (index, sub, what, needs mapping as "rx"/"tx"/"")
MANDATORY: tuple[tuple[int, int, str, str], ...] = (
    (0x6040, 0, "controlword", "rx"),
    (0x6041, 0, "statusword", "tx"),
    (0x6064, 0, "position actual value", "tx"),
    (0x6071, 0, "target torque", "rx"),
    (0x6077, 0, "torque actual value", "tx"),
    (0x6502, 0, "supported drive modes (CST bit 9)", ""),
    (0x6060, 0, "modes of operation", ""),
    (0x6061, 0, "modes of operation display", "tx"),
    (0x606C, 0, "velocity actual value", "tx"),
    (0x1400, 1, "RPDO1 COB-ID", ""), (0x1600, 0, "RPDO1 mapping", ""),
    (0x1800, 1, "TPDO1 COB-ID", ""), (0x1A00, 0, "TPDO1 mapping", ""),
    (0x1801, 1, "TPDO2 COB-ID", ""), (0x1A01, 0, "TPDO2 mapping", ""),
)


class StartupError(RuntimeError):
    """A start-up step failed: which node, which object, what happened (one line)."""

    def __init__(self, node: int, index: int, subindex: int, text: str) -> None:
        self.node = node
        self.index = index
        self.subindex = subindex
        self.text = text
        where = f"node {node}" + (f", object 0x{index:04X}:{subindex:02X}" if index else "")
        super().__init__(f"{where}: {text}")


class PlanError(StartupError):
    """The drive cannot be started as configured, found before the first write."""


@dataclass(frozen=True)
class Step:
    """One start-up step. action: "write", "skip" (why says why), "wait_preop" (heartbeat shows
    pre-operational), "wait_mode" (0x6061 shows 0x6060)."""

    action: str
    index: int = 0
    sub: int = 0
    kind: str = "u32"
    value: int = 0
    mask: int = FULL               # read-back compared under this mask
    optional: bool = False         # the drive saying "no such object" skips it
    verify: bool = True
    why: str = ""
    fallback: tuple[Step, ...] = ()   # on a value-range refusal: these instead
    group: str = ""

    @property
    def key(self) -> str:
        return f"0x{self.index:04X}:{self.sub:02X}"

    def describe(self) -> str:
        if self.action == "write":
            text = f"write {self.key} = {_fmt(self.value, self.kind)}"
            if self.mask != FULL:
                text += f" (read back under mask 0x{self.mask:08X})"
            if self.why:
                text += f"  # {self.why}"
            if self.fallback:
                text += "; if refused: " + ", ".join(
                    f.describe() if f.action != "write" else f"write {f.key} = {_fmt(f.value, f.kind)}"
                    for f in self.fallback)
            return text
        if self.action == "skip":
            return f"skip  {self.key}: {self.why}" if self.index else f"skip: {self.why}"
        return f"{self.action}: {self.why}"


def _fmt(value: int, kind: str) -> str:
    return f"0x{value & FULL:08X}" if kind == "u32" and value > 9 else str(value)


@dataclass
class NodePlan:
    node: int
    profile: DriveProfile
    steps: list[Step]
    post_start: list[Step]
    scaling: c.DriveScaling
    supervision: list[str]
    sync_counter: int
    guard_time_ms: int = 0
    tpdo2_error_code: bool = True
    warnings: list[str] = field(default_factory=list)
    checks: list[str] = field(default_factory=list)     # what the reads confirmed

    @property
    def writes(self) -> list[Step]:
        return [s for s in self.steps + self.post_start if s.action == "write"]

    def lines(self) -> list[str]:
        out = [f"node {self.node}: profile {self.profile.name} ({self.profile.title}), "
               f"EDS {self.profile.eds.name}"]
        out += [f"  check {t}" for t in self.checks]
        out += [f"  {s.describe()}" for s in self.steps]
        out += [f"  after NMT start: {s.describe()}" for s in self.post_start]
        out += [f"  supervision: {', '.join(self.supervision) or 'none (waived)'}"]
        out += [f"  warning: {w}" for w in self.warnings]
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "node": self.node, "profile": self.profile.name, "eds": str(self.profile.eds),
            "checks": self.checks,
            "steps": [_step_dict(s) for s in self.steps],
            "post_start": [_step_dict(s) for s in self.post_start],
            "supervision": self.supervision, "sync_counter": self.sync_counter,
            "warnings": self.warnings,
        }


def _step_dict(s: Step) -> dict[str, Any]:
    d: dict[str, Any] = {"action": s.action, "object": s.key if s.index else "", "why": s.why}
    if s.action == "write":
        d.update(type=s.kind, value=s.value, mask=s.mask,
                 fallback=[_step_dict(f) for f in s.fallback])
    return d


# --- EDS access ------------------------------------------------------------------------------------
def eds_var(od: ObjectDictionary, index: int, sub: int = 0) -> ODVariable | None:
    """The variable (index, sub) of an EDS, or None when absent."""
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


def has(od: ObjectDictionary, index: int, sub: int = 0) -> bool:
    return eds_var(od, index, sub) is not None


def mappable(od: ObjectDictionary, index: int, sub: int = 0) -> bool:
    var = eds_var(od, index, sub)
    return var is not None and bool(var.pdo_mappable)


def _supervision_available(od: ObjectDictionary, method: str, profile: DriveProfile) -> str:
    """"" when the EDS has what `method` needs, else the reason it cannot be used."""
    if method == "heartbeat":
        return "" if has(od, 0x1016, 1) else "no heartbeat consumer 0x1016"
    if method == "guarding":
        return "" if has(od, 0x100C) and has(od, 0x100D) else "no node guarding 0x100C/0x100D"
    if method == "rpdo_timer":
        return "" if has(od, 0x1400, 5) else "no RPDO event timer 0x1400:05"
    missing = [s.key for s in profile.supervision.vendor if not has(od, s.index, s.sub)]
    return f"vendor supervision objects {', '.join(missing)} not in the EDS" if missing else ""


def check_eds(node: int, od: ObjectDictionary, profile: DriveProfile) -> None:
    """Refuse (PlanError) a drive the controller cannot run, before anything is written."""
    for index, sub, what, direction in MANDATORY:
        var = eds_var(od, index, sub)
        if var is None:
            raise PlanError(node, index, sub, f"{what} is not in {profile.eds.name}: "
                                              f"the controller cannot run this drive")
        if direction and not var.pdo_mappable:
            raise PlanError(node, index, sub, f"{what} is not PDO-mappable in {profile.eds.name}")
    for sdo in profile.startup_sdos + profile.limit_sdos:
        if not has(od, sdo.index, sdo.sub):
            raise PlanError(node, sdo.index, sdo.sub,
                            f"profile {profile.name} writes it at start-up, but {profile.eds.name} lacks it")
    if not any(not _supervision_available(od, m, profile) for m in profile.supervision.methods):
        if not profile.supervision.waiver:
            reasons = "; ".join(_supervision_available(od, m, profile) or m
                                for m in (profile.supervision.methods or ("heartbeat", "guarding")))
            raise PlanError(node, 0, 0, f"no drive-side supervision of the controller would exist "
                                        f"({reasons}): nothing would stop the motors if the controller "
                                        f"died; profile {profile.name} must name one or waive it")


def sync_counter_for(ods: Sequence[ObjectDictionary], profiles: Sequence[DriveProfile],
                     cfg: BusConfig) -> int:
    """The SYNC counter overflow value, or 0 (no counter byte) unless every drive accepts one."""
    if all(p.sync_counter and has(od, 0x1019) for od, p in zip(ods, profiles, strict=True)):
        return cfg.sync_counter_overflow
    return 0


# --- reads before the plan ---------------------------------------------------------------------
Read = tuple[int, int, str]


def position_source(od: ObjectDictionary, profile: DriveProfile) -> str:
    """The profile's position source, or "configured" when the EDS lacks what it names."""
    if profile.position_source == "factor_group":
        if all(has(od, i, s) for i in (0x608F, 0x6091, 0x6092) for s in (1, 2)):
            return "factor_group"
        return "configured"
    if profile.position_source == "vendor":
        assert profile.position_object is not None
        return "vendor" if has(od, *profile.position_object) else "configured"
    return "configured"


def torque_source(od: ObjectDictionary, profile: DriveProfile) -> str:
    if profile.torque_unit != "config" and has(od, 0x6076):
        return "drive"
    return "config"


def required_reads(od: ObjectDictionary, profile: DriveProfile) -> list[Read]:
    """What start-up reads from the drive before planning (read-only, done for real by `scan`)."""
    reads: list[Read] = [(0x6502, 0, "u32")]
    if torque_source(od, profile) == "drive":
        reads.append((0x6076, 0, "u32"))
    src = position_source(od, profile)
    if src == "factor_group":
        reads += [(i, s, "u32") for i in (0x608F, 0x6091, 0x6092) for s in (1, 2)]
    elif src == "vendor":
        assert profile.position_object is not None
        reads.append((*profile.position_object, "u32"))
    return reads


def read_key(index: int, sub: int) -> str:
    return f"0x{index:04X}:{sub:02X}"


# --- the plan -------------------------------------------------------------------------------------
def _w(index: int, sub: int, kind: str, value: int, od: ObjectDictionary, group: str, *,
       why: str = "", optional: bool = True, mask: int = FULL,
       fallback: tuple[Step, ...] = ()) -> Step:
    var = eds_var(od, index, sub)
    if var is not None and var.max is not None and value > var.max:
        why = (why + "; " if why else "") + f"above the EDS HighLimit {var.max}: the drive may refuse"
    return Step("write", index, sub, kind, value, mask=mask, optional=optional, why=why,
                fallback=fallback, group=group)


def _skip(index: int, sub: int, why: str, group: str) -> Step:
    return Step("skip", index, sub, why=why, group=group)


def _sdo(s: VendorSdo, od: ObjectDictionary, group: str) -> Step:
    return _w(s.index, s.sub, s.kind, s.value, od, group, why=s.comment, optional=False)


def _pdo(od: ObjectDictionary, comm: int, mapping: int, cob: int,
         entries: Sequence[tuple[int, int, int]], transmission: int) -> list[Step]:
    """CiA 301 mapping procedure: disable (bit 31), sub0 = 0, entries, sub0 = n, type, enable."""
    g = "pdo"
    m = ~COB_RESERVED_BIT30 & FULL
    steps = [_w(comm, 1, "u32", c.PDO_COB_INVALID | cob, od, g, optional=False, mask=m),
             _w(mapping, 0, "u8", 0, od, g, optional=False)]
    steps += [_w(mapping, k, "u32", c.mapping_entry(*e), od, g, optional=False)
              for k, e in enumerate(entries, start=1)]
    steps += [_w(mapping, 0, "u8", len(entries), od, g, optional=False),
              _w(comm, 2, "u8", transmission, od, g, optional=False),
              _w(comm, 1, "u32", cob, od, g, optional=False, mask=m, why="PDO valid")]
    return steps


def guard_time_ms(profile: DriveProfile, cfg: BusConfig) -> int:
    """The profile's guard time, but never shorter than a cycle: the loop sends the requests."""
    return max(profile.supervision.guard_time_ms, math.ceil(cfg.period_us / 1000))


def life_time_factor(profile: DriveProfile, cfg: BusConfig) -> int:
    """The profile's factor, raised so the life time is at least bus.toml's
    controller_heartbeat_timeout_ms (how long the drives may wait for the controller)."""
    guard = guard_time_ms(profile, cfg)
    return min(255, max(profile.supervision.life_time_factor,
                        math.ceil(cfg.controller_heartbeat_timeout_ms / guard)))


def _supervision_steps(method: str, od: ObjectDictionary, profile: DriveProfile, cfg: BusConfig,
                       fallback: tuple[Step, ...]) -> list[Step]:
    g = "supervision"
    if method == "heartbeat":
        value = (cfg.controller_id << 16) | cfg.controller_heartbeat_timeout_ms
        return [_w(0x1016, 1, "u32", value, od, g, optional=False, fallback=fallback,
                   why=f"consume the controller's heartbeat (node {cfg.controller_id}, "
                       f"{cfg.controller_heartbeat_timeout_ms} ms)")]
    if method == "guarding":
        guard = guard_time_ms(profile, cfg)
        factor = life_time_factor(profile, cfg)
        return [_w(0x100C, 0, "u16", guard, od, g, optional=False,
                   why="guard time, ms (node guarding by the controller)"),
                _w(0x100D, 0, "u8", factor, od, g, optional=False, fallback=fallback,
                   why=f"life time factor: the drive stops after "
                       f"{guard * factor} ms without a guard request")]
    if method == "rpdo_timer":
        return [_w(0x1400, 5, "u16", cfg.rpdo_timeout_ms, od, g, optional=True,
                   why="RPDO event timer, ms (RPDO timeout -> EMCY 0x8250)")]
    return [_sdo(s, od, g) for s in profile.supervision.vendor]


def build_plan(node: int, index_in_robot: int, od: ObjectDictionary, profile: DriveProfile,
               cfg: BusConfig, robot: RobotParams, readings: Mapping[str, int | None],
               sync_counter: int) -> NodePlan:
    """The whole start-up of one drive; PlanError when a value read contradicts the config."""
    drive = robot.drive
    warnings: list[str] = []
    checks: list[str] = []
    steps: list[Step] = []

    def got(index: int, sub: int) -> int:
        v = readings.get(read_key(index, sub))
        if v is None:
            raise PlanError(node, index, sub, "listed in the EDS but the drive does not answer it "
                                              "(object absent on this firmware?)")
        return v

    # --- checks on the values read -----------------------------------------------------------
    modes = got(0x6502, 0)
    if not modes & CST_BIT:
        raise PlanError(node, 0x6502, 0, f"supported drive modes 0x{modes:08X} lack cyclic synchronous "
                                         "torque (bit 9): refusing to select mode 10")
    checks.append(f"0x6502:00 = 0x{modes:08X}: CST (bit 9) supported")
    want_mnm = round(drive.rated_torque_motor * 1000.0)
    if torque_source(od, profile) == "drive":
        raw = got(0x6076, 0)
        rated_mnm_f = raw * profile.mnm_per_torque_unit
        if not math.isclose(rated_mnm_f, drive.rated_torque_motor * 1000.0, rel_tol=1e-6, abs_tol=1e-6):
            raise PlanError(node, 0x6076, 0,
                            f"rated torque {raw} {profile.torque_unit} ({rated_mnm_f:g} mN m), but "
                            f"robot.toml drive.rated_torque_motor = {drive.rated_torque_motor:g} N m "
                            f"({want_mnm} mN m): refusing to command torque")
        rated_mnm = round(rated_mnm_f)
        checks.append(f"0x6076:00 = {raw} {profile.torque_unit} = robot.toml rated torque")
    else:
        rated_mnm = profile.rated_torque_mNm if profile.rated_torque_mNm is not None else want_mnm
        if rated_mnm != want_mnm:
            raise PlanError(node, 0x6076, 0, f"profile {profile.name} rated torque {rated_mnm} mN m, "
                                             f"robot.toml {want_mnm} mN m")
        why = ("not in the EDS" if not has(od, 0x6076) else f"profile {profile.name} does not trust it")
        steps.append(_skip(0x6076, 0, f"rated torque {why}: per mille of robot.toml's "
                                      f"{rated_mnm} mN m (confirm the drive's reference)", "checks"))
    counts_motor = drive.encoder_lines * drive.encoder_quadrature
    src = position_source(od, profile)
    if src == "factor_group":
        inc, revs = got(0x608F, 1), got(0x608F, 2)
        if revs == 0 or Fraction(inc, revs) != counts_motor:
            raise PlanError(node, 0x608F, 1, f"position encoder resolution {inc}/{revs} increments per "
                                             f"motor rev, robot.toml: {counts_motor}")
        gm, gs = got(0x6091, 1), got(0x6091, 2)
        if gs == 0 or not math.isclose(gm / gs, drive.gear_ratio, rel_tol=1e-9):
            raise PlanError(node, 0x6091, 1, f"gear ratio {gm}/{gs}, robot.toml drive.gear_ratio = "
                                             f"{drive.gear_ratio:g}")
        feed, shaft = got(0x6092, 1), got(0x6092, 2)
        if feed == 0 or shaft == 0:
            raise PlanError(node, 0x6092, 1, f"feed constant {feed}/{shaft} is not usable")
        units_per_rev = feed / shaft
        checks.append(f"factor group: {inc}/{revs} inc/rev, gear {gm}/{gs}, feed {feed}/{shaft}")
    else:
        if src == "vendor":
            assert profile.position_object is not None
            counts = got(*profile.position_object)
            where = read_key(*profile.position_object)
        else:
            counts = profile.counts_per_motor_rev or counts_motor
            where = f"profile {profile.name}" if profile.counts_per_motor_rev else "robot.toml"
            if profile.position_source != "configured":
                missing = (0x608F, 0) if profile.position_source == "factor_group" else (
                    profile.position_object or (0, 0))
                steps.append(_skip(*missing, f"position source {profile.position_source} not in the "
                                             "EDS: 0x6064 taken as encoder increments", "checks"))
                warnings.append(f"node {node}: profile {profile.name} names position source "
                                f"{profile.position_source}, which {profile.eds.name} lacks; "
                                f"0x6064 taken as encoder increments")
        if counts != counts_motor:
            idx = profile.position_object or (0x6064, 0)
            raise PlanError(node, idx[0], idx[1], f"{where}: {counts} increments per motor rev, "
                                                  f"robot.toml: {counts_motor}")
        units_per_rev = counts * drive.gear_ratio
        checks.append(f"position in encoder increments: {counts} per motor rev ({where})")

    # --- SYNC and the communication cycle ---------------------------------------------------------
    g = "sync"
    period_why = "communication cycle period, us"
    if sync_counter:
        if has(od, 0x1006):
            steps.append(_w(0x1006, 0, "u32", 0, od, g, optional=False,
                            why="0x1019 is writable only while 0x1006 = 0"))
        steps.append(_w(0x1019, 0, "u8", sync_counter, od, g, optional=False,
                        why="SYNC counter overflow: SYNC carries a counter byte"))
    elif has(od, 0x1019):
        if has(od, 0x1006):
            steps.append(_w(0x1006, 0, "u32", 0, od, g, optional=False,
                            why="0x1019 is writable only while 0x1006 = 0"))
        steps.append(_w(0x1019, 0, "u8", 0, od, g, optional=False,
                        why="SYNC without counter: another drive on the bus does not accept one"))
    else:
        steps.append(_skip(0x1019, 0, "not in the EDS: the SYNC carries no counter byte", g))
    if has(od, 0x1006):
        steps.append(_w(0x1006, 0, "u32", cfg.period_us, od, g, optional=False, why=period_why))
    else:
        steps.append(_skip(0x1006, 0, "not in the EDS: the drive takes its cycle from 0x60C2 and SYNC", g))
    if has(od, 0x1007):
        steps.append(_w(0x1007, 0, "u32", cfg.sync_window_us, od, g, why="synchronous window, us"))
    else:
        steps.append(_skip(0x1007, 0, "not in the EDS: no synchronous window (late RPDOs are applied)", g))
    if has(od, 0x60C2, 1) and has(od, 0x60C2, 2):
        steps.append(_w(0x60C2, 1, "u8", cfg.interpolation_period_ms, od, g, why="interpolation period"))
        steps.append(_w(0x60C2, 2, "i8", -3, od, g, why="interpolation period unit: ms"))
    else:
        steps.append(_skip(0x60C2, 0, "not in the EDS: the drive interpolates on the SYNC alone", g))

    # --- PDOs ---------------------------------------------------------------------------------------
    steps += _pdo(od, 0x1400, 0x1600, c.COB_RPDO1 + node, c.RPDO1_MAP, 1)
    for comm, base in ((0x1401, 0x300), (0x1402, 0x400), (0x1403, 0x500)):
        if has(od, comm, 1):
            steps.append(_w(comm, 1, "u32", c.PDO_COB_INVALID | (base + node), od, "pdo",
                            mask=~COB_RESERVED_BIT30 & FULL, why="unused PDO off"))
    steps += _pdo(od, 0x1800, 0x1A00, c.COB_TPDO1 + node, c.TPDO1_MAP, 1)
    tpdo2_error = mappable(od, 0x603F)
    tpdo2 = c.TPDO2_MAP if tpdo2_error else tuple(e for e in c.TPDO2_MAP if e[0] != 0x603F)
    if not tpdo2_error:
        steps.append(_skip(0x603F, 0, "not PDO-mappable (or absent): TPDO2 without the error code "
                                      "(faults still come by EMCY)", "pdo"))
    steps += _pdo(od, 0x1801, 0x1A01, c.COB_TPDO2 + node, tpdo2, cfg.tpdo2_every)
    for comm, base in ((0x1802, 0x380), (0x1803, 0x480)):
        if has(od, comm, 1):
            steps.append(_w(comm, 1, "u32", c.PDO_COB_INVALID | (base + node), od, "pdo",
                            mask=~COB_RESERVED_BIT30 & FULL, why="unused PDO off"))

    # --- heartbeat producer, supervision of the controller --------------------------------------
    post: list[Step] = []
    if has(od, 0x1017):
        steps.append(_w(0x1017, 0, "u16", cfg.drive_heartbeat_ms, od, "supervision", optional=False,
                        why="heartbeat producer of the drive, ms"))
        steps.append(Step("wait_preop", why="the drive's heartbeat shows pre-operational"))
    else:
        steps.append(_skip(0x1017, 0, "not in the EDS: the controller sees the drive by its PDOs only",
                           "supervision"))
    sup = profile.supervision
    usable = [m for m in sup.methods if not _supervision_available(od, m, profile)]
    for m in sup.methods:
        why = _supervision_available(od, m, profile)
        if why:
            obj = SUPERVISION_OBJECT.get(m, (0, 0))
            steps.append(_skip(obj[0], obj[1], f"supervision {m} not possible: {why}", "supervision"))
    primary = [m for m in usable if m != "rpdo_timer"]
    chosen: list[str] = []
    guard_ms = 0
    if primary:
        # The first usable method; the next ones are what a refusal falls back to.
        fallback: tuple[Step, ...] = ()
        for m in reversed(primary[1:]):
            fallback = tuple(_supervision_steps(m, od, profile, cfg, fallback))
        steps += _supervision_steps(primary[0], od, profile, cfg, fallback)
        chosen.append(primary[0])
    if "rpdo_timer" in usable:
        if cfg.rpdo_timeout_ms:
            steps += _supervision_steps("rpdo_timer", od, profile, cfg, ())
            chosen.append("rpdo_timer")
        else:
            steps.append(_skip(0x1400, 5, "RPDO event timer: bus.toml timing.rpdo_timeout_ms = 0",
                               "supervision"))
    elif cfg.rpdo_timeout_ms and has(od, 0x1400, 5) and "rpdo_timer" not in sup.methods:
        steps.append(_skip(0x1400, 5, f"profile {profile.name} does not use the RPDO event timer",
                           "supervision"))
    if primary and primary[0] == "guarding":
        guard_ms = guard_time_ms(profile, cfg)
        if has(od, 0x1017):
            # CiA 301: a node with a heartbeat producer time does not answer node guarding.
            post.append(_w(0x1017, 0, "u16", 0, od, "supervision", optional=False,
                           why="heartbeat producer off so the drive answers node guarding"))
    if not chosen:
        warnings.append(f"node {node}: no drive-side supervision of the controller; waived by profile "
                        f"{profile.name}: {sup.waiver}")
    if has(od, 0x6007):
        # Refused values fall back to the other reactions that take the torque away.
        alts: tuple[Step, ...] = ()
        for v in (1, 2, 3):
            if v != cfg.abort_connection_option and cfg.abort_connection_option:
                alts = (Step("write", 0x6007, 0, "i16", v, why="fallback reaction", fallback=alts,
                             group="supervision"),)
        steps.append(_w(0x6007, 0, "i16", cfg.abort_connection_option, od, "supervision", optional=False,
                        fallback=alts, why="abort connection option: the reaction to a supervision loss"))
    else:
        steps.append(_skip(0x6007, 0, "not in the EDS: the drive's reaction to a supervision loss is "
                                      "its own (see its manual)", "supervision"))

    # --- limits -------------------------------------------------------------------------------------
    g = "limits"
    if has(od, 0x605A):
        steps.append(_w(0x605A, 0, "i16", cfg.quick_stop_option, od, g, why="quick stop option"))
    else:
        steps.append(_skip(0x605A, 0, "not in the EDS: the drive's own quick-stop reaction", g))
    max_permille = cfg.max_torque_permille
    if profile.limits == "cia402":
        for index, value, what in ((0x6072, cfg.max_torque_permille, "max torque"),
                                   (0x6073, cfg.max_current_permille, "max current")):
            if has(od, index):
                steps.append(_w(index, 0, "u16", value, od, g, why=f"{what}, per mille"))
            else:
                steps.append(_skip(index, 0, f"{what} not in the EDS: the controller alone limits it", g))
    elif profile.limits == "vendor":
        steps += [_sdo(s, od, g) for s in profile.limit_sdos]
        steps.append(_skip(0x6072, 0, f"profile {profile.name}: vendor limit objects instead; "
                                       f"the controller clamps to {max_permille} per mille", g))
    else:
        steps.append(_skip(0x6072, 0, f"profile {profile.name} has no limit objects: the controller "
                                       f"alone clamps to {max_permille} per mille", g))
    steps += [_sdo(s, od, "vendor") for s in profile.startup_sdos]

    # --- zero offset, mode ----------------------------------------------------------------------------
    home = -round(drive.zero_counts[index_in_robot] * units_per_rev / drive.counts_per_rev)
    zero_units = 0
    home_obj = profile.home_offset
    if home_obj is not None and has(od, *home_obj):
        steps.append(_w(home_obj[0], home_obj[1], "i32", home, od, "home", optional=False,
                        why="home offset from robot.toml encoder.zero_counts"))
    else:
        zero_units = home
        why = "profile has no home-offset object" if home_obj is None else "not in the EDS"
        steps.append(_skip(*(home_obj or (0x607C, 0)), f"{why}: the controller adds {home} units "
                                                        "to 0x6064 (drivers/)", "home"))
    steps.append(Step("write", 0x6060, 0, "i8", c.MODE_CST, verify=False, why="cyclic synchronous torque",
                      group="mode"))
    steps.append(Step("wait_mode", 0x6061, 0, "i8", c.MODE_CST, why="0x6061 shows 10 (CST)"))
    scaling = c.DriveScaling(units_per_rev=units_per_rev, gear_ratio=drive.gear_ratio,
                             rated_torque_mnm=rated_mnm, max_permille=max_permille, zero_units=zero_units)
    return NodePlan(node=node, profile=profile, steps=steps, post_start=post, scaling=scaling,
                    supervision=chosen, sync_counter=sync_counter, guard_time_ms=guard_ms,
                    tpdo2_error_code=tpdo2_error, warnings=warnings, checks=checks)
