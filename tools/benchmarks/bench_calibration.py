"""Calibration benchmark: estimate vs true pose before and after `rtcontrol calibrate geometry`.

    tools/bench calibration     # or: python tools/benchmarks/bench_calibration.py [--poses N]

For deviations of 0.1 and 0.3 mm on every arm, drive axis and attachment point (the pattern of
tests/test_calibration_emulator.py), in lockstep on the emulator: the excitation trajectory with
raised thresholds (commissioning), the identification from its log with encoders alone and with N
external poses (the emulator's truth + 5 um / 50 urad noise), then the paper trajectory on the
calibrated model with the default thresholds. Also the tracking (x_ref vs true pose) of the
three controllers on the robot calibrated with external poses at 0.1 mm.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import tempfile
import time
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from rtcontrol.calibration_io import assemble, read_pose_csv  # noqa: E402
from rtcontrol.cli import main as cli  # noqa: E402
from rtcontrol.config import load_config_dir  # noqa: E402
from rtcontrol.core import calibration as cal  # noqa: E402
from rtcontrol.core.geometry import RobotParams  # noqa: E402
from rtcontrol.runtime.events import Command, State  # noqa: E402
from rtcontrol.runtime.replay import read_log  # noqa: E402
from rtcontrol.system import System  # noqa: E402

CONFIGS = ROOT / "configs"
EXCITATION = CONFIGS / "trajectories/calibration_excitation.toml"
PAPER = CONFIGS / "trajectories/paper_spiral_arc.toml"
APP = load_config_dir(CONFIGS)
P0 = cal.vector_from_params(APP.robot)


def deviation(a: float) -> np.ndarray:
    P = np.zeros((4, 7))
    P[:, cal.L1] = np.array([1, -1, 1, -1]) * a
    P[:, cal.L2] = -P[:, cal.L1]
    P[:, [cal.AX, cal.AY]] = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]]) * a
    P[:, [cal.BX, cal.BY]] = np.array([[0, 1], [-1, 0], [0, -1], [1, 0]]) * a
    return P.ravel()


def emulator_for(model: RobotParams, p_true: np.ndarray) -> dict:
    D = (p_true - cal.vector_from_params(model)).reshape(4, 7)
    return {"deviation": {"drive_axes": D[:, [cal.AX, cal.AY]].tolist(),
                          "proximal_length": D[:, cal.L1].tolist(), "distal_length": D[:, cal.L2].tolist(),
                          "attachments": D[:, [cal.BX, cal.BY]].tolist()},
            "encoder": {"power_on_offset": list(APP.robot.drive.zero_counts)}}


def commissioning(app):  # type: ignore[no-untyped-def]
    s = dataclasses.replace(app.controller.safety, max_residual_counts=60.0, startup_residual_counts=60.0)
    return dataclasses.replace(app, controller=dataclasses.replace(app.controller, safety=s))


def run(tmp: pathlib.Path, app, emulator: dict, trajectory: pathlib.Path,  # type: ignore[no-untyped-def]
        controller: str | None = None) -> tuple[np.ndarray, pathlib.Path, str]:
    """Enable, follow, disable in lockstep; (records, log, '' or why it did not run)."""
    tmp.mkdir(parents=True, exist_ok=True)
    emu = dict(APP.emulator or {})
    emu.update(emulator)
    system = System(app, emulator=True, lockstep=True, log_dir=tmp, emulator_config=emu,
                    controller=controller)
    system.start()
    why = ""
    try:
        def wait(pred, timeout=600.0):  # type: ignore[no-untyped-def]
            end = time.monotonic() + timeout
            while not pred(system.loop.io):
                if not system.thread.is_alive() or time.monotonic() > end:
                    raise RuntimeError("loop ended or timed out")
                time.sleep(0.005)
        wait(lambda io: io.cycle > 20)
        traj = system.load_trajectory(trajectory)
        ok, msg = system.loop.submit(Command.ENABLE, timeout=30)
        if not ok:
            why = msg
        else:
            wait(lambda io: io.state == State.HOLDING)
            system.loop.submit(Command.LOAD, traj, timeout=30)
            system.loop.submit(Command.START, system.start_arg(), timeout=30)
            wait(lambda io: io.state == State.MOVING)
            wait(lambda io: io.state in (State.HOLDING, State.SAFE_STOPPED))
            if system.loop.io.state != State.HOLDING:
                why = f"stopped: reason {system.loop.io.reason}"
    finally:
        system.shutdown()
    log = next(tmp.glob("*.mcap"))
    return read_log(log).records, log, why


def est_error(recs: np.ndarray) -> tuple[float, float]:
    m = recs[recs["state"] == State.MOVING]
    e = m["x_est"] - m["x_true"]
    d = np.hypot(e[:, 0], e[:, 1])
    return float(np.sqrt(np.mean(d ** 2))), float(d.max())


def tracking(recs: np.ndarray) -> tuple[float, float]:
    m = recs[recs["state"] == State.MOVING]
    e = m["x_ref"] - m["x_true"]
    return float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1)))), float(np.sqrt(np.mean(e[:, 2] ** 2)))


def pose_csv(path: pathlib.Path, recs: np.ndarray, n: int) -> pathlib.Path:
    rng = np.random.default_rng(1)
    ok = np.flatnonzero((recs["state"] == State.MOVING) & np.isfinite(recs["x_true"]).all(axis=1))
    lines = ["cycle,x,y,psi"]
    for k in ok[np.linspace(0, len(ok) - 1, n).astype(int)]:
        x = recs["x_true"][k] + rng.normal(0.0, 1.0, 3) * (5e-6, 5e-6, 5e-5)
        lines.append(f"{recs['cycle'][k]},{x[0]:.8f},{x[1]:.8f},{x[2]:.8f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def identification_time(log: pathlib.Path, csv: pathlib.Path | None) -> tuple[float, int]:
    data, _ = assemble([log], read_pose_csv(csv) if csv else [], step=1e-3)
    rpc = APP.robot.drive.rad_per_count
    t = time.perf_counter()
    cal.identify_with_whole_zeros(APP.robot, data, cal.Noise.quantisation(rpc), rpc)
    return time.perf_counter() - t, len(data)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=40, help="external poses (default 40)")
    args = ap.parse_args(argv)
    rows = []
    ctl_rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = pathlib.Path(d)
        for a in (1e-4, 3e-4):
            p_true = P0 + deviation(a)
            emu = emulator_for(APP.robot, p_true)
            recs, _, why = run(tmp / f"before{a}", APP, emu, PAPER)
            before = est_error(recs) if not why else None
            if before is None:   # refused today: measure with the commissioning thresholds
                recs, _, _ = run(tmp / f"before_c{a}", commissioning(APP), emu, PAPER)
                before = est_error(recs)
            rows.append((a, "none (robot.toml as drawn)", before, why or "accepted", "-", "-"))
            exc, log, _ = run(tmp / f"exc{a}", commissioning(APP), emu, EXCITATION)
            csv = pose_csv(tmp / f"poses{a}.csv", exc, args.poses)
            for label, extra, c in (("encoders alone", [], None),
                                    (f"+ {args.poses} external poses", ["--poses", str(csv)], csv)):
                out = tmp / f"robot{a}{len(extra)}.toml"
                argv = ["calibrate", "geometry", str(log), "--out", str(out), "--step", "1.0", *extra]
                assert cli(argv) == 0
                model = RobotParams.from_dict(tomllib.loads(out.read_text()))
                secs, n = identification_time(log, c)
                app = dataclasses.replace(APP, robot=model)
                recs, _, why = run(tmp / f"after{a}{len(extra)}", app, emulator_for(model, p_true), PAPER)
                rows.append((a, label, est_error(recs), why or "accepted", f"{secs:.1f} s", str(n)))
                if a == 1e-4 and c is not None:
                    for ctl in ("p", "pd_ff", "predictive"):
                        r, _, w = run(tmp / f"ctl{ctl}", app, emulator_for(model, p_true), PAPER,
                                      controller=ctl)
                        ctl_rows.append((ctl, tracking(r), est_error(r), w or "completed"))
    print("estimate vs true pose on the paper trajectory (lockstep emulator), position error |(dx, dy)|")
    print(f"{'deviation':>9}  {'calibration':<28} {'RMS um':>8} {'max um':>8}  {'enable':<10} "
          f"{'ident. time':>11} {'samples':>7}")
    for a, label, (rms, mx), en, secs, n in rows:
        print(f"{a * 1e3:>6.1f} mm  {label:<28} {rms * 1e6:>8.1f} {mx * 1e6:>8.1f}  {en[:60]:<10} "
              f"{secs:>11} {n:>7}")
    print()
    print(f"tracking on the robot calibrated with {args.poses} external poses (0.1 mm), x_ref vs true pose")
    print(f"{'controller':<11} {'pos RMS um':>10} {'psi RMS urad':>12} {'est RMS um':>10}  run")
    for ctl, (tp, tpsi), (erms, _), w in ctl_rows:
        print(f"{ctl:<11} {tp * 1e6:>10.1f} {tpsi * 1e6:>12.1f} {erms * 1e6:>10.1f}  {w}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
