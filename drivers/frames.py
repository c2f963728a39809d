"""A python-can Message that is cheap to copy, for frames sent every cycle.

python-can's virtual bus deep-copies every frame it sends (one copy per other bus object on the
channel), and `Message.__deepcopy__` rebuilds the message through `Message.__init__` (argument
checks) and `copy.deepcopy` of the data: most of the cost of a send. `FrameMessage` copies its
fields directly into a plain `can.Message` (the receiver gets python-can's own class, data as a
new bytearray). Every other interface (SocketCAN packs the fields into a struct) sees an ordinary
Message.
"""

from __future__ import annotations

from typing import Any

import can

# every field of python-can's Message, whatever its version (data is copied separately)
_FIELDS = tuple(s for s in can.Message.__slots__ if s not in ("__weakref__", "data"))
_new = object.__new__
_Message = can.Message
# python-can 4.x's fields: copied one by one by name (a third of the time of getattr/setattr by
# a loop); another version's set of fields is copied by the loop
_KNOWN_FIELDS = frozenset(("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                           "is_error_frame", "channel", "dlc", "is_fd", "is_rx", "bitrate_switch",
                           "error_state_indicator"))


def _copy_each(src: can.Message, m: can.Message) -> None:
    for name in _FIELDS:
        setattr(m, name, getattr(src, name))


def _copy_known(src: can.Message, m: can.Message) -> None:
    m.timestamp = src.timestamp
    m.arbitration_id = src.arbitration_id
    m.is_extended_id = src.is_extended_id
    m.is_remote_frame = src.is_remote_frame
    m.is_error_frame = src.is_error_frame
    m.channel = src.channel
    m.dlc = src.dlc
    m.is_fd = src.is_fd
    m.is_rx = src.is_rx
    m.bitrate_switch = src.bitrate_switch
    m.error_state_indicator = src.error_state_indicator


_copy_fields = _copy_known if frozenset(_FIELDS) == _KNOWN_FIELDS else _copy_each


class FrameMessage(can.Message):
    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        m = _new(_Message)
        _copy_fields(self, m)
        m.data = bytearray(self.data)
        return m

    def __copy__(self) -> can.Message:
        m = _new(_Message)
        _copy_fields(self, m)
        m.data = self.data
        return m


def frame(cob: int, size: int) -> FrameMessage:
    """A standard-ID data frame of `size` zero bytes, to be filled in place and sent repeatedly."""
    return FrameMessage(arbitration_id=cob, data=bytearray(size), is_extended_id=False, dlc=size)


_TEMPLATE = can.Message(is_extended_id=False)


def data_frame(cob: int, data: bytes | bytearray, timestamp: float = 0.0) -> FrameMessage:
    """A new standard-ID data frame (python-can's defaults for the other fields), built without
    Message.__init__'s argument checks: the caller's COB-ID and data (<= 8 bytes) are valid."""
    m = _new(FrameMessage)
    _copy_fields(_TEMPLATE, m)
    m.arbitration_id = cob
    m.data = bytearray(data)
    m.dlc = len(data)
    m.timestamp = timestamp
    return m
