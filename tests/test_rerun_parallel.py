"""`replay --rerun` stepped in worker processes: the report one tick running through the log
gives, wherever the batches are cut (the tick restored from the record before each), also for
logs that differ; a failing or dying worker is an error in the caller, not a wrong report."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.runtime import replay
from rtcontrol.runtime.tick import Tick

DATA = Path(__file__).parent / "data"
FIXTURES = sorted(DATA.glob("rerun_fixture_*.mcap"))


class _Cut:
    """A log's records in batches cut at the given indices, the side information as logged."""

    def __init__(self, log: replay.LogData, cuts: list[int]) -> None:
        self.log, self.cuts = log, sorted(set(cuts))

    def __getattr__(self, name: str) -> object:
        return getattr(self.log, name)

    def batches(self, progress: object = None, *, json_topics: object = None):  # type: ignore[no-untyped-def]
        recs = self.log.records
        bounds = [0, *[c for c in self.cuts if 0 < c < len(recs)], len(recs)]
        for k, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
            yield replay.Batch(recs[lo:hi], np.zeros(hi - lo, bool),
                               texts=list(self.log.texts) if k == 0 else [])


def _same_report(a: replay.RerunReport, b: replay.RerunReport) -> None:
    assert a.cycles == b.cycles
    assert a.identical == b.identical and a.first_cycle == b.first_cycle
    assert a.fields == b.fields
    assert a.rebuilds == b.rebuilds and a.notes == b.notes


@pytest.mark.parametrize("path", FIXTURES, ids=[p.stem for p in FIXTURES])
def test_parallel_rerun_reports_what_one_tick_reports(path: Path) -> None:
    """Cut every few records, at random places, at the record a text takes effect and the one
    after it. The predictive fixtures are of older algorithm versions: they differ from this
    build, so their counts after the first difference come from the serial take-over."""
    log = replay.read_log(path)
    n = len(log.records)
    cyc = log.records["cycle"].astype(np.int64)
    at_text = [int(np.flatnonzero(cyc == int(t["cycle"]))[0]) for t in log.texts
               if (cyc == int(t["cycle"])).any()]
    assert at_text, "each fixture loads its trajectory mid-log"
    rng = np.random.default_rng(len(path.name))
    cuts = [*range(0, n, 37), *rng.integers(1, n, 12).tolist(), *at_text, *[i + 1 for i in at_text]]
    whole = replay.rerun(log, Tick.from_metadata)
    parallel = replay.rerun(_Cut(log, cuts), Tick.from_metadata, jobs=2)
    _same_report(parallel, whole)
    assert parallel.jobs == 2 and "in 2 processes" in replay.format_rerun(parallel)


def test_parallel_rerun_of_a_log_that_differs_counts_like_one_tick() -> None:
    """A log that differs from cycle 9 on: a restore from each logged record would hide how
    the difference carries on; the counts must be the single tick's."""
    path = DATA / "rerun_fixture_predictive_v1.mcap"
    log = replay.read_log(path)
    whole = replay.rerun(log, Tick.from_metadata)
    assert not whole.identical
    assert sum(d.cycles_different for d in whole.fields) > 0
    parallel = replay.rerun(_Cut(log, list(range(0, len(log.records), 50))), Tick.from_metadata, jobs=2)
    _same_report(parallel, whole)


def _refusing_factory(metadata: object) -> Tick:
    raise ValueError("robot.toml (log): not a robot")


def _dying_factory(metadata: object) -> Tick:
    os._exit(3)


def test_a_factory_error_in_a_worker_reaches_the_caller() -> None:
    log = replay.read_log(FIXTURES[0])
    with pytest.raises(ValueError, match="not a robot"):
        replay.rerun(_Cut(log, [100, 200]), _refusing_factory, jobs=2)


def test_a_worker_that_dies_is_an_error_not_a_report() -> None:
    log = replay.read_log(FIXTURES[0])
    with pytest.raises(replay.RerunWorkerError, match="ended abruptly"):
        replay.rerun(_Cut(log, [100, 200]), _dying_factory, jobs=2)


def test_cli_jobs(tmp_path: Path) -> None:
    path = DATA / "rerun_fixture_short_line.mcap"
    run = [sys.executable, "-m", "rtcontrol", "replay", str(path), "--rerun"]
    ok = subprocess.run([*run, "--jobs", "2"], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert "bit-identical" in ok.stdout and "in 2 processes" in ok.stdout
    bad = subprocess.run([*run, "--jobs", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--jobs" in bad.stderr and "1 to 256" in bad.stderr
