"""Data for the calibration: encoder samples from control logs, external poses from CSV, and the
calibrated copy of robot.toml (docs/calibration.md)."""

from __future__ import annotations

import csv
import math
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtcontrol.core.calibration import AX, AY, BX, BY, L1, L2, CalibrationError, Samples
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.robot_config import parse_robot


@dataclass
class LogSamples:
    """Samples taken from one log, with where they came from."""

    path: Path
    robot_text: str
    cycles: np.ndarray          # (N,) cycle numbers of the samples
    qm: np.ndarray              # (N, 4) rad
    x_est: np.ndarray           # (N, 3) the controller's estimate (start of the pose fits)
    x_true: np.ndarray          # (N, 3) NaN unless an in-process emulator logged the truth
    available: int              # usable cycles in the log before thinning


def robot_text_of(log: Any) -> str:
    text = log.metadata.get("config", {}).get("robot.toml")
    if not text:
        raise CalibrationError(f"{log.path}: the log holds no robot.toml (metadata 'config')")
    return str(text)


def read_log_samples(path: str | Path, step: float = 5e-4, step_psi: float = 5e-3,
                     keep_cycles: Sequence[int] = ()) -> LogSamples:
    """Usable cycles of a log (feedback from all four drives, finite angles and estimate),
    thinned to one whenever the estimate moved `step` m or `step_psi` rad since the last one
    (repeating a pose at rest adds no information); `keep_cycles` are always kept."""
    from rtcontrol.runtime.replay import LogError, read_log  # noqa: PLC0415

    try:
        log = read_log(path)
    except (LogError, OSError) as exc:
        raise CalibrationError(f"{path}: {exc}") from None
    text = robot_text_of(log)
    r = log.records
    if len(r) == 0:
        raise CalibrationError(f"{path}: no complete cycles")
    ok = (np.all(r["fresh"] != 0, axis=1) & np.all(np.isfinite(r["q1M"]), axis=1)
          & np.all(np.isfinite(r["x_est"]), axis=1))
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        raise CalibrationError(f"{path}: no cycle with feedback from all four drives and a pose estimate")
    want = set(int(c) for c in keep_cycles)
    chosen: list[int] = []
    last = None
    X = r["x_est"]
    for k in idx.tolist():
        if last is None or int(r["cycle"][k]) in want:
            chosen.append(k)
            last = X[k]
            continue
        d = X[k] - last
        if math.hypot(d[0], d[1]) >= step or abs(d[2]) >= step_psi:
            chosen.append(k)
            last = X[k]
    sel = np.array(chosen)
    return LogSamples(Path(path), text, r["cycle"][sel].astype(np.int64), r["q1M"][sel].astype(float),
                      r["x_est"][sel].astype(float), r["x_true"][sel].astype(float), len(idx))


def read_pose_csv(path: str | Path) -> list[tuple[str | None, int, tuple[float, float, float]]]:
    """External pose measurements: a CSV with a header naming `cycle`, `x`, `y`, `psi` (m, m,
    rad) and optionally `log` (the log file's name, needed when several logs are given).
    Returns (log name or None, cycle, pose) per row."""
    p = Path(path)
    try:
        with p.open(newline="") as f:
            rows = list(csv.DictReader(f))
            fields = [h.strip() for h in (rows[0].keys() if rows else [])]
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise CalibrationError(f"{p}: not a CSV file: {exc}") from None
    need = {"cycle", "x", "y", "psi"}
    if not rows or not need <= set(fields):
        raise CalibrationError(f"{p}: expected a header with columns cycle, x, y, psi (and optionally "
                               f"log), got {fields or 'no rows'}")
    out = []
    for n, row in enumerate(rows, start=2):
        row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
        try:
            cycle = int(row["cycle"])
            pose = (float(row["x"]), float(row["y"]), float(row["psi"]))
        except ValueError:
            raise CalibrationError(f"{p}: line {n}: cycle must be an integer and x, y, psi numbers "
                                   f"(m, m, rad)") from None
        if not all(math.isfinite(v) for v in pose):
            raise CalibrationError(f"{p}: line {n}: pose {pose} is not finite")
        if abs(pose[0]) > 10.0 or abs(pose[1]) > 10.0 or abs(pose[2]) > 2 * math.pi:
            raise CalibrationError(f"{p}: line {n}: pose {pose} is implausible (units are m and rad)")
        out.append((row.get("log") or None, cycle, pose))
    return out


def assemble(logs: Sequence[str | Path],
             poses: Sequence[tuple[str | None, int, tuple[float, float, float]]] = (),
             step: float = 5e-4) -> tuple[Samples, list[LogSamples]]:
    """Samples of all logs, with the external poses attached to their cycles."""
    by_log: dict[str, list[tuple[int, tuple[float, float, float]]]] = {}
    names = [Path(p).name for p in logs]
    for name, cycle, pose in poses:
        if name is None:
            if len(logs) != 1:
                raise CalibrationError("the pose CSV needs a 'log' column when several logs are given")
            name = names[0]
        if name not in names:
            raise CalibrationError(f"pose CSV names log {name!r}, not among {names}")
        by_log.setdefault(name, []).append((cycle, pose))
    parts: list[Samples] = []
    sources: list[LogSamples] = []
    for path, name in zip(logs, names, strict=True):
        meas = by_log.get(name, [])
        ls = read_log_samples(path, step, keep_cycles=[c for c, _ in meas])
        if sources and ls.robot_text != sources[0].robot_text:
            raise CalibrationError(f"{path}: recorded with another robot.toml than {sources[0].path}; "
                                   "calibrate logs of one configuration together")
        Xm = np.full((len(ls.cycles), 3), np.nan)
        mask = np.zeros(len(ls.cycles), dtype=bool)
        pos = {int(c): k for k, c in enumerate(ls.cycles)}
        for cycle, pose in meas:
            k = pos.get(cycle)
            if k is None:
                raise CalibrationError(f"pose CSV: cycle {cycle} is not a usable cycle of {path}")
            Xm[k] = pose
            mask[k] = True
        Xm[~mask] = 0.0
        parts.append(Samples(ls.qm, ls.x_est, Xm, mask))
        sources.append(ls)
    if not parts:
        raise CalibrationError("no logs given")
    data = Samples.concat(parts)
    if len(data) < 50:
        raise CalibrationError(f"the logs hold only {len(data)} distinct poses (one per {step * 1e3:g} mm of "
                               "motion): log a run of configs/trajectories/calibration_excitation.toml")
    return data, sources


# -------------------------------------------------------------------------------------------
# Writing robot.toml
# -------------------------------------------------------------------------------------------

def _num(v: float) -> str:
    return f"{v:.9f}".rstrip("0").rstrip(".") if abs(v) >= 1e-6 or v == 0.0 else f"{v:.6e}"


def _pair(p: Sequence[float]) -> str:
    return f"[{_num(p[0])}, {_num(p[1])}]"


def _set_key(text: str, table: str, key: str, value: str, comment: str) -> str:
    """Replace `key = ...` (one line) inside [table], or add it at the end of that table."""
    lines = text.splitlines(keepends=True)
    current = ""
    start = end = None
    for n, line in enumerate(lines):
        m = re.match(r"\s*\[([^\[\]]+)\]\s*(#.*)?$", line)
        if m:
            if current == table and end is None:
                end = n
            current = m.group(1).strip()
            if current == table:
                start = n
            continue
        if current == table and re.match(rf"\s*{re.escape(key)}\s*=", line):
            if not _balanced(line):
                raise CalibrationError(f"robot.toml: {table}.{key} spans several lines; write it on one "
                                       "line to let the calibration edit it")
            lines[n] = f"{key} = {value}    # {comment}\n"
            return "".join(lines)
    if start is None:
        return "".join(lines) + f"\n[{table}]\n{key} = {value}    # {comment}\n"
    at = end if end is not None else len(lines)
    while at > start + 1 and not lines[at - 1].strip():
        at -= 1
    lines.insert(at, f"{key} = {value}    # {comment}\n")
    return "".join(lines)


def _drop_key(text: str, table: str, key: str, note: str) -> str:
    lines = text.splitlines(keepends=True)
    current = ""
    for n, line in enumerate(lines):
        m = re.match(r"\s*\[([^\[\]]+)\]\s*(#.*)?$", line)
        if m:
            current = m.group(1).strip()
            continue
        if current == table and re.match(rf"\s*{re.escape(key)}\s*=", line):
            if not _balanced(line):
                raise CalibrationError(f"robot.toml: {table}.{key} spans several lines")
            lines[n] = f"# {line.rstrip()}    ({note})\n"
    return "".join(lines)


def _balanced(line: str) -> bool:
    code = line.split("#", 1)[0]
    return code.count("[") == code.count("]")


def calibrated_robot_toml(text: str, params: RobotParams, zero_counts: Sequence[int], note: str) -> str:
    """robot.toml `text` with the geometry of `params` and the encoder zeros written in; the
    comments and every other value stay as they were. The result is parsed back and checked."""
    tag = f"calibrated: {note}"
    axes = "[" + ", ".join(_pair(a) for a in params.drive_axes) + "]"
    out = _set_key(text, "geometry", "drive_axes", axes, tag)
    out = _set_key(out, "geometry", "proximal_length", "[" + ", ".join(_num(v) for v in params.l1) + "]", tag)
    out = _set_key(out, "geometry", "distal_length", "[" + ", ".join(_num(v) for v in params.l2) + "]", tag)
    out = _drop_key(out, "geometry", "platform_radius", "replaced by attachment_points")
    out = _drop_key(out, "geometry", "attachment_angles_deg", "replaced by attachment_points")
    out = _set_key(out, "geometry", "attachment_points",
                   "[" + ", ".join(_pair(b) for b in params.attachments) + "]", tag)
    zeros = "[" + ", ".join(str(int(z)) for z in zero_counts) + "]"
    out = _set_key(out, "encoder", "zero_counts", zeros, tag)
    check = parse_robot(tomllib.loads(out), "calibrated robot.toml")
    for a, b in ((check.drive_axes, params.drive_axes), (check.attachments, params.attachments)):
        if not np.allclose(np.array(a), np.array(b), atol=1e-9, rtol=0.0):
            raise CalibrationError("calibrated robot.toml does not read back as written")
    if not (np.allclose(check.l1, params.l1, atol=1e-9, rtol=0.0)
            and np.allclose(check.l2, params.l2, atol=1e-9, rtol=0.0)
            and list(check.drive.zero_counts) == [int(z) for z in zero_counts]):
        raise CalibrationError("calibrated robot.toml does not read back as written")
    return out


def geometry_of(params: RobotParams, p: np.ndarray) -> dict[str, Any]:
    """The geometry keys of p (for reports)."""
    P = np.asarray(p).reshape(4, 7)
    return {"drive_axes": [[P[i, AX], P[i, AY]] for i in range(4)], "proximal_length": list(P[:, L1]),
            "distal_length": list(P[:, L2]), "attachment_points": [[P[i, BX], P[i, BY]] for i in range(4)]}
