"""The fixed-size per-cycle record the loop hands to the logger.

One numpy structured dtype, packed little-endian, so the loop copies a few hundred bytes into a
shared-memory slot and the writer process does all encoding. The field list is the log's
contract: the MCAP channels (`/cycle`, `/drives`, `/estimate`, `/reference`, `/control`) are
views of it. Everything the tick needs to be replayed (its inputs) is in here too.
"""

from __future__ import annotations

import numpy as np

RECORD_VERSION = 1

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
    # tick state carried from cycle to cycle (so any record restores the tick: the file snapshot)
    ("traj_rate", "<f8"),         # time-scaling rate of the reference (1 = nominal, 0 = stopped)
    ("traj_phase", "u1"),         # 0 none, 1 move-to-start, 2 trajectory
    ("x_hold", "<f8", (3,)),      # pose held when not moving
    ("state_cycles", "<u4"),      # cycles spent in the current state
    ("sat_cycles", "<u4"),        # consecutive cycles with saturated torques
    ("missed_on_time", "<u2"),    # of the consecutive misses, those in cycles the loop woke on time
    ("q_used", "<f8", (4,)),      # drive angles the estimator used (predicted where a frame was missing)
    ("initialised", "u1"),        # a start-up pose has been found since the last reset
    ("resetting", "<u2"),         # cycles left of the fault-reset hold
    ("startup_retry", "<i2"),     # cycles until the next start-up pose attempt
    ("quick", "u1"),              # the stop in progress is a quick stop (feedback not trusted)
    ("shutdown", "u1"),           # a shutdown was requested
    ("miss_window", "<u8", (4,)), # per drive: bit j set = on-time miss j cycles ago (intermittent loss)
    ("verdict", "<u2"),           # the check failing this cycle (Reason), 0 = none; also during a stop
    ("x_obs", "<f8", (3,)),       # velocity observer: its pose state (m, m, rad)
    ("wrench_prev", "<f8", (3,)), # the wrench commanded the cycle before (acts until the next SYNC)
    ("d_obs", "<f8", (3,)),       # velocity observer: its disturbance state (m/s^2, m/s^2, rad/s^2)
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
OUTPUT_FIELDS = ("state", "reason", "request", "missed", "q1M_dot", "tau_cmd", "x_est", "xd_est",
                 "residual", "residual_n", "dk_iterations", "dk_error", "traj_t", "x_ref", "xd_ref",
                 "xdd_ref", "err", "wrench", "preload", "saturated", "scale", "traj_rate",
                 "traj_phase", "x_hold", "state_cycles", "sat_cycles", "missed_on_time", "q_used",
                 "initialised", "resetting", "startup_retry", "quick", "shutdown", "miss_window",
                 "verdict", "x_obs", "wrench_prev", "d_obs")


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
