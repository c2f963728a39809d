"""Isolation of the control loop from the control socket (issue 17 item 5).

    tools/bench isolation                    # isolated daemon, then the same without isolation
    tools/bench isolation --phase-s=20       # seconds per phase (default 20)
    tools/bench isolation --only-isolated

The real daemon (`rtcontrol run --emulator`, the shipped configuration: 2 ms, SCHED_FIFO and
mlockall where granted) runs in real time through five phases, in one run:

    quiet      nobody talks to it
    flood      4 client processes ask `status` as fast as they can, one connection each
    many       16 client processes connect, ask `status`, disconnect, as fast as they can
    slow       8 connections that trickle one byte a second or say nothing, plus one status
               client at 5 Hz
    quiet      nobody again

Afterwards the MCAP log is read back: per phase the loop's wake-up lateness (p50, p99, max) and
its overruns and skipped periods per 10^4 cycles, plus the requests per second the clients got
answered. The second daemon is the same with the socket's rate limit and the status snapshot
switched off (what the daemon did before): the difference is what the isolation buys. On a
shared, non-real-time VM both runs carry the machine's own noise; compare phases within a run.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

PHASES = ("quiet", "flood", "many", "slow", "quiet again")

_UNISOLATED = (
    "import sys; import rtcontrol.runtime.control_socket as cs; import rtcontrol.daemon as d; "
    "cs.RATE = None; d.STATUS_MAX_AGE_S = 0.0; from rtcontrol.cli import main; "
    "sys.exit(main(sys.argv[1:]))")


def _flood_client(path: str, until: float, counter) -> None:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(30)
        s.connect(path)
        n = 0
        buf = b""
        while time.monotonic() < until:
            s.sendall(b"status\n")
            while b"\n" not in buf:
                chunk = s.recv(65536)
                if not chunk:
                    return
                buf += chunk
            buf = buf.split(b"\n", 1)[1]
            n += 1
    with counter.get_lock():
        counter.value += n


def _connect_client(path: str, until: float, counter) -> None:
    from rtcontrol.runtime.control_socket import request

    n = 0
    while time.monotonic() < until:
        try:
            if request(path, "status", timeout=30).startswith("ok"):
                n += 1
        except OSError:
            pass
    with counter.get_lock():
        counter.value += n


def _slow_client(path: str, until: float, counter, kind: int) -> None:
    while time.monotonic() < until:
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(2)
                s.connect(path)
                while time.monotonic() < until:
                    if kind:
                        s.sendall(b"s")          # a request that takes forever to arrive
                    time.sleep(1.0)
        except OSError:
            time.sleep(0.1)                      # closed by the daemon: come back


def _paced_client(path: str, until: float, counter) -> None:
    from rtcontrol.runtime.control_socket import request

    n = 0
    while time.monotonic() < until:
        try:
            if request(path, "status", timeout=30).startswith("ok"):
                n += 1
        except OSError:
            pass
        time.sleep(0.2)
    with counter.get_lock():
        counter.value += n


def _status(path: Path) -> dict:
    from rtcontrol.runtime.control_socket import request

    reply = request(path, "status", timeout=60)
    assert reply.startswith("ok "), reply
    return json.loads(reply[3:])


def run_daemon(work: Path, isolated: bool, phase_s: float) -> dict:
    cfg = work / "cfg"
    shutil.copytree(ROOT / "configs", cfg, ignore=shutil.ignore_patterns("systemd"))
    sock, logs = work / "ctl.sock", work / "logs"
    args = ["run", "--config", str(cfg), "--emulator", "--log-dir", str(logs), "--socket", str(sock),
            "--log-level", "warning"]
    argv = ([sys.executable, "-m", "rtcontrol", *args] if isolated
            else [sys.executable, "-c", _UNISOLATED, *args])
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    err = (work / "daemon.err").open("wb")
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=err, stderr=err, env=env, cwd=work)
    bounds: list[tuple[str, int, int, float]] = []
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                st = _status(sock)
                if st["cycle"] > 500:
                    break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit("bench isolation: the daemon did not come up:\n"
                                 + (work / "daemon.err").read_text())
            time.sleep(0.2)
        rt = st.get("rt", "")
        for name in PHASES:
            counter = mp.Value("l", 0)
            c0 = _status(sock)["cycle"]
            until = time.monotonic() + phase_s
            procs: list[mp.Process] = []
            path = str(sock)
            if name == "flood":
                procs = [mp.Process(target=_flood_client, args=(path, until, counter)) for _ in range(4)]
            elif name == "many":
                procs = [mp.Process(target=_connect_client, args=(path, until, counter))
                         for _ in range(16)]
            elif name == "slow":
                procs = [mp.Process(target=_slow_client, args=(path, until, counter, i % 2))
                         for i in range(8)]
                procs.append(mp.Process(target=_paced_client, args=(path, until, counter)))
            for p in procs:
                p.start()
            time.sleep(max(0.0, until - time.monotonic()))
            for p in procs:
                p.join(60)
                if p.is_alive():
                    p.kill()
            c1 = _status(sock)["cycle"]
            bounds.append((name, c0, c1, counter.value / phase_s))
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        err.close()
    from rtcontrol.runtime.replay import read_log

    recs = np.concatenate([read_log(f).records for f in sorted(logs.glob("*.mcap"))])
    rows = []
    for name, c0, c1, rate in bounds:
        sel = recs[(recs["cycle"] > c0) & (recs["cycle"] <= c1)]
        if len(sel) < 2:
            rows.append((name, 0, float("nan"), float("nan"), float("nan"), float("nan"), float("nan"), rate))
            continue
        late = sel["lateness_ns"] / 1000.0
        n = len(sel)
        over = float(int(sel["overruns"][-1]) - int(sel["overruns"][0])) / n * 1e4
        skip = float(int(sel["skipped"][-1]) - int(sel["skipped"][0])) / n * 1e4
        rows.append((name, n, float(np.percentile(late, 50)), float(np.percentile(late, 99)),
                     float(late.max()), over, skip, rate))
    return {"rows": rows, "rt": rt}


def print_table(title: str, result: dict) -> None:
    print(f"### {title}")
    print(f"loop thread: {result['rt']}")
    print(f"{'phase':<12} {'cycles':>7} {'late p50':>9} {'p99':>8} {'max':>9} {'overruns':>9} "
          f"{'skipped':>8} {'req/s':>8}")
    print(f"{'':<12} {'':>7} {'[us]':>9} {'[us]':>8} {'[us]':>9} {'/10^4':>9} {'/10^4':>8} {'':>8}")
    for name, n, p50, p99, mx, over, skip, rate in result["rows"]:
        print(f"{name:<12} {n:>7} {p50:>9.1f} {p99:>8.1f} {mx:>9.1f} {over:>9.2f} {skip:>8.2f} {rate:>8.0f}")
    print()


def main(argv: list[str]) -> int:
    phase_s = 20.0
    only = False
    for a in argv:
        if a.startswith("--phase-s="):
            phase_s = float(a.split("=", 1)[1])
        elif a == "--only-isolated":
            only = True
    with tempfile.TemporaryDirectory(prefix="rtc-iso-") as tmp:
        work = Path(tmp)
        (work / "a").mkdir()
        print_table("isolated: rate limit + status snapshot + worker thread (this daemon)",
                    run_daemon(work / "a", True, phase_s))
        if not only:
            (work / "b").mkdir()
            print_table("not isolated: no rate limit, status built per request",
                        run_daemon(work / "b", False, phase_s))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
