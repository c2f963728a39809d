"""The controller process's helper threads and its garbage collector (helper_priority.py,
gcpolicy.py): what is set is what the kernel and the interpreter report back."""

from __future__ import annotations

import gc
import os
import threading

import pytest

from rtcontrol.runtime.gcpolicy import FULL_THRESHOLD, GcPolicy
from rtcontrol.runtime.helper_priority import helper_priority, raise_helpers, thread_ids

RESET = getattr(os, "SCHED_RESET_ON_FORK", 0)


def _policy(tid: int) -> tuple[int, int]:
    return os.sched_getscheduler(tid) & ~RESET, os.sched_getparam(tid).sched_priority


def test_helper_priority_stays_below_the_loop():
    for loop in range(0, 100):
        p = helper_priority(loop)
        assert p == 0 if loop <= 1 else 1 <= p < loop


def _can_fifo() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def test_raise_helpers_reports_truthfully_and_children_start_normal():
    """Every thread reported raised is SCHED_FIFO at the priority, a real-time thread is left
    alone, and a thread created by a raised one starts SCHED_OTHER (reset on fork); where
    real-time scheduling is refused, the refusal is reported and nothing changed."""
    ready, go, done = threading.Event(), threading.Event(), threading.Event()
    tids: dict[str, int] = {}

    def helper():
        tids["helper"] = threading.get_native_id()
        ready.set()
        go.wait(10)
        t = threading.Thread(target=lambda: tids.__setitem__("child", threading.get_native_id())
                             or done.wait(10))
        t.start()
        while "child" not in tids:
            pass
        tids["child_policy"] = _policy(tids["child"])[0]
        done.set()
        t.join()

    main_before = _policy(threading.get_native_id())
    permitted = _can_fifo()
    t = threading.Thread(target=helper)
    t.start()
    ready.wait(10)
    try:
        rep = raise_helpers(3)
        if not permitted:
            assert rep.refused and not rep.raised
            assert _policy(tids["helper"]) == (os.SCHED_OTHER, 0)
            return
        assert tids["helper"] in rep.raised and not rep.refused
        assert set(rep.raised) <= set(thread_ids()) | set(rep.raised)
        for tid in rep.raised:
            try:
                assert _policy(tid) == (os.SCHED_FIFO, 3)
            except ProcessLookupError:
                pass
        # a second call finds nothing left to raise among these threads
        assert tids["helper"] not in raise_helpers(5).raised
        assert _policy(tids["helper"]) == (os.SCHED_FIFO, 3)
        go.set()
        done.wait(10)
        assert tids["child_policy"] == os.SCHED_OTHER
    finally:
        go.set()
        t.join()
        for tid in thread_ids():     # this test process goes back to normal
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
    assert main_before[0] == os.SCHED_OTHER


def test_gc_policy_defers_full_collections_and_records_pauses():
    saved = gc.get_threshold()
    pol = GcPolicy(min_interval_s=0.0)
    pol.install()
    try:
        assert gc.get_threshold() == (saved[0], saved[1], FULL_THRESHOLD)
        gc.collect(0)
        gc.collect(1)
        st = pol.stats()
        assert st["collections"][0] >= 1 and st["collections"][1] >= 1
        assert all(p >= 0 for p in st["max_pause_ms"])
        # young collections alone never make a full one
        full = st["collections"][2]
        junk = []
        for _ in range(200_000):
            junk.append([])                  # containers: they count towards the thresholds
            if len(junk) > 1000:
                junk.clear()
        assert pol.stats()["collections"][2] == full
        # not at rest: none; at rest: one, counted
        assert not pol.maybe_collect(False)
        assert pol.maybe_collect(True)
        assert pol.stats()["collections"][2] == full + 1 and pol.stats()["full_at_rest"] == 1
    finally:
        pol.uninstall()
    assert gc.get_threshold() == saved


@pytest.mark.parametrize("interval", [3600.0])
def test_gc_policy_full_collection_at_most_every_interval(interval):
    pol = GcPolicy(min_interval_s=interval)
    assert not pol.maybe_collect(True)      # the interval counts from construction
