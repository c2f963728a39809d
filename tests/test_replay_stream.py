"""Replay in bounded memory: the streamed reader, the incremental summary, the percentile sketch,
the decimation of the figures, and memory that does not grow with the log.

References are independent: records as pushed into the real recorder (read back from real MCAP
files), numpy's percentile and whole-array reductions on those records, a stride computed by hand.
Memory is measured with tracemalloc (numpy reports its buffers to it), so the bound does not depend
on timing or on the machine.
"""

from __future__ import annotations

import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtcontrol.runtime import replay
from rtcontrol.runtime.events import Reason, State
from rtcontrol.runtime.record import RECORD_DTYPE
from rtcontrol.runtime.recorder import Recorder, RecorderConfig, config_metadata
from rtcontrol.runtime.replay.figures import Decimated
from rtcontrol.runtime.replay.sketch import EXACT, QuantileSketch

PERIOD_NS = 2_000_000
ROOT = Path(__file__).resolve().parents[1]


def records(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = np.zeros(n, RECORD_DTYPE)
    i = np.arange(n)
    r["cycle"] = i + 5
    r["t_ns"] = 10**9 + i * PERIOD_NS
    r["wall_ns"] = r["t_ns"] + 10**18
    r["lateness_ns"] = (i * 7919) % 900_000          # the same range whatever n
    r["lateness_ns"][::97] += 3_000_000               # a tail above the histogram's exact range
    r["compute_ns"] = (i * 104729) % 400_000
    r["fresh"] = 1
    r["fresh"][i % 333 == 7, 1] = 0
    r["missed"] = (i % 333 == 7).astype(np.uint16)
    r["state"] = np.where((i // 500) % 2 == 0, int(State.MOVING), int(State.HOLDING))
    r["reason"][(i % 1000) >= 990] = int(Reason.FEEDBACK_LOST)
    r["x_ref"] = rng.normal(0.0, 0.01, (n, 3))
    r["x_est"] = r["x_ref"] + rng.normal(0.0, 1e-4, (n, 3))
    r["x_true"] = np.nan
    r["x_true"][::3] = r["x_est"][::3] + 1e-5
    r["residual_n"] = rng.normal(0.0, 0.3, n)
    r["dk_error"] = np.abs(rng.normal(0.0, 1e-5, n))
    r["dk_iterations"] = i % 3
    r["scale"] = 1.0
    r["scale"][i % 250 == 0] = 0.75
    r["saturated"] = (i % 250 == 0).astype(np.uint8)
    r["q1M"] = rng.normal(0.0, 0.1, (n, 4))
    r["tau_cmd"] = rng.normal(0.0, 1.0, (n, 4))
    return r


def write(directory: Path, recs: np.ndarray, chunk_bytes: int = 200_000) -> Path:
    md = {"config": config_metadata({"x.toml": "a = 1"})}
    with Recorder(RecorderConfig(directory=directory, chunk_bytes=chunk_bytes, rotate_s=None,
                                 rotate_bytes=None, ring_s=len(recs) * 0.004 + 10), md) as rec:
        for k in range(len(recs)):
            rec.push(recs[k:k + 1].reshape(()))
    (f,) = sorted(directory.glob("*.mcap"))
    return f


# --- the reader -----------------------------------------------------------------------------
@pytest.mark.parametrize("chunk_bytes", [700, 5_000, 4 << 20])
def test_stream_gives_back_the_pushed_records(tmp_path: Path, chunk_bytes: int) -> None:
    """Chunks of 700 bytes split every cycle's messages across chunks; 4 MB holds them all."""
    recs = records(1200)
    f = write(tmp_path, recs, chunk_bytes)
    log = replay.open_log(f)
    got, truth = [], []
    for b in log.batches():
        got.append(b.records)
        truth.append(b.truth)
    assert np.concatenate(got).tobytes() == recs.tobytes()
    assert np.array_equal(np.concatenate(truth), np.isfinite(recs["x_true"]).any(axis=1))
    assert log.complete and log.fields_missing == []
    if chunk_bytes == 700:
        assert log.chunks > 100 and max(len(g) for g in got) < 50


# --- the summary ----------------------------------------------------------------------------
def _numpy_summary(r: np.ndarray) -> dict[str, object]:
    """The quantities of the summary, straight from the whole array."""
    late = r["lateness_ns"].astype(np.float64) / 1e3
    comp = r["compute_ns"].astype(np.float64) / 1e3
    moving = r["state"] == int(State.MOVING)
    e = (r["x_ref"] - r["x_est"])[moving] * 1000.0
    reason = r["reason"].astype(np.int64)
    starts = np.nonzero((reason != 0) & (reason != np.concatenate([[0], reason[:-1]])))[0]
    return {
        "lateness": list(np.percentile(late, [50, 90, 99, 99.9])) + [late.max()],
        "compute": list(np.percentile(comp, [50, 99])) + [comp.max()],
        "rms": np.sqrt(np.mean(e ** 2, axis=0)),
        "max": np.abs(e).max(axis=0),
        "missing": int((r["fresh"] == 0).any(axis=1).sum()),
        "stops": [int(r["cycle"][i]) for i in starts],
        "saturated": int(r["saturated"].sum()),
        "min_scale": float(r["scale"].min()),
        "residual_rms": math.sqrt(float(np.mean(r["residual_n"] ** 2))),
        "moving_s": float(moving.sum()) * PERIOD_NS / 1e9,
    }


@settings(max_examples=25, deadline=None)
@given(cuts=st.lists(st.integers(1, 2999), max_size=12))
def test_summary_does_not_depend_on_batch_boundaries(cuts: list[int]) -> None:
    recs = records(3000)
    bounds = [0, *sorted(set(cuts)), len(recs)]
    truth = np.isfinite(recs["x_true"]).any(axis=1)
    log = replay.LogData(path=Path("x.mcap"), records=recs, snapshot=None,
                         metadata={"run": {"period_s": "0.002"}}, later_metadata=[], texts=[],
                         events=[], log_stats=[], attachments=[], complete=True, chunks=1,
                         bytes_read=0, file_size=0, truth=truth)
    s = replay.Summary()
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=False):
        s.add(replay.Batch(recs[lo:hi], truth[lo:hi]))
    out = s.result(log)
    ref = _numpy_summary(recs)
    lt, cu = out["lateness_us"], out["compute_us"]
    # the tail above 2^20 ns is short: percentiles are numpy's, bit for bit
    assert [lt["p50"], lt["p90"], lt["p99"], lt["p99.9"], lt["max"]] == ref["lateness"]
    assert [cu["p50"], cu["p99"], cu["max"]] == ref["compute"]
    e = out["err_ref_est"]
    np.testing.assert_allclose([e["rms_x_mm"], e["rms_y_mm"], e["rms_psi_mrad"]], ref["rms"], rtol=1e-12)
    assert [e["max_x_mm"], e["max_y_mm"], e["max_psi_mrad"]] == list(ref["max"])
    assert out["cycles_feedback_missing"] == ref["missing"]
    assert [x["cycle"] for x in out["safe_stops"]] == ref["stops"]
    assert out["saturated_cycles"] == ref["saturated"] and out["min_scale"] == ref["min_scale"]
    assert out["dk"]["residual_n_rms_counts"] == pytest.approx(ref["residual_rms"], rel=1e-12)
    assert out["time_in_state_s"]["MOVING"] == pytest.approx(ref["moving_s"], rel=1e-12)
    assert out["cycles"] == 3000 and out["cycle_gaps"] == 0


def test_summary_of_a_stream_equals_the_in_memory_one(tmp_path: Path) -> None:
    f = write(tmp_path, records(2500), chunk_bytes=20_000)
    a = replay.summarize(replay.open_log(f))
    b = replay.summarize(replay.read_log(f))
    assert replay.format_summary(a) == replay.format_summary(b)
    assert a["chunks"] > 10


# --- the percentile sketch ------------------------------------------------------------------
samples = st.lists(st.one_of(st.integers(-2000, 2000), st.integers(0, EXACT - 1),
                             st.integers(EXACT, 10**12), st.integers(-(10**12), -EXACT)),
                   min_size=1, max_size=400)
qs = st.lists(st.floats(0.0, 100.0), min_size=1, max_size=5)


@settings(max_examples=200, deadline=None)
@given(v=samples, q=qs, split=st.integers(0, 400))
def test_sketch_percentiles_equal_numpys(v: list[int], q: list[float], split: int) -> None:
    a = np.array(v, np.int64)
    s = QuantileSketch()
    s.add(a[:split])
    s.add(a[split:])
    assert s.percentiles(q, scale=1e3) == [float(x) for x in np.percentile(a.astype(np.float64) / 1e3, q)]
    assert (s.min, s.max, s.n) == (int(a.min()), int(a.max()), len(a))


@settings(max_examples=200, deadline=None)
@given(v=samples, q=qs)
def test_binned_tail_is_within_its_stated_accuracy(v: list[int], q: list[float]) -> None:
    a = np.array(v, np.int64)
    s = QuantileSketch(tail_cap=0)          # every sample above 2^20 goes to the bins
    s.add(a)
    got = np.array(s.percentiles(q))
    ref = np.percentile(a.astype(np.float64), q)
    srt = np.sort(a.astype(np.float64))
    # bound: 2^-17 of the larger of the two order statistics each percentile lies between
    h = (len(a) - 1) * np.asarray(q) / 100.0
    lo = srt[np.floor(h).astype(int)]
    hi = srt[np.minimum(np.floor(h).astype(int) + 1, len(a) - 1)]
    bound = np.maximum(np.abs(lo), np.abs(hi)) * 2.0 ** -17
    assert np.all(np.abs(got - ref) <= bound + 1e-9 * np.abs(ref) + 1e-12)


# --- figures --------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 3000), cuts=st.lists(st.integers(1, 2999), max_size=10),
       cap=st.integers(10, 500))
def test_decimation_keeps_every_step_th_cycle(n: int, cuts: list[int], cap: int) -> None:
    recs = np.zeros(n, RECORD_DTYPE)
    recs["t_ns"] = np.arange(n) * 7
    recs["x_true"] = np.nan
    truth = np.zeros(n, bool)
    d = Decimated(max_points=cap)
    bounds = [0, *sorted({c for c in cuts if c < n}), n]
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=False):
        d.add(replay.Batch(recs[lo:hi], truth[lo:hi]))
    kept = d.series()
    step = 1
    while math.ceil(n / step) > cap:       # the smallest power of two that fits
        step *= 2
    assert d.step == step
    assert np.array_equal(kept["t_ns"], recs["t_ns"][::step])
    assert d.lateness.n == n


# --- memory ---------------------------------------------------------------------------------
class NullTick:
    @classmethod
    def from_metadata(cls, md: object) -> NullTick:
        return cls()

    def restore(self, prev: object) -> None:
        pass

    def rerun_step(self, rin: object, rout: object) -> None:
        return None


def _peak(fn) -> int:  # type: ignore[no-untyped-def]
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.fixture(scope="module")
def short_and_long(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    n = 1_500
    a = write(tmp_path_factory.mktemp("short"), records(n, seed=1), chunk_bytes=50_000)
    b = write(tmp_path_factory.mktemp("long"), records(4 * n, seed=1), chunk_bytes=50_000)
    return a, b


GROWTH_LIMIT = 1 << 20      # bytes; holding the extra 4 500 records alone would take 2.7 MB


@pytest.mark.parametrize("job", ["summary", "csv", "rerun"])
def test_memory_does_not_grow_with_the_log(short_and_long: tuple[Path, Path], tmp_path: Path,
                                           job: str) -> None:
    def run(f: Path) -> None:
        log = replay.open_log(f)
        if job == "summary":
            replay.summarize(log)
        elif job == "csv":
            replay.export_csv(log, tmp_path / f.parent.name)
        else:
            assert replay.rerun(log, NullTick.from_metadata).cycles > 0

    short, long = short_and_long
    run(short)                  # imports and first-use caches out of the way
    growth = _peak(lambda: run(long)) - _peak(lambda: run(short))
    assert growth < GROWTH_LIMIT, f"{job}: peak grew by {growth / 1e6:.1f} MB for 4x the cycles"


def test_cli_output_goes_where_it_did(short_and_long: tuple[Path, Path], tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    """One pass feeds summary, figures and CSV; a CSV directory that cannot be written is
    reported after the summary, as before."""
    from rtcontrol.cli import main as cli_main

    short, _ = short_and_long
    blocker = tmp_path / "file"
    blocker.write_text("")
    rc = cli_main(["replay", str(short), "--csv", str(blocker / "csv"), "--no-progress"])
    out = capsys.readouterr()
    assert rc == 3 and "cycles" in out.out and out.err.startswith("rtcontrol replay: --csv:")
    assert cli_main(["replay", str(short), "--csv", str(tmp_path / "csv"), "--no-progress"]) == 0
    assert "csv: 7 files" in capsys.readouterr().out     # 6 channels (truth included), events


def test_rerun_of_a_log_written_before_the_split_is_bit_identical() -> None:
    """tests/data/rerun_fixture_short_line.mcap: a lockstep emulator run of short_line.toml
    written by the code before replay was split and streamed."""
    from rtcontrol.runtime.tick import Tick

    log = replay.open_log(ROOT / "tests/data/rerun_fixture_short_line.mcap")
    rep = replay.rerun(log, Tick.from_metadata)
    assert rep.identical, replay.format_rerun(rep)
    assert rep.cycles == 1026 and rep.rebuilds == [163]
    compared = {d.field for d in rep.fields}
    assert {"state", "tau_cmd", "x_est", "x_ref", "wrench", "q_used"} <= compared
    # outputs the record gained after the fixture was written are listed, not compared
    assert not (compared & set(log.fields_missing))


# --- damaged files --------------------------------------------------------------------------
FIXTURE_BYTES = (ROOT / "tests/data/rerun_fixture_short_line.mcap").read_bytes()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flips=st.lists(st.tuples(st.integers(8, len(FIXTURE_BYTES) - 1), st.integers(0, 255)),
                      min_size=1, max_size=20),
       cut=st.one_of(st.none(), st.integers(8, len(FIXTURE_BYTES))))
def test_damaged_file_is_summarised_or_refused_in_one_line(tmp_path: Path, flips: list[tuple[int, int]],
                                                           cut: int | None) -> None:
    b = bytearray(FIXTURE_BYTES)
    for i, v in flips:
        b[i] = v
    p = tmp_path / "damaged.mcap"
    p.write_bytes(bytes(b[:cut]))
    try:
        s = replay.summarize(replay.open_log(p))
    except replay.LogError as exc:
        assert "\n" not in str(exc)
        return
    text = replay.format_summary(s)
    assert s["cycles"] <= 1026 and "file" in text
