"""`rtcontrol demo`: emulated drives + controller on the virtual bus, the paper's trajectory."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

HELP = "run the demo: drive emulator + controller on the virtual bus, paper trajectory, MCAP log, summary"
DEFAULT_TRAJECTORY = "configs/trajectories/paper_spiral_arc.toml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="configs", help="configuration directory (default: configs)")
    p.add_argument("--trajectory", default=DEFAULT_TRAJECTORY, help="trajectory file (TOML)")
    p.add_argument("--controller", choices=("p", "pd_ff", "predictive"),
                   help="override controller.toml's controller type")
    p.add_argument("--log-dir", default="logs/demo", help="where the MCAP log goes (default: logs/demo)")
    p.add_argument("--lockstep", action="store_true",
                   help="fake clock in lockstep with the emulator instead of real time")
    p.add_argument("--plot", metavar="DIR", help="also write the replay plots to DIR")
    p.add_argument("--timeout", type=float, default=120.0, help="give up after this many seconds")
    p.add_argument("--live", metavar="[HOST:]PORT",
                   help="serve the channels live over the Foxglove WebSocket protocol (HOST defaults "
                        "to 127.0.0.1); open ws://HOST:PORT in Foxglove")


def _wait(system: Any, pred: Any, timeout: float, what: str) -> None:
    from rtcontrol.runtime.events import State  # noqa: PLC0415

    end = time.monotonic() + timeout
    loop = system.loop
    while not pred(loop.io):
        if loop.io.state == State.SAFE_STOPPED or not system.thread.is_alive():
            raise RuntimeError(f"{what}: the controller stopped ({_reason(loop.io.reason)})")
        if time.monotonic() > end:
            raise RuntimeError(f"{what}: timed out after {timeout:g} s")
        time.sleep(0.01)


def _reason(code: int) -> str:
    from rtcontrol.runtime.events import REASON_TEXT, Reason  # noqa: PLC0415

    return REASON_TEXT.get(Reason(int(code)), str(code))


def _submit(system: Any, command: Any, arg: Any = None) -> None:
    ok, msg = system.loop.submit(command, arg, timeout=10.0)
    print(f"  {command.name.lower():<8} {'ok' if ok else 'REFUSED'}: {msg}", flush=True)
    if not ok:
        raise RuntimeError(f"{command.name.lower()} refused: {msg}")


def run(args: argparse.Namespace) -> int:
    import math  # noqa: PLC0415

    from rtcontrol.core.validate import ConfigError  # noqa: PLC0415
    from rtcontrol.runtime.events import State  # noqa: PLC0415
    from rtcontrol.runtime.live import LiveError, parse_address  # noqa: PLC0415
    from rtcontrol.runtime.replay import format_summary, read_log, summarize  # noqa: PLC0415
    from rtcontrol.runtime.tick import Command  # noqa: PLC0415
    from rtcontrol.system import System  # noqa: PLC0415

    try:
        if args.live:
            parse_address(args.live)
        system = System.from_config_dir(args.config, emulator=True, log_dir=args.log_dir,
                                        lockstep=args.lockstep, controller=args.controller,
                                        live=args.live)
    except ConfigError as exc:
        print(f"rtcontrol demo: configuration error: {exc}", file=sys.stderr)
        return 2
    except LiveError as exc:
        print(f"rtcontrol demo: {exc}", file=sys.stderr)
        return 2
    print(f"rtcontrol demo: emulator + controller on the virtual bus "
          f"({'lockstep' if args.lockstep else 'real time'}, controller "
          f"{system.controller_config.controller}, estimator {system.controller_config.estimator})",
          flush=True)
    rc = 0
    t0 = time.monotonic()
    log_dir = Path(args.log_dir)
    before = set(log_dir.glob("*.mcap"))
    try:
        system.start()
        assert system.loop is not None
        print(f"  real time: {system.loop.rt_report.summary() if system.loop.rt_report else ''}")
        if system.recorder is not None and system.recorder.live_address:
            print(f"  live: ws://{system.recorder.live_address} (Foxglove: open connection, "
                  "Foxglove WebSocket)", flush=True)
        _wait(system, lambda io: all(math.isfinite(v) for v in io.x_est) and io.cycle > 5, 20.0,
              "start-up pose")
        traj = system.load_trajectory(args.trajectory)
        print(f"  trajectory {args.trajectory}: {traj[0].duration:.3f} s")
        _submit(system, Command.ENABLE)
        _wait(system, lambda io: io.state == State.HOLDING, 20.0, "enable")
        _submit(system, Command.LOAD, traj)
        _submit(system, Command.START, system.start_arg())
        _wait(system, lambda io: io.state == State.MOVING, 5.0, "start")
        _wait(system, lambda io: io.state == State.HOLDING, args.timeout, "trajectory")
        time.sleep(0.2)  # a moment of holding at the end, in the log
        _submit(system, Command.DISABLE)
        _wait(system, lambda io: io.state == State.IDLE, 10.0, "disable")
    except (RuntimeError, ConfigError) as exc:
        print(f"rtcontrol demo: {exc}", file=sys.stderr)
        rc = 1
    finally:
        problems = system.shutdown()
        for p in problems:
            print(f"  shutdown: {p}", file=sys.stderr)
    print(f"  run took {time.monotonic() - t0:.1f} s")
    log_files = sorted(set(log_dir.glob("*.mcap")) - before)
    if not log_files:
        print("rtcontrol demo: no log was written", file=sys.stderr)
        return rc or 1
    for f in log_files:
        log = read_log(f)
        print(f"\nlog: {f}")
        print(format_summary(summarize(log)))
        if args.plot:
            from rtcontrol.runtime.replay import plot  # noqa: PLC0415

            for png in plot(log, args.plot):
                print(f"  plot: {png}")
    return rc
