"""The console script pins BLAS to one thread before numpy loads (a thread pool would compete
with the loop for the controller PC's cores); an operator's own setting is kept."""

from __future__ import annotations

import os
import subprocess
import sys

PROBE = ("import rtcontrol.cli, os, numpy; "
         "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'])")


def _run(env: dict[str, str]) -> str:
    return subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                          check=True, timeout=120).stdout.split()


def test_one_blas_thread_by_default():
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    assert _run(env) == ["1", "1"]


def test_an_operators_setting_wins():
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["OPENBLAS_NUM_THREADS"] = "2"
    assert _run(env) == ["2", "1"]

