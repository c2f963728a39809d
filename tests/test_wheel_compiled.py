"""The opt-in compiled install: `RTCONTROL_COMPILE=1 pip install .` (or pip wheel) compiles the
hot modules with mypyc; the installed package runs them compiled. Without a C compiler the same
switch gives exactly the pure wheel. Built from a copy of the source tree (as tests/test_wheel.py
does), dependencies and the build backend's requirements from its wheelhouse."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest
from test_wheel import BUILD_BACKEND, IGNORE, REPO, offline_or_fill

from rtcontrol.compiled import GROUP_NAME, HOT_MODULES

pytestmark = pytest.mark.slow

REQUIRED = os.environ.get("RTCONTROL_REQUIRE_COMPILED", "") == "1"
MYPYC = "mypy>=1.10"   # tools/build_backend.py adds it to the build requirements


def _have_compiler() -> bool:
    import sysconfig

    include = Path(sysconfig.get_paths()["include"]) / "Python.h"
    return (shutil.which("cc") or shutil.which("gcc")) is not None and include.is_file()


def _build(tmp: Path, name: str, **env: str) -> Path:
    src = tmp / f"src-{name}"
    shutil.copytree(REPO, src, symlinks=True, ignore=IGNORE)
    out = tmp / f"dist-{name}"
    with pytest.MonkeyPatch.context() as mp:
        for k in ("RTCONTROL_COMPILE", "CC"):
            mp.delenv(k, raising=False)
        for k, v in env.items():
            mp.setenv(k, v)
        offline_or_fill(Path(sys.executable), ["wheel", "--no-deps", "-q", "-w", str(out), str(src)],
                        [BUILD_BACKEND, MYPYC])
    (wheel,) = out.glob("rtcontrol-*.whl")
    return wheel


def _extension_modules(wheel: Path) -> set[str]:
    with zipfile.ZipFile(wheel) as whl:
        return {n.split(".", 1)[0].replace("/", ".") for n in whl.namelist() if n.endswith(".so")}


def test_compile_switch_builds_and_installs_the_compiled_hot_path(tmp_path: Path) -> None:
    if not _have_compiler():
        if REQUIRED:
            pytest.fail("no C compiler or Python headers (RTCONTROL_REQUIRE_COMPILED=1)")
        pytest.skip("no C compiler or Python headers: nothing to compile with")
    wheel = _build(tmp_path, "compiled", RTCONTROL_COMPILE="1")
    assert _extension_modules(wheel) == {*HOT_MODULES, GROUP_NAME + "__mypyc"}
    assert "-py3-none-any" not in wheel.name          # a platform wheel
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True, system_site_packages=False, clear=True).create(env_dir)
    offline_or_fill(env_dir / "bin" / "python", ["install", "-q", str(wheel)], [str(wheel)])
    empty = tmp_path / "empty"
    empty.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RTCONTROL_PURE", "VIRTUAL_ENV")}
    out = subprocess.run([str(env_dir / "bin" / "rtcontrol"), "--version"], cwd=empty, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert f"compiled (mypyc): all {len(HOT_MODULES)} hot modules" in out.stdout
    # the reference stays selectable in the compiled install
    pure = subprocess.run([str(env_dir / "bin" / "rtcontrol"), "--version"], cwd=empty,
                          env={**env, "RTCONTROL_PURE": "1"}, capture_output=True, text=True, timeout=600)
    assert "hot path: pure Python" in pure.stdout, pure.stdout + pure.stderr


def test_compile_switch_without_a_compiler_gives_the_pure_wheel(tmp_path: Path) -> None:
    plain = _build(tmp_path, "plain")
    fallback = _build(tmp_path, "no-cc", RTCONTROL_COMPILE="1", CC=str(tmp_path / "no-such-cc"))
    assert fallback.name == plain.name and plain.name.endswith("-py3-none-any.whl")
    with zipfile.ZipFile(plain) as a, zipfile.ZipFile(fallback) as b:
        assert sorted(a.namelist()) == sorted(b.namelist())
    assert not _extension_modules(fallback)
