"""Safety of the tick: checks during a staged stop, intermittent feedback loss, non-finite torques,
exceptions inside a stage.

The plant is the emulator's mechanism driven directly (no CAN), as in test_tick.py: drive states
follow the tick's request the way a CiA 402 drive ends up after its sequence. Encoder faults are
applied to the quantised angles the tick is fed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.config import load_config_dir
from rtcontrol.core import safety
from rtcontrol.core.geometry import RobotParams
from rtcontrol.drivers import cia402 as c
from rtcontrol.drivers.emulator.mechanism import Mechanism
from rtcontrol.runtime.controller_config import ControllerConfig
from rtcontrol.runtime.events import Command, EventCode, Reason, State
from rtcontrol.runtime.io import DriveRequest, DriveState
from rtcontrol.runtime.record import OUTPUT_FIELDS, TickIO, io_to_record
from rtcontrol.runtime.tick import Tick

ROOT = Path(__file__).resolve().parents[1]
APP = load_config_dir(ROOT / "configs")
TS = APP.controller.period_s
CPR = APP.robot.drive.counts_per_rev
RAD_PER_COUNT = 2 * math.pi / CPR
SAFETY = APP.controller.safety



def _after(request: int, states: list[DriveState]) -> list[DriveState]:
    if request == DriveRequest.ENABLE:
        return [DriveState.OPERATION_ENABLED] * 4
    if request in (DriveRequest.DISABLE, DriveRequest.QUICK_STOP):
        return [DriveState.SWITCH_ON_DISABLED] * 4
    return states


def simulate(n, script=None, *, traj=None, fresh=None, jump=None, tick=None, params: RobotParams = APP.robot,
             cfg: ControllerConfig = APP.controller):
    """Tick + mechanism for n cycles. script: cycle -> command; fresh(k) -> 4 flags;
    jump(k) -> counts added to each encoder. Returns (tick, records, events per cycle, true poses)."""
    tick = tick or Tick(params, cfg)
    mech = Mechanism(params, params.home)
    states = [DriveState.SWITCH_ON_DISABLED] * 4
    tau = [0.0] * 4
    recs, events, poses = [], [], []
    script = script or {}
    for k in range(1, n + 1):
        io = TickIO()
        cmd = script.get(k, 0)
        if cmd == Command.LOAD:
            io.payload = traj
        elif cmd == Command.START and tick.s.loaded is not None:
            io.payload = tick.plan_move(tick.s.x_hold, tick.s.loaded.start)
        off = jump(k) if jump else (0, 0, 0, 0)
        io.cycle = k
        io.t_ns = k * round(TS * 1e9)
        io.q1M[:] = [(round(q * CPR / (2 * math.pi)) + off[i]) * RAD_PER_COUNT for i, q in enumerate(mech.q)]
        io.fresh[:] = list(fresh(k) if fresh else (1, 1, 1, 1))
        io.drive_state[:] = [int(s) for s in states]
        io.command = int(cmd)
        tick.step(io)
        recs.append(io_to_record(io))
        events.append(list(tick.events))
        poses.append([float(v) for v in mech.X])
        states = _after(io.request, states)
        mech.step(tau, TS)
        tau = list(io.tau_cmd) if states[0] == DriveState.OPERATION_ENABLED else [0.0] * 4
    return tick, np.array(recs), events, np.array(poses)


def _codes(events, code):
    return [(k + 1, ev[3]) for k, evs in enumerate(events) for ev in evs if ev[1] == code]


def test_reason_numbers_of_core_safety_match_the_runtime_enum():
    for name in ("FEEDBACK_LOST", "DK_RESIDUAL", "DK_FAILURE", "WORKSPACE", "SINGULARITY",
                 "FOLLOWING_ERROR", "VELOCITY_LIMIT", "TORQUE_RATE", "SATURATION", "NON_FINITE"):
        assert getattr(safety, name) == int(Reason[name]), name


# -- item: a quick-stop verdict during a staged stop escalates ------------------------------------

SHUTDOWN_AT, JUMP_AT, JUMP = 300, 320, 400


def test_encoder_jump_during_the_hold_of_a_shutdown_escalates_to_a_quick_stop():
    """SHUTDOWN while holding starts the staged stop (hold, then disable); an encoder slip of
    400 counts during the hold makes the estimate untrustworthy: the residual verdict must turn
    the stop into a quick stop at once (zero torque), and say so in the log."""
    assert JUMP_AT - SHUTDOWN_AT < round(SAFETY.hold_before_disable_s / TS)   # inside the hold
    _, recs, events, poses = simulate(
        SHUTDOWN_AT + 200, {3: Command.ENABLE, SHUTDOWN_AT: Command.SHUTDOWN},
        jump=lambda k: (JUMP, 0, 0, 0) if k >= JUMP_AT else (0, 0, 0, 0))
    j = JUMP_AT - 1                      # index of the jump's cycle
    assert recs["state"][j - 1] == State.DISABLING and not recs["quick"][j - 1]   # hold phase
    # the jump's own cycle quick-stops: no torque from the bad estimate is ever commanded
    assert recs["quick"][j] and recs["request"][j] == DriveRequest.QUICK_STOP
    assert np.all(recs["tau_cmd"][j:] == 0.0)
    assert np.all(recs["saturated"][j:] == 0)
    assert (JUMP_AT, int(Reason.DK_RESIDUAL)) in _codes(events, EventCode.SAFE_STOP)
    assert recs["reason"][j] == Reason.SIGNAL            # the first reason is kept
    assert recs["verdict"][j] == Reason.DK_RESIDUAL
    assert recs["state"][-1] == State.SAFE_STOPPED
    # the platform was at rest holding: without torque it stays put (today it moved ~4.5 mm)
    moved = np.hypot(*(poses[j:, :2] - poses[j, :2]).T).max()
    assert moved < 1e-5, moved


def test_a_valid_feedback_verdict_during_a_stop_is_logged_once_and_keeps_the_stop_staged():
    """A check that does not make the feedback untrustworthy (here: the pose leaves the
    workspace box because the box is shrunk during the stop) is logged, the stop stays staged."""
    from dataclasses import replace

    _, recs, events, _ = simulate(SHUTDOWN_AT + 200, {3: Command.ENABLE, SHUTDOWN_AT: Command.SHUTDOWN})
    assert not recs["quick"].any() and recs["state"][-1] == State.SAFE_STOPPED
    # the same run with a workspace that excludes the held pose from the shutdown on
    tick = Tick(APP.robot, APP.controller)
    home = APP.robot.home
    small = replace(tick.safety, x=(home[0] + 0.01, home[0] + 0.02), workspace_margin=0.0)
    full = tick.safety

    class Switch:
        def __call__(self, k):
            tick.safety = small if k >= SHUTDOWN_AT + 1 else full
            return (1, 1, 1, 1)
    _, recs, events, _ = simulate(SHUTDOWN_AT + 200, {3: Command.ENABLE, SHUTDOWN_AT: Command.SHUTDOWN},
                                  fresh=Switch(), tick=tick)
    assert not recs["quick"].any()
    assert recs["reason"][-1] == Reason.SIGNAL and recs["state"][-1] == State.SAFE_STOPPED
    logged = _codes(events, EventCode.VERDICT)
    assert logged == [(SHUTDOWN_AT + 1, int(Reason.WORKSPACE))]


# -- item: intermittent feedback loss --------------------------------------------------------------

M, N = SAFETY.miss_window_cycles, SAFETY.max_misses_in_window
LOSS_AT = 200


def _first_window_trip(pattern: np.ndarray) -> int | None:
    """Independent count: first index at which more than N of the last M entries are misses."""
    sums = np.convolve(pattern.astype(int), np.ones(M, dtype=int))[:len(pattern)]
    over = np.flatnonzero(sums > N)
    return int(over[0]) if len(over) else None


def test_node_fresh_one_cycle_in_three_trips():
    """Node 2 fresh in 1 of 3 cycles: never more than 2 misses in a row (max_missed_feedback), yet
    two thirds of its samples are missing; the window count must stop the robot."""
    assert SAFETY.max_missed_feedback >= 2          # the run of misses alone would never trip
    n = LOSS_AT + 1000

    def fresh(k):
        return (1, 0, 1, 1) if k >= LOSS_AT and (k - LOSS_AT) % 3 != 2 else (1, 1, 1, 1)
    _, recs, _, _ = simulate(n, {3: Command.ENABLE}, fresh=fresh)
    pattern = np.array([not fresh(k)[1] for k in range(1, n + 1)])
    expected = _first_window_trip(pattern)
    assert expected is not None
    stopped = np.flatnonzero(recs["reason"] != 0)
    assert len(stopped), "intermittent loss never stopped the robot"
    assert int(stopped[0]) == expected
    assert recs["reason"][stopped[0]] == Reason.FEEDBACK_LOST
    assert recs["request"][stopped[0]] == DriveRequest.QUICK_STOP
    assert recs["state"][-1] == State.SAFE_STOPPED


@pytest.mark.parametrize("every", [math.ceil(M / N), math.ceil(M / N) - 1])
def test_window_limit_is_exact(every):
    """One miss every P cycles puts ceil(M / P) misses into some window of M cycles: at most N
    is bridged, more stops (at the first cycle the independent count exceeds N)."""
    n = LOSS_AT + 3 * M

    def fresh(k):
        return (1, 1, 0, 1) if k >= LOSS_AT and (k - LOSS_AT) % every == 0 else (1, 1, 1, 1)
    _, recs, _, _ = simulate(n, {3: Command.ENABLE}, fresh=fresh)
    expected = _first_window_trip(np.array([not fresh(k)[2] for k in range(1, n + 1)]))
    stopped = np.flatnonzero(recs["reason"] != 0)
    if math.ceil(M / every) <= N:
        assert expected is None and not len(stopped)
    else:
        assert expected is not None and int(stopped[0]) == expected


def test_window_survives_a_restore():
    """The window is carried in the record: a tick restored mid-pattern stops at the same cycle."""
    n = LOSS_AT + 300

    def fresh(k):
        return (1, 0, 1, 1) if k >= LOSS_AT and (k - LOSS_AT) % 3 != 2 else (1, 1, 1, 1)
    _, recs, _, _ = simulate(n, {3: Command.ENABLE}, fresh=fresh)
    start = LOSS_AT + 10
    tick = Tick(APP.robot, APP.controller)
    tick.restore(recs[start - 1])
    for rec in recs[start:]:
        io = tick.rerun_step(rec)
        out = io_to_record(io)
        for f in OUTPUT_FIELDS:
            assert np.array_equal(np.asarray(out[f]), np.asarray(rec[f]), equal_nan=True), (f, rec["cycle"])


# -- item: non-finite torques and exceptions inside a stage ----------------------------------------

BAD_AT = 150


def _hold_then(fault_at: int, inject) -> tuple[Tick, np.ndarray, list]:
    tick = Tick(APP.robot, APP.controller)
    inject(tick, fault_at)
    tick_, recs, events, _ = simulate(fault_at + 120, {3: Command.ENABLE}, tick=tick)
    return tick_, recs, events


def _controller_output(value):
    def inject(tick, at):
        real = tick.controller.update_lists   # the wrench law's per-cycle entry (lists)
        calls = {"n": 0}

        def update(*args):
            w = real(*args)
            calls["n"] += 1
            if tick.s.state_cycles and tick.s.t_prev_ns == at * round(TS * 1e9):
                w = [value, 0.0, 0.0]
            return w
        tick.controller.update_lists = update
    return inject


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_torque_is_never_sent_nor_kept(value):
    tick, recs, events = _hold_then(BAD_AT, _controller_output(value))
    assert np.isfinite(recs["tau_cmd"]).all()
    assert all(math.isfinite(t) for t in tick.s.tau_prev)
    j = BAD_AT - 1
    assert recs["state"][j - 1] == State.HOLDING
    assert np.all(recs["tau_cmd"][j:] == 0.0)
    assert recs["request"][j] == DriveRequest.QUICK_STOP
    assert recs["state"][-1] == State.SAFE_STOPPED
    assert recs["reason"][j] == Reason["NON_FINITE"]
    assert (BAD_AT, int(Reason["NON_FINITE"])) in _codes(events, EventCode.SAFE_STOP)


def test_non_finite_torque_maps_to_zero_per_mille():
    scale = c.DriveScaling(units_per_rev=80000.0, gear_ratio=10.0, rated_torque_mnm=500, max_permille=1000)
    assert [scale.torque_to_permille(v) for v in (math.nan, math.inf, -math.inf)] == [0, 0, 0]
    assert scale.torque_to_permille(1e9) == 1000 and scale.torque_to_permille(-1e9) == -1000


def test_exactly_singular_jacobian_in_the_distribution_is_an_orderly_quick_stop(monkeypatch):
    """The real distribution fed an exactly rank-2 J1 (its first two rows equal, third and fourth
    zero) raises; the tick must turn that into a quick stop with a reason, not an exception."""
    import rtcontrol.core.control as control_mod
    from rtcontrol.core.distribution import distribute, distribute12, distribute_rows

    J_sing = [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]
    J_sing12 = tuple(v for r in J_sing for v in r)
    with pytest.raises((ZeroDivisionError, ArithmeticError, ValueError)):
        distribute(J_sing, [1.0, 0.0, 0.0], 0.0, 5.0)
    state = {"on": False}

    def dist(J1, *args):
        return distribute_rows(J_sing if state["on"] else J1, *args)

    def dist12(J1, *args):
        return distribute12(J_sing12 if state["on"] else J1, *args)
    # the controllers' per-cycle calls (row lists; the P law's with J1 as a 12-tuple)
    monkeypatch.setattr(control_mod, "distribute_rows", dist)
    monkeypatch.setattr(control_mod, "distribute12", dist12)

    def fresh(k):
        state["on"] = k >= BAD_AT
        return (1, 1, 1, 1)
    tick, recs, events, _ = simulate(BAD_AT + 120, {3: Command.ENABLE}, fresh=fresh)
    j = BAD_AT - 1
    assert recs["state"][j - 1] == State.HOLDING
    assert recs["request"][j] == DriveRequest.QUICK_STOP and np.all(recs["tau_cmd"][j:] == 0.0)
    assert recs["state"][-1] == State.SAFE_STOPPED
    assert recs["reason"][j] == Reason["STAGE_ERROR"]
    stage_events = _codes(events, EventCode["STAGE_ERROR"])
    assert stage_events[0][0] == BAD_AT and len(stage_events) == 1     # logged once, not per cycle
    assert "control" in tick.s.last_error


@pytest.mark.parametrize("where", ["estimator", "reference"])
def test_exception_in_any_stage_is_an_orderly_quick_stop(where):
    tick = Tick(APP.robot, APP.controller)
    if where == "estimator":
        real = tick.estimator.step

        def step(*args):
            if tick.s.t_prev_ns == BAD_AT * round(TS * 1e9):
                raise RuntimeError("injected")
            return real(*args)
        tick.estimator.step = step
    else:
        real_ref = tick._reference

        def ref(io):
            if io.cycle == BAD_AT:
                raise IndexError("injected")
            return real_ref(io)
        tick._reference = ref
    _, recs, events, _ = simulate(BAD_AT + 120, {3: Command.ENABLE}, tick=tick)
    j = BAD_AT - 1
    assert recs["request"][j] == DriveRequest.QUICK_STOP and np.all(recs["tau_cmd"][j:] == 0.0)
    assert recs["state"][-1] == State.SAFE_STOPPED
    assert recs["reason"][j] == Reason["STAGE_ERROR"]
    assert np.isfinite(recs["tau_cmd"]).all()


# -- rest chatter of the PD + feedforward controller with its velocity observer ----------------------

def _pd_ff_cfg():
    from dataclasses import replace
    return replace(APP.controller, controller="pd_ff")


def test_pd_ff_rest_torque_chatter_stays_below_a_one_count_dither():
    """After a move, holding still: the torque's standard deviation per drive stays below the
    torque a one-count dither of every encoder (worst sign pattern) produces through the
    controller: stiffness on the pose step, damping on the observer's velocity step (at most
    beta / Ts times the pose step), the delay compensation on that velocity."""
    from rtcontrol.core.dynamics import Dynamics
    from rtcontrol.core.kinematics import Kinematics
    from rtcontrol.core.trajectory import plan_point_to_point

    cfg = _pd_ff_cfg()
    assert cfg.observer_hz > 0.0
    home = list(APP.robot.home)
    goal = [home[0] + 0.02, home[1] + 0.01, home[2] + 0.02]
    traj = plan_point_to_point(home, goal, TS, 0.1, 0.5)
    n_move = round(traj.duration / TS)
    hold = 1200
    tick, recs, _, _ = simulate(20 + n_move + hold, {3: Command.ENABLE, 10: Command.LOAD, 12: Command.START},
                                traj=traj, cfg=cfg)
    rest = recs[-(hold - 200):]
    assert np.all(rest["state"] == State.HOLDING) and np.all(rest["reason"] == 0)
    std = rest["tau_cmd"].std(axis=0)

    kin = Kinematics(APP.robot)
    x = rest["x_est"][-1]
    J = np.array(kin.jacobian(*x))
    P = np.linalg.pinv(J)                       # pose step of a joint step
    Mx = Dynamics(APP.robot, kin).mass_matrix(list(x))
    lam = math.exp(-2 * math.pi * cfg.observer_hz * TS)
    beta = (1 - lam) ** 2
    kp, kd = cfg.pd_ff.kp, cfg.pd_ff.kd
    worst = np.zeros(4)
    for signs in np.array(np.meshgrid(*[[-1, 1]] * 4)).T.reshape(-1, 4):
        dx = P @ (signs * RAD_PER_COUNT)
        dv = beta / TS * dx
        F = Mx @ (kp * (dx + dv * TS) + kd * dv)
        tau = J @ np.linalg.solve(J.T @ J, F)   # minimum-norm distribution
        worst = np.maximum(worst, np.abs(tau))
    assert np.all(std <= worst), (std, worst)


def test_observer_state_survives_a_restore():
    from rtcontrol.core.trajectory import plan_point_to_point

    cfg = _pd_ff_cfg()
    home = list(APP.robot.home)
    traj = plan_point_to_point(home, [home[0] + 0.02, home[1], home[2]], TS, 0.1, 0.5)
    script = {3: Command.ENABLE, 10: Command.LOAD, 12: Command.START}
    _, recs, _, _ = simulate(300, script, traj=traj, cfg=cfg)
    start = 100
    tick = Tick(APP.robot, cfg)
    tick.rerun_trajectory = traj
    tick.s.loaded = traj
    tick.restore(recs[start - 1])
    for rec in recs[start:]:
        out = io_to_record(tick.rerun_step(rec))
        for f in OUTPUT_FIELDS:
            assert np.array_equal(np.asarray(out[f]), np.asarray(rec[f]), equal_nan=True), (f, rec["cycle"])
