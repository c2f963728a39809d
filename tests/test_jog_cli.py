"""`rtcontrol ctl jog`: parsing and the one-line refusals of the client (no daemon needed)."""

from __future__ import annotations

import math
import re
import subprocess
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_integration import ROOT

from rtcontrol.exitcodes import ExitCode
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
