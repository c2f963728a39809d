"""`rtcontrol emulate`: four emulated CiA 402 drives and the robot's mechanism on a CAN bus, as a
separate process (e.g. on vcan0 next to `rtcontrol run`). Runs until SIGTERM or SIGINT (exit 0)."""

from __future__ import annotations

import argparse
import sys

HELP = "run the drive emulator (four CiA 402 drives + robot physics) on a python-can bus"

EXIT_CONFIG = 3
EXIT_BUS = 4
EXIT_FAILED = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--interface", help="python-can interface (default: emulator.toml [bus], "
                        "e.g. socketcan, virtual, pcan)")
    parser.add_argument("--channel", help="bus channel, e.g. vcan0 (default: emulator.toml [bus])")
    parser.add_argument("--bitrate", type=int, help="bit/s, for interfaces that set it (not socketcan)")
    parser.add_argument("--config", default="configs/emulator.toml",
                        help="emulator.toml (default: %(default)s)")
    parser.add_argument("--robot", default="configs/robot.toml", help="robot.toml (default: %(default)s)")
    parser.add_argument("--faults", metavar="FILE", help="TOML fault script ([[fault]] tables)")
    parser.add_argument("--fault", metavar="SPEC", action="append", default=[],
                        help="one fault, kind:key=value,... e.g. tpdo_drop:node=2,cycle=500,cycles=3 "
                        "(repeatable; kinds in drivers/emulator/faults.py)")
    parser.add_argument("--drive-profile", metavar="NAME",
                        help="impersonate this drive profile (configs/drives/NAME.toml; default: "
                        "emulator.toml [drive] profile)")
    parser.add_argument("--truth", metavar="FILE", help="write the true pose per SYNC to this CSV file")
    parser.add_argument("--quiet", action="store_true", help="no status line at the end")


def run(args: argparse.Namespace) -> int:
    import signal
    import threading

    import can

    from rtcontrol.core.validate import ConfigError
    from rtcontrol.drivers.emulator import Emulator, EmulatorConfig, load_fault_file, parse_cli_fault
    from rtcontrol.robot import Robot

    try:
        robot = Robot.from_toml(args.robot).params
        cfg = EmulatorConfig.from_toml(args.config)
        if args.drive_profile:
            from dataclasses import replace  # noqa: PLC0415

            from rtcontrol.drivers.profile import load_profile  # noqa: PLC0415

            load_profile(args.drive_profile)
            cfg = replace(cfg, profile=args.drive_profile)
        faults = list(load_fault_file(args.faults)) if args.faults else []
        faults += [parse_cli_fault(text) for text in args.fault]
        interface = args.interface or cfg.interface
        channel = args.channel or cfg.channel
        kwargs = {"bitrate": args.bitrate} if args.bitrate else {}
        emu = Emulator(robot, cfg, lambda: can.Bus(interface=interface, channel=channel, **kwargs),
                       faults=faults, truth=args.truth)
    except ConfigError as exc:
        print(f"emulate: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except (OSError, ValueError) as exc:
        print(f"emulate: {exc}", file=sys.stderr)
        return EXIT_CONFIG

    done = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        done.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        emu.start()
    except (can.CanError, OSError, ValueError, ImportError, RuntimeError) as exc:
        print(f"emulate: cannot start on {interface} {channel}: {exc}", file=sys.stderr)
        return EXIT_BUS
    print(f"emulate: drives {list(cfg.node_ids)} ({cfg.profile}) on {interface} {channel}"
          + (f", {len(faults)} fault(s) scripted" if faults else ""), file=sys.stderr, flush=True)
    while not done.wait(0.5):
        if not emu.running:
            break
    emu.stop()
    if emu.error is not None:
        print(f"emulate: stopped by an error: {emu.error}", file=sys.stderr)
        return EXIT_FAILED
    if not args.quiet:
        print(f"emulate: {emu.sync_count} SYNC, {emu.frames_rx} frames in, {emu.frames_tx} out, "
              f"{emu.mechanism_errors} mechanism stops", file=sys.stderr)
    return 0
