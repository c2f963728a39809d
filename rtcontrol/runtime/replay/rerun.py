"""Re-run: every logged cycle's inputs through a tick rebuilt from the log's metadata, the outputs
it computes compared with the logged ones bit for bit (NaN equals NaN), batch by batch.

Texts (a trajectory loaded mid-run) take effect at their cycle, so they must be known before the
records reach it; a stream not yet read through is read once for them first (cheap next to the
tick). Memory holds one batch of records and the per-field tallies.
"""

from __future__ import annotations

import dataclasses
import json
import mmap
import multiprocessing as mp
import os
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from rtcontrol.runtime.log_schema import TEXT_TOPIC
from rtcontrol.runtime.record import OUTPUT_FIELDS, RECORD_DTYPE, RECORD_SIZE, pack_io
from rtcontrol.runtime.replay.reader import LogSource, LogStream, Progress
from rtcontrol.runtime.replay.summary import PeriodEstimate, logged_period

TICK_INPUTS = ("cycle", "t_ns", "command", "q1M", "tau_actual", "fresh", "drive_state", "fault_flags")


class RerunTick(Protocol):
    """What the re-run needs of a tick. A tick may also have `rerun_at(buf, off)`: the step for
    the record at byte `off` of `buf`, its outputs written over the logged ones in place (then
    used instead of rerun_step: no record object per cycle)."""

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
    seconds: float                   # wall time of the re-run (the tick steps)
    log_seconds: float               # duration of the log
    rebuilds: list[int]              # cycles at which the tick was rebuilt for a new text
    notes: list[str] = field(default_factory=list)
    total_seconds: float = 0.0       # wall time of the whole re-run, reading and comparing included
    jobs: int = 1                    # processes that stepped it (seconds: their stepping, summed)

    @property
    def speed(self) -> float:
        return self.log_seconds / self.seconds if self.seconds > 0 else float("inf")

    @property
    def total_speed(self) -> float:
        return self.log_seconds / self.total_seconds if self.total_seconds > 0 else float("inf")


def _equal_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per record: all elements bit-identical, NaN counting as equal to NaN."""
    if a.dtype.kind == "f":
        ia = a.view(np.uint64 if a.dtype.itemsize == 8 else np.uint32)
        ib = b.view(ia.dtype)
        eq = (ia == ib) | (np.isnan(a) & np.isnan(b))
    else:
        eq = a == b
    return eq.reshape(len(a), -1).all(axis=1)


def _same_bytes(a: np.ndarray, b: np.ndarray) -> bool:
    """Every byte of the two record arrays equal (then every field is bit-identical)."""
    if a.shape != b.shape:
        return False
    ua = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
    ub = np.ascontiguousarray(b).reshape(-1).view(np.uint8)
    # compared in the widest words the size allows: a quarter of the elements for 805-byte
    # records taken 4 at a time, an eighth for 8
    for w in (np.uint64, np.uint32):
        size = np.dtype(w).itemsize
        if len(ua) % size == 0:
            return bool(np.array_equal(ua.view(w), ub.view(w)))
    return bool(np.array_equal(ua, ub))


class _Tally:
    """Differences of one output field, over the batches so far."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.count = 0
        self.first: int | None = None
        self.finite_max: float | None = None     # largest finite |diff| among differing cycles

    def add(self, logged: np.ndarray, rerun: np.ndarray, cycles: np.ndarray) -> None:
        eq = _equal_rows(logged[self.name], rerun[self.name])
        bad = np.nonzero(~eq)[0]
        if not len(bad):
            return
        self.count += len(bad)
        fc = int(cycles[bad[0]])
        self.first = fc if self.first is None else min(self.first, fc)
        a = logged[self.name][bad].astype(np.float64)
        b = rerun[self.name][bad].astype(np.float64)
        d = np.abs(a - b)
        d = d[np.isfinite(d)]
        if d.size:
            m = float(d.max())
            self.finite_max = m if self.finite_max is None else max(self.finite_max, m)

    def merge(self, o: _Tally) -> None:
        self.count += o.count
        if o.first is not None:
            self.first = o.first if self.first is None else min(self.first, o.first)
        if o.finite_max is not None:
            self.finite_max = o.finite_max if self.finite_max is None else max(self.finite_max, o.finite_max)

    def result(self) -> FieldDiff:
        if self.count == 0:
            return FieldDiff(self.name, 0, None, 0.0)
        mx = self.finite_max if self.finite_max is not None else float("nan")
        return FieldDiff(self.name, self.count, self.first, mx)


class Comparison:
    """Logged against re-run outputs, fed batch by batch."""

    def __init__(self) -> None:
        self.tallies = [_Tally(f) for f in OUTPUT_FIELDS if f in (RECORD_DTYPE.names or ())]

    def add(self, logged: np.ndarray, rerun: np.ndarray) -> None:
        if logged.dtype == rerun.dtype and _same_bytes(logged, rerun):
            return      # the usual case: one byte comparison of the whole batch
        cycles = logged["cycle"]
        for t in self.tallies:
            t.add(logged, rerun, cycles)

    @property
    def identical(self) -> bool:
        return all(t.count == 0 for t in self.tallies)

    def merge(self, other: Comparison) -> None:
        """Add another part's tallies (parts in any order give the same result)."""
        for t, o in zip(self.tallies, other.tallies, strict=True):
            t.merge(o)

    def result(self, skip: tuple[str, ...] | list[str] = ()) -> tuple[list[FieldDiff], int | None]:
        diffs = [t.result() for t in self.tallies if t.name not in skip]
        firsts = [d.first_cycle for d in diffs if d.first_cycle is not None]
        return diffs, (min(firsts) if firsts else None)


def compare_outputs(logged: np.ndarray, rerun: np.ndarray) -> tuple[list[FieldDiff], int | None]:
    c = Comparison()
    c.add(logged, rerun)
    return c.result()


def _store(res: Any, out: np.ndarray, dest: memoryview, off: int) -> None:
    """Put the tick's result for one cycle at byte `off` of `dest`: nothing to do for the record
    it filled in place (`out`, a view into `dest`); a record it returned is copied, a TickIO it
    returned packed straight into place."""
    if res is None or res is out:
        return
    if isinstance(res, (np.ndarray, np.void)):
        dest[off:off + RECORD_SIZE] = np.asarray(res, dtype=RECORD_DTYPE).tobytes()
    else:
        pack_io(dest, off, res)


@dataclass
class _Unit:
    """One batch of logged records to step: everything a tick needs to run it on its own."""
    records: np.ndarray                          # consecutive cycles, as logged
    before: np.ndarray | None                    # the record before the first (None: the log's start)
    metadata: dict[str, dict[str, str]]          # in effect at the first record
    changes: list[tuple[int, list[dict[str, Any]]]]   # (index, texts taking effect there)


def _with_text(metadata: dict[str, dict[str, str]], t: Mapping[str, Any], cycle: int) -> None:
    metadata[str(t["name"])] = {"text": str(t["text"]), "sha256": str(t.get("sha256", "")),
                                "cycle": str(cycle), "id": str(t.get("id", ""))}


def _scratch_copy(r: np.ndarray, scratch: list[np.ndarray] | None) -> np.ndarray:
    """A copy of `r` in `scratch`'s buffer, kept from batch to batch (a fresh 2 MB array per
    batch is faulted in page by page, each time the allocator has handed the last one back);
    the buffer is replaced by a larger one when `r` does not fit."""
    if scratch is None or r.dtype != RECORD_DTYPE:
        return r.copy()
    m = len(r)
    if not scratch or len(scratch[0]) < m:
        scratch[:] = [np.empty(m + m // 4, RECORD_DTYPE)]
    out = scratch[0][:m]
    out.view(np.uint8)[...] = np.ascontiguousarray(r).view(np.uint8)     # every byte, as copy() does
    return out


def _step_unit(u: _Unit, tick: RerunTick | None, factory: TickFactory,
               fresh: Callable[[dict[str, dict[str, str]], np.ndarray | None], RerunTick],
               scratch: list[np.ndarray] | None = None) -> tuple[RerunTick, np.ndarray, float]:
    """Step one unit; `tick` continues from the unit before (None: `fresh` builds one restored
    from `u.before`). Returns the tick, the re-run records (in `scratch`'s buffer, if given:
    valid until the next unit) and the stepping time."""
    r = u.records
    m = len(r)
    metadata = {k: dict(v) for k, v in u.metadata.items()}
    if tick is None:
        tick = fresh(metadata, u.before)
    out_all = _scratch_copy(r, scratch)
    dest = memoryview(out_all.view(np.uint8).reshape(-1))  # type: ignore[arg-type]
    at_text = dict(u.changes)
    bounds = sorted({0, m, *at_text})
    t0 = time.perf_counter()
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        if lo in at_text:
            c = int(r["cycle"][lo])
            for t in at_text[lo]:
                _with_text(metadata, t, c)
            tick = factory(metadata)
            before = r[lo - 1] if lo else u.before
            if before is not None:
                tick.restore(before)
        at = getattr(tick, "rerun_at", None)
        if at is not None:
            for i in range(lo, hi):
                at(dest, i * RECORD_SIZE)    # the inputs from out_all's copy, outputs over them
            continue
        for i in range(lo, hi):
            # 0-d views, not r[i] (a numpy.void): converting a void record back to an array,
            # as reading its fields does, costs more than the compiled tick's whole step
            out = out_all[i, ...]            # the output record in place: the inputs, as logged
            _store(tick.rerun_step(r[i, ...], out), out, dest, i * RECORD_SIZE)
    return tick, out_all, time.perf_counter() - t0


class _Serial:
    """Units stepped in this process by one tick that runs on from unit to unit."""

    def __init__(self, factory: TickFactory, cmp: Comparison) -> None:
        self.factory, self.cmp = factory, cmp
        self.tick: RerunTick | None = None
        self.seconds = 0.0
        self.scratch: list[np.ndarray] = []

    def _fresh(self, metadata: dict[str, dict[str, str]], before: np.ndarray | None) -> RerunTick:
        tick = self.factory(metadata)
        if before is not None:
            tick.restore(before)
        return tick

    def submit(self, u: _Unit) -> None:
        self.tick, out, dt = _step_unit(u, self.tick, self.factory, self._fresh, self.scratch)
        self.seconds += dt
        self.cmp.add(u.records, out)

    def finish(self) -> None:
        pass


# Worker processes keep one tick per metadata (building one can mean tabulating a trajectory)
# and restore it from each unit's `before` record: the tick continues identically from any
# record (the carried state is in the record; tests/test_tick.py).
_WORKER_TICKS: dict[str, RerunTick] = {}


_WORKER_MAPS: dict[int, tuple[str, mmap.mmap]] = {}
_WORKER_SCRATCH: list[np.ndarray] = []

_Shared = tuple[int, str, int]          # (slot, file, records): where a unit's records wait


def _shared_records(ref: _Shared) -> np.ndarray:
    """A unit's records, read in place from the slot file the command's process put them in."""
    slot, path, count = ref
    cur = _WORKER_MAPS.get(slot)
    if cur is None or cur[0] != path:         # new, or the slot was given a larger file
        if cur is not None:
            del _WORKER_MAPS[slot]
            try:
                cur[1].close()
            except BufferError:               # still viewed: closed when collected
                pass
        with open(path, "rb") as f:
            cur = _WORKER_MAPS[slot] = (path, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
    return np.frombuffer(cur[1], RECORD_DTYPE, count=count)


def _work(factory: TickFactory, u: _Unit, shared: _Shared | None = None) -> tuple[Comparison, float]:
    if shared is not None:
        u = dataclasses.replace(u, records=_shared_records(shared))

    def fresh(metadata: dict[str, dict[str, str]], before: np.ndarray | None) -> RerunTick:
        if before is None:                   # the log's first cycle: a tick as built
            return factory(metadata)
        key = json.dumps(metadata, sort_keys=True)
        tick = _WORKER_TICKS.get(key)
        if tick is None:
            if len(_WORKER_TICKS) >= 4:
                _WORKER_TICKS.clear()
            tick = _WORKER_TICKS[key] = factory(metadata)
        tick.restore(before)
        return tick

    _tick, out, dt = _step_unit(u, None, factory, fresh, _WORKER_SCRATCH)
    cmp = Comparison()
    cmp.add(u.records, out)
    return cmp, dt


def _module_of(factory: TickFactory) -> str | None:
    """The module defining `factory` (a compiled classmethod names it only on its class)."""
    for obj in (factory, getattr(factory, "__self__", None)):
        mod = getattr(obj, "__module__", None)
        if isinstance(mod, str) and mod not in ("builtins", "__main__", "__mp_main__"):
            return mod
    return None


def _worker_context(factory: TickFactory) -> Any:
    """Workers forked from a fork server: a fresh interpreter started once (whatever threads or
    libraries this process has started), with this module and the factory's (numpy, the tick)
    imported before it forks. Each spawned worker imported them on its own, ~0.3 s of CPU apiece.
    The server's module list is fixed when it first starts; later factories' modules are
    imported by the workers that unpickle them."""
    try:
        ctx = mp.get_context("forkserver")
    except ValueError:                       # no fork server on this platform
        return mp.get_context("spawn")
    ctx.set_forkserver_preload([m for m in (__name__, _module_of(factory)) if m])
    return ctx


_NO_RECORDS = np.zeros(0, RECORD_DTYPE)
HEAD_START = True       # this process steps the first units while the workers start


def _ready() -> None:
    """A task that only starts a worker."""


def _fork_server() -> Any:
    """multiprocessing's fork server of this process (None if this Python has none)."""
    try:
        from multiprocessing import forkserver  # noqa: PLC0415
    except ImportError:
        return None
    return getattr(forkserver, "_forkserver", None)


class RerunWorkerError(RuntimeError):
    """A re-run worker process ended without a result."""


class _Slots:
    """Files in shared memory (/dev/shm where there is one) that carry the units' records to
    the workers: one copy in, read in place there. Pickled, a batch went through the pipe with
    half a dozen copies between the two processes. A slot is used again once its unit's result
    is in; one that is too small gets a larger file."""

    def __init__(self, count: int) -> None:
        shm = "/dev/shm"
        self.dir = shm if os.path.isdir(shm) and os.access(shm, os.W_OK) else tempfile.gettempdir()
        self.files: list[tuple[str, mmap.mmap] | None] = [None] * count
        self.free = list(range(count))
        self._remove_stale()

    def _remove_stale(self) -> None:
        """Slot files of re-runs whose process is gone (killed before it could remove them)."""
        try:
            names = os.listdir(self.dir)
        except OSError:
            return
        for name in names:
            parts = name.split("-")
            if len(parts) < 4 or parts[:2] != ["rtcontrol", "rerun"] or not parts[2].isdigit():
                continue
            try:
                os.kill(int(parts[2]), 0)
            except ProcessLookupError:
                try:
                    os.unlink(os.path.join(self.dir, name))
                except OSError:
                    pass
            except OSError:           # alive, another user's
                pass

    def put(self, records: np.ndarray) -> _Shared | None:
        """The records in a free slot (None: none free, or not records this can carry)."""
        if not self.free or records.dtype != RECORD_DTYPE or not records.flags.c_contiguous:
            return None
        nbytes = records.nbytes
        k = self.free[-1]
        cur = self.files[k]
        if cur is None or len(cur[1]) < nbytes:
            self._drop(k)
            size = -(-max(nbytes + nbytes // 4, 1 << 20) // mmap.PAGESIZE) * mmap.PAGESIZE
            try:
                fd, path = tempfile.mkstemp(prefix=f"rtcontrol-rerun-{os.getpid()}-", dir=self.dir)
            except OSError:
                return None
            try:
                os.ftruncate(fd, size)
                mm = mmap.mmap(fd, size)
            except OSError:
                os.unlink(path)
                return None
            finally:
                os.close(fd)
            cur = self.files[k] = (path, mm)
        if nbytes:
            dst = np.frombuffer(cur[1], np.uint8, count=nbytes)
            dst[:] = records.reshape(-1).view(np.uint8)
            del dst
        self.free.pop()
        return k, cur[0], len(records)

    def release(self, ref: _Shared | None) -> None:
        if ref is not None:
            self.free.append(ref[0])

    def _drop(self, k: int) -> None:
        cur, self.files[k] = self.files[k], None
        if cur is None:
            return
        try:
            cur[1].close()
        except BufferError:            # still viewed here: unmapped when collected
            pass
        os.unlink(cur[0])              # a worker's mapping of it stays valid

    def close(self) -> None:
        for k in range(len(self.files)):
            try:
                self._drop(k)
            except OSError:
                pass


class _Parallel:
    """Units stepped in `jobs` worker processes, at most 2 per worker in flight (memory stays
    bounded), their comparisons merged in order. Up to a log's first difference the tick's state
    is the logged one, so a unit restored from its `before` record steps exactly as one tick
    running through would; from the first unit that differs on, a serial tick takes over, so
    the counts after it are the ones a single tick reports."""

    def __init__(self, factory: TickFactory, cmp: Comparison, jobs: int) -> None:
        self.factory, self.cmp = factory, cmp
        ctx = _worker_context(factory)
        self._server = _fork_server() if ctx.get_start_method() == "forkserver" else None
        self._own_server = self._server is not None and getattr(self._server, "_forkserver_pid", 1) is None
        self.pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx)
        self.pending: deque[tuple[_Unit, _Shared | None, Future[tuple[Comparison, float]]]] = deque()
        self.limit = 2 * jobs
        self.slots = _Slots(self.limit + 1)
        self.serial: _Serial | None = None
        self._seconds = 0.0
        # Starting the workers blocks for as long as the fork server takes to import (~0.3 s,
        # one core): meanwhile this process steps the first units itself, one tick running on
        # from the log's start, as the serial re-run does.
        self.head: _Serial | None = _Serial(factory, Comparison()) if HEAD_START else None
        self._starting = threading.Thread(target=self._start_workers, args=(jobs,),
                                          name="rerun-start-workers", daemon=True)
        self._starting.start()

    def _start_workers(self, jobs: int) -> None:
        try:
            for _ in range(jobs):           # one worker started per task while none is idle
                self.pool.submit(_ready)
        except (RuntimeError, OSError):     # a pool that cannot start shows in the units' results
            pass

    @property
    def seconds(self) -> float:
        head = self.head.seconds if self.head is not None and self.head is not self.serial else 0.0
        return self._seconds + head + (self.serial.seconds if self.serial is not None else 0.0)

    def _step_head(self, u: _Unit) -> bool:
        """Step `u` here if the workers are still starting (True); the first difference makes
        this tick the serial one from there on."""
        head = self.head
        if head is None:
            return False
        if not self._starting.is_alive():
            self._seconds += head.seconds
            self.head = None
            return False
        c = head.cmp = Comparison()
        head.submit(u)
        self.cmp.merge(c)
        if not c.identical:
            head.cmp = self.cmp
            self.serial = head
        return True

    def _collect(self) -> None:
        u, ref, f = self.pending.popleft()
        try:
            c, dt = f.result()
        except BrokenProcessPool as exc:
            raise RerunWorkerError(f"a re-run worker process ended abruptly ({exc}); "
                                   "run with one process (--jobs 1)") from exc
        self.slots.release(ref)
        if c.identical:
            self.cmp.merge(c)
            self._seconds += dt
            return
        rest = [u, *(pu for pu, _, _ in self.pending)]
        for _, _, pf in self.pending:
            pf.cancel()
        self.pending.clear()
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.serial = _Serial(self.factory, self.cmp)
        for pu in rest:
            self.serial.submit(pu)

    def submit(self, u: _Unit) -> None:
        if self.serial is not None:
            self.serial.submit(u)
            return
        if self._step_head(u):
            return
        ref = self.slots.put(u.records)
        if ref is None:
            f = self.pool.submit(_work, self.factory, u)
        else:       # the records through the slot, the rest pickled
            f = self.pool.submit(_work, self.factory, dataclasses.replace(u, records=_NO_RECORDS), ref)
        self.pending.append((u, ref, f))
        while len(self.pending) > self.limit:
            self._collect()

    def finish(self) -> None:
        try:
            while self.pending:
                self._collect()
        finally:
            for _, _, f in self.pending:
                f.cancel()
            self._starting.join()
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.slots.close()
            self._stop_server()

    def _stop_server(self) -> None:
        """Stop the fork server this re-run started: else it lives as long as this process,
        numpy and the tick loaded, and the workers' CPU time and memory are never counted in
        this process's (it is waited for here, and it waits for its workers)."""
        stop = getattr(self._server, "_stop", None)
        if self._own_server and stop is not None:
            try:
                stop()
            except OSError:
                pass


def rerun(log: LogSource, factory: TickFactory, progress: Progress | None = None,
          jobs: int = 1) -> RerunReport:
    """Feed the logged inputs through a tick rebuilt from the log; compare every output field.
    With `jobs` > 1 the batches are stepped in that many processes, each from the record
    before it (`factory` must then be picklable, a module-level function or classmethod); the
    report is the same."""
    started = time.perf_counter()
    if isinstance(log, LogStream) and not log.texts_known:
        log.scan_texts()                    # the texts, before the cycles they apply at
    changes: dict[int, list[dict[str, Any]]] = {}
    for t in log.texts:
        changes.setdefault(int(t["cycle"]), []).append(t)
    text_cycles = np.array(sorted(changes), dtype=np.int64)
    cmp = Comparison()
    period = PeriodEstimate()
    rebuilds: list[int] = []
    gaps = 0
    n = 0
    first_t: int | None = None
    last_t = 0
    metadata: dict[str, dict[str, str]] | None = None
    prev: np.ndarray | None = None
    last_cycle: int | None = None
    stepper: _Serial | _Parallel = _Serial(factory, cmp) if jobs <= 1 else _Parallel(factory, cmp, jobs)
    try:
        for b in log.batches(progress, json_topics=(TEXT_TOPIC,)):   # events are not needed
            if metadata is None:       # the metadata is complete once the first chunk is in
                metadata = {k: dict(v) for k, v in log.metadata.items()}
                prev = log.snapshot
            r = b.records
            m = len(r)
            if m == 0:
                continue
            cyc = r["cycle"].astype(np.int64)
            if last_cycle is not None and int(cyc[0]) != last_cycle + 1:
                gaps += 1
            gaps += int(np.count_nonzero(np.diff(cyc) != 1))
            last_cycle = int(cyc[-1])
            # the records where a text takes effect: the tick is rebuilt there
            at_text = np.flatnonzero(np.isin(cyc, text_cycles)).tolist() if text_cycles.size else []
            unit = _Unit(r, prev, {k: dict(v) for k, v in metadata.items()},
                         [(i, changes[int(cyc[i])]) for i in at_text])
            for i, texts in unit.changes:
                for t in texts:
                    _with_text(metadata, t, int(cyc[i]))
                    rebuilds.append(int(cyc[i]))
            stepper.submit(unit)
            prev = r[m - 1].copy()
            if logged_period(log.metadata) is None:     # else the period is known: no spacing needed
                period.add(r["t_ns"])
            if first_t is None:
                first_t = int(r["t_ns"][0])
            last_t = int(r["t_ns"][-1])
            n += m
    finally:
        stepper.finish()
    notes: list[str] = []
    needed = [f for f in log.fields_missing if f in TICK_INPUTS]
    if needed:
        notes.append(f"log lacks tick inputs {needed}; differences are expected")
    if gaps:
        notes.append(f"{gaps} gap(s) in the cycle sequence; the tick ran on without the missing cycles")
    note = algorithm_note(metadata or {})
    if note:
        notes.append(note)
    # outputs added to the record after the log was written: nothing logged to compare with
    unlogged = [f for f in log.fields_missing if f in OUTPUT_FIELDS]
    if unlogged:
        notes.append(f"log lacks outputs {unlogged} (an older log version); not compared")
    diffs, first = cmp.result(skip=unlogged)
    log_s = ((last_t - first_t) / 1e9 + period.period(log.metadata)) if n and first_t is not None else 0.0
    return RerunReport(cycles=n, identical=first is None, fields=diffs, first_cycle=first,
                       seconds=stepper.seconds, log_seconds=log_s, rebuilds=rebuilds, notes=notes,
                       total_seconds=time.perf_counter() - started, jobs=max(jobs, 1))


def algorithm_note(metadata: Mapping[str, Mapping[str, str]]) -> str | None:
    """Why the torques of a predictive log cannot re-run bit-identical on this build: the log was
    written by another version of the controller's computation (None if the same or not predictive)."""
    rt = metadata.get("rtcontrol", {})
    if rt.get("controller") != "predictive":
        return None
    from rtcontrol.core.predictive import ALGORITHM  # noqa: PLC0415

    logged = rt.get("predictive_algorithm", "1")      # logs from before the key are version 1
    if logged == str(ALGORITHM):
        return None
    return (f"log written by predictive controller algorithm {logged}, this build runs {ALGORITHM}: "
            "the controller's outputs (and what follows from them) differ in the last bits")


def _in_jobs(jobs: int) -> str:
    return f" in {jobs} processes" if jobs > 1 else ""


def format_rerun(rep: RerunReport) -> str:
    lines = [f"re-run of {rep.cycles} cycles: " + ("bit-identical" if rep.identical else
             f"DIFFERENT from cycle {rep.first_cycle}") +
             f"  ({rep.seconds:.2f} s stepping{_in_jobs(rep.jobs)}, {rep.speed:.0f}x real time; "
             f"{rep.total_seconds:.2f} s in all, {rep.total_speed:.0f}x)"]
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
