"""SIGKILL of the whole controller process group mid-run: the log is still read, up to its last
complete chunk, and the loop side never dropped a record at 500 Hz."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from rtcontrol.cli import main as cli_main
from rtcontrol.runtime import replay

ROOT = Path(__file__).resolve().parents[1]

# The controller stand-in: a real process pushing one record per 2 ms deadline with the real
# recorder, printing its counters every 100 cycles. Record values are a function of the cycle,
# so the test can check every cycle that survived.
CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from pathlib import Path
    from rtcontrol.runtime.record import empty_record
    from rtcontrol.runtime.recorder import Recorder, RecorderConfig

    rec = Recorder(RecorderConfig(directory=Path(sys.argv[1]), chunk_s=0.25, period_s=0.002))
    rec.start()
    print("writer", rec.writer_pid, flush=True)
    r = empty_record()
    period = 2_000_000
    t0 = time.monotonic_ns() + period
    i = 0
    while True:
        deadline = t0 + i * period
        now = time.monotonic_ns()
        if deadline > now:
            time.sleep((deadline - now) / 1e9)
        r["cycle"] = i
        r["t_ns"] = deadline
        r["wall_ns"] = time.time_ns()
        r["lateness_ns"] = time.monotonic_ns() - deadline
        r["q1M"] = [i * 1e-3, -i * 1e-3, i * 2e-3, np.sin(i * 1e-2)]
        r["x_est"] = [i * 1e-6, 0.5, -i * 1e-7]
        r["tau_cmd"] = [float(i % 7), 1.0, -1.0, 0.25]
        rec.push(r)
        i += 1
        if i % 100 == 0:
            s = rec.stats()
            print("stats", s.pushed, s.dropped, s.flushed, flush=True)
""")


def expected_q1M(cycles: np.ndarray) -> np.ndarray:
    c = cycles.astype(np.float64)
    return np.stack([c * 1e-3, -c * 1e-3, c * 2e-3, np.sin(c * 1e-2)], axis=1)


def test_sigkill_of_the_process_group_leaves_a_readable_log(tmp_path: Path) -> None:
    script = tmp_path / "controller.py"
    script.write_text(CHILD)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path / "log")], stdout=subprocess.PIPE,
                            text=True, env=env, start_new_session=True)
    last = None
    writer_pid = 0
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            words = line.split()
            if words[0] == "writer":
                writer_pid = int(words[1])
            elif words[0] == "stats":
                last = tuple(int(w) for w in words[1:])
                if last[0] >= 1500 and last[2] >= 1000:    # ~3 s in, several chunks on disk
                    break
        else:
            raise AssertionError("controller ended before it was killed")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)     # the controller and its writer, no clean-up
        proc.wait()
    assert last is not None and writer_pid > 0
    pushed, dropped, flushed = last
    assert dropped == 0

    files = sorted((tmp_path / "log").glob("*.mcap"))
    assert len(files) == 1
    log = replay.read_log(files[0])
    assert not log.complete                                  # no footer: it really was cut short
    cycles = log.records["cycle"].astype(np.int64)
    assert len(cycles) >= flushed                            # everything reported on disk is there
    assert (cycles == np.arange(len(cycles))).all()          # from the first cycle, no gap
    assert np.array_equal(log.records["q1M"], expected_q1M(cycles))
    assert np.array_equal(log.records["tau_cmd"][:, 0], (cycles % 7).astype(np.float64))

    # The mcap library's own stream reader (no summary) sees the same complete chunks.
    n_cycle_msgs = 0
    cycle_channel = None
    with open(files[0], "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Channel) and record.topic == "/cycle":
                    cycle_channel = record.id
                elif isinstance(record, Message) and record.channel_id == cycle_channel:
                    n_cycle_msgs += 1
        except Exception:  # noqa: BLE001 - the truncated tail ends the stream
            pass
    assert n_cycle_msgs == len(cycles)

    # and the command line tool reports it without failing
    assert cli_main(["replay", str(files[0]), "--no-progress"]) == 0


CHILD_ALONE = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    from pathlib import Path
    from rtcontrol.runtime.record import empty_record
    from rtcontrol.runtime.recorder import Recorder, RecorderConfig

    rec = Recorder(RecorderConfig(directory=Path(sys.argv[1])))
    rec.start()
    r = empty_record()
    for i in range(500):
        r["cycle"] = i
        r["t_ns"] = 10**9 + i * 2_000_000
        r["q1M"] = [i, -i, 2 * i, 0.5]
        rec.push(r)
    print("writer", rec.writer_pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)      # the controller dies alone; the writer lives on
""")


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def test_writer_finishes_the_file_when_the_controller_dies_alone(tmp_path: Path) -> None:
    script = tmp_path / "controller.py"
    script.write_text(CHILD_ALONE)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "log")], capture_output=True,
                          text=True, env=env, timeout=120)
    assert proc.returncode == -signal.SIGKILL
    writer_pid = int(proc.stdout.split()[1])
    deadline = time.monotonic() + 60
    while not _gone(writer_pid):       # the writer saw its pipe close, drains and finishes
        assert time.monotonic() < deadline, "writer did not finish"
        time.sleep(0.02)
    (f,) = sorted((tmp_path / "log").glob("*.mcap"))
    log = replay.read_log(f)
    assert log.complete and len(log.records) == 500
    assert np.array_equal(log.records["q1M"][:, 2], 2.0 * np.arange(500))
