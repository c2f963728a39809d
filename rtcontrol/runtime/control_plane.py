"""The control socket served by a process of its own, so clients cost the loop's interpreter nothing.

    daemon (loop, tick, bus)                       control-plane process
    ------------------------                       ---------------------
    binds the Unix socket (refuses a second        serves the inherited listener with
    daemon before the bus is touched)        -->   ControlServer: parsing, limits, timeouts
    publishes {command: reply} (status, help)      answers argument-less requests of a published
    into a SharedSnapshot at PUBLISH_S       -->   command from the snapshot, in its I/O thread
    (the loop's part; the daemon's own part        (merges a reply's parts once per publication)
    at SLOW_PUBLISH_S and after each command)
    "control-link" thread: one request at a  <-->  forwards every other request (one at a time,
    time -> Daemon.handle_command / _payload       from its worker thread) over a socketpair
    holds the write end of a liveness pipe   -->   exits when it reads EOF (and PR_SET_PDEATHSIG)

A published reply is a string (sent as it is), or parts: JSON objects merged in order and sent as
"ok " + JSON. The status is two parts: the loop's fields (cheap, every PUBLISH_S) and the daemon's
view (log writer, planner, settings: ~10x the work, every SLOW_PUBLISH_S and after every forwarded
command). Whatever the publisher thread does holds the daemon's interpreter lock, and a loop thread
waking meanwhile waits for it up to the switch interval: building the whole status 20 times a
second took the 1 ms loop's wake-up lateness p99 from ~60 us to ~230 us.

A status flood, many clients or slow clients are the child's work: the daemon's interpreter (and
so the loop thread's GIL) sees a fixed publication rate and only the commands that reach it, one
at a time, at most `rate` per second. The child runs SCHED_OTHER at nice 10, so on a busy machine
the kernel prefers the loop. If the child dies, the daemon starts a new one on the same listener
(clients wait in the backlog meanwhile); after MAX_RESTARTS within RESTART_WINDOW_S it gives up
and the daemon stops the robot (docs/daemon.md).

Messages on the link are JSON in multiprocessing.connection frames (4-byte length + bytes):
    request {"id": N, "command": C, "argument": A}  |  {"id": N, "command": C, "name": S, "text": T}
    reply   {"id": N, "reply": "ok ..." | "error ..."}
    once    {"id": 0, "go": true}         the daemon, when its loop runs (the child starts early, to
                                          import while the bus starts, and waits for this)
    once    {"id": 0, "serving": true}    the child, when its server runs (the daemon then READY=1)
"""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from rtcontrol.runtime import control_socket
from rtcontrol.runtime.control_socket import ControlServer
from rtcontrol.runtime.snapshot import SharedSnapshot, SnapshotError

log = logging.getLogger("rtcontrol.control_plane")

PUBLISH_S = 0.05            # the loop's status fields are at most this old
SLOW_PUBLISH_S = 0.5        # the daemon's own, at most this (and fresh after every command)
LINK_TIMEOUT_S = 30.0       # the daemon answers a forwarded request within this, or it is an error
MAX_LINK_MESSAGE = control_socket.MAX_PAYLOAD * 2 + 4096   # a payload JSON-escaped, plus the frame
MAX_RESTARTS = 5
RESTART_WINDOW_S = 60.0
START_TIMEOUT_S = 30.0
PR_SET_PDEATHSIG = 1        # include/uapi/linux/prctl.h

CommandHandler = Callable[[str, str], str]
PayloadHandler = Callable[[str, str, str], str]
# {command: reply string | JSON object (a part of the reply)}
Publication = Callable[[], dict[str, Any]]


# -- the daemon's side ---------------------------------------------------------------------------

class ControlPlane:
    """Owns the listener and the snapshot, runs the link thread and (re)starts the child process.

    start() and restart() must be called from a thread that lives as long as the child should
    (the daemon's main thread): PR_SET_PDEATHSIG fires when the spawning thread ends."""

    def __init__(self, path: str, mode: int, handler: CommandHandler, payload_handler: PayloadHandler,
                 publish: Publication, *, publish_fast: Publication | None = None,
                 rate: float | None = None, on_exit: Callable[[], None] | None = None) -> None:
        self.path = os.path.abspath(path)
        self.mode = mode
        self.handler = handler
        self.payload_handler = payload_handler
        self.publish_fn = publish            # every SLOW_PUBLISH_S, and on publish(everything)
        self.publish_fast = publish_fast     # every PUBLISH_S; its parts come first in a reply
        self._slow: dict[str, bytes] | None = None
        self._slow_at = 0.0
        self.rate = rate
        self.on_exit = on_exit
        self.listener: socket.socket | None = None
        self._inode: tuple[int, int] | None = None
        self.snapshot: SharedSnapshot | None = None
        self.proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        self._restart_times: list[float] = []
        self._link: Connection | None = None
        self._link_sock: socket.socket | None = None
        self._alive_w = -1
        self._link_thread: threading.Thread | None = None
        self._publisher: threading.Thread | None = None
        self._quit = threading.Event()
        self._publish_lock = threading.Lock()
        self._serving = threading.Event()
        self.forwarded = 0

    def bind(self) -> None:
        """Create the socket file now (a second daemon is refused before the bus is touched)."""
        self.listener, self._inode = control_socket.bind_listener(self.path, self.mode)

    def prepare(self) -> None:
        """Start the child now (bind first): it imports while the daemon starts the bus, and
        serves only once start() says so."""
        if self.listener is None:
            self.bind()
        if self.snapshot is None:
            self.snapshot = SharedSnapshot.create()
        if self.proc is None:
            self._spawn()

    def start(self) -> None:
        self.prepare()
        self.publish()
        self._publisher = threading.Thread(target=self._publish_loop, name="status-publish", daemon=True)
        self._publisher.start()
        self._go()
        # READY=1 follows this: wait until the child serves (clients would wait in the backlog,
        # but readiness should mean answers)
        if not self._serving.wait(START_TIMEOUT_S):
            log.warning("control plane: its process did not report serving within %g s; "
                        "clients wait in the backlog", START_TIMEOUT_S)

    def _go(self) -> None:
        link = self._link
        if link is None:
            return
        try:
            link.send_bytes(json.dumps({"id": 0, "go": True}).encode())
        except OSError as exc:   # it died already: the daemon's supervision restarts it
            log.error("control plane: cannot reach its process: %s", exc)

    # -- publication ---------------------------------------------------------------------------

    def publish(self, everything: bool = True) -> None:
        """Write the current replies of the published commands into the snapshot: every part,
        or (everything=False) the fast part and the slow one only once it is SLOW_PUBLISH_S old."""
        snap = self.snapshot
        if snap is None:
            return
        with self._publish_lock:   # built and written in order: never an older one last
            try:
                now = time.monotonic()
                slow = self._slow
                if everything or slow is None or now - self._slow_at >= SLOW_PUBLISH_S:
                    slow = self._slow = {k: _dumps(v) for k, v in self.publish_fn().items()}
                    self._slow_at = now
                fast = self.publish_fast() if self.publish_fast is not None else {}
                data = compose_publication({k: _dumps(v) for k, v in fast.items()}, slow)
            except Exception:  # noqa: BLE001 - a status hiccup must not end publication
                log.exception("control plane: building the status snapshot failed")
                return
            try:
                snap.publish(data)
            except (SnapshotError, ValueError) as exc:
                log.error("control plane: %s", exc)

    def _publish_loop(self) -> None:
        while not self._quit.wait(PUBLISH_S):
            self.publish(everything=False)

    # -- the child -----------------------------------------------------------------------------

    def _spawn(self) -> None:
        assert self.listener is not None and self.snapshot is not None
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        alive_r, alive_w = os.pipe2(os.O_CLOEXEC)
        fds = (self.listener.fileno(), theirs.fileno(), self.snapshot.fd, alive_r)
        pkg_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
            env.pop(key, None)   # only the daemon talks to systemd
        cmd = [sys.executable, "-m", "rtcontrol.runtime.control_plane",
               "--listen-fd", str(fds[0]), "--link-fd", str(fds[1]), "--snapshot-fd", str(fds[2]),
               "--alive-fd", str(fds[3]), "--parent", str(os.getpid()), "--path", self.path,
               "--rate", str(self.rate or 0), "--log-level", logging.getLevelName(_effective_level())]
        try:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, pass_fds=fds, env=env)
        finally:
            theirs.close()
            os.close(alive_r)
        self._alive_w = alive_w
        self._link_sock = ours      # shut down to wake the link thread
        self._link = Connection(os.dup(ours.fileno()))
        self._link_thread = threading.Thread(target=self._serve_link, args=(self._link,),
                                             name="control-link", daemon=True)
        self._link_thread.start()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def restart(self) -> bool:
        """Start a new child after the old one died; False once it died too often (give up)."""
        now = time.monotonic()
        self._restart_times = [t for t in self._restart_times if now - t < RESTART_WINDOW_S]
        if len(self._restart_times) >= MAX_RESTARTS:
            return False
        self._restart_times.append(now)
        self._reap()
        self.restarts += 1
        self._serving.clear()
        self._spawn()
        self._go()
        return True

    def _reap(self) -> None:
        if self._alive_w >= 0:
            os.close(self._alive_w)
            self._alive_w = -1
        if self.proc is not None:
            if self.proc.poll() is None:
                try:
                    self.proc.wait(2.0)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
        link, self._link = self._link, None     # first: the link thread's end is not a death
        if self._link_sock is not None:
            try:
                self._link_sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._link_sock.close()
            self._link_sock = None
        if self._link_thread is not None and self._link_thread is not threading.current_thread():
            self._link_thread.join(LINK_TIMEOUT_S)
        if link is not None:
            link.close()

    def close(self) -> None:
        """Stop the child (its liveness pipe closes), stop publishing, remove the socket file."""
        self._quit.set()
        self._reap()
        if self._publisher is not None:
            self._publisher.join(2.0)
        if self.listener is not None:
            self.listener.close()
            self.listener = None
            control_socket.remove_socket_file(self.path, self._inode)
        if self.snapshot is not None:
            self.snapshot.close()
            self.snapshot = None

    # -- the link thread -----------------------------------------------------------------------

    def _serve_link(self, link: Connection) -> None:
        while True:
            try:
                raw = link.recv_bytes(MAX_LINK_MESSAGE)
            except (EOFError, OSError):
                break
            try:
                msg = json.loads(raw)
                ident = msg["id"]
            except (ValueError, KeyError, TypeError):
                log.error("control plane: malformed message on the link")
                break
            if msg.get("serving"):
                self._serving.set()
                continue
            reply = self._answer(msg)
            self.forwarded += 1
            self.publish()   # a status asked right after this reply shows its effect
            try:
                link.send_bytes(json.dumps({"id": ident, "reply": reply}).encode())
            except OSError:
                break
        if not self._quit.is_set() and link is self._link and self.on_exit is not None:
            self.on_exit()

    def _answer(self, msg: dict[str, Any]) -> str:
        try:
            command = str(msg["command"])
            if "text" in msg:
                return self.payload_handler(command, str(msg.get("name", "")), str(msg["text"]))
            return self.handler(command, str(msg.get("argument", "")))
        except Exception as exc:  # the handler's bug must not end the link
            log.exception("control plane: handler failed")
            return f"error internal: {type(exc).__name__}: {exc}"


def _dumps(value: Any) -> bytes:
    return json.dumps(value, separators=(",", ":")).encode()


def compose_publication(fast: dict[str, bytes], slow: dict[str, bytes]) -> bytes:
    """One JSON object {command: reply}: a command with parts on both sides gets the list
    [fast, slow]. The slow side is serialised once per SLOW_PUBLISH_S and spliced in as bytes."""
    items = []
    for key in {**fast, **slow}:
        parts = [p for p in (fast.get(key), slow.get(key)) if p is not None]
        value = parts[0] if len(parts) == 1 else b"[" + b",".join(parts) + b"]"
        items.append(_dumps(key) + b":" + value)
    return b"{" + b",".join(items) + b"}"


def render_reply(value: Any) -> str | None:
    """A published reply as sent to a client: a string as it is; a JSON object, or a list of
    them merged in order, as "ok " + JSON; anything else is not a reply (None: forward)."""
    if isinstance(value, str):
        return value
    if isinstance(value, dict):
        return "ok " + json.dumps(value, separators=(",", ":"))
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        merged: dict[str, Any] = {}
        for part in value:
            merged.update(part)
        return "ok " + json.dumps(merged, separators=(",", ":"))
    return None


def _effective_level() -> int:
    return logging.getLogger("rtcontrol").getEffectiveLevel()


# -- the child's side ----------------------------------------------------------------------------

class _Forwarder:
    """The child's worker thread sends one request at a time and waits for its reply."""

    def __init__(self, link: Connection) -> None:
        self.link = link
        self._next = 0
        self.broken = threading.Event()

    def __call__(self, msg: dict[str, Any]) -> str:
        if self.broken.is_set():
            return "error the controller does not answer (control link closed)"
        self._next += 1
        ident = self._next
        msg["id"] = ident
        try:
            self.link.send_bytes(json.dumps(msg).encode())
            deadline = time.monotonic() + LINK_TIMEOUT_S
            while True:
                left = deadline - time.monotonic()
                if left <= 0 or not self.link.poll(left):
                    return f"error the controller did not answer within {LINK_TIMEOUT_S:g} s"
                reply = json.loads(self.link.recv_bytes(MAX_LINK_MESSAGE))
                if reply.get("id") == ident:   # an answer to a request that timed out is dropped
                    return str(reply["reply"])
        except (EOFError, OSError, ValueError, KeyError):
            self.broken.set()
            return "error the controller does not answer (control link closed)"


def _published(snapshot: SharedSnapshot) -> Callable[[str, str], str | None]:
    state: dict[str, Any] = {"seq": -1, "replies": {}}

    def answer(command: str, argument: str) -> str | None:
        if argument:
            return None
        seq = snapshot.sequence()
        if seq != state["seq"]:
            try:
                data = snapshot.read()
            except SnapshotError:
                # the publisher was preempted in mid-write (a loaded machine): answer from the
                # last consistent copy, or forward (None) before the first; read again next time
                pass
            else:
                published = json.loads(data) if data else {}
                # rendered once per publication, not once per request
                state["replies"] = {k: render_reply(v) for k, v in published.items()} \
                    if isinstance(published, dict) else {}
                state["seq"] = seq
        return state["replies"].get(command)

    return answer


def _detach_from_parent(parent: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:      # the daemon died before prctl took effect
        os._exit(0)
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.nice(10)
    except (OSError, AttributeError):
        pass
    # Ctrl-C and SIGHUP are the daemon's; it stops this process in order
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)


def child_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rtcontrol-control-plane")
    for name in ("--listen-fd", "--link-fd", "--snapshot-fd", "--alive-fd", "--parent"):
        p.add_argument(name, type=int, required=True)
    p.add_argument("--path", default="control socket")
    p.add_argument("--rate", type=float, default=0.0)
    p.add_argument("--log-level", default="WARNING")
    args = p.parse_args(argv)
    _detach_from_parent(args.parent)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
                        format="control plane: %(message)s")
    listener = socket.socket(fileno=args.listen_fd)
    link = Connection(args.link_fd)
    snapshot = SharedSnapshot.attach(args.snapshot_fd)
    forward = _Forwarder(link)
    server = ControlServer(
        args.path, lambda command, argument: forward({"command": command, "argument": argument}),
        payload_handler=lambda command, name, text: forward({"command": command, "name": name,
                                                             "text": text}),
        rate=args.rate or None, inline=frozenset(), answer_inline=_published(snapshot))
    server.adopt(listener)
    # imported and set up: wait for the daemon's go (its loop runs), then serve
    try:
        go = json.loads(link.recv_bytes(4096))
    except (EOFError, OSError, ValueError):
        return 0
    if not go.get("go"):
        return 0
    # before the worker thread exists: the link has one writer at a time
    link.send_bytes(json.dumps({"id": 0, "serving": True}).encode())
    server.start()
    # The daemon holds the write end: EOF means it closed it (stop) or died.
    while True:
        ready, _, _ = select.select([args.alive_fd], [], [], 1.0)
        if ready and not os.read(args.alive_fd, 64):
            break
        if forward.broken.is_set() or os.getppid() != args.parent:
            break
    server.close()
    return 0


if __name__ == "__main__":
    sys.exit(child_main(sys.argv[1:]))
