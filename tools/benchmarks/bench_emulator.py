"""Drive-emulator benchmark: cost per 2 ms period and the margin left for a controller in the
same process.

    tools/bench emulator      # or: python tools/benchmarks/bench_emulator.py [--cycles N]

Four drives are configured over SDO as design.md section 3 prescribes (TPDO1/TPDO2/RPDO1,
mode 10), enabled, and driven in real time at Ts = 2 ms on python-can's virtual bus by a minimal
controller in the main thread of this process: SYNC, wait for the four TPDO1, four RPDO1 with a
small zero-mean torque pattern (the robot moves a millimetre or so), sleep to the next absolute
deadline. The emulator thread runs the real mechanism (RK4, robot.toml). Measured:
- mechanism step alone (called directly),
- the emulator's SYNC processing (physics + four drives' TPDOs + RPDO latch),
- the emulator's whole cost per period (every frame it handles: SYNC, RPDOs, heartbeats),
- the controller's view: SYNC sent -> last TPDO1 received (includes the GIL hand-over).
Times are microseconds in this CPython process; they measure, they do not judge.
"""

from __future__ import annotations

import argparse
import gc
import math
import pathlib
import struct
import sys
import time
import tomllib
from typing import Any

ROOT = pathlib.Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import can  # noqa: E402
import canopen  # noqa: E402

from rtcontrol.core.geometry import RobotParams  # noqa: E402
from rtcontrol.drivers.emulator import EDS_PATH, Emulator, EmulatorConfig  # noqa: E402
from rtcontrol.drivers.emulator.mechanism import Mechanism  # noqa: E402

TS = 0.002


def pct(values: list[int], p: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(p * len(v)))] / 1e3


def configure(channel: str) -> None:
    """The start-up of design.md 3 over SDO (canopen client), then NMT start."""
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(interface="virtual", channel=channel)
    try:
        for n in (1, 2, 3, 4):
            node = canopen.RemoteNode(n, str(EDS_PATH))
            net.add_node(node)
            sdo = node.sdo
            sdo.RESPONSE_TIMEOUT = 5.0
            sdo[0x1006].raw = 0
            sdo[0x1019].raw = 16
            sdo[0x1006].raw = 2000
            sdo[0x1007].raw = 1800
            for comm, mapping, cob, entries, ttype in (
                    (0x1800, 0x1A00, 0x180 + n, [0x60410010, 0x60640020, 0x60770010], 1),
                    (0x1801, 0x1A01, 0x280 + n, [0x606C0020, 0x603F0010, 0x60610008], 10),
                    (0x1400, 0x1600, 0x200 + n, [0x60400010, 0x60710010], 1)):
                sdo[comm][1].raw = 0x80000000 | cob
                sdo[mapping][0].raw = 0
                for i, e in enumerate(entries, 1):
                    sdo[mapping][i].raw = e
                sdo[mapping][0].raw = len(entries)
                sdo[comm][2].raw = ttype
                sdo[comm][1].raw = cob
            sdo[0x1017].raw = 50
            sdo[0x6060].raw = 10
        net.send_message(0x000, bytes([0x01, 0x00]))
    finally:
        net.disconnect()


def run_loop(bus: can.BusABC, cycles: int, amplitude: int) -> tuple[list[int], list[int], int, int]:
    """Real-time controller stand-in; returns (response ns per cycle, lateness ns, missing TPDO1,
    skipped periods). A wake-up later than one period skips the periods missed (no catching up)."""
    response: list[int] = []
    lateness: list[int] = []
    missing = 0
    skipped = 0
    t_next = time.monotonic_ns() + 5_000_000
    counter = 0
    for k in range(cycles):
        while (now := time.monotonic_ns()) < t_next:
            time.sleep(max(0.0, (t_next - now) * 1e-9 - 0.0001))
        lateness.append(now - t_next)
        if now - t_next > TS * 1e9:
            lost = int((now - t_next) // int(TS * 1e9))
            skipped += lost
            t_next += lost * int(TS * 1e9)
        counter = counter % 16 + 1
        t0 = time.monotonic_ns()
        bus.send(can.Message(arbitration_id=0x080, data=bytes([counter]), is_extended_id=False))
        seen: set[int] = set()
        deadline = t0 + 1_500_000
        while len(seen) < 4:
            m = bus.recv(max(0.0, (deadline - time.monotonic_ns()) * 1e-9))
            if m is None:
                break
            if 0x181 <= m.arbitration_id <= 0x184:
                seen.add(m.arbitration_id)
        if len(seen) == 4:
            response.append(time.monotonic_ns() - t0)
        else:
            missing += 4 - len(seen)
        cw = 0x06 if k < 3 else 0x07 if k < 6 else 0x0F
        for i in range(4):
            tau = int(amplitude * math.sin(2 * math.pi * 2.0 * k * TS + i * math.pi / 2))
            bus.send(can.Message(arbitration_id=0x201 + i, data=struct.pack("<Hh", cw, tau),
                                 is_extended_id=False))
        t_next += int(TS * 1e9)
    return response, lateness, missing, skipped


def sync_direct(cycles: int = 3000, period_ns: int = 2_000_000,
                stages: Any = None, cpu: list[int] | None = None,
                fixed: list[int] | None = None) -> list[int]:
    """The emulator's work for one period driven from this thread, no emulator thread and so no
    interpreter-lock hand-over: the drives' timers, one SYNC (TPDOs sent, RPDOs latched, physics)
    and four RPDO1, ns per period. The drives are configured and enabled as in `main`; the TPDOs
    go to one other bus object on the channel (the virtual bus copies each frame once), drained
    outside the timed part. With `stages`, the emulator's stage clock runs too (its marks cost
    time of their own: time the whole period without it). With `cpu`, each period's CPU time
    of this thread is appended to it as well (time.thread_time_ns, a system call of ~1.4 us here
    on each side): the period without the time the thread was not running (preempted). With
    `fixed`, after each period one mechanism step on the same state and torques (reset before
    each) is timed into it: a fixed input repeated between the periods, the machine's own spread
    for comparison with the period's."""
    params = RobotParams.from_dict(tomllib.loads((ROOT / "configs/robot.toml").read_text()))
    channel = f"bench-emulator-direct-{time.monotonic_ns()}"
    emu = Emulator(params, EmulatorConfig.from_toml(ROOT / "configs/emulator.toml"),
                   lambda: can.Bus(interface="virtual", channel=channel))
    emu.start()
    bus = can.Bus(interface="virtual", channel=channel)
    out: list[int] = []
    try:
        configure(channel)
        emu.go_inline()
        emu.pump()
        while bus.recv(0) is not None:
            pass
        if stages is not None:
            emu.stage_cost_ns = stages
        # as the loop's real-time set-up does (runtime/loop.py): what start-up made is frozen,
        # the collector walks only what the periods allocate
        gc.collect()
        gc.freeze()
        t = time.monotonic_ns()
        sync = can.Message(arbitration_id=0x080, data=b"\x01", is_extended_id=False)
        perf = time.perf_counter_ns
        thread_ns = time.thread_time_ns
        ref = Mechanism(params, params.home, substeps=emu.cfg.substeps, friction=emu.cfg.friction)
        X0, tau0 = list(params.home), [0.02, -0.01, 0.015, -0.02]
        fixed_out: list[int] = []
        cpu_out: list[int] = []
        for k in range(cycles):
            t += period_ns
            sync.data[0] = k % 16 + 1
            cw = 0x06 if k < 3 else 0x07 if k < 6 else 0x0F
            rpdos = [can.Message(arbitration_id=0x201 + i, is_extended_id=False,
                                 data=struct.pack("<Hh", cw, int(20 * math.sin(0.01 * k + i))))
                     for i in range(4)]
            c0 = thread_ns() if cpu is not None else 0
            t0 = perf()
            emu._handle_at(sync, t)
            for m in rpdos:
                emu._handle_at(m, t + period_ns // 4)
            out.append(perf() - t0)
            if cpu is not None:
                cpu_out.append(thread_ns() - c0)
            if fixed is not None:
                ref.set_state(X0, (0.01, 0.0, 0.0))
                f0 = perf()
                ref.step(tau0, period_ns * 1e-9)
                fixed_out.append(perf() - f0)
            while bus.recv(0) is not None:
                pass
    finally:
        gc.unfreeze()
        emu.stop()
        bus.shutdown()
    if stages is not None:
        for s in stages.samples:
            del s[:50]
    if cpu is not None:
        cpu.extend(cpu_out[50:])
    if fixed is not None:
        fixed.extend(fixed_out[50:])
    return out[50:]


def stage_table(cycles: int) -> list[tuple[str, list[int]]]:
    """(stage, ns per period) of `sync_direct` with the emulator's stage clock, the whole period
    first (timed in the same run, stage marks included)."""
    # here, not at the top: sync_direct also times trees without the stage clock (A/B runs)
    from rtcontrol.drivers.emulator.stageclock import NAMES as STAGE_NAMES  # noqa: PLC0415
    from rtcontrol.drivers.emulator.stageclock import StageClock  # noqa: PLC0415

    stages = StageClock()
    whole = sync_direct(cycles, stages=stages)
    return [("whole period (with the stage marks)", whole),
            *((f"  {name}", vals) for name, vals in zip(STAGE_NAMES, stages.samples, strict=True))]


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_emulator", description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=1500, help="2 ms periods to run (default 1500 = 3 s)")
    ap.add_argument("--amplitude", type=int, default=20, help="torque pattern, per mille (default 20)")
    args = ap.parse_args(argv)
    params = RobotParams.from_dict(tomllib.loads((ROOT / "configs/robot.toml").read_text()))

    substeps = tomllib.loads((ROOT / "configs/emulator.toml").read_text())["mechanism"]["substeps"]
    mech = Mechanism(params, params.home, substeps=substeps)
    step_ns = []
    for k in range(500):
        tau = [0.05 * math.sin(0.01 * k + i) for i in range(4)]
        t0 = time.perf_counter_ns()
        mech.step(tau, TS)
        step_ns.append(time.perf_counter_ns() - t0)

    channel = f"bench-emulator-{time.monotonic_ns()}"
    emu = Emulator(params, EmulatorConfig.from_toml(ROOT / "configs/emulator.toml"),
                   lambda: can.Bus(interface="virtual", channel=channel))
    emu.sync_cost_ns = []
    emu.period_cost_ns = []
    emu.physics_cost_ns = []
    emu.start()
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        configure(channel)
        while bus.recv(0) is not None:
            pass
        emu.sync_cost_ns.clear()
        emu.period_cost_ns.clear()
        emu.physics_cost_ns.clear()
        response, lateness, missing, skipped = run_loop(bus, args.cycles, args.amplitude)
    finally:
        emu.stop()
        bus.shutdown()
    sync_ns = emu.sync_cost_ns[10:]
    period_ns = emu.period_cost_ns[10:]
    physics_ns = emu.physics_cost_ns[10:]
    protocol_ns = [a - b for a, b in zip(emu.sync_cost_ns[-len(physics_ns):], physics_ns, strict=True)]
    X, _ = emu.true_pose()

    period_us = TS * 1e6
    rows = [
        (f"mechanism.step (RK4, {substeps} sub-step(s))", step_ns),
        ("emulator SYNC processing", sync_ns),
        ("  of which mechanism.step", physics_ns),
        ("  of which the four drives (SYNC - step)", protocol_ns),
        ("emulator cost per period (all frames)", period_ns),
        ("controller: SYNC -> 4th TPDO1", response),
        ("controller wake-up lateness", lateness),
    ]
    print(f"{args.cycles} periods of {period_us:.0f} us on the virtual bus, real time, one process")
    print(f"{'quantity':40s} {'median us':>10s} {'p99 us':>10s} {'max us':>10s} {'n':>6s}")
    for name, vals in rows:
        if vals:
            print(f"{name:40s} {pct(vals, 0.5):10.1f} {pct(vals, 0.99):10.1f} {max(vals) / 1e3:10.1f} "
                  f"{len(vals):6d}")
    if period_ns:
        med, p99 = pct(period_ns, 0.5), pct(period_ns, 0.99)
        print(f"\nemulator share of the period: median {100 * med / period_us:.1f} %, p99 "
              f"{100 * p99 / period_us:.1f} % (goal < 25 %); margin left for the controller: "
              f"median {period_us - med:.0f} us, p99 {period_us - p99:.0f} us")
    loadavg = pathlib.Path("/proc/loadavg")
    load = loadavg.read_text().split()[0] if loadavg.exists() else "?"
    print(f"periods skipped by late wake-ups: {skipped}; load average during the run: {load}")
    print(f"missing TPDO1: {missing}; mechanism stops: {emu.mechanism_errors}; "
          f"final pose x={X[0] * 1e3:.3f} mm y={X[1] * 1e3:.3f} mm psi={X[2] * 1e3:.3f} mrad")
    direct = sync_direct(1500)
    print(f"\nemulator period driven directly (timers + SYNC + 4 RPDO1, one thread): median "
          f"{pct(direct, 0.5):.1f} us, p99 {pct(direct, 0.99):.1f} us "
          f"({100 * pct(direct, 0.5) / 1000:.1f} % of a 1 ms period)")
    cpu: list[int] = []
    fixed: list[int] = []
    again = sync_direct(1500, cpu=cpu, fixed=fixed)
    print("the same again, with its thread CPU time and a fixed input repeated between the periods:")
    for name, vals in (("period, wall", again), ("period, thread CPU time", cpu),
                       ("one mechanism step, same input each time", fixed)):
        print(f"  {name:42s} median {pct(vals, 0.5):7.1f} us, p99 {pct(vals, 0.99):7.1f} us, "
              f"p99/median {pct(vals, 0.99) / pct(vals, 0.5):4.2f}")
    print(f"\nthe same, per stage (stage clock on; medians do not add up to the whole's), load "
          f"{pathlib.Path('/proc/loadavg').read_text().split()[0] if loadavg.exists() else '?'}")
    print(f"{'stage':40s} {'median us':>10s} {'p99 us':>10s} {'mean us':>10s}")
    for name, vals in stage_table(1500):
        mean = sum(vals) / len(vals) / 1e3
        print(f"{name:40s} {pct(vals, 0.5):10.1f} {pct(vals, 0.99):10.1f} {mean:10.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
