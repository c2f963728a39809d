"""The reference window the tick hands the predictive controller: flat lists cut from the
RefTable's buffers, against the planner's own (N, 3) window (core.trajectory.Trajectory.window,
numpy indexing), inside the trajectory, across its end (final pose at rest) and off the grid; and
the controller gives the same torques for the flat window as for the arrays."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.core.dynamics import Dynamics
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.predictive import PredictiveController, PredictiveError
from rtcontrol.core.trajectory import trajectory_from_dict
from rtcontrol.runtime.tick import WINDOW_PAD, RefTable

ROOT = Path(__file__).resolve().parents[1]
TS = 0.002
with open(ROOT / "configs" / "robot.toml", "rb") as _f:
    PARAMS = RobotParams.from_dict(tomllib.load(_f), "configs/robot.toml")
with open(ROOT / "configs" / "trajectories" / "paper_spiral_arc.toml", "rb") as _f:
    TRAJ = trajectory_from_dict(tomllib.load(_f), "paper_spiral_arc.toml", TS)
TABLE = RefTable(TRAJ)
N = 25


@pytest.mark.parametrize("k", [0, 1, 400, TABLE.n - N - 1, TABLE.n - N, TABLE.n - 3, TABLE.n + 40])
def test_window_is_the_planned_samples_flat_and_at_rest_after_the_end(k):
    win = TABLE.window(k * TS, N)
    assert win is not None
    for flat, want in zip(win, TRAJ.window(k + 1, N), strict=True):
        assert isinstance(flat, list) and len(flat) == 3 * N
        assert all(type(v) is float for v in flat)
        assert np.array_equal(np.array(flat).reshape(N, 3), want)


def test_no_window_off_the_grid_or_too_far_past_the_end():
    assert TABLE.window(400.5 * TS, N) is None
    assert TABLE.window((TABLE.n + WINDOW_PAD) * TS, N) is None


def test_flat_and_array_windows_give_the_same_torques():
    kin = Kinematics(PARAMS)
    ctl = PredictiveController(PARAMS, Dynamics(PARAMS, kin), kin, TS, {})
    k = 700
    RX, RV, RA = TRAJ.window(k + 1, N)
    x = (RX[0] - RV[0] * TS + [3e-5, -2e-5, 1e-4]).tolist()
    tau_prev = [0.05, -0.02, 0.01, 0.03]
    want = ctl.update(x, RV[0].tolist(), tau_prev, RX, RV, RA, 0.2).tolist()
    win = TABLE.window(k * TS, N)
    assert win is not None
    assert ctl.update(x, RV[0].tolist(), tau_prev, *win, 0.2).tolist() == want
    bad = list(win[0])
    bad[7] = float("nan")
    with pytest.raises(PredictiveError, match="non-finite"):
        ctl.update(x, RV[0].tolist(), tau_prev, bad, win[1], win[2], 0.2)
    with pytest.raises(PredictiveError, match="shape"):
        ctl.update(x, RV[0].tolist(), tau_prev, win[0][:-3], win[1], win[2], 0.2)


def test_consecutive_windows_one_sample_on_are_the_planned_samples():
    """Cycle after cycle the window moves by one sample (the table reuses the last one): every
    window is still the planner's, through the end of the trajectory and after a jump back."""
    table = RefTable(TRAJ)
    ks = [*range(TABLE.n - 60, TABLE.n + 10), 5, 6, 7, 300, 301]
    for k in ks:
        win = table.window(k * TS, N)
        assert win is not None
        for flat, want in zip(win, TRAJ.window(k + 1, N), strict=True):
            assert np.array_equal(np.array(flat).reshape(N, 3), want), k
    first = table.window(302 * TS, N)
    table.window(303 * TS, N)
    assert first is not None
    assert np.array_equal(np.array(first[0]).reshape(N, 3), TRAJ.window(303, N)[0])   # not changed since


def test_a_pickled_table_gives_the_same_windows():
    """The table crosses from the planning worker by pickle; the last-window cache does not."""
    import pickle

    table = RefTable(TRAJ)
    table.window(400 * TS, N)
    copy = pickle.loads(pickle.dumps(table))
    for k in (401, 402, 1000):
        assert copy.window(k * TS, N) == table.window(k * TS, N)
