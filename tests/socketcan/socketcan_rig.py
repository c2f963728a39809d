"""Real processes on a real SocketCAN interface: candump, the drive emulator, the controller daemon.

`RigRun` starts them the way an operator would (`rtcontrol emulate ...`, `rtcontrol run ...`),
plays systemd's part on a notify socket, talks to the daemon over its control socket with the
documented line protocol, and stops everything with signals. Every wait has a timeout in seconds
and waits for an event (a frame in the capture, READY=1, a state in the status reply), never for
a fixed time: under software emulation everything is slow and noisy.

The configuration is the VM profile in vm_profile/ (200 ms period, deadlines scaled to it).
Process outputs, the candump capture and the MCAP logs go to $RTCONTROL_SOCKETCAN_ARTIFACTS/<test>
when that is set (tools/test sets it to vm-results/socketcan-artifacts), else to pytest's tmp dir.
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
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from socketcan_frames import Capture, parse_candump

PROFILE = Path(__file__).parent / "vm_profile"
NODES = (1, 2, 3, 4)
CONTROLLER_ID = 0x7F
SYNC_OVERFLOW = 16
RECEIVE_BUFFER_BYTES = 8388608
TRAJECTORY = PROFILE / "trajectories" / "out_and_back.toml"

# Generous limits in seconds: a Python process needs ~10 s just to import python-can in the VM.
START_TIMEOUT_S = 240.0
COMMAND_TIMEOUT_S = 60.0
STATE_TIMEOUT_S = 180.0
EXIT_TIMEOUT_S = 120.0


def _tail(path: Path, lines: int = 40) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return f"({path} unreadable)"
    return "\n".join(text.splitlines()[-lines:])


class Proc:
    """A child process in its own process group, its output in files."""

    def __init__(self, name: str, argv: list[str], outdir: Path, env: dict[str, str] | None = None):
        self.name = name
        self.argv = argv
        self.out = outdir / f"{name}.out"
        self.err = outdir / f"{name}.err"
        with self.out.open("wb") as out, self.err.open("wb") as err:
            self.popen = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                          env=env, start_new_session=True)
        self.returncode: int | None = None

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def describe(self) -> str:
        rc = self.popen.poll()
        state = "running" if rc is None else f"exited {rc}"
        return (f"--- {self.name} ({state}): {' '.join(self.argv)}\n"
                f"stderr:\n{_tail(self.err)}\nstdout:\n{_tail(self.out, 10)}")

    def signal(self, sig: int) -> None:
        if self.alive():
            self.popen.send_signal(sig)

    def wait(self, timeout: float) -> int:
        try:
            self.returncode = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} did not exit within {timeout:g} s\n"
                                 f"{self.describe()}") from None
        return self.returncode

    def kill_group(self) -> None:
        """Last resort at teardown: SIGKILL to the whole group (a writer child included)."""
        try:
            os.killpg(self.popen.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            self.popen.wait(10)
        except subprocess.TimeoutExpired:
            pass


def wait_for(what: str, predicate: Callable[[], Any], timeout: float, procs: list[Proc],
             poll_s: float = 0.2) -> Any:
    """Poll `predicate` until it returns something truthy; fail early when a process died."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        dead = [p for p in procs if not p.alive()]
        if dead:
            raise AssertionError(f"while waiting for {what}: process ended early\n"
                                 + "\n".join(p.describe() for p in procs))
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}\n"
                                 + "\n".join(p.describe() for p in procs))
        time.sleep(poll_s)


def control_request(path: Path, line: str, timeout: float = COMMAND_TIMEOUT_S) -> str:
    """One request on the daemon's control socket (docs/daemon.md: one line in, one line out)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(str(path))
        s.sendall(line.encode() + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return buf.decode(errors="replace").strip()


def find_key(obj: Any, key: str) -> Any:
    """The first value stored under `key` anywhere in nested dicts/lists, or None."""
    if isinstance(obj, dict):
        if key in obj:
            return obj[key]
        for v in obj.values():
            found = find_key(v, key)
            if found is not None:
                return found
    elif isinstance(obj, list):
        for v in obj:
            found = find_key(v, key)
            if found is not None:
                return found
    return None


class RigRun:
    """candump + `rtcontrol emulate` + `rtcontrol run` on one interface."""

    def __init__(self, channel: str, workdir: Path, sockdir: Path) -> None:
        self.channel = channel
        self.workdir = workdir
        self.config = workdir / "config"
        self.logs = workdir / "logs"
        self.capture_path = workdir / "candump.out"   # candump -L on stdout
        self.control = sockdir / "control.sock"
        self.notify_path = sockdir / "notify.sock"
        self.procs: list[Proc] = []
        self.candump: Proc | None = None
        self.emulator: Proc | None = None
        self.daemon: Proc | None = None
        self.notify: socket.socket | None = None
        self.notifications: list[str] = []
        self._notify_thread: threading.Thread | None = None
        self._closing = False
        self._prepare_config()

    # -- set-up ------------------------------------------------------------------------------
    def _prepare_config(self) -> None:
        self.config.mkdir(parents=True)
        for src in PROFILE.iterdir():
            if src.is_file():
                text = src.read_text()
                if src.name in ("bus.toml", "emulator.toml"):
                    text = re.sub(r'^channel = "vcan0"', f'channel = "{self.channel}"', text, flags=re.M)
                (self.config / src.name).write_text(text)
        shutil.copytree(PROFILE / "trajectories", self.config / "trajectories")
        self.logs.mkdir()

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.pop("NOTIFY_SOCKET", None)
        env["PYTHONUNBUFFERED"] = "1"
        return env

    def rtcontrol(self, *args: str) -> list[str]:
        return [sys.executable, "-m", "rtcontrol", *args]

    def start_candump(self) -> None:
        """candump with a large receive buffer (-r), drop reports (-d), line-buffered output; ready
        once a marker frame sent from here shows up in its log."""
        exe = shutil.which("candump")
        stdbuf = shutil.which("stdbuf")
        assert exe and stdbuf, "candump (can-utils) and stdbuf (coreutils) are needed"
        self.candump = Proc("candump", [stdbuf, "-oL", exe, "-L", "-d", "-r", str(2 * RECEIVE_BUFFER_BYTES),
                                        self.channel], self.workdir)
        self.procs.append(self.candump)
        import can

        marker = 0x1FFFFFF0   # an extended ID nobody in the rig uses; the controller must ignore it
        with can.Bus(interface="socketcan", channel=self.channel) as bus:
            def seen() -> bool:
                bus.send(can.Message(arbitration_id=marker, data=b"ready", is_extended_id=True))
                return f"{marker:08X}#" in self.capture_path.read_text(errors="replace")
            wait_for("candump to record a marker frame", seen, START_TIMEOUT_S, self.procs, poll_s=0.5)

    def capture_mark(self) -> int:
        """How many frames candump has written so far: every frame before this index was on the
        bus before the call."""
        return len(self.capture().frames)

    def capture(self) -> Capture:
        return parse_candump(self.capture_path.read_text(errors="replace"))

    def start_emulator(self, *extra: str) -> None:
        """`rtcontrol emulate` as its own process (`extra` arguments, e.g. --fault SPEC); ready
        when every node's heartbeat is on the bus."""
        self.emulator = Proc("emulator", self.rtcontrol(
            "emulate", "--interface", "socketcan", "--channel", self.channel,
            "--config", str(self.config / "emulator.toml"), "--robot", str(self.config / "robot.toml"),
            *extra), self.workdir, self.env())
        self.procs.append(self.emulator)

        def heartbeats() -> bool:
            ids = {f.can_id for f in self.capture().frames if not f.extended and not f.remote and f.dlc == 1}
            return all(0x700 + n in ids for n in NODES)
        wait_for("the emulator's heartbeats from nodes 1-4", heartbeats, START_TIMEOUT_S, self.procs, 0.5)

    def start_daemon(self) -> None:
        """`rtcontrol run` with this test as systemd: ready at READY=1 on the notify socket, which
        a thread keeps reading as systemd does (an unread datagram socket fills up after ten
        messages and then blocks the sender)."""
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(str(self.notify_path))
        self.notify.settimeout(0.5)
        self._notify_thread = threading.Thread(target=self._read_notify, name="notify", daemon=True)
        self._notify_thread.start()
        env = self.env()
        env["NOTIFY_SOCKET"] = str(self.notify_path)
        self.daemon = Proc("daemon", self.rtcontrol(
            "run", "--config", str(self.config), "--log-dir", str(self.logs), "--socket", str(self.control),
            "--stall-timeout", "0"), self.workdir, env)
        self.procs.append(self.daemon)
        wait_for("READY=1 from the daemon", lambda: "READY=1" in self.notifications,
                 START_TIMEOUT_S, self.procs)

    def _read_notify(self) -> None:
        sock = self.notify
        assert sock is not None
        while not self._closing:
            try:
                data = sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.notifications.extend(data.decode(errors="replace").splitlines())

    # -- operating ---------------------------------------------------------------------------
    def ctl(self, line: str) -> str:
        return control_request(self.control, line)

    def ctl_ok(self, line: str) -> str:
        reply = self.ctl(line)
        assert reply.startswith("ok"), f"'{line}' refused: {reply}\n" + self.describe()
        return reply

    def load_ok(self, file: Path) -> str:
        """`ctl load FILE`: the client reads the file and sends its text (load-text)."""
        from rtcontrol.runtime.control_socket import load_request

        reply = load_request(self.control, file, timeout=COMMAND_TIMEOUT_S)
        assert reply.startswith("ok"), f"load {file} refused: {reply}\n" + self.describe()
        return reply

    def enable(self, attempts: int = 30) -> str:
        """`enable`, asked again on the next cycle while the loop refuses it for want of fresh
        feedback from all four drives (an answer that came after the deadline in that cycle)."""
        reply = ""
        for _ in range(attempts):
            reply = self.ctl("enable")
            if reply.startswith("ok"):
                return reply
            assert "feedback" in reply, f"'enable' refused: {reply}\n" + self.describe()
            self.wait_cycles(1)
        raise AssertionError(f"'enable' refused {attempts} times: {reply}\n" + self.describe())

    def status(self) -> dict[str, Any]:
        reply = self.ctl_ok("status")
        return json.loads(reply[2:].strip())

    def wait_state(self, state: str, timeout: float = STATE_TIMEOUT_S) -> dict[str, Any]:
        """Poll the status until the loop is in `state`; a safe stop on the way fails at once."""
        holder: dict[str, Any] = {}

        def reached() -> bool:
            holder["status"] = st = self.status()
            if st.get("state") == "SAFE_STOPPED" and state != "SAFE_STOPPED":
                raise AssertionError(f"safe stop ({st.get('reason')}) while waiting for {state}: {st}\n"
                                     + self.describe())
            return st.get("state") == state
        try:
            wait_for(f"state {state}", reached, timeout, [p for p in self.procs if p is self.daemon], 0.5)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\nlast status: {holder.get('status')}") from None
        return holder["status"]

    def wait_cycles(self, count: int, timeout: float = STATE_TIMEOUT_S) -> dict[str, Any]:
        """Wait until the loop has run `count` more cycles than now."""
        start = int(self.status()["cycle"])
        holder: dict[str, Any] = {}

        def advanced() -> bool:
            holder["status"] = st = self.status()
            return int(st["cycle"]) >= start + count
        wait_for(f"{count} more cycles", advanced, timeout, [p for p in self.procs if p is self.daemon], 0.5)
        return holder["status"]

    def stop(self, proc: Proc | None, sig: int = signal.SIGTERM) -> int:
        assert proc is not None
        proc.signal(sig)
        return proc.wait(EXIT_TIMEOUT_S)

    def mcap_files(self) -> list[Path]:
        return sorted(self.logs.rglob("*.mcap"))

    def describe(self) -> str:
        return "\n".join(p.describe() for p in self.procs)

    def close(self) -> None:
        self._closing = True
        for p in reversed(self.procs):
            if p.alive():
                p.signal(signal.SIGTERM)
                try:
                    p.popen.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill_group()
        if self._notify_thread is not None:
            self._notify_thread.join(5)
        if self.notify is not None:
            self.notify.close()


def cansend(channel: str, frame: str) -> None:
    """Put one frame on the bus with can-utils' cansend (an outside process, as another node)."""
    subprocess.run(["cansend", channel, frame], check=True, timeout=60)


def _until_cut(records: Iterator[Any]) -> Iterator[Any]:
    """The records of a file up to where it was cut off (a killed writer leaves no footer)."""
    from mcap.exceptions import EndOfFile

    try:
        yield from records
    except EndOfFile:
        return


class LogContents:
    """What the MCAP files of one run hold, read with the mcap readers (not the project's code)."""

    def __init__(self, paths: list[Path]) -> None:
        from mcap.reader import NonSeekingReader, make_reader
        from mcap_ros2.decoder import DecoderFactory

        self.paths = paths
        self.with_summary: list[bool] = []
        self.events: list[dict[str, Any]] = []
        self.cycles: list[tuple[int, int, int]] = []     # (cycle, state, reason) from /cycle
        self.metadata: dict[str, dict[str, str]] = {}
        self.stats: list[dict[str, Any]] = []
        self.topics: set[str] = set()
        for path in paths:
            # A cleanly closed file has a footer and summary (the seeking reader needs them).
            with path.open("rb") as f:
                try:
                    self.with_summary.append(make_reader(f).get_summary() is not None)
                except Exception:
                    self.with_summary.append(False)
            # Contents with the stream reader, which also reads a file cut short.
            with path.open("rb") as f:
                reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
                for record in _until_cut(reader.iter_metadata()):
                    self.metadata.setdefault(record.name, dict(record.metadata))
            with path.open("rb") as f:
                reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
                for *_, decoded in _until_cut(reader.iter_decoded_messages(
                        topics=["/cycle"], log_time_order=False)):
                    self.cycles.append((int(decoded.cycle), int(decoded.state), int(decoded.reason)))
            with path.open("rb") as f:
                reader = NonSeekingReader(f)
                for _, channel, message in _until_cut(reader.iter_messages(log_time_order=False)):
                    self.topics.add(channel.topic)
                    if channel.message_encoding == "json":
                        payload = json.loads(message.data)
                        if channel.topic == "/events":
                            self.events.append(payload)
                        elif channel.topic == "/log_stats":
                            self.stats.append(payload)

    def event_texts(self) -> list[str]:
        return [str(e.get("message", "")) for e in self.events]
