"""TickIO and its pack/unpack, generated from RECORD_DTYPE, against numpy's own decoding."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol.runtime import tickio_gen
from rtcontrol.runtime.record import (
    INPUT_FIELDS,
    OUTPUT_FIELDS,
    RECORD_DTYPE,
    RECORD_SIZE,
    TickIO,
    pack_io,
    unpack_io,
)
from rtcontrol.runtime.tickio import pack_outputs, unpack_inputs


def test_generated_module_is_up_to_date():
    assert tickio_gen.TARGET.read_text() == tickio_gen.source(), \
        "tickio.py is stale: python -m rtcontrol.runtime.tickio_gen"


def test_tickio_has_every_record_field_with_its_shape():
    io = TickIO()
    for name in RECORD_DTYPE.names:
        sub = RECORD_DTYPE.fields[name][0]
        v = getattr(io, name)
        if sub.shape:
            assert isinstance(v, list) and len(v) == int(np.prod(sub.shape)), name
        else:
            assert isinstance(v, int | float), name
    assert all(np.isnan(io.x_true))


def _random_record(rnd):
    """Random values of every field, written through numpy (the independent encoder)."""
    rec = np.zeros((), dtype=RECORD_DTYPE)
    for name in RECORD_DTYPE.names:
        sub = RECORD_DTYPE.fields[name][0]
        base = sub.base if sub.shape else sub
        n = int(np.prod(sub.shape)) if sub.shape else 1
        if base.kind == "f":
            vals = [rnd.uniform(-1e6, 1e6) for _ in range(n)]
        else:
            info = np.iinfo(base)
            vals = [rnd.randint(int(info.min), int(info.max)) for _ in range(n)]
        rec[name] = np.array(vals, dtype=base).reshape(sub.shape) if sub.shape else vals[0]
    return rec


@settings(max_examples=30, deadline=None)
@given(st.randoms(use_true_random=False))
def test_pack_matches_numpy_and_unpack_inverts_it(rnd):
    rec = _random_record(rnd)
    io = TickIO()
    unpack_io(rec.tobytes(), 0, io)
    for name in RECORD_DTYPE.names:
        want = rec[name].tolist()
        assert getattr(io, name) == want, name
    buf = bytearray(RECORD_SIZE + 8)
    pack_io(buf, 8, io)
    assert bytes(buf[8:]) == rec.tobytes()


def _field_bytes(names):
    """Byte positions of the named record fields, from numpy's layout (not the generated code)."""
    mask = np.zeros(RECORD_SIZE, bool)
    for name in names:
        sub, off = RECORD_DTYPE.fields[name][:2]
        mask[off:off + sub.itemsize] = True
    return mask


@settings(max_examples=30, deadline=None)
@given(st.randoms(use_true_random=False))
def test_unpack_inputs_sets_the_inputs_and_nothing_else(rnd):
    """The re-run's unpack: every input field as numpy decodes it; every other field of the
    TickIO keeps what it held (here: another record's values)."""
    rec, other = _random_record(rnd), _random_record(rnd)
    io = TickIO()
    unpack_io(other.tobytes(), 0, io)
    before = {n: getattr(io, n) for n in RECORD_DTYPE.names}
    lists = {n: id(v) for n, v in before.items() if isinstance(v, list)}
    before = {n: list(v) if isinstance(v, list) else v for n, v in before.items()}
    buf = bytearray(8) + bytearray(rec.tobytes())
    unpack_inputs(buf, 8, io)
    for name in RECORD_DTYPE.names:
        want = rec[name].tolist() if name in INPUT_FIELDS else before[name]
        assert getattr(io, name) == want, name
    # lists filled in place (whoever holds io.q1M sees the new values)
    assert all(id(getattr(io, n)) == i for n, i in lists.items())


@settings(max_examples=30, deadline=None)
@given(st.randoms(use_true_random=False))
def test_pack_outputs_writes_the_outputs_and_leaves_every_other_byte(rnd):
    """The re-run's pack: the output fields' bytes equal a whole-record pack of the same TickIO;
    every byte outside them (inputs, log-only fields) is left as it was."""
    rec, logged = _random_record(rnd), _random_record(rnd)
    io = TickIO()
    unpack_io(rec.tobytes(), 0, io)
    full = bytearray(RECORD_SIZE)
    pack_io(full, 0, io)
    buf = bytearray(rnd.randbytes(16)) + bytearray(logged.tobytes()) + bytearray(rnd.randbytes(16))
    edges = bytes(buf[:16]), bytes(buf[-16:])
    pack_outputs(buf, 16, io)
    assert (bytes(buf[:16]), bytes(buf[-16:])) == edges
    got = np.frombuffer(bytes(buf[16:16 + RECORD_SIZE]), np.uint8)
    out = _field_bytes(OUTPUT_FIELDS)
    assert np.array_equal(got[out], np.frombuffer(bytes(full), np.uint8)[out])
    assert np.array_equal(got[~out], np.frombuffer(logged.tobytes(), np.uint8)[~out])
    assert out.any() and (~out).any()
