"""The daemon's local control socket: a Unix stream socket with a one-line request/reply protocol.

Protocol (UTF-8, documented for operators in docs/daemon.md):

    request:  COMMAND [ARGUMENT]\\n      one command per line; COMMAND is lower-case letters and '-',
                                        ARGUMENT is the rest of the line
              load-text LENGTH [NAME]\\n followed by exactly LENGTH bytes: a text the client read
                                        (a trajectory file), at most `max_payload` bytes
    reply:    ok [TEXT]\\n  |  error REASON\\n     exactly one reply line per request, in order

A connection may carry any number of requests. Lines longer than `max_line` bytes and payloads
longer than `max_payload` are answered with an error and the connection is closed (there is no way
to find the next request boundary reliably); lines that are not UTF-8 or hold control characters are
answered with an error and the connection stays usable. Nothing a client sends reaches the handler
unless it is a well-formed request, and an exception in the handler becomes an error reply.

One thread does all socket I/O around one selector, never blocking on a client:

- cheap commands (`inline`, e.g. status from a snapshot) are answered in that thread; every other
  command runs in one worker thread, so a command that waits for the loop (or checks a trajectory)
  holds up only the client that sent it;
- each connection has one request in flight: nothing more is read from it until its reply has been
  sent, so the kernel's socket buffer, not the daemon's memory, holds what a client pipelines;
- a request must be complete within `request_timeout_s` of its first byte and a reply taken within
  the same time, else the connection is closed; a connection without any request is closed after
  `idle_timeout_s`, and when all `max_clients` slots are taken the connection that has gone longest
  without a request (at least `evict_after_s`) makes room for the newcomer;
- requests and new connections from all clients together are limited to `rate` per second
  (a token bucket of `burst`), served round-robin: a flood costs the interpreter a bounded share of
  time, which is what keeps the control loop thread, sharing that interpreter, on time.
"""

from __future__ import annotations

import errno
import logging
import os
import queue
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

PayloadHandler = Callable[[str, str, str], str]
"""payload_handler(command, name, text) -> reply line, for `load-text` requests."""

MAX_LINE = 4096
MAX_PAYLOAD = 1 << 20          # a trajectory text; a real one is a few kB
MAX_CLIENTS = 8
BACKLOG = 32                   # connections waiting to be taken (or refused)
IDLE_TIMEOUT_S = 300.0
REQUEST_TIMEOUT_S = 10.0
EVICT_AFTER_S = 2.0
RATE = 100.0                   # requests + connections per second, all clients together
BURST = 20
INLINE_COMMANDS = frozenset({"status", "help"})
PAYLOAD_COMMANDS = frozenset({"load-text"})
_RECV = 65536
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


def parse_payload_header(argument: str, max_payload: int) -> tuple[int, str] | str:
    """`LENGTH [NAME]` of a payload request -> (length, name), or the error reply."""
    length_text, _, name = argument.partition(" ")
    if not length_text.isdigit():
        return "error malformed request: 'load-text' needs LENGTH [NAME]"
    length = int(length_text)
    if length > max_payload:
        return f"error text longer than {max_payload} bytes ({length})"
    return length, name.strip()


def check_text(data: bytes, max_payload: int = MAX_PAYLOAD) -> str:
    """The text of a payload, or raise ValueError with the one-line reason (used by both sides)."""
    if len(data) > max_payload:
        raise ValueError(f"longer than {max_payload} bytes")
    if b"\0" in data:
        raise ValueError("binary data (NUL bytes), not a text file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 text (byte {exc.start})") from None


def format_reply(reply: object) -> bytes:
    """One reply line: forced onto a single line and to start with 'ok' or 'error'."""
    text = " ".join(str(reply).split())
    if not (text == "ok" or text.startswith("ok ") or text.startswith("error ")):
        text = "error internal: malformed reply from the command handler"
    return text.encode("utf-8", "replace") + b"\n"


def bind_listener(path: str, mode: int = 0o660) -> tuple[socket.socket, tuple[int, int]]:
    """Create a listening Unix socket at `path` (replacing a stale one) with `mode`
    -> (socket, (st_dev, st_ino) of its file); raise ControlSocketError with a reason."""
    if len(os.fsencode(path)) > _MAX_SUN_PATH:
        raise ControlSocketError(errno.ENAMETOOLONG,
                                 f"control socket path longer than {_MAX_SUN_PATH} bytes: {path}")
    _remove_stale(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    try:
        # The file is created with the umask's mode; tighten before anyone can connect (listen).
        sock.bind(path)
        os.chmod(path, mode)
        st = os.stat(path)
        sock.listen(BACKLOG)
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        reason = exc.strerror or str(exc)
        raise ControlSocketError(exc.errno or errno.EIO,
                                 f"cannot create control socket {path}: {reason}") from exc
    return sock, (st.st_dev, st.st_ino)


def remove_socket_file(path: str, inode: tuple[int, int] | None) -> None:
    """Unlink `path` if it is still the socket file with `inode` (not a successor's)."""
    if inode is None:
        return
    try:
        st = os.stat(path)
        if (st.st_dev, st.st_ino) == inode:
            os.unlink(path)
    except OSError:
        pass


def _remove_stale(path: str) -> None:
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise ControlSocketError(errno.EEXIST, f"{path} exists and is not a socket")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    probe.settimeout(1.0)
    try:
        probe.connect(path)
    except (ConnectionRefusedError, FileNotFoundError):
        os.unlink(path)  # left behind by a process that died
        return
    except OSError as exc:
        raise ControlSocketError(exc.errno or errno.EIO, f"cannot probe {path}: {exc}") from exc
    finally:
        probe.close()
    raise ControlSocketError(errno.EADDRINUSE, f"another process is listening on {path}")


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    closing: bool = False        # no more requests; close once outbuf is flushed
    eof: bool = False            # the peer has shut down its side
    busy: bool = False           # a request is running in the worker
    draining: int = 0            # bytes discarded after our side was shut down
    payload: tuple[str, str, int, int] | None = None   # command, name, length, header size
    request_since: float | None = None   # first byte of the request being received
    output_since: float | None = None    # a reply waiting for the peer to read it
    last_active: float = field(default_factory=time.monotonic)
    last_request: float = field(default_factory=time.monotonic)   # connect or last reply
    interest: int = 0            # the selector events registered (0: not registered)
    shut: bool = False           # our side shut down after the last reply
    dropped: bool = False


class ControlServer:
    """Listen on `path` (mode `mode`) and answer each request line with `handler(command, argument)`."""

    def __init__(self, path: str | os.PathLike[str], handler: Handler, *, mode: int = 0o660,
                 payload_handler: PayloadHandler | None = None,
                 max_line: int = MAX_LINE, max_payload: int = MAX_PAYLOAD,
                 max_clients: int = MAX_CLIENTS, idle_timeout_s: float = IDLE_TIMEOUT_S,
                 request_timeout_s: float = REQUEST_TIMEOUT_S, evict_after_s: float = EVICT_AFTER_S,
                 rate: float | None = RATE, burst: int = BURST,
                 inline: frozenset[str] = INLINE_COMMANDS,
                 answer_inline: Callable[[str, str], str | None] | None = None) -> None:
        self.path = os.path.abspath(os.fspath(path))
        self.handler = handler
        self.payload_handler = payload_handler
        self.mode = mode
        self.max_line = max_line
        self.max_payload = max_payload
        self.max_clients = max_clients
        self.idle_timeout_s = idle_timeout_s
        self.request_timeout_s = request_timeout_s
        self.evict_after_s = evict_after_s
        self.rate = rate if rate and rate > 0 else None
        self.burst = max(1, int(burst))
        self.inline = inline
        # answer_inline(command, argument) -> a reply without waiting, or None: run it as usual
        self.answer_inline = answer_inline
        self.requests = 0
        self.rejected = 0           # malformed, oversized or refused requests and connections
        self.evicted = 0
        self.timed_out = 0
        self._tokens = float(self.burst)
        self._tokens_at = time.monotonic()
        self._listener: socket.socket | None = None
        self._listening = False
        self._inode: tuple[int, int] | None = None
        self._selector: selectors.BaseSelector | None = None
        self._clients: dict[int, _Client] = {}
        self._order: list[_Client] = []      # round-robin order of service
        self._turn = 0
        self._wake_r, self._wake_w = -1, -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._worker: threading.Thread | None = None
        self._jobs: queue.SimpleQueue[tuple[_Client, Callable[[], object]] | None] = queue.SimpleQueue()
        self._done: queue.SimpleQueue[tuple[_Client, object]] = queue.SimpleQueue()

    # -- set-up ------------------------------------------------------------------------------------

    def bind(self) -> None:
        """Create the socket file (replacing a stale one); raise ControlSocketError with a reason."""
        self._listener, self._inode = bind_listener(self.path, self.mode)

    def adopt(self, listener: socket.socket) -> None:
        """Serve a listening socket another process bound (and will remove): the control-plane
        process gets the daemon's. The socket file is left alone at close()."""
        listener.setblocking(False)
        self._listener = listener
        self._inode = None

    def start(self) -> None:
        """Bind (if not yet done) and serve in daemon threads 'control-socket' (all I/O) and
        'control-worker' (commands that may take time)."""
        if self._listener is None:
            self.bind()
        assert self._listener is not None
        self._selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._listen(True)
        self._worker = threading.Thread(target=self._work, name="control-worker", daemon=True)
        self._worker.start()
        self._thread = threading.Thread(target=self._serve, name="control-socket", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 2.0) -> None:
        """Stop serving, close every connection and remove the socket file (if it is still ours)."""
        self._stop.set()
        self._jobs.put(None)
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        self._cleanup()

    def _wake(self) -> None:
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass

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
            remove_socket_file(self.path, self._inode)

    # -- the worker thread -------------------------------------------------------------------------

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None or self._stop.is_set():
                return
            client, call = job
            reply = self._call(call)
            self._done.put((client, reply))
            self._wake()

    @staticmethod
    def _call(call: Callable[[], object]) -> object:
        try:
            return call()
        except Exception as exc:  # the handler's bug must not end the server
            log.exception("control socket: handler failed")
            return f"error internal: {type(exc).__name__}: {exc}"

    # -- the I/O thread ----------------------------------------------------------------------------

    def _serve(self) -> None:
        assert self._selector is not None
        while not self._stop.is_set():
            try:
                events = self._selector.select(timeout=self._next_timeout())
            except OSError as exc:  # e.g. the selector closed under us at shutdown
                if not self._stop.is_set():
                    log.error("control socket: select failed: %s", exc)
                return
            if self._stop.is_set():
                return
            accept = False
            for key, mask in events:
                if key.fileobj is self._listener:
                    accept = True
                elif key.fileobj == self._wake_r:
                    try:
                        os.read(self._wake_r, 4096)
                    except OSError:
                        pass
                else:
                    client = key.data
                    try:
                        if mask & selectors.EVENT_READ:
                            self._read(client)
                        if mask & selectors.EVENT_WRITE and not client.dropped:
                            self._flush(client)
                    except OSError as exc:
                        log.info("control socket: client dropped: %s", exc)
                        self._drop(client)
            self._collect_done()
            self._dispatch_ready()
            if accept:   # after the clients: a connection that closed frees its slot first
                self._accept()
            self._expire()
            self._listen(self._have_token())

    def _next_timeout(self) -> float | None:
        timeouts = []
        if self._clients:
            timeouts.append(min(self.request_timeout_s, self.evict_after_s, 1.0))
        if self.rate is not None and self._tokens < 1.0:
            timeouts.append((1.0 - self._tokens) / self.rate)
        return min(timeouts) if timeouts else None

    # token bucket over requests and connections of all clients
    def _have_token(self) -> bool:
        if self.rate is None:
            return True
        now = time.monotonic()
        self._tokens = min(float(self.burst), self._tokens + (now - self._tokens_at) * self.rate)
        self._tokens_at = now
        return self._tokens >= 1.0

    def _take_token(self) -> bool:
        if not self._have_token():
            return False
        if self.rate is not None:
            self._tokens -= 1.0
        return True

    def _listen(self, on: bool) -> None:
        """Watch the listener only while a connection could be taken: others wait in the backlog."""
        if self._listener is None or self._selector is None or on == self._listening:
            return
        if on:
            self._selector.register(self._listener, selectors.EVENT_READ, None)
        else:
            self._selector.unregister(self._listener)
        self._listening = on

    def _accept(self) -> None:
        assert self._listener is not None and self._selector is not None
        # one per pass: the next select reports the closes that may free a slot for the next one
        if self._take_token():
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                self._tokens += 1.0 if self.rate is not None else 0.0   # nothing was accepted
                return
            except OSError as exc:  # EMFILE and friends: the daemon keeps running
                log.warning("control socket: accept failed: %s", exc)
                return
            sock.setblocking(False)
            if len(self._clients) >= self.max_clients and not self._evict_one():
                self.rejected += 1
                try:
                    sock.send(b"error too many clients\n")
                except OSError:
                    pass
                sock.close()
                return
            client = _Client(sock)
            self._clients[sock.fileno()] = client
            self._order.append(client)
            self._update_interest(client)

    def _evict_one(self) -> bool:
        """Close the connection that has gone longest without a request, if long enough."""
        now = time.monotonic()
        idle = [c for c in self._clients.values() if not c.busy]
        if not idle:
            return False
        victim = min(idle, key=lambda c: c.last_request)
        if now - victim.last_request < self.evict_after_s:
            return False
        self.evicted += 1
        try:
            victim.sock.send(b"error connection closed: all slots taken and this one was idle\n")
        except OSError:
            pass
        self._drop(victim)
        return True

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(_RECV)
        except (BlockingIOError, InterruptedError):
            return
        now = time.monotonic()
        client.last_active = now
        if not data:
            client.eof = True
        if client.closing:
            # After an oversized request the rest is discarded until the peer closes: closing a
            # socket with unread input sends a reset, which can destroy the error reply in flight.
            client.draining += len(data)
            if client.eof or client.draining > 16 * self.max_line:
                self._drop(client)
            return
        if data and not client.inbuf:
            client.request_since = now
        client.inbuf += data
        complete = self._complete(client)
        if complete is None and not client.closing:
            limit = self.max_line if client.payload is None else client.payload[3] + client.payload[2]
            if len(client.inbuf) > limit:
                self._refuse(client, f"error request longer than {self.max_line} bytes")
            elif client.eof:
                if client.inbuf.strip() and client.payload is None:
                    client.inbuf += b"\n"   # a last request without its newline
                elif client.inbuf.strip():
                    self._refuse(client, "error connection closed in the middle of a text")
                else:
                    client.inbuf.clear()
                    client.closing = True
        self._flush(client)

    def _complete(self, client: _Client) -> bool | None:
        """True when inbuf starts with a whole request; a payload header is parsed on the way."""
        if client.payload is None:
            newline = client.inbuf.find(b"\n")
            if newline < 0:
                return None
            if newline > self.max_line:
                self._refuse(client, f"error request longer than {self.max_line} bytes")
                return None
            head = bytes(client.inbuf[:newline])
            if head.startswith(tuple(c.encode() + b" " for c in PAYLOAD_COMMANDS)):
                parsed = parse_request(head)
                if isinstance(parsed, str):
                    return True          # answered as malformed by _answer
                header = parse_payload_header(parsed[1], self.max_payload)
                if isinstance(header, str):
                    self._refuse(client, header)
                    return None
                client.payload = (parsed[0], header[1], header[0], newline + 1)
            else:
                return True
        _, _, length, head_size = client.payload
        return True if len(client.inbuf) >= head_size + length else None

    def _refuse(self, client: _Client, reply: str) -> None:
        self.rejected += 1
        client.outbuf += format_reply(reply)
        client.inbuf.clear()
        client.payload = None
        client.closing = True
        client.request_since = None
        if client.eof:
            self._flush(client)

    def _dispatch_ready(self) -> None:
        """Serve at most one request per client per turn, round-robin, while tokens last."""
        progress = True
        while progress and self._order:
            progress = False
            turn = self._turn % len(self._order)
            self._turn = turn + 1
            for client in self._order[turn:] + self._order[:turn]:
                if client.dropped or client.busy or client.closing or client.outbuf:
                    continue
                if not self._complete(client):
                    continue
                if not self._take_token():
                    return
                self._dispatch(client)
                progress = True

    def _dispatch(self, client: _Client) -> None:
        self.requests += 1
        if client.payload is not None:
            command, name, length, head_size = client.payload
            data = bytes(client.inbuf[head_size:head_size + length])
            del client.inbuf[:head_size + length]
            client.payload = None
            client.request_since = time.monotonic() if client.inbuf else None
            try:
                text = check_text(data, self.max_payload)
            except ValueError as exc:
                self.rejected += 1
                self._reply(client, f"error {name or 'text'}: {exc}")
                return
            handler = self.payload_handler
            if handler is None:
                self._reply(client, f"error unknown command '{command}' (try 'help')")
                return
            self._run(client, command, lambda: handler(command, name, text))
            return
        newline = client.inbuf.find(b"\n")
        line = bytes(client.inbuf[:newline])
        del client.inbuf[:newline + 1]
        client.request_since = time.monotonic() if client.inbuf else None
        parsed = parse_request(line)
        if isinstance(parsed, str):
            self.rejected += 1
            self._reply(client, parsed)
            return
        command, argument = parsed
        answer = self.answer_inline
        if answer is not None:
            quick = self._call(lambda: answer(command, argument))
            if quick is not None:
                self._reply(client, quick)
                return
        self._run(client, command, lambda: self.handler(command, argument))

    def _run(self, client: _Client, command: str, call: Callable[[], object]) -> None:
        if command in self.inline:
            self._reply(client, self._call(call))
            return
        client.busy = True
        self._update_interest(client)
        self._jobs.put((client, call))

    def _collect_done(self) -> None:
        while True:
            try:
                client, reply = self._done.get_nowait()
            except queue.Empty:
                return
            client.busy = False
            if not client.dropped:
                self._reply(client, reply)

    def _reply(self, client: _Client, reply: object) -> None:
        now = time.monotonic()
        client.last_request = now
        client.outbuf += format_reply(reply)
        client.output_since = now
        if client.eof and not client.inbuf.strip():
            client.closing = True
        try:
            self._flush(client)
        except OSError:
            self._drop(client)

    def _flush(self, client: _Client) -> None:
        if client.dropped:
            return
        while client.outbuf:
            try:
                sent = client.sock.send(client.outbuf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # the peer went away (EPIPE, ECONNRESET)
                self._drop(client)
                return
            del client.outbuf[:sent]
        if not client.outbuf:
            client.output_since = None
            if client.closing and client.eof:
                self._drop(client)
                return
            if client.closing and not client.shut:
                client.shut = True
                try:
                    client.sock.shutdown(socket.SHUT_WR)  # the peer sees EOF; leftovers are drained
                except OSError:
                    self._drop(client)
                    return
        self._update_interest(client)

    def _update_interest(self, client: _Client) -> None:
        """Read only what can be acted on: nothing while a request waits, runs or is answered."""
        if client.dropped or self._selector is None:
            return
        want = 0
        if client.outbuf:
            want |= selectors.EVENT_WRITE
        if client.closing:
            if not client.eof:
                want |= selectors.EVENT_READ      # drain until the peer closes
        elif not (client.busy or client.outbuf or client.eof) and not self._complete_quiet(client):
            want |= selectors.EVENT_READ
        if want == client.interest:
            return
        if client.interest == 0:
            self._selector.register(client.sock, want, client)
        elif want == 0:
            self._selector.unregister(client.sock)
        else:
            self._selector.modify(client.sock, want, client)
        client.interest = want

    def _complete_quiet(self, client: _Client) -> bool:
        if client.payload is not None:
            return len(client.inbuf) >= client.payload[3] + client.payload[2]
        return b"\n" in client.inbuf

    def _expire(self) -> None:
        now = time.monotonic()
        for client in list(self._clients.values()):
            if client.busy:
                continue
            if client.output_since is not None and now - client.output_since > self.request_timeout_s:
                self.timed_out += 1
                log.info("control socket: dropping a client that does not read its replies")
                self._drop(client)
            elif client.closing:
                if now - client.last_active > min(self.request_timeout_s, 5.0):
                    self._drop(client)
            elif (client.request_since is not None and not self._complete_quiet(client)
                    and now - client.request_since > self.request_timeout_s):
                self.timed_out += 1
                self._refuse(client, f"error request not complete within {self.request_timeout_s:g} s")
                self._flush(client)
            elif (client.request_since is None and not client.inbuf
                    and now - max(client.last_active, client.last_request) > self.idle_timeout_s):
                self._drop(client)

    def _drop(self, client: _Client) -> None:
        if client.dropped:
            return
        client.dropped = True
        self._clients.pop(client.sock.fileno(), None)
        try:
            self._order.remove(client)
        except ValueError:
            pass
        if self._selector is not None and client.interest:
            try:
                self._selector.unregister(client.sock)
            except (KeyError, ValueError):
                pass
        client.interest = 0
        client.sock.close()


def request(path: str | os.PathLike[str], line: str, timeout: float = 10.0,
            payload: bytes | None = None) -> str:
    """Client side: send one request line (and its payload, for `load-text`) and return the reply
    line (without the newline).

    Raises OSError when the daemon cannot be reached and TimeoutError when it does not answer.
    """
    deadline = time.monotonic() + timeout
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC) as sock:
        sock.settimeout(timeout)
        while True:
            try:
                sock.connect(os.fspath(path))
                break
            except BlockingIOError:
                # the daemon's backlog is full for the moment (it takes connections at a bounded
                # rate): try again until the timeout
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{os.fspath(path)}: the daemon takes no connection") from None
                time.sleep(0.02)
        sock.settimeout(max(0.001, deadline - time.monotonic()))
        try:
            sock.sendall(line.encode("utf-8") + b"\n" + (payload or b""))
        except (BrokenPipeError, ConnectionResetError):
            pass   # refused at once (e.g. "error too many clients"): its reason may be readable
        reply = bytearray()
        while b"\n" not in reply:
            try:
                chunk = sock.recv(4096)
            except ConnectionResetError:
                break
            if not chunk:
                break
            reply += chunk
    text = reply.split(b"\n", 1)[0].decode("utf-8", "replace")
    if not text:
        raise ConnectionError(f"{os.fspath(path)}: connection closed without a reply")
    return text


class TextFileError(ValueError):
    """A file `read_text_file` refuses; the message is one line naming the file."""


def read_text_file(path: str | os.PathLike[str], max_bytes: int = MAX_PAYLOAD) -> tuple[str, bytes]:
    """Client side of `load`: read a regular file with the caller's own permissions, without
    blocking and never more than `max_bytes` + 1 bytes -> (text, its UTF-8 bytes). Devices, FIFOs,
    directories, oversized, binary and non-UTF-8 files raise TextFileError."""
    name = os.fspath(path)
    try:
        # O_NONBLOCK: opening a FIFO without a writer must not wait for one
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        raise TextFileError(f"{name}: cannot open: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                    else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
                    else "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
            raise TextFileError(f"{name}: {kind}, not a regular file")
        if st.st_size > max_bytes:
            raise TextFileError(f"{name}: {st.st_size} bytes, more than the {max_bytes} accepted")
        chunks = []
        left = max_bytes + 1          # the file may grow after fstat
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 16))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    except OSError as exc:
        raise TextFileError(f"{name}: cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    try:
        text = check_text(data, max_bytes)
    except ValueError as exc:
        raise TextFileError(f"{name}: {exc}") from None
    if not text.strip():
        raise TextFileError(f"{name}: empty file")
    return text, data


def load_request(path: str | os.PathLike[str], file: str | os.PathLike[str],
                 timeout: float = 10.0) -> str:
    """Send a trajectory file's text as `load-text`; TextFileError before anything is sent."""
    _, data = read_text_file(file)
    name = " ".join(os.path.basename(os.fspath(file)).split()) or "trajectory"
    return request(path, f"load-text {len(data)} {name}", timeout=timeout, payload=data)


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
