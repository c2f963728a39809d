"""The control socket's line protocol over a real Unix socket, with a recording handler."""

from __future__ import annotations

import os
import socket
import stat
import threading

import pytest

from rtcontrol.runtime.control_socket import (
    ControlServer,
    ControlSocketError,
    format_reply,
    parse_request,
    request,
)


class Recorder:
    def __init__(self):
        self.calls: list[tuple[str, str]] = []
        self.lock = threading.Lock()

    def __call__(self, command: str, argument: str) -> str:
        with self.lock:
            self.calls.append((command, argument))
        if command == "boom":
            raise RuntimeError("handler bug")
        if command == "multiline":
            return "ok first\nsecond"
        if command == "noprefix":
            return "fine"
        if command == "echo":
            return f"ok {argument}"
        return f"error unknown command '{command}'"


@pytest.fixture
def server(tmp_path):
    handler = Recorder()
    srv = ControlServer(tmp_path / "ctl.sock", handler, max_line=256, max_clients=3)
    srv.start()
    yield srv, handler
    srv.close()


def connect(path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(10.0)
    sock.connect(str(path))
    return sock


def read_lines(sock: socket.socket, n: int) -> list[str]:
    data = b""
    while data.count(b"\n") < n:
        chunk = sock.recv(4096)
        if not chunk:
            break
        data += chunk
    return data.decode().splitlines()


def test_parse_request():
    assert parse_request(b"status") == ("status", "")
    assert parse_request(b"load /tmp/a b.toml\r") == ("load", "/tmp/a b.toml")
    assert parse_request(b"  enable  ") == ("enable", "")
    assert parse_request(b"\xff\xfe").startswith("error malformed")
    assert parse_request(b"sta\x00tus").startswith("error malformed")
    assert parse_request(b"").startswith("error empty")
    assert parse_request(b"STATUS").startswith("error malformed")
    assert parse_request(b"st@tus").startswith("error malformed")


def test_format_reply_is_one_line_with_a_valid_prefix():
    assert format_reply("ok a\nb") == b"ok a b\n"
    assert format_reply("error x") == b"error x\n"
    assert format_reply("ok") == b"ok\n"
    assert format_reply("okay").startswith(b"error internal")


def test_socket_file_mode_and_removal(server, tmp_path):
    srv, _ = server
    st = os.stat(srv.path)
    assert stat.S_ISSOCK(st.st_mode)
    assert stat.S_IMODE(st.st_mode) == 0o660
    srv.close()
    assert not os.path.exists(srv.path)


def test_requests_are_answered_in_order(server):
    srv, handler = server
    with connect(srv.path) as sock:
        sock.sendall(b"echo one\necho two words\nnope\n")
        assert read_lines(sock, 3) == ["ok one", "ok two words", "error unknown command 'nope'"]
    assert handler.calls == [("echo", "one"), ("echo", "two words"), ("nope", "")]
    assert request(srv.path, "echo three") == "ok three"


def test_malformed_input_is_refused_without_reaching_the_handler(server):
    srv, handler = server
    with connect(srv.path) as sock:
        sock.sendall(b"\xff\xfe\n\x01\x02\n\nUPPER\necho still works\n")
        replies = read_lines(sock, 5)
    assert [r.split(" ", 1)[0] for r in replies] == ["error"] * 4 + ["ok"]
    assert replies[-1] == "ok still works"
    assert handler.calls == [("echo", "still works")]


def test_oversized_line_is_refused_and_the_connection_closed(server):
    srv, handler = server
    with connect(srv.path) as sock:
        sock.sendall(b"echo " + b"x" * 5000)  # no newline, more than max_line
        replies = read_lines(sock, 2)
        assert replies == ["error request longer than 256 bytes"]
        assert sock.recv(10) == b""  # closed by the server
    assert handler.calls == []
    assert request(srv.path, "echo after") == "ok after"


def test_handler_errors_and_bad_replies_become_error_replies(server):
    srv, _ = server
    assert request(srv.path, "boom") == "error internal: RuntimeError: handler bug"
    assert request(srv.path, "multiline") == "ok first second"
    assert request(srv.path, "noprefix").startswith("error internal")
    assert request(srv.path, "echo alive") == "ok alive"


def test_last_request_without_newline_is_answered_at_eof(server):
    srv, _ = server
    with connect(srv.path) as sock:
        sock.sendall(b"echo tail")
        sock.shutdown(socket.SHUT_WR)
        assert read_lines(sock, 1) == ["ok tail"]


def test_too_many_clients_are_refused(server):
    srv, _ = server
    held = [connect(srv.path) for _ in range(3)]
    try:
        # a request on each held connection makes sure the server has registered all three
        for sock in held:
            sock.sendall(b"echo held\n")
            assert read_lines(sock, 1) == ["ok held"]
        with connect(srv.path) as extra:
            assert read_lines(extra, 1) == ["error too many clients"]
    finally:
        for sock in held:
            sock.close()
    assert request(srv.path, "echo free") == "ok free"


def test_a_silent_client_does_not_block_others(server):
    srv, _ = server
    with connect(srv.path) as silent:
        silent.sendall(b"echo half a requ")  # never completed
        assert request(srv.path, "echo other") == "ok other"


def test_stale_socket_is_replaced_and_live_one_refused(tmp_path):
    path = tmp_path / "ctl.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # file left behind, nobody listening
    srv = ControlServer(path, Recorder())
    srv.start()
    try:
        assert request(path, "echo fresh") == "ok fresh"
        with pytest.raises(ControlSocketError, match="another process is listening"):
            ControlServer(path, Recorder()).bind()
    finally:
        srv.close()
    path.write_text("not a socket")
    with pytest.raises(ControlSocketError, match="not a socket"):
        ControlServer(path, Recorder()).bind()
    with pytest.raises(ControlSocketError, match="longer than"):
        ControlServer(tmp_path / ("x" * 120), Recorder()).bind()


# -- texts, a worker for slow commands, deadlines, slots, rate -------------------------------------

class Texts:
    def __init__(self):
        self.calls: list[tuple[str, str, str]] = []

    def __call__(self, command: str, name: str, text: str) -> str:
        self.calls.append((command, name, text))
        return f"ok {name} {len(text.encode())}"


def text_server(tmp_path, handler=None, **kw):
    texts = Texts()
    srv = ControlServer(tmp_path / "t.sock", handler or Recorder(), payload_handler=texts, **kw)
    srv.start()
    return srv, texts


def test_a_text_travels_whole_and_requests_after_it_stay_in_order(tmp_path):
    srv, texts = text_server(tmp_path, max_payload=100_000)
    try:
        text = "name = 'caf\u00e9'\n" + "# pad\n" * 5000       # many recv()s, a multi-byte char
        data = text.encode()
        with connect(srv.path) as sock:
            sock.sendall(f"load-text {len(data)} my file.toml\n".encode() + data + b"echo after\n")
            assert read_lines(sock, 2) == [f"ok my file.toml {len(data)}", "ok after"]
        assert texts.calls == [("load-text", "my file.toml", text)]
    finally:
        srv.close()


@pytest.mark.parametrize("body, words", [(b"a = 1\n\x00", "binary"), (b"a = '\xe9'\n", "not UTF-8")])
def test_binary_or_non_utf8_text_is_refused_and_the_connection_stays_usable(tmp_path, body, words):
    srv, texts = text_server(tmp_path)
    try:
        with connect(srv.path) as sock:
            sock.sendall(f"load-text {len(body)} x.toml\n".encode() + body + b"echo still here\n")
            first, second = read_lines(sock, 2)
        assert first.startswith("error x.toml: ") and words in first
        assert second == "ok still here"
        assert texts.calls == []
    finally:
        srv.close()


def test_a_text_longer_than_the_limit_is_refused_before_it_is_read(tmp_path):
    srv, texts = text_server(tmp_path, max_payload=1000)
    try:
        with connect(srv.path) as sock:
            sock.sendall(b"load-text 1001 big.toml\n")
            assert read_lines(sock, 1) == ["error text longer than 1000 bytes (1001)"]
            assert sock.recv(100) == b""            # and the connection is closed
        assert texts.calls == []
    finally:
        srv.close()


def test_a_slow_command_holds_up_only_its_own_client(tmp_path):
    release = threading.Event()
    inner = Recorder()

    def handler(command, argument):
        if command == "wait":
            release.wait(30)
            return "ok waited"
        return inner(command, argument)

    srv = ControlServer(tmp_path / "s.sock", handler, inline=frozenset({"echo"}))
    srv.start()
    try:
        with connect(srv.path) as slow:
            slow.sendall(b"wait\necho queued behind it\n")
            # another client is answered while the first one's command is still running
            assert request(srv.path, "echo other") == "ok other"
            assert not release.is_set()
            release.set()
            assert read_lines(slow, 2) == ["ok waited", "ok queued behind it"]
    finally:
        release.set()
        srv.close()


def test_an_unfinished_request_gets_its_deadline(tmp_path):
    srv = ControlServer(tmp_path / "d.sock", Recorder(), request_timeout_s=0.5)
    srv.start()
    try:
        with connect(srv.path) as sock:
            sock.sendall(b"echo never fini")
            assert read_lines(sock, 1) == ["error request not complete within 0.5 s"]
        assert request(srv.path, "echo next") == "ok next"
    finally:
        srv.close()


def test_silent_connections_make_room_for_a_newcomer(tmp_path):
    srv = ControlServer(tmp_path / "e.sock", Recorder(), max_clients=2, evict_after_s=0.2)
    srv.start()
    silent = [connect(srv.path), connect(srv.path)]
    try:
        for sock in silent:        # both registered (each answered once), then silent
            sock.sendall(b"echo hi\n")
            assert read_lines(sock, 1) == ["ok hi"]
        reply = "error too many clients"
        for _ in range(100):        # until the silent ones are older than evict_after_s
            reply = request(srv.path, "echo newcomer")
            if reply.startswith("ok"):
                break
            threading.Event().wait(0.1)
        assert reply == "ok newcomer"
        assert srv.evicted >= 1
        lines = []
        for sock in silent:     # the evicted one has its line; the other one still waits
            sock.settimeout(1.0)
            try:
                lines.append(read_lines(sock, 1))
            except TimeoutError:
                lines.append([])
        assert ["error connection closed: all slots taken and this one was idle"] in lines
    finally:
        for sock in silent:
            sock.close()
        srv.close()


def test_a_flooding_client_cannot_starve_another_and_gets_no_unbounded_buffer(tmp_path):
    srv = ControlServer(tmp_path / "f.sock", Recorder(), rate=20.0, burst=1)
    srv.start()
    try:
        with connect(srv.path) as flood:
            flood.sendall(b"echo f\n" * 2000)       # pipelined, never read in this test
            # round-robin under the rate limit: the other client's one request comes next
            assert request(srv.path, "echo other", timeout=30) == "ok other"
            assert srv.requests < 2000
            assert all(len(c.outbuf) < 4096 and len(c.inbuf) <= 65536 + 4096
                       for c in list(srv._clients.values()))
    finally:
        srv.close()
