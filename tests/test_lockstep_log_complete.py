"""A lockstep run keeps every record even when it outruns the log writer: loop time is not real
time, so the loop waits for the writer instead of filling the ring and dropping records (which
would leave gaps that no re-run can reproduce). The ring here holds 50 records (0.1 s), far
less than a lockstep run produces while the writer sleeps between its polls."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np

from rtcontrol.runtime import replay
from rtcontrol.runtime.tick import Tick
from rtcontrol.scripted_run import PACKAGE_CONFIGS, run


def test_a_lockstep_run_with_a_tiny_ring_loses_no_record(tmp_path: Path) -> None:
    cfg = tmp_path / "cfg"
    shutil.copytree(PACKAGE_CONFIGS, cfg)
    svc = cfg / "service.toml"
    text, n = re.subn(r"^(\s*ring_s\s*=\s*)[0-9.]+", r"\g<1>0.1", svc.read_text(), count=1, flags=re.M)
    assert n == 1
    svc.write_text(text)
    log = replay.read_log(run(tmp_path / "log", config=cfg))
    cyc = log.records["cycle"].astype(np.int64)
    assert len(cyc) > 1000 and bool((np.diff(cyc) == 1).all()), "a cycle is missing"
    assert log.log_stats and all(int(s["dropped"]) == 0 for s in log.log_stats)
    rep = replay.rerun(log, Tick.from_metadata)
    assert rep.identical, replay.format_rerun(rep)
