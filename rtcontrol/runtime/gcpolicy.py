"""The cyclic garbage collector in the controller process: watched, and kept out of the loop's way.

A collection holds the interpreter lock from start to end, whichever thread triggers it; the loop
thread cannot run meanwhile. Collections of the young generations take microseconds; a full one
walks every object not frozen at start-up (gc.freeze in the loop's real-time set-up) and took
25-60 ms on the development VM, which is more than max_stall_s at 2 ms. Planning a loaded
trajectory in this process allocated enough to trigger one: the soak's EMCY stops (the emulated
drives' RPDO timeout after a 52-61 ms hole) came from there. Planning now runs in the checker's
worker process (rtcontrol/checker.py); the policy stays for whatever else allocates.

So, while the process runs:
- the young generations are collected automatically as usual (short pauses, most garbage). Short
  only while the per-cycle code keeps nothing alive: only allocations count towards the next young
  collection (tuples from the free list not even those), and one collection walks everything that
  entered the generation since the last. A 20 000-entry history of three tuples per SYNC in the
  emulator made it 5-25 ms every ~20 s at 1 ms (tests/test_young_generation.py keeps that out);
- the full collection is not triggered automatically (its threshold is set out of reach);
- `maybe_collect(quiet)` runs it when the caller says the robot is at rest with its drives
  disabled (IDLE, SAFE_STOPPED), at most every `min_interval_s`; what survives a young
  collection and becomes garbage later waits for that (measured flat by tools/soak).
Every collection's pause is recorded per generation (`stats()`, in `ctl status` as `gc`).
"""

from __future__ import annotations

import gc
import threading
import time
from typing import Any

FULL_THRESHOLD = 1 << 30        # gen1 collections before an automatic full one: never


class GcPolicy:
    def __init__(self, min_interval_s: float = 60.0) -> None:
        self.min_interval_s = min_interval_s
        self.counts = [0, 0, 0]
        self.max_pause_s = [0.0, 0.0, 0.0]
        self.max_pause_thread = ["", "", ""]
        self.full_at_rest = 0
        self._t0 = 0.0
        self._last_full = time.monotonic()
        self._saved: tuple[int, int, int] | None = None
        self._lock = threading.Lock()

    def install(self) -> None:
        if self._saved is None:
            self._saved = gc.get_threshold()
            t0, t1, _ = self._saved
            gc.set_threshold(t0, t1, FULL_THRESHOLD)
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)

    def uninstall(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)
        if self._saved is not None:
            gc.set_threshold(*self._saved)
            self._saved = None

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        # runs inside the collection, under the interpreter lock: keep it to arithmetic
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        g = int(info.get("generation", 0))
        if 0 <= g <= 2:
            pause = time.perf_counter() - self._t0
            self.counts[g] += 1
            if pause > self.max_pause_s[g]:
                self.max_pause_s[g] = pause
                self.max_pause_thread[g] = threading.current_thread().name

    def maybe_collect(self, quiet: bool) -> bool:
        """A full collection now if `quiet` (no drive enabled) and the last is old enough."""
        if not quiet:
            return False
        now = time.monotonic()
        with self._lock:
            if now - self._last_full < self.min_interval_s:
                return False
            self._last_full = now
        gc.collect()
        self.full_at_rest += 1
        return True

    def stats(self) -> dict[str, Any]:
        return {"collections": list(self.counts),
                "max_pause_ms": [round(p * 1e3, 3) for p in self.max_pause_s],
                "max_pause_thread": list(self.max_pause_thread),
                "full_at_rest": self.full_at_rest,
                "automatic_full": self._saved is None}
