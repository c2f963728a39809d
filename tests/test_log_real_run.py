"""The log of a real run, decoded by an independent decoder, holds exactly what the loop produced.

A lockstep run (controller + emulated drives over the virtual bus) records every cycle; the test
keeps a copy of each record the loop handed to the recorder, then decodes the MCAP file with
mcap's reader and mcap_ros2's CDR decoder (not this project's code) and compares every field of
every per-cycle channel, cycle by cycle, bit for bit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_integration import CONFIGS, run
from test_log_roundtrip import CHANNEL_FIELDS, check_channel, decode_all

from rtcontrol.runtime import recorder as recorder_module
from rtcontrol.runtime.record import RECORD_DTYPE


def _record_of(io) -> np.ndarray:  # noqa: ANN001
    """A TickIO's fields set one by one into a numpy record (not through pack_io's struct)."""
    r = np.zeros((), RECORD_DTYPE)
    for name in RECORD_DTYPE.names or ():
        r[name] = getattr(io, name)
    return r


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    pushed: list[np.ndarray] = []
    original = recorder_module.Recorder.push
    original_io = recorder_module.Recorder.push_io

    def push(self, rec):  # the loop's record, copied before the next cycle overwrites it
        pushed.append(np.array(rec, dtype=RECORD_DTYPE, copy=True))
        return original(self, rec)

    def push_io(self, io):  # the loop's TickIO, as a record (numpy's own field assignment)
        pushed.append(_record_of(io))
        return original_io(self, io)

    mp = pytest.MonkeyPatch()
    mp.setattr(recorder_module.Recorder, "push", push)
    mp.setattr(recorder_module.Recorder, "push_io", push_io)
    try:
        d = tmp_path_factory.mktemp("realrun")
        run(d, trajectory=CONFIGS / "trajectories/line_arc.toml")
    finally:
        mp.undo()
    (f,) = sorted(Path(d).glob("*.mcap"))
    return f, np.array(pushed)


def test_every_channel_matches_what_the_loop_produced(real_run):
    path, pushed = real_run
    assert len(pushed) > 1000
    by_topic, (summary, meta, _atts) = decode_all(path)
    assert summary is not None                          # a clean stop leaves an indexed file
    for topic, fields in CHANNEL_FIELDS.items():
        msgs = by_topic[topic]
        check_channel(msgs, pushed, tuple(f for f in fields if f not in ("cycle", "t_ns")), lockstep=True)
    # events sit at their cycle on the loop clock too
    t0 = int(pushed[0]["wall_ns"]) - int(pushed[0]["t_ns"])
    t_of_cycle = {int(r["cycle"]): int(r["t_ns"]) for r in pushed}
    events = [(m, e) for m, e in by_topic["/events"] if e["cycle"] in t_of_cycle]
    assert events
    for m, e in events:
        assert m.log_time == t_of_cycle[e["cycle"]] + t0, e
    truth = [dec for _m, dec in by_topic["/truth"]]
    assert len(truth) == len(pushed)                    # the in-process emulator's ground truth
    assert meta["rtcontrol"]["emulator_in_process"] is True
    assert "robot.toml" in meta["config"] and "controller.toml" in meta["config"]
