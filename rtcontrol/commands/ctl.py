"""`rtcontrol ctl`: send one command to the running daemon over its control socket."""

from __future__ import annotations

import argparse
import json
import os
import sys

from rtcontrol.exitcodes import ExitCode, report

HELP = ("send a command to the running daemon (status, load FILE, move X Y PSI, enable, start, pause, "
        "resume, stop, ...)")

COMMANDS = ("status", "load", "move", "enable", "start", "pause", "resume", "stop", "reset", "disable",
            "help")

EXIT_OK = ExitCode.OK
EXIT_REFUSED = ExitCode.REFUSED          # the daemon answered "error ..."
EXIT_USAGE = ExitCode.USAGE
EXIT_UNREACHABLE = ExitCode.UNREACHABLE  # no daemon on the socket, or no answer in time
EXIT_BAD_FILE = ExitCode.CONFIG          # `load FILE`: unreadable, not a regular file, too big, not text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--socket", metavar="PATH",
                        help="control socket (default: $RTCONTROL_SOCKET or /run/rtcontrol/control.sock)")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="seconds to wait for the reply (default 10)")
    parser.add_argument("--json", action="store_true", help="print the status reply as JSON")
    parser.add_argument("command", choices=COMMANDS, help="what to ask the daemon")
    parser.add_argument("file", nargs="?", help="trajectory file (TOML) for 'load'; X for 'move'")
    parser.add_argument("more", nargs="*", metavar="Y PSI",
                        help="the rest of the target of 'move' (m, m, rad)")


def _format_status(payload: str) -> str:
    try:
        status = json.loads(payload)
    except json.JSONDecodeError:
        return payload
    if not isinstance(status, dict):
        return payload
    lines = []
    for key, value in status.items():
        if isinstance(value, dict):
            lines.append(f"{key}:")
            lines.extend(f"  {k}: {v}" for k, v in value.items())
        else:
            lines.append(f"{key}: {value}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from rtcontrol.runtime.control_socket import (
        TextFileError,
        client_socket_path,
        load_request,
        request,
    )

    line = args.command
    if args.command == "load":
        if not args.file or args.more:
            report("ctl", "'load' needs a trajectory FILE")
            return EXIT_USAGE
    elif args.command == "move":
        values = ([args.file] if args.file else []) + list(args.more)
        if len(values) != 3:
            report("ctl", "'move' needs a target X Y PSI (m, m, rad)")
            return EXIT_USAGE
        line = "move " + " ".join(values)
    elif args.file or args.more:
        report("ctl", f"'{args.command}' takes no argument")
        return EXIT_USAGE
    path = args.socket or client_socket_path()
    try:
        if args.command == "load":
            # read here, with the operator's permissions; the daemon gets the text, never the path
            reply = load_request(path, args.file, timeout=args.timeout)
        else:
            reply = request(path, line, timeout=args.timeout)
    except TextFileError as exc:
        report("ctl", f"load: {exc}")
        return EXIT_BAD_FILE
    except TimeoutError:
        report("ctl", f"no reply from {path} within {args.timeout:g} s")
        return EXIT_UNREACHABLE
    except OSError as exc:
        report("ctl", f"cannot reach the daemon at {path}: {exc.strerror or exc}")
        return EXIT_UNREACHABLE
    word, _, text = reply.partition(" ")
    if word == "ok":
        try:
            if args.command == "status" and not args.json:
                print(_format_status(text))
            elif text:
                print(text)
            sys.stdout.flush()
        except BrokenPipeError:  # `rtcontrol ctl status | head`
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    report("ctl", f"{args.command}: {text or reply}")
    return EXIT_REFUSED
