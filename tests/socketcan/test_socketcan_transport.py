"""CanTransport in lockstep over the kernel's SocketCAN (vcan): enable sequence, the kernel's
CAN filters, the raised receive buffer. The Rig is the virtual-bus one of tests/test_transport.py,
opened through open_bus on interface socketcan (FastSocketcanBus)."""

from __future__ import annotations

import pytest
from test_transport import Rig

from rtcontrol.runtime.io import DriveRequest, DriveState

pytestmark = pytest.mark.socketcan


def test_socketcan_lockstep_enable_filters_and_buffer(vcan_channel):
    r = Rig(channel=vcan_channel, interface="socketcan", lockstep_grace_ms=10_000)
    try:
        assert r.info.receive_buffer_requested == 8 * 1024 * 1024
        assert r.info.receive_buffer_forced or r.info.warnings   # capped by rmem_max: said so
        fb = r.cycle()
        assert fb.fresh == [True] * 4
        seq = [list(r.cycle(DriveRequest.ENABLE).controlword)[0] for _ in range(4)]
        assert seq == [0x06, 0x07, 0x0F, 0x0F] and r.fb.state == [DriveState.OPERATION_ENABLED] * 4
        r.drives.frame(0x123, b"\x01")                           # dropped by the kernel filter
        r.drives.frame(0x181, bytes(8), ext=True)                 # extended: dropped by the filter
        r.drives.frame(0x181, b"", is_remote_frame=True, dlc=8)   # passes the id filter: counted
        fb = r.cycle(DriveRequest.ENABLE)
        assert fb.foreign_frames == 1 and fb.fresh == [True] * 4
        assert r.drives.syncs[-1] == bytes([6])
    finally:
        r.close()
