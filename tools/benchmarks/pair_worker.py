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


def _tick_for_cycles(log):  # type: ignore[no-untyped-def]
    """(tick to step record i with) for every record, as `replay --rerun` does it: the tick
    rebuilt from the metadata, and again with each text (the trajectory loaded) at its cycle."""
    from rtcontrol.runtime.tick import Tick

    changes: dict[int, list[dict]] = {}
    for t in log.texts:
        changes.setdefault(int(t["cycle"]), []).append(t)
    metadata = {k: dict(v) for k, v in log.metadata.items()}
    tick = Tick.from_metadata(metadata)
    r = log.records
    for i in range(len(r)):
        c = int(r["cycle"][i])
        for t in changes.get(c, ()):
            metadata[str(t["name"])] = {"text": str(t["text"]), "sha256": str(t.get("sha256", "")),
                                        "cycle": str(c), "id": str(t.get("id", ""))}
            tick = Tick.from_metadata(metadata)
            if i:
                tick.restore(r[i - 1])
        yield tick


def _check_outputs(log, outputs: np.ndarray) -> None:  # type: ignore[no-untyped-def]
    """The measured steps must be the logged run's (else the timing is of another path)."""
    from rtcontrol.runtime.record import OUTPUT_FIELDS

    r = log.records
    bad = [f for f in OUTPUT_FIELDS if f in (r.dtype.names or ()) and r[f].tobytes() != outputs[f].tobytes()]
    assert not bad, f"the benchmark's steps differ from the logged run in {bad}"


def tick_times(log_path: str, reps: int) -> list[int]:
    """Tick.step on every logged cycle's inputs, the tick rebuilt from the log as the re-run does
    (also at the cycle the trajectory was loaded); outputs checked against the log."""
    out: list[int] = []
    restep_timed(log_path, reps, lambda tick, t0, t1: out.append(t1 - t0))
    return out


def restep_timed(log_path: str, reps: int, took, prepare=None) -> None:  # type: ignore[no-untyped-def]
    """Step every logged cycle's inputs through the tick rebuilt from the log, `reps` times, and
    call took(tick, t0, t1) with the clock read just around each step (prepare(tick) before it);
    every pass's outputs are checked against the log."""
    from rtcontrol.runtime.record import RECORD_SIZE, pack_io, record_to_io
    from rtcontrol.runtime.replay import read_log
    from rtcontrol.runtime.tick import Command, State

    log = read_log(Path(log_path))
    r = log.records
    for _ in range(reps):
        ios = [record_to_io(r[i, ...]) for i in range(len(r))]
        ticks = _tick_for_cycles(log)
        outputs = r.copy()
        dest = memoryview(outputs.view(np.uint8).reshape(-1))
        gc.collect()
        gc.freeze()
        for i, io in enumerate(ios):
            tick = next(ticks)
            if prepare is not None:
                prepare(tick)
            if io.command == Command.LOAD:
                io.payload = tick.rerun_trajectory
            elif io.command == Command.START and tick.s.loaded is not None and tick.s.state == State.HOLDING:
                io.payload = tick.plan_move(tick.s.x_hold, tick.s.loaded.start)
            t0 = PERF()
            tick.step(io)
            t1 = PERF()
            took(tick, t0, t1)
            pack_io(dest, i * RECORD_SIZE, io)
        gc.unfreeze()
        _check_outputs(log, outputs)


def _bench_module(name: str):  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location(name, ROOT / f"tools/benchmarks/{name}.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def emulator_direct(quick: bool) -> list[int]:
    """The emulator's work per period (timers, SYNC, four RPDO1) driven from this thread."""
    return _bench_module("bench_emulator").sync_direct(1000 if quick else 3000)


def emulator_direct_cpu(quick: bool) -> tuple[list[int], list[int]]:
    """A second run of the period: its thread CPU time (without the time the thread was
    preempted), and one mechanism step on the same input timed between the periods (a fixed
    input repeated: the machine's own p99 / median at that moment)."""
    cpu: list[int] = []
    fixed: list[int] = []
    _bench_module("bench_emulator").sync_direct(1000 if quick else 3000, cpu=cpu, fixed=fixed)
    return cpu, fixed


def push_times(quick: bool) -> dict[str, list[int]]:
    """The loop's log push at 500 Hz, paced (bench_log.paced_run): the loop's path (TickIO packed
    into the ring slot by the build's packer), the same with one struct call (pack_io), the former
    one (pack into its own buffer + record copy), and the floor: an empty call timed the same way
    in the same paced cycles."""
    with tempfile.TemporaryDirectory() as d:
        return _bench_module("bench_log").paced_run(Path(d), 4.0 if quick else 20.0)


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


def transport_standin(quick: bool) -> list[int]:
    return _bench_module("bench_transport").bench_transport_standin(2000 if quick else 10000)["total"]


def rerun_and_summary(log_path: str, reps: int) -> tuple[float, float, float]:
    """x real time of `replay --rerun` and of the summary (read + summarize) of one log, the best
    of `reps` runs each (throughput: the run least disturbed by the neighbours), and of the re-run
    without its one-off work (the tick rebuilt and the trajectory planned at LOAD and START)."""
    from rtcontrol.runtime import replay
    from rtcontrol.runtime.tick import Tick

    t_sum = t_rerun = t_steady = float("inf")
    span = 0.0
    for _ in range(reps):
        t0 = time.perf_counter()
        log = replay.read_log(Path(log_path))
        replay.summarize(log)
        t_sum = min(t_sum, time.perf_counter() - t0)
        t0 = time.perf_counter()
        rep = replay.rerun(log, Tick.from_metadata)
        t_rerun = min(t_rerun, time.perf_counter() - t0)
        assert rep.identical, replay.format_rerun(rep)
        span = len(log.records) * float(Tick.from_metadata(log.metadata).Ts)
        t_steady = min(t_steady, _steady_rerun_s(log))
    return span / t_rerun, span / t_sum, span / t_steady


def _steady_rerun_s(log) -> float:  # type: ignore[no-untyped-def]
    """The re-run's per-cycle work alone: every cycle's step as rerun() makes it (rerun_at in
    place, or rerun_step on 0-d record views and the packing of its result), summed over the
    cycles that neither rebuild the tick nor plan a move (LOAD, START)."""
    from rtcontrol.runtime.record import RECORD_SIZE, pack_io
    from rtcontrol.runtime.tick import Command

    r = log.records
    outputs = r.copy()
    dest = memoryview(outputs.view(np.uint8).reshape(-1))
    ticks = _tick_for_cycles(log)
    total = 0
    perf = PERF
    for i in range(len(r)):
        tick = next(ticks)
        at = getattr(tick, "rerun_at", None)   # in place, as rerun() does where the tick has it
        t0 = perf()
        if at is not None:
            at(dest, i * RECORD_SIZE)
        else:
            pack_io(dest, i * RECORD_SIZE, tick.rerun_step(r[i, ...], outputs[i, ...]))
        dt = perf() - t0
        if int(r["command"][i]) not in (Command.LOAD, Command.START):
            total += dt
    _check_outputs(log, outputs)
    return total * 1e-9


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
    cpu, fixed = emulator_direct_cpu(a.quick)
    res["  thread CPU time of the period (us)"] = _p(cpu)
    res["  a fixed mechanism step between (us)"] = _p(fixed)
    res["emulator SYNC, own thread (us)"] = _p(emulator_sync(a.quick))
    res["transport per cycle (us)"] = _p(transport(a.quick))
    res["transport, socket stand-in (us)"] = _p(transport_standin(a.quick))
    push = push_times(a.quick)
    res["log push, loop: push_io (us)"] = _p(push["push_io"])
    res["  empty call, same cycles (us)"] = _p(push["base_push_io"])
    res["log push_io, one struct call (us)"] = _p(push["push_io_struct"])
    res["  empty call, same cycles (us)  "] = _p(push["base_push_io_struct"])
    res["log push, former: pack + copy (us)"] = _p(push["pack_push"])
    res["  empty call, same cycles (us) "] = _p(push["base_pack_push"])
    rr, sm, steady = rerun_and_summary(logs["p"], reps)
    res["re-run, x real time"] = [rr, rr]
    res["re-run w/o LOAD+START, x real time"] = [steady, steady]
    res["summary, x real time"] = [sm, sm]
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
