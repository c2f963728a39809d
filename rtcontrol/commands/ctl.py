"""`rtcontrol ctl`: send one command to the running daemon over its control socket."""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import select
import socket
import sys
import time

from rtcontrol.exitcodes import ExitCode, report

HELP = ("send a command to the running daemon (status, load FILE, move X Y PSI, jog AXIS SPEED, enable, "
        "start, pause, resume, stop, ...)")

COMMANDS = ("status", "load", "move", "jog", "enable", "start", "pause", "resume", "stop", "reset",
            "disable", "help")
RENEW_S = 0.05    # jog renewal interval (at most a third of the daemon's deadman window)

EXIT_OK = ExitCode.OK
EXIT_REFUSED = ExitCode.REFUSED          # the daemon answered "error ..."
EXIT_USAGE = ExitCode.USAGE
EXIT_UNREACHABLE = ExitCode.UNREACHABLE  # no daemon on the socket, or no answer in time
EXIT_BAD_FILE = ExitCode.CONFIG          # `load FILE`: unreadable, not a regular file, too big, not text
DEFAULT_TIMEOUT_S = 10.0
# 'load' and 'move' are planned and checked first (the planner's limit is 20 s, the control
# link's 30 s): wait longer than both, so the reply is the daemon's verdict, not a guess
PLANNING_TIMEOUT_S = 35.0
MAY_STILL_APPLY = " (the daemon may still carry the command out: see 'rtcontrol ctl status')"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--socket", metavar="PATH",
                        help="control socket (default: $RTCONTROL_SOCKET or /run/rtcontrol/control.sock)")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help=f"seconds to wait for the reply (default {DEFAULT_TIMEOUT_S:g}; 'load' and "
                             f"'move', which the daemon plans first: {PLANNING_TIMEOUT_S:g})")
    parser.add_argument("--json", action="store_true", help="print the status reply as JSON")
    parser.add_argument("command", choices=COMMANDS, help="what to ask the daemon")
    parser.add_argument("--for", dest="for_s", type=float, metavar="S",
                        help="'jog': renew the jog for S seconds, then let the deadman stop it "
                             "(default: until Ctrl-C or the end of standard input)")
    parser.add_argument("file", nargs="?",
                        help="trajectory file (TOML) for 'load'; X for 'move'; AXIS (x, y, psi) or 'stop' "
                             "for 'jog'")
    parser.add_argument("more", nargs="*", metavar="Y PSI",
                        help="the rest of the target of 'move' (m, m, rad); SPEED of 'jog' (m/s or "
                             "rad/s, signed)")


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
    if args.timeout is None:
        args.timeout = PLANNING_TIMEOUT_S if args.command in ("load", "move") else DEFAULT_TIMEOUT_S
    if args.command == "load":
        if not args.file or args.more:
            report("ctl", "'load' needs a trajectory FILE")
            return EXIT_USAGE
    elif args.command == "jog":
        from rtcontrol.runtime.manual import parse_jog

        argument = " ".join(([args.file] if args.file else []) + list(args.more))
        try:
            axis, _, _ = parse_jog(argument)
        except ValueError as exc:
            report("ctl", exc)
            return EXIT_USAGE
        if args.for_s is not None and not (math.isfinite(args.for_s) and args.for_s >= 0.0):
            report("ctl", f"'jog --for' takes a duration >= 0 s, got {args.for_s:g}")
            return EXIT_USAGE
        return _jog(args.socket or client_socket_path(), "jog " + argument, bool(axis), args)
    elif args.command == "move":
        values = ([args.file] if args.file else []) + list(args.more)
        if len(values) != 3:
            report("ctl", "'move' needs a target X Y PSI (m, m, rad)")
            return EXIT_USAGE
        line = "move " + " ".join(values)
    elif args.file or args.more or args.for_s is not None:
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
        report("ctl", f"no reply from {path} within {args.timeout:g} s{MAY_STILL_APPLY}")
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


class _Connection:
    """One connection to the control socket for a stream of requests (a jog's renewals): one
    connection instead of one per renewal, within the daemon's request rate."""

    def __init__(self, path: str, timeout: float) -> None:
        self.path = path
        self.timeout = timeout
        self.sock: socket.socket | None = None
        self.buf = bytearray()

    def ask(self, line: str) -> str:
        for attempt in (0, 1):   # the daemon may have closed an idle connection: reconnect once
            if self.sock is None:
                self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
                self.sock.settimeout(self.timeout)
                self.sock.connect(self.path)
                self.buf.clear()
            try:
                self.sock.sendall(line.encode("utf-8") + b"\n")
                while b"\n" not in self.buf:
                    chunk = self.sock.recv(4096)
                    if not chunk:
                        raise ConnectionResetError("connection closed without a reply")
                    self.buf += chunk
            except (BrokenPipeError, ConnectionResetError):
                self.close()
                if attempt:
                    raise
                continue
            reply, _, rest = bytes(self.buf).partition(b"\n")
            self.buf = bytearray(rest)
            return reply.decode("utf-8", "replace")
        raise ConnectionError("no reply")   # not reached

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def _stdin_ended(wait_s: float) -> bool:
    """Wait up to wait_s for standard input; True once it is at its end (Ctrl-D, a closed pipe)."""
    try:
        fd = sys.stdin.fileno()
        ready, _, _ = select.select([fd], [], [], wait_s)
    except (ValueError, OSError, AttributeError):   # no usable stdin: only time and Ctrl-C end it
        time.sleep(wait_s)
        return False
    if ready:
        return not os.read(fd, 4096)
    return False


def _jog(path: str, line: str, moving: bool, args: argparse.Namespace) -> int:
    """Send the jog and, while this command runs, renew it well within the deadman window; then
    stop renewing: the daemon's deadman brakes the jog to rest."""
    conn = _Connection(path, args.timeout)
    try:
        reply = conn.ask(line)
        word, _, text = reply.partition(" ")
        if word != "ok":
            report("ctl", f"jog: {text or reply}")
            return EXIT_REFUSED
        print(text, flush=True)
        if not moving:
            return EXIT_OK
        m = re.search(r"deadman ([0-9.eE+-]+) s", text)
        renew = min(RENEW_S, float(m.group(1)) / 3.0) if m else RENEW_S
        end = time.monotonic() + args.for_s if args.for_s is not None else math.inf
        watch_stdin = args.for_s is None
        while True:
            wait = min(renew, end - time.monotonic())
            if wait <= 0.0:
                break
            if watch_stdin:
                if _stdin_ended(wait):
                    break
            else:
                time.sleep(wait)
            if time.monotonic() >= end:
                break
            word, _, text = conn.ask(line).partition(" ")
            if word != "ok":
                report("ctl", f"jog: {text}")
                return EXIT_REFUSED
        print("jog released: the deadman brakes it to rest", flush=True)
        return EXIT_OK
    except KeyboardInterrupt:   # Ctrl-C: the operator lets go; nothing more is sent
        if moving:
            print("jog released: the deadman brakes it to rest", flush=True)
        return EXIT_OK
    except TimeoutError:
        report("ctl", f"no reply from {path} within {args.timeout:g} s{MAY_STILL_APPLY}")
        return EXIT_UNREACHABLE
    except OSError as exc:
        report("ctl", f"cannot reach the daemon at {path}: {exc.strerror or exc}")
        return EXIT_UNREACHABLE
    finally:
        conn.close()
