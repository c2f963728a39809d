"""Event and safe-stop reason codes: small integers on the hot path, text only in the writer.

The loop hands (cycle, t_ns, level, code, node, value) tuples to the recorder; the log writer turns
them into `foxglove.Log` messages with the text below.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag


class Level(IntEnum):
    """foxglove.Log levels."""

    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


class State(IntEnum):
    """Controller state (the tick's mode)."""

    IDLE = 0          # drives disabled, zero torque, estimating
    ENABLING = 1      # CiA 402 enable sequence in progress
    HOLDING = 2       # enabled, holding the current pose
    MOVING = 3        # following the loaded trajectory (or a move-to-start)
    PAUSED = 4        # trajectory paused, holding
    STOPPING = 5      # staged safe stop: braking in operational space
    DISABLING = 6     # holding at rest before disable / quick stop in progress
    SAFE_STOPPED = 7  # drives disabled after a fault or stop; needs reset


class Command(IntEnum):
    """Operator commands to the tick (record field `command`, 0 = none)."""

    NONE = 0
    ENABLE = 1
    START = 2
    PAUSE = 3
    RESUME = 4
    STOP = 5
    RESET = 6
    DISABLE = 7
    LOAD = 8
    SHUTDOWN = 9     # SIGTERM / SIGINT: staged safe stop, then the loop ends
    JOG = 10         # jog at the velocity in record field `jog_request`, renewed within the deadman


class Flag(IntFlag):
    """Supervision inputs of the tick (record field `fault_flags`)."""

    EMCY = 1
    HEARTBEAT = 2
    BUS_OFF = 4
    TX_ERRORS = 8
    ENABLE_FAILED = 16
    STALL = 32


class Reason(IntEnum):
    """Why a safe stop happened (0 = none)."""

    NONE = 0
    OPERATOR_STOP = 1
    SIGNAL = 2
    FEEDBACK_LOST = 3        # TPDO missing beyond max_missed_feedback
    EMCY_FAULT = 4
    DRIVE_FAULT = 5          # statusword fault bit / FAULT state
    HEARTBEAT_LOST = 6
    BUS_OFF = 7
    TX_ERRORS = 8            # ENOBUFS or other send failures beyond a count
    DK_RESIDUAL = 9          # fourth-encoder residual above threshold (encoder fault or slip)
    DK_FAILURE = 10          # estimate invalid (unreachable, singular, NaN)
    WORKSPACE = 11           # estimate outside the workspace box
    SINGULARITY = 12         # margin to a singularity violated
    FOLLOWING_ERROR = 13
    VELOCITY_LIMIT = 14
    TORQUE_RATE = 15
    SATURATION = 16          # torque saturation held too long
    STALL = 17               # the loop itself stalled beyond max_stall_s
    ENABLE_TIMEOUT = 18      # a CiA 402 enable step was not confirmed in time
    DRIVE_DISABLED = 19      # a drive left OPERATION_ENABLED on its own (e.g. STO, quick stop)
    NON_FINITE = 20          # a computed torque was NaN or infinite (never sent)
    STAGE_ERROR = 21         # a stage of the control cycle raised an exception


REASON_TEXT = {
    Reason.NONE: "none",
    Reason.OPERATOR_STOP: "operator stop",
    Reason.SIGNAL: "shutdown (signal SIGTERM/SIGINT or stop request)",
    Reason.FEEDBACK_LOST: "feedback lost",
    Reason.EMCY_FAULT: "drive EMCY fault",
    Reason.DRIVE_FAULT: "drive fault (statusword)",
    Reason.HEARTBEAT_LOST: "drive heartbeat lost",
    Reason.BUS_OFF: "CAN bus-off / controller problem",
    Reason.TX_ERRORS: "CAN transmit errors",
    Reason.DK_RESIDUAL: "fourth-encoder residual too large (encoder fault or slip)",
    Reason.DK_FAILURE: "direct kinematics failed",
    Reason.WORKSPACE: "pose outside the workspace",
    Reason.SINGULARITY: "too close to a singularity",
    Reason.FOLLOWING_ERROR: "following error too large",
    Reason.VELOCITY_LIMIT: "velocity limit exceeded",
    Reason.TORQUE_RATE: "torque rate limit exceeded",
    Reason.SATURATION: "torque saturation held too long",
    Reason.STALL: "control loop stalled",
    Reason.ENABLE_TIMEOUT: "drive enable step timed out",
    Reason.DRIVE_DISABLED: "a drive left operation enabled",
    Reason.NON_FINITE: "torque command not finite (NaN or infinite), not sent",
    Reason.STAGE_ERROR: "internal error in a stage of the control cycle",
}


class EventCode(IntEnum):
    STATE_CHANGE = 1         # value = new State
    SAFE_STOP = 2            # value = Reason
    COMMAND_ACCEPTED = 3     # value = Command
    COMMAND_REFUSED = 4      # value = Command
    MISSED_FEEDBACK = 5      # node = drive, value = consecutive misses
    OVERRUN = 6              # value = periods skipped
    EMCY = 7                 # node, value = error code
    EMCY_RESET = 8           # node
    TRAJECTORY_STARTED = 9
    TRAJECTORY_DONE = 10
    ENABLED = 11
    DISABLED = 12
    VERDICT = 13             # value = Reason: a check failed while a stop was already under way
    STAGE_ERROR = 14         # value = stage of the cycle that raised (runtime.tick.Stage)
    JOG_STARTED = 15
    JOG_DEADMAN = 16         # the jog request was not renewed in time: braking to rest
    JOG_LIMITED = 17         # value = check (core.trajectory_check POSE_*) the jog brakes before
    JOG_DONE = 18


EVENT_TEXT = {
    EventCode.STATE_CHANGE: "state -> {state}",
    EventCode.SAFE_STOP: "safe stop: {reason}",
    EventCode.COMMAND_ACCEPTED: "command accepted: {command}",
    EventCode.COMMAND_REFUSED: "command refused: {command}",
    EventCode.MISSED_FEEDBACK: "drive {node}: TPDO1 missing ({value} cycles)",
    EventCode.OVERRUN: "overrun: {value} period(s) skipped",
    EventCode.EMCY: "drive {node}: EMCY 0x{value:04X}",
    EventCode.EMCY_RESET: "drive {node}: EMCY error reset",
    EventCode.TRAJECTORY_STARTED: "trajectory started",
    EventCode.TRAJECTORY_DONE: "trajectory done, holding",
    EventCode.ENABLED: "drives enabled",
    EventCode.DISABLED: "drives disabled",
    EventCode.VERDICT: "during the stop: {reason}",
    EventCode.STAGE_ERROR: "control cycle stage {value} raised an error: quick stop",
    EventCode.JOG_STARTED: "jog started",
    EventCode.JOG_DEADMAN: "jog not renewed within the deadman window: braking to rest",
    EventCode.JOG_LIMITED: "jog braking before a limit ahead: {limit}",
    EventCode.JOG_DONE: "jog done, holding",
}
