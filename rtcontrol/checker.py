"""Trajectory planning and checks in a worker process.

Whatever a command needs planned (a loaded trajectory's text, a `move`, the move to a trajectory's
start) is parsed, planned, checked (workspace, singularity margins, torque feasibility, arm
collisions) and tabulated for the loop (`RefTable`) here, in a worker process with its own
interpreter: the controller process does none of it. Run there, on a thread beside the 2 ms loop,
it held the interpreter lock against the loop: the checks (~0.5 s of pure Python) at every lock
hand-over, and single long C calls for milliseconds each (pickling the trajectory, tabulating it).
What comes back is a ready trajectory of a few flat buffers (numpy arrays, `array('d')`), which
the controller unpickles with a handful of copies, never an object per sample.

The worker runs at normal priority (SCHED_OTHER, nice 10) and dies with its parent (Linux
PR_SET_PDEATHSIG), so a killed controller leaves nothing behind. A worker that dies is replaced
by a new one (the request that was running gets one retry); only when no worker can be started at
all does the work run on the calling thread (`fallback_reason` says why).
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
from dataclasses import dataclass
from typing import Any

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.validate import ConfigError

PR_SET_PDEATHSIG = 1   # include/uapi/linux/prctl.h


def check(params: RobotParams, traj: Any) -> list[Any]:
    """All violations of `traj` for the robot `params` (empty list: the trajectory is usable)."""
    from rtcontrol.core.dynamics import Dynamics  # noqa: PLC0415
    from rtcontrol.core.kinematics import Kinematics  # noqa: PLC0415
    from rtcontrol.core.trajectory_check import check_trajectory  # noqa: PLC0415

    kin = Kinematics(params)
    return check_trajectory(traj, kin, Dynamics(params, kin), params)


@dataclass(frozen=True)
class PlanRequest:
    """What to plan: `kind` "text" (a trajectory file's TOML text, `label` names it), "move" (the
    TOML of a `ctl move`, made by `runtime.manual.move_toml`) or "start" (the move from `hold` to
    `goal` at `move_speed` / `move_rate`, before a trajectory starts)."""

    kind: str
    Ts: float
    text: str = ""
    label: str = ""
    hold: tuple[float, ...] = ()
    goal: tuple[float, ...] = ()
    move_speed: float = 0.0
    move_rate: float = 0.0


@dataclass(frozen=True)
class Planned:
    """A plan's outcome: the checked trajectory with its RefTable built, or why not (`error`: the
    one-line ConfigError text with its key and source; `failure`: any other exception, as
    "TypeName: text"). `pid` is the process that planned it."""

    traj: Any = None
    error: tuple[str, str, str] | None = None
    failure: str = ""
    pid: int = 0


class PlanningFailed(Exception):
    """Planning raised something other than a ConfigError (hostile or odd input), or no worker
    could run it; the text is one line."""


def config_error(text: str, key: str, source: str) -> ConfigError:
    """A ConfigError whose str() is `text` (the worker's own, as it was raised there)."""
    exc = ConfigError.__new__(ConfigError)
    ValueError.__init__(exc, text)
    exc.key, exc.source = key, source
    return exc


def _plan(params: RobotParams, req: PlanRequest) -> Any:
    import tomllib  # noqa: PLC0415
    from pathlib import Path  # noqa: PLC0415

    from rtcontrol.core.trajectory import plan_point_to_point, trajectory_from_dict  # noqa: PLC0415
    from rtcontrol.core.trajectory_check import format_violations  # noqa: PLC0415
    from rtcontrol.runtime.tick import ref_table  # noqa: PLC0415

    if req.kind == "text":
        label = req.label or "<trajectory text>"
        try:
            data = tomllib.loads(req.text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("<syntax>", f"invalid TOML: {exc}", label) from None
        traj = trajectory_from_dict(data, label, req.Ts)
        what, name, source = "trajectory", traj.name or Path(label).name, label
    elif req.kind == "move":
        traj = trajectory_from_dict(tomllib.loads(req.text), "move", req.Ts)
        what, name, source = "move", traj.name or "move", ""
    elif req.kind == "start":
        traj = plan_point_to_point(list(req.hold), list(req.goal), req.Ts, req.move_speed, req.move_rate)
        what, name, source = "move to start", "move to the start pose", ""
    else:
        raise ValueError(f"unknown plan kind {req.kind!r}")
    violations = check(params, traj)
    if violations:
        raise ConfigError(what, format_violations(violations, name), source)
    ref_table(traj)   # the loop's table, built here: the controller only unpickles its buffers
    return traj


def plan(params: RobotParams, req: PlanRequest) -> Planned:
    """Parse, plan, check and tabulate `req` (in the worker process); never raises."""
    try:
        return Planned(traj=_plan(params, req), pid=os.getpid())
    except ConfigError as exc:
        return Planned(error=(str(exc), exc.key, exc.source), pid=os.getpid())
    except Exception as exc:  # noqa: BLE001 - hostile input: one line, not a traceback
        text = " ".join(str(exc).split())
        return Planned(failure=f"{type(exc).__name__}: {text}" if text else type(exc).__name__,
                       pid=os.getpid())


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
    """Imports the worker needs, done once when it starts."""
    import rtcontrol.core.trajectory  # noqa: F401, PLC0415
    import rtcontrol.core.trajectory_check  # noqa: F401, PLC0415
    import rtcontrol.runtime.tick  # noqa: F401, PLC0415

    return os.getpid()


_BROKEN = (BrokenProcessPool, RuntimeError, OSError, EOFError)


class TrajectoryChecker:
    """`plan(request)` and `check(traj)` in a worker process (in_process=False) or on the calling
    thread (in_process=True: lockstep runs, where there is no timing to keep).

    The worker is started on first use or by `warm_up()`. One that dies is replaced on the next
    request (`restarts` counts them); should none be startable, the work runs on the calling
    thread and `fallback_reason` says why (the result is the same, only the loop's timing
    suffers).
    """

    def __init__(self, params: RobotParams, in_process: bool = False) -> None:
        self.params = params
        self.in_process = in_process
        self.fallback_reason = ""
        self.restarts = 0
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
        """Start the worker now (in the background), so the first request does not wait for it."""
        pool = self._get_pool()
        if pool is not None and self._warm is None:
            try:
                self._warm = pool.submit(_warm)
            except _BROKEN as exc:
                self._fall_back(f"checker process unusable: {exc}")

    @property
    def worker_pid(self) -> int | None:
        w = self._warm
        if w is None or not w.done() or w.exception() is not None:
            return None
        return w.result()

    def _restart(self) -> None:
        """Drop a broken pool; the next request starts a new worker (and warms it)."""
        with self._lock:
            pool, self._pool, self._warm = self._pool, None, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
        self.restarts += 1
        self.warm_up()

    def _run(self, fn: Any, arg: Any) -> Any:
        """fn(params, arg) in the worker; a dead worker is replaced and the call tried once more.
        Returns (True, result) or (False, why) when even the new worker failed."""
        why = ""
        for _attempt in range(2):
            pool = self._get_pool()
            if pool is None:      # no worker can be started: the calling thread (see fallback_reason)
                return True, fn(self.params, arg)
            try:
                return True, pool.submit(fn, self.params, arg).result()
            except _BROKEN as exc:
                why = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
                self._restart()
        return False, why

    def plan(self, req: PlanRequest) -> Planned:
        """Plan, check and tabulate `req` off this process (see `plan`); never raises."""
        ok, out = self._run(plan, req)
        if not ok:
            return Planned(failure=f"the planning process failed twice ({out})")
        return out

    def check(self, traj: Any) -> list[Any]:
        ok, out = self._run(check, traj)
        if not ok:   # the trajectory itself kills workers: no verdict from a worker, decide here
            self._fall_back(f"checker process failed: {out}")
            return check(self.params, traj)
        return out

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
