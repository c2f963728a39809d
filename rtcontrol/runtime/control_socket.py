"""The daemon's local control socket: a Unix stream socket with a one-line request/reply protocol.

Protocol (UTF-8, documented for operators in docs/daemon.md):

    request:  COMMAND [ARGUMENT]\\n      one command per line; COMMAND is lower-case letters and '-',
                                        ARGUMENT is the rest of the line (a path may contain spaces)
    reply:    ok [TEXT]\\n  |  error REASON\\n     exactly one reply line per request, in order

A connection may carry any number of requests. Lines longer than `max_line` bytes are answered with
an error and the connection is closed (there is no way to find the next line boundary reliably);
lines that are not UTF-8 or hold control characters are answered with an error and the connection
stays usable. Nothing a client sends reaches the handler unless it is a well-formed line, and an
exception in the handler becomes an error reply: the control loop never sees the socket.

The server runs in its own (normal-priority) thread around one selector, so it blocks in the kernel
(without the GIL) while nobody talks to it, and handles one request at a time.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import selectors
import socket
import stat
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

Handler = Callable[[str, str], str]
"""handler(command, argument) -> reply line ("ok ..." or "error ..."), without the newline."""

MAX_LINE = 4096
MAX_CLIENTS = 8
IDLE_TIMEOUT_S = 300.0
MAX_PENDING_OUTPUT = 65536
_MAX_SUN_PATH = 107  # sun_path is 108 bytes including the terminator

_COMMAND = re.compile(r"[a-z][a-z0-9-]{0,31}")
_CONTROL = re.compile(r"[\x00-\x08\x0a-\x1f\x7f]")


class ControlSocketError(OSError):
    """The socket could not be created (bad path, in use by another process, permissions)."""


def parse_request(raw: bytes) -> tuple[str, str] | str:
    """Split one request line (without its newline) into (command, argument), or return the error
    reply for a malformed line."""
    if raw.endswith(b"\r"):
        raw = raw[:-1]
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        return "error malformed request: not UTF-8"
    if _CONTROL.search(text):
        return "error malformed request: control characters"
    text = text.strip()
    if not text:
        return "error empty request (try 'help')"
    command, _, argument = text.partition(" ")
    if not _COMMAND.fullmatch(command):
        return "error malformed request: a command is lower-case letters, digits and '-'"
    return command, argument.strip()


def format_reply(reply: object) -> bytes:
    """One reply line: forced onto a single line and to start with 'ok' or 'error'."""
    text = " ".join(str(reply).split())
    if not (text == "ok" or text.startswith("ok ") or text.startswith("error ")):
        text = "error internal: malformed reply from the command handler"
    return text.encode("utf-8", "replace") + b"\n"


@dataclass
class _Client:
    sock: socket.socket
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    closing: bool = False        # no more requests; close once outbuf is flushed
    eof: bool = False            # the peer has shut down its side
    draining: int = 0            # bytes discarded after our side was shut down
    last_active: float = field(default_factory=time.monotonic)


class ControlServer:
    """Listen on `path` (mode `mode`) and answer each request line with `handler(command, argument)`."""

    def __init__(self, path: str | os.PathLike[str], handler: Handler, *, mode: int = 0o660,
                 max_line: int = MAX_LINE, max_clients: int = MAX_CLIENTS,
                 idle_timeout_s: float = IDLE_TIMEOUT_S) -> None:
        self.path = os.path.abspath(os.fspath(path))
        self.handler = handler
        self.mode = mode
        self.max_line = max_line
        self.max_clients = max_clients
        self.idle_timeout_s = idle_timeout_s
        self.requests = 0
        self.rejected = 0           # malformed, oversized or refused connections
        self._listener: socket.socket | None = None
        self._inode: tuple[int, int] | None = None
        self._selector: selectors.BaseSelector | None = None
        self._clients: dict[int, _Client] = {}
        self._wake_r, self._wake_w = -1, -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- set-up ------------------------------------------------------------------------------------

    def bind(self) -> None:
        """Create the socket file (replacing a stale one); raise ControlSocketError with a reason."""
        if len(os.fsencode(self.path)) > _MAX_SUN_PATH:
            raise ControlSocketError(errno.ENAMETOOLONG,
                                     f"control socket path longer than {_MAX_SUN_PATH} bytes: {self.path}")
        self._remove_stale()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            # The file is created with the umask's mode; tighten before anyone can connect (listen).
            sock.bind(self.path)
            os.chmod(self.path, self.mode)
            st = os.stat(self.path)
            self._inode = (st.st_dev, st.st_ino)
            sock.listen(self.max_clients)
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            reason = exc.strerror or str(exc)
            raise ControlSocketError(exc.errno or errno.EIO,
                                     f"cannot create control socket {self.path}: {reason}") from exc
        self._listener = sock

    def _remove_stale(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise ControlSocketError(errno.EEXIST, f"{self.path} exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        probe.settimeout(1.0)
        try:
            probe.connect(self.path)
        except (ConnectionRefusedError, FileNotFoundError):
            os.unlink(self.path)  # left behind by a process that died
            return
        except OSError as exc:
            raise ControlSocketError(exc.errno or errno.EIO, f"cannot probe {self.path}: {exc}") from exc
        finally:
            probe.close()
        raise ControlSocketError(errno.EADDRINUSE, f"another process is listening on {self.path}")

    def start(self) -> None:
        """Bind (if not yet done) and serve in a daemon thread named 'control-socket'."""
        if self._listener is None:
            self.bind()
        assert self._listener is not None
        self._selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=self._serve, name="control-socket", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 2.0) -> None:
        """Stop serving, close every connection and remove the socket file (if it is still ours)."""
        self._stop.set()
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        self._cleanup()

    def _cleanup(self) -> None:
        for client in list(self._clients.values()):
            self._drop(client)
        if self._selector is not None:
            self._selector.close()
            self._selector = None
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1
        if self._listener is not None:
            self._listener.close()
            self._listener = None
            try:
                st = os.stat(self.path)
                if (st.st_dev, st.st_ino) == self._inode:
                    os.unlink(self.path)
            except OSError:
                pass

    # -- the server thread -------------------------------------------------------------------------

    def _serve(self) -> None:
        assert self._selector is not None
        while not self._stop.is_set():
            try:
                events = self._selector.select(timeout=self._next_timeout())
            except OSError as exc:  # e.g. the selector closed under us at shutdown
                if not self._stop.is_set():
                    log.error("control socket: select failed: %s", exc)
                return
            # Clients first: a connection that closed frees its slot before a new one is accepted.
            events.sort(key=lambda event: event[0].fileobj is self._listener)
            for key, mask in events:
                if self._stop.is_set():
                    return
                if key.fileobj is self._listener:
                    self._accept()
                elif key.fileobj == self._wake_r:
                    continue
                else:
                    client = key.data
                    try:
                        if mask & selectors.EVENT_READ:
                            self._read(client)
                        if mask & selectors.EVENT_WRITE and client.sock.fileno() >= 0:
                            self._flush(client)
                    except OSError as exc:
                        log.info("control socket: client dropped: %s", exc)
                        self._drop(client)
            self._expire_idle()

    def _next_timeout(self) -> float | None:
        return min(self.idle_timeout_s, 5.0) if self._clients else None

    def _accept(self) -> None:
        assert self._listener is not None and self._selector is not None
        try:
            sock, _ = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # EMFILE and friends: the daemon keeps running
            log.warning("control socket: accept failed: %s", exc)
            return
        sock.setblocking(False)
        if len(self._clients) >= self.max_clients:
            self.rejected += 1
            try:
                sock.send(b"error too many clients\n")
            except OSError:
                pass
            sock.close()
            return
        client = _Client(sock)
        self._clients[sock.fileno()] = client
        self._selector.register(sock, selectors.EVENT_READ, client)

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        client.last_active = time.monotonic()
        eof = not data
        client.eof = client.eof or eof
        if client.closing:
            # After an oversized line the rest is discarded until the peer closes: closing a socket
            # with unread input sends a reset, which can destroy the error reply in flight.
            client.draining += len(data)
            if eof or client.draining > 16 * self.max_line:
                self._drop(client)
            return
        client.inbuf += data
        while not client.closing:
            newline = client.inbuf.find(b"\n")
            if newline < 0:
                break
            line = bytes(client.inbuf[:newline])
            del client.inbuf[:newline + 1]
            self._answer(client, line)
        if not client.closing and len(client.inbuf) > self.max_line:
            self.rejected += 1
            client.outbuf += format_reply(f"error request longer than {self.max_line} bytes")
            client.inbuf.clear()
            client.closing = True
        if eof and not client.closing:
            if client.inbuf.strip():  # a last request without its newline
                self._answer(client, bytes(client.inbuf))
            client.inbuf.clear()
            client.closing = True
        self._flush(client)

    def _answer(self, client: _Client, line: bytes) -> None:
        if len(line) > self.max_line:
            self.rejected += 1
            client.outbuf += format_reply(f"error request longer than {self.max_line} bytes")
            client.closing = True
            return
        parsed = parse_request(line)
        self.requests += 1
        if isinstance(parsed, str):
            self.rejected += 1
            reply: object = parsed
        else:
            command, argument = parsed
            try:
                reply = self.handler(command, argument)
            except Exception as exc:  # the handler's bug must not end the server
                log.exception("control socket: handler failed on %r", command)
                reply = f"error internal: {type(exc).__name__}: {exc}"
        client.outbuf += format_reply(reply)
        if len(client.outbuf) > MAX_PENDING_OUTPUT:  # a client that sends but never reads
            log.info("control socket: dropping a client that does not read its replies")
            client.outbuf.clear()
            client.closing = True

    def _flush(self, client: _Client) -> None:
        assert self._selector is not None
        while client.outbuf:
            try:
                sent = client.sock.send(client.outbuf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # the peer went away (EPIPE, ECONNRESET)
                self._drop(client)
                return
            del client.outbuf[:sent]
        if client.outbuf:
            self._selector.modify(client.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, client)
        elif client.closing and client.eof:
            self._drop(client)
        elif client.closing:
            try:
                client.sock.shutdown(socket.SHUT_WR)  # the peer sees EOF; its leftovers are drained
            except OSError:
                self._drop(client)
                return
            self._selector.modify(client.sock, selectors.EVENT_READ, client)
        else:
            self._selector.modify(client.sock, selectors.EVENT_READ, client)

    def _expire_idle(self) -> None:
        now = time.monotonic()
        for client in list(self._clients.values()):
            limit = min(self.idle_timeout_s, 5.0) if client.closing else self.idle_timeout_s
            if now - client.last_active > limit:
                self._drop(client)

    def _drop(self, client: _Client) -> None:
        fd = client.sock.fileno()
        if fd < 0:
            return
        self._clients.pop(fd, None)
        if self._selector is not None:
            try:
                self._selector.unregister(client.sock)
            except (KeyError, ValueError):
                pass
        client.sock.close()


def request(path: str | os.PathLike[str], line: str, timeout: float = 10.0) -> str:
    """Client side: send one request line and return the reply line (without the newline).

    Raises OSError when the daemon cannot be reached and TimeoutError when it does not answer.
    """
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC) as sock:
        sock.settimeout(timeout)
        sock.connect(os.fspath(path))
        sock.sendall(line.encode("utf-8") + b"\n")
        reply = bytearray()
        while b"\n" not in reply:
            chunk = sock.recv(4096)
            if not chunk:
                break
            reply += chunk
    text = reply.split(b"\n", 1)[0].decode("utf-8", "replace")
    if not text:
        raise ConnectionError(f"{os.fspath(path)}: connection closed without a reply")
    return text



DEFAULT_SOCKET = "/run/rtcontrol/control.sock"


def client_socket_path(env: dict[str, str] | os._Environ[str] | None = None,
                       run_dir: str = "/run/rtcontrol") -> str:
    """Where `rtcontrol ctl` connects without --socket: $RTCONTROL_SOCKET, else DEFAULT_SOCKET,
    else the socket of the one running unit instance (rtcontrol@IFACE: RUN_DIR/IFACE/control.sock)."""
    env = os.environ if env is None else env
    if env.get("RTCONTROL_SOCKET"):
        return env["RTCONTROL_SOCKET"]
    if not os.path.exists(DEFAULT_SOCKET):
        import glob  # noqa: PLC0415

        instances = glob.glob(os.path.join(glob.escape(run_dir), "*", "control.sock"))
        if len(instances) == 1:
            return instances[0]
    return DEFAULT_SOCKET
