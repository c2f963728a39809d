"""Writes rtcontrol/runtime/tickio.py from RECORD_DTYPE and CARRIED (runtime.record: the one source).

    python -m rtcontrol.runtime.tickio_gen            # rewrite tickio.py
    python -m rtcontrol.runtime.tickio_gen --check    # exit 1 when tickio.py is out of date

The generated module is plain typed Python, so mypy checks it and mypyc compiles it to native
classes with unboxed fields; a test keeps it in step with the record:
- `TickIO`: one attribute per record field, with explicit pack and unpack (one struct call each),
  and the re-run's pair `unpack_inputs` (the tick's inputs only, one struct call that skips the
  rest, lists filled item by item) and `pack_outputs` (the fields the tick computes, one struct
  call per contiguous run, the bytes in between left as they are; compiled with librt, each run
  written natively as FieldPacker does and copied into place);
- `TickState`: the tick's carried state, one attribute per CARRIED entry, with `reset()`,
  `load(io)` (restore from a logged cycle) and `store(io)` (write into this cycle's record).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from rtcontrol.runtime.record import CARRIED, INPUT_FIELDS, OUTPUT_FIELDS, RECORD_DTYPE, Carried

TARGET = Path(__file__).with_name("tickio.py")
_CODES = {"u1": "B", "i1": "b", "u2": "H", "i2": "h", "u4": "I", "i4": "i", "u8": "Q", "i8": "q",
          "f8": "d", "f4": "f"}
_KINDS = {c: k for k, c in _CODES.items()}


def _fields() -> list[tuple[str, str, int]]:
    """(name, struct code, count; 0 for a scalar) per record field, in record order."""
    out = []
    for name in RECORD_DTYPE.names or ():
        sub = RECORD_DTYPE.fields[name][0]  # type: ignore[index]
        base = sub.base if sub.shape else sub
        out.append((name, _CODES[base.str.lstrip("<>|=")], int(np.prod(sub.shape)) if sub.shape else 0))
    return out


def _fmt(code: str, n: int) -> str:
    return (str(n) if n > 1 else "") + code


Field = tuple[str, str, int]


def _runs(fields: list[Field], chosen: set[str]) -> list[tuple[int, list[Field]]]:
    """(byte offset, fields) of each run of consecutive record fields in `chosen`."""
    runs: list[tuple[int, list[Field]]] = []
    prev = False
    for f in fields:
        if f[0] in chosen:
            if not prev:
                runs.append((int(RECORD_DTYPE.fields[f[0]][1]), []))  # type: ignore[index]
            runs[-1][1].append(f)
        prev = f[0] in chosen
    return runs


def _assign(name: str, n: int, pos: int) -> tuple[str, int]:
    if n:
        # item by item: compiled, a slice assignment is a slice object and a generic call; one of
        # another length is resized as the slice assignment does
        return "\n".join([f"    if len(o.{name}) == {n}:",
                          *[f"        o.{name}[{i}] = v[{pos + i}]" for i in range(n)],
                          "    else:", f"        o.{name}[:] = v[{pos}:{pos + n}]"]), pos + n
    return f"    o.{name} = v[{pos}]", pos + 1


def _rerun_source(fields: list[Field]) -> list[str]:
    """unpack_inputs (pad bytes skip the other fields) and pack_outputs (one call per run)."""
    inputs = set(INPUT_FIELDS)
    fmt_in, pad = "<", 0
    for name, c, n in fields[:max(i for i, f in enumerate(fields) if f[0] in inputs) + 1]:
        if name in inputs:
            fmt_in += (f"{pad}x" if pad else "") + _fmt(c, n)
            pad = 0
        else:   # skipped: pad bytes
            pad += RECORD_DTYPE.fields[name][0].itemsize  # type: ignore[index]
    lines = ["", "", "INPUT_STRUCT = struct.Struct(",
             *[f"    {fmt_in[i:i + 80]!r}" for i in range(0, len(fmt_in), 80)], ")"]
    runs = _runs(fields, set(OUTPUT_FIELDS))
    for k, (_off, run) in enumerate(runs):
        fmt = "<" + "".join(_fmt(c, n) for _, c, n in run)
        lines += [f"OUTPUT_STRUCT_{k} = struct.Struct(",
                  *[f"    {fmt[i:i + 80]!r}" for i in range(0, len(fmt), 80)], ")"]
    lines += ["", "", "def unpack_inputs(buf: Any, off: int, o: TickIO) -> None:",
              '    """Unpack the tick\'s inputs (record.INPUT_FIELDS) from buf at off into o; the other',
              '    fields of o keep what they hold (the re-run: the tick writes every output)."""',
              "    v = INPUT_STRUCT.unpack_from(buf, off)"]
    pos = 0
    for name, _c, n in fields:
        if name in inputs:
            line, pos = _assign(name, n, pos)
            lines.append(line)
    lines += ["", "", "def pack_outputs(buf: Any, off: int, o: TickIO) -> None:",
              '    """Pack the fields the tick computes (record.OUTPUT_FIELDS) into the record at off of',
              '    buf; its other bytes are left as they are (the re-run: the logged inputs)."""',
              "    if NATIVE_IO and _pack_outputs_native(buf, off, o):",
              "        return"]
    for k, (roff, run) in enumerate(runs):
        args: list[str] = []
        for name, _, n in run:
            args += [f"o.{name}[{i}]" for i in range(n)] if n else [f"o.{name}"]
        lines.append(f"    OUTPUT_STRUCT_{k}.pack_into(")
        lines.append(f"        buf, off + {roff},")
        for i in range(0, len(args), 6):
            lines.append("        " + ", ".join(args[i:i + 6]) + ",")
        lines.append("    )")
    return lines + _native_rerun_source(fields, runs)


def _native_rerun_source(fields: list[Field], runs: list[tuple[int, list[Field]]]) -> list[str]:
    """pack_outputs' native path (compiled, with librt): the outputs written as FieldPacker does,
    each run copied into place in one slice assignment; False where the struct path is to do the
    work (and raise struct's error). unpack_inputs has none: one struct call and item by item
    assignments were as fast as librt's reads from a copy of the bytes, which needs one more path."""
    lines: list[str] = []
    lines += ["", "", "def _pack_outputs_native(buf: Any, off: int, o: TickIO) -> bool:",
              '    """pack_outputs with native writes, each run copied into place in one slice',
              "    assignment; False where the struct path is to do it (not a byte buffer, too short,",
              "    a value struct refuses: it raises struct's error, having written what it writes",
              '    before; a run written here it writes again with the same bytes)."""',
              "    if off < 0 or not (type(buf) is memoryview or type(buf) is bytearray):",
              "        return False",
              "    if len(buf) < off + RECORD_SIZE:   # a bytearray's slice assignment would resize it",
              "        return False",
              "    w = BytesWriter()",
              "    try:"]
    for k, (roff, run) in enumerate(runs):
        size = sum(_size(f) for f in run)
        if k:
            lines.append("        w.truncate(0)")
        lines += [f"        {line}" for line in _write_body(run)]
        lines.append(f"        buf[off + {roff}:off + {roff + size}] = w.getvalue()")
    # a memoryview of other items or dimensions refuses the bytes (ValueError, NotImplementedError)
    lines += ["    except (ValueError, TypeError, OverflowError, IndexError, NotImplementedError):",
              "        return False",
              "    return True"]
    return lines


def _size(f: Field) -> int:
    """A field's bytes in the record."""
    return int(RECORD_DTYPE.fields[f[0]][0].itemsize)  # type: ignore[index]


def source() -> str:
    fields = _fields()
    fmt = "<" + "".join(_fmt(c, n) for _, c, n in fields)
    lines = [
        '"""One cycle\'s values (TickIO, field for field as runtime.record.RECORD_DTYPE) and the tick\'s',
        "carried state (TickState, one attribute per runtime.record.CARRIED entry).",
        "",
        "GENERATED by rtcontrol.runtime.tickio_gen from RECORD_DTYPE and CARRIED: do not edit; regenerate.",
        '"""',
        "",
        "from __future__ import annotations",
        "",
        "import math",
        "import struct",
        "import types",
        "from typing import Any, Final",
        "",
        "from rtcontrol.runtime.events import Reason, State",
        "",
        "try:   # mypyc's runtime library: its writes compile to native calls",
        "    from librt.strings import BytesWriter, write_f64_le, write_i16_le, write_i32_le, write_i64_le",
        "    NATIVE_WRITES = True",
        "except ImportError:   # a pure install without it: struct only",
        "    NATIVE_WRITES = False",
        "",
        "",
        "def _compiled() -> bool:",
        '    """True in the mypyc build of this module (a compiled function is no Python function)."""',
        "    return not isinstance(_compiled, types.FunctionType)",
        "",
        "",
        "# pack_outputs writes field by field where that is native; interpreted, its struct calls are",
        "# faster than the many calls",
        "NATIVE_IO: Final = NATIVE_WRITES and _compiled()",
        "",
        f"RECORD_SIZE: Final = {RECORD_DTYPE.itemsize}",
        "RECORD_STRUCT = struct.Struct(",
        *[f"    {fmt[i:i + 80]!r}" for i in range(0, len(fmt), 80)],
        ")",
        "",
        "",
        "class TickIO:",
        '    """Inputs, outputs and carried state of one tick (scalars; lists for array fields)."""',
        "",
        "    __slots__ = (",
    ]
    names = [repr(n) + "," for n, _, _ in fields] + ["'payload',"]
    for i in range(0, len(names), 6):
        lines.append("        " + " ".join(names[i:i + 6]))
    lines += ["    )", ""]
    for name, code, n in fields:
        t = "float" if code in "df" else "int"
        lines.append(f"    {name}: {'list[' + t + ']' if n else t}")
    lines += ["    # not in the record: what a LOAD (the trajectory) or a START (the checked move to the",
              "    # start, or None) brings along with `command`; the log has the trajectory's text",
              "    payload: Any",
              "", "    def __init__(self) -> None:"]
    for name, code, n in fields:
        zero = "0.0" if code in "df" else "0"
        if name == "x_true":
            lines.append(f"        self.{name} = [math.nan] * {n}")
        elif n:
            lines.append(f"        self.{name} = [{zero}] * {n}")
        else:
            lines.append(f"        self.{name} = {zero}")
    lines.append("        self.payload = None")
    args: list[str] = []
    for name, _, n in fields:
        args += [f"o.{name}[{i}]" for i in range(n)] if n else [f"o.{name}"]
    lines += ["", "", "def pack_io(buf: Any, off: int, o: TickIO) -> None:",
              '    """Pack into buf at off (one struct call)."""',
              "    RECORD_STRUCT.pack_into(", "        buf, off,"]
    for i in range(0, len(args), 6):
        lines.append("        " + ", ".join(args[i:i + 6]) + ",")
    lines += ["    )", "", "", "def unpack_io(buf: Any, off: int, o: TickIO) -> None:",
              '    """Unpack from buf at off into o (lists are filled in place)."""',
              "    v = RECORD_STRUCT.unpack_from(buf, off)"]
    pos = 0
    for name, _code, n in fields:
        line, pos = _assign(name, n, pos)
        lines.append(line)
    lines += _rerun_source(fields)
    lines += _native_source(fields)
    lines += _state_source()
    return "\n".join(lines) + "\n"


# struct code -> (the native write, the bytes it writes, the helper that maps an unsigned field's
# value onto the write's signed range of the same bytes; "" = none)
_WRITES = {"d": ("write_f64_le", 8, ""), "q": ("write_i64_le", 8, ""), "Q": ("write_i64_le", 8, "_u64"),
           "i": ("write_i32_le", 4, ""), "I": ("write_i32_le", 4, "_u32"), "h": ("write_i16_le", 2, ""),
           "H": ("write_i16_le", 2, "_u16"), "B": ("append", 1, "")}

# Compiled, mypyc turns int -> i16/i32/i64/u8 into a range-checked conversion (ValueError outside
# the type) and each write into a few C stores. The unsigned fields go through the signed write of
# the same width: these map [0, 2**bits) onto it and refuse the rest, so nothing struct refuses
# is written silently.
_UNSIGNED_HELPERS = (
    ("_u16", "u2", 16, "v - ((v >> 15) << 16)"),
    ("_u32", "u4", 32, "v - ((v >> 31) << 32)"),
)


def _write_body(fields: list[Field]) -> list[str]:
    """The native writes of fields, in order, into the BytesWriter w (from the TickIO o)."""
    body: list[str] = []
    for name, code, n in fields:
        if code not in _WRITES:
            raise ValueError(f"record field {name}: no native write for struct code {code!r}")
        write, _nbytes, helper = _WRITES[code]
        if n:
            # one function per item type, indexed as pack_io's arguments are (a short list raises
            # IndexError, a long one's extra items are unused): unrolled, or a loop per field (gcc
            # unrolls it), the packer's code is 23 KB against 12 + 5 KB, and after the loop's
            # sleep the code is fetched from a cold cache
            body.append(f"_write_{_KINDS[code]}s(w, o.{name}, {n})")
            continue
        val = f"{helper}(o.{name})" if helper else f"o.{name}"
        body.append(f"w.append({val})" if write == "append" else f"{write}(w, {val})")
    return body


def _native_source(fields: list[Field]) -> list[str]:
    """FieldPacker: the record written field by field with librt.strings' writes (native calls on
    unboxed values when compiled), then copied into the slot in one slice assignment."""
    lines: list[str] = []
    for name, kind, bits, expr in _UNSIGNED_HELPERS:
        lines += ["", "", f"def {name}(v: int) -> int:",
                  f'    """A {kind} field\'s value as the signed int of the same {bits // 8} bytes;',
                  f'    ValueError outside [0, 2**{bits})."""',
                  f"    if v >> {bits}:",
                  f'        raise ValueError("{kind} field out of range")',
                  f"    return {expr}"]
    lines += ["", "", "def _u64(v: int) -> int:",
              '    """A u8 field\'s value as the signed int of the same 8 bytes;',
              '    ValueError outside [0, 2**64)."""',
              "    if v >> 63:   # 2**63 and more, or negative: rare (bit 63 of a miss window)",
              "        if v >> 64:",
              '            raise ValueError("u8 field out of range")',
              "        return v - 18446744073709551616",
              "    return v"]
    body = _write_body(fields)
    size = sum(_WRITES[code][1] * max(n, 1) for _name, code, n in fields)
    arrays = {code: f"_write_{_KINDS[code]}s" for _name, code, n in fields if n}
    for code, fn in arrays.items():
        write, _nbytes, helper = _WRITES[code]
        val = f"{helper}(v[i])" if helper else "v[i]"
        t = "float" if code in "df" else "int"
        lines += ["", "", f"def {fn}(w: BytesWriter, v: list[{t}], n: int) -> None:",
                  f'    """v[0] .. v[n - 1], each as a {_KINDS[code]} field."""',
                  "    for i in range(n):",
                  f"        {'w.append(' + val + ')' if write == 'append' else write + '(w, ' + val + ')'}"]
    if size != RECORD_DTYPE.itemsize:
        raise ValueError(f"native writes cover {size} bytes, the record has {RECORD_DTYPE.itemsize}")
    lines += [
        "", "",
        "class FieldPacker:",
        '    """Packs a TickIO as pack_io does, byte for byte, but field by field: compiled, each field',
        "    is one native write of its unboxed value (no Python object per value, no format to parse),",
        "    then the record is copied into the slot in one slice assignment. Pure Python, 138",
        "    interpreted calls are slower than pack_io's one struct call: use pack_io there",
        "    (runtime.recorder.record_packer chooses). A value struct refuses (out of its field's",
        "    range, not a number) is handed to pack_io, which raises struct's own error. One packer",
        '    per thread: the writer is reused from call to call."""',
        "",
        "    __slots__ = ('_w',)",
        "",
        "    _w: BytesWriter",
        "",
        "    def __init__(self) -> None:",
        "        self._w = BytesWriter()",
        "",
        "    def pack_into(self, buf: Any, off: int, o: TickIO) -> None:",
        '        """Pack o into buf at off (RECORD_SIZE bytes)."""',
        "        w = self._w",
        "        w.truncate(0)",
        "        try:",
        *[f"            {line}" for line in body],
        "        except (ValueError, TypeError, OverflowError, IndexError):",
        "            pack_io(buf, off, o)   # struct's error for what it refuses (or its bytes)",
        "            return",
        "        buf[off:off + RECORD_SIZE] = w.getvalue()",
        *_RING,
    ]
    return lines


# the producer's side of runtime.recorder's ring, here so that it compiles with the packer
_RING = [
    "", "",
    "class RingPush:",
    '    """The producer\'s side of the recorder\'s ring of record slots (runtime.recorder: the',
    "    layout and the rules), compiled with the packer: the record packed into the next free slot",
    "    and the write index published in one native call (a full ring: dropped and counted). The",
    "    recorder owns the shared memory; w, r_seen and dropped are the producer's own indices (the",
    "    writer's read index as last seen only ever grows). packer None: pack_io, one struct call",
    '    (pure Python, where it is the faster)."""',
    "",
    "    __slots__ = ('packer', 'w', 'r_seen', 'dropped', '_mm', '_h', '_off', '_cap', '_hw', '_hr',",
    "                 '_hd')",
    "",
    "    packer: FieldPacker | None",
    "    w: int",
    "    r_seen: int",
    "    dropped: int",
    "    _mm: Any",
    "    _h: Any",
    "    _off: int",
    "    _cap: int",
    "    _hw: int",
    "    _hr: int",
    "    _hd: int",
    "",
    "    def __init__(self, mm: Any, header: Any, off: int, cap: int, words: tuple[int, int, int],",
    "                 packer: FieldPacker | None) -> None:",
    '        """mm: the slots\' buffer, from byte off, cap slots; header: its words (8-byte items),',
    '        words: the indices of the write index, the read index and the drop count in it."""',
    "        self.packer = packer",
    "        self.w = 0",
    "        self.r_seen = 0",
    "        self.dropped = 0",
    "        self._mm = mm",
    "        self._h = header",
    "        self._off = off",
    "        self._cap = cap",
    "        self._hw, self._hr, self._hd = words",
    "",
    "    def room(self) -> bool:",
    '        """A free slot (False counts a drop): the writer\'s read index is looked at only when',
    '        the ring looks full with the last one seen."""',
    "        w = self.w",
    "        if w - self.r_seen >= self._cap:",
    "            self.r_seen = int(self._h[self._hr])",
    "            if w - self.r_seen >= self._cap:",
    "                self.dropped += 1",
    "                self._h[self._hd] = self.dropped",
    "                return False",
    "        return True",
    "",
    "    def slot(self) -> int:",
    '        """The byte offset of the next slot."""',
    "        return self._off + (self.w % self._cap) * RECORD_SIZE",
    "",
    "    def publish(self) -> None:",
    '        """The next slot is written: publish it (one aligned 8-byte store, after the slot\'s)."""',
    "        self.w += 1",
    "        self._h[self._hw] = self.w",
    "",
    "    def push_io(self, io: TickIO) -> bool:",
    '        """Pack io into the next slot and publish it; False (a drop counted) when full."""',
    "        if not self.room():",
    "            return False",
    "        p = self.packer",
    "        if p is not None:",
    "            p.pack_into(self._mm, self.slot(), io)",
    "        else:",
    "            pack_io(self._mm, self.slot(), io)",
    "        self.publish()",
    "        return True",
]


_ENUMS = ("State", "Reason")


def _load(c: Carried) -> str:
    src = f"io.{c.record}"
    if c.type.startswith("list["):
        return f"list({src})"
    if c.type in _ENUMS:
        return f"{c.type}({src})"
    if c.type == "int | None":
        return f"int({src})"
    return f"{c.type}({src})"


def _store(c: Carried) -> list[str]:
    if c.type.startswith("list["):
        # item by item: compiled, a slice assignment is a slice object and a generic call each
        n = int(np.prod(RECORD_DTYPE.fields[c.record][0].shape))   # type: ignore[index]
        return [f"io.{c.record}[{i}] = self.{c.name}[{i}]" for i in range(n)]
    if c.type in _ENUMS or c.type == "bool":
        return [f"io.{c.record} = int(self.{c.name})"]
    return [f"io.{c.record} = self.{c.name}"]


def _state_source() -> list[str]:
    record = set(RECORD_DTYPE.names or ())
    for c in CARRIED:
        if c.record and c.record not in record:
            raise ValueError(f"CARRIED {c.name}: no record field {c.record!r}")
    lines = ["", "", "class TickState:",
             '    """The tick\'s state carried from one cycle to the next (runtime.record.CARRIED)."""',
             "", "    __slots__ = ("]
    names = [repr(c.name) + "," for c in CARRIED]
    for i in range(0, len(names), 6):
        lines.append("        " + " ".join(names[i:i + 6]))
    lines += ["    )", ""]
    lines += [f"    {c.name}: {c.type}" for c in CARRIED]
    lines += ["", "    def __init__(self) -> None:", "        self.reset()", "",
              "    def reset(self) -> None:", '        """The state of a fresh tick."""']
    lines += [f"        self.{c.name} = {c.reset}" for c in CARRIED]
    lines += ["", "    def load(self, io: TickIO) -> None:",
              '        """The logged fields of a cycle\'s record (restore; the rest is left as it is)."""']
    lines += [f"        self.{c.name} = {_load(c)}" for c in CARRIED if c.record]
    lines += ["", "    def store(self, io: TickIO) -> None:",
              '        """Write the logged fields into this cycle\'s record."""']
    lines += [f"        {line}" for c in CARRIED if c.record and not c.restore_only for line in _store(c)]
    return lines


def main(argv: list[str]) -> int:
    text = source()
    if "--check" in argv:
        if TARGET.read_text() != text:
            print(f"{TARGET} is out of date: python -m rtcontrol.runtime.tickio_gen", file=sys.stderr)
            return 1
        return 0
    TARGET.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
