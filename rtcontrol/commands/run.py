"""`rtcontrol run`: the controller as a service (systemd Type=notify; see docs/daemon.md)."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from rtcontrol.commands.common import add_config_argument
from rtcontrol.configdir import candidate

# The daemon's own messages carry the prefix every command's errors have (docs/cli.md).
PREFIX = {"rtcontrol.daemon": "rtcontrol run"}

HELP = "run the controller as a service (sd_notify, watchdog, control socket, MCAP log)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_argument(parser, help="configuration directory (robot.toml, controller.toml, bus.toml; "
                        "default: $RTCONTROL_CONFIG, else /etc/rtcontrol, else the packaged defaults)")
    parser.add_argument("--channel", metavar="IFACE",
                        help="CAN channel instead of bus.toml's [bus] channel (the unit template "
                             "rtcontrol@IFACE.service passes its instance name)")
    parser.add_argument("--emulator", action="store_true",
                        help="run the drive emulator inside the daemon on the virtual bus (tests and "
                             "demos; refused when bus.toml names a real interface)")
    parser.add_argument("--log-dir", metavar="DIR", type=Path,
                        help="MCAP log directory (default: $LOGS_DIRECTORY from systemd, else "
                             "[log] directory of service.toml)")
    parser.add_argument("--socket", metavar="PATH",
                        help="control socket (default: $RUNTIME_DIRECTORY/control.sock from systemd, "
                             "else [control_socket] path of service.toml)")
    parser.add_argument("--stall-timeout", type=float, default=10.0, metavar="S",
                        help="exit (code 6) when the loop makes no cycle for S seconds; 0 = leave it "
                             "to systemd's watchdog (default 10)")
    parser.add_argument("--live", metavar="[HOST:]PORT",
                        help="serve the log's channels live over the Foxglove WebSocket protocol "
                             "(HOST defaults to 127.0.0.1; see docs/foxglove.md)")
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                        help="daemon messages on stderr / the journal (default info)")


class JournalFormatter(logging.Formatter):
    """'<N>' syslog priority prefix, which journald reads from a service's stderr; the journal
    adds the timestamp and unit name itself."""

    PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6,
                logging.DEBUG: 7}

    def format(self, record: logging.LogRecord) -> str:
        prio = self.PRIORITY.get(record.levelno, 6)
        return f"<{prio}>" + super().format(record).replace("\n", f"\n<{prio}>")


class PrefixFilter(logging.Filter):
    """Shows the daemon's logger as `rtcontrol run`, the prefix of every command's errors."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.source = PREFIX.get(record.name, record.name)
        return True


def setup_logging(level: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if os.environ.get("JOURNAL_STREAM"):
        handler.setFormatter(JournalFormatter("%(source)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(source)s: %(message)s"))
    handler.addFilter(PrefixFilter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, level.upper()))
    # canopen logs every SDO transfer at INFO and every abort at ERROR; the drive master turns each
    # failure into one message naming node and object, so canopen speaks only with --log-level debug.
    debug = root.level <= logging.DEBUG
    logging.getLogger("canopen").setLevel(logging.DEBUG if debug else logging.CRITICAL)
    logging.getLogger("can").setLevel(logging.DEBUG if debug else logging.WARNING)


def run(args: argparse.Namespace) -> int:
    from rtcontrol.daemon import EXIT_CONFIG, EXIT_INTERNAL, EXIT_WATCHDOG, Daemon, DaemonOptions
    from rtcontrol.runtime.notify import Notifier, NotifyError

    # The daemon validates the directory as its first step (exit 3, one line, STATUS=failed: ...).
    where = candidate(args.config, service=True)
    setup_logging(args.log_level)
    # Precedence: the flag, then the directories systemd made for the unit, then service.toml.
    logs_env = os.environ.get("LOGS_DIRECTORY", "").split(":")[0]
    runtime_env = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    log_dir = args.log_dir or (Path(logs_env) if logs_env else None)
    socket_path = args.socket or (os.path.join(runtime_env, "control.sock") if runtime_env else None)
    options = DaemonOptions(
        config_dir=where.path,
        log_dir=log_dir,
        socket_path=socket_path,
        emulator=args.emulator,
        stall_timeout_s=args.stall_timeout,
        system_kwargs={**({"channel": args.channel} if args.channel else {}),
                       **({"live": args.live} if args.live else {})},
    )
    try:
        notifier = Notifier.from_environ()
    except NotifyError as exc:
        logging.getLogger("rtcontrol.daemon").error("systemd notification: %s", exc)
        return EXIT_CONFIG
    code = Daemon(options, notifier).run()
    if code in (EXIT_WATCHDOG, EXIT_INTERNAL):
        # A stuck loop thread would keep the interpreter from exiting normally.
        logging.shutdown()
        sys.stderr.flush()
        os._exit(code)
    return code
