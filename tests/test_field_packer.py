"""tickio.FieldPacker (the record written field by field with librt.strings' native writes)
against pack_io (one struct call) and numpy's decoding of the bytes: random values of every field
with the edges of its type (-0.0, NaN payloads, infinities, subnormals, each integer type's
extremes), out-of-range and wrong-typed values refused with struct's own error.

Runs pure here; tests/test_compiled.py runs this file again against the compiled build
(RTCONTROL_EXPECT_COMPILED=1 makes it check that the compiled modules are the ones imported).
"""

from __future__ import annotations

import mmap
import os
import struct
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol.compiled import module_kind
from rtcontrol.runtime import tickio
from rtcontrol.runtime.record import RECORD_DTYPE, RECORD_SIZE, TickIO, pack_io
from rtcontrol.runtime.recorder import record_packer

# librt comes with the package's dependencies; where it is missing, pack_io alone is used
needs_librt = pytest.mark.skipif(not tickio.NATIVE_WRITES, reason="librt is not installed")

EXPECT_COMPILED = os.environ.get("RTCONTROL_EXPECT_COMPILED", "") == "1"


def _fields() -> list[tuple[str, np.dtype, int]]:
    """(name, base dtype, count; 0 = scalar) per record field, from RECORD_DTYPE itself."""
    out = []
    for name in RECORD_DTYPE.names:
        sub = RECORD_DTYPE.fields[name][0]
        out.append((name, sub.base if sub.shape else sub, int(np.prod(sub.shape)) if sub.shape else 0))
    return out


FIELDS = _fields()
INT_FIELDS = [f for f in FIELDS if f[1].kind in "iu"]


def _bits_to_float(b: int) -> float:
    return float(np.array([b], np.uint64).view(np.float64)[0])


def _float_bits(x: float) -> int:
    return int(np.array([x], np.float64).view(np.uint64)[0])


FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True),
    st.integers(0, 2**64 - 1).map(_bits_to_float),                        # any bit pattern
    st.integers(0, 2**52 - 1).map(lambda m: _bits_to_float(0x7FF0 << 48 | m | 1)),  # NaN payloads
    st.integers(0, 2**52 - 1).map(lambda m: _bits_to_float(0xFFF0 << 48 | m | 1)),
    st.sampled_from([0.0, -0.0, float("inf"), float("-inf"), 5e-324, -5e-324, 1.7976931348623157e308]),
)


def _ints(dt: np.dtype) -> st.SearchStrategy[int]:
    info = np.iinfo(dt)
    lo, hi = int(info.min), int(info.max)
    edges = sorted({lo, lo + 1, hi, hi - 1, 0, 1, min(max(-1, lo), hi), hi // 2 + 1})
    return st.one_of(st.integers(lo, hi), st.sampled_from(edges))


def _value(dt: np.dtype) -> st.SearchStrategy:
    return FLOATS if dt.kind == "f" else _ints(dt)


@st.composite
def tick_ios(draw: st.DrawFn) -> TickIO:
    io = TickIO()
    for name, dt, n in FIELDS:
        if n:
            lst = getattr(io, name)
            for i in range(n):
                lst[i] = draw(_value(dt))
        else:
            setattr(io, name, draw(_value(dt)))
    return io


def _pack_both(io: TickIO, off: int) -> tuple[bytes, bytes]:
    """pack_io's and FieldPacker's bytes of io at `off` in a larger mmap (as the ring's slot)."""
    out = []
    for pack in (pack_io, tickio.FieldPacker().pack_into):
        mm = mmap.mmap(-1, off + RECORD_SIZE + 64)
        mm[:] = b"\xa5" * len(mm)
        pack(mm, off, io)
        raw = bytes(mm)
        assert raw[:off] == b"\xa5" * off and raw[off + RECORD_SIZE:] == b"\xa5" * 64, "outside the slot"
        out.append(raw[off:off + RECORD_SIZE])
        mm.close()
    return out[0], out[1]


def test_the_build_under_test_is_the_expected_one():
    kind = module_kind(tickio.__name__)
    assert kind == ("compiled" if EXPECT_COMPILED else kind)
    # the recorder packs with FieldPacker compiled and with pack_io pure (where it is faster)
    packer = record_packer()
    if kind == "compiled":
        assert isinstance(getattr(packer, "__self__", None), tickio.FieldPacker)
    else:
        assert packer is pack_io


@needs_librt
@settings(max_examples=300 if EXPECT_COMPILED else 150, deadline=None)
@given(tick_ios(), st.integers(0, 3 * RECORD_SIZE))
def test_field_packer_writes_pack_ios_bytes_and_numpy_reads_every_value_back(io, off):
    a, b = _pack_both(io, off)
    assert b == a
    rec = np.frombuffer(b, RECORD_DTYPE)[0]
    for name, dt, n in FIELDS:       # independently of struct: numpy's decoding, bit for bit
        want = getattr(io, name) if n else [getattr(io, name)]
        got = np.atleast_1d(rec[name]).tolist()
        if dt.kind == "f":
            assert [_float_bits(x) for x in got] == [_float_bits(x) for x in want], name
        else:
            assert got == want, name


def _out_of_range(dt: np.dtype) -> st.SearchStrategy[int]:
    info = np.iinfo(dt)
    lo, hi = int(info.min), int(info.max)
    return st.one_of(st.integers(hi + 1, hi + 2**70), st.integers(lo - 2**70, lo - 1),
                     st.sampled_from([hi + 1, lo - 1, 2**64, -(2**63) - 1, 2**100]))


@st.composite
def bad_values(draw: st.DrawFn) -> tuple[str, int, object]:
    name, dt, n = draw(st.sampled_from(INT_FIELDS))
    value = draw(st.one_of(_out_of_range(dt), st.sampled_from([None, "7", 1.5, b"\x01"])))
    return name, draw(st.integers(0, max(n - 1, 0))) if n else -1, value


@needs_librt
@settings(max_examples=200, deadline=None)
@given(tick_ios(), bad_values())
def test_a_value_struct_refuses_raises_structs_error_and_the_next_pack_is_whole(io, bad):
    name, index, value = bad
    try:
        if index < 0:
            setattr(io, name, value)
        else:
            getattr(io, name)[index] = value
    except TypeError:
        return      # compiled, a typed attribute refuses a non-int before any packing
    errors = []
    for pack in (pack_io, tickio.FieldPacker().pack_into):
        with pytest.raises(Exception) as exc:   # noqa: B017 - compared just below
            pack(bytearray(RECORD_SIZE), 0, io)
        errors.append((type(exc.value), str(exc.value)))
    assert errors[1] == errors[0]
    # an int out of its field's range reaches struct; compiled, a non-int in a typed list is
    # refused by the read itself (TypeError), in pack_io as in FieldPacker
    assert errors[0][0] is struct.error or not isinstance(value, int) and errors[0][0] is TypeError
    # the packer is used again: a failed pack leaves nothing behind in its writer
    packer = tickio.FieldPacker()
    with pytest.raises(errors[0][0]):
        packer.pack_into(bytearray(RECORD_SIZE), 0, io)
    fresh = TickIO()
    a, b = bytearray(RECORD_SIZE), bytearray(RECORD_SIZE)
    pack_io(a, 0, fresh)
    packer.pack_into(b, 0, fresh)
    assert b == a


ARRAY_FIELDS = [f for f in FIELDS if f[2]]


@needs_librt
@settings(max_examples=100, deadline=None)
@given(tick_ios(), st.sampled_from(ARRAY_FIELDS), st.integers(-3, 3).filter(bool))
def test_a_list_of_another_length_is_handled_as_pack_io_does(io, field, change):
    # pack_io indexes each list: a short one raises IndexError, a long one's extra items are unused
    name, dt, n = field
    lst = getattr(io, name)
    if change < 0:
        del lst[max(0, n + change):]
        for pack in (pack_io, tickio.FieldPacker().pack_into):
            with pytest.raises(IndexError):
                pack(bytearray(RECORD_SIZE), 0, io)
    else:
        lst.extend([lst[0]] * change)
        a, b = _pack_both(io, 0)
        assert b == a


_WITHOUT_LIBRT = """
import sys


class NoLibrt:
    def find_spec(self, name, path=None, target=None):
        if name == "librt" or name.startswith("librt."):
            raise ImportError("no librt here")
        return None


sys.meta_path.insert(0, NoLibrt())
from rtcontrol.runtime import tickio
from rtcontrol.runtime.record import RECORD_SIZE, TickIO, pack_io
from rtcontrol.runtime.recorder import record_packer

io = TickIO()
io.cycle = 7
a, b = bytearray(RECORD_SIZE), bytearray(RECORD_SIZE)
record_packer()(a, 0, io)
pack_io(b, 0, io)
print(tickio.NATIVE_WRITES, record_packer() is pack_io, a == b)
"""


def test_a_pure_install_without_librt_packs_with_struct(tmp_path):
    script = tmp_path / "no_librt.py"
    script.write_text(_WITHOUT_LIBRT)
    env = {**os.environ, "RTCONTROL_PURE": "1"}
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "True", "True"], r.stdout + r.stderr


def test_check_latency_sink_packs_each_cycle_into_its_ring_as_the_recorder_does():
    # check-latency's loop takes the service's path (push_io: the TickIO packed into a ring slot)
    from rtcontrol.commands.check_latency import LatencySink

    sink = LatencySink(3, ring_slots=2)
    ios = []
    for k in range(3):
        io = TickIO()
        io.cycle, io.lateness_ns, io.compute_ns = k + 1, 1000 * k + 7, 300 + k
        io.phase_ns[4] = 5000 + k
        io.x_est[1] = -0.0 if k else 0.25
        ios.append(io)
        assert sink.push_io(io)
    assert not sink.push_io(TickIO())          # full: refused, nothing counted
    assert sink.n == 3
    assert sink.lateness.tolist() == [7, 1007, 2007]
    assert sink.work.tolist() == [5000, 5001, 5002] and sink.compute.tolist() == [300, 301, 302]
    for slot, io in ((0, ios[2]), (1, ios[1])):     # the ring wrapped: slot 0 holds the third
        want = bytearray(RECORD_SIZE)
        pack_io(want, 0, io)
        assert bytes(sink._ring[slot * RECORD_SIZE:(slot + 1) * RECORD_SIZE]) == bytes(want)
