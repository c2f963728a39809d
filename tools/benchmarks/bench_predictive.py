"""Predictive control vs PD + feedforward in closed loop, in-process (no CAN).

The plant is the emulator's mechanism (RK4 in X, 2 sub-steps per period), its encoders are
rounded to counts, the pose comes from the feedback estimator the tick uses (eq. 35 with
consistent indices, k = 10 1/s) and the velocity from differenced counts through it. The torque
computed at cycle k is applied over [t_{k+1}, t_{k+2}] (one-cycle delay, as the drives latch
RPDOs at the next SYNC). Both controllers use the same nominal model (friction included) and
compensate the same delay: PD + feedforward predicts the state one period ahead and tracks the
reference one period ahead (control.py); the predictive controller predicts over its horizon.

    tools/bench predictive            # paper trajectory and the line/arc trajectory, both cases
    tools/bench predictive --quick    # paper trajectory, no calibration error
"""

from __future__ import annotations

import math
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from rtcontrol.core.control import ComputedTorqueController, PDGains  # noqa: E402
from rtcontrol.core.direct_kinematics import make_estimator  # noqa: E402
from rtcontrol.core.distribution import distribute  # noqa: E402
from rtcontrol.core.dynamics import Dynamics  # noqa: E402
from rtcontrol.core.geometry import RobotParams  # noqa: E402
from rtcontrol.core.kinematics import Kinematics  # noqa: E402
from rtcontrol.core.predictive import PredictiveController  # noqa: E402
from rtcontrol.core.smallmath import null_jt  # noqa: E402
from rtcontrol.core.trajectory import Trajectory, trajectory_from_dict  # noqa: E402
from rtcontrol.drivers.emulator.mechanism import Mechanism  # noqa: E402

TS = 0.002


def load_params() -> RobotParams:
    with open(ROOT / "configs" / "robot.toml", "rb") as f:
        return RobotParams.from_dict(tomllib.load(f), "configs/robot.toml")


def load_trajectory(name: str, Ts: float = TS) -> Trajectory:
    path = ROOT / "configs" / "trajectories" / f"{name}.toml"
    with open(path, "rb") as f:
        return trajectory_from_dict(tomllib.load(f), str(path), Ts)


def calibration_error(p: RobotParams) -> RobotParams:
    """0.2 mm and 0.3 mm arm-length errors and a 0.2 mm drive-axis offset (the true machine)."""
    l1 = tuple(v + d for v, d in zip(p.l1, (2e-4, -1e-4, 0.0, 3e-4), strict=True))
    l2 = tuple(v + d for v, d in zip(p.l2, (0.0, 2e-4, -3e-4, 1e-4), strict=True))
    axes = list(p.drive_axes)
    axes[2] = (axes[2][0] + 2e-4, axes[2][1] - 1e-4)
    return p.with_deviation(l1=l1, l2=l2, drive_axes=tuple(axes))


class Result:
    """One closed-loop run: err (n, 3) true pose - desired per cycle, tau (n, 4) commanded,
    compute_s controller wall time per cycle, cpu_s its thread CPU time (what the machine's
    other load does not inflate), est_err (n, 3) estimate - true."""

    def __init__(self, name: str, err: np.ndarray, tau: np.ndarray, compute_s: np.ndarray,
                 est_err: np.ndarray, cpu_s: np.ndarray) -> None:
        self.cpu_s = cpu_s
        self.name = name
        self.err = err
        self.tau = tau
        self.compute_s = compute_s
        self.est_err = est_err
        self.preload = np.zeros(len(tau))    # n^T tau at the true pose
        self.X_end = np.zeros(3)

    def rms(self) -> tuple[float, float]:
        e = self.err
        return float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))), float(np.sqrt(np.mean(e[:, 2] ** 2)))

    def max(self) -> tuple[float, float]:
        e = self.err
        return float(np.max(np.hypot(e[:, 0], e[:, 1]))), float(np.max(np.abs(e[:, 2])))


class PDFF:
    """The tick's PD + feedforward path: ComputedTorqueController + min-norm distribution."""

    def __init__(self, params: RobotParams, dyn: Dynamics, wn_hz: float = 10.0, zeta: float = 1.0) -> None:
        self.dyn = dyn
        self.limit = params.drive.torque_limit
        self.ctl = ComputedTorqueController(PDGains(wn_hz, zeta, True, True), self._inverse_dynamics, TS)
        self.horizon = 2

    def _inverse_dynamics(self, x: Any, xd: Any, xdd: Any, xd_friction: Any) -> list[float]:
        F, self._J = self.dyn.inverse_friction_at(x, xd, xdd, xd_friction)
        return F

    def update(self, x: list[float], xd: list[float], tau_prev: Any, RX: np.ndarray, RV: np.ndarray,
               RA: np.ndarray, preload: float) -> list[float]:
        # reference one period ahead (the delay compensation of the tick: ref_lead = Ts)
        F = self.ctl.update(x, xd, RX[0].tolist(), RV[0].tolist(), RA[0].tolist())
        return distribute(self._J, F, preload, self.limit).tau


def simulate(controller: Any, params: RobotParams, traj: Trajectory, true_params: RobotParams | None = None,
             hold_s: float = 0.1, ideal_estimate: bool = False, n_cycles: int | None = None,
             preload: float = 0.0, start_offset: Any = (0.0, 0.0, 0.0),
             estimator_gain: float = 10.0) -> Result:
    """Run `controller` on `traj` (then hold for hold_s) and return the per-cycle record.

    The mechanism is built from `true_params` (calibration error when it differs from `params`,
    which the estimator and the controller use) and starts at the trajectory's start plus
    `start_offset`; the estimator starts at the trajectory's start.
    """
    kin = Kinematics(params)
    true_params = true_params or params
    X0 = traj.X[0]
    mech = Mechanism(true_params, np.asarray(X0) + np.asarray(start_offset, dtype=float))
    cpr = params.drive.counts_per_rev
    rad = params.drive.rad_per_count
    est = make_estimator("feedback_consistent", kin, estimator_gain, TS, list(X0))
    N = controller.horizon
    if n_cycles is None:
        n_cycles = traj.n_samples + int(round(hold_s / TS))
    tau_prev = [0.0] * 4
    q_prev = None
    errs, taus, times, cpu, est_errs, preloads = [], [], [], [], [], []
    for k in range(n_cycles):
        q_true = mech.q
        q_meas = [round(float(v) * cpr / (2 * math.pi)) * rad for v in q_true]
        qdot = [0.0] * 4 if q_prev is None else [(q_meas[i] - q_prev[i]) / TS for i in range(4)]
        q_prev = q_meas
        if k == 0:
            x, xd = list(X0), [0.0, 0.0, 0.0]
            est.reset(list(X0))
        else:
            x = est.step(q_meas, qdot)
            xd = list(est.xd)
        if ideal_estimate:
            x, xd = mech.X.tolist(), mech.Xd.tolist()
        Xk = traj.window(k, 1)[0][0]
        errs.append(mech.X - Xk)
        est_errs.append(np.array(x) - mech.X)
        RX, RV, RA = traj.window(k + 1, N)
        t0 = time.perf_counter()
        c0 = time.thread_time()
        tau = controller.update(x, xd, tau_prev, RX, RV, RA, preload)
        cpu.append(time.thread_time() - c0)
        times.append(time.perf_counter() - t0)
        tau = [float(v) for v in tau]
        taus.append(tau)
        preloads.append(float(np.dot(null_jt(kin.jacobian(*mech.X)), tau)))
        mech.step(tau_prev, TS)         # the torque sent last cycle acts now
        tau_prev = tau
    res = Result(getattr(controller, "name", "pd_ff"), np.array(errs), np.array(taus),
                 np.array(times), np.array(est_errs), np.array(cpu))
    res.preload = np.array(preloads)
    res.X_end = mech.X
    return res


def _row(label: str, r: Result) -> str:
    rx, rp = r.rms()
    mx, mp = r.max()
    t = r.compute_s * 1e6
    c = r.cpu_s * 1e6
    return (f"| {label:<34} | {rx * 1e6:8.1f} | {mx * 1e6:8.1f} | {rp * 1e3:7.3f} | {mp * 1e3:7.3f} "
            f"| {np.abs(r.tau).max():5.2f} | {np.median(t):6.0f} | {np.percentile(t, 99):6.0f} "
            f"| {np.median(c):6.0f} | {np.percentile(c, 99):6.0f} |")


def main(argv: list[str]) -> int:
    quick = "--quick" in argv
    params = load_params()
    kin = Kinematics(params)
    dyn = Dynamics(params, kin)
    header = ("| case / controller                  | RMS xy um | max xy um | RMS psi mrad | max psi mrad "
              "| peak tau N m | wall median us | wall p99 us | CPU median us | CPU p99 us |\n"
              "|---|---|---|---|---|---|---|---|---|---|")
    paper = load_trajectory("paper_spiral_arc")
    # PD + feedforward tuned on the paper trajectory: the best natural frequency is the baseline
    best_hz, best_rms = 10.0, math.inf
    if not quick:
        print("PD + feedforward tuning (paper trajectory, zeta = 1):")
        print(header)
        for hz in (5.0, 10.0, 15.0, 20.0, 30.0):
            r = simulate(PDFF(params, dyn, hz), params, paper)
            print(_row(f"pd_ff wn = 2 pi {hz:g} Hz", r), flush=True)
            if r.rms()[0] < best_rms:
                best_hz, best_rms = hz, r.rms()[0]
        print()
    cases = [("paper_spiral_arc", False)]
    if not quick:
        cases += [("paper_spiral_arc", True), ("line_arc", False), ("line_arc", True)]
    print(f"Closed loop (PD + feedforward at wn = 2 pi {best_hz:g} Hz):")
    print(header)
    for name, calib in cases:
        traj = paper if name == "paper_spiral_arc" else load_trajectory(name)
        true_p = calibration_error(params) if calib else params
        tag = f"{name}{' +calib' if calib else ''}"
        r = simulate(PDFF(params, dyn, best_hz), params, traj, true_p)
        print(_row(f"{tag} pd_ff", r), flush=True)
        r = simulate(PredictiveController(params, dyn, kin, TS, {}), params, traj, true_p)
        print(_row(f"{tag} predictive", r), flush=True)
        e = r.est_err
        exy = np.hypot(e[:, 0], e[:, 1])
        print(f"| {tag} estimator (est - true)   | {np.sqrt(np.mean(exy ** 2)) * 1e6:8.1f} "
              f"| {exy.max() * 1e6:8.1f} | {np.sqrt(np.mean(e[:, 2] ** 2)) * 1e3:7.3f} "
              f"| {np.max(np.abs(e[:, 2])) * 1e3:7.3f} | | | | | |", flush=True)
    if not quick:
        print()
        print("Predictive with an ideal estimate (true state) and with estimator gain k = 100 1/s:")
        print(header)
        r = simulate(PredictiveController(params, dyn, kin, TS, {"velocity_lag": 0.0}), params, paper,
                     ideal_estimate=True)
        print(_row("paper ideal estimate", r), flush=True)
        r = simulate(PredictiveController(params, dyn, kin, TS, {}), params, paper, estimator_gain=100.0)
        print(_row("paper estimator k = 100", r), flush=True)
        r = simulate(PDFF(params, dyn, best_hz), params, paper, estimator_gain=100.0)
        print(_row("paper estimator k = 100, pd_ff", r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
