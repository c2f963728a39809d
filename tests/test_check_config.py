"""`rtcontrol check-config`: valid directories pass and are described, bad ones give exit 3 and one line."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from rtcontrol.cli import main

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
EXIT_CONFIG = 3
EXIT_REFUSED = 7


@pytest.fixture
def cfgdir(tmp_path):
    d = tmp_path / "cfg"
    shutil.copytree(CONFIGS, d, ignore=shutil.ignore_patterns("systemd"))
    return d


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path.name}"
    path.write_text(text.replace(old, new, 1))


def check(capsys, *argv) -> tuple[int, str, str]:
    code = main(["check-config", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_shipped_configuration_is_valid_and_described(capsys, cfgdir):
    code, out, err = check(capsys, cfgdir)
    assert code == 0, err
    assert out.rstrip().endswith("configuration valid")
    bus = tomllib.loads((cfgdir / "bus.toml").read_text())
    assert f"nodes {bus['nodes']['ids']}" in out
    assert f"SYNC {bus['timing']['period_us']} us" in out
    assert bus["bus"]["interface"] in out
    for traj in (cfgdir / "trajectories").glob("*.toml"):
        assert f"{traj.name}: ok" in out


def test_printed_home_joint_angles_close_the_chains(capsys, cfgdir):
    """The q printed for the home pose must put every distal arm's far end on its platform point."""
    code, out, _ = check(capsys, cfgdir, "--no-trajectories")
    assert code == 0
    robot = tomllib.loads((cfgdir / "robot.toml").read_text())
    g = robot["geometry"]
    q = [float(v) for v in re.search(r"home .*?: q = \[([^\]]*)\]", out).group(1).split(",")]
    x, y, psi = robot["workspace"]["home"]
    for i in range(4):
        ax, ay = g["drive_axes"][i]
        ang = math.radians(g["attachment_angles_deg"][i]) + psi
        px = x + g["platform_radius"] * math.cos(ang)
        py = y + g["platform_radius"] * math.sin(ang)
        ex = ax + g["proximal_length"] * math.cos(q[i])
        ey = ay + g["proximal_length"] * math.sin(q[i])
        # 4 significant digits are printed: the distal length holds to that precision
        assert math.hypot(px - ex, py - ey) == pytest.approx(g["distal_length"], rel=2e-3)


@pytest.mark.parametrize("mutate, expect", [
    (lambda d: (d / "bus.toml").unlink(), "bus.toml"),
    (lambda d: edit(d / "robot.toml", "proximal_length = 0.30", "proximal_length = -0.30"),
     "proximal_length"),
    (lambda d: edit(d / "controller.toml", "period_s = 0.002", "period_s = 0.004"), "period"),
    (lambda d: edit(d / "bus.toml", "ids = [1, 2, 3, 4]", "ids = [1, 2, 3, 3]"), "ids"),
    (lambda d: (d / "robot.toml").write_text("[geometry\n"), "TOML"),
    (lambda d: edit(d / "emulator.toml", "noise_counts = 0.0", "noise_counts = -1.0"), "noise_counts"),
])
def test_bad_configuration_gives_exit_3_and_one_line(capsys, cfgdir, mutate, expect):
    mutate(cfgdir)
    code, out, err = check(capsys, cfgdir)
    assert code == EXIT_CONFIG
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert expect in lines[0]


def test_missing_directory(capsys, tmp_path):
    code, _, err = check(capsys, tmp_path / "nope")
    assert code == EXIT_CONFIG
    assert "not found" in err


def test_infeasible_trajectory_is_reported(capsys, cfgdir):
    (cfgdir / "trajectories" / "too_far.toml").write_text(
        'name = "too far"\nstart = [0.0, 0.0, 0.0]\n\n'
        '[[segments]]\ntype = "line"\nto = [0.5, 0.0]\nduration = 2.0\n')
    code, out, err = check(capsys, cfgdir)
    assert code == EXIT_REFUSED
    assert "too_far.toml: REFUSED" in out
    assert "too_far" in err or "too far" in err


def test_emulator_check_refuses_a_real_interface(capsys, cfgdir):
    code, _, _ = check(capsys, cfgdir, "--emulator")
    assert code == 0
    edit(cfgdir / "bus.toml", 'interface = "virtual"', 'interface = "socketcan"')
    code, _, err = check(capsys, cfgdir, "--emulator", "--no-trajectories")
    assert code == EXIT_CONFIG
    assert "socketcan" in err and "--emulator" in err


def test_console_entry_point(cfgdir):
    proc = subprocess.run([sys.executable, "-m", "rtcontrol", "check-config", str(cfgdir),
                           "--no-trajectories"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "configuration valid" in proc.stdout


def test_jog_caps_shown_and_capped_by_the_platform_limits(capsys, cfgdir):
    """A [jog] speed above robot.toml's max_platform_speed is named as capped; the jog in force is
    the smaller of the two (what runtime.jog.jog_limits gives the tick)."""
    robot = tomllib.loads((cfgdir / "robot.toml").read_text())
    platform_speed = robot["limits"]["max_platform_speed"]
    edit(cfgdir / "controller.toml", "speed = 0.02 ", f"speed = {platform_speed * 3:g} ")
    code, out, err = check(capsys, cfgdir, "--no-trajectories")
    assert code == 0, err
    line = next(line for line in out.splitlines() if line.strip().startswith("jog:"))
    assert f"up to {platform_speed:g} m/s" in line
    assert f"speed {platform_speed * 3:g} capped by robot.toml max_platform_speed" in line
    assert "rate" not in line.split("(", 1)[1]


def test_jog_line_without_caps(capsys, cfgdir):
    jog = tomllib.loads((cfgdir / "controller.toml").read_text())["jog"]
    code, out, _ = check(capsys, cfgdir, "--no-trajectories")
    assert code == 0
    line = next(line for line in out.splitlines() if line.strip().startswith("jog:"))
    assert line.strip() == (f"jog: up to {jog['speed']:g} m/s, {jog['rate']:g} rad/s, deadman "
                            f"{jog['deadman_s'] * 1e3:g} ms")
