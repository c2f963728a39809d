"""Four emulated CiA 402 drives and the robot's mechanism on one python-can bus, driven by SYNC.

One thread owns one bus object: it sends the boot-up messages, serves SDO, and on every SYNC
- applies the fault script for this SYNC,
- samples the encoders (the mechanism's state at this SYNC) and sends the TPDOs that are due
  (late or held frames later),
- latches the RPDOs received since the previous SYNC (the new torques act until the next SYNC),
- records the true pose at this SYNC,
- advances the mechanism by one communication cycle period 0x1006 (the default period while
  0x1006 = 0) under the torques just latched, and releases `wait_answered(k)`.
Answering before integrating keeps the TPDO latency to the drive logic alone; the physics then
runs while the controller computes.

The mechanism advances per SYNC. With an injected (fake) clock it advances exactly one period per
SYNC (deterministic lockstep); in real time a SYNC that comes late first integrates the time beyond
the period under the torques still applied (up to 50 periods), so a stalled controller's robot
moves on as a real one would. When SYNC stops altogether the mechanism stops with it; the drives'
heartbeat consumer and RPDO event timer still run on the clock and take the torque away.

Time: an injected clock (callable returning ns, default `time.monotonic_ns`) judges the sync
window, the event timer and the heartbeats. How a received frame is stamped (`rx_time`):
- "clock": the clock when the emulator thread takes the frame off the bus (the default with the
  monotonic clock: what a real drive sees).
- "timestamp": the frame's own timestamp (seconds; e.g. a virtual bus with
  `preserve_timestamps=True` whose sender stamps frames in the same clock).
- "lockstep" (the default with an injected clock): the clock, except that the sync window is not
  applied to RPDOs. With a fake clock the emulator cannot tell when a frame was sent (the clock may
  have jumped to the next period before this thread reads the frame), and in lockstep an RPDO that
  arrives before the next SYNC is in time by construction. Use "timestamp" to test the window
  in lockstep.
An injected clock that is real time (e.g. the controller's monotonic clock object) is declared with
`realtime=True`: the thread then sleeps exactly until the next timer and stamps frames with "clock".

How a sent frame is stamped (`tx_stamps`): every frame carries the time the drive sends it, also a
delayed TPDO served later (by the thread's timer or a `pump`), so a receiver can attribute it to
its SYNC the way it would with SocketCAN's kernel timestamps:
- "wall" (the default in real time): wall-clock seconds, python-can's time base (virtual buses
  get `preserve_timestamps`; over SocketCAN the kernel stamps the frame when it really leaves).
- "clock": the injected clock's own base (ns / 1e9), for lockstep with a fake clock; the
  controller's transport must then read the same clock (`CanTransport(frame_clock=...)`).
- "bus" (the default with an injected clock): whatever the bus stamps at send.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

import can

from rtcontrol.core.geometry import RobotParams
from rtcontrol.drivers.emulator import stageclock as sc
from rtcontrol.drivers.emulator.config import EmulatorConfig
from rtcontrol.drivers.emulator.drive import Drive, DrivePhysics
from rtcontrol.drivers.emulator.drive import _Pdo as Pdo
from rtcontrol.drivers.emulator.faults import FaultScript, FaultSpec
from rtcontrol.drivers.emulator.mechanism import Mechanism, MechanismError
from rtcontrol.drivers.emulator.stageclock import StageClock
from rtcontrol.drivers.frames import data_frame

log = logging.getLogger(__name__)

BusFactory = Callable[[], can.BusABC]
Clock = Callable[[], int]

TRUTH_COLUMNS = ("cycle", "t", "x", "y", "psi", "xd", "yd", "psid",
                 "q1", "q2", "q3", "q4", "tau1", "tau2", "tau3", "tau4")


class TruthWriter:
    """Ground truth per SYNC as CSV: cycle, physics time (s), X (m, m, rad), Xd, joint angles q (rad)
    and the joint torques (N m) applied from this SYNC to the next. Flushed every `flush_every`
    lines; readers of a growing file should use complete lines only (`read_truth`)."""

    def __init__(self, path: str | Path, flush_every: int = 50) -> None:
        self.path = Path(path)
        self._f: IO[str] = self.path.open("w", encoding="ascii", buffering=1 << 16)
        self._f.write(",".join(TRUTH_COLUMNS) + "\n")
        self._n = 0
        self._flush_every = flush_every

    def write(self, k: int, t: float, X: Sequence[float], Xd: Sequence[float], q: Sequence[float],
              tau: Sequence[float]) -> None:
        vals = (*X, *Xd, *q, *tau)
        self._f.write(f"{k},{t:.6f}," + ",".join(repr(float(v)) for v in vals) + "\n")
        self._n += 1
        if self._n % self._flush_every == 0:
            self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def read_truth(path: str | Path) -> dict[str, Any]:
    """Columns of a truth file as numpy arrays (incomplete last line ignored)."""
    import numpy as np

    text = Path(path).read_text(encoding="ascii")
    lines = text.split("\n")
    if not lines or lines[0].split(",") != list(TRUTH_COLUMNS):
        raise ValueError(f"{path}: not an emulator truth file")
    rows = [ln.split(",") for ln in lines[1:] if ln and len(ln.split(",")) == len(TRUTH_COLUMNS)]
    if text and not text.endswith("\n") and rows:
        rows.pop()
    data = np.array(rows, dtype=float).reshape(-1, len(TRUTH_COLUMNS))
    out: dict[str, Any] = {name: data[:, i] for i, name in enumerate(TRUTH_COLUMNS)}
    out["cycle"] = out["cycle"].astype(int)
    return out


class Emulator:
    """The drives and the mechanism on one bus; see the module docstring for the cycle."""

    def __init__(self, params: RobotParams, cfg: EmulatorConfig | Mapping[str, Any] | None = None,
                 bus_factory: BusFactory | None = None, *, clock: Clock | None = None,
                 faults: Iterable[FaultSpec] | None = None, truth: str | Path | None = None,
                 mechanism_factory: Callable[..., Any] | None = None,
                 rx_time: str | None = None, poll_s: float | None = None, realtime: bool | None = None,
                 bus_cfg: Any = None, tx_stamps: str | None = None) -> None:
        if cfg is None:
            cfg = EmulatorConfig()
        elif isinstance(cfg, Mapping):
            cfg = EmulatorConfig.from_dict(cfg)
        if bus_cfg is not None and getattr(bus_cfg, "node_ids", None) is not None:
            cfg = replace(cfg, node_ids=tuple(bus_cfg.node_ids))
        self.cfg = cfg
        self.model_params = params
        self.true_params = cfg.deviation.apply(params)
        self._bus_factory = bus_factory or (lambda: can.Bus(interface=cfg.interface, channel=cfg.channel))
        self._clock: Clock = clock or time.monotonic_ns
        self._realtime = clock is None if realtime is None else bool(realtime)
        self._poll_s = poll_s if poll_s is not None else (0.05 if self._realtime else 0.002)
        rx_time = rx_time or ("clock" if self._realtime else "lockstep")
        if rx_time not in ("clock", "timestamp", "lockstep"):
            raise ValueError(f"rx_time must be clock, timestamp or lockstep, got {rx_time!r}")
        self.rx_time = rx_time
        tx_stamps = tx_stamps or ("wall" if self._realtime else "bus")
        if tx_stamps not in ("wall", "clock", "bus"):
            raise ValueError(f"tx_stamps must be wall, clock or bus, got {tx_stamps!r}")
        self.tx_stamps = tx_stamps
        self._stamp_t = 0              # emulator clock (ns) at which the frame being sent leaves
        specs = list(cfg.faults) + list(faults or ())
        self.faults = FaultScript(specs, cfg.node_ids)
        self._truth_path = truth
        self._mechanism_factory = mechanism_factory
        tp = self.true_params
        rated = cfg.rated_torque_for(tp)
        offsets = cfg.offsets_for(params)
        self.drives: list[Drive] = []
        from rtcontrol.drivers.profile import load_profile  # noqa: PLC0415

        self.profile = load_profile(cfg.profile, Path(cfg.source).parent if cfg.source else None)
        vendor_id, product_code = cfg.identity()
        for i, nid in enumerate(cfg.node_ids):
            phys = DrivePhysics(
                node_id=nid,
                increments_per_motor_rev=tp.drive.encoder_lines * tp.drive.encoder_quadrature,
                gear_ratio=tp.drive.gear_ratio, rated_torque_mNm=rated,
                rated_current_mA=cfg.rated_current_mA, power_on_offset=int(offsets[i]),
                noise_counts=cfg.noise_counts, seed=cfg.seed, vendor_id=vendor_id,
                product_code=product_code, revision=cfg.revision, serial=cfg.serial_base + i)
            drive = Drive(phys, self._send, profile=self.profile)
            drive.apply_sync_window = rx_time != "lockstep"
            self.drives.append(drive)
        self.by_node = {d.node_id: d for d in self.drives}
        self.mechanism: Any = None
        self._bus: can.BusABC | None = None
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._booted = threading.Event()
        self._cond = threading.Condition()
        # threads inside wait_answered / wait_received: with none, a frame handled notifies
        # nobody and skips the condition (most frames; a waiter that comes later checks the
        # state it waits for under the condition's lock after counting itself in)
        self._waiters = 0
        self._sync_rx = 0
        self._dead = False
        self.error: BaseException | None = None
        # delayed TPDOs: (due, COB-ID, data, last send time inside the sync window or 0)
        self._pending: list[tuple[int, int, bytes, int]] = []
        # SocketCAN in real time: frames carry the kernel's receive stamp and get it again when
        # they leave, so a SYNC counts from its stamp and a late TPDO past its window is dropped
        self._kernel_stamps = False
        self.window_tx_drops = 0
        self._pending_lock = threading.Lock()   # serve_due runs in the caller's thread
        self._routes: dict[int, list[Callable[[bytes, int], None]]] = {}
        self._rpdo_routes: dict[int, list[tuple[Drive, Pdo]]] = {}
        self._sync_cobs: frozenset[int] = frozenset(d.sync_cob for d in self.drives)
        self._pose: tuple[tuple[float, ...], tuple[float, ...]] = ((0.0,) * 3, (0.0,) * 3)
        self._truth: TruthWriter | None = None
        self._physics_t = 0.0
        self._served_inline = False
        self._last_sync_t: int | None = None
        self._wall_to_clock = 0
        self._acc = 0
        # statistics
        self.frames_rx = 0
        self.frames_tx = 0
        self.frames_suppressed = 0
        self.tx_errors = 0
        self.mechanism_errors = 0
        self.last_mechanism_error = ""
        # cost measurement (benchmarks): set both to [] before start()
        self.sync_cost_ns: list[int] | None = None      # SYNC processing incl. physics, ns
        self.period_cost_ns: list[int] | None = None    # every frame handled in one period, ns
        self.physics_cost_ns: list[int] | None = None   # mechanism.step alone, ns
        # time per stage of each period (drivers/emulator/stageclock.py), one handling thread
        self.stage_cost_ns: StageClock | None = None

    @classmethod
    def from_config(cls, robot_params: RobotParams, emulator_cfg: EmulatorConfig | Mapping[str, Any] | None,
                    bus_factory: BusFactory | None = None, **kwargs: Any) -> Emulator:
        return cls(robot_params, emulator_cfg, bus_factory, **kwargs)

    # -- life cycle ----------------------------------------------------------------------------------
    def start(self, X0: Sequence[float] | None = None, Xd0: Sequence[float] = (0.0, 0.0, 0.0),
              timeout: float = 10.0) -> None:
        """Build the mechanism at X0 (default: emulator.toml start_pose, else robot.toml home), open
        the bus, power on the drives (boot-up messages) and start the thread. Returns once the
        boot-up messages are on the bus."""
        if self._worker is not None:
            raise RuntimeError("emulator already started")
        if X0 is None:
            X0 = self.cfg.start_pose if self.cfg.start_pose is not None else self.model_params.home
        if self._mechanism_factory is not None:
            self.mechanism = self._mechanism_factory(self.true_params, X0, Xd0)
        else:
            self.mechanism = Mechanism(self.true_params, X0, Xd0, substeps=self.cfg.substeps,
                                       friction=self.cfg.friction)
        if self._truth_path is not None:
            self._truth = TruthWriter(self._truth_path)
        self._bus = self._bus_factory()
        self._kernel_stamps = self._realtime and _kernel_stamped(self._bus)
        if self.tx_stamps != "bus" and hasattr(self._bus, "preserve_timestamps"):
            self._bus.preserve_timestamps = True   # python-can virtual bus: keep the drive's stamp
        self._wall_to_clock = self._now() - time.time_ns()
        self._set_pose()
        self._worker = threading.Thread(target=self._run, name="drive-emulator", daemon=True)
        self._worker.start()
        if not self._booted.wait(timeout):
            self.stop()
            raise RuntimeError("emulator thread did not boot the drives in time")
        if self.error is not None:
            err = self.error
            self.stop()
            raise RuntimeError(f"emulator failed at start: {err}") from err

    def stop(self) -> None:
        """Stop the thread, shut the bus down and close the truth record."""
        self._stop.set()
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join(timeout=5.0)
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except Exception:  # noqa: BLE001 - shutting down anyway
                log.debug("bus shutdown failed", exc_info=True)
            self._bus = None
        if self._truth is not None:
            self._truth.close()
        with self._cond:
            self._dead = True
            self._cond.notify_all()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._worker is not None and self._worker.is_alive()

    def add_faults(self, specs: Iterable[FaultSpec]) -> None:
        """Schedule more faults while running (cycles are SYNCs since start, as in the script):
        tests place a fault relative to a moment they reach, e.g. from the loop's own thread."""
        self.faults.extend(specs, self.cfg.node_ids)

    # -- barrier and ground truth ------------------------------------------------------------------
    @property
    def sdo_writes(self) -> int:
        """SDO download requests the drives have served since start."""
        return sum(d.sdo_writes for d in self.drives)

    @property
    def sync_count(self) -> int:
        """SYNC frames fully processed since start."""
        return self._sync_rx

    def wait_answered(self, k: int, timeout: float) -> bool:
        """True once the k-th SYNC since start (1-based) has been fully processed: its TPDOs and
        EMCY sent (or dropped/held by the fault script), its RPDO latch done."""
        with self._cond:
            self._waiters += 1
            try:
                self._cond.wait_for(lambda: self._sync_rx >= k or self._dead, timeout)
            finally:
                self._waiters -= 1
            return self._sync_rx >= k

    def wait_received(self, n: int, timeout: float) -> bool:
        """True once the emulator has taken n frames off the bus and handled them (tests)."""
        with self._cond:
            self._waiters += 1
            try:
                self._cond.wait_for(lambda: self.frames_rx >= n or self._dead, timeout)
            finally:
                self._waiters -= 1
            return self.frames_rx >= n

    def true_pose(self) -> tuple[Any, Any]:
        """(X (3,), Xd (3,)) of the mechanism at the last processed SYNC (m, m, rad; m/s, rad/s)."""
        import numpy as np

        X, Xd = self._pose
        return np.array(X), np.array(Xd)

    def _set_pose(self) -> None:
        m = self.mechanism
        if isinstance(m, Mechanism):
            X, Xd = m.pose_state()      # a direct call when compiled
        else:
            pose_state = getattr(m, "pose_state", None)
            if pose_state is not None:
                X, Xd = pose_state()
            else:
                X, Xd = tuple(_floats(m.X)), tuple(_floats(m.Xd))
        self._pose = (X, Xd)

    # -- the thread ------------------------------------------------------------------------------------
    def _now(self) -> int:
        return self._clock()

    def _run(self, boot: bool = True) -> None:
        bus = self._bus
        assert bus is not None
        try:
            if boot:
                t = self._now()
                q = [float(v) for v in self.mechanism.q]
                qd = [float(v) for v in self.mechanism.qd]
                for i, d in enumerate(self.drives):
                    d.boot(t)
                    d.sample(q[i], qd[i])
            self._booted.set()
            self._acc = 0
            while not self._stop.is_set():
                self._handle(bus.recv(self._timeout()))
        except Exception as exc:  # noqa: BLE001 - reported through .error and the barrier
            log.exception("drive emulator stopped by an error")
            self.error = exc
        finally:
            self._booted.set()
            with self._cond:
                self._dead = True
                self._cond.notify_all()

    def _handle(self, msg: can.Message | None) -> None:
        perf = time.perf_counter_ns
        c0 = perf() if self.period_cost_ns is not None else 0
        stages = self.stage_cost_ns
        if stages is not None:
            stages.start()
        t = self._now()
        self._poll(t)
        if stages is not None:
            stages.mark(sc.TIMERS)
        if msg is not None:
            self.frames_rx += 1
            if self.rx_time == "timestamp":
                t = int(round(msg.timestamp * 1e9))
            elif self._kernel_stamps and msg.timestamp > 0.0:
                # when the frame reached the bus, not when this (maybe starved) thread read it
                ts = int(msg.timestamp * 1e9) + self._wall_to_clock
                if 0 <= t - ts < 1_000_000_000:
                    t = ts
            self._stamp_t = t
            k = self._sync_rx
            self._dispatch(msg, t)
            if stages is not None:
                stages.mark(sc.OTHER_FRAMES)
            self._notify_rx()
            if stages is not None:
                stages.mark(sc.NOTIFY)
            if self.period_cost_ns is not None:
                self._acc += perf() - c0
                if self._sync_rx != k:      # a SYNC closed the period
                    self.period_cost_ns.append(self._acc)
                    self._acc = 0

    # -- inline service (no thread of its own) ---------------------------------------------------
    def go_inline(self) -> None:
        """Stop the emulator's own thread: from now on `pump` serves the bus from the caller's
        thread. In one Python process two busy threads share one interpreter lock and hand it back
        and forth on every frame; served from the control loop's thread, the emulated drives answer
        a SYNC in their compute time instead (used by the in-process demo in real time)."""
        if self._worker is None:
            raise RuntimeError("emulator not started")
        self._stop.set()
        self._worker.join(timeout=5.0)
        self._worker = None
        if self.error is not None:
            raise RuntimeError(f"emulator failed: {self.error}") from self.error
        self._stop.clear()
        with self._cond:
            self._dead = False
        # frames are handled when pumped, but as of when they were sent: python-can stamps them
        # with the wall clock at send; this maps that onto the emulator's clock
        self._wall_to_clock = self._now() - time.time_ns()
        self._served_inline = True

    def go_threaded(self) -> None:
        """Back to the emulator's own thread after `go_inline` (e.g. to answer the master's
        shut-down SDO once the control loop has stopped pumping)."""
        if not self._served_inline or self._bus is None:
            return
        self.pump()
        self._served_inline = False
        self._worker = threading.Thread(target=self._run, args=(False,), name="drive-emulator",
                                        daemon=True)
        self._worker.start()

    def pump(self, k: int | None = None, timeout: float = 1.0) -> bool:
        """Handle the frames queued on the emulator's bus and its timers, in the caller's thread;
        with k, go on receiving until the k-th SYNC is answered. False when it was not (timeout)."""
        bus = self._bus
        if bus is None or not self._served_inline:
            return False
        recv = bus.recv
        handle = self._handle_sent
        msg = recv(0.0)
        while msg is not None:
            handle(msg)
            msg = recv(0.0)
        if k is None or self._sync_rx >= k:
            self._poll(self._now())
            return k is None or self._sync_rx >= k
        end = time.monotonic() + timeout
        while self._sync_rx < k:
            left = end - time.monotonic()
            if left <= 0.0:
                return False
            msg = recv(left)
            if msg is not None:
                handle(msg)
        self._poll(self._now())
        return True

    def _handle_sent(self, msg: can.Message) -> None:
        """Handle a frame (inline service) at the instant it was sent: the drives' timers run up
        to it first, as a drive on the bus would have seen them."""
        self._handle_at(msg, int(msg.timestamp * 1e9) + self._wall_to_clock)

    def _handle_at(self, msg: can.Message, t: int) -> None:
        """Handle a frame as received at emulator time t, in the caller's thread (benchmarks of
        the emulator's own work: `go_inline` first)."""
        stages = self.stage_cost_ns
        if stages is not None:
            stages.start()
        self._poll(t)
        if stages is not None:
            stages.mark(sc.TIMERS)
        self._stamp_t = t
        self.frames_rx += 1
        self._dispatch(msg, t)
        if stages is not None:
            stages.mark(sc.OTHER_FRAMES)
        self._notify_rx()
        if stages is not None:
            stages.mark(sc.NOTIFY)

    def _timeout(self) -> float:
        if not self._realtime:
            return self._poll_s
        due = [t for t in (d.next_timer_ns() for d in self.drives) if t is not None]
        due.extend(p[0] for p in self._pending)
        if not due:
            return self._poll_s
        return min(self._poll_s, max(0.0, (min(due) - self._now()) * 1e-9))

    def _poll(self, t: int) -> None:
        if self._pending:
            self._send_due(t, sending_now=True)
        self._stamp_t = t
        for d in self.drives:
            d.poll(t)

    def _send_due(self, t: int, sending_now: bool = False) -> None:
        with self._pending_lock:
            ready = [p for p in self._pending if p[0] <= t]
            if ready:
                self._pending = [p for p in self._pending if p[0] > t]
                for due, cob, data, last in sorted(ready, key=lambda p: p[0]):
                    if sending_now and self._kernel_stamps and last and t > last:
                        # this thread was held up past the SYNC's window: a drive does not send
                        # a synchronous PDO after its window (the kernel would stamp it late)
                        self.window_tx_drops += 1
                        continue
                    self._send_at(cob, data, due)   # sent when the drive sends it, not when served

    def serve_due(self, t_ns: int) -> None:
        """Lockstep: send the delayed frames due by t_ns (emulator clock) now, stamped with their
        own time. With a fake clock frozen at the SYNC, an answer the drive sends before the
        controller's feedback deadline would otherwise only leave after the next SYNC."""
        if self._pending:
            self._send_due(t_ns)

    def _send(self, cob: int, data: bytes) -> None:
        """The drives' transmit callback: a frame the drive sends now, i.e. at the time of the
        frame or timer being handled (only the handling thread writes `_stamp_t`)."""
        self._send_at(cob, data, self._stamp_t)

    def _send_at(self, cob: int, data: bytes, stamp_ns: int) -> None:
        """Put a frame on the bus as sent by the drive at `stamp_ns` (emulator clock). The stamp
        is an argument, not shared state: `serve_due` sends from the loop's thread while the
        emulator's thread answers a SYNC."""
        if self.faults.silent:
            self.frames_suppressed += 1
            return
        bus = self._bus
        if bus is None:
            return
        mode = self.tx_stamps
        if mode == "wall":
            stamp = (stamp_ns - self._wall_to_clock) * 1e-9
        elif mode == "clock":
            stamp = stamp_ns * 1e-9
        else:
            stamp = 0.0
        stages = self.stage_cost_ns
        frame = data_frame(cob, data, stamp)
        if stages is not None:
            stages.mark(sc.FRAME)
        try:
            bus.send(frame)
            self.frames_tx += 1
        except can.CanError:
            self.tx_errors += 1
        if stages is not None:
            stages.mark(sc.BUS_SEND)

    def _rebuild_routes(self) -> None:
        routes: dict[int, list[Callable[[bytes, int], None]]] = {}
        rpdos: dict[int, list[tuple[Drive, Pdo]]] = {}
        for d in self.drives:
            for cob, handler in d.routes().items():
                routes.setdefault(cob, []).append(handler)
            # the same RPDO routes as (drive, PDO), called directly: one per COB-ID and drive,
            # the last valid one, as in d.routes()
            own = {p.cob: p for p in d.rpdos if p.valid}
            for cob, p in own.items():
                rpdos.setdefault(cob, []).append((d, p))
        self._routes = routes
        self._rpdo_routes = rpdos
        self._sync_cobs = frozenset(d.sync_cob for d in self.drives)

    def _dispatch(self, msg: can.Message, t: int) -> None:
        if msg.is_remote_frame and not msg.is_extended_id and 0x701 <= msg.arbitration_id <= 0x77F:
            guarded = self.by_node.get(msg.arbitration_id - 0x700)
            if guarded is not None:
                guarded.on_guard(t)          # node guarding request
            return
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        cob = msg.arbitration_id
        data = bytes(msg.data)
        if cob == 0x000:
            if len(data) >= 2:
                for d in self.drives:
                    if data[1] in (0, d.node_id):
                        d.on_nmt(data[0], t)
            return
        drives = self.drives
        for d in drives:
            if d.routes_changed:
                self._rebuild_routes()
                break
        if cob in self._sync_cobs:
            self._on_sync(cob, data, t)
            return
        if 0x701 <= cob <= 0x77F:
            for d in drives:
                d.on_heartbeat(cob - 0x700, t)
            return
        targets = self._rpdo_routes.get(cob)
        if targets is not None:
            for d, p in targets:
                d.on_rpdo(p, data, t)
            return
        handlers = self._routes.get(cob)
        if handlers:
            for h in handlers:
                h(data, t)

    def _notify_rx(self) -> None:
        if self._waiters:
            with self._cond:
                self._cond.notify_all()

    def _period_s(self) -> float:
        for d in self.drives:
            if d.period_us:
                return d.period_us * 1e-6
        return self.cfg.default_period_us * 1e-6

    def _step_mechanism(self, tau: list[float], dt: float) -> None:
        mech = self.mechanism
        try:
            if isinstance(mech, Mechanism):
                mech.step(tau, dt)      # a direct call when compiled (the attribute is Any)
            else:
                mech.step(tau, dt)
        except MechanismError as exc:   # a hard stop: the platform stays where it is
            self.mechanism_errors += 1
            self.last_mechanism_error = str(exc)
            mech.set_state(mech.X, (0.0, 0.0, 0.0))
        self._physics_t += dt

    def _on_sync(self, cob: int, data: bytes, t: int) -> None:
        perf = time.perf_counter_ns
        t0 = perf() if self.sync_cost_ns is not None else 0
        stages = self.stage_cost_ns
        k = self._sync_rx + 1
        drives = self.drives
        accepted = [d.sync_cob == cob and d.sync_accept(data, t) for d in drives]
        mech = self.mechanism
        period_ns = round(self._period_s() * 1e9)
        if self._realtime and self._last_sync_t is not None:
            # In real time the mechanism does not wait for a late SYNC: integrate the time beyond
            # the period (already integrated after the previous SYNC) under the same torques.
            extra = t - self._last_sync_t - period_ns
            if extra > period_ns // 2:
                self._step_mechanism([d.tau_joint for d in drives], min(extra, 50 * period_ns) * 1e-9)
        self._last_sync_t = t
        if self.faults.specs:
            self.faults.apply(k, self.by_node, t)
        if stages is not None:
            stages.mark(sc.SYNC_ACCEPT)
        # Answer first: the state at this SYNC was integrated at the end of the previous one, so
        # the TPDOs leave at once and the physics runs while the controller computes.
        if isinstance(mech, Mechanism):
            q, qd = mech.joint_state()
        else:
            joint_state = getattr(mech, "joint_state", None)
            if joint_state is not None:
                q, qd = joint_state()
            else:
                q, qd = _floats(mech.q), _floats(mech.qd)
        send_at = self._send_at
        kernel = self._kernel_stamps
        for i, d in enumerate(drives):
            d.sample(q[i], qd[i])
            if stages is not None:
                stages.mark(sc.SAMPLE)
            if accepted[i]:
                w = d.window_us * 1000
                # a delayed answer's last moment to reach the kernel inside the window (a margin
                # for the system call, so its stamp is inside too). An answer due at once is sent
                # however late this thread got the SYNC: at 1 ms in a software-emulated guest it
                # is always late, and the controller's attribution judges it by its stamp.
                last = t + w - w // 20 if w and kernel else 0
                out = d.sync_transmit(k, t)
                if stages is not None:
                    stages.mark(sc.TPDO_ENCODE)
                for due, out_cob, payload in out:
                    if due <= t:
                        send_at(out_cob, payload, t)
                    else:
                        with self._pending_lock:
                            self._pending.append((due, out_cob, payload, last))
        for i, d in enumerate(drives):
            if accepted[i]:
                d.sync_latch()
        if stages is not None:
            stages.mark(sc.RPDO_LATCH)
        self._set_pose()
        tau = [d.tau_joint for d in drives]
        if self._truth is not None:
            X, Xd = self._pose
            self._truth.write(k, self._physics_t, X, Xd, q, tau)
        if stages is not None:
            stages.mark(sc.POSE)
        # Then the mechanism to the next SYNC under the torques just latched.
        p0 = perf() if self.physics_cost_ns is not None else 0
        self._step_mechanism(tau, period_ns * 1e-9)
        if self.physics_cost_ns is not None:
            self.physics_cost_ns.append(perf() - p0)
        if self.sync_cost_ns is not None:
            self.sync_cost_ns.append(perf() - t0)
        self._sync_rx = k
        if stages is not None:
            stages.mark(sc.PHYSICS)
        self._notify_rx()
        if stages is not None:
            stages.mark(sc.NOTIFY)
            stages.close_period()


def _floats(v: Any) -> list[float]:
    """A numpy vector or a sequence as a list of Python floats."""
    tolist = getattr(v, "tolist", None)
    return [float(e) for e in (tolist() if tolist is not None else v)]


def make_virtual_bus_factory(channel: str, **kwargs: Any) -> BusFactory:
    """A factory of python-can virtual buses on one channel (in-process tests and the demo)."""
    return lambda: can.Bus(interface="virtual", channel=channel, **kwargs)


def _kernel_stamped(bus: Any) -> bool:
    """A SocketCAN bus: the kernel stamps every frame when it is received and when it is sent."""
    try:
        from can.interfaces.socketcan import SocketcanBus  # noqa: PLC0415
    except ImportError:
        return False
    return isinstance(bus, SocketcanBus)
