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
from rtcontrol.runtime.record import INPUT_FIELDS, OUTPUT_FIELDS, RECORD_DTYPE, RECORD_SIZE, TickIO, pack_io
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
    # pack_outputs writes natively compiled with librt, with struct pure (where that is faster)
    assert tickio.NATIVE_IO == (kind == "compiled" and tickio.NATIVE_WRITES)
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


def _set_bad(io, name, index, value) -> bool:
    """Put a bad value into io's field (or its item); False where the typed attribute refuses it."""
    try:
        if index < 0:
            setattr(io, name, value)
        else:
            getattr(io, name)[index] = value
    except TypeError:
        return False
    return True


@needs_librt
@settings(max_examples=200, deadline=None)
@given(tick_ios(), bad_values())
def test_a_value_struct_refuses_raises_structs_error_and_the_next_pack_is_whole(io, bad):
    name, index, value = bad
    if not _set_bad(io, name, index, value):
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
c = bytearray(RECORD_SIZE)
tickio.pack_outputs(c, 0, io)
tickio.unpack_inputs(a, 0, io)
print(tickio.NATIVE_WRITES, tickio.NATIVE_IO, record_packer() is pack_io, a == b, io.cycle)
"""


def test_a_pure_install_without_librt_packs_with_struct(tmp_path):
    script = tmp_path / "no_librt.py"
    script.write_text(_WITHOUT_LIBRT)
    env = {**os.environ, "RTCONTROL_PURE": "1"}
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "False", "True", "True", "7"], r.stdout + r.stderr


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


# --- the re-run's pair: pack_outputs (native runs compiled) and unpack_inputs ------------------

def _code(dt: np.dtype) -> str:
    """struct's code of a numpy base type (the test's own table, not the generator's)."""
    return {"u1": "B", "i1": "b", "u2": "H", "i2": "h", "u4": "I", "i4": "i", "u8": "Q", "i8": "q",
            "f8": "d", "f4": "f"}[dt.str.lstrip("<>|=")]


def _runs_of(names: tuple[str, ...]) -> list[tuple[int, str, list[object]]]:
    """(offset, struct format, [(field, count)]) of each run of consecutive record fields in names."""
    runs: list[tuple[int, str, list[object]]] = []
    prev = False
    for name, dt, n in FIELDS:
        if name in names:
            if not prev:
                runs.append((int(RECORD_DTYPE.fields[name][1]), "<", []))
            off, fmt, fl = runs[-1]
            runs[-1] = (off, fmt + (f"{n}" if n else "") + _code(dt), [*fl, (name, n)])
        prev = name in names
    return runs


def _struct_pack_outputs(buf: object, off: int, io: TickIO) -> None:
    """The reference: struct.pack_into of each run of output fields, formats from RECORD_DTYPE."""
    for roff, fmt, fl in _runs_of(OUTPUT_FIELDS):
        args = []
        for name, n in fl:
            v = getattr(io, name)
            args += [v[i] for i in range(n)] if n else [v]
        struct.pack_into(fmt, buf, off + roff, *args)


def _buffers(raw: bytes):
    """The same bytes in buffers of each kind (the re-run's is a memoryview of a numpy array); the
    last, of 8-byte items, refuses a slice assignment of bytes but not struct."""
    arr = np.frombuffer(bytearray(raw), np.uint8).copy()
    mm = mmap.mmap(-1, len(raw))
    mm[:] = raw
    out = [("bytearray", bytearray(raw)), ("memoryview", memoryview(bytearray(raw))),
           ("numpy memoryview", memoryview(arr.copy())), ("numpy array", arr), ("mmap", mm)]
    if len(raw) % 8 == 0:
        out.append(("memoryview of Q", memoryview(bytearray(raw)).cast("Q")))
    return out


@settings(max_examples=200 if EXPECT_COMPILED else 60, deadline=None)
@given(tick_ios(), st.integers(0, 3), st.binary(min_size=2 * RECORD_SIZE + 70, max_size=2 * RECORD_SIZE + 70))
def test_pack_outputs_writes_structs_bytes_into_every_buffer_kind(io, k, logged):
    off = 8 * k     # 8-byte aligned: the buffer of 8-byte items takes struct's bytes too
    for kind, buf in _buffers(logged):
        want = bytearray(logged)
        _struct_pack_outputs(want, off, io)
        tickio.pack_outputs(buf, off, io)
        assert bytes(buf) == bytes(want), kind


@needs_librt
@settings(max_examples=200, deadline=None)
@given(tick_ios(), bad_values(), st.binary(min_size=RECORD_SIZE, max_size=RECORD_SIZE))
def test_pack_outputs_refuses_what_struct_refuses_with_its_error_and_its_bytes(io, bad, logged):
    name, index, value = bad
    if name not in OUTPUT_FIELDS:
        return
    if not _set_bad(io, name, index, value):
        return      # compiled, a typed attribute refuses a non-int before any packing
    results = []
    for pack in (_struct_pack_outputs, tickio.pack_outputs):
        buf = memoryview(bytearray(logged))
        with pytest.raises(Exception) as exc:   # noqa: B017 - compared just below
            pack(buf, 0, io)
        results.append((type(exc.value), str(exc.value), bytes(buf)))
    assert results[1] == results[0]


@pytest.mark.parametrize("kind", ["short", "negative offset", "bytes", "2-d memoryview"])
def test_pack_outputs_leaves_a_buffer_it_cannot_write_to_struct(kind):
    io = TickIO()
    io.x_est[0] = 1.5
    bufs = {"short": lambda: bytearray(RECORD_SIZE - 1), "negative offset": lambda: bytearray(RECORD_SIZE),
            "bytes": lambda: bytes(RECORD_SIZE),
            "2-d memoryview": lambda: memoryview(bytearray(2 * RECORD_SIZE)).cast("B", (2, RECORD_SIZE))}
    off = -RECORD_SIZE if kind == "negative offset" else 0
    results = []
    for pack in (_struct_pack_outputs, tickio.pack_outputs):
        buf = bufs[kind]()
        try:
            pack(buf, off, io)
            results.append(("ok", bytes(buf)))
        except Exception as e:   # noqa: BLE001 - compared just below
            results.append((type(e), str(e), len(buf)))
    assert results[1] == results[0]


@settings(max_examples=200 if EXPECT_COMPILED else 60, deadline=None)
@given(st.binary(min_size=RECORD_SIZE, max_size=RECORD_SIZE), tick_ios(), st.integers(0, 3))
def test_unpack_inputs_reads_structs_values_from_every_buffer_kind(raw, before, k):
    """Every input as struct.unpack_from reads it (floats bit for bit: NaN payloads, -0.0),
    lists filled in place; every other field keeps its value."""
    off = 8 * k
    data = bytes(off) + raw
    for kind, buf in [*_buffers(data), ("bytes", data)]:
        io = TickIO()
        for name, _dt, n in FIELDS:
            v = getattr(before, name)
            if n:
                getattr(io, name)[:] = v
            else:
                setattr(io, name, v)
        ids = {name: id(getattr(io, name)) for name, _dt, n in FIELDS if n}
        tickio.unpack_inputs(buf, off, io)
        for name, dt, n in FIELDS:
            got = getattr(io, name) if n else [getattr(io, name)]
            if name in INPUT_FIELDS:
                fmt = "<" + (f"{n}" if n else "") + _code(dt)
                want = list(struct.unpack_from(fmt, raw, int(RECORD_DTYPE.fields[name][1])))
            else:
                want = getattr(before, name) if n else [getattr(before, name)]
            if dt.kind == "f":
                assert [_float_bits(x) for x in got] == [_float_bits(x) for x in want], (kind, name)
            else:
                assert got == want, (kind, name)
        assert all(id(getattr(io, name)) == i for name, i in ids.items()), kind


@pytest.mark.parametrize("change", [-2, -1, 1, 2])
def test_unpack_inputs_gives_an_input_list_of_another_length_the_fields_length(change):
    # as a slice assignment does: the list object is kept, its length becomes the field's
    rec = np.zeros((), RECORD_DTYPE)
    rec["q1M"] = [1.0, -0.0, float("inf"), 4.0]
    rec["counts"] = [-1, 2, -(2**31), 2**31 - 1]
    io = TickIO()
    lists = (io.q1M, io.counts)
    for lst in lists:
        if change < 0:
            del lst[change:]
        else:
            lst.extend([lst[0]] * change)
    tickio.unpack_inputs(memoryview(bytearray(rec.tobytes())), 0, io)
    assert (io.q1M, io.counts) == lists and io.q1M is lists[0] and io.counts is lists[1]
    assert [_float_bits(x) for x in io.q1M] == [_float_bits(x) for x in rec["q1M"].tolist()]
    assert io.counts == rec["counts"].tolist()


def test_unpack_inputs_of_a_short_buffer_raises_structs_error():
    io = TickIO()
    with pytest.raises(struct.error):
        tickio.unpack_inputs(memoryview(bytearray(RECORD_SIZE - 1)), 0, io)
    with pytest.raises(struct.error):
        tickio.unpack_inputs(bytearray(RECORD_SIZE), 1, io)


@pytest.mark.parametrize("native", [False, True])
def test_ring_push_packs_into_the_next_free_slot_publishes_and_counts_drops(native):
    if native and not tickio.NATIVE_WRITES:
        pytest.skip("librt is not installed")
    hw, hr, hd = 3, 8, 4
    header = memoryview(bytearray(32 * 8)).cast("Q")
    slots = mmap.mmap(-1, 40 + 2 * RECORD_SIZE)
    ring = tickio.RingPush(slots, header, 40, 2, (hw, hr, hd), tickio.FieldPacker() if native else None)
    ios = []
    for k in range(3):
        io = TickIO()
        io.cycle, io.x_est[2] = k + 1, -0.0 if k else float("nan")
        ios.append(io)
    assert ring.push_io(ios[0]) and ring.push_io(ios[1])
    assert (header[hw], header[hd]) == (2, 0)
    assert not ring.push_io(ios[2])                  # the writer has read nothing: full
    assert (ring.w, ring.dropped, header[hw], header[hd]) == (2, 1, 2, 1)
    header[hr] = 1                                  # the writer is done with slot 0
    assert ring.push_io(ios[2])
    assert (ring.w, ring.r_seen, header[hw]) == (3, 1, 3)
    for slot, io in ((0, ios[2]), (1, ios[1])):
        fmt = "<" + "".join((f"{n}" if n else "") + _code(dt) for _name, dt, n in FIELDS)
        values = [x for name, _dt, n in FIELDS for x in (getattr(io, name) if n else [getattr(io, name)])]
        assert slots[40 + slot * RECORD_SIZE:40 + (slot + 1) * RECORD_SIZE] == struct.pack(fmt, *values), slot
    assert slots[:40] == bytes(40)
