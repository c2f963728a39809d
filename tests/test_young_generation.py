"""The control loop and the in-process emulator leave no per-cycle objects in the collector's
young generation.

A young collection walks every container object that entered the young generation since the
last one, and holds the interpreter lock while it does. CPython counts only allocations towards
the next collection, and tuples from its free list are not counted: a hot path that keeps a few
tuples alive per cycle (the emulator kept a 20 000-entry pose history of three tuples each) lets the
generation fill with tens of thousands of objects between two rare collections. At 1 ms that
collection took 5-25 ms, every ~20 s, in whichever thread triggered it: the loop was held for
as long (tools/soak, docs/performance.md).

Here the real loop, controller and emulator run in lockstep over the virtual bus. After a full
collection the collector is paused, and the young generation is counted after thousands of cycles
while holding and while moving on the paper trajectory: what is still there is what the cycles
kept. The bound (one object per 20 cycles) is far below one per cycle, whatever the harness's own
few objects.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import tempfile
import time
from collections import Counter
from pathlib import Path

import pytest

from rtcontrol.config import load_config_dir
from rtcontrol.runtime.events import Command, State
from rtcontrol.system import System

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
PAPER = CONFIGS / "trajectories/paper_spiral_arc.toml"
APP = load_config_dir(CONFIGS)
CYCLES = 3000
PER_CYCLES = 20


def _wait(system: System, pred, timeout: float = 300.0) -> None:
    end = time.monotonic() + timeout
    while not pred(system.loop.io):
        assert system.thread.is_alive(), "control loop ended"
        assert time.monotonic() < end, "timed out"
        time.sleep(0.002)


def _young_after(system: System, cycles: int) -> Counter[str]:
    """Types of the objects in the young generation after `cycles` cycles with the collector off."""
    gc.collect()
    gc.disable()
    try:
        c0 = system.loop.io.cycle
        _wait(system, lambda io: io.cycle >= c0 + cycles)
        young = gc.get_objects(generation=0)
        kinds = Counter(type(o).__qualname__ for o in young)
        del young
        return kinds
    finally:
        gc.enable()


@pytest.mark.parametrize("controller", ["p", "pd_ff", "predictive"])
def test_cycles_keep_nothing_in_the_young_generation(controller):
    app = dataclasses.replace(APP, controller=dataclasses.replace(APP.controller, controller=controller))
    with tempfile.TemporaryDirectory() as tmp:
        system = System(app, emulator=True, lockstep=True, log_dir=tmp, emulator_config=APP.emulator)
        system.start()
        try:
            _wait(system, lambda io: io.cycle > 3 and all(math.isfinite(v) for v in io.x_est))
            traj = system.load_trajectory(PAPER)
            assert system.loop.submit(Command.ENABLE, timeout=60)[0]
            _wait(system, lambda io: io.state == State.HOLDING)
            holding = _young_after(system, CYCLES)
            assert system.loop.io.state == State.HOLDING
            assert system.loop.submit(Command.LOAD, traj, timeout=60)[0]
            assert system.loop.submit(Command.START, system.start_arg(), timeout=60)[0]
            _wait(system, lambda io: io.state == State.MOVING)
            moving = _young_after(system, CYCLES)
            assert system.loop.io.state == State.MOVING, "the trajectory is longer than the window"
        finally:
            system.shutdown()
    for what, kinds in (("holding", holding), ("moving", moving)):
        total = sum(kinds.values())
        assert total < CYCLES // PER_CYCLES, (
            f"{what}: {total} objects in the young generation after {CYCLES} cycles: {kinds.most_common(8)}")
