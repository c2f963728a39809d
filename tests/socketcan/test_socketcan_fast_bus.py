"""FastSocketcanBus (the loop's SocketCAN bus, drivers/socketcan_fast.py) against python-can's
SocketcanBus through the kernel's vcan: the same frames both ways, filters, timeouts, error frames.
Behaviour only: every receive waits with a timeout in seconds (software-emulated guest)."""

from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.socketcan

RECV_TIMEOUT_S = 10.0
FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "is_fd")


def _frames():
    import can

    return [
        can.Message(arbitration_id=0x080, data=[0x05], is_extended_id=False),
        can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x701, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x1234567, data=[0xAA, 0x55], is_extended_id=True),
        can.Message(arbitration_id=0x201, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE0, is_remote_frame=True, dlc=0, is_extended_id=True),
    ]


def _same(a, b) -> None:
    for name in FIELDS:
        assert getattr(a, name) == getattr(b, name), name
    assert bytes(a.data) == bytes(b.data)


@pytest.fixture
def buses(vcan_channel: str):
    import can

    from rtcontrol.drivers.socketcan_fast import FastSocketcanBus

    fast = FastSocketcanBus(channel=vcan_channel)
    ref = can.Bus(interface="socketcan", channel=vcan_channel)
    ref2 = can.Bus(interface="socketcan", channel=vcan_channel)
    for b in (fast, ref, ref2):
        while b.recv(0.0) is not None:
            pass
    yield fast, ref, ref2
    for b in (fast, ref, ref2):
        b.shutdown()


def test_frames_sent_by_the_fast_bus_arrive_as_python_can_sent_them(buses) -> None:
    fast, ref, ref2 = buses
    for msg in _frames():
        fast.send(msg)
        ref2.send(msg)      # the same frame from python-can's own send, for comparison
        a, b = ref.recv(RECV_TIMEOUT_S), ref.recv(RECV_TIMEOUT_S)
        assert a is not None and b is not None
        _same(a, msg)
        _same(b, msg)


def test_frames_received_by_the_fast_bus_equal_python_cans(buses) -> None:
    fast, ref, ref2 = buses
    t0 = time.time()
    for msg in _frames():
        ref2.send(msg)
        ours, theirs = fast.recv(RECV_TIMEOUT_S), ref.recv(RECV_TIMEOUT_S)
        assert ours is not None and theirs is not None
        _same(ours, theirs)
        _same(ours, msg)
        assert ours.channel == theirs.channel and ours.is_rx == theirs.is_rx
        # both read the kernel's receive stamp of the same frame (host wall clock)
        assert abs(ours.timestamp - theirs.timestamp) < 1e-3
        assert t0 - 1.0 <= ours.timestamp <= time.time() + 1.0


def test_kernel_filters_apply_and_timeouts_return_none(buses) -> None:
    import can

    fast, _ref, ref2 = buses
    fast.set_filters([{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}])
    ref2.send(can.Message(arbitration_id=0x182, data=b"\x01", is_extended_id=False))
    ref2.send(can.Message(arbitration_id=0x181, data=b"\x02", is_extended_id=False))
    got = fast.recv(RECV_TIMEOUT_S)
    assert got is not None and got.arbitration_id == 0x181 and bytes(got.data) == b"\x02"
    t = time.monotonic()
    assert fast.recv(0.05) is None
    assert time.monotonic() - t >= 0.05          # never gives up before its timeout
    assert fast.recv(0.0) is None


def test_error_frames_reach_the_fast_bus(buses) -> None:
    """Error frames pass the error mask python-can sets (the transport's bus-off detection reads
    them); on vcan a raw socket may inject one."""
    import can

    fast, ref, ref2 = buses
    err = can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8), is_extended_id=False)
    ref2.send(err)
    ours, theirs = fast.recv(RECV_TIMEOUT_S), ref.recv(RECV_TIMEOUT_S)
    assert theirs is not None and theirs.is_error_frame
    assert ours is not None
    _same(ours, theirs)
