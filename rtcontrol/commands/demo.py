"""`rtcontrol demo`: emulated drives + controller on the virtual bus, the paper's trajectory."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

from rtcontrol.commands.common import add_config_argument, config_dir, output_dir, require_plotting
from rtcontrol.configdir import DEFAULT_TRAJECTORY, default_file
from rtcontrol.exitcodes import CommandError, ExitCode, report

HELP = "run the demo: drive emulator + controller on the virtual bus, paper trajectory, MCAP log, summary"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    p.add_argument("--trajectory", type=Path, metavar="FILE",
                   help=f"trajectory file (TOML; default: {DEFAULT_TRAJECTORY} of the configuration)")
    p.add_argument("--controller", choices=("p", "pd_ff", "predictive"),
                   help="override controller.toml's controller type")
    p.add_argument("--log-dir", default="logs/demo", help="where the MCAP log goes (default: logs/demo)")
    p.add_argument("--lockstep", action="store_true",
                   help="fake clock in lockstep with the emulator instead of real time")
    p.add_argument("--drive-profile", metavar="NAME",
                   help="drives of this profile (configs/drives/NAME.toml): the emulator impersonates "
                   "it and the controller starts it up as such")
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
            raise CommandError(ExitCode.REFUSED,
                               f"{what}: the controller stopped ({_reason(loop.io.reason)})")
        if time.monotonic() > end:
            why = getattr(system.tick, "startup_reason", "") if what == "start-up pose" else ""
            raise CommandError(ExitCode.INTERNAL,
                               f"{what}: timed out after {timeout:g} s" + (f": {why}" if why else ""))
        time.sleep(0.01)


def _reason(code: int) -> str:
    from rtcontrol.runtime.events import REASON_TEXT, Reason  # noqa: PLC0415

    return REASON_TEXT.get(Reason(int(code)), str(code))


def _submit(system: Any, command: Any, arg: Any = None) -> None:
    ok, msg = system.loop.submit(command, arg, timeout=10.0)
    print(f"  {command.name.lower():<8} {'ok' if ok else 'REFUSED'}: {msg}", flush=True)
    if not ok:
        raise CommandError(ExitCode.REFUSED, f"{command.name.lower()} refused: {msg}")


def run(args: argparse.Namespace) -> int:
    from rtcontrol.checker import check  # noqa: PLC0415
    from rtcontrol.config import load_config_dir  # noqa: PLC0415
    from rtcontrol.core.trajectory_check import format_violations  # noqa: PLC0415
    from rtcontrol.core.validate import ConfigError  # noqa: PLC0415
    from rtcontrol.runtime.events import Command, State  # noqa: PLC0415
    from rtcontrol.runtime.live import LiveError, parse_address  # noqa: PLC0415
    from rtcontrol.runtime.replay import format_summary, read_log, summarize  # noqa: PLC0415
    from rtcontrol.system import System  # noqa: PLC0415
    from rtcontrol.trajectory_file import load_trajectory  # noqa: PLC0415

    # Everything the run needs is checked before the system starts: nothing is written on bad input.
    if args.live:
        try:
            parse_address(args.live)
        except LiveError as exc:
            raise CommandError(ExitCode.USAGE, str(exc)) from None
    if args.timeout <= 0 or not math.isfinite(args.timeout):
        raise CommandError(ExitCode.USAGE, f"--timeout must be positive seconds, got {args.timeout}")
    if args.plot:
        require_plotting()
    cfg_dir = config_dir(args)
    app = load_config_dir(cfg_dir.path)
    trajectory = default_file(args.trajectory, DEFAULT_TRAJECTORY, cfg_dir)
    planned = load_trajectory(trajectory, app.controller.period_s)   # readable, plannable
    violations = check(app.robot, planned)
    if violations:
        raise CommandError(ExitCode.REFUSED, format_violations(violations, planned.name or trajectory.name))
    if args.plot:
        output_dir(args.plot, "--plot")
    log_dir = output_dir(args.log_dir, "--log-dir")
    system = System(app, emulator=True, log_dir=log_dir, lockstep=args.lockstep,
                    controller=args.controller, drive_profile=args.drive_profile, live=args.live)
    print(f"rtcontrol demo: emulator + controller on the virtual bus "
          f"({'lockstep' if args.lockstep else 'real time'}, controller "
          f"{system.controller_config.controller}, estimator {system.controller_config.estimator}"
          + (f", drives {args.drive_profile}" if args.drive_profile else "") + ")",
          flush=True)
    rc = 0
    t0 = time.monotonic()
    before = set(log_dir.glob("*.mcap"))
    try:
        try:
            system.start()
        except ConfigError as exc:   # --live: the address cannot be served
            raise CommandError(ExitCode.CONFIG, str(exc)) from None
        assert system.loop is not None
        print(f"  real time: {system.loop.rt_report.summary() if system.loop.rt_report else ''}")
        if system.recorder is not None and system.recorder.live_address:
            print(f"  live: ws://{system.recorder.live_address} (Foxglove: open connection, "
                  "Foxglove WebSocket)", flush=True)
        _wait(system, lambda io: all(math.isfinite(v) for v in io.x_est) and io.cycle > 5, 20.0,
              "start-up pose")
        traj = system.load_trajectory(trajectory)
        print(f"  trajectory {trajectory}: {traj[0].duration:.3f} s")
        _submit(system, Command.ENABLE)
        _wait(system, lambda io: io.state == State.HOLDING, 20.0, "enable")
        _submit(system, Command.LOAD, traj)
        _submit(system, Command.START, system.start_arg())
        _wait(system, lambda io: io.state == State.MOVING, 5.0, "start")
        _wait(system, lambda io: io.state == State.HOLDING, args.timeout, "trajectory")
        time.sleep(0.2)  # a moment of holding at the end, in the log
        _submit(system, Command.DISABLE)
        _wait(system, lambda io: io.state == State.IDLE, 10.0, "disable")
    except ConfigError as exc:   # the trajectory or the move to its start refused by the checks
        report("demo", exc)
        rc = ExitCode.REFUSED
    except CommandError as exc:  # the controller stopped, a command was refused, a step timed out
        report("demo", exc)
        rc = exc.code
    finally:
        problems = system.shutdown()
        for p in problems:
            print(f"  shutdown: {p}", file=sys.stderr)
    print(f"  run took {time.monotonic() - t0:.1f} s")
    log_files = sorted(set(log_dir.glob("*.mcap")) - before)
    if not log_files:
        report("demo", "no log was written")
        return rc or ExitCode.INTERNAL
    for f in log_files:
        log = read_log(f)
        print(f"\nlog: {f}")
        print(format_summary(summarize(log)))
        if args.plot:
            from rtcontrol.runtime.replay import plot  # noqa: PLC0415

            for png in plot(log, args.plot):
                print(f"  plot: {png}")
    return rc
