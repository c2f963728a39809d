"""A writer catching up on a backlog (the writer was starved of CPU, or the disk stalled)
takes the ring in slices of at most `TAKE_S` of records and publishes its heartbeat after each,
so the recorder's watch does not take it for a hung writer and kill it with the records it has
taken; and every record still reaches the file, in order.

The writer is stepped in this process (the same `LogWriter` the writer process runs) so the
slices can be checked one step at a time, without timing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from test_log_roundtrip import random_records

from rtcontrol.runtime import mcap_writer, replay
from rtcontrol.runtime import recorder as rc
from rtcontrol.runtime.record import RECORD_DTYPE
from rtcontrol.runtime.recorder import Recorder, RecorderConfig


def test_a_backlog_is_written_in_slices_with_a_heartbeat_after_each(tmp_path: Path) -> None:
    cfg = RecorderConfig(directory=tmp_path, prefix="backlog", period_s=0.002, ring_s=12.0,
                         rotate_s=None, rotate_bytes=None, scene_hz=0.0, fsync_on_close=False)
    rec = Recorder(cfg)               # the ring alone: no writer process is started
    per_step = int(mcap_writer.TAKE_S / cfg.period_s)
    n = 4 * per_step + 123            # a backlog of ~8 s of records
    recs = random_records(n, seed=11)
    for i in range(n):
        assert rec.push(recs[i:i + 1].reshape(()))
    lw = mcap_writer.LogWriter(rec._mm, {"config": json.loads(cfg.to_json()), "metadata": {}})
    lw.open_file()
    hdr = lw.hdr
    taken = []
    beats = []
    while lw.backlog() > 0:
        before = int(hdr[rc.H_READ])
        hdr[rc.H_HEARTBEAT] = 0
        lw.step()
        taken.append(int(hdr[rc.H_READ]) - before)
        beats.append(int(hdr[rc.H_HEARTBEAT]))
    assert taken == [per_step] * 4 + [123]
    assert all(b > 0 for b in beats), "a heartbeat after every slice"
    lw.close_file()
    (f,) = sorted(tmp_path.glob("backlog-*.mcap"))
    back = replay.read_log(f).records
    assert len(back) == n
    assert np.array_equal(back["cycle"], recs["cycle"])
    for name in ("q1M", "tau_cmd", "counts", "t_ns"):
        assert back[name].tobytes() == recs[name].astype(RECORD_DTYPE[name].base).tobytes(), name
