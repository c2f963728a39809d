"""A DriveTransport that does no I/O: four ideal drives that hold a fixed position.

For `rtcontrol check-latency`, which measures the real loop (its clock, its tick, its record
hand-off) without a bus, and for loop tests that need a transport but no frames. Every TPDO is
"received" on time, the positions never change, and the CiA 402 power state follows the requested
transitions one step per cycle (0x06 -> 0x07 -> 0x0F), as a drive confirms each controlword at the
next SYNC, so the tick can run its enabled (holding) path too.
"""

from __future__ import annotations

from collections.abc import Sequence

from rtcontrol.runtime.io import DriveRequest, DriveState, Feedback

# CiA 402 statusword patterns (bit 9 "remote" set, as drives under fieldbus control report it)
STATUSWORD = {
    DriveState.SWITCH_ON_DISABLED: 0x0240,
    DriveState.READY_TO_SWITCH_ON: 0x0221,
    DriveState.SWITCHED_ON: 0x0223,
    DriveState.OPERATION_ENABLED: 0x0227,
    DriveState.QUICK_STOP_ACTIVE: 0x0207,
}

_ENABLE_STEPS = {  # state -> (controlword sent, next state once confirmed)
    DriveState.SWITCH_ON_DISABLED: (0x0006, DriveState.READY_TO_SWITCH_ON),
    DriveState.READY_TO_SWITCH_ON: (0x0007, DriveState.SWITCHED_ON),
    DriveState.SWITCHED_ON: (0x000F, DriveState.OPERATION_ENABLED),
    DriveState.OPERATION_ENABLED: (0x000F, DriveState.OPERATION_ENABLED),
}


class NullTransport:
    """Four drives at joint angles `q` (rad); `rated_torque_joint` (N m) scales tau_raw (per mille),
    0 leaves it at zero."""

    def __init__(self, q: Sequence[float], rated_torque_joint: float = 0.0) -> None:
        if len(q) != 4:
            raise ValueError(f"NullTransport needs 4 joint angles, got {len(q)}")
        self.q = [float(v) for v in q]
        self.rated_torque_joint = float(rated_torque_joint)
        self.state = [DriveState.SWITCH_ON_DISABLED] * 4
        self._next_state = list(self.state)
        self.sync_counter = 0
        self.cycles = 0
        self.closed = False

    def start_cycle(self, cycle: int, t_ns: int) -> None:
        # SYNC: the drives latch what was sent in the previous cycle
        self.state = list(self._next_state)
        self.sync_counter = self.sync_counter % 16 + 1
        self.cycles += 1

    def collect(self, deadline_ns: int, fb: Feedback) -> None:
        for i in range(4):
            fb.q[i] = self.q[i]
            fb.tau_actual[i] = 0.0
            fb.counts[i] = 0
            fb.state[i] = int(self.state[i])
            fb.statusword[i] = STATUSWORD[self.state[i]]
            fb.fresh[i] = True
        fb.sync_counter = self.sync_counter

    def send(self, tau: list[float], request: DriveRequest, fb: Feedback) -> None:
        for i in range(4):
            state = self.state[i]
            if request == DriveRequest.ENABLE:
                controlword, nxt = _ENABLE_STEPS.get(state, (0x0006, DriveState.READY_TO_SWITCH_ON))
            elif request == DriveRequest.QUICK_STOP:
                controlword, nxt = 0x0002, DriveState.SWITCH_ON_DISABLED
            elif request == DriveRequest.FAULT_RESET:
                controlword, nxt = 0x0080, DriveState.SWITCH_ON_DISABLED
            else:
                controlword, nxt = 0x0000, DriveState.SWITCH_ON_DISABLED
            self._next_state[i] = nxt
            enabled = state == DriveState.OPERATION_ENABLED
            fb.controlword[i] = controlword
            if enabled and self.rated_torque_joint > 0.0:
                fb.tau_raw[i] = max(-32768, min(32767, round(tau[i] * 1000.0 / self.rated_torque_joint)))
            else:
                fb.tau_raw[i] = 0

    def close(self) -> None:
        self.closed = True
