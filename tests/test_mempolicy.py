"""With the heap kept (mempolicy.keep_heap), a large allocation grows the heap instead of getting
a mapping of its own, and freeing it keeps the memory: under mlockall nothing is faulted in or
unmapped again when trajectories come and go. Run in a child process (the policy is for life)."""

from __future__ import annotations

import json
import subprocess
import sys

CHILD = r"""
import json, sys
from rtcontrol.runtime.mempolicy import keep_heap

def maps():
    out = {}
    for line in open("/proc/self/maps"):
        f = line.split()
        lo, hi = (int(x, 16) for x in f[0].split("-"))
        out[(lo, f[5] if len(f) > 5 else "")] = hi - lo
    return out

said = keep_heap() if sys.argv[1] == "keep" else "default"
size = 16 << 20
before = maps()
buf = bytearray(size)
during = maps()
import ctypes
addr = ctypes.addressof(ctypes.c_char.from_buffer(buf))
in_heap = any(name == "[heap]" and lo <= addr and addr + size <= lo + n for (lo, name), n in during.items())
new_big = [k for k, n in during.items() if n >= size and k not in before]
heap_grew = during.get(next((k for k in during if k[1] == "[heap]"), None), 0) - \
    before.get(next((k for k in before if k[1] == "[heap]"), None), 0)
del buf
after = maps()
print(json.dumps({"said": said, "new_big": len(new_big), "heap_grew": heap_grew, "in_heap": in_heap,
                  "kept": sum(after.values()) >= sum(during.values())}))
"""


def run(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout)


def test_kept_heap_serves_large_allocations_and_keeps_them():
    kept = run("keep")
    assert kept["said"].startswith("heap kept")
    # the buffer lies in the heap; the heap grew by about its size (free space already in the
    # heap may serve the first few kB of it)
    assert kept["new_big"] == 0 and kept["in_heap"] and kept["heap_grew"] >= 15 << 20
    assert kept["kept"]


def test_without_it_a_large_allocation_is_a_mapping_of_its_own():
    # the control: glibc's default, which the policy changes
    default = run("default")
    assert default["new_big"] == 1 and not default["in_heap"] and default["heap_grew"] < 16 << 20
