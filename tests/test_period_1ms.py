"""The whole loop at a 1 ms period: a scaled copy of the default configuration, a scripted
lockstep run of the paper trajectory with the in-process emulator, its log read back."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from rtcontrol.config import load_config_dir
from rtcontrol.runtime import replay
from rtcontrol.runtime.events import Reason, State
from rtcontrol.runtime.tick import Tick
from rtcontrol.scripted_run import PACKAGE_CONFIGS, PAPER, run, write_period_config
from rtcontrol.trajectory_file import load_trajectory


@pytest.fixture(scope="module")
def run_1ms(tmp_path_factory):
    cfg = write_period_config(PACKAGE_CONFIGS, tmp_path_factory.mktemp("cfg-1ms"), 1000)
    log = run(tmp_path_factory.mktemp("log-1ms"), config=cfg)
    return cfg, replay.read_log(log)


def test_period_config_scales_what_depends_on_the_period(tmp_path):
    cfg = load_config_dir(write_period_config(PACKAGE_CONFIGS, tmp_path, 1000))
    ref = load_config_dir(PACKAGE_CONFIGS)
    assert cfg.controller.period_s == 0.001 and cfg.bus.period_us == 1000
    assert cfg.bus.feedback_deadline_ns * 2 == ref.bus.feedback_deadline_ns
    # bridged feedback and late-wake threshold cover the same time as at 2 ms
    assert cfg.controller.safety.max_missed_feedback * 0.001 == pytest.approx(
        ref.controller.safety.max_missed_feedback * 0.002)
    assert cfg.controller.safety.late_wake_s == pytest.approx(ref.controller.safety.late_wake_s / 2)
    # what is in seconds stays
    assert cfg.controller.safety.max_stall_s == ref.controller.safety.max_stall_s
    with pytest.raises(ValueError):
        write_period_config(PACKAGE_CONFIGS, tmp_path / "bad", 50)


@pytest.mark.slow
def test_paper_trajectory_at_1ms(run_1ms):
    cfg, log = run_1ms
    r = log.records
    assert set(np.diff(r["t_ns"]).tolist()) == {1_000_000}
    meta = tomllib.loads(log.metadata["config"]["controller.toml"])
    assert meta["loop"]["period_s"] == 0.001
    duration = load_trajectory(PAPER, 0.001).duration
    moving = r[r["state"] == State.MOVING]
    # the trajectory is followed at its own speed: one cycle per millisecond of it
    assert abs(len(moving) - duration / 0.001) <= 2
    assert not (r["fresh"][r["state"] == State.MOVING] == 0).any()
    assert set(r["reason"].tolist()) <= {Reason.NONE, Reason.SIGNAL}   # no fault, only the shutdown
    limits = load_config_dir(cfg).controller.safety
    err = moving["x_ref"] - moving["x_true"]
    assert np.hypot(err[:, 0], err[:, 1]).max() < limits.max_following_error


@pytest.mark.slow
def test_rerun_of_the_1ms_log_is_bit_identical(run_1ms):
    _, log = run_1ms
    rep = replay.rerun(log, Tick.from_metadata)
    assert rep.identical, replay.format_rerun(rep)
