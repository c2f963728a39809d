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
