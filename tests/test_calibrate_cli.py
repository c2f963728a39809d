"""`rtcontrol calibrate` on bad input: one-line errors, exit codes, nothing written."""

from __future__ import annotations

import math
import time

import pytest
from test_integration import APP

from rtcontrol.cli import main
from rtcontrol.system import System


@pytest.fixture(scope="module")
def static_log(tmp_path_factory):
    """A short log of the robot at rest with the drives off."""
    tmp = tmp_path_factory.mktemp("static")
    system = System(APP, emulator=True, lockstep=True, log_dir=tmp,
                    emulator_config=dict(APP.emulator or {}))
    system.start()
    try:
        end = time.monotonic() + 60
        while system.loop.io.cycle < 30 or not all(math.isfinite(v) for v in system.loop.io.x_est):
            assert time.monotonic() < end and system.thread.is_alive()
            time.sleep(0.01)
    finally:
        assert not system.shutdown()
    return next(tmp.glob("*.mcap"))


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err     # one line
    return err


def test_bad_input_is_refused_with_one_line(static_log, tmp_path, capsys):
    out = tmp_path / "robot.toml"
    assert main(["calibrate", "geometry", str(static_log), "--out", str(out)]) == 3
    assert "distinct poses" in _err(capsys)
    assert main(["calibrate", "geometry", str(tmp_path / "none.mcap"), "--out", str(out)]) == 3
    assert "no such file" in _err(capsys)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y\n1,2,3\n")
    assert main(["calibrate", "geometry", str(static_log), "--poses", str(bad), "--out", str(out)]) == 3
    assert "cycle, x, y, psi" in _err(capsys)
    bad.write_text("cycle,x,y,psi\n10,0.01,abc,0\n")
    assert main(["calibrate", "geometry", str(static_log), "--poses", str(bad), "--out", str(out)]) == 3
    assert "line 2" in _err(capsys)
    bad.write_text("cycle,x,y,psi\n999999,0.01,0.0,0\n")
    assert main(["calibrate", "geometry", str(static_log), "--poses", str(bad), "--out", str(out)]) == 3
    assert "999999" in _err(capsys)
    assert main(["calibrate", "geometry", str(static_log), "--fix", "l7[9]", "--out", str(out)]) == 3
    assert "unknown parameter" in _err(capsys)
    assert main(["calibrate", "zeros", str(static_log), "--out", str(out)]) == 3
    assert "--pose" in _err(capsys)
    assert main(["calibrate", "zeros", str(static_log), "--pose", "0.5", "0", "0", "--out", str(out)]) == 3
    assert "reach" in _err(capsys)
    assert main(["calibrate"]) == 2
    assert not out.exists()


def test_zeros_of_an_exact_robot_change_nothing(static_log, tmp_path, capsys):
    out = tmp_path / "robot.toml"
    home = [str(v) for v in APP.robot.home]
    assert main(["calibrate", "zeros", str(static_log), "--pose", *home, "--out", str(out)]) == 0
    text = out.read_text()
    import tomllib

    assert tomllib.loads(text)["encoder"]["zero_counts"] == list(APP.robot.drive.zero_counts)
