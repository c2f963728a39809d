"""sd_notify over a real AF_UNIX datagram socket that the test binds (playing systemd's part)."""

from __future__ import annotations

import os
import socket
import uuid

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rtcontrol.runtime.notify import Notifier, NotifyError, parse_address, watchdog_interval_s


def parse_datagram(data: bytes) -> dict[str, str]:
    """systemd's reading of a notification: one NAME=value per line."""
    out = {}
    for line in data.decode().split("\n"):
        name, sep, value = line.partition("=")
        assert sep, f"line without '=': {line!r}"
        out[name] = value
    return out


@pytest.fixture
def path_listener(tmp_path):
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(5.0)
    yield path, sock
    sock.close()


@pytest.fixture
def abstract_listener():
    name = f"rtcontrol-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(5.0)
    yield "@" + name, sock
    sock.close()


def test_parse_address_forms():
    assert parse_address("/run/systemd/notify") == "/run/systemd/notify"
    assert parse_address("@abc") == b"\0abc"
    for bad in ("", "relative/path", "vsock:2:1234"):
        with pytest.raises(NotifyError):
            parse_address(bad)
    with pytest.raises(NotifyError):
        parse_address("/" + "x" * 200)


def test_watchdog_interval_honours_pid():
    assert watchdog_interval_s({}, 10) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000"}, 10) == 2.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "10"}, 10) == 0.5
    # meant for another process (e.g. a parent shell that exec'd something else): not ours
    assert watchdog_interval_s({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "11"}, 10) is None
    bad = ({"WATCHDOG_USEC": "abc"}, {"WATCHDOG_USEC": "0"}, {"WATCHDOG_USEC": "5", "WATCHDOG_PID": "x"})
    for env in bad:
        with pytest.raises(NotifyError):
            watchdog_interval_s(env, 10)


@pytest.mark.parametrize("listener", ["path_listener", "abstract_listener"])
def test_messages_arrive(listener, request):
    address, sock = request.getfixturevalue(listener)
    env = {"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid()),
           "OTHER": "kept"}
    notifier = Notifier.from_environ(env)
    try:
        # the variables are consumed so that child processes do not inherit them
        assert env == {"OTHER": "kept"}
        assert notifier.enabled and notifier.watchdog_s == 3.0
        assert notifier.ready("idle, drives disabled")
        assert parse_datagram(sock.recv(4096)) == {"READY": "1", "STATUS": "idle, drives disabled"}
        assert notifier.watchdog()
        assert parse_datagram(sock.recv(4096)) == {"WATCHDOG": "1"}
        assert notifier.status("state=IDLE")
        assert parse_datagram(sock.recv(4096)) == {"STATUS": "state=IDLE"}
        assert notifier.stopping()
        assert parse_datagram(sock.recv(4096)) == {"STOPPING": "1"}
        assert notifier.extend_timeout(1.5)
        assert parse_datagram(sock.recv(4096)) == {"EXTEND_TIMEOUT_USEC": "1500000"}
        assert notifier.sent == 5 and notifier.errors == 0
    finally:
        notifier.close()


def test_without_socket_everything_is_a_no_op():
    env = {"WATCHDOG_USEC": "1000000"}
    notifier = Notifier.from_environ(env)
    assert not notifier.enabled
    assert not notifier.watchdog_enabled  # no manager to ping
    assert notifier.ready() is False
    assert notifier.watchdog() is False


def test_send_failure_is_reported_not_raised(tmp_path):
    notifier = Notifier(str(tmp_path / "nobody-listens"))
    try:
        assert notifier.watchdog() is False
        assert notifier.watchdog() is False
        assert notifier.errors == 2
    finally:
        notifier.close()


@given(st.text(max_size=200))
def test_status_text_cannot_inject_assignments(text):
    name = f"rtcontrol-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(5.0)
    notifier = Notifier(b"\0" + name.encode())
    try:
        # surrogates cannot be encoded; everything else must go through as one STATUS line
        try:
            text.encode()
        except UnicodeEncodeError:
            return
        assert notifier.status(text)
        fields = parse_datagram(sock.recv(65536))
        assert list(fields) == ["STATUS"]
        assert fields["STATUS"] == " ".join(text.split())
    finally:
        notifier.close()
        sock.close()
