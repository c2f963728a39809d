"""`ctl jog` end to end: the emulated drives on python-can's virtual bus in lockstep, the jog's
renewals issued by the loop's script at fixed cycles, the MCAP log read back and re-run; and the
daemon process taking `jog` over its control socket, with the `rtcontrol ctl jog` client.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time

import numpy as np
import pytest
from test_daemon import START_TIMEOUT, DaemonProcess, NotifyListener, make_config, set_key
from test_integration import APP, ROOT

from rtcontrol.runtime import replay
from rtcontrol.runtime.events import Command, State
from rtcontrol.runtime.jog import JOG_PHASE
from rtcontrol.runtime.tick import Tick
from rtcontrol.system import System

JOG = APP.controller.jog
TS = APP.controller.period_s
WINDOW = round(JOG.deadman_s / TS)
RENEW = 25
RENEWALS = 12


def _wait(system, pred, timeout=120.0):
    end = time.monotonic() + timeout
    while not pred(system.loop.io):
        assert system.thread.is_alive() and time.monotonic() < end
        time.sleep(0.002)


class JogScript:
    """JOG (0, -v, 0) every RENEW cycles, RENEWALS times from the first cycle it is asked."""

    def __init__(self) -> None:
        self.first: int | None = None
        self.sent: list[int] = []

    def __call__(self, cycle, io):
        if self.first is None:
            self.first = cycle
        k = cycle - self.first
        if k % RENEW == 0 and k // RENEW < RENEWALS:
            self.sent.append(cycle)
            return Command.JOG, (0.0, -JOG.speed, 0.0)
        return None


@pytest.fixture(scope="module")
def jog_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("jog")
    system = System(APP, emulator=True, lockstep=True, log_dir=d, emulator_config=dict(APP.emulator or {}))
    system.start()
    script = JogScript()
    try:
        _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est))
        assert system.loop.submit(Command.ENABLE, timeout=30)[0]
        _wait(system, lambda io: io.state == State.HOLDING)
        system.loop.script = script
        _wait(system, lambda io: io.state == State.MOVING)
        _wait(system, lambda io: io.state == State.HOLDING)
        system.loop.script = None
        c = system.loop.io.cycle
        _wait(system, lambda io: io.cycle > c + 250)        # settle at rest
        assert system.loop.submit(Command.DISABLE, timeout=30)[0]
        _wait(system, lambda io: io.state == State.IDLE)
    finally:
        assert not system.shutdown()
    (f,) = sorted(d.glob("*.mcap"))
    return f, script.sent


def test_jog_is_logged_and_stops_within_the_bound(jog_log):
    f, sent = jog_log
    log = replay.read_log(f)
    r = log.records
    texts = [str(e.get("message", "")) for e in log.events]
    for needed in ("command accepted: JOG", "jog started",
                   "jog not renewed within the deadman window: braking to rest", "jog done, holding"):
        assert any(needed in t for t in texts), (needed, texts)
    jogs = r[r["command"] == Command.JOG]
    assert [int(c) for c in jogs["cycle"]] == sent and len(sent) == RENEWALS
    np.testing.assert_array_equal(jogs["jog_request"], [[0.0, -JOG.speed, 0.0]] * RENEWALS)
    moving = r[r["state"] == State.MOVING]
    assert np.all(moving["traj_phase"] == JOG_PHASE)
    # the reference from the last renewal to rest: the window at v, then the braking ramp
    v, a = JOG.speed, APP.controller.safety.braking_deceleration
    bound = WINDOW * v * TS + v * v / (2 * a)
    i_last = int(np.flatnonzero(r["cycle"] == sent[-1])[0])
    i_end = int(np.flatnonzero(r["state"] == State.MOVING)[-1]) + 1
    travel = r["x_ref"][i_last - 1][1] - r["x_ref"][i_end][1]
    assert bound - 1e-9 <= travel <= bound + a * TS * TS / 8 + 1e-9
    # the emulated platform (its true pose) stops within the bound plus the following error
    i_rest = int(np.flatnonzero(r["state"] == State.HOLDING)[-1])   # before the disable
    assert i_rest - i_end >= 200
    true_travel = r["x_true"][i_last - 1][1] - r["x_true"][i_rest][1]
    assert true_travel <= bound + APP.controller.safety.max_following_error
    assert abs(r["x_true"][i_rest][1] - r["x_true"][i_rest - 50][1]) < 2e-5       # at rest
    print(f"jog at {v} m/s, braking {a} m/s^2, window {WINDOW * TS:g} s: reference travel after "
          f"the last renewal {travel * 1e3:.4f} mm, platform {true_travel * 1e3:.4f} mm, bound "
          f"{bound * 1e3:.4f} mm")
    assert np.all(r["reason"][:i_rest + 1] == 0)   # (the shutdown at the end is SIGNAL)


def test_jog_log_reruns_bit_identical(jog_log):
    f, _ = jog_log
    log = replay.read_log(f)
    rep = replay.rerun(log, Tick.from_metadata)
    assert rep.identical, replay.format_rerun(rep)
    assert rep.cycles == len(log.records)


def _ctl(sock, *args, timeout=60):
    return subprocess.run([sys.executable, "-m", "rtcontrol", "ctl", "--socket", str(sock), *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=timeout, stdin=subprocess.DEVNULL)


def daemon_config(dst):
    """test_daemon's 10 ms configuration, with P gains for 10 ms (omega_n = 20 rad/s, damping
    ratio 0.9: the 2 ms gains, omega_n ~ 60 rad/s, oscillate with a 10 ms delay once moved).

    This daemon runs in real time on a shared machine, whose stalls (0.4 s seen) leave the
    emulated drives applying the last torque: gentle jogs and a wide following-error limit keep
    such a stall from ending in a safe stop. What a jog does is tested in lockstep above; this
    test is about the socket, the client and the daemon's replies."""
    cfg = make_config(dst)
    ctl = cfg / "controller.toml"
    for key, value in (("stiffness", "[870.0, 870.0, 3.3]"), ("damping", "[78.0, 78.0, 0.3]"),
                       ("speed", "0.005"), ("acceleration", "0.05"), ("angular_acceleration", "0.2"),
                       ("max_following_error", "0.05"), ("max_following_error_psi", "0.5")):
        set_key(ctl, key, value)
    return cfg


def _holding_again(d):
    """Wait for the jog to end; should the real-time daemon have stopped on its own meanwhile
    (a stall of the shared machine with torque applied, see daemon_config), reset and enable."""
    st = d.wait_status(lambda st: st["state"] in ("HOLDING", "SAFE_STOPPED"))
    if st["state"] == "HOLDING":
        return
    assert d.ctl("reset") == "ok fault reset"
    d.wait_status(lambda st: st["state"] == "IDLE")
    end = time.monotonic() + 60
    while (reply := d.ctl("enable")) != "ok enabling":   # until the fresh start-up pose is found
        assert time.monotonic() < end, reply
        time.sleep(0.1)
    d.wait_status(lambda st: st["state"] == "HOLDING")


def test_jog_through_the_daemon_and_the_client(tmp_path):
    cfg = daemon_config(tmp_path / "cfg")
    notify = NotifyListener()
    d = DaemonProcess(cfg, tmp_path, notify)
    try:
        notify.wait_for(lambda m: m.get("READY") == "1", START_TIMEOUT)
        d.wait_status(lambda st: st.get("state") == "IDLE")
        assert d.ctl("jog x 0.01") == "error jog needs HOLDING (or a jog in progress), state is IDLE"
        assert d.ctl("jog z 0.01") == "error 'jog': unknown axis 'z' (x, y or psi)"
        assert d.ctl("jog x 1 2") .startswith("error 'jog' needs AXIS SPEED")
        assert d.ctl("enable") == "ok enabling"
        d.wait_status(lambda st: st["state"] == "HOLDING")
        reply = d.ctl("jog x 1")
        assert reply == "error jog speed 1 m/s above the jog speed cap 0.005 m/s", reply
        out = _ctl(d.socket_path, "jog", "psi", "nan")
        assert out.returncode == 2
        assert out.stderr.strip() == "rtcontrol ctl: 'jog': SPEED must be finite, got 'nan'"
        out = _ctl(d.socket_path, "jog", "stop")
        assert out.returncode == 0 and out.stdout.strip() == "no jog in progress, holding"
        # one request, never renewed: status shows the jog, the deadman ends it
        reply = d.ctl("jog x -0.004")
        assert reply.startswith("ok jogging x at -0.004 m/s (jogging at (-0.004 m/s, +0 m/s, +0 rad/s), "
                                "deadman 0.2 s)"), reply
        st = d.status()
        if st["state"] == "MOVING":     # (a jog of 0.2 s: the status may come after its end)
            assert st["jog"]["requested"] in ([-0.004, 0.0, 0.0], [0.0, 0.0, 0.0])
            assert st["jog"]["limited"] == "ok" and 0.0 <= st["jog"]["deadman_left_s"] <= 0.2
        _holding_again(d)
        # the client renews for 0.3 s, then the deadman brakes the jog to rest
        out = _ctl(d.socket_path, "jog", "y", "0.004", "--for", "0.3")
        assert out.stdout.startswith("jogging y at +0.004 m/s (jogging at (+0 m/s, +0.004 m/s, +0 rad/s), "
                                     "deadman 0.2 s)\n"), out.stdout + out.stderr
        if out.returncode == 0:
            assert out.stdout.endswith("\njog released: the deadman brakes it to rest\n")
            d.wait_status(lambda st: st["state"] in ("HOLDING", "SAFE_STOPPED"))
        else:   # a safe stop meanwhile refuses the next renewal: one line naming the state
            assert out.returncode == 7, out.stdout + out.stderr
            (line,) = out.stderr.splitlines()
            assert line.startswith("rtcontrol ctl: jog: jog needs HOLDING (or a jog in progress), state is ")
    finally:
        d.kill()
        notify.close()
