"""The fixed-size per-cycle record the loop hands to the logger.

One numpy structured dtype, packed little-endian, so the loop copies a few hundred bytes into a
shared-memory slot and the writer process does all encoding. The field list is the log's
contract: the MCAP channels (`/cycle`, `/drives`, `/estimate`, `/reference`, `/control`) are
views of it. Everything the tick needs to be replayed (its inputs) is in here too.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

RECORD_VERSION = 1


class Carried(NamedTuple):
    """One field of the tick's state carried from one cycle to the next (runtime.tickio.TickState,
    generated from CARRIED by runtime.tickio_gen)."""

    name: str              # TickState attribute
    type: str              # its Python type
    reset: str             # its value after a reset (a Python expression)
    record: str = ""       # the record field it is written to each cycle and restored from; "" = none
    dtype: str = ""        # that field's type, when the record has it for this alone (carried section)
    length: int = 0        # ... and its length (0 = a scalar)
    restore_only: bool = False   # the record field is an input: read back by restore, never written


_C = Carried
# The tick's carried state, one line per field: a field added here is in TickState, its reset, its
# restore from a record and its write into the record, and (given a dtype) in the record's carried
# section, in this order (the record layout is the log's contract: append new fields at the end).
CARRIED: tuple[Carried, ...] = (
    _C("t_prev_ns", "int | None", "None", "t_ns", restore_only=True),   # the last cycle's deadline
    _C("state", "State", "State.IDLE", "state"),
    _C("reason", "Reason", "Reason.NONE", "reason"),
    _C("missed", "int", "0", "missed"),
    _C("qd_prev", "list[float]", "[0.0] * 4", "q1M_dot"),
    _C("tau_prev", "list[float]", "[0.0] * 4", "tau_cmd"),
    _C("x", "list[float]", "[math.nan] * 3", "x_est"),
    _C("xd", "list[float]", "[0.0] * 3", "xd_est"),
    _C("traj_t", "float", "0.0", "traj_t"),
    _C("wrench_last", "list[float]", "[0.0] * 3", "wrench"),
    # -- the record's carried section (so any record restores the tick: the file snapshot)
    # time-scaling rate of the reference (1 = nominal, 0 = stopped)
    _C("traj_rate", "float", "0.0", "traj_rate", "<f8"),
    # 0 none, 1 move-to-start, 2 trajectory
    _C("traj_phase", "int", "0", "traj_phase", "u1"),
    # pose held when not moving
    _C("x_hold", "list[float]", "[math.nan] * 3", "x_hold", "<f8", 3),
    # cycles spent in the current state
    _C("state_cycles", "int", "0", "state_cycles", "<u4"),
    # consecutive cycles with saturated torques
    _C("sat_cycles", "int", "0", "sat_cycles", "<u4"),
    # of the consecutive misses, those in cycles the loop woke on time
    _C("missed_on_time", "int", "0", "missed_on_time", "<u2"),
    # drive angles the estimator used (predicted where a frame was missing)
    _C("q_prev", "list[float]", "[0.0] * 4", "q_used", "<f8", 4),
    # a start-up pose has been found since the last reset
    _C("initialised", "bool", "False", "initialised", "u1"),
    # cycles left of the fault-reset hold
    _C("resetting", "int", "0", "resetting", "<u2"),
    # cycles until the next start-up pose attempt
    _C("startup_retry", "int", "0", "startup_retry", "<i2"),
    # the stop in progress is a quick stop (feedback not trusted)
    _C("quick", "bool", "False", "quick", "u1"),
    # a shutdown was requested
    _C("shutdown", "bool", "False", "shutdown", "u1"),
    # per drive: bit j set = on-time miss j cycles ago (intermittent loss)
    _C("miss_window", "list[int]", "[0] * 4", "miss_window", "<u8", 4),
    # the check failing this cycle (Reason), 0 = none; also during a stop
    _C("verdict", "int", "0", "verdict", "<u2"),
    # velocity observer: its pose state (m, m, rad)
    _C("x_obs", "list[float]", "[math.nan] * 3", "x_obs", "<f8", 3),
    # the wrench commanded the cycle before (acts until the next SYNC)
    _C("wrench_prev", "list[float]", "[0.0] * 3", "wrench_prev", "<f8", 3),
    # velocity observer: its disturbance state, the acceleration the model misses (m/s^2, rad/s^2)
    _C("d_obs", "list[float]", "[0.0] * 3", "d_obs", "<f8", 3),
    # -- not logged: message texts, and the trajectories (the log has the trajectory's text;
    # restore plans the move or the trajectory in effect again from traj_phase)
    _C("last_error", "str", '""'),        # what the last failing stage raised
    _C("startup_reason", "str", '""'),    # why the last start-up pose attempt failed
    _C("loaded", "Any", "None"),          # Trajectory waiting for START
    _C("active", "Any", "None"),          # RefTable of the trajectory being followed (phase 2)
    _C("move", "Any", "None"),            # RefTable of the planned move to the start (phase 1)
    _C("rate_slope", "float", "1.0"),     # how fast the time scaling may brake (1/s)
)


def _carried_section() -> list[tuple[str, str] | tuple[str, str, tuple[int]]]:
    return [(c.record, c.dtype, (c.length,)) if c.length else (c.record, c.dtype)
            for c in CARRIED if c.dtype]


RECORD_DTYPE = np.dtype([
    # /cycle: timing
    ("cycle", "<u8"),
    ("t_ns", "<i8"),              # the cycle's deadline on the loop clock (monotonic or fake), ns
    ("wall_ns", "<i8"),           # wall clock at wake, ns since the epoch
    ("lateness_ns", "<i8"),       # wake time - deadline
    ("phase_ns", "<i4", (5,)),    # from wake: SYNC sent, feedback in, estimate, control, RPDO sent
    ("overruns", "<u4"),          # cumulative cycles whose work ran past the next deadline
    ("skipped", "<u4"),           # cumulative periods skipped after overruns
    # inputs of the tick (enough to replay it)
    ("command", "u1"),            # operator command applied this cycle (runtime.events.Command), 0 = none
    ("q1M", "<f8", (4,)),         # measured drive angles, rad
    ("tau_actual", "<f8", (4,)),  # N m, joint side
    ("fresh", "u1", (4,)),        # TPDO1 of this SYNC received
    ("drive_state", "u1", (4,)),  # runtime.io.DriveState
    ("fault_flags", "<u2"),       # bitmask of supervision inputs (runtime.events.Flag)
    # /drives: raw drive words (log only)
    ("counts", "<i4", (4,)),
    ("statusword", "<u2", (4,)),
    ("controlword", "<u2", (4,)),
    ("tau_raw", "<i2", (4,)),
    # outputs and internals of the tick
    ("state", "u1"),              # runtime.events.State
    ("reason", "<u2"),            # safe-stop reason (runtime.events.Reason), 0 = none
    ("request", "u1"),            # runtime.io.DriveRequest sent
    ("missed", "<u2"),            # consecutive cycles with missing feedback
    ("q1M_dot", "<f8", (4,)),     # rad/s used by the estimator
    ("tau_cmd", "<f8", (4,)),     # N m commanded
    # /estimate
    ("x_est", "<f8", (3,)),
    ("xd_est", "<f8", (3,)),
    ("residual", "<f8", (4,)),    # q1M - q1(x_est), rad
    ("residual_n", "<f8"),        # fourth-encoder residual along the null direction of J1^T, counts
    ("dk_iterations", "<i2"),     # Newton iterations (0 for the feedback form)
    ("dk_error", "<f8"),          # |q1M - q1(x)| feedback error norm, rad
    # /reference
    ("traj_t", "<f8"),            # time along the loaded trajectory, s
    ("x_ref", "<f8", (3,)),
    ("xd_ref", "<f8", (3,)),
    ("xdd_ref", "<f8", (3,)),
    # /control
    ("err", "<f8", (3,)),         # x_ref - x_est
    ("wrench", "<f8", (3,)),      # commanded (F_x, F_y, M_psi) in N, N, N m
    ("preload", "<f8"),           # null-space preload lambda, N m
    ("saturated", "u1"),
    ("scale", "<f8"),             # wrench scale applied to fit the torque limits (1 = none)
    ("compute_ns", "<i4"),        # tick compute time
    # ground truth (emulator in-process only; NaN on a real robot)
    ("x_true", "<f8", (3,)),
    *_carried_section(),
], align=False)

RECORD_SIZE = RECORD_DTYPE.itemsize


def empty_record() -> np.ndarray:
    """A zeroed record (shape (), so fields index as rec['x_est'])."""
    rec = np.zeros((), dtype=RECORD_DTYPE)
    rec["x_true"] = np.nan
    return rec


# Fields the tick reads (its inputs) and the fields it computes (compared by `replay --rerun`).
INPUT_FIELDS = ("cycle", "t_ns", "lateness_ns", "command", "q1M", "tau_actual", "fresh", "drive_state",
                "fault_flags", "counts", "statusword")
# the outputs of the cycle alone; the rest of the outputs is the carried state the tick stores
_CYCLE_OUTPUTS = frozenset(("request", "residual", "residual_n", "dk_iterations", "dk_error", "x_ref",
                            "xd_ref", "xdd_ref", "err", "preload", "saturated", "scale"))
_STORED = frozenset(c.record for c in CARRIED if c.record and not c.restore_only)
OUTPUT_FIELDS = tuple(n for n in RECORD_DTYPE.names or () if n in _CYCLE_OUTPUTS or n in _STORED)


# TickIO (one typed attribute per field) and pack_io / unpack_io (one struct call each) are
# generated from RECORD_DTYPE into tickio.py (python -m rtcontrol.runtime.tickio_gen; a test keeps
# them in step): plain typed code that mypy checks and mypyc compiles.
from rtcontrol.runtime.tickio import RECORD_STRUCT, TickIO, pack_io, unpack_io  # noqa: E402

__all__ = ["INPUT_FIELDS", "OUTPUT_FIELDS", "RECORD_DTYPE", "RECORD_SIZE", "RECORD_STRUCT",
           "RECORD_VERSION", "TickIO", "empty_record", "io_to_record", "pack_io", "record_to_io", "unpack_io"]


def io_to_record(io: TickIO) -> np.ndarray:
    buf = bytearray(RECORD_SIZE)
    pack_io(buf, 0, io)
    return np.frombuffer(bytes(buf), dtype=RECORD_DTYPE)[0]


def record_to_io(rec: np.ndarray | np.void, io: TickIO | None = None) -> TickIO:
    out = io if io is not None else TickIO()
    unpack_io(np.asarray(rec, dtype=RECORD_DTYPE).tobytes(), 0, out)
    return out
