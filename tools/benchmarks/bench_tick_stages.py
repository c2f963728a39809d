"""The tick's stages, timed one by one (`Tick.stage_clock`), compiled and pure in one run.

    tools/bench tick_stages                  # a scripted P run, then both builds on its records
    tools/bench tick_stages --reps=3         # passes over the records (default 2)
    tools/bench tick_stages --builds=A=DIR,B=DIR --rounds=5   # two compiled builds, paired
    python tools/benchmarks/bench_tick_stages.py --log=LOG.mcap --one   # this process's build only

Steps every logged cycle's inputs through the tick rebuilt from the log (as `replay --rerun`
does), with the stage clock set, and prints per stage the median / p99 in us over the cycles, and
the whole step (the clock's own reads included, about 0.1 us each). The outputs are checked
against the log, so the timing is of the logged path. The compiled side is the checkout's build
or one made into build/compiled-bench (as tools/bench pairs); RTCONTROL_COMPILED_DIR names another.
With --builds (names and directories made by tools/build-compiled --out), the builds run in
turn, each in its own process, for --rounds rounds on the same records (A/B on a noisy machine:
both see the same load); per stage the median over the rounds of each round's median and p99.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools" / "benchmarks"))

from pair_worker import restep_timed  # noqa: E402

PERF = time.perf_counter_ns
STAGES = ("feedback", "estimate", "supervision", "command", "verdicts", "reference", "control",
          "limits", "output")


def stage_times(log_path: str, reps: int) -> dict[str, list[int]]:
    """Per stage (and 'step', the whole call) the time of every cycle, over `reps` passes."""
    out: dict[str, list[int]] = {k: [] for k in (*STAGES, "step")}

    def prepare(tick) -> None:  # type: ignore[no-untyped-def]
        tick.stage_clock = PERF

    def took(tick, t0: int, t1: int) -> None:  # type: ignore[no-untyped-def]
        ends = tick.stage_end_ns
        prev = t0
        for k, name in enumerate(STAGES):
            out[name].append(ends[k] - prev)
            prev = ends[k]
        out["step"].append(t1 - t0)

    restep_timed(log_path, reps, took, prepare)
    return out


def _one(log: str, reps: int) -> dict[str, list[float]]:
    t = stage_times(log, reps)
    return {k: [float(np.median(v)) / 1e3, float(np.percentile(v, 99)) / 1e3] for k, v in t.items()}


def main(argv: list[str]) -> int:
    import os
    import subprocess
    import tempfile

    from bench_pairs import _compiled_root, _env

    reps, log, one, builds, rounds = 2, "", False, "", 5
    for a in argv:
        if a.startswith("--builds="):
            builds = a.split("=", 1)[1]
        elif a.startswith("--rounds="):
            rounds = int(a.split("=", 1)[1])
        if a.startswith("--reps="):
            reps = int(a.split("=", 1)[1])
        elif a.startswith("--log="):
            log = a.split("=", 1)[1]
        elif a == "--one":
            one = True
    if one:
        from rtcontrol.compiled import summary

        print(json.dumps({"build": summary(), **_one(log, reps)}))
        return 0
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as d:
        if not log:
            r = subprocess.run([sys.executable, "-m", "rtcontrol.scripted_run", "--log-dir", d,
                                "--controller", "p"], capture_output=True, text=True, cwd=d, env=_env(None))
            if r.returncode != 0:
                print(f"scripted run failed: {r.stderr[-2000:]}")
                return 1
            log = r.stdout.strip().splitlines()[-1]
        if builds:
            return _paired(log, reps, rounds, [b.split("=", 1) for b in builds.split(",")], load0)
        res = {}
        for kind, root in (("pure", None), ("compiled", _compiled_root())):
            if kind == "compiled" and root is None:
                print("no compiled build: pure only")
                continue
            out = subprocess.run([sys.executable, __file__, f"--log={log}", f"--reps={reps}", "--one"],
                                 capture_output=True, text=True, env=_env(root))
            if out.returncode != 0:
                print(out.stderr[-2000:])
                return 1
            res[kind] = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"tick stages, P controller, {reps} pass(es) over a scripted run; load average "
          f"{load0:.2f} -> {os.getloadavg()[0]:.2f}")
    for kind, v in res.items():
        print(f"  {kind}: {v.pop('build')}")
    kinds = list(res)
    print(f"{'stage':12s}" + "".join(f" {k + ' p50':>13s} {k + ' p99':>13s}" for k in kinds))
    for name in (*STAGES, "step"):
        print(f"{name:12s}" + "".join(f" {res[k][name][0]:13.2f} {res[k][name][1]:13.2f}" for k in kinds))
    return 0


def _paired(log: str, reps: int, rounds: int, builds: list[list[str]], load0: float) -> int:
    """The named compiled builds in turn, `rounds` times (the order alternating), on one log."""
    import os
    import subprocess

    from bench_pairs import _env

    runs: dict[str, list[dict[str, list[float]]]] = {name: [] for name, _ in builds}
    loads = [load0]
    for k in range(rounds):
        for name, root in (builds if k % 2 == 0 else builds[::-1]):
            out = subprocess.run([sys.executable, __file__, f"--log={log}", f"--reps={reps}", "--one"],
                                 capture_output=True, text=True, env=_env(Path(root)))
            if out.returncode != 0:
                print(out.stderr[-2000:])
                return 1
            runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
            loads.append(os.getloadavg()[0])
    print(f"tick stages, P controller, compiled builds paired: {rounds} rounds of {reps} pass(es); "
          f"load average {min(loads):.2f}-{max(loads):.2f}")
    for name, root in builds:
        print(f"  {name} = {root}: {runs[name][0]['build']}")
    names = list(runs)
    print(f"{'stage':12s}" + "".join(f" {n + ' p50':>13s} {n + ' p99':>13s}" for n in names))
    for st in (*STAGES, "step"):
        cells = ""
        for n in names:
            cells += (f" {float(np.median([r[st][0] for r in runs[n]])):13.2f}"
                      f" {float(np.median([r[st][1] for r in runs[n]])):13.2f}")
        print(f"{st:12s}{cells}")
    print("step p50 per round: " + "; ".join(
        f"{n} " + " ".join(f"{r['step'][0]:.1f}" for r in runs[n]) for n in names))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
