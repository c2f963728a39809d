"""One control cycle as a pure function of (state, inputs, t, Ts).

`Tick.step(io)` reads the input fields of a `TickIO` (measured drive angles, freshness, drive
states, supervision flags, the operator command and its payload: a LOAD's trajectory, a START's
checked move) and writes the outputs (estimate, reference, wrench, torques, drive request, state).
A cycle is a pipeline of stages (`Tick.pipeline`: feedback, estimate, supervision, command,
verdicts, reference, control, limits, output), each a method over the cycle's `_Cycle` (what one
stage hands to the next), timed one by one when `stage_clock` is set. Everything carried from one
cycle to the next is the tick's `TickState` (`self.s`, generated from runtime.record.CARRIED), which
the output stage writes into the record (`TickState.store`), so `restore(record)` puts a fresh
Tick exactly where the logged one was (`TickState.load`): that is what makes a log replay bit for
bit and lets each rotated log file start from a snapshot. The control stage calls the controller,
whichever it is, through one protocol (core.control.Controller). Operator commands follow a
transition table (`_ACCEPTED`, `_TRANSITIONS`).

State machine (design.md 4):
    IDLE --enable--> ENABLING --all drives enabled--> HOLDING --start--> MOVING (--pause--> PAUSED)
    MOVING --end--> HOLDING;  stop: MOVING -> STOPPING (brake along the path) -> HOLDING
    HOLDING --jog--> MOVING (traj_phase JOG, runtime.jog) --deadman lapsed, at rest--> HOLDING
    disable: HOLDING -> DISABLING -> IDLE;  fault: -> STOPPING/DISABLING -> SAFE_STOPPED --reset--> IDLE
Faults that leave the feedback valid brake in operational space along the path (the reference is
time-scaled down to rest, so the platform stays on the path), hold, then disable. Faults that make
the feedback invalid quick-stop the drives at once.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable, Mapping
from enum import IntEnum
from typing import Any, Final

from rtcontrol.core import jog as core_jog
from rtcontrol.core import safety
from rtcontrol.core.control import ComputedTorqueController, Controller, ProportionalController
from rtcontrol.core.direct_kinematics import Estimator, FeedbackConsistent
from rtcontrol.core.dynamics import Dynamics
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics, Unreachable
from rtcontrol.core.smallmath import J12, null_jt4_12, rows12, sigma_min_at_least43_12
from rtcontrol.core.velocity_observer import VelocityObserver
from rtcontrol.runtime.controller_config import ControllerConfig
from rtcontrol.runtime.events import REASON_TEXT, Command, EventCode, Flag, Level, Reason, State
from rtcontrol.runtime.io import DriveRequest, DriveState
from rtcontrol.runtime.jog import JOG_PHASE, TickJog
from rtcontrol.runtime.tickio import TickIO, TickState, pack_outputs, unpack_inputs


class Stage(IntEnum):
    """Stages of one cycle (the value of a STAGE_ERROR event)."""

    FEEDBACK = 1
    ESTIMATE = 2
    SUPERVISION = 3
    COMMAND = 4
    VERDICTS = 5
    REFERENCE = 6
    CONTROL = 7
    LIMITS = 8
    OUTPUT = 9


# Reasons after which the feedback cannot be trusted: quick stop instead of braking.
# (plain ints: IntEnum hashes in Python, far too slow for a per-cycle set lookup)
QUICK_STOP_REASONS = frozenset(int(r) for r in (
    Reason.FEEDBACK_LOST, Reason.EMCY_FAULT, Reason.DRIVE_FAULT, Reason.HEARTBEAT_LOST,
    Reason.BUS_OFF, Reason.TX_ERRORS, Reason.DK_RESIDUAL, Reason.DK_FAILURE, Reason.STALL,
    Reason.ENABLE_TIMEOUT, Reason.DRIVE_DISABLED, Reason.NON_FINITE, Reason.STAGE_ERROR))
_ENABLED_STATES = frozenset(int(s) for s in (State.HOLDING, State.MOVING, State.PAUSED, State.STOPPING))
# drives enabled or on their way: a failed check stops them (also during a staged stop)
_POWERED = frozenset(int(s) for s in (State.ENABLING, State.HOLDING, State.MOVING, State.PAUSED,
                                      State.STOPPING, State.DISABLING))
_MOTION = frozenset(int(s) for s in (State.MOVING, State.PAUSED, State.STOPPING))
_HOLD_MOVE_PAUSE = frozenset(int(s) for s in (State.HOLDING, State.MOVING, State.PAUSED))
# the states as plain ints for the per-cycle comparisons (an IntEnum member is a class attribute
# lookup on every use; `Final` ints are constants in the compiled build)
_IDLE: Final = int(State.IDLE)
_ENABLING: Final = int(State.ENABLING)
_HOLDING: Final = int(State.HOLDING)
_MOVING: Final = int(State.MOVING)
_PAUSED: Final = int(State.PAUSED)
_STOPPING: Final = int(State.STOPPING)
_DISABLING: Final = int(State.DISABLING)
_SAFE_STOPPED: Final = int(State.SAFE_STOPPED)
_R_NONE: Final = Reason.NONE
_ST_IDLE: Final = State.IDLE
_FAULT = int(DriveState.FAULT)
_FAULT_REACTION = int(DriveState.FAULT_REACTION_ACTIVE)
_OP_ENABLED = int(DriveState.OPERATION_ENABLED)
_QUICK_STOP_ACTIVE = int(DriveState.QUICK_STOP_ACTIVE)
_F_BUS_OFF, _F_EMCY, _F_HEARTBEAT, _F_TX, _F_STALL, _F_ENABLE = (
    int(Flag.BUS_OFF), int(Flag.EMCY), int(Flag.HEARTBEAT), int(Flag.TX_ERRORS), int(Flag.STALL),
    int(Flag.ENABLE_FAILED))
_NAN3 = (math.nan, math.nan, math.nan)
_ZERO12: J12 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
# x, y, psi, their rates and accelerations (RefTable.sample9): an unboxed tuple compiled
Sample9 = tuple[float, float, float, float, float, float, float, float, float]
_DISABLE: Final = int(DriveRequest.DISABLE)
_ENABLE: Final = int(DriveRequest.ENABLE)
_QUICK_STOP: Final = int(DriveRequest.QUICK_STOP)
_FAULT_RESET: Final = int(DriveRequest.FAULT_RESET)
_NON_FINITE: Final = int(Reason.NON_FINITE)
# placeholder of the _Cycle lists every cycle replaces before anything reads them (never written)
_EMPTY: list[float] = []
ENABLE_TIMEOUT_S = 2.0
DISABLE_TIMEOUT_S = 1.0
RESET_MIN_CYCLES = 5          # fault reset (bit 7) is held at least this long ...
RESET_MAX_S = 1.0             # ... and at most this long, or until no drive is in FAULT
STARTUP_RETRY_CYCLES = 250
CALIBRATE_HINT = "see `rtcontrol calibrate`, docs/calibration.md"


WINDOW_PAD = 512              # samples a reference window may reach past a trajectory's end


class RefTable:
    """A trajectory's samples at Ts in flat buffers, evaluated in O(1) per cycle.

    On the sampling grid it returns the planner's samples of the time law exactly; between grid
    points (only while the time scaling brakes or resumes) positions are cubic Hermite from the
    sampled positions and velocities, velocities and accelerations linear. The time law itself
    (`Trajectory.sample`) is exact everywhere but costs about a millisecond per call for a spiral,
    too much for the 2 ms tick.

    X, Xd, Xdd are flat `array('d')` (x, y, psi of sample k at 3k..3k+2), not a list per sample:
    the table is built in the planning worker process and crosses to the controller as a few
    buffers (pickling a list per sample held the interpreter lock for 6-28 ms in one C call), and
    replacing it in the loop thread frees a few buffers, not an object per sample.
    """

    __slots__ = ("Ts", "n", "X", "Xd", "Xdd", "duration", "start", "end", "_win")
    Ts: float
    n: int
    X: array[float]
    Xd: array[float]
    Xdd: array[float]
    duration: float
    start: list[float]
    end: list[float]
    # the last window (k, lists; one attribute, read at once): the next cycle's window overlaps
    # it in all but one sample
    _win: tuple[int, list[float], list[float], list[float]]

    def __init__(self, traj: Any, fields: tuple[Any, ...] | None = None) -> None:
        # `fields`: the table as __reduce__ gives it (unpickled), not tabulated again
        (self.Ts, self.n, self.X, self.Xd, self.Xdd, self.duration,
         self.start, self.end) = fields if fields is not None else _tabulate(traj)
        self._win = (-2, [], [], [])

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # The table crosses from the planning worker to the controller. Compiled (a mypyc native
        # class) the default pickling would call __init__ without its arguments, so every load
        # of a compiled install failed in the worker's reply.
        return RefTable, (None, (self.Ts, self.n, self.X, self.Xd, self.Xdd, self.duration,
                                 self.start, self.end))

    def sample(self, t: float) -> tuple[list[float], list[float], list[float]]:
        """(x, xd, xdd) at t as new lists."""
        x0, x1, x2, v0, v1, v2, a0, a1, a2 = self.sample9(t)
        return [x0, x1, x2], [v0, v1, v2], [a0, a1, a2]

    def sample9(self, t: float) -> Sample9:
        """`sample` as one unboxed tuple (x, y, psi, their rates, their accelerations): Hermite
        on the positions and rates, linear on the accelerations, between the table's samples."""
        X, Xd, Xdd = self.X, self.Xd, self.Xdd
        if t <= 0.0:
            return X[0], X[1], X[2], Xd[0], Xd[1], Xd[2], Xdd[0], Xdd[1], Xdd[2]
        if t >= self.duration:
            e = self.end
            return e[0], e[1], e[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        u = t / self.Ts
        k = int(u)
        f = u - k
        if f > 1.0 - 1e-9:
            k, f = k + 1, 0.0
        if f < 1e-9 or k + 1 >= self.n:
            i = 3 * min(k, self.n - 1)
            return (X[i], X[i + 1], X[i + 2], Xd[i], Xd[i + 1], Xd[i + 2],
                    Xdd[i], Xdd[i + 1], Xdd[i + 2])
        i = 3 * k
        h = self.Ts
        f2, f3 = f * f, f * f * f
        h00, h10, h01, h11 = 2 * f3 - 3 * f2 + 1, f3 - 2 * f2 + f, -2 * f3 + 3 * f2, f3 - f2
        p0, p1, p2 = X[i], X[i + 1], X[i + 2]
        P0, P1, P2 = X[i + 3], X[i + 4], X[i + 5]
        d0, d1, d2 = Xd[i], Xd[i + 1], Xd[i + 2]
        D0, D1, D2 = Xd[i + 3], Xd[i + 4], Xd[i + 5]
        b0, b1, b2 = Xdd[i], Xdd[i + 1], Xdd[i + 2]
        return (h00 * p0 + h10 * h * d0 + h01 * P0 + h11 * h * D0,
                h00 * p1 + h10 * h * d1 + h01 * P1 + h11 * h * D1,
                h00 * p2 + h10 * h * d2 + h01 * P2 + h11 * h * D2,
                d0 + f * (D0 - d0), d1 + f * (D1 - d1), d2 + f * (D2 - d2),
                b0 + f * (Xdd[i + 3] - b0), b1 + f * (Xdd[i + 4] - b1), b2 + f * (Xdd[i + 5] - b2))

    def window(self, t: float, n: int) -> tuple[list[float], list[float], list[float]] | None:
        """Samples at t + Ts, ..., t + n Ts as flat lists (sample j at 3j..3j+2; what the
        predictive controller takes without conversion) when t is on the grid, else None. Past
        the end (at most WINDOW_PAD samples) the final sample at rest."""
        u = t / self.Ts
        k = round(u)
        if abs(u - k) > 1e-9 or k + n >= self.n + WINDOW_PAD:
            return None
        b = 3 * (k + n)                     # the sample that enters the window (index k + n)
        pk, pX, pXd, pXdd = self._win
        if k == pk + 1 and len(pX) == 3 * n:
            # one sample on: new lists (a returned window is never changed), no float boxed twice
            X, Xd, Xdd = pX[3:], pXd[3:], pXdd[3:]
            if b < 3 * self.n:
                sX, sXd, sXdd = self.X, self.Xd, self.Xdd
                X += [sX[b], sX[b + 1], sX[b + 2]]
                Xd += [sXd[b], sXd[b + 1], sXd[b + 2]]
                Xdd += [sXdd[b], sXdd[b + 1], sXdd[b + 2]]
            else:
                X += self.X[-3:].tolist()
                Xd += [0.0, 0.0, 0.0]
                Xdd += [0.0, 0.0, 0.0]
        else:
            a = 3 * (k + 1)
            X, Xd, Xdd = self.X[a:b + 3].tolist(), self.Xd[a:b + 3].tolist(), self.Xdd[a:b + 3].tolist()
            short = n - len(X) // 3
            if short > 0:
                X += self.X[-3:].tolist() * short
                Xd += [0.0] * (3 * short)
                Xdd += [0.0] * (3 * short)
        self._win = (k, X, Xd, Xdd)
        return X, Xd, Xdd


def _tabulate(traj: Any) -> tuple[Any, ...]:
    """RefTable's fields for a trajectory, in __slots__ order."""
    import numpy as np  # noqa: PLC0415

    X = array("d", np.ascontiguousarray(traj.X, dtype=np.float64).tobytes())
    Xd = array("d", np.ascontiguousarray(traj.Xd, dtype=np.float64).tobytes())
    Xdd = array("d", np.ascontiguousarray(traj.Xdd, dtype=np.float64).tobytes())
    return (float(traj.Ts), len(X) // 3, X, Xd, Xdd, float(traj.duration),
            [float(v) for v in traj.start], [float(v) for v in traj.end])


def ref_table(traj: Any) -> RefTable:
    """The RefTable of a trajectory, built once and kept on it (call off the loop thread)."""
    table = getattr(traj, "_ref_table", None)
    if table is None:
        table = RefTable(traj)
        try:
            traj._ref_table = table
        except AttributeError:
            pass
    return table


def _near(a: Any, b: Any, tol: float, tol_psi: float) -> bool:
    return (math.hypot(float(a[0]) - float(b[0]), float(a[1]) - float(b[1])) <= tol
            and abs(float(a[2]) - float(b[2])) <= tol_psi)


def _restore_estimator(est: Any, x: list[float], q_prev: list[float]) -> None:
    """Put an estimator at pose x with q_prev as the last measurement it has seen."""
    est.reset(x, q1M_prev=list(q_prev))


def _states(*states: State) -> frozenset[int]:
    return frozenset(int(s) for s in states)


# The operator's transition table (design.md 4): the states each command is accepted in, as the
# refusal names them. SHUTDOWN is accepted everywhere.
_ACCEPTED: dict[int, tuple[frozenset[int], str]] = {
    Command.LOAD: (_states(State.IDLE, State.HOLDING, State.SAFE_STOPPED), "IDLE, HOLDING or SAFE_STOPPED"),
    Command.ENABLE: (_states(State.IDLE), "IDLE"),
    Command.START: (_states(State.HOLDING), "HOLDING"),
    Command.PAUSE: (_states(State.MOVING), "MOVING"),
    Command.RESUME: (_states(State.PAUSED), "PAUSED"),
    Command.STOP: (_states(State.MOVING, State.PAUSED), "MOVING or PAUSED"),
    Command.DISABLE: (_states(State.HOLDING, State.ENABLING), "HOLDING (stop first)"),
    Command.RESET: (_states(State.SAFE_STOPPED), "SAFE_STOPPED"),
    Command.JOG: (_states(State.HOLDING, State.MOVING), "HOLDING (or a jog in progress)"),
}
# commands that only change the mode: the state they lead to and the reply
_TRANSITIONS: dict[int, tuple[State, str]] = {
    Command.PAUSE: (State.PAUSED, "pausing"),
    Command.RESUME: (State.MOVING, "resuming"),
    Command.STOP: (State.STOPPING, "stopping"),
}


class _Cycle:
    """What one cycle's stages hand on to the next ones; nothing of it outlives the cycle (the
    state carried to the next cycle is the Tick's, and the record's). One per Tick, cleared at
    the start of every cycle (no per-cycle allocation of the object itself)."""

    __slots__ = ("dt", "all_fresh", "window_over", "q_used", "qdot", "dk_ok", "J1", "has_J1", "n_null",
                 "residual", "residual_n", "verdict", "ref_x", "ref_xd", "ref_xdd", "st", "tau",
                 "wrench", "preload", "scale", "saturated", "request", "control_on", "x_ctl", "xd_ctl")

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        # every list is a new one: tau and wrench go on into the carried state, the others into
        # the record, and no stage may see what an earlier cycle left in them
        self.dt = 0.0
        self.all_fresh = False
        self.window_over = False
        self.q_used: list[float] = []
        self.qdot: list[float] = []
        self.dk_ok = True
        self.J1: J12 = _ZERO12            # J1 at the estimate, row by row (valid when has_J1)
        self.has_J1 = False
        self.n_null: list[float] | None = None
        self.residual = [0.0, 0.0, 0.0, 0.0]
        self.residual_n = 0.0
        self.verdict = 0
        self.ref_x: list[float] = _EMPTY
        self.ref_xd: list[float] = _EMPTY
        self.ref_xdd: list[float] = _EMPTY
        self.st = _ST_IDLE
        self.tau = [0.0, 0.0, 0.0, 0.0]
        self.wrench = [0.0, 0.0, 0.0]
        self.preload = 0.0
        self.scale = 1.0
        self.saturated = False
        self.request = _DISABLE
        self.control_on = False
        self.x_ctl: list[float] = _EMPTY      # pose and velocity the controller gets (the observer's)
        self.xd_ctl: list[float] = _EMPTY


class _Preview:
    """The reference as the controllers see it (core.control.Reference): this cycle's sample, set
    by the control stage, and what lies ahead, from the tick's trajectory and time scaling."""

    __slots__ = ("tick", "x", "xd", "xdd")

    def __init__(self, tick: Tick) -> None:
        self.tick = tick
        self.x: list[float] = []
        self.xd: list[float] = []
        self.xdd: list[float] = []

    def ahead(self, lead: float) -> tuple[list[float], list[float], list[float]]:
        return self.tick._sample_ahead(lead)

    def window(self, n: int) -> tuple[list[float], list[float], list[float]]:
        return self.tick._window(n)


class Tick:
    """The controller of one robot: estimator, reference, control, distribution, safety."""

    def __init__(self, params: RobotParams, cfg: ControllerConfig) -> None:
        from rtcontrol.core.direct_kinematics import make_estimator  # noqa: PLC0415

        self.params = params
        self.cfg = cfg
        self.Ts = cfg.period_s
        self.kin = Kinematics(params)
        self.dyn = Dynamics(params, self.kin)
        self.limit = params.drive.torque_limit
        self.rad_per_count = params.drive.rad_per_count
        self.estimator: Estimator = make_estimator(cfg.estimator, self.kin, cfg.estimator_gain, self.Ts,
                                        list(params.home))
        # q1(x), J1(x) at the current estimate when the estimator computes them anyway (typed, so
        # the compiled build calls it natively)
        self._consistent = self.estimator if isinstance(self.estimator, FeedbackConsistent) else None
        s = cfg.safety
        lim = params.limits
        self.safety = safety.SafetyLimits(
            x=lim.x, y=lim.y, psi=lim.psi, workspace_margin=s.workspace_margin,
            min_leg_singularity=lim.min_leg_singularity, min_jacobian_sigma=lim.min_jacobian_sigma,
            max_joint_velocity=lim.max_joint_velocity, max_platform_speed=lim.max_platform_speed,
            max_platform_rate=lim.max_platform_rate, max_residual_counts=s.max_residual_counts,
            max_following_error=s.max_following_error, max_following_error_psi=s.max_following_error_psi,
            max_torque_rate=s.max_torque_rate,
            max_saturation_cycles=max(1, round(s.max_saturation_s / self.Ts)),
            max_missed_feedback=s.max_missed_feedback)
        self.controller_name = cfg.controller
        self.controller: Controller
        if cfg.controller == "p":
            self.controller = ProportionalController(cfg.p)
        elif cfg.controller == "pd_ff":
            self.controller = ComputedTorqueController(cfg.pd_ff, self._inverse_dynamics, self.Ts)
        else:
            from rtcontrol.core.predictive import PredictiveController  # noqa: PLC0415

            self.controller = PredictiveController(params, self.dyn, self.kin, self.Ts, cfg.predictive)
        self.preview = _Preview(self)     # the reference as the controller sees it
        self._p_controller = self.controller if isinstance(self.controller, ProportionalController) else None
        self.late_wake_ns = round(s.late_wake_s * 1e9)
        self.max_stall_cycles = max(self.safety.max_missed_feedback, round(s.max_stall_s / self.Ts))
        self.window_mask = (1 << s.miss_window_cycles) - 1
        self.max_window_misses = s.max_misses_in_window
        fc = cfg.velocity_filter_hz
        self.vel_alpha = 1.0 - math.exp(-2.0 * math.pi * fc * self.Ts) if fc > 0.0 else 1.0
        self.observer: VelocityObserver | None = None
        # observer on the rigid-body model (with its disturbance state): the controller gets the
        # observer's velocity at the age its law expects and, where configured, its pose
        self.obs_dynamics = False
        self.obs_lag = 0.0
        self.obs_pose = False
        if cfg.observer_hz > 0.0 and cfg.velocity_filter_hz == 0.0:
            if cfg.observer_model == "dynamics":
                self.observer = VelocityObserver(self.Ts, cfg.observer_hz, None, cfg.observer_disturbance_hz)
                self.obs_dynamics = True
                self.obs_lag = float(getattr(self.controller, "velocity_lag", 0.0)) * self.Ts
                self.obs_pose = cfg.observer_on_pose
            else:
                import numpy as np  # noqa: PLC0415

                minv = np.linalg.inv(self.dyn.mass_matrix(list(params.home))).tolist()
                self.observer = VelocityObserver(self.Ts, cfg.observer_hz, minv)
        # everything carried from one cycle to the next (runtime.record.CARRIED, generated)
        self.s = TickState()
        self.events: list[tuple[int, int, int, int]] = []   # (level, code, node, value) this cycle
        self.reply: tuple[bool, str] = (True, "")
        self.jog = TickJog(self.kin, cfg, self._event)   # its state: the jog_* fields of self.s
        # the stages of one cycle, in order (step); stage_clock() after each, when set
        self.pipeline: tuple[tuple[Stage, Callable[[Any, _Cycle], None]], ...] = (
            (Stage.FEEDBACK, self._feedback), (Stage.ESTIMATE, self._estimate),
            (Stage.SUPERVISION, self._supervise), (Stage.COMMAND, self._commands),
            (Stage.VERDICTS, self._verdicts), (Stage.REFERENCE, self._reference_stage),
            (Stage.CONTROL, self._control), (Stage.LIMITS, self._limits), (Stage.OUTPUT, self._output))
        self.stage_clock: Callable[[], int] | None = None
        self.stage_end_ns = [0] * len(self.pipeline)
        self._cycle = _Cycle()

    # -- state --------------------------------------------------------------------------------
    def restore(self, rec: Any) -> None:
        """Continue from a logged cycle (a TickIO or a numpy record of RECORD_DTYPE)."""
        from rtcontrol.runtime.record import record_to_io  # noqa: PLC0415

        io = rec if isinstance(rec, TickIO) else record_to_io(rec)
        s = self.s
        s.load(io)
        s.initialised = s.initialised and all(math.isfinite(v) for v in s.x)
        s.miss_window = [v & self.window_mask for v in s.miss_window]
        if s.initialised:
            _restore_estimator(self.estimator, s.x, s.q_prev)
        self.controller.reset()
        if s.traj_phase == 1 and s.loaded is not None:
            s.move = ref_table(self.plan_move(s.x_hold, s.loaded.start))
            self._set_rate_slope(s.move)
        elif s.traj_phase == 2 and s.loaded is not None:
            s.active = ref_table(s.loaded)
            self._set_rate_slope(s.active)

    @property
    def finished(self) -> bool:
        """True once a shutdown request has brought the robot to rest with the drives off."""
        s = self.s
        return s.shutdown and s.state in (State.IDLE, State.SAFE_STOPPED)

    # -- helpers ------------------------------------------------------------------------------
    def _event(self, level: int, code: int, node: int = 0, value: int = 0) -> None:
        self.events.append((level, code, node, value))

    def _enter(self, state: State) -> None:
        s = self.s
        if state != s.state:
            s.state = state
            s.state_cycles = 0
            self._event(Level.INFO, EventCode.STATE_CHANGE, 0, int(state))

    def _safe_stop(self, reason: Reason) -> None:
        """Start a staged stop for `reason`. The first reason is kept; a later one can only make
        it a quick stop (feedback no longer trusted)."""
        s = self.s
        quick = int(reason) in QUICK_STOP_REASONS
        st = s.state
        if s.reason != Reason.NONE:
            if quick and not s.quick and st in (State.STOPPING, State.DISABLING, State.ENABLING):
                s.quick = True
                self._event(Level.ERROR, EventCode.SAFE_STOP, 0, int(reason))
                self._enter(State.DISABLING)
            return
        s.reason = reason
        self._event(Level.INFO if reason == Reason.SIGNAL else Level.ERROR, EventCode.SAFE_STOP, 0,
                    int(reason))
        if st in (State.IDLE, State.SAFE_STOPPED):
            self._enter(State.SAFE_STOPPED)
            return
        # drives only partly enabled: no controlled braking possible, quick stop them
        s.quick = quick or st == State.ENABLING
        if s.quick:
            self._enter(State.DISABLING)
        elif st in (State.MOVING, State.PAUSED, State.HOLDING):
            self._enter(State.STOPPING)
        # STOPPING / DISABLING (operator stop or disable in progress) carry on with the reason now

    def plan_move(self, x_from: Any, x_to: Any) -> Any:
        """The move to a trajectory's start (planned off the loop thread, and checked, by whoever
        submits START; the tick only verifies it fits)."""
        from rtcontrol.core.trajectory import plan_point_to_point  # noqa: PLC0415

        return plan_point_to_point(list(x_from), [float(v) for v in x_to], self.Ts,
                                   self.cfg.move_speed, self.cfg.move_rate)

    def _set_rate_slope(self, traj: Any) -> None:
        """How fast the time scaling may go to zero so braking stays within the limits."""
        import numpy as np  # noqa: PLC0415

        Xd = np.asarray(traj.Xd, dtype=float).reshape(-1, 3)
        v = float(np.max(np.hypot(Xd[:, 0], Xd[:, 1]))) if len(Xd) else 0.0
        w = float(np.max(np.abs(Xd[:, 2]))) if len(Xd) else 0.0
        s = self.cfg.safety
        slope = 50.0  # never faster than 20 ms from full speed to rest
        if v > 0.0:
            slope = min(slope, s.braking_deceleration / v)
        if w > 0.0:
            slope = min(slope, s.braking_angular_deceleration / w)
        self.s.rate_slope = slope

    def _inverse_dynamics(self, x: Any, xd: Any, xdd: Any, xd_friction: Any) -> list[float]:
        return self.dyn.inverse_friction_at(x, xd, xdd, xd_friction)[0]

    # -- commands -----------------------------------------------------------------------------
    def _command(self, cmd: int, io: TickIO) -> None:
        ok, msg = self._apply_command(Command(cmd), io)
        self.reply = (ok, msg)
        if ok and cmd == Command.JOG and self.jog.repeat:
            return   # a deadman renewal: the record's command field has it, the events need not
        self._event(Level.INFO if ok else Level.WARNING,
                    EventCode.COMMAND_ACCEPTED if ok else EventCode.COMMAND_REFUSED, 0, int(cmd))

    def _apply_command(self, cmd: Command, io: TickIO) -> tuple[bool, str]:
        """The operator's transition table: a command is refused outside the states `_ACCEPTED`
        lists for it; a plain mode change is `_TRANSITIONS`; the rest run their checks first."""
        s = self.s
        st = s.state
        if cmd == Command.SHUTDOWN:   # in every state
            s.shutdown = True
            self._safe_stop(Reason.SIGNAL)
            return True, "stopping"
        rule = _ACCEPTED.get(int(cmd))
        if rule is None:
            return False, f"unknown command {int(cmd)}"
        if cmd == Command.LOAD and io.payload is None:
            return False, "no trajectory given"
        states, needs = rule
        if int(st) not in states:
            return False, f"{cmd.name.lower()} needs {needs}, state is {st.name}"
        goto = _TRANSITIONS.get(int(cmd))
        if goto is not None:
            self._enter(goto[0])
            return True, goto[1]
        if cmd == Command.LOAD:
            return self._load(io.payload)
        if cmd == Command.ENABLE:
            return self._enable(io)
        if cmd == Command.START:
            return self._start(io.payload)
        if cmd == Command.JOG:
            if st == State.MOVING and s.traj_phase != JOG_PHASE:
                return False, "jog needs HOLDING (or a jog in progress), a trajectory is running"
            jogging = st == State.MOVING
            ok, msg = self.jog.request(s, io.jog_request, None if jogging else s.x_hold)
            if self.jog.started:
                s.traj_phase = JOG_PHASE
                self._enter(State.MOVING)
            return ok, msg
        if cmd == Command.DISABLE:
            s.quick = st == State.ENABLING   # not yet holding anything: straight off
            self._enter(State.DISABLING)
            return True, "disabling"
        return self._reset()   # RESET

    def _load(self, traj: Any) -> tuple[bool, str]:
        self.s.loaded = traj
        ref_table(traj)
        return True, f"trajectory loaded ({traj.duration:.3f} s)"

    def _enable(self, io: TickIO) -> tuple[bool, str]:
        s = self.s
        if s.resetting:
            return False, "fault reset in progress"
        if not s.initialised or not self._dk_ok_now:
            why = s.startup_reason if not s.initialised else ""
            return False, "no valid start-up pose from the encoders" + (f": {why}" if why else "")
        if not all(io.fresh):
            return False, "feedback from all four drives is required"
        if io.fault_flags:
            return False, f"supervision flags active (0x{int(io.fault_flags):02X})"
        if any(d == DriveState.FAULT or d == DriveState.FAULT_REACTION_ACTIVE for d in io.drive_state):
            return False, "a drive is in FAULT: reset first"
        if abs(self._residual_n) > self.safety.max_residual_counts:
            return False, (f"fourth-encoder residual {self._residual_n:.2f} counts exceeds "
                           f"{self.safety.max_residual_counts}: encoder fault, or the geometry in "
                           f"robot.toml does not fit the mechanism ({CALIBRATE_HINT})")
        if safety.check_pose(self.safety, s.x):
            return False, "estimated pose outside the workspace"
        if s.verdict:
            return False, f"a safety check fails: {REASON_TEXT[Reason(s.verdict)]}"
        self._enter(State.ENABLING)
        return True, "enabling"

    def _start(self, move: Any) -> tuple[bool, str]:
        """START with `move`, the checked move from the held pose to the trajectory's start (None
        when the robot holds the start already)."""
        s = self.s
        if s.loaded is None:
            return False, "no trajectory loaded"
        start = [float(v) for v in s.loaded.start]
        lim = self.cfg.safety
        if not _near(start, s.x_hold, lim.start_tolerance, lim.start_tolerance_psi):
            if move is None:
                d = math.hypot(start[0] - s.x_hold[0], start[1] - s.x_hold[1])
                return False, (f"the trajectory starts {d * 1e3:.1f} mm / "
                               f"{abs(start[2] - s.x_hold[2]):.3f} rad from the held pose "
                               "and no checked move to its start was given")
            if not (_near(move.start, s.x_hold, lim.start_tolerance, lim.start_tolerance_psi)
                    and _near(move.end, start, 1e-9, 1e-9)):
                return False, "the move to the start does not join the held pose to the trajectory"
            s.move = ref_table(move)
            self._set_rate_slope(s.move)
            s.traj_phase = 1
        else:
            s.active = ref_table(s.loaded)
            self._set_rate_slope(s.active)
            s.traj_phase = 2
        s.traj_t = 0.0
        s.traj_rate = 1.0
        self._enter(State.MOVING)
        self._event(Level.INFO, EventCode.TRAJECTORY_STARTED, 0, s.traj_phase)
        return True, "moving to the start pose" if s.traj_phase == 1 else "trajectory started"

    def _reset(self) -> tuple[bool, str]:
        s = self.s
        if s.shutdown:
            return False, "shutting down"
        self._enter(State.IDLE)
        s.reason = Reason.NONE
        s.quick = False
        s.initialised = False  # fresh start-up pose after a fault
        s.startup_retry = 0
        s.state_cycles = 0
        s.resetting = max(RESET_MIN_CYCLES, round(RESET_MAX_S / self.Ts))
        return True, "fault reset"

    _residual_n = 0.0
    _dk_ok_now = True
    rerun_trajectory: Any = None   # the logged trajectory text, planned again (replay)
    _rerun_io: TickIO | None = None  # rerun_at's TickIO

    # -- the cycle ----------------------------------------------------------------------------
    def step(self, io: TickIO) -> None:
        """One cycle: the stages of `pipeline` in order over this cycle's `_Cycle`. With
        `stage_clock` set, `stage_end_ns[i]` is its reading after stage i + 1 (the loop times the
        estimate apart from control and safety). Whatever a stage raises ends in an orderly quick
        stop (zero torque, reason STAGE_ERROR, logged), never in an exception out of the loop.
        The stages are called one by one (not through `pipeline`'s callables): a direct call is a
        native call in the compiled build, a call through a stored callable is not."""
        self.events.clear()
        c = self._cycle
        c.clear()
        clock = self.stage_clock
        ends = self.stage_end_ns
        try:
            self._stage = Stage.FEEDBACK
            self._feedback(io, c)
            if clock is not None:
                ends[0] = clock()
            self._stage = Stage.ESTIMATE
            self._estimate(io, c)
            if clock is not None:
                ends[1] = clock()
            self._stage = Stage.SUPERVISION
            self._supervise(io, c)
            if clock is not None:
                ends[2] = clock()
            self._stage = Stage.COMMAND
            self._commands(io, c)
            if clock is not None:
                ends[3] = clock()
            self._stage = Stage.VERDICTS
            self._verdicts(io, c)
            if clock is not None:
                ends[4] = clock()
            self._stage = Stage.REFERENCE
            self._reference_stage(io, c)
            if clock is not None:
                ends[5] = clock()
            self._stage = Stage.CONTROL
            self._control(io, c)
            if clock is not None:
                ends[6] = clock()
            self._stage = Stage.LIMITS
            self._limits(io, c)
            if clock is not None:
                ends[7] = clock()
            self._stage = Stage.OUTPUT
            self._output(io, c)
            if clock is not None:
                ends[8] = clock()
        except Exception as exc:  # noqa: BLE001 - any failure of a stage is a safe stop
            self._stage_failed(io, exc)
            if clock is not None:
                t = clock()
                for i in range(int(self._stage) - 1, len(ends)):
                    ends[i] = t

    def _feedback(self, io: TickIO, c: _Cycle) -> None:
        """Measured drive angles where fresh, predicted from the last velocity where missing. A
        miss in a cycle the loop woke late may be the process's own stall (design.md 4): it is
        bridged like any miss but counts towards the stall limit, not the lost-frame limit. Per
        drive, the on-time misses of the last miss_window_cycles are bits of an integer: an
        intermittent loss (fresh one cycle in three) trips although no run of misses is long."""
        s = self.s
        Ts = self.Ts
        dt = (io.t_ns - s.t_prev_ns) * 1e-9 if s.t_prev_ns is not None else Ts
        if dt <= 0.0:
            dt = Ts
        c.dt = dt
        s.t_prev_ns = io.t_ns
        fresh = io.fresh
        all_fresh = bool(fresh[0] and fresh[1] and fresh[2] and fresh[3])
        c.all_fresh = all_fresh
        q = io.q1M
        mw = s.miss_window
        if all_fresh:
            s.missed = 0
            s.missed_on_time = 0
            c.q_used = q
            if mw[0] or mw[1] or mw[2] or mw[3]:
                m = self.window_mask
                mw[0], mw[1], mw[2], mw[3] = (mw[0] << 1) & m, (mw[1] << 1) & m, (mw[2] << 1) & m, \
                    (mw[3] << 1) & m
        else:
            # (u16 in the record: saturate, a drive can stay silent for hours in SAFE_STOPPED)
            s.missed = min(s.missed + 1, 65535)
            on_time = io.lateness_ns <= self.late_wake_ns
            if on_time:
                s.missed_on_time = min(s.missed_on_time + 1, 65535)
            m = self.window_mask
            n_max = self.max_window_misses
            for i in range(4):
                w = ((mw[i] << 1) | (1 if on_time and not fresh[i] else 0)) & m
                mw[i] = w
                if w.bit_count() > n_max:
                    c.window_over = True
            c.q_used = [q[i] if fresh[i] else s.q_prev[i] + s.qd_prev[i] * dt for i in range(4)]
            if s.missed == 1 or s.missed % 100 == 0:
                node = next(i for i in range(4) if not fresh[i]) + 1
                self._event(Level.WARNING, EventCode.MISSED_FEEDBACK, node, s.missed)

    def _estimate(self, io: TickIO, c: _Cycle) -> None:
        """Pose and velocity from the drive angles; q1(x), J1(x), the residuals at the estimate."""
        s = self.s
        Ts, dt, q_used = self.Ts, c.dt, c.q_used
        dk_ok = True
        if not s.initialised:
            if c.all_fresh and s.startup_retry <= 0:
                self._startup_pose(q_used)
            elif s.startup_retry > 0:
                s.startup_retry -= 1
            qdot = [0.0] * 4
        else:
            inv = 1.0 / dt
            qp = s.q_prev
            qdot = [(q_used[i] - qp[i]) * inv for i in range(4)]
            # the estimator integrates its rate over one nominal period: after skipped periods
            # it must get the whole displacement, the velocity stays displacement / elapsed time
            per_sample = qdot if dt == Ts else [(q_used[i] - qp[i]) / Ts for i in range(4)]
            try:
                s.x = self.estimator.step(q_used, per_sample)
                xd_raw = self.estimator.xd
                if dt != Ts:
                    xd_raw = [v * (Ts / dt) for v in xd_raw]
                a = self.vel_alpha
                if self.observer is not None:
                    pass   # updated below, once J1 at the estimate is known
                elif a == 1.0:
                    s.xd = list(xd_raw)
                else:
                    s.xd = [s.xd[j] + a * (xd_raw[j] - s.xd[j]) for j in range(3)]
            except (Unreachable, ZeroDivisionError, ValueError, ArithmeticError):
                dk_ok = False
        c.qdot = qdot
        s.q_prev = list(q_used)
        s.qd_prev = qdot
        self._dk_ok_now = dk_ok

        residual_n = 0.0
        if s.initialised and dk_ok:
            x = s.x
            try:
                fc = self._consistent
                if fc is not None and fc is self.estimator and fc.linearised():
                    q_model, J1 = fc.lin_q(), fc.lin_J12()
                else:
                    q_model, J1 = self.kin.ik_jacobian12(x[0], x[1], x[2], q_used)
                c.J1 = J1
                c.has_J1 = True
                e0, e1, e2, e3 = (q_used[0] - q_model[0], q_used[1] - q_model[1], q_used[2] - q_model[2],
                                  q_used[3] - q_model[3])
                c.residual = [e0, e1, e2, e3]
                n0, n1, n2, n3 = null_jt4_12(J1)   # an unboxed tuple compiled
                c.n_null = [n0, n1, n2, n3]
                residual_n = (n0 * e0 + n1 * e1 + n2 * e2 + n3 * e3) / self.rad_per_count
                if self.obs_dynamics:
                    self._observe_dynamics(dt, c)
                elif self.observer is not None:
                    self._observe(rows12(J1), dt)
            except (Unreachable, ZeroDivisionError, ValueError):
                dk_ok = False
                c.has_J1 = False
            x0, x1, x2 = x[0], x[1], x[2]
            if not (x0 - x0 == 0.0 and x1 - x1 == 0.0 and x2 - x2 == 0.0):   # not all finite
                dk_ok = False
                c.has_J1 = False
        c.dk_ok = dk_ok
        c.residual_n = residual_n
        self._residual_n = residual_n

    def _supervise(self, io: TickIO, c: _Cycle) -> None:
        """Supervision inputs -> faults (checked before commands so a fault wins)."""
        s = self.s
        flags = int(io.fault_flags)
        ds = io.drive_state
        reason: Reason = _R_NONE
        if flags:
            if flags & _F_BUS_OFF:
                reason = Reason.BUS_OFF
            elif flags & _F_EMCY:
                reason = Reason.EMCY_FAULT
            elif flags & _F_HEARTBEAT:
                reason = Reason.HEARTBEAT_LOST
            elif flags & _F_TX:
                reason = Reason.TX_ERRORS
            elif flags & _F_STALL:
                reason = Reason.STALL
            elif flags & _F_ENABLE and s.state == _ENABLING:
                reason = Reason.ENABLE_TIMEOUT
        if reason == _R_NONE:
            if _FAULT in ds or _FAULT_REACTION in ds:
                reason = Reason.DRIVE_FAULT
            elif (s.missed_on_time > self.safety.max_missed_feedback
                  or s.missed > self.max_stall_cycles or c.window_over):
                reason = Reason.FEEDBACK_LOST
            elif s.initialised and not c.dk_ok:
                reason = Reason.DK_FAILURE
        if reason != _R_NONE and (s.state != _IDLE or reason == Reason.DRIVE_FAULT):
            # during a fault reset the drives are still leaving FAULT: only that is expected
            if not (reason == Reason.DRIVE_FAULT and s.resetting) and s.state != _SAFE_STOPPED:
                self._safe_stop(reason)

    def _commands(self, io: TickIO, c: _Cycle) -> None:
        if io.command:
            self._command(io.command, io)

    def _verdicts(self, io: TickIO, c: _Cycle) -> None:
        """Checks of the estimate run in every state; they act wherever the drives may be powered,
        also during a staged stop (a quick-stop reason then escalates it: _verdict)."""
        s = self.s
        J1 = c.J1
        if s.initialised and c.dk_ok and c.has_J1 and c.all_fresh:
            r = safety.check_residual(self.safety, c.residual_n)
            if not r:
                r = safety.check_pose(self.safety, s.x)
            if not r:
                legs_ok = safety.legs_clear12(J1, self.kin.l1, self.safety.min_leg_singularity)
                r = safety.check_conditioning_flags(
                    legs_ok, sigma_min_at_least43_12(J1, self.safety.min_jacobian_sigma))
            if not r:
                r = safety.check_velocity(self.safety, c.qdot, s.xd)
            if r:
                c.verdict = r
                if s.state in _POWERED:
                    self._verdict(r)
            ds = io.drive_state
            enabled = s.state in _ENABLED_STATES or (
                s.state == _DISABLING and not s.quick and s.state_cycles < self._hold_cycles())
            if enabled and (ds[0] != _OP_ENABLED or ds[1] != _OP_ENABLED or ds[2] != _OP_ENABLED
                            or ds[3] != _OP_ENABLED):
                self._safe_stop(Reason.DRIVE_DISABLED)

    def _reference_stage(self, io: TickIO, c: _Cycle) -> None:
        """The reference of this cycle and the progression of the motion states."""
        c.ref_x, c.ref_xd, c.ref_xdd = self._reference(io)

    def _control(self, io: TickIO, c: _Cycle) -> None:
        """Torques from the controller (core.control.Controller, one call whatever the law), the drive
        request."""
        s = self.s
        J1 = c.J1
        request = _DISABLE   # (DriveRequest values as plain ints: constants compiled)
        st = s.state
        c.st = st
        control_on = st in _ENABLED_STATES or (st == _DISABLING and not s.quick
                                               and s.state_cycles < self._hold_cycles())
        if st == _ENABLING:
            request = _ENABLE
        elif control_on:
            request = _ENABLE
            if c.has_J1:
                pv = self.preview
                pv.x, pv.xd, pv.xdd = c.ref_x, c.ref_xd, c.ref_xdd
                x_c, xd_c = (c.x_ctl, c.xd_ctl) if self.obs_dynamics else (s.x, s.xd)
                p_ctl = self._p_controller
                if p_ctl is not None and p_ctl is self.controller:   # the same call, typed (native)
                    out = p_ctl.torques12(x_c, xd_c, J1, c.n_null, c.ref_x, c.ref_xd, self.cfg.preload,
                                          self.limit)
                else:
                    out = self.controller.torques(x_c, xd_c, rows12(J1), c.n_null, s.tau_prev, pv,
                                                  self.cfg.preload, self.limit)
                tau, wrench = out.tau, out.wrench
                c.preload, c.scale, c.saturated = out.preload, out.scale, out.saturated
                t_sum = tau[0] + tau[1] + tau[2] + tau[3]
                if t_sum - t_sum != 0.0:   # NaN or +-inf somewhere: never sent, never kept
                    tau = [0.0, 0.0, 0.0, 0.0]
                    wrench = [0.0, 0.0, 0.0]
                    c.verdict = c.verdict or _NON_FINITE
                    self._verdict(_NON_FINITE)
                    request = _QUICK_STOP
                    control_on = False
                c.tau = tau
                c.wrench = wrench
            else:
                request = _QUICK_STOP
        elif st == _DISABLING:
            request = _QUICK_STOP if s.quick else _DISABLE
        elif st == _IDLE and s.resetting:
            ds = io.drive_state
            request = _FAULT_RESET
            s.resetting -= 1
            if s.state_cycles >= RESET_MIN_CYCLES and not (_FAULT in ds or _FAULT_REACTION in ds):
                s.resetting = 0
        elif st == _SAFE_STOPPED:
            request = _DISABLE
        c.request = request
        c.control_on = control_on

    def _limits(self, io: TickIO, c: _Cycle) -> None:
        """Limits on the output (torque rate, saturation, following error), then the end of a
        disable once the drives confirm it."""
        s = self.s
        if c.control_on and c.has_J1:
            s.sat_cycles = s.sat_cycles + 1 if c.saturated else 0
            r = 0
            tau, dt = c.tau, c.dt
            if safety.check_torque_rate(self.safety, tau, s.tau_prev, dt):
                # never send the step itself: limit it to the allowed rate, and stop
                lim = self.safety.max_torque_rate * dt
                tp = s.tau_prev
                c.tau = [min(max(tau[i], tp[i] - lim), tp[i] + lim) for i in range(4)]
                c.saturated = True
                r = safety.TORQUE_RATE
            elif s.sat_cycles > self.safety.max_saturation_cycles:
                r = safety.SATURATION
            elif c.st in _HOLD_MOVE_PAUSE:
                ref_x = c.ref_x
                err = [ref_x[j] - s.x[j] for j in range(3)]
                r = safety.check_following(self.safety, err)
            if r:
                c.verdict = c.verdict or r
                self._verdict(r)
        else:
            s.sat_cycles = 0
        # drives confirmed off -> final state
        self._progress_disable(io)

    def _output(self, io: TickIO, c: _Cycle) -> None:
        self.s.verdict = c.verdict
        self._write(io, c.request, c.tau, c.residual, c.residual_n, c.ref_x, c.ref_xd, c.ref_xdd,
                    c.wrench, c.preload, c.saturated, c.scale)

    def _write(self, io: TickIO, request: int, tau: list[float], residual: list[float], residual_n: float,
               ref_x: list[float], ref_xd: list[float], ref_xdd: list[float], wrench: list[float],
               preload: float, saturated: bool, scale: float) -> None:
        """The end of a cycle: the carried state takes this cycle's torques and wrench and goes into
        the record (TickState.store), then the values of this cycle alone."""
        s = self.s
        s.tau_prev = tau
        s.wrench_prev = s.wrench_last
        s.wrench_last = wrench
        if self.observer is None:
            s.x_obs = s.x
        if s.state_cycles < 0xFFFFFFFF:   # u32 in the record (99 days at 2 ms)
            s.state_cycles += 1
        s.store(io)
        io.request = int(request)
        # item by item into the record's lists (a slice assignment is a generic call compiled)
        r = io.residual
        r[0], r[1], r[2], r[3] = residual[0], residual[1], residual[2], residual[3]
        io.residual_n = residual_n
        est = self.estimator
        io.dk_iterations = est.iterations
        io.dk_error = est.error_norm
        r0, r1, r2 = ref_x[0], ref_x[1], ref_x[2]
        v = io.x_ref
        v[0], v[1], v[2] = r0, r1, r2
        v = io.xd_ref
        v[0], v[1], v[2] = ref_xd[0], ref_xd[1], ref_xd[2]
        v = io.xdd_ref
        v[0], v[1], v[2] = ref_xdd[0], ref_xdd[1], ref_xdd[2]
        x = s.x
        v = io.err
        v[0], v[1], v[2] = r0 - x[0], r1 - x[1], r2 - x[2]
        io.preload = preload
        io.saturated = int(saturated)
        io.scale = scale

    def _verdict(self, r: int) -> None:
        """A failed check: the safe stop for it, or, with a stop already under way, its escalation
        to a quick stop (feedback no longer trusted) or at least an event when it first fails."""
        s = self.s
        if s.reason == _R_NONE or (r in QUICK_STOP_REASONS and not s.quick):
            self._safe_stop(Reason(r))
        elif r != s.verdict:
            self._event(Level.WARNING, EventCode.VERDICT, 0, r)

    def _stage_failed(self, io: TickIO, exc: Exception) -> None:
        """A stage raised: zero torque, quick stop with reason STAGE_ERROR (logged once per run of
        failing cycles), outputs written from the state as it is."""
        s = self.s
        stage = int(self._stage)
        s.last_error = f"{Stage(stage).name.lower()}: {type(exc).__name__}: {exc}"
        if s.verdict != Reason.STAGE_ERROR:
            self._event(Level.ERROR, EventCode.STAGE_ERROR, 0, stage)
        s.verdict = int(Reason.STAGE_ERROR)
        st = s.state
        if st != _SAFE_STOPPED and (st != _IDLE or s.reason == _R_NONE):
            if s.reason == _R_NONE or not s.quick:
                self._safe_stop(Reason.STAGE_ERROR)
        request = DriveRequest.DISABLE
        if s.state == _DISABLING:
            request = DriveRequest.QUICK_STOP
            s.quick = True
        try:
            self._progress_disable(io)
        except Exception:  # noqa: BLE001 - the drive states are unusable: the timeout ends the stop
            pass
        s.sat_cycles = 0
        hold = list(s.x_hold) if self._hold_valid() else list(_NAN3)
        zero3 = [0.0, 0.0, 0.0]
        self._write(io, request, [0.0] * 4, [0.0] * 4, 0.0, hold, zero3, list(zero3), list(zero3), 0.0,
                    False, 1.0)

    def _observe(self, J1: list[list[float]], dt: float) -> None:
        """Velocity observer step: the wrench commanded two cycles ago acted from the last SYNC to
        this one, less the model's joint friction at the observed velocity."""
        s = self.s
        v = s.xd
        qd = [J1[i][0] * v[0] + J1[i][1] * v[1] + J1[i][2] * v[2] for i in range(4)]
        tf = self.dyn.friction_scalar(qd)
        w = s.wrench_prev
        f = [w[j] - (J1[0][j] * tf[0] + J1[1][j] * tf[1] + J1[2][j] * tf[2] + J1[3][j] * tf[3])
             for j in range(3)]
        x_obs = s.x_obs if s.x_obs[0] == s.x_obs[0] else s.x
        s.x_obs, s.xd = self.observer.step(x_obs, v, s.x, f, dt)  # type: ignore[union-attr]

    def _observe_dynamics(self, dt: float, c: _Cycle) -> None:
        """Observer step on the rigid-body model: the wrench commanded two cycles ago acted from the
        last SYNC to this one; Mx, C Xd and the joint friction at the estimate and the observed
        velocity. The controller's velocity is the observer's `obs_lag` back along the period's
        acceleration, its pose the observer's where configured."""
        s = self.s
        x, v, d = s.x, s.xd, s.d_obs
        x_obs = s.x_obs if s.x_obs[0] == s.x_obs[0] else x
        w = s.wrench_prev
        # evaluate + accel_from_wrench fused: the model's terms stay local floats
        a0, a1, a2 = self.dyn.accel_at(x[0], x[1], x[2], v[0], v[1], v[2], w[0], w[1], w[2])
        obs = self.observer
        if obs is None:   # (set whenever obs_dynamics is): typed, the call below is a native one
            raise RuntimeError("observer on the dynamics without an observer")
        x_new, vn, d_new = obs.step_accel_lists(x_obs, v, d, x, [a0, a1, a2], dt)
        s.x_obs, s.xd, s.d_obs = x_new, vn, d_new
        lag = self.obs_lag
        c.xd_ctl = [vn[0] - lag * (a0 + d[0]), vn[1] - lag * (a1 + d[1]), vn[2] - lag * (a2 + d[2])]
        c.x_ctl = s.x_obs if self.obs_pose else x

    def _hold_cycles(self) -> int:
        return round(self.cfg.safety.hold_before_disable_s / self.Ts)

    def _startup_pose(self, q: list[float]) -> None:
        from rtcontrol.core.direct_kinematics import startup_pose  # noqa: PLC0415

        s = self.s
        res = startup_pose(self.kin, q, max_residual_counts=self.cfg.safety.startup_residual_counts)
        s.startup_reason = res.reason
        if res.ok and res.x is not None:
            s.x = [float(v) for v in res.x]
            s.xd = [0.0, 0.0, 0.0]
            s.x_obs = list(s.x)
            s.d_obs = [0.0, 0.0, 0.0]
            _restore_estimator(self.estimator, s.x, list(q))
            s.initialised = True
            s.x_hold = list(s.x)
        else:
            s.startup_retry = STARTUP_RETRY_CYCLES

    def _window(self, N: int) -> tuple[list[float], list[float], list[float]]:
        """The reference at t + Ts, ..., t + N Ts (flat lists, sample j at 3j..3j+2): the
        trajectory's own samples when it runs at the nominal rate on its grid, else sampled at the
        current time scaling."""
        s = self.s
        Ts = self.Ts
        traj = s.move if s.traj_phase == 1 else s.active if s.traj_phase == 2 else None
        win = None
        if (traj is not None and s.traj_rate == 1.0
                and s.state in _MOTION):
            win = traj.window(s.traj_t, N)
        if win is None:  # holding, or the time scaling is braking / resuming
            X: list[float] = []
            Xd: list[float] = []
            Xdd: list[float] = []
            for k in range(1, N + 1):
                x, xd, xdd = self._sample_ahead(k * Ts)
                X += x
                Xd += xd
                Xdd += xdd
            win = (X, Xd, Xdd)
        return win

    def _sample_ahead(self, lead: float) -> tuple[list[float], list[float], list[float]]:
        """Reference `lead` seconds ahead at the current time scaling (rate held)."""
        s = self.s
        if s.traj_phase == JOG_PHASE and s.state in _MOTION:
            return core_jog.ahead(s, lead)
        traj: RefTable | None = s.move if s.traj_phase == 1 else s.active if s.traj_phase == 2 else None
        if traj is None or s.state not in _MOTION:
            return list(s.x_hold), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        r = s.traj_rate
        X, Xd, Xdd = traj.sample(min(s.traj_t + r * lead, traj.duration))
        return ([float(v) for v in X], [r * float(v) for v in Xd], [r * r * float(v) for v in Xdd])

    def _reference(self, io: TickIO) -> tuple[list[float], list[float], list[float]]:
        s = self.s
        st = s.state
        zero = [0.0, 0.0, 0.0]
        if s.traj_phase == JOG_PHASE and st in _MOTION:
            return self._jog_reference(st)
        traj: RefTable | None = s.move if s.traj_phase == 1 else s.active if s.traj_phase == 2 else None
        if st in _MOTION and traj is not None:
            target = 1.0 if st == _MOVING else 0.0
            step = s.rate_slope * self.Ts
            r_old = s.traj_rate
            r = min(target, r_old + step) if target > r_old else max(target, r_old - step)
            rdot = (r - r_old) / self.Ts
            s.traj_rate = r
            s.traj_t = min(s.traj_t + r * self.Ts, traj.duration)
            x0, x1, x2, v0, v1, v2, a0, a1, a2 = traj.sample9(s.traj_t)   # unboxed compiled
            ref_x = [x0, x1, x2]
            ref_xd = [r * v0, r * v1, r * v2]
            ref_xdd = [r * r * a0 + rdot * v0, r * r * a1 + rdot * v1, r * r * a2 + rdot * v2]
            if s.traj_t >= traj.duration:
                if s.traj_phase == 1:
                    s.traj_phase = 2
                    s.active = ref_table(s.loaded)
                    self._set_rate_slope(s.active)
                    s.traj_t = 0.0
                    self._event(Level.INFO, EventCode.TRAJECTORY_STARTED, 0, 2)
                else:
                    self._finish_motion(ref_x, done=True)
            elif st == _STOPPING and r == 0.0:
                self._finish_motion(ref_x, done=False)
            elif st == _PAUSED and r == 0.0:
                ref_xd, ref_xdd = list(zero), list(zero)
            return ref_x, ref_xd, ref_xdd
        if st == _STOPPING:  # nothing to brake along: hold where we are
            self._finish_motion(list(s.x_hold) if self._hold_valid() else list(s.x), done=False)
        if st == _ENABLING:
            s.x_hold = list(s.x)
            if all(d == DriveState.OPERATION_ENABLED for d in io.drive_state):
                self._enter(State.HOLDING)
                self._event(Level.INFO, EventCode.ENABLED)
            elif s.state_cycles * self.Ts > ENABLE_TIMEOUT_S:
                self._safe_stop(Reason.ENABLE_TIMEOUT)
        if not self._hold_valid():
            s.x_hold = list(s.x)
        return list(s.x_hold), list(zero), list(zero)

    def _jog_reference(self, st: State) -> tuple[list[float], list[float], list[float]]:
        """The jog's reference; at rest with its request lapsed (or stopped) it ends, holding."""
        ref = self.jog.step(self.s, stopping=st != _MOVING)
        if st != _PAUSED and core_jog.at_rest(self.s):
            self.jog.done()
            self._finish_motion(ref[0], done=False)
        return ref

    def _hold_valid(self) -> bool:
        return all(math.isfinite(v) for v in self.s.x_hold)

    def _finish_motion(self, pose: list[float], done: bool) -> None:
        s = self.s
        s.x_hold = list(pose)
        s.traj_phase = 0
        s.traj_rate = 0.0
        s.active = None
        s.move = None
        if done:
            self._event(Level.INFO, EventCode.TRAJECTORY_DONE)
        if s.state == _STOPPING and s.reason != _R_NONE:
            self._enter(State.DISABLING)
        else:
            self._enter(State.HOLDING)

    def _progress_disable(self, io: TickIO) -> None:
        s = self.s
        if s.state != _DISABLING:
            return
        quick = s.quick
        if not quick and s.state_cycles < self._hold_cycles():
            return
        off = all(d not in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE)
                  for d in io.drive_state)
        timeout = s.state_cycles * self.Ts > DISABLE_TIMEOUT_S + self.cfg.safety.hold_before_disable_s
        if (off and s.state_cycles > 0) or timeout:
            if s.reason == _R_NONE:
                self._enter(State.IDLE)
                self._event(Level.INFO, EventCode.DISABLED)
            else:
                self._enter(State.SAFE_STOPPED)
                self._event(Level.INFO, EventCode.DISABLED)

    # -- replay -------------------------------------------------------------------------------
    @classmethod
    def from_metadata(cls, metadata: Mapping[str, Mapping[str, str]]) -> Tick:
        """Rebuild the tick from a log's metadata (the config texts the run used)."""
        import tomllib  # noqa: PLC0415

        cfg = metadata.get("config", {})
        robot = RobotParams.from_dict(tomllib.loads(cfg["robot.toml"]), "robot.toml (log)")
        ctl = ControllerConfig.from_dict(tomllib.loads(cfg["controller.toml"]), "controller.toml (log)")
        tick = cls(robot, ctl)
        text = metadata.get("trajectory", {}).get("text")
        if text:
            # the trajectory in effect: a LOAD in the log re-loads it; a restore resumes it
            from rtcontrol.core.trajectory import trajectory_from_dict  # noqa: PLC0415

            traj = trajectory_from_dict(tomllib.loads(text), "trajectory (log)", ctl.period_s)
            ref_table(traj)
            tick.rerun_trajectory = traj
            tick.s.loaded = traj
        return tick

    def rerun_at(self, buf: Any, off: int) -> None:
        """`rerun_step` in place for the record at byte `off` of `buf` (RECORD_DTYPE records, the
        logged ones): its inputs go into the tick, the outputs the tick computes overwrite the
        logged ones there (the other fields stay as logged). One TickIO serves every cycle: the
        tick reads only inputs and writes every output, as in the live loop."""
        io = self._rerun_io
        if io is None:
            io = self._rerun_io = TickIO()
        unpack_inputs(buf, off, io)
        self._rerun_payload(io)
        self.step(io)
        pack_outputs(buf, off, io)

    def _rerun_payload(self, io: TickIO) -> None:
        s = self.s
        io.payload = None
        if io.command == Command.LOAD:
            io.payload = self.rerun_trajectory
        elif io.command == Command.START and s.loaded is not None and s.state == _HOLDING:
            # the move to the start is planned from the held pose, as the live system did
            io.payload = self.plan_move(s.x_hold, s.loaded.start)

    def rerun_step(self, rec_in: Any, rec_out: Any | None = None) -> Any:
        """Feed a logged record's inputs through the tick; returns a TickIO with the outputs."""
        from rtcontrol.runtime.record import TickIO, record_to_io  # noqa: PLC0415

        io = record_to_io(rec_in, TickIO())
        self._rerun_payload(io)
        self.step(io)
        return io
