"""The controller as a long-running service (design.md section 6).

Life cycle of `rtcontrol run`:

1. Signal handlers first (a SIGTERM during start-up ends the start-up cleanly), then the
   configuration (exit 3 on any problem), then the control socket is bound (so a second daemon on
   the same bus is refused before it touches the bus), then the system starts: bus up, start-up SDO
   configuration, log writer, loop thread running with the drives NOT enabled (exit 4 / 5 on bus /
   drive problems).
2. Once the loop's cycle counter advances: READY=1 with a STATUS line (state and the real-time
   settings actually granted). Enabling is an operator command, never automatic.
3. A watchdog thread samples the cycle counter and sends WATCHDOG=1 only when it has advanced since
   the last ping (idle, holding, moving, safe-stopped alike). A loop that stands still gets no ping
   and systemd kills the process; the drives' own supervision then stops the motors. Without a
   systemd watchdog the daemon exits by itself (exit 6) after `stall_timeout_s`.
4. SIGTERM / SIGINT: STOPPING=1, staged safe stop (brake, hold, disable), log closed, exit 0. A
   second signal during the stop only logs. SIGHUP: rotate the log.

The control socket is served by a process of its own (rtcontrol/runtime/control_plane.py): it
answers `status` and `help` from a snapshot this process publishes into shared memory, and
forwards every other request, one at a time, to `handle_command` here, which passes commands to
the loop (`Loop.submit`); the loop accepts or refuses them at its next cycle. CONTROL_PLANE =
"thread" serves the socket from a thread of this process instead (the comparison in
tools/benchmarks/bench_isolation.py).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from rtcontrol.exitcodes import SHORT, ExitCode
from rtcontrol.runtime.control_plane import ControlPlane
from rtcontrol.runtime.control_socket import ControlServer, ControlSocketError
from rtcontrol.runtime.gcpolicy import GcPolicy
from rtcontrol.runtime.helper_priority import helper_priority, raise_helpers
from rtcontrol.runtime.notify import Notifier

log = logging.getLogger("rtcontrol.daemon")

# Exit codes: the table every command shares (rtcontrol/exitcodes.py, docs/cli.md).
EXIT_OK = ExitCode.OK                # stopped on request (SIGTERM / SIGINT), drives disabled, log closed
EXIT_INTERNAL = ExitCode.INTERNAL    # unexpected error (a bug): see the journal for the traceback
EXIT_USAGE = ExitCode.USAGE          # bad command line
EXIT_CONFIG = ExitCode.CONFIG        # configuration invalid or unreadable, --emulator on a real bus, socket
EXIT_BUS = ExitCode.BUS              # CAN interface missing, down, or failing during start-up
EXIT_DRIVE = ExitCode.DRIVE          # a drive is missing, wrong, in fault or rejects its start-up set-up
EXIT_WATCHDOG = ExitCode.STALLED     # the control loop stalled (or died) and no systemd watchdog took over

EXIT_TEXT = SHORT

OPERATOR_COMMANDS = ("enable", "start", "pause", "resume", "stop", "reset", "disable")
STATUS_MAX_AGE_S = 0.05
CONTROL_PLANE = "process"          # or "thread": the control socket served inside this process
GC_AT_REST = True                  # full collections only with the drives disabled (gcpolicy.py)
HELPERS_RT = True                  # other threads at SCHED_FIFO below the loop (helper_priority.py)
KEEP_HEAP = True                   # with mlockall: the C heap kept, never unmapped (mempolicy.py)
_QUIET_STATES = ("IDLE", "SAFE_STOPPED")
MAX_DEBUG_STALL_S = 60.0


@dataclass
class DaemonOptions:
    config_dir: Path
    log_dir: Path | None = None        # None: [log] directory of service.toml
    socket_path: str | None = None     # None: [control_socket] path of service.toml
    emulator: bool = False
    stall_timeout_s: float = 10.0      # exit 6 when cycles stand still this long (0 = never)
    ready_timeout_s: float = 10.0      # first cycles must run within this after start-up
    command_timeout_s: float = 2.0     # how long a socket command waits for the loop's answer
    system_kwargs: dict[str, Any] = field(default_factory=dict)  # passed to System.from_config_dir


class StartupFailed(Exception):
    """Start-up could not complete; `code` is the exit code, the message one line for the operator."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def classify_startup_error(exc: BaseException) -> int | None:
    """EXIT_BUS for the CAN interface itself, EXIT_DRIVE for a node's answers (or silence), None
    for anything else (a bug: reported as an internal error with its traceback)."""
    names = {cls.__name__ for cls in type(exc).__mro__}
    if names & {"BusError", "CanError", "CanInitializationError", "CanOperationError",
                "CanInterfaceNotImplementedError"}:
        return EXIT_BUS
    if names & {"StartupError", "SdoAbortedError", "SdoCommunicationError"}:
        return EXIT_DRIVE
    if isinstance(exc, OSError):
        return EXIT_BUS
    return None


class Daemon:
    def __init__(self, options: DaemonOptions, notifier: Notifier | None = None) -> None:
        self.opt = options
        self.notifier = notifier if notifier is not None else Notifier.from_environ()
        self.system: Any = None
        self.loop: Any = None
        self.server: ControlServer | None = None       # CONTROL_PLANE = "thread"
        self.control: ControlPlane | None = None       # CONTROL_PLANE = "process"
        self._control_exited = threading.Event()
        self._control_failed = False
        self.socket_path = options.socket_path or ""
        self.socket_mode = 0o660
        self._wake = threading.Event()
        self._stop_requested = threading.Event()
        self._rotate_requested = threading.Event()
        self._stalled = threading.Event()
        self._stall_exit_requested = threading.Event()
        self._stopping = False
        self._stop_signal = ""
        self._watchdog_thread: threading.Thread | None = None
        self._watchdog_quit = threading.Event()
        self.watchdog_pings = 0
        self.started_monotonic = time.monotonic()
        self._last_status = ""
        self._status_cache: tuple[float, str] | None = None
        self.gc_policy = GcPolicy()
        self.helper_priority = 0
        self.helper_threads: set[int] = set()
        self.helper_refused = ""
        self.malloc = "not requested"

    # -- signals -----------------------------------------------------------------------------------

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self._on_stop_signal)
        signal.signal(signal.SIGINT, self._on_stop_signal)
        signal.signal(signal.SIGHUP, self._on_hup)

    def _on_stop_signal(self, signum: int, frame: FrameType | None) -> None:
        # Runs in the main thread between bytecodes: set flags only.
        if self._stop_requested.is_set():
            self._stop_signal += "+" + signal.Signals(signum).name
        else:
            self._stop_signal = signal.Signals(signum).name
            self._stop_requested.set()
        self._wake.set()

    def _on_hup(self, signum: int, frame: FrameType | None) -> None:
        self._rotate_requested.set()
        self._wake.set()

    # -- start-up ----------------------------------------------------------------------------------

    def _build(self) -> None:
        from rtcontrol.core.validate import ConfigError
        from rtcontrol.system import System

        try:
            if self.opt.emulator:
                check_emulator_allowed(self.opt.config_dir)
            self.system = System.from_config_dir(self.opt.config_dir, emulator=self.opt.emulator,
                                                 log_dir=self.opt.log_dir, **self.opt.system_kwargs)
        except ConfigError as exc:
            raise StartupFailed(EXIT_CONFIG, f"configuration error: {_one_line(exc)}") from exc
        service = self.system.app.service
        self.socket_path = self.opt.socket_path or str(service.socket_path)
        self.socket_mode = service.socket_mode

    def _bind_socket(self) -> None:
        from rtcontrol.runtime import control_socket

        # the rate and the mode are looked up here, not bound at import:
        # tools/benchmarks/bench_isolation.py measures the daemon with other settings
        try:
            if CONTROL_PLANE == "thread":
                self.server = ControlServer(self.socket_path, self.handle_command, mode=self.socket_mode,
                                            payload_handler=self.handle_payload,
                                            rate=control_socket.RATE)
                self.server.bind()
            else:
                self.control = ControlPlane(self.socket_path, self.socket_mode, self.handle_command,
                                            self.handle_payload, self.published_replies,
                                            publish_fast=self.published_loop,
                                            rate=control_socket.RATE,
                                            on_exit=self._on_control_exit)
                self.control.bind()
                self.control.prepare()   # its process imports while the bus starts
        except ControlSocketError as exc:
            self.server = None
            self.control = None
            raise StartupFailed(EXIT_CONFIG, f"control socket: {exc.strerror or exc}") from exc
        except OSError as exc:
            raise StartupFailed(EXIT_INTERNAL,
                                f"control socket: cannot start its process: {_one_line(exc)}") from exc

    def _start_control(self) -> None:
        if self.server is not None:
            self.server.start()
        if self.control is not None:
            try:
                self.control.start()
            except OSError as exc:
                raise StartupFailed(EXIT_INTERNAL,
                                    f"control socket: cannot start its process: {_one_line(exc)}") from exc

    def _close_control(self) -> None:
        if self.server is not None:
            self.server.close()
        if self.control is not None:
            self.control.close()

    def _on_control_exit(self) -> None:
        """The control-plane process closed its link (it died): the main thread restarts it."""
        self._control_exited.set()
        self._wake.set()

    def _check_control(self) -> bool:
        """Restart a dead control-plane process; False when it keeps dying (the caller stops)."""
        control = self.control
        if control is None or self._stopping:
            return True
        if not self._control_exited.is_set() and control.alive():
            return True
        self._control_exited.clear()
        if control.proc is not None:
            try:
                control.proc.wait(2.0)
            except Exception:  # noqa: BLE001 - still there: restart() kills it
                pass
        code = control.proc.poll() if control.proc is not None else None
        if control.restart():
            log.error("control socket process ended (exit %s): restarted (%d so far)", code, control.restarts)
            self._refresh_status()
            return True
        log.critical("control socket process ended (exit %s) and keeps ending: stopping the robot", code)
        self._control_failed = True
        return False

    def published_replies(self) -> dict[str, Any]:
        """What the control-plane process answers without asking: argument-less status and help.
        This is the daemon's slowly changing part of the status (ControlPlane.publish)."""
        return {"status": self.daemon_status(), "help": self.handle_command("help", "")}

    def published_loop(self) -> dict[str, Any]:
        """The status fields that change every cycle, published at the snapshot's own rate."""
        return {"status": self.loop_status()}

    def _start_system(self) -> None:
        if KEEP_HEAP and self.system.app.service.realtime.lock_memory:
            from rtcontrol.runtime.mempolicy import keep_heap

            self.malloc = keep_heap()
        try:
            self.system.start()
        except StartupFailed:
            raise
        except Exception as exc:
            from rtcontrol.core.validate import ConfigError

            if isinstance(exc, ConfigError):
                raise StartupFailed(EXIT_CONFIG, f"configuration error: {_one_line(exc)}") from exc
            code = classify_startup_error(exc)
            if code is None:
                raise
            kind = "bus error" if code == EXIT_BUS else "drive error"
            raise StartupFailed(code, f"{kind}: {_one_line(exc)}") from exc
        self.loop = self.system.loop
        if GC_AT_REST:
            self.gc_policy.install()
        if self.system.recorder is not None:
            self.system.recorder.on_problem = self._log_problem

    def _log_problem(self, message: str) -> None:
        """The recorder's watcher found its writer dead or hung (it logs the error itself)."""
        self._refresh_status()
        try:
            self.notifier.status(f"{self.status_line()}; log writer: {message}")
        except Exception:  # noqa: BLE001 - STATUS is best effort
            log.exception("STATUS update failed")

    def _refresh_status(self) -> None:
        """Something the daemon's part of the status shows changed: rebuild it now."""
        self._status_cache = None
        if self.control is not None:
            self.control.publish()

    def _wait_first_cycles(self) -> None:
        deadline = time.monotonic() + self.opt.ready_timeout_s
        start = int(self.loop.cycles)
        while int(self.loop.cycles) < start + 2:
            if self._stop_requested.is_set():
                return
            if time.monotonic() > deadline:
                raise StartupFailed(EXIT_WATCHDOG, "the control loop did not start cycling "
                                    f"within {self.opt.ready_timeout_s:g} s")
            self._wake.wait(0.02)

    # -- status ------------------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The `status` reply: the loop's own status plus the daemon's view."""
        out = self.loop_status()
        out.update(self.daemon_status())
        return out

    def loop_status(self) -> dict[str, Any]:
        """The part of the status that changes every cycle: the loop's own, and the uptime."""
        out: dict[str, Any] = _jsonable(self.loop.status()) if self.loop is not None else {}
        out["uptime_s"] = round(time.monotonic() - self.started_monotonic, 1)
        return out

    def daemon_status(self) -> dict[str, Any]:
        """The daemon's view: settings, helper processes, log writer (they change seldom, and
        cost more to gather than the loop's fields)."""
        out: dict[str, Any] = {"emulator": self.opt.emulator, "pid": os.getpid()}
        out["watchdog"] = {
            "systemd": self.notifier.watchdog_enabled,
            "interval_s": self.notifier.watchdog_s,
            "pings": self.watchdog_pings,
        }
        out["stopping"] = self._stopping
        out["gc"] = self.gc_policy.stats()
        out["malloc"] = self.malloc
        out["helper_threads"] = {"priority": self.helper_priority, "raised": len(self.helper_threads),
                                 "refused": self.helper_refused}
        control = self.control
        if control is not None:
            proc = control.proc
            out["control_plane"] = {"mode": "process", "pid": proc.pid if proc is not None else None,
                                    "restarts": control.restarts}
        elif self.server is not None:
            out["control_plane"] = {"mode": "thread", "pid": os.getpid(), "restarts": 0}
        checker = getattr(self.system, "checker", None) if self.system is not None else None
        if checker is not None:
            # where loads, moves and starts are planned: a process of its own, never this one
            out["planner"] = {"pid": checker.worker_pid, "restarts": checker.restarts,
                              "in_process": checker.in_process, "fallback": checker.fallback_reason,
                              "last_pid": self.system.last_planner_pid or None}
        tick: Any = getattr(self.system, "tick", None) if self.system is not None else None
        why = str(getattr(tick, "startup_reason", "") or "") if tick is not None else ""
        if why and not tick.s.initialised:
            out["startup"] = why   # why no start-up pose (e.g. the geometry is off: calibrate)
        bus_info = getattr(self.system, "bus_info", None) if self.system is not None else None
        if bus_info is not None:
            out["bus"] = _jsonable(bus_info.as_dict())
        recorder = self.system.recorder if self.system is not None else None
        if recorder is not None:
            st = recorder.stats()
            out["log_file"] = st.current_file
            out["log_writer"] = {"state": st.writer_state if recorder.healthy else "down",
                                 "pid": recorder.writer_pid, "restarts": st.restarts,
                                 "lost_records": st.lost, "dropped_records": st.dropped,
                                 "problem": st.problem,
                                 "heartbeat_age_s": _round(recorder.heartbeat_age_s(), 3)}
        return out

    def _status_reply(self) -> str:
        """The status reply, rebuilt at most every STATUS_MAX_AGE_S: a flood of requests costs
        the socket thread a copy, not a walk over the loop's state each."""
        now = time.monotonic()
        cached = self._status_cache
        if cached is not None and now - cached[0] < STATUS_MAX_AGE_S:
            return cached[1]
        text = "ok " + json.dumps(self.status(), separators=(",", ":"))
        self._status_cache = (now, text)
        return text

    def status_line(self) -> str:
        """The STATUS= text for systemd: short, one line."""
        if self.loop is None:
            return "starting"
        st = self.loop.status()
        state = _name(st.get("state"))
        reason = _name(st.get("reason"))
        parts = [state if reason in ("NONE", "none", "0", "") else f"{state} ({reason})"]
        parts.append(f"cycle {st.get('cycle', self.loop.cycles)}")
        overruns = st.get("overruns")
        if overruns:
            parts.append(f"overruns {overruns}")
        parts.append("rt: " + rt_summary(self.loop.rt_report))
        bus_info = getattr(self.system, "bus_info", None)
        if bus_info is not None:
            parts.append("bus: " + bus_info.link_text)
        recorder = self.system.recorder if self.system is not None else None
        if recorder is not None and not recorder.healthy:
            parts.append("LOG WRITER DOWN")
        elif recorder is not None and recorder.stats().restarts:
            parts.append(f"log writer replaced {recorder.stats().restarts}x")
        if self.opt.emulator:
            parts.append("EMULATOR")
        return "; ".join(parts)

    # -- the control socket ------------------------------------------------------------------------

    def handle_command(self, command: str, argument: str) -> str:
        if command == "help":
            extra = " debug-stall SECONDS" if self.opt.emulator else ""
            return ("ok status load-text LENGTH [NAME] (+ the text; 'rtcontrol ctl load FILE' sends it) "
                    "move X Y PSI jog AXIS SPEED|stop " + " ".join(OPERATOR_COMMANDS) + " help" + extra)
        if command == "status":
            if argument:
                return "error 'status' takes no argument"
            return self._status_reply()
        if self.loop is None:
            return "error not started yet"
        if self._stopping:
            return "error shutting down"
        if command in OPERATOR_COMMANDS:
            if argument:
                return f"error '{command}' takes no argument"
            recorder = self.system.recorder if self.system is not None else None
            if command in ("enable", "start") and recorder is not None and not recorder.healthy:
                return f"error {command} refused: no log writer runs ({recorder.stats().problem or 'down'})"
            if command == "start":
                # the move to the trajectory's start: planned and checked in the worker, not in the loop
                from rtcontrol.checker import PlanningFailed
                from rtcontrol.core.validate import ConfigError

                try:
                    return self._submit("START", self.system.start_arg())
                except (ConfigError, PlanningFailed) as exc:
                    return f"error {_one_line(exc)}"
            return self._submit(command.upper(), None)
        if command == "load":
            # The daemon never opens an operator's path (its permissions are not the operator's).
            return ("error 'load PATH' is not accepted: the client sends the file's text "
                    "(use 'rtcontrol ctl load FILE' of this version)")
        if command == "move":
            return self._move(argument)
        if command == "jog":
            return self._jog(argument)
        if command == "debug-stall":
            return self._debug_stall(argument)
        return f"error unknown command '{command}' (try 'help')"

    def _submit(self, name: str, arg: Any) -> str:
        from rtcontrol.runtime.events import Command

        ok, message = self.loop.submit(Command[name], arg, timeout=self.opt.command_timeout_s)
        log.info("command %s: %s%s", name.lower(), "accepted" if ok else "refused",
                 f" ({message})" if message else "")
        if ok:
            return f"ok {message}".rstrip()
        return f"error {message or 'refused'}"

    def handle_payload(self, command: str, name: str, text: str) -> str:
        """`load-text LENGTH NAME` + the file's text, as `rtcontrol ctl load FILE` sends it."""
        if command != "load-text":
            return f"error unknown command '{command}' (try 'help')"
        if self.loop is None:
            return "error not started yet"
        if self._stopping:
            return "error shutting down"
        from rtcontrol.checker import PlanningFailed
        from rtcontrol.core.validate import ConfigError

        if not text.strip():
            return f"error {name or 'trajectory'}: empty text"
        try:
            # parsed, planned, checked and tabulated in the worker process, not beside the loop
            trajectory = self.system.load_trajectory_text(text, name)
        except ConfigError as exc:
            return f"error {_one_line(exc)}"
        except PlanningFailed as exc:
            return f"error {name or 'trajectory'}: cannot plan it: {_one_line(exc)}"
        except Exception as exc:  # hostile or odd input must give a line, not a traceback
            log.debug("load-text %s", name, exc_info=True)
            return f"error {name or 'trajectory'}: cannot plan it: {type(exc).__name__}: {_one_line(exc)}"
        return self._submit("LOAD", trajectory)

    def _move(self, argument: str) -> str:
        """`move X Y PSI`: a checked straight move from the held pose (it becomes the loaded
        trajectory); refused outside HOLDING."""
        from rtcontrol.checker import PlanningFailed
        from rtcontrol.core.validate import ConfigError
        from rtcontrol.runtime.events import State
        from rtcontrol.runtime.manual import parse_target

        try:
            target = parse_target(argument)
        except ValueError as exc:
            return f"error {exc}"
        state = State(int(self.loop.io.state))
        if state != State.HOLDING:
            return f"error move needs HOLDING, state is {state.name}"
        try:
            trajectory = self.system.move_to(target)
        except ConfigError as exc:
            return f"error {_one_line(exc)}"
        except PlanningFailed as exc:
            return f"error move: cannot plan it: {_one_line(exc)}"
        loaded = self._submit("LOAD", trajectory)
        if loaded.startswith("error"):
            return loaded
        return self._submit("START", None)

    def _jog(self, argument: str) -> str:
        """`jog AXIS SPEED` (renewed by the client within the deadman window) or `jog stop`; the
        tick refuses it outside HOLDING or a jog in progress, and above the jog caps."""
        from rtcontrol.runtime.events import Command
        from rtcontrol.runtime.manual import JOG_UNITS, parse_jog

        try:
            axis, speed, v = parse_jog(argument)
        except ValueError as exc:
            return f"error {exc}"
        recorder = self.system.recorder if self.system is not None else None
        if axis and recorder is not None and not recorder.healthy:
            return f"error jog refused: no log writer runs ({recorder.stats().problem or 'down'})"
        ok, message = self.loop.submit(Command.JOG, v, timeout=self.opt.command_timeout_s)
        if (ok, argument) != self._last_jog:   # renewals arrive every few tens of ms: log changes
            self._last_jog = (ok, argument)
            log.info("command jog %s: %s%s", argument.strip(), "accepted" if ok else "refused",
                     f" ({message})" if message else "")
        if not ok:
            return f"error {message or 'refused'}"
        if axis and message.startswith("jogging"):
            return f"ok jogging {axis} at {speed:+g} {JOG_UNITS[axis]} ({message})"
        return f"ok {message}"

    _last_jog: tuple[bool, str] = (False, "")

    def _debug_stall(self, argument: str) -> str:
        if not self.opt.emulator:
            return "error debug commands are only available with --emulator"
        try:
            seconds = float(argument)
        except ValueError:
            return "error 'debug-stall' needs a number of seconds"
        if not 0.0 < seconds <= MAX_DEBUG_STALL_S:
            return f"error 'debug-stall' takes 0 < SECONDS <= {MAX_DEBUG_STALL_S:g}"
        log.warning("debug-stall: the loop thread will sleep %.3g s (fault injection)", seconds)
        # The loop runs its hook once, in its own thread, at the end of a cycle.
        self.loop.stall_hook = lambda: time.sleep(seconds)
        return f"ok the loop thread sleeps {seconds:g} s at its next cycle"

    # -- watchdog ----------------------------------------------------------------------------------

    def _watchdog(self) -> None:
        """Ping systemd only while cycles advance; flag a stall to the main thread."""
        interval = self.notifier.watchdog_s / 2.0 if self.notifier.watchdog_s else 0.5
        interval = min(interval, 0.5)
        last_cycles = int(self.loop.cycles)
        last_advance = time.monotonic()
        last_status = 0.0
        while not self._watchdog_quit.wait(interval):
            now = time.monotonic()
            cycles = int(self.loop.cycles)
            if cycles != last_cycles:
                last_cycles = cycles
                last_advance = now
                if self.notifier.watchdog_enabled and self.notifier.watchdog():
                    self.watchdog_pings += 1
                if self._stalled.is_set():
                    log.warning("control loop cycles advance again")
                    self._stalled.clear()
            elif self._stopping and not getattr(self.loop, "running", True):
                pass   # the loop ended its staged stop: no cycles by design, not a stall
            else:
                standing = now - last_advance
                if standing >= 1.0 and not self._stalled.is_set():
                    log.error("control loop: no cycle for %.1f s, watchdog pings withheld", standing)
                    self._stalled.set()
                if self.opt.stall_timeout_s > 0 and standing >= self.opt.stall_timeout_s:
                    self._stall_exit_requested.set()
                    self._wake.set()  # the main thread ends the process
            if now - last_status >= 1.0:
                last_status = now
                self._update_status()
                if GC_AT_REST:
                    self._collect_at_rest()
                if HELPERS_RT:
                    self._raise_helpers()

    def _raise_helpers(self) -> None:
        """Threads started since the last call (the checker's, a restarted link) are raised too."""
        loop_prio = int(getattr(getattr(self.loop, "rt", None), "fifo_priority", 0) or 0)
        granted = bool(getattr(self.loop.rt_report, "granted", {}).get("fifo"))
        prio = helper_priority(loop_prio) if granted else 0
        if not prio or self.helper_refused:
            return
        rep = raise_helpers(prio)
        if rep.refused:
            self.helper_refused = "; ".join(sorted(set(rep.refused.values())))
            log.warning("helper threads stay SCHED_OTHER: %s", self.helper_refused)
        if rep.raised:
            if not self.helper_threads:
                log.info("helper threads at SCHED_FIFO %d (the loop at %d)", prio, loop_prio)
            self.helper_threads.update(rep.raised)
            self.helper_priority = prio

    def _collect_at_rest(self) -> None:
        from rtcontrol.runtime.events import State

        try:
            state = State(int(self.loop.io.state)).name
        except (ValueError, AttributeError):
            return
        if self.gc_policy.maybe_collect(state in _QUIET_STATES and not self._stopping):
            log.debug("full garbage collection at rest (%s)", state)

    def _update_status(self) -> None:
        try:
            text = self.status_line()
        except Exception:  # a status hiccup must not stop the pings
            log.exception("status line failed")
            return
        if text != self._last_status:
            self._last_status = text
            self.notifier.status(text)

    # -- main ------------------------------------------------------------------------------------

    def run(self) -> int:
        """Run until stopped; returns the exit code."""
        self.install_signal_handlers()
        self.notifier.status("starting")
        try:
            code = self._run()
        except StartupFailed as exc:
            log.error("%s", exc)
            self.notifier.status(f"failed: {exc}")
            self._teardown_after_failure()
            return exc.code
        except Exception as exc:
            log.exception("internal error")
            self.notifier.status(f"failed: internal error: {_one_line(exc)}")
            self._teardown_after_failure()
            return EXIT_INTERNAL
        return code

    def _run(self) -> int:
        self._build()
        if self._stop_requested.is_set():
            return EXIT_OK
        self._bind_socket()
        self._start_system()
        self._wait_first_cycles()
        if self._stop_requested.is_set():
            return self._shutdown()
        self._start_control()
        self._watchdog_thread = threading.Thread(target=self._watchdog, name="watchdog", daemon=True)
        self._watchdog_thread.start()
        line = self.status_line()
        self._last_status = line
        self.notifier.ready(line)
        log.info("ready: %s", line)
        log.info("control socket: %s", self.socket_path)
        while True:
            self._wake.wait(1.0)
            self._wake.clear()
            if self._stop_requested.is_set():
                return self._shutdown()
            if self._rotate_requested.is_set():
                self._rotate_requested.clear()
                self._rotate()
            if self._stall_exit_requested.is_set():
                return self._stall_exit()
            if not self._check_control():
                self._stop_signal = "control socket process failed"
                self._shutdown()
                return EXIT_INTERNAL
            thread = self.system.thread
            if thread is not None and not thread.is_alive():
                return self._loop_died()

    def _rotate(self) -> None:
        recorder = self.system.recorder
        if recorder is None:
            log.warning("SIGHUP: no log to rotate")
            return
        try:
            recorder.rotate()
        except Exception as exc:
            log.error("log rotation failed: %s", _one_line(exc))
            return
        log.info("SIGHUP: log rotation requested (current file %s)", recorder.current_file())

    def _shutdown(self) -> int:
        from rtcontrol.runtime.events import Reason

        self._stopping = True
        log.info("%s: staged safe stop", self._stop_signal or "stop")
        self.notifier.stopping("stopping: staged safe stop")
        self._close_control()
        try:
            problems = self.system.shutdown(Reason.SIGNAL)
        finally:
            self._stop_watchdog()
        for problem in problems:
            log.warning("shutdown: %s", problem)
        if "+" in self._stop_signal:
            log.info("further stop signals during the stop were ignored (%s)", self._stop_signal)
        log.info("stopped (%s); drives disabled, log closed",
                 self.loop.exit_reason if self.loop is not None else "before start")
        return EXIT_OK

    def _stall_exit(self) -> int:
        """The loop stands still: stop what can be stopped from outside it, then exit."""
        log.critical("control loop stalled for more than %.3g s: exiting; the drives' heartbeat "
                     "supervision stops the motors if the disable frames do not get through",
                     self.opt.stall_timeout_s)
        return self._abandon("control loop stalled", EXIT_WATCHDOG)

    def _loop_died(self) -> int:
        reason = self.loop.exit_reason or "the loop thread ended"
        log.critical("control loop ended unexpectedly: %s", reason)
        return self._abandon(f"control loop died: {reason}", EXIT_INTERNAL)

    def _abandon(self, why: str, code: int) -> int:
        from rtcontrol.runtime.events import Reason

        self._stopping = True
        self.notifier.stopping(why)
        self._close_control()
        self._stop_watchdog()
        # System.shutdown gives the loop a short chance to stop in stages, then sends the disable
        # frames itself and closes the log. Run it in a helper thread: whatever stopped the loop
        # must not keep the process from exiting.
        shutdown = _quiet(lambda: self.system.shutdown(Reason.STALL, timeout=1.0))
        helper = threading.Thread(target=shutdown, name="abandon", daemon=True)
        helper.start()
        helper.join(15.0)
        return code

    def _stop_watchdog(self) -> None:
        self._watchdog_quit.set()
        if self._watchdog_thread is not None:
            self._watchdog_thread.join(2.0)

    def _teardown_after_failure(self) -> None:
        self._stop_watchdog()
        self._close_control()
        if self.system is not None:
            from rtcontrol.runtime.events import Reason

            problems = self.system.shutdown(Reason.SIGNAL, timeout=2.0)
            if problems:  # expected when drives never answered; one line, below the reason
                log.info("cleanup after the failed start-up: %s", "; ".join(problems))


def _quiet(fn: Callable[[], Any]) -> Callable[[], None]:
    def run() -> None:
        try:
            problems = fn()
        except Exception:
            log.exception("shutdown after a loop failure")
            return
        for problem in problems or ():
            log.warning("shutdown: %s", problem)
    return run


def _round(value: float | None, digits: int) -> float | None:
    return None if value is None else round(value, digits)


def _name(value: Any) -> str:
    if hasattr(value, "name"):
        return str(value.name)
    return str(value)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "name") and hasattr(value, "value"):  # enums
        return value.name
    if hasattr(value, "item"):  # numpy scalars
        return value.item()
    if isinstance(value, float) and value != value:
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if hasattr(value, "__dataclass_fields__"):
        return {k: _jsonable(getattr(value, k)) for k in value.__dataclass_fields__}
    return str(value)


def rt_summary(report: Any) -> str:
    """Compact text of what the loop thread was actually granted (SCHED_FIFO, affinity, mlockall,
    gc.freeze); the report's own `summary()` when it has one."""
    if report is None:
        return "not reported"
    summary = getattr(report, "summary", None)
    if callable(summary):
        return str(summary())
    data = _jsonable(report)
    if isinstance(data, dict):
        return " ".join(f"{k}={v}" for k, v in data.items())
    return str(data)


def check_emulator_allowed(config_dir: Path) -> None:
    """--emulator runs simulated drives inside the daemon on python-can's in-process virtual bus;
    refuse it for any real interface (including vcan0, where a separate emulator process belongs)."""
    from rtcontrol.drivers.config import BusConfig

    bus = BusConfig.from_toml(Path(config_dir) / "bus.toml")
    if bus.interface != "virtual":
        raise StartupFailed(
            EXIT_CONFIG,
            f"--emulator refused: bus.toml names interface '{bus.interface}' channel '{bus.channel}'; "
            "the in-process emulator runs only on the 'virtual' bus (for vcan0 start `rtcontrol "
            "emulate` as a separate process)")
