"""`rtcontrol plan`: summary, verdict and exit codes, CSV export, PNG plots."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.cli import main
from rtcontrol.trajectory_file import load_trajectory

ROOT = Path(__file__).resolve().parents[1]
ROBOT = str(ROOT / "configs" / "robot.toml")
LINE_ARC = str(ROOT / "configs" / "trajectories" / "line_arc.toml")


def run(capsys, *argv):
    rc = main(["plan", *argv, "--robot", ROBOT])
    out, err = capsys.readouterr()
    return rc, out, err


def test_summary_csv_and_plots(tmp_path, capsys):
    csv_path = tmp_path / "samples.csv"
    rc, out, err = run(capsys, LINE_ARC, "--plot", str(tmp_path / "plots"), "--csv", str(csv_path))
    assert rc == 0, err
    assert "verdict: OK" in out
    for word in ("duration", "segments:", "joins:", "peaks:", "sigma_min(J1)", "min |sin(beta_i - q_i)|",
                 "arm", "max |tau_i|"):
        assert word in out
    pngs = sorted((tmp_path / "plots").glob("*.png"))
    assert [p.name for p in pngs] == ["line_arc_path.png", "line_arc_speed.png", "line_arc_time.png"]
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    # CSV: the planner's samples, one row per sample
    traj = load_trajectory(LINE_ARC, 0.002)
    with open(csv_path) as f:
        rows = list(csv.reader(f))
    assert rows[0] == "t,x,y,psi,xd,yd,psid,xdd,ydd,psidd,segment".split(",")
    data = np.array(rows[1:], dtype=float)
    assert data.shape == (traj.n_samples, 11)
    np.testing.assert_allclose(data[:, 0], traj.t, atol=1e-6)
    np.testing.assert_allclose(data[:, 1:4], traj.X, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(data[:, 4:7], traj.Xd, rtol=1e-8, atol=1e-12)
    assert data[0, 10] == 1 and data[-1, 10] == len(traj.segments)


def test_Ts_option(capsys):
    rc, out, _ = run(capsys, LINE_ARC, "--Ts", "0.02")
    assert rc == 0
    assert "Ts 0.02 s" in out


def test_refused_trajectory_exit_7(tmp_path, capsys):
    f = tmp_path / "out.toml"
    f.write_text('start = [0.0, 0.0, 0.0]\n[[segments]]\ntype = "line"\nto = [0.15, 0.0]\nduration = 1.0\n')
    rc, out, err = run(capsys, str(f))
    assert rc == 7
    assert "verdict: REFUSED" in out
    assert "refused" in err and "segment 1" in err and "t = 0." in err and "outside the workspace" in err


@pytest.mark.parametrize("text,match", [
    ("start = [0, 0\n", "invalid TOML"),
    ('start = [0, 0, 0]\n[[segments]]\ntype = "line"\nto = [0.05, 0.0]\n[[segments]]\ntype = "line"\n'
     'to = [0.05, 0.0]\n', "segment 1 (line) starting at t = 0.000 s starts and ends at rest"),
])
def test_config_errors_exit_3(tmp_path, capsys, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    rc, out, err = run(capsys, str(f))
    assert rc == 3
    assert match in err and "bad.toml" in err
    assert "Traceback" not in err


def test_missing_files_exit_3(tmp_path, capsys):
    rc, _, err = run(capsys, str(tmp_path / "nope.toml"))
    assert rc == 3 and "cannot read" in err
    rc = main(["plan", LINE_ARC, "--robot", str(tmp_path / "robot.toml")])
    assert rc == 3
