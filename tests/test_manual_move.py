"""`ctl move X Y PSI`: a checked straight move from the held pose.

In lockstep on the emulator (System.move_to + LOAD + START, what the daemon does), and once
through the real daemon process and its control socket.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from test_daemon import START_TIMEOUT, DaemonProcess, NotifyListener, make_config
from test_integration import APP

from rtcontrol.core.validate import ConfigError
from rtcontrol.runtime.events import State
from rtcontrol.runtime.manual import parse_target
from rtcontrol.runtime.replay import read_log
from rtcontrol.runtime.tick import Command
from rtcontrol.system import System


def _wait(system, pred, timeout=120.0):
    end = time.monotonic() + timeout
    while not pred(system.loop.io):
        assert system.thread.is_alive() and time.monotonic() < end
        time.sleep(0.005)


def _holding(tmp_path, app=APP) -> System:
    system = System(app, emulator=True, lockstep=True, log_dir=tmp_path,
                    emulator_config=dict(APP.emulator or {}))
    system.start()
    _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est))
    assert system.loop.submit(Command.ENABLE, timeout=30)[0]
    _wait(system, lambda io: io.state == State.HOLDING)
    return system


def _finish(system: System) -> None:
    """Disable, then shut down (as test_integration.run does)."""
    try:
        if system.loop.io.state == State.HOLDING:
            assert system.loop.submit(Command.DISABLE, timeout=30)[0]
            _wait(system, lambda io: io.state == State.IDLE)
    finally:
        assert not system.shutdown()


def test_move_reaches_the_target_and_is_logged(tmp_path):
    system = _holding(tmp_path)
    target = (0.03, -0.02, 0.08)
    try:
        traj = system.move_to(target)
        assert system.loop.submit(Command.LOAD, traj, timeout=30)[0]
        ok, msg = system.loop.submit(Command.START, None, timeout=30)
        assert ok, msg
        _wait(system, lambda io: io.state == State.MOVING)
        _wait(system, lambda io: io.state == State.HOLDING)
        io = system.loop.io
        assert np.allclose(io.x_hold, target, atol=1e-12)
        assert math.hypot(io.x_true[0] - target[0], io.x_true[1] - target[1]) < 1e-4
    finally:
        _finish(system)
    log = read_log(next(tmp_path.glob("*.mcap")))
    assert any("move to (0.030000, -0.020000, 0.080000)" in str(t.get("text", "")) for t in log.texts)
    moving = log.records[log.records["state"] == State.MOVING]
    # a straight line: every reference point on the segment from the start to the target
    start = moving["x_ref"][0]
    d = np.array(target[:2]) - start[:2]
    rel = moving["x_ref"][:, :2] - start[:2]
    off = (d[0] * rel[:, 1] - d[1] * rel[:, 0]) / np.linalg.norm(d)
    assert np.abs(off).max() < 1e-9
    speed = np.hypot(moving["xd_ref"][:, 0], moving["xd_ref"][:, 1])
    assert speed.max() <= APP.controller.move_speed * (1 + 1e-9)


@pytest.mark.parametrize(("change", "target", "why"), [
    ({}, (0.5, 0.0, 0.0), "outside the workspace"),
    ({"arm_clearance": 0.07}, (0.05, 0.05, 0.0), "arm collision"),
    ({"min_leg_singularity": 0.95}, (0.05, 0.05, 0.0), "singularity"),
])
def test_move_refuses_unreachable_colliding_or_singular_targets(tmp_path, change, target, why):
    robot = dataclasses.replace(APP.robot, limits=dataclasses.replace(APP.robot.limits, **change))
    system = _holding(tmp_path, dataclasses.replace(APP, robot=robot))
    try:
        with pytest.raises(ConfigError, match=why):
            system.move_to(target)
        assert system.loop.io.state == State.HOLDING
    finally:
        _finish(system)


def test_target_parsing():
    assert parse_target(" 0.01 -0.02  0.1 ") == (0.01, -0.02, 0.1)
    for bad in ("", "1 2", "1 2 3 4", "a b c", "nan 0 0", "inf 0 0"):
        with pytest.raises(ValueError, match="move"):
            parse_target(bad)


def test_move_through_the_daemon(tmp_path):
    cfg = make_config(tmp_path / "cfg")
    notify = NotifyListener()
    d = DaemonProcess(cfg, tmp_path, notify)
    try:
        notify.wait_for(lambda m: m.get("READY") == "1", START_TIMEOUT)
        d.wait_status(lambda st: st.get("state") == "IDLE")
        assert d.ctl("move 0.02 0.01 0.05").startswith("error move needs HOLDING")
        assert d.ctl("move 1 2").startswith("error 'move' needs a target")
        assert d.ctl("enable") == "ok enabling"
        d.wait_status(lambda st: st["state"] == "HOLDING")
        reply = d.ctl("move 0.5 0 0")
        assert reply.startswith("error") and "workspace" in reply, reply
        reply = d.ctl("move 0.02 0.01 0.05")
        # accepted and started; the motion itself is checked in lockstep above (a real-time run
        # on a loaded shared machine may overrun, which is not what this test is about)
        assert reply.startswith("ok") and "started" in reply, reply
        assert d.status()["loaded"] is True
    finally:
        d.kill()
        notify.close()
