"""`rtcontrol` command line: one console script, one module per subcommand in rtcontrol/commands/.

Each command module defines `HELP`, `add_arguments(parser)` and `run(args) -> int` (the exit code)
and keeps heavy imports inside `run`, so `rtcontrol --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from rtcontrol import __version__

COMMANDS = (
    "demo", "run", "emulate", "ctl", "plan", "dk-sim", "replay",
    "check-config", "check-latency", "calibrate",
)

EXIT_USAGE = 2


def _module_name(command: str) -> str:
    return "rtcontrol.commands." + command.replace("-", "_")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rtcontrol", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"rtcontrol {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        modname = _module_name(name)
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name != modname:
                raise
            continue
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return EXIT_USAGE
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
