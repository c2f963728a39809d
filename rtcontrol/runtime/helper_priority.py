"""The controller process's other threads at a real-time priority below the loop's.

Every thread of the process runs Python under one interpreter lock. A normal-priority thread that
holds the lock and is preempted by another process (a busy machine) keeps it until it runs again:
the SCHED_FIFO loop thread, runnable, waits all that time. On the 2-core development VM that was
the soak's stops: the loop woke 52-61 ms late (max_stall_s is 50 ms) while cyclictest at the same
priority, beside it, never saw more than 16 ms; the in-process emulator's drives, starved alike,
timed out their RPDOs (EMCY 0x8250). At a SCHED_FIFO priority below the loop's a helper thread is
not preempted by ordinary processes while it holds the lock, and the loop still preempts it (and
takes the lock within the switch interval).

`raise_helpers` sets every SCHED_OTHER thread of this process to SCHED_FIFO `priority` with
SCHED_RESET_ON_FORK, so processes they start (log writer, trajectory checker, control plane) and
threads they create begin as SCHED_OTHER (the next call raises such threads). Threads already
real-time (the loop) are left alone. It reports what it did; a refusal (no CAP_SYS_NICE / RLIMIT
RTPRIO) leaves everything as it was.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field


@dataclass
class HelperReport:
    raised: list[int] = field(default_factory=list)       # thread ids set this call
    refused: dict[int, str] = field(default_factory=dict)  # thread id -> reason


def thread_ids() -> list[int]:
    try:
        return sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return []


def raise_helpers(priority: int) -> HelperReport:
    rep = HelperReport()
    if priority <= 0:
        return rep
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    for tid in thread_ids():
        try:
            if os.sched_getscheduler(tid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) != os.SCHED_OTHER:
                continue
            os.sched_setscheduler(tid, policy, os.sched_param(priority))
        except ProcessLookupError:
            continue                       # the thread ended meanwhile
        except OSError as exc:
            rep.refused[tid] = exc.strerror or str(exc)
            continue
        rep.raised.append(tid)
    return rep


def helper_priority(loop_priority: int, below: int = 10) -> int:
    """The helpers' priority: `below` under the loop's, at least 1 (0: the loop has none)."""
    if loop_priority <= 1:
        return 0
    return max(1, loop_priority - below)
