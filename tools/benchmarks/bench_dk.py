"""Direct-kinematics benchmark: cost per call and accuracy of every estimator on one trajectory.

    tools/bench dk            # or: python tools/benchmarks/bench_dk.py [--samples N] [--ts S]

The motion is the spiral + arc illustration of robot.md section 3 (quintic time law, spiral
T = 4 s then arc 2 s), sampled at Ts with rounded encoder counts (default encoders) and
velocities from differenced counts, as the drives deliver them. Times are microseconds per call
in this CPython process (median and 99th percentile over all samples); they measure, they do
not judge.
"""

from __future__ import annotations

import argparse
import gc
import math
import pathlib
import sys
import time
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from rtcontrol.core import direct_kinematics as dk  # noqa: E402
from rtcontrol.core.geometry import RobotParams  # noqa: E402
from rtcontrol.core.kinematics import Kinematics  # noqa: E402
from rtcontrol.core.smallmath import pinv_apply  # noqa: E402


def quintic(tp: float) -> float:
    tp = min(max(tp, 0.0), 1.0)
    return 10 * tp ** 3 - 15 * tp ** 4 + 6 * tp ** 5


def paper_motion(t: float) -> tuple[float, float, float]:
    """robot.md 3: spiral (T = 4 s) then arc (2 s), both with the quintic time law."""
    if t <= 4.0:
        s = quintic(t / 4.0)
        rad, th = 0.08 * s, 4 * math.pi * s
        return rad * math.cos(th), rad * math.sin(th), 0.1 * math.sin(math.pi * s)
    s = quintic((t - 4.0) / 2.0)
    th = 4 * math.pi + math.pi * s
    return 0.08 * math.cos(th), 0.08 * math.sin(th), 0.0


def percentiles(ns: list[int]) -> tuple[float, float]:
    v = sorted(ns)
    return v[len(v) // 2] / 1e3, v[min(len(v) - 1, int(0.99 * len(v)))] / 1e3


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_dk", description=__doc__.splitlines()[0])
    ap.add_argument("--ts", type=float, default=0.002, help="sample time, s (default 0.002)")
    ap.add_argument("--samples", type=int, default=3000, help="samples of the 6 s motion (default 3000)")
    ap.add_argument("--gain", type=float, default=100.0, help="k of K = k I for the feedback forms, 1/s")
    ap.add_argument("--config", default=str(ROOT / "configs" / "robot.toml"))
    args = ap.parse_args(argv)

    params = RobotParams.from_dict(tomllib.loads(pathlib.Path(args.config).read_text()), args.config)
    kin = Kinematics(params)
    rpc = params.drive.rad_per_count
    Ts = args.ts
    n = min(args.samples, int(6.0 / Ts))
    X = [paper_motion(k * Ts) for k in range(n)]
    q_true: list[list[float]] = []
    ref = None
    for x in X:
        ref = kin.ik(*x, q_ref=ref)
        q_true.append(ref)
    qm = [[round(v / rpc) * rpc for v in q] for q in q_true]
    qd = [[0.0] * 4] + [[(qm[k][i] - qm[k - 1][i]) / Ts for i in range(4)] for k in range(1, n)]

    rows: list[tuple[str, float, float, str]] = []
    accuracy: list[tuple[str, float, float, float, float]] = []

    def err_stats(name: str, xs: list[list[float]] | list[tuple[float, float, float]]) -> None:
        skip = min(n // 10, int(0.1 / Ts))   # start-up transient
        e = [math.hypot(xs[k][0] - X[k][0], xs[k][1] - X[k][1]) for k in range(skip, n)]
        ep = [abs(xs[k][2] - X[k][2]) for k in range(skip, n)]
        accuracy.append((name, 1e6 * math.sqrt(sum(v * v for v in e) / len(e)), 1e6 * max(e),
                         1e6 * math.sqrt(sum(v * v for v in ep) / len(ep)), 1e6 * max(ep)))

    gc.collect()
    gc.disable()
    try:
        # IK + J1
        ns = []
        for k in range(n):
            x = X[k]
            t0 = time.perf_counter_ns()
            kin.ik_jacobian(x[0], x[1], x[2], qm[k])
            ns.append(time.perf_counter_ns() - t0)
        med, p99 = percentiles(ns)
        rows.append(("IK + J1 (ik_jacobian)", med, p99, ""))

        feedback_median = {}
        for method in ("feedback_consistent", "feedback_literal", "feedback_gn", "eq27"):
            est = dk.make_estimator(method, kin, args.gain, Ts, X[0])
            ns, xs = [], []
            for k in range(n):
                q, v = qm[k], qd[k]
                t0 = time.perf_counter_ns()
                xk = est.step(q, v)
                ns.append(time.perf_counter_ns() - t0)
                xs.append(xk)
            med, p99 = percentiles(ns)
            feedback_median[method] = med
            gain = "" if method == "eq27" else f"k = {args.gain:g} 1/s"
            rows.append((f"feedback step: {method}", med, p99, gain))
            err_stats(f"{method} ({gain or 'open loop'})", xs)
        # accuracy at the paper's K = diag(10) as well (not timed)
        if args.gain != 10.0:
            for method in ("feedback_consistent", "feedback_literal"):
                est = dk.make_estimator(method, kin, 10.0, Ts, X[0])
                err_stats(f"{method} (k = 10 1/s, paper)", [est.step(qm[k], qd[k]) for k in range(n)])
        # eq. 26 needs x_d: give it the true pose of the sample
        est26 = dk.OpenLoopDesired(kin, Ts, X[0])
        xs = [est26.step(qm[k], qd[k], X[k]) for k in range(n)]
        err_stats("eq26 (J1 at x_d)", xs)

        # one converged Newton solve per sample, warm-started from the previous solution
        for label, predict in (("from previous solution", False), ("from prediction x + J1^+ qd Ts", True)):
            ns, its, xs = [], [], []
            x_prev = list(X[0])
            J, M = None, None
            failures = 0
            for k in range(n):
                q = qm[k]
                t0 = time.perf_counter_ns()
                start = x_prev
                if predict and J is not None and M is not None:
                    p = pinv_apply(J, M, qd[k])
                    start = [x_prev[0] + p[0] * Ts, x_prev[1] + p[1] * Ts, x_prev[2] + p[2] * Ts]
                res = dk.newton(kin, q, start, tol=1e-9)
                ns.append(time.perf_counter_ns() - t0)
                if not res.converged:
                    failures += 1
                    continue
                its.append(res.iterations)
                x_prev = list(res.x)
                xs.append(res.x)
                if predict:   # J1 for the next prediction (not timed: the estimator keeps it)
                    _, J = kin.ik_jacobian(*res.x)
                    M = dk.normal_inverse(J, 0.0)
            med, p99 = percentiles(ns)
            its_sorted = sorted(its)
            note = (f"|dX| <= 1e-9; iterations median {its_sorted[len(its) // 2]}, max {its_sorted[-1]}"
                    + (f", {failures} not converged" if failures else ""))
            rows.append((f"Newton {label}", med, p99, note))
            if predict:
                newton_median = med
        est_n = dk.NewtonEstimator(kin, Ts, X[0])
        ns, xs = [], []
        for k in range(n):
            t0 = time.perf_counter_ns()
            xs.append(est_n.step(qm[k], qd[k]))
            ns.append(time.perf_counter_ns() - t0)
        med, p99 = percentiles(ns)
        rows.append(("NewtonEstimator step (Newton + J1 + residual)", med, p99, ""))
        err_stats("newton (|dX| <= 1e-9)", xs)
    finally:
        gc.enable()

    print(f"robot {args.config}; motion robot.md 3 spiral + arc, {n} samples at Ts = {Ts * 1e3:g} ms; "
          f"rounded counts ({params.drive.counts_per_rev:g}/rev), rates from differenced counts; "
          f"Python {sys.version.split()[0]}")
    print()
    print(f"| {'call':<50} | {'median us':>9} | {'p99 us':>8} | notes")
    print(f"|{'-' * 52}|{'-' * 11}|{'-' * 10}|------")
    for name, med, p99, note in rows:
        print(f"| {name:<50} | {med:9.1f} | {p99:8.1f} | {note}")
    fb = feedback_median["feedback_consistent"]
    print()
    verdict = "confirms the paper: feedback is faster" if newton_median > fb else "feedback NOT faster here"
    print(f"Newton (warm, predicted start) / feedback_consistent step, medians: {newton_median / fb:.2f}x "
          f"({verdict})")
    print()
    print(f"| {'estimator':<44} | {'pos RMS um':>10} | {'pos max um':>10} | {'psi RMS urad':>12} "
          f"| {'psi max urad':>12}")
    print(f"|{'-' * 46}|{'-' * 12}|{'-' * 12}|{'-' * 14}|{'-' * 13}")
    for name, rms, mx, prms, pmx in accuracy:
        print(f"| {name:<44} | {rms:10.1f} | {mx:10.1f} | {prms:12.1f} | {pmx:12.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
