"""Read a control log back: records, events, texts, metadata; summary, figures, CSV, re-run.

The reader streams the file from the start and never needs the summary section, so a file cut
short by a SIGKILL is read up to its last complete chunk (each chunk's CRC is checked). It follows
the MCAP spec directly rather than going through `mcap.StreamReader`, for speed: messages inside a
chunk are located through the chunk's message index records (which follow it in the data
section) with numpy, and fixed-size CDR messages are decoded as a whole per chunk with a numpy
dtype built from the schema text stored in the file. A chunk whose indexes are missing (the last
one of a killed run) or that holds other records is walked record by record instead.

`rerun` feeds every logged cycle's inputs through a tick rebuilt from the log's metadata and
compares the outputs it computes with the logged ones, bit for bit (NaN equals NaN).
"""

from __future__ import annotations

import json
import mmap
import struct
import sys
import time
import zlib
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from rtcontrol.runtime import log_schema as ls
from rtcontrol.runtime.events import REASON_TEXT, Reason, State
from rtcontrol.runtime.record import OUTPUT_FIELDS, RECORD_DTYPE, RECORD_SIZE, pack_io

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 0x07, 0x09, 0x0C, 0x0F
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<BQHIQQ")     # opcode, length, channel, sequence, log_time, publish_time
_MSG_HEAD = _MSG.size                # 31: message data starts here within the record
_CHUNK_HEAD = struct.Struct("<QQQI")


class LogError(RuntimeError):
    """The file is not a readable rtcontrol log."""


@dataclass
class _Channel:
    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema_text: str
    dtype: np.dtype | None = None      # fixed CDR layout, when the schema is one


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


def _gather(arr: np.ndarray, chunk: bytes, starts: np.ndarray, size: int) -> np.ndarray:
    """Rows of `size` bytes starting at `starts`, as a (n, size) uint8 array.

    A channel's messages are usually evenly spaced in a chunk (one per cycle, the same set of
    channels every cycle), broken only where an event or a /truth gap intervenes: each evenly
    spaced run is copied with one strided view."""
    n = len(starts)
    if n == 0:
        return np.zeros((0, size), np.uint8)
    if n == 1:
        first = int(starts[0])
        return arr[first:first + size].reshape(1, size).copy()
    d = np.diff(starts)
    # a run continues while the spacing equals the previous spacing
    brk = np.flatnonzero(d[1:] != d[:-1]) + 1
    bounds = [0, *brk.tolist(), n - 1]
    if len(bounds) > n // 4 + 2:        # irregular: per-message slices are cheaper
        joined = b"".join([chunk[o:o + size] for o in starts.tolist()])
        return np.frombuffer(joined, np.uint8).reshape(n, size)
    out = np.empty((n, size), np.uint8)
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        first = int(starts[lo])
        m = hi - lo + 1
        stride = int(d[lo]) if lo < len(d) else size
        if stride < size:
            raise LogError("overlapping messages in a chunk")
        out[lo:hi + 1] = np.lib.stride_tricks.as_strided(arr[first:], shape=(m, size), strides=(stride, 1))
    return out


def _string(buf: memoryview | bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


def _read_with(cls: Any, body: memoryview | bytes) -> Any:
    from mcap.data_stream import ReadDataStream

    return cls.read(ReadDataStream(BytesIO(bytes(body))))


class _Reader:
    def __init__(self, path: Path, progress: Callable[[int, int], None] | None) -> None:
        self.path = path
        self.progress = progress
        self.channels: dict[int, _Channel] = {}
        self.schemas: dict[int, tuple[str, str, str]] = {}
        self.parts: dict[str, list[np.ndarray]] = {}
        self.json_msgs: dict[str, list[dict[str, Any]]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.later_metadata: list[tuple[str, dict[str, str]]] = []
        self.attachments: list[str] = []
        self.problems: list[str] = []
        self.seen_chunk = False
        self.chunks = 0
        self.complete = False
        self.bytes_read = 0
        self.log_version = 1

    # --- records of the data section ------------------------------------------------------
    def _schema(self, body: memoryview) -> None:
        from mcap.records import Schema

        s = _read_with(Schema, body)
        self.schemas[s.id] = (s.name, s.encoding, s.data.decode(errors="replace"))

    def _channel(self, body: memoryview) -> None:
        from mcap.records import Channel

        c = _read_with(Channel, body)
        name, enc, text = self.schemas.get(c.schema_id, ("", "", ""))
        ch = _Channel(c.id, c.topic, c.message_encoding, name, enc, text)
        if c.message_encoding == "cdr" and enc == "ros2msg":
            try:
                ch.dtype = ls.cdr_dtype(ls.parse_ros2msg(text))
            except ValueError as exc:
                self.problems.append(f"channel {c.topic}: schema not decodable here ({exc})")
        self.channels[c.id] = ch

    def _metadata(self, body: memoryview) -> None:
        from mcap.records import Metadata

        m = _read_with(Metadata, body)
        data = dict(m.metadata)
        if m.name == ls.META_RUN:
            self.log_version = ls.log_version(data)
        if self.log_version >= 2:           # every value JSON since log version 2
            data = ls.decode_metadata(data)
        if self.seen_chunk:
            self.later_metadata.append((m.name, data))
        else:
            self.metadata[m.name] = data

    def _messages(self, chunk: bytes, groups: list[tuple[int, np.ndarray]]) -> None:
        """Decode the messages at the record offsets of each (channel id, offsets) group. A
        fixed-size channel whose records do not all have its CDR size is skipped (the file
        disagrees with its own schema)."""
        arr = np.frombuffer(chunk, np.uint8)
        for cid, offs in groups:
            ch = self.channels.get(int(cid))
            if ch is None:
                self.problems.append(f"message on unknown channel {cid}")
                continue
            if ch.dtype is not None:
                lens = _gather(arr, chunk, offs + 1, 8).view("<u8").ravel()
                bad = lens != ch.dtype.itemsize + _MSG_HEAD - 9
                if bad.any():
                    self.problems.append(f"{ch.topic}: {int(bad.sum())} message(s) of the wrong "
                                         "size; channel skipped")
                    ch.dtype = None
                    continue
                self.parts.setdefault(ch.topic, []).append(_gather(arr, chunk, offs + _MSG_HEAD,
                                                                   ch.dtype.itemsize))
            elif ch.encoding == "json":
                out = self.json_msgs.setdefault(ch.topic, [])
                for o in offs.tolist():
                    (_, ln, *_rest) = _MSG.unpack_from(chunk, o)
                    try:
                        out.append(json.loads(chunk[o + _MSG_HEAD:o + 9 + ln]))
                    except ValueError:
                        self.problems.append(f"{ch.topic}: undecodable JSON message")

    def _indexed(self, chunk: bytes,
                 indexes: list[tuple[int, np.ndarray]]) -> list[tuple[int, np.ndarray]] | None:
        """The (channel id, offsets) groups of the message indexes, if they account for the whole
        chunk: after any leading schema/channel records, nothing but the indexed messages, whose
        sizes add up to the rest of the chunk. Otherwise None (walk the chunk instead)."""
        groups = [(cid, o.astype(np.int64)) for cid, o in indexes if len(o)]
        if not groups:
            return None
        n = len(chunk)
        for _, o in groups:
            if int(o[-1]) + _MSG_HEAD > n or (len(o) > 1 and not bool((o[1:] > o[:-1]).all())):
                return None
        start = min(int(o[0]) for _, o in groups)
        if start:
            # schema and channel records lead the first chunk of a file: walk just those
            pre, _ = self._walk_chunk(chunk, end=start)
            if len(pre):
                return None
        arr = np.frombuffer(chunk, np.uint8)
        total = 0
        for cid, o in groups:
            ch = self.channels.get(cid)
            if ch is None or not bool((arr[o] == OP_MESSAGE).all()):
                return None
            if ch.dtype is not None:
                total += len(o) * (ch.dtype.itemsize + _MSG_HEAD)   # sizes verified in _messages
            else:
                total += sum(_REC.unpack_from(chunk, x)[1] + 9 for x in o.tolist())
        return groups if total == n - start else None

    def _walk_chunk(self, chunk: bytes, end: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """All records of a chunk (up to byte `end`) in order; schemas and channels are
        registered on the way."""
        cids: list[int] = []
        offs: list[int] = []
        pos = 0
        end = len(chunk) if end is None else end
        view = memoryview(chunk)
        while pos + 9 <= end:
            op, ln = _REC.unpack_from(chunk, pos)
            if pos + 9 + ln > end:
                self.problems.append("chunk ends inside a record")
                break
            if op == OP_MESSAGE:
                (cid,) = struct.unpack_from("<H", chunk, pos + 9)
                cids.append(cid)
                offs.append(pos)
            elif op == OP_SCHEMA:
                self._schema(view[pos + 9:pos + 9 + ln])
            elif op == OP_CHANNEL:
                self._channel(view[pos + 9:pos + 9 + ln])
            pos += 9 + ln
        return np.array(cids, dtype=np.int64), np.array(offs, dtype=np.int64)

    @staticmethod
    def _inflate(body: memoryview) -> bytes | str:
        """Decompress and check one chunk record's body (thread-safe: zstd and crc32 release
        the GIL, so chunks inflate on another core while this one decodes). A str is an error."""
        _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
        comp, pos = _string(body, _CHUNK_HEAD.size)
        (rlen,) = struct.unpack_from("<Q", body, pos)
        data = body[pos + 8:pos + 8 + rlen]
        if comp == "zstd":
            import zstandard

            chunk = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
        elif comp == "":
            chunk = bytes(data)
        elif comp == "lz4":
            try:
                import lz4.frame  # type: ignore[import-not-found]
            except ImportError:
                return "the log uses lz4 chunks; install the lz4 package"
            chunk = lz4.frame.decompress(bytes(data))
        else:
            return f"unknown chunk compression {comp!r}"
        if len(chunk) != usize or (crc and zlib.crc32(chunk) != crc):
            return "CRC or size mismatch"
        return chunk

    def _chunk(self, chunk: bytes | str, indexes: list[tuple[int, np.ndarray]],
               indexes_complete: bool) -> None:
        if isinstance(chunk, str):
            self.problems.append(f"chunk {self.chunks + 1}: {chunk}, skipped")
            return
        self.chunks += 1
        groups = self._indexed(chunk, indexes) if indexes_complete else None
        if groups is None:
            cids, offs = self._walk_chunk(chunk)
            groups = [(int(c), offs[cids == c]) for c in np.unique(cids).tolist()]
        self._messages(chunk, groups)

    def read(self) -> tuple[int, bool]:
        with open(self.path, "rb") as f:
            size = f.seek(0, 2)
            if size < len(MAGIC):
                raise LogError(f"{self.path}: empty or not an MCAP file")
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            return self._read(mm, size)
        finally:
            mm.close()

    def _read(self, mm: mmap.mmap, size: int) -> tuple[int, bool]:
        if mm[:8] != MAGIC:
            raise LogError(f"{self.path}: not an MCAP file (bad magic)")
        view = memoryview(mm)
        pos = 8
        pending: memoryview | None = None
        indexes: list[tuple[int, np.ndarray]] = []
        last_progress = 0.0
        pool = ThreadPoolExecutor(max_workers=2)
        inflight: deque[tuple[Future[bytes | str], list[tuple[int, np.ndarray]], bool]] = deque()

        def submit(body: memoryview, idx: list[tuple[int, np.ndarray]], complete: bool) -> None:
            self.seen_chunk = True      # metadata after this point is "later" metadata
            inflight.append((pool.submit(self._inflate, body), idx, complete))
            while len(inflight) > 3:
                fut, i, c = inflight.popleft()
                self._chunk(fut.result(), i, c)

        try:
            while True:
                if pos + 9 > size:
                    if pending is not None:
                        submit(pending, indexes, False)
                    if pos < size:
                        self.problems.append(f"file ends inside a record header at byte {pos}")
                    break
                op, ln = _REC.unpack_from(mm, pos)
                body_end = pos + 9 + ln
                if body_end > size:
                    if pending is not None:
                        submit(pending, indexes, False)
                        pending = None
                    self.problems.append(f"file ends inside a record (opcode 0x{op:02x}) at byte {pos}: "
                                         "the run was cut short; read up to the last complete chunk")
                    break
                body = view[pos + 9:body_end]
                if op == OP_MESSAGE_INDEX and pending is not None:
                    (cid,) = struct.unpack_from("<H", body, 0)
                    (blen,) = struct.unpack_from("<I", body, 2)
                    pairs = np.frombuffer(body, "<u8", count=blen // 8, offset=6)
                    indexes.append((cid, pairs[1::2].copy()))
                else:
                    if pending is not None:
                        submit(pending, indexes, True)
                        pending = None
                        indexes = []
                    if op == OP_CHUNK:
                        pending = body
                    elif op == OP_SCHEMA:
                        self._schema(body)
                    elif op == OP_CHANNEL:
                        self._channel(body)
                    elif op == OP_METADATA:
                        self._metadata(body)
                    elif op == OP_ATTACHMENT:
                        name, _ = _string(body, 16)     # after log_time, create_time
                        self.attachments.append(name)
                    elif op == OP_DATA_END:
                        self.complete = True
                        pos = body_end
                        break
                    elif op == OP_MESSAGE:
                        self._messages(bytes(mm[pos:body_end]),
                                       [(struct.unpack_from("<H", body, 0)[0], np.array([0], np.int64))])
                pos = body_end
                if self.progress is not None:
                    now = time.monotonic()
                    if now - last_progress > 0.1:
                        self.progress(pos, size)
                        last_progress = now
            while inflight:
                fut, i, c = inflight.popleft()
                self._chunk(fut.result(), i, c)
        finally:
            for fut, _, _ in inflight:
                fut.cancel()
            pool.shutdown(wait=True)
            view.release()
        self.bytes_read = pos
        if self.progress is not None:
            self.progress(size, size)
        return pos, self.complete


def _assemble(rd: _Reader) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, list[str]]:
    """Per-channel arrays -> records of the cycles that are complete on every per-cycle channel."""
    def cat(topic: str) -> np.ndarray | None:
        parts = rd.parts.get(topic)
        ch = next((c for c in rd.channels.values() if c.topic == topic and c.dtype is not None), None)
        if not parts or ch is None or ch.dtype is None:
            return None
        raw = np.concatenate(parts) if len(parts) > 1 else parts[0]
        return np.ascontiguousarray(raw).reshape(-1).view(ch.dtype)

    def increasing(c: np.ndarray) -> bool:
        return len(c) < 2 or bool((c[1:] > c[:-1]).all())

    def by_cycle(arr: np.ndarray) -> np.ndarray:
        # one message per cycle in cycle order is the normal case; sort and de-duplicate otherwise
        if increasing(arr["cycle"]):
            return arr
        _, i = np.unique(arr["cycle"], return_index=True)
        return arr[i]

    spine = cat("/cycle")
    if spine is None:
        return np.zeros(0, RECORD_DTYPE), None, None, ["no /cycle messages"]
    per: dict[str, np.ndarray] = {}
    for topic in ls.PER_CYCLE_TOPICS:
        arr = cat(topic)
        if arr is not None:
            per[topic] = by_cycle(arr)
    cycles = per["/cycle"]["cycle"]
    aligned = all(len(a) == len(cycles) and np.array_equal(a["cycle"], cycles) for a in per.values())
    if not aligned:     # keep the cycles present on every per-cycle channel (a cut-off tail)
        keep = np.ones(len(cycles), bool)
        for a in per.values():
            keep &= np.isin(cycles, a["cycle"])
        cycles = cycles[keep]
    recs = np.zeros(len(cycles), RECORD_DTYPE)
    recs["x_true"] = np.nan
    present: set[str] = set()
    for arr in per.values():
        sel = arr if aligned else arr[np.searchsorted(arr["cycle"], cycles)]
        _copy_fields(sel, recs, present)
    truth = np.zeros(len(cycles), bool)
    tarr = cat("/truth")
    if tarr is not None and len(cycles):
        c, i = np.unique(tarr["cycle"], return_index=True)
        tarr = tarr[i]
        pos = np.searchsorted(c, cycles)
        pos_c = np.minimum(pos, len(c) - 1)
        truth = c[pos_c] == cycles
        sub = np.zeros(int(truth.sum()), RECORD_DTYPE)
        sub["x_true"] = np.nan
        _copy_fields(tarr[pos_c[truth]], sub, present)
        recs["x_true"][truth] = sub["x_true"]
    present.add("x_true")
    snap = None
    sarr = cat(ls.SNAPSHOT_TOPIC)
    if sarr is not None and len(sarr):
        snap = np.zeros((), RECORD_DTYPE)
        snap["x_true"] = np.nan
        tmp = np.zeros(1, RECORD_DTYPE)
        tmp["x_true"] = np.nan
        _copy_fields(sarr[:1], tmp, set())
        snap[()] = tmp[0]
    missing = [n for n in RECORD_DTYPE.names or () if n not in present]
    return recs, snap, truth, missing


def _copy_fields(src: np.ndarray, dst: np.ndarray, present: set[str]) -> None:
    for name in src.dtype.names or ():
        if name == "_encap":
            continue
        rf = ls.RECORD_FIELD_OF_ROS.get(name)
        if rf is None:
            continue
        if dst.dtype.fields[rf][0].shape != src.dtype.fields[name][0].shape:  # type: ignore[index]
            continue
        dst[rf] = src[name]
        present.add(rf)


def read_log(path: str | Path, progress: Callable[[int, int], None] | None = None) -> LogData:
    """Read a log file (complete or cut short) into records and side information."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: no such file")
    rd = _Reader(p, progress)
    try:
        rd.read()
    except (struct.error, ValueError) as exc:
        rd.problems.append(f"stopped reading at a damaged record: {exc}")
    recs, snap, truth, missing = _assemble(rd)
    texts = sorted(rd.json_msgs.get(ls.TEXT_TOPIC, []), key=lambda t: int(t.get("cycle", 0)))
    return LogData(path=p, records=recs, snapshot=snap, metadata=rd.metadata,
                   later_metadata=rd.later_metadata, texts=texts,
                   events=rd.json_msgs.get(ls.EVENTS_TOPIC, []),
                   log_stats=rd.json_msgs.get(ls.STATS_TOPIC, []), attachments=rd.attachments,
                   complete=rd.complete, chunks=rd.chunks, bytes_read=rd.bytes_read,
                   file_size=p.stat().st_size, problems=rd.problems, fields_missing=missing,
                   truth=truth)


# --- summary ----------------------------------------------------------------------------------
def _state_name(v: int) -> str:
    try:
        return State(v).name
    except ValueError:
        return str(v)


def _reason_text(v: int) -> str:
    try:
        return REASON_TEXT[Reason(v)]
    except (ValueError, KeyError):
        return f"reason {v}"


def _err_stats(e: np.ndarray) -> dict[str, float]:
    """RMS and max |.| of a (N, 3) pose error; x, y in mm, psi in mrad."""
    if len(e) == 0:
        return {}
    s = e * 1000.0
    rms = np.sqrt(np.nanmean(s ** 2, axis=0))
    mx = np.nanmax(np.abs(s), axis=0)
    return {"rms_x_mm": float(rms[0]), "rms_y_mm": float(rms[1]), "rms_psi_mrad": float(rms[2]),
            "max_x_mm": float(mx[0]), "max_y_mm": float(mx[1]), "max_psi_mrad": float(mx[2])}


def period_of(log: LogData) -> float:
    try:
        return float(log.metadata.get(ls.META_RUN, {})["period_s"])
    except (KeyError, ValueError):
        t = log.records["t_ns"]
        return float(np.median(np.diff(t))) / 1e9 if len(t) > 1 else 0.0


def summarize(log: LogData) -> dict[str, Any]:
    """Numbers of a run, as a flat-ish dict (the table printed by `format_summary`)."""
    r = log.records
    n = len(r)
    out: dict[str, Any] = {"file": str(log.path), "complete": log.complete, "chunks": log.chunks,
                           "cycles": n, "problems": list(log.problems)}
    run = log.metadata.get(ls.META_RUN, {})
    out["version"] = run.get("version", "?")
    out["emulator_in_process"] = run.get("emulator_in_process", "?")
    out["config_sha256"] = log.metadata.get(ls.META_CONFIG, {}).get("sha256", "")
    if n == 0:
        return out
    t = r["t_ns"].astype(np.int64)
    period = period_of(log)
    out["period_s"] = period
    out["first_cycle"] = int(r["cycle"][0])
    out["last_cycle"] = int(r["cycle"][-1])
    out["duration_s"] = (int(t[-1]) - int(t[0])) / 1e9 + period
    dc = np.diff(r["cycle"].astype(np.int64))
    out["cycle_gaps"] = int((dc > 1).sum())
    out["cycles_missing"] = int((dc[dc > 1] - 1).sum())
    late = r["lateness_ns"].astype(np.float64) / 1e3
    lq = np.percentile(late, [50, 90, 99, 99.9])
    out["lateness_us"] = {k: float(v) for k, v in zip(("p50", "p90", "p99", "p99.9"), lq, strict=True)}
    out["lateness_us"]["max"] = float(late.max())
    comp = r["compute_ns"].astype(np.float64) / 1e3
    cq = np.percentile(comp, [50, 99])
    out["compute_us"] = {"p50": float(cq[0]), "p99": float(cq[1]), "max": float(comp.max())}
    base_over = int(log.snapshot["overruns"]) if log.snapshot is not None else 0
    base_skip = int(log.snapshot["skipped"]) if log.snapshot is not None else 0
    out["overruns"] = int(r["overruns"][-1]) - base_over
    out["skipped_periods"] = int(r["skipped"][-1]) - base_skip
    out["cycles_feedback_missing"] = int((r["fresh"] == 0).any(axis=1).sum())
    out["max_consecutive_missed"] = int(r["missed"].max())
    states, counts = np.unique(r["state"], return_counts=True)
    out["time_in_state_s"] = {_state_name(int(s)): float(c) * period for s, c in
                              zip(states.tolist(), counts.tolist(), strict=True)}
    moving = r["state"] == int(State.MOVING)
    sel = moving if moving.any() else np.isfinite(r["x_ref"]).all(axis=1)
    out["tracking_over"] = "MOVING cycles" if moving.any() else "all cycles"
    out["err_ref_est"] = _err_stats((r["x_ref"] - r["x_est"])[sel])
    if log.has_truth:
        assert log.truth is not None
        tsel = sel & log.truth
        out["err_ref_true"] = _err_stats((r["x_ref"] - r["x_true"])[tsel])
        out["err_est_true"] = _err_stats((r["x_est"] - r["x_true"])[log.truth])
    rn = r["residual_n"]
    fin = np.isfinite(rn)
    out["dk"] = {
        "residual_n_rms_counts": float(np.sqrt(np.mean(rn[fin] ** 2))) if fin.any() else float("nan"),
        "residual_n_max_counts": float(np.abs(rn[fin]).max()) if fin.any() else float("nan"),
        "dk_error_max_rad": (float(np.nanmax(r["dk_error"])) if np.isfinite(r["dk_error"]).any()
                             else float("nan")),
        "iterations_max": int(r["dk_iterations"].max()),
    }
    out["saturated_cycles"] = int((r["saturated"] != 0).sum())
    out["min_scale"] = float(np.nanmin(r["scale"])) if np.isfinite(r["scale"]).any() else float("nan")
    reason = r["reason"].astype(np.int64)
    prev = np.concatenate([[int(log.snapshot["reason"]) if log.snapshot is not None else 0], reason[:-1]])
    starts = np.nonzero((reason != 0) & (reason != prev))[0]
    def stop_at(i: int) -> dict[str, Any]:
        return {"cycle": int(r["cycle"][i]), "t_s": (int(t[i]) - int(t[0])) / 1e9,
                "reason": _reason_text(int(reason[i]))}

    # an ordered shutdown (signal, service stop, end of a demo) is not a fault: listed apart
    out["safe_stops"] = [stop_at(i) for i in starts.tolist() if reason[i] != Reason.SIGNAL]
    out["shutdown"] = [stop_at(i) for i in starts.tolist() if reason[i] == Reason.SIGNAL]
    levels = [int(e.get("level", 0)) for e in log.events]
    out["events"] = {"total": len(levels), "warnings": sum(1 for v in levels if v == 3),
                     "errors": sum(1 for v in levels if v >= 4)}
    out["notable_events"] = [f"cycle {e.get('cycle', '?')}: {e.get('message', '')}"
                             for e in log.events if int(e.get("level", 0)) >= 3][:20]
    if log.log_stats:
        last = log.log_stats[-1]
        out["recorder"] = {k: int(last.get(k, 0)) for k in ("pushed", "dropped", "events_dropped",
                                                           "disk_dropped")}
    out["texts"] = [f"{t.get('name')} #{t.get('id')} from cycle {t.get('cycle')}" for t in log.texts]
    return out


def format_summary(s: dict[str, Any]) -> str:
    rows: list[tuple[str, str]] = []

    def add(k: str, v: Any) -> None:
        text = v if isinstance(v, str) else json.dumps(v) if isinstance(v, (list, dict)) else str(v)
        rows.append((k, text))

    add("file", s["file"])
    add("closed cleanly", "yes" if s["complete"] else "no (read up to the last complete chunk)")
    add("chunks read", s["chunks"])
    add("software version", s.get("version", "?"))
    add("emulator in process", s.get("emulator_in_process", "?"))
    if s.get("config_sha256"):
        add("config sha256", s["config_sha256"][:16] + "...")
    add("cycles", s["cycles"])
    if s["cycles"]:
        add("cycle range", f"{s['first_cycle']} .. {s['last_cycle']}")
        add("duration", f"{s['duration_s']:.3f} s (period {s['period_s'] * 1e3:.3f} ms)")
        if s["cycle_gaps"]:
            add("cycle gaps", f"{s['cycle_gaps']} ({s['cycles_missing']} cycles not in the log)")
        lt = s["lateness_us"]
        add("wake lateness", "  ".join(f"{k} {v:.1f}" for k, v in lt.items()) + "  us")
        cu = s["compute_us"]
        add("tick compute", "  ".join(f"{k} {v:.1f}" for k, v in cu.items()) + "  us")
        add("overruns / skipped", f"{s['overruns']} / {s['skipped_periods']}")
        add("cycles with missing feedback", f"{s['cycles_feedback_missing']} (max consecutive "
                                            f"{s['max_consecutive_missed']})")
        add("time in state", "  ".join(f"{k} {v:.2f} s" for k, v in s["time_in_state_s"].items()))
        for key, label in (("err_ref_est", "x_ref - x_est"), ("err_ref_true", "x_ref - x_true"),
                           ("err_est_true", "x_est - x_true")):
            e = s.get(key)
            if e:
                add(f"{label} RMS", f"x {e['rms_x_mm']:.4f} mm  y {e['rms_y_mm']:.4f} mm  "
                                    f"psi {e['rms_psi_mrad']:.4f} mrad")
                add(f"{label} max", f"x {e['max_x_mm']:.4f} mm  y {e['max_y_mm']:.4f} mm  "
                                    f"psi {e['max_psi_mrad']:.4f} mrad")
        if "err_ref_true" not in s:
            add("ground truth", "none (real robot or not recorded)")
        add("tracking errors over", s["tracking_over"])
        dk = s["dk"]
        add("DK 4th-encoder residual", f"RMS {dk['residual_n_rms_counts']:.3f}  max "
                                       f"{dk['residual_n_max_counts']:.3f} counts")
        add("DK feedback error max", f"{dk['dk_error_max_rad']:.3e} rad (Newton iterations max "
                                     f"{dk['iterations_max']})")
        add("torque saturation", f"{s['saturated_cycles']} cycles (min scale {s['min_scale']:.3f})")
        stops = s["safe_stops"]
        add("safe stops (faults)", "none" if not stops else "; ".join(
            f"cycle {x['cycle']} (t={x['t_s']:.3f} s): {x['reason']}" for x in stops))
        for x in s.get("shutdown", []):
            add("shutdown requested", f"cycle {x['cycle']} (t={x['t_s']:.3f} s)")
        ev = s["events"]
        add("events", f"{ev['total']} ({ev['warnings']} warnings, {ev['errors']} errors)")
        for line in s["notable_events"]:
            add("  event", line)
        if "recorder" in s:
            rc = s["recorder"]
            add("recorder drops", f"ring {rc['dropped']}  events {rc['events_dropped']}  "
                                  f"disk {rc['disk_dropped']} (of {rc['pushed']} pushed)")
        for t in s["texts"]:
            add("text", t)
    for p in s["problems"]:
        add("note", p)
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


# --- figures ----------------------------------------------------------------------------------
def plot(log: LogData, outdir: str | Path) -> list[Path]:
    """PNG figures in the manner of the paper's Figures 8-10, plus torques and lateness."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    r = log.records
    if len(r) == 0:
        raise LogError("no complete cycles to plot")
    step = max(1, len(r) // 200_000)
    rs = r[::step]
    t = (rs["t_ns"].astype(np.int64) - int(r["t_ns"][0])) / 1e9
    files: list[Path] = []
    labels = ("x [mm]", "y [mm]", "psi [mrad]")

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 7))
    e = (rs["x_ref"] - rs["x_est"]) * 1000.0
    truth = log.truth[::step] if log.truth is not None else np.zeros(len(rs), bool)
    for k, ax in enumerate(axes):
        ax.plot(t, e[:, k], lw=0.8, label="x_d - x (estimate)")
        if truth.any():
            et = (rs["x_ref"] - rs["x_true"]) * 1000.0
            ee = (rs["x_est"] - rs["x_true"]) * 1000.0
            ax.plot(t[truth], et[truth, k], lw=0.8, label="x_d - x_true")
            ax.plot(t[truth], ee[truth, k], lw=0.8, label="x (estimate) - x_true")
        ax.set_ylabel(labels[k])
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("Time history of differences")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    files.append(out / "errors.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig = plt.figure(figsize=(11, 6))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(rs["x_ref"][:, 0], rs["x_ref"][:, 1], "-", lw=1.2, label="desired")
    ax.plot(rs["x_est"][:, 0], rs["x_est"][:, 1], ":", lw=1.5, label="computed (estimate)")
    if truth.any():
        ax.plot(rs["x_true"][truth, 0], rs["x_true"][truth, 1], "--", lw=0.8, label="true")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Desired (solid) and computed (dotted) path")
    for k, name in enumerate(("x [m]", "y [m]", "psi [rad]")):
        a = fig.add_subplot(3, 2, 2 * k + 2)
        a.plot(t, rs["x_ref"][:, k], "-", lw=1.0)
        a.plot(t, rs["x_est"][:, k], ":", lw=1.3)
        a.set_ylabel(name)
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    files.append(out / "path.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9, 8))
    for k, ax in enumerate(axes):
        ax.plot(t, rs["tau_cmd"][:, k], lw=0.8, label="commanded")
        ax.plot(t, rs["tau_actual"][:, k], lw=0.6, alpha=0.8, label="actual (drive)")
        ax.set_ylabel(f"tau{k + 1} [N m]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("Drive torques (joint side)")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    files.append(out / "torques.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    late = r["lateness_ns"].astype(np.float64) / 1e3
    ax.hist(late, bins=200, log=True)
    p99 = float(np.percentile(late, 99))
    ax.axvline(p99, color="r", lw=0.8, label=f"p99 {p99:.1f} us")
    ax.set_xlabel("wake lateness [us]")
    ax.set_ylabel("cycles")
    ax.legend()
    ax.set_title("Loop wake-up lateness")
    fig.tight_layout()
    files.append(out / "lateness.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(9, 5))
    axes[0].plot(t, rs["residual_n"], lw=0.8)
    axes[0].set_ylabel("4th-encoder residual [counts]")
    axes[1].plot(t, rs["dk_error"], lw=0.8)
    axes[1].set_ylabel("DK error [rad]")
    axes[1].set_xlabel("t [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    files.append(out / "dk.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)
    return files


# --- CSV --------------------------------------------------------------------------------------
def _columns(recs: np.ndarray, fields: tuple[str, ...]) -> tuple[list[str], list[np.ndarray]]:
    names: list[str] = []
    cols: list[np.ndarray] = []
    for f in fields:
        a = recs[f]
        if a.ndim == 1:
            names.append(f)
            cols.append(a)
        else:
            for k in range(a.shape[1]):
                names.append(f"{f}_{k}")
                cols.append(a[:, k])
    return names, cols


def _fmt(col: np.ndarray) -> list[str]:
    if col.dtype.kind == "f":
        return [repr(v) for v in col.tolist()]
    return [str(v) for v in col.tolist()]


def export_csv(log: LogData, outdir: str | Path) -> list[Path]:
    """One CSV per channel (arrays as name_0, name_1, ...; floats round-trip exactly), events,
    and every text (e.g. trajectory TOML) as its own file."""
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    r = log.records
    for topic, cd in ls.CHANNELS.items():
        recs = r[log.truth] if topic == "/truth" and log.truth is not None else r
        if topic == "/truth" and len(recs) == 0:
            continue
        names, cols = _columns(recs, cd.fields)
        strs = [_fmt(c) for c in cols]
        path = out / f"{topic.strip('/')}.csv"
        with open(path, "w", encoding="utf-8") as f:
            f.write(",".join(names) + "\n")
            for row in zip(*strs, strict=True):
                f.write(",".join(row) + "\n")
        files.append(path)
    path = out / "events.csv"
    with open(path, "w", encoding="utf-8") as f:
        f.write("cycle,sec,nsec,level,name,message\n")
        for e in log.events:
            ts = e.get("timestamp", {})
            msg = str(e.get("message", "")).replace('"', '""')
            f.write(f"{e.get('cycle', '')},{ts.get('sec', '')},{ts.get('nsec', '')},{e.get('level', '')},"
                    f"{e.get('name', '')},\"{msg}\"\n")
    files.append(path)
    for t in log.texts:
        name = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(t.get("name", "text")))
        path = out / f"text-{t.get('id', 0)}-{name}.txt"
        path.write_text(str(t.get("text", "")), encoding="utf-8")
        files.append(path)
    return files


# --- re-run -----------------------------------------------------------------------------------
class RerunTick(Protocol):
    def restore(self, prev_rec: Any) -> None: ...
    def rerun_step(self, rec_in: Any, rec_out: Any) -> Any: ...


TickFactory = Callable[[Mapping[str, Mapping[str, str]]], RerunTick]


@dataclass
class FieldDiff:
    field: str
    cycles_different: int
    first_cycle: int | None
    max_abs: float


@dataclass
class RerunReport:
    cycles: int
    identical: bool
    fields: list[FieldDiff]
    first_cycle: int | None          # first cycle with any difference
    seconds: float                   # wall time of the re-run
    log_seconds: float               # duration of the log
    rebuilds: list[int]              # cycles at which the tick was rebuilt for a new text
    notes: list[str] = field(default_factory=list)

    @property
    def speed(self) -> float:
        return self.log_seconds / self.seconds if self.seconds > 0 else float("inf")


def _equal_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per record: all elements bit-identical, NaN counting as equal to NaN."""
    if a.dtype.kind == "f":
        ia = a.view(np.uint64 if a.dtype.itemsize == 8 else np.uint32)
        ib = b.view(ia.dtype)
        eq = (ia == ib) | (np.isnan(a) & np.isnan(b))
    else:
        eq = a == b
    return eq.reshape(len(a), -1).all(axis=1)


def compare_outputs(logged: np.ndarray, rerun: np.ndarray) -> tuple[list[FieldDiff], int | None]:
    diffs: list[FieldDiff] = []
    first: int | None = None
    cycles = logged["cycle"]
    for f in OUTPUT_FIELDS:
        if f not in (RECORD_DTYPE.names or ()):
            continue
        eq = _equal_rows(logged[f], rerun[f])
        bad = np.nonzero(~eq)[0]
        mx = 0.0
        fc: int | None = None
        if len(bad):
            fc = int(cycles[bad[0]])
            first = fc if first is None else min(first, fc)
            a = logged[f][bad].astype(np.float64)
            b = rerun[f][bad].astype(np.float64)
            d = np.abs(a - b)
            d = d[np.isfinite(d)]
            mx = float(d.max()) if d.size else float("nan")
        diffs.append(FieldDiff(f, int(len(bad)), fc, mx))
    return diffs, first


def _store(res: Any, out: np.ndarray, dest: memoryview, off: int) -> None:
    """Put the tick's result for one cycle at byte `off` of `dest`: a record it filled in place
    (`out`, or one it returned) or a TickIO it returned (packed straight into place)."""
    if res is None or res is out:
        dest[off:off + RECORD_SIZE] = out.tobytes()
    elif isinstance(res, (np.ndarray, np.void)):
        dest[off:off + RECORD_SIZE] = np.asarray(res, dtype=RECORD_DTYPE).tobytes()
    else:
        pack_io(dest, off, res)


def rerun(log: LogData, factory: TickFactory,
          progress: Callable[[int, int], None] | None = None) -> RerunReport:
    """Feed the logged inputs through a tick rebuilt from the log; compare every output field."""
    r = log.records
    n = len(r)
    notes: list[str] = []
    needed = [f for f in log.fields_missing if f in ("cycle", "t_ns", "command", "q1M", "tau_actual",
                                                     "fresh", "drive_state", "fault_flags")]
    if needed:
        notes.append(f"log lacks tick inputs {needed}; differences are expected")
    metadata: dict[str, dict[str, str]] = {k: dict(v) for k, v in log.metadata.items()}
    changes: dict[int, list[dict[str, Any]]] = {}
    for t in log.texts:
        changes.setdefault(int(t["cycle"]), []).append(t)
    tick = factory(metadata)
    if log.snapshot is not None:
        tick.restore(log.snapshot)
    out_all = r.copy()
    dest = memoryview(out_all.view(np.uint8).reshape(-1))  # type: ignore[arg-type]
    out = np.zeros((), RECORD_DTYPE)
    rebuilds: list[int] = []
    gaps = 0
    cycles = r["cycle"].tolist()
    t0 = time.perf_counter()
    last_progress = 0.0
    for i in range(n):
        c = cycles[i]
        if i and c != cycles[i - 1] + 1:
            gaps += 1
        for t in changes.get(c, ()):
            metadata[str(t["name"])] = {"text": str(t["text"]), "sha256": str(t.get("sha256", "")),
                                        "cycle": str(c), "id": str(t.get("id", ""))}
            tick = factory(metadata)
            prev = r[i - 1] if i else log.snapshot
            if prev is not None:
                tick.restore(prev)
            rebuilds.append(c)
        out[()] = r[i]
        _store(tick.rerun_step(r[i], out), out, dest, i * RECORD_SIZE)
        if progress is not None and (i & 1023) == 0:
            now = time.monotonic()
            if now - last_progress > 0.1:
                progress(i, n)
                last_progress = now
    seconds = time.perf_counter() - t0
    if progress is not None:
        progress(n, n)
    if gaps:
        notes.append(f"{gaps} gap(s) in the cycle sequence; the tick ran on without the missing cycles")
    diffs, first = compare_outputs(r, out_all)
    period = period_of(log)
    log_s = ((int(r["t_ns"][-1]) - int(r["t_ns"][0])) / 1e9 + period) if n else 0.0
    return RerunReport(cycles=n, identical=first is None, fields=diffs, first_cycle=first,
                       seconds=seconds, log_seconds=log_s, rebuilds=rebuilds, notes=notes)


def format_rerun(rep: RerunReport) -> str:
    lines = [f"re-run of {rep.cycles} cycles: " + ("bit-identical" if rep.identical else
             f"DIFFERENT from cycle {rep.first_cycle}") +
             f"  ({rep.seconds:.2f} s, {rep.speed:.0f}x real time)"]
    width = max((len(d.field) for d in rep.fields), default=5)
    lines.append(f"{'field':<{width}}  {'cycles differing':>16}  {'first cycle':>12}  {'max |diff|':>12}")
    for d in rep.fields:
        fc = "-" if d.first_cycle is None else str(d.first_cycle)
        mx = "-" if d.cycles_different == 0 else f"{d.max_abs:.3e}"
        lines.append(f"{d.field:<{width}}  {d.cycles_different:>16}  {fc:>12}  {mx:>12}")
    if rep.rebuilds:
        lines.append("tick rebuilt for new texts at cycles " + ", ".join(map(str, rep.rebuilds)))
    lines.extend("note: " + n for n in rep.notes)
    return "\n".join(lines)


class Progress:
    """A one-line progress bar on stderr (no dependency)."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label = label
        self.enabled = enabled
        self.shown = False

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        frac = min(1.0, done / total)
        bar = "#" * int(frac * 30)
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {frac * 100:5.1f}%")
        sys.stderr.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown:
            sys.stderr.write("\n")
            sys.stderr.flush()
            self.shown = False
