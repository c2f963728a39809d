"""`ctl jog`: what a jog costs the tick, and how far it runs on after the last renewal.

The tick runs against the emulator's mechanism driven directly (no CAN, no loop): per-cycle
compute of `Tick.step` while holding, while following a trajectory and while jogging (the jog
checks two poses per cycle), measured interleaved in one run so that the machine's load hits all
three alike; then, per jog speed, the reference's and the platform's travel from the last
renewal to rest against the bound v * deadman + v^2 / (2 a_brake).

    tools/bench jog
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np

from rtcontrol.config import load_config_dir
from rtcontrol.drivers.emulator.mechanism import Mechanism
from rtcontrol.runtime.events import Command, State
from rtcontrol.runtime.io import DriveRequest, DriveState
from rtcontrol.runtime.record import TickIO
from rtcontrol.runtime.tick import Tick
from rtcontrol.trajectory_file import load_trajectory

ROOT = Path(__file__).resolve().parents[2]
APP = load_config_dir(ROOT / "configs")
TS = APP.controller.period_s
CPR = APP.robot.drive.counts_per_rev
RENEW = 25


class Run:
    """One tick and its plant, stepped a cycle at a time."""

    def __init__(self) -> None:
        self.tick = Tick(APP.robot, APP.controller)
        self.mech = Mechanism(APP.robot, APP.robot.home)
        self.io = TickIO()
        self.states = [DriveState.SWITCH_ON_DISABLED] * 4
        self.tau = [0.0] * 4
        self.k = 0

    def step(self, command: int = 0, payload=None, jog=(0.0, 0.0, 0.0)) -> int:
        io, tick = self.io, self.tick
        self.k += 1
        io.cycle = self.k
        io.t_ns = self.k * round(TS * 1e9)
        io.q1M[:] = [round(q * CPR / (2 * math.pi)) * 2 * math.pi / CPR for q in self.mech.q]
        io.fresh[:] = [1, 1, 1, 1]
        io.drive_state[:] = [int(s) for s in self.states]
        io.command = int(command)
        io.payload = payload
        io.jog_request[:] = list(jog)
        t0 = time.perf_counter_ns()
        tick.step(io)
        dt = time.perf_counter_ns() - t0
        if io.request == DriveRequest.ENABLE:
            self.states = [DriveState.OPERATION_ENABLED] * 4
        elif io.request in (DriveRequest.DISABLE, DriveRequest.QUICK_STOP):
            self.states = [DriveState.SWITCH_ON_DISABLED] * 4
        self.mech.step(self.tau, TS)
        self.tau = list(io.tau_cmd) if self.states[0] == DriveState.OPERATION_ENABLED else [0.0] * 4
        return dt

    def enable(self) -> None:
        self.step()
        self.step(Command.ENABLE)
        while self.io.state != State.HOLDING:
            self.step()
        for _ in range(50):
            self.step()


def compute_table(cycles: int = 3000) -> None:
    traj = load_trajectory(ROOT / "configs/trajectories/line_arc.toml", TS)
    hold, follow, jog = Run(), Run(), Run()
    for r in (hold, follow, jog):
        r.enable()
    follow.step(Command.LOAD, traj)
    follow.step(Command.START, follow.tick.plan_move(follow.tick.s.x_hold, traj.start))
    times: dict[str, list[int]] = {"holding": [], "trajectory": [], "jogging": []}
    speed = APP.controller.jog.speed
    for i in range(cycles):
        times["holding"].append(hold.step())
        if follow.io.state == State.MOVING:
            times["trajectory"].append(follow.step())
        # a jog back and forth along x, renewed every 50 ms, reversed every 2 s
        v = speed if (i // 1000) % 2 == 0 else -speed
        cmd = Command.JOG if i % RENEW == 0 else 0
        dt = jog.step(cmd, jog=(v, 0.0, 0.0) if cmd else (0.0, 0.0, 0.0))
        if jog.io.state == State.MOVING:
            times["jogging"].append(dt)
    print(f"Tick.step compute, us (interleaved; load average {os.getloadavg()[0]:.1f})\n")
    print(f"| {'state':<12} | {'cycles':>6} | {'median':>7} | {'p90':>7} | {'p99':>7} |")
    print(f"|{'-' * 14}|{'-' * 7}:|{'-' * 8}:|{'-' * 8}:|{'-' * 8}:|")
    for name, t in times.items():
        a = np.array(t) / 1e3
        print(f"| {name:<12} | {len(a):>6} | {np.median(a):>7.0f} | {np.percentile(a, 90):>7.0f} | "
              f"{np.percentile(a, 99):>7.0f} |")


def stop_table() -> None:
    cfg = APP.controller
    a = cfg.safety.braking_deceleration
    window = round(cfg.jog.deadman_s / TS)
    print(f"\nRun-on after the last renewal (deadman {cfg.jog.deadman_s:g} s, braking {a:g} m/s^2), mm\n")
    print("bound: v deadman + v^2 / (2 a) + a Ts^2 / 8 (the last term from the discrete ramp)\n")
    print(f"| {'v m/s':>6} | {'bound':>7} | {'reference':>9} | {'platform':>8} |")
    print(f"|{'-' * 7}:|{'-' * 8}:|{'-' * 10}:|{'-' * 9}:|")
    for v in (0.005, 0.01, cfg.jog.speed):
        r = Run()
        r.enable()
        for i in range(12 * RENEW):
            r.step(Command.JOG if i % RENEW == 0 else 0, jog=(v, 0.0, 0.0) if i % RENEW == 0 else (0, 0, 0))
        ref0, true0 = r.io.x_ref[0], float(r.mech.X[0])
        r.step(Command.JOG, jog=(v, 0.0, 0.0))        # the last renewal
        while r.io.state == State.MOVING:
            r.step()
        ref_end = r.io.x_ref[0]
        for _ in range(400):
            r.step()
        bound = window * v * TS + v * v / (2 * a) + a * TS * TS / 8
        print(f"| {v:>6g} | {bound * 1e3:>7.4f} | {(ref_end - ref0) * 1e3:>9.4f} | "
              f"{(float(r.mech.X[0]) - true0) * 1e3:>8.4f} |")


def main(argv: list[str]) -> int:
    compute_table()
    stop_table()
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
