"""Loop-side recorder: a shared-memory ring of fixed-size records feeding the MCAP writer process.

The loop thread calls `push(rec)` once per cycle: it copies RECORD_SIZE bytes into the next slot
of a single-producer / single-consumer ring and publishes the new write index. It never blocks,
never allocates, never encodes; when the ring is full (the writer is more than `ring_s` behind) the
record is dropped and counted. Events go through a second ring of small fixed tuples
(`push_event`). Everything else (metadata, texts, log messages) comes from non-real-time threads
over a pipe to the writer (`set_metadata`, `attach_text`, `log_message`).

The writer (`rtcontrol.runtime.mcap_writer`) is a separate Python process, so it cannot hold the
loop's GIL. It shares the ring through a memfd (anonymous shared memory passed as a file
descriptor): nothing is left behind in /dev/shm when the whole process group is SIGKILLed, and
no resource-tracker process is involved.

Ordering: the producer writes the slot, then the index; the consumer reads the index, then the
slot, then publishes its read index. Each index is one aligned 8-byte store, and x86-64 keeps
stores in program order (TSO), which is all this ring needs. On weakly ordered CPUs (ARM) a
torn record is possible in principle; the robot controller is x86-64.
"""

from __future__ import annotations

import hashlib
import json
import logging
import mmap
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtcontrol.compiled import module_kind
from rtcontrol.runtime import tickio
from rtcontrol.runtime.record import RECORD_DTYPE, RECORD_SIZE, pack_io

log = logging.getLogger("rtcontrol.recorder")

# --- shared-memory layout (both processes import these) ---------------------------------------
HEADER_WORDS = 32
HEADER_BYTES = HEADER_WORDS * 8
PATH_BYTES = 1024            # current file path, written by the writer (NUL-terminated)
MAGIC = 0x52544C4F47310001   # "RTLOG1" + layout version

# header word indices; "P" words are written only by the producer, "C" words only by the writer
H_MAGIC = 0
H_CAPACITY = 1               # record slots
H_EV_CAPACITY = 2            # event slots
H_WRITE = 3                  # P: records published
H_DROPPED = 4                # P: records dropped, ring full
H_EV_WRITE = 5               # P: events published
H_EV_DROPPED = 6             # P: events dropped, ring full
H_ROTATE_REQ = 7             # P: rotation requests (a counter; the writer compares)
H_READ = 8                   # C: records consumed
H_EV_READ = 9                # C: events consumed
H_WRITTEN = 10               # C: records handed to the MCAP writer
H_FLUSHED = 11               # C: records in chunks that reached the file
H_DISK_DROPPED = 12          # C: records lost because the file could not be written
H_BYTES = 13                 # C: bytes written, all files of this session
H_FILES = 14                 # C: files opened
H_ERRNO = 15                 # C: errno of the last write failure (0 = none since)
H_STATE = 16                 # C: writer state, see W_*
H_ROTATE_DONE = 17           # C: rotation requests handled
H_HEARTBEAT = 18             # C: writer's monotonic time of its last pass, ns
H_PATH_SEQ = 19              # C: bumped after the path area is rewritten
H_WRITE_ERRORS = 20          # C: write failures

W_STARTING, W_RUNNING, W_FAILED, W_STOPPED = 0, 1, 2, 3
WRITER_STATE_TEXT = {W_STARTING: "starting", W_RUNNING: "running", W_FAILED: "failed (retrying)",
                     W_STOPPED: "stopped"}

EVENT_DTYPE = np.dtype([("cycle", "<u8"), ("t_ns", "<i8"), ("value", "<i8"), ("code", "<u2"),
                        ("level", "u1"), ("node", "u1")], align=False)

# Event codes the recorder reserves (outside runtime.events.EventCode).
EV_TEXT_EFFECTIVE = 0xFF00   # value = text id from attach_text; the text applies from this cycle

# pipe message: u32 length + JSON
_LEN = struct.Struct("<I")


def layout(capacity: int, ev_capacity: int) -> tuple[int, int, int]:
    """(offset of record slots, offset of event slots, total size) of the shared area."""
    rec_off = HEADER_BYTES + PATH_BYTES
    ev_off = rec_off + capacity * RECORD_SIZE
    ev_off = (ev_off + 63) // 64 * 64
    total = ev_off + ev_capacity * EVENT_DTYPE.itemsize
    return rec_off, ev_off, (total + mmap.PAGESIZE - 1) // mmap.PAGESIZE * mmap.PAGESIZE


def field_packer() -> tickio.FieldPacker | None:
    """A FieldPacker where it is the faster packer (compiled, with librt), else None (pack_io)."""
    if tickio.NATIVE_WRITES and module_kind(tickio.__name__) == "compiled":
        return tickio.FieldPacker()
    return None


def record_packer() -> Callable[[Any, int, Any], None]:
    """The fastest packer of a TickIO into a record slot in this build, `(buf, off, io)`, for one
    thread. Compiled: tickio.FieldPacker, native writes of the unboxed fields and one copy (one
    struct call boxes and parses 138 arguments: docs/performance.md). Pure Python: pack_io, one
    struct call (138 interpreted writes are slower). The bytes are the same (tests/test_tickio.py)."""
    packer = field_packer()
    return pack_io if packer is None else packer.pack_into


class _RingPush:
    """`recorder.push_io` is its ring's compiled method itself, so the loop's push runs no Python
    frame (the loop looks it up once); `Recorder.push_io`, on the class, is the plain function
    (for wrappers and tests that patch it)."""

    def __init__(self, fn: Callable[..., bool]) -> None:
        self.fn = fn
        self.__doc__ = fn.__doc__

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        return self.fn if obj is None else obj._ring.push_io


class RecorderError(RuntimeError):
    """The recorder or its writer process could not be started or driven."""


class LiveServeError(RecorderError):
    """The writer could not serve the live stream (`live` address in use or not local)."""


@dataclass
class RecorderConfig:
    """Where and how the log is written. Sizes in bytes, times in seconds."""

    directory: Path
    prefix: str = "rtcontrol"
    period_s: float = 0.002          # loop period: sizes the ring and is written to the metadata
    ring_s: float = 10.0             # seconds of records the ring holds when the writer stalls
    event_slots: int = 4096
    chunk_s: float = 1.0             # a chunk is closed at least this often ...
    chunk_bytes: int = 4 << 20       # ... or when it holds this much uncompressed data
    rotate_s: float | None = 3600.0
    rotate_bytes: int | None = 512 << 20
    max_total_bytes: int | None = 8 << 30   # cap on all files with this prefix in `directory`
    poll_s: float = 0.05             # writer's wake-up period
    stats_s: float = 1.0             # period of /log_stats messages
    retry_s: float = 5.0             # after a write failure, try a new file this much later
    zstd_level: int = 3
    writer_nice: int = 5
    writer_cpus: tuple[int, ...] | None = None
    fsync_on_close: bool = True
    start_timeout_s: float = 60.0
    scene_hz: float = 30.0           # Foxglove scene channels (/scene, /status), loop-clock rate; 0 = none
    live: str | None = None          # "[HOST:]PORT": serve the channels over Foxglove WebSocket
    live_hz: float = 50.0            # rate of the per-cycle channels on the live stream
    watch_s: float = 0.5             # the writer's liveness is checked this often (0 = never)
    hung_s: float = 30.0             # a writer whose heartbeat is this old is killed and replaced
                                     # (well beyond ring_s: a slow writer is not killed, a stuck one is)

    def validate(self) -> None:
        def positive(name: str, value: float | None, optional: bool = False) -> None:
            if value is None and optional:
                return
            if value is None or not value > 0:
                raise RecorderError(f"recorder: {name} must be > 0 (got {value!r})")
        positive("period_s", self.period_s)
        positive("ring_s", self.ring_s)
        positive("event_slots", self.event_slots)
        positive("chunk_s", self.chunk_s)
        positive("chunk_bytes", self.chunk_bytes)
        positive("rotate_s", self.rotate_s, optional=True)
        positive("rotate_bytes", self.rotate_bytes, optional=True)
        positive("max_total_bytes", self.max_total_bytes, optional=True)
        positive("poll_s", self.poll_s)
        positive("stats_s", self.stats_s)
        positive("retry_s", self.retry_s)
        if not self.scene_hz >= 0 or self.scene_hz > 1000:
            raise RecorderError(f"recorder: scene_hz must be in [0, 1000] (got {self.scene_hz!r})")
        positive("live_hz", self.live_hz)
        if self.live is not None:
            from rtcontrol.runtime.live import parse_address  # noqa: PLC0415

            parse_address(self.live)
        if not self.prefix or "/" in self.prefix:
            raise RecorderError(f"recorder: bad file prefix {self.prefix!r}")

    @property
    def capacity(self) -> int:
        return max(16, int(round(self.ring_s / self.period_s)))

    def to_json(self) -> str:
        d = asdict(self)
        d["directory"] = str(self.directory)
        return json.dumps(d)

    @classmethod
    def from_json(cls, text: str) -> RecorderConfig:
        d = json.loads(text)
        d["directory"] = Path(d["directory"])
        if d.get("writer_cpus") is not None:
            d["writer_cpus"] = tuple(d["writer_cpus"])
        return cls(**d)


@dataclass
class RecorderStats:
    pushed: int                  # records accepted into the ring
    dropped: int                 # records dropped because the ring was full
    events_pushed: int
    events_dropped: int
    written: int                 # records the writer has encoded
    flushed: int                 # records in chunks that reached the file
    disk_dropped: int            # records lost to write failures (full disk, ...)
    lag: int                     # records waiting in the ring
    lag_s: float
    bytes_written: int
    files: int
    write_errors: int
    last_errno: int
    writer_state: str
    writer_alive: bool
    current_file: str = ""
    restarts: int = 0            # writer processes replaced after they died or hung
    lost: int = 0                # records a dead writer had taken but maybe not written
    problem: str = ""            # the last supervision problem, "" when none
    extra: dict[str, Any] = field(default_factory=dict)


def config_metadata(texts: Mapping[str, str]) -> dict[str, str]:
    """The `config` metadata record: every config file's full text plus a SHA-256 over all of
    them (name and text, in name order), so two runs with the same configuration share a hash."""
    h = hashlib.sha256()
    for name in sorted(texts):
        h.update(name.encode() + b"\0" + texts[name].encode() + b"\0")
    out = dict(texts)
    out["sha256"] = h.hexdigest()
    return out


class Recorder:
    """The loop's handle on the log. Create it, `start()` the writer, `push()` every cycle,
    `stop()` at the end (a clean stop leaves a fully indexed file).

    `push` and `push_event`/`mark_text` are for the loop thread only (single producer).
    `set_metadata`, `attach_text`, `log_message` are for other threads (they may block briefly on
    the pipe to the writer). `rotate()` never blocks and is safe in a signal handler.
    """

    def __init__(self, config: RecorderConfig, metadata: Mapping[str, Mapping[str, Any]] | None = None,
                 *, emulator_in_process: bool = False) -> None:
        config.validate()
        self.config = config
        from rtcontrol.runtime.log_schema import jsonable  # noqa: PLC0415

        self._metadata = {k: {str(f): jsonable(v) for f, v in dict(d).items()}
                          for k, d in (metadata or {}).items()}
        self._emulator = bool(emulator_in_process)
        self._cap = config.capacity
        self._ev_cap = int(config.event_slots)
        rec_off, ev_off, total = layout(self._cap, self._ev_cap)
        self._fd = os.memfd_create("rtcontrol-log", os.MFD_CLOEXEC)
        os.ftruncate(self._fd, total)
        self._mm = mmap.mmap(self._fd, total)
        # touch every page now: a first-touch page fault on the loop thread costs microseconds
        np.frombuffer(self._mm, np.uint8)[:] = 0
        self._hdr = np.frombuffer(self._mm, np.uint64, HEADER_WORDS, 0)
        self._h = memoryview(self._mm)[:HEADER_BYTES].cast("Q")   # plain ints on the hot path
        self._hdr[H_MAGIC] = MAGIC
        self._hdr[H_CAPACITY] = self._cap
        self._hdr[H_EV_CAPACITY] = self._ev_cap
        self._mv = memoryview(self._mm)
        self._rec_off = rec_off
        self._events = np.frombuffer(self._mm, EVENT_DTYPE, self._ev_cap, ev_off)
        # producer-private copies of the indices it owns (no read-modify-write of shared words),
        # kept by the ring's producer side (compiled with the packer: push_io is one native call)
        self._ring = tickio.RingPush(self._mm, self._h, rec_off, self._cap, (H_WRITE, H_READ, H_DROPPED),
                                     field_packer())
        self._ev_w = 0
        self._ev_dropped = 0
        self._rotations = 0
        self._src_obj: object = None
        self._src_mv: memoryview | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._pipe_lock = threading.Lock()
        self._text_ids = 0
        self._closed = False
        self._pipe_error = ""
        self.live_address: str | None = None    # HOST:PORT the writer serves, once started
        # supervision (a thread of its own: never the loop thread)
        self._texts: dict[int, tuple[str, str]] = {}   # recent attached texts, re-sent on restart
        self._marked = 0                                # last text id marked effective (loop thread)
        self._restarts = 0
        self._lost = 0
        self._problem = ""
        self._stopping = False
        self._watch_quit = threading.Event()
        self._watcher: threading.Thread | None = None
        self._session = ""
        self._spawned_ns = 0
        self.on_problem: Any = None     # callable(message) for the daemon (journal, STATUS)

    # --- loop thread ----------------------------------------------------------------------
    def push(self, rec: np.ndarray | np.void) -> bool:
        """Copy one record (RECORD_DTYPE, 0-d array or np.void) into the ring. Returns False, and
        counts a drop, when the ring is full. Never blocks."""
        ring = self._ring
        if not ring.room():
            return False
        if rec is not self._src_obj:
            self._src_mv = self._bytes_of(rec)
            self._src_obj = rec
        off = ring.slot()
        self._mv[off:off + RECORD_SIZE] = self._src_mv  # type: ignore[index,assignment]
        ring.publish()
        return True

    def _push_io(self, io: Any) -> bool:
        """Pack a `record.TickIO` straight into the next slot (`record_packer`, no record array
        needed). Same rules as `push`."""
        return self._ring.push_io(io)

    push_io = _RingPush(_push_io)

    @property
    def _w(self) -> int:
        """Records published (pushed and not dropped)."""
        return self._ring.w

    @staticmethod
    def _bytes_of(rec: np.ndarray | np.void) -> memoryview:
        if not isinstance(rec, (np.ndarray, np.void)) or rec.dtype != RECORD_DTYPE:
            raise TypeError("Recorder.push expects a RECORD_DTYPE record (see runtime.record)")
        arr = rec if isinstance(rec, np.ndarray) else np.asarray(rec)
        if arr.size != 1:
            raise TypeError(f"Recorder.push expects one record, got shape {arr.shape}")
        if not arr.flags.c_contiguous:
            raise TypeError("Recorder.push expects a contiguous record")
        return memoryview(arr.reshape(1).view(np.uint8))  # type: ignore[arg-type]

    def push_event(self, cycle: int, t_ns: int, level: int, code: int, node: int = 0,
                   value: int = 0) -> bool:
        """Queue one event (runtime.events codes). Loop thread only; never blocks."""
        w = self._ev_w
        h = self._h
        if w - h[H_EV_READ] >= self._ev_cap:
            self._ev_dropped += 1
            h[H_EV_DROPPED] = self._ev_dropped
            return False
        self._events[w % self._ev_cap] = (cycle, t_ns, value, code, level, node)
        w += 1
        self._ev_w = w
        h[H_EV_WRITE] = w
        return True

    def mark_text(self, text_id: int, cycle: int, t_ns: int) -> bool:
        """Tell the log that the text `attach_text` returned `text_id` for (e.g. a trajectory)
        takes effect in `cycle`. Loop thread only; never blocks."""
        self._marked = text_id
        return self.push_event(cycle, t_ns, 1, EV_TEXT_EFFECTIVE, 0, text_id)

    def rotate(self) -> None:
        """Ask the writer to start a new file at the next record (e.g. on SIGHUP)."""
        self._rotations += 1
        self._h[H_ROTATE_REQ] = self._rotations

    # --- other threads --------------------------------------------------------------------
    def set_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add or replace a metadata record (config, drive identity, SDO read-back, ...). It is
        written into the current file and repeated at the start of every later file. Values
        are any JSON-able data; the file stores each value as JSON text."""
        from rtcontrol.runtime.log_schema import jsonable  # noqa: PLC0415

        clean = {str(k): jsonable(v) for k, v in data.items()}   # the writer stores each as JSON
        self._metadata[name] = clean
        if self._proc is not None:
            self._send({"op": "metadata", "name": name, "data": clean})

    def attach_text(self, name: str, text: str) -> int:
        """Store a text (e.g. name "trajectory", the TOML) in the log now; returns its id for
        `mark_text`. The file gets it as an attachment at once; when marked, a /text message at
        that cycle, and a metadata record of the same name at the start of every later file."""
        with self._pipe_lock:
            self._text_ids += 1
            text_id = self._text_ids
            self._texts[text_id] = (name, text)
            keep = set(sorted(self._texts)[-4:]) | {self._marked}
            for old_id in [i for i in self._texts if i not in keep]:
                del self._texts[old_id]
        try:
            self._send({"op": "text", "id": text_id, "name": name, "text": text,
                        "wall_ns": time.time_ns()})
        except RecorderError:
            if self._watcher is None:
                raise
            # supervised: the replacement writer gets the text with its start-up message
        return text_id

    def log_message(self, level: int, message: str, name: str = "rtcontrol") -> None:
        """A free-text foxglove.Log line on /events from a non-real-time thread."""
        self._send({"op": "log", "level": int(level), "message": message, "name": name,
                    "wall_ns": time.time_ns()})

    def _send(self, msg: dict[str, Any]) -> None:
        if self._proc is None or self._proc.stdin is None:
            raise RecorderError("recorder: the writer is not running")
        data = json.dumps(msg).encode()
        with self._pipe_lock:
            try:
                self._proc.stdin.write(_LEN.pack(len(data)) + data)
                self._proc.stdin.flush()
            except (BrokenPipeError, ValueError, OSError) as exc:
                self._pipe_error = f"writer pipe: {exc}"
                raise RecorderError(f"recorder: the writer process is gone ({exc})") from exc

    # --- life cycle -----------------------------------------------------------------------
    def start(self) -> None:
        """Start the writer process, wait until it has opened its first file, and watch it."""
        if self._proc is not None:
            raise RecorderError("recorder: already started")
        self.config.directory.mkdir(parents=True, exist_ok=True)
        self._proc = self._spawn({})
        if self.config.watch_s > 0:
            self._watcher = threading.Thread(target=self._watch, name="log-writer-watch", daemon=True)
            self._watcher.start()

    def _spawn(self, resume: dict[str, Any]) -> subprocess.Popen[bytes]:
        init = {"config": json.loads(self.config.to_json()), "metadata": self._metadata,
                "emulator_in_process": self._emulator}
        if resume:
            init["resume"] = resume
        pkg_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        cmd = [sys.executable, "-m", "rtcontrol.runtime.mcap_writer", "--fd", str(self._fd)]
        try:
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    pass_fds=(self._fd,), env=env)
        except OSError as exc:
            raise RecorderError(f"recorder: cannot start the writer process: {exc}") from exc
        assert proc.stdin is not None and proc.stdout is not None
        data = json.dumps(init).encode()
        try:
            proc.stdin.write(_LEN.pack(len(data)) + data)
            proc.stdin.flush()
        except OSError:
            pass   # it died at once: its answer (none) says so below
        line = self._read_line(proc.stdout.fileno(), self.config.start_timeout_s)
        if not line.startswith("ready"):
            proc.kill()
            proc.wait()
            if line.startswith("error: live:"):
                raise LiveServeError(line[len("error: "):])
            raise RecorderError("recorder: the writer did not start: " + (line or "no answer"))
        live = [w[5:] for w in line.split() if w.startswith("live=")]
        self.live_address = live[0] if live else None
        self._spawned_ns = time.monotonic_ns()
        return proc

    # --- supervision (the watcher thread) -------------------------------------------------
    @property
    def healthy(self) -> bool:
        """The writer runs and answers (its heartbeat is recent)."""
        proc = self._proc
        return proc is not None and proc.poll() is None and not self._problem_now()

    def _problem_now(self) -> str:
        proc = self._proc
        if proc is None:
            return "the log writer is not running"
        code = proc.poll()
        if code is not None:
            how = f"killed by {_signal_name(-code)}" if code < 0 else f"exit code {code}"
            return f"the log writer process {proc.pid} died ({how})"
        # a writer that has not made its first pass yet is judged from its start
        beat = max(int(self._hdr[H_HEARTBEAT]), self._spawned_ns)
        if time.monotonic_ns() - beat > self.config.hung_s * 1e9:
            return (f"the log writer process {proc.pid} hangs (no heartbeat for "
                    f"{(time.monotonic_ns() - beat) / 1e9:.1f} s)")
        return ""

    def heartbeat_age_s(self) -> float | None:
        """Seconds since the writer's last pass, None before its first."""
        beat = int(self._hdr[H_HEARTBEAT])
        return (time.monotonic_ns() - beat) / 1e9 if beat else None

    def _watch(self) -> None:
        while not self._watch_quit.wait(self.config.watch_s):
            if self._stopping:
                return
            problem = self._problem_now()
            if problem:
                self._replace(problem)

    def _replace(self, problem: str) -> None:
        """Kill what is left of the writer, count what it may have lost, start a new one on a new
        file (it starts with a state snapshot), and say so in the journal and in that file."""
        with self._pipe_lock:
            if self._stopping:
                return
            old = self._proc
            if old is not None:
                if old.poll() is None:
                    old.kill()
                old.wait()
                for f in (old.stdin, old.stdout):
                    try:
                        if f is not None:
                            f.close()
                    except OSError:
                        pass
            h = self._hdr
            # taken from the ring but not known to be in a chunk on disk
            lost = max(0, int(h[H_READ]) - int(h[H_FLUSHED]))
            self._lost += lost
            self._restarts += 1
            dead_file = self.current_file()
            self._problem = f"{problem}; up to {lost} records of {Path(dead_file).name or 'its file'} lost"
            log.error("%s; starting a new writer", self._problem)
            self._notify(self._problem)
            resume = {"session": self._next_session(dead_file), "read": int(h[H_READ]),
                      "bytes_done": int(h[H_BYTES]), "disk_dropped": int(h[H_DISK_DROPPED]),
                      "write_errors": int(h[H_WRITE_ERRORS]), "texts": self._resend_texts(),
                      "marked": self._marked}
            try:
                self._proc = self._spawn(resume)
            except RecorderError as exc:
                self._proc = None
                self._problem = f"{self._problem}; the new writer did not start: {exc}"
                log.error("%s", self._problem)
                self._notify(self._problem)
                return
        note = (f"log writer restarted: {self._problem}; this file starts with a state snapshot")
        try:
            self.log_message(4, note, "rtcontrol.recorder")
        except RecorderError:
            pass
        log.warning("log writer restarted, now writing %s", self.current_file())

    def _notify(self, message: str) -> None:
        if self.on_problem is not None:
            try:
                self.on_problem(message)
            except Exception:  # noqa: BLE001 - reporting must not stop the supervision
                log.exception("log writer problem report failed")

    def _resend_texts(self) -> list[dict[str, Any]]:
        return [{"id": i, "name": name, "text": text} for i, (name, text) in sorted(self._texts.items())]

    def _next_session(self, dead_file: str) -> str:
        """The new writer's file names sort after the dead one's and never reuse them."""
        if not self._session:
            stem = Path(dead_file).stem            # PREFIX-SESSION-SEQ
            prefix = self.config.prefix + "-"
            middle = stem[len(prefix):] if stem.startswith(prefix) else stem
            self._session = middle.rsplit("-", 1)[0] if "-" in middle else time.strftime(
                "%Y%m%dT%H%M%S", time.gmtime())
        return f"{self._session}r{self._restarts:02d}"

    @staticmethod
    def _read_line(fd: int, timeout_s: float) -> str:
        buf = b""
        deadline = time.monotonic() + timeout_s
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            ready, _, _ = select.select([fd], [], [], left)
            if not ready:
                break
            chunk = os.read(fd, 4096)
            if not chunk:
                break
            buf += chunk
        return buf.decode(errors="replace").strip()

    def stop(self, timeout_s: float = 30.0) -> RecorderStats:
        """Let the writer drain the ring, finish the file (summary, index) and exit."""
        with self._pipe_lock:
            self._stopping = True
        self._watch_quit.set()
        if self._watcher is not None and self._watcher is not threading.current_thread():
            self._watcher.join(self.config.start_timeout_s + 5)
        if self._proc is not None and self._proc.poll() is not None and not self._problem:
            # died after the last check: count it the same way
            self._problem = self._problem_now()
            self._lost += max(0, int(self._hdr[H_READ]) - int(self._hdr[H_FLUSHED]))
        stats = self.stats()
        proc = self._proc
        if proc is not None:
            try:
                self._send({"op": "stop"})
            except RecorderError:
                pass
            if proc.stdin is not None:
                try:
                    proc.stdin.close()
                except OSError:
                    pass
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                self._pipe_error = f"writer did not finish within {timeout_s} s and was killed"
            if proc.stdout is not None:
                proc.stdout.close()
            stats = self.stats()
            self._proc = None
        return stats

    def close(self) -> None:
        if self._closed:
            return
        self.stop()
        self._closed = True
        self._src_mv = None
        self._src_obj = None
        del self._hdr, self._events
        self._h.release()
        self._mv.release()
        self._mm.close()
        os.close(self._fd)

    def __enter__(self) -> Recorder:
        if self._proc is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- monitoring -----------------------------------------------------------------------
    @property
    def writer_pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def current_file(self) -> str:
        for _ in range(3):
            seq = int(self._hdr[H_PATH_SEQ])
            raw = bytes(self._mm[HEADER_BYTES:HEADER_BYTES + PATH_BYTES])
            if seq == int(self._hdr[H_PATH_SEQ]):
                return raw.split(b"\0", 1)[0].decode(errors="replace")
        return ""

    def files(self) -> list[Path]:
        """All log files with this prefix in the directory, oldest first."""
        return sorted(self.config.directory.glob(f"{self.config.prefix}-*.mcap"))

    def wait_for_room(self, timeout_s: float) -> bool:
        """Wait until the writer has taken the ring down to half full (a lockstep run: loop
        time is not real time, so the loop waits for the writer instead of outrunning it and
        dropping records). False if it did not within `timeout_s`, or there is no writer."""
        half = self._cap // 2
        h = self._h
        if self._w - h[H_READ] <= half:
            return True
        deadline = time.monotonic() + timeout_s
        while self._w - h[H_READ] > half:
            proc = self._proc
            if proc is None or proc.poll() is not None or time.monotonic() > deadline:
                return False
            time.sleep(0.002)
        return True

    def stats(self) -> RecorderStats:
        h = self._hdr
        read = int(h[H_READ])
        lag = self._w - read
        alive = self._proc is not None and self._proc.poll() is None
        state = WRITER_STATE_TEXT.get(int(h[H_STATE]), "?")
        extra = {"pipe_error": self._pipe_error} if self._pipe_error else {}
        if self._proc is not None and not alive:
            state = f"exited ({self._proc.returncode})"
        return RecorderStats(
            pushed=self._w, dropped=self._ring.dropped, events_pushed=self._ev_w,
            events_dropped=self._ev_dropped, written=int(h[H_WRITTEN]), flushed=int(h[H_FLUSHED]),
            disk_dropped=int(h[H_DISK_DROPPED]), lag=lag, lag_s=lag * self.config.period_s,
            bytes_written=int(h[H_BYTES]), files=int(h[H_FILES]), write_errors=int(h[H_WRITE_ERRORS]),
            last_errno=int(h[H_ERRNO]), writer_state=state, writer_alive=alive,
            current_file=self.current_file(), restarts=self._restarts, lost=self._lost,
            problem=self._problem, extra=extra)

    def losses(self) -> str:
        """One line on what the log lost this session, "" when nothing (for the shutdown report)."""
        st = self.stats()
        parts = []
        if st.restarts:
            parts.append(f"the log writer was replaced {st.restarts} time(s) ({st.problem})")
        if st.lost:
            parts.append(f"up to {st.lost} records lost with dead writers")
        if st.dropped:
            parts.append(f"{st.dropped} records dropped (ring full)")
        if st.events_dropped:
            parts.append(f"{st.events_dropped} events dropped (ring full)")
        if st.disk_dropped:
            parts.append(f"{st.disk_dropped} records not written (write failures)")
        return "; ".join(parts)


def _signal_name(num: int) -> str:
    try:
        return signal.Signals(num).name
    except ValueError:
        return f"signal {num}"


def record_dtype_json() -> str:
    """RECORD_DTYPE as JSON (name, type, shape), for the metadata."""
    out = []
    for name in RECORD_DTYPE.names or ():
        dt = RECORD_DTYPE.fields[name][0]  # type: ignore[index]
        sub = dt.subdtype
        base, shape = (sub[0], list(sub[1])) if sub else (dt, [])
        out.append([name, base.str, shape])
    return json.dumps(out)
