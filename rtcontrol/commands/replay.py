"""`rtcontrol replay LOG.mcap`: summary of a control log, figures, CSV export, bit-exact re-run."""

from __future__ import annotations

import argparse
import sys

from rtcontrol.commands.common import require_plotting
from rtcontrol.exitcodes import CommandError, ExitCode, report

HELP = "summarise a control log (MCAP); --plot, --csv, --rerun through the tick"

EXIT_DIFFERENT = ExitCode.CHECK_FAILED
EXIT_UNREADABLE = ExitCode.CONFIG


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="MCAP log file (complete, or cut short by a crash)")
    parser.add_argument("--plot", metavar="DIR", help="write PNG figures (errors, path, torques, "
                        "lateness, DK) into DIR")
    parser.add_argument("--csv", metavar="DIR", help="export every channel, the events and the texts to DIR")
    parser.add_argument("--rerun", action="store_true",
                        help="feed the logged inputs through the tick and report any output that differs")
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="progress bar on stderr (default: when stderr is a terminal)")


def _tick_factory():  # type: ignore[no-untyped-def]
    try:
        from rtcontrol.runtime.tick import Tick
    except ImportError as exc:
        raise CommandError(ExitCode.INTERNAL, f"--rerun: the tick is not available ({exc})") from exc
    return Tick.from_metadata


def run(args: argparse.Namespace) -> int:
    from rtcontrol.runtime import replay as rp

    if args.plot:
        require_plotting()
    show = sys.stderr.isatty() if args.progress is None else bool(args.progress)
    bar = rp.Progress("reading", show)
    try:
        log = rp.read_log(args.log, progress=bar)
    except (rp.LogError, OSError) as exc:
        bar.close()
        report("replay", exc)
        return EXIT_UNREADABLE
    bar.close()
    print(rp.format_summary(rp.summarize(log)))
    rc = 0
    if args.plot:
        try:
            files = rp.plot(log, args.plot)
        except (rp.LogError, OSError) as exc:
            report("replay", f"--plot: {exc}")
            return EXIT_UNREADABLE
        print("figures: " + ", ".join(str(f) for f in files))
    if args.csv:
        try:
            files = rp.export_csv(log, args.csv)
        except OSError as exc:
            report("replay", f"--csv: {exc}")
            return EXIT_UNREADABLE
        print(f"csv: {len(files)} files in {args.csv}")
    if args.rerun:
        if len(log.records) == 0:
            report("replay", "--rerun: no complete cycles in the log")
            return EXIT_UNREADABLE
        factory = _tick_factory()
        bar = rp.Progress("re-running", show)
        try:
            rep = rp.rerun(log, factory, progress=bar)
        except (KeyError, ValueError) as exc:
            bar.close()
            report("replay", f"--rerun: cannot rebuild the tick from the log's metadata: {exc}")
            return EXIT_UNREADABLE
        bar.close()
        print(rp.format_rerun(rep))
        if not rep.identical:
            rc = EXIT_DIFFERENT
    return rc
