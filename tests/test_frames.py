"""drivers/frames: the cheap-to-copy Message against python-can's own construction and copies."""

from __future__ import annotations

import copy

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rtcontrol.drivers import frames

SLOTS = [s for s in can.Message.__slots__ if s != "__weakref__"]


def _fields(m: can.Message) -> dict:
    return {name: getattr(m, name) for name in SLOTS}


@pytest.fixture(params=["by name", "by loop"])
def copier(request, monkeypatch):
    """Both ways of copying the fields: python-can 4.x's named ones, and the loop any version gets."""
    if request.param == "by loop":
        monkeypatch.setattr(frames, "_copy_fields", frames._copy_each)
    else:
        assert frames._copy_fields is frames._copy_known, "python-can's fields changed: named copy unused"
    return request.param


@given(cob=st.integers(0, 0x7FF), data=st.binary(max_size=8), stamp=st.floats(0.0, 1e10))
def test_data_frame_is_python_cans_message(cob, data, stamp):
    for way in (frames._copy_known, frames._copy_each):
        frames_copy = frames._copy_fields
        frames._copy_fields = way
        try:
            m = frames.data_frame(cob, data, stamp)
        finally:
            frames._copy_fields = frames_copy
        ref = can.Message(arbitration_id=cob, data=data, is_extended_id=False, timestamp=stamp)
        assert _fields(m) == _fields(ref)
        assert type(m.data) is bytearray


def test_copies_are_python_can_messages_with_every_field(copier):
    src = frames.FrameMessage(arbitration_id=0x1F3, data=b"\x01\x02\x03", is_extended_id=False,
                              timestamp=12.5, channel="ch", is_rx=False, dlc=3)
    deep = copy.deepcopy(src)
    shallow = copy.copy(src)
    for m in (deep, shallow):
        assert type(m) is can.Message
        assert _fields(m) == _fields(src)
    assert deep.data is not src.data          # the virtual bus hands each receiver its own bytes
    assert shallow.data is src.data
    src.data[0] = 0xFF
    assert deep.data[0] == 0x01

