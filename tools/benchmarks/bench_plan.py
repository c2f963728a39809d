"""Trajectory planning cost: plan (TOML dict -> sampled trajectory), check, and sample(t) per call.

    tools/bench plan            # or: .venv/bin/python tools/benchmarks/bench_plan.py [--quick]
"""

from __future__ import annotations

import statistics
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def _median_time(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv: list[str]) -> int:
    from rtcontrol.core.dynamics import Dynamics
    from rtcontrol.core.trajectory import trajectory_from_dict
    from rtcontrol.core.trajectory_check import analyze_trajectory
    from rtcontrol.robot import Robot

    quick = "--quick" in argv
    repeat = 3 if quick else 7
    robot = Robot.from_toml(ROOT / "configs" / "robot.toml")
    kin = robot.kinematics
    dyn = Dynamics(robot.params, kin)
    files = sorted((ROOT / "configs" / "trajectories").glob("*.toml"))

    print(f"{'trajectory':20s} {'Ts [s]':>7} {'samples':>8} {'plan [ms]':>10} {'check [ms]':>11} "
          f"{'check+dyn [ms]':>15} {'sample(t) [us]':>15}")
    for f in files:
        with open(f, "rb") as fh:
            data = tomllib.load(fh)
        for Ts in (0.002, 0.02):
            t_plan = _median_time(lambda d=data, ts=Ts, src=str(f): trajectory_from_dict(d, src, ts), repeat)
            traj = trajectory_from_dict(data, str(f), Ts)
            t_check = _median_time(lambda tr=traj: analyze_trajectory(tr, kin), 1 if quick else 3)
            t_dyn = _median_time(lambda tr=traj: analyze_trajectory(tr, kin, dyn), 1 if quick else 3)
            # off-grid times, as the tick sees them under time scaling
            ts = [(k + 0.37) * traj.duration / 500 for k in range(500)]
            t0 = time.perf_counter()
            for t in ts:
                traj.sample_lists(t)
            t_sample = (time.perf_counter() - t0) / len(ts)
            print(f"{f.stem:20s} {Ts:7g} {traj.n_samples:8d} {t_plan * 1e3:10.2f} {t_check * 1e3:11.1f} "
                  f"{t_dyn * 1e3:15.1f} {t_sample * 1e6:15.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
