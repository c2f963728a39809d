"""`rtcontrol calibrate`: encoder zeros from a pinned pose, geometry from the redundant encoder.

    rtcontrol calibrate zeros LOG --pose X Y PSI [--out FILE]
    rtcontrol calibrate geometry LOG... [--poses CSV] [--out FILE]

Both read control logs (the encoders as the controller saw them, and the robot.toml they were
recorded with) and write a calibrated copy of that robot.toml; docs/calibration.md has the
mathematics and the procedure.
"""

from __future__ import annotations

import argparse
import time
import tomllib
from pathlib import Path
from typing import Any

from rtcontrol.exitcodes import CommandError, ExitCode

HELP = "commissioning: encoder zeros from a pinned pose, geometry from the logs of an excitation run"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="what", metavar="WHAT")
    z = sub.add_parser("zeros", help="encoder zero offsets from a log of the platform pinned at a known pose")
    z.add_argument("log", help="MCAP log recorded while the platform was pinned (drives may be off)")
    z.add_argument("--pose", nargs=3, type=float, metavar=("X", "Y", "PSI"),
                   help="the pinned pose, m m rad (default: robot.toml [calibration] reference_pose)")
    _common(z)
    g = sub.add_parser("geometry", help="identify the geometry from logs of the excitation trajectory")
    g.add_argument("logs", nargs="+", metavar="LOG", help="MCAP logs (e.g. of configs/trajectories/"
                   "calibration_excitation.toml)")
    g.add_argument("--poses", metavar="CSV", help="external pose measurements: columns cycle, x, y, psi "
                   "(m, m, rad) and, with several logs, log (the file name)")
    g.add_argument("--pose-noise", nargs=2, type=float, metavar=("XY", "PSI"), default=(5e-6, 5e-5),
                   help="standard deviation of the external poses, m and rad (default 5e-6 5e-5)")
    g.add_argument("--max-std", type=float, default=50.0, metavar="UM",
                   help="hold parameter combinations known worse than this, um (default 50)")
    g.add_argument("--fix", action="append", default=[], metavar="NAME",
                   help="hold a parameter at its configured value (e.g. l1[2], A3.x, zero[1]); repeatable")
    g.add_argument("--step", type=float, default=0.5, metavar="MM",
                   help="take a sample whenever the pose moved this far, mm (default 0.5)")
    _common(g)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="FILE", default="robot.calibrated.toml",
                   help="calibrated copy of the log's robot.toml (default robot.calibrated.toml)")
    p.add_argument("--robot", metavar="FILE", help="start from this robot.toml instead of the one "
                   "stored in the log (its geometry and zeros must be those the log was recorded with)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")


def run(args: argparse.Namespace) -> int:
    from rtcontrol.core.calibration import CalibrationError  # noqa: PLC0415
    from rtcontrol.core.validate import ConfigError  # noqa: PLC0415

    if getattr(args, "what", None) is None:
        raise CommandError(ExitCode.USAGE, "say what: zeros or geometry (rtcontrol calibrate --help)")
    try:
        if args.what == "zeros":
            return _zeros(args)
        return _geometry(args)
    except (CalibrationError, ConfigError) as exc:   # bad input: logs, CSV, robot.toml, options
        raise CommandError(ExitCode.CONFIG, f"{args.what}: {exc}") from None
    except OSError as exc:
        raise CommandError(ExitCode.CONFIG, f"{args.what}: {getattr(exc, 'filename', '') or ''} "
                           f"{exc.strerror or exc}".replace("  ", " ")) from None


def _base(args: argparse.Namespace, log_text: str) -> tuple[str, Any]:
    """(robot.toml text to start from, its RobotParams)."""
    from rtcontrol.core.calibration import CalibrationError  # noqa: PLC0415
    from rtcontrol.core.geometry import RobotParams  # noqa: PLC0415

    logged = RobotParams.from_dict(tomllib.loads(log_text), "robot.toml of the log")
    if not args.robot:
        return log_text, logged
    text = Path(args.robot).read_text(encoding="utf-8")
    try:
        given = RobotParams.from_dict(tomllib.loads(text), args.robot)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{args.robot}: TOML syntax error: {exc}") from None
    same = (given.drive_axes == logged.drive_axes and given.l1 == logged.l1 and given.l2 == logged.l2
            and given.attachments == logged.attachments and given.drive == logged.drive)
    if not same:
        raise CalibrationError(f"{args.robot}: geometry or encoder data differ from the robot.toml the "
                               "log was recorded with; the logged angles belong to that one")
    return text, given


def _write(args: argparse.Namespace, text: str) -> None:
    from rtcontrol.core.calibration import CalibrationError  # noqa: PLC0415

    out = Path(args.out)
    if out.exists() and not args.force:
        raise CalibrationError(f"{out} exists; choose another --out or add --force")
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out)


def _zeros(args: argparse.Namespace) -> int:
    import numpy as np  # noqa: PLC0415

    from rtcontrol.calibration_io import calibrated_robot_toml, robot_text_of  # noqa: PLC0415
    from rtcontrol.core.calibration import CalibrationError, zeros_from_pose  # noqa: PLC0415
    from rtcontrol.runtime.replay import LogError, read_log  # noqa: PLC0415

    try:
        log = read_log(args.log)
    except LogError as exc:
        raise CalibrationError(str(exc)) from None
    text, params = _base(args, robot_text_of(log))
    pose = args.pose
    if pose is None:
        ref = tomllib.loads(text).get("calibration", {}).get("reference_pose")
        if not (isinstance(ref, list) and len(ref) == 3):
            raise CalibrationError("give --pose X Y PSI or robot.toml [calibration] "
                                   "reference_pose = [x, y, psi]")
        pose = [float(v) for v in ref]
    recs = log.records
    ok = np.all(recs["fresh"] != 0, axis=1) & np.all(np.isfinite(recs["q1M"]), axis=1)
    q = recs["q1M"][ok]
    if len(q) == 0:
        raise CalibrationError(f"{args.log}: no cycle with feedback from all four drives")
    rpc = params.drive.rad_per_count
    spread = (q.max(axis=0) - q.min(axis=0)) / rpc
    if np.any(spread > 2.0):
        raise CalibrationError(f"{args.log}: the drives moved while pinned (spread "
                               f"{np.round(spread, 1).tolist()} "
                               "counts); log the platform at rest")
    res = zeros_from_pose(params, q.mean(axis=0), pose, rpc)
    zero = [params.drive.zero_counts[i] + res.offsets[i] for i in range(4)]
    print(f"pinned pose: x = {pose[0]:.6f} m, y = {pose[1]:.6f} m, psi = {pose[2]:.6f} rad; "
          f"{len(q)} cycles averaged")
    print("drive  misfit before [counts]  offset [counts]  misfit after [counts]  zero_counts")
    for i in range(4):
        print(f"  {i + 1}    {res.before[i]:+12.2f}          {res.offsets[i]:+8d}        "
              f"{res.after[i]:+12.2f}        {params.drive.zero_counts[i]} -> {zero[i]}")
    out = calibrated_robot_toml(text, params, zero, "zeros from the pinned pose "
                                f"[{pose[0]:g}, {pose[1]:g}, {pose[2]:g}]")
    _write(args, out)
    print(f"written: {args.out}")
    return 0


def _geometry(args: argparse.Namespace) -> int:
    import numpy as np  # noqa: PLC0415

    from rtcontrol.calibration_io import assemble, calibrated_robot_toml, read_pose_csv  # noqa: PLC0415
    from rtcontrol.core import calibration as cal  # noqa: PLC0415

    for name in args.fix:
        cal.index(name)
    if not args.step > 0.0:
        raise cal.CalibrationError(f"--step must be positive, got {args.step}")
    if not args.max_std > 0.0:
        raise cal.CalibrationError(f"--max-std must be positive, got {args.max_std}")
    if not (args.pose_noise[0] > 0.0 and args.pose_noise[1] > 0.0):
        raise cal.CalibrationError(f"--pose-noise must be positive, got {args.pose_noise}")
    poses = read_pose_csv(args.poses) if args.poses else []
    data, sources = assemble(args.logs, poses, step=args.step * 1e-3)
    text, params = _base(args, sources[0].robot_text)
    rpc = params.drive.rad_per_count
    noise = cal.Noise.quantisation(rpc, (args.pose_noise[0], args.pose_noise[0], args.pose_noise[1]))
    t0 = time.perf_counter()
    first, final, counts = cal.identify_with_whole_zeros(params, data, noise, rpc, fixed=args.fix,
                                                         max_std=args.max_std * 1e-6)
    elapsed = time.perf_counter() - t0
    print(report(params, data, noise, first, final, counts, sources, elapsed))
    new = cal.params_from_vector(params, final.p)
    zero = [params.drive.zero_counts[i] + counts[i] for i in range(4)]
    source = "encoders" + (f" + {data.n_measured} external poses" if data.n_measured else " alone")
    out = calibrated_robot_toml(text, new, zero, f"rtcontrol calibrate geometry ({source}, "
                                f"{len(data)} samples)")
    _write(args, out)
    print(f"written: {args.out}")
    del np
    return 0


def _sample_residuals(p: Any, params: Any, data: Any, noise: Any) -> Any:
    """Per-sample encoder misfit |q1M - q1(X)| at the fitted poses, counts."""
    import numpy as np  # noqa: PLC0415

    from rtcontrol.core import calibration as cal  # noqa: PLC0415

    r, _, _ = cal.residuals(p, params.sigma, data, noise, jacobian=False)
    rq = r[:4 * len(data)].reshape(-1, 4) * noise.encoder / params.drive.rad_per_count
    return np.linalg.norm(rq, axis=1)


def report(params: Any, data: Any, noise: Any, first: Any, final: Any, counts: list[int],
           sources: list[Any], elapsed: float) -> str:
    import numpy as np  # noqa: PLC0415

    from rtcontrol.core import calibration as cal  # noqa: PLC0415

    lines: list[str] = []
    add = lines.append
    add(f"samples: {len(data)} from {len(sources)} log(s) ("
        + ", ".join(f"{s.path.name}: {len(s.cycles)} of {s.available} cycles" for s in sources)
        + f"); external poses: {data.n_measured}")
    obs = first.observability
    add(f"observability ({len(obs.free)} parameters): rank {obs.rank}, identifiable {obs.n_identifiable}, "
        f"condition number {obs.condition:.3g} (scaled: m, zero offsets as arcs at the elbow)")
    add("  singular values: " + " ".join(f"{s:.3g}" for s in obs.singular))
    if obs.null:
        add("  not identifiable from these data (held, never fitted):")
        for c in first.constraints:
            add(f"    - {c}")
    elif first.constraints:
        add("  held:")
        for c in first.constraints:
            add(f"    - {c}")
    if final.constraints and final.constraints != first.constraints:
        add("  second pass (zero offsets fixed at whole counts), held:")
        for c in final.constraints:
            add(f"    - {c}")
    b = _sample_residuals(first.p0, params, data, noise)
    a = _sample_residuals(final.p, params, data, noise)
    add("encoder misfit per sample (fourth-encoder residual), counts: "
        f"before RMS {np.sqrt(np.mean(b ** 2)):.3f} "
        f"max {b.max():.3f}; after RMS {np.sqrt(np.mean(a ** 2)):.3f} max {a.max():.3f}")
    add(f"residual variance factor {final.sigma2:.3f} (1 = quantisation only), "
        f"{final.dof} degrees of freedom; "
        f"identification {elapsed:.2f} s")
    add("parameter      configured      identified    change [um]   std [um]")
    for j, name in enumerate(cal.NAMES):
        if j % 7 == cal.Z:
            scale = 1.0 / params.drive.rad_per_count
            add(f"{name:<10} {0.0:>14.3f} {final.p[j] * scale:>15.3f}   (counts; written as whole counts, "
                f"std {first.std[j] * scale:.2f} counts)")
            continue
        held = "  held" if final.std[j] == 0.0 else ""
        add(f"{name:<10} {final.p0[j]:>14.7f} {final.p[j]:>15.7f} {1e6 * (final.p[j] - final.p0[j]):>12.2f} "
            f"{1e6 * final.std[j]:>10.2f}{held}")
    add("zero_counts change: " + ", ".join(f"{c:+d}" for c in counts)
        + " (offsets with a std above a quarter count are left as configured)")
    add("standard deviations hold given the held combinations; "
        "those combinations keep their configured values")
    return "\n".join(lines)
