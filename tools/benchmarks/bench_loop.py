"""The control loop: tick compute, tracking error per controller, wake-up lateness vs cyclictest.

    tools/bench loop                 # all parts
    tools/bench loop --tick          # tick compute only (seconds)
    tools/bench loop --tracking      # lockstep emulator runs of the paper trajectory (a minute)
    tools/bench loop --latency       # >= 10^5 cycles of the real loop, then cyclictest (about 7 min)
    tools/bench loop --latency --cycles=20000

The tick is the same object the loop runs (rtcontrol.runtime.tick.Tick), fed the inputs a lockstep
run produced, so the branch mix is the real one.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from rtcontrol.config import load_config_dir  # noqa: E402
from rtcontrol.runtime.events import State  # noqa: E402

CONFIGS = ROOT / "configs"
PAPER = CONFIGS / "trajectories/paper_spiral_arc.toml"
SECOND = CONFIGS / "trajectories/spline_points.toml"


def _pct(a: np.ndarray) -> str:
    return f"{np.median(a):8.1f} {np.percentile(a, 99):8.1f} {a.max():9.1f}"


def lockstep_run(controller: str, trajectory: Path = PAPER, deviation: dict | None = None,
                 noise: float = 0.0, max_residual_counts: float | None = None) -> np.ndarray:
    """One lockstep run over the virtual bus with the emulator; the records of its MCAP log."""
    from rtcontrol.runtime.events import Command
    from rtcontrol.runtime.replay import read_log
    from rtcontrol.system import System

    app = load_config_dir(CONFIGS)
    if max_residual_counts is not None:
        ctl = app.controller
        app = dataclasses.replace(app, controller=dataclasses.replace(
            ctl, safety=dataclasses.replace(ctl.safety, max_residual_counts=max_residual_counts)))
    emu = dict(app.emulator or {})
    if deviation:
        emu["deviation"] = deviation
    if noise:
        emu["encoder"] = dict(emu.get("encoder", {}), noise_counts=noise)
    with tempfile.TemporaryDirectory() as d:
        system = System(app, emulator=True, lockstep=True, log_dir=d, emulator_config=emu,
                        controller=controller)
        system.start()
        try:
            def wait(pred, timeout=300.0):
                end = time.monotonic() + timeout
                while not pred(system.loop.io):
                    if not system.thread.is_alive() or time.monotonic() > end:
                        raise RuntimeError(f"{controller}: run did not complete")
                    time.sleep(0.002)
            wait(lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est))
            traj = system.load_trajectory(trajectory)

            def submit(cmd, arg=None):
                ok, msg = system.loop.submit(cmd, arg, timeout=30)
                if not ok:
                    raise RuntimeError(f"{controller}: {cmd.name.lower()} refused: {msg}")
            submit(Command.ENABLE)
            wait(lambda io: io.state == State.HOLDING)
            submit(Command.LOAD, traj)
            submit(Command.START, system.start_arg())
            wait(lambda io: io.state == State.MOVING)
            wait(lambda io: io.state in (State.HOLDING, State.SAFE_STOPPED) and io.traj_phase == 0)
        finally:
            system.shutdown()
        return read_log(next(Path(d).glob("*.mcap"))).records


def tick_bench(n_rep: int = 3) -> None:
    from rtcontrol.runtime.record import record_to_io
    from rtcontrol.runtime.tick import Tick

    app = load_config_dir(CONFIGS)
    print("tick compute (DK + control + distribution + safety), us, inputs of a lockstep paper run")
    print(f"{'controller':<12} {'median':>8} {'p99':>8} {'max':>9}   cycles")
    for controller in ("p", "pd_ff", "predictive"):
        try:
            recs = lockstep_run(controller)
        except Exception as exc:  # predictive may be absent in a checkout
            print(f"{controller:<12} not run: {exc}")
            continue
        ctl = dataclasses.replace(app.controller, controller=controller)
        times = []
        for _ in range(n_rep):
            tick = Tick(app.robot, ctl)
            from rtcontrol.trajectory_file import load_trajectory

            traj = load_trajectory(PAPER, ctl.period_s)
            ios = [record_to_io(r) for r in recs]
            gc.collect()
            gc.freeze()   # as the loop does after start-up
            perf = time.perf_counter_ns
            for io in ios:
                if io.command == 8:
                    tick.pending_load = traj
                t0 = perf()
                tick.step(io)
                times.append(perf() - t0)
        t = np.array(times) / 1e3
        print(f"{controller:<12} {_pct(t)}   {len(t)}")


def tracking_bench() -> None:
    app = load_config_dir(CONFIGS)
    lim = app.robot.drive.torque_limit
    # 0.1 mm arm-length errors: the fourth-encoder residual of this robot is ~6.5 counts, above
    # the default fault threshold (3): the controller refuses to enable such a robot, as it should.
    # A user who knows the robot is miscalibrated raises the threshold; so does this benchmark.
    dev = {"drive_axes": [[0.0, 0.0]] * 4,
           "proximal_length": [1e-4, -1e-4, 0.0, 1e-4],
           "distal_length": [0.0, 1e-4, -1e-4, 1e-4],
           "attachments": [[0.0, 0.0]] * 4}
    print("\ntracking while MOVING (lockstep over the virtual bus; true = emulator's mechanism)")
    print("calibration error: arm lengths off by 0.1 mm in the emulated mechanism, not in the model "
          "(max_residual_counts raised to 20 for those runs)")
    hdr = (f"{'trajectory':<10} {'controller':<11} {'calib':<5} {'true-des RMS/max um':>20} "
           f"{'psi RMS/max mrad':>17} {'est-des RMS um':>14} {'est-true RMS um':>15} {'peak tau':>9}")
    print(hdr)
    for tname, tpath in (("paper", PAPER), ("spline", SECOND)):
        for calib in (False, True):
            for controller in ("p", "pd_ff", "predictive"):
                try:
                    recs = lockstep_run(controller, tpath, dev if calib else None,
                                        max_residual_counts=20.0 if calib else None)
                except Exception as exc:
                    print(f"{tname:<10} {controller:<11} {str(calib):<5} not run: {exc}")
                    continue
                m = recs[recs["state"] == State.MOVING]
                e = m["x_ref"] - m["x_true"]
                ee = m["x_ref"] - m["x_est"]
                et = m["x_est"] - m["x_true"]
                pos = np.hypot(e[:, 0], e[:, 1])
                print(f"{tname:<10} {controller:<11} {str(calib):<5} "
                      f"{1e6 * np.sqrt(np.mean(pos ** 2)):9.1f} /{1e6 * pos.max():8.1f} "
                      f"{1e3 * np.sqrt(np.mean(e[:, 2] ** 2)):8.3f} /{1e3 * np.abs(e[:, 2]).max():6.3f} "
                      f"{1e6 * np.sqrt(np.mean(np.sum(ee[:, :2] ** 2, 1))):14.1f} "
                      f"{1e6 * np.sqrt(np.mean(np.sum(et[:, :2] ** 2, 1))):15.1f} "
                      f"{np.abs(m['tau_cmd']).max():8.3f}{'!' if np.abs(m['tau_cmd']).max() >= lim else ''}")


def latency_bench(cycles: int) -> None:
    seconds = cycles * 0.002
    print(f"\nwake-up lateness, {cycles} cycles at 2 ms (real loop on the null transport, then cyclictest)")
    cmd = [sys.executable, "-m", "rtcontrol", "check-latency", "--duration", f"{seconds:g}",
           "--config", str(CONFIGS)]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    print(out.stdout.strip())
    if out.returncode not in (0, 1):
        print(out.stderr.strip())
    ct = shutil.which("cyclictest")
    if ct is None:
        print("cyclictest: not installed (Debian package rt-tests); no reference measured")
        return
    res = subprocess.run([ct, "-q", "-m", "-p", "80", "-i", "2000", "-l", str(cycles), "-h", "20000",
                          "--policy=fifo"], capture_output=True, text=True)
    if res.returncode != 0:
        res = subprocess.run([ct, "-q", "-i", "2000", "-l", str(cycles), "-h", "20000"],
                             capture_output=True, text=True)
        print("cyclictest: SCHED_FIFO refused, run as SCHED_OTHER")
    hist: list[tuple[int, int]] = []
    for line in res.stdout.splitlines():
        mm = re.match(r"^(\d+)\s+(\d+)", line)
        if mm:
            hist.append((int(mm.group(1)), int(mm.group(2))))
    if hist:
        us = np.array([h[0] for h in hist])
        cnt = np.array([h[1] for h in hist])
        cum = np.cumsum(cnt) / max(1, cnt.sum())

        def q(p: float) -> int:
            return int(us[np.searchsorted(cum, p)])
        mx = re.search(r"Max Latencies:\s+(\d+)", res.stdout)
        print(f"cyclictest 2 ms: p50 {q(0.5)} us  p99 {q(0.99)} us  p99.9 {q(0.999)} us  "
              f"max {mx.group(1) if mx else '?'} us  ({cnt.sum()} cycles)")
    else:
        print("cyclictest output not understood:\n" + res.stdout[-2000:] + res.stderr[-2000:])


def main(argv: list[str]) -> int:
    flags = set(a.split("=")[0] for a in argv)
    cycles = 100_000
    for a in argv:
        if a.startswith("--cycles="):
            cycles = int(a.split("=", 1)[1])
    everything = not flags & {"--tick", "--tracking", "--latency"}
    if everything or "--tick" in flags:
        tick_bench()
    if everything or "--tracking" in flags:
        tracking_bench()
    if everything or "--latency" in flags:
        latency_bench(cycles)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
