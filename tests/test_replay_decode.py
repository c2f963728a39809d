"""The replay reader's whole-chunk decoding and the re-run's batch comparison, against independent
computations: byte slices taken one message at a time, the records as pushed into the real
recorder (read back from real MCAP files), files written with the mcap library's own writer, and
a field-by-field comparison written out per record with Python floats."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer

from rtcontrol.runtime import log_schema as ls
from rtcontrol.runtime import replay
from rtcontrol.runtime.record import OUTPUT_FIELDS, RECORD_DTYPE
from rtcontrol.runtime.recorder import Recorder, RecorderConfig, config_metadata
from rtcontrol.runtime.replay.mcap_chunks import LogError, _gather
from rtcontrol.runtime.replay.rerun import Comparison

PERIOD_NS = 2_000_000


# --- the gather of fixed-size messages ------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(data=st.data(), size=st.integers(1, 64), gaps=st.lists(st.integers(0, 40), max_size=60))
def test_gather_equals_one_slice_per_message(data: st.DataObject, size: int, gaps: list[int]) -> None:
    starts, pos = [], data.draw(st.integers(0, 10))
    for g in gaps:
        starts.append(pos)
        pos += size + g
    tail = data.draw(st.integers(0, 10))
    chunk = data.draw(st.binary(min_size=pos + tail, max_size=pos + tail))
    arr = np.frombuffer(chunk, np.uint8)
    got = _gather(arr, np.array(starts, np.int64), size)
    want = [chunk[s:s + size] for s in starts]
    assert got.shape == (len(starts), size)
    assert [bytes(row) for row in got] == want


def test_gather_refuses_overlapping_or_outlying_messages() -> None:
    arr = np.arange(100, dtype=np.uint8)
    with pytest.raises(LogError):
        _gather(arr, np.array([0, 5]), 8)
    with pytest.raises(ValueError):
        _gather(arr, np.array([0, 95]), 8)


# --- records among irregular JSON messages ----------------------------------------------------
def records(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = np.zeros(n, RECORD_DTYPE)
    raw = r.view(np.uint8).reshape(n, -1)
    raw[:] = rng.integers(0, 256, raw.shape, dtype=np.uint8)     # every bit pattern, NaNs too
    r["cycle"] = np.arange(n) + 3
    r["t_ns"] = 10**9 + np.arange(n) * PERIOD_NS
    return r


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(events=st.lists(st.integers(0, 399), max_size=40), text_at=st.integers(0, 399),
       chunk_bytes=st.sampled_from([3_000, 40_000, 4 << 20]), seed=st.integers(0, 2**16))
def test_records_among_irregular_json_messages(tmp_path_factory: pytest.TempPathFactory, events: list[int],
                                              text_at: int, chunk_bytes: int, seed: int) -> None:
    """Events at arbitrary cycles break the even spacing of the per-cycle messages in a chunk;
    the records come back as pushed, with or without the JSON topics decoded, and the texts pass
    (which passes over chunks without /text) finds the text the full pass finds."""
    d = tmp_path_factory.mktemp("irregular")
    recs = records(400, seed)
    md = {"config": config_metadata({"x.toml": "a = 1"})}
    with Recorder(RecorderConfig(directory=d, chunk_bytes=chunk_bytes, rotate_s=None, rotate_bytes=None,
                                 ring_s=10.0), md) as rec:
        tid = rec.attach_text("trajectory", "offset = 1")
        for i in range(len(recs)):
            rec.push(recs[i:i + 1].reshape(()))
            for _ in range(events.count(i)):
                rec.push_event(int(recs["cycle"][i]), int(recs["t_ns"][i]), 2, 1, 0, 3)
            if i == text_at:
                rec.mark_text(tid, int(recs["cycle"][i]), int(recs["t_ns"][i]))
    (f,) = sorted(d.glob("*.mcap"))
    full = replay.open_log(f)
    everything = list(full.batches())
    texts_only = replay.open_log(f)
    some = list(texts_only.batches(json_topics=(ls.TEXT_TOPIC,)))
    for batches in (everything, some):
        got = np.concatenate([b.records for b in batches])
        assert got.tobytes() == recs.tobytes()
    assert sum(len(b.events) for b in everything) >= len(events)
    assert sum(len(b.events) for b in some) == 0
    assert [t["cycle"] for t in full.texts] == [int(recs["cycle"][text_at])]
    scanned = replay.open_log(f)
    scanned.scan_texts()
    assert scanned.texts == full.texts == texts_only.texts


def _mcap_file(path: Path, late_text_channel: bool) -> None:
    """A file from the mcap library's writer, one message per chunk: /events first, then (in a
    later chunk holding only /events messages) the /text channel's definition, its message in a
    chunk after that."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1, compression=CompressionType.NONE)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        ev = w.register_channel("/events", "json", sid)
        text = None if late_text_channel else w.register_channel(ls.TEXT_TOPIC, "json", sid)
        for i in range(12):
            w.add_message(ev, log_time=i, publish_time=i, data=json.dumps({"i": i}).encode())
            if i == 8 and text is None:     # by then the reader knows /events' channel
                text = w.register_channel(ls.TEXT_TOPIC, "json", sid)
        assert text is not None
        w.add_message(text, log_time=9, publish_time=9,
                      data=json.dumps({"cycle": 7, "name": "trajectory", "text": "t"}).encode())
        w.finish()


@pytest.mark.parametrize("late", [False, True])
def test_texts_pass_falls_back_when_a_passed_chunk_defined_a_channel(tmp_path: Path, late: bool) -> None:
    f = tmp_path / "x.mcap"
    _mcap_file(f, late)
    log = replay.open_log(f)
    log.scan_texts()
    assert [(t["cycle"], t["text"]) for t in log.texts] == [(7, "t")]
    # the pass that skips is what the fallback is for (else this test would not test it)
    assert (log._scan_texts(None, skip=True) is None) == late


# --- the batch comparison -------------------------------------------------------------------
def _bits(v: object) -> bytes:
    return np.asarray(v).tobytes()


def _reference(logged: np.ndarray, rerun: np.ndarray) -> dict[str, tuple[int, int | None]]:
    """(records differing, first differing cycle) per output field, record by record: a float
    element is equal when its bits are, or when both are NaN (any payload)."""
    out: dict[str, tuple[int, int | None]] = {}
    for name in OUTPUT_FIELDS:
        count, first = 0, None
        for a, b in zip(logged, rerun, strict=True):
            va, vb = np.atleast_1d(a[name]).tolist(), np.atleast_1d(b[name]).tolist()
            same = True
            for x, y in zip(va, vb, strict=True):
                if isinstance(x, float):
                    bits = struct.pack("<d", x) == struct.pack("<d", y)
                    same &= bits or (math.isnan(x) and math.isnan(y))
                else:
                    same &= x == y
            if not same:
                count += 1
                first = int(a["cycle"]) if first is None else first
        out[name] = (count, first)
    return out


_FLOAT_OUTPUTS = [n for n in OUTPUT_FIELDS if RECORD_DTYPE.fields[n][0].base.kind == "f"]  # type: ignore[index]
_INT_OUTPUTS = [n for n in OUTPUT_FIELDS if n not in _FLOAT_OUTPUTS]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**16),
       changes=st.lists(st.tuples(st.integers(0, 29), st.sampled_from(_FLOAT_OUTPUTS + _INT_OUTPUTS),
                                  st.sampled_from(["ulp", "sign0", "nan_payload", "nan", "int"])),
                        max_size=8))
def test_comparison_equals_a_per_record_one(seed: int, changes: list[tuple[int, str, str]]) -> None:
    rng = np.random.default_rng(seed)
    logged = np.zeros(30, RECORD_DTYPE)
    for name in OUTPUT_FIELDS:
        shape = logged[name].shape
        logged[name] = rng.normal(0, 1, shape) if name in _FLOAT_OUTPUTS else rng.integers(0, 5, shape)
    logged["cycle"] = np.arange(30) + 100
    rerun = logged.copy()
    for row, name, how in changes:
        cell = rerun[name][row:row + 1].reshape(-1)     # a view of the record's first element
        if name in _INT_OUTPUTS or how == "int":
            if name in _INT_OUTPUTS:
                cell[0] = (int(cell[0]) + 1) % 3
            continue
        if how == "ulp":
            cell[0] = np.nextafter(cell[0], np.inf)
        elif how == "sign0":
            logged[name][row:row + 1].reshape(-1)[0] = 0.0
            cell[0] = -0.0
        elif how == "nan_payload":      # NaN on both sides, another payload: equal
            logged[name][row:row + 1].reshape(-1)[0] = np.nan
            cell.view(np.uint64)[0] = 0x7FF8_0000_0000_0001
        else:
            cell[0] = np.nan
    c = Comparison()
    c.add(logged, rerun)
    diffs, first = c.result()
    got = {d.field: (d.cycles_different, d.first_cycle) for d in diffs}
    want = _reference(logged, rerun)
    assert got == want
    firsts = [v[1] for v in want.values() if v[1] is not None]
    assert first == (min(firsts) if firsts else None)


# --- the re-run's batches ---------------------------------------------------------------------
class _Cut:
    """A log's records handed out in batches cut at the given places (a stand-in for the chunk
    boundaries of a file), the side information as the log has it."""

    def __init__(self, log: replay.LogData, records: np.ndarray, cuts: list[int]) -> None:
        self.log, self.records, self.cuts = log, records, sorted(set(cuts))

    def __getattr__(self, name: str) -> object:
        return getattr(self.log, name)

    def batches(self, progress: object = None, *, json_topics: object = None):  # type: ignore[no-untyped-def]
        bounds = [0, *[c for c in self.cuts if 0 < c < len(self.records)], len(self.records)]
        first = True
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
            yield replay.Batch(self.records[lo:hi], np.zeros(hi - lo, bool),
                               texts=list(self.log.texts) if first else [])
            first = False


@pytest.fixture(scope="module")
def fake_tick_log(tmp_path_factory: pytest.TempPathFactory) -> replay.LogData:
    from test_replay import make_log

    d = tmp_path_factory.mktemp("fake")
    make_log(d, n=700, rotate_at=None, load_at=400)
    (f,) = sorted(d.glob("*.mcap"))
    return replay.read_log(f)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cuts=st.lists(st.integers(1, 699), max_size=8), at_text=st.booleans(),
       dropped=st.lists(st.integers(1, 698), max_size=4, unique=True))
def test_rerun_does_not_depend_on_batch_boundaries(fake_tick_log: replay.LogData, cuts: list[int],
                                                  at_text: bool, dropped: list[int]) -> None:
    """Batches cut anywhere (also right at the record where the text takes effect), cycles
    missing: the same report as one batch, the tick rebuilt once at the text's cycle, every gap
    in the cycle sequence counted."""
    from test_replay import FakeTick

    keep = np.ones(700, bool)
    keep[dropped] = False
    recs = fake_tick_log.records[keep]
    text_index = int(np.flatnonzero(recs["cycle"] == 400)[0]) if 400 not in dropped else None
    if at_text and text_index is not None:
        cuts = [*cuts, text_index]
    whole = replay.rerun(_Cut(fake_tick_log, recs, []), FakeTick.from_metadata)
    cut = replay.rerun(_Cut(fake_tick_log, recs, cuts), FakeTick.from_metadata)
    assert cut.cycles == whole.cycles == int(keep.sum())
    assert cut.fields == whole.fields and cut.first_cycle == whole.first_cycle
    assert cut.notes == whole.notes and cut.rebuilds == whole.rebuilds
    assert whole.rebuilds == ([] if text_index is None else [400])
    gaps = int(np.count_nonzero(np.diff(recs["cycle"].astype(np.int64)) != 1))
    assert any(f"{gaps} gap(s)" in n for n in whole.notes) == (gaps > 0)
    assert whole.identical == (not dropped)
