"""A command's planning runs in the worker process, never in the process of the control loop.

`load` (TOML parse, planning, checks, the loop's RefTable), `move` and the move to a
trajectory's start are done by the checker's worker; the controller process gets a ready
trajectory. Shown by making every planning function of this process raise: the loads, moves and
starts still work (lockstep on the emulator, as the daemon runs them), the errors come back as
the same one line the planning itself raises, and the log still holds each trajectory's text.
"""

from __future__ import annotations

import math
import os
import pickle
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_integration import APP

import rtcontrol.checker
import rtcontrol.core.trajectory
import rtcontrol.core.trajectory_check
import rtcontrol.runtime.tick
from rtcontrol.checker import PlanningFailed, PlanRequest, TrajectoryChecker, config_error, plan
from rtcontrol.core.validate import ConfigError
from rtcontrol.runtime.events import State
from rtcontrol.runtime.replay import read_log
from rtcontrol.runtime.tick import Command, RefTable
from rtcontrol.system import System
from rtcontrol.trajectory_file import load_trajectory

ROOT = Path(__file__).resolve().parents[1]
TRAJ = ROOT / "configs" / "trajectories"
TS = APP.controller.period_s
OUTSIDE = ('name = "too far"\nstart = [0.0, 0.0, 0.0]\n[[segments]]\ntype = "line"\n'
           'to = [0.15, 0.0]\nduration = 1.0\n')


def _no_planning_here(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every way this process could plan, check or tabulate a trajectory now raises."""
    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("planned in the controller process")

    monkeypatch.setattr(rtcontrol.checker, "_plan", boom)
    monkeypatch.setattr(rtcontrol.checker, "check", boom)
    monkeypatch.setattr(rtcontrol.core.trajectory, "trajectory_from_dict", boom)
    monkeypatch.setattr(rtcontrol.core.trajectory, "plan_point_to_point", boom)
    monkeypatch.setattr(rtcontrol.core.trajectory_check, "check_trajectory", boom)
    monkeypatch.setattr(rtcontrol.runtime.tick, "_tabulate", boom)


def _wait(system: System, pred, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not pred(system.loop.io):
        assert system.thread.is_alive() and time.monotonic() < end
        time.sleep(0.005)


@pytest.fixture(scope="module")
def checker():
    c = TrajectoryChecker(APP.robot)
    c.warm_up()
    yield c
    c.close()


def test_a_plan_comes_back_ready_from_another_process(checker, monkeypatch):
    text = (TRAJ / "paper_spiral_arc.toml").read_text()
    reference = load_trajectory(TRAJ / "paper_spiral_arc.toml", TS)   # planned here, before the ban
    _no_planning_here(monkeypatch)
    out = checker.plan(PlanRequest("text", TS, text, "paper_spiral_arc.toml"))
    assert out.error is None and out.failure == ""
    assert out.pid not in (0, os.getpid()) and out.pid == checker.worker_pid
    traj = out.traj
    table = traj._ref_table            # built there: tabulating raises here
    assert isinstance(table, RefTable)
    assert np.array_equal(traj.X, reference.X) and np.array_equal(traj.Xd, reference.Xd)
    for k in (0, 1, len(reference.X) // 2, len(reference.X) - 2):   # the last one is the end, at rest
        X, Xd, Xdd = table.sample(k * TS)
        assert X == reference.X[k].tolist() and Xd == reference.Xd[k].tolist()
        assert Xdd == reference.Xdd[k].tolist()


def test_errors_from_the_worker_read_as_the_planning_raised_them(checker):
    # the same requests planned on this thread (in_process) give the reference messages
    here = TrajectoryChecker(APP.robot, in_process=True)
    for text, label in ((OUTSIDE, "far.toml"), ("x = [", "syntax.toml"), ("start = 3", "odd.toml")):
        got, want = (c.plan(PlanRequest("text", TS, text, label)) for c in (checker, here))
        assert got.pid != want.pid and got.error is not None
        assert got.error == want.error
        exc = config_error(*got.error)
        assert isinstance(exc, ConfigError) and str(exc) == got.error[0]
        assert label in str(exc)
    far = checker.plan(PlanRequest("text", TS, OUTSIDE, "far.toml")).error
    assert far is not None and "outside the workspace" in far[0]
    odd = checker.plan(PlanRequest("bogus", TS))
    assert odd.traj is None and odd.failure == "ValueError: unknown plan kind 'bogus'"


def test_a_killed_worker_is_replaced_and_the_request_answered():
    c = TrajectoryChecker(APP.robot)
    try:
        c.warm_up()
        end = time.monotonic() + 60
        while c.worker_pid is None:
            assert time.monotonic() < end
            time.sleep(0.02)
        first = c.worker_pid
        os.kill(first, signal.SIGKILL)
        out = c.plan(PlanRequest("text", TS, (TRAJ / "line_arc.toml").read_text(), "line_arc.toml"))
        assert out.traj is not None and out.pid not in (first, os.getpid())
        assert c.restarts == 1 and not c.in_process and c.fallback_reason == ""
        assert any(v.kind == "workspace" for v in c.check(
            rtcontrol.core.trajectory.trajectory_from_dict(
                {"start": [0.0, 0.0, 0.0], "segments": [{"type": "line", "to": [0.15, 0.0],
                                                         "duration": 1.0}]}, "far", TS)))
    finally:
        c.close()


def test_load_move_and_start_plan_nothing_in_the_loop_process(tmp_path, monkeypatch):
    """The daemon's path in lockstep: load (text), start with a move to the start, move; the
    controller process plans nothing, the loop runs them, the log holds every text."""
    system = System(APP, emulator=True, lockstep=True, log_dir=tmp_path,
                    emulator_config=dict(APP.emulator or {}))
    system.checker = TrajectoryChecker(APP.robot)   # the daemon's worker, in a lockstep run
    system.start()
    try:
        _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est))
        assert system.loop.submit(Command.ENABLE, timeout=30)[0]
        _wait(system, lambda io: io.state == State.HOLDING)
        _no_planning_here(monkeypatch)
        text = (TRAJ / "line_arc.toml").read_text()
        traj, text_id = system.load_trajectory_text(text, "line_arc.toml")
        assert system.last_planner_pid not in (0, os.getpid())
        assert text_id and system.loop.submit(Command.LOAD, (traj, text_id), timeout=30)[0]
        move = system.start_arg()       # line_arc does not start at the held home pose
        assert move is not None and np.allclose(move.end, traj.start)
        ok, msg = system.loop.submit(Command.START, move, timeout=30)
        assert ok and msg == "moving to the start pose", msg
        _wait(system, lambda io: io.state == State.MOVING)
        _wait(system, lambda io: io.state == State.HOLDING)
        assert np.allclose(system.loop.io.x_hold, traj.end, atol=1e-12)
        target = (0.01, 0.01, 0.0)
        loaded = system.move_to(target)
        assert system.loop.submit(Command.LOAD, loaded, timeout=30)[0]
        assert system.loop.submit(Command.START, None, timeout=30)[0]
        _wait(system, lambda io: io.state == State.MOVING)
        _wait(system, lambda io: io.state == State.HOLDING)
        assert np.allclose(system.loop.io.x_hold, target, atol=1e-12)
        with pytest.raises(ConfigError, match="outside the workspace") as refused:
            system.load_trajectory_text(OUTSIDE, "far.toml")
        assert "\n" not in " ".join(str(refused.value).split())
        assert system.loop.submit(Command.DISABLE, timeout=30)[0]
        _wait(system, lambda io: io.state == State.IDLE)
    finally:
        monkeypatch.undo()
        assert not system.shutdown()
    log = read_log(next(tmp_path.glob("*.mcap")))
    texts = [str(t.get("text", "")) for t in log.texts]
    assert text in texts
    assert any("move to (0.010000, 0.010000, 0.000000)" in t for t in texts)


def test_a_planning_failure_other_than_a_config_error_is_one_line(monkeypatch):
    system = System(APP, emulator=True, lockstep=True)     # not started: planning only
    monkeypatch.setattr(system.checker, "plan", lambda req: plan(APP.robot, PlanRequest("bogus", TS)))
    with pytest.raises(PlanningFailed, match="^ValueError: unknown plan kind 'bogus'$"):
        system.load_trajectory_text("anything", "x.toml")


# -- the table the worker builds ----------------------------------------------------------------

class ListTable:
    """The RefTable as it was (a list per sample): the reference the flat buffers must match."""

    def __init__(self, traj):
        self.Ts, self.X, self.Xd, self.Xdd = traj.Ts, traj.X.tolist(), traj.Xd.tolist(), traj.Xdd.tolist()
        self.n, self.duration, self.end = len(self.X), float(traj.duration), [float(v) for v in traj.end]

    def sample(self, t):
        if t <= 0.0:
            return list(self.X[0]), list(self.Xd[0]), list(self.Xdd[0])
        if t >= self.duration:
            return list(self.end), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        u = t / self.Ts
        k = int(u)
        f = u - k
        if f > 1.0 - 1e-9:
            k, f = k + 1, 0.0
        if f < 1e-9 or k + 1 >= self.n:
            k = min(k, self.n - 1)
            return list(self.X[k]), list(self.Xd[k]), list(self.Xdd[k])
        X0, X1, V0, V1 = self.X[k], self.X[k + 1], self.Xd[k], self.Xd[k + 1]
        A0, A1 = self.Xdd[k], self.Xdd[k + 1]
        h = self.Ts
        f2, f3 = f * f, f * f * f
        h00, h10, h01, h11 = 2 * f3 - 3 * f2 + 1, f3 - 2 * f2 + f, -2 * f3 + 3 * f2, f3 - f2
        return ([h00 * X0[j] + h10 * h * V0[j] + h01 * X1[j] + h11 * h * V1[j] for j in range(3)],
                [V0[j] + f * (V1[j] - V0[j]) for j in range(3)],
                [A0[j] + f * (A1[j] - A0[j]) for j in range(3)])


_SPIRAL = load_trajectory(TRAJ / "paper_spiral_arc.toml", TS)
_TABLES = (RefTable(_SPIRAL), pickle.loads(pickle.dumps(RefTable(_SPIRAL))))
_LISTS = ListTable(_SPIRAL)


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-0.01, max_value=_SPIRAL.duration + 0.01, allow_nan=False))
def test_flat_table_samples_bit_identical_to_the_list_table(t):
    want = _LISTS.sample(t)
    for table in _TABLES:          # as built, and after crossing a process boundary
        assert table.sample(t) == want
