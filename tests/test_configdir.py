"""Where the configuration comes from (flag, $RTCONTROL_CONFIG, /etc/rtcontrol, packaged), the
copies `init-config` writes, and the system files it installs, checked with systemd's own tools."""

from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from rtcontrol.cli import main
from rtcontrol.commands import init_config
from rtcontrol.configdir import ENV, default_file, packaged_dir, resolve
from rtcontrol.core.validate import ConfigError
from rtcontrol.exitcodes import ExitCode

REPO = Path(__file__).resolve().parents[1]
SYSTEM_PARTS = {"systemd", "sysusers.d", "tmpfiles.d"}


def tree(d: Path) -> set[str]:
    return {p.relative_to(d).as_posix() for p in d.rglob("*") if p.is_file() and "__pycache__" not in p.parts}


def test_packaged_defaults_are_the_source_configs() -> None:
    assert packaged_dir().resolve() == (REPO / "configs").resolve()
    assert {"robot.toml", "controller.toml", "bus.toml", "trajectories/paper_spiral_arc.toml",
            "systemd/rtcontrol@.service"} <= tree(packaged_dir())


def test_precedence(tmp_path: Path) -> None:
    flag, env, system = (tmp_path / n for n in ("flag", "env", "etc"))
    for d in (flag, env, system):
        d.mkdir()
    with_env = {ENV: str(env)}
    assert resolve(flag, environ=with_env, system_dir=system, service=True).path == flag
    assert resolve(None, environ=with_env, system_dir=system, service=True).path == env
    got = resolve(None, environ={}, system_dir=system, service=True)
    assert (got.path, got.source) == (system, str(system))
    # /etc/rtcontrol only for the service; the rest falls to the packaged set
    assert resolve(None, environ={}, system_dir=system).path == packaged_dir()
    assert resolve(None, environ={}, system_dir=tmp_path / "absent", service=True).path == packaged_dir()
    assert resolve("", environ={ENV: ""}, system_dir=tmp_path / "absent").source == "packaged defaults"


@pytest.mark.parametrize("how", ["flag", "env"])
def test_a_named_directory_must_exist(tmp_path: Path, how: str) -> None:
    missing = tmp_path / "typo"
    with pytest.raises(ConfigError, match="configuration directory not found"):
        if how == "flag":
            resolve(missing, environ={})
        else:
            resolve(None, environ={ENV: str(missing)})
    afile = tmp_path / "f"
    afile.write_text("")
    with pytest.raises(ConfigError, match="not a directory"):
        resolve(afile, environ={})


def test_default_files_fall_back_to_the_packaged_ones(tmp_path: Path) -> None:
    (tmp_path / "robot.toml").write_text("# own\n")
    cfg = resolve(tmp_path, environ={})
    assert cfg.file("robot.toml") == tmp_path / "robot.toml"
    assert cfg.file("trajectories/line_arc.toml") == packaged_dir() / "trajectories/line_arc.toml"
    assert cfg.file("nothing.toml") == tmp_path / "nothing.toml"   # the error names the own directory
    assert default_file("given.toml", "robot.toml", cfg) == Path("given.toml")
    assert default_file(None, "robot.toml", cfg) == tmp_path / "robot.toml"


def test_environment_variable_reaches_a_command(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    d = tmp_path / "cfg"
    assert main(["init-config", str(d)]) == 0
    text = (d / "bus.toml").read_text().replace("ids = [1, 2, 3, 4]", "ids = [5, 6, 7, 8]")
    (d / "bus.toml").write_text(text)
    capsys.readouterr()
    monkeypatch.setenv(ENV, str(d))
    assert main(["check-config", "--no-trajectories"]) == 0
    out = capsys.readouterr().out
    assert "nodes [5, 6, 7, 8]" in out and f"[${ENV}]" in out.splitlines()[0]


def test_init_config_writes_the_packaged_set_and_never_overwrites(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "site"
    assert main(["init-config", str(d)]) == 0
    expected = {n for n in tree(packaged_dir()) if n.split("/")[0] not in SYSTEM_PARTS}
    assert tree(d) == expected
    for name in expected:
        assert filecmp.cmp(d / name, packaged_dir() / name, shallow=False), name
    # one file edited, one removed: a second run refuses and changes nothing
    (d / "robot.toml").write_text("# mine\n")
    (d / "bus.toml").unlink()
    capsys.readouterr()
    assert main(["init-config", str(d)]) == ExitCode.REFUSED
    err = capsys.readouterr().err
    assert err.startswith("rtcontrol init-config: ") and "--force" in err
    assert (d / "robot.toml").read_text() == "# mine\n" and not (d / "bus.toml").exists()
    assert main(["init-config", str(d), "--force"]) == 0
    assert filecmp.cmp(d / "robot.toml", packaged_dir() / "robot.toml", shallow=False)
    assert main(["check-config", str(d)]) == 0


def _system_install(root: Path) -> None:
    args = argparse.Namespace(directory=None, force=False, system=True, root=root)
    assert init_config.run(args) == 0


def test_system_install_layout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _system_install(tmp_path)
    conf = tmp_path / "etc" / "rtcontrol"
    assert 'interface = "socketcan"' in (conf / "bus.toml").read_text()
    for name in tree(conf) - {"bus.toml"}:
        assert filecmp.cmp(conf / name, packaged_dir() / name, shallow=False), name
    unit = (tmp_path / "etc/systemd/system/rtcontrol@.service").read_text()
    assert f"ExecStart={init_config.executable()} run --config /etc/rtcontrol --channel %i" in unit
    assert "BindsTo=sys-subsystem-net-devices-%i.device" in unit
    assert "After=sys-subsystem-net-devices-%i.device" in unit.replace(" network-pre.target", "")
    assert main(["check-config", str(conf), "--no-trajectories"]) == 0
    assert "socketcan channel 'can0'" in capsys.readouterr().out
    assert main(["init-config", "--system", "--root", str(tmp_path)]) == ExitCode.REFUSED


SYSTEMD_TOOLS = [t for t in ("systemd-analyze", "systemd-sysusers", "systemd-tmpfiles") if shutil.which(t)]


@pytest.mark.skipif(len(SYSTEMD_TOOLS) < 3 or os.geteuid() != 0,
                    reason="needs systemd's tools and root (chown); CI has both (.ci/run)")
def test_system_files_pass_systemds_own_tools(tmp_path: Path) -> None:
    _system_install(tmp_path)
    units = tmp_path / "etc/systemd/system"
    (units / "rtcontrol@can0.service").symlink_to("rtcontrol@.service")
    env = dict(os.environ, SYSTEMD_UNIT_PATH=f"{units}:")
    proc = subprocess.run(["systemd-analyze", "verify", "--man=no", "rtcontrol@can0.service"],
                          capture_output=True, text=True, env=env, timeout=120)
    ours = [ln for ln in (proc.stdout + proc.stderr).splitlines() if "rtcontrol@" in ln]
    assert proc.returncode == 0 and not ours, proc.stdout + proc.stderr

    subprocess.run(["systemd-sysusers", f"--root={tmp_path}"], check=True, capture_output=True, timeout=120)
    passwd = {ln.split(":")[0]: ln.split(":") for ln in (tmp_path / "etc/passwd").read_text().splitlines()}
    assert passwd["rtcontrol"][5:7] == ["/var/lib/rtcontrol", "/usr/sbin/nologin"]
    assert "rtcontrol" in {ln.split(":")[0] for ln in (tmp_path / "etc/group").read_text().splitlines()}

    subprocess.run(["systemd-tmpfiles", f"--root={tmp_path}", "--create"], check=True,
                   capture_output=True, timeout=120)
    uid = int(passwd["rtcontrol"][2])
    trajectories = tmp_path / "var/lib/rtcontrol/trajectories"
    st = trajectories.stat()
    assert st.st_uid == uid and (st.st_mode & 0o7777) == 0o2770
    assert (tmp_path / "var/log/rtcontrol").stat().st_uid == uid
