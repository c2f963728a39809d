"""The hardware interface the loop drives (cf. ros2_control's hardware interface).

`drivers/` implements `DriveTransport` for CANopen CiA 402 drives on any python-can bus; the loop
and the tick see only SI values and the decoded drive state defined here. Nothing in `runtime/`
imports `drivers/`: the transport is injected.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol


class DriveState(IntEnum):
    """CiA 402 power state machine, decoded from the statusword."""

    UNKNOWN = 0
    NOT_READY_TO_SWITCH_ON = 1
    SWITCH_ON_DISABLED = 2
    READY_TO_SWITCH_ON = 3
    SWITCHED_ON = 4
    OPERATION_ENABLED = 5
    QUICK_STOP_ACTIVE = 6
    FAULT_REACTION_ACTIVE = 7
    FAULT = 8


class DriveRequest(IntEnum):
    """What the tick asks of all four drives; the transport turns it into controlwords
    (CiA 402 sequence 0x06 -> 0x07 -> 0x0F on statusword confirmation, each step timed)."""

    DISABLE = 0       # shutdown (0x06) then disable voltage (0x00) once torque is zero
    ENABLE = 1        # advance to OPERATION_ENABLED
    QUICK_STOP = 2    # 0x02, then disable
    FAULT_RESET = 3   # rising edge of controlword bit 7 (after NMT reset-communication for comm faults)


@dataclass(slots=True)
class Feedback:
    """One cycle's inputs from the drives, filled in place by the transport (no allocation).

    Raw drive units (`counts`, `tau_raw`, words) are carried for the log only; the tick uses SI.
    """

    q: list[float] = field(default_factory=lambda: [0.0] * 4)            # rad, unwrapped, joint side
    tau_actual: list[float] = field(default_factory=lambda: [0.0] * 4)   # N m, joint side
    counts: list[int] = field(default_factory=lambda: [0] * 4)           # 0x6064 as received
    statusword: list[int] = field(default_factory=lambda: [0] * 4)
    controlword: list[int] = field(default_factory=lambda: [0] * 4)      # last sent
    tau_raw: list[int] = field(default_factory=lambda: [0] * 4)          # last sent 0x6071 (per mille)
    state: list[int] = field(default_factory=lambda: [0] * 4)            # DriveState
    fresh: list[bool] = field(default_factory=lambda: [False] * 4)       # TPDO1 of this SYNC arrived
    sync_counter: int = 0
    # supervision, cumulative counters and latched flags set by the transport
    emcy_fault: list[int] = field(default_factory=lambda: [0] * 4)       # active fault EMCY code, 0 = none
    emcy_count: int = 0
    heartbeat_lost: list[bool] = field(default_factory=lambda: [False] * 4)
    bus_off: bool = False
    error_frames: int = 0
    foreign_frames: int = 0
    tx_errors: int = 0                   # ENOBUFS and other send failures
    enable_failed: bool = False          # an enable step timed out (transport reports, tick reacts)
    enable_timeout_node: int = 0


class DriveTransport(Protocol):
    """Cyclic I/O of the four drives. Every method is called from the loop thread only."""

    def start_cycle(self, cycle: int, t_ns: int) -> None:
        """Send SYNC (with counter) and, when due, the controller heartbeat."""

    def collect(self, deadline_ns: int, fb: Feedback) -> None:
        """Receive until all four TPDO1 of this SYNC are in or the deadline (monotonic ns) passes;
        update `fb` in place, including supervision flags from EMCY, heartbeat and error frames."""

    def send(self, tau: list[float], request: DriveRequest, fb: Feedback) -> None:
        """Encode joint torques (N m) as RPDO1 with the controlword for `request`; record what was
        sent in fb.controlword / fb.tau_raw."""

    def close(self) -> None:
        """Stop cyclic traffic (no more SYNC or heartbeat)."""
