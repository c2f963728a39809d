"""Where the emulator's time per period goes, stage by stage (benchmarks; off unless installed).

`Emulator.stage_cost_ns = StageClock()` before start: every frame handled charges the time since
the previous mark to the stage just done (timers, the SYNC's phases, frame building, the bus
send, the other frames), and the SYNC that closes a period appends the period's sum per stage to
`samples`. The marks read the clock about 25 times per period (a few microseconds in all), so the
stages add up to a little more than the period timed without them.
"""

from __future__ import annotations

import time

TIMERS = 0          # the drives' timers and delayed TPDOs due (poll, before every frame)
SYNC_ACCEPT = 1     # SYNC length checks, the late-SYNC catch-up and the fault script
SAMPLE = 2          # the mechanism's joint state and the four encoders sampled
TPDO_ENCODE = 3     # the TPDOs due: values read and packed
FRAME = 4           # python-can Message objects built
BUS_SEND = 5        # bus.send (python-can: the virtual bus copies each frame per receiver)
RPDO_LATCH = 6      # the RPDOs received since the last SYNC decoded and applied, torques set
POSE = 7            # the true pose recorded (history, truth file)
PHYSICS = 8         # the mechanism integrated to the next SYNC
OTHER_FRAMES = 9    # every other frame: RPDOs (checked and held), SDO, NMT, heartbeats
NOTIFY = 10         # waking threads waiting for the SYNC or the frame

NAMES = ("timers", "SYNC accept + faults", "sample encoders", "TPDO encode", "Message build",
         "bus.send", "RPDO latch + torque", "pose record", "physics (mechanism.step)",
         "other frames (4 RPDO1)", "notify waiters")


class StageClock:
    """Nanoseconds per stage per period: `samples[stage]` gets one value per closed period."""

    def __init__(self) -> None:
        self.samples: list[list[int]] = [[] for _ in NAMES]
        self._acc = [0] * len(NAMES)
        self._last = 0

    def start(self) -> None:
        self._last = time.perf_counter_ns()

    def mark(self, stage: int) -> None:
        now = time.perf_counter_ns()
        self._acc[stage] += now - self._last
        self._last = now

    def close_period(self) -> None:
        acc = self._acc
        for i, s in enumerate(self.samples):
            s.append(acc[i])
            acc[i] = 0
