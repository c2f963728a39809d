"""The real daemon process (`python -m rtcontrol run --emulator`), with the test playing systemd:
it listens on the notify socket, sends the signals and talks to the control socket.

The configuration is a slow profile of configs/ (10 ms period, generous supervision timeouts,
no SCHED_FIFO or mlockall) so a busy machine cannot trip the controller's own timing faults.
No assertion depends on timing: waits are for events with generous timeouts; the one duration
checked (the gap in watchdog pings while the loop is made to sleep) is a lower bound that a slow
machine can only lengthen.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from rtcontrol.runtime.control_socket import load_request, request

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
TRAJECTORIES = CONFIGS / "trajectories"

EXIT_OK, EXIT_CONFIG, EXIT_BUS, EXIT_DRIVE, EXIT_WATCHDOG = 0, 3, 4, 5, 6
START_TIMEOUT = 90.0     # interpreter start, emulator, SDO start-up on a loaded machine
WAIT = 30.0

pytestmark = pytest.mark.timeout(600)


# -- helpers -------------------------------------------------------------------------------------

def set_key(path: Path, key: str, value: str) -> None:
    """Replace the value of `key = ...` (first occurrence) in a TOML file, keeping the comment."""
    text = path.read_text()
    new, n = re.subn(rf"(?m)^(\s*{re.escape(key)}\s*=\s*)[^#\n]*?(\s*(#.*)?)$",
                     lambda m: f"{m.group(1)}{value}{m.group(2)}", text, count=1)
    assert n == 1, f"{key} not found in {path.name}"
    path.write_text(new)


def make_config(dst: Path) -> Path:
    shutil.copytree(CONFIGS, dst, ignore=shutil.ignore_patterns("systemd"))
    bus, ctl, svc = dst / "bus.toml", dst / "controller.toml", dst / "service.toml"
    for key, value in (("period_us", "10000"), ("feedback_deadline_us", "5000"),
                       ("sync_window_us", "9000"), ("interpolation_period_ms", "10"),
                       ("drive_heartbeat_timeout_ms", "3000"), ("controller_heartbeat_ms", "50"),
                       ("controller_heartbeat_timeout_ms", "3000"), ("rpdo_timeout_ms", "0"),
                       ("enable_step_timeout_ms", "3000"), ("boot_timeout_s", "10.0")):
        set_key(bus, key, value)
    for key, value in (("period_s", "0.01"), ("max_missed_feedback", "100"), ("max_stall_s", "30.0")):
        set_key(ctl, key, value)
    set_key(svc, "fifo_priority", "0")
    set_key(svc, "lock_memory", "false")
    return dst


class NotifyListener:
    """systemd's side of sd_notify: an abstract-namespace datagram socket and a receive thread."""

    def __init__(self) -> None:
        self.name = f"rtcontrol-test-{uuid.uuid4().hex}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(b"\0" + self.name.encode())
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, dict[str, str]]] = []
        self.cond = threading.Condition()
        self._quit = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @property
    def address(self) -> str:
        return "@" + self.name

    def _run(self) -> None:
        while not self._quit:
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            fields = dict(line.split("=", 1) for line in data.decode().split("\n") if "=" in line)
            with self.cond:
                self.messages.append((time.monotonic(), fields))
                self.cond.notify_all()

    def wait_for(self, pred, timeout: float = WAIT, start: int = 0) -> int:
        """Index of the first message from `start` on that satisfies pred(fields)."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                for i in range(start, len(self.messages)):
                    if pred(self.messages[i][1]):
                        return i
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no such notification in {timeout} s; got "
                                         f"{[m[1] for m in self.messages[start:]][-10:]}")
                self.cond.wait(left)

    def count(self, key: str, start: int = 0) -> int:
        with self.cond:
            return sum(1 for _, m in self.messages[start:] if key in m)

    def wait_pings(self, n: int, start: int, timeout: float = WAIT) -> int:
        idx = start
        for _ in range(n):
            idx = self.wait_for(lambda m: m.get("WATCHDOG") == "1", timeout, idx) + 1
        return idx

    def close(self) -> None:
        self._quit = True
        self.sock.close()
        self.thread.join(2.0)


class DaemonProcess:
    def __init__(self, cfg: Path, workdir: Path, notify: NotifyListener | None,
                 extra: tuple[str, ...] = (), emulator: bool = True, watchdog_usec: int = 1_000_000):
        self.socket_path = workdir / "ctl.sock"
        self.log_dir = workdir / "logs"
        self.stderr_path = workdir / "daemon.err"
        env = dict(os.environ)
        for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "LOGS_DIRECTORY",
                     "RUNTIME_DIRECTORY", "JOURNAL_STREAM"):
            env.pop(name, None)
        if notify is not None:
            env["NOTIFY_SOCKET"] = notify.address
            if watchdog_usec:
                env["WATCHDOG_USEC"] = str(watchdog_usec)
        argv = [sys.executable, "-m", "rtcontrol", "run", "--config", str(cfg),
                "--log-dir", str(self.log_dir), "--socket", str(self.socket_path), *extra]
        if emulator:
            argv.append("--emulator")
        self._err = self.stderr_path.open("wb")
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=self._err,
                                     stderr=self._err, env=env, cwd=workdir)

    def ctl(self, line: str) -> str:
        return request(self.socket_path, line, timeout=WAIT)

    def status(self) -> dict:
        reply = self.ctl("status")
        assert reply.startswith("ok "), reply
        return json.loads(reply[3:])

    def wait_status(self, pred, timeout: float = WAIT) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            st = self.status()
            if pred(st):
                return st
            if time.monotonic() > deadline:
                raise AssertionError(f"status never matched; last {st}")
            time.sleep(0.1)  # polling the daemon's state, not synchronising on time

    def wait(self, timeout: float = 120.0) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            self._err.close()

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)
        self._err.close()


def mcap_summary(path: Path):
    from mcap.reader import make_reader

    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return summary, metadata


def run_to_exit(cfg: Path, workdir: Path, *extra: str, emulator: bool = True,
                notify: NotifyListener | None = None) -> tuple[int, str]:
    d = DaemonProcess(cfg, workdir, notify, extra, emulator=emulator)
    try:
        code = d.wait(START_TIMEOUT + 60)
    except subprocess.TimeoutExpired:
        d.kill()
        raise
    return code, d.stderr()


# -- the main life cycle: one daemon, the tests below run in order against it --------------------

@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    work = tmp_path_factory.mktemp("daemon")
    cfg = make_config(work / "cfg")
    notify = NotifyListener()
    d = DaemonProcess(cfg, work, notify)
    d.notify = notify
    d.cfg = cfg
    try:
        yield d
    finally:
        d.kill()
        notify.close()


def test_ready_once_configured_with_drives_disabled(daemon):
    notify = daemon.notify
    i = notify.wait_for(lambda m: m.get("READY") == "1", START_TIMEOUT)
    ready = notify.messages[i][1]
    assert "IDLE" in ready["STATUS"]
    assert "EMULATOR" in ready["STATUS"]
    assert "SCHED_FIFO" in ready["STATUS"]  # the real-time settings (here: not requested)
    st = daemon.status()
    assert st["state"] == "IDLE"
    assert st["emulator"] is True
    assert "OPERATION_ENABLED" not in st["drive_state"]
    assert notify.count("READY") == 1


def test_watchdog_pings_while_idle_and_never_enables_by_itself(daemon):
    notify = daemon.notify
    start = len(notify.messages)
    notify.wait_pings(5, start)
    # `status` answers from a snapshot at most STATUS_MAX_AGE_S old: the fifth ping may not be in it yet
    deadline = time.monotonic() + WAIT
    st = daemon.status()
    while st["watchdog"]["pings"] < 5 and time.monotonic() < deadline:
        time.sleep(0.05)
        st = daemon.status()
    assert st["state"] == "IDLE"
    assert "OPERATION_ENABLED" not in st["drive_state"]
    assert st["watchdog"]["systemd"] is True and st["watchdog"]["pings"] >= 5


def test_malformed_requests_are_refused_and_the_loop_keeps_cycling(daemon):
    before = daemon.status()["cycle"]
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(WAIT)
        s.connect(str(daemon.socket_path))
        s.sendall(b"\xff\xfe\x00\n\nENABLE\nfly-to-the-moon\nenable now please\n")
        data = b""
        while data.count(b"\n") < 5:
            chunk = s.recv(4096)
            assert chunk, data
            data += chunk
    replies = data.decode().splitlines()
    assert len(replies) == 5 and all(r.startswith("error ") for r in replies), replies
    assert "unknown command" in replies[3]
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(WAIT)
        s.connect(str(daemon.socket_path))
        s.sendall(b"status " + b"x" * 10000 + b"\n")
        assert s.recv(4096).startswith(b"error request longer than")
    st = daemon.wait_status(lambda st: st["cycle"] > before)
    assert st["state"] == "IDLE"  # none of it enabled anything


def test_out_of_state_commands_are_refused_with_a_reason(daemon):
    assert daemon.ctl("start").startswith("error start needs HOLDING")
    assert daemon.ctl("pause").startswith("error pause needs MOVING")
    assert daemon.ctl("resume").startswith("error resume needs PAUSED")
    assert daemon.ctl("stop").startswith("error stop needs MOVING")
    assert daemon.ctl("reset").startswith("error reset needs SAFE_STOPPED")
    assert daemon.ctl("disable").startswith("error disable needs HOLDING")
    assert daemon.ctl("load relative/path.toml").startswith("error 'load PATH' is not accepted")
    assert daemon.ctl(f"load {daemon.cfg}/no-such-file.toml").startswith("error")
    assert daemon.ctl("debug-stall soon").startswith("error")
    assert daemon.ctl("enable twice").startswith("error")
    assert "debug-stall" in daemon.ctl("help")
    assert daemon.status()["state"] == "IDLE"


def test_load_then_enable_by_command(daemon):
    reply = load_request(daemon.socket_path, TRAJECTORIES / "line_arc.toml", timeout=WAIT)
    assert reply.startswith("ok trajectory loaded"), reply
    assert daemon.status()["loaded"] is True
    planner = daemon.status()["planner"]   # planned in the worker process, not the daemon's
    assert planner["last_pid"] not in (None, daemon.proc.pid) and not planner["in_process"]
    start = len(daemon.notify.messages)
    assert daemon.ctl("enable") == "ok enabling"
    st = daemon.wait_status(lambda st: st["state"] == "HOLDING")
    assert st["drive_state"] == ["OPERATION_ENABLED"] * 4
    # systemd's STATUS= follows the state
    daemon.notify.wait_for(lambda m: m.get("STATUS", "").startswith("HOLDING"), WAIT, start)
    assert daemon.ctl("enable").startswith("error enable needs IDLE")


def test_ctl_client_against_the_daemon(daemon):
    base = [sys.executable, "-m", "rtcontrol", "ctl", "--socket", str(daemon.socket_path)]
    out = subprocess.run(base + ["status"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "state: HOLDING" in out.stdout
    out = subprocess.run(base + ["resume"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 7 and "resume needs PAUSED" in out.stderr


def test_watchdog_pings_while_holding(daemon):
    notify = daemon.notify
    notify.wait_pings(5, len(notify.messages))
    assert daemon.status()["state"] == "HOLDING"


def test_watchdog_stops_while_the_loop_is_stalled(daemon):
    notify = daemon.notify
    stall_s = 5.0
    start = len(notify.messages)
    assert daemon.ctl(f"debug-stall {stall_s:g}").startswith("ok")
    # pings come back once the loop runs again
    end = notify.wait_pings(3, start, timeout=WAIT + stall_s)
    # from the last ping before the request on (the stall may begin before the next sample)
    pings = [t for t, m in notify.messages[:end] if m.get("WATCHDOG") == "1"]
    pings = [t for t in pings if t >= max(p for p in pings if p <= notify.messages[start - 1][0])]
    gaps = [b - a for a, b in zip(pings, pings[1:], strict=False)]
    # pings are sampled every 0.5 s; while the loop sleeps none may be sent: the gap can only be
    # longer than the stall minus two sampling intervals, whatever the machine's load
    assert max(gaps) >= stall_s - 1.5, gaps
    assert "watchdog pings withheld" in daemon.stderr()


def test_drive_supervision_stopped_the_motors_during_the_stall(daemon):
    """The stall outlasted the drives' heartbeat-consumer timeout (3 s in this profile): the
    drives stopped on their own while the controller was silent, as on a hung real controller."""
    st = daemon.wait_status(lambda st: st["state"] == "SAFE_STOPPED")
    assert "OPERATION_ENABLED" not in st["drive_state"]
    assert st["reason"] != "NONE"
    # a safe-stopped loop still cycles: the watchdog keeps getting pings
    daemon.notify.wait_pings(3, len(daemon.notify.messages))
    assert daemon.ctl("enable").startswith("error enable needs IDLE")
    assert daemon.ctl("reset") == "ok fault reset"
    daemon.wait_status(lambda st: st["state"] == "IDLE")


def test_second_daemon_on_the_same_socket_is_refused(daemon, tmp_path):
    argv = [sys.executable, "-m", "rtcontrol", "run", "--config", str(daemon.cfg), "--emulator",
            "--log-dir", str(tmp_path / "logs"), "--socket", str(daemon.socket_path)]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=START_TIMEOUT + 60)
    assert proc.returncode == EXIT_CONFIG
    assert "another process is listening" in _one_error_line(proc.stderr)
    assert daemon.status()["state"] == "IDLE"  # the running daemon is untouched


def test_sighup_rotates_the_log(daemon):
    before = set(daemon.log_dir.glob("*.mcap"))
    assert before
    daemon.proc.send_signal(signal.SIGHUP)
    deadline = time.monotonic() + WAIT
    while set(daemon.log_dir.glob("*.mcap")) == before:
        assert time.monotonic() < deadline, "no new log file after SIGHUP"
        time.sleep(0.1)  # polling the file system
    assert daemon.proc.poll() is None


def test_sigterm_stops_safely_and_closes_the_log(daemon):
    notify = daemon.notify
    start = len(notify.messages)
    daemon.proc.send_signal(signal.SIGTERM)
    notify.wait_for(lambda m: m.get("STOPPING") == "1", WAIT, start)
    if daemon.proc.poll() is None:
        daemon.proc.send_signal(signal.SIGTERM)  # a second SIGTERM during the stop is harmless
    assert daemon.wait() == EXIT_OK, daemon.stderr()
    err = daemon.stderr()
    assert "staged safe stop" in err and "Traceback" not in err
    assert not daemon.socket_path.exists()
    files = sorted(daemon.log_dir.glob("*.mcap"))
    assert len(files) >= 2  # the rotation above
    for f in files:
        summary, metadata = mcap_summary(f)
        assert summary is not None and summary.statistics is not None, f
        assert summary.statistics.message_count > 0
        assert metadata["rtcontrol"]["emulator_in_process"] == "true"
    # read back with the independent ROS 2 decoder: the last cycles logged show the robot stopped
    from mcap_ros2.reader import read_ros2_messages

    last_cycle = None
    for m in read_ros2_messages(str(files[-1]), topics=["/cycle"]):
        last_cycle = m.ros_msg
    last_drives = None
    for m in read_ros2_messages(str(files[-1]), topics=["/drives"]):
        last_drives = m.ros_msg
    assert last_cycle is not None and last_drives is not None
    assert last_cycle.state in (0, 7)  # State.IDLE or State.SAFE_STOPPED
    assert 5 not in list(last_drives.drive_state)  # no drive left in OPERATION_ENABLED


# -- start-up failures: documented exit codes, one line ------------------------------------------

def _one_error_line(stderr: str, only: bool = False) -> str:
    """The reason: exactly one message at ERROR level (INFO lines about the clean-up may follow;
    with `only`, nothing else at all)."""
    lines = [ln for ln in stderr.strip().splitlines() if " ERROR " in ln or " CRITICAL " in ln]
    assert len(lines) == 1, stderr
    if only:
        assert len(stderr.strip().splitlines()) == 1, stderr
    assert "Traceback" not in stderr
    return lines[0]


def test_bad_value_gives_exit_3_naming_the_key(tmp_path):
    cfg = make_config(tmp_path / "cfg")
    set_key(cfg / "robot.toml", "gear_ratio", "-10.0")
    notify = NotifyListener()
    try:
        code, err = run_to_exit(cfg, tmp_path, notify=notify)
        assert code == EXIT_CONFIG
        assert "gear_ratio" in _one_error_line(err, only=True)
        i = notify.wait_for(lambda m: m.get("STATUS", "").startswith("failed"))
        assert "gear_ratio" in notify.messages[i][1]["STATUS"]
        assert notify.count("READY") == 0
    finally:
        notify.close()


def test_missing_file_gives_exit_3(tmp_path):
    cfg = make_config(tmp_path / "cfg")
    (cfg / "controller.toml").unlink()
    code, err = run_to_exit(cfg, tmp_path)
    assert code == EXIT_CONFIG
    assert "controller.toml" in _one_error_line(err, only=True)


@pytest.mark.parametrize("interface, channel", [("socketcan", "vcan0"), ("pcan", "PCAN_USBBUS1")])
def test_emulator_refused_on_a_real_interface(tmp_path, interface, channel):
    cfg = make_config(tmp_path / "cfg")
    set_key(cfg / "bus.toml", "interface", f'"{interface}"')
    set_key(cfg / "bus.toml", "channel", f'"{channel}"')
    code, err = run_to_exit(cfg, tmp_path)
    assert code == EXIT_CONFIG
    line = _one_error_line(err, only=True)
    assert "--emulator refused" in line and interface in line


def test_unopenable_bus_gives_exit_4(tmp_path):
    cfg = make_config(tmp_path / "cfg")
    set_key(cfg / "bus.toml", "interface", '"socketcan"')
    set_key(cfg / "bus.toml", "channel", '"rtcnosuch0"')
    code, err = run_to_exit(cfg, tmp_path, emulator=False)
    assert code == EXIT_BUS
    assert "bus error" in _one_error_line(err)


def test_no_drives_on_the_bus_gives_exit_5(tmp_path):
    cfg = make_config(tmp_path / "cfg")
    set_key(cfg / "bus.toml", "boot_timeout_s", "1.0")
    set_key(cfg / "bus.toml", "sdo_timeout_s", "0.2")
    set_key(cfg / "bus.toml", "sdo_retries", "1")
    set_key(cfg / "bus.toml", "channel", f'"rtc-empty-{uuid.uuid4().hex[:8]}"')
    code, err = run_to_exit(cfg, tmp_path, emulator=False)  # virtual bus, nobody answers
    assert code == EXIT_DRIVE
    assert "drive error" in _one_error_line(err)


@pytest.mark.slow
def test_stalled_loop_without_systemd_watchdog_exits_6(tmp_path):
    cfg = make_config(tmp_path / "cfg")
    notify = NotifyListener()
    d = DaemonProcess(cfg, tmp_path, notify, ("--stall-timeout", "3"), watchdog_usec=0)
    try:
        notify.wait_for(lambda m: m.get("READY") == "1", START_TIMEOUT)
        assert d.status()["watchdog"]["systemd"] is False
        assert d.ctl("debug-stall 60").startswith("ok")
        assert d.wait(WAIT + 60) == EXIT_WATCHDOG
        assert "control loop stalled" in d.stderr()
        notify.wait_for(lambda m: m.get("STOPPING") == "1")
    finally:
        d.kill()
        notify.close()


# -- pieces without a running daemon --------------------------------------------------------------

class _LoopDouble:
    """Stands in for the loop in handler tests: records what would be submitted."""

    cycles = 0
    rt_report = None

    def __init__(self):
        self.submitted = []

    def submit(self, command, arg=None, timeout=1.0):
        self.submitted.append(command)
        return True, "accepted"

    def status(self):
        return {"state": "IDLE", "reason": "NONE", "cycle": 0}


def test_debug_commands_need_the_emulator(tmp_path):
    from rtcontrol.daemon import Daemon, DaemonOptions
    from rtcontrol.runtime.events import Command
    from rtcontrol.runtime.notify import Notifier

    d = Daemon(DaemonOptions(config_dir=tmp_path, emulator=False), notifier=Notifier(None))
    assert d.handle_command("enable", "") == "error not started yet"
    d.loop = _LoopDouble()
    assert d.handle_command("debug-stall", "1").startswith("error debug commands are only available")
    assert "debug-stall" not in d.handle_command("help", "")
    assert d.handle_command("enable", "") == "ok accepted"
    assert d.loop.submitted == [Command.ENABLE]
    assert d.handle_command("launch", "").startswith("error unknown command")


def test_check_latency_runs_the_loop_and_gives_a_verdict(tmp_path):
    cfg = make_config(tmp_path / "cfg")
    proc = subprocess.run([sys.executable, "-m", "rtcontrol", "check-latency", "--config", str(cfg),
                           "--duration", "1", "--period-us", "10000", "--priority", "0"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode in (0, 8), proc.stderr  # 8 = FAIL verdict on an overloaded machine
    out = proc.stdout
    assert re.search(r"verdict: (PASS|MARGINAL|FAIL)", out)
    assert "SCHED_FIFO: not requested" in out
    n = int(re.search(r"cycles (\d+)", out).group(1))
    rows = re.findall(r"^\s*(?:\d+ - \d+|>= \d+)\s+(\d+)", out, re.M)
    assert n > 0 and sum(int(c) for c in rows) == n  # every cycle is in the histogram once
