"""`rtcontrol emulate`: four emulated CiA 402 drives and the robot's mechanism on a CAN bus, as a
separate process (e.g. on vcan0 next to `rtcontrol run`). Runs until SIGTERM or SIGINT (exit 0)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rtcontrol.configdir import default_file, resolve
from rtcontrol.exitcodes import CommandError, ExitCode, report

HELP = "run the drive emulator (four CiA 402 drives + robot physics) on a python-can bus"

EXIT_CONFIG = ExitCode.CONFIG
EXIT_BUS = ExitCode.BUS
EXIT_FAILED = ExitCode.INTERNAL


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--interface", help="python-can interface (default: emulator.toml [bus], "
                        "e.g. socketcan, virtual, pcan)")
    parser.add_argument("--channel", help="bus channel, e.g. vcan0 (default: emulator.toml [bus])")
    parser.add_argument("--bitrate", type=int, help="bit/s, for interfaces that set it (not socketcan)")
    parser.add_argument("--config", type=Path, metavar="DIR|FILE",
                        help="configuration directory (its emulator.toml and robot.toml), or an "
                             "emulator.toml file (default: $RTCONTROL_CONFIG, else the packaged defaults)")
    parser.add_argument("--robot", type=Path, metavar="FILE",
                        help="robot.toml (default: the one of the configuration)")
    parser.add_argument("--faults", metavar="FILE", help="TOML fault script ([[fault]] tables)")
    parser.add_argument("--fault", metavar="SPEC", action="append", default=[],
                        help="one fault, kind:key=value,... e.g. tpdo_drop:node=2,cycle=500,cycles=3 "
                        "(repeatable; kinds in drivers/emulator/faults.py)")
    parser.add_argument("--truth", metavar="FILE", help="write the true pose per SYNC to this CSV file")
    parser.add_argument("--quiet", action="store_true", help="no status line at the end")


def run(args: argparse.Namespace) -> int:
    import signal
    import threading

    import can

    from rtcontrol.core.validate import ConfigError
    from rtcontrol.drivers.emulator import Emulator, EmulatorConfig, load_fault_file, parse_cli_fault
    from rtcontrol.robot import Robot

    # --config names a directory, or (as before) the emulator.toml file itself
    given = args.config
    emulator_file = given if given is not None and given.is_file() else None
    cfg_dir = resolve(given.parent if emulator_file is not None else given)
    try:
        robot = Robot.from_toml(default_file(args.robot, "robot.toml", cfg_dir)).params
        cfg = EmulatorConfig.from_toml(emulator_file or cfg_dir.file("emulator.toml"))
        faults = list(load_fault_file(args.faults)) if args.faults else []
        faults += [parse_cli_fault(text) for text in args.fault]
        interface = args.interface or cfg.interface
        channel = args.channel or cfg.channel
        kwargs = {"bitrate": args.bitrate} if args.bitrate else {}
        emu = Emulator(robot, cfg, lambda: can.Bus(interface=interface, channel=channel, **kwargs),
                       faults=faults, truth=args.truth)
    except ConfigError:
        raise
    except (OSError, ValueError) as exc:
        raise CommandError(ExitCode.CONFIG, str(exc)) from None

    done = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        done.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        emu.start()
    except (can.CanError, OSError, ValueError, ImportError, RuntimeError) as exc:
        raise CommandError(ExitCode.BUS, f"cannot start on {interface} {channel}: {exc}") from None
    print(f"rtcontrol emulate: drives {list(cfg.node_ids)} on {interface} {channel}"
          + (f", {len(faults)} fault(s) scripted" if faults else ""), file=sys.stderr, flush=True)
    while not done.wait(0.5):
        if not emu.running:
            break
    emu.stop()
    if emu.error is not None:
        report("emulate", f"stopped by an error: {emu.error}")
        return EXIT_FAILED
    if not args.quiet:
        print(f"rtcontrol emulate: {emu.sync_count} SYNC, {emu.frames_rx} frames in, {emu.frames_tx} out, "
              f"{emu.mechanism_errors} mechanism stops", file=sys.stderr)
    return 0
