"""Replay tool: summary numbers against hand-computed values, truncated files read as a prefix,
CSV and figures, and `--rerun` with a small deterministic tick standing in for the real one
(it has the same interface: from_metadata, restore, rerun_step)."""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Mapping
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from rtcontrol.cli import main as cli_main
from rtcontrol.commands import replay as replay_cmd
from rtcontrol.runtime import replay
from rtcontrol.runtime.events import Reason, State
from rtcontrol.runtime.record import RECORD_DTYPE, empty_record
from rtcontrol.runtime.recorder import Recorder, RecorderConfig, config_metadata

PERIOD_NS = 2_000_000


class FakeTick:
    """First-order filter of the drive angles plus a reference offset read from the trajectory
    text: enough state, config and text dependence to test re-run, rebuild and restore."""

    def __init__(self, gain: float, offset: float) -> None:
        self.gain = gain
        self.offset = offset
        self.x = [0.0, 0.0, 0.0]

    @classmethod
    def from_metadata(cls, md: Mapping[str, Mapping[str, str]]) -> FakeTick:
        gain = float(md["config"]["fake.toml"].split("=")[1])
        text = md.get("trajectory", {}).get("text", "offset = 0.0")
        return cls(gain, float(text.split("=")[1]))

    def restore(self, prev: Any) -> None:
        self.x = [float(v) for v in prev["x_est"]]

    def rerun_step(self, rin: Any, rout: Any) -> None:
        q = [float(v) for v in rin["q1M"]]
        self.x = [self.x[k] + self.gain * (q[k] - self.x[k]) for k in range(3)]
        ref = [self.offset + int(rin["t_ns"]) * 1e-9, 0.0, 0.0]
        err = [ref[k] - self.x[k] for k in range(3)]
        rout["x_est"] = self.x
        rout["x_ref"] = ref
        rout["err"] = err
        rout["tau_cmd"] = [10.0 * err[0], 10.0 * err[1], -10.0 * err[0], math.sin(err[2])]
        rout["state"] = int(State.MOVING)


def wait_written(rec: Recorder, n: int) -> None:
    deadline = time.monotonic() + 60
    while rec.stats().written < n:
        assert time.monotonic() < deadline, rec.stats()
        time.sleep(0.01)


def make_log(directory: Path, perturb: dict[int, tuple[str, int, float]] | None = None,
             n: int = 1000, rotate_at: int | None = 600, load_at: int = 400,
             chunk_bytes: int = 4 << 20) -> np.ndarray:
    """A run of the fake tick through the real recorder: trajectory text replaced at `load_at`,
    a file rotation at `rotate_at`; `perturb` changes logged outputs only (cycle -> field, index,
    delta). Returns the records as computed (unperturbed)."""
    md = {"config": config_metadata({"fake.toml": "gain = 0.125"})}
    rng = np.random.default_rng(11)
    tick = FakeTick.from_metadata(md)
    rec = Recorder(RecorderConfig(directory=directory, rotate_s=None, rotate_bytes=None,
                                  chunk_bytes=chunk_bytes), md)
    rec.start()
    out = np.zeros(n, RECORD_DTYPE)
    r = empty_record()
    try:
        for i in range(n):
            if i == load_at:
                text = "offset = 0.25"
                tid = rec.attach_text("trajectory", text)
                md["trajectory"] = {"text": text}
                tick = FakeTick.from_metadata(md)
                tick.restore(out[i - 1])
                rec.mark_text(tid, i, 10**9 + i * PERIOD_NS)
            if rotate_at is not None and i == rotate_at:
                wait_written(rec, i)
                rec.rotate()
            r["cycle"] = i
            r["t_ns"] = 10**9 + i * PERIOD_NS
            r["wall_ns"] = 1_700_000_000 * 10**9 + i * PERIOD_NS
            r["q1M"] = rng.normal(0.0, 0.1, 4)
            tick.rerun_step(r, r)
            out[i] = r
            if perturb and i in perturb:
                f, k, delta = perturb[i]
                logged = r.copy()
                if delta == 0.0:   # one ulp up
                    logged[f][k] = np.nextafter(logged[f][k], np.inf)
                else:
                    logged[f][k] += delta
                rec.push(logged)
            else:
                rec.push(r)
    finally:
        rec.stop()
        rec.close()
    return out


@pytest.fixture(scope="module")
def clean_logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Path], np.ndarray]:
    d = tmp_path_factory.mktemp("clean")
    recs = make_log(d)
    return sorted(d.glob("*.mcap")), recs


def test_rerun_reproduces_every_file_on_its_own(clean_logs: tuple[list[Path], np.ndarray]) -> None:
    files, recs = clean_logs
    assert len(files) == 2
    log1, log2 = replay.read_log(files[0]), replay.read_log(files[1])
    assert log1.records.tobytes() == recs[:600].tobytes()
    assert log2.records.tobytes() == recs[600:].tobytes()
    rep1 = replay.rerun(log1, FakeTick.from_metadata)
    assert rep1.identical and rep1.cycles == 600 and rep1.rebuilds == [400]
    # file 2 starts from its snapshot, with the trajectory in effect from its metadata
    assert log2.snapshot is not None and log2.snapshot.tobytes() == recs[599].tobytes()
    assert log2.metadata["trajectory"]["text"] == "offset = 0.25"
    rep2 = replay.rerun(log2, FakeTick.from_metadata)
    assert rep2.identical and rep2.cycles == 400 and rep2.rebuilds == []


def test_rerun_reports_perturbed_outputs(tmp_path: Path) -> None:
    make_log(tmp_path, perturb={137: ("tau_cmd", 2, 0.0), 250: ("x_est", 1, 1e-9)}, rotate_at=None)
    (f,) = sorted(tmp_path.glob("*.mcap"))
    rep = replay.rerun(replay.read_log(f), FakeTick.from_metadata)
    assert not rep.identical and rep.first_cycle == 137
    by = {d.field: d for d in rep.fields}
    assert (by["tau_cmd"].cycles_different, by["tau_cmd"].first_cycle) == (1, 137)
    assert (by["x_est"].cycles_different, by["x_est"].first_cycle) == (1, 250)
    assert by["x_est"].max_abs == pytest.approx(1e-9, rel=1e-3)
    assert all(d.cycles_different == 0 for d in rep.fields if d.field not in ("tau_cmd", "x_est"))
    text = replay.format_rerun(rep)
    assert "DIFFERENT from cycle 137" in text


def test_cli_rerun_exit_codes(clean_logs: tuple[list[Path], np.ndarray], tmp_path: Path,
                              monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(replay_cmd, "_tick_factory", lambda: FakeTick.from_metadata)
    files, _ = clean_logs
    assert cli_main(["replay", str(files[0]), "--rerun", "--no-progress"]) == 0
    assert "bit-identical" in capsys.readouterr().out
    make_log(tmp_path, perturb={500: ("x_ref", 0, 1e-6)}, rotate_at=None)
    (bad,) = sorted(tmp_path.glob("*.mcap"))
    assert cli_main(["replay", str(bad), "--rerun", "--no-progress"]) == replay_cmd.EXIT_DIFFERENT
    assert "DIFFERENT from cycle 500" in capsys.readouterr().out


def _summary_records() -> np.ndarray:
    n = 1000
    r = np.zeros(n, RECORD_DTYPE)
    r["x_true"] = np.nan
    r["cycle"] = np.arange(n)
    r["t_ns"] = 10**9 + np.arange(n) * PERIOD_NS
    r["wall_ns"] = r["t_ns"] + 10**18
    r["lateness_ns"] = np.arange(n) * 1000              # 0 .. 999 us, uniform
    r["fresh"] = 1
    r["state"] = int(State.IDLE)
    r["state"][100:800] = int(State.MOVING)
    r["state"][800:] = int(State.SAFE_STOPPED)
    r["reason"][800:] = int(Reason.FEEDBACK_LOST)
    r["x_est"] = [0.1, 0.2, 0.0]
    r["x_ref"] = [0.1, 0.2, 0.0]
    r["x_ref"][100:800] = [0.101, 0.198, 0.0005]     # errors 1 mm, -2 mm, 0.5 mrad while moving
    r["overruns"][600:] = 5
    r["saturated"][300:310] = 1
    r["scale"] = 1.0
    r["scale"][300:310] = 0.5
    r["residual_n"] = 0.0
    r["residual_n"][::2] = 3.0                       # RMS sqrt(9/2), max 3
    r["fresh"][400:403, 2] = 0
    return r


def test_summary_matches_hand_computed_values(tmp_path: Path) -> None:
    recs = _summary_records()
    with Recorder(RecorderConfig(directory=tmp_path)) as rec:
        for i in range(len(recs)):
            rec.push(recs[i:i + 1].reshape(()))
    log = replay.read_log(next(tmp_path.glob("*.mcap")))
    s = replay.summarize(log)
    assert s["cycles"] == 1000 and s["complete"]
    assert s["duration_s"] == pytest.approx(2.0)
    assert s["lateness_us"]["p50"] == pytest.approx(499.5)
    assert s["lateness_us"]["max"] == pytest.approx(999.0)
    assert s["lateness_us"]["p99"] == pytest.approx(989.01)
    assert s["overruns"] == 5
    assert s["cycles_feedback_missing"] == 3
    e = s["err_ref_est"]
    assert (e["rms_x_mm"], e["rms_y_mm"], e["rms_psi_mrad"]) == pytest.approx((1.0, 2.0, 0.5))
    assert (e["max_x_mm"], e["max_y_mm"], e["max_psi_mrad"]) == pytest.approx((1.0, 2.0, 0.5))
    assert "err_ref_true" not in s and "err_est_true" not in s
    assert s["dk"]["residual_n_rms_counts"] == pytest.approx(math.sqrt(4.5))
    assert s["dk"]["residual_n_max_counts"] == 3.0
    assert s["saturated_cycles"] == 10 and s["min_scale"] == 0.5
    assert s["safe_stops"] == [{"cycle": 800, "t_s": pytest.approx(1.6), "reason": "feedback lost"}]
    assert s["time_in_state_s"]["MOVING"] == pytest.approx(1.4)
    text = replay.format_summary(s)
    assert "none (real robot or not recorded)" in text and "feedback lost" in text


def test_summary_lists_an_ordered_shutdown_apart_from_fault_stops(tmp_path: Path) -> None:
    recs = _summary_records()
    recs["reason"][800:] = 0
    recs["state"][800:900] = int(State.IDLE)         # moved, disabled, then shut down
    recs["reason"][900:] = int(Reason.SIGNAL)
    with Recorder(RecorderConfig(directory=tmp_path)) as rec:
        for i in range(len(recs)):
            rec.push(recs[i:i + 1].reshape(()))
    s = replay.summarize(replay.read_log(next(tmp_path.glob("*.mcap"))))
    assert s["safe_stops"] == []
    assert [x["cycle"] for x in s["shutdown"]] == [900]
    text = replay.format_summary(s)
    assert [line.split()[-1] for line in text.splitlines() if line.startswith("safe stops")] == ["none"]
    assert any(line.startswith("shutdown requested") and "cycle 900" in line for line in text.splitlines())


def test_summary_with_ground_truth(tmp_path: Path) -> None:
    recs = _summary_records()
    recs["x_true"] = [0.1005, 0.2, 0.0]               # estimate 0.5 mm off in x
    with Recorder(RecorderConfig(directory=tmp_path)) as rec:
        for i in range(len(recs)):
            rec.push(recs[i:i + 1].reshape(()))
    s = replay.summarize(replay.read_log(next(tmp_path.glob("*.mcap"))))
    assert s["err_est_true"]["rms_x_mm"] == pytest.approx(0.5)
    assert s["err_ref_true"]["max_x_mm"] == pytest.approx(0.5)    # 0.101 - 0.1005


@pytest.fixture(scope="module")
def one_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, np.ndarray]:
    d = tmp_path_factory.mktemp("one")
    make_log(d, rotate_at=None, n=1500, chunk_bytes=100_000)
    (f,) = sorted(d.glob("*.mcap"))
    data = f.read_bytes()
    return data, replay.read_log(f).records


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 1.0))
def test_truncated_file_reads_as_a_prefix(one_file: tuple[bytes, np.ndarray], tmp_path: Path,
                                          frac: float) -> None:
    data, full = one_file
    cut = int(frac * len(data))
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:cut])
    if cut < 8:
        with pytest.raises(replay.LogError):
            replay.read_log(path)
        return
    log = replay.read_log(path)
    k = len(log.records)
    assert log.records.tobytes() == full[:k].tobytes()
    if log.complete:
        assert k == len(full)


def test_truncated_file_loses_at_most_the_last_chunk(one_file: tuple[bytes, np.ndarray],
                                                     tmp_path: Path) -> None:
    data, full = one_file
    # where the chunks are, from the summary of the complete file (the mcap library's reader)
    reader = make_reader(BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 2
    last = chunks[-1]
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:last.chunk_start_offset + last.chunk_length // 2])   # inside the last chunk
    log = replay.read_log(path)
    cycle_times = [m.log_time for _, ch, m in reader.iter_messages(topics=["/cycle"])]
    before_last = sum(1 for t in cycle_times if t < last.message_start_time)
    assert len(log.records) == before_last > 0
    assert log.records.tobytes() == full[:before_last].tobytes()
    # cut one byte short of the end: only the footer is lost, every cycle survives
    path.write_bytes(data[:-1])
    assert len(replay.read_log(path).records) == len(full)


def test_cli_csv_and_plots(clean_logs: tuple[list[Path], np.ndarray], tmp_path: Path) -> None:
    files, recs = clean_logs
    out_csv, out_png = tmp_path / "csv", tmp_path / "png"
    assert cli_main(["replay", str(files[0]), "--csv", str(out_csv), "--plot", str(out_png),
                     "--no-progress"]) == 0
    for name in ("errors.png", "path.png", "torques.png", "lateness.png"):
        assert (out_png / name).stat().st_size > 1000
    with open(out_csv / "drives.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 600
    got = np.array([[float(row[f"q1M_{k}"]) for k in range(4)] for row in rows])
    assert got.tobytes() == recs["q1M"][:600].tobytes()
    assert [int(row["cycle"]) for row in rows] == list(range(600))
    texts = sorted(out_csv.glob("text-*"))
    assert len(texts) == 1 and texts[0].read_text() == "offset = 0.25"


def test_unreadable_file_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    assert cli_main(["replay", str(bad)]) == replay_cmd.EXIT_UNREADABLE
    assert "not an MCAP file" in capsys.readouterr().err
    assert cli_main(["replay", str(tmp_path / "missing.mcap")]) == replay_cmd.EXIT_UNREADABLE
