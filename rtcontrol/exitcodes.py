"""The exit codes of every `rtcontrol` command, and the one error they raise to use them.

One table for all commands (docs/cli.md, `rtcontrol --help`), so a script or a systemd unit can act
on the code without knowing which command ran. A command reports a failure by raising
`CommandError(code, message)` (or a `ConfigError` from the loaders, which is code 3); the dispatcher
in rtcontrol/cli.py prints `rtcontrol <command>: message` on stderr as one line and exits with the
code. Only an unexpected exception (a bug) prints a traceback, with code 1.
"""

from __future__ import annotations

import sys
from enum import IntEnum
from typing import IO


class ExitCode(IntEnum):
    OK = 0
    INTERNAL = 1       # unexpected error (a bug): traceback on stderr / in the journal
    USAGE = 2          # bad command line (argparse's own code), or an option whose extra is missing
    CONFIG = 3         # configuration or input missing, unreadable or invalid
    BUS = 4            # the CAN interface cannot be opened, is down, or fails during start-up
    DRIVE = 5          # a drive is missing, not the configured device, in fault, rejects its set-up
    STALLED = 6        # the control loop stalled (or never started cycling)
    REFUSED = 7        # a valid request refused on its merits: trajectory infeasible, command refused
    CHECK_FAILED = 8   # a check ran and failed: re-run differs from the log, latency verdict FAIL
    UNREACHABLE = 9    # no daemon on the control socket, or no answer in time


MEANING: dict[ExitCode, str] = {
    ExitCode.OK: "success",
    ExitCode.INTERNAL: "internal error (a bug; the traceback is printed)",
    ExitCode.USAGE: "usage: bad command line, or an option's extra not installed",
    ExitCode.CONFIG: "configuration or input missing, unreadable or invalid",
    ExitCode.BUS: "bus: CAN interface missing, down, at another bitrate, failing",
    ExitCode.DRIVE: "drive: a node missing, wrong, in fault, or rejecting its set-up",
    ExitCode.STALLED: "the control loop stalled (service)",
    ExitCode.REFUSED: "refused: trajectory infeasible, command refused, safety stop",
    ExitCode.CHECK_FAILED: "check failed: re-run differs from the log, latency FAIL",
    ExitCode.UNREACHABLE: "no daemon on the control socket, or no answer in time",
}

# What the daemon's start-up failures are called in its messages.
SHORT: dict[ExitCode, str] = {
    ExitCode.OK: "stopped",
    ExitCode.INTERNAL: "internal error",
    ExitCode.USAGE: "usage error",
    ExitCode.CONFIG: "configuration error",
    ExitCode.BUS: "bus error",
    ExitCode.DRIVE: "drive error",
    ExitCode.STALLED: "control loop stalled",
    ExitCode.REFUSED: "refused",
    ExitCode.CHECK_FAILED: "check failed",
    ExitCode.UNREACHABLE: "daemon unreachable",
}


class CommandError(Exception):
    """Ends a command with `code`; `message` is printed as `rtcontrol <command>: message`."""

    def __init__(self, code: ExitCode | int, message: str) -> None:
        super().__init__(message)
        self.code = ExitCode(code)


def one_line(text: object) -> str:
    """Whitespace (newlines included) collapsed: every error is one line."""
    return " ".join(str(text).split())


def report(command: str, message: object, stream: IO[str] | None = None) -> None:
    """Print an error in the common form; the first line carries the prefix, further lines (a
    list of violations, say) follow indented."""
    out = stream if stream is not None else sys.stderr
    lines = [ln.rstrip() for ln in str(message).strip().splitlines() if ln.strip()] or ["error"]
    text = f"rtcontrol {command}: {' '.join(lines[0].split())}"
    rest = "".join(f"\n  {ln.strip()}" for ln in lines[1:])
    print(text + rest, file=out, flush=True)


def epilog() -> str:
    """The table for `--help`."""
    rows = "\n".join(f"  {int(code):>2}  {MEANING[code]}" for code in ExitCode)
    return "exit codes (the same for every command):\n" + rows
