"""The tick's stages, timed one by one (`Tick.stage_clock`), on a logged run's inputs.

    python tools/benchmarks/bench_tick_stages.py LOG.mcap [--reps N] [--json]

Steps every logged cycle's inputs through the tick rebuilt from the log (as `replay --rerun`
does), with the stage clock set, and prints per stage the median / p99 in us over the cycles,
and the whole step. The outputs are checked against the log (the timing is of the logged path).
Run it in the build to measure (RTCONTROL_PURE=1 for the pure modules; PYTHONPATH=DIR for a
copy built with tools/build-compiled --out DIR). tools/bench stages runs both side by side.
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools" / "benchmarks"))

from pair_worker import _check_outputs, _tick_for_cycles  # noqa: E402

PERF = time.perf_counter_ns
STAGES = ("feedback", "estimate", "supervision", "command", "verdicts", "reference", "control",
          "limits", "output")


def stage_times(log_path: str, reps: int) -> dict[str, list[int]]:
    """Per stage (and 'step', the whole call) the time of every cycle, over `reps` passes."""
    from rtcontrol.runtime.record import RECORD_SIZE, pack_io, record_to_io
    from rtcontrol.runtime.replay import read_log
    from rtcontrol.runtime.tick import Command, State

    log = read_log(Path(log_path))
    r = log.records
    out: dict[str, list[int]] = {k: [] for k in (*STAGES, "step")}
    for _ in range(reps):
        ios = [record_to_io(r[i, ...]) for i in range(len(r))]
        ticks = _tick_for_cycles(log)
        outputs = r.copy()
        dest = memoryview(outputs.view(np.uint8).reshape(-1))
        gc.collect()
        gc.freeze()
        for i, io in enumerate(ios):
            tick = next(ticks)
            tick.stage_clock = PERF
            if io.command == Command.LOAD:
                io.payload = tick.rerun_trajectory
            elif io.command == Command.START and tick.s.loaded is not None and tick.s.state == State.HOLDING:
                io.payload = tick.plan_move(tick.s.x_hold, tick.s.loaded.start)
            t0 = PERF()
            tick.step(io)
            t1 = PERF()
            ends = tick.stage_end_ns
            prev = t0
            for k, name in enumerate(STAGES):
                out[name].append(ends[k] - prev)
                prev = ends[k]
            out["step"].append(t1 - t0)
            pack_io(dest, i * RECORD_SIZE, io)
        gc.unfreeze()
        _check_outputs(log, outputs)
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="one JSON line {stage: [p50, p99]}")
    a = ap.parse_args(argv)
    from rtcontrol.compiled import summary

    t = stage_times(a.log, a.reps)
    res = {k: [float(np.median(v)) / 1e3, float(np.percentile(v, 99)) / 1e3] for k, v in t.items()}
    if a.json:
        print(json.dumps({"build": summary(), **res}))
        return 0
    print(summary())
    for k, (p50, p99) in res.items():
        print(f"{k:12s} p50 {p50:8.2f}  p99 {p99:8.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
