"""One side of tools/bench pairs: measures in this process (compiled or pure, as imported) and
prints one JSON line {quantity: [p50, p99]}. Run by bench_pairs.py, not on its own."""

from __future__ import annotations

import argparse
import gc
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
PERF = time.perf_counter_ns


def _p(values: list[int] | np.ndarray) -> list[float]:
    a = np.asarray(values, dtype=float) / 1e3
    return [float(np.median(a)), float(np.percentile(a, 99))]


def tick_times(log_path: str, reps: int) -> list[int]:
    """Tick.step on every logged cycle's inputs (the tick rebuilt from the log, as the re-run does)."""
    from rtcontrol.runtime.record import record_to_io
    from rtcontrol.runtime.replay import read_log
    from rtcontrol.runtime.tick import Command, State, Tick

    log = read_log(Path(log_path))
    out: list[int] = []
    for _ in range(reps):
        tick = Tick.from_metadata(log.metadata)
        ios = [record_to_io(r) for r in log.records]
        gc.collect()
        gc.freeze()
        for io in ios:
            if io.command == Command.LOAD:
                io.payload = tick.rerun_trajectory
            elif io.command == Command.START and tick.loaded is not None and tick.state == State.HOLDING:
                io.payload = tick.plan_move(tick.x_hold, tick.loaded.start)
            t0 = PERF()
            tick.step(io)
            out.append(PERF() - t0)
        gc.unfreeze()
    return out


def _bench_module(name: str):  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location(name, ROOT / f"tools/benchmarks/{name}.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def emulator_direct(quick: bool) -> list[int]:
    """The emulator's work per period (timers, SYNC, four RPDO1) driven from this thread."""
    return _bench_module("bench_emulator").sync_direct(1000 if quick else 3000)


def push_times(quick: bool) -> tuple[list[int], list[int]]:
    """The loop's log push at 500 Hz, paced: record copy, and TickIO pack (bench_log)."""
    with tempfile.TemporaryDirectory() as d:
        r = _bench_module("bench_log").paced_run(Path(d), 4.0 if quick else 20.0)
    return r["push"], r["push_io"]


def emulator_sync(quick: bool) -> list[int]:
    """The in-process emulator's SYNC processing (physics + four drives) during a scripted run,
    in its own thread (includes waiting for the interpreter lock held by the loop's thread)."""
    from rtcontrol import scripted_run

    probe: dict[str, list[int]] = {}

    def attach(system):  # type: ignore[no-untyped-def]
        probe["sync"] = system.emulator.sync_cost_ns = []

    with tempfile.TemporaryDirectory() as d:
        scripted_run.run(Path(d), controller="p", on_start=attach)
    return probe["sync"][20:]


def transport(quick: bool) -> list[int]:
    return _bench_module("bench_transport").bench_transport(2000 if quick else 10000, True)["total"]


def rerun_and_summary(log_path: str) -> tuple[float, float]:
    """x real time of `replay --rerun` and of the summary (read + summarize) of one log."""
    from rtcontrol.runtime import replay
    from rtcontrol.runtime.tick import Tick

    t0 = time.perf_counter()
    log = replay.read_log(Path(log_path))
    replay.summarize(log)
    t_sum = time.perf_counter() - t0
    t0 = time.perf_counter()
    rep = replay.rerun(log, Tick.from_metadata)
    t_rerun = time.perf_counter() - t0
    assert rep.identical, replay.format_rerun(rep)
    span = len(log.records) * float(Tick.from_metadata(log.metadata).Ts)
    return span / t_rerun, span / t_sum


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", required=True, help="JSON {controller: log path}")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    logs = json.loads(a.logs)
    reps = 1 if a.quick else 3
    res: dict[str, list[float]] = {}
    names = {"p": "tick P", "pd_ff": "tick PD+FF", "predictive": "tick predictive"}
    for ctl, path in logs.items():
        res[names[ctl] + " (us)"] = _p(tick_times(path, reps))
    res["emulator period, direct (us)"] = _p(emulator_direct(a.quick))
    res["emulator SYNC, own thread (us)"] = _p(emulator_sync(a.quick))
    res["transport per cycle (us)"] = _p(transport(a.quick))
    push, push_io = push_times(a.quick)
    res["log push, record (us)"] = _p(push)
    res["log push_io, TickIO (us)"] = _p(push_io)
    rr, sm = rerun_and_summary(logs["p"])
    res["re-run, x real time"] = [rr, rr]
    res["summary, x real time"] = [sm, sm]
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
