"""`rtcontrol replay LOG.mcap`: summary of a control log, figures, CSV export, bit-exact re-run."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from typing import Any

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
    parser.add_argument("--jobs", type=_jobs, default=None, metavar="N",
                        help="processes stepping the re-run (default: up to 4 of this process's "
                             "CPUs for a log over 64 MB, else 1)")
    parser.add_argument("--scene", metavar="OUT.mcap",
                        help="write a copy of the log with the Foxglove scene channels added "
                             "(for older logs)")
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="progress bar on stderr (default: when stderr is a terminal)")


AUTO_JOBS_BYTES = 64 << 20      # below this a re-run takes seconds: starting workers does not pay
AUTO_JOBS_MAX = 4


def _jobs(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if not 1 <= n <= 256:
        raise argparse.ArgumentTypeError(f"expected a whole number of processes from 1 to 256, got {text!r}")
    return n


def auto_jobs(file_size: int) -> int:
    """Worker processes for a re-run of a log this size: one per CPU this process may use, at
    most AUTO_JOBS_MAX; 1 (this process) for a small log."""
    if file_size < AUTO_JOBS_BYTES:
        return 1
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, min(AUTO_JOBS_MAX, cpus))


def _tick_factory():  # type: ignore[no-untyped-def]
    try:
        from rtcontrol.runtime.tick import Tick
    except ImportError as exc:
        raise CommandError(ExitCode.INTERNAL, f"--rerun: the tick is not available ({exc})") from exc
    return Tick.from_metadata


class _Output:
    """One output of the single pass over the log: a consumer of its batches, or the error that
    stopped it (reported after the summary, as each output is)."""

    def __init__(self, label: str, make: Callable[[], Any]) -> None:
        self.label = label
        self.error: Exception | None = None
        self.consumer: Any = None
        try:
            self.consumer = make()
        except OSError as exc:
            self.error = exc

    def add(self, batch: Any, snapshot: Any) -> None:
        if self.consumer is None:
            return
        try:
            self.consumer.add(batch, snapshot)
        except OSError as exc:
            self.error = exc
            self.consumer = None


def run(args: argparse.Namespace) -> int:
    from rtcontrol.runtime import replay as rp

    if args.plot:
        require_plotting()
    show = sys.stderr.isatty() if args.progress is None else bool(args.progress)
    try:
        log = rp.open_log(args.log)
    except (rp.LogError, OSError) as exc:
        report("replay", exc)
        return EXIT_UNREADABLE
    # one pass feeds the summary and every file output; the re-run is a second pass
    summary = rp.Summary()
    outputs: dict[str, _Output] = {}
    if args.plot:
        outputs["plot"] = _Output("--plot", rp.Decimated)
    if args.csv:
        outputs["csv"] = _Output("--csv", lambda: rp.CsvExport(args.csv))
    # further outputs of the same pass (e.g. a scene file) are added to `outputs` here
    bar = rp.Progress("reading", show)
    try:
        for batch in log.batches(progress=bar):
            summary.add(batch, log.snapshot)
            for out in outputs.values():
                out.add(batch, log.snapshot)
    except (rp.LogError, OSError) as exc:
        bar.close()
        report("replay", exc)
        return EXIT_UNREADABLE
    finally:
        if "csv" in outputs and outputs["csv"].consumer is not None:
            outputs["csv"].consumer.close()
    bar.close()
    print(rp.format_summary(summary.result(log)))
    rc = 0
    if "plot" in outputs:
        out = outputs["plot"]
        try:
            if out.error is not None:
                raise out.error
            files = rp.draw(out.consumer, args.plot)
        except (rp.LogError, OSError) as exc:
            report("replay", f"--plot: {exc}")
            return EXIT_UNREADABLE
        print("figures: " + ", ".join(str(f) for f in files))
    if "csv" in outputs:
        out = outputs["csv"]
        try:
            if out.error is not None:
                raise out.error
            files = out.consumer.finish(log)
        except OSError as exc:
            report("replay", f"--csv: {exc}")
            return EXIT_UNREADABLE
        print(f"csv: {len(files)} files in {args.csv}")
    if args.scene:
        from rtcontrol.runtime.scene_replay import SceneError, add_scene

        try:
            rep_scene = add_scene(args.log, args.scene)
        except (SceneError, OSError) as exc:
            report("replay", f"--scene: {exc}")
            return EXIT_UNREADABLE
        print(f"scene: {rep_scene.out} ({rep_scene.copied} messages copied, "
              f"{rep_scene.scene} scene messages added)")
    if args.rerun:
        if summary.n == 0:
            report("replay", "--rerun: no complete cycles in the log")
            return EXIT_UNREADABLE
        factory = _tick_factory()
        bar = rp.Progress("re-running", show)
        try:
            jobs = args.jobs if args.jobs is not None else auto_jobs(log.file_size)
            rep = rp.rerun(log, factory, progress=bar, jobs=jobs)
        except (KeyError, ValueError) as exc:
            bar.close()
            report("replay", f"--rerun: cannot rebuild the tick from the log's metadata: {exc}")
            return EXIT_UNREADABLE
        except (rp.LogError, OSError, rp.RerunWorkerError) as exc:
            bar.close()
            report("replay", f"--rerun: {exc}")
            return EXIT_UNREADABLE
        bar.close()
        print(rp.format_rerun(rep))
        if not rep.identical:
            rc = EXIT_DIFFERENT
    return rc
