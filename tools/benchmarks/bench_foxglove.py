"""Foxglove benchmark: the scene's cost in the writer, and a live client's effect on the loop.

    tools/bench foxglove                 # both parts
    tools/bench foxglove --writer-only   # part 1 only (no real-time demo)

1. Writer CPU and bytes per second with and without the scene channels: the records of a
   lockstep demo run (real poses, true pose, trajectory) are pushed through the recorder again,
   paced at the loop rate (500 Hz), once with `scene_hz = 30`, once with 0, once with the scene
   and a live client subscribed to every channel. CPU = the writer process's user + system time
   (getrusage of the waited child) over the wall time of the run.
2. Loop lateness with a live client connected vs none, in one real-time demo run: the paper
   trajectory runs twice; a WebSocket client subscribes to every channel before the second.
   Lateness percentiles over the MOVING cycles of each half come from the run's own log.
"""

from __future__ import annotations

import argparse
import math
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from rtcontrol.config import load_config_dir
from rtcontrol.runtime import replay
from rtcontrol.runtime.events import State
from rtcontrol.runtime.recorder import Recorder, RecorderConfig
from rtcontrol.runtime.tick import Command
from rtcontrol.system import System

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
PAPER = CONFIGS / "trajectories/paper_spiral_arc.toml"
PERIOD_NS = 2_000_000


CLIENT = r"""
import json, signal, sys, threading
from websockets.sync.client import connect

stop, go = threading.Event(), threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
threading.Thread(target=lambda: (sys.stdin.readline(), go.set()), daemon=True).start()
count = size = 0
channels = []
with connect("ws://" + sys.argv[1], subprotocols=["foxglove.websocket.v1"]) as ws:
    print("connected", flush=True)
    subscribed = False
    while not stop.is_set():
        try:
            frame = ws.recv(timeout=0.05)
        except TimeoutError:
            frame = None
        except Exception:
            break
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get("op") == "advertise":
                channels += [c["id"] for c in msg["channels"]]
        elif frame is not None:
            count += 1
            size += len(frame)
        if go.is_set() and not subscribed and channels:
            subs = [{"id": i, "channelId": c} for i, c in enumerate(channels, start=1)]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            subscribed = True
            print("subscribed", flush=True)
print(count, size, flush=True)
"""


class Client:
    """foxglove.websocket.v1 client in a process of its own (a client thread inside the
    controller's process would take the loop's interpreter lock, which no real viewer does):
    connects at once, subscribes to every advertised channel on `subscribe()`, counts messages."""

    def __init__(self, address: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", CLIENT, address], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        self.proc.stdout.readline()                   # "connected"
        self.count = 0
        self.bytes = 0

    def subscribe(self) -> None:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()
        self.proc.stdout.readline()                   # "subscribed"

    def close(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=30)
        parts = out.split()
        if len(parts) >= 2:
            self.count, self.bytes = int(parts[-2]), int(parts[-1])


def demo_records() -> tuple[np.ndarray, dict[str, str]]:
    with tempfile.TemporaryDirectory() as d:
        app = load_config_dir(CONFIGS)
        system = System(app, emulator=True, lockstep=True, log_dir=d)
        system.start()
        try:
            _drive(system, PAPER)
        finally:
            system.shutdown()
        log = replay.read_log(next(Path(d).glob("*.mcap")))
    return log.records, dict(log.metadata["config"])


def _wait(system: Any, pred: Any, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not pred(system.loop.io):
        if not system.thread.is_alive() or time.monotonic() > end:
            io = system.loop.io
            raise RuntimeError(f"demo did not reach the expected state (state {State(io.state).name}, "
                               f"reason {io.reason}, cycle {io.cycle})")
        time.sleep(0.005)


def _drive(system: Any, trajectory: Path, enable: bool = True) -> None:
    _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est))
    traj = system.load_trajectory(trajectory)
    if enable:
        ok, msg = system.loop.submit(Command.ENABLE, timeout=30)
        if not ok:
            raise RuntimeError(f"enable refused: {msg}")
    _wait(system, lambda io: io.state == State.HOLDING)
    assert system.loop.submit(Command.LOAD, traj, timeout=30)[0]
    assert system.loop.submit(Command.START, system.start_arg(), timeout=30)[0]
    _wait(system, lambda io: io.state == State.MOVING)
    _wait(system, lambda io: io.state == State.HOLDING)


def writer_run(recs: np.ndarray, config: dict[str, str], scene_hz: float, live: bool) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as d:
        cfg = RecorderConfig(directory=Path(d), scene_hz=scene_hz, live="127.0.0.1:0" if live else None)
        rec = Recorder(cfg, {"config": config, "rtcontrol": {"lockstep": False}}, emulator_in_process=True)
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        rec.start()
        client = Client(rec.live_address) if live and rec.live_address else None
        if client is not None:
            client.subscribe()
        out = recs.copy()
        now_wall, now_mono = time.time_ns(), time.monotonic_ns()
        out["t_ns"] = now_mono + (out["t_ns"] - out["t_ns"][0])
        out["wall_ns"] = now_wall + (out["t_ns"] - out["t_ns"][0])
        t0 = time.monotonic()
        for i in range(len(out)):
            rec.push(out[i:i + 1].reshape(()))
            if i % 10 == 9:     # paced at the loop rate, 10 records per 20 ms
                lag = t0 + (i + 1) * PERIOD_NS / 1e9 - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
        wall = time.monotonic() - t0
        stats = rec.stop()
        rec.close()
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        size = sum(f.stat().st_size for f in Path(d).glob("*.mcap"))
        received = 0
        if client is not None:
            client.close()
            received = client.count
    loop_s = len(recs) * PERIOD_NS / 1e9
    return {"cpu_pct": 100 * cpu / wall, "bytes_s": size / loop_s, "dropped": stats.dropped,
            "live_msgs_s": received / loop_s}


def lateness_run() -> list[tuple[str, dict[str, Any]]]:
    app = load_config_dir(CONFIGS)
    notes: list[str] = []
    with tempfile.TemporaryDirectory() as d:
        system = System(app, emulator=True, lockstep=False, log_dir=d, live="127.0.0.1:0")
        system.start()
        client = None
        split = None
        try:
            client = Client(system.recorder.live_address)   # connected, not yet subscribed

            def connect_midway() -> None:
                nonlocal split
                assert client is not None
                _wait(system, lambda io: io.state == State.MOVING)
                time.sleep(3.0)                              # half of the 6.8 s trajectory
                client.subscribe()
                split = system.loop.io.cycle

            helper = threading.Thread(target=connect_midway, daemon=True)
            helper.start()
            _drive(system, PAPER)
            helper.join(60)
            assert system.loop.submit(Command.DISABLE, timeout=30)[0]
            _wait(system, lambda io: io.state == State.IDLE)
        except RuntimeError as exc:          # a loaded machine can make the emulated drives fault
            notes.append(str(exc))
        finally:
            system.shutdown()
            if client is not None:
                client.close()
        log = replay.read_log(next(Path(d).glob("*.mcap")))
    r = log.records
    split = split if split is not None else int(r["cycle"][-1])
    out: list[tuple[str, dict[str, Any]]] = []
    for name, sel in (("no client", r["cycle"] <= split), ("client on all channels", r["cycle"] > split)):
        m = r[sel]
        if not len(m):
            continue
        late = m["lateness_ns"] / 1000.0
        out.append((name, {"cycles": len(m), "moving": int((m["state"] == State.MOVING).sum()),
                           "moving p99": float(np.percentile(late[m["state"] == State.MOVING], 99))
                           if (m["state"] == State.MOVING).any() else float("nan"),
                           "p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)),
                           "p99.9": float(np.percentile(late, 99.9)), "max": float(late.max()),
                           "overruns": int(m["overruns"][-1]) - int(m["overruns"][0])}))
    if client is not None:
        out.append(("client received", {"messages": client.count, "MB": client.bytes / 1e6}))
    for n in notes:
        out.append(("note", {"text": n}))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/bench foxglove")
    p.add_argument("--writer-only", action="store_true")
    p.add_argument("--lateness-only", action="store_true")
    args = p.parse_args(argv)
    if args.lateness_only:
        return _print_lateness()
    recs, config = demo_records()
    print(f"writer: {len(recs)} records of a lockstep demo ({len(recs) * PERIOD_NS / 1e9:.1f} s), "
          "replayed at 500 Hz")
    print(f"{'configuration':<34} {'writer CPU %':>12} {'bytes/s':>10} {'ring drops':>10} {'live msg/s':>10}")
    for name, hz, live in (("no scene", 0.0, False), ("scene 30 Hz", 30.0, False),
                           ("scene 30 Hz + live client (all)", 30.0, True)):
        res = writer_run(recs, config, hz, live)
        print(f"{name:<34} {res['cpu_pct']:>12.1f} {res['bytes_s']:>10.0f} {res['dropped']:>10.0f} "
              f"{res['live_msgs_s']:>10.0f}")
    if args.writer_only:
        return 0
    return _print_lateness()


def _print_lateness() -> int:
    print("\nloop lateness (us), one real-time demo run of the paper trajectory; 3 s into it a client "
          "subscribes to every channel")
    for name, res in lateness_run():
        print(f"  {name:<24} " + "  ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}"
                                           for k, v in res.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
