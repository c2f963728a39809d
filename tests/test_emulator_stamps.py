"""Frame stamps of the in-process emulator while the loop's thread serves delayed frames.

In lockstep the loop's thread calls `Emulator.serve_due` (delayed TPDOs due before the feedback
deadline) while the emulator's thread may still be answering the SYNC. Every frame must carry the
time its drive sends it: the SYNC's time for an on-time TPDO, SYNC + delay for a late one,
whichever thread puts it on the bus and however the two interleave. The interleaving is forced
to be fine-grained (a switch interval of a microsecond) and the loop's thread serves without
pause, up to a horizon that sweeps over the period, so a stamp kept in state shared by the two
threads would be overwritten (1500 SYNCs: such a stamp fails this test in every run tried).
"""

from __future__ import annotations

import itertools
import math
import sys
import threading
import tomllib
from pathlib import Path

import can

from rtcontrol.core.geometry import RobotParams
from rtcontrol.drivers.emulator import Emulator, EmulatorConfig
from rtcontrol.drivers.emulator.faults import FaultSpec

ROOT = Path(__file__).resolve().parents[1]
PARAMS = RobotParams.from_dict(tomllib.loads((ROOT / "configs" / "robot.toml").read_text()))
TS_NS = 2_000_000
LATE_NS = 1_500_000
_channels = itertools.count()


class StillMechanism:
    """The platform at rest: the encoders read zero (only the frames' stamps matter here)."""

    def __init__(self) -> None:
        self.X = [0.0] * 3
        self.Xd = [0.0] * 3
        self.q = [0.0] * 4
        self.qd = [0.0] * 4

    def step(self, tau: list[float], dt: float) -> None:
        pass

    def set_state(self, X: list[float], Xd: list[float]) -> None:
        pass


def test_concurrent_serve_due_never_changes_the_stamp_of_a_frame_being_sent():
    ch = f"stamps-{next(_channels)}"
    t = [7_000_000_000]
    syncs = 1500
    # node 1 answers late at every SYNC from the 2nd on; nodes 2-4 answer at the SYNC
    emu = Emulator(PARAMS, EmulatorConfig(power_on_offset=(0, 0, 0, 0)),
                   lambda: can.Bus(interface="virtual", channel=ch), clock=lambda: t[0],
                   faults=[FaultSpec("late_response", node=1, cycle=2, cycles=syncs,
                                     params={"delay_us": LATE_NS // 1000})],
                   mechanism_factory=lambda p, X0, Xd0: StillMechanism(), tx_stamps="clock")
    emu.start()
    bus = can.Bus(interface="virtual", channel=ch)
    stop = threading.Event()

    def loop_thread() -> None:
        # the horizon sweeps over the period, so the late frame is taken at varying moments of
        # the emulator's SYNC processing (as the loop's feedback deadline falls where it falls)
        for x in itertools.cycle(range(0, TS_NS, 7_000)):
            if stop.is_set():
                return
            emu.serve_due(t[0] + x)

    old_interval = sys.getswitchinterval()
    server = threading.Thread(target=loop_thread, daemon=True)
    try:
        n = emu.frames_rx
        bus.send(can.Message(arbitration_id=0x000, data=bytes([0x01, 0x00]), is_extended_id=False))
        assert emu.wait_received(n + 1, 10.0)
        while bus.recv(0) is not None:
            pass
        sys.setswitchinterval(1e-6)
        server.start()
        sync_time: dict[int, int] = {}
        got: list[tuple[int, float]] = []
        for k in range(1, syncs + 1):
            sync_time[k] = t[0]
            bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
            assert emu.wait_answered(k, 10.0)
            while (m := bus.recv(0.0)) is not None:
                if 0x181 <= m.arbitration_id <= 0x184:
                    got.append((m.arbitration_id - 0x180, m.timestamp))
            t[0] += TS_NS
        t[0] += TS_NS
        emu.serve_due(t[0])
        stop.set()
        server.join(5.0)
        while (m := bus.recv(0.05)) is not None:
            if 0x181 <= m.arbitration_id <= 0x184:
                got.append((m.arbitration_id - 0x180, m.timestamp))
    finally:
        stop.set()
        sys.setswitchinterval(old_interval)
        bus.shutdown()
        emu.stop()
    # nodes 2-4: the SYNC's time; node 1: SYNC 1's time, then SYNC time + the delay
    on_time = {sync_time[k] * 1e-9 for k in sync_time}
    late = {sync_time[1] * 1e-9} | {sync_time[k] * 1e-9 + LATE_NS * 1e-9 for k in sync_time if k >= 2}
    wrong = []
    per_node = {n: 0 for n in (1, 2, 3, 4)}
    for node, stamp in got:
        per_node[node] += 1
        allowed = late if node == 1 else on_time
        if not any(math.isclose(stamp, s, rel_tol=0.0, abs_tol=1e-9) for s in allowed):
            wrong.append((node, stamp))
    assert per_node == {1: syncs, 2: syncs, 3: syncs, 4: syncs}
    assert not wrong, f"{len(wrong)} frames stamped with another frame's time, e.g. {wrong[:3]}"
