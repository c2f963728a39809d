"""The MCAP data section, one chunk at a time: decoded messages per channel, then the next chunk.

The reader walks the file from the start with plain reads (no mmap: mapped pages would count in
the resident set as the file is read) and never needs the summary section, so a file cut short
by a SIGKILL is read up to its last complete chunk (each chunk's CRC is checked). It follows the
MCAP spec directly rather than going through `mcap.StreamReader`, for speed: messages inside a
chunk are located through the chunk's message index records (which follow it in the data
section) with numpy, and fixed-size CDR messages are decoded as a whole per chunk with a numpy
dtype built from the schema text stored in the file. A chunk whose indexes are missing (the last
one of a killed run) or that holds other records is walked record by record instead.

`ChunkReader.chunks()` yields after each chunk; what it decoded waits in `parts` (fixed-size
channels, raw rows) and `json_msgs` until the caller takes it with `take()`.
"""

from __future__ import annotations

import json
import os
import struct
import time
import zlib
from collections import deque
from collections.abc import Callable, Collection, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.exceptions import McapError

from rtcontrol.runtime import log_schema as ls

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 0x07, 0x09, 0x0C, 0x0F
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<BQHIQQ")     # opcode, length, channel, sequence, log_time, publish_time
_MSG_HEAD = _MSG.size                # 31: message data starts here within the record
_CHUNK_HEAD = struct.Struct("<QQQI")
_READ_BODY = (OP_CHUNK, OP_MESSAGE_INDEX, OP_SCHEMA, OP_CHANNEL, OP_METADATA, OP_MESSAGE)
_INFLIGHT = 3                        # chunks inflating on the pool ahead of the decoder


class LogError(RuntimeError):
    """The file is not a readable rtcontrol log."""


@dataclass
class Channel:
    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema_text: str
    dtype: np.dtype | None = None      # fixed CDR layout, when the schema is one


def _gather(arr: np.ndarray, starts: np.ndarray, size: int) -> np.ndarray:
    """Rows of `size` bytes starting at `starts`, as a (n, size) uint8 array: one fancy-index
    copy through a view of the chunk as overlapping `size`-byte items, one at every byte."""
    n = len(starts)
    if n == 0:
        return np.zeros((0, size), np.uint8)
    if n > 1 and bool((np.diff(starts) < size).any()):
        raise LogError("overlapping messages in a chunk")
    if int(starts[0]) < 0 or int(starts[-1]) + size > len(arr):
        raise ValueError("a message runs past the end of its chunk")
    items = np.ndarray((len(arr) - size + 1,), dtype=np.dtype((np.void, size)), buffer=arr, strides=(1,))
    return items[starts].view(np.uint8).reshape(n, size)


def _string(buf: memoryview | bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


def _read_with(cls: Any, body: memoryview | bytes) -> Any:
    from mcap.data_stream import ReadDataStream

    return cls.read(ReadDataStream(BytesIO(bytes(body))))


def _inflate(body: memoryview | bytes) -> bytes | str:
    """Decompress and check one chunk record's body (thread-safe: zstd and crc32 release the
    GIL, so chunks inflate on another core while this one decodes). A str is an error."""
    _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
    comp, pos = _string(body, _CHUNK_HEAD.size)
    (rlen,) = struct.unpack_from("<Q", body, pos)
    data = memoryview(body)[pos + 8:pos + 8 + rlen]
    if comp == "zstd":
        import zstandard

        try:
            chunk = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
        except zstandard.ZstdError as exc:
            return f"undecodable zstd data ({exc})"
    elif comp == "":
        chunk = bytes(data)
    elif comp == "lz4":
        try:
            import lz4.frame  # type: ignore[import-not-found]
        except ImportError:
            return "the log uses lz4 chunks; install the lz4 package"
        try:
            chunk = lz4.frame.decompress(bytes(data))
        except RuntimeError as exc:
            return f"undecodable lz4 data ({exc})"
    else:
        return f"unknown chunk compression {comp!r}"
    if len(chunk) != usize or (crc and zlib.crc32(chunk) != crc):
        return "CRC or size mismatch"
    return chunk


def check_magic(path: Path) -> int:
    """The file's size, after checking it starts like an MCAP file (else LogError)."""
    if not path.is_file():
        raise LogError(f"{path}: no such file")
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size < len(MAGIC):
            raise LogError(f"{path}: empty or not an MCAP file")
        if f.read(len(MAGIC)) != MAGIC:
            raise LogError(f"{path}: not an MCAP file (bad magic)")
    return size


Index = list[tuple[int, np.ndarray]]


class ChunkReader:
    """One pass over a file. After each yield of `chunks()`, `take()` hands over what was decoded."""

    def __init__(self, path: Path, progress: Callable[[int, int], None] | None = None,
                 json_only: bool = False, json_topics: Collection[str] | None = None,
                 skip_unwanted: bool = False) -> None:
        self.path = path
        self.progress = progress
        self.json_only = json_only          # skip the fixed-size channels (a pass for the texts)
        # the JSON topics decoded (None: all); the others are skipped like undecodable ones
        self.json_topics = None if json_topics is None else frozenset(json_topics)
        # json_only with json_topics: a chunk whose message indexes name only known channels of
        # other topics is not inflated (nothing in it is wanted)
        self.index_skip = skip_unwanted and json_only and json_topics is not None
        self.chunks_skipped = 0
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, tuple[str, str, str]] = {}
        self.parts: dict[str, list[np.ndarray]] = {}
        self.json_msgs: dict[str, list[dict[str, Any]]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.later_metadata: list[tuple[str, dict[str, str]]] = []
        self.attachments: list[str] = []
        self.problems: list[str] = []
        self.seen_chunk = False
        self.chunks_read = 0
        self.complete = False
        self.bytes_read = 0
        self.log_version = 1

    def take(self) -> tuple[dict[str, list[np.ndarray]], dict[str, list[dict[str, Any]]]]:
        parts, msgs = self.parts, self.json_msgs
        self.parts, self.json_msgs = {}, {}
        return parts, msgs

    def channel_of(self, topic: str) -> Channel | None:
        """The decodable (fixed-size) channel of a topic, if any."""
        return next((c for c in self.channels.values() if c.topic == topic and c.dtype is not None), None)

    # --- records of the data section ------------------------------------------------------
    def _schema(self, body: memoryview | bytes) -> None:
        from mcap.records import Schema

        s = _read_with(Schema, body)
        self.schemas[s.id] = (s.name, s.encoding, s.data.decode(errors="replace"))

    def _channel(self, body: memoryview | bytes) -> None:
        from mcap.records import Channel as McapChannel

        c = _read_with(McapChannel, body)
        name, enc, text = self.schemas.get(c.schema_id, ("", "", ""))
        ch = Channel(c.id, c.topic, c.message_encoding, name, enc, text)
        if c.message_encoding == "cdr" and enc == "ros2msg":
            try:
                ch.dtype = ls.cdr_dtype(ls.parse_ros2msg(text))
            except ValueError as exc:
                self.problems.append(f"channel {c.topic}: schema not decodable here ({exc})")
        self.channels[c.id] = ch

    def _metadata(self, body: memoryview | bytes) -> None:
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

    def _messages(self, chunk: bytes, groups: Index) -> None:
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
                if self.json_only:
                    continue
                lens = _gather(arr, offs + 1, 8).view("<u8").ravel()
                bad = lens != ch.dtype.itemsize + _MSG_HEAD - 9
                if bad.any():
                    self.problems.append(f"{ch.topic}: {int(bad.sum())} message(s) of the wrong "
                                         "size; channel skipped")
                    ch.dtype = None
                    continue
                self.parts.setdefault(ch.topic, []).append(_gather(arr, offs + _MSG_HEAD, ch.dtype.itemsize))
            elif ch.encoding == "json":
                if self.json_topics is not None and ch.topic not in self.json_topics:
                    continue
                out = self.json_msgs.setdefault(ch.topic, [])
                for o in offs.tolist():
                    (_, ln, *_rest) = _MSG.unpack_from(chunk, o)
                    try:
                        out.append(json.loads(chunk[o + _MSG_HEAD:o + 9 + ln]))
                    except ValueError:
                        self.problems.append(f"{ch.topic}: undecodable JSON message")

    def _unwanted(self, indexes: Index) -> bool:
        """The chunk's messages are all on known channels whose topics are not wanted."""
        wanted = self.json_topics or frozenset()
        for cid, o in indexes:
            ch = self.channels.get(int(cid))
            if len(o) and (ch is None or ch.topic in wanted):
                return False
        return True

    def _indexed(self, chunk: bytes, indexes: Index) -> Index | None:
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
            else:       # the records' lengths, read at once
                total += int(_gather(arr, o + 1, 8).view("<u8").sum()) + 9 * len(o)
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

    def _chunk(self, chunk: bytes | str, indexes: Index, indexes_complete: bool) -> None:
        if isinstance(chunk, str):
            self.problems.append(f"chunk {self.chunks_read + 1}: {chunk}, skipped")
            return
        self.chunks_read += 1
        groups = self._indexed(chunk, indexes) if indexes_complete else None
        if groups is None:
            cids, offs = self._walk_chunk(chunk)
            groups = [(int(c), offs[cids == c]) for c in np.unique(cids).tolist()]
        self._messages(chunk, groups)

    # --- the pass -------------------------------------------------------------------------
    def chunks(self) -> Iterator[None]:
        """Read the file; yield after every decoded chunk (and after an unchunked message)."""
        size = check_magic(self.path)
        pool = ThreadPoolExecutor(max_workers=2)
        inflight: deque[tuple[Future[bytes | str], Index, bool]] = deque()
        try:
            with open(self.path, "rb", buffering=1 << 16) as f:
                f.seek(len(MAGIC))
                yield from self._records(f, size, pool, inflight)
            while inflight:
                fut, i, c = inflight.popleft()
                self._chunk(fut.result(), i, c)
                yield
        except (struct.error, ValueError, McapError) as exc:
            self.problems.append(f"stopped reading at a damaged record: {exc or type(exc).__name__}")
        finally:
            for fut, _, _ in inflight:
                fut.cancel()
            pool.shutdown(wait=True)
        if self.progress is not None:
            self.progress(size, size)

    def _records(self, f: BinaryIO, size: int, pool: ThreadPoolExecutor,
                 inflight: deque[tuple[Future[bytes | str], Index, bool]]) -> Iterator[None]:
        pos = len(MAGIC)
        pending: bytes | None = None
        indexes: Index = []
        last_progress = 0.0

        def submit(body: bytes, idx: Index, complete: bool) -> Iterator[None]:
            self.seen_chunk = True      # metadata after this point is "later" metadata
            if complete and self.index_skip and self._unwanted(idx):
                self.chunks_skipped += 1
                return
            inflight.append((pool.submit(_inflate, body), idx, complete))
            while len(inflight) > _INFLIGHT:
                fut, i, c = inflight.popleft()
                self._chunk(fut.result(), i, c)
                yield

        while True:
            if pos + 9 > size:
                if pending is not None:
                    yield from submit(pending, indexes, False)
                if pos < size:
                    self.problems.append(f"file ends inside a record header at byte {pos}")
                break
            head = f.read(9)
            if len(head) < 9:       # the file shrank while being read
                self.problems.append(f"file ends inside a record header at byte {pos}")
                break
            op, ln = _REC.unpack(head)
            body_end = pos + 9 + ln
            if body_end > size:
                if pending is not None:
                    yield from submit(pending, indexes, False)
                    pending = None
                self.problems.append(f"file ends inside a record (opcode 0x{op:02x}) at byte {pos}: "
                                     "the run was cut short; read up to the last complete chunk")
                break
            body = b""
            if op in _READ_BODY:
                body = f.read(ln)
                if len(body) < ln:
                    self.problems.append(f"file ends inside a record (opcode 0x{op:02x}) at byte {pos}")
                    break
            elif op == OP_ATTACHMENT:
                body = f.read(min(ln, 20))              # log_time, create_time, name length
                if len(body) == 20:
                    (nlen,) = struct.unpack_from("<I", body, 16)
                    body += f.read(min(nlen, ln - 20))
                f.seek(body_end)
            else:
                f.seek(body_end)
            if op == OP_MESSAGE_INDEX and pending is not None:
                (cid,) = struct.unpack_from("<H", body, 0)
                (blen,) = struct.unpack_from("<I", body, 2)
                pairs = np.frombuffer(body, "<u8", count=blen // 8, offset=6)
                indexes.append((cid, pairs[1::2].copy()))
            else:
                if pending is not None:
                    yield from submit(pending, indexes, True)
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
                    self._messages(head + body,
                                   [(struct.unpack_from("<H", body, 0)[0], np.array([0], np.int64))])
                    yield
            pos = body_end
            self.bytes_read = pos
            if self.progress is not None:
                now = time.monotonic()
                if now - last_progress > 0.1:
                    self.progress(pos, size)
                    last_progress = now
        self.bytes_read = pos
