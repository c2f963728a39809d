"""The emulated mechanism: energy, work, response to wrenches and preload, loop closure, refusal."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol.core.dynamics import Dynamics
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.smallmath import null_jt
from rtcontrol.drivers.emulator.mechanism import Mechanism, MechanismError

ROOT = Path(__file__).resolve().parents[1]
TS = 0.002

with open(ROOT / "configs" / "robot.toml", "rb") as _f:
    PARAMS = RobotParams.from_dict(tomllib.load(_f), "configs/robot.toml")
KIN = Kinematics(PARAMS)


def test_energy_conserved_without_friction_and_torque():
    """Free motion for 1 s (500 periods): kinetic energy constant to 1e-9 relative."""
    m = Mechanism(PARAMS, [0.02, -0.03, 0.05], [0.04, 0.03, -0.2], friction=False)
    E0 = m.energy()
    worst = 0.0
    for _ in range(500):
        m.step([0.0, 0.0, 0.0, 0.0], TS)
        worst = max(worst, abs(m.energy() - E0) / E0)
    assert np.linalg.norm(m.X - [0.02, -0.03, 0.05]) > 0.01     # it really moved
    assert worst < 1e-9


def test_work_energy_balance_with_friction_and_torque():
    """E(T) - E(0) = integral of (tau - tau_f) . qd dt (Simpson on 0.5 ms samples)."""
    m = Mechanism(PARAMS, [0.0, 0.0, 0.0], [0.05, -0.02, 0.3], friction=True, substeps=2)
    dt = 0.0005
    E0 = m.energy()
    power = []
    tau = np.array([0.05, -0.03, 0.02, 0.04])
    for _k in range(401):
        power.append(float((tau - m.tau_friction) @ m.qd))
        if _k < 400:
            m.step(tau, dt)
    p = np.array(power)
    work = dt / 3.0 * (p[0] + p[-1] + 4.0 * p[1:-1:2].sum() + 2.0 * p[2:-1:2].sum())
    assert m.energy() - E0 == pytest.approx(work, rel=1e-5, abs=1e-9)


def test_friction_dissipates():
    m = Mechanism(PARAMS, [0.0, 0.0, 0.0], [0.1, 0.05, 0.5], friction=True)
    E = [m.energy()]
    for _ in range(200):
        m.step([0.0] * 4, TS)
        E.append(m.energy())
    assert all(b <= a for a, b in zip(E, E[1:], strict=False))
    assert E[-1] < 0.5 * E[0]


def test_constant_wrench_accelerates_as_inverse_mass_matrix_predicts():
    """From rest, tau = J1 (J1^T J1)^-1 F: X(t) = X0 + 1/2 Mx^-1 F t^2 + O(t^3)."""
    X0 = np.array([0.03, -0.02, 0.1])
    F = np.array([0.8, -0.5, 0.01])
    sol = KIN.solve(*X0)
    J1 = np.array(sol.J1)
    tau = J1 @ np.linalg.solve(J1.T @ J1, F)
    assert np.allclose(J1.T @ tau, F)
    # Mx itself is checked against the bodies' kinetic energy in test_dynamics
    a_expected = np.linalg.solve(Dynamics(PARAMS).mass_matrix(X0), F)
    m = Mechanism(PARAMS, X0, friction=False)
    t = 0.0
    for _ in range(2):
        m.step(tau, TS)
        t += TS
    assert np.allclose(m.X - X0, 0.5 * a_expected * t * t, rtol=2e-3, atol=1e-12)
    assert np.allclose(m.Xd, a_expected * t, rtol=2e-3, atol=1e-12)


@pytest.mark.parametrize("friction", [False, True])
def test_preload_in_null_space_produces_no_motion(friction):
    X0 = [0.04, 0.05, -0.12]
    n = np.array(null_jt(KIN.solve(*X0).J1))
    m = Mechanism(PARAMS, X0, friction=friction)
    for _ in range(500):
        m.step(2.0 * n, TS)     # 2 N m of internal preload for 1 s
    assert np.abs(m.X - X0).max() < 1e-12
    assert np.abs(m.Xd).max() < 1e-12


def test_loop_closure_exact_and_angles_continuous():
    """Drive around with a stiff operational-space PD for 2 s; check closure every period."""
    m = Mechanism(PARAMS, [0.0, 0.0, 0.0])
    q_prev = m.q
    worst = 0.0
    for k in range(1000):
        t = k * TS
        Xr = np.array([0.08 * np.sin(2 * np.pi * t), 0.08 * np.cos(2 * np.pi * 1.5 * t) - 0.08,
                       0.15 * np.sin(2 * np.pi * 0.7 * t)])
        J1 = np.array(KIN.jacobian(*m.X))
        F = np.array([2000.0, 2000.0, 20.0]) * (Xr - m.X) - np.array([60.0, 60.0, 0.6]) * m.Xd
        m.step(J1 @ np.linalg.solve(J1.T @ J1, F), TS)
        res = KIN.closure_residual(*m.X, m.q)
        worst = max(worst, max(abs(r) for r in res))
        assert np.abs(m.q - q_prev).max() < 0.1        # unwrapped: no 2 pi jumps
        q_prev = m.q
    assert worst < 1e-15    # |C - B|^2 - l2^2 in m^2: rounding only
    # joint rates are J1 Xd of the final state
    assert np.allclose(m.qd, np.array(KIN.jacobian(*m.X)) @ m.Xd, rtol=1e-12, atol=1e-14)


def test_substeps_converge():
    """2 sub-steps per period agree with 16 to far below an encoder count (7.9e-5 rad ~ 10 um)."""
    def run(substeps: int) -> np.ndarray:
        m = Mechanism(PARAMS, [0.0, 0.0, 0.0], substeps=substeps)
        for k in range(400):
            # torque through zero so the joints reverse and the Coulomb tanh switches
            s = np.sin(2 * np.pi * 3 * k * TS)
            m.step([0.15 * s, -0.1 * s, 0.12 * s, -0.08 * s], TS)
        return np.concatenate([m.X, m.Xd])

    ref = run(16)
    assert np.abs(run(2) - ref).max() < 1e-8


def test_calibration_error_mechanism_closes_its_own_loops():
    dev = PARAMS.with_deviation(l1=(0.3005, 0.30, 0.2996, 0.30),
                                drive_axes=((0.3003, 0.30), (-0.30, 0.30), (-0.30, -0.2998), (0.30, -0.30)))
    m = Mechanism(dev, [0.01, 0.02, 0.05])
    for _ in range(50):
        m.step([0.02, 0.01, -0.01, 0.03], TS)
    assert max(abs(r) for r in Kinematics(dev).closure_residual(*m.X, m.q)) < 1e-15
    assert max(abs(r) for r in KIN.closure_residual(*m.X, m.q)) > 1e-5


def test_driven_out_of_reach_is_refused_and_state_kept():
    m = Mechanism(PARAMS, [0.0, 0.0, 0.0], friction=False)
    J1 = np.array(KIN.jacobian(0.0, 0.0, 0.0))
    tau = J1 @ np.linalg.solve(J1.T @ J1, np.array([200.0, 0.0, 0.0]))
    with pytest.raises(MechanismError, match="out of reach|singularity"):
        for _ in range(2000):
            X_before, Xd_before, q_before = m.X, m.Xd, m.q
            m.step(tau, TS)
    assert np.array_equal(m.X, X_before)
    assert np.array_equal(m.Xd, Xd_before)
    assert np.array_equal(m.q, q_before)


def test_unreachable_start_and_bad_input_refused():
    with pytest.raises(MechanismError, match="out of reach"):
        Mechanism(PARAMS, [0.5, 0.0, 0.0])
    m = Mechanism(PARAMS, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="tau"):
        m.step([0.0, 0.0, 0.0], TS)
    with pytest.raises(ValueError, match="tau"):
        m.step([0.0, float("nan"), 0.0, 0.0], TS)
    with pytest.raises(ValueError, match="dt"):
        m.step([0.0] * 4, 0.0)
    with pytest.raises(ValueError, match="substeps"):
        Mechanism(PARAMS, [0.0, 0.0, 0.0], substeps=0)


# -- the integrator against the textbook RK4 on the model's own terms ---------------------------

def _reference_step(m: Mechanism, dyn: Dynamics, x: list[float], v: list[float], q_ref: list[float],
                    tau: list[float], dt: float) -> tuple[list[float], list[float], list[float]]:
    """Classical RK4 over lists, each stage through Dynamics.evaluate and accel_from_terms: the
    operations the mechanism has to perform, in this order (x + h/2 v, ..., x + h/6 (k1 + 2 k2
    + 2 k3 + k4) per coordinate)."""
    def acc(xs: list[float], vs: list[float]) -> list[float]:
        t = dyn.evaluate(*xs, *vs, None, False)
        return dyn.accel_from_terms(t, tau, m.friction)

    h = dt / m.substeps
    h2, h6 = 0.5 * h, h / 6.0
    for _ in range(m.substeps):
        a1 = acc(x, v)
        x2 = [x[j] + h2 * v[j] for j in range(3)]
        v2 = [v[j] + h2 * a1[j] for j in range(3)]
        a2 = acc(x2, v2)
        x3 = [x[j] + h2 * v2[j] for j in range(3)]
        v3 = [v[j] + h2 * a2[j] for j in range(3)]
        a3 = acc(x3, v3)
        x4 = [x[j] + h * v3[j] for j in range(3)]
        v4 = [v[j] + h * a3[j] for j in range(3)]
        a4 = acc(x4, v4)
        x = [x[j] + h6 * (v[j] + 2.0 * v2[j] + 2.0 * v3[j] + v4[j]) for j in range(3)]
        v = [v[j] + h6 * (a1[j] + 2.0 * a2[j] + 2.0 * a3[j] + a4[j]) for j in range(3)]
        q_ref = dyn.evaluate(*x, *v, q_ref).q
    return x, v, q_ref


def _bits(values) -> bytes:
    return np.asarray(values, dtype=float).tobytes()


@pytest.mark.parametrize(("substeps", "friction"), [(1, True), (2, True), (3, False)])
def test_step_is_bit_identical_to_the_textbook_rk4(substeps, friction):
    """Every step of a 600-step run under torques that reverse: the same doubles as the list-based
    RK4 over Dynamics (the emulator's lockstep records depend on every bit)."""
    rng = np.random.default_rng(substeps)
    m = Mechanism(PARAMS, [0.01, -0.02, 0.05], [0.02, 0.01, -0.1], substeps=substeps, friction=friction)
    dyn = Dynamics(PARAMS, friction=friction)
    x, v, q = list(m.pose_state()[0]), list(m.pose_state()[1]), list(m.joint_state()[0])
    for k in range(600):
        tau = [float(t) for t in rng.uniform(-0.2, 0.2, 4)]
        dt = TS if k % 5 else 0.0013
        m.step(tau, dt)
        x, v, q = _reference_step(m, dyn, x, v, q, tau, dt)
        X, Xd = m.pose_state()
        assert _bits(X) == _bits(x) and _bits(Xd) == _bits(v), f"step {k}"
        assert _bits(m.joint_state()[0]) == _bits(q), f"step {k}"



@settings(max_examples=300, deadline=None)
@given(x=st.floats(-0.3, 0.3), y=st.floats(-0.3, 0.3), psi=st.floats(-1.2, 1.2),
       xd=st.floats(-2.0, 2.0), yd=st.floats(-2.0, 2.0), psid=st.floats(-20.0, 20.0),
       tau=st.lists(st.floats(-5.0, 5.0), min_size=4, max_size=4), friction=st.booleans())
def test_stage_acceleration_is_evaluate_then_accel_from_terms(x, y, psi, xd, yd, psid, tau, friction):
    """The fused stage acceleration against Dynamics.evaluate + accel_from_terms, over poses out
    of reach and near singularities too: the same doubles, or the same refusal."""
    # min_leg_sin 0.3: the singularity refusal is reached often, not only beyond the reach
    m = Mechanism(PARAMS, [0.0, 0.0, 0.0], friction=friction, min_leg_sin=0.3)
    try:
        ref = m._accel(m._eval([x, y, psi], [xd, yd, psid], None, False), tau)
    except MechanismError as exc:
        with pytest.raises(MechanismError) as got:
            m._stage_accel(x, y, psi, xd, yd, psid, tau)
        assert str(got.value) == str(exc)
        return
    assert _bits(m._stage_accel(x, y, psi, xd, yd, psid, tau)) == _bits(ref)
