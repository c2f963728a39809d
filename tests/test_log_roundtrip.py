"""Round trip of the control log: records pushed through the real recorder and writer process are
decoded by independent decoders (the `mcap` library's indexed reader with `mcap-ros2-support` for
CDR, `json` for the JSON channels) and compared with what was pushed, bit for bit."""

from __future__ import annotations

import errno
import hashlib
import json
import resource
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

import rtcontrol
from rtcontrol.runtime import replay
from rtcontrol.runtime.record import RECORD_DTYPE, TickIO, empty_record
from rtcontrol.runtime.recorder import Recorder, RecorderConfig, RecorderStats

WALL0 = 1_765_000_000_000_000_000     # wall clock = loop clock + WALL0 in these runs


def random_records(n: int, seed: int = 1, first_cycle: int = 0) -> np.ndarray:
    """Records with every field random over its type's range (floats from random bits, so the
    round trip is checked on arbitrary bit patterns, NaN and inf included)."""
    rng = np.random.default_rng(seed)
    recs = np.zeros(n, RECORD_DTYPE)
    raw = recs.view(np.uint8).reshape(n, -1)
    raw[:] = rng.integers(0, 256, raw.shape, dtype=np.uint8)
    for name in RECORD_DTYPE.names or ():
        if recs[name].dtype.kind == "f":
            v = rng.normal(0.0, 10.0, recs[name].shape)
            v[rng.random(v.shape) < 0.01] = np.nan
            v[rng.random(v.shape) < 0.005] = np.inf
            recs[name] = v
    recs["cycle"] = np.arange(first_cycle, first_cycle + n, dtype=np.uint64)
    recs["t_ns"] = 5_000_000_000 + recs["cycle"].astype(np.int64) * 2_000_000
    recs["wall_ns"] = recs["t_ns"] + WALL0
    no_truth = rng.random(n) < 0.4
    recs["x_true"][no_truth] = np.nan
    return recs


def wait_for(rec: Recorder, pred, timeout: float = 60.0) -> RecorderStats:  # noqa: ANN001
    deadline = time.monotonic() + timeout
    while True:
        s = rec.stats()
        if pred(s):
            return s
        if time.monotonic() > deadline:
            raise AssertionError(f"recorder did not reach the expected state: {s}")
        time.sleep(0.01)


def bits_equal(a: object, b: np.ndarray) -> bool:
    """A decoded value (Python scalar, list or bytes) equals a record field bit for bit."""
    want = np.asarray(b)
    got = np.frombuffer(a, np.uint8) if isinstance(a, bytes) else np.asarray(a, dtype=want.dtype)
    return got.shape == want.shape and got.tobytes() == want.tobytes()


def decode_all(path: Path) -> tuple[dict[str, list], object]:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        by_topic: dict[str, list] = {}
        for _schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                by_topic.setdefault(channel.topic, []).append((message, json.loads(message.data)))
            else:
                by_topic.setdefault(channel.topic, []).append((message, None))
        # decode CDR separately so a decoder failure names the channel
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded: dict[str, list] = {}
        for _schema, channel, message, dec in reader.iter_decoded_messages(
                topics=["/cycle", "/drives", "/estimate", "/reference", "/control", "/truth", "/snapshot"]):
            decoded.setdefault(channel.topic, []).append((message, dec))
        by_topic.update(decoded)
        # every metadata value is JSON text (log version 2): decoded here with json alone
        meta = {m.name: {k: json.loads(v) for k, v in m.metadata.items()} for m in reader.iter_metadata()}
        atts = {a.name: a.data for a in reader.iter_attachments()}
    return by_topic, (summary, meta, atts)


def ros(field: str) -> str:
    return field.lower()


def check_channel(msgs: list, recs: np.ndarray, fields: tuple[str, ...], lockstep: bool = False) -> None:
    """Every message matches its record. log_time is the record's wall clock, or in a lockstep run
    the loop clock shifted by the offset between the clocks at the first record."""
    by_cycle = {int(r["cycle"]): r for r in recs}
    offset = int(recs[0]["wall_ns"]) - int(recs[0]["t_ns"])
    assert len(msgs) == len(recs)
    for message, dec in msgs:
        r = by_cycle[dec.cycle]
        assert message.log_time == (int(r["t_ns"]) + offset if lockstep else int(r["wall_ns"]))
        assert message.publish_time == int(r["t_ns"])
        for f in fields:
            assert bits_equal(getattr(dec, ros(f)), r[f]), (f, getattr(dec, ros(f)), r[f])


CHANNEL_FIELDS = {
    "/cycle": ("cycle", "t_ns", "wall_ns", "lateness_ns", "phase_ns", "overruns", "skipped",
               "compute_ns", "command", "fault_flags", "state", "reason", "request", "missed",
               "missed_on_time", "state_cycles", "sat_cycles", "initialised", "resetting",
               "startup_retry", "quick", "shutdown", "miss_window", "verdict"),
    "/drives": ("cycle", "t_ns", "counts", "q1M", "q1M_dot", "tau_actual", "tau_cmd", "tau_raw",
                "statusword", "controlword", "fresh", "drive_state"),
    "/estimate": ("cycle", "t_ns", "x_est", "xd_est", "residual", "residual_n", "dk_iterations",
                  "dk_error", "q_used", "x_obs", "d_obs"),
    "/reference": ("cycle", "t_ns", "traj_t", "x_ref", "xd_ref", "xdd_ref", "traj_rate", "traj_phase",
                   "x_hold", "jog_request", "jog_x", "jog_v", "jog_target", "jog_left", "jog_limited"),
    "/control": ("cycle", "t_ns", "err", "wrench", "preload", "saturated", "scale", "wrench_prev"),
}


def test_every_record_field_is_on_a_channel() -> None:
    covered = {f for fields in CHANNEL_FIELDS.values() for f in fields} | {"x_true"}
    assert covered == set(RECORD_DTYPE.names or ())


def test_round_trip_independent_decoder(tmp_path: Path) -> None:
    n = 1500
    recs = random_records(n)
    texts = {"robot.toml": "[robot]\nname = 'test'\n", "controller.toml": "[p]\nk = 10.0\n"}
    traj_text = "[[segment]]\nkind = 'line'\nto = [0.1, 0.0, 0.0]\n"
    cfg = RecorderConfig(directory=tmp_path, chunk_s=0.5)
    from rtcontrol.runtime.recorder import config_metadata

    rec = Recorder(cfg, {"config": config_metadata(texts)}, emulator_in_process=True)
    rec.start()
    try:
        rec.set_metadata("drives", {"node1.identity": "0x0000abcd", "node1.0x6076": "1500"})
        tid = rec.attach_text("trajectory", traj_text)
        for i in range(n):
            assert rec.push(recs[i:i + 1].reshape(()))
            if i == 10:
                rec.push_event(int(recs["cycle"][i]), int(recs["t_ns"][i]), 2, 1, 0, 3)     # MOVING
                rec.mark_text(tid, int(recs["cycle"][i]), int(recs["t_ns"][i]))
            if i == 700:
                rec.push_event(int(recs["cycle"][i]), int(recs["t_ns"][i]), 4, 7, 2, 0x8130)  # EMCY
            if i == 701:
                rec.push_event(int(recs["cycle"][i]), int(recs["t_ns"][i]), 4, 2, 0, 3)   # feedback lost
    finally:
        stats = rec.stop()
        rec.close()
    assert stats.dropped == 0 and stats.disk_dropped == 0 and stats.written == n
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    by_topic, (summary, meta, atts) = decode_all(files[0])

    # fully indexed: the seeking reader found a summary with chunk indexes and statistics
    assert summary is not None and summary.statistics is not None and summary.chunk_indexes
    for topic, fields in CHANNEL_FIELDS.items():
        check_channel(by_topic[topic], recs, fields)
    has_truth = np.isfinite(recs["x_true"]).any(axis=1)
    check_channel(by_topic["/truth"], recs[has_truth], ("cycle", "t_ns", "x_true"))

    events = [m for _, m in by_topic["/events"]]
    texts_seen = [(e["cycle"], e["level"], e["message"]) for e in events]
    assert texts_seen == [(10, 2, "state -> MOVING"), (700, 4, "drive 2: EMCY 0x8130"),
                          (701, 4, "safe stop: feedback lost")]
    for (message, e), i in zip(by_topic["/events"], (10, 700, 701), strict=True):
        wall = int(recs["t_ns"][i]) + WALL0
        assert e["timestamp"] == {"sec": wall // 10**9, "nsec": wall % 10**9}
        assert message.log_time == wall
        assert {"timestamp", "level", "message", "name", "file", "line"} <= set(e)

    (_, t), = by_topic["/text"]
    assert t["cycle"] == 10 and t["name"] == "trajectory" and t["text"] == traj_text
    assert t["sha256"] == hashlib.sha256(traj_text.encode()).hexdigest()
    assert atts["trajectory#1"] == traj_text.encode()

    h = hashlib.sha256()
    for name in sorted(texts):
        h.update(name.encode() + b"\0" + texts[name].encode() + b"\0")
    assert meta["config"] == dict(texts, sha256=h.hexdigest())
    assert meta["drives"]["node1.0x6076"] == "1500"
    assert meta["rtcontrol"]["version"] == rtcontrol.__version__
    assert meta["rtcontrol"]["emulator_in_process"] is True
    assert meta["rtcontrol"]["log_version"] == 2 and meta["rtcontrol"]["period_s"] == cfg.period_s

    # the project's own reader agrees with the independent one
    log = replay.read_log(files[0])
    assert log.complete and log.records.tobytes() == recs.tobytes()


def test_push_io_packs_the_same_bytes(tmp_path: Path) -> None:
    io = TickIO()
    io.cycle = 7
    io.t_ns = 14_000_000
    io.wall_ns = WALL0 + 14_000_000
    io.q1M[:] = [0.1, -0.2, 0.3, -0.4]
    io.x_est[:] = [0.01, 0.02, 0.5]
    io.state = 3
    expected = empty_record()
    expected["cycle"], expected["t_ns"], expected["wall_ns"] = 7, 14_000_000, WALL0 + 14_000_000
    expected["q1M"] = [0.1, -0.2, 0.3, -0.4]
    expected["x_est"] = [0.01, 0.02, 0.5]
    expected["state"] = 3
    expected["x_true"] = np.nan
    with Recorder(RecorderConfig(directory=tmp_path)) as rec:
        assert rec.push_io(io)
    log = replay.read_log(next(tmp_path.glob("*.mcap")))
    assert len(log.records) == 1
    assert log.records[0].tobytes() == expected.tobytes()


def test_ring_full_drops_are_counted_and_the_rest_written(tmp_path: Path) -> None:
    cfg = RecorderConfig(directory=tmp_path, ring_s=0.2, period_s=0.002)   # 100 slots
    rec = Recorder(cfg)
    recs = random_records(cfg.capacity + 7, seed=3)
    results = [rec.push(recs[i:i + 1].reshape(())) for i in range(len(recs))]   # writer not started
    assert results == [True] * cfg.capacity + [False] * 7
    s = rec.stats()
    assert (s.pushed, s.dropped, s.lag) == (cfg.capacity, 7, cfg.capacity)
    rec.start()
    s = rec.stop()
    rec.close()
    assert s.written == cfg.capacity and s.dropped == 7
    log = replay.read_log(next(tmp_path.glob("*.mcap")))
    assert log.records.tobytes() == recs[:cfg.capacity].tobytes()
    assert log.log_stats[-1]["dropped"] == 7


def test_push_io_ring_full_drops_are_counted_and_the_rest_written(tmp_path: Path) -> None:
    """The loop's path (the TickIO packed into the slot): a full ring drops and counts, never
    blocks, and what fits is written as numpy's record of the same values."""
    cfg = RecorderConfig(directory=tmp_path, ring_s=0.2, period_s=0.002)   # 100 slots
    rec = Recorder(cfg)
    recs = random_records(cfg.capacity + 5, seed=4)
    ios = []
    for i in range(len(recs)):
        io = TickIO()
        for name in RECORD_DTYPE.names or ():
            v = recs[name][i]
            setattr(io, name, v.tolist() if v.shape else v.item())
        ios.append(io)
    results = [rec.push_io(io) for io in ios]       # writer not started
    assert results == [True] * cfg.capacity + [False] * 5
    assert (rec.stats().pushed, rec.stats().dropped) == (cfg.capacity, 5)
    rec.start()
    s = rec.stop()
    rec.close()
    assert s.written == cfg.capacity and s.dropped == 5
    log = replay.read_log(next(tmp_path.glob("*.mcap")))
    assert log.records.tobytes() == recs[:cfg.capacity].tobytes()


def test_rotation_snapshot_each_file_standalone(tmp_path: Path) -> None:
    recs = random_records(1200, seed=5)
    rec = Recorder(RecorderConfig(directory=tmp_path, rotate_s=None, rotate_bytes=None))
    rec.start()
    try:
        for i in range(600):
            rec.push(recs[i:i + 1].reshape(()))
        wait_for(rec, lambda s: s.written == 600)
        rec.rotate()                         # takes effect with the next record
        for i in range(600, 1200):
            rec.push(recs[i:i + 1].reshape(()))
    finally:
        rec.stop()
        rec.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 2
    by1, (sum1, meta1, _) = decode_all(files[0])
    by2, (sum2, meta2, _) = decode_all(files[1])
    assert sum1 is not None and sum2 is not None
    assert [d.cycle for _, d in by1["/cycle"]] == list(range(600))
    assert [d.cycle for _, d in by2["/cycle"]] == list(range(600, 1200))
    assert "/snapshot" not in by1
    (_, snap), = by2["/snapshot"]
    for name in RECORD_DTYPE.names or ():
        assert bits_equal(getattr(snap, ros(name)), recs[599][name]), name
    assert meta2["rtcontrol"]["file_index"] == 2
    # /snapshot is declared only where it has content
    assert "/snapshot" not in {ch.topic for ch in sum1.channels.values()}
    assert "/snapshot" in {ch.topic for ch in sum2.channels.values()}


def test_size_cap_deletes_oldest_files(tmp_path: Path) -> None:
    cap = 120_000
    cfg = RecorderConfig(directory=tmp_path, rotate_s=None, rotate_bytes=30_000, max_total_bytes=cap,
                         chunk_bytes=8_000)
    recs = random_records(2400, seed=7)
    rec = Recorder(cfg)
    rec.start()
    try:
        # batches of 50: the writer rotates between batches, so a file holds ~50 random (hardly
        # compressible) records, well below the cap whatever fields the record gains
        for start in range(0, 2400, 50):
            for i in range(start, start + 50):
                rec.push(recs[i:i + 1].reshape(()))
            wait_for(rec, lambda s, k=start + 50: s.written == k)
    finally:
        stats = rec.stop()
        rec.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert stats.files > len(files) >= 2                 # rotated, and the oldest are gone
    assert not any(f.name.endswith("-0001.mcap") for f in files)
    assert sum(f.stat().st_size for f in files[:-1]) <= cap
    # what is left still replays: contiguous cycles ending at the last one pushed
    last = replay.read_log(files[-1])
    assert int(last.records["cycle"][-1]) == 2399 and last.snapshot is not None


@pytest.mark.skipif(not hasattr(resource, "RLIMIT_FSIZE"), reason="needs RLIMIT_FSIZE")
def test_write_failure_drops_counts_and_never_blocks(tmp_path: Path) -> None:
    """A file-size limit on the writer process stands in for a full disk (EFBIG instead of ENOSPC:
    the same path). The loop side keeps accepting every record."""
    cfg = RecorderConfig(directory=tmp_path, chunk_bytes=16_000, retry_s=0.05)
    rec = Recorder(cfg)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, hard))   # inherited by the writer only
    try:
        rec.start()
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    recs = random_records(3000, seed=9)
    try:
        for start in range(0, 3000, 100):
            for i in range(start, start + 100):
                assert rec.push(recs[i:i + 1].reshape(()))
            wait_for(rec, lambda s, k=start + 100: s.written + s.disk_dropped >= k)
    finally:
        stats = rec.stop()
        rec.close()
    assert stats.dropped == 0
    assert stats.write_errors >= 1 and stats.disk_dropped > 0
    assert stats.last_errno == errno.EFBIG
    assert stats.written + stats.disk_dropped == 3000
    # every file left behind is readable up to its last complete chunk, and the counts say
    # exactly what is there: each record is in one file or counted dropped, never both
    seen: list[np.ndarray] = []
    for f in sorted(tmp_path.glob("*.mcap")):
        log = replay.read_log(f)
        got = log.records["cycle"].astype(np.int64)
        assert (np.diff(got) == 1).all()
        assert log.records.tobytes() == recs[got].tobytes()
        seen.append(got)
    cycles = np.concatenate(seen)
    assert len(np.unique(cycles)) == len(cycles)
    assert 0 < len(cycles) == stats.written


def test_text_marks_never_lose_their_text(tmp_path: Path) -> None:
    """The text goes over the pipe and its mark through the ring; a mark that overtakes its text
    still yields the /text message at the marked cycle."""
    recs = random_records(400, seed=13)
    rec = Recorder(RecorderConfig(directory=tmp_path))
    rec.start()
    try:
        for i in range(400):
            if i % 20 == 0:
                tid = rec.attach_text("trajectory", f"offset = {i}\n" + "x" * (i * 50))
                rec.mark_text(tid, i, int(recs["t_ns"][i]))
            rec.push(recs[i:i + 1].reshape(()))
    finally:
        rec.stop()
        rec.close()
    by_topic, _ = decode_all(next(tmp_path.glob("*.mcap")))
    got = sorted((m["cycle"], m["text"].split("\n")[0]) for _, m in by_topic["/text"])
    assert got == [(i, f"offset = {i}") for i in range(0, 400, 20)]
    assert not any("never attached" in m["message"] for _, m in by_topic.get("/events", []))


def test_rotation_by_time(tmp_path: Path) -> None:
    """A file older than rotate_s is closed before the next record (elapsed time is guaranteed by
    the sleep; nothing here depends on how fast anything runs)."""
    recs = random_records(200, seed=17)
    rec = Recorder(RecorderConfig(directory=tmp_path, rotate_s=0.2, rotate_bytes=None))
    rec.start()
    try:
        for i in range(100):
            rec.push(recs[i:i + 1].reshape(()))
        wait_for(rec, lambda s: s.written == 100)
        time.sleep(0.3)
        for i in range(100, 200):
            rec.push(recs[i:i + 1].reshape(()))
    finally:
        rec.stop()
        rec.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 2
    a, b = replay.read_log(files[0]), replay.read_log(files[1])
    assert a.records.tobytes() == recs[:100].tobytes() and b.records.tobytes() == recs[100:].tobytes()
    assert b.snapshot is not None and b.snapshot.tobytes() == recs[99].tobytes()
