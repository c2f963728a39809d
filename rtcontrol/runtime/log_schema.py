"""MCAP channels of the control log: ros2msg schemas with CDR messages, plus foxglove.Log JSON events.

Every per-cycle channel is a view of `record.RECORD_DTYPE`: each message starts with the cycle
number and its loop-clock deadline `t_ns`, followed by that channel's record fields. All fields
have fixed sizes, so a CDR message is a fixed byte layout; it is described here as a numpy dtype
with explicit offsets, and encoding a batch of records is one vectorised copy per field (the
writer never walks messages field by field). The same layout is parsed back from the schema
text stored in a file (`parse_ros2msg`), so replay decodes what the file says, not what this
version of the code assumes.

Why ros2msg + CDR (docs/log-format.md has the full argument): fixed-size little-endian CDR is the
record's own binary layout plus alignment padding, so encoding is a memcpy and the bytes compress
as well as the raw record under zstd; Foxglove, the `mcap` CLI and `mcap-ros2-support` decode it
without this project's code. JSON would cost ~10x the bytes and an encode per field; protobuf
needs a generated or dynamic codec per message on both sides and varints defeat a vectorised
encoder.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any

import numpy as np

from rtcontrol.runtime.events import Command, Flag, Reason, State
from rtcontrol.runtime.io import DriveRequest, DriveState
from rtcontrol.runtime.record import RECORD_DTYPE

# Version of the log as a whole (channels, schemas, metadata encoding, time base), apart from the
# record layout (record.RECORD_VERSION). 2: enum constants in the schemas, /status, the scene
# channels, every metadata value JSON, /snapshot only when written, lockstep log_time on the loop
# clock. Files without the key are version 1.
LOG_VERSION = 2

PACKAGE = "rtcontrol_msgs"
CDR_LE_HEADER = b"\x00\x01\x00\x00"   # encapsulation: plain CDR, little-endian, no options
CDR_HEADER_SIZE = 4

# numpy scalar kinds -> ros2msg primitive names (u1 stays uint8, not bool: the log must be lossless)
_ROS_TYPE = {
    "u1": "uint8", "i1": "int8", "u2": "uint16", "i2": "int16", "u4": "uint32", "i4": "int32",
    "u8": "uint64", "i8": "int64", "f4": "float32", "f8": "float64",
}
_NUMPY_TYPE = {v: "<" + k if k[1] != "1" else k for k, v in _ROS_TYPE.items()}
_NUMPY_TYPE["bool"] = "u1"
_NUMPY_TYPE["byte"] = "u1"
_NUMPY_TYPE["char"] = "u1"

KEY_FIELDS = ("cycle", "t_ns")

# Channel topic -> (message name, record fields after the key fields).
_CHANNEL_FIELDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "/cycle": ("Cycle", ("wall_ns", "lateness_ns", "phase_ns", "overruns", "skipped", "compute_ns",
                         "command", "fault_flags", "state", "reason", "request", "missed",
                         "missed_on_time", "state_cycles", "sat_cycles", "initialised", "resetting",
                         "startup_retry", "quick", "shutdown", "miss_window", "verdict")),
    "/drives": ("Drives", ("counts", "q1M", "q1M_dot", "tau_actual", "tau_cmd", "tau_raw",
                           "statusword", "controlword", "fresh", "drive_state")),
    "/estimate": ("Estimate", ("x_est", "xd_est", "residual", "residual_n", "dk_iterations",
                               "dk_error", "q_used", "x_obs", "d_obs")),
    "/reference": ("Reference", ("traj_t", "x_ref", "xd_ref", "xdd_ref", "traj_rate", "traj_phase",
                                 "x_hold")),
    "/control": ("Control", ("err", "wrench", "preload", "saturated", "scale", "wrench_prev")),
    "/truth": ("Truth", ("x_true",)),
}

# One line of documentation per field, written into the schema text as comments.
_FIELD_DOC = {
    "cycle": "cycle number of the loop",
    "t_ns": "deadline of this cycle on the loop clock (monotonic), ns",
    "wall_ns": "wall clock at wake, ns since the Unix epoch",
    "lateness_ns": "wake time minus deadline, ns",
    "phase_ns": "from wake: SYNC sent, feedback in, estimate, control+safety, RPDO sent, ns",
    "overruns": "cumulative cycles whose work ran past the next deadline",
    "skipped": "cumulative periods skipped after overruns",
    "compute_ns": "tick compute time, ns",
    "command": "operator command applied this cycle (COMMAND_* constants, 0 = none)",
    "fault_flags": "bitmask of supervision inputs (FAULT_FLAG_* constants)",
    "state": "controller state (STATE_* constants)",
    "reason": "safe-stop reason (REASON_* constants, 0 = none)",
    "request": "drive request sent (REQUEST_* constants)",
    "missed": "consecutive cycles with missing feedback",
    "counts": "0x6064 position actual as received, drive user units (encoder counts)",
    "q1M": "measured drive angles, rad",
    "q1M_dot": "drive angular velocities used by the estimator, rad/s",
    "tau_actual": "0x6077 torque actual, joint side, N m",
    "tau_cmd": "commanded joint torques, N m",
    "tau_raw": "0x6071 target torque sent, per mille of rated torque (drive units)",
    "statusword": "0x6041 statusword",
    "controlword": "0x6040 controlword sent",
    "fresh": "1 if the TPDO1 of this SYNC was received",
    "drive_state": "decoded CiA 402 state per drive (DRIVE_STATE_* constants)",
    "x_est": "estimated pose (x m, y m, psi rad)",
    "xd_est": "estimated pose velocity (m/s, m/s, rad/s)",
    "residual": "q1M - q1(x_est), rad",
    "residual_n": "fourth-encoder residual along the null direction of J1^T, encoder counts",
    "dk_iterations": "Newton iterations (0 for the feedback form)",
    "dk_error": "|q1M - q1(x)| feedback error norm, rad",
    "traj_t": "time along the loaded trajectory, s",
    "x_ref": "desired pose (m, m, rad)",
    "xd_ref": "desired velocity (m/s, m/s, rad/s)",
    "xdd_ref": "desired acceleration (m/s^2, m/s^2, rad/s^2)",
    "err": "x_ref - x_est (m, m, rad)",
    "wrench": "commanded wrench (F_x N, F_y N, M_psi N m)",
    "preload": "null-space preload lambda, N m",
    "saturated": "1 if the torque limits were active",
    "scale": "wrench scale applied to fit the torque limits (1 = none)",
    "x_true": "true pose from the in-process emulator (m, m, rad)",
    "traj_rate": "time-scaling rate of the reference (1 = nominal, 0 = stopped)",
    "traj_phase": "TRAJ_PHASE_* constants: 0 none, 1 move-to-start, 2 trajectory",
    "x_hold": "pose held when not moving (m, m, rad)",
    "state_cycles": "cycles spent in the current state",
    "sat_cycles": "consecutive cycles with saturated torques",
    "missed_on_time": "of the consecutive misses, those in cycles the loop woke on time",
    "q_used": "drive angles the estimator used, predicted where a frame was missing (rad)",
    "initialised": "1 once a start-up pose was found since the last reset",
    "resetting": "cycles left of the fault-reset hold",
    "startup_retry": "cycles until the next start-up pose attempt",
    "quick": "1 when the stop in progress is a quick stop",
    "shutdown": "1 once a shutdown was requested",
    "miss_window": "per drive, bit j set: an on-time TPDO1 miss j cycles ago (intermittent loss window)",
    "verdict": "safety check failing this cycle (reason code, 0 = none), also during a stop",
    "x_obs": "velocity observer's pose state (m, m, rad); the estimate itself when none runs",
    "wrench_prev": "wrench commanded the cycle before this one (N, N, N m)",
    "d_obs": "velocity observer's disturbance state: acceleration the model misses (m/s^2, m/s^2, rad/s^2)",
}


def _assign_leftovers() -> dict[str, tuple[str, tuple[str, ...]]]:
    # A record field added later and not yet placed still reaches the log (on /cycle).
    placed = set(KEY_FIELDS)
    for _, fields in _CHANNEL_FIELDS.values():
        placed.update(fields)
    extra = tuple(n for n in RECORD_DTYPE.names or () if n not in placed)
    out = dict(_CHANNEL_FIELDS)
    if extra:
        name, fields = out["/cycle"]
        out["/cycle"] = (name, fields + extra)
    return out


CHANNEL_FIELDS = _assign_leftovers()
PER_CYCLE_TOPICS = tuple(t for t in CHANNEL_FIELDS if t != "/truth")
SNAPSHOT_TOPIC = "/snapshot"
EVENTS_TOPIC = "/events"
TEXT_TOPIC = "/text"
STATS_TOPIC = "/log_stats"


def ros_name(field: str) -> str:
    """ros2msg field names are lower case (q1M -> q1m)."""
    return field.lower()


RECORD_FIELD_OF_ROS = {ros_name(n): n for n in RECORD_DTYPE.names or ()}
if len(RECORD_FIELD_OF_ROS) != len(RECORD_DTYPE.names or ()):
    raise RuntimeError("record field names collide when lower-cased for ros2msg")


def _ros_decl(dtype: np.dtype, name: str) -> str:
    sub = dtype.subdtype
    base, shape = (sub[0], sub[1]) if sub else (dtype, ())
    key = base.str[1:] if base.str[0] in "<>|=" else base.str
    ros = _ROS_TYPE.get(key)
    if ros is None:
        raise TypeError(f"record field {name!r} has type {base} with no ros2msg equivalent")
    if len(shape) > 1:
        raise TypeError(f"record field {name!r}: only 1-D arrays map to ros2msg")
    suffix = f"[{shape[0]}]" if shape else ""
    return f"{ros}{suffix} {ros_name(name)}"


def _enum_names(enum: type[IntEnum] | type[IntFlag]) -> dict[int, str]:
    return {int(m): str(m.name) for m in enum}


_COMMAND = Command
_FLAG = Flag
TRAJ_PHASE_NAMES = {0: "NONE", 1: "MOVE_TO_START", 2: "TRAJECTORY"}

# Enum-valued record fields: field -> (constant prefix, value -> name). The schemas carry them as
# ros2msg constants (`uint8 STATE_IDLE=0`), /status carries the names as strings.
ENUM_FIELDS: dict[str, tuple[str, dict[int, str]]] = {
    "state": ("STATE", _enum_names(State)),
    "reason": ("REASON", _enum_names(Reason)),
    "request": ("REQUEST", _enum_names(DriveRequest)),
    "command": ("COMMAND", _enum_names(_COMMAND)),
    "drive_state": ("DRIVE_STATE", _enum_names(DriveState)),
    "traj_phase": ("TRAJ_PHASE", TRAJ_PHASE_NAMES),
}
FLAG_FIELDS: dict[str, tuple[str, dict[int, str]]] = {
    "fault_flags": ("FAULT_FLAG", _enum_names(_FLAG)),
}


def enum_name(field: str, value: int) -> str:
    """The name of an enum field's value (`state`, 3 -> "MOVING"); unknown values as digits."""
    return ENUM_FIELDS[field][1].get(int(value), str(int(value)))


def flag_names(field: str, value: int) -> list[str]:
    return [n for bit, n in FLAG_FIELDS[field][1].items() if int(value) & bit]


def _constants(field: str) -> list[str]:
    table = ENUM_FIELDS.get(field) or FLAG_FIELDS.get(field)
    if table is None:
        return []
    base = RECORD_DTYPE.fields[field][0]  # type: ignore[index]
    base = base.subdtype[0] if base.subdtype else base
    ros = _ROS_TYPE[base.str.lstrip("<>|=")]
    prefix, names = table
    return [f"{ros} {prefix}_{name}={value}" for value, name in names.items()]


def record_schema_text(fields: tuple[str, ...], title: str) -> str:
    """ros2msg text for a message holding the given record fields (in order), with the named
    values of its enum fields as constants."""
    lines = [f"# {title}"]
    for f in fields:
        doc = _FIELD_DOC.get(f)
        if doc:
            lines.append(f"# {f}: {doc}")
    for f in fields:
        lines.extend(_constants(f))
    for f in fields:
        lines.append(_ros_decl(RECORD_DTYPE.fields[f][0], f))  # type: ignore[index]
    return "\n".join(lines) + "\n"


_DECL = re.compile(r"^\s*([A-Za-z0-9_/]+)(?:\[(\d+)\])?\s+([A-Za-z_][A-Za-z0-9_]*)\s*(?:#.*)?$")
_CONST = re.compile(r"^\s*[A-Za-z0-9_/]+\s+[A-Z][A-Z0-9_]*\s*=\s*\S+\s*$")


def parse_ros2msg(text: str) -> list[tuple[str, str, int]]:
    """Fields of a flat ros2msg definition as (name, ros type, count); count 0 = scalar.

    Only the subset this log writes is accepted: fixed-size arrays of primitives; constants
    (`uint8 STATE_IDLE=0`) take no room in a message and are skipped. Strings, sequences and
    nested types raise ValueError (the caller then skips the channel)."""
    out: list[tuple[str, str, int]] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith("==="):
            break
        if _CONST.match(line):
            continue
        m = _DECL.match(line)
        if not m or "=" in line:
            raise ValueError(f"unsupported ros2msg line: {raw!r}")
        ros, count, name = m.group(1), m.group(2), m.group(3)
        if ros not in _NUMPY_TYPE:
            raise ValueError(f"unsupported ros2msg type {ros!r} in {raw!r}")
        out.append((name, ros, int(count) if count else 0))
    return out


def cdr_dtype(decls: list[tuple[str, str, int]]) -> np.dtype:
    """The fixed CDR layout (including the 4-byte encapsulation header, field `_encap`) of a flat
    message: every primitive aligned to its own size, measured from the end of the header."""
    names = ["_encap"]
    formats: list[object] = [("u1", (4,))]
    offsets = [0]
    pos = 0
    for name, ros, count in decls:
        base = np.dtype(_NUMPY_TYPE[ros])
        align = base.itemsize
        pos = (pos + align - 1) // align * align
        names.append(name)
        formats.append((base, (count,)) if count else base)
        offsets.append(CDR_HEADER_SIZE + pos)
        pos += base.itemsize * max(count, 1)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": CDR_HEADER_SIZE + pos})


@dataclass(frozen=True)
class ChannelDef:
    topic: str
    schema_name: str      # e.g. rtcontrol_msgs/msg/Drives
    schema_text: str
    fields: tuple[str, ...]   # record fields, key fields first
    dtype: np.dtype           # CDR layout incl. header

    def encode(self, recs: np.ndarray) -> np.ndarray:
        """CDR messages for a 1-D array of records, as an array of `dtype` (row i = message i)."""
        out = np.empty(len(recs), dtype=self.dtype)
        out["_encap"] = np.frombuffer(CDR_LE_HEADER, np.uint8)
        for f in self.fields:
            out[ros_name(f)] = recs[f]
        return out


def _make(topic: str, msg: str, fields: tuple[str, ...], title: str) -> ChannelDef:
    text = record_schema_text(fields, title)
    return ChannelDef(topic, f"{PACKAGE}/msg/{msg}", text, fields, cdr_dtype(parse_ros2msg(text)))


CHANNELS: dict[str, ChannelDef] = {
    topic: _make(topic, msg, KEY_FIELDS + fields, f"rtcontrol {topic} channel, one message per cycle"
                 if topic != "/truth" else "rtcontrol /truth: emulator ground truth, cycles with x_true")
    for topic, (msg, fields) in CHANNEL_FIELDS.items()
}

SNAPSHOT = _make(SNAPSHOT_TOPIC, "Record", tuple(RECORD_DTYPE.names or ()),
                 "rtcontrol /snapshot: the full record of the last cycle before this file began")

# foxglove.Log as JSON (the fields of Foxglove's published JSON schema; extra machine-readable
# fields `cycle`, `code`, `node`, `value` are allowed by it and ignored by its Log panel).
FOXGLOVE_LOG_SCHEMA = json.dumps({
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time",
                      "properties": {"sec": {"type": "integer", "minimum": 0},
                                     "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
        "level": {"title": "foxglove.LogLevel", "oneOf": [
            {"title": t, "const": i} for i, t in enumerate(
                ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
        "cycle": {"type": "integer", "description": "rtcontrol: cycle of the event"},
        "code": {"type": "integer", "description": "rtcontrol: EventCode"},
        "node": {"type": "integer", "description": "rtcontrol: drive node, 0 = none"},
        "value": {"type": "integer", "description": "rtcontrol: event value"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}, indent=1)

TEXT_SCHEMA = json.dumps({
    "title": "rtcontrol.Text",
    "description": "A text (e.g. trajectory TOML) taking effect at a cycle",
    "type": "object",
    "properties": {
        "cycle": {"type": "integer", "description": "first cycle run with this text"},
        "t_ns": {"type": "integer"},
        "id": {"type": "integer"},
        "name": {"type": "string"},
        "sha256": {"type": "string"},
        "text": {"type": "string"},
    },
    "required": ["cycle", "id", "name", "sha256", "text"],
}, indent=1)

STATS_SCHEMA = json.dumps({
    "title": "rtcontrol.LogStats",
    "description": "Recorder counters, about once per second",
    "type": "object",
    "properties": {k: {"type": "integer"} for k in (
        "pushed", "dropped", "events_dropped", "written", "disk_dropped", "lag", "file_index")},
}, indent=1)

# Metadata record names.
META_RUN = "rtcontrol"          # version, record layout, emulator flag, file index, ...
META_CONFIG = "config"          # file name -> full text, plus "sha256"

# /status: the enum fields of a cycle by name, for panels that show strings (Foxglove's State
# Transitions, Raw Messages). Written when any of them changes and at the scene rate.
STATUS_TOPIC = "/status"
STATUS_FIELDS = ("state", "reason", "request", "command", "traj_phase", "drive_state", "fault_flags")
STATUS_SCHEMA = json.dumps({
    "title": "rtcontrol.Status",
    "description": "Enum fields of one cycle by name (the numbers are on /cycle, /drives, /reference)",
    "type": "object",
    "properties": {
        "cycle": {"type": "integer"},
        "t_ns": {"type": "integer", "description": "loop clock, ns"},
        "state": {"type": "string", "enum": list(ENUM_FIELDS["state"][1].values())},
        "reason": {"type": "string", "enum": list(ENUM_FIELDS["reason"][1].values())},
        "request": {"type": "string", "enum": list(ENUM_FIELDS["request"][1].values())},
        "command": {"type": "string", "enum": list(ENUM_FIELDS["command"][1].values())},
        "traj_phase": {"type": "string", "enum": list(ENUM_FIELDS["traj_phase"][1].values())},
        "drive_state": {"type": "array", "items": {"type": "string"}, "description": "drives 1..4"},
        "fault_flags": {"type": "array", "items": {"type": "string"}},
    },
    "required": ["cycle", "t_ns", "state", "reason", "request", "command", "traj_phase", "drive_state"],
}, indent=1)


def status_json(rec: np.ndarray | np.void) -> bytes:
    msg: dict[str, Any] = {"cycle": int(rec["cycle"]), "t_ns": int(rec["t_ns"])}
    for f in ("state", "reason", "request", "command", "traj_phase"):
        msg[f] = enum_name(f, int(rec[f]))
    msg["drive_state"] = [enum_name("drive_state", int(v)) for v in np.asarray(rec["drive_state"]).tolist()]
    msg["fault_flags"] = flag_names("fault_flags", int(rec["fault_flags"]))
    return json.dumps(msg, separators=(",", ":")).encode()


# --- metadata: every value a JSON text -------------------------------------------------------

def jsonable(value: Any) -> Any:
    """`value` as plain JSON types: tuples and numpy arrays become lists, numpy scalars numbers,
    non-finite floats strings ("nan", "inf"), anything else unknown its str()."""
    if isinstance(value, (str, bool)) or value is None:
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else repr(v)
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in value]
    return str(value)


def metadata_record(data: Mapping[str, Any]) -> dict[str, str]:
    """An MCAP metadata record (string -> string) whose every value is JSON: strings become JSON
    strings, numbers and booleans JSON literals, structures JSON arrays / objects."""
    return {str(k): json.dumps(jsonable(v), separators=(",", ":")) for k, v in data.items()}


def decode_metadata(raw: Mapping[str, str]) -> dict[str, str]:
    """Read back a version-2 record: JSON strings become their text; other JSON values keep their
    JSON text (so `true`, `0.002`, `[1, 2]` read as before). A value that is not JSON is kept."""
    out: dict[str, str] = {}
    for k, v in raw.items():
        try:
            d = json.loads(v)
        except ValueError:
            out[k] = v
            continue
        out[k] = d if isinstance(d, str) else v
    return out


def log_version(run_record: Mapping[str, str]) -> int:
    """The log version from the raw `rtcontrol` metadata record (1 when absent)."""
    raw = run_record.get("log_version")
    if raw is None:
        return 1
    try:
        return int(json.loads(raw))
    except (ValueError, TypeError):
        return 1
