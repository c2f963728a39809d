"""A lockstep run whose commands come at cycles fixed by the run itself, so it repeats bit for bit.

The operator's commands (LOAD, ENABLE, START, DISABLE, SHUTDOWN) are issued from the loop thread
by `Loop.script` when the state the last cycle reached asks for them, never on a wall-clock wait:
two runs of the same configuration write the same records (up to the wall-clock fields), whatever
the machine's speed, and whether the per-cycle modules run compiled or pure.

    python -m rtcontrol.scripted_run --log-dir DIR [--controller p] [--trajectory FILE] [--config DIR]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rtcontrol.config import load_config_dir
from rtcontrol.runtime.events import State
from rtcontrol.runtime.tick import Command
from rtcontrol.system import System

PACKAGE_CONFIGS = Path(__file__).resolve().parent / "configs"
PAPER = PACKAGE_CONFIGS / "trajectories" / "paper_spiral_arc.toml"
# fields that depend on the machine, not on the computation (and `cycle`: the runs are compared
# from their LOAD command on)
WALL_FIELDS = ("cycle", "t_ns", "wall_ns", "phase_ns", "compute_ns", "lateness_ns")


class Script:
    """LOAD as soon as the tick has a start-up pose and all four drives answer; ENABLE next
    (again every 50 cycles while it is refused); START once HOLDING; DISABLE `hold_cycles` after
    the motion; SHUTDOWN once IDLE, on a safe stop, or after `max_cycles`."""

    def __init__(self, system: System, trajectory: Path, hold_cycles: int = 100,
                 max_cycles: int = 200_000) -> None:
        self.system = system
        self.trajectory = trajectory
        self.hold_cycles = hold_cycles
        self.max_cycles = max_cycles
        self.step = 0
        self.at = 0

    def __call__(self, cycle: int, io: Any) -> tuple[Command, Any] | None:
        st = io.state
        if cycle >= self.max_cycles and self.step < 7:
            self.step = 7
            return Command.SHUTDOWN, None
        # counted from the first answered cycle: how many SYNCs the drives miss while the
        # emulator's start-up completes depends on its thread's timing, not on the computation
        fresh = io.fresh
        if self.step == 0 and io.initialised and fresh[0] and fresh[1] and fresh[2] and fresh[3]:
            self.step, self.at = 1, cycle
            return Command.LOAD, self.system.load_trajectory(self.trajectory)
        if self.step == 1 and st == State.ENABLING:
            self.step = 2
        if self.step == 1 and io.initialised and cycle - self.at >= 1 and (cycle - self.at) % 50 == 1:
            return Command.ENABLE, None
        if self.step == 2 and st == State.HOLDING:
            self.step = 3
            return Command.START, self.system.start_arg()
        if self.step == 3 and st == State.MOVING:
            self.step = 4
        if self.step == 4 and st == State.HOLDING and io.traj_phase == 0:
            self.step, self.at = 5, cycle
        if self.step == 5 and cycle - self.at >= self.hold_cycles:
            self.step = 6
            return Command.DISABLE, None
        if self.step == 6 and st == State.IDLE:
            self.step = 7
            return Command.SHUTDOWN, None
        if st == State.SAFE_STOPPED and self.step < 7:
            self.step = 7
            return Command.SHUTDOWN, None
        return None


def run(log_dir: Path, *, config: Path = PACKAGE_CONFIGS, controller: str | None = None,
        trajectory: Path = PAPER, hold_cycles: int = 100, timeout: float = 600.0,
        on_start: Callable[[System], None] | None = None) -> Path:
    """One scripted lockstep run with the in-process emulator; returns the MCAP log written.
    `on_start(system)` runs once the system is up (benchmarks attach their probes there)."""
    app = load_config_dir(config)
    log_dir.mkdir(parents=True, exist_ok=True)
    before = set(log_dir.glob("*.mcap"))
    system = System(app, emulator=True, lockstep=True, log_dir=log_dir, controller=controller)
    system.script = Script(system, trajectory, hold_cycles)
    system.start()
    try:
        if on_start is not None:
            on_start(system)
        if not system.wait_finished(timeout):
            raise RuntimeError(f"scripted run did not finish within {timeout:g} s")
    finally:
        problems = system.shutdown()
    if problems:
        raise RuntimeError("; ".join(problems))
    logs = sorted(set(log_dir.glob("*.mcap")) - before)
    if len(logs) != 1:
        raise RuntimeError(f"expected one log in {log_dir}, found {len(logs)}")
    return logs[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rtcontrol.scripted_run", description=__doc__.splitlines()[0])
    ap.add_argument("--log-dir", type=Path, required=True)
    ap.add_argument("--config", type=Path, default=PACKAGE_CONFIGS)
    ap.add_argument("--controller", choices=("p", "pd_ff", "predictive"))
    ap.add_argument("--trajectory", type=Path, default=PAPER)
    ap.add_argument("--hold-cycles", type=int, default=100)
    a = ap.parse_args(argv)
    try:
        log = run(a.log_dir, config=a.config, controller=a.controller, trajectory=a.trajectory,
                  hold_cycles=a.hold_cycles)
    except Exception as exc:  # noqa: BLE001 - one line for the caller
        print(f"scripted run: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print(log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
