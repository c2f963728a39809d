"""`rtcontrol check-latency`: the real control loop on a null transport, like cyclictest.

The loop, its clock, its real-time settings and its tick (estimator, controller, distribution,
safety; the drives "enabled" and holding the home pose) run exactly as in the service; only the bus
is replaced by `NullTransport`, which does no I/O. What is measured is therefore the loop's own
wake-up lateness and cycle work on this machine, not the bus.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
from typing import Any

from rtcontrol.commands.common import add_config_argument, config_dir
from rtcontrol.exitcodes import CommandError, ExitCode, report

HELP = "run the real control loop with a null transport and print a latency histogram and verdict"

EXIT_OK = ExitCode.OK
EXIT_FAIL = ExitCode.CHECK_FAILED
EXIT_CONFIG = ExitCode.CONFIG


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_argument(parser)
    parser.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds to run (10)")
    parser.add_argument("--period-us", type=int, default=2000, metavar="US", help="loop period (2000)")
    parser.add_argument("--priority", type=int, default=None, metavar="N",
                        help="SCHED_FIFO priority of the loop thread, 0 = SCHED_OTHER "
                             "(default: service.toml realtime.fifo_priority)")
    parser.add_argument("--cpu", type=int, action="append", metavar="N",
                        help="pin the loop thread to CPU N (repeatable; default: service.toml)")
    parser.add_argument("--mlock", action="store_true", help="mlockall (default: service.toml)")
    parser.add_argument("--spin-us", type=int, default=None, metavar="US",
                        help="sleep until US before the deadline and spin the rest (default: service.toml)")
    parser.add_argument("--bucket-us", type=int, default=0, metavar="US",
                        help="histogram bucket width (default: chosen from the data)")
    parser.add_argument("--idle", action="store_true",
                        help="keep the tick idle (drives disabled) instead of enabled and holding")


class LatencySink:
    """A recorder for the loop that keeps what the histogram needs, in preallocated arrays. Its
    `push_io` packs every cycle into a ring of record slots as the service's recorder does (same
    packer, same slot size, pages touched beforehand), so the loop's work is the service's."""

    def __init__(self, capacity: int, ring_slots: int = 5000) -> None:
        import mmap

        import numpy as np

        from rtcontrol.runtime.record import RECORD_SIZE
        from rtcontrol.runtime.recorder import record_packer

        self.lateness = np.zeros(capacity, dtype=np.int64)
        self.work = np.zeros(capacity, dtype=np.int64)       # wake -> RPDO sent
        self.compute = np.zeros(capacity, dtype=np.int64)    # tick.step
        self.n = 0
        self.events = 0
        self._slots = max(1, ring_slots)
        self._ring = mmap.mmap(-1, self._slots * RECORD_SIZE)
        np.frombuffer(self._ring, np.uint8)[:] = 0    # no first-touch page fault in the loop
        self._pack = record_packer()
        self._size = RECORD_SIZE

    def push_io(self, io: Any) -> bool:
        i = self.n
        if i >= len(self.lateness):
            return False
        self._pack(self._ring, (i % self._slots) * self._size, io)
        self.lateness[i] = io.lateness_ns
        self.work[i] = io.phase_ns[4]
        self.compute[i] = io.compute_ns
        self.n = i + 1
        return True

    def push(self, rec: Any) -> bool:
        i = self.n
        if i >= len(self.lateness):
            return False
        self.lateness[i] = rec["lateness_ns"]
        self.work[i] = rec["phase_ns"][4]
        self.compute[i] = rec["compute_ns"]
        self.n = i + 1
        return True

    def push_event(self, cycle: int, t_ns: int, level: int, code: int, node: int = 0,
                   value: int = 0) -> bool:
        self.events += 1
        return True

    def mark_text(self, text_id: int, cycle: int, t_ns: int) -> bool:
        return True


def _percentiles(values: Any) -> dict[str, float]:
    import numpy as np

    if len(values) == 0:
        return {k: math.nan for k in ("min", "p50", "p99", "p99.9", "max")}
    us = values.astype(np.float64) / 1e3
    return {"min": float(us.min()), "p50": float(np.percentile(us, 50)),
            "p99": float(np.percentile(us, 99)), "p99.9": float(np.percentile(us, 99.9)),
            "max": float(us.max())}


def histogram_lines(lateness_ns: Any, bucket_us: int = 0, width: int = 40) -> list[str]:
    """Text histogram of wake-up lateness: equal buckets up to p99.9 and one overflow row."""
    import numpy as np

    us = np.asarray(lateness_ns, dtype=np.float64) / 1e3
    if len(us) == 0:
        return ["(no cycles)"]
    top = max(float(np.percentile(us, 99.9)), 1.0)
    if bucket_us <= 0:
        raw = top / 20.0
        scale = 10 ** math.floor(math.log10(raw)) if raw > 0 else 1.0
        bucket_us = max(1, int(min(m * scale for m in (1, 2, 5, 10) if m * scale >= raw)))
    nb = int(math.ceil(top / bucket_us)) or 1
    counts = [0] * (nb + 1)
    idx = np.minimum(np.maximum(us, 0.0) // bucket_us, nb).astype(np.int64)
    for i, c in zip(*np.unique(idx, return_counts=True), strict=True):
        counts[int(i)] = int(c)
    peak = max(counts) or 1
    lines = [f"{'lateness (us)':>17} {'cycles':>9}"]
    for i, c in enumerate(counts):
        label = (f"{i * bucket_us:>7} - {(i + 1) * bucket_us:<7}" if i < nb
                 else f"{'>= ' + str(nb * bucket_us):>17}")
        bar = "#" * (math.ceil(c / peak * width) if c else 0)
        lines.append(f"{label:>17} {c:>9} {bar}")
    return lines


def verdict(lat: dict[str, float], work: dict[str, float], overruns: int, skipped: int,
            period_us: float, max_stall_us: float) -> tuple[str, str]:
    """(PASS | MARGINAL | FAIL, explanation) for running at `period_us`."""
    budget = lat["p99.9"] + work["p99.9"]
    worst = lat["max"] + work["max"]
    if lat["max"] > max_stall_us:
        return "FAIL", (f"a wake-up was {lat['max']:.0f} us late, beyond the safety's max_stall "
                        f"({max_stall_us:.0f} us): the robot would have been stopped")
    if skipped:
        return "FAIL", f"{overruns} overrun(s), {skipped} period(s) skipped"
    if budget > 0.5 * period_us or worst > period_us:
        return "MARGINAL", (f"p99.9 lateness + cycle work = {budget:.0f} us, worst {worst:.0f} us "
                            f"of the {period_us:.0f} us period; no period was skipped")
    return "PASS", (f"p99.9 lateness + cycle work = {budget:.0f} us, worst {worst:.0f} us "
                    f"of the {period_us:.0f} us period")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from rtcontrol.config import load_config_dir
    from rtcontrol.core.kinematics import Kinematics, Unreachable
    from rtcontrol.runtime.events import Command
    from rtcontrol.runtime.loop import Loop, MonotonicClock
    from rtcontrol.runtime.null_transport import NullTransport
    from rtcontrol.runtime.tick import Tick

    if not args.duration > 0 or args.period_us < 100:
        raise CommandError(ExitCode.USAGE, "--duration must be > 0 and --period-us >= 100")
    cfg = load_config_dir(config_dir(args, service=True).path)
    period_ns = args.period_us * 1000
    controller = replace(cfg.controller, period_s=period_ns / 1e9)
    rt = cfg.service.realtime
    rt = replace(rt, fifo_priority=rt.fifo_priority if args.priority is None else args.priority,
                 cpus=tuple(args.cpu) if args.cpu else rt.cpus,
                 lock_memory=rt.lock_memory or args.mlock)
    spin_us = cfg.service.spin_us if args.spin_us is None else args.spin_us
    params = cfg.robot
    try:
        q_home = Kinematics(params).ik(*params.home)
    except Unreachable as exc:
        raise CommandError(ExitCode.CONFIG, f"the home pose is not reachable: {exc}") from None
    tick = Tick(params, controller)
    rated_joint = params.drive.rated_torque_motor * params.drive.gear_ratio
    transport = NullTransport(q_home, rated_torque_joint=rated_joint)
    n_cycles = int(args.duration * 1e9 / period_ns)
    from rtcontrol.runtime.recorder import RecorderConfig

    # the ring the service's recorder would have at this period
    sink = LatencySink(n_cycles + 16, max(16, round(RecorderConfig.ring_s / (period_ns / 1e9))))
    loop = Loop(tick, transport, MonotonicClock(spin_ns=spin_us * 1000), period_ns,
                feedback_deadline_ns=period_ns // 2, recorder=sink, rt=rt)
    thread = threading.Thread(target=loop.run, name="control-loop")
    print(f"check-latency: {args.duration:g} s at {args.period_us} us "
          f"({'idle' if args.idle else 'enabled, holding'}), null transport", flush=True)
    thread.start()
    try:
        if not args.idle:
            ok, msg = loop.submit(Command.ENABLE, timeout=5.0)
            if not ok:
                report("check-latency", f"enable refused: {msg} (measuring idle)")
        done = threading.Event()
        while thread.is_alive() and sink.n < n_cycles:
            done.wait(0.2)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
    finally:
        loop.abort()
        thread.join(10.0)
    n = sink.n
    lat = _percentiles(sink.lateness[:n])
    work = _percentiles(sink.work[:n])
    comp = _percentiles(sink.compute[:n])
    print(f"real time: {loop.rt_report.summary()}")
    print(f"state at the end: {loop.status()['state']}; cycles {n}, overruns {loop.overruns}, "
          f"periods skipped {loop.skipped}")
    print()
    print(f"{'(us)':<22}{'min':>9}{'p50':>9}{'p99':>9}{'p99.9':>9}{'max':>9}")
    for name, row in (("wake-up lateness", lat), ("cycle work (wake->RPDO)", work),
                      ("tick compute", comp)):
        print(f"{name:<22}" + "".join(f"{row[k]:>9.1f}" for k in ("min", "p50", "p99", "p99.9", "max")))
    print()
    print("\n".join(histogram_lines(sink.lateness[:n], args.bucket_us)))
    print()
    word, why = verdict(lat, work, loop.overruns, loop.skipped, float(args.period_us),
                        controller.safety.max_stall_s * 1e6)
    print(f"verdict: {word}: {why}")
    if not loop.rt_report.granted.get("fifo", True):
        print("note: SCHED_FIFO was refused; raise LimitRTPRIO (systemd) or rtprio in limits.conf")
    return EXIT_FAIL if word == "FAIL" else EXIT_OK
