"""`rtcontrol dk-sim`: encoder model, the methods' known behaviour, the command line."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.cli import main
from rtcontrol.commands.dk_sim import encoder_angles, run_method
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.smallmath import sigma_min43
from rtcontrol.core.trajectory import trajectory_from_dict

ROOT = Path(__file__).resolve().parents[1]
ROBOT = str(ROOT / "configs" / "robot.toml")
V = 0.1          # m/s cruise speed of the test motion
TS = 0.002



@pytest.fixture(scope="module")
def kin():
    with open(ROBOT, "rb") as f:
        return Kinematics(RobotParams.from_dict(tomllib.load(f)))


# accelerate, cruise at V for 1 s, brake: a line across the workspace with a little rotation
CRUISE = {"start": [-0.07, -0.02, 0.0], "segments": [
    {"type": "line", "to": [-0.05, -0.02], "v_end": V, "psi": 0.01},
    {"type": "line", "to": [0.05, -0.02], "v_end": V, "psi": 0.01},
    {"type": "line", "to": [0.07, -0.02], "psi": 0.0},
]}


@pytest.fixture(scope="module")
def cruise():
    return trajectory_from_dict(CRUISE, "cruise", TS)


def cruise_window(traj):
    seg = traj.segments[1]
    return np.arange(seg.k0 + seg.n // 2, seg.k0 + seg.n)      # second half of the cruise


def test_encoder_model(kin, cruise):
    rng = np.random.default_rng(0)
    res = kin.params.drive.rad_per_count
    X, Xd, q_exact = encoder_angles(cruise, kin, False, 0.0, rng)
    # independent: inverse kinematics sample by sample
    for k in range(0, len(X), 97):
        np.testing.assert_allclose(q_exact[k], kin.ik(*X[k], q_exact[k]), atol=1e-15)
    _, _, q_counts = encoder_angles(cruise, kin, True, 0.0, rng)
    counts = q_counts / res
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert np.max(np.abs(q_counts - q_exact)) <= 0.5 * res + 1e-15
    _, _, q_noisy = encoder_angles(cruise, kin, False, 2.0, np.random.default_rng(1))
    dn = (q_noisy - q_exact) / res
    assert np.std(dn) == pytest.approx(2.0, rel=0.05)
    # the hold tail repeats the end pose at rest
    Xh, Xdh, _ = encoder_angles(cruise, kin, False, 0.0, rng, hold_samples=10)
    assert len(Xh) == len(X) + 10 and not Xdh[-10:].any()
    np.testing.assert_allclose(Xh[-10:], np.tile(X[-1], (10, 1)))


def test_newton_is_exact_and_quantisation_bounded(kin, cruise):
    X, Xd, q = encoder_angles(cruise, kin, False, 0.0, None)
    r = run_method("newton", kin, 10.0, TS, X, Xd, q, "diff")
    assert r.failed_at is None
    assert np.max(np.abs(r.errors)) < 1e-9
    _, _, qc = encoder_angles(cruise, kin, True, 0.0, None)
    rc = run_method("newton", kin, 10.0, TS, X, Xd, qc, "diff")
    # bound: |dX| <= |dq| / sigma_min(J1) with |dq| <= sqrt(4) * half a count
    res = kin.params.drive.rad_per_count
    sig = min(sigma_min43(kin.jacobian(*Xk)) for Xk in X[::50])
    bound = 2 * 0.5 * res / sig
    assert np.max(np.linalg.norm(rc.errors, axis=1)) <= 1.01 * bound
    assert np.max(np.linalg.norm(rc.errors, axis=1)) > 0.05 * bound      # quantisation is visible


def test_literal_form_leads_by_one_sample(kin, cruise):
    """Eq. (35) as printed converges to x + v Ts in steady motion (robot.md 6), whatever K."""
    X, Xd, q = encoder_angles(cruise, kin, False, 0.0, None)
    w = cruise_window(cruise)
    for gain in (50.0, 200.0):
        r = run_method("feedback_literal", kin, gain, TS, X, Xd, q, "diff")
        lead = -r.errors[w, :2]                     # x_estimate - x_d
        np.testing.assert_allclose(lead, Xd[w, :2] * TS, atol=0.03 * V * TS)
    # the index-consistent form has no such lead
    rc = run_method("feedback_consistent", kin, 50.0, TS, X, Xd, q, "diff")
    assert np.max(np.abs(rc.errors[w, :2])) < 0.05 * V * TS


def test_open_loop_drifts_and_feedback_does_not(kin, cruise):
    X, Xd, q = encoder_angles(cruise, kin, True, 0.0, None)
    e27 = run_method("eq27", kin, 10.0, TS, X, Xd, q, "diff").errors
    ecs = run_method("feedback_consistent", kin, 10.0, TS, X, Xd, q, "diff").errors
    egn = run_method("feedback_gn", kin, 10.0, TS, X, Xd, q, "diff").errors
    e26 = run_method("eq26", kin, 10.0, TS, X, Xd, q, "diff").errors
    # eq. (27) keeps what it accumulated; the feedback forms come back to the quantisation floor
    assert np.abs(e27[-1, 2]) > 3 * np.abs(ecs[-1, 2])
    for e in (ecs, egn, e26):
        assert np.all(np.isfinite(e))


def test_exact_velocity_option(kin, cruise):
    X, Xd, q = encoder_angles(cruise, kin, False, 0.0, None)
    r = run_method("eq26", kin, 10.0, TS, X, Xd, q, "exact")
    assert r.failed_at is None and np.max(np.abs(r.errors[:, :2])) < 1e-3


def test_command_line(tmp_path, capsys):
    traj = tmp_path / "short.toml"
    traj.write_text('start = [0.0, 0.0, 0.0]\n[[segments]]\ntype = "arc"\ncentre = [0.03, 0.0]\n'
                    'sweep_deg = 180.0\npsi = 0.05\nduration = 0.6\n')
    rc = main(["dk-sim", "--trajectory", str(traj), "--robot", ROBOT, "--Ts", "0.02", "0.005",
               "--methods", "newton", "feedback_literal", "feedback_consistent", "--noise", "0.5",
               "--hold", "0.1", "--plot", str(tmp_path / "plots")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    for word in ("newton", "feedback_literal", "feedback_consistent", "pos max [um]", "psi RMS [urad]",
                 "exact", "counts+noise0.5"):
        assert word in out
    rows = [ln.split() for ln in out.splitlines() if ln.strip().startswith(("0.02", "0.005"))]
    assert len(rows) == 2 * 2 * 3
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert pngs == sorted(f"dk_errors_Ts{ts}_{enc}.png" for ts in ("0.02", "0.005")
                          for enc in ("exact+noise0.5", "counts+noise0.5"))


@pytest.mark.parametrize("argv,match,code", [
    (["--gain", "150", "--Ts", "0.02"], "k Ts = 3", 2),
    (["--Ts", "-1"], "--Ts must be positive", 2),
    (["--noise", "-1"], "--noise must be >= 0", 2),
    (["--trajectory", "/nonexistent.toml"], "cannot read", 3),
])
def test_command_line_errors(capsys, argv, match, code):
    rc = main(["dk-sim", "--robot", ROBOT, *argv])
    _, err = capsys.readouterr()
    assert rc == code and match in err and err.startswith("rtcontrol dk-sim: ")


def test_infeasible_trajectory_refused(tmp_path, capsys):
    traj = tmp_path / "out.toml"
    traj.write_text('start = [0.0, 0.0, 0.0]\n[[segments]]\ntype = "line"\nto = [0.2, 0.0]\nduration = 1\n')
    rc = main(["dk-sim", "--trajectory", str(traj), "--robot", ROBOT, "--Ts", "0.02"])
    _, err = capsys.readouterr()
    assert rc == 7 and "outside the workspace" in err and "segment 1" in err
