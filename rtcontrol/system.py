"""The assembled controller: bus, drives, tick, loop, log (cf. ros2_control's controller manager).

`System` wires the pieces together in the order of design.md 3 and owns their lifetimes:

    system = System.from_config_dir("configs", emulator=True)
    system.start()                 # bus up, drives configured (not enabled), log open, loop running
    system.loop.submit(Command.ENABLE)
    system.loop.submit(Command.LOAD, system.load_trajectory("configs/trajectories/x.toml"))
    system.loop.submit(Command.START, system.start_arg())   # with the checked move to the start
    ...
    system.shutdown()              # staged safe stop, drives off, log closed

Planning, checking and tabulating a trajectory (a load, a move, the move to a start) run in the
worker process of `checker`: this process, which runs the loop thread, only unpickles the result
(a few flat buffers) and logs the text.

With `emulator=True` four emulated drives run in this process on python-can's virtual bus (tests,
demo); `lockstep=True` additionally replaces the deadline wait by a barrier on the emulator and
the monotonic clock by a fake one, so runs do not depend on the machine's timing (design.md 9).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from rtcontrol import __version__
from rtcontrol.checker import PlanningFailed, PlanRequest, TrajectoryChecker, config_error
from rtcontrol.config import AppConfig, load_config_dir
from rtcontrol.core.validate import ConfigError
from rtcontrol.drivers.bus import open_bus
from rtcontrol.drivers.master import DriveMaster
from rtcontrol.runtime.events import Command, Reason
from rtcontrol.runtime.log_schema import jsonable
from rtcontrol.runtime.loop import FakeClock, Loop, MonotonicClock, RealtimeSettings
from rtcontrol.runtime.tick import Tick

# With the emulator answered inline, the loop's switch interval while it sleeps (Loop._run): a
# thread holding the interpreter lock when the loop wakes keeps it at most about this long.
# Measured at 1 ms (docs/performance.md): lateness p99 ~130 us, a third of the overruns of 200 us
INLINE_ASLEEP_SWITCH_S = 50e-6
LOCKSTEP_WRITER_WAIT_S = 30.0   # a lockstep loop waits this long for the log writer, then drops


class LockstepClock(FakeClock):
    """Real monotonic time until the loop starts, then time that advances only by the loop's
    sleeps: start-up (SDO, NMT) runs on real timeouts, the cyclic part in lockstep."""

    def __init__(self) -> None:
        super().__init__(time.monotonic_ns())
        self.free = True

    def now_ns(self) -> int:
        # read before the check: a reader preempted across freeze() then gets a time at or before
        # the frozen one, never real time ahead of the lockstep clock
        real = time.monotonic_ns()
        if self.free:
            return real
        return self.t

    def freeze(self) -> None:
        self.t = time.monotonic_ns()
        self.free = False


class System:
    def __init__(self, app: AppConfig, *, emulator: bool = False, log_dir: str | Path | None = None,
                 lockstep: bool = False, record: bool = True,
                 wrap_transport: Callable[[Any], Any] | None = None,
                 emulator_config: dict[str, Any] | None = None,
                 realtime: RealtimeSettings | None = None,
                 controller: str | None = None, channel: str | None = None,
                 drive_profile: str | None = None, live: str | None = None) -> None:
        if channel is not None and channel != app.bus.channel:
            # one unit instance per CAN interface (rtcontrol@can0): the instance names the channel
            app = replace(app, bus=replace(app.bus, channel=channel))
        if drive_profile is not None:
            # every node described by this drive profile (and the emulator impersonating it)
            from dataclasses import replace as _replace  # noqa: PLC0415

            app = _replace(app, bus=app.bus.with_profile(drive_profile))
            emu_cfg = dict(emulator_config if emulator_config is not None else (app.emulator or {}))
            emu_cfg["drive"] = {**emu_cfg.get("drive", {}), "profile": drive_profile}
            emulator_config = emu_cfg
        self.app = app
        self.emulator_in_process = emulator
        if emulator and app.bus.interface != "virtual":
            raise ConfigError("bus.interface", f"the in-process emulator needs interface = \"virtual\", "
                              f"bus.toml names {app.bus.interface!r} (a real bus)", "bus.toml")
        if lockstep and not emulator:
            raise ValueError("lockstep needs the in-process emulator")
        self.lockstep = lockstep
        if live is not None:
            from rtcontrol.runtime.live import LiveError, parse_address  # noqa: PLC0415

            try:
                parse_address(live)
            except LiveError as exc:
                raise ConfigError("--live", str(exc).removeprefix("live: ")) from None
        self.live = live            # "[HOST:]PORT": the log writer serves the channels live
        self.log_dir = Path(log_dir) if log_dir is not None else app.service.log.directory
        self.record = record
        self.wrap_transport = wrap_transport
        self.emulator_config = emulator_config if emulator_config is not None else (app.emulator or {})
        self.realtime = realtime
        ctl = app.controller
        if controller is not None and controller != ctl.controller:
            ctl = replace(ctl, controller=controller)
        self.controller_config = ctl
        self.bus: Any = None
        self.bus_info: Any = None
        self.emulator: Any = None
        self.master: DriveMaster | None = None
        self.transport: Any = None
        self.recorder: Any = None
        self.tick: Tick | None = None
        self.loop: Loop | None = None
        self.thread: threading.Thread | None = None
        self.script: Any = None   # Loop.script, installed before the loop's first cycle
        self.startup_report: Any = None
        self.clock: Any = None
        # checks of loaded trajectories: in a worker process while the loop runs in real time
        # (they would hold the interpreter lock against it), inline in lockstep (no timing to keep)
        self.checker = TrajectoryChecker(app.robot, in_process=lockstep)
        self.last_planner_pid = 0   # the process that planned the last trajectory handed over
        self._shutdown_lock = threading.Lock()
        self._shut = False
        self.shutdown_problems: list[str] = []

    @classmethod
    def from_config_dir(cls, config_dir: str | Path, **kwargs: Any) -> System:
        return cls(load_config_dir(config_dir), **kwargs)

    # -- metadata for the log -----------------------------------------------------------------
    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        app = self.app
        meta = {
            "config": dict(app.texts),
            "rtcontrol": {"version": __version__, "config_hash": app.hash,
                          "config_dir": str(app.directory.resolve()),
                          "controller": self.controller_config.controller,
                          "predictive_algorithm": _predictive_algorithm(),
                          "estimator": self.controller_config.estimator,
                          "emulator_in_process": str(self.emulator_in_process).lower(),
                          "lockstep": str(self.lockstep).lower(),
                          **_build_metadata()},
        }
        if self.controller_config is not app.controller:
            # the controller choice was overridden: log the effective controller.toml
            meta["config"]["controller.toml"] = _override_controller(app.texts["controller.toml"],
                                                                     self.controller_config.controller)
        if self.bus_info is not None:
            meta["bus"] = jsonable(self.bus_info.as_dict())      # the log stores every value as JSON
        if self.startup_report is not None:
            meta["drives"] = jsonable(self.startup_report.as_dict())
        return meta

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        """Bus up, emulator (if any), drive start-up, log, loop thread. Drives stay disabled."""
        app = self.app
        self.clock = LockstepClock() if self.lockstep else MonotonicClock(app.service.spin_us * 1000)
        self.checker.warm_up()   # its imports run while the drives start up
        self.bus, self.bus_info = open_bus(app.bus)
        try:
            if self.emulator_in_process:
                self._start_emulator()
            self.master = DriveMaster(self.bus, app.bus, app.robot, self.bus_info)
            self.startup_report = self.master.startup()
            barrier = None
            emu = self.emulator
            if self.lockstep:
                deadline = app.bus.feedback_deadline_ns
                lock_clock = self.clock

                def barrier(k: int) -> None:
                    if not emu.wait_answered(k, 10.0):
                        raise RuntimeError(f"emulator did not answer SYNC {k} within 10 s")
                    # answers the drives send before the feedback deadline arrive in this cycle
                    emu.serve_due(lock_clock.now_ns() + deadline)
                    rec = self.recorder
                    if rec is not None:
                        # a lockstep run outruns the log writer of a busy machine: wait for
                        # it rather than drop records (a writer gone or stuck drops, as live)
                        rec.wait_for_room(LOCKSTEP_WRITER_WAIT_S)
            elif emu is not None:
                # Real time with the emulator in this process: it answers each SYNC inside the
                # loop thread (its thread would trade the interpreter lock with the loop on every
                # frame); the drives' response time is then the emulator's compute time.
                emu.go_inline()

                def barrier(k: int) -> None:
                    emu.pump(k, 0.05)
            options: dict[str, Any] = {}
            if self.lockstep:
                # the emulator stamps its frames on the fake clock: attribute them on it too
                clock = self.clock
                options["frame_clock"] = lambda: clock.now_ns() * 1e-9
            transport = self.master.transport(barrier=barrier, **options)
            self.transport = self.wrap_transport(transport) if self.wrap_transport else transport
            self.tick = Tick(app.robot, self.controller_config)
            if self.record:
                self._start_recorder()
            rt = self.realtime if self.realtime is not None else (
                RealtimeSettings(freeze_gc=False, switch_interval_s=0.0) if self.lockstep
                else app.service.realtime)
            inline = emu is not None and not self.lockstep
            if inline and rt.switch_interval_s and not rt.cycle_switch_interval_s:
                # the inline emulator's cycle never waits outside the interpreter: the other
                # threads of this process wait for the loop's cycle, the loop only briefly for them
                rt = replace(rt, switch_interval_s=min(rt.switch_interval_s, INLINE_ASLEEP_SWITCH_S),
                             cycle_switch_interval_s=app.bus.period_ns * 1e-9)
            truth = self.emulator.true_pose if self.emulator is not None else None
            self.loop = Loop(self.tick, self.transport, self.clock, app.bus.period_ns,
                             app.bus.feedback_deadline_ns, self.recorder, rt, truth=truth)
            self.loop.script = self.script
            if self.lockstep:
                self.clock.freeze()
            self.thread = threading.Thread(target=self._run_loop, name="rtcontrol-loop", daemon=True)
            self.thread.start()
        except BaseException:
            self._teardown()
            raise

    def _run_loop(self) -> None:
        assert self.loop is not None
        try:
            self.loop.run()
        except BaseException as exc:  # a crash in the loop must still leave the drives off
            self.loop.exit_reason = f"loop crashed: {type(exc).__name__}: {exc}"
            raise

    def _start_emulator(self) -> None:
        import can  # noqa: PLC0415

        from rtcontrol.drivers.emulator import Emulator, EmulatorConfig  # noqa: PLC0415

        channel = self.app.bus.channel
        cfg = EmulatorConfig.from_dict(self.emulator_config, str(self.app.directory / "emulator.toml"))
        self.emulator = Emulator.from_config(
            self.app.robot, cfg, lambda: can.Bus(interface="virtual", channel=channel),
            clock=self.clock.now_ns if self.lockstep else None,
            tx_stamps="clock" if self.lockstep else None)
        self.emulator.start()

    def _start_recorder(self) -> None:
        from rtcontrol.runtime.recorder import LiveServeError, Recorder, RecorderConfig  # noqa: PLC0415

        lg = self.app.service.log
        self.log_dir.mkdir(parents=True, exist_ok=True)
        cfg = RecorderConfig(directory=self.log_dir, prefix=lg.prefix,
                             period_s=self.controller_config.period_s, ring_s=lg.ring_s,
                             chunk_s=lg.chunk_s, rotate_s=lg.rotate_s, rotate_bytes=lg.rotate_bytes,
                             max_total_bytes=lg.max_total_bytes, scene_hz=lg.scene_hz,
                             live=self.live, live_hz=lg.live_hz,
                             start_timeout_s=lg.writer_start_timeout_s)
        self.recorder = Recorder(cfg, self.metadata, emulator_in_process=self.emulator_in_process)
        try:
            self.recorder.start()
        except LiveServeError as exc:
            self.recorder.close()
            self.recorder = None
            raise ConfigError("--live", str(exc).removeprefix("live: ")) from None

    def load_trajectory(self, path: str | Path) -> tuple[Any, int]:
        """Read a trajectory file and plan, check and tabulate it in the worker process of
        `checker`; the result is what `loop.submit(Command.LOAD, ...)` takes. Raises ConfigError
        naming the problem (PlanningFailed for any other failure of the planning)."""
        from rtcontrol.trajectory_file import read_trajectory_toml  # noqa: PLC0415

        _, text = read_trajectory_toml(path)
        return self._plan_logged(PlanRequest("text", self.controller_config.period_s, text, str(path)))

    def load_trajectory_text(self, text: str, name: str = "") -> tuple[Any, int]:
        """As `load_trajectory`, from the text of a file a client read (the daemon never opens an
        operator's path); `name` only labels messages. The TOML is parsed in the worker too."""
        return self._plan_logged(PlanRequest("text", self.controller_config.period_s, text, name))

    def _planned(self, req: PlanRequest) -> Any:
        """The worker's checked, tabulated trajectory for `req`, or its one-line error raised."""
        out = self.checker.plan(req)
        if out.error is not None:
            raise config_error(*out.error)
        if out.failure:
            raise PlanningFailed(out.failure)
        self.last_planner_pid = out.pid
        return out.traj

    def _plan_logged(self, req: PlanRequest) -> tuple[Any, int]:
        traj = self._planned(req)
        text_id = self.recorder.attach_text("trajectory", req.text) if self.recorder is not None else 0
        return traj, text_id

    def move_to(self, target: Any) -> tuple[Any, int]:
        """`ctl move`: the straight move from the held pose to `target` (x, y, psi) at the
        configured move speeds, as a trajectory: planned and checked like a loaded one (workspace,
        reach, singularities, torques, collisions) in the worker process, its text logged. What
        `loop.submit(Command.LOAD, ...)` takes. Raises ConfigError with the reason."""
        from rtcontrol.runtime.manual import move_toml  # noqa: PLC0415

        if self.loop is None:
            raise ConfigError("move", "the control loop is not running")
        hold = [float(v) for v in self.loop.io.x_hold]
        goal = [float(v) for v in target]
        if not all(math.isfinite(v) for v in hold):
            raise ConfigError("move", "no pose is held (enable first)")
        if math.hypot(goal[0] - hold[0], goal[1] - hold[1]) < 1e-9 and abs(goal[2] - hold[2]) < 1e-9:
            raise ConfigError("move", "the robot already holds that pose")
        ctl = self.controller_config
        text = move_toml(hold, goal, ctl.move_speed, ctl.move_rate)
        return self._plan_logged(PlanRequest("move", ctl.period_s, text))

    def start_arg(self) -> Any:
        """What `loop.submit(Command.START, ...)` takes: the move from the held pose to the loaded
        trajectory's start, planned and checked in the worker process, or None when the robot
        already holds the start pose. Raises ConfigError when the move is not feasible."""
        tick, loop = self.tick, self.loop
        if tick is None or loop is None or tick.s.loaded is None:
            return None
        hold = [float(v) for v in loop.io.x_hold]
        start = [float(v) for v in tick.s.loaded.start]
        s = self.controller_config.safety
        if not all(math.isfinite(v) for v in hold):
            return None
        if (math.hypot(start[0] - hold[0], start[1] - hold[1]) <= s.start_tolerance
                and abs(start[2] - hold[2]) <= s.start_tolerance_psi):
            return None
        ctl = self.controller_config
        return self._planned(PlanRequest("start", tick.Ts, hold=tuple(hold), goal=tuple(start),
                                         move_speed=ctl.move_speed, move_rate=ctl.move_rate))

    def wait_finished(self, timeout: float | None = None) -> bool:
        if self.thread is None:
            return True
        self.thread.join(timeout)
        return not self.thread.is_alive()

    def shutdown(self, reason: Reason = Reason.SIGNAL, timeout: float = 10.0) -> list[str]:
        """Staged safe stop (brake, hold, disable), then drives, log and bus closed. Idempotent;
        returns the problems met (never raises)."""
        with self._shutdown_lock:
            if self._shut:
                return self.shutdown_problems
            self._shut = True
        problems = self.shutdown_problems
        if self.loop is not None and self.thread is not None and self.thread.is_alive():
            self.loop.post(Command.SHUTDOWN)
            self.thread.join(timeout)
            if self.thread.is_alive():
                problems.append(f"staged stop did not finish within {timeout:g} s; stopping cyclic traffic")
                self.loop.abort()
                self.thread.join(2.0)
        self._teardown(problems)
        return problems

    def _teardown(self, problems: list[str] | None = None) -> None:
        problems = problems if problems is not None else self.shutdown_problems
        if self.emulator is not None:
            self.emulator.go_threaded()   # the loop no longer serves it; the master's SDO needs it
        if self.master is not None:
            try:
                problems.extend(self.master.shutdown())
            except Exception as exc:  # best effort: the drives' own supervision is the backstop
                problems.append(f"drive shutdown: {exc}")
            self.master = None
        if self.recorder is not None:
            try:
                self.recorder.stop()
                losses = self.recorder.losses()
                if losses:
                    problems.append(f"log: {losses}")
            except Exception as exc:
                problems.append(f"log writer: {exc}")
            self.recorder = None
        if self.emulator is not None:
            try:
                self.emulator.stop()
            except Exception as exc:
                problems.append(f"emulator: {exc}")
            self.emulator = None
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception as exc:
                problems.append(f"bus: {exc}")
            self.bus = None
        try:
            self.checker.close()
        except Exception as exc:
            problems.append(f"trajectory checker: {exc}")


def _predictive_algorithm() -> str:
    """The predictive controller's algorithm version (a re-run of a log from another one differs)."""
    from rtcontrol.core.predictive import ALGORITHM  # noqa: PLC0415  (numpy/scipy only when asked)

    return str(ALGORITHM)


def _build_metadata() -> dict[str, str]:
    """Which hot-path modules ran compiled: `hot_path` (one line) and `hot_modules` (per module)."""
    from rtcontrol import compiled  # noqa: PLC0415

    kinds = compiled.kinds()
    return {"hot_path": compiled.summary(kinds),
            "hot_modules": ", ".join(f"{n.removeprefix('rtcontrol.')}={k}" for n, k in kinds.items())}


def _override_controller(text: str, controller: str) -> str:
    import re  # noqa: PLC0415

    return re.sub(r'(?m)^(\s*type\s*=\s*)"[^"]*"', rf'\g<1>"{controller}"', text, count=1)
