"""P vs PD + feedforward vs predictive control on the same emulated robot and trajectory.

All three run in lockstep over the virtual bus against the same emulator, with the same
estimator (feedback_consistent, k = 100), the same model (robot.toml, friction included) and the
same one-cycle torque delay compensated (PD+FF predicts one period ahead; the predictive model
contains the delay). Tracking error is the emulator's true pose against the desired one.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_integration import CONFIGS, run

from rtcontrol.runtime.events import State

pytestmark = pytest.mark.slow


def _rms(recs):
    m = recs[recs["state"] == State.MOVING]
    e = m["x_ref"] - m["x_true"]
    return float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))), float(np.sqrt(np.mean(e[:, 2] ** 2)))


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = {}
    for controller in ("p", "pd_ff", "predictive"):
        recs, _ = run(tmp_path_factory.mktemp(controller), controller=controller)
        assert (recs["reason"][:-1] == 0).all(), controller
        out[controller] = recs
    return out


def test_predictive_tracks_best(results):
    rms = {k: _rms(v) for k, v in results.items()}
    assert rms["predictive"][0] < rms["pd_ff"][0] < rms["p"][0], rms
    assert rms["predictive"][1] < rms["pd_ff"][1], rms


def test_predictive_respects_torque_limits(results):
    from rtcontrol.config import load_config_dir

    lim = load_config_dir(CONFIGS).robot.drive.torque_limit
    assert np.abs(results["predictive"]["tau_cmd"]).max() <= lim + 1e-12


@pytest.mark.parametrize("case", ["calibration error", "encoder noise"])
def test_predictive_stable_with_calibration_error_and_noise(tmp_path, case):
    """The predictive controller over CAN on a robot whose arms are 0.1 mm off the model, and
    with 1 count of encoder noise: the trajectory completes without a stop and the tracking
    error stays near the estimator's own error. The fourth-encoder threshold is raised for these
    runs: 0.1 mm arm errors give ~6.5 counts of residual, and noise 3-sigma excursions of ~3."""
    import dataclasses

    from rtcontrol.config import load_config_dir

    app = load_config_dir(CONFIGS)
    ctl = app.controller
    app = dataclasses.replace(app, controller=dataclasses.replace(
        ctl, safety=dataclasses.replace(ctl.safety, max_residual_counts=20.0)))
    if case == "calibration error":
        emu = {"deviation": {"drive_axes": [[0.0, 0.0]] * 4, "proximal_length": [1e-4, -1e-4, 0.0, 1e-4],
                             "distal_length": [0.0, 1e-4, -1e-4, 1e-4], "attachments": [[0.0, 0.0]] * 4}}
    else:
        emu = {"encoder": {"power_on_offset": "robot", "noise_counts": 1.0, "seed": 3}}
    recs, _ = run(tmp_path, controller="predictive", app=app, emulator=emu)
    assert (recs["reason"][:-1] == 0).all()
    m = recs[recs["state"] == State.MOVING]
    e_track = m["x_ref"] - m["x_true"]
    e_est = m["x_est"] - m["x_true"]
    rms_track = float(np.sqrt(np.mean(e_track[:, 0] ** 2 + e_track[:, 1] ** 2)))
    rms_est = float(np.sqrt(np.mean(e_est[:, 0] ** 2 + e_est[:, 1] ** 2)))
    assert rms_track < 2.0 * rms_est + 10e-6, (rms_track, rms_est)
