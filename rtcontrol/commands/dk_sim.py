"""`rtcontrol dk-sim`: the paper's direct-kinematics experiment (section 5, Figure 8), offline.

The planned trajectory is taken as the true motion (no controller, as in the paper's simulation),
turned into drive angles by inverse kinematics, optionally disturbed by Gaussian count noise and
rounded to whole encoder counts, and fed to each direct-kinematics method. The errors
x_d - x_estimate are summarised per method, sampling period and encoder model.

Drive velocities q1M_dot are the differenced (measured) angles by default, as a CST controller
without a velocity PDO gets them; `--velocity exact` uses J1(x_d) xd_d instead (noise-free and
unquantised, the idealised simulation).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtcontrol.commands.common import add_config_argument, config_dir, output_dir, require_plotting
from rtcontrol.configdir import DEFAULT_TRAJECTORY, default_file
from rtcontrol.exitcodes import CommandError, ExitCode, report

HELP = "run the paper's direct-kinematics experiment (Newton, eqs. 26, 27, 35) on a planned trajectory"

PAPER_METHODS = ("newton", "eq26", "eq27", "feedback_literal", "feedback_consistent", "feedback_gn")

EXIT_OK = ExitCode.OK
EXIT_REFUSED = ExitCode.REFUSED
EXIT_CONFIG = ExitCode.CONFIG


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_argument(p)
    p.add_argument("--trajectory", type=Path, metavar="FILE",
                   help=f"trajectory TOML (default: {DEFAULT_TRAJECTORY} of the configuration)")
    p.add_argument("--robot", type=Path, metavar="FILE",
                   help="robot model (default: robot.toml of the configuration)")
    p.add_argument("--Ts", type=float, nargs="+", default=[0.02, 0.002],
                   help="sampling periods in s (default: 0.02 0.002, the paper's simulation and real time)")
    p.add_argument("--gain", type=float, default=10.0,
                   help="feedback gain k of K = diag(k), 1/s (default: 10, the paper's)")
    p.add_argument("--methods", nargs="+", default=list(PAPER_METHODS), choices=PAPER_METHODS,
                   metavar="METHOD", help=f"methods (default: all: {' '.join(PAPER_METHODS)})")
    p.add_argument("--quantisation", choices=("both", "on", "off"), default="both",
                   help="round to whole encoder counts (resolution from robot.toml); default: both")
    p.add_argument("--noise", type=float, default=0.0, metavar="COUNTS",
                   help="standard deviation of Gaussian noise added to the angles before rounding, in counts")
    p.add_argument("--seed", type=int, default=1, help="noise seed (default: 1)")
    p.add_argument("--velocity", choices=("diff", "exact"), default="diff",
                   help="q1M_dot from differenced angles (default) or the exact J1 xd")
    p.add_argument("--hold", type=float, default=0.0, metavar="S",
                   help="append S seconds at rest at the end pose (shows the behaviour at standstill)")
    p.add_argument("--plot", metavar="DIR", help="write error plots like the paper's Figure 8")


@dataclass
class MethodResult:
    method: str
    errors: Any                      # (n, 3) x_d - x
    step_time: float                 # s per step (mean wall time; informative only)
    iterations: float                # mean corrections per step
    failed_at: float | None = None   # time of a DKFault, None when it ran through
    failure: str = ""

    @property
    def pos_err(self) -> Any:
        import numpy as np

        return np.hypot(self.errors[:, 0], self.errors[:, 1])

    def stats(self) -> dict[str, float]:
        import numpy as np

        e = self.errors
        ok = np.all(np.isfinite(e), axis=1)
        pe = np.hypot(e[ok, 0], e[ok, 1])
        pa = np.abs(e[ok, 2])
        return {"pos_max": float(np.max(pe)), "pos_rms": float(np.sqrt(np.mean(pe * pe))),
                "psi_max": float(np.max(pa)), "psi_rms": float(np.sqrt(np.mean(pa * pa)))}


@dataclass
class Case:
    Ts: float
    quantised: bool
    noise: float
    t: Any
    results: list[MethodResult] = field(default_factory=list)

    @property
    def label(self) -> str:
        enc = "counts" if self.quantised else "exact"
        if self.noise > 0.0:
            enc += f"+noise{self.noise:g}"
        return enc


def encoder_angles(traj: Any, kin: Any, quantised: bool, noise_counts: float, rng: Any,
                   hold_samples: int = 0) -> tuple[Any, Any, Any]:
    """(X_true (n, 3), Xd_true (n, 3), q1M (n, 4)) along the trajectory plus an optional rest tail."""
    import numpy as np

    X = traj.X
    Xd = traj.Xd
    if hold_samples:
        X = np.vstack([X, np.tile(X[-1], (hold_samples, 1))])
        Xd = np.vstack([Xd, np.zeros((hold_samples, 3))])
    q = np.empty((len(X), 4))
    q_ref = None
    for k, Xk in enumerate(X):
        q_ref = kin.ik(float(Xk[0]), float(Xk[1]), float(Xk[2]), q_ref)
        q[k] = q_ref
    res = kin.params.drive.rad_per_count
    counts = q / res
    if noise_counts > 0.0:
        counts = counts + rng.normal(0.0, noise_counts, counts.shape)
    if quantised:
        counts = np.round(counts)
    return X, Xd, counts * res


def run_method(method: str, kin: Any, gain: float, Ts: float, X: Any, Xd: Any, q1M: Any,
               velocity: str) -> MethodResult:
    import time

    import numpy as np

    from rtcontrol.core.direct_kinematics import DKFault, make_estimator

    n = len(X)
    est = np.full((n, 3), np.nan)
    est[0] = X[0]
    estimator = make_estimator(method, kin, gain, Ts, X[0].tolist())
    if velocity == "diff":
        qd = np.vstack([np.zeros((1, 4)), np.diff(q1M, axis=0) / Ts])
    else:
        qd = np.array([np.array(kin.jacobian(*X[k])) @ Xd[k] for k in range(n)])
    q_list = q1M.tolist()
    qd_list = qd.tolist()
    X_list = X.tolist()
    failed_at, failure = None, ""
    iters = 0
    t0 = time.perf_counter()
    k = 1
    try:
        if method == "eq26":
            for k in range(1, n):
                est[k] = estimator.step(q_list[k], qd_list[k], X_list[k])  # type: ignore[call-arg]
                iters += estimator.iterations
        else:
            for k in range(1, n):
                est[k] = estimator.step(q_list[k], qd_list[k])
                iters += estimator.iterations
    except DKFault as exc:
        failed_at, failure = k * Ts, str(exc)
    elapsed = time.perf_counter() - t0
    steps = max(1, (k if failed_at is not None else n - 1))
    return MethodResult(method, X - est, elapsed / steps, iters / steps, failed_at, failure)


def simulate(traj_for_Ts: Any, kin: Any, Ts_list: list[float], methods: list[str], gain: float,
             quantisation: list[bool], noise: float, seed: int, velocity: str, hold: float) -> list[Case]:
    """Every (Ts, quantisation) case with every method. traj_for_Ts(Ts) plans the trajectory."""
    import numpy as np

    cases = []
    for Ts in Ts_list:
        traj = traj_for_Ts(Ts)
        hold_samples = int(round(hold / Ts))
        for quant in quantisation:
            rng = np.random.default_rng(seed)
            X, Xd, q1M = encoder_angles(traj, kin, quant, noise, rng, hold_samples)
            case = Case(Ts, quant, noise, np.arange(len(X)) * Ts)
            for m in methods:
                case.results.append(run_method(m, kin, gain, Ts, X, Xd, q1M, velocity))
            cases.append(case)
    return cases


def format_table(cases: list[Case]) -> str:
    head = (f"{'Ts [s]':>7}  {'encoder':14s} {'method':20s} {'pos max [um]':>12} {'pos RMS [um]':>12} "
            f"{'psi max [urad]':>14} {'psi RMS [urad]':>14} {'iter':>5} {'us/step':>8}")
    lines = [head, "-" * len(head)]
    for c in cases:
        for r in c.results:
            s = r.stats()
            note = f"  DK fault at t = {r.failed_at:.3f} s: {r.failure}" if r.failed_at is not None else ""
            lines.append(f"{c.Ts:7g}  {c.label:14s} {r.method:20s} {s['pos_max'] * 1e6:12.2f} "
                         f"{s['pos_rms'] * 1e6:12.2f} {s['psi_max'] * 1e6:14.2f} {s['psi_rms'] * 1e6:14.2f} "
                         f"{r.iterations:5.2f} {r.step_time * 1e6:8.1f}{note}")
        lines.append("")
    return "\n".join(lines).rstrip()


def run(args: argparse.Namespace) -> int:
    from rtcontrol.core.trajectory_check import check_trajectory, format_violations
    from rtcontrol.robot import Robot
    from rtcontrol.trajectory_file import load_trajectory

    for Ts in args.Ts:
        if not (math.isfinite(Ts) and Ts > 0.0):
            raise CommandError(ExitCode.USAGE, f"--Ts must be positive, got {Ts}")
    for Ts in args.Ts:
        if not 0.0 < args.gain * Ts < 2.0:
            raise CommandError(ExitCode.USAGE, f"gain {args.gain} 1/s at Ts = {Ts} s gives k Ts = "
                               f"{args.gain * Ts:g}; the feedback estimators need 0 < k Ts < 2")
    if args.noise < 0.0 or not math.isfinite(args.noise):
        raise CommandError(ExitCode.USAGE, f"--noise must be >= 0 counts, got {args.noise}")
    if args.plot:
        require_plotting()
        output_dir(args.plot, "--plot")
    cfg = config_dir(args)
    robot = Robot.from_toml(default_file(args.robot, "robot.toml", cfg))
    trajectory = default_file(args.trajectory, DEFAULT_TRAJECTORY, cfg)
    trajs = {Ts: load_trajectory(trajectory, Ts) for Ts in args.Ts}
    kin = robot.kinematics
    for Ts, traj in trajs.items():
        violations = check_trajectory(traj, kin)
        if violations:
            report("dk-sim", format_violations(violations, f"{trajectory} at Ts = {Ts}"))
            return EXIT_REFUSED
    quant = {"both": [False, True], "on": [True], "off": [False]}[args.quantisation]
    cases = simulate(trajs.__getitem__, kin, list(args.Ts), list(args.methods), args.gain, quant,
                     args.noise, args.seed, args.velocity, args.hold)
    drive = robot.params.drive
    any_traj = next(iter(trajs.values()))
    durations = ", ".join(f"{t.duration:.3f} s at Ts = {Ts:g}" for Ts, t in trajs.items())
    print(f"dk-sim: trajectory {any_traj.name or str(trajectory)!r}, duration {durations}"
          + (f", then {args.hold:g} s at rest" if args.hold else ""))
    print(f"  K = diag({args.gain:g}) 1/s; q1M_dot = "
          + ("differenced angles" if args.velocity == "diff" else "exact J1 xd")
          + f"; encoder {drive.counts_per_rev:.0f} counts/rev ({drive.rad_per_count:.3e} rad)"
          + (f"; noise {args.noise:g} counts RMS (seed {args.seed})" if args.noise else ""))
    print("  errors x_d - x: position |(e_x, e_y)|, angle |e_psi|; 'exact' = unquantised angles\n")
    print(format_table(cases))
    if args.plot:
        from rtcontrol import plotting

        out = Path(args.plot)
        files = []
        for c in cases:
            errs = {r.method: r.errors for r in c.results}
            name = f"dk_errors_Ts{c.Ts:g}_{c.label}.png"
            files.append(plotting.plot_dk_errors(
                c.t, errs, out / name,
                title=f"direct kinematics errors x_d - x, Ts = {c.Ts:g} s, {c.label} angles, "
                      f"K = diag({args.gain:g})"))
        print("\nplots: " + ", ".join(str(f) for f in files))
    return EXIT_OK
