"""Trajectory checks in a worker process.

Checking a trajectory (workspace, singularity margins, torque feasibility, arm collisions) is
~0.5 s of pure Python. Run on a thread of the controller process it holds the GIL against the
2 ms loop, which then wakes late at every GIL hand-over: a `load` while the robot holds its pose
cost hundreds of overruns. A worker process has its own interpreter, so the loop never waits for
it; only pickling the trajectory (a few ms) happens here.

The worker runs at normal priority (SCHED_OTHER, nice 10) and dies with its parent (Linux
PR_SET_PDEATHSIG), so a killed controller leaves nothing behind.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from rtcontrol.core.geometry import RobotParams

PR_SET_PDEATHSIG = 1   # include/uapi/linux/prctl.h


def check(params: RobotParams, traj: Any) -> list[Any]:
    """All violations of `traj` for the robot `params` (empty list: the trajectory is usable)."""
    from rtcontrol.core.dynamics import Dynamics  # noqa: PLC0415
    from rtcontrol.core.kinematics import Kinematics  # noqa: PLC0415
    from rtcontrol.core.trajectory_check import check_trajectory  # noqa: PLC0415

    kin = Kinematics(params)
    return check_trajectory(traj, kin, Dynamics(params, kin), params)


def _worker_init() -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1:          # the parent died before prctl took effect
        os._exit(0)
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.nice(10)
    except (OSError, AttributeError):
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the parent stops us, in order


def _warm() -> int:
    """Imports the checker needs, done once when the worker starts."""
    import rtcontrol.core.trajectory_check  # noqa: F401, PLC0415

    return os.getpid()


class TrajectoryChecker:
    """`check(traj)` in a worker process (in_process=False) or on the calling thread.

    The worker is started on first use or by `warm_up()`; should it be impossible to start or
    die, the check runs on the calling thread instead and `fallback_reason` says why (the result
    is the same, only the loop's timing suffers).
    """

    def __init__(self, params: RobotParams, in_process: bool = False) -> None:
        self.params = params
        self.in_process = in_process
        self.fallback_reason = ""
        self._pool: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._warm: Future[int] | None = None

    def _get_pool(self) -> ProcessPoolExecutor | None:
        with self._lock:
            if self._pool is None and not self.in_process:
                try:
                    # spawn: a fork of this multi-threaded process could inherit held locks
                    self._pool = ProcessPoolExecutor(max_workers=1, initializer=_worker_init,
                                                     mp_context=multiprocessing.get_context("spawn"))
                except (OSError, ValueError) as exc:
                    self._fall_back(f"cannot start the checker process: {exc}")
            return self._pool

    def _fall_back(self, why: str) -> None:
        self.in_process = True
        self.fallback_reason = why
        print(f"rtcontrol: trajectory checks run in the controller process: {why}", file=sys.stderr)

    def warm_up(self) -> None:
        """Start the worker now (in the background), so the first check does not wait for it."""
        pool = self._get_pool()
        if pool is not None and self._warm is None:
            try:
                self._warm = pool.submit(_warm)
            except (BrokenProcessPool, RuntimeError, OSError) as exc:
                self._fall_back(f"checker process unusable: {exc}")

    @property
    def worker_pid(self) -> int | None:
        w = self._warm
        if w is None or not w.done() or w.exception() is not None:
            return None
        return w.result()

    def check(self, traj: Any) -> list[Any]:
        pool = self._get_pool()
        if pool is not None:
            try:
                return pool.submit(check, self.params, traj).result()
            except (BrokenProcessPool, RuntimeError, OSError) as exc:
                self._fall_back(f"checker process failed: {exc!r}")
                self.close()
        return check(self.params, traj)

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
