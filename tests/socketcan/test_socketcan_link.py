"""The kernel's SocketCAN stack as the controller uses it: python-can's socketcan interface on vcan.

These tests check behaviour, never timing: under software emulation a frame round trip takes
1-100 ms, so every receive waits with a timeout in seconds.
"""

from __future__ import annotations

import os
import socket

import pytest

pytestmark = pytest.mark.socketcan

RECV_TIMEOUT_S = 10.0
SO_RCVBUFFORCE = 33  # asm-generic/socket.h; Python's socket module does not define it


def _open(channel: str, **kwargs):
    import can

    return can.Bus(interface="socketcan", channel=channel, receive_own_messages=False, **kwargs)


def test_frames_cross_the_kernel_between_two_sockets(vcan_channel: str) -> None:
    import can

    with _open(vcan_channel) as tx, _open(vcan_channel) as rx:
        sent = [
            can.Message(arbitration_id=0x080, data=[0x05], is_extended_id=False),
            can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
            can.Message(arbitration_id=0x1234567, data=[0xAA, 0x55], is_extended_id=True),
            can.Message(arbitration_id=0x201, is_remote_frame=True, dlc=4, is_extended_id=False),
        ]
        for msg in sent:
            tx.send(msg)
        got = []
        for _ in sent:
            msg = rx.recv(RECV_TIMEOUT_S)
            assert msg is not None, f"frame lost on {vcan_channel}; received so far: {got}"
            got.append(msg)
    # A single sender on one interface keeps its order.
    for want, have in zip(sent, got, strict=True):
        assert have.arbitration_id == want.arbitration_id
        assert have.is_extended_id == want.is_extended_id
        assert have.is_remote_frame == want.is_remote_frame
        assert have.dlc == want.dlc
        if not want.is_remote_frame:
            assert bytes(have.data) == bytes(want.data)


def test_kernel_filter_passes_only_the_listed_standard_ids(vcan_channel: str) -> None:
    import can

    filters = [{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}]
    with _open(vcan_channel) as tx, _open(vcan_channel, can_filters=filters) as rx:
        tx.send(can.Message(arbitration_id=0x182, data=[1], is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x181, data=[1], is_extended_id=True))
        tx.send(can.Message(arbitration_id=0x181, data=[2], is_extended_id=False))
        msg = rx.recv(RECV_TIMEOUT_S)
        assert msg is not None
        assert (msg.arbitration_id, msg.is_extended_id, bytes(msg.data)) == (0x181, False, b"\x02")


def test_receive_buffer_is_raised_and_read_back(vcan_channel: str) -> None:
    # Linux doubles the requested value for its own bookkeeping (socket(7)); SO_RCVBUF is capped by
    # net.core.rmem_max, SO_RCVBUFFORCE (needs CAP_NET_ADMIN) is not.
    requested = 4 * 1024 * 1024
    rmem_max = int(open("/proc/sys/net/core/rmem_max").read())
    with _open(vcan_channel) as bus:
        sock = bus.socket
        before = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, requested)
            expected = 2 * requested
        except PermissionError:
            if os.geteuid() == 0:
                raise
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, requested)
            expected = 2 * min(requested, rmem_max)
        after = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    assert after == expected
    if expected > before:
        assert after > before
