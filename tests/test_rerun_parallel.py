"""`replay --rerun` stepped in worker processes: the report one tick running through the log
gives, wherever the batches are cut (the tick restored from the record before each), also for
logs that differ; a failing or dying worker is an error in the caller, not a wrong report."""

from __future__ import annotations

import dataclasses
import importlib
import multiprocessing as mp
import os
import subprocess
import sys
import time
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


RR = importlib.import_module("rtcontrol.runtime.replay.rerun")


@pytest.fixture
def workers_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every batch to the workers: the command's process steps none while they start."""
    monkeypatch.setattr(RR, "HEAD_START", False)


@pytest.mark.parametrize("head_start", [False, True], ids=["workers", "head-start"])
@pytest.mark.parametrize("path", FIXTURES, ids=[p.stem for p in FIXTURES])
def test_parallel_rerun_reports_what_one_tick_reports(path: Path, head_start: bool,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Cut every few records, at random places, at the record a text takes effect and the one
    after it; all batches to the workers, or the first ones stepped here while they start. The
    predictive fixtures are of older algorithm versions and the other two lack outputs added
    since: they differ from the log, so their counts after the first difference come from the
    serial take-over."""
    monkeypatch.setattr(RR, "HEAD_START", head_start)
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


def test_parallel_rerun_of_a_log_that_differs_counts_like_one_tick(workers_only: None) -> None:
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


def test_a_factory_error_in_a_worker_reaches_the_caller(workers_only: None) -> None:
    log = replay.read_log(FIXTURES[0])
    with pytest.raises(ValueError, match="not a robot"):
        replay.rerun(_Cut(log, [100, 200]), _refusing_factory, jobs=2)


def test_a_worker_that_dies_is_an_error_not_a_report(workers_only: None) -> None:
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



@pytest.fixture(scope="module")
def live_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A log of this version (every field logged, so the workers' batches match the log and
    no serial take-over hides them): a lockstep run loading its trajectory mid-log."""
    from test_integration import CONFIGS, run

    d = tmp_path_factory.mktemp("rerun_parallel")
    run(d, trajectory=CONFIGS / "trajectories/line_arc.toml")
    (f,) = sorted(d.glob("*.mcap"))
    return f


def _body(rep: replay.RerunReport) -> list[str]:
    """format_rerun's lines after the first (which has the timings)."""
    return replay.format_rerun(rep).splitlines()[1:]


def test_reports_match_across_jobs_on_a_log_with_a_gap_and_a_text(live_log: Path, workers_only: None) -> None:
    """Five cycles cut out after the trajectory is loaded: one tick runs on across the gap; 1, 2
    and 3 processes, batches of uneven sizes, report the same."""
    log = replay.read_log(live_log)
    assert not log.fields_missing and len(log.texts) == 1
    cyc = log.records["cycle"].astype(np.int64)
    at = int(np.flatnonzero(cyc == int(log.texts[0]["cycle"]))[0])
    n = len(log.records)
    assert 0 < at < n - 400
    keep = np.ones(n, bool)
    keep[at + 200:at + 205] = False
    gapped = dataclasses.replace(log, records=log.records[keep].copy(),
                                 truth=None if log.truth is None else log.truth[keep])
    cuts = [7, 20, 21, at - 1, at, at + 1, at + 198, at + 200, at + 201, *range(at + 300, n, 333)]
    reps = [replay.rerun(_Cut(gapped, cuts), Tick.from_metadata, jobs=j) for j in (1, 2, 3)]
    assert reps[0].cycles == n - 5
    assert any("1 gap(s)" in note for note in reps[0].notes)
    assert reps[0].rebuilds == [int(log.texts[0]["cycle"])]
    for r in reps[1:]:
        _same_report(r, reps[0])
        assert _body(r) == _body(reps[0])


def test_a_difference_only_in_a_later_batch_is_found_and_counted_once(live_log: Path,
                                                                    workers_only: None) -> None:
    """One logged output (not carried state) changed in the sixth of the batches: the report
    names that cycle and field, one cycle, the size of the change, and nothing else differs."""
    log = replay.read_log(live_log)
    recs = log.records.copy()
    step = len(recs) // 8
    i = 5 * step + step // 2
    recs["residual"][i] += 1.0
    changed = dataclasses.replace(log, records=recs)
    cuts = list(range(step, len(recs), step))
    for jobs in (1, 2):
        rep = replay.rerun(_Cut(changed, cuts), Tick.from_metadata, jobs=jobs)
        assert not rep.identical and rep.first_cycle == int(recs["cycle"][i])
        by_field = {d.field: d for d in rep.fields}
        assert by_field["residual"].cycles_different == 1
        assert by_field["residual"].first_cycle == int(recs["cycle"][i])
        assert by_field["residual"].max_abs == pytest.approx(1.0)
        assert all(d.cycles_different == 0 for d in rep.fields if d.field != "residual")


def _dying_on_the_trajectory(metadata: dict[str, dict[str, str]]) -> Tick:
    if metadata.get("trajectory", {}).get("text"):
        os._exit(3)
    return Tick.from_metadata(metadata)


def test_a_worker_that_dies_mid_log_is_an_error_and_leaves_no_slot_files(live_log: Path,
                                                                       workers_only: None) -> None:
    """The workers step the batches before the trajectory is loaded, then die on the first one
    after it: the caller gets the error, and the shared files the records went through are gone."""
    shm = Path("/dev/shm")
    before = set(shm.glob("rtcontrol-rerun-*")) if shm.is_dir() else set()
    log = replay.read_log(live_log)
    with pytest.raises(replay.RerunWorkerError, match="ended abruptly"):
        replay.rerun(_Cut(log, list(range(50, len(log.records), 50))), _dying_on_the_trajectory, jobs=2)
    if shm.is_dir():
        assert set(shm.glob("rtcontrol-rerun-*")) <= before


def test_slots_carry_records_grow_and_refuse_what_they_cannot_carry() -> None:
    rr = RR
    log = replay.read_log(DATA / "rerun_fixture_short_line.mcap")
    slots = rr._Slots(2)
    try:
        small = slots.put(log.records[:10])
        assert small is not None
        assert rr._shared_records(small).tobytes() == log.records[:10].tobytes()
        slots.release(small)
        big = np.concatenate([log.records] * 2)      # more than the slot's first file holds
        assert big.nbytes > 1 << 20
        ref = slots.put(big)
        assert ref is not None and ref[0] == small[0] and ref[1] != small[1]
        assert not Path(small[1]).exists()
        assert rr._shared_records(ref).tobytes() == big.tobytes()
        assert slots.put(log.records[::2]) is None                   # not contiguous: pickled
        assert slots.put(log.records[:5]) is not None
        assert slots.put(log.records[:5]) is None                    # none free
    finally:
        slots.close()
        rr._WORKER_MAPS.clear()
    assert not Path(ref[1]).exists()


def _dying_in_a_worker(metadata: dict[str, dict[str, str]]) -> Tick:
    if mp.parent_process() is not None:
        os._exit(3)
    time.sleep(1.0)         # here: the workers have started before the second batch
    return Tick.from_metadata(metadata)


def test_the_head_start_then_the_workers_report_what_one_tick_reports(live_log: Path) -> None:
    """A log long enough that the workers, once started, step the rest: the same report as one
    tick, with a difference placed late in the log; and a worker that dies after the head start
    is still an error."""
    log = replay.read_log(live_log)
    recs = log.records.copy()
    i = len(recs) - 100
    recs["residual"][i] += 1.0
    changed = dataclasses.replace(log, records=recs)
    cuts = list(range(25, len(recs), 25))
    whole = replay.rerun(changed, Tick.from_metadata)
    parallel = replay.rerun(_Cut(changed, cuts), Tick.from_metadata, jobs=2)
    _same_report(parallel, whole)
    assert whole.first_cycle == int(recs["cycle"][i])
    with pytest.raises(replay.RerunWorkerError, match="ended abruptly"):
        replay.rerun(_Cut(log, cuts), _dying_in_a_worker, jobs=2)


def test_slot_files_of_a_killed_re_run_are_removed_by_the_next() -> None:
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    slots = RR._Slots(1)
    stale = Path(slots.dir) / f"rtcontrol-rerun-{int(gone.stdout)}-abc"
    live = Path(slots.dir) / f"rtcontrol-rerun-{os.getpid()}-abc"
    other = Path(slots.dir) / "rtcontrol-rerun-notapid-abc"
    try:
        for f in (stale, live, other):
            f.write_bytes(b"x")
        RR._Slots(1)
        assert not stale.exists() and live.exists() and other.exists()
    finally:
        for f in (stale, live, other):
            f.unlink(missing_ok=True)
