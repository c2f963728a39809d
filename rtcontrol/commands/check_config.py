"""`rtcontrol check-config DIR`: validate what `rtcontrol run --config DIR` would load, and show it.

Goes through the daemon's own loader (`rtcontrol.config.load_config_dir`), so a directory that
passes here passes at start-up. Trajectory files in DIR/trajectories are planned and checked
against the robot too (the daemon loads them only on `ctl load`, but a bad one is better found
now). Exit 0 when everything is valid, 3 (configuration error) when a file is missing or invalid,
7 (refused) when every file is valid but a trajectory fails its checks; one line per problem on
stderr.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rtcontrol.exitcodes import ExitCode, report

HELP = "validate a configuration directory (robot, controller, bus, service, trajectories) and print it"

EXIT_OK = ExitCode.OK
EXIT_CONFIG = ExitCode.CONFIG
EXIT_REFUSED = ExitCode.REFUSED


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("directory", type=Path, metavar="DIR", nargs="?",
                        help="configuration directory (default: --config, $RTCONTROL_CONFIG, "
                             "/etc/rtcontrol, the packaged defaults: what `rtcontrol run` would use)")
    parser.add_argument("--config", type=Path, metavar="DIR", help="the same as DIR")
    parser.add_argument("--emulator", action="store_true",
                        help="also check that `run --emulator` would be allowed (virtual bus only)")
    parser.add_argument("--no-trajectories", action="store_true",
                        help="skip DIR/trajectories/*.toml")


def _fmt(values: Any, digits: int = 4) -> str:
    if isinstance(values, (list, tuple)):
        return "[" + ", ".join(_fmt(v, digits) for v in values) + "]"
    if isinstance(values, float):
        return f"{values:.{digits}g}"
    return str(values)


def describe(cfg: Any) -> list[str]:
    """What the daemon would run with, one fact per line."""
    from rtcontrol.core.kinematics import Kinematics

    r, c, b, s = cfg.robot, cfg.controller, cfg.bus, cfg.service
    kin = Kinematics(r)
    leg_margin, sigma = kin.singularity_measures(*r.home)
    lim = r.limits
    d = r.drive
    out = [
        f"configuration {cfg.directory} (sha256 {cfg.hash[:16]}): {', '.join(sorted(cfg.texts))}",
        "robot:",
        f"  drive axes {_fmt([list(a) for a in r.drive_axes])} m",
        f"  arms l1 {_fmt(list(r.l1))} m, l2 {_fmt(list(r.l2))} m, working mode {list(r.sigma)}",
        f"  workspace x {_fmt(list(lim.x))} m, y {_fmt(list(lim.y))} m, psi {_fmt(list(lim.psi))} rad",
        f"  home {_fmt(list(r.home))}: q = {_fmt(kin.ik(*r.home))} rad, min |sin(beta-q)| "
        f"{leg_margin:.3f} (limit {lim.min_leg_singularity}), sigma_min(J1) {sigma:.3f} "
        f"(limit {lim.min_jacobian_sigma})",
        f"  drives: gear {d.gear_ratio:g}, rated {d.rated_torque_motor:g} N m at the motor, limit "
        f"{d.torque_limit:g} N m at the joint, {d.counts_per_rev:.0f} counts/joint rev",
        "controller:",
        f"  period {c.period_s * 1e3:g} ms, estimator {c.estimator} (k = {c.estimator_gain:g}), "
        f"controller {c.controller}, preload {c.preload:g} N m",
        f"  safety: max missed feedback {c.safety.max_missed_feedback}, max stall "
        f"{c.safety.max_stall_s * 1e3:g} ms, following error {c.safety.max_following_error * 1e3:g} mm",
        _jog_line(c, lim),
        "bus:",
        f"  {b.interface} channel {b.channel!r} at {b.bitrate // 1000} kbit/s, nodes {list(b.node_ids)}, "
        f"controller heartbeat id 0x{b.controller_id:02X}",
        f"  SYNC {b.period_us} us, feedback deadline {b.feedback_deadline_us} us, drive heartbeat "
        f"{b.drive_heartbeat_ms} ms (timeout {b.drive_heartbeat_timeout_ms} ms), controller heartbeat "
        f"{b.controller_heartbeat_ms} ms (drives stop after {b.controller_heartbeat_timeout_ms} ms)",
        "  drives: " + ", ".join(f"node {d.node_id} {d.profile}" + (f" ({d.eds})" if d.eds else "")
                                 for d in (b.drive(n) for n in b.node_ids)) + " (docs/drives.md)",
        "service:",
        f"  log {s.log.directory}/{s.log.prefix}-*.mcap, chunks {s.log.chunk_s:g} s, rotate "
        f"{_fmt(s.log.rotate_s)} s / {_fmt(s.log.rotate_bytes)} B, cap {_fmt(s.log.max_total_bytes)} B",
        f"  control socket {s.socket_path} (mode {s.socket_mode:04o})",
        f"  real time (requested): SCHED_FIFO {s.realtime.fifo_priority or 'no'}, CPUs "
        f"{list(s.realtime.cpus) or 'any'}, mlockall {'yes' if s.realtime.lock_memory else 'no'}, "
        f"spin {s.spin_us} us",
    ]
    out.append(describe_emulator(cfg))
    return out


def _jog_line(c: Any, lim: Any) -> str:
    """The jog caps in force: [jog] speed/rate, each capped by robot.toml's platform limits."""
    j = c.jog
    speed, rate = min(j.speed, lim.max_platform_speed), min(j.rate, lim.max_platform_rate)
    capped = [f"{name} {asked:g} capped by robot.toml {limit_name} {limit:g}"
              for name, asked, limit_name, limit in (
                  ("speed", j.speed, "max_platform_speed", lim.max_platform_speed),
                  ("rate", j.rate, "max_platform_rate", lim.max_platform_rate)) if asked > limit]
    return (f"  jog: up to {speed:g} m/s, {rate:g} rad/s, deadman {j.deadman_s * 1e3:g} ms"
            + (f" ([jog] {'; '.join(capped)})" if capped else ""))


def describe_emulator(cfg: Any) -> str:
    """emulator.toml is read only by `run --emulator` / `emulate`, but parsed here all the same."""
    from rtcontrol.drivers.emulator.config import EmulatorConfig

    if cfg.emulator is None:
        return "emulator.toml: absent (emulator defaults)"
    emu = EmulatorConfig.from_dict(cfg.emulator, str(cfg.directory / "emulator.toml"))
    deviation = "no model deviation" if emu.deviation.is_zero else "model deviation configured"
    return (f"emulator.toml: valid: drives impersonate {emu.profile}, "
            f"start pose {_fmt(list(emu.start_pose or cfg.robot.home))}, "
            f"{len(emu.faults)} fault(s) scripted, {deviation}, noise {emu.noise_counts:g} counts")


def check_trajectories(cfg: Any, directory: Path) -> tuple[list[str], list[str], list[str]]:
    """(lines to print, invalid files, refused trajectories) for every DIR/trajectories/*.toml."""
    from rtcontrol.core.dynamics import Dynamics
    from rtcontrol.core.kinematics import Kinematics
    from rtcontrol.core.trajectory_check import check_trajectory, format_violations
    from rtcontrol.core.validate import ConfigError
    from rtcontrol.trajectory_file import load_trajectory

    files = sorted((directory / "trajectories").glob("*.toml"))
    if not files:
        return ["trajectories: none in trajectories/"], [], []
    kin = Kinematics(cfg.robot)
    dyn = Dynamics(cfg.robot, kin)
    lines, errors, refused = ["trajectories:"], [], []
    for path in files:
        try:
            traj = load_trajectory(path, cfg.controller.period_s)
        except ConfigError as exc:
            errors.append(str(exc))
            lines.append(f"  {path.name}: INVALID: {exc}")
            continue
        violations = check_trajectory(traj, kin, dyn, cfg.robot)
        if violations:
            text = format_violations(violations, traj.name or path.name, limit=3)
            refused.append(f"{path}: {text.splitlines()[0]}")
            lines.append(f"  {path.name}: REFUSED")
            lines.extend("    " + t for t in text.splitlines()[1:])
        else:
            lines.append(f"  {path.name}: ok, {traj.name!r}, {traj.duration:.2f} s, "
                         f"{len(traj.segments)} segment(s), start {_fmt(list(traj.start))}")
    return lines, errors, refused


def run(args: argparse.Namespace) -> int:
    from rtcontrol.config import load_config_dir
    from rtcontrol.configdir import resolve

    if args.directory is not None and args.config is not None and args.directory != args.config:
        report("check-config", "give the directory either as DIR or as --config, not both")
        return ExitCode.USAGE
    where = resolve(args.directory if args.directory is not None else args.config, service=True,
                    flag_name="DIR" if args.directory is not None else "--config")
    cfg = load_config_dir(where.path)
    lines = describe(cfg)
    lines[0] += f" [{where.source}]"
    print("\n".join(lines))
    errors: list[str] = []
    refused: list[str] = []
    if args.emulator and cfg.bus.interface != "virtual":
        errors.append(f"--emulator would be refused: bus.toml names interface '{cfg.bus.interface}' "
                      "(the in-process emulator runs only on the 'virtual' bus)")
    if not args.no_trajectories:
        lines, traj_errors, refused = check_trajectories(cfg, where.path)
        print("\n".join(lines))
        errors += traj_errors
    for e in errors + refused:
        report("check-config", " ".join(e.split()))
    if errors:
        return EXIT_CONFIG
    if refused:
        return EXIT_REFUSED
    print("configuration valid")
    return EXIT_OK
