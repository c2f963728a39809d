"""A late cycle, then a SYNC sooner than the sync window after it, with a drive answering late.

The whole loop in lockstep with the emulator on the fast fault-matrix trajectory at speed. The
loop's fake clock makes chosen cycles wake 0.6 ms late (SYNC sent then); the next cycle wakes on
time, its SYNC 1.4 ms after the late one, less than the 1.8 ms window. Node 3 answers 1.7 ms after
each SYNC (late_response: past the 1 ms feedback deadline, inside the window): its answer to the
late SYNC leaves after the next SYNC and is stamped after it. It must never be taken as that
cycle's sample. Checked from the MCAP log against the emulator's true pose at every SYNC:

- every drive marked fresh is within half a count of its true angle at that SYNC (a one-cycle-old
  sample is many counts off at this speed), and the estimate, while all are fresh, within the
  fault matrix's bound derived from the geometry;
- one late cycle: node 3 is missing in it and bridged, fresh again (its own answer, queued behind
  the late one) in the next, and nothing stops;
- late and on-time cycles alternating with node 3 late throughout: node 3 is missing in every
  cycle, and the stop is FEEDBACK_LOST in the first cycle where the designed miss rules (on-time
  misses beyond max_missed_feedback, misses beyond the stall limit, or more on-time misses in the
  window than allowed), counted here from the fresh flags and wake lateness, are exceeded.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_fault_matrix import APP, FAST, KIN, MOVING_AT, SAFETY, _estimate_bound, _wait

from rtcontrol.drivers.emulator import FaultSpec
from rtcontrol.runtime.events import Command, Reason, State
from rtcontrol.runtime.replay import read_log
from rtcontrol.system import System

LATE_NS = 600_000                 # the late cycle's wake; the next interval 1.4 ms < the window
ANSWER_US = 1700                  # node 3's answer delay: past the deadline, inside the window
NODE = 3
HALF = 0.5 * APP.robot.drive.rad_per_count


def test_the_scenario_is_the_one_described():
    b, s = APP.bus, SAFETY
    assert b.period_ns - LATE_NS < b.sync_window_us * 1000          # a shortened interval
    assert b.feedback_deadline_us < ANSWER_US < b.sync_window_us     # late, inside the window
    assert LATE_NS + ANSWER_US * 1000 > b.period_ns                  # after the next SYNC
    assert LATE_NS > s.late_wake_s * 1e9                             # the late cycle is late


def run(tmp_path, late_cycles: list[int], answer_cycles: tuple[int, int], horizon: int):
    """Cycles relative to the placement (MOVING_AT cycles after START): `late_cycles` wake
    LATE_NS late; node 3 answers late in answer_cycles = (first, count). Returns records, the
    placement's first cycle."""
    traj_file = tmp_path / "fast.toml"
    traj_file.write_text(FAST)
    system = System(APP, emulator=True, lockstep=True, log_dir=tmp_path, emulator_config=APP.emulator)
    system.start()
    late: dict[int, int] = {}
    placed: dict[str, int] = {}
    try:
        clock, loop, emu = system.clock, system.loop, system.emulator
        sleep = clock.sleep_until

        def sleep_until(t_ns: int) -> None:   # the loop thread: the wake of cycle loop.cycles + 1
            sleep(t_ns)
            extra = late.get(loop.cycles + 1, 0)
            if extra:
                clock.t = t_ns + extra
        clock.sleep_until = sleep_until
        _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est), 30)
        traj = system.load_trajectory(traj_file)
        assert system.loop.submit(Command.ENABLE, timeout=30)[0]
        _wait(system, lambda io: io.state == State.HOLDING, 30)
        assert system.loop.submit(Command.LOAD, traj, timeout=30)[0]
        assert system.loop.submit(Command.START, system.start_arg(), timeout=30)[0]
        _wait(system, lambda io: io.state == State.MOVING, 30)

        def place() -> None:   # in the loop thread, between two cycles: exact placement
            at = loop.cycles + MOVING_AT
            first, count = answer_cycles
            emu.add_faults([FaultSpec("late_response", cycle=at + first, cycles=count, node=NODE,
                                      params={"delay_us": ANSWER_US})])
            late.update({at + k: LATE_NS for k in late_cycles})
            placed["at"] = at
        loop.stall_hook = place
        _wait(system, lambda io: "at" in placed, 30)
        _wait(system, lambda io: io.cycle > placed["at"] + horizon, 60)
    finally:
        problems = system.shutdown()
    assert not problems, problems
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    return read_log(files[0]).records, placed["at"]


def _check_fresh_samples(recs) -> None:
    """Fresh drives within half a count of the true angle; the estimate within the bound."""
    fresh = recs["fresh"].astype(bool)
    q_true = np.array([KIN.ik(*x) for x in recs["x_true"]])
    err = np.abs(recs["q1M"] - q_true)
    bad = np.argwhere((err > HALF + 1e-9) & fresh)
    assert not len(bad), [(int(recs["cycle"][k]), int(i) + 1, float(err[k, i] / (2 * HALF)))
                          for k, i in bad[:5]]
    ok = fresh.all(axis=1) & (recs["verdict"] == 0) & (recs["quick"] == 0) & (recs["state"] != State.IDLE)
    stop = np.flatnonzero(_stopped(recs))
    end = int(stop[0]) if len(stop) else len(recs)
    for k in np.flatnonzero(ok[:end]):
        e = np.abs(recs["x_est"][k] - recs["x_true"][k])
        assert np.all(e <= _estimate_bound(recs["x_true"][k])), (int(recs["cycle"][k]), e)


def _stopped(recs):
    """Cycles with a stop reason other than the shutdown's at the end of the run."""
    return (recs["reason"] != 0) & (recs["reason"] != Reason.SIGNAL)


def _at_speed(recs, i: int) -> None:
    """A one-cycle-old sample would be many half counts off here."""
    assert np.abs(recs["q1M_dot"][i - 1]).max() * APP.controller.period_s > 5 * HALF


def test_one_late_cycle_is_one_bridged_miss(tmp_path):
    recs, at = run(tmp_path, late_cycles=[0], answer_cycles=(0, 1), horizon=40)
    cyc = recs["cycle"].astype(int)
    i = int(np.flatnonzero(cyc == at)[0])
    _at_speed(recs, i)
    assert recs["lateness_ns"][i] == LATE_NS and recs["lateness_ns"][i + 1] == 0
    fresh = recs["fresh"].astype(bool)
    assert fresh[i].tolist() == [True, True, False, True]
    # the next cycle takes node 3's own answer (queued behind the late one), not the late one
    assert fresh[i + 1].all()
    _check_fresh_samples(recs)
    assert recs["missed"][i] == 1 and recs["missed"][i + 1] == 0
    assert not np.any(_stopped(recs))


def _designed_stop(recs, i0: int) -> int:
    """First index from i0 where the miss rules are exceeded, counted from the fresh flags and
    the wake lateness: a run of cycles with a missing drive, its on-time part beyond
    max_missed_feedback or its length beyond the stall limit; per drive, more on-time misses in
    the last miss_window_cycles than max_misses_in_window."""
    late_wake = SAFETY.late_wake_s * 1e9
    stall = max(SAFETY.max_missed_feedback, round(SAFETY.max_stall_s / APP.controller.period_s))
    fresh = recs["fresh"].astype(bool)
    on_time = recs["lateness_ns"] <= late_wake
    run = run_on_time = 0
    for k in range(len(recs)):
        if fresh[k].all():
            run = run_on_time = 0
        else:
            run += 1
            run_on_time += int(on_time[k])
        lo = max(0, k - SAFETY.miss_window_cycles + 1)
        window = max(int(np.sum(on_time[lo:k + 1] & ~fresh[lo:k + 1, n])) for n in range(4))
        if k >= i0 and (run_on_time > SAFETY.max_missed_feedback or run > stall
                        or window > SAFETY.max_misses_in_window):
            return k
    raise AssertionError("the miss rules were never exceeded")


def test_alternating_late_cycles_trip_feedback_lost(tmp_path):
    n = 20
    recs, at = run(tmp_path, late_cycles=list(range(0, n, 2)), answer_cycles=(0, n), horizon=n + 10)
    cyc = recs["cycle"].astype(int)
    i = int(np.flatnonzero(cyc == at)[0])
    _at_speed(recs, i)
    _check_fresh_samples(recs)
    stop = int(np.flatnonzero(_stopped(recs))[0])
    assert recs["reason"][stop] == Reason.FEEDBACK_LOST
    assert stop == _designed_stop(recs, i) and stop < i + n
    # node 3 had no fresh sample from the first late cycle to the stop
    assert not recs["fresh"][i:stop + 1, NODE - 1].any()
    assert recs["state"][-1] == State.SAFE_STOPPED


@pytest.mark.parametrize("late_cycles", [[0], [0, 2, 4]])
def test_without_a_late_answer_a_shortened_interval_costs_nothing(tmp_path, late_cycles):
    """Drives answering at once: every answer arrives before the next SYNC, so after a late
    cycle the shortened interval leaves every drive fresh."""
    recs, at = run(tmp_path, late_cycles=late_cycles, answer_cycles=(1000, 1), horizon=20)
    i = int(np.flatnonzero(recs["cycle"].astype(int) == at)[0])
    assert recs["fresh"][i - 2:i + 10].all()
    _check_fresh_samples(recs)
    assert not np.any(_stopped(recs))
