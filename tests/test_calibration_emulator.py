"""Commissioning on the emulator: a mechanism built 0.1 / 0.3 mm off its drawing is calibrated
from logs of the shipped excitation trajectory (`rtcontrol calibrate geometry`), then runs the
paper trajectory with the default safety thresholds.

The emulator's truth (its mechanism = robot.toml + [deviation]) is what the estimate is compared
with. After calibration the controller's robot.toml changes while the mechanism must not: the
emulator is then given deviation = truth - calibrated model and the original encoder offsets.
"""

from __future__ import annotations

import dataclasses
import math
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from test_integration import APP, CONFIGS, PAPER, run

from rtcontrol.cli import main
from rtcontrol.core import calibration as cal
from rtcontrol.core.geometry import RobotParams
from rtcontrol.runtime.events import State
from rtcontrol.runtime.replay import read_log
from rtcontrol.runtime.tick import Command
from rtcontrol.system import System
from rtcontrol.trajectory_file import load_trajectory

pytestmark = pytest.mark.slow

EXCITATION = CONFIGS / "trajectories/calibration_excitation.toml"
NOMINAL = APP.robot
P0 = cal.vector_from_params(NOMINAL)
RPC = NOMINAL.drive.rad_per_count
QUANTISATION_FLOOR = 7e-6      # RMS of the estimate on exact geometry (robot.md 6: ~6.4 um)


def _deviation(a: float) -> np.ndarray:
    """a on every arm, axis and attachment point: proximal +-a alternating, distal the other way,
    drive axes and attachment points moved by a in the four directions."""
    P = np.zeros((4, 7))
    P[:, cal.L1] = np.array([1, -1, 1, -1]) * a
    P[:, cal.L2] = -P[:, cal.L1]
    P[:, [cal.AX, cal.AY]] = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]]) * a
    P[:, [cal.BX, cal.BY]] = np.array([[0, 1], [-1, 0], [0, -1], [1, 0]]) * a
    return P.ravel()


def _emulator_for(model: RobotParams, p_true: np.ndarray) -> dict:
    D = (p_true - cal.vector_from_params(model)).reshape(4, 7)
    return {"deviation": {"drive_axes": D[:, [cal.AX, cal.AY]].tolist(),
                          "proximal_length": D[:, cal.L1].tolist(), "distal_length": D[:, cal.L2].tolist(),
                          "attachments": D[:, [cal.BX, cal.BY]].tolist()},
            "encoder": {"power_on_offset": list(NOMINAL.drive.zero_counts)}}


def _commissioning(app=APP):
    """Thresholds raised for the excitation run of a robot not yet calibrated, and the velocity
    from differenced counts (docs/calibration.md 6, step 2)."""
    s = dataclasses.replace(app.controller.safety, max_residual_counts=60.0, startup_residual_counts=60.0)
    ctl = dataclasses.replace(app.controller, safety=s, velocity_observer_hz=0.0, controller_observer_hz={})
    return dataclasses.replace(app, controller=ctl)


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))


def _excite(tmp: Path, a: float) -> tuple[Path, np.ndarray]:
    recs, _ = run(tmp, app=_commissioning(), emulator=_emulator_for(NOMINAL, P0 + _deviation(a)),
                  trajectory=EXCITATION)
    assert (recs["reason"][:-1] == 0).all()
    return next(tmp.glob("*.mcap")), recs


def _pose_csv(path: Path, recs: np.ndarray, n: int, seed: int) -> Path:
    """n poses measured externally (the emulator's truth + 5 um / 50 urad noise) during motion."""
    rng = np.random.default_rng(seed)
    ok = np.flatnonzero((recs["state"] == State.MOVING) & np.isfinite(recs["x_true"]).all(axis=1))
    sel = ok[np.linspace(0, len(ok) - 1, n).astype(int)]
    lines = ["cycle,x,y,psi"]
    for k in sel:
        x = recs["x_true"][k] + rng.normal(0.0, 1.0, 3) * (5e-6, 5e-6, 5e-5)
        lines.append(f"{recs['cycle'][k]},{x[0]:.8f},{x[1]:.8f},{x[2]:.8f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _calibrate(log: Path, out: Path, *extra: str) -> RobotParams:
    assert main(["calibrate", "geometry", str(log), "--out", str(out), "--step", "1.0", *extra]) == 0
    return RobotParams.from_dict(tomllib.loads(out.read_text()), str(out))


def _paper(tmp: Path, model: RobotParams, p_true: np.ndarray) -> np.ndarray:
    """The paper trajectory with the default thresholds (run() asserts that enable is accepted)."""
    recs, _ = run(tmp, app=dataclasses.replace(APP, robot=model), emulator=_emulator_for(model, p_true))
    assert (recs["reason"][:-1] == 0).all()          # no stop on the way
    m = recs[recs["state"] == State.MOVING]
    return m["x_est"] - m["x_true"]


@pytest.fixture(scope="module")
def excited_01(tmp_path_factory):
    return _excite(tmp_path_factory.mktemp("exc01"), 1e-4)


def test_encoders_alone_reach_the_predicted_bound(excited_01, tmp_path, capsys):
    log, recs = excited_01
    p_true = P0 + _deviation(1e-4)
    m = recs[recs["state"] == State.MOVING]
    before = _rms(m["x_est"] - m["x_true"])
    assert before > 40e-6                                  # the miscalibration is visible
    assert np.abs(recs["residual_n"]).max() > 5.0          # and refused by the default threshold
    model = _calibrate(log, tmp_path / "robot.toml")
    report = capsys.readouterr().out
    for name in cal.GAUGE_NAMES:
        assert name in report                             # the unidentifiable ones are named
    after = _rms(_paper(tmp_path / "paper", model, p_true))
    # the bound: what an identification on noise-free encoders at the same poses reaches (the
    # true deviation seen through the held combinations), plus the quantisation floor
    poses = read_log(log).records
    poses = poses[(poses["state"] == State.MOVING)]["x_true"][::10]
    ideal = cal.noise_free_estimate(NOMINAL, p_true, poses, cal.Noise.quantisation(RPC), RPC)
    X = load_trajectory(PAPER, Ts=APP.controller.period_s).X
    bound = _rms(cal.predicted_pose_error(NOMINAL, p_true, ideal, X))
    print(f"0.1 mm, encoders alone: before {before * 1e6:.1f} um, after {after * 1e6:.1f} um, "
          f"predicted {bound * 1e6:.1f} um + quantisation")
    assert after <= 1.3 * math.hypot(bound, QUANTISATION_FLOOR)
    assert after < 0.4 * before


def test_external_poses_reach_10_um(excited_01, tmp_path):
    log, recs = excited_01
    p_true = P0 + _deviation(1e-4)
    csv = _pose_csv(tmp_path / "poses.csv", recs, 40, seed=1)
    model = _calibrate(log, tmp_path / "robot.toml", "--poses", str(csv))
    after = _rms(_paper(tmp_path / "paper", model, p_true))
    print(f"0.1 mm, 40 external poses: after {after * 1e6:.1f} um")
    assert after <= 10e-6


def _try_enable(tmp: Path, emulator: dict) -> tuple[bool, str]:
    system = System(APP, emulator=True, lockstep=True, log_dir=tmp, emulator_config=emulator)
    system.start()
    try:
        end = time.monotonic() + 30
        while system.loop.io.cycle < 20:
            assert time.monotonic() < end and system.thread.is_alive()
            time.sleep(0.01)
        return system.loop.submit(Command.ENABLE, timeout=30)
    finally:
        assert not system.shutdown()


def test_03_mm_refused_today_then_calibrated_to_15_um(tmp_path):
    p_true = P0 + _deviation(3e-4)
    ok, msg = _try_enable(tmp_path / "refused", _emulator_for(NOMINAL, p_true))
    assert not ok and "calibrate" in msg and "geometry" in msg, msg
    log, recs = _excite(tmp_path / "exc", 3e-4)
    csv = _pose_csv(tmp_path / "poses.csv", recs, 40, seed=2)
    model = _calibrate(log, tmp_path / "robot.toml", "--poses", str(csv))
    after = _rms(_paper(tmp_path / "paper", model, p_true))
    print(f"0.3 mm, 40 external poses: after {after * 1e6:.1f} um")
    assert after <= 15e-6


def test_zeros_from_a_pinned_pose_on_the_emulator(tmp_path):
    """The platform held at a known pose with the drives off; robot.toml's zero_counts are off by
    a few counts: `calibrate zeros` writes the emulator's true offsets."""
    true = [z + d for z, d in zip(NOMINAL.drive.zero_counts, (7, -3, 0, 12), strict=True)]
    pose = [0.02, -0.01, 0.05]
    emu = {"encoder": {"power_on_offset": true}, "mechanism": {"start_pose": pose}}
    system = System(APP, emulator=True, lockstep=True, log_dir=tmp_path, emulator_config=emu)
    system.start()
    try:
        end = time.monotonic() + 30
        while system.loop.io.cycle < 50:
            assert time.monotonic() < end and system.thread.is_alive()
            time.sleep(0.01)
    finally:
        assert not system.shutdown()
    log = next(tmp_path.glob("*.mcap"))
    out = tmp_path / "robot.toml"
    assert main(["calibrate", "zeros", str(log), "--pose", *map(str, pose), "--out", str(out)]) == 0
    assert list(RobotParams.from_dict(tomllib.loads(out.read_text())).drive.zero_counts) == true
    # an existing output is never overwritten silently
    assert main(["calibrate", "zeros", str(log), "--pose", *map(str, pose), "--out", str(out)]) == 3
