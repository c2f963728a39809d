"""Records of a log, batch by batch: the per-cycle channels joined back into `RECORD_DTYPE` rows.

`LogStream` reads the file chunk by chunk and hands out `Batch`es of complete cycles in cycle
order, holding back only the cycles whose messages may still be arriving (a chunk can end in
the middle of a cycle's messages). Memory stays bounded by a few chunks whatever the file's
length. `read_log` gathers a whole (small) log into a `LogData` in memory; both are sources for
the summary, figures, CSV export and re-run, which only ever iterate `batches()`.

A cycle is complete when every per-cycle channel that carries messages has it (a cut-off tail is
dropped). A channel that lags the others by more than `MAX_PENDING` cycles is given up on for the
cycles it lacks, as if it never carried them; a message for a cycle already handed out (out of
order beyond that window, or repeated) is ignored and counted in `problems`.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from rtcontrol.runtime import log_schema as ls
from rtcontrol.runtime.record import RECORD_DTYPE
from rtcontrol.runtime.replay.mcap_chunks import ChunkReader, LogError, check_magic

MAX_PENDING = 32768          # cycles a channel may run ahead of the slowest one (~22 MB of rows)
BATCH = 65536                # rows per batch handed out by an in-memory log

Progress = Callable[[int, int], None]


@dataclass
class Batch:
    records: np.ndarray                       # RECORD_DTYPE, complete cycles in cycle order
    truth: np.ndarray                         # bool per record: /truth present
    events: list[dict[str, Any]] = field(default_factory=list)     # /events read since the last batch
    texts: list[dict[str, Any]] = field(default_factory=list)      # /text messages, likewise
    log_stats: list[dict[str, Any]] = field(default_factory=list)  # /log_stats, likewise


class LogSource(Protocol):
    """What the summary, figures, export and re-run read. The side information is final once
    `batches()` has run to its end (a stream learns it as it reads)."""

    path: Path
    metadata: dict[str, dict[str, str]]        # metadata records before the first chunk
    later_metadata: list[tuple[str, dict[str, str]]]
    snapshot: np.ndarray | None                # the record before the first one (rotated files)
    texts: list[dict[str, Any]]                # /text messages (texts taking effect at a cycle)
    attachments: list[str]
    complete: bool                             # footer reached: cleanly closed
    chunks: int
    bytes_read: int
    file_size: int
    problems: list[str]
    fields_missing: list[str]                  # record fields absent from the log

    def batches(self, progress: Progress | None = None, *,
                json_topics: Collection[str] | None = None) -> Iterator[Batch]: ...


_Plan = tuple[list[tuple[int, int, int]], list[tuple[str, str]], list[str]]
_PLANS: dict[np.dtype, _Plan] = {}


def _plan(src: np.dtype) -> _Plan:
    """How a channel's rows fill record fields: byte runs (source offset, record offset, length)
    for fields of the same type on both sides, adjacent fields merged; (channel field, record
    field) pairs converted by value; the record fields filled."""
    plan = _PLANS.get(src)
    if plan is None:
        runs: list[tuple[int, int, int]] = []
        convert: list[tuple[str, str]] = []
        filled: list[str] = []
        for name in src.names or ():
            rf = ls.RECORD_FIELD_OF_ROS.get(name)
            if name == "_encap" or rf is None:
                continue
            sf, so = src.fields[name][:2]           # type: ignore[index]
            df, do = RECORD_DTYPE.fields[rf][:2]    # type: ignore[index]
            if df.shape != sf.shape:
                continue
            filled.append(rf)
            if sf != df:
                convert.append((name, rf))
            elif runs and runs[-1][0] + runs[-1][2] == so and runs[-1][1] + runs[-1][2] == do:
                runs[-1] = (runs[-1][0], runs[-1][1], runs[-1][2] + sf.itemsize)
            else:
                runs.append((so, do, sf.itemsize))
        plan = _PLANS[src] = (runs, convert, filled)
    return plan


def _copy_fields(src: np.ndarray, dst: np.ndarray, present: set[str]) -> None:
    """The record fields a channel's rows carry, into `dst` (RECORD_DTYPE rows, as many)."""
    runs, convert, filled = _plan(src.dtype)
    s8 = np.ascontiguousarray(src).view(np.uint8).reshape(len(src), src.dtype.itemsize)
    d8 = dst.view(np.uint8).reshape(len(dst), RECORD_DTYPE.itemsize)
    for so, do, k in runs:
        d8[:, do:do + k] = s8[:, so:so + k]
    for name, rf in convert:
        dst[rf] = src[name]
    present.update(filled)


def _copy_truth(tarr: np.ndarray, rows: np.ndarray, recs: np.ndarray, truth: np.ndarray,
                present: set[str]) -> None:
    """`x_true` of the /truth rows `rows` into the records flagged in `truth`: the field alone,
    not the channel's rows copied into whole records first (the other fields it fills are
    dropped there anyway)."""
    runs, convert, filled = _plan(tarr.dtype)
    present.update(filled)
    if "x_true" not in filled:
        return
    name = next(n for n in tarr.dtype.names or () if ls.RECORD_FIELD_OF_ROS.get(n) == "x_true")
    recs["x_true"][truth] = tarr[name][rows]


def _first_per_cycle(arr: np.ndarray) -> np.ndarray:
    """Rows sorted by cycle, the first of each cycle kept (the usual case: already so)."""
    c = arr["cycle"]
    if len(c) < 2 or bool((c[1:] > c[:-1]).all()):
        return arr
    _, i = np.unique(c, return_index=True)
    return arr[i]


def _concat(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rows of one channel dtype joined as bytes (np.concatenate would drop the padding)."""
    size = a.dtype.itemsize
    raw = np.concatenate([np.ascontiguousarray(a).view(np.uint8).reshape(-1, size),
                          np.ascontiguousarray(b).view(np.uint8).reshape(-1, size)])
    return raw.reshape(-1).view(a.dtype)


class _Joiner:
    """Per-cycle channel rows in, complete records out, a watermark behind the slowest channel."""

    def __init__(self, rd: ChunkReader) -> None:
        self.rd = rd
        self.pending: dict[str, np.ndarray] = {}
        self.seen: set[str] = set()
        self.truth: np.ndarray | None = None
        self.done = -1                       # highest cycle handed out or passed
        self.late = 0
        self.present: set[str] = set()
        self.snapshot: np.ndarray | None = None

    def _rows(self, topic: str, parts: list[np.ndarray]) -> np.ndarray | None:
        ch = self.rd.channel_of(topic)
        if ch is None or ch.dtype is None:
            return None
        raw = np.concatenate(parts) if len(parts) > 1 else parts[0]
        return np.ascontiguousarray(raw).reshape(-1).view(ch.dtype)

    def _append(self, topic: str, new: np.ndarray, old: np.ndarray | None) -> np.ndarray:
        cyc = new["cycle"].astype(np.int64)
        keep = cyc > self.done
        if not keep.all():
            self.late += int((~keep).sum())
            new = new[keep]
        if old is not None and len(old):
            if old.dtype != new.dtype:       # the schema changed mid-file: not joinable
                self.rd.problems.append(f"{topic}: layout changed inside the file; later rows skipped")
                return old
            new = _concat(old, new)
        return _first_per_cycle(new)

    def add(self, parts: dict[str, list[np.ndarray]]) -> None:
        for topic, p in parts.items():
            rows = self._rows(topic, p)
            if rows is None or len(rows) == 0:
                continue
            if topic == ls.SNAPSHOT_TOPIC:
                if self.snapshot is None:
                    tmp = np.zeros(1, RECORD_DTYPE)
                    tmp["x_true"] = np.nan
                    _copy_fields(rows[:1], tmp, set())
                    self.snapshot = tmp.reshape(())
                continue
            if topic == "/truth":
                self.truth = self._append(topic, rows, self.truth)
            elif topic in ls.PER_CYCLE_TOPICS:
                self.seen.add(topic)
                self.pending[topic] = self._append(topic, rows, self.pending.get(topic))

    def _watermark(self, final: bool) -> int:
        ends = {t: int(a["cycle"][-1]) for t, a in self.pending.items() if len(a)}
        if self.truth is not None and len(self.truth):
            ends_truth = int(self.truth["cycle"][-1])
        else:
            ends_truth = self.done
        top = max([*ends.values(), ends_truth, self.done])
        if final:
            return top
        if "/cycle" not in self.seen:
            return top - MAX_PENDING
        # a seen channel with nothing pending has nothing beyond the watermark: it lags
        w = min(ends.get(t, self.done) for t in self.seen)
        w -= 1          # a cycle's /truth row follows its per-cycle rows: hold the newest back
        for t in ls.PER_CYCLE_TOPICS:        # registered, silent so far: wait a while for it
            if t not in self.seen and self.rd.channel_of(t) is not None:
                lo = min((int(a["cycle"][0]) for a in self.pending.values() if len(a)), default=top)
                if top - lo < MAX_PENDING:
                    w = min(w, lo - 1)
        return max(w, top - MAX_PENDING)

    def take(self, final: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Records (and their truth flags) of every complete cycle up to the watermark."""
        w = self._watermark(final)
        if w <= self.done:
            return np.zeros(0, RECORD_DTYPE), np.zeros(0, bool)
        upto: dict[str, np.ndarray] = {}
        for t, a in self.pending.items():
            k = int(np.searchsorted(a["cycle"], w, side="right"))
            upto[t], self.pending[t] = a[:k], a[k:]
        spine = upto.get("/cycle")
        if spine is None or len(spine) == 0:
            cycles = np.zeros(0, np.uint64)
        else:
            cycles = spine["cycle"]
        aligned = all(len(a) == len(cycles) and np.array_equal(a["cycle"], cycles) for a in upto.values())
        if not aligned:     # keep the cycles present on every per-cycle channel
            keep = np.ones(len(cycles), bool)
            for a in upto.values():
                keep &= np.isin(cycles, a["cycle"])
            cycles = cycles[keep]
        recs = np.zeros(len(cycles), RECORD_DTYPE)
        recs["x_true"] = np.nan
        for a in upto.values():
            sel = a if aligned else a[np.searchsorted(a["cycle"], cycles)]
            _copy_fields(sel, recs, self.present)
        truth = np.zeros(len(cycles), bool)
        if self.truth is not None and len(self.truth):
            k = int(np.searchsorted(self.truth["cycle"], w, side="right"))
            tarr, self.truth = self.truth[:k], self.truth[k:]
            if len(cycles) and len(tarr):
                c = tarr["cycle"]
                pos = np.minimum(np.searchsorted(c, cycles), len(c) - 1)
                truth = c[pos] == cycles
                _copy_truth(tarr, pos[truth], recs, truth, self.present)
        self.done = w
        return recs, truth


class LogStream:
    """A log file read in bounded memory; every `batches()` call is a fresh pass over the file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.file_size = check_magic(self.path)
        self.metadata: dict[str, dict[str, str]] = {}
        self.later_metadata: list[tuple[str, dict[str, str]]] = []
        self.snapshot: np.ndarray | None = None
        self.texts: list[dict[str, Any]] = []
        self.attachments: list[str] = []
        self.complete = False
        self.chunks = 0
        self.bytes_read = 0
        self.problems: list[str] = []
        self.fields_missing: list[str] = []
        self.read_through = False             # a pass reached the end: the above are final
        self.texts_known = False              # `texts` is complete

    def batches(self, progress: Progress | None = None, *,
                json_topics: Collection[str] | None = None) -> Iterator[Batch]:
        """One pass; `json_topics` limits the JSON messages decoded into the batches (None: all)."""
        rd = ChunkReader(self.path, progress, json_topics=json_topics)
        join = _Joiner(rd)
        texts: list[dict[str, Any]] = []
        self.metadata = rd.metadata
        self.later_metadata = rd.later_metadata
        self.attachments = rd.attachments
        self.problems = rd.problems
        cycles_seen = False
        for _ in rd.chunks():
            parts, msgs = rd.take()
            join.add(parts)
            self.snapshot = join.snapshot
            recs, truth = join.take()
            new_texts = msgs.get(ls.TEXT_TOPIC, [])
            texts.extend(new_texts)
            cycles_seen = cycles_seen or "/cycle" in join.seen
            yield Batch(recs, truth, msgs.get(ls.EVENTS_TOPIC, []), new_texts, msgs.get(ls.STATS_TOPIC, []))
        recs, truth = join.take(final=True)
        if len(recs):
            yield Batch(recs, truth)
        if not cycles_seen:
            rd.problems.append("no /cycle messages")
        if join.late:
            rd.problems.append(f"{join.late} message(s) for cycles already passed (out of order or "
                               "repeated) ignored")
        join.present.add("x_true")
        self.fields_missing = [n for n in RECORD_DTYPE.names or () if n not in join.present]
        self.texts = sorted(texts, key=lambda t: int(t.get("cycle", 0)))
        self.complete, self.chunks, self.bytes_read = rd.complete, rd.chunks_read, rd.bytes_read
        self.read_through = self.texts_known = True

    def scan_texts(self, progress: Progress | None = None) -> None:
        """A quick pass for the texts alone (the records are not decoded)."""
        texts = self._scan_texts(progress, skip=True)
        if texts is None:       # a channel defined in a chunk passed over: read every chunk
            texts = self._scan_texts(progress, skip=False) or []
        self.texts = sorted(texts, key=lambda t: int(t.get("cycle", 0)))
        self.texts_known = True

    def _scan_texts(self, progress: Progress | None, skip: bool) -> list[dict[str, Any]] | None:
        """The /text messages; with `skip`, chunks whose message indexes show none are not
        inflated (None if that left a message's channel undefined: the pass must not skip)."""
        rd = ChunkReader(self.path, progress, json_only=True, json_topics=(ls.TEXT_TOPIC,),
                         skip_unwanted=skip)
        texts: list[dict[str, Any]] = []
        for _ in rd.chunks():
            texts.extend(rd.take()[1].get(ls.TEXT_TOPIC, []))
        if rd.chunks_skipped and any(p.startswith("message on unknown channel") for p in rd.problems):
            return None
        return texts


def open_log(path: str | Path) -> LogStream:
    return LogStream(path)


@dataclass
class LogData:
    path: Path
    records: np.ndarray                        # RECORD_DTYPE, complete cycles in cycle order
    snapshot: np.ndarray | None                # the record before the first one (rotated files)
    metadata: dict[str, dict[str, str]]        # metadata records before the first chunk
    later_metadata: list[tuple[str, dict[str, str]]]
    texts: list[dict[str, Any]]                # /text messages (texts taking effect at a cycle)
    events: list[dict[str, Any]]               # /events foxglove.Log messages
    log_stats: list[dict[str, Any]]
    attachments: list[str]
    complete: bool                             # footer reached: cleanly closed
    chunks: int
    bytes_read: int
    file_size: int
    problems: list[str] = field(default_factory=list)
    fields_missing: list[str] = field(default_factory=list)   # record fields absent from the log
    truth: np.ndarray | None = None            # bool per record: /truth present

    @property
    def has_truth(self) -> bool:
        return self.truth is not None and bool(self.truth.any())

    def batches(self, progress: Progress | None = None, *,
                json_topics: Collection[str] | None = None) -> Iterator[Batch]:
        """The records in slices (views: changes to `records` are seen), side channels first."""
        n = len(self.records)
        truth = self.truth if self.truth is not None else np.zeros(n, bool)
        for lo in range(0, max(n, 1), BATCH):
            if progress is not None:
                progress(lo, n)
            first = lo == 0
            yield Batch(self.records[lo:lo + BATCH], truth[lo:lo + BATCH],
                        list(self.events) if first else [], list(self.texts) if first else [],
                        list(self.log_stats) if first else [])
        if progress is not None:
            progress(n, n)


def read_log(path: str | Path, progress: Progress | None = None) -> LogData:
    """Read a whole log file (complete or cut short) into memory: for logs that fit in it; the
    replay command streams instead."""
    s = LogStream(path)
    recs: list[np.ndarray] = []
    truths: list[np.ndarray] = []
    events: list[dict[str, Any]] = []
    stats: list[dict[str, Any]] = []
    for b in s.batches(progress):
        recs.append(b.records)
        truths.append(b.truth)
        events.extend(b.events)
        stats.extend(b.log_stats)
    records = np.concatenate(recs) if recs else np.zeros(0, RECORD_DTYPE)
    truth = np.concatenate(truths) if truths else np.zeros(0, bool)
    return LogData(path=s.path, records=records, snapshot=s.snapshot, metadata=s.metadata,
                   later_metadata=s.later_metadata, texts=s.texts, events=events, log_stats=stats,
                   attachments=s.attachments, complete=s.complete, chunks=s.chunks,
                   bytes_read=s.bytes_read, file_size=s.path.stat().st_size, problems=s.problems,
                   fields_missing=s.fields_missing, truth=truth)


__all__ = ["Batch", "LogData", "LogError", "LogSource", "LogStream", "open_log", "read_log"]
