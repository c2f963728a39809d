"""TickIO and its pack/unpack, generated from RECORD_DTYPE, against numpy's own decoding."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol.runtime import tickio_gen
from rtcontrol.runtime.record import RECORD_DTYPE, RECORD_SIZE, TickIO, pack_io, unpack_io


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


@settings(max_examples=30, deadline=None)
@given(st.randoms(use_true_random=False))
def test_pack_matches_numpy_and_unpack_inverts_it(rnd):
    # random values of every field, written through numpy (the independent encoder)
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
    io = TickIO()
    unpack_io(rec.tobytes(), 0, io)
    for name in RECORD_DTYPE.names:
        want = rec[name].tolist()
        assert getattr(io, name) == want, name
    buf = bytearray(RECORD_SIZE + 8)
    pack_io(buf, 8, io)
    assert bytes(buf[8:]) == rec.tobytes()
