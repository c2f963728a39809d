"""Replay benchmark: peak resident memory and speed of the summary, the CSV export and the re-run
on a long log, each in a fresh process (so its peak RSS is its own).

    tools/bench replay                          # a 10 min synthetic log (300 000 cycles)
    tools/bench replay --minutes=60             # a 1 h one (~0.9 GB on disk)
    tools/bench replay --log=logs/x.mcap        # a real log; the re-run then uses the real tick
    tools/bench replay --log=x.mcap --tick=null # a log without tick metadata
    tools/bench replay --lockstep=2             # a 2 min lockstep emulator run, re-run with the tick
    tools/bench replay --log=x.mcap --split     # the re-run's CPU per cycle, part by part

The synthetic log is written through the real recorder (records shaped like a run, see
bench_log.synthetic, 30 000 at a time); its re-run uses a tick that computes nothing, so the
figure is the re-run's own overhead. Speed is log duration / wall time of the whole job
(reading included).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

_JOB = r"""
import sys, time, tempfile
from rtcontrol.runtime import replay as rp
job, path, tick, processes = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])

class NullTick:
    @classmethod
    def from_metadata(cls, md):
        return cls()
    def restore(self, prev):
        pass
    def rerun_step(self, rin, rout):
        return None

t0 = time.perf_counter()
log = rp.open_log(path)
if job == "summary":
    s = rp.summarize(log)
    rp.format_summary(s)
    cycles, dur = s["cycles"], s.get("duration_s", 0.0)
elif job == "csv":
    with tempfile.TemporaryDirectory() as d:
        s = rp.Summary()
        exp = rp.CsvExport(d)
        for b in log.batches():
            s.add(b, log.snapshot)
            exp.add(b)
        exp.finish(log)
        r = s.result(log)
        cycles, dur = r["cycles"], r.get("duration_s", 0.0)
else:
    if tick == "real":
        from rtcontrol.runtime.tick import Tick
        factory = Tick.from_metadata
    else:
        factory = NullTick.from_metadata
    rep = rp.rerun(log, factory, jobs=processes)
    cycles, dur = rep.cycles, rep.log_seconds
    if not rep.identical:
        print("DIFFERENT", rep.first_cycle, file=sys.stderr)
import resource
def cpu(who):
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime
# this process (its reading threads included) and its workers (the fork server waited for)
print(cycles, dur, time.perf_counter() - t0, cpu(resource.RUSAGE_SELF), cpu(resource.RUSAGE_CHILDREN))
"""



def _bench_log_module():
    spec = importlib.util.spec_from_file_location("bench_log", HERE / "bench_log.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def synthetic_log(directory: Path, minutes: float) -> Path:
    """`minutes` of synthetic records through the real recorder, a minute at a time (the ring
    drained in between), so writing a long log needs no more memory than a short one."""
    from rtcontrol.runtime.recorder import Recorder, RecorderConfig

    bl = _bench_log_module()
    n = int(minutes * 60.0 * 1e9 / bl.PERIOD_NS)
    piece = 30_000
    with Recorder(RecorderConfig(directory=directory, prefix="long", ring_s=2.0 * piece * bl.PERIOD_NS / 1e9,
                                 rotate_bytes=None, rotate_s=None)) as rec:
        for k, lo in enumerate(range(0, n, piece)):
            recs = bl.synthetic(min(piece, n - lo), seed=k)
            recs["cycle"] += lo
            recs["t_ns"] += lo * bl.PERIOD_NS
            recs["wall_ns"] += lo * bl.PERIOD_NS
            recs["traj_t"] += lo * bl.PERIOD_NS / 1e9
            while rec.stats().lag > piece // 2:
                time.sleep(0.01)
            for i in range(len(recs)):
                rec.push(recs[i:i + 1].reshape(()))
            del recs
        while rec.stats().lag:
            time.sleep(0.01)
        assert rec.stats().dropped == 0, "the ring overflowed"
    (f,) = sorted(directory.glob("long-*.mcap"))
    return f


def lockstep_log(directory: Path, minutes: float) -> Path:
    """A daemon-like run in lockstep with the in-process emulator: enable, then the paper
    trajectory over and over until `minutes` of loop time are logged, then disable."""
    from rtcontrol.config import load_config_dir
    from rtcontrol.runtime.events import Command, State
    from rtcontrol.system import System

    configs = HERE.parents[1] / "configs"
    app = load_config_dir(configs)
    cycles = int(minutes * 60.0 / app.controller.period_s)
    system = System(app, emulator=True, lockstep=True, log_dir=directory)
    system.start()

    def wait(pred, timeout: float = 600.0) -> None:  # type: ignore[no-untyped-def]
        end = time.monotonic() + timeout
        while not pred(system.loop.io):
            if not system.thread.is_alive() or time.monotonic() > end:
                raise SystemExit("bench replay: the lockstep run did not proceed")
            time.sleep(0.01)

    try:
        wait(lambda io: io.cycle > 3)
        traj = system.load_trajectory(configs / "trajectories/paper_spiral_arc.toml")
        system.loop.submit(Command.ENABLE, timeout=30)
        wait(lambda io: io.state == State.HOLDING)
        system.loop.submit(Command.LOAD, traj, timeout=30)
        while system.loop.io.cycle < cycles:
            system.loop.submit(Command.START, system.start_arg(), timeout=30)
            wait(lambda io: io.state == State.MOVING)
            wait(lambda io: io.state != State.MOVING)
            if system.loop.io.state != State.HOLDING:
                break
        system.loop.submit(Command.DISABLE, timeout=30)
        wait(lambda io: io.state == State.IDLE)
    finally:
        system.shutdown()
    return max(directory.glob("*.mcap"), key=lambda f: f.stat().st_size)


def split(path: Path, reps: int = 3) -> dict[str, float]:
    """Per-cycle CPU time (us, the best of `reps`, process time: the inflating threads count) of
    `replay --rerun` with the real tick, and of its parts, each timed over the whole log on its
    own: reading (the texts pass and the stream's batches), unpacking the inputs, the tick's
    step, packing the outputs, the comparison with the log; "outside the tick" is the whole
    re-run less the tick's step."""
    import numpy as np

    from rtcontrol.runtime import replay as rp
    from rtcontrol.runtime.log_schema import TEXT_TOPIC
    from rtcontrol.runtime.record import RECORD_SIZE
    from rtcontrol.runtime.replay.rerun import Comparison
    from rtcontrol.runtime.tick import Tick
    from rtcontrol.runtime.tickio import TickIO, pack_outputs, unpack_inputs

    cpu = time.process_time
    best: dict[str, float] = {}

    def put(k: str, v: float) -> None:
        best[k] = min(best.get(k, float("inf")), v)

    n = 0
    for _ in range(reps):
        t0 = cpu()
        rep = rp.rerun(rp.open_log(path), Tick.from_metadata)
        put("whole re-run", cpu() - t0)
        n = rep.cycles
        if not rep.identical:
            raise SystemExit("bench replay --split: the re-run differs from the log")
        t0 = cpu()
        log = rp.open_log(path)
        log.scan_texts()
        try:
            batches = [b.records for b in log.batches(json_topics=(TEXT_TOPIC,)) if len(b.records)]
        except TypeError:       # a reader without the JSON topic filter
            batches = [b.records for b in log.batches() if len(b.records)]
        put("read: texts pass + batches", cpu() - t0)
        recs = np.concatenate(batches)
        buf = memoryview(recs.copy().view(np.uint8).reshape(-1))
        io = TickIO()
        t0 = cpu()
        for i in range(n):
            unpack_inputs(buf, i * RECORD_SIZE, io)
        put("unpack_inputs", cpu() - t0)
        t0 = cpu()
        for i in range(n):
            pack_outputs(buf, i * RECORD_SIZE, io)
        put("pack_outputs", cpu() - t0)
        t0 = cpu()
        cmp = Comparison()
        for b in batches:
            cmp.add(b, b.copy())
        put("compare (incl. the batch copy)", cpu() - t0)
        # the tick's rerun_at over every record in order (rebuilt where the log loads a text)
        md = {k: dict(v) for k, v in log.metadata.items()}
        changes = {int(t["cycle"]): t for t in log.texts}
        tick = Tick.from_metadata(md)
        if log.snapshot is not None:
            tick.restore(log.snapshot)
        out = memoryview(recs.copy().view(np.uint8).reshape(-1))
        cycles = recs["cycle"].tolist()
        t0 = cpu()
        for i in range(n):
            t = changes.get(cycles[i])
            if t is not None:
                md[str(t["name"])] = {"text": str(t["text"]), "sha256": str(t.get("sha256", "")),
                                      "cycle": str(cycles[i]), "id": str(t.get("id", ""))}
                tick = Tick.from_metadata(md)
                if i:
                    tick.restore(recs[i - 1])
            tick.rerun_at(out, i * RECORD_SIZE)
        put("rerun_at (unpack + step + pack)", cpu() - t0)
    res = {k: v / n * 1e6 for k, v in best.items()}
    res["tick step (rerun_at - unpack - pack)"] = (res["rerun_at (unpack + step + pack)"]
                                                   - res["unpack_inputs"] - res["pack_outputs"])
    res["outside the tick (whole - step)"] = res["whole re-run"] - res["tick step (rerun_at - unpack - pack)"]
    res["cycles"] = n
    return res


def print_split(path: Path) -> None:
    from rtcontrol import compiled

    r = split(path)
    period_us = 2000.0
    print(f"re-run split, {compiled.summary()}, {int(r.pop('cycles'))} cycles, CPU us per cycle "
          f"(load average {Path('/proc/loadavg').read_text().split()[0]}):")
    for k, v in r.items():
        print(f"  {k:40s} {v:8.2f}")
    out = r["outside the tick (whole - step)"]
    print(f"  x real time at this CPU cost: {period_us / r['whole re-run']:.1f}x; with a tick of 15 / 20 us: "
          f"{period_us / (out + 15):.0f}x / {period_us / (out + 20):.0f}x")


def run_job(job: str, path: Path, tick: str, processes: int = 1
            ) -> tuple[int, float, float, float, float, float]:
    """(cycles, log seconds, wall seconds, peak RSS in MB, CPU seconds of the job's own process
    and of its workers) of one job in a child process (the RSS is the largest of that process
    and of its worker processes)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        os.dup2(w, 1)
        os.execv(sys.executable, [sys.executable, "-c", _JOB, job, str(path), tick, str(processes)])
    os.close(w)
    with os.fdopen(r) as f:
        out = f.read()
    _, status, usage = os.wait4(pid, 0)
    if status != 0 or not out.strip():
        raise SystemExit(f"bench replay: the {job} job failed (status {status})")
    cycles, dur, wall, own, workers = out.split()
    return int(cycles), float(dur), float(wall), usage.ru_maxrss / 1024.0, float(own), float(workers)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="bench replay")
    p.add_argument("--minutes", type=float, default=10.0, help="length of the synthetic log")
    p.add_argument("--log", help="a real log instead (re-run with the real tick)")
    p.add_argument("--lockstep", type=float, metavar="MIN",
                   help="write a lockstep emulator run of MIN minutes and use it (real tick)")
    p.add_argument("--tick", choices=("real", "null"), default=None,
                   help="tick of the re-run (default: real for --log, null for the synthetic log)")
    p.add_argument("--jobs", default="summary,csv,rerun", help="comma-separated: summary,csv,rerun")
    p.add_argument("--processes", type=int, default=1, metavar="N",
                   help="worker processes of the re-run (rtcontrol replay --rerun --jobs N)")
    p.add_argument("--split", action="store_true",
                   help="with --log or --lockstep: the re-run's CPU per cycle, part by part")
    args = p.parse_args(argv)
    if args.processes > 1 and args.tick == "null":
        p.error("--processes needs the real tick (the null tick lives in the job's own script)")
    jobs = [j for j in args.jobs.split(",") if j]
    with tempfile.TemporaryDirectory() as tmp:
        if args.log:
            path, tick = Path(args.log), args.tick or "real"
        elif args.lockstep:
            t0 = time.perf_counter()
            path, tick = lockstep_log(Path(tmp), args.lockstep), args.tick or "real"
            print(f"lockstep log written in {time.perf_counter() - t0:.0f} s", flush=True)
        else:
            t0 = time.perf_counter()
            path = synthetic_log(Path(tmp), args.minutes)
            print(f"synthetic log written in {time.perf_counter() - t0:.0f} s", flush=True)
            tick = args.tick or "null"
        if args.split:
            print_split(path)
            return 0
        size = path.stat().st_size
        rows = []
        for job in jobs:
            n_proc = args.processes if job == "rerun" else 1
            cycles, dur, wall, rss, own, workers = run_job(job, path, tick, n_proc)
            label = {"csv": "summary + csv",
                     "rerun": f"rerun ({tick} tick{f', {n_proc} proc' if n_proc > 1 else ''})"}.get(job, job)
            per = 1e6 / max(cycles, 1)
            rows.append((label, cycles, size / 1e6, rss, wall, dur / wall if wall > 0 else float("inf"),
                         own * per, workers * per))
    print(f"{'job':<18} {'cycles':>9} {'file MB':>8} {'peak RSS MB':>12} {'wall s':>8} {'x real time':>12} "
          f"{'CPU us/cycle: own':>18} {'workers':>8}")
    for label, cycles, mb, rss, wall, speed, own_us, workers_us in rows:
        print(f"{label:<18} {cycles:>9} {mb:>8.1f} {rss:>12.0f} {wall:>8.1f} {speed:>12.1f} "
              f"{own_us:>18.1f} {workers_us:>8.1f}")
    print(f"(this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB peak, "
          "the log's writer included)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
