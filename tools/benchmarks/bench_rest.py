"""Torque chatter at rest and tracking on the paper trajectory, per controller, before and after
the rest-noise measures (issue 13 item 4).

Every run is the whole system in lockstep (design.md 9): controller, python-can virtual bus, the
in-process drive emulator (quantised encoders, per-mille torque), MCAP log read back. A run enables,
follows the paper trajectory, holds still for `--hold` seconds and disables. So the figures are
deterministic: they depend on the configuration, not on the machine or its load.

    tools/bench rest                 # p, pd_ff, predictive: raw velocities vs the defaults
    tools/bench rest --hold=3        # seconds held after the trajectory (default 3)
    tools/bench rest --options       # the alternatives measured (docs/safety.md)

Rest: HOLDING cycles (before and after the trajectory), the first 0.4 s of each skipped (the
settling of a stop);
std and peak |tau - mean| of the commanded torque per drive. Tracking: MOVING cycles, the
emulator's true pose against the reference, against the estimate and against the observer's pose
(the estimate when no observer runs), xy RMS and max (um).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from rtcontrol.config import AppConfig, load_config_dir  # noqa: E402
from rtcontrol.core.control import ProportionalController  # noqa: E402
from rtcontrol.runtime.events import Command, State  # noqa: E402
from rtcontrol.runtime.replay import read_log  # noqa: E402
from rtcontrol.system import System  # noqa: E402

CONFIGS = ROOT / "configs"
PAPER = CONFIGS / "trajectories" / "paper_spiral_arc.toml"
SETTLE_S = 0.4


def _wait(system: System, pred: Any, timeout: float = 300.0) -> None:
    end = time.monotonic() + timeout
    while not pred(system.loop.io):  # type: ignore[union-attr]
        if not system.thread.is_alive():  # type: ignore[union-attr]
            raise RuntimeError("control loop ended")
        if time.monotonic() > end:
            raise RuntimeError("timed out")
        time.sleep(0.002)


def run(app: AppConfig, hold_s: float = 3.0, trajectory: Path = PAPER) -> np.ndarray:
    """Enable, follow the trajectory, hold hold_s, disable: the log's records."""
    with tempfile.TemporaryDirectory() as tmp:
        system = System(app, emulator=True, lockstep=True, log_dir=tmp, emulator_config=app.emulator or {})
        system.start()
        try:
            _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est))
            traj = system.load_trajectory(trajectory)
            assert system.loop.submit(Command.ENABLE, timeout=60)[0]  # type: ignore[union-attr]
            _wait(system, lambda io: io.state == State.HOLDING)
            assert system.loop.submit(Command.LOAD, traj, timeout=60)[0]  # type: ignore[union-attr]
            assert system.loop.submit(Command.START, system.start_arg(), timeout=60)[0]  # type: ignore[union-attr]
            _wait(system, lambda io: io.state == State.MOVING)
            _wait(system, lambda io: io.state in (State.HOLDING, State.SAFE_STOPPED))
            if system.loop.io.state == State.HOLDING:  # type: ignore[union-attr]
                n = round(hold_s / app.controller.period_s)
                _wait(system, lambda io: io.state != State.HOLDING or io.state_cycles >= n)
                assert system.loop.submit(Command.DISABLE, timeout=60)[0]  # type: ignore[union-attr]
                _wait(system, lambda io: io.state in (State.IDLE, State.SAFE_STOPPED))
        finally:
            system.shutdown()
        files = sorted(Path(tmp).glob("*.mcap"))
        return read_log(files[0]).records


def figures(recs: np.ndarray, Ts: float) -> dict[str, Any]:
    """Rest std/peak per drive (N m), tracking RMS/max (um, xy) and psi RMS (mrad)."""
    st = recs["state"]
    moving = np.flatnonzero(st == State.MOVING)
    out: dict[str, Any] = {"stopped": bool((recs["reason"][:-1] != 0).any())}
    m = recs[moving]
    for name, a in (("track", m["x_ref"] - m["x_true"]), ("est", m["x_est"] - m["x_true"]),
                    ("obs", m["x_obs"] - m["x_true"])):
        e = np.hypot(a[:, 0], a[:, 1])
        out[f"{name}_rms"] = float(np.sqrt(np.mean(e * e))) * 1e6
        out[f"{name}_max"] = float(e.max()) * 1e6
        out[f"{name}_psi"] = float(np.sqrt(np.mean(a[:, 2] ** 2))) * 1e3
    rest = recs[(st == State.HOLDING) & (recs["state_cycles"] >= round(SETTLE_S / Ts))]
    tau = rest["tau_cmd"]
    out["rest_n"] = len(rest)
    out["rest_std"] = tau.std(axis=0) if len(rest) else np.full(4, np.nan)
    out["rest_peak"] = np.abs(tau - tau.mean(axis=0)).max(axis=0) if len(rest) else np.full(4, np.nan)
    return out


def variant(app: AppConfig, controller: str, **ctl: Any) -> AppConfig:
    ctl_cfg = dataclasses.replace(app.controller, controller=controller, **ctl)
    return dataclasses.replace(app, controller=ctl_cfg)


def raw_variant(app: AppConfig, controller: str) -> AppConfig:
    """The controller on differenced-count velocities and the plain estimate (no rest measure)."""
    return variant(app, controller, velocity_observer_hz=0.0, controller_observer_hz={})


def observer_variant(app: AppConfig, controller: str, bandwidth_hz: float, *, model: str = "dynamics",
                     disturbance_hz: float = 1.0, pose: bool = False,
                     predictive: dict[str, Any] | None = None) -> AppConfig:
    ctl = app.controller
    return variant(app, controller, velocity_observer_hz=0.0,
                   controller_observer_hz={controller: bandwidth_hz}, observer_model=model,
                   observer_disturbance_hz=disturbance_hz if model == "dynamics" else 0.0,
                   observer_pose={controller: pose},
                   predictive={**ctl.predictive, **(predictive or {})})


@contextlib.contextmanager
def p_velocity_lag(lag: float) -> Iterator[None]:
    """The P law's velocity age (a property of the law, not a setting) changed for one run."""
    old = ProportionalController.velocity_lag
    ProportionalController.velocity_lag = lag
    try:
        yield
    finally:
        ProportionalController.velocity_lag = old


def options(app: AppConfig) -> list[tuple[str, AppConfig, float | None]]:
    """(label, configuration, P velocity age or None) of the alternatives measured."""
    ov = observer_variant
    lowpass = variant(app, "p", velocity_observer_hz=0.0, controller_observer_hz={}, velocity_filter_hz=30.0)
    return [
        ("p: differenced counts", raw_variant(app, "p"), None),
        ("p: low-pass 30 Hz on the velocity", lowpass, None),
        ("p: earlier observer (Mx at home) 10 Hz", ov(app, "p", 10.0, model="home_mass"), 0.0),
        ("p: model observer 10 Hz, no disturbance, velocity at the sample",
         ov(app, "p", 10.0, disturbance_hz=0.0), 0.0),
        ("p: model observer 10 Hz, no disturbance", ov(app, "p", 10.0, disturbance_hz=0.0), None),
        ("p: model observer 10 Hz + disturbance 1 Hz", ov(app, "p", 10.0), None),
        ("p: model observer 10 Hz, triple pole (disturbance 10 Hz)",
         ov(app, "p", 10.0, disturbance_hz=10.0), None),
        ("p: model observer 10 Hz + disturbance, pose (default)", ov(app, "p", 10.0, pose=True), None),
        ("p: model observer 5 Hz + disturbance, pose", ov(app, "p", 5.0, pose=True), None),
        ("p: model observer 5 Hz + disturbance", ov(app, "p", 5.0), None),
        ("p: model observer 20 Hz + disturbance", ov(app, "p", 20.0), None),
        ("pd_ff: differenced counts", raw_variant(app, "pd_ff"), None),
        ("pd_ff: earlier observer (Mx at home) 10 Hz", ov(app, "pd_ff", 10.0, model="home_mass"), None),
        ("pd_ff: model observer 10 Hz + disturbance", ov(app, "pd_ff", 10.0), None),
        ("pd_ff: model observer 10 Hz + disturbance, pose", ov(app, "pd_ff", 10.0, pose=True), None),
        ("pd_ff: model observer 5 Hz, no disturbance, pose",
         ov(app, "pd_ff", 5.0, disturbance_hz=0.0, pose=True), None),
        ("pd_ff: model observer 5 Hz + disturbance, pose (default)", ov(app, "pd_ff", 5.0, pose=True), None),
        ("pd_ff: model observer 3 Hz + disturbance, pose", ov(app, "pd_ff", 3.0, pose=True), None),
        ("predictive: differenced counts", raw_variant(app, "predictive"), None),
        ("predictive: earlier observer (Mx at home) 20 Hz",
         ov(app, "predictive", 20.0, model="home_mass"), None),
        ("predictive: model observer 10 Hz, no disturbance",
         ov(app, "predictive", 10.0, disturbance_hz=0.0), None),
        ("predictive: model observer 10 Hz + disturbance", ov(app, "predictive", 10.0), None),
        ("predictive: model observer 10 Hz + disturbance, velocity_lag 0",
         ov(app, "predictive", 10.0, predictive={"velocity_lag": 0.0}), None),
        ("predictive: model observer 10 Hz + disturbance, pose",
         ov(app, "predictive", 10.0, pose=True), None),
        ("predictive: model observer 20 Hz + disturbance", ov(app, "predictive", 20.0), None),
        ("predictive: model observer 5 Hz + disturbance (default)", ov(app, "predictive", 5.0), None),
        ("predictive: model observer 5 Hz + disturbance, pose", ov(app, "predictive", 5.0, pose=True), None),
        ("predictive: model observer 3 Hz + disturbance", ov(app, "predictive", 3.0), None),
    ]


def _row(label: str, f: dict[str, Any]) -> str:
    std = " ".join(f"{v:.3f}" for v in f["rest_std"])
    peak = " ".join(f"{v:.3f}" for v in f["rest_peak"])
    flag = "  STOPPED" if f["stopped"] else ""
    return (f"| {label} | {std} | {peak} | {f['track_rms']:.1f} / {f['track_max']:.1f} | "
            f"{f['est_rms']:.1f} / {f['est_max']:.1f} | {f['obs_rms']:.1f} / {f['obs_max']:.1f} | "
            f"{f['track_psi']:.4f} |{flag}")


def main(argv: list[str]) -> int:
    hold = 3.0
    for a in argv:
        if a.startswith("--hold="):
            hold = float(a.split("=", 1)[1])
    app = load_config_dir(CONFIGS)
    Ts = app.controller.period_s
    print(f"lockstep, paper trajectory then {hold:g} s holding (first {SETTLE_S} s of a hold skipped)")
    print("| controller / configuration | rest std per drive (N m) | rest peak per drive (N m) | "
          "ref-true xy RMS / max (um) | est-true xy RMS / max (um) | observer-true xy RMS / max (um) | "
          "ref-true psi RMS (mrad) |")
    print("|---|---|---|---|---|---|---|")
    if "--options" in argv:
        for label, cfg, lag in options(app):
            with p_velocity_lag(lag if lag is not None else ProportionalController.velocity_lag):
                print(_row(label, figures(run(cfg, hold), Ts)), flush=True)
        return 0
    for controller in ("p", "pd_ff", "predictive"):
        for label, cfg in ((f"{controller}: differenced counts (before)", raw_variant(app, controller)),
                           (f"{controller}: configs/controller.toml (after)", variant(app, controller))):
            print(_row(label, figures(run(cfg, hold), Ts)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
