"""The loop's DriveTransport on a python-can bus: SYNC, heartbeat, TPDO/RPDO, supervision.

Everything here runs in the loop thread every period. Hot-path rules: no logging, preallocated
Message objects for SYNC, heartbeat and RPDO1 (python-can copies or packs them on send),
precomputed structs, frames dispatched by one dict lookup. Time is the loop's clock (`t_ns` of
`start_cycle`), so supervision is deterministic under a fake clock in lockstep tests.

Frames: a TPDO1 counts as fresh only if it answers this cycle's SYNC. Frames still queued from
before are drained before the SYNC is sent and counted as late; before the first SYNC that is the
whole start-up backlog, however long start-up took. A frame read after the SYNC may
still be older (a late answer to the previous SYNC, served by the bus after this one), so where the
interface stamps frames in the host's clock (SocketCAN: the kernel's receive time; the virtual
bus: the sender's) the stamp decides: a TPDO1 stamped before this SYNC was sent is late, one
stamped a second or more after it (another time base, a clock step) cannot be attributed; neither
is fresh (`late_frames`, `unattributed_frames`). Frames that arrive after the feedback deadline
are drained before the next SYNC and are late by order. Interfaces with stamps in another time
base (hardware clocks) fall back to the order of reception (`frame_clock=None`).

Per drive the transport also keeps the last SYNC it attributed an answer to (`answered`): a drive
in synchronous mode (TPDO1 transmission type 1) sends one TPDO1 per SYNC, in order, and none
later than its sync window 0x1007 after that SYNC. A frame answers the earliest SYNC after the
drive's last answer whose window is still open at the frame's stamp. So after a SYNC interval
shorter than the window, a drive that had not answered the previous SYNC may still send that
answer after the new SYNC: its next frame, if stamped inside the previous SYNC's window, is taken
as that answer, not fresh (`ambiguous_frames`), and the frame after it is fresh. A second TPDO1 of
a drive for one SYNC (a drive breaking its window) withdraws the drive's fresh sample of the
cycle, also counted there. Without host stamps the frame's stamp is bounded below by the SYNC it
was read after, which gives the same rule by order. Drives without a window (0x1007 absent) are
taken to answer within one period.

Anything that is not one of the configured nodes' EMCY / TPDO1 / TPDO2 / heartbeat / SDO
response (other IDs, extended IDs, remote frames, wrong lengths) is ignored and counted in
`foreign_frames`. With the CAN filters installed (bus.toml hardware_filters), SocketCAN drops other
IDs in the kernel and still delivers error frames; python-can's software filtering (virtual bus)
would drop error frames too, which only matters for tests that inject them.

Time bases: drive heartbeat timeout, controller heartbeat production and enable-step timeouts use
the loop clock `t_ns`; a frame counts at the cycle in which it is read. The recovery after a
communication fault (FAULT_RESET) is the one place where SDO frames are sent from the loop: one
expedited download per node per response, no waiting, replaying the start-up's communication
writes after NMT reset-communication (canopen's client blocks and needs the Notifier thread).
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can

from rtcontrol.drivers import cia402 as c
from rtcontrol.drivers.bus import drive_filters
from rtcontrol.drivers.config import BusConfig
from rtcontrol.drivers.emcy import COMM_TABLE, POLICY_TABLE, Policy, error_frame_stops
from rtcontrol.drivers.frames import FrameMessage, frame
from rtcontrol.runtime.io import DriveRequest, DriveState, Feedback

_KIND_EMCY = 0
_KIND_TPDO1 = 1
_KIND_TPDO2 = 2
_KIND_HEARTBEAT = 3
_KIND_SDO = 4

# Recovery of a node after a communication fault (NMT reset-communication, then re-configuration).
_REC_IDLE = 0
_REC_WAIT_BOOT = 1
_REC_SDO = 2
_REC_WAIT_OPERATIONAL = 3
_REC_FAILED = 4

_OPERATION_ENABLED = int(DriveState.OPERATION_ENABLED)
_SWITCHED_ON = int(DriveState.SWITCHED_ON)
_FAULT = int(DriveState.FAULT)
_ENABLE = int(DriveRequest.ENABLE)
_FAULT_RESET = int(DriveRequest.FAULT_RESET)

EMCY_HISTORY = 64
_TPDO2_SHORT = struct.Struct("<ib")   # 0x606C velocity actual, 0x6061 mode display
# Interfaces whose frame timestamps are host wall-clock seconds (time.time): SocketCAN's kernel
# receive stamps, the virtual bus's send stamps.
HOST_STAMPED_INTERFACES = frozenset({"socketcan", "virtual"})
STAMP_TOLERANCE_S = 1e-6
UNATTRIBUTED_AFTER_S = 1.0
# SYNC send stamps kept for attribution (a power of two): a frame is judged against the windows of
# at most this many SYNCs back (a drive further behind answers the newest whose window is open).
SYNC_HISTORY = 8
# Before the first SYNC the whole start-up backlog is read (heartbeats queued since the master
# stopped reading: their number grows with the start-up's duration, i.e. with machine load).
STARTUP_BACKLOG_LIMIT = 1_000_000


@dataclass(frozen=True)
class NodeSetup:
    """What start-up established for one drive."""

    node_id: int
    scaling: c.DriveScaling
    rpdo_timer: bool = False
    # Communication-area writes of start-up, in order: replayed after NMT reset-communication.
    comm_writes: tuple[tuple[int, int, bytes], ...] = ()
    guard_time_ms: int = 0          # node guarding: a remote frame to 0x700 + id this often
    tpdo2_error_code: bool = True   # False: TPDO2 is 0x606C + 0x6061 (0x603F not mappable)
    # 0x1007 as configured on the drive, us; -1: bus.toml's sync_window_us; 0: the drive has none
    sync_window_us: int = -1


def _msg(cob: int, size: int) -> can.Message:
    return frame(cob, size)


def _window_us(setup: NodeSetup, cfg: BusConfig) -> int:
    """The span after a SYNC in which drive `setup` may still answer it: its sync window, or one
    period where it has none."""
    w = cfg.sync_window_us if setup.sync_window_us < 0 else setup.sync_window_us
    return w if 0 < w <= cfg.period_us else cfg.period_us


class CanTransport:
    """`rtcontrol.runtime.io.DriveTransport` for four CiA 402 drives in CST.

    barrier: lockstep for tests (design.md section 9). When given, `collect` calls `barrier(k)`
    (k = SYNCs sent by this transport, 1-based), which returns once the emulator has answered SYNC k,
    then drains the bus without waiting (or up to `lockstep_grace_ms` for a slow bus); the deadline
    is not used. Without it, `collect` receives until all four TPDO1 are in or the deadline passes.
    """

    def __init__(self, bus: can.BusABC, cfg: BusConfig, setups: Sequence[NodeSetup],
                 barrier: Callable[[int], None] | None = None,
                 frame_clock: Callable[[], float] | None | str = "auto") -> None:
        if len(setups) != 4:
            raise ValueError(f"expected four drives, got {len(setups)}")
        self.bus = bus
        self.cfg = cfg
        self.setups = tuple(setups)
        self.barrier = barrier
        self.node_ids = tuple(s.node_id for s in setups)
        self.scaling = tuple(s.scaling for s in setups)
        self._rad_per_unit = [s.rad_per_unit for s in self.scaling]
        self._nm_per_permille = [s.nm_per_permille for s in self.scaling]
        self._recv = bus.recv
        self._send = bus.send
        self._monotonic_ns = time.monotonic_ns
        # "now" in the time base of the frames' timestamps (s), None = attribute by order only
        if frame_clock == "auto":
            frame_clock = time.time if cfg.interface in HOST_STAMPED_INTERFACES else None
        self._frame_clock: Callable[[], float] | None = frame_clock  # type: ignore[assignment]
        self._sync_stamp = 0.0
        # a stamp this far after its SYNC is another time base (or a clock step), not an answer
        self._stamp_span = UNATTRIBUTED_AFTER_S
        # attribution: SYNC k's stamp at [k & mask] (frame clock, or the host's monotonic clock
        # without one); per drive the SYNC its last frame answered and its window (s)
        self._sync_times = [0.0] * SYNC_HISTORY
        self._sync_mask = SYNC_HISTORY - 1
        self.answered = [0] * 4
        self._window_s = [_window_us(s, cfg) * 1e-6 for s in setups]

        # CiA 301: a SYNC carries a counter byte only when 0x1019 > 0 on the drives
        self._sync_msg = _msg(c.COB_SYNC, 1 if cfg.sync_counter_overflow else 0)
        self._zero_units = [s.scaling.zero_units for s in setups]
        self._tpdo2_short = [not s.tpdo2_error_code for s in setups]
        guarded = [s for s in setups if s.guard_time_ms]
        self._guard_msgs = [FrameMessage(arbitration_id=c.COB_HEARTBEAT + s.node_id, is_remote_frame=True,
                                        is_extended_id=False, dlc=1) for s in guarded]
        self._guard_period_ns = min((s.guard_time_ms for s in guarded), default=0) * 1_000_000
        self._last_guard = 0
        self._hb_msg = _msg(c.COB_HEARTBEAT + cfg.controller_id, 1)
        self._hb_msg.data[0] = c.HB_OPERATIONAL
        self._rpdo_msgs = [_msg(c.COB_RPDO1 + n, 4) for n in self.node_ids]
        self._nmt_msg = _msg(c.COB_NMT, 2)
        self._sdo_msgs = [_msg(c.COB_SDO_RX + n, 8) for n in self.node_ids]
        self._rpdo_pack = c.RPDO1.pack_into
        self._tpdo1_unpack = c.TPDO1.unpack_from
        self._tpdo2_unpack = c.TPDO2.unpack_from
        self._drive_state = c.drive_state
        self._int32_delta = c.int32_delta

        dispatch: dict[int, tuple[int, int]] = {}
        for i, n in enumerate(self.node_ids):
            dispatch[c.COB_EMCY + n] = (_KIND_EMCY, i)
            dispatch[c.COB_TPDO1 + n] = (_KIND_TPDO1, i)
            dispatch[c.COB_TPDO2 + n] = (_KIND_TPDO2, i)
            dispatch[c.COB_HEARTBEAT + n] = (_KIND_HEARTBEAT, i)
            dispatch[c.COB_SDO_TX + n] = (_KIND_SDO, i)
        self._dispatch = dispatch

        self.filters_installed = False
        if cfg.hardware_filters:
            bus.set_filters(drive_filters(self.node_ids, with_sdo=True))  # type: ignore[arg-type]
            self.filters_installed = True

        # time bases (loop clock, ns)
        self._period_ns = cfg.period_ns
        self._hb_period_ns = cfg.controller_heartbeat_ms * 1_000_000
        self._hb_timeout_ns = cfg.drive_heartbeat_timeout_ms * 1_000_000
        self._step_timeout_ns = cfg.enable_step_timeout_ms * 1_000_000
        self._reset_hold_cycles = max(2, -(-self._step_timeout_ns // self._period_ns))
        self._grace_s = cfg.lockstep_grace_ms / 1000.0
        self._boot_timeout_ns = int(cfg.boot_timeout_s * 1e9)
        self._sdo_timeout_ns = int(cfg.sdo_timeout_s * 1e9)

        # cyclic state
        self.syncs_sent = 0               # k of the barrier
        self.sync_counter = 0
        self._t_ns = 0
        self._started = False
        self._closed = False
        self._last_hb_sent = 0
        self._in_cycle = False
        self._n_fresh = 0
        # per drive, as last received
        self.statusword = [0] * 4
        self.state = [int(DriveState.UNKNOWN)] * 4
        self.raw_position = [0] * 4
        self.position_units = [0] * 4     # unwrapped 0x6064
        self._have_position = [False] * 4
        self.torque_permille = [0] * 4
        self.fresh = [False] * 4
        self.velocity = [0.0] * 4         # rad/s from TPDO2 (every tpdo2_every SYNCs)
        self.error_code = [0] * 4         # 0x603F from TPDO2
        self.mode_display = [0] * 4       # 0x6061 from TPDO2
        self.nmt_state = [-1] * 4         # from the drive's heartbeat
        self._last_hb = [0] * 4
        # supervision
        self.emcy_fault = [0] * 4
        self.emcy_warning = [0] * 4       # last warning-class code
        self.emcy_count = 0
        self.emcy_warnings = 0
        self.emcy_history: list[tuple[int, int, int, int]] = []   # (sync k, node, code, register)
        self.comm_fault = [False] * 4
        self.heartbeat_lost = [False] * 4
        self.bus_off = False
        self.error_frames = 0
        self.error_classes = [0] * 10     # per CAN_ERR_* bit 0..9
        self.foreign_frames = 0
        self.late_frames = 0              # TPDO1 of an earlier SYNC
        self.unattributed_frames = 0      # TPDO1 stamped too far after this SYNC (clock base, jump)
        self.ambiguous_frames = 0         # TPDO1 that may answer an earlier SYNC (see above)
        self.tx_errors = 0
        self.last_tx_error = ""
        # controlword sequencing
        self.controlword = [0] * 4
        self.tau_raw = [0] * 4
        self._prev_request = -1
        self._step_word = [-1] * 4
        self._step_t0 = [0] * 4
        self._reset_held = [0] * 4
        self.enable_failed = False
        self.enable_timeout_node = 0
        # comm-fault recovery
        self.recovery = [_REC_IDLE] * 4
        self.recovery_error = [""] * 4
        self._rec_t0 = [0] * 4
        self._rec_step = [0] * 4

    # --- DriveTransport ---------------------------------------------------------------------
    def start_cycle(self, cycle: int, t_ns: int) -> None:
        if self._closed:
            return
        if not self._started:
            self._started = True
            self._last_hb = [t_ns] * 4    # drive heartbeat supervision starts with the loop
            self._last_hb_sent = t_ns - self._hb_period_ns
            self._last_guard = t_ns - self._guard_period_ns
            self._t_ns = t_ns
            self._in_cycle = False
            # left behind the first SYNC, the backlog would hide its TPDOs past the drains' limits
            self._drain(STARTUP_BACKLOG_LIMIT)
        self._t_ns = t_ns
        # Whatever is queued now was sent before this SYNC: supervision data, or late TPDOs.
        self._in_cycle = False
        self._drain(64)
        fresh = self.fresh
        fresh[0] = fresh[1] = fresh[2] = fresh[3] = False
        self._n_fresh = 0
        self._in_cycle = True
        if self.cfg.sync_counter_overflow:
            counter = c.next_sync_counter(self.sync_counter, self.cfg.sync_counter_overflow)
            self.sync_counter = counter
            self._sync_msg.data[0] = counter
        if self._frame_clock is not None:
            # before the send: an answer is stamped after it (vcan: in the send itself)
            self._sync_stamp = self._frame_clock() - STAMP_TOLERANCE_S
        else:
            # by order: a frame read after this SYNC was sent is stamped after it
            self._sync_stamp = self._monotonic_ns() * 1e-9
        self._tx(self._sync_msg)
        self.syncs_sent += 1
        self._sync_times[self.syncs_sent & self._sync_mask] = self._sync_stamp
        if t_ns - self._last_hb_sent >= self._hb_period_ns:
            self._last_hb_sent = t_ns
            self._tx(self._hb_msg)
        if self._guard_msgs and t_ns - self._last_guard >= self._guard_period_ns:
            self._last_guard = t_ns
            for m in self._guard_msgs:
                self._tx(m)

    def collect(self, deadline_ns: int, fb: Feedback) -> None:
        if self._closed:
            return
        recv = self._recv
        handle = self._handle
        if self.barrier is not None:
            self.barrier(self.syncs_sent)
            if self._grace_s > 0.0:
                end = self._monotonic_ns() + int(self._grace_s * 1e9)
                while self._n_fresh < 4:
                    left = end - self._monotonic_ns()
                    if left <= 0:
                        break
                    msg = recv(left * 1e-9)
                    if msg is None:
                        break
                    handle(msg)
        else:
            now = self._monotonic_ns
            while self._n_fresh < 4:
                left = deadline_ns - now()
                if left <= 0:
                    break
                msg = recv(left * 1e-9)
                if msg is None:
                    break
                handle(msg)
        # everything queued, also a backlog from start-up (frames of this SYNC may sit behind it)
        self._drain(1024)
        self._supervise()
        self._fill(fb)

    def send(self, tau: list[float], request: DriveRequest, fb: Feedback) -> None:
        if self._closed:
            return
        req = int(request)
        t = self._t_ns
        state = self.state
        if req != self._prev_request:
            # A new request starts a new sequence: step timers restart, the enable verdict clears.
            for i in range(4):
                self._step_word[i] = -1
                self._reset_held[i] = 0
            if req == _ENABLE:
                self.enable_failed = False
                self.enable_timeout_node = 0
            self._prev_request = req
        all_on = True
        for i in range(4):
            s = state[i]
            if s != _SWITCHED_ON and s != _OPERATION_ENABLED:
                all_on = False
        words = self.controlword
        for i in range(4):
            s = state[i]
            if req == _FAULT_RESET:
                if self.comm_fault[i] or self.heartbeat_lost[i] or self.recovery[i] != _REC_IDLE:
                    self._recover(i)
                    word = c.CW_DISABLE_VOLTAGE
                else:
                    word = c.fault_reset_word(s, words[i], self._reset_held[i], self._reset_hold_cycles)
                    self._reset_held[i] = self._reset_held[i] + 1 if word & c.CW_FAULT_RESET else 0
            else:
                word = c.controlword_for(req, s, all_on)
            if word != self._step_word[i]:
                self._step_word[i] = word
                self._step_t0[i] = t
            elif (req == _ENABLE and not self.enable_failed and s != _OPERATION_ENABLED
                  and not (s == _SWITCHED_ON and word == c.CW_SWITCH_ON)
                  and t - self._step_t0[i] > self._step_timeout_ns):
                # The same step for longer than its timeout and not waiting for the others.
                self.enable_failed = True
                self.enable_timeout_node = self.node_ids[i]
            p = 0
            if req == _ENABLE and s == _OPERATION_ENABLED:
                p = self.scaling[i].torque_to_permille(tau[i])
            msg = self._rpdo_msgs[i]
            self._rpdo_pack(msg.data, 0, word, p)
            self._tx(msg)
            words[i] = word
            self.tau_raw[i] = p
        fcw = fb.controlword
        ftr = fb.tau_raw
        for i in range(4):
            fcw[i] = words[i]
            ftr[i] = self.tau_raw[i]
        fb.tx_errors = self.tx_errors
        fb.enable_failed = self.enable_failed
        fb.enable_timeout_node = self.enable_timeout_node

    def close(self) -> None:
        """No more SYNC, heartbeat or RPDO from this transport (the drives' supervision sees the
        controller go silent unless the master switched it off); the filters are removed."""
        if self._closed:
            return
        self._closed = True
        if self.filters_installed:
            try:
                self.bus.set_filters(None)
            except can.CanError:
                pass

    # --- frames -----------------------------------------------------------------------------
    def _tx(self, msg: can.Message) -> None:
        try:
            self._send(msg)
        except can.CanError as exc:     # ENOBUFS (full txqueue), bus-off, ...
            self.tx_errors += 1
            self.last_tx_error = str(exc)

    def _drain(self, limit: int) -> None:
        recv = self._recv
        handle = self._handle
        for _ in range(limit):
            msg = recv(0.0)
            if msg is None:
                return
            handle(msg)

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._error_frame(msg)
            return
        if msg.is_extended_id or msg.is_remote_frame:
            self.foreign_frames += 1
            return
        hit = self._dispatch.get(msg.arbitration_id)
        if hit is None:
            self.foreign_frames += 1
            return
        kind, i = hit
        data = msg.data
        if kind == _KIND_TPDO1:
            if msg.dlc != 8:
                self.foreign_frames += 1
                return
            if self._frame_clock is not None:
                stamp = msg.timestamp
                age = stamp - self._sync_stamp
            else:
                stamp = self._sync_stamp
                age = 0.0
            if not self._in_cycle:
                self.late_frames += 1
                if age < self._stamp_span:
                    self._attribute(i, stamp)     # an answer after all: the next one is fresh
                return
            if age >= self._stamp_span:
                self.unattributed_frames += 1
                return
            k = self.syncs_sent
            if self.answered[i] == k - 1 and age >= 0.0:
                self.answered[i] = k          # the common case: it answered the previous SYNC
            else:
                k = self._attribute(i, stamp)
            if age < 0.0:
                self.late_frames += 1
                return
            if k != self.syncs_sent:
                self.ambiguous_frames += 1
                if k == 0 and self.fresh[i]:
                    # a second answer to one SYNC: which of the two is this SYNC's is unknown
                    self.fresh[i] = False
                    self._n_fresh -= 1
                return
            sw, pos, tq = self._tpdo1_unpack(data)
            self.statusword[i] = sw
            self.state[i] = self._drive_state(sw)
            if self._have_position[i]:
                self.position_units[i] += self._int32_delta(pos, self.raw_position[i])
            else:
                self.position_units[i] = pos
                self._have_position[i] = True
            self.raw_position[i] = pos
            self.torque_permille[i] = tq
            if not self.fresh[i]:
                self.fresh[i] = True
                self._n_fresh += 1
        elif kind == _KIND_HEARTBEAT:
            if msg.dlc != 1:
                self.foreign_frames += 1
                return
            st = data[0] & 0x7F
            self.nmt_state[i] = st
            self._last_hb[i] = self._t_ns
            if st == c.HB_BOOTUP:
                if self.recovery[i] == _REC_WAIT_BOOT:
                    self._start_sdo(i)
                else:
                    # The drive reset on its own: its communication set-up is gone.
                    self.comm_fault[i] = True
                    self.heartbeat_lost[i] = True
            elif st == c.HB_OPERATIONAL:
                if self.recovery[i] == _REC_WAIT_OPERATIONAL:
                    self._recovered(i)
            elif self.recovery[i] == _REC_IDLE:
                # Pre-operational or stopped on its own: no PDOs; a reset re-establishes it.
                self.comm_fault[i] = True
        elif kind == _KIND_EMCY:
            if msg.dlc < 3:
                self.foreign_frames += 1
                return
            code = data[0] | (data[1] << 8)
            reg = data[2]
            self.emcy_count += 1
            hist = self.emcy_history
            if len(hist) >= EMCY_HISTORY:
                del hist[0]
            hist.append((self.syncs_sent, self.node_ids[i], code, reg))
            policy = POLICY_TABLE[code]
            if policy == Policy.STOP:
                self.emcy_fault[i] = code
                if COMM_TABLE[code]:
                    self.comm_fault[i] = True
            elif policy == Policy.CLEAR:
                self.emcy_fault[i] = 0
            else:
                self.emcy_warnings += 1
                self.emcy_warning[i] = code
        elif kind == _KIND_TPDO2:
            if self._tpdo2_short[i]:
                if msg.dlc < 5:
                    self.foreign_frames += 1
                    return
                vel, mode = _TPDO2_SHORT.unpack_from(data)
                err = 0
            elif msg.dlc < 7:
                self.foreign_frames += 1
                return
            else:
                vel, err, mode = self._tpdo2_unpack(data)
            self.velocity[i] = vel * self._rad_per_unit[i]
            self.error_code[i] = err
            self.mode_display[i] = mode
        else:
            self._sdo_response(i, data)

    def _attribute(self, i: int, stamp: float) -> int:
        """The SYNC a TPDO1 of drive i stamped `stamp` answers, 0 for none (an answer to a SYNC
        the drive already answered), and the drive's last answer moved to it. One answer per SYNC,
        in order, none past the SYNC's window: the candidates are the SYNCs after the last answer
        sent before the stamp whose window is still open at it; the earliest is taken, so a later
        frame is never taken for an earlier SYNC's answer."""
        a = self.answered[i]
        m = self.syncs_sent
        low = m - SYNC_HISTORY
        if a < low:
            a = low
        times = self._sync_times
        mask = self._sync_mask
        while m > a and stamp < times[m & mask]:
            m -= 1
        if m <= a:
            return 0
        w = self._window_s[i]
        j = m
        while j - 1 > a and stamp < times[(j - 1) & mask] + w:
            j -= 1
        self.answered[i] = j
        return j

    def _error_frame(self, msg: can.Message) -> None:
        self.error_frames += 1
        cid = msg.arbitration_id
        classes = self.error_classes
        for b in range(10):
            if cid & (1 << b):
                classes[b] += 1
        if error_frame_stops(cid, msg.data):
            self.bus_off = True

    # --- supervision ------------------------------------------------------------------------
    def _supervise(self) -> None:
        t = self._t_ns
        lim = self._hb_timeout_ns
        for i in range(4):
            if t - self._last_hb[i] > lim and self.recovery[i] == _REC_IDLE:
                self.heartbeat_lost[i] = True
            r = self.recovery[i]
            if r == _REC_WAIT_BOOT or r == _REC_WAIT_OPERATIONAL:
                if t - self._rec_t0[i] > self._boot_timeout_ns:
                    self._rec_fail(i, "no boot-up" if r == _REC_WAIT_BOOT
                                   else "not operational after NMT start")
            elif r == _REC_SDO and t - self._rec_t0[i] > self._sdo_timeout_ns * self.cfg.sdo_retries:
                idx, sub, _ = self.setups[i].comm_writes[self._rec_step[i]]
                self._rec_fail(i, f"no SDO response for 0x{idx:04X}:{sub:02X}")

    def _fill(self, fb: Feedback) -> None:
        rpu = self._rad_per_unit
        npp = self._nm_per_permille
        for i in range(4):
            fb.fresh[i] = self.fresh[i]
            if self.fresh[i]:
                fb.counts[i] = self.raw_position[i]
                fb.q[i] = (self.position_units[i] + self._zero_units[i]) * rpu[i]
                fb.tau_actual[i] = self.torque_permille[i] * npp[i]
                fb.statusword[i] = self.statusword[i]
                fb.state[i] = self.state[i]
            fb.emcy_fault[i] = self.emcy_fault[i]
            fb.heartbeat_lost[i] = self.heartbeat_lost[i]
        fb.sync_counter = self.sync_counter
        fb.emcy_count = self.emcy_count
        fb.bus_off = self.bus_off
        fb.error_frames = self.error_frames
        fb.foreign_frames = self.foreign_frames
        fb.tx_errors = self.tx_errors
        fb.enable_failed = self.enable_failed
        fb.enable_timeout_node = self.enable_timeout_node

    # --- recovery after a communication fault -------------------------------------------------
    def _recover(self, i: int) -> None:
        """FAULT_RESET of a node with a communication fault: NMT reset-communication, wait for the
        boot-up, replay the communication set-up as expedited SDO writes, NMT start."""
        if self.recovery[i] != _REC_IDLE and self.recovery[i] != _REC_FAILED:
            return
        self.recovery_error[i] = ""
        self.recovery[i] = _REC_WAIT_BOOT
        self._rec_t0[i] = self._t_ns
        self._nmt(c.NMT_RESET_COMMUNICATION, self.node_ids[i])

    def _nmt(self, command: int, node_id: int) -> None:
        d = self._nmt_msg.data
        d[0] = command
        d[1] = node_id
        self._tx(self._nmt_msg)

    def _start_sdo(self, i: int) -> None:
        self.recovery[i] = _REC_SDO
        self._rec_step[i] = 0
        self._rec_t0[i] = self._t_ns
        if not self.setups[i].comm_writes:
            self._finish_sdo(i)
            return
        self._send_sdo(i)

    def _send_sdo(self, i: int) -> None:
        index, sub, payload = self.setups[i].comm_writes[self._rec_step[i]]
        msg = self._sdo_msgs[i]
        msg.data[:] = c.sdo_download_frame(index, sub, payload)
        self._rec_t0[i] = self._t_ns
        self._tx(msg)

    def _sdo_response(self, i: int, data: bytearray) -> None:
        if self.recovery[i] != _REC_SDO:
            self.foreign_frames += 1
            return
        command, index, sub, abort = c.decode_sdo_response(data)
        want_index, want_sub, _ = self.setups[i].comm_writes[self._rec_step[i]]
        if index != want_index or sub != want_sub:
            return
        if command == c.SDO_ABORT:
            self._rec_fail(i, f"0x{index:04X}:{sub:02X} refused, abort code 0x{abort:08X}")
            return
        if command != c.SDO_RESPONSE_DOWNLOAD:
            return
        self._rec_step[i] += 1
        if self._rec_step[i] >= len(self.setups[i].comm_writes):
            self._finish_sdo(i)
        else:
            self._send_sdo(i)

    def _finish_sdo(self, i: int) -> None:
        self.recovery[i] = _REC_WAIT_OPERATIONAL
        self._rec_t0[i] = self._t_ns
        self._nmt(c.NMT_START, self.node_ids[i])

    def _recovered(self, i: int) -> None:
        self.recovery[i] = _REC_IDLE
        self.comm_fault[i] = False
        self.heartbeat_lost[i] = False
        if COMM_TABLE[self.emcy_fault[i]]:
            self.emcy_fault[i] = 0          # the communication fault it reported is resolved
        self._last_hb[i] = self._t_ns
        self._have_position[i] = False   # the drive may have re-homed its position count

    def _rec_fail(self, i: int, text: str) -> None:
        self.recovery[i] = _REC_FAILED
        self.recovery_error[i] = f"node {self.node_ids[i]}: communication reset failed: {text}"
