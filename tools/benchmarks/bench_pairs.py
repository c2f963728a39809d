"""Compiled (mypyc) against pure Python, in one run: the same measurements in two processes.

    tools/bench pairs                   # tick, emulator, transport, re-run, summary, latency at 1 ms
    tools/bench pairs --quick           # fewer repetitions, no latency part
    tools/bench pairs --latency-s=60    # length of each 1 ms latency run (default 30 s)

The compiled modules come from the checkout when it has them (tools/build-compiled), else they
are built once into build/compiled-bench (tools/build-compiled --out). The pure process runs with
RTCONTROL_PURE=1. Inputs: scripted lockstep runs of the paper trajectory (rtcontrol.scripted_run),
one per controller, made once with the pure modules; both processes feed the same records.

Parts (median / p99 in us unless said otherwise):
- tick P, PD+FF, predictive: `Tick.step` on the logged inputs (the branch mix of a real run),
  the tick rebuilt where the log loads the trajectory, as the re-run does; outputs checked;
- emulator period, direct: the emulator's work for one period (the drives' timers, one SYNC with
  its TPDOs, RPDO latch and physics, four RPDO1) driven from one thread, python-can's virtual bus
  (bench_emulator.sync_direct), and the same period's thread CPU time (preemption left out: what
  the p99 owes to the machine); emulator SYNC, own thread: its SYNC processing during a scripted
  lockstep run in its own thread, which includes waiting for the loop thread's interpreter lock;
- transport: start_cycle + collect + send of one cycle on python-can's virtual bus (lockstep,
  the responder's time inside the barrier excluded) -- tools/benchmarks/bench_transport; and
  the same cycle with FastSocketcanBus on an AF_UNIX datagram pair standing in for the CAN
  socket (same system calls; this kernel has no AF_CAN);
- log push: the loop's record push into the log ring at 500 Hz, paced (bench_log);
- re-run: `replay --rerun` throughput, x real time (best of the runs), also without the LOAD and
  START cycles (one-off planning); summary: `replay` summary, x real time;
- demo at 1 ms: `rtcontrol demo` in real time at period_s = 0.001 with the in-process emulator,
  per phase (SYNC, waiting for the feedback, estimate, control + safety, RPDO) from its log;
- latency at 1 ms: `rtcontrol check-latency --period-us 1000` with each build, then cyclictest
  at 1 ms (Debian package rt-tests) in the same run, as the machine's own reference.
Benchmarks measure; nothing passes or fails on a timing.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).with_name("pair_worker.py")
CACHE = ROOT / "build" / "compiled-bench"


def _compiled_root() -> Path | None:
    """A directory whose rtcontrol package has the compiled modules (None: build failed);
    RTCONTROL_COMPILED_DIR names one built before (tools/build-compiled --out DIR)."""
    if os.environ.get("RTCONTROL_COMPILED_DIR"):
        return Path(os.environ["RTCONTROL_COMPILED_DIR"])
    probe = subprocess.run([sys.executable, "-c", "import rtcontrol.compiled as c; print(c.summary())"],
                           capture_output=True, text=True, cwd=ROOT,
                           env={k: v for k, v in os.environ.items() if k != "RTCONTROL_PURE"})
    if "compiled (mypyc): all" in probe.stdout:
        return ROOT
    print("building the compiled modules into build/compiled-bench (tools/build-compiled --out) ...",
          flush=True)
    r = subprocess.run([sys.executable, str(ROOT / "tools/build-compiled"), "--out", str(CACHE)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        print(r.stderr[-3000:])
        return None
    return CACHE


def _env(compiled: Path | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RTCONTROL_PURE")}
    if compiled is None:
        env["RTCONTROL_PURE"] = "1"
    elif compiled != ROOT:
        env["PYTHONPATH"] = str(compiled)
    return env


def _worker(compiled: Path | None, args: list[str], cwd: Path) -> dict:
    r = subprocess.run([sys.executable, str(WORKER), *args], capture_output=True, text=True,
                       cwd=cwd, env=_env(compiled))
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-3000:])
    return json.loads(r.stdout.strip().splitlines()[-1])


def _latency(compiled: Path | None, seconds: float, cwd: Path) -> str:
    r = subprocess.run([sys.executable, "-m", "rtcontrol", "check-latency", "--duration", f"{seconds:g}",
                        "--period-us", "1000", "--config", str(ROOT / "configs")],
                       capture_output=True, text=True, cwd=cwd, env=_env(compiled))
    return (r.stdout.strip() or r.stderr.strip())


def _demo_1ms(compiled: Path | None, tmp: Path, label: str) -> list[str]:
    """`rtcontrol demo` in real time at 1 ms (in-process emulator): per-phase times from its log."""
    import numpy as np

    from rtcontrol.runtime.replay import read_log

    cfg = tmp / f"cfg-1ms-{label}"
    logs = tmp / f"demo-1ms-{label}"
    subprocess.run([sys.executable, "-m", "rtcontrol.scripted_run", "--period-us", "1000", "--write-config",
                    str(cfg), "--log-dir", str(logs)], check=True, capture_output=True, cwd=tmp)
    r = subprocess.run([sys.executable, "-m", "rtcontrol", "demo", "--config", str(cfg), "--trajectory",
                        str(ROOT / "configs/trajectories/paper_spiral_arc.toml"), "--log-dir", str(logs)],
                       capture_output=True, text=True, cwd=tmp, env=_env(compiled))
    files = sorted(logs.glob("*.mcap"))
    if not files:
        return [f"demo at 1 ms ({label}) wrote no log: {r.stderr[-800:]}"]
    rec = read_log(files[-1]).records
    ph = rec["phase_ns"].astype(np.int64)
    parts = {"SYNC sent": ph[:, 0], "feedback wait (emulator)": ph[:, 1] - ph[:, 0],
             "estimate": ph[:, 2] - ph[:, 1], "control + safety": ph[:, 3] - ph[:, 2],
             "RPDO sent": ph[:, 4] - ph[:, 3], "wake -> RPDO sent": ph[:, 4],
             "wake lateness": rec["lateness_ns"]}
    out = [f"demo at 1 ms, real time, in-process emulator ({label}; {len(rec)} cycles, "
           f"overruns {int(rec['overruns'][-1])}, skipped {int(rec['skipped'][-1])}, cycles with a "
           f"missing TPDO1 {int((rec['fresh'] == 0).any(axis=1).sum())}, exit {r.returncode})"]
    for name, v in parts.items():
        v = np.asarray(v, dtype=float) / 1e3
        out.append(f"  {name:26s} p50 {np.median(v):8.1f}  p99 {np.percentile(v, 99):8.1f}  "
                   f"max {v.max():9.1f} us")
    return out


def _cyclictest(cycles: int) -> str:
    ct = shutil.which("cyclictest")
    if ct is None:
        return "cyclictest: not installed (apt-get install rt-tests); no reference measured"
    res = subprocess.run([ct, "-q", "-m", "-p", "80", "-i", "1000", "-l", str(cycles), "-h", "10000",
                          "--policy=fifo"], capture_output=True, text=True)
    note = ""
    if res.returncode != 0:
        res = subprocess.run([ct, "-q", "-i", "1000", "-l", str(cycles), "-h", "10000"],
                             capture_output=True, text=True)
        note = " (SCHED_FIFO refused: SCHED_OTHER)"
    hist = [(int(m.group(1)), int(m.group(2))) for line in res.stdout.splitlines()
            if (m := re.match(r"^(\d+)\s+(\d+)", line))]
    if not hist:
        return "cyclictest output not understood:\n" + res.stdout[-1000:] + res.stderr[-1000:]
    total = sum(c for _, c in hist)

    def q(p: float) -> int:
        acc = 0
        for us, c in hist:
            acc += c
            if acc >= p * total:
                return us
        return hist[-1][0]
    mx = re.search(r"Max Latencies:\s+(\d+)", res.stdout)
    over = sum(c for us, c in hist if us >= 1000)
    return (f"cyclictest 1 ms{note}: p50 {q(0.5)} us  p99 {q(0.99)} us  p99.9 {q(0.999)} us  "
            f"max {mx.group(1) if mx else '?'} us  wake-ups >= 1 period late: {over} of {total}")


def main(argv: list[str]) -> int:
    quick = "--quick" in argv
    latency_s = 30.0
    for a in argv:
        if a.startswith("--latency-s="):
            latency_s = float(a.split("=", 1)[1])
    load0 = Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"
    print(f"load average at the start: {load0}")
    compiled = _compiled_root()
    if compiled is None:
        print("no compiled build (C compiler, Python headers and mypy needed): pure Python only")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        logs = {}
        for ctl in ("p", "pd_ff", "predictive"):
            r = subprocess.run([sys.executable, "-m", "rtcontrol.scripted_run", "--log-dir", str(tmp / ctl),
                                "--controller", ctl], capture_output=True, text=True, cwd=tmp,
                               env=_env(None))
            if r.returncode != 0:
                print(f"scripted run {ctl} failed: {r.stderr[-2000:]}")
                return 1
            logs[ctl] = r.stdout.strip().splitlines()[-1]
        args = ["--logs", json.dumps(logs)] + (["--quick"] if quick else [])
        res = {"pure": _worker(None, args, tmp)}
        if compiled is not None:
            res["compiled"] = _worker(compiled, args, tmp)
        kinds = [k for k in ("pure", "compiled") if k in res]
        print(f"{'quantity':34s}" + "".join(f" {k + ' p50':>13s} {k + ' p99':>13s}" for k in kinds)
              + ("  speed-up p50" if len(kinds) == 2 else ""))
        for name in res["pure"]:
            cells = ""
            for k in kinds:
                v = res[k][name]
                cells += f" {v[0]:13.1f} {v[1]:13.1f}"
            extra = ""
            if len(kinds) == 2 and res["compiled"][name][0] > 0:
                ratio = res["pure"][name][0] / res["compiled"][name][0]
                extra = f"  {1 / ratio if name.endswith('x real time') else ratio:8.2f}x"
            print(f"{name:34s}{cells}{extra}")
        if not quick:
            for k in kinds:
                print("\n" + "\n".join(_demo_1ms(compiled if k == "compiled" else None, tmp, k)))
            print(f"\nwake-up lateness at 1 ms, {latency_s:g} s each (check-latency: null transport)")
            for k in kinds:
                print(f"-- {k}\n" + _latency(compiled if k == "compiled" else None, latency_s, tmp))
            print(_cyclictest(int(latency_s * 1000)))
    load = Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"
    print(f"\nload average at the end: {load}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
