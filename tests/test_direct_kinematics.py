"""Direct kinematics: Newton (reduced form) and the feedback estimators of eqs. (26), (27), (35).

Every test states what it measures. The moving-pose tests use their own smooth test motion
(a Lissajous figure inside the workspace, peak 0.34 m/s and 0.31 rad/s) sampled at Ts = 2 ms
with encoder counts rounded as the drives would report them, and velocities from differenced
counts; reference poses are the exact motion, bounds are derived from the encoder resolution
and the pseudo-inverse of J1 computed with numpy.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtcontrol.core import direct_kinematics as dk
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics

ROBOT_TOML = Path(__file__).resolve().parents[1] / "configs" / "robot.toml"
RAW = tomllib.loads(ROBOT_TOML.read_text())
PARAMS = RobotParams.from_dict(RAW, str(ROBOT_TOML))
KIN = Kinematics(PARAMS)
RPC = PARAMS.drive.rad_per_count
TS = 0.002
X_REST = np.array([0.03, -0.02, 0.1])


def pinv(X: np.ndarray) -> np.ndarray:
    return np.linalg.pinv(np.array(KIN.jacobian(*X)))


def null_n(X: np.ndarray) -> np.ndarray:
    """Unit null vector of J1^T from numpy's SVD, sign n[0] >= 0."""
    U = np.linalg.svd(np.array(KIN.jacobian(*X)))[0]
    n = U[:, 3]
    return n if n[0] >= 0 else -n


# -- the test motion ----------------------------------------------------------------------------

def motion(t: float) -> np.ndarray:
    return np.array([0.09 * math.sin(2.5 * t), 0.08 * math.sin(3.5 * t + 0.4), 0.18 * math.sin(1.7 * t)])


class Run:
    """The sampled test motion: true poses, unwrapped true drive angles, quantised measurements."""

    def __init__(self, duration: float = 2.0) -> None:
        self.N = int(round(duration / TS))
        self.X = np.array([motion(k * TS) for k in range(self.N)])
        q, ref = [], None
        for x in self.X:
            ref = KIN.ik(*x, q_ref=ref)
            q.append(ref)
        self.q = np.array(q)
        self.qm = np.round(self.q / RPC) * RPC                    # what the encoders report
        self.qd = np.vstack([np.zeros(4), np.diff(self.qm, axis=0) / TS])   # differenced counts
        self.pinv_abs = np.array([np.abs(pinv(x)).sum(axis=1) for x in self.X])   # (N, 3)
        # second-order remainder of q1(x) over one sample, the only error a linearised step makes
        self.h = np.array([self.q[k] - self.q[k - 1]
                           - np.array(KIN.jacobian(*self.X[k - 1])) @ (self.X[k] - self.X[k - 1])
                           for k in range(1, self.N)])

    def estimate(self, est: dk.Estimator, qm: np.ndarray | None = None,
                 qd: np.ndarray | None = None) -> np.ndarray:
        qm = self.qm if qm is None else qm
        qd = self.qd if qd is None else qd
        return np.array([est.step(list(qm[k]), list(qd[k])) for k in range(self.N)])

    def quantisation_bound(self) -> np.ndarray:
        """Per sample and component: half a count on every drive through |J1^+| (worst case)."""
        return 0.5 * RPC * self.pinv_abs

    def lag_bound(self, k_gain: float) -> np.ndarray:
        """The linearisation remainder h accumulates in the correctable error like a first-order
        filter, e_k = (1 - k Ts) e_{k-1} + h_k, so |e| <= max|h| / (k Ts), through |J1^+|."""
        hmax = np.abs(self.h).max(axis=0)
        return np.array([np.abs(pinv(x)) @ hmax for x in self.X]) / (k_gain * TS)


@pytest.fixture(scope="module")
def run() -> Run:
    return Run()


@pytest.fixture(scope="module")
def newton_floor(run: Run) -> np.ndarray:
    """Newton on the same rounded counts: the quantisation floor any estimator can reach."""
    out, x = [], run.X[0]
    for k in range(run.N):
        res = dk.newton(KIN, list(run.qm[k]), x)
        assert res.converged
        x = np.array(res.x)
        out.append(x)
    return np.array(out)


def rms_pos(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2)))


# -- at rest: eq. (32) ---------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["feedback_consistent", "feedback_literal", "feedback_gn"])
def test_rest_convergence_follows_exp_minus_kt_for_the_correctable_part(method: str) -> None:
    """At rest from a pose 1 mm / 1 mm / 5 mrad off, K = 10 I (k Ts = 0.02 << 1): the error J1 can
    correct decays like exp(-k t) (eq. 32), the component along the null vector n of J1^T (here
    a 0.3-count inconsistency put into the measurement) is never driven."""
    k_gain = 10.0
    n = null_n(X_REST)
    inconsistency = 0.3 * RPC
    qm = np.array(KIN.ik(*X_REST)) + inconsistency * n
    est = dk.make_estimator(method, KIN, k_gain, TS, X_REST + [1e-3, -1e-3, 5e-3])
    e0 = qm - KIN.ik(*est.x)
    P = np.array(KIN.jacobian(*X_REST)) @ pinv(X_REST)
    pose0 = np.linalg.norm(np.array(est.x) - X_REST)
    for step in range(1, 151):
        est.step(list(qm), [0.0] * 4)
        if step in (25, 50, 100, 150):
            t = step * TS
            e = qm - KIN.ik(*est.x)
            ratio = np.linalg.norm(P @ e) / np.linalg.norm(P @ e0)
            assert ratio == pytest.approx(math.exp(-k_gain * t), rel=0.03), (step, ratio)
            assert np.linalg.norm(np.array(est.x) - X_REST) / pose0 == pytest.approx(math.exp(-k_gain * t),
                                                                                    rel=0.03)
            # the redundant direction keeps its 0.3 count
            assert float(n @ e) == pytest.approx(inconsistency, abs=0.02 * RPC)
    assert est.residual_n == pytest.approx(0.3, abs=0.02)


@pytest.mark.parametrize("kts", [0.02, 0.5, 1.5])
def test_discrete_rate_is_one_minus_k_ts_per_sample(kts: float) -> None:
    """Small initial error (linear regime): each step multiplies it by (1 - k Ts); for k Ts in
    (1, 2) it alternates in sign and still converges (the stability interval)."""
    est = dk.FeedbackConsistent(KIN, kts / TS, TS, X_REST + [2e-6, -1e-6, 4e-6])
    qm = list(KIN.ik(*X_REST))
    errs = []
    for _ in range(6):
        est.step(qm, [0.0] * 4)
        errs.append(np.array(est.x) - X_REST)
    # the consistent form corrects the error of the previous sample: e_k = (1 - k Ts) e_{k-1}
    for a, b in zip(errs[:-1], errs[1:], strict=True):
        np.testing.assert_allclose(b, (1 - kts) * a, rtol=1e-3, atol=1e-13)


def test_deadbeat_at_k_ts_equal_one() -> None:
    """k Ts = 1 (k = 500 at 2 ms) is one Gauss-Newton step: from a 1 mm error the first step
    leaves only a second-order remainder, the second reaches rounding level."""
    x0 = X_REST + [1e-3, -1e-3, 5e-3]
    qm = list(KIN.ik(*X_REST))
    est = dk.FeedbackLiteral(KIN, 1.0 / TS, TS, x0)
    est.step(qm, [0.0] * 4)
    e1 = np.linalg.norm(np.array(est.x) - X_REST)
    est.step(qm, [0.0] * 4)
    e2 = np.linalg.norm(np.array(est.x) - X_REST)
    e0 = np.linalg.norm(x0 - X_REST)
    assert e1 < 0.02 * e0
    assert e2 < 1e-9
    # for contrast, k Ts = 0.5 removes half of the error per step
    half = dk.FeedbackLiteral(KIN, 0.5 / TS, TS, x0)
    half.step(qm, [0.0] * 4)
    assert np.linalg.norm(np.array(half.x) - X_REST) == pytest.approx(0.5 * e0, rel=0.02)


# -- in motion -----------------------------------------------------------------------------------

@pytest.mark.parametrize("k_gain", [10.0, 100.0, 500.0])
def test_consistent_form_stays_within_the_encoder_bound(run: Run, newton_floor: np.ndarray,
                                                        k_gain: float) -> None:
    """Index-consistent eq. (35) on rounded counts: every sample's error per component stays below
    half a count through |J1^+| plus the linearisation lag max|h| / (k Ts) through |J1^+|."""
    est = dk.FeedbackConsistent(KIN, k_gain, TS, run.X[0])
    err = np.abs(run.estimate(est) - run.X)
    bound = run.quantisation_bound() + run.lag_bound(k_gain)
    assert np.all(err <= 1.05 * bound + 1e-7), np.max(err / bound, axis=0)
    # with a fast enough gain it sits on the floor of Newton with the same counts
    floor = rms_pos(np.abs(newton_floor - run.X))
    assert rms_pos(err) <= (1.6 if k_gain == 10.0 else 1.1) * floor


@pytest.mark.parametrize(("k_gain", "lo"), [(10.0, 0.6), (100.0, 0.9), (500.0, 0.9)])
def test_literal_form_leads_by_one_sample(run: Run, k_gain: float, lo: float) -> None:
    """Eq. (35) as printed converges to x(t_k) + v Ts whatever K: against the NEXT sample's true
    pose it stays within an encoder bound, against the current one it is off by one sample of
    motion. The lead d obeys d_k = (1 - k Ts) d_{k-1} + k Ts (X_{k+1} - X_k), so it settles
    after a few 1/k and lags the changing velocity by max|second difference of X| / (k Ts)."""
    x = run.estimate(dk.FeedbackLiteral(KIN, k_gain, TS, run.X[0]))
    skip = int(5 / (k_gain * TS)) + 1                    # five time constants of the lead
    ahead = np.abs(x[skip:-1] - run.X[skip + 1:])
    # position: half a count, plus up to one count in the differenced velocity, through |J1^+|
    lead_lag = np.abs(np.diff(run.X, 2, axis=0)).max(axis=0) / (k_gain * TS)
    bound = 3 * run.quantisation_bound()[skip + 1:] + run.lag_bound(k_gain)[skip + 1:] + lead_lag
    assert np.all(ahead <= 1.05 * bound), np.max(ahead / bound, axis=0)
    lead = x[skip:-1] - run.X[skip:-1]
    step = run.X[skip + 1:] - run.X[skip:-1]
    fast = np.hypot(step[:, 0], step[:, 1]) > 0.25 * TS  # where the platform moves > 0.25 m/s
    assert fast.sum() > 100
    dot = np.sum(lead[fast, :2] * step[fast, :2], axis=1) / np.sum(step[fast, :2] ** 2, axis=1)
    assert np.all((dot > lo) & (dot < 1.0 / lo))    # the error is (about) one sample of motion
    assert rms_pos(np.abs(lead)) > 3 * rms_pos(ahead)


def test_gauss_newton_form_equals_newton_at_k_ts_one(run: Run, newton_floor: np.ndarray) -> None:
    """One prediction plus a full Gauss-Newton correction per sample (k Ts = 1) lands on the Newton
    solution of the same counts, with differenced counts and with exact instantaneous rates alike."""
    x = run.estimate(dk.FeedbackGaussNewton(KIN, 1.0 / TS, TS, run.X[0]))
    assert np.max(np.abs(x - newton_floor)[:, :2]) < 1e-8
    qd_exact = np.array([np.array(KIN.jacobian(*motion(t))) @ ((motion(t + 1e-6) - motion(t - 1e-6)) / 2e-6)
                         for t in TS * np.arange(run.N)])
    # started one sample before the first measurement, as the prediction assumes
    x = run.estimate(dk.FeedbackGaussNewton(KIN, 1.0 / TS, TS, motion(-TS)), qd=qd_exact)
    assert np.max(np.abs(x - newton_floor)[:, :2]) < 1e-8


def test_eq27_drifts_and_eq26_needs_the_desired_pose(run: Run) -> None:
    """Eq. (27) integrates rates only: an initial offset is never removed and in motion the error
    grows with time; its (monitored) residual shows it. Eq. (26) (J1 at x_d) keeps an initial
    offset for ever too."""
    est = dk.make_estimator("eq27", KIN, 10.0, TS, X_REST + [1e-3, 0.0, 0.0])
    qm = list(KIN.ik(*X_REST))
    for _ in range(200):
        est.step(qm, [0.0] * 4)
    np.testing.assert_allclose(est.x, X_REST + [1e-3, 0.0, 0.0], atol=1e-15)
    assert est.error_norm > 1e-3       # ~1 mm through J1: the residual sees the offset

    x = run.estimate(dk.make_estimator("eq27", KIN, 10.0, TS, run.X[0]))
    err = np.hypot(*(x - run.X)[:, :2].T)
    tenth = run.N // 10
    assert err[-tenth:].mean() > 5 * err[:tenth].mean()
    consistent_bound = np.hypot(*(run.quantisation_bound() + run.lag_bound(100.0))[:, :2].T)
    assert err[-tenth:].mean() > 2 * consistent_bound.max()

    offset = np.array([1e-3, -5e-4, 0.0])
    eq26 = dk.make_estimator("eq26", KIN, 10.0, TS, run.X[0] + offset)
    with pytest.raises(ValueError, match="x_desired"):
        eq26.step(list(run.qm[0]), list(run.qd[0]))
    x26 = np.array([eq26.step(list(run.qm[k]), list(run.qd[k]), x_desired=run.X[k]) for k in range(run.N)])
    err26 = np.hypot(*(x26 - run.X)[:, :2].T)
    assert np.all(err26 > 0.5 * np.hypot(*offset[:2]))
    assert eq26.error_norm > 1e-3 * 0.5 * 4.83    # the residual keeps seeing the offset


def test_newton_estimator_iterations_warm_started(run: Run) -> None:
    """Warm-started Newton at |dX| <= 1e-9: <= 3 iterations per sample (<= 4 without prediction)."""
    est = dk.NewtonEstimator(KIN, TS, run.X[0])
    iters = []
    for k in range(run.N):
        est.step(list(run.qm[k]), list(run.qd[k]))
        iters.append(est.iterations)
    assert max(iters) <= 3
    plain = dk.NewtonEstimator(KIN, TS, run.X[0], predict=False)
    iters = []
    for k in range(run.N):
        plain.step(list(run.qm[k]), list(run.qd[k]))
        iters.append(plain.iterations)
    assert max(iters) <= 4


def test_velocity_estimate_and_newton_rates(run: Run) -> None:
    """xd = J1^+ q1M_dot, and eq. (20) (newton_rates) recovers pose velocity and acceleration from
    exact drive rates to the accuracy of the finite differences used to make them."""
    X = motion(0.7)
    V = (motion(0.7 + 1e-5) - motion(0.7 - 1e-5)) / 2e-5
    Acc = (motion(0.7 + 1e-4) - 2 * X + motion(0.7 - 1e-4)) / 1e-8
    sol = KIN.solve(*X)
    qd = np.array(sol.J1) @ V
    qdd = np.array(sol.J1) @ Acc + np.array(KIN.jacobian_dot(sol, *V)) @ V
    xd, xdd = dk.newton_rates(KIN, X, qd, qdd)
    np.testing.assert_allclose(xd, V, atol=1e-12)
    assert xdd is not None
    np.testing.assert_allclose(xdd, Acc, atol=1e-9)
    est = dk.FeedbackConsistent(KIN, 10.0, TS, X)
    est.step(list(KIN.ik(*X)), list(qd))
    np.testing.assert_allclose(est.xd, V, atol=1e-12)


# -- the fourth encoder --------------------------------------------------------------------------

def test_fourth_encoder_residual_quantisation_and_fault(run: Run) -> None:
    """The residual along n stays below one count from rounding alone in motion (robot.md 6:
    ~0.9 count) and shows an injected 5-count offset on drive 2 as 5 n_2 counts."""
    est = dk.FeedbackConsistent(KIN, 100.0, TS, run.X[0])
    rn = []
    for k in range(run.N):
        est.step(list(run.qm[k]), list(run.qd[k]))
        rn.append(est.residual_n)
    assert max(abs(v) for v in rn[1:]) < 1.0
    fault = np.array([0.0, 5 * RPC, 0.0, 0.0])
    est = dk.FeedbackConsistent(KIN, 100.0, TS, X_REST)
    qm = np.round(np.array(KIN.ik(*X_REST)) / RPC) * RPC + fault
    for _ in range(100):
        est.step(list(qm), [0.0] * 4)
    expected = float(null_n(X_REST) @ (qm - KIN.ik(*X_REST))) / RPC
    assert est.residual_n == pytest.approx(expected, abs=0.01)
    assert abs(est.residual_n) > 2.5


# -- start-up ------------------------------------------------------------------------------------

@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.floats(-0.099, 0.099), st.floats(-0.099, 0.099), st.floats(-0.199, 0.199))
def test_startup_pose_is_unique_in_the_workspace(x: float, y: float, psi: float) -> None:
    """From rounded absolute counts and no prior, exactly one consistent pose (1 mm inside the box,
    so the rounding cannot put it outside)."""
    q = np.round(np.array(KIN.ik(x, y, psi)) / RPC) * RPC
    res = dk.startup_pose(KIN, list(q))
    assert res.ok and not res.ambiguous, res.reason
    assert res.x is not None and res.in_workspace and res.n_inside == 1
    np.testing.assert_allclose(res.x[:2], (x, y), atol=3e-5)
    assert max(abs(v) for v in res.drive_residual or []) < RPC


def test_startup_second_assembly_at_the_symmetric_pose() -> None:
    """At x = y = 0 the four legs are images of each other under the 90-degree symmetry, so the four
    closure equations collapse into one in psi, which has two roots: a second exact assembly in the
    same working mode, far outside the psi range. Start-up reports it and picks the one inside."""
    X = np.array([0.0, 0.0, 0.15])
    q = KIN.ik(*X)
    res = dk.startup_pose(KIN, q)
    assert res.ok and res.x is not None and not res.ambiguous
    np.testing.assert_allclose(res.x, X, atol=1e-10)
    assert len(res.solutions) == 2 and res.n_inside == 1
    other = np.array(res.solutions[1])
    assert abs(other[2]) > 1.0 and "other assembly" in res.reason
    # independent check that it really is an assembly: the loops close at the measured angles
    assert max(abs(g) for g in KIN.closure_residual(*other, q)) < 1e-12
    np.testing.assert_allclose(KIN.ik(*other, q_ref=q), q, atol=1e-10)
    # without the workspace to decide (box shrunk away by a negative margin) it is ambiguous
    res = dk.startup_pose(KIN, q, margin=-1.0)
    assert not res.ok and res.ambiguous and "ambiguous" in res.reason


def test_startup_rejects_a_leg_in_the_other_working_mode() -> None:
    """Drive 2 measured with the elbow on the other side: the loops still close at the same pose,
    but no pose reproduces the angles in the configured mode -> not ok, reported as other mode."""
    flipped = Kinematics(dataclasses.replace(PARAMS, sigma=(1, -1, 1, 1)))
    q = flipped.ik(*X_REST)
    res = dk.startup_pose(KIN, q)
    assert not res.ok and res.x is None
    assert "working mode" in res.reason
    assert any(np.allclose(o, X_REST, atol=1e-9) for o in res.other_mode)


# -- bad input -------------------------------------------------------------------------------------

@pytest.mark.parametrize("gain", [0.0, -10.0, 1000.0, 2500.0, math.nan, [10.0, 10.0, 10.0, 1000.0]])
def test_gains_outside_the_stability_interval_are_rejected(gain: object) -> None:
    with pytest.raises(ValueError, match="gain"):
        dk.make_estimator("feedback_consistent", KIN, gain, TS, X_REST)  # type: ignore[arg-type]


def test_bad_estimator_arguments() -> None:
    """Wrong gain shape, Ts, method name, x0 shape and an unreachable x0 are refused by name."""
    with pytest.raises(ValueError, match="gain"):
        dk.make_estimator("feedback_literal", KIN, [10.0, 10.0], TS, X_REST)
    with pytest.raises(ValueError, match="Ts"):
        dk.make_estimator("feedback_gn", KIN, 10.0, 0.0, X_REST)
    with pytest.raises(ValueError, match="unknown"):
        dk.make_estimator("kalman", KIN, 10.0, TS, X_REST)
    with pytest.raises(ValueError, match="x0"):
        dk.make_estimator("eq27", KIN, 10.0, TS, [0.0, 0.0])
    with pytest.raises(dk.DKFault) as info:
        dk.make_estimator("feedback_consistent", KIN, 10.0, TS, [0.5, 0.5, 0.0])
    assert info.value.reason == "unreachable"


@pytest.mark.parametrize("method", dk.METHODS)
def test_nan_measurement_raises_and_keeps_the_state(method: str) -> None:
    """NaN in a measurement never becomes a pose: DKFault, and the previous estimate stays."""
    est = dk.make_estimator(method, KIN, 10.0, TS, X_REST)
    q = list(KIN.ik(*X_REST))
    kw = {"x_desired": list(X_REST)} if method == "eq26" else {}
    est.step(q, [0.0] * 4, **kw)  # type: ignore[call-arg]
    before = list(est.x)
    with pytest.raises(dk.DKFault) as info:
        est.step([q[0], math.nan, q[2], q[3]], [0.0, 0.0, math.nan, 0.0], **kw)  # type: ignore[call-arg]
    assert info.value.reason in ("nonfinite", "not_converged")
    assert est.x == before


@pytest.mark.parametrize("method", ["feedback_consistent", "feedback_literal", "feedback_gn", "eq27"])
def test_garbage_rates_that_leave_the_reachable_set_raise(method: str) -> None:
    """A rate no mechanism can have (an encoder jump) would move the estimate out of reach."""
    est = dk.make_estimator(method, KIN, 10.0, TS, X_REST)
    q = list(KIN.ik(*X_REST))
    with pytest.raises(dk.DKFault) as info:
        est.step(q, [1e4, -1e4, 1e4, -1e4])
    assert info.value.reason in ("unreachable", "singular")
    assert est.x == list(X_REST)


def test_near_singular_robot_is_refused() -> None:
    """With a 0.1 mm platform radius psi is almost unobservable (sigma_min(J1) ~ 1e-3): the
    estimators refuse to start and Newton reports a singular, not-converged result."""
    raw = {**RAW, "geometry": {**RAW["geometry"], "platform_radius": 1e-4}}
    kin = Kinematics(RobotParams.from_dict(raw))
    assert np.linalg.svd(np.array(kin.jacobian(0.0, 0.0, 0.0)), compute_uv=False)[-1] < 0.01
    with pytest.raises(dk.DKFault) as info:
        dk.make_estimator("feedback_consistent", kin, 10.0, TS, [0.0, 0.0, 0.0])
    assert info.value.reason == "singular"
    res = dk.newton(kin, kin.ik(0.0, 0.0, 0.05), [0.0, 0.0, 0.0])
    assert not res.converged and res.reason == "singular"


def test_newton_failures_are_results_not_exceptions() -> None:
    """NaN, a start out of reach, the iteration cap and impossible angles give converged=False
    with a reason; only a wrongly shaped argument raises."""
    q = KIN.ik(*X_REST)
    res = dk.newton(KIN, [q[0], math.nan, q[2], q[3]], X_REST)
    assert not res.converged and res.reason == "nonfinite"
    res = dk.newton(KIN, q, [0.5, 0.5, 0.0])
    assert not res.converged and res.reason == "left reachable set"
    res = dk.newton(KIN, q, [0.0, 0.0, 0.0], max_iter=2)
    assert not res.converged and res.reason == "max_iter"
    # drive angles no assembly can satisfy: every elbow pointing away from the platform
    away = [math.atan2(a[1], a[0]) for a in PARAMS.drive_axes]
    res = dk.newton(KIN, away, [0.0, 0.0, 0.0])
    assert not res.converged and res.reason
    start = dk.startup_pose(KIN, away)
    assert not start.ok and start.x is None
    with pytest.raises(ValueError, match="4 values"):
        dk.newton(KIN, q[:3], X_REST)
