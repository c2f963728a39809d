"""Geometry identification on synthetic data (rtcontrol/core/calibration.py).

Independent references: finite differences of a residual built from the controller's own
scalar kinematics (Kinematics.ik and the Gauss-Newton `newton` of direct_kinematics), the
closed-form symmetries of the mechanism, and the true parameters the data were generated from.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from rtcontrol.calibration_io import calibrated_robot_toml
from rtcontrol.core import calibration as cal
from rtcontrol.core import direct_kinematics as dk
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.validate import ConfigError
from rtcontrol.trajectory_file import load_trajectory

ROOT = Path(__file__).resolve().parents[1]
ROBOT_TEXT = (ROOT / "configs/robot.toml").read_text()
NOMINAL = RobotParams.from_dict(tomllib.loads(ROBOT_TEXT))
RPC = NOMINAL.drive.rad_per_count
P0 = cal.vector_from_params(NOMINAL)
NOISE = cal.Noise.quantisation(RPC)
EXCITATION = ROOT / "configs/trajectories/calibration_excitation.toml"


def _thin(X: np.ndarray, step: float) -> np.ndarray:
    keep = [0]
    for k in range(1, len(X)):
        d = X[k] - X[keep[-1]]
        if math.hypot(d[0], d[1]) >= step or abs(d[2]) >= 10 * step:
            keep.append(k)
    return X[keep]


POSES = _thin(load_trajectory(EXCITATION, Ts=0.002).X, 1.5e-3)


def _independent_residual(p: np.ndarray, qm: np.ndarray, X0: np.ndarray) -> np.ndarray:
    """Encoder misfit at the least-squares pose, via the scalar kinematics of the controller."""
    params = cal.params_from_vector(NOMINAL, p)
    kin = Kinematics(params)
    z = p.reshape(4, 7)[:, cal.Z]
    out = []
    for q, x0 in zip(qm, X0, strict=True):
        qc = q - z
        res = dk.newton(kin, qc, x0, tol=1e-14, max_iter=50)
        assert res.converged, res.reason
        out.append(qc - np.array(kin.ik(*res.x, q_ref=qc)))
    return np.concatenate(out)


def _fd_jacobian(p: np.ndarray, qm: np.ndarray, X0: np.ndarray, h: float = 1e-7) -> np.ndarray:
    cols = []
    for j in range(cal.NP):
        e = np.zeros(cal.NP)
        e[j] = h
        cols.append((_independent_residual(p + e, qm, X0) - _independent_residual(p - e, qm, X0)) / (2 * h))
    return np.array(cols).T


def _measure(p_true: np.ndarray, X: np.ndarray, rng: np.random.Generator,
             extra_noise: float = 0.0) -> np.ndarray:
    q, _, _ = cal.leg_terms(p_true, X, NOMINAL.sigma, derivatives=False)
    q = q + rng.normal(0.0, extra_noise * RPC, q.shape)
    return np.round(q / RPC) * RPC     # whole encoder counts


def test_leg_terms_match_scalar_kinematics_and_finite_differences() -> None:
    rng = np.random.default_rng(4)
    p = P0 + rng.normal(0.0, 2e-4, cal.NP)
    X = POSES[::40]
    q, J1, D = cal.leg_terms(p, X, NOMINAL.sigma)
    kin = Kinematics(cal.params_from_vector(NOMINAL, p))
    z = p.reshape(4, 7)[:, cal.Z]
    for k, x in enumerate(X):
        np.testing.assert_allclose(q[k] - z, kin.ik(*x, q_ref=q[k] - z), atol=1e-12)
        np.testing.assert_allclose(J1[k], kin.jacobian(*x), rtol=1e-9, atol=1e-12)
    h = 1e-7
    for j in range(7):
        for leg in range(4):
            e = np.zeros(cal.NP)
            e[7 * leg + j] = h
            fd = (cal.leg_terms(p + e, X, NOMINAL.sigma, False)[0][:, leg]
                  - cal.leg_terms(p - e, X, NOMINAL.sigma, False)[0][:, leg]) / (2 * h)
            assert D is not None
            np.testing.assert_allclose(D[:, leg, j], fd, rtol=1e-5, atol=1e-7)


@pytest.fixture(scope="module")
def fd_setup() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A noise-free data set on the excitation poses (every 6th) and its finite-difference Jacobian."""
    rng = np.random.default_rng(1)
    X = POSES[::6]
    p_true = P0 + rng.normal(0.0, 1e-4, cal.NP) * np.tile([1, 1, 1, 1, 1, 1, 0], 4)
    q, _, _ = cal.leg_terms(p_true, X, NOMINAL.sigma, derivatives=False)
    return q, X, _fd_jacobian(P0, q, X)


def test_projected_jacobian_equals_finite_differences_of_the_refitted_residual() -> None:
    """At a zero-residual point the variable-projection Jacobian is exact (Kaufman's form drops
    only terms proportional to the residual)."""
    rng = np.random.default_rng(6)
    X = POSES[::10]
    p = P0 + rng.normal(0.0, 1e-4, cal.NP)
    q, _, _ = cal.leg_terms(p, X, NOMINAL.sigma, derivatives=False)
    _, J, _ = cal.residuals(p, NOMINAL.sigma, cal.Samples(q, X), NOISE)
    assert J is not None
    J_fd = _fd_jacobian(p, q, X)
    np.testing.assert_allclose(J * NOISE.encoder, J_fd, atol=1e-6 * np.abs(J_fd).max())


def test_gauges_are_exact_symmetries_and_the_analysis_names_them(fd_setup) -> None:
    q, X, J_fd = fd_setup
    scale = np.abs(J_fd).max()
    G = cal.gauge_vectors(P0)
    for name, g in zip(cal.GAUGE_NAMES, G, strict=True):
        assert np.abs(J_fd @ g).max() <= 1e-6 * scale * np.linalg.norm(g), name
    # and nothing else is exactly invisible: rank 28 - 7
    u = cal.units(P0)
    s = np.linalg.svd(J_fd * u, compute_uv=False)
    assert np.sum(s > 1e-6 * s[0]) == cal.NP - 7
    _, J, _ = cal.residuals(P0, NOMINAL.sigma, cal.Samples(q, X), NOISE)
    obs = cal.analyse(J, P0, np.arange(cal.NP))
    assert obs.rank == cal.NP - 7
    assert sorted(n for n, _ in obs.null) == sorted(cal.GAUGE_NAMES)


def test_fixing_a_zero_breaks_the_rotation_gauge(fd_setup) -> None:
    q, X, _ = fd_setup
    _, J, _ = cal.residuals(P0, NOMINAL.sigma, cal.Samples(q, X), NOISE)
    free = np.array([j for j in range(cal.NP) if j != cal.index("zero[2]")])
    obs = cal.analyse(J, P0, free)
    names = [n for n, _ in obs.null]
    assert not any(n.startswith("frame rotation") for n in names)
    assert len(names) == 6 and obs.rank == len(free) - 6


def _strong_directions(J_scaled: np.ndarray, max_std: float) -> np.ndarray:
    _, s, Vt = np.linalg.svd(J_scaled, full_matrices=False)
    return Vt[s > 1.0 / max_std]


@settings(max_examples=4, deadline=None, phases=(Phase.explicit, Phase.reuse, Phase.generate))
@given(seed=st.integers(0, 2 ** 31 - 1), size=st.floats(5e-5, 3e-4))
def test_identifiable_combinations_recovered_within_their_standard_deviations(seed: int, size: float) -> None:
    """Deviations of every geometric parameter (and up to 3 counts of zero offset), measured in
    whole counts with 0.3 counts of extra noise: every combination the data observe to better
    than 20 um is recovered within 4 stated standard deviations; the gauges are reported."""
    rng = np.random.default_rng(seed)
    dev = rng.uniform(-size, size, cal.NP)
    dev[cal.Z::7] = rng.integers(-3, 4, 4) * RPC
    p_true = P0 + dev
    X = POSES[::2]
    qm = _measure(p_true, X, rng, extra_noise=0.3)
    noise = cal.Noise(math.sqrt(RPC ** 2 / 12 + (0.3 * RPC) ** 2))
    data = cal.Samples(qm, X + rng.normal(0.0, 2e-4, X.shape))
    res = cal.identify(NOMINAL, data, noise)
    assert sorted(n for n, _ in res.observability.null) == sorted(cal.GAUGE_NAMES)
    assert 0.7 < res.sigma2 < 1.3                 # the noise model is right
    # the observed directions, from an independent Jacobian at the true parameters
    q_exact, _, _ = cal.leg_terms(p_true, X, NOMINAL.sigma, derivatives=False)
    u = cal.units(P0)
    J_ref = _fd_jacobian(p_true, q_exact[::3], X[::3]) / noise.encoder
    V = _strong_directions(J_ref * u, 20e-6 * 3.0 ** 0.5)   # a third of the samples: std sqrt(3) larger
    assert len(V) >= 6
    d = (res.p - p_true) / u                        # scaled error
    cov = res.cov / np.outer(u, u)
    for v in V:
        std = math.sqrt(v @ cov @ v)
        assert abs(v @ d) <= 4.0 * std + 1e-9, (v @ d, std)


def test_external_poses_make_everything_identifiable_and_recovered() -> None:
    rng = np.random.default_rng(11)
    dev = rng.uniform(-2e-4, 2e-4, cal.NP)
    dev[cal.Z::7] = rng.integers(-3, 4, 4) * RPC
    p_true = P0 + dev
    X = POSES
    qm = _measure(p_true, X, rng)
    meas = np.zeros(len(X), bool)
    meas[np.linspace(0, len(X) - 1, 150).astype(int)] = True
    sig = (5e-6, 5e-6, 5e-5)
    Xm = X + rng.normal(0.0, 1.0, X.shape) * sig
    # max_std 1 mm: nothing is held, every parameter is fitted
    res = cal.identify(NOMINAL, cal.Samples(qm, X, Xm, meas), cal.Noise.quantisation(RPC, sig), max_std=1e-3)
    assert res.observability.null == [] and res.observability.rank == cal.NP
    assert res.observability.weak == [] and res.constraints == []
    err = (res.p - p_true) / res.std
    assert np.all(np.abs(err) <= 4.0), np.round(err, 1)


def test_whole_count_zeros_are_found_with_external_poses_and_the_pose_error_falls() -> None:
    rng = np.random.default_rng(3)
    dev = rng.uniform(-1e-4, 1e-4, cal.NP)
    dev[cal.Z::7] = [2 * RPC, -1 * RPC, 0.0, 3 * RPC]
    p_true = P0 + dev
    X = POSES
    qm = _measure(p_true, X, rng)
    meas = np.zeros(len(X), bool)
    meas[np.linspace(0, len(X) - 1, 60).astype(int)] = True
    Xm = X + rng.normal(0.0, 1.0, X.shape) * (5e-6, 5e-6, 5e-5)
    first, final, counts = cal.identify_with_whole_zeros(NOMINAL, cal.Samples(qm, X, Xm, meas), NOISE, RPC)
    paper = load_trajectory(ROOT / "configs/trajectories/paper_spiral_arc.toml", Ts=0.002).X
    before = cal.predicted_pose_error(NOMINAL, p_true, P0, paper)
    after = cal.predicted_pose_error(NOMINAL, p_true, final.p, paper)
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))  # noqa: E731
    assert rms(after) < 0.1 * rms(before) and rms(after) < 5e-6
    for i in range(4):
        if first.std[7 * i + cal.Z] <= cal.ZERO_STD_COUNTS * RPC:
            assert counts[i] == round(dev[7 * i + cal.Z] / RPC)
        else:
            assert counts[i] == 0
    np.testing.assert_allclose(final.p[cal.Z::7], np.array(counts) * RPC)


def test_zeros_from_a_pinned_pose() -> None:
    rng = np.random.default_rng(8)
    pose = (0.02, -0.03, 0.05)
    offsets = np.array([17, -5, 0, 123])
    q_true = np.array(Kinematics(NOMINAL).ik(*pose))
    samples = np.round((q_true + offsets * RPC + rng.normal(0.0, 0.3 * RPC, (200, 4))) / RPC) * RPC
    res = cal.zeros_from_pose(NOMINAL, samples.mean(axis=0), pose, RPC)
    assert list(res.offsets) == offsets.tolist()
    assert max(abs(v) for v in res.after) <= 0.5
    np.testing.assert_allclose(res.before, offsets, atol=0.2)


def test_too_few_samples_and_unreachable_data_are_refused() -> None:
    with pytest.raises(cal.CalibrationError, match="too few"):
        cal.identify(NOMINAL, cal.Samples(np.zeros((5, 4)), np.zeros((5, 3))), NOISE)
    with pytest.raises(cal.CalibrationError, match="reach"):
        cal.leg_terms(P0, np.array([[0.5, 0.0, 0.0]]), NOMINAL.sigma)
    with pytest.raises(cal.CalibrationError, match="finite"):
        cal.Samples(np.full((20, 4), np.nan), np.zeros((20, 3)))


def test_calibrated_robot_toml_reads_back_and_keeps_the_rest() -> None:
    rng = np.random.default_rng(2)
    p = P0 + rng.normal(0.0, 1e-4, cal.NP)
    params = cal.params_from_vector(NOMINAL, p)
    zeros = [1, -2, 3, 4]
    text = calibrated_robot_toml(ROBOT_TEXT, params, zeros, "test")
    back = RobotParams.from_dict(tomllib.loads(text))
    np.testing.assert_allclose(cal.vector_from_params(back)[np.arange(cal.NP) % 7 != cal.Z],
                               p[np.arange(cal.NP) % 7 != cal.Z], atol=1e-9)
    assert list(back.drive.zero_counts) == zeros
    assert back.inertia == NOMINAL.inertia and back.limits == NOMINAL.limits
    assert "# Drive axes A_i in the frame" in text          # comments kept


def test_attachment_points_and_the_circle_exclude_each_other() -> None:
    data = tomllib.loads(ROBOT_TEXT)
    data["geometry"]["attachment_points"] = [[0.04, 0.03], [-0.03, 0.04], [-0.04, -0.03], [0.03, -0.04]]
    with pytest.raises(ConfigError, match="not both"):
        RobotParams.from_dict(data)
    del data["geometry"]["platform_radius"], data["geometry"]["attachment_angles_deg"]
    assert RobotParams.from_dict(data).attachments[1] == (-0.03, 0.04)
    data["geometry"]["attachment_points"] = [[0.04, 0.03]] * 3
    with pytest.raises(ConfigError, match="four"):
        RobotParams.from_dict(data)
