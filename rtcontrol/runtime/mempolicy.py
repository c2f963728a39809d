"""The C heap of the controller process: memory once taken is kept, locked and faulted in.

Under mlockall(MCL_FUTURE) every new mapping is faulted in and locked when it is made, and every
unmapping unlocks and frees page by page, both inside the allocating or freeing call, which holds
the interpreter lock. glibc serves allocations above 128 KiB with mmap and returns them with
munmap, so each trajectory handed to the loop (a few flat buffers of ~150 KiB and more) cost a
fresh mapping on arrival and an munmap when the loop dropped its predecessor, in the loop thread:
measured under mlockall, 0.8-1.1 ms to unpickle a 1.1 MB trajectory and 0.1-8 ms to free it;
with the heap kept, 0.2-0.35 ms and 0.01 ms once the heap has grown to the largest load.

`keep_heap()` is the usual real-time set-up for glibc (M_MMAP_MAX = 0: no mmap per allocation;
M_TRIM_THRESHOLD = -1: the heap is never trimmed), so freed memory stays locked and is reused.
The price is that the resident size stays at its high-water mark (measured flat by tools/soak).
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1   # malloc.h
M_MMAP_MAX = -4


def keep_heap() -> str:
    """Set glibc's malloc to keep its heap; returns what was done (one line, for status)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        mallopt = libc.mallopt
    except (OSError, AttributeError) as exc:
        return f"not set ({exc})"            # not glibc: nothing to tune
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    if mallopt(M_MMAP_MAX, 0) != 1 or mallopt(M_TRIM_THRESHOLD, -1) != 1:
        return "not set (mallopt refused)"
    return "heap kept (no mmap per allocation, no trim)"
