"""Logger benchmark: loop-thread cost per record, drops at 500 Hz, writer CPU share, bytes per
cycle on disk, replay speed (summary and re-run) as a multiple of real time.

    tools/bench log                     # 10 s paced run at 500 Hz + a 60 s burst-written log
                                        # (the push beside an empty call timed in the same cycles)
    tools/bench log --seconds=30 --log=logs/demo/x.mcap   # also re-run a real log with the tick

Records are synthetic but shaped like a run (smooth poses and angles, noisy torques, integer
counts), so the bytes per cycle are representative of compression on real data.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from rtcontrol.runtime import replay
from rtcontrol.runtime.record import RECORD_DTYPE, RECORD_SIZE, TickIO, empty_record, pack_io, unpack_io
from rtcontrol.runtime.recorder import Recorder, RecorderConfig, config_metadata

PERIOD_NS = 2_000_000
BLOCK = 50      # paced_run: consecutive cycles of one way


def synthetic(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * PERIOD_NS / 1e9
    r = np.zeros(n, RECORD_DTYPE)
    r["cycle"] = np.arange(n)
    r["t_ns"] = 10**9 + np.arange(n) * PERIOD_NS
    r["wall_ns"] = time.time_ns() + np.arange(n) * PERIOD_NS
    r["lateness_ns"] = rng.gamma(2.0, 60_000.0, n).astype(np.int64)
    r["phase_ns"] = (rng.gamma(2.0, 20_000.0, (n, 5)).cumsum(axis=1)).astype(np.int32)
    r["compute_ns"] = rng.normal(180_000, 20_000, n).astype(np.int32)
    x = np.stack([0.05 * np.sin(0.7 * t), 0.05 * np.cos(0.5 * t), 0.1 * np.sin(0.3 * t)], axis=1)
    r["x_est"] = x + rng.normal(0, 2e-6, (n, 3))
    r["x_ref"] = x
    r["x_true"] = x + rng.normal(0, 1e-6, (n, 3))
    r["xd_est"] = np.gradient(r["x_est"], axis=0) / 0.002
    r["xd_ref"] = np.gradient(x, axis=0) / 0.002
    r["xdd_ref"] = np.gradient(r["xd_ref"], axis=0) / 0.002
    q = np.stack([np.sin(0.4 * t + k) for k in range(4)], axis=1)
    r["q1M"] = np.round(q * 80_000 / (2 * np.pi)) * (2 * np.pi / 80_000)
    r["counts"] = np.round(q * 80_000 / (2 * np.pi)).astype(np.int32)
    r["q1M_dot"] = np.gradient(r["q1M"], axis=0) / 0.002
    r["tau_cmd"] = rng.normal(0, 2.0, (n, 4))
    r["tau_actual"] = r["tau_cmd"] + rng.normal(0, 0.05, (n, 4))
    r["tau_raw"] = np.round(r["tau_cmd"] * 50).astype(np.int16)
    r["statusword"] = 0x1237
    r["controlword"] = 0x000F
    r["fresh"] = 1
    r["drive_state"] = 5
    r["state"] = 3
    r["err"] = r["x_ref"] - r["x_est"]
    r["wrench"] = r["err"] * 1e4
    r["residual"] = rng.normal(0, 1e-5, (n, 4))
    r["residual_n"] = rng.normal(0, 0.3, n)
    r["dk_error"] = np.abs(rng.normal(0, 1e-5, n))
    r["traj_t"] = t
    r["scale"] = 1.0
    r["traj_rate"] = 1.0
    r["traj_phase"] = 2
    return r


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pct(a: list[int] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(a, dtype=np.float64), q))


def _noop(x: Any) -> None:
    return None


def paced_run(directory: Path, seconds: float) -> dict[str, Any]:
    """The loop's record push at 500 Hz, paced, five ways: `pack_push`, the loop's former path
    (pack the TickIO into its own buffer, then copy that record into the ring); `push_io`, the
    loop's path (the TickIO packed straight into the ring's slot by `recorder.record_packer`:
    compiled, tickio.FieldPacker); `push_io_struct`, the same with one struct call (pack_io: the
    path before FieldPacker, the A of an A/B in the same run); `push`, the record copy alone;
    `copy`, the same bytes into a private buffer. The ways take turns in blocks of BLOCK cycles,
    so each runs in every cycle of its block, as the loop's push does (taken in turn cycle by
    cycle, a way's code was last used 10 ms before, and the two that share struct's code warmed
    each other). `base` is an empty call timed the same way in every cycle just before: the
    floor of this machine's timing after a 2 ms sleep."""
    n = int(seconds * 1e9 / PERIOD_NS)
    recs = synthetic(n)
    rec = Recorder(RecorderConfig(directory=directory, prefix="paced"),
                   {"config": config_metadata({"bench.toml": "x = 1\n"})})
    rec.start()
    ways = 5
    cost = np.zeros(n, np.int64)
    base = np.zeros(n, np.int64)
    slot = empty_record()
    buf = bytearray(RECORD_SIZE)
    view = np.frombuffer(buf, dtype=RECORD_DTYPE).reshape(())   # the loop's own record buffer
    io = TickIO()
    raw = recs.tobytes()
    private = memoryview(bytearray(rec.config.capacity * RECORD_SIZE))
    src = memoryview(slot.reshape(1).view(np.uint8))
    perf = time.perf_counter_ns
    # the build's packer (in the ring's producer side); push_io_struct swaps in pack_io for its
    # cycles (pure Python: pack_io already). A build from before RingPush (an A/B against an
    # older one) keeps its packer in rec._pack.
    ring = getattr(rec, "_ring", None)
    packer = ring.packer if ring is not None else getattr(rec, "_pack", pack_io)

    def use(p: Any) -> None:
        if ring is not None:
            ring.packer = None if p is pack_io else p
        else:
            rec._pack = p

    push_io = rec.push_io     # looked up once, as the loop does (the ring's compiled method)
    t0 = time.monotonic_ns() + PERIOD_NS
    w0 = time.monotonic()
    for i in range(n):
        deadline = t0 + i * PERIOD_NS
        now = time.monotonic_ns()
        if deadline > now:
            time.sleep((deadline - now) / 1e9)
        unpack_io(raw, i * RECORD_SIZE, io)      # the cycle's values, as the loop has them
        a = perf()
        _noop(slot)
        base[i] = perf() - a
        way = i // BLOCK % ways
        if way == 0:
            a = perf()
            pack_io(buf, 0, io)
            rec.push(view)
            cost[i] = perf() - a
        elif way == 1:
            a = perf()
            push_io(io)
            cost[i] = perf() - a
        elif way == 2:
            use(pack_io)
            a = perf()
            push_io(io)
            cost[i] = perf() - a
            use(packer)
        elif way == 3:
            # the loop's own record buffer, as in the former path (push caches its source's view)
            buf[:] = raw[i * RECORD_SIZE:(i + 1) * RECORD_SIZE]
            a = perf()
            rec.push(view)
            cost[i] = perf() - a
        else:
            off = (i % rec.config.capacity) * RECORD_SIZE
            a = perf()
            private[off:off + RECORD_SIZE] = src
            cost[i] = perf() - a
    wall = time.monotonic() - w0
    # the same pushes back to back (warm caches), ring drained in between
    warm = np.zeros(4000, np.int64)
    warm_io = np.zeros(4000, np.int64)
    warm_struct = np.zeros(4000, np.int64)
    for k in range(0, 4000, 1000):
        while rec.stats().lag:
            time.sleep(0.005)
        for j in range(k, k + 1000, 2):
            a = perf()
            rec.push(view)
            warm[j] = perf() - a
            a = perf()
            push_io(io)
            warm_io[j] = perf() - a
            use(pack_io)
            a = perf()
            push_io(io)
            warm_struct[j] = perf() - a
            use(packer)
    stats = rec.stop()
    rec.close()
    files = sorted(directory.glob("paced-*.mcap"))
    size = sum(f.stat().st_size for f in files)
    way_of = np.arange(n) // BLOCK % ways
    names = ("pack_push", "push_io", "push_io_struct", "push", "copy")
    return {"n": n, "wall": wall, "base": base,
            **{k: cost[way_of == j] for j, k in enumerate(names)},
            **{"base_" + k: base[way_of == j] for j, k in enumerate(names)},
            "packer": ("pack_io" if packer is None or packer is pack_io
                       else getattr(packer, "__qualname__", type(packer).__name__ + ".pack_into")),
            "stats": stats, "bytes_per_cycle": size / n, "warm": warm[0::2], "warm_io": warm_io[0::2],
            "warm_struct": warm_struct[0::2]}


def writer_cpu_share(directory: Path, seconds: float) -> tuple[float, float]:
    """CPU seconds of the writer per second of a 500 Hz run (read while it is alive)."""
    n = int(seconds * 1e9 / PERIOD_NS)
    recs = synthetic(n, seed=1)
    rec = Recorder(RecorderConfig(directory=directory, prefix="cpu"))
    rec.start()
    pid = rec.writer_pid
    assert pid is not None
    slot = empty_record()
    c0 = cpu_seconds(pid)
    t0 = time.monotonic_ns() + PERIOD_NS
    w0 = time.monotonic()
    for i in range(n):
        deadline = t0 + i * PERIOD_NS
        now = time.monotonic_ns()
        if deadline > now:
            time.sleep((deadline - now) / 1e9)
        slot[()] = recs[i]
        rec.push(slot)
    while rec.stats().written < n:
        time.sleep(0.01)
    c1 = cpu_seconds(pid)
    wall = time.monotonic() - w0
    rec.stop()
    rec.close()
    return (c1 - c0) / wall, wall


def long_log(directory: Path, seconds: float) -> Path:
    n = int(seconds * 1e9 / PERIOD_NS)
    recs = synthetic(n, seed=2)
    rec = Recorder(RecorderConfig(directory=directory, prefix="long", ring_s=seconds * 2,
                                  rotate_bytes=None, rotate_s=None))
    rec.start()
    for i in range(n):
        rec.push(recs[i:i + 1].reshape(()))
    rec.stop()
    rec.close()
    (f,) = sorted(directory.glob("long-*.mcap"))
    return f


class NullTick:
    """Copies nothing and computes nothing: the re-run's own overhead per cycle."""

    @classmethod
    def from_metadata(cls, md: Any) -> NullTick:
        return cls()

    def restore(self, prev: Any) -> None:
        pass

    def rerun_step(self, rin: Any, rout: Any) -> None:
        return None


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="bench log")
    p.add_argument("--seconds", type=float, default=10.0, help="paced 500 Hz run length")
    p.add_argument("--long", type=float, default=60.0, help="length of the log used for replay speed, s")
    p.add_argument("--log", help="a real log (e.g. from `rtcontrol demo`) to re-run with the tick")
    args = p.parse_args(argv)
    rows: list[tuple[str, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        r = paced_run(d, args.seconds)
        s = r["stats"]
        rows += [
            ("records at 500 Hz", f"{r['n']} in {r['wall']:.1f} s"),
            *[(label, f"p50 {pct(r[k], 50) / 1e3:.2f} us  p99 {pct(r[k], 99) / 1e3:.2f} us  "
               f"max {np.max(r[k]) / 1e3:.1f} us   (empty call, same cycles: p50 "
               f"{pct(r['base_' + k], 50) / 1e3:.2f}  p99 {pct(r['base_' + k], 99) / 1e3:.2f} us)")
              for k, label in (("push_io", f"loop push: TickIO packed into the slot ({r['packer']})"),
                               ("push_io_struct", "the same, one struct call (pack_io)"),
                               ("pack_push", "former: pack to own buffer + record copy"),
                               ("push", "record copy alone (push)"),
                               ("copy", f"{RECORD_SIZE} B copy to a private buffer"))],
            ("push back to back (warm): copy / push_io / struct",
             f"p50 {pct(r['warm'], 50) / 1e3:.2f} / {pct(r['warm_io'], 50) / 1e3:.2f} / "
             f"{pct(r['warm_struct'], 50) / 1e3:.2f} us  p99 {pct(r['warm'], 99) / 1e3:.2f} / "
             f"{pct(r['warm_io'], 99) / 1e3:.2f} / {pct(r['warm_struct'], 99) / 1e3:.2f} us"),
            ("dropped (ring full) / disk", f"{s.dropped} / {s.disk_dropped}"),
            ("bytes per cycle on disk", f"{r['bytes_per_cycle']:.0f} B "
             f"({r['bytes_per_cycle'] * 500 / 1e3:.0f} kB/s, {r['bytes_per_cycle'] * 1.8:.0f} MB/h)"),
        ]
        share, _ = writer_cpu_share(d, args.seconds)
        rows.append(("writer CPU share at 500 Hz", f"{share * 100:.1f} % of one core"))
        f = long_log(d, args.long)
        log_s = args.long
        t0 = time.perf_counter()
        log = replay.read_log(f)
        replay.summarize(log)
        t_sum = time.perf_counter() - t0
        rows.append((f"replay summary ({log_s:.0f} s log, {f.stat().st_size / 1e6:.1f} MB)",
                     f"{t_sum:.3f} s = {log_s / t_sum:.0f}x real time"))
        rep = replay.rerun(log, NullTick.from_metadata)
        rows.append(("re-run overhead (null tick)", f"{rep.seconds:.2f} s = {rep.speed:.0f}x real time"))
        if args.log:
            from rtcontrol.runtime.tick import Tick

            real = replay.read_log(args.log)
            rep = replay.rerun(real, Tick.from_metadata)
            rows.append((f"re-run with the tick ({Path(args.log).name})",
                         f"{rep.cycles} cycles, {rep.seconds:.2f} s = {rep.speed:.1f}x real time, "
                         + ("bit-identical" if rep.identical else f"differs from cycle {rep.first_cycle}")))
    w = max(len(k) for k, _ in rows)
    print(f"{'quantity':<{w}}  value")
    print(f"{'-' * w}  {'-' * 40}")
    for k, v in rows:
        print(f"{k:<{w}}  {v}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
