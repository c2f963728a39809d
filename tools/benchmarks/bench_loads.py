"""What a `load` costs the control loop: loads back to back through the control socket.

    tools/bench loads                             # this tree, 20 s per phase
    tools/bench loads --phase-s=30
    tools/bench loads --tree=before=/tmp/rtc-before --tree=after=.   # A/B in one run, alternated
    tools/bench loads --rounds=2                  # each tree twice, in turn (before, after, ...)

The real daemon (`rtcontrol run --emulator`, the shipped configuration: 2 ms, SCHED_FIFO and
mlockall where granted) is enabled and holds its pose through three phases:

    quiet        nobody talks to it
    loads        one client sends `load-text` (as `rtcontrol ctl load FILE` does) with every
                 trajectory of the configuration in turn, back to back, each accepted while
                 holding: the daemon plans and checks it, the loop swaps its loaded trajectory
    quiet again  nobody again

Afterwards the MCAP log is read back: per phase the loop's wake-up lateness (p50, p99, max), its
overruns and skipped periods per 10^4 cycles and the wake-ups later than 1 ms, with the loads per
second and their reply time. `--tree=NAME=DIR` runs the daemon from another checkout (its
PYTHONPATH), e.g. the commit before a change, so that before and after are paired in one run on
the same machine; the client side is always this tree's. Nothing here is a timing assertion.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

PHASES = ("quiet", "loads", "quiet again")


def _status(sock: Path) -> dict:
    import json

    from rtcontrol.runtime.control_socket import request

    reply = request(sock, "status", timeout=60)
    if not reply.startswith("ok "):
        raise RuntimeError(reply)
    return json.loads(reply[3:])


def _wait_state(sock: Path, state: str, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        st = _status(sock)
        if st.get("state") == state or time.monotonic() > deadline:
            return st
        time.sleep(0.2)


def run_daemon(work: Path, tree: Path, phase_s: float) -> dict:
    from rtcontrol.runtime.control_socket import load_request, request

    cfg = work / "cfg"
    shutil.copytree(ROOT / "configs", cfg, ignore=shutil.ignore_patterns("systemd"))
    trajectories = sorted((cfg / "trajectories").glob("*.toml"))
    sock, logs = work / "ctl.sock", work / "logs"
    argv = [sys.executable, "-m", "rtcontrol", "run", "--config", str(cfg), "--emulator",
            "--log-dir", str(logs), "--socket", str(sock), "--log-level", "warning"]
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    env["PYTHONPATH"] = str(tree.resolve())
    err = (work / "daemon.err").open("wb")
    load0 = os.getloadavg()
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=err, stderr=err, env=env, cwd=work)
    bounds: list[tuple[str, int, int, float, list[float], int]] = []
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                st = _status(sock)
                if st["cycle"] > 500:
                    break
            except (OSError, RuntimeError):
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit("bench loads: the daemon did not come up:\n"
                                 + (work / "daemon.err").read_text())
            time.sleep(0.2)
        rt = st.get("rt", "")
        for _ in range(50):
            if request(sock, "enable", timeout=30).startswith("ok"):
                break
            time.sleep(0.1)
        st = _wait_state(sock, "HOLDING", 30)
        if st.get("state") != "HOLDING":
            raise SystemExit(f"bench loads: enable failed: {st.get('state')} ({st.get('reason')})")
        time.sleep(1.0)
        for name in PHASES:
            c0 = _status(sock)["cycle"]
            until = time.monotonic() + phase_s
            replies: list[float] = []
            errors = 0
            if name == "loads":
                k = 0
                while time.monotonic() < until:
                    t0 = time.monotonic()
                    reply = load_request(sock, trajectories[k % len(trajectories)], timeout=60)
                    replies.append(time.monotonic() - t0)
                    errors += not reply.startswith("ok")
                    k += 1
            time.sleep(max(0.0, until - time.monotonic()))
            c1 = _status(sock)["cycle"]
            bounds.append((name, c0, c1, len(replies) / phase_s, replies, errors))
        final = _status(sock)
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
    for name, c0, c1, rate, replies, errors in bounds:
        sel = recs[(recs["cycle"] > c0) & (recs["cycle"] <= c1)]
        late = sel["lateness_ns"] / 1000.0
        n = len(sel)
        if n < 2:
            continue
        over = float(int(sel["overruns"][-1]) - int(sel["overruns"][0])) / n * 1e4
        skip = float(int(sel["skipped"][-1]) - int(sel["skipped"][0])) / n * 1e4
        reply_ms = float(np.median(replies) * 1e3) if replies else float("nan")
        over_n = int(sel["overruns"][-1]) - int(sel["overruns"][0])
        per_load = f"{over_n / len(replies):.2f}" if replies else ""
        rows.append((name, n, float(np.percentile(late, 50)), float(np.percentile(late, 99)),
                     float(late.max()), int((late > 1000).sum()), over, skip, rate, reply_ms, errors,
                     per_load))
    return {"rows": rows, "rt": rt, "load": (load0, os.getloadavg()),
            "state": f"{final.get('state')} ({final.get('reason')})", "gc": final.get("gc", {})}


def print_table(title: str, result: dict) -> None:
    print(f"### {title}")
    print(f"loop thread: {result['rt']}")
    a, b = result["load"]
    print(f"load average at the start / end: {a[0]:.2f} / {b[0]:.2f}; state at the end: {result['state']}")
    gc = result["gc"]
    if gc:
        print(f"gc: collections {gc.get('collections')}, longest pause per generation "
              f"{gc.get('max_pause_ms')} ms in {gc.get('max_pause_thread')}")
    print(f"{'phase':<12} {'cycles':>7} {'late p50':>9} {'p99':>8} {'max':>9} {'>1 ms':>6} "
          f"{'overruns':>9} {'skipped':>8} {'loads/s':>8} {'reply':>7} {'errors':>6} {'overruns':>9}")
    print(f"{'':<12} {'':>7} {'[us]':>9} {'[us]':>8} {'[us]':>9} {'':>6} {'/10^4':>9} {'/10^4':>8} "
          f"{'':>8} {'[ms]':>7} {'':>6} {'per load':>9}")
    for name, n, p50, p99, mx, over1, over, skip, rate, reply, errors, per_load in result["rows"]:
        print(f"{name:<12} {n:>7} {p50:>9.1f} {p99:>8.1f} {mx:>9.1f} {over1:>6} {over:>9.2f} "
              f"{skip:>8.2f} {rate:>8.2f} {reply:>7.0f} {errors:>6} {per_load:>9}")
    print(flush=True)


def main(argv: list[str]) -> int:
    phase_s = 20.0
    rounds = 1
    trees: list[tuple[str, Path]] = []
    for a in argv:
        if a.startswith("--phase-s="):
            phase_s = float(a.split("=", 1)[1])
        elif a.startswith("--rounds="):
            rounds = int(a.split("=", 1)[1])
        elif a.startswith("--tree="):
            name, _, path = a.split("=", 1)[1].partition("=")
            if not path or not (Path(path) / "rtcontrol").is_dir():
                print(f"bench loads: --tree=NAME=DIR needs a checkout, got {a!r}", file=sys.stderr)
                return 2
            trees.append((name, Path(path)))
    trees = trees or [("this tree", ROOT)]
    print("load average at the start: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    with tempfile.TemporaryDirectory(prefix="rtc-loads-") as tmp:
        for r in range(rounds):
            for name, tree in trees:
                work = Path(tmp) / f"{name.replace(' ', '_')}-{r}"
                work.mkdir()
                print_table(f"{name} ({tree.resolve()}), round {r + 1}", run_daemon(work, tree, phase_s))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
