"""P vs PD + feedforward vs predictive control on the same emulated robot and trajectory.

All three run in lockstep over the virtual bus against the same emulator, with the same
estimator (feedback_consistent, k = 100), the same model (robot.toml, friction included) and the
same one-cycle torque delay compensated (PD+FF predicts one period ahead; the predictive model
contains the delay). Tracking error is the emulator's true pose against the desired one.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtcontrol.runtime.events import State

from test_integration import CONFIGS, run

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
