"""`rtcontrol ctl jog`: parsing and the one-line refusals of the client (no daemon needed)."""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_integration import ROOT

from rtcontrol.exitcodes import ExitCode
from rtcontrol.runtime.control_socket import ControlServer
from rtcontrol.runtime.manual import JOG_AXES, parse_jog


@given(axis=st.sampled_from(JOG_AXES), speed=st.floats(allow_nan=False, allow_infinity=False))
def test_axis_and_speed_become_a_velocity_along_that_axis(axis, speed):
    name, s, v = parse_jog(f"  {axis.upper() if speed > 0 else axis}   {speed!r} ")
    assert (name, s) == (axis, speed)
    expected = [0.0, 0.0, 0.0]
    expected[JOG_AXES.index(axis)] = speed
    assert list(v) == expected


def test_stop_is_a_zero_velocity():
    assert parse_jog("stop") == ("", 0.0, (0.0, 0.0, 0.0))


@pytest.mark.parametrize(("argument", "why"), [
    ("", "needs AXIS SPEED"), ("x", "needs AXIS SPEED"), ("x 1 2", "needs AXIS SPEED"),
    ("z 0.01", "unknown axis 'z'"), ("x fast", "must be a number (m/s)"),
    ("psi fast", "must be a number (rad/s)"), ("x nan", "finite"), ("y -inf", "finite"),
    ("x 1e999", "finite"), ("stop now", "unknown axis 'stop'"),
])
def test_bad_jog_arguments_are_refused_with_the_reason(argument, why):
    with pytest.raises(ValueError, match=re.escape(why)) as info:
        parse_jog(argument)
    assert "\n" not in str(info.value) and str(info.value).startswith("'jog'")


def _ctl(*args):
    return subprocess.run([sys.executable, "-m", "rtcontrol", "ctl", "--socket", "/nonexistent/ctl.sock",
                           *args], capture_output=True, text=True, cwd=ROOT, timeout=120,
                          stdin=subprocess.DEVNULL)


@pytest.mark.parametrize(("args", "code", "line"), [
    (("jog",), ExitCode.USAGE, "rtcontrol ctl: 'jog' needs AXIS SPEED"),
    (("jog", "q", "0.01"), ExitCode.USAGE, "rtcontrol ctl: 'jog': unknown axis 'q' (x, y or psi)"),
    (("jog", "x", "inf"), ExitCode.USAGE, "rtcontrol ctl: 'jog': SPEED must be finite, got 'inf'"),
    (("jog", "x", "0.01", "--for", "-1"), ExitCode.USAGE, "rtcontrol ctl: 'jog --for' takes a duration"),
    (("jog", "x", "0.01", "--for", "nan"), ExitCode.USAGE, "rtcontrol ctl: 'jog --for' takes a duration"),
    (("status", "--for", "1"), ExitCode.USAGE, "rtcontrol ctl: 'status' takes no argument"),
    (("jog", "x", "0.01"), ExitCode.UNREACHABLE, "rtcontrol ctl: cannot reach the daemon at /nonexistent"),
])
def test_client_refusals_are_one_line(args, code, line):
    out = _ctl(*args)
    assert out.returncode == code, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(line), out.stderr
    assert not out.stdout


def test_speed_zero_is_finite():
    assert math.isfinite(parse_jog("x 0")[1])


# -- the client's renewals, against the real control socket server with a recording handler ---
class JogHandler:
    """Answers `jog` like the daemon (the daemon's side is tested in test_jog_system), recording
    every request; refuses from request `refuse_from` on, like a daemon that safe-stopped."""

    def __init__(self, refuse_from: int | None = None) -> None:
        self.requests: list[str] = []
        self.refuse_from = refuse_from

    def __call__(self, command: str, argument: str) -> str:
        self.requests.append(f"{command} {argument}")
        if self.refuse_from is not None and len(self.requests) >= self.refuse_from:
            return "error jog needs HOLDING (or a jog in progress), state is SAFE_STOPPED"
        if argument == "stop":
            return "ok no jog in progress, holding"
        return "ok jogging x at +0.01 m/s (jogging at (+0.01 m/s, +0 m/s, +0 rad/s), deadman 0.2 s)"

    def wait_for(self, n: int, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while len(self.requests) < n:
            assert time.monotonic() < end, self.requests
            time.sleep(0.01)


@pytest.fixture
def jog_server(tmp_path):
    def make(refuse_from=None):
        handler = JogHandler(refuse_from)
        srv = ControlServer(tmp_path / "ctl.sock", handler)
        srv.start()
        servers.append(srv)
        return srv, handler
    servers: list[ControlServer] = []
    yield make
    for srv in servers:
        srv.close()


def _client(sock, *args, stdin=subprocess.DEVNULL, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "rtcontrol", "ctl", "--socket", str(sock), *args],
                            stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            **kwargs)


def _sigint_default() -> None:
    # A test runner started in the background (`cmd &` without job control) ignores SIGINT, and a
    # child inherits that: Python then installs no KeyboardInterrupt handler. An operator's
    # terminal delivers Ctrl-C with the default disposition; give the client that.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


RELEASED = "jog released: the deadman brakes it to rest"
FIRST = "jogging x at +0.01 m/s (jogging at (+0.01 m/s, +0 m/s, +0 rad/s), deadman 0.2 s)"


def test_client_renews_until_for_ends(jog_server):
    srv, handler = jog_server()
    p = _client(srv.path, "jog", "x", "0.01", "--for", "0.5")
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, out + err
    assert out.splitlines() == [FIRST, RELEASED]
    assert len(handler.requests) >= 2 and set(handler.requests) == {"jog x 0.01"}


def test_client_renews_until_stdin_ends(jog_server):
    srv, handler = jog_server()
    p = _client(srv.path, "jog", "x", "0.01", stdin=subprocess.PIPE)
    handler.wait_for(4)                     # it keeps renewing while its input stays open ...
    assert p.poll() is None
    p.stdin.close()                         # ... and lets go at its end
    p.stdin = None
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0 and out.splitlines() == [FIRST, RELEASED], out + err
    assert set(handler.requests) == {"jog x 0.01"}


def test_client_lets_go_on_ctrl_c(jog_server):
    srv, handler = jog_server()
    p = _client(srv.path, "jog", "x", "0.01", stdin=subprocess.PIPE, preexec_fn=_sigint_default)
    handler.wait_for(3)
    p.send_signal(signal.SIGINT)                      # its input stays open: only the signal ends it
    out, err = p.stdout.read(), p.stderr.read()
    p.wait(timeout=120)
    p.stdin.close()
    assert p.returncode == 0 and out.splitlines() == [FIRST, RELEASED], out + err
    n = len(handler.requests)
    time.sleep(0.3)                         # nothing more arrives once it has let go
    assert len(handler.requests) == n


def test_a_refused_renewal_ends_the_client_with_the_reason(jog_server):
    srv, handler = jog_server(refuse_from=3)
    p = _client(srv.path, "jog", "x", "0.01", stdin=subprocess.PIPE)   # input kept open
    out, err = p.stdout.read(), p.stderr.read()      # (both end when the client exits)
    p.wait(timeout=120)
    p.stdin.close()
    assert p.returncode == ExitCode.REFUSED and out.splitlines() == [FIRST]
    assert err.splitlines() == [
        "rtcontrol ctl: jog: jog needs HOLDING (or a jog in progress), state is SAFE_STOPPED"]
    assert len(handler.requests) == 3


def test_a_refused_first_request_is_one_line(jog_server):
    srv, handler = jog_server(refuse_from=1)
    p = _client(srv.path, "jog", "x", "0.01", "--for", "5")
    out, err = p.communicate(timeout=120)
    assert p.returncode == ExitCode.REFUSED and not out and len(err.splitlines()) == 1
    assert handler.requests == ["jog x 0.01"]


def test_jog_stop_is_sent_once(jog_server):
    srv, handler = jog_server()
    p = _client(srv.path, "jog", "stop", stdin=subprocess.PIPE)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0 and out.strip() == "no jog in progress, holding", out + err
    assert handler.requests == ["jog stop"]
