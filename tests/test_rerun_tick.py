"""`replay --rerun` with the real tick on a real run's log.

The run is a lockstep emulator run over the virtual bus (test_integration.run); its MCAP file is
read back, the tick is rebuilt from the log's metadata alone (config texts and the trajectory
text) and fed the logged inputs. Every output field must come out bit-identical; a log whose
recorded outputs were perturbed must be reported, at the perturbed cycle.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_integration import CONFIGS, run

from rtcontrol.runtime import replay
from rtcontrol.runtime.tick import Tick

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def log_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("rerun")
    run(d, trajectory=CONFIGS / "trajectories/line_arc.toml")
    (f,) = sorted(d.glob("*.mcap"))
    return f


def test_rerun_is_bit_identical(log_file):
    log = replay.read_log(log_file)
    rep = replay.rerun(log, Tick.from_metadata)
    assert rep.identical, replay.format_rerun(rep)
    assert rep.cycles == len(log.records) > 1000
    assert rep.rebuilds, "the trajectory load was not replayed"


@pytest.mark.parametrize("field,index,delta", [("tau_cmd", 1, 1e-12), ("x_est", 2, 1e-15),
                                              ("state", None, 1)])
def test_rerun_reports_perturbed_outputs(log_file, field, index, delta):
    log = replay.read_log(log_file)
    moving = np.flatnonzero(log.records["state"] == 3)
    k = int(moving[len(moving) // 2])
    if index is None:
        log.records[field][k] = log.records[field][k] + delta
    else:
        log.records[field][k, index] += delta
    rep = replay.rerun(log, Tick.from_metadata)
    assert not rep.identical
    assert rep.first_cycle == int(log.records["cycle"][k])
    by = {d.field: d for d in rep.fields}
    assert by[field].cycles_different == 1 and by[field].first_cycle == rep.first_cycle


def test_replay_command_rerun_exit_code(log_file):
    out = subprocess.run([sys.executable, "-m", "rtcontrol", "replay", "--rerun", "--no-progress",
                          str(log_file)], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "bit-identical" in out.stdout


def test_rerun_of_a_log_of_the_earlier_observer_is_bit_identical():
    """tests/data/rerun_fixture_pd_ff_observer.mcap: a lockstep run of tests/data/short_line.toml
    with PD + feedforward and the earlier velocity observer (controller.toml without an [observer]
    table, `[controller.pd_ff] velocity_observer_hz = 10`), written by the code before the observer
    took the rigid-body model and a disturbance state. Rebuilt from the log's own config, the tick
    runs that observer again: every output the log holds comes out bit for bit."""
    log = replay.read_log(ROOT / "tests/data/rerun_fixture_pd_ff_observer.mcap")
    tick = Tick.from_metadata(log.metadata)
    assert tick.observer is not None and not tick.obs_dynamics
    rep = replay.rerun(log, Tick.from_metadata)
    assert rep.identical, replay.format_rerun(rep)
    assert rep.cycles == 907 and rep.rebuilds
    # the state added since (the observer's, the jog's), absent from the old log, not compared
    assert log.fields_missing == ["d_obs", "jog_x", "jog_v", "jog_target", "jog_left", "jog_limited",
                                  "jog_request"]
    assert "d_obs" not in {d.field for d in rep.fields}


class _StepOnly:
    """The same tick without rerun_at: the re-run then goes through rerun_step (a TickIO per
    cycle from the whole record, packed whole)."""

    def __init__(self, tick: Tick) -> None:
        self.tick = tick

    def restore(self, rec):
        self.tick.restore(rec)

    def rerun_step(self, rec_in, rec_out):
        return self.tick.rerun_step(rec_in, rec_out)


def test_rerun_in_place_equals_the_whole_record_path():
    """rerun_at (inputs unpacked into one reused TickIO, outputs packed over the logged record)
    gives the same records, byte for byte, as rerun_step on the whole record, and both re-run
    the repository fixture identically."""
    from rtcontrol.runtime.record import RECORD_SIZE, pack_io

    log = replay.read_log(ROOT / "tests/data/rerun_fixture_short_line.mcap")
    a = replay.rerun(log, Tick.from_metadata)
    b = replay.rerun(log, lambda md: _StepOnly(Tick.from_metadata(md)))
    assert a.identical and b.identical, replay.format_rerun(a) + replay.format_rerun(b)
    # cycle by cycle, without the comparison: the two paths' whole records
    r = log.records
    fast, slow = r.copy(), r.copy()
    metadata = {k: dict(v) for k, v in log.metadata.items()}
    t_fast, t_slow = Tick.from_metadata(metadata), Tick.from_metadata(metadata)
    texts = {int(t["cycle"]): t for t in log.texts}
    buf = memoryview(fast.view(np.uint8).reshape(-1))
    slow_buf = memoryview(slow.view(np.uint8).reshape(-1))
    for i in range(len(r)):
        t = texts.get(int(r["cycle"][i]))
        if t is not None:   # the trajectory's text takes effect: both ticks rebuilt, as rerun() does
            metadata[str(t["name"])] = {"text": str(t["text"])}
            t_fast, t_slow = Tick.from_metadata(metadata), Tick.from_metadata(metadata)
            t_fast.restore(r[i - 1])
            t_slow.restore(r[i - 1])
        t_fast.rerun_at(buf, i * RECORD_SIZE)
        pack_io(slow_buf, i * RECORD_SIZE, t_slow.rerun_step(r[i, ...]))
    assert fast.tobytes() == slow.tobytes()
    assert (fast["state"] == 3).any()   # it moved: the trajectory was loaded and started
