"""FastSocketcanBus's framing against python-can's own SocketCAN functions (no socket needed:
this kernel has no AF_CAN; the socket path runs in tests/socketcan/test_socketcan_fast_bus.py)."""

from __future__ import annotations

import struct

import can
from can.interfaces.socketcan import constants as k
from can.interfaces.socketcan import socketcan as pc
from hypothesis import example, given
from hypothesis import strategies as st

from rtcontrol.drivers.socketcan_fast import pack_frame, unpack_frame

FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "data",
          "is_fd", "is_rx", "bitrate_switch", "error_state_indicator", "timestamp")


@st.composite
def classic_messages(draw):
    extended = draw(st.booleans())
    remote = draw(st.booleans())
    error = draw(st.booleans())
    cob = draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF))
    if remote:
        dlc = draw(st.integers(0, 8))
        data = b""
    else:
        data = draw(st.binary(max_size=8))
        dlc = len(data)
    return can.Message(arbitration_id=cob, is_extended_id=extended, is_remote_frame=remote,
                       is_error_frame=error, dlc=dlc, data=data, check=False)


@given(classic_messages())
def test_pack_is_python_cans_frame_byte_for_byte(msg):
    assert pack_frame(msg) == pc.build_can_frame(msg)


def _python_can_parse(frame: bytes, stamp: float, is_rx: bool) -> can.Message:
    """capture_message's construction of a Message from the bytes the kernel delivers."""
    can_id, dlc, flags, data = pc.dissect_can_frame(frame)
    extended = bool(can_id & k.CAN_EFF_FLAG)
    return can.Message(timestamp=stamp, channel=None,
                       arbitration_id=can_id & (0x1FFFFFFF if extended else 0x7FF),
                       is_extended_id=extended, is_remote_frame=bool(can_id & k.CAN_RTR_FLAG),
                       is_error_frame=bool(can_id & k.CAN_ERR_FLAG), is_fd=False, is_rx=is_rx,
                       bitrate_switch=bool(flags & k.CANFD_BRS),
                       error_state_indicator=bool(flags & k.CANFD_ESI), dlc=dlc, data=data)


@given(can_id=st.integers(0, 2**32 - 1), length=st.integers(0, 8), len8=st.integers(0, 15),
       pad=st.integers(0, 255), data=st.binary(min_size=8, max_size=8), is_rx=st.booleans(),
       stamp=st.floats(0, 2e9, allow_nan=False))
@example(can_id=k.CAN_RTR_FLAG | 0x201, length=4, len8=4, pad=0, data=b"\x01" * 8, is_rx=True, stamp=1.0)
@example(can_id=k.CAN_EFF_FLAG | k.CAN_ERR_FLAG | 0x1FFFFFFF, length=8, len8=12, pad=7, data=bytes(8),
         is_rx=False, stamp=0.0)
def test_unpack_equals_python_cans_parse(can_id, length, len8, pad, data, is_rx, stamp):
    """Any 16 bytes the kernel may hand over (any flags, len8_dlc values, padding) give the
    message python-can would build."""
    frame = struct.pack("=IBBBB8s", can_id, length, pad, pad, len8, data)
    ours = unpack_frame(memoryview(bytearray(frame)), stamp, is_rx)
    ref = _python_can_parse(frame, stamp, is_rx)
    for name in FIELDS:
        assert getattr(ours, name) == getattr(ref, name), name
    assert ours.equals(ref)


def test_unpacked_message_is_independent_of_the_receive_buffer():
    buf = bytearray(pc.build_can_frame(can.Message(arbitration_id=0x181, data=b"\x01\x02\x03",
                                                   is_extended_id=False)))
    msg = unpack_frame(memoryview(buf), 1.0, True)
    buf[8:16] = b"\xff" * 8
    assert bytes(msg.data) == b"\x01\x02\x03"
