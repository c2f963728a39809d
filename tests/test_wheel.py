"""The wheel on its own: built from a copy of the source tree, installed into a fresh venv (no
system site-packages, no checkout on the path), and run from an empty directory, as a new user
would. The dependencies (and the build backend) are kept as wheels in a wheelhouse beside the
test environment ($RTCONTROL_WHEELHOUSE, default <sys.prefix>/wheelhouse), filled through pip's
normal configuration the first time; later runs install from it with --no-index, offline."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

from rtcontrol import __version__

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
# not part of a source distribution: environments, caches, build output, logs
IGNORE = shutil.ignore_patterns(".venv", ".git", "build", "dist", "*.egg-info", "__pycache__", ".*_cache",
                                ".hypothesis", "logs", "out", "vm-results", "*.mcap")


class Installed:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.wheel = self._build()
        self.venv = root / "venv"
        venv.EnvBuilder(with_pip=True, system_site_packages=False, clear=True).create(self.venv)
        self.bin = self.venv / "bin"
        offline_or_fill(self.bin / "python", ["install", "-q", str(self.wheel)], [str(self.wheel)])
        self.work = root / "empty"
        self.work.mkdir()

    def _build(self) -> Path:
        src = self.root / "src"
        shutil.copytree(REPO, src, symlinks=True, ignore=IGNORE)
        out = self.root / "dist"
        offline_or_fill(Path(sys.executable), ["wheel", "--no-deps", "-q", "-w", str(out), str(src)],
                        [BUILD_BACKEND])
        (wheel,) = out.glob("rtcontrol-*.whl")
        return wheel

    def env(self, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items()
               if k not in ("PYTHONPATH", "RTCONTROL_CONFIG", "VIRTUAL_ENV", "PYTHONHOME")}
        env["PATH"] = f"{self.bin}{os.pathsep}{env.get('PATH', '')}"
        env.update(extra)
        return env

    def run(self, *argv: str, cwd: Path | None = None, timeout: float = 600,
            **env: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([str(self.bin / "rtcontrol"), *argv], cwd=cwd or self.work,
                              env=self.env(**env), capture_output=True, text=True, timeout=timeout)


WHEELHOUSE = Path(os.environ.get("RTCONTROL_WHEELHOUSE") or Path(sys.prefix) / "wheelhouse")
BUILD_BACKEND = "setuptools>=77"


def pip(python: Path, *argv: str, check: bool = True) -> bool:
    proc = subprocess.run([str(python), "-m", "pip", *argv], capture_output=True, text=True, timeout=900)
    if check:
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.returncode == 0


def offline_or_fill(python: Path, argv: list[str], requirements: list[str]) -> None:
    """pip ARGV from the wheelhouse alone; when something is missing there, download the
    requirements (with their dependencies) into it once and try again."""
    offline = [argv[0], "--no-index", "--find-links", str(WHEELHOUSE), *argv[1:]]
    if WHEELHOUSE.is_dir() and pip(python, *offline, check=False):
        return
    WHEELHOUSE.mkdir(parents=True, exist_ok=True)
    pip(Path(sys.executable), "download", "-q", "-d", str(WHEELHOUSE), *requirements)
    for own in WHEELHOUSE.glob("rtcontrol-*"):   # only dependencies live there, never a stale build
        own.unlink()
    pip(python, *offline)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    return Installed(tmp_path_factory.mktemp("wheel"))


def test_wheel_holds_one_namespace_and_the_configuration(installed: Installed) -> None:
    with zipfile.ZipFile(installed.wheel) as whl:
        names = whl.namelist()
    assert {n.split("/", 1)[0] for n in names} == {"rtcontrol", f"rtcontrol-{__version__}.dist-info"}
    packaged = {n.removeprefix("rtcontrol/configs/") for n in names if n.startswith("rtcontrol/configs/")}
    in_tree = {p.relative_to(REPO / "configs").as_posix() for p in (REPO / "configs").rglob("*")
               if p.is_file() and "__pycache__" not in p.parts}
    assert in_tree <= packaged, in_tree - packaged
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert "rtcontrol/drivers/eds/rtdrive.eds" in names
    # and the installed environment has no top-level `drivers` (a name other projects use)
    probe = subprocess.run([str(installed.bin / "python"), "-c",
                            "import importlib.util, sys; sys.exit(importlib.util.find_spec('drivers') "
                            "is not None or importlib.util.find_spec('matplotlib') is not None)"],
                           cwd=installed.work, env=installed.env(), timeout=120)
    assert probe.returncode == 0, "a top-level 'drivers' or matplotlib is importable in the fresh venv"


def test_demo_runs_from_an_empty_directory(installed: Installed) -> None:
    proc = installed.run("demo", "--lockstep")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "x_ref - x_true RMS" in proc.stdout
    logs = list((installed.work / "logs" / "demo").glob("*.mcap"))
    assert len(logs) == 1 and f"log: {logs[0].relative_to(installed.work)}" in proc.stdout
    # the drives' start-up report is JSON in the log's metadata (not Python repr)
    from mcap.reader import make_reader

    with logs[0].open("rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    drives = {k: json.loads(v) for k, v in meta["drives"].items()}
    assert {"identity", "sdo_readback", "scaling", "warnings"} <= set(drives)
    assert isinstance(drives["sdo_readback"], dict) and drives["sdo_readback"]
    # every metadata value is JSON (log version 2)
    assert json.loads(meta["rtcontrol"]["config_dir"]).endswith("rtcontrol/configs")


def test_demo_with_an_absolute_config_takes_its_trajectory_from_there(installed: Installed) -> None:
    """`demo --config ABS`: the default trajectory is ABS/trajectories/paper_spiral_arc.toml (here a
    short line, so the run is short), not a path relative to the working directory."""
    cfg = installed.root / "demo-config"
    assert installed.run("init-config", str(cfg)).returncode == 0
    (cfg / "trajectories" / "paper_spiral_arc.toml").write_text(
        'name = "short line"\nstart = [0.0, 0.0, 0.0]\n[[segments]]\ntype = "line"\n'
        'to = [0.01, 0.0]\nduration = 0.5\n')
    work = installed.root / "elsewhere"
    work.mkdir()
    proc = installed.run("demo", "--lockstep", "--config", str(cfg), cwd=work)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f"trajectory {cfg / 'trajectories' / 'paper_spiral_arc.toml'}: 0.500 s" in proc.stdout


def test_plan_dk_sim_and_check_config_from_an_empty_directory(installed: Installed) -> None:
    proc = installed.run("plan")
    assert proc.returncode == 0, proc.stderr
    assert "trajectory 'paper spiral + arc'" in proc.stdout and "verdict: OK: feasible" in proc.stdout

    proc = installed.run("dk-sim", "--Ts", "0.02", "--methods", "newton", "feedback_consistent")
    assert proc.returncode == 0, proc.stderr
    assert "dk-sim: trajectory 'paper spiral + arc'" in proc.stdout
    assert "feedback_consistent" in proc.stdout

    proc = installed.run("check-config")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.rstrip().endswith("configuration valid")
    if not Path("/etc/rtcontrol").is_dir():
        assert "[packaged defaults]" in proc.stdout.splitlines()[0]
    assert list(installed.work.iterdir()) in ([], [installed.work / "logs"])


def test_an_edited_copy_falls_back_to_the_packaged_trajectory(installed: Installed) -> None:
    """init-config writes the set; a copy without trajectories/ still has the default trajectory,
    for `--config ABS` and for $RTCONTROL_CONFIG alike."""
    cfg = installed.root / "site-config"
    proc = installed.run("init-config", str(cfg))
    assert proc.returncode == 0, proc.stderr
    assert (cfg / "robot.toml").is_file() and (cfg / "trajectories" / "line_arc.toml").is_file()
    again = installed.run("init-config", str(cfg))
    assert again.returncode == 7 and again.stderr.startswith("rtcontrol init-config: ")
    shutil.rmtree(cfg / "trajectories")
    proc = installed.run("dk-sim", "--config", str(cfg), "--Ts", "0.02", "--methods", "newton")
    assert proc.returncode == 0, proc.stderr
    proc = installed.run("plan", RTCONTROL_CONFIG=str(cfg))
    assert proc.returncode == 0 and "paper spiral + arc" in proc.stdout, proc.stderr


def test_bad_input_fails_before_anything_starts(installed: Installed, tmp_path: Path) -> None:
    work = tmp_path / "w"
    work.mkdir()
    proc = installed.run("demo", "--lockstep", "--trajectory", "/missing.toml", cwd=work)
    assert proc.returncode == 3
    assert proc.stderr.startswith("rtcontrol demo: ") and "/missing.toml" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert list(work.iterdir()) == [], "nothing may be written on bad input"
    proc = installed.run("plan", "--plot", str(work / "png"), cwd=work)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("rtcontrol plan: --plot needs matplotlib, which is not installed: "
                                   "pip install 'rtcontrol[plot]'")
    assert list(work.iterdir()) == []


def test_system_install_from_the_wheel(installed: Installed) -> None:
    root = installed.root / "sysroot"
    proc = installed.run("init-config", "--system", "--root", str(root))
    assert proc.returncode == 0, proc.stderr
    unit = (root / "etc/systemd/system/rtcontrol@.service").read_text()
    assert f"ExecStart={installed.bin / 'rtcontrol'} run --config /etc/rtcontrol --channel %i" in unit
    assert (root / "etc/sysusers.d/rtcontrol.conf").is_file()
    assert (root / "etc/tmpfiles.d/rtcontrol.conf").is_file()
    assert 'interface = "socketcan"' in (root / "etc/rtcontrol/bus.toml").read_text()
    proc = installed.run("check-config", str(root / "etc/rtcontrol"))
    assert proc.returncode == 0, proc.stderr
