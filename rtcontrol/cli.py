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
    "check-config", "check-latency",
)

EXIT_USAGE = 2


def _module_name(command: str) -> str:
    return "rtcontrol.commands." + command.replace("-", "_")


class _VersionAction(argparse.Action):
    """`--version`: the version and the hot path's build (compiled or pure, per module)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        from rtcontrol import compiled

        kinds = compiled.kinds()
        lines = [f"rtcontrol {__version__}", f"hot path: {compiled.summary(kinds)}"]
        lines += [f"  {name}: {kind}" for name, kind in kinds.items()]
        parser.exit(0, "\n".join(lines) + "\n")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rtcontrol", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action=_VersionAction, nargs=0,
                        help="show the version and which hot-path modules run compiled, then exit")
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
