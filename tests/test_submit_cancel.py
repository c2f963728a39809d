"""A command whose `submit` timed out is withdrawn: it never runs when the loop moves on.

Lockstep (design.md 9): the loop's clock is fake, so a loop held inside a cycle does not see any
time pass (no stall fault); the hold is a transport whose `start_cycle` waits on an event.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

from rtcontrol.config import load_config_dir
from rtcontrol.runtime.events import Command, State
from rtcontrol.system import System

ROOT = Path(__file__).resolve().parents[1]
APP = load_config_dir(ROOT / "configs")
PAPER = ROOT / "configs/trajectories/paper_spiral_arc.toml"


class HeldTransport:
    """The real transport, with a gate in front of each cycle."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.open = threading.Event()
        self.open.set()
        self.held = threading.Event()     # the loop waits at the gate

    def start_cycle(self, cycle: int, t_ns: int) -> None:
        if not self.open.is_set():
            self.held.set()
            self.open.wait(60)
            self.held.clear()
        self._inner.start_cycle(cycle, t_ns)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def _wait(system: System, pred, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while not pred(system.loop.io):
        assert system.thread is not None and system.thread.is_alive(), "control loop ended"
        assert time.monotonic() < end, "timed out"
        time.sleep(0.002)


def _cycles(system: System, n: int) -> None:
    c = system.loop.io.cycle
    _wait(system, lambda io: io.cycle >= c + n)


def test_commands_that_timed_out_while_the_loop_was_held_never_run(tmp_path):
    gates: list[HeldTransport] = []

    def wrap(tr):
        gates.append(HeldTransport(tr))
        return gates[-1]

    system = System(APP, emulator=True, lockstep=True, log_dir=tmp_path, wrap_transport=wrap)
    system.start()
    gate = gates[0]
    loop = system.loop
    try:
        _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est))
        traj = system.load_trajectory(PAPER)

        # IDLE: `enable` and `load` would both be accepted
        gate.open.clear()
        assert gate.held.wait(60)
        replies = [loop.submit(command, arg, timeout=0.2)
                   for command, arg in ((Command.ENABLE, None), (Command.LOAD, traj))]
        gate.open.set()
        _cycles(system, 200)                    # ENABLING would have taken far fewer cycles
        assert loop.io.state == State.IDLE
        assert system.tick.s.loaded is None
        for ok, message in replies:             # and the caller was told so
            assert not ok and "cancelled" in message, message

        # MOVING: `stop` and `pause` would both be accepted
        assert loop.submit(Command.ENABLE, timeout=30)[0]
        _wait(system, lambda io: io.state == State.HOLDING)
        assert loop.submit(Command.LOAD, traj, timeout=30)[0]
        assert loop.submit(Command.START, system.start_arg(), timeout=30)[0]
        _wait(system, lambda io: io.state == State.MOVING)
        _cycles(system, 20)
        gate.open.clear()
        assert gate.held.wait(60)
        replies = [loop.submit(command, timeout=0.2) for command in (Command.STOP, Command.PAUSE)]
        gate.open.set()
        _cycles(system, 100)
        assert loop.io.state == State.MOVING    # neither the stop nor the pause ran
        for ok, message in replies:
            assert not ok and "cancelled" in message, message
        # the loop still takes commands: the same `stop`, not timed out, is accepted and acts
        assert loop.submit(Command.STOP, timeout=30)[0]
        _wait(system, lambda io: io.state != State.MOVING)
    finally:
        gate.open.set()
        system.shutdown()


def test_a_command_withdrawn_at_the_moment_the_loop_looks_never_breaks_the_loop(tmp_path):
    """Many submits with timeouts around one cycle: each either ran (ok or a verdict) or was
    cancelled, and the loop thread never fails on a withdrawn entry."""
    system = System(APP, emulator=True, lockstep=True, log_dir=tmp_path)
    system.start()
    try:
        _wait(system, lambda io: io.cycle > 3)
        outcomes = set()
        for i in range(300):
            ok, message = system.loop.submit(Command.DISABLE, timeout=0.0005 * (i % 7))
            outcomes.add("cancelled" if "cancelled" in message else "answered")
        _cycles(system, 20)
        assert system.thread.is_alive()
        assert system.loop.io.state == State.IDLE
        assert "answered" in outcomes
    finally:
        system.shutdown()
