"""python-can's SocketCAN bus with a cheaper send and receive for classic frames.

python-can opens and configures the socket (binding, loopback, error-frame mask, nanosecond
stamps, kernel filters, shutdown); only the two calls the loop makes every period are replaced.
python-can's `send` logs twice, reads the clock, builds the frame through a chain of helpers and
polls the socket with `select` before writing; its `recv` goes through `BusABC.recv`'s loop,
`select`, `recvmsg` and a checked `Message` construction. Here: one `struct.pack` and one
non-blocking `send`; one non-blocking `recvmsg`, `select` only when there is time to wait, and
the message built without argument checks (`frames.data_frame`'s way). The emulator's process
keeps python-can's own bus, so the two ends of the wire do not share this framing code. Same
results as python-can's for every classic frame, including error, remote and extended frames;
CAN FD frames (72-byte reads) go to python-can's own parser.
"""

from __future__ import annotations

import errno
import select
import socket
import struct
import time
from typing import Any

import can
from can.interfaces.socketcan import constants as k
from can.interfaces.socketcan import socketcan as pc

from .frames import FrameMessage

CAN_MTU = 16
_HEADER = struct.Struct("=IBB1xB")         # can_id, len, flags (FD), len8_dlc
_FRAME = struct.Struct("=IBB1xB8s")        # the same with the data padded to 8 bytes
_STAMP = struct.Struct("@ll")              # struct timespec of SO_TIMESTAMPNS
_ANC = socket.CMSG_SPACE(_STAMP.size)
_new = object.__new__


def pack_frame(msg: can.Message) -> bytes:
    """The 16-byte struct can_frame of a classic message (<= 8 data bytes), byte for byte what
    python-can's build_can_frame gives: id with EFF/RTR/ERR flags, len = data length (a remote
    frame: its DLC), len8_dlc = the DLC."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= k.CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= k.CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= k.CAN_ERR_FLAG
    data = msg.data
    n = msg.dlc if msg.is_remote_frame else len(data)
    return _FRAME.pack(can_id, n, 0, msg.dlc, bytes(data))


def unpack_frame(buf: bytes | bytearray | memoryview, stamp: float, is_rx: bool) -> can.Message:
    """A Message for a classic 16-byte frame, as python-can's capture_message builds it."""
    can_id, n, _flags, len8 = _HEADER.unpack_from(buf)
    if n > 8:
        n = 8
    dlc = len8 if n == 8 and 8 < len8 <= 15 else n
    m = _new(FrameMessage)
    extended = bool(can_id & k.CAN_EFF_FLAG)
    m.timestamp = stamp
    m.arbitration_id = can_id & (0x1FFFFFFF if extended else 0x7FF)
    m.is_extended_id = extended
    remote = bool(can_id & k.CAN_RTR_FLAG)
    m.is_remote_frame = remote
    m.is_error_frame = bool(can_id & k.CAN_ERR_FLAG)
    m.channel = None
    m.dlc = dlc
    m.data = bytearray() if remote else bytearray(buf[8:8 + n])   # a remote frame carries no data
    m.is_fd = False
    m.is_rx = is_rx
    m.bitrate_switch = False
    m.error_state_indicator = False
    return m


class FastSocketcanBus(pc.SocketcanBus):  # type: ignore[misc]
    """A SocketcanBus whose `send`/`recv` cost one system call each on the common path."""

    def __init__(self, channel: str = "", **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self._rlist = [self.socket]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd or len(msg.data) > 8 or (msg.channel and self.channel == ""):
            super().send(msg, timeout)     # FD, oversize, per-message channel: python-can's way
            return
        data = pack_frame(msg)
        try:
            if self.socket.send(data, socket.MSG_DONTWAIT) == CAN_MTU:
                return
        except BlockingIOError:
            if timeout:
                super().send(msg, timeout)     # wait for room as python-can does
                return
            raise can.CanOperationError("Transmit buffer full", errno.EAGAIN) from None
        except OSError as error:           # ENOBUFS (full txqueue), ENETDOWN, ...
            raise _error("Failed to transmit", error) from error
        raise can.CanOperationError("Failed to transmit: short write")

    def recv(self, timeout: float | None = None) -> can.Message | None:
        read = self._read
        msg = read()
        while msg is not None:             # the common case: a frame is waiting, no clock read
            if self._is_filtered or self._matches_filters(msg):
                return msg
            msg = read()
        if timeout is not None and timeout <= 0.0:
            return None
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return None
            try:
                # select: microsecond timeouts (poll and epoll round up to whole ms)
                select.select(self._rlist, (), (), left)
            except OSError as error:
                raise _error("Failed to receive", error) from error
            msg = read()
            while msg is not None:
                if self._is_filtered or self._matches_filters(msg):
                    return msg
                msg = read()

    def _read(self) -> can.Message | None:
        try:
            # a new buffer per frame (not a shared one): two threads may read (canopen's Notifier
            # while it stops, the loop), and a frame must never be overwritten by the next
            frame, anc, flags, _addr = self.socket.recvmsg(k.CANFD_MTU, _ANC, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None
        except OSError as error:
            raise _error("Error receiving", error) from error
        stamp = 0.0
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == k.SO_TIMESTAMPNS:
                sec, nsec = _STAMP.unpack_from(data)
                stamp = sec + nsec * 1e-9
        is_rx = not (flags & socket.MSG_DONTROUTE)
        if len(frame) != CAN_MTU:
            return _fd_message(frame, stamp, is_rx, self.channel)
        msg = unpack_frame(frame, stamp, is_rx)
        msg.channel = self.channel or None
        return msg


def _error(what: str, error: OSError) -> can.CanOperationError:
    """python-can's wording and errno for a failed socket call."""
    return can.CanOperationError(f"{what}: {error.strerror}", error.errno)


def _fd_message(frame: bytes, stamp: float, is_rx: bool, channel: str) -> can.Message:
    """A CAN FD frame (FD enabled on the socket) through python-can's own parser."""
    can_id, dlc, flags, payload = pc.dissect_can_frame(frame)
    extended = bool(can_id & k.CAN_EFF_FLAG)
    return can.Message(timestamp=stamp, arbitration_id=can_id & (0x1FFFFFFF if extended else 0x7FF),
                       is_extended_id=extended, is_remote_frame=bool(can_id & k.CAN_RTR_FLAG),
                       is_error_frame=bool(can_id & k.CAN_ERR_FLAG), is_fd=True, is_rx=is_rx,
                       bitrate_switch=bool(flags & k.CANFD_BRS),
                       error_state_indicator=bool(flags & k.CANFD_ESI), dlc=dlc, data=payload,
                       channel=channel or None)
