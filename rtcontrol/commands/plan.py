"""`rtcontrol plan FILE`: plan a trajectory, check it against the robot, summarise, plot, export."""

from __future__ import annotations

import argparse
from typing import Any

from rtcontrol.commands.common import (
    add_config_argument,
    config_dir,
    output_dir,
    output_file,
    require_plotting,
)
from rtcontrol.configdir import DEFAULT_TRAJECTORY, default_file
from rtcontrol.exitcodes import ExitCode, report

HELP = "plan a trajectory file, check it against the robot model and print a summary"

EXIT_OK = ExitCode.OK
EXIT_REFUSED = ExitCode.REFUSED
EXIT_CONFIG = ExitCode.CONFIG

CSV_HEADER = "t,x,y,psi,xd,yd,psid,xdd,ydd,psidd,segment"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", nargs="?", help="trajectory TOML (format: docs/trajectory.md; default: "
                   f"{DEFAULT_TRAJECTORY} of the configuration)")
    add_config_argument(p)
    p.add_argument("--robot", metavar="FILE", help="robot model (default: robot.toml of the configuration)")
    p.add_argument("--Ts", type=float, default=0.002, help="sampling period in s (default: %(default)s)")
    p.add_argument("--plot", metavar="DIR", help="write PNG plots (path with the robot, time series, speed)")
    p.add_argument("--csv", metavar="FILE", help="write the samples [t, X, Xd, Xdd, segment] as CSV")
    p.add_argument("--robots", type=int, default=5, help="robot drawings in the path plot (default: 5)")
    p.add_argument("--no-dynamics", action="store_true", help="skip the torque feasibility check")


def run(args: argparse.Namespace) -> int:
    import time

    from rtcontrol.robot import Robot
    from rtcontrol.trajectory_file import load_trajectory

    if args.plot:
        require_plotting()
        output_dir(args.plot, "--plot")
    if args.csv:
        output_file(args.csv, "--csv")
    cfg = config_dir(args)
    robot_file = default_file(args.robot, "robot.toml", cfg)
    robot = Robot.from_toml(robot_file)
    args.file = str(default_file(args.file, DEFAULT_TRAJECTORY, cfg))
    t0 = time.perf_counter()
    traj = load_trajectory(args.file, args.Ts)
    t_plan = time.perf_counter() - t0

    from rtcontrol.core.trajectory_check import analyze_trajectory, format_violations

    kin = robot.kinematics
    dyn = None if args.no_dynamics else _dynamics(robot.params, kin)
    t0 = time.perf_counter()
    verdict = analyze_trajectory(traj, kin, dyn)
    t_check = time.perf_counter() - t0
    print(summary(traj, verdict, t_plan, t_check, args.file, str(robot_file)))
    if args.csv:
        write_csv(traj, args.csv)
        print(f"\nsamples written to {args.csv}")
    if args.plot:
        from pathlib import Path

        from rtcontrol import plotting

        out = Path(args.plot)
        stem = Path(args.file).stem
        name = traj.name or stem
        files = [
            plotting.plot_path(traj, kin, out / f"{stem}_path.png", robots=args.robots, title=name),
            plotting.plot_time_series(traj, out / f"{stem}_time.png",
                                      title=f"{name}: x, y, psi and derivatives"),
            plotting.plot_speed(traj, out / f"{stem}_speed.png", title=f"{name}: speed"),
        ]
        print("\nplots: " + ", ".join(str(f) for f in files))
    if not verdict.ok:
        report("plan", format_violations(verdict.violations, traj.name or args.file))
        return EXIT_REFUSED
    return EXIT_OK


def _dynamics(params: Any, kin: Any) -> Any:
    try:
        from rtcontrol.core.dynamics import Dynamics
    except ImportError:
        return None
    return Dynamics(params, kin)


def write_csv(traj: Any, path: str) -> None:
    import numpy as np

    data = np.column_stack([traj.pairs(), traj.segment_index + 1])
    fmt = ["%.6f"] + ["%.9g"] * 9 + ["%d"]
    np.savetxt(path, data, delimiter=",", header=CSV_HEADER, comments="", fmt=fmt)


def summary(traj: Any, report: Any, t_plan: float, t_check: float, file: str, robot_file: str) -> str:
    import math

    import numpy as np

    from rtcontrol.core.trajectory_check import MEASURES

    lines = [f"trajectory {traj.name!r} ({file})" if traj.name else f"trajectory {file}",
             f"  Ts {traj.Ts:g} s, {traj.n_samples} samples, duration {traj.duration:.3f} s, "
             f"path length {traj.length:.4f} m",
             f"  start ({_pose(traj.start)}), end ({_pose(traj.end)})",
             f"  planned in {t_plan * 1e3:.1f} ms, checked in {t_check * 1e3:.0f} ms", "",
             "segments:",
             "   #  type     t0 [s]   T [s]  eq.6 [s]  length [m]  v [m/s]       psi [rad]        law"]
    for s in traj.segments:
        eq6 = f"{s.t_eq6:8.3f}" if s.t_eq6 is not None else "       -"
        law = s.s_law or s.psi_law
        kind = "paper (a3 = 0)" if law is not None and law.is_paper_law else (
            "rest-to-rest" if (s.v_start == s.v_end == 0.0 and s.w_start == s.w_end == 0.0) else "extended")
        lines.append(f"  {s.index + 1:2d}  {s.kind:7s} {s.t0:7.3f} {s.duration:7.3f}  {eq6}  "
                     f"{s.length:10.4f}  {s.v_start:5.3f}->{s.v_end:5.3f}  "
                     f"{s.psi0:+6.3f}->{s.psi1:+6.3f}  {kind}")
    if traj.joins:
        lines.append("joins:")
        for j in traj.joins:
            lines.append(f"  t = {j.time:7.3f} s  after segment {j.before + 1}: speed {j.speed:.3f} m/s, "
                         f"rate {j.rate:+.3f} rad/s, kink {math.degrees(j.kink):.3f} deg, "
                         f"acceleration step {j.accel_jump:.3f} m/s^2")
    sp = np.hypot(traj.Xd[:, 0], traj.Xd[:, 1])
    ac = np.hypot(traj.Xdd[:, 0], traj.Xdd[:, 1])
    lines += ["", "peaks:"]
    for label, arr, unit in (("|v|", sp, "m/s"), ("|a|", ac, "m/s^2"),
                             ("|psid|", np.abs(traj.Xd[:, 2]), "rad/s"),
                             ("|psidd|", np.abs(traj.Xdd[:, 2]), "rad/s^2")):
        k = int(np.argmax(arr))
        lines.append(f"  {label:8s} {arr[k]:8.4f} {unit:8s} at t = {traj.t[k]:.3f} s")
    lines += ["", f"check against {robot_file} ({report.samples_checked} samples"
              + ("" if report.torque_checked else ", torque NOT checked: no dynamics model") + "):",
              "  measure                                                  worst     limit   at"]
    for key, (desc, unit, _) in MEASURES.items():
        e = report.extremes.get(key)
        if e is None:
            continue
        lim = report.limits.get(key)
        lim_s = f"{lim:9.4g}" if lim is not None else "        -"
        where = f"t = {e.time:.3f} s, segment {e.segment + 1}" + (f", {e.detail}" if e.detail else "")
        lines.append(f"  {desc + (' [' + unit + ']' if unit else ''):54s} {e.value:9.4g} {lim_s}   {where}")
    verdict = "OK: feasible" if report.ok else f"REFUSED: {len(report.violations)} violation(s)"
    lines += ["", f"verdict: {verdict}"]
    return "\n".join(lines)


def _pose(X: Any) -> str:
    return f"{X[0]:+.4f} m, {X[1]:+.4f} m, {X[2]:+.4f} rad"
