"""The contract every `rtcontrol` command follows: one exit-code table, one message prefix, no
traceback for bad input, inputs checked before anything starts, one documented table."""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rtcontrol import cli
from rtcontrol.exitcodes import MEANING, CommandError, ExitCode

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"

# Commands whose configuration cannot be wrong, and why. Every other registered command (also ones
# added later) must take `--config DIR` and answer a bad one with ExitCode.CONFIG.
NO_CONFIGURATION = {
    "ctl": "talks to the running daemon, which owns the configuration",
    "replay": "reads a log, which carries its own configuration",
    "calibrate": "reads logs, which carry the robot.toml they were recorded with (--robot FILE overrides)",
    "init-config": "writes a configuration",
}
# Positional arguments a command needs before it reaches its configuration.
POSITIONAL: dict[str, list[str]] = {}
# Run as processes below: the service installs signal handlers and its own logging.
SERVICES = {"run"}


def registered() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def takes_config(p: argparse.ArgumentParser) -> bool:
    return any("--config" in a.option_strings for a in p._actions)


@pytest.fixture
def broken_config(tmp_path: Path) -> Path:
    d = tmp_path / "cfg"
    shutil.copytree(CONFIGS, d, ignore=shutil.ignore_patterns("systemd", "sysusers.d", "tmpfiles.d"))
    (d / "robot.toml").write_text("[geometry\n")
    return d


def run_main(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str, str]:
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_every_command_is_registered_and_classified() -> None:
    commands = registered()
    assert {"demo", "run", "ctl", "emulate", "plan", "dk-sim", "replay", "check-config",
            "check-latency", "init-config"} <= set(commands)
    for name, p in commands.items():
        assert takes_config(p) or name in NO_CONFIGURATION, (
            f"{name}: give it --config DIR (rtcontrol.commands.common.add_config_argument) "
            "or say in NO_CONFIGURATION why it has no configuration")


@pytest.mark.parametrize("kind", ["missing", "invalid"])
def test_a_configuration_error_exits_3_with_the_prefix_in_every_command(
        capsys: pytest.CaptureFixture[str], tmp_path: Path, broken_config: Path, kind: str) -> None:
    target = tmp_path / "nope" if kind == "missing" else broken_config
    codes = {}
    for name, p in registered().items():
        if not takes_config(p) or name in SERVICES:
            continue
        code, out, err = run_main(capsys, [name, *POSITIONAL.get(name, []), "--config", str(target)])
        codes[name] = code
        lines = err.strip().splitlines()
        assert len(lines) == 1, f"{name}: {err}"
        assert lines[0].startswith(f"rtcontrol {name}: configuration error: "), lines[0]
        assert ("robot.toml" if kind == "invalid" else "not found") in lines[0]
        assert "Traceback" not in err
    assert set(codes.values()) == {ExitCode.CONFIG}, codes


def test_the_commands_without_a_configuration_use_code_3_for_bad_input(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    bad_log = tmp_path / "bad.mcap"
    bad_log.write_bytes(b"not an mcap file at all")
    code, _, err = run_main(capsys, ["replay", str(bad_log)])
    assert code == ExitCode.CONFIG and err.startswith("rtcontrol replay: ")
    afile = tmp_path / "a-file"
    afile.write_text("")
    code, _, err = run_main(capsys, ["init-config", str(afile)])
    assert code == ExitCode.CONFIG and err.startswith("rtcontrol init-config: ")


@pytest.mark.parametrize("kind", ["missing", "invalid"])
def test_service_start_with_a_bad_configuration(broken_config: Path, tmp_path: Path, kind: str) -> None:
    """The daemon reports through its log (and systemd's STATUS=); its error line has the prefix."""
    target = tmp_path / "nope" if kind == "missing" else broken_config
    proc = subprocess.run([sys.executable, "-m", "rtcontrol", "run", "--config", str(target),
                           "--socket", str(tmp_path / "s.sock")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == ExitCode.CONFIG
    errors = [ln for ln in proc.stderr.splitlines() if " ERROR " in ln]
    assert len(errors) == 1, proc.stderr
    assert " ERROR rtcontrol run: configuration error: " in errors[0]
    assert ("robot.toml" if kind == "invalid" else "not found") in errors[0]
    assert "Traceback" not in proc.stderr and not (tmp_path / "s.sock").exists()


def test_ctl_without_a_daemon_is_unreachable(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _, err = run_main(capsys, ["ctl", "--socket", str(tmp_path / "none.sock"), "status"])
    assert code == ExitCode.UNREACHABLE and err.startswith("rtcontrol ctl: ")


def test_demo_checks_its_inputs_before_it_starts(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    code, out, err = run_main(capsys, ["demo", "--lockstep", "--log-dir", str(logs),
                                       "--trajectory", str(tmp_path / "missing.toml")])
    assert code == ExitCode.CONFIG and err.startswith("rtcontrol demo: ") and "missing.toml" in err
    assert out == "" and not logs.exists(), "the system started, or a log was begun"

    far = tmp_path / "far.toml"
    far.write_text('name = "too far"\nstart = [0.0, 0.0, 0.0]\n[[segments]]\ntype = "line"\n'
                   'to = [0.5, 0.0]\nduration = 2.0\n')
    code, out, err = run_main(capsys, ["demo", "--lockstep", "--log-dir", str(logs),
                                       "--trajectory", str(far)])
    assert code == ExitCode.REFUSED and err.startswith("rtcontrol demo: trajectory 'too far'")
    assert out == "" and not logs.exists()


def test_dispatcher_maps_what_a_command_raises(capsys: pytest.CaptureFixture[str]) -> None:
    from rtcontrol.core.validate import ConfigError
    from rtcontrol.drivers.bus import BusError

    def raising(exc: BaseException):  # type: ignore[no-untyped-def]
        def run(args: argparse.Namespace) -> int:
            raise exc
        return run

    cases = [(CommandError(ExitCode.REFUSED, "no\nsecond line"), ExitCode.REFUSED, "rtcontrol x: no"),
             (ConfigError("key", "bad", "f.toml"), ExitCode.CONFIG,
              "rtcontrol x: configuration error: f.toml: key: bad"),
             (BusError("can9: down"), ExitCode.BUS, "rtcontrol x: bus error: can9: down")]
    for exc, code, first in cases:
        assert cli.dispatch("x", raising(exc), argparse.Namespace()) == code
        err = capsys.readouterr().err
        assert err.splitlines()[0] == first and "Traceback" not in err
    assert cli.dispatch("x", raising(ZeroDivisionError("boom")), argparse.Namespace()) == ExitCode.INTERNAL
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1] == "rtcontrol x: internal error: boom"


def test_top_level_help_is_for_users(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        cli.main(["--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert "rtcontrol demo" in out and "init-config --system" in out
    assert "add_arguments" not in out and "module" not in out   # not the developer docstring
    for name in registered():
        assert re.search(rf"^\s+{re.escape(name)}\b", out, re.M), name
    for code in ExitCode:
        assert re.search(rf"^\s+{int(code)}\s+{re.escape(MEANING[code])}$", out, re.M), code
    assert cli.main([]) == ExitCode.USAGE


def test_docs_list_the_same_exit_codes() -> None:
    text = (REPO / "docs" / "cli.md").read_text()
    rows = dict(re.findall(r"^\| (\d+) \| `(\w+)` \|", text, re.M))
    assert {int(k): v for k, v in rows.items()} == {int(c): c.name for c in ExitCode}


def test_the_unit_does_not_restart_on_usage_and_configuration_errors() -> None:
    unit = (CONFIGS / "systemd" / "rtcontrol@.service").read_text()
    (line,) = re.findall(r"^RestartPreventExitStatus=(.*)$", unit, re.M)
    assert sorted(int(v) for v in line.split()) == [ExitCode.USAGE, ExitCode.CONFIG]


def test_trajectory_name_survives_planning(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """The file's `name` is what plan, check-config and dk-sim print, not a segment label."""
    cfg = tmp_path / "cfg"
    shutil.copytree(CONFIGS, cfg, ignore=shutil.ignore_patterns("systemd", "sysusers.d", "tmpfiles.d"))
    for f in (cfg / "trajectories").glob("*.toml"):
        f.unlink()
    traj = cfg / "trajectories" / "two.toml"
    traj.write_text('name = "two legs"\nstart = [0.0, 0.0, 0.0]\nv_max = 0.1\n'
                    '[[segments]]\ntype = "line"\nto = [0.03, 0.0]\n'
                    '[[segments]]\ntype = "line"\nto = [0.03, 0.03]\n')
    from rtcontrol.trajectory_file import load_trajectory

    assert load_trajectory(traj).name == "two legs"
    code, out, err = run_main(capsys, ["plan", str(traj), "--config", str(cfg)])
    assert code == 0, err
    assert out.startswith("trajectory 'two legs' (")
    code, out, err = run_main(capsys, ["check-config", str(cfg)])
    assert code == 0, err
    assert "two.toml: ok, 'two legs'," in out
    code, out, err = run_main(capsys, ["dk-sim", "--trajectory", str(traj), "--config", str(cfg),
                                       "--Ts", "0.02", "--methods", "newton"])
    assert code == 0, err
    assert out.startswith("dk-sim: trajectory 'two legs',")


def test_ctl_finds_the_socket_of_the_one_unit_instance(tmp_path: Path) -> None:
    from rtcontrol.runtime.control_socket import DEFAULT_SOCKET, client_socket_path

    if Path(DEFAULT_SOCKET).exists():
        pytest.skip(f"a daemon runs on this machine ({DEFAULT_SOCKET})")
    assert client_socket_path({}, run_dir=str(tmp_path)) == DEFAULT_SOCKET
    (tmp_path / "can0").mkdir()
    (tmp_path / "can0" / "control.sock").write_text("")
    assert client_socket_path({}, run_dir=str(tmp_path)) == str(tmp_path / "can0" / "control.sock")
    (tmp_path / "can1").mkdir()
    (tmp_path / "can1" / "control.sock").write_text("")
    assert client_socket_path({}, run_dir=str(tmp_path)) == DEFAULT_SOCKET   # two: ask, do not guess
    assert client_socket_path({"RTCONTROL_SOCKET": "/x.sock"}, run_dir=str(tmp_path)) == "/x.sock"
