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
# from their ENABLE on, which comes after a start-up of varying length)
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


# A period other than 2 ms: what scales with it (the rest is in seconds or milliseconds of
# supervision that do not depend on the period). key -> value as a function of the period in us.
PERIOD_KEYS: dict[str, tuple[str, Callable[[int], str]]] = {
    "period_us": ("bus.toml", lambda us: str(us)),
    "feedback_deadline_us": ("bus.toml", lambda us: str(us // 2)),
    "sync_window_us": ("bus.toml", lambda us: str(us * 9 // 10)),
    "interpolation_period_ms": ("bus.toml", lambda us: str(max(1, round(us / 1000)))),
    "tpdo2_every": ("bus.toml", lambda us: str(max(1, min(240, round(20_000 / us))))),  # ~20 ms
    "period_s": ("controller.toml", lambda us: repr(us * 1e-6)),
    "late_wake_s": ("controller.toml", lambda us: repr(us * 0.25e-6)),
    "max_missed_feedback": ("controller.toml", lambda us: str(max(1, round(4000 / us)))),  # ~4 ms
}


def write_period_config(src: Path, dst: Path, period_us: int) -> Path:
    """A copy of the configuration directory `src` at another loop period, in `dst`."""
    import re  # noqa: PLC0415
    import shutil  # noqa: PLC0415

    if not 250 <= period_us <= 10_000:
        raise ValueError(f"period {period_us} us outside 250..10000 us")
    shutil.copytree(src, dst, dirs_exist_ok=True)
    for key, (fname, value) in PERIOD_KEYS.items():
        f = dst / fname
        text = f.read_text()
        v = value(period_us)
        new, n = re.subn(rf"^(\s*{key}\s*=\s*)[^#\n]*?(\s*(#.*)?)$",
                         lambda m: m.group(1) + v + m.group(2), text, count=1, flags=re.M)  # noqa: B023
        if n != 1:
            raise ValueError(f"{fname}: no key {key} to scale")
        f.write_text(new)
    load_config_dir(dst)   # the result must be a valid configuration
    return dst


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
    ap.add_argument("--period-us", type=int, help="run at this loop period (a scaled copy of --config)")
    ap.add_argument("--write-config", type=Path, metavar="DIR",
                    help="with --period-us: only write the scaled configuration to DIR")
    a = ap.parse_args(argv)
    if a.period_us:
        import tempfile  # noqa: PLC0415

        dst = a.write_config or Path(tempfile.mkdtemp(prefix="rtcontrol-period-"))
        try:
            a.config = write_period_config(a.config, dst, a.period_us)
        except (ValueError, OSError) as exc:
            print(f"scripted run: {exc}", file=sys.stderr)
            return 2
        if a.write_config:
            print(dst)
            return 0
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
