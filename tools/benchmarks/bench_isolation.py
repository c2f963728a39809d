"""Isolation of the control loop from the control socket (issue 17 item 5).

    tools/bench isolation                    # the three daemons below, one after the other
    tools/bench isolation --phase-s=20       # seconds per phase (default 20)
    tools/bench isolation --only=process     # one of process, process-unlimited, thread

The real daemon (`rtcontrol run --emulator`, the shipped configuration: 2 ms, SCHED_FIFO and
mlockall where granted) runs in real time through five phases, in one run:

    quiet      nobody talks to it
    flood      4 client processes ask `status` as fast as they can, one connection each
    many       16 client processes connect, ask `status`, disconnect, as fast as they can
    slow       8 connections that trickle one byte a second or say nothing, plus one status
               client at 5 Hz
    quiet      nobody again

Afterwards the MCAP log is read back: per phase the loop's wake-up lateness (p50, p99, max) and
its overruns and skipped periods per 10^4 cycles, the requests per second the clients got
answered, and the CPU share of the daemon process and of the control-plane process (from
/proc). Three daemons in one run:

    process            the control socket in its own process (the shipped daemon)
    process-unlimited  the same without the socket's rate limit
    thread             the control socket as a thread of the daemon (the previous design), with
                       the rate limit and the status snapshot

On a shared, non-real-time VM every run carries the machine's own noise: the quiet phases of
the same run are the baseline, compare phases within a run.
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

VARIANTS = {
    "process": ("control socket in its own process, rate limit, status from shared memory "
                "(this daemon)", ""),
    "process-unlimited": ("control socket in its own process, no rate limit", "cs.RATE = None; "),
    "thread": ("control socket as a thread of the daemon, rate limit, status snapshot "
               "(the previous design)", "d.CONTROL_PLANE = 'thread'; "),
}


def _launcher(setting: str) -> str:
    return ("import sys; import rtcontrol.runtime.control_socket as cs; import rtcontrol.daemon as d; "
            f"{setting}from rtcontrol.cli import main; sys.exit(main(sys.argv[1:]))")


def cpu_s(pid: int | None) -> float:
    """User + system CPU seconds of a process (0 when it is gone)."""
    if not pid:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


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


def run_daemon(work: Path, variant: str, phase_s: float) -> dict:
    cfg = work / "cfg"
    shutil.copytree(ROOT / "configs", cfg, ignore=shutil.ignore_patterns("systemd"))
    sock, logs = work / "ctl.sock", work / "logs"
    args = ["run", "--config", str(cfg), "--emulator", "--log-dir", str(logs), "--socket", str(sock),
            "--log-level", "warning"]
    argv = [sys.executable, "-c", _launcher(VARIANTS[variant][1]), *args]
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    err = (work / "daemon.err").open("wb")
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=err, stderr=err, env=env, cwd=work)
    bounds: list[tuple[str, int, int, float, float, float]] = []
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
            st0 = _status(sock)
            c0 = st0["cycle"]
            child = (st0.get("control_plane") or {}).get("pid")
            child = child if child != proc.pid else None
            cpu0 = (cpu_s(proc.pid), cpu_s(child), time.monotonic())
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
            cpu1 = (cpu_s(proc.pid), cpu_s(child), time.monotonic())
            c1 = _status(sock)["cycle"]
            wall = cpu1[2] - cpu0[2]
            bounds.append((name, c0, c1, counter.value / phase_s,
                           100 * (cpu1[0] - cpu0[0]) / wall, 100 * (cpu1[1] - cpu0[1]) / wall))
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
    for name, c0, c1, rate, cpu_d, cpu_c in bounds:
        sel = recs[(recs["cycle"] > c0) & (recs["cycle"] <= c1)]
        if len(sel) < 2:
            rows.append((name, 0, float("nan"), float("nan"), float("nan"), float("nan"), float("nan"),
                         rate, cpu_d, cpu_c))
            continue
        late = sel["lateness_ns"] / 1000.0
        n = len(sel)
        over = float(int(sel["overruns"][-1]) - int(sel["overruns"][0])) / n * 1e4
        skip = float(int(sel["skipped"][-1]) - int(sel["skipped"][0])) / n * 1e4
        rows.append((name, n, float(np.percentile(late, 50)), float(np.percentile(late, 99)),
                     float(late.max()), over, skip, rate, cpu_d, cpu_c))
    return {"rows": rows, "rt": rt, "load": os.getloadavg()}


def print_table(title: str, result: dict) -> None:
    print(f"### {title}")
    print(f"loop thread: {result['rt']}")
    print("load average at the end: " + " ".join(f"{x:.2f}" for x in result["load"]))
    print(f"{'phase':<12} {'cycles':>7} {'late p50':>9} {'p99':>8} {'max':>9} {'overruns':>9} "
          f"{'skipped':>8} {'req/s':>8} {'daemon':>7} {'ctl proc':>8}")
    print(f"{'':<12} {'':>7} {'[us]':>9} {'[us]':>8} {'[us]':>9} {'/10^4':>9} {'/10^4':>8} {'':>8} "
          f"{'CPU %':>7} {'CPU %':>8}")
    for name, n, p50, p99, mx, over, skip, rate, cpu_d, cpu_c in result["rows"]:
        print(f"{name:<12} {n:>7} {p50:>9.1f} {p99:>8.1f} {mx:>9.1f} {over:>9.2f} {skip:>8.2f} "
              f"{rate:>8.0f} {cpu_d:>7.1f} {cpu_c:>8.1f}")
    print(flush=True)


def main(argv: list[str]) -> int:
    phase_s = 20.0
    only: list[str] = []
    for a in argv:
        if a.startswith("--phase-s="):
            phase_s = float(a.split("=", 1)[1])
        elif a.startswith("--only="):
            only = a.split("=", 1)[1].split(",")
    names = only or list(VARIANTS)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        print(f"bench isolation: unknown variant {unknown[0]} (one of {', '.join(VARIANTS)})",
              file=sys.stderr)
        return 2
    print("load average at the start: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    with tempfile.TemporaryDirectory(prefix="rtc-iso-") as tmp:
        for name in names:
            work = Path(tmp) / name
            work.mkdir()
            print_table(f"{name}: {VARIANTS[name][0]}", run_daemon(work, name, phase_s))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
