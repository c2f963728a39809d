"""The transport's parts that depend on the drives' profiles: a SYNC without counter byte when
the drives do not all accept one, node-guarding requests at the guard time, the zero offset the
controller applies for drives without a home-offset object, and TPDO2 without 0x603F."""

from __future__ import annotations

import math
import struct
from dataclasses import replace

import pytest
from test_transport import SCALING, Rig

from rtcontrol.drivers.transport import CanTransport, NodeSetup


def _retransport(rig: Rig, **setup) -> None:
    rig.tr.close()
    cfg = replace(rig.cfg, sync_counter_overflow=setup.pop("counter", rig.cfg.sync_counter_overflow))
    rig.cfg = cfg
    setups = [NodeSetup(n, setup.get("scaling", SCALING), guard_time_ms=setup.get("guard", 0),
                        tpdo2_error_code=setup.get("error_code", True)) for n in (1, 2, 3, 4)]
    rig.tr = CanTransport(rig.bus, cfg, setups, barrier=rig.drives.barrier, frame_clock=rig.frame_clock)


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_sync_without_counter_is_empty(rig):
    _retransport(rig, counter=0)
    for _ in range(20):
        rig.cycle()
    assert rig.drives.syncs == [b""] * 20
    assert rig.fb.sync_counter == 0


def test_guard_requests_every_guard_time(rig):
    _retransport(rig, guard=20)              # 20 ms at a 2 ms period: cycles 1, 11, 21
    for _ in range(21):
        rig.cycle()
    rtr = [m for m in rig.drives.received if m.is_remote_frame]
    assert sorted({m.arbitration_id for m in rtr}) == [0x701, 0x702, 0x703, 0x704]
    assert len(rtr) == 3 * 4
    # a guard response (state + toggle bit) counts as the drive's heartbeat
    rig.drives.frame(0x702, bytes((0x85,)))
    rig.cycle()
    assert rig.tr.nmt_state[1] == 0x05


def test_zero_offset_applied_by_the_controller(rig):
    zero = -12345
    _retransport(rig, scaling=replace(SCALING, zero_units=zero))
    rig.drives.position.update({1: 20000, 2: 0, 3: -20000, 4: 12345})
    fb = rig.cycle()
    per_unit = 2 * math.pi / SCALING.units_per_rev
    assert fb.q == pytest.approx([(p + zero) * per_unit for p in (20000, 0, -20000, 12345)], abs=1e-12)
    assert fb.counts == [20000, 0, -20000, 12345]        # raw counts stay raw


def test_tpdo2_without_error_code(rig):
    _retransport(rig, error_code=False)
    rig.cycle()
    rig.drives.frame(0x281, struct.pack("<ib", 8000, 10))
    rig.cycle()
    assert rig.tr.velocity[0] == pytest.approx(8000 * 2 * math.pi / SCALING.units_per_rev)
    assert rig.tr.mode_display[0] == 10 and rig.tr.foreign_frames == 0
