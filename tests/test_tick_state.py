"""The tick's carried state: one declaration (runtime.record.CARRIED), generated TickState.

The record is decoded by numpy here (an independent decoder), and the tick is run against the
emulator's mechanism as in test_tick.py.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol.config import load_config_dir
from rtcontrol.drivers.emulator.mechanism import Mechanism
from rtcontrol.runtime import tickio
from rtcontrol.runtime.events import Command, Reason, State
from rtcontrol.runtime.io import DriveRequest, DriveState
from rtcontrol.runtime.record import (
    CARRIED,
    OUTPUT_FIELDS,
    RECORD_DTYPE,
    RECORD_SIZE,
    TickIO,
    io_to_record,
    pack_io,
    unpack_io,
)
from rtcontrol.runtime.tick import Tick
from rtcontrol.trajectory_file import load_trajectory

ROOT = Path(__file__).resolve().parents[1]
APP = load_config_dir(ROOT / "configs")
TS = APP.controller.period_s
CPR = APP.robot.drive.counts_per_rev
LOGGED = [c for c in CARRIED if c.record]
STORED = [c for c in LOGGED if not c.restore_only]


def test_every_carried_field_is_a_tickstate_attribute_with_its_reset_value():
    s = tickio.TickState()
    assert set(tickio.TickState.__slots__) == {c.name for c in CARRIED}
    for c in CARRIED:
        want = eval(c.reset, {"math": math, "State": State, "Reason": Reason})  # noqa: S307 - our table
        got = getattr(s, c.name)
        assert got == want or (isinstance(want, list) and np.array_equal(got, want, equal_nan=True)), c.name
    s.x[0] = 1.0
    s.reset()
    assert math.isnan(s.x[0])   # reset builds fresh values, never shares a list between ticks
    assert tickio.TickState().x is not tickio.TickState().x


def test_the_record_has_the_carried_section_and_the_rerun_compares_every_stored_field():
    names = list(RECORD_DTYPE.names)
    own = [c for c in CARRIED if c.dtype]
    start = names.index(own[0].record)
    assert names[start:start + len(own)] == [c.record for c in own]   # in CARRIED order, contiguous
    for c in own:
        sub = RECORD_DTYPE.fields[c.record][0]
        assert (sub.base if sub.shape else sub) == np.dtype(c.dtype), c.name
        assert (sub.shape or (0,)) == ((c.length,) if c.length else (0,)), c.name
    for c in LOGGED:
        assert c.record in names, c.name
    assert {c.record for c in STORED} <= set(OUTPUT_FIELDS)
    assert not {c.record for c in LOGGED if c.restore_only} & set(OUTPUT_FIELDS)


def _random_record(rnd) -> np.ndarray:
    """Random values in every field of the record, written through numpy."""
    rec = np.zeros((), dtype=RECORD_DTYPE)
    for name in RECORD_DTYPE.names:
        sub = RECORD_DTYPE.fields[name][0]
        base = sub.base if sub.shape else sub
        n = int(np.prod(sub.shape)) if sub.shape else 1
        if base.kind == "f":
            vals = [rnd.uniform(-1e6, 1e6) for _ in range(n)]
        else:
            info = np.iinfo(base)
            vals = [rnd.randint(int(info.min), int(info.max)) for _ in range(n)]
        rec[name] = np.array(vals, dtype=base).reshape(sub.shape) if sub.shape else vals[0]
    rec["state"] = rnd.choice(list(State))
    rec["reason"] = rnd.choice(list(Reason))
    for flag in ("initialised", "quick", "shutdown"):
        rec[flag] = rnd.randint(0, 1)
    return rec


@settings(max_examples=40, deadline=None)
@given(st.randoms(use_true_random=False))
def test_load_then_store_gives_back_every_logged_field(rnd):
    rec = _random_record(rnd)
    io = TickIO()
    unpack_io(rec.tobytes(), 0, io)
    s = tickio.TickState()
    s.load(io)
    assert s.t_prev_ns == int(rec["t_ns"])
    out = TickIO()
    s.store(out)
    buf = bytearray(RECORD_SIZE)
    pack_io(buf, 0, out)
    back = np.frombuffer(bytes(buf), dtype=RECORD_DTYPE)[0]
    for c in STORED:
        assert np.array_equal(back[c.record], rec[c.record]), c.name
    assert back["t_ns"] == 0          # an input: restored from, never written
    assert isinstance(s.state, State) and isinstance(s.reason, Reason)
    assert isinstance(s.initialised, bool) and isinstance(s.x, list)


def _run_tick(n: int, watch):
    """Tick + mechanism through enable, load, start and part of the motion; watch(tick, k) after
    every cycle."""
    traj = load_trajectory(ROOT / "configs/trajectories/line_arc.toml", TS)
    tick = Tick(APP.robot, APP.controller)
    mech = Mechanism(APP.robot, APP.robot.home)
    io = TickIO()
    states = [DriveState.SWITCH_ON_DISABLED] * 4
    tau = [0.0] * 4
    script = {3: Command.ENABLE, 10: Command.LOAD, 12: Command.START}
    for k in range(1, n + 1):
        cmd = script.get(k, 0)
        io.payload = traj if cmd == Command.LOAD else None
        if cmd == Command.START:
            io.payload = tick.plan_move(tick.s.x_hold, tick.s.loaded.start)
        io.cycle, io.t_ns, io.command = k, k * round(TS * 1e9), int(cmd)
        io.q1M[:] = [round(q * CPR / (2 * math.pi)) * 2 * math.pi / CPR for q in mech.q]
        io.fresh[:] = [1, 1, 1, 1]
        io.drive_state[:] = [int(d) for d in states]
        tick.step(io)
        watch(tick, k, io)
        if io.request == DriveRequest.ENABLE:
            states = [DriveState.OPERATION_ENABLED] * 4
        mech.step(tau, TS)
        tau = list(io.tau_cmd) if states[0] == DriveState.OPERATION_ENABLED else [0.0] * 4
    return tick


# attributes of a Tick that change from cycle to cycle without being carried state: this cycle's
# events and command reply, the stage running, the estimate's residual and DK verdict (read by
# an ENABLE in the same cycle), the stage clock's readings
_PER_CYCLE = {"events", "reply", "_stage", "_residual_n", "_dk_ok_now", "stage_end_ns"}


def _plain(v):
    return v if isinstance(v, int | float | str | bool | type(None) | tuple | frozenset) else id(v)


def test_no_carried_state_outside_tickstate():
    """Every attribute of the Tick other than `s` and the per-cycle ones keeps its value and its
    object from the first cycle to the last (through enable, load, start and motion): the carried
    state is all in TickState."""
    seen: dict[str, object] = {}
    changed: set[str] = set()
    states: set[int] = set()

    def watch(tick, k, io):
        states.add(io.state)
        snap = {n: _plain(v) for n, v in vars(tick).items() if n != "s"}
        if k == 1:
            seen.update(snap)
            return
        changed.update(n for n in snap.keys() | seen.keys() if snap.get(n, "?") != seen.get(n, "?"))

    tick = _run_tick(400, watch)
    assert {State.HOLDING, State.MOVING} <= states
    assert changed <= _PER_CYCLE, changed - _PER_CYCLE
    assert tick.s.traj_phase in (1, 2)


def test_restore_from_the_stored_record_gives_the_same_state():
    """A fresh tick restored from the record of a cycle in motion holds the same logged state as
    the tick that wrote it."""
    keep = {}

    def watch(tick, k, io):
        if k == 300:
            keep["rec"] = io_to_record(io)
            keep["state"] = {c.name: getattr(tick.s, c.name) for c in LOGGED}

    tick = _run_tick(300, watch)
    other = Tick(APP.robot, APP.controller)
    other.s.loaded = tick.s.loaded
    other.restore(keep["rec"])
    for c in LOGGED:
        a, b = getattr(other.s, c.name), keep["state"][c.name]
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True), c.name
    assert other.s.traj_phase == tick.s.traj_phase and (other.s.active is None) == (tick.s.active is None)
