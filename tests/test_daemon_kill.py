"""SIGKILL of the whole controller (daemon and log writer, one process group) mid-run.

The daemon runs as a real process in its own session with the in-process emulator, is enabled
and holds the robot; then the whole process group gets SIGKILL, as a hard crash or the OOM
killer would do it. The replay tool must still read the file up to its last complete chunk:
every cycle from the first on, contiguous, at most one chunk (1 s) plus the writer's poll short of
the last cycle the daemon reported.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from test_daemon import START_TIMEOUT, make_config

from rtcontrol.runtime.control_socket import request
from rtcontrol.runtime.replay import read_log, summarize

ROOT = Path(__file__).resolve().parents[1]


def _status(sock: Path) -> dict:
    reply = request(sock, "status", timeout=30)
    assert reply.startswith("ok "), reply
    return json.loads(reply[3:])


def test_sigkill_of_the_process_group_leaves_a_readable_log(tmp_path):
    cfg = make_config(tmp_path / "cfg")
    sock, logs = tmp_path / "ctl.sock", tmp_path / "logs"
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    err = (tmp_path / "daemon.err").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "rtcontrol", "run", "--config", str(cfg),
                             "--log-dir", str(logs), "--socket", str(sock), "--emulator"],
                            stdin=subprocess.DEVNULL, stdout=err, stderr=err, env=env, cwd=tmp_path,
                            start_new_session=True)
    try:
        end = time.monotonic() + START_TIMEOUT
        while not sock.exists():
            assert proc.poll() is None, (tmp_path / "daemon.err").read_text()
            assert time.monotonic() < end, "daemon did not come up"
            time.sleep(0.1)
        st = _status(sock)
        while st["state"] != "IDLE" or st["cycle"] < 50:
            time.sleep(0.1)
            st = _status(sock)
        assert request(sock, "enable", timeout=30).startswith("ok")
        start = st["cycle"]
        while st["state"] != "HOLDING" or st["cycle"] < start + 300:   # > 3 chunks at 10 ms
            assert time.monotonic() < end + 60
            time.sleep(0.1)
            st = _status(sock)
        last_seen = _status(sock)["cycle"]
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(30)
        err.close()
    (f,) = sorted(logs.glob("*.mcap"))
    log = read_log(f)
    assert not log.complete                                   # no footer: it was killed
    cycles = log.records["cycle"]
    assert cycles[0] == 1 and (cycles[1:] == cycles[:-1] + 1).all()
    period = 0.01
    lost_at_most = round((1.0 + 0.5) / period)               # one chunk of 1 s + writer poll/flush
    assert cycles[-1] >= last_seen - lost_at_most, (cycles[-1], last_seen)
    s = summarize(log)
    assert s["cycles"] == len(cycles)
