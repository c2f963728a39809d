"""Trajectory checks in a worker process: same verdict as on the calling thread, a real separate
process that dies with its parent, and a new worker when the worker is gone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import tomllib
from pathlib import Path

import pytest

from rtcontrol.checker import TrajectoryChecker, check
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.trajectory import trajectory_from_dict
from rtcontrol.trajectory_file import load_trajectory

ROOT = Path(__file__).resolve().parents[1]
TS = 0.002


@pytest.fixture(scope="module")
def params() -> RobotParams:
    with open(ROOT / "configs" / "robot.toml", "rb") as f:
        return RobotParams.from_dict(tomllib.load(f))


def outside_workspace():
    # x = 0.15 m is beyond the default box (|x| <= 0.1 m)
    return trajectory_from_dict({"start": [0.0, 0.0, 0.0], "segments": [
        {"type": "line", "to": [0.15, 0.0], "duration": 1.0}]}, "out", TS)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead for our purpose
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[1].split()[0] != "Z"
    except OSError:
        return False


def wait_for(pred, timeout: float = 30.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_worker_gives_the_same_verdict_as_the_calling_thread(params):
    paper = load_trajectory(ROOT / "configs/trajectories/paper_spiral_arc.toml", TS)
    bad = outside_workspace()
    checker = TrajectoryChecker(params)
    try:
        checker.warm_up()
        assert checker.check(paper) == []
        got = checker.check(bad)
        assert got == check(params, bad) and got
        assert any(v.kind == "workspace" for v in got)
        pid = checker.worker_pid
        assert pid is not None and pid != os.getpid() and alive(pid)
        assert not checker.in_process and checker.fallback_reason == ""
    finally:
        checker.close()
    assert wait_for(lambda: not alive(pid))


def test_a_killed_worker_is_replaced_not_run_on_the_calling_thread(params):
    checker = TrajectoryChecker(params)
    try:
        checker.warm_up()
        assert wait_for(lambda: checker.worker_pid is not None)
        first = checker.worker_pid
        os.kill(first, signal.SIGKILL)
        got = checker.check(outside_workspace())
        assert any(v.kind == "workspace" for v in got)
        assert not checker.in_process and checker.fallback_reason == "" and checker.restarts == 1
        assert wait_for(lambda: checker.worker_pid is not None)
        assert checker.worker_pid not in (first, os.getpid()) and alive(checker.worker_pid)
    finally:
        checker.close()


def test_the_worker_dies_with_its_parent(tmp_path, params):
    # a real parent process that is SIGKILLed: nothing may stay behind (PR_SET_PDEATHSIG)
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent(f"""
        import sys, time, tomllib
        from rtcontrol.checker import TrajectoryChecker
        from rtcontrol.core.geometry import RobotParams
        if __name__ == "__main__":
            with open({str(ROOT / "configs" / "robot.toml")!r}, "rb") as f:
                params = RobotParams.from_dict(tomllib.load(f))
            c = TrajectoryChecker(params)
            c.warm_up()
            while c.worker_pid is None:
                time.sleep(0.02)
            print(c.worker_pid, flush=True)
            time.sleep(600)
    """))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        worker = int(proc.stdout.readline())
        assert alive(worker)
        proc.kill()
        proc.wait(10)
        assert wait_for(lambda: not alive(worker)), "checker worker outlived its killed parent"
    finally:
        if proc.poll() is None:
            proc.kill()


def test_in_process_mode_starts_no_worker(params):
    checker = TrajectoryChecker(params, in_process=True)
    checker.warm_up()
    assert any(v.kind == "workspace" for v in checker.check(outside_workspace()))
    assert checker.worker_pid is None
    checker.close()
