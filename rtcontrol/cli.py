"""The `rtcontrol` console script: one module per subcommand in rtcontrol/commands/.

A command module defines `HELP`, `add_arguments(parser)` and `run(args) -> int` and keeps heavy
imports inside `run`, so `rtcontrol --help` stays fast. The contract every command follows
(docs/cli.md): exit codes from rtcontrol.exitcodes only; failures are raised as
`CommandError(code, message)` or `ConfigError` (code 3) and printed here as one line,
`rtcontrol <command>: message`, without a traceback; inputs are validated before anything starts.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback
from collections.abc import Sequence

from rtcontrol import __version__
from rtcontrol.exitcodes import CommandError, ExitCode, epilog, one_line, report

# One BLAS thread: the controller's matrices are 24x24 at most, and on a small controller PC a
# BLAS thread pool only competes with the loop for cores (it took ~5 % of the CPU beside the
# tick). Set before numpy is imported (nothing above imports it); an operator's own setting wins.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

COMMANDS = (
    "demo", "run", "ctl", "emulate", "plan", "dk-sim", "replay",
    "check-config", "check-latency", "init-config", "scan", "calibrate",
)

DESCRIPTION = """\
Controller for a planar 4-RRR parallel robot on four CANopen CiA 402 drives.

Try it without hardware:  rtcontrol demo
Install as a service:     rtcontrol init-config --system   (docs/daemon.md)
Operate the service:      rtcontrol ctl status | enable | load FILE | start | stop | disable
"""

CONFIG_NOTE = """\
configuration: --config DIR, else $RTCONTROL_CONFIG, else /etc/rtcontrol (service only), else the
defaults shipped with rtcontrol; `rtcontrol init-config DIR` writes an editable copy.
"""

# Start-up failures of the CAN layer, recognised by class name so this module imports no CAN code.
_BUS_ERRORS = {"BusError", "CanError", "CanInitializationError", "CanOperationError",
               "CanInterfaceNotImplementedError", "LinkError"}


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
        print("\n".join(lines))   # stdout, as argparse's own version action
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(prog="rtcontrol", description=DESCRIPTION,
                                     epilog=CONFIG_NOTE + "\n" + epilog(), formatter_class=fmt)
    parser.add_argument("--version", action=_VersionAction, nargs=0,
                        help="show the version and whether the per-cycle code runs compiled, then exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for name in COMMANDS:
        modname = _module_name(name)
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name != modname:
                raise
            continue
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP, epilog=epilog(),
                           formatter_class=fmt)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run, _command=name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help(sys.stderr)
        return ExitCode.USAGE
    return dispatch(args._command, args._run, args)


def dispatch(command: str, run: object, args: argparse.Namespace) -> int:
    """Run one command under the contract: its return value or the code of what it raised."""
    from rtcontrol.core.validate import ConfigError

    try:
        return int(run(args) or 0)  # type: ignore[operator]
    except CommandError as exc:
        report(command, exc)
        return exc.code
    except ConfigError as exc:
        report(command, f"configuration error: {one_line(exc)}")
        return ExitCode.CONFIG
    except KeyboardInterrupt:
        report(command, "interrupted")
        return 130
    except BrokenPipeError:  # `rtcontrol plan X | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return ExitCode.OK
    except Exception as exc:
        if {cls.__name__ for cls in type(exc).__mro__} & _BUS_ERRORS:
            report(command, f"bus error: {one_line(exc)}")
            return ExitCode.BUS
        traceback.print_exc()
        report(command, f"internal error: {one_line(exc) or type(exc).__name__}")
        return ExitCode.INTERNAL


if __name__ == "__main__":
    sys.exit(main())
