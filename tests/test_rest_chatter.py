"""Torque chatter at rest (issue 13 item 4) and the observer that removes it.

- The observer's gains place its error poles where its bandwidths say (eigenvalues of the error
  dynamics, computed here), and a constant unmodelled acceleration leaves no steady-state error
  with the disturbance state, the closed-form bias 2 d0 / (2 pi f) without it.
- Every controller, in lockstep over the virtual bus against the emulator, holding still after the
  paper trajectory: the commanded torque's standard deviation per drive stays below a bound derived
  here from the quantisation (half a count per encoder), the pose it makes (J1^+), the observer's
  impulse response (from its poles, by Ackermann's formula, independent of the code's closed form)
  and the controller's own linear map at rest (finite differences of its update): for a linear map,
  |tau - tau0| <= (count / 2) * l1 norm of the impulse response from the encoders to the torque,
  and the standard deviation cannot exceed that. It also stays below the 0.03 N m the issue asks.
- The tracking on the paper trajectory with the rest measures is not worse than with differenced
  counts, run in the same test.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol.config import load_config_dir
from rtcontrol.core.dynamics import Dynamics
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.predictive import PredictiveController
from rtcontrol.core.velocity_observer import VelocityObserver, observer_gains
from rtcontrol.runtime.events import Command, State
from rtcontrol.runtime.replay import read_log
from rtcontrol.runtime.tick import Tick
from rtcontrol.system import System

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
PAPER = CONFIGS / "trajectories/paper_spiral_arc.toml"
APP = load_config_dir(CONFIGS)
TS = APP.controller.period_s
RPC = APP.robot.drive.rad_per_count
SPEC_STD = 0.03           # N m, issue 13 item 4
HOLD_S = 2.0
SETTLE_S = 0.4


def _A(Ts: float) -> np.ndarray:
    return np.array([[1.0, Ts, 0.5 * Ts * Ts], [0.0, 1.0, Ts], [0.0, 0.0, 1.0]])


def _ackermann(Ts: float, poles: list[float]) -> np.ndarray:
    """Gain L of the current-form observer (x = x- + L (y - H x-), x- = A x) whose error dynamics
    (I - L H) A = A - L (H A) have the given poles."""
    A = _A(Ts)
    C = np.array([[1.0, 0.0, 0.0]]) @ A
    O = np.vstack([C, C @ A, C @ A @ A])
    phi = np.eye(3)
    for p in poles:
        phi = phi @ (A - p * np.eye(3))
    return phi @ np.linalg.solve(O, np.array([0.0, 0.0, 1.0]))


@settings(max_examples=60, deadline=None)
@given(f=st.floats(0.2, 100.0), ratio=st.floats(0.0, 1.0), Ts=st.sampled_from([0.001, 0.002, 0.004]))
def test_observer_gains_place_the_poles(f, ratio, Ts):
    fd = f * ratio
    g, h, k = observer_gains(Ts, f, fd)
    L = np.array([g, h / Ts, k / (Ts * Ts)])
    E = (np.eye(3) - np.outer(L, [1.0, 0.0, 0.0])) @ _A(Ts)
    lam, mu = math.exp(-2 * math.pi * f * Ts), math.exp(-2 * math.pi * fd * Ts)
    # a double root is sensitive (error ~ sqrt(eps)): compare the characteristic polynomials
    np.testing.assert_allclose(np.poly(E), np.poly([lam, lam, mu]), atol=1e-12)
    if fd > 0.0:
        np.testing.assert_allclose(L, _ackermann(Ts, [lam, lam, mu]), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("fd", [0.0, 1.0])
def test_constant_disturbance_leaves_no_static_error_with_the_disturbance_state(fd):
    """A double integrator pushed by a constant acceleration d0 the model does not know, measured
    exactly: with the disturbance state the observer's pose, velocity and disturbance converge to
    the truth; without it (the alpha-beta filter, g = 1 - l^2, h = (1 - l)^2) the velocity keeps
    the steady-state bias of its error recursion, Ts d0 (g / h - 1/2) (~ 2 d0 / (2 pi f))."""
    f, d0, n = 10.0, 0.4, 20000
    obs = VelocityObserver(TS, f, None, fd)
    x = np.zeros(3)
    v = np.zeros(3)
    xh, vh, dh = [0.0] * 3, [0.0] * 3, [0.0] * 3
    for _ in range(n):
        x = x + v * TS + 0.5 * d0 * TS * TS
        v = v + d0 * TS
        xh, vh, dh = obs.step_accel(xh, vh, dh, x.tolist(), [0.0] * 3, TS)
    if fd > 0.0:
        np.testing.assert_allclose(dh, d0, rtol=1e-6)
        np.testing.assert_allclose(vh, v, atol=1e-6 * d0)
        np.testing.assert_allclose(xh, x, atol=1e-9 * d0)
    else:
        bias = v - np.array(vh)
        lam = math.exp(-2 * math.pi * f * TS)
        g, h = 1 - lam * lam, (1 - lam) ** 2
        np.testing.assert_allclose(bias, TS * d0 * (g / h - 0.5), rtol=1e-6)
        assert bias[0] == pytest.approx(2 * d0 / (2 * math.pi * f), rel=0.05)


# -- the closed loop in lockstep ----------------------------------------------------------------

def _run(app, hold_s=HOLD_S):
    """Enable, the paper trajectory, hold hold_s, disable; the log's records."""
    def wait(pred, timeout=300.0):
        end = time.monotonic() + timeout
        while not pred(system.loop.io):
            assert system.thread.is_alive(), "control loop ended"
            assert time.monotonic() < end, "timed out"
            time.sleep(0.002)

    with tempfile.TemporaryDirectory() as tmp:
        system = System(app, emulator=True, lockstep=True, log_dir=tmp, emulator_config=APP.emulator)
        system.start()
        try:
            wait(lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est))
            traj = system.load_trajectory(PAPER)
            assert system.loop.submit(Command.ENABLE, timeout=60)[0]
            wait(lambda io: io.state == State.HOLDING)
            assert system.loop.submit(Command.LOAD, traj, timeout=60)[0]
            assert system.loop.submit(Command.START, system.start_arg(), timeout=60)[0]
            wait(lambda io: io.state == State.MOVING)
            wait(lambda io: io.state in (State.HOLDING, State.SAFE_STOPPED))
            assert system.loop.io.state == State.HOLDING
            n = round(hold_s / TS)
            wait(lambda io: io.state_cycles >= n)
            assert system.loop.submit(Command.DISABLE, timeout=60)[0]
            wait(lambda io: io.state == State.IDLE)
        finally:
            problems = system.shutdown()
        assert not problems, problems
        (f,) = sorted(Path(tmp).glob("*.mcap"))
        recs = read_log(f).records
    assert (recs["reason"][:-1] == 0).all()
    return recs


def _with(controller, **ctl):
    ctl_cfg = dataclasses.replace(APP.controller, controller=controller, **ctl)
    return dataclasses.replace(APP, controller=ctl_cfg)


def _raw(controller):
    return _with(controller, velocity_observer_hz=0.0, controller_observer_hz={})


@pytest.fixture(scope="module")
def runs():
    return {c: {"raw": _run(_raw(c)), "default": _run(_with(c))} for c in ("p", "pd_ff", "predictive")}


def _rest(recs):
    return recs[(recs["state"] == State.HOLDING) & (recs["state_cycles"] >= round(SETTLE_S / TS))]


def _impulse(cfg, tick, n=4000):
    """Per coordinate, the response of the controller's pose and velocity inputs to a unit error
    in the measured pose at k = 0 (the plant held still): (hx, hv), each (n,)."""
    hx, hv = np.zeros(n), np.zeros(n)
    f = cfg.observer_hz
    if f <= 0.0:                         # the estimate itself, its differenced velocity
        hx[0] = 1.0
        hv[0], hv[1] = 1.0 / TS, -1.0 / TS
        return hx, hv
    lam = math.exp(-2 * math.pi * f * TS)
    mu = math.exp(-2 * math.pi * cfg.observer_disturbance_hz * TS)
    L = _ackermann(TS, [lam, lam, mu])
    E = (np.eye(3) - np.outer(L, [1.0, 0.0, 0.0])) @ _A(TS)
    lag = tick.obs_lag
    e_prev = np.zeros(3)
    e = L.copy()                         # estimation error after the impulse
    for k in range(n):
        hx[k] = e[0] if cfg.observer_on_pose else (1.0 if k == 0 else 0.0)
        hv[k] = e[1] - lag * e_prev[2]   # the velocity `lag` seconds back along the acceleration
        e_prev, e = e, E @ e
    return hx, hv


def _linear_map(tick, x0):
    """Torque per unit pose and velocity error (4x3 each) and per previous torque (4x4) at rest at
    x0, by central differences of the controller's update."""
    zero = [0.0, 0.0, 0.0]
    kin = tick.kin
    J = np.array(kin.jacobian(*x0))

    predictive = isinstance(tick.controller, PredictiveController)
    if predictive:
        p = tick.controller
        N = p.horizon
        R = np.tile(x0, (N, 1))
        Z = np.zeros((N, 3))

        def tau(x, v, u):
            return np.asarray(p.update(list(x), list(v), list(u), R, Z, Z, APP.controller.preload))
    else:
        def tau(x, v, u):
            F = np.asarray(tick.controller.update(list(x), list(v), list(x0), zero, zero))
            return J @ np.linalg.solve(J.T @ J, F)      # minimum-norm distribution (preload 0)

    base = [np.asarray(x0, float), np.zeros(3), np.zeros(4)]
    out = []
    for i, h in ((0, 1e-7), (1, 1e-6), (2, 1e-4)):
        cols = []
        for j in range(len(base[i])):
            plus = [b.copy() for b in base]
            minus = [b.copy() for b in base]
            plus[i][j] += h
            minus[i][j] -= h
            cols.append((tau(*plus) - tau(*minus)) / (2 * h))
        out.append(np.array(cols).T)
    Tx, Tv, Tu = out
    if not predictive:
        Tu = np.zeros((4, 4))
    return Tx, Tv, Tu, J


def rest_bound(cfg, x0):
    """Largest |tau - tau_rest| per drive for encoder errors within half a count (linear map)."""
    tick = Tick(APP.robot, cfg)
    hx, hv = _impulse(cfg, tick)
    Tx, Tv, Tu, J = _linear_map(tick, x0)
    P = np.linalg.pinv(J)                 # pose error per joint error
    total = np.zeros(4)
    for j in range(4):
        dx = P[:, j]
        t_prev = np.zeros(4)
        acc = np.zeros(4)
        for k in range(len(hx)):
            t = Tx @ (dx * hx[k]) + Tv @ (dx * hv[k]) + Tu @ t_prev
            acc += np.abs(t)
            t_prev = t
        total += acc
    return 0.5 * RPC * total


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["p", "pd_ff", "predictive"])
def test_rest_torque_chatter_below_the_quantisation_bound(runs, controller):
    cfg = _with(controller).controller
    assert cfg.observer_hz > 0.0, "the configured rest measure is off"
    rest = _rest(runs[controller]["default"])
    assert len(rest) > 0.8 * (HOLD_S - SETTLE_S) / TS
    std = rest["tau_cmd"].std(axis=0)
    bound = rest_bound(cfg, rest["x_est"][-1])
    assert np.all(std <= bound), (std, bound)
    assert np.all(std <= SPEC_STD), std
    # the same bound for differenced counts lies above the specification: the measure is needed
    raw_bound = rest_bound(_raw(controller).controller, rest["x_est"][-1])
    assert raw_bound.max() > SPEC_STD, raw_bound


def _figures(recs):
    m = recs[recs["state"] == State.MOVING]
    out = {}
    for name, e in (("track", m["x_ref"] - m["x_true"]), ("est", m["x_est"] - m["x_true"])):
        r = np.hypot(e[:, 0], e[:, 1])
        out[f"{name}_rms"] = float(np.sqrt(np.mean(r * r)))
        out[f"{name}_max"] = float(r.max())
        out[f"{name}_psi_rms"] = float(np.sqrt(np.mean(e[:, 2] ** 2)))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["p", "pd_ff", "predictive"])
def test_tracking_not_worse_than_with_differenced_counts(runs, controller):
    """Reference against true pose: RMS, max (xy) and psi RMS no worse. The estimate against the
    true pose is the feedback DK estimator's, which the observer does not change (it runs beside
    it): its RMS within 2 % (both at the quantisation floor), its max (a maximum of quantisation
    errors, which moves with the path by micrometres) within the quantisation bound of
    test_integration, twice the least-squares pose error of half a count per encoder."""
    raw = _figures(runs[controller]["raw"])
    new = _figures(runs[controller]["default"])
    for key in ("track_rms", "track_max", "track_psi_rms"):
        assert new[key] <= raw[key], (key, new[key], raw[key])
    assert new["est_rms"] <= 1.02 * raw["est_rms"], (new, raw)
    m = runs[controller]["default"]
    m = m[m["state"] == State.MOVING]
    kin = Kinematics(APP.robot)
    for k in range(0, len(m), 50):
        P = np.linalg.pinv(np.array(kin.jacobian(*m["x_true"][k])))
        bound = 2.0 * np.abs(P).sum(axis=1) * 0.5 * RPC
        assert np.all(np.abs(m["x_est"][k] - m["x_true"][k]) <= bound), k


def test_dynamics_observer_model_matches_the_plant_model():
    """The acceleration the observer predicts with is the forward dynamics of the wrench: at a few
    states, Mx a + C Xd + J1^T tau_f(J1 Xd) reproduces the wrench (inverse dynamics, a second path)."""
    dyn = Dynamics(APP.robot, Kinematics(APP.robot))
    rng = np.random.default_rng(4)
    home = np.asarray(APP.robot.home)
    for _ in range(5):
        X = home + rng.uniform(-0.02, 0.02, 3) * [1, 1, 2]
        Xd = rng.uniform(-0.1, 0.1, 3)
        F = rng.uniform(-20, 20, 3)
        a = dyn.accel_from_wrench(dyn.evaluate(*X, *Xd, need_q=False), F.tolist())
        np.testing.assert_allclose(dyn.inverse(X, Xd, a), F, atol=1e-9)
