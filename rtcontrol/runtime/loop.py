"""The fixed-period control loop: absolute deadlines, overrun accounting, real-time settings.

The loop owns time and I/O; the tick owns the decisions. Per cycle:
    sleep to the absolute deadline -> SYNC -> collect TPDOs until deadline + feedback_deadline
    -> tick.step -> RPDOs -> pack the record (one struct call) straight into the recorder's ring.
Deadlines advance by whole periods from the start time and never drift; a cycle that wakes a
period or more late skips the missed periods (counted) instead of running them back to back.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from rtcontrol.core.trajectory_check import POSE_KINDS
from rtcontrol.runtime.events import Command, EventCode, Flag, Level, Reason, State
from rtcontrol.runtime.io import DriveRequest, DriveState, DriveTransport, Feedback
from rtcontrol.runtime.jog import JOG_PHASE, request_vector
from rtcontrol.runtime.record import RECORD_DTYPE, RECORD_SIZE, TickIO, pack_io
from rtcontrol.runtime.tick import Stage, Tick

NS = 1_000_000_000
_I32 = 2**31 - 1
_EST_STAGE = int(Stage.ESTIMATE) - 1   # Tick.stage_end_ns index of the end of the estimate


class Clock(Protocol):
    def now_ns(self) -> int: ...
    def sleep_until(self, t_ns: int) -> None: ...


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class MonotonicClock:
    """CLOCK_MONOTONIC with clock_nanosleep(TIMER_ABSTIME): sleeping to an absolute time cannot
    accumulate the drift that relative sleeps do. `spin_ns` > 0 sleeps until that long before the
    deadline and spins the rest (better wake-up jitter, one core busy)."""

    CLOCK_MONOTONIC = 1
    TIMER_ABSTIME = 1

    def __init__(self, spin_ns: int = 0) -> None:
        self.spin_ns = spin_ns
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        self._nanosleep = libc.clock_nanosleep
        self._nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec),
                                    ctypes.c_void_p]
        self._ts = _Timespec()
        self._ts_ref = ctypes.byref(self._ts)

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, t_ns: int) -> None:
        target = t_ns - self.spin_ns
        if target > time.monotonic_ns():
            self._ts.tv_sec, self._ts.tv_nsec = divmod(target, NS)
            while self._nanosleep(self.CLOCK_MONOTONIC, self.TIMER_ABSTIME, self._ts_ref, None) == 4:
                pass  # EINTR: a signal arrived; sleep on to the same absolute time
        if self.spin_ns:
            while time.monotonic_ns() < t_ns:
                pass


class FakeClock:
    """Time that advances only when the loop sleeps: lockstep tests and replay."""

    def __init__(self, start_ns: int = 0) -> None:
        self.t = start_ns

    def now_ns(self) -> int:
        return self.t

    def sleep_until(self, t_ns: int) -> None:
        if t_ns > self.t:
            self.t = t_ns


@dataclass
class RealtimeSettings:
    fifo_priority: int = 0            # 0 = do not ask for SCHED_FIFO
    cpus: tuple[int, ...] = ()        # CPU affinity of the loop thread, () = leave
    lock_memory: bool = False         # mlockall(MCL_CURRENT | MCL_FUTURE)
    freeze_gc: bool = True
    switch_interval_s: float = 0.0002
    # > 0: the interpreter's switch interval is switch_interval_s only while the loop sleeps and
    # this while it runs its cycle (see Loop._run); for a cycle that never waits outside the
    # interpreter (the in-process emulator answered inline), 0 = one interval throughout
    cycle_switch_interval_s: float = 0.0


@dataclass
class RealtimeReport:
    """What was actually granted (a silent EPERM is the most common real-time pain)."""

    fifo: str = "not requested"
    affinity: str = "not requested"
    mlockall: str = "not requested"
    gc: str = "not frozen"
    switch_interval: str = ""
    granted: dict[str, bool] = field(default_factory=dict)

    def summary(self) -> str:
        return (f"SCHED_FIFO: {self.fifo}; affinity: {self.affinity}; mlockall: {self.mlockall}; "
                f"gc: {self.gc}; switchinterval: {self.switch_interval}")


def apply_realtime(rt: RealtimeSettings) -> RealtimeReport:
    """Raise the calling thread (only it) to the requested real-time settings; report truthfully."""
    rep = RealtimeReport()
    if rt.fifo_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.fifo_priority))
            rep.fifo = f"granted, priority {rt.fifo_priority}"
            rep.granted["fifo"] = True
        except OSError as exc:
            rep.fifo = f"refused ({exc.strerror}); running SCHED_OTHER"
            rep.granted["fifo"] = False
    if rt.cpus:
        try:
            os.sched_setaffinity(0, set(rt.cpus))
            rep.affinity = f"granted, CPUs {sorted(os.sched_getaffinity(0))}"
            rep.granted["affinity"] = True
        except OSError as exc:
            rep.affinity = f"refused ({exc.strerror})"
            rep.granted["affinity"] = False
    if rt.lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(1 | 2) == 0:
            rep.mlockall = "granted"
            rep.granted["mlockall"] = True
        else:
            rep.mlockall = f"refused ({os.strerror(ctypes.get_errno())})"
            rep.granted["mlockall"] = False
    if rt.switch_interval_s:
        sys.setswitchinterval(rt.switch_interval_s)
        rep.switch_interval = f"{sys.getswitchinterval() * 1e6:.0f} us"
        if rt.cycle_switch_interval_s:
            rep.switch_interval += f" asleep, {rt.cycle_switch_interval_s * 1e6:.0f} us in a cycle"
    if rt.freeze_gc:
        gc.collect()
        gc.freeze()
        rep.gc = f"frozen ({gc.get_freeze_count()} objects)"
    return rep


class Recorder(Protocol):
    """The loop's log. It may also have `push_io(io)`: the cycle's TickIO packed into the log
    (runtime.record.pack_io's bytes), used instead of packing it here and `push`ing the record."""

    def push(self, rec: Any) -> bool: ...
    def push_event(self, cycle: int, t_ns: int, level: int, code: int, node: int = 0,
                   value: int = 0) -> bool: ...
    def mark_text(self, text_id: int, cycle: int, t_ns: int) -> bool: ...


class _Pending:
    __slots__ = ("command", "arg", "done", "reply")

    def __init__(self, command: Command, arg: Any) -> None:
        self.command = command
        self.arg = arg
        self.done = threading.Event()
        self.reply: tuple[bool, str] = (False, "not processed")


class Loop:
    """Runs a Tick against a DriveTransport at a fixed period."""

    def __init__(self, tick: Tick, transport: DriveTransport, clock: Clock, period_ns: int,
                 feedback_deadline_ns: int, recorder: Recorder | None = None,
                 rt: RealtimeSettings | None = None, truth: Any = None,
                 max_stall_ns: int | None = None) -> None:
        self.tick = tick
        self.transport = transport
        self.clock = clock
        self.period = int(period_ns)
        self.feedback_deadline = int(feedback_deadline_ns)
        self.recorder = recorder
        self.rt = rt or RealtimeSettings(freeze_gc=False, switch_interval_s=0.0)
        self.rt_report = RealtimeReport()
        self.truth = truth                   # callable -> (X, Xd) of an in-process emulator, or None
        self.max_stall = max_stall_ns if max_stall_ns is not None else int(tick.cfg.safety.max_stall_s * NS)
        self.cycles = 0                      # advanced once per cycle; read by the watchdog thread
        self.overruns = 0
        self.skipped = 0
        self.io = TickIO()
        self.fb = Feedback()
        self.buf = bytearray(RECORD_SIZE)
        self.rec_view = np.frombuffer(self.buf, dtype=RECORD_DTYPE).reshape(())  # shares buf
        self.lateness_hist: deque[int] = deque(maxlen=100_000)
        self.recent_events: deque[tuple[int, int, int, int, int]] = deque(maxlen=200)
        self._lock = threading.Lock()
        self._pending: deque[_Pending] = deque()
        self._stop = threading.Event()
        self.running = False
        self.exit_reason: str = ""
        self.stall_hook: Any = None
        # script(cycle, io) -> (Command, arg) | None, asked on the loop thread each cycle without a
        # submitted command: commands at fixed cycles, so lockstep runs repeat bit for bit
        self.script: Callable[[int, Any], tuple[Command, Any] | None] | None = None
        self._tx_seen = 0
        self._tx_burst = 0.0          # test hook: run once in the loop thread

    # -- other threads ------------------------------------------------------------------------
    def submit(self, command: Command, arg: Any = None, timeout: float = 2.0) -> tuple[bool, str]:
        """Hand a command to the tick (applied at the next cycle) and wait for its verdict."""
        p = _Pending(Command(command), arg)
        with self._lock:
            self._pending.append(p)
        if p.done.wait(timeout):
            return p.reply
        with self._lock:
            try:
                self._pending.remove(p)   # not taken yet: it must never run later
            except ValueError:
                taken = True
            else:
                taken = False
        if not taken:
            return False, (f"timeout: the control loop did not answer within {timeout:g} s; "
                           "the command was cancelled and will not run")
        # The loop took it in the cycle running now: its verdict comes with that cycle's end.
        if p.done.wait(timeout):
            return p.reply
        return False, ("timeout: the control loop took the command but its cycle did not end; "
                       "check 'status' for its outcome")

    def post(self, command: Command, arg: Any = None) -> None:
        """Like submit, without waiting (signal handlers)."""
        with self._lock:
            self._pending.append(_Pending(Command(command), arg))

    def request_stop(self) -> None:
        """Staged safe stop, then run() returns."""
        self.post(Command.SHUTDOWN)

    def abort(self) -> None:
        """End run() at the next cycle without the staged stop (after the stop completed, or tests)."""
        self._stop.set()

    def status(self) -> dict[str, Any]:
        io = self.io
        out = self._status(io)
        if io.traj_phase == JOG_PHASE and io.state in (State.MOVING, State.PAUSED, State.STOPPING):
            out["jog"] = {"velocity": list(io.jog_v), "requested": list(io.jog_target),
                          "deadman_left_s": round(io.jog_left * self.period / NS, 3),
                          "limited": POSE_KINDS[io.jog_limited] if io.jog_limited < len(POSE_KINDS)
                          else str(io.jog_limited)}
        return out

    def _status(self, io: TickIO) -> dict[str, Any]:
        return {
            "state": State(int(io.state)).name, "reason": Reason(int(io.reason)).name,
            "cycle": self.cycles, "overruns": self.overruns, "skipped": self.skipped,
            "x_est": list(io.x_est), "drive_state": [DriveState(int(s)).name for s in io.drive_state],
            "loaded": self.tick.s.loaded is not None, "rt": self.rt_report.summary(),
            "frames": {"foreign_frames": self.fb.foreign_frames, "error_frames": self.fb.error_frames,
                       "emcy_count": self.fb.emcy_count, "tx_errors": self.fb.tx_errors,
                       "late_frames": getattr(self.transport, "late_frames", None),
                       "unattributed_frames": getattr(self.transport, "unattributed_frames", None),
                       "ambiguous_frames": getattr(self.transport, "ambiguous_frames", None)},
        }

    # -- the loop thread ----------------------------------------------------------------------
    def run(self) -> None:
        self.rt_report = apply_realtime(self.rt)
        self.running = True
        try:
            self._run()
        except BaseException:
            # whatever broke, the drives must not keep the last torque: zero it and quick-stop
            try:
                self.transport.send([0.0] * 4, DriveRequest.QUICK_STOP, self.fb)
            except Exception:  # noqa: BLE001 - the drives' own supervision is the backstop
                pass
            raise
        finally:
            if self.rt.cycle_switch_interval_s and self.rt.switch_interval_s:
                sys.setswitchinterval(self.rt.switch_interval_s)   # not left at the cycle's
            self.running = False
            with self._lock:
                while self._pending:
                    p = self._pending.popleft()
                    p.reply = (False, "control loop stopped")
                    p.done.set()

    def _run(self) -> None:
        clock, tick, tr, io, fb = self.clock, self.tick, self.transport, self.io, self.fb
        period = self.period
        rec = self.recorder
        # a recorder that packs the TickIO into its ring itself saves the loop a copy of the record
        push_io = getattr(rec, "push_io", None)
        perf = time.perf_counter_ns
        tick.stage_clock = perf   # stage times of the tick, on the same clock as the phases
        next_t = clock.now_ns() + period
        # A thread waiting for the interpreter lock asks its holder to drop it after the switch
        # interval, read when it starts to wait. Short while the loop sleeps: a thread holding
        # the lock when the loop wakes gives it up soon. Long while the cycle runs: a thread
        # that starts waiting then does not cut into the cycle; it runs once the loop sleeps.
        # Only for a cycle that does not itself release the lock to wait (see RealtimeSettings).
        asleep_si = self.rt.switch_interval_s
        cycle_si = self.rt.cycle_switch_interval_s if asleep_si else 0.0
        set_si = sys.setswitchinterval
        while not self._stop.is_set():
            if cycle_si:
                set_si(asleep_si)
            clock.sleep_until(next_t)
            if cycle_si:
                set_si(cycle_si)
            wake = clock.now_ns()
            late = wake - next_t
            if late >= period:
                skip = late // period
                self.skipped += skip
                next_t += skip * period
                self.recent_events.append((self.cycles + 1, Level.WARNING, EventCode.OVERRUN, 0, int(skip)))
                if rec is not None:
                    rec.push_event(self.cycles + 1, next_t, Level.WARNING, EventCode.OVERRUN, 0, int(skip))
            w0 = perf()
            cyc = self.cycles + 1
            tr.start_cycle(cyc, next_t)
            p1 = perf()
            # the drives get their answer time from the SYNC actually sent, also after a late wake
            tr.collect(max(next_t, clock.now_ns()) + self.feedback_deadline, fb)
            p2 = perf()
            # inputs of the tick, SI values from the transport
            io.cycle = cyc
            io.t_ns = next_t
            io.wall_ns = time.time_ns()
            io.lateness_ns = late
            io.q1M[:] = fb.q
            io.tau_actual[:] = fb.tau_actual
            io.fresh[:] = fb.fresh
            io.drive_state[:] = fb.state
            io.counts[:] = fb.counts
            io.statusword[:] = fb.statusword
            flags = 0
            if any(fb.emcy_fault):
                flags |= Flag.EMCY
            if any(fb.heartbeat_lost):
                flags |= Flag.HEARTBEAT
            if fb.bus_off:
                flags |= Flag.BUS_OFF
            # transmit errors: a burst (more than 3 within about 100 cycles), not a lifetime total
            new_tx = fb.tx_errors - self._tx_seen
            self._tx_seen = fb.tx_errors
            self._tx_burst = self._tx_burst * 0.99 + new_tx
            if self._tx_burst > 3.0:
                flags |= Flag.TX_ERRORS
            if fb.enable_failed:
                flags |= Flag.ENABLE_FAILED
            if late > self.max_stall:
                flags |= Flag.STALL
            io.fault_flags = flags
            pending = None
            io.command = 0
            io.payload = None
            jr = io.jog_request
            if jr[0] or jr[1] or jr[2]:
                jr[0] = jr[1] = jr[2] = 0.0
            if self._pending:
                with self._lock:   # a timed-out submit may have withdrawn it meanwhile
                    pending = self._pending.popleft() if self._pending else None
            elif self.script is not None:
                scripted = self.script(cyc, io)
                if scripted is not None:
                    pending = _Pending(Command(scripted[0]), scripted[1])
            if pending is not None:
                io.command = int(pending.command)
                if pending.command == Command.LOAD:
                    # arg = (trajectory, id of its text in the log or 0)
                    io.payload = pending.arg[0]
                    if rec is not None and pending.arg[1]:
                        rec.mark_text(pending.arg[1], cyc, next_t)
                elif pending.command == Command.START:
                    io.payload = pending.arg   # the checked move to the start, or None
                elif pending.command == Command.JOG:
                    jr[:] = request_vector(pending.arg)   # recorded: a re-run has it
            tick.step(io)
            p3 = perf()
            if pending is not None:
                pending.reply = tick.reply
                pending.done.set()
            tr.send(io.tau_cmd, DriveRequest(io.request), fb)
            p4 = perf()
            io.controlword[:] = fb.controlword
            io.tau_raw[:] = fb.tau_raw
            # int32 fields: a phase stalled for seconds (a debugger, a VM) saturates, never crashes
            io.phase_ns[0] = min(p1 - w0, _I32)
            io.phase_ns[1] = min(p2 - w0, _I32)
            # the tick's own stage clock: estimate apart from control and safety
            p_est = tick.stage_end_ns[_EST_STAGE]
            io.phase_ns[2] = min((p_est if p2 <= p_est <= p3 else p3) - w0, _I32)
            io.phase_ns[3] = min(p3 - w0, _I32)
            io.phase_ns[4] = min(p4 - w0, _I32)
            io.compute_ns = min(p3 - p2, _I32)
            io.overruns = self.overruns
            io.skipped = self.skipped
            if self.truth is not None:
                X, _ = self.truth()
                io.x_true[:] = X
            if rec is not None:
                if push_io is not None:
                    push_io(io)          # packed straight into the ring's slot
                else:
                    pack_io(self.buf, 0, io)
                    rec.push(self.rec_view)
                for ev in tick.events:
                    rec.push_event(cyc, next_t, ev[0], ev[1], ev[2], ev[3])
            if tick.events:
                for ev in tick.events:
                    self.recent_events.append((cyc, ev[0], ev[1], ev[2], ev[3]))
            self.lateness_hist.append(late)
            self.cycles = cyc
            if tick.finished:
                self.exit_reason = Reason(tick.s.reason).name
                break
            if self.stall_hook is not None:
                hook, self.stall_hook = self.stall_hook, None
                hook()
            next_t += period
            if clock.now_ns() > next_t:
                self.overruns += 1   # this cycle's work ran past the next deadline
        # answer anything still waiting so no caller hangs
        with self._lock:
            while self._pending:
                p = self._pending.popleft()
                p.reply = (False, "control loop stopped")
                p.done.set()
