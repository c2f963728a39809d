"""The MCAP writer process: drains the recorder's shared-memory ring and writes the log.

Started by `Recorder.start()` as `python -m rtcontrol.runtime.mcap_writer --fd N` with the ring's
memfd inherited and a pipe on stdin (length-prefixed JSON: the start-up configuration first, then
metadata, texts, log lines, stop). It prints `ready <path>` once the first file is open.

Every `poll_s` it copies what the loop published, encodes each channel for the whole batch with
one vectorised copy per field (log_schema), and adds the messages to an mcap Writer with zstd
chunks. A chunk is closed (and the file flushed to the kernel) when it is `chunk_s` old or holds
`chunk_bytes`, so a SIGKILL loses at most the open chunk. Files rotate by time, size or request;
each new file starts with the metadata, the texts in effect and a /snapshot of the last record
before it, so it replays on its own. The total size of the log directory is capped by deleting
the oldest files. A write failure (full disk, ...) closes the file, counts every record that
cannot be written as dropped, and retries with a new file every `retry_s`; the loop never waits.

Timestamps: MCAP log_time = the record's wall clock (wall_ns), so files line up with other
wall-clock data in Foxglove; publish_time = its loop-clock deadline (t_ns, monotonic). In a
lockstep run (metadata `rtcontrol.lockstep`) the loop clock is a fake one that runs faster than
the wall clock, so log_time follows the loop clock instead: t_ns plus the offset between the two
clocks at the first record. Replay orders by cycle, never by log_time (the wall clock may step).

Scene channels (/scene, /scene/path, /status: runtime.scene_channels) are computed here from the
records, decimated to `scene_hz`; with `live` set, the same channels (per-cycle ones decimated
to `live_hz`) go to a Foxglove WebSocket server (runtime.live) running in this process.
"""

from __future__ import annotations

import argparse
import errno
import hashlib
import json
import mmap
import os
import select
import signal
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

import rtcontrol
from rtcontrol.runtime import log_schema as ls
from rtcontrol.runtime import recorder as rc
from rtcontrol.runtime.record import RECORD_DTYPE, RECORD_SIZE, RECORD_VERSION

SCENE_SCHEMA_ENCODING = "protobuf"

_MSG_OVERHEAD = 31      # opcode + length + channel + sequence + log_time + publish_time
TAKE_S = 1.0             # records taken per writer step, in seconds of the loop (see take_records)


def _event_text(code: int, node: int, value: int) -> str:
    from rtcontrol.runtime.events import EVENT_TEXT, REASON_TEXT, Command, EventCode, Reason, State

    try:
        ec = EventCode(code)
    except ValueError:
        return f"event {code} node {node} value {value}"
    template = EVENT_TEXT.get(ec, ec.name.lower())
    try:
        state = State(value).name
    except ValueError:
        state = str(value)
    try:
        reason = REASON_TEXT[Reason(value)]
    except (ValueError, KeyError):
        reason = str(value)
    command: str = str(value)
    try:
        command = Command(value).name
    except ValueError:
        pass
    from rtcontrol.core.trajectory_check import POSE_KINDS

    limit = POSE_KINDS[value].replace("_", " ") if 0 <= value < len(POSE_KINDS) else str(value)
    try:
        return template.format(state=state, reason=reason, command=command, node=node, value=value,
                               limit=limit)
    except (ValueError, KeyError, IndexError):
        return f"{ec.name}: node {node} value {value}"


def _event_name(code: int) -> str:
    from rtcontrol.runtime.events import EventCode

    try:
        return "rtcontrol." + EventCode(code).name
    except ValueError:
        return "rtcontrol"


def _log_json(wall_ns: int, level: int, message: str, name: str, cycle: int = 0, code: int = 0,
              node: int = 0, value: int = 0) -> bytes:
    wall_ns = max(0, wall_ns)
    return json.dumps({
        "timestamp": {"sec": wall_ns // 1_000_000_000, "nsec": wall_ns % 1_000_000_000},
        "level": int(level) if 0 <= int(level) <= 5 else 0, "message": message, "name": name,
        "file": "", "line": 0, "cycle": int(cycle), "code": int(code), "node": int(node),
        "value": int(value),
    }, separators=(",", ":")).encode()


def _records_after(path: Path, pos: int, cycle_chan: int) -> int:
    """Records readable in `path` after offset `pos` (a record boundary; 0 = the file's start):
    the /cycle messages (one per record) of the complete chunks there. Read only after a failed
    write, and only the part written since the last good flush."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    n = 0
    try:
        with open(path, "rb") as f:
            f.seek(pos)
            for r in StreamReader(f, skip_magic=pos > 0).records:
                if isinstance(r, Message) and r.channel_id == cycle_chan:
                    n += 1
    except Exception:  # noqa: BLE001 - a cut-off or damaged tail ends what is readable
        pass
    return n


class LogWriter:
    def __init__(self, mm: mmap.mmap, init: dict[str, Any]) -> None:
        self.cfg = rc.RecorderConfig.from_json(json.dumps(init["config"]))
        self.emulator = bool(init.get("emulator_in_process", False))
        self.metadata: dict[str, dict[str, Any]] = {k: dict(v) for k, v in init.get("metadata", {}).items()}
        self.lockstep = self.metadata.get(ls.META_RUN, {}).get("lockstep") in (True, "true")
        self.clock_offset: int | None = None    # lockstep: log_time - t_ns, fixed at the first record
        self.mm = mm
        self.hdr = np.frombuffer(mm, np.uint64, rc.HEADER_WORDS, 0)
        if int(self.hdr[rc.H_MAGIC]) != rc.MAGIC:
            raise SystemExit("mcap_writer: shared memory has the wrong layout")
        self.cap = int(self.hdr[rc.H_CAPACITY])
        self.ev_cap = int(self.hdr[rc.H_EV_CAPACITY])
        rec_off, ev_off, _ = rc.layout(self.cap, self.ev_cap)
        self.slots = np.frombuffer(mm, RECORD_DTYPE, self.cap, rec_off)
        self.events = np.frombuffer(mm, rc.EVENT_DTYPE, self.ev_cap, ev_off)
        self.session = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        self.file_seq = 0
        self.path: Path | None = None
        self.stream: Any = None
        self.writer: Writer | None = None
        self.chan: dict[str, int] = {}
        self.file_opened = 0.0
        self.file_records = 0
        self.chunk_open_since: float | None = None
        self.chunk_bytes = 0
        self.chunk_records = 0
        self.written = 0
        self.flushed = 0             # records known to be on disk, readable
        self.flushed_pos = 0         # offset in the open file up to which that is known
        self.unsettled: Path | None = None   # the file whose tail a failure must recount
        self.disk_dropped = 0
        self.bytes_done = 0          # bytes of closed files
        self.write_errors = 0
        self.retry_at = 0.0
        self.last_rec: np.ndarray | None = None
        self.last_t_ns = 0
        self.last_wall_ns = 0
        self.texts: dict[int, dict[str, Any]] = {}
        self.effective: dict[str, dict[str, Any]] = {}
        self.rotate_seen = int(self.hdr[rc.H_ROTATE_REQ])
        self.next_stats = 0.0
        self.stopping = False
        self.pending_marks: list[tuple[int, int, int, int]] = []
        self.poll_control: Callable[[], None] | None = None
        self.scene: Any = None           # made by init_scene() at the first records
        self.scene_pending = bool(self.cfg.scene_hz)
        self.live: Any = None
        self.live_bucket: int | None = None
        self.live_period_ns = max(1, int(round(1e9 / self.cfg.live_hz)))

        if init.get("resume"):
            self.resume(init["resume"])

    def _make_scene(self) -> Any:
        if not self.cfg.scene_hz:
            return None
        try:
            from rtcontrol.runtime.scene_channels import SceneSource, robot_from_metadata  # noqa: PLC0415

            params = robot_from_metadata(self.metadata)
            if params is None:
                return None
            return SceneSource(params, self.cfg.scene_hz)
        except Exception as exc:  # noqa: BLE001 - the log itself must not depend on the scene
            print(f"mcap_writer: no scene channels: {exc}", file=sys.stderr, flush=True)
            return None

    def init_scene(self) -> None:
        """Build the scene source and add its channels to the open file and the live server.
        Called when the first records arrive: its imports take a moment of CPU, which the
        loop's first cycles should have."""
        self.scene = self._make_scene()
        if self.scene is None:
            return
        defs = self._scene_defs()
        if self.writer is not None:
            self._register(self.writer, self.chan, defs)
        if self.live is not None:
            for topic, (name, enc, data, msg_enc) in defs.items():
                self.live.channel(topic, name, enc, data, msg_enc)

    @staticmethod
    def _register(w: Writer, chan: dict[str, int], defs: dict[str, tuple[str, str, bytes, str]]) -> None:
        schema_ids: dict[str, int] = {}
        for topic, (name, enc, schema, msg_enc) in defs.items():
            if name not in schema_ids:
                schema_ids[name] = w.register_schema(name, enc, schema)
            chan[topic] = w.register_channel(topic, msg_enc, schema_ids[name])

    def start_live(self) -> None:
        from rtcontrol.runtime.live import LiveServer  # noqa: PLC0415

        assert self.cfg.live is not None
        self.live = LiveServer(self.cfg.live)
        for topic, (name, enc, data, msg_enc) in self._channel_defs().items():
            self.live.channel(topic, name, enc, data, msg_enc)

    def _channel_defs(self) -> dict[str, tuple[str, str, bytes, str]]:
        """topic -> (schema name, schema encoding, schema data, message encoding) of every channel
        a file opens with (/snapshot is added only when a file starts with one)."""
        out: dict[str, tuple[str, str, bytes, str]] = {}
        for cd in ls.CHANNELS.values():
            out[cd.topic] = (cd.schema_name, "ros2msg", cd.schema_text.encode(), "cdr")
        out[ls.EVENTS_TOPIC] = ("foxglove.Log", "jsonschema", ls.FOXGLOVE_LOG_SCHEMA.encode(), "json")
        out[ls.TEXT_TOPIC] = ("rtcontrol.Text", "jsonschema", ls.TEXT_SCHEMA.encode(), "json")
        out[ls.STATS_TOPIC] = ("rtcontrol.LogStats", "jsonschema", ls.STATS_SCHEMA.encode(), "json")
        if self.scene is not None:
            out.update(self._scene_defs())
        return out

    @staticmethod
    def _scene_defs() -> dict[str, tuple[str, str, bytes, str]]:
        from rtcontrol.runtime.scene_channels import schemas  # noqa: PLC0415

        out = {ls.STATUS_TOPIC: ("rtcontrol.Status", "jsonschema", ls.STATUS_SCHEMA.encode(), "json")}
        for topic, (name, enc, data) in schemas().items():
            out[topic] = (name, enc, data, SCENE_SCHEMA_ENCODING)
        return out

    # --- time base ------------------------------------------------------------------------
    def log_times(self, batch: np.ndarray) -> np.ndarray:
        """MCAP log_time of each record: wall clock, or in lockstep the loop clock + offset."""
        if not self.lockstep:
            return batch["wall_ns"].astype(np.int64)
        if self.clock_offset is None:
            self.clock_offset = int(batch["wall_ns"][0]) - int(batch["t_ns"][0])
        return batch["t_ns"].astype(np.int64) + self.clock_offset

    def resume(self, r: dict[str, Any]) -> None:
        """Take over from a writer that died: its counters, texts and the last state it read
        (the first record of the new file is a snapshot of it)."""
        self.session = str(r["session"])
        read = int(r.get("read", 0))
        self.written = self.flushed = read
        self.bytes_done = int(r.get("bytes_done", 0))
        self.disk_dropped = int(r.get("disk_dropped", 0))
        self.write_errors = int(r.get("write_errors", 0))
        if read > 0:
            # the slot the dead writer read last; overwritten only if the ring filled meanwhile,
            # and then with a newer record
            rec = self.slots[(read - 1) % self.cap].copy()
            self.last_rec = rec
            self.last_t_ns = int(rec["t_ns"])
            self.last_wall_ns = int(rec["wall_ns"])
        for t in r.get("texts", []):
            self.texts[int(t["id"])] = {"name": t["name"], "text": t["text"]}
        marked = self.texts.get(int(r.get("marked", 0)))
        if marked is not None:
            self.effective[marked["name"]] = {
                "text": marked["text"], "sha256": hashlib.sha256(marked["text"].encode()).hexdigest(),
                "cycle": "before this file", "id": str(r.get("marked"))}

    # --- files ----------------------------------------------------------------------------
    def _new_path(self) -> Path:
        self.file_seq += 1
        return self.cfg.directory / f"{self.cfg.prefix}-{self.session}-{self.file_seq:04d}.mcap"

    def _set_path(self, path: str) -> None:
        raw = path.encode()[: rc.PATH_BYTES - 1] + b"\0"
        self.mm[rc.HEADER_BYTES:rc.HEADER_BYTES + len(raw)] = raw
        self.hdr[rc.H_PATH_SEQ] = int(self.hdr[rc.H_PATH_SEQ]) + 1

    def open_file(self) -> None:
        self.enforce_cap(extra=0)
        path = self._new_path()
        stream = open(path, "wb")  # noqa: SIM115 - closed in close_file
        try:
            w = Writer(stream, chunk_size=1 << 62, compression=CompressionType.ZSTD)
            w.start(profile="", library=f"rtcontrol/{rtcontrol.__version__}")
            chan: dict[str, int] = {}
            self._register(w, chan, self._channel_defs())
            if self.last_rec is not None:      # /snapshot only in a file that starts with one
                sid = w.register_schema(ls.SNAPSHOT.schema_name, "ros2msg", ls.SNAPSHOT.schema_text.encode())
                chan[ls.SNAPSHOT_TOPIC] = w.register_channel(ls.SNAPSHOT_TOPIC, "cdr", sid)
            # one `rtcontrol` record: the caller's keys plus the writer's (which win)
            w.add_metadata(ls.META_RUN, ls.metadata_record(
                {**self.metadata.get(ls.META_RUN, {}), **self._run_metadata()}))
            for name, data in self.metadata.items():
                if name != ls.META_RUN:
                    w.add_metadata(name, ls.metadata_record(data))
            for name, data in self.effective.items():
                w.add_metadata(name, ls.metadata_record(data))
            if self.scene is not None:
                self.scene.file_started()
            self.writer, self.stream, self.chan, self.path = w, stream, chan, path
            self.unsettled, self.flushed_pos = path, 0
            self.file_opened = time.monotonic()
            self.file_records = 0
            self.chunk_open_since = None
            self.chunk_bytes = 0
            self.chunk_records = 0
            if self.last_rec is not None:
                snap = ls.SNAPSHOT.encode(self.last_rec.reshape(1)).tobytes()
                lt = int(self.log_times(self.last_rec.reshape(1))[0])
                self._add(ls.SNAPSHOT_TOPIC, lt, int(self.last_rec["t_ns"]), snap,
                          int(self.last_rec["cycle"]))
            w.flush()
            self.flushed_pos = stream.tell()
        except BaseException:
            stream.close()
            raise
        self.hdr[rc.H_FILES] = int(self.hdr[rc.H_FILES]) + 1
        self._set_path(str(path))

    def _run_metadata(self) -> dict[str, Any]:
        base = ("log_time = loop clock deadline (t_ns) + offset to the wall clock at the first record"
                if self.lockstep else "log_time = wall clock (wall_ns)")
        return {
            "software": "rtcontrol", "version": rtcontrol.__version__, "log_version": ls.LOG_VERSION,
            "record_version": RECORD_VERSION, "record_size": RECORD_SIZE,
            "record_dtype": json.loads(rc.record_dtype_json()), "period_s": self.cfg.period_s,
            "emulator_in_process": self.emulator, "lockstep": self.lockstep,
            "file_index": self.file_seq, "session": self.session,
            "hostname": socket.gethostname(), "python": sys.version.split()[0],
            "time_base": base + "; publish_time = loop clock deadline (t_ns)",
            "opened_wall_ns": time.time_ns(),
            "scene_hz": self.cfg.scene_hz if ls.META_CONFIG in self.metadata and
            "robot.toml" in self.metadata[ls.META_CONFIG] else 0,
        }

    def close_file(self, finish: bool = True) -> None:
        w, stream = self.writer, self.stream
        self.writer, self.stream = None, None
        if stream is None:
            return
        try:
            if finish and w is not None:
                w.finish()
                self.flushed = self.written
                self.unsettled = None
                stream.flush()
                if self.cfg.fsync_on_close:
                    os.fsync(stream.fileno())
        finally:
            try:
                size = stream.tell()
            except (OSError, ValueError):
                size = 0
            try:
                stream.close()
            except OSError:
                pass
            self.bytes_done += size

    def enforce_cap(self, extra: int) -> None:
        cap = self.cfg.max_total_bytes
        if cap is None:
            return
        files = sorted(self.cfg.directory.glob(f"{self.cfg.prefix}-*.mcap"))
        sizes = []
        for f in files:
            try:
                sizes.append(f.stat().st_size)
            except OSError:
                sizes.append(0)
        total = sum(sizes) + extra
        for f, size in zip(files, sizes, strict=True):
            if total <= cap:
                break
            if self.path is not None and f == self.path:
                continue
            try:
                f.unlink()
                total -= size
            except OSError:
                pass

    def fail(self, exc: OSError) -> None:
        """A write failed: drop this file (its chunks so far stay readable), retry later.
        The records counted written are those really readable in the file: the failed write
        may have landed a whole chunk before it broke (e.g. in the chunk's message indexes)."""
        self.write_errors += 1
        self.hdr[rc.H_WRITE_ERRORS] = self.write_errors
        self.hdr[rc.H_ERRNO] = exc.errno or errno.EIO
        self.hdr[rc.H_STATE] = rc.W_FAILED
        path, pos, cycle_chan = self.unsettled, self.flushed_pos, self.chan.get("/cycle")
        self.unsettled = None
        try:
            self.close_file(finish=False)
        except OSError:
            pass
        if path is not None and cycle_chan is not None and self.written > self.flushed:
            self.flushed += min(self.written - self.flushed, _records_after(path, pos, cycle_chan))
        self.disk_dropped += self.written - self.flushed
        self.written = self.flushed
        self.hdr[rc.H_DISK_DROPPED] = self.disk_dropped
        self.retry_at = time.monotonic() + self.cfg.retry_s
        print(f"mcap_writer: write failed ({exc}); dropping records, retrying in {self.cfg.retry_s} s",
              file=sys.stderr, flush=True)

    def _add(self, topic: str, log_time: int, publish_time: int, data: bytes, seq: int) -> None:
        assert self.writer is not None
        self.writer.add_message(self.chan[topic], max(0, log_time), data, max(0, publish_time),
                                seq & 0xFFFFFFFF)
        if self.chunk_open_since is None:
            self.chunk_open_since = time.monotonic()
        self.chunk_bytes += len(data) + _MSG_OVERHEAD

    def flush_chunk(self) -> None:
        if self.writer is None:
            return
        self.writer.flush()
        self.flushed = self.written
        if self.stream is not None:
            self.flushed_pos = self.stream.tell()
        self.chunk_open_since = None
        self.chunk_bytes = 0

    # --- work -----------------------------------------------------------------------------
    def backlog(self) -> int:
        """Records published and not yet taken."""
        return int(self.hdr[rc.H_WRITE]) - int(self.hdr[rc.H_READ])

    def take_records(self) -> np.ndarray:
        """The next records, at most TAKE_S of them: a writer catching up on a backlog publishes
        its heartbeat between slices, so it is not taken for a hung one and killed."""
        r = int(self.hdr[rc.H_READ])
        w = int(self.hdr[rc.H_WRITE])
        w = min(w, r + max(1, int(TAKE_S / self.cfg.period_s)))
        n = w - r
        if n <= 0:
            return self.slots[:0].copy()
        start = r % self.cap
        if start + n <= self.cap:
            batch = self.slots[start:start + n].copy()
        else:
            batch = np.concatenate([self.slots[start:], self.slots[:start + n - self.cap]])
        self.hdr[rc.H_READ] = w
        return batch

    def take_events(self) -> np.ndarray:
        r = int(self.hdr[rc.H_EV_READ])
        w = int(self.hdr[rc.H_EV_WRITE])
        n = w - r
        if n <= 0:
            return self.events[:0].copy()
        idx = (r + np.arange(n)) % self.ev_cap
        batch = self.events[idx]
        self.hdr[rc.H_EV_READ] = w
        return batch

    def write_records(self, batch: np.ndarray) -> None:
        n = len(batch)
        if n == 0:
            return
        lts = self.log_times(batch)
        self.last_rec = batch[-1].copy()
        self.last_t_ns = int(batch["t_ns"][-1])
        self.last_wall_ns = int(lts[-1])
        scene = self.scene.messages(batch, lts) if self.scene is not None else []
        if self.writer is None and self.live is None:
            self.disk_dropped += n
            self.hdr[rc.H_DISK_DROPPED] = self.disk_dropped
            return
        bufs = []
        for topic in ls.PER_CYCLE_TOPICS:
            cd = ls.CHANNELS[topic]
            bufs.append((topic, cd.dtype.itemsize, cd.encode(batch).tobytes()))
        truth = np.isfinite(batch["x_true"]).any(axis=1)
        tcd = ls.CHANNELS["/truth"]
        tbuf = tcd.encode(batch).tobytes() if truth.any() else b""
        tsize = tcd.dtype.itemsize
        walls = lts.tolist()
        tns = batch["t_ns"].tolist()
        cycles = batch["cycle"].tolist()
        truth_l = truth.tolist()
        if self.live is not None:
            self._publish_live(batch, bufs, (tbuf, tsize, truth_l), scene, walls)
        if self.writer is None:
            self.disk_dropped += n
            self.hdr[rc.H_DISK_DROPPED] = self.disk_dropped
            return
        by_row: dict[int, list[Any]] = {}
        for m in scene:
            by_row.setdefault(m.index, []).append(m)
        done = 0
        try:
            for i in range(n):
                for topic, size, buf in bufs:
                    self._add(topic, walls[i], tns[i], buf[i * size:(i + 1) * size], cycles[i])
                if truth_l[i]:
                    self._add("/truth", walls[i], tns[i], tbuf[i * tsize:(i + 1) * tsize], cycles[i])
                for m in by_row.get(i, ()):
                    self._add(m.topic, walls[i], tns[i], m.data, cycles[i])
                self.written += 1
                self.chunk_records += 1
                self.file_records += 1
                done += 1
                if self.chunk_bytes >= self.cfg.chunk_bytes:
                    self.flush_chunk()
        except OSError as exc:
            self.fail(exc)                      # counts what was in the open chunk
            self.disk_dropped += n - done       # and the rest of this batch
            self.hdr[rc.H_DISK_DROPPED] = self.disk_dropped

    def _publish_live(self, batch: np.ndarray, bufs: list[tuple[str, int, bytes]],
                      truth: tuple[bytes, int, list[bool]], scene: list[Any], walls: list[int]) -> None:
        live = self.live
        bucket = batch["t_ns"].astype(np.int64) // self.live_period_ns
        prev = np.empty_like(bucket)
        prev[0] = bucket[0] - 1 if self.live_bucket is None else self.live_bucket
        prev[1:] = bucket[:-1]
        self.live_bucket = int(bucket[-1])
        tbuf, tsize, truth_l = truth
        out: list[tuple[str, bytes, int]] = []
        wanted = [(topic, size, buf) for topic, size, buf in bufs if live.wanted(topic)]
        want_truth = live.wanted("/truth")
        for i in np.flatnonzero(bucket != prev).tolist():
            for topic, size, buf in wanted:
                out.append((topic, buf[i * size:(i + 1) * size], walls[i]))
            if truth_l[i] and want_truth:
                out.append(("/truth", tbuf[i * tsize:(i + 1) * tsize], walls[i]))
        out.extend((m.topic, m.data, walls[m.index]) for m in scene)
        live.publish_many(out)

    def _emit(self, topic: str, log_time: int, publish_time: int, data: bytes, seq: int) -> None:
        """A message to the file (when one is open) and the live stream (when serving)."""
        if self.writer is not None:
            self._add(topic, log_time, publish_time, data, seq)
        if self.live is not None:
            self.live.publish(topic, data, log_time)

    def wall_of(self, t_ns: int) -> int:
        """log_time of a loop-clock instant: exact in lockstep, else through the latest record."""
        if self.lockstep and self.clock_offset is not None:
            return t_ns + self.clock_offset
        if self.last_wall_ns:
            return self.last_wall_ns + (t_ns - self.last_t_ns)
        return time.time_ns()

    def write_events(self, batch: np.ndarray) -> None:
        if self.writer is None and self.live is None:
            return
        for ev in batch:
            code, cycle, t_ns = int(ev["code"]), int(ev["cycle"]), int(ev["t_ns"])
            node, value, level = int(ev["node"]), int(ev["value"]), int(ev["level"])
            wall = self.wall_of(t_ns)
            if code == rc.EV_TEXT_EFFECTIVE:
                self.text_effective(value, cycle, t_ns, wall)
                continue
            data = _log_json(wall, level, _event_text(code, node, value), _event_name(code),
                             cycle, code, node, value)
            self._emit(ls.EVENTS_TOPIC, wall, t_ns, data, cycle)

    def text_effective(self, text_id: int, cycle: int, t_ns: int, wall: int) -> None:
        t = self.texts.get(text_id)
        if t is None and self.poll_control is not None:
            # the text travels over the pipe, its mark through the ring: the mark can overtake it
            self.poll_control()
            t = self.texts.get(text_id)
        if t is None:
            self.pending_marks.append((text_id, cycle, t_ns, wall))
            return
        sha = hashlib.sha256(t["text"].encode()).hexdigest()
        msg = {"cycle": cycle, "t_ns": t_ns, "id": text_id, "name": t["name"], "sha256": sha,
               "text": t["text"]}
        if self.writer is not None:
            self._add(ls.TEXT_TOPIC, wall, t_ns, json.dumps(msg).encode(), cycle)
        self.effective[t["name"]] = {"text": t["text"], "sha256": sha, "cycle": cycle, "id": text_id}

    def handle(self, msg: dict[str, Any]) -> None:
        op = msg.get("op")
        if op == "stop":
            self.stopping = True
        elif op == "metadata":
            self.metadata[msg["name"]] = dict(msg["data"])
            if self.writer is not None:
                self.writer.add_metadata(msg["name"], ls.metadata_record(msg["data"]))
        elif op == "text":
            self.texts[int(msg["id"])] = {"name": msg["name"], "text": msg["text"]}
            waiting = [m for m in self.pending_marks if m[0] == int(msg["id"])]
            self.pending_marks = [m for m in self.pending_marks if m[0] != int(msg["id"])]
            for m in waiting:
                if self.writer is not None:
                    self.text_effective(*m)
            if self.writer is not None:
                wall = int(msg.get("wall_ns", time.time_ns()))
                media = "application/toml" if msg["name"].endswith(("toml", "trajectory")) else "text/plain"
                self.writer.add_attachment(wall, wall, f"{msg['name']}#{msg['id']}", media,
                                           msg["text"].encode())
        elif op == "log":
            wall = int(msg.get("wall_ns", time.time_ns()))
            if self.lockstep and self.clock_offset is not None:
                wall = self.wall_of(self.last_t_ns)   # the loop clock has no wall time: the latest cycle's
            self._emit(ls.EVENTS_TOPIC, wall, 0, _log_json(wall, int(msg.get("level", 2)),
                       str(msg.get("message", "")), str(msg.get("name", "rtcontrol"))), 0)

    def maybe_rotate(self, now: float) -> None:
        if self.writer is None or self.stream is None:
            return
        req = int(self.hdr[rc.H_ROTATE_REQ])
        if self.file_records == 0:      # a file holds at least one record before it rotates
            self.rotate_seen = req
            return
        due = req != self.rotate_seen
        if self.cfg.rotate_s is not None and now - self.file_opened >= self.cfg.rotate_s:
            due = True
        limit = self.cfg.rotate_bytes
        if limit is not None and self.stream.tell() + self.chunk_bytes >= limit:
            due = True
        if due:
            self.rotate_seen = req
            self.write_stats()
            self.close_file()
            self.open_file()
            self.hdr[rc.H_ROTATE_DONE] = req

    def write_stats(self) -> None:
        if self.writer is None:
            return
        h = self.hdr
        stats = {"pushed": int(h[rc.H_WRITE]), "dropped": int(h[rc.H_DROPPED]),
                 "events_dropped": int(h[rc.H_EV_DROPPED]), "written": self.written,
                 "disk_dropped": self.disk_dropped, "lag": int(h[rc.H_WRITE]) - int(h[rc.H_READ]),
                 "file_index": self.file_seq}
        self._emit(ls.STATS_TOPIC, self.wall_of(self.last_t_ns) if self.last_wall_ns else time.time_ns(),
                   self.last_t_ns, json.dumps(stats).encode(), 0)

    def publish(self) -> None:
        h = self.hdr
        h[rc.H_WRITTEN] = self.written
        h[rc.H_FLUSHED] = self.flushed
        h[rc.H_DISK_DROPPED] = self.disk_dropped
        size = 0
        if self.stream is not None:
            try:
                size = self.stream.tell()
            except (OSError, ValueError):
                size = 0
        h[rc.H_BYTES] = self.bytes_done + size
        h[rc.H_HEARTBEAT] = time.monotonic_ns()

    def step(self) -> None:
        """One pass: records, events, chunk bound, rotation, stats, retry after failure."""
        now = time.monotonic()
        try:
            if self.writer is None and not self.stopping and now >= self.retry_at:
                self.open_file()
                self.hdr[rc.H_STATE] = rc.W_RUNNING
            batch = self.take_records()
            if len(batch) and self.scene_pending:
                # Not before: the imports and set-up take CPU the start of the loop should have.
                self.scene_pending = False
                self.init_scene()
            if len(batch):
                self.maybe_rotate(now)      # a new file starts with a record, never empty
            self.write_records(batch)
            self.write_events(self.take_events())
            if now >= self.next_stats:
                self.write_stats()
                self.next_stats = now + self.cfg.stats_s
            if self.chunk_open_since is not None and (
                    now - self.chunk_open_since >= self.cfg.chunk_s
                    or self.chunk_bytes >= self.cfg.chunk_bytes):
                self.flush_chunk()
            elif self.stream is not None:
                self.stream.flush()
        except OSError as exc:
            self.fail(exc)
        self.publish()


def _read_exact(fd: int, buf: bytearray) -> bool:
    """Append what is readable on `fd`; False on EOF."""
    try:
        chunk = os.read(fd, 1 << 16)
    except BlockingIOError:
        return True
    if not chunk:
        return False
    buf.extend(chunk)
    return True


def _messages(buf: bytearray) -> list[dict[str, Any]]:
    out = []
    while len(buf) >= 4:
        (n,) = rc._LEN.unpack_from(buf, 0)
        if len(buf) < 4 + n:
            break
        out.append(json.loads(bytes(buf[4:4 + n])))
        del buf[:4 + n]
    return out


def _lower_priority(cfg: rc.RecorderConfig) -> None:
    # A fork of a SCHED_FIFO thread would inherit its policy; the writer must never compete
    # with the loop.
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    if cfg.writer_nice:
        try:
            os.nice(cfg.writer_nice)
        except OSError:
            pass
    if cfg.writer_cpus:
        try:
            os.sched_setaffinity(0, set(cfg.writer_cpus))
        except OSError as exc:
            print(f"mcap_writer: cannot set CPU affinity {cfg.writer_cpus}: {exc}", file=sys.stderr)


def run(fd: int) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # the parent stops us, in order
    signal.signal(signal.SIGHUP, signal.SIG_IGN)    # rotation is requested through the ring
    if hasattr(signal, "SIGXFSZ"):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # a file-size limit becomes EFBIG, handled
    stop_flag = {"term": False}

    def on_term(signum: int, frame: object) -> None:
        stop_flag["term"] = True

    signal.signal(signal.SIGTERM, on_term)
    ctl = sys.stdin.fileno()
    buf = bytearray()
    while True:
        if not _read_exact(ctl, buf):
            print("error: no start-up message", flush=True)
            return 2
        msgs = _messages(buf)
        if msgs:
            init = msgs[0]
            pending = msgs[1:]
            break
    size = os.fstat(fd).st_size
    mm = mmap.mmap(fd, size)
    lw = LogWriter(mm, init)
    _lower_priority(lw.cfg)
    live = ""
    if lw.cfg.live is not None:         # before the first file: a refused address leaves no empty log
        from rtcontrol.runtime.live import LiveError  # noqa: PLC0415

        try:
            lw.start_live()
        except (LiveError, ImportError, OSError) as exc:
            print(f"error: {exc}", flush=True)
            return 1
        live = f" live={lw.live.address}"
    try:
        lw.cfg.directory.mkdir(parents=True, exist_ok=True)
        lw.open_file()
    except OSError as exc:
        print(f"error: cannot open a log file in {lw.cfg.directory}: {exc}", flush=True)
        if lw.live is not None:
            lw.live.close()
        return 1
    lw.hdr[rc.H_STATE] = rc.W_RUNNING
    print(f"ready {lw.path}{live}", flush=True)
    for m in pending:
        lw.handle(m)
    eof = False

    def poll_control() -> None:
        nonlocal eof
        if eof:
            return
        readable, _, _ = select.select([ctl], [], [], 0)
        if readable and not _read_exact(ctl, buf):
            eof = True
            lw.stopping = True
        for m in _messages(buf):
            lw.handle(m)

    lw.poll_control = poll_control
    while not (lw.stopping or stop_flag["term"]):
        wait = 0.0 if lw.backlog() > 0 else lw.cfg.poll_s     # catching up: no pause between slices
        readable, _, _ = select.select([] if eof else [ctl], [], [], wait)
        if readable:
            if not _read_exact(ctl, buf):
                eof = True          # the parent is gone: drain what it published, then finish
                lw.stopping = True
            for m in _messages(buf):
                try:
                    lw.handle(m)
                except OSError as exc:
                    lw.fail(exc)
        lw.step()
    # final drain: the producer has stopped (or died); write everything it published
    lw.step()
    while lw.backlog() > 0:
        lw.step()
    try:
        poll_control()
        if lw.writer is not None:
            for text_id, cycle, t_ns, wall in lw.pending_marks:
                lw._add(ls.EVENTS_TOPIC, wall, t_ns, _log_json(
                    wall, 3, f"text id {text_id} marked effective but never attached",
                    "rtcontrol.recorder", cycle), cycle)
        if lw.writer is not None:
            lw.write_stats()
        lw.close_file()
    except OSError as exc:
        lw.fail(exc)
    if lw.live is not None:
        lw.live.close()
    lw.hdr[rc.H_STATE] = rc.W_STOPPED
    lw.publish()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="rtcontrol MCAP writer process (started by the recorder)")
    p.add_argument("--fd", type=int, required=True, help="memfd of the recorder's ring")
    args = p.parse_args(argv)
    return run(args.fd)


if __name__ == "__main__":
    sys.exit(main())
