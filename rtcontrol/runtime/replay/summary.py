"""The numbers of a run, kept incrementally batch by batch: counts, RMS, max, percentiles.

Memory does not grow with the log: sums, extremes and counts are scalars; percentiles of the
lateness and compute times come from `QuantileSketch` (exact below 1.05 ms, within a relative
7.6e-6 above); the lists (safe stops, notable events) keep their first `MAX_LISTED` entries and
count the rest. Sums of squares are exact sums of per-batch numpy sums (`_ExactSum`), so an RMS
can differ from a whole-array numpy mean in the last bit only.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from rtcontrol.runtime import log_schema as ls
from rtcontrol.runtime.events import REASON_TEXT, Reason, State
from rtcontrol.runtime.replay.reader import Batch, LogData, LogSource
from rtcontrol.runtime.replay.sketch import QuantileSketch

MAX_LISTED = 1000        # safe stops / shutdowns listed; the rest are counted
MAX_NOTABLE = 20         # warning and error events listed


class _ExactSum:
    """Shewchuk's exact float summation (as math.fsum), fed one value at a time."""

    def __init__(self) -> None:
        self.partials: list[float] = []
        self.special = 0.0          # inf and NaN terms, kept apart so they propagate as in a sum

    def add(self, x: float) -> None:
        if not math.isfinite(x):
            self.special += x
            return
        i = 0
        for y in self.partials:
            if abs(x) < abs(y):
                x, y = y, x
            hi = x + y
            lo = y - (hi - x)
            if lo:
                self.partials[i] = lo
                i += 1
            x = hi
        self.partials[i:] = [x]

    @property
    def value(self) -> float:
        return math.fsum(self.partials) + self.special


class _ErrStats:
    """RMS and max |.| of a (N, 3) pose error; x, y in mm, psi in mrad (NaN ignored)."""

    def __init__(self) -> None:
        self.rows = 0
        self.sq = [_ExactSum() for _ in range(3)]
        self.count = np.zeros(3, np.int64)
        self.max = np.full(3, -np.inf)

    def add(self, e: np.ndarray) -> None:
        if len(e) == 0:
            return
        self.rows += len(e)
        s = e * 1000.0
        fin = ~np.isnan(s)
        self.count += fin.sum(axis=0)
        sq = np.where(fin, s ** 2, 0.0).sum(axis=0)
        for k in range(3):
            self.sq[k].add(float(sq[k]))
        a = np.where(fin, np.abs(s), -np.inf).max(axis=0)
        self.max = np.maximum(self.max, a)

    def result(self) -> dict[str, float]:
        if self.rows == 0:
            return {}
        rms = [math.sqrt(self.sq[k].value / self.count[k]) if self.count[k] else math.nan for k in range(3)]
        mx = [float(m) if self.count[k] else math.nan for k, m in enumerate(self.max.tolist())]
        return {"rms_x_mm": rms[0], "rms_y_mm": rms[1], "rms_psi_mrad": rms[2],
                "max_x_mm": mx[0], "max_y_mm": mx[1], "max_psi_mrad": mx[2]}


def _state_name(v: int) -> str:
    try:
        return State(v).name
    except ValueError:
        return str(v)


def _reason_text(v: int) -> str:
    try:
        return REASON_TEXT[Reason(v)]
    except (ValueError, KeyError):
        return f"reason {v}"


def logged_period(metadata: dict[str, dict[str, str]]) -> float | None:
    try:
        return float(metadata.get(ls.META_RUN, {})["period_s"])
    except (KeyError, ValueError):
        return None


class PeriodEstimate:
    """The period from the metadata, else the median spacing of the cycles' deadlines."""

    def __init__(self) -> None:
        self.spacing = QuantileSketch()
        self.last_t: int | None = None

    def add(self, t_ns: np.ndarray) -> None:
        if len(t_ns) == 0:
            return
        t = t_ns.astype(np.int64)
        if self.last_t is not None:
            self.spacing.add(np.array([int(t[0]) - self.last_t]))
        self.spacing.add(np.diff(t))
        self.last_t = int(t[-1])

    def period(self, metadata: dict[str, dict[str, str]]) -> float:
        p = logged_period(metadata)
        if p is not None:
            return p
        return self.spacing.percentiles([50])[0] / 1e9 if self.spacing.n else 0.0


def period_of(log: LogData) -> float:
    p = logged_period(log.metadata)
    if p is not None:
        return p
    t = log.records["t_ns"]
    return float(np.median(np.diff(t))) / 1e9 if len(t) > 1 else 0.0


class _Tracking:
    """Pose errors over one selection of cycles (MOVING cycles, or all with a finite reference)."""

    def __init__(self) -> None:
        self.any = False
        self.ref_est = _ErrStats()
        self.ref_true = _ErrStats()

    def add(self, r: np.ndarray, sel: np.ndarray, truth: np.ndarray) -> None:
        self.any = self.any or bool(sel.any())
        self.ref_est.add((r["x_ref"] - r["x_est"])[sel])
        tsel = sel & truth
        self.ref_true.add((r["x_ref"] - r["x_true"])[tsel])


class Summary:
    """Feed every batch of a source to `add`, then `result(source)` gives what `summarize` gives."""

    def __init__(self) -> None:
        self.n = 0
        self.first: np.ndarray | None = None
        self.last: np.ndarray | None = None
        self.prev_reason: int | None = None
        self.gaps = 0
        self.missing = 0
        self.period = PeriodEstimate()
        self.lateness = QuantileSketch()
        self.compute = QuantileSketch()
        self.feedback_missing = 0
        self.max_missed = 0
        self.states = np.zeros(256, np.int64)
        self.moving = _Tracking()
        self.finite = _Tracking()
        self.est_true = _ErrStats()
        self.has_truth = False
        self.res_sq = _ExactSum()
        self.res_n = 0
        self.res_max = -math.inf
        self.dk_max = -math.inf
        self.iters_max: int | None = None
        self.saturated = 0
        self.min_scale = math.inf
        self.stops: list[tuple[int, int, int]] = []       # (cycle, t_ns, reason)
        self.shutdowns: list[tuple[int, int, int]] = []
        self.stops_more = 0
        self.shutdowns_more = 0
        self.events = 0
        self.warnings = 0
        self.errors = 0
        self.notable: list[str] = []
        self.last_stats: dict[str, Any] | None = None

    def add(self, b: Batch, snapshot: np.ndarray | None = None) -> None:
        for e in b.events:
            level = int(e.get("level", 0))
            self.events += 1
            self.warnings += level == 3
            self.errors += level >= 4
            if level >= 3 and len(self.notable) < MAX_NOTABLE:
                self.notable.append(f"cycle {e.get('cycle', '?')}: {e.get('message', '')}")
        if b.log_stats:
            self.last_stats = b.log_stats[-1]
        r = b.records
        if len(r) == 0:
            return
        if self.first is None:
            self.first = r[0].copy()
            self.prev_reason = int(snapshot["reason"]) if snapshot is not None else 0
        cyc = r["cycle"].astype(np.int64)
        if self.last is not None:
            cyc_prev = np.concatenate([[int(self.last["cycle"])], cyc])
        else:
            cyc_prev = cyc
        dc = np.diff(cyc_prev)
        self.gaps += int((dc > 1).sum())
        self.missing += int((dc[dc > 1] - 1).sum())
        self.period.add(r["t_ns"])
        self.n += len(r)
        self.last = r[-1].copy()
        self.lateness.add(r["lateness_ns"])
        self.compute.add(r["compute_ns"])
        self.feedback_missing += int((r["fresh"] == 0).any(axis=1).sum())
        self.max_missed = max(self.max_missed, int(r["missed"].max()))
        self.states += np.bincount(r["state"], minlength=256)[:256]
        moving = r["state"] == int(State.MOVING)
        self.moving.add(r, moving, b.truth)
        self.finite.add(r, np.isfinite(r["x_ref"]).all(axis=1), b.truth)
        if b.truth.any():
            self.has_truth = True
            self.est_true.add((r["x_est"] - r["x_true"])[b.truth])
        rn = r["residual_n"]
        fin = np.isfinite(rn)
        if fin.any():
            self.res_sq.add(float(np.sum(rn[fin] ** 2)))
            self.res_n += int(fin.sum())
            self.res_max = max(self.res_max, float(np.abs(rn[fin]).max()))
        dk = r["dk_error"]
        if np.isfinite(dk).any():
            self.dk_max = max(self.dk_max, float(np.nanmax(dk)))
        it = int(r["dk_iterations"].max())
        self.iters_max = it if self.iters_max is None else max(self.iters_max, it)
        self.saturated += int((r["saturated"] != 0).sum())
        if np.isfinite(r["scale"]).any():
            self.min_scale = min(self.min_scale, float(np.nanmin(r["scale"])))
        reason = r["reason"].astype(np.int64)
        prev = np.concatenate([[self.prev_reason], reason[:-1]])
        self.prev_reason = int(reason[-1])
        for i in np.nonzero((reason != 0) & (reason != prev))[0].tolist():
            entry = (int(r["cycle"][i]), int(r["t_ns"][i]), int(reason[i]))
            if reason[i] == Reason.SIGNAL:
                if len(self.shutdowns) < MAX_LISTED:
                    self.shutdowns.append(entry)
                else:
                    self.shutdowns_more += 1
            elif len(self.stops) < MAX_LISTED:
                self.stops.append(entry)
            else:
                self.stops_more += 1

    def result(self, src: LogSource) -> dict[str, Any]:
        out: dict[str, Any] = {"file": str(src.path), "complete": src.complete, "chunks": src.chunks,
                               "cycles": self.n, "problems": list(src.problems)}
        run = src.metadata.get(ls.META_RUN, {})
        out["version"] = run.get("version", "?")
        out["emulator_in_process"] = run.get("emulator_in_process", "?")
        out["config_sha256"] = src.metadata.get(ls.META_CONFIG, {}).get("sha256", "")
        if self.n == 0 or self.first is None or self.last is None:
            return out
        t0 = int(self.first["t_ns"])
        period = self.period.period(src.metadata)
        out["period_s"] = period
        out["first_cycle"] = int(self.first["cycle"])
        out["last_cycle"] = int(self.last["cycle"])
        out["duration_s"] = (int(self.last["t_ns"]) - t0) / 1e9 + period
        out["cycle_gaps"] = self.gaps
        out["cycles_missing"] = self.missing
        lq = self.lateness.percentiles([50, 90, 99, 99.9], scale=1e3)
        out["lateness_us"] = {k: v for k, v in zip(("p50", "p90", "p99", "p99.9"), lq, strict=True)}
        out["lateness_us"]["max"] = float(self.lateness.max or 0) / 1e3
        cq = self.compute.percentiles([50, 99], scale=1e3)
        out["compute_us"] = {"p50": cq[0], "p99": cq[1], "max": float(self.compute.max or 0) / 1e3}
        snap = src.snapshot
        base_over = int(snap["overruns"]) if snap is not None else 0
        base_skip = int(snap["skipped"]) if snap is not None else 0
        out["overruns"] = int(self.last["overruns"]) - base_over
        out["skipped_periods"] = int(self.last["skipped"]) - base_skip
        out["cycles_feedback_missing"] = self.feedback_missing
        out["max_consecutive_missed"] = self.max_missed
        out["time_in_state_s"] = {_state_name(s): float(self.states[s]) * period
                                  for s in np.flatnonzero(self.states).tolist()}
        track = self.moving if self.moving.any else self.finite
        out["tracking_over"] = "MOVING cycles" if self.moving.any else "all cycles"
        out["err_ref_est"] = track.ref_est.result()
        if self.has_truth:
            out["err_ref_true"] = track.ref_true.result()
            out["err_est_true"] = self.est_true.result()
        nan = float("nan")
        out["dk"] = {
            "residual_n_rms_counts": math.sqrt(self.res_sq.value / self.res_n) if self.res_n else nan,
            "residual_n_max_counts": self.res_max if self.res_n else nan,
            "dk_error_max_rad": self.dk_max if self.dk_max > -math.inf else nan,
            "iterations_max": int(self.iters_max or 0),
        }
        out["saturated_cycles"] = self.saturated
        out["min_scale"] = self.min_scale if self.min_scale < math.inf else nan

        def stop(x: tuple[int, int, int]) -> dict[str, Any]:
            return {"cycle": x[0], "t_s": (x[1] - t0) / 1e9, "reason": _reason_text(x[2])}

        # an ordered shutdown (signal, service stop, end of a demo) is not a fault: listed apart
        out["safe_stops"] = [stop(x) for x in self.stops]
        out["shutdown"] = [stop(x) for x in self.shutdowns]
        if self.stops_more:
            out["safe_stops_more"] = self.stops_more
        if self.shutdowns_more:
            out["shutdown_more"] = self.shutdowns_more
        out["events"] = {"total": self.events, "warnings": self.warnings, "errors": self.errors}
        out["notable_events"] = list(self.notable)
        if self.last_stats is not None:
            out["recorder"] = {k: int(self.last_stats.get(k, 0)) for k in ("pushed", "dropped",
                                                                           "events_dropped", "disk_dropped")}
        out["texts"] = [f"{t.get('name')} #{t.get('id')} from cycle {t.get('cycle')}" for t in src.texts]
        return out


def summarize(log: LogSource) -> dict[str, Any]:
    """Numbers of a run, as a flat-ish dict (the table printed by `format_summary`). A stream is
    read through once."""
    s = Summary()
    for b in log.batches():
        s.add(b, log.snapshot)
    return s.result(log)


def format_summary(s: dict[str, Any]) -> str:
    rows: list[tuple[str, str]] = []

    def add(k: str, v: Any) -> None:
        text = v if isinstance(v, str) else json.dumps(v) if isinstance(v, (list, dict)) else str(v)
        rows.append((k, text))

    add("file", s["file"])
    add("closed cleanly", "yes" if s["complete"] else "no (read up to the last complete chunk)")
    add("chunks read", s["chunks"])
    add("software version", s.get("version", "?"))
    add("emulator in process", s.get("emulator_in_process", "?"))
    if s.get("config_sha256"):
        add("config sha256", s["config_sha256"][:16] + "...")
    add("cycles", s["cycles"])
    if s["cycles"]:
        add("cycle range", f"{s['first_cycle']} .. {s['last_cycle']}")
        add("duration", f"{s['duration_s']:.3f} s (period {s['period_s'] * 1e3:.3f} ms)")
        if s["cycle_gaps"]:
            add("cycle gaps", f"{s['cycle_gaps']} ({s['cycles_missing']} cycles not in the log)")
        lt = s["lateness_us"]
        add("wake lateness", "  ".join(f"{k} {v:.1f}" for k, v in lt.items()) + "  us")
        cu = s["compute_us"]
        add("tick compute", "  ".join(f"{k} {v:.1f}" for k, v in cu.items()) + "  us")
        add("overruns / skipped", f"{s['overruns']} / {s['skipped_periods']}")
        add("cycles with missing feedback", f"{s['cycles_feedback_missing']} (max consecutive "
                                            f"{s['max_consecutive_missed']})")
        add("time in state", "  ".join(f"{k} {v:.2f} s" for k, v in s["time_in_state_s"].items()))
        for key, label in (("err_ref_est", "x_ref - x_est"), ("err_ref_true", "x_ref - x_true"),
                           ("err_est_true", "x_est - x_true")):
            e = s.get(key)
            if e:
                add(f"{label} RMS", f"x {e['rms_x_mm']:.4f} mm  y {e['rms_y_mm']:.4f} mm  "
                                    f"psi {e['rms_psi_mrad']:.4f} mrad")
                add(f"{label} max", f"x {e['max_x_mm']:.4f} mm  y {e['max_y_mm']:.4f} mm  "
                                    f"psi {e['max_psi_mrad']:.4f} mrad")
        if "err_ref_true" not in s:
            add("ground truth", "none (real robot or not recorded)")
        add("tracking errors over", s["tracking_over"])
        dk = s["dk"]
        add("DK 4th-encoder residual", f"RMS {dk['residual_n_rms_counts']:.3f}  max "
                                       f"{dk['residual_n_max_counts']:.3f} counts")
        add("DK feedback error max", f"{dk['dk_error_max_rad']:.3e} rad (Newton iterations max "
                                     f"{dk['iterations_max']})")
        add("torque saturation", f"{s['saturated_cycles']} cycles (min scale {s['min_scale']:.3f})")
        stops = s["safe_stops"]
        more = f"; ... and {s['safe_stops_more']} more" if s.get("safe_stops_more") else ""
        add("safe stops (faults)", "none" if not stops else "; ".join(
            f"cycle {x['cycle']} (t={x['t_s']:.3f} s): {x['reason']}" for x in stops) + more)
        for x in s.get("shutdown", []):
            add("shutdown requested", f"cycle {x['cycle']} (t={x['t_s']:.3f} s)")
        if s.get("shutdown_more"):
            add("shutdown requested", f"... and {s['shutdown_more']} more")
        ev = s["events"]
        add("events", f"{ev['total']} ({ev['warnings']} warnings, {ev['errors']} errors)")
        for line in s["notable_events"]:
            add("  event", line)
        if "recorder" in s:
            rc = s["recorder"]
            add("recorder drops", f"ring {rc['dropped']}  events {rc['events_dropped']}  "
                                  f"disk {rc['disk_dropped']} (of {rc['pushed']} pushed)")
        for t in s["texts"]:
            add("text", t)
    for p in s["problems"]:
        add("note", p)
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
