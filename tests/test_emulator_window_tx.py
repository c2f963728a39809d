"""Over SocketCAN the emulator's process may be held up (a starved guest) past a SYNC's window
before it sends a delayed answer (late_response); a drive never sends a synchronous PDO after
its window, so the emulator drops it rather than put a frame on the bus that the kernel stamps
past the window. (An answer due at once is sent however late the SYNC was read.)

The kernel's stamps exist only on SocketCAN (tests/socketcan run the real thing); here the rule
itself runs on python-can's virtual bus with the emulator told its bus stamps like the kernel
(`_kernel_stamps`, the one stand-in)."""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path

import can

from rtcontrol.core.geometry import RobotParams
from rtcontrol.drivers.emulator import Emulator, EmulatorConfig
from rtcontrol.drivers.emulator.emulator import _kernel_stamped

ROOT = Path(__file__).resolve().parents[1]
PARAMS = RobotParams.from_dict(tomllib.loads((ROOT / "configs" / "robot.toml").read_text()))
_channels = itertools.count()


def _frames(bus: can.BusABC) -> list[int]:
    out = []
    while (m := bus.recv(0.2)) is not None:
        out.append(m.arbitration_id)
    return out


def test_a_late_answer_past_its_window_is_not_sent_when_the_bus_stamps_like_the_kernel():
    ch = f"window-tx-{next(_channels)}"
    t = [5_000_000_000]
    emu = Emulator(PARAMS, EmulatorConfig(power_on_offset=(0, 0, 0, 0)),
                   lambda: can.Bus(interface="virtual", channel=ch), clock=lambda: t[0])
    emu.start()
    rx = can.Bus(interface="virtual", channel=ch)
    try:
        assert not emu._kernel_stamps          # a virtual bus: frames keep the drive's own stamps
        emu._kernel_stamps = True
        while rx.recv(0.05) is not None:
            pass
        now = t[0]
        emu._pending = [(now - 10, 0x181, bytes(8), now - 1),    # window over: dropped
                        (now - 10, 0x182, bytes(8), now + 5),    # still inside: sent
                        (now - 10, 0x183, bytes(8), 0)]          # no window: sent
        emu._send_due(now, sending_now=True)
        assert sorted(_frames(rx)) == [0x182, 0x183]
        assert emu.window_tx_drops == 1 and emu._pending == []
        # lockstep's serve_due sends as of the frame's own time: nothing is dropped there
        emu._pending = [(now - 10, 0x184, bytes(8), now - 1)]
        emu.serve_due(now)
        assert _frames(rx) == [0x184] and emu.window_tx_drops == 1
    finally:
        rx.shutdown()
        emu.stop()


def test_only_socketcan_buses_count_as_kernel_stamped():
    bus = can.Bus(interface="virtual", channel=f"window-tx-{next(_channels)}")
    try:
        assert not _kernel_stamped(bus)
    finally:
        bus.shutdown()
    from can.interfaces.socketcan import SocketcanBus

    from rtcontrol.drivers.socketcan_fast import FastSocketcanBus

    assert issubclass(FastSocketcanBus, SocketcanBus)
