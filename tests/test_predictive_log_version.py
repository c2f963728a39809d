"""The predictive controller's algorithm version in the log: a log written by an older version
(1: the numpy form, before the scalar loops; 2: numpy products and LAPACK's Cholesky) re-runs with
differences in the last bits only, and the re-run says why; a log written now records the
version and re-runs bit-identical.

tests/data/rerun_fixture_predictive_v1.mcap and _v2.mcap: `python -m rtcontrol.scripted_run
--controller predictive --trajectory tests/data/short_line.toml`, written by the pure-Python code
of version 1 (its metadata has no `predictive_algorithm`) and of version 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rtcontrol.core.predictive import ALGORITHM
from rtcontrol.runtime import replay
from rtcontrol.runtime.replay.rerun import algorithm_note
from rtcontrol.runtime.tick import Tick

ROOT = Path(__file__).resolve().parents[1]
OLD = {1: ROOT / "tests/data/rerun_fixture_predictive_v1.mcap",
       2: ROOT / "tests/data/rerun_fixture_predictive_v2.mcap"}


def test_note_only_for_predictive_logs_of_another_version():
    assert algorithm_note({"rtcontrol": {"controller": "p"}}) is None
    assert algorithm_note({"rtcontrol": {"controller": "predictive",
                                         "predictive_algorithm": str(ALGORITHM)}}) is None
    note = algorithm_note({"rtcontrol": {"controller": "predictive"}})
    assert note is not None and "algorithm 1" in note and f"runs {ALGORITHM}" in note


@pytest.mark.parametrize("version", sorted(OLD))
def test_older_log_reruns_with_last_bit_differences_and_says_why(version):
    assert version < ALGORITHM
    log = replay.read_log(OLD[version])
    assert log.metadata["rtcontrol"].get("predictive_algorithm", "1") == str(version)
    rep = replay.rerun(log, Tick.from_metadata)
    assert any(f"algorithm {version}" in n for n in rep.notes), replay.format_rerun(rep)
    assert f"algorithm {version}" in replay.format_rerun(rep)
    # the same problem solved with other rounding: torques equal to ~1e-15 N m, never more
    assert not rep.identical
    tau = {d.field: d for d in rep.fields if d.field.startswith("tau_cmd")}
    assert tau and any(d.cycles_different for d in tau.values())
    assert all(d.max_abs < 1e-12 for d in tau.values()), replay.format_rerun(rep)


def test_new_log_records_the_version_and_reruns_identical(tmp_path):
    r = subprocess.run([sys.executable, "-m", "rtcontrol.scripted_run", "--controller", "predictive",
                        "--trajectory", str(ROOT / "tests/data/short_line.toml"), "--log-dir", str(tmp_path)],
                       capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    log = replay.read_log(next(tmp_path.rglob("*.mcap")))
    assert log.metadata["rtcontrol"]["predictive_algorithm"] == str(ALGORITHM)
    rep = replay.rerun(log, Tick.from_metadata)
    assert rep.identical, replay.format_rerun(rep)
    assert not any("algorithm" in n for n in rep.notes)
