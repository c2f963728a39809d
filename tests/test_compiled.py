"""The compiled hot path (mypyc) against the pure-Python reference.

`tools/build-compiled --out DIR` compiles the per-cycle modules of a copy of the package into
DIR (the checkout stays pure). The same scripted lockstep run (commands at cycles the run fixes
itself, rtcontrol.scripted_run) is made once with the checkout's pure modules and once with the
compiled copy, each in its own process; every record field that does not come from the wall
clock must be bit-identical (same IEEE operations in both: the C code is built with
-ffp-contract=off, so no multiply-add is fused). Then each log is re-run through the other
build's tick (`replay --rerun`).

Building needs a C compiler and the Python headers. Without them the tests are skipped with that
reason, unless RTCONTROL_REQUIRE_COMPILED=1 (CI sets it), which turns a missing compiler into a
failure. RTCONTROL_COMPILED_DIR=DIR uses a copy built before with `tools/build-compiled --out DIR`.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.compiled import HOT_MODULES
from rtcontrol.runtime.record import RECORD_DTYPE
from rtcontrol.runtime.replay import read_log
from rtcontrol.scripted_run import WALL_FIELDS

ROOT = Path(__file__).resolve().parents[1]
REQUIRED = os.environ.get("RTCONTROL_REQUIRE_COMPILED", "") == "1"
CONTROLLERS = ("p", "pd_ff", "predictive")


def _have_compiler() -> bool:
    include = Path(sysconfig.get_paths()["include"]) / "Python.h"
    return (shutil.which("cc") or shutil.which("gcc")) is not None and include.is_file()


@pytest.fixture(scope="module")
def compiled_dir(tmp_path_factory):
    prebuilt = os.environ.get("RTCONTROL_COMPILED_DIR")
    if prebuilt:   # a copy already built with tools/build-compiled --out (saves the build)
        return Path(prebuilt)
    if not _have_compiler():
        msg = "no C compiler or Python headers: the compiled hot path cannot be built here"
        if REQUIRED:
            pytest.fail(msg + " (RTCONTROL_REQUIRE_COMPILED=1)")
        pytest.skip(msg)
    out = tmp_path_factory.mktemp("compiled")
    r = subprocess.run([sys.executable, str(ROOT / "tools/build-compiled"), "--out", str(out)],
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def _env(compiled_dir: Path | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RTCONTROL_PURE")}
    if compiled_dir is None:
        env["RTCONTROL_PURE"] = "1"     # the reference, even where a build sits in the checkout
    else:
        env["PYTHONPATH"] = str(compiled_dir)
    return env


def _rtcontrol(compiled_dir: Path | None, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, cwd=cwd,
                          env=_env(compiled_dir), timeout=1800)


def test_version_says_which_modules_run(compiled_dir, tmp_path):
    out = _rtcontrol(compiled_dir, "rtcontrol", "--version", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert f"compiled (mypyc): all {len(HOT_MODULES)} hot modules" in out.stdout
    for name in HOT_MODULES:
        assert f"{name}: compiled" in out.stdout
    env = {**_env(compiled_dir), "RTCONTROL_PURE": "1"}
    pure = subprocess.run([sys.executable, "-m", "rtcontrol", "--version"], capture_output=True,
                          text=True, cwd=tmp_path, env=env, timeout=600)
    assert "hot path: pure Python" in pure.stdout
    assert all(f"{name}: pure" in pure.stdout for name in HOT_MODULES)


@pytest.fixture(scope="module")
def run_pair(compiled_dir, tmp_path_factory):
    """controller -> (pure log, compiled log) of the same scripted lockstep run."""
    logs: dict[str, tuple[Path, Path]] = {}

    def get(controller: str) -> tuple[Path, Path]:
        if controller not in logs:
            pair = []
            for kind, cdir in (("pure", None), ("compiled", compiled_dir)):
                d = tmp_path_factory.mktemp(f"{controller}-{kind}")
                r = _rtcontrol(cdir, "rtcontrol.scripted_run", "--log-dir", str(d), "--controller",
                               controller, cwd=d)
                assert r.returncode == 0, r.stdout + r.stderr
                pair.append(Path(r.stdout.strip().splitlines()[-1]))
            logs[controller] = (pair[0], pair[1])
        return logs[controller]
    return get


def _from_enable(recs: np.ndarray) -> np.ndarray:
    (enables,) = np.nonzero(recs["command"] == 1)
    assert recs["command"][int(enables[0]) - 1] == 8, "LOAD did not come right before ENABLE"
    return recs[int(enables[0]):]


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.slow
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_compiled_and_pure_runs_write_identical_records(run_pair, controller):
    pure_log, comp_log = run_pair(controller)
    pure, comp = read_log(pure_log), read_log(comp_log)
    assert "pure Python" in pure.metadata["rtcontrol"]["hot_path"]
    assert "compiled (mypyc): all" in comp.metadata["rtcontrol"]["hot_path"]
    # from the ENABLE on (the script issues LOAD at the first answered cycle and ENABLE at the
    # next; how many SYNCs the emulator misses while it starts up varies from run to run, and
    # with it the count of cycles spent IDLE before)
    a, b = _from_enable(pure.records), _from_enable(comp.records)
    assert len(a) == len(b) > 2000
    assert (a["state"] == 3).sum() > 1000, "the trajectory was not followed"
    # the fake clock starts at the real time of the start-up; intervals must agree
    assert _same_bits(np.diff(a["t_ns"]), np.diff(b["t_ns"]))
    different = [name for name in RECORD_DTYPE.names if name not in WALL_FIELDS
                 and not _same_bits(np.ascontiguousarray(a[name]), np.ascontiguousarray(b[name]))]
    assert not different, f"fields that differ between compiled and pure: {different}"


@pytest.mark.slow
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_rerun_across_builds_is_bit_identical(run_pair, compiled_dir, controller, tmp_path):
    pure_log, comp_log = run_pair(controller)
    for log, cdir in ((pure_log, compiled_dir), (comp_log, None)):
        r = _rtcontrol(cdir, "rtcontrol", "replay", "--rerun", "--no-progress", str(log), cwd=tmp_path)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "bit-identical" in r.stdout


def _run_script(text: str, compiled_dir: Path | None, tmp_path: Path) -> subprocess.CompletedProcess:
    """`text` as a script of its own (a __main__ the worker processes can import) with one build."""
    script = tmp_path / "script.py"
    script.write_text(text)
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path,
                          env=_env(compiled_dir), timeout=600)


def test_field_packer_writes_structs_bytes_compiled(compiled_dir, tmp_path):
    # the log push's native field-by-field packer against one struct call, run where its writes are
    # native calls on unboxed values (pure Python, the same file runs in the host suite)
    env = {**_env(compiled_dir), "RTCONTROL_EXPECT_COMPILED": "1"}
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        str(ROOT / "tests" / "test_field_packer.py")],
                       capture_output=True, text=True, cwd=tmp_path, env=env, timeout=900)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert " passed" in r.stdout and "skipped" not in r.stdout, r.stdout[-2000:]


_CHECK_IN_WORKER = """
import pickle
from rtcontrol.checker import TrajectoryChecker
from rtcontrol.config import load_config_dir
from rtcontrol.configdir import packaged_dir
from rtcontrol.trajectory_file import load_trajectory

if __name__ == "__main__":
    cfg = load_config_dir(packaged_dir())
    assert pickle.loads(pickle.dumps(cfg.robot)) == cfg.robot
    checker = TrajectoryChecker(cfg.robot)
    traj = load_trajectory(packaged_dir() / "trajectories" / "paper_spiral_arc.toml")
    print(len(checker.check(traj)), "worker" if checker.fallback_reason == "" else checker.fallback_reason)
    checker.close()
"""


@pytest.mark.parametrize("build", ("pure", "compiled"))
def test_trajectory_check_runs_in_its_worker_process(compiled_dir, build, tmp_path):
    # the robot's parameters cross a process boundary (pickle); compiled frozen dataclasses need
    # their own __reduce__, without which the check silently fell back into the loop's process
    r = _run_script(_CHECK_IN_WORKER, compiled_dir if build == "compiled" else None, tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.split() == ["0", "worker"], r.stdout + r.stderr


_PLAN_IN_WORKER = """
import os
import pickle
from rtcontrol.checker import PlanRequest, TrajectoryChecker, plan
from rtcontrol.config import load_config_dir
from rtcontrol.configdir import packaged_dir
from rtcontrol.runtime.tick import ref_table

if __name__ == "__main__":
    cfg = load_config_dir(packaged_dir())
    text = (packaged_dir() / "trajectories" / "paper_spiral_arc.toml").read_text()
    req = PlanRequest("text", 0.002, text, "paper_spiral_arc.toml")
    checker = TrajectoryChecker(cfg.robot)
    out = checker.plan(req)
    assert out.error is None and out.failure == "", (out.error, out.failure)
    assert checker.fallback_reason == "", checker.fallback_reason
    here = plan(cfg.robot, req)         # the same plan in this process, as the reference
    a, b = ref_table(out.traj), ref_table(here.traj)
    same = [bytes(getattr(a, k)) == bytes(getattr(b, k)) for k in ("X", "Xd", "Xdd")]
    same += [a.window(k * 0.002, 25) == b.window(k * 0.002, 25) for k in (0, 400, a.n - 5)]
    same += [getattr(a, k) == getattr(b, k) for k in ("Ts", "n", "duration", "start", "end")]
    again = pickle.loads(pickle.dumps(a))
    same.append(bytes(again.X) == bytes(a.X) and again.end == a.end and again.n == a.n)
    print("worker" if out.pid not in (0, os.getpid()) else "here", all(same), a.n)
    checker.close()
"""


@pytest.mark.parametrize("build", ("pure", "compiled"))
def test_a_trajectory_planned_in_the_worker_reaches_the_controller(compiled_dir, build, tmp_path):
    # load / move / the move to a start are planned and tabulated in the worker process, and the
    # RefTable comes back pickled: compiled (a native class) it once could not be unpickled, and
    # every load of a compiled install failed
    r = _run_script(_PLAN_IN_WORKER, compiled_dir if build == "compiled" else None, tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    where, same, n = r.stdout.split()
    assert (where, same) == ("worker", "True") and int(n) > 1000, r.stdout + r.stderr
