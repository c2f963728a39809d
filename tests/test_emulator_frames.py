"""Drive emulator: exact bytes of boot-up, NMT, heartbeat, TPDO, RPDO effects and EMCY frames.

Every expected frame is written out literally with a comment saying how it was computed by hand
(CiA 301 / CiA 402 layouts, little-endian). The mechanism is a TEST DOUBLE (`ScriptedMechanism`)
whose joint angles are chosen so that encoder counts are exact integers; one test at the end runs
the real mechanism. Frames cross a python-can virtual bus (unique channel per test); a fake clock
and the emulator's barriers replace every wait.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path

import can
import pytest

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.drivers.emulator import Emulator, EmulatorConfig, FaultSpec, read_truth
from rtcontrol.drivers.emulator.drive import Drive, DrivePhysics

ROOT = Path(__file__).resolve().parent.parent
PARAMS = RobotParams.from_dict(tomllib.loads((ROOT / "configs/robot.toml").read_text()))
CPR = 80000                       # robot.toml: 2000 lines x 4 x gear 10 increments per joint rev
_channels = itertools.count()


def q_of_counts(c: float) -> float:
    return c * 2.0 * math.pi / CPR


class ScriptedMechanism:
    """TEST DOUBLE for drivers.emulator.mechanism.Mechanism: joint angles move at constant rates,
    the torques and time steps the emulator applies are recorded."""

    def __init__(self, q0: list[float], qd: list[float]) -> None:
        self._q = list(q0)
        self._qd = list(qd)
        self.steps: list[tuple[list[float], float]] = []
        self.X = [0.0, 0.0, 0.0]
        self.Xd = [0.0, 0.0, 0.0]

    @property
    def q(self) -> list[float]:
        return list(self._q)

    @property
    def qd(self) -> list[float]:
        return list(self._qd)

    def step(self, tau: list[float], dt: float) -> None:
        self.steps.append((list(tau), dt))
        self._q = [q + v * dt for q, v in zip(self._q, self._qd, strict=True)]

    def set_state(self, X: object, Xd: object) -> None:
        pass


class FakeClock:
    def __init__(self) -> None:
        self.t = 1_000_000_000

    def __call__(self) -> int:
        return self.t

    def advance_ms(self, ms: float) -> None:
        self.t += int(ms * 1_000_000)


class Harness:
    """Controller side of a virtual bus plus an emulator on the same channel."""

    def __init__(self, cfg: EmulatorConfig | None = None, faults: list[FaultSpec] | None = None,
                 mech: ScriptedMechanism | None = None, real_mechanism: bool = False,
                 rx_time: str = "clock", truth: Path | None = None) -> None:
        self.channel = f"emu-frames-{next(_channels)}"
        self.clock = FakeClock()
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.mech = mech if mech is not None else ScriptedMechanism([0.0] * 4, [0.0] * 4)
        factory = None if real_mechanism else (lambda params, X0, Xd0: self.mech)
        self.emu = Emulator(PARAMS, cfg or EmulatorConfig(power_on_offset=(0, 0, 0, 0)),
                            lambda: can.Bus(interface="virtual", channel=self.channel),
                            clock=self.clock, faults=faults, mechanism_factory=factory,
                            rx_time=rx_time, truth=truth)
        self.emu.start()
        self.k = 0

    def close(self) -> None:
        self.emu.stop()
        self.bus.shutdown()

    def send(self, cob: int, data: bytes) -> None:
        n = self.emu.frames_rx
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        assert self.emu.wait_received(n + 1, 10.0), "emulator did not take the frame"

    def sync(self, counter: int | None = None) -> list[tuple[int, bytes]]:
        """Send SYNC, wait until the emulator answered it, return the frames it sent meanwhile."""
        self.bus.send(can.Message(arbitration_id=0x080, is_extended_id=False,
                                  data=b"" if counter is None else bytes([counter])))
        self.k += 1
        assert self.emu.wait_answered(self.k, 10.0)
        return self.frames()

    def frames(self) -> list[tuple[int, bytes]]:
        out = []
        while (m := self.bus.recv(0)) is not None:
            out.append((m.arbitration_id, bytes(m.data)))
        return out

    def sdo_write(self, node: int, index: int, sub: int, value: int, size: int) -> bytes:
        """Expedited SDO download written by hand: ccs=1, e=1, s=1, n=4-size (CiA 301 7.2.4.3.3)."""
        cmd = 0x23 | ((4 - size) << 2)
        req = bytes([cmd, index & 0xFF, index >> 8, sub]) + (value & 0xFFFFFFFF).to_bytes(4, "little")
        self.send(0x600 + node, req)
        resp = [d for c, d in self.frames() if c == 0x580 + node]
        assert len(resp) == 1
        return resp[0]

    def sdo_read(self, node: int, index: int, sub: int = 0) -> int:
        self.send(0x600 + node, bytes([0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0]))
        resp = [d for c, d in self.frames() if c == 0x580 + node]
        assert len(resp) == 1 and resp[0][0] & 0xE0 == 0x40, resp
        n = 4 - ((resp[0][0] >> 2) & 3)
        return int.from_bytes(resp[0][4:4 + n], "little")

    def configure_design_pdos(self, node: int) -> None:
        """The layout of design.md section 3, by the CiA 301 mapping procedure."""
        w = self.sdo_write
        for comm, mapping, cob, entries, ttype in (
                (0x1800, 0x1A00, 0x180, [0x60410010, 0x60640020, 0x60770010], 1),
                (0x1801, 0x1A01, 0x280, [0x606C0020, 0x603F0010, 0x60610008], 10),
                (0x1400, 0x1600, 0x200, [0x60400010, 0x60710010], 1)):
            assert w(node, comm, 1, 0x80000000 | (cob + node), 4)[0] == 0x60
            assert w(node, mapping, 0, 0, 1)[0] == 0x60
            for s, e in enumerate(entries, 1):
                assert w(node, mapping, s, e, 4)[0] == 0x60
            assert w(node, mapping, 0, len(entries), 1)[0] == 0x60
            assert w(node, comm, 2, ttype, 1)[0] == 0x60
            assert w(node, comm, 1, cob + node, 4)[0] == 0x60


@pytest.fixture
def make():
    made: list[Harness] = []

    def factory(**kw: object) -> Harness:
        h = Harness(**kw)  # type: ignore[arg-type]
        made.append(h)
        return h
    yield factory
    for h in made:
        h.close()


def test_boot_up_messages_at_power_on(make) -> None:
    h = make()
    # boot-up: COB-ID 0x700 + node, one data byte 0x00 (CiA 301 7.2.8.3.2.1)
    assert sorted(h.frames()) == [(0x701, b"\x00"), (0x702, b"\x00"), (0x703, b"\x00"), (0x704, b"\x00")]


def test_nmt_reset_commands_send_boot_up_of_the_addressed_nodes_only(make) -> None:
    h = make()
    h.frames()
    h.send(0x000, bytes([0x82, 3]))          # reset communication, node 3
    assert h.frames() == [(0x703, b"\x00")]
    h.send(0x000, bytes([0x81, 0]))          # reset node, all nodes
    assert sorted(h.frames()) == [(0x701, b"\x00"), (0x702, b"\x00"), (0x703, b"\x00"), (0x704, b"\x00")]


def test_heartbeat_producer_carries_the_nmt_state(make) -> None:
    h = make()
    h.frames()
    # 0x1017 = 50 ms: expedited download of 2 bytes: 0x2B 17 10 00 32 00 00 00 -> response 0x60
    assert h.sdo_write(2, 0x1017, 0, 50, 2) == bytes([0x60, 0x17, 0x10, 0x00, 0, 0, 0, 0])
    h.clock.advance_ms(49.9)
    h.send(0x7E0, b"")                        # any frame makes the emulator look at the clock
    assert h.frames() == []
    h.clock.advance_ms(0.1)
    h.send(0x7E0, b"")
    assert h.frames() == [(0x702, b"\x7f")]   # pre-operational = 0x7F
    h.send(0x000, bytes([0x01, 2]))           # start node 2
    h.clock.advance_ms(50)
    h.send(0x7E0, b"")
    assert h.frames() == [(0x702, b"\x05")]   # operational = 0x05
    h.send(0x000, bytes([0x02, 2]))           # stop node 2
    h.clock.advance_ms(50)
    h.send(0x7E0, b"")
    assert h.frames() == [(0x702, b"\x04")]   # stopped = 0x04


def test_factory_tpdo1_and_sync_counter_rules(make) -> None:
    # drive 1 at q = 1234 counts: factory TPDO1 = statusword u16 + 0x6064 i32 (6 bytes)
    mech = ScriptedMechanism([q_of_counts(1234), 0.0, 0.0, 0.0], [0.0] * 4)
    h = make(mech=mech)
    h.frames()
    h.send(0x000, bytes([0x01, 1]))
    # 0x1019 = 0 (factory): a SYNC without data is accepted.
    # statusword SWITCH_ON_DISABLED = 0x0040 | voltage enabled 0x0010 | remote 0x0200 = 0x0250
    # 0x6064 = 1234 = 0x000004D2
    assert h.sync() == [(0x181, bytes([0x50, 0x02, 0xD2, 0x04, 0x00, 0x00]))]
    # a SYNC with a counter byte while 0x1019 = 0 is rejected: EMCY 0x8240 (bytes 40 82), error
    # register 0x11 (generic | communication), byte 3 = 0, info = received length 1 (u32 LE)
    assert h.sync(1) == [(0x081, bytes([0x40, 0x82, 0x11, 0x00, 0x01, 0x00, 0x00, 0x00]))]
    # the next good SYNC clears it: EMCY 0x0000, register 0, info = the cleared code 0x8240
    assert sorted(h.sync()) == [(0x081, bytes([0x00, 0x00, 0x00, 0x00, 0x40, 0x82, 0x00, 0x00])),
                                (0x181, bytes([0x50, 0x02, 0xD2, 0x04, 0x00, 0x00]))]
    # 0x1019 cannot change while 0x1006 != 0: abort 0x08000022 -> 80 19 10 00 22 00 00 08
    assert h.sdo_write(1, 0x1006, 0, 2000, 4)[0] == 0x60
    assert h.sdo_write(1, 0x1019, 0, 16, 1) == bytes([0x80, 0x19, 0x10, 0x00, 0x22, 0x00, 0x00, 0x08])
    assert h.sdo_write(1, 0x1006, 0, 0, 4)[0] == 0x60
    assert h.sdo_write(1, 0x1019, 0, 16, 1)[0] == 0x60
    # now a SYNC without counter is the wrong length (info 0), one with a counter is fine
    assert h.sync() == [(0x081, bytes([0x40, 0x82, 0x11, 0x00, 0x00, 0x00, 0x00, 0x00]))]
    assert sorted(h.sync(5)) == [(0x081, bytes([0x00, 0x00, 0x00, 0x00, 0x40, 0x82, 0x00, 0x00])),
                                 (0x181, bytes([0x50, 0x02, 0xD2, 0x04, 0x00, 0x00]))]


def enable_cst(h: Harness, node: int, torque: int = 0) -> list[list[tuple[int, bytes]]]:
    """Mode 10, NMT start, then 0x06 -> 0x07 -> 0x0F by RPDO1 (cw u16 + target torque i16)."""
    assert h.sdo_write(node, 0x6060, 0, 10, 1)[0] == 0x60
    h.send(0x000, bytes([0x01, node]))
    out = []
    for cw in (0x06, 0x07, 0x0F):
        h.send(0x200 + node, cw.to_bytes(2, "little") + torque.to_bytes(2, "little", signed=True))
        out.append(h.sync())
    return out


def test_design_pdos_exact_bytes_enable_sequence_and_torque(make) -> None:
    # drive 3 at 2234 raw counts (q = 1234 counts, power-on offset 1000), turning at 7 counts per
    # 2 ms = 3500 counts/s; home offset 0x607C = -1000 so that 0x6064 = q in counts
    rate = q_of_counts(3500.0)
    mech = ScriptedMechanism([0.0, 0.0, q_of_counts(1234), 0.0], [0.0, 0.0, rate, 0.0])
    h = make(mech=mech, cfg=EmulatorConfig(power_on_offset=(0, 0, 1000, 0)))
    h.frames()
    h.configure_design_pdos(3)
    assert h.sdo_write(3, 0x607C, 0, -1000, 4)[0] == 0x60
    assert h.sdo_write(3, 0x1006, 0, 2000, 4)[0] == 0x60
    frames = enable_cst(h, 3, torque=250)
    # SYNC 1 (after 0x06 was received): TPDO1 sampled before the latch: SWITCH_ON_DISABLED 0x0250,
    # position 1234 = D2 04 00 00, torque actual 0 -> 50 02 D2 04 00 00 00 00
    assert frames[0] == [(0x183, bytes([0x50, 0x02, 0xD2, 0x04, 0x00, 0x00, 0x00, 0x00]))]
    # SYNC 2: READY_TO_SWITCH_ON 0x0231, q advanced 7 counts -> 1241 = 0x04D9
    assert frames[1] == [(0x183, bytes([0x31, 0x02, 0xD9, 0x04, 0x00, 0x00, 0x00, 0x00]))]
    # SYNC 3: SWITCHED_ON 0x0233, 1248 = 0x04E0
    assert frames[2] == [(0x183, bytes([0x33, 0x02, 0xE0, 0x04, 0x00, 0x00, 0x00, 0x00]))]
    # SYNC 4: OPERATION_ENABLED 0x0237 | CST follows command 0x1000 = 0x1237; 1255 = 0x04E7;
    # torque actual 250 per mille = FA 00
    assert h.sync() == [(0x183, bytes([0x37, 0x12, 0xE7, 0x04, 0x00, 0x00, 0xFA, 0x00]))]
    # the torque applied during SYNC 3 -> 4: 250 / 1000 x 0.5 N m (0x6076 = 500 mN m) x gear 10
    tau, dt = mech.steps[-1]
    assert tau == pytest.approx([0.0, 0.0, 1.25, 0.0], abs=1e-12) and dt == pytest.approx(0.002)
    # negative target -300 = 0xFED4, latched at SYNC 5, reported at SYNC 6
    h.send(0x203, bytes([0x0F, 0x00, 0xD4, 0xFE]))
    h.sync()
    assert h.sync() == [(0x183, bytes([0x37, 0x12, 0xF5, 0x04, 0x00, 0x00, 0xD4, 0xFE]))]  # 1269
    assert mech.steps[-1][0][2] == pytest.approx(-1.5, abs=1e-12)
    # TPDO2 every 10th SYNC since NMT start: 0x606C = 3500 = AC 0D 00 00, 0x603F = 0, 0x6061 = 10
    out = []
    for _ in range(4):
        out.append(h.sync())
    tpdo2 = [f for frames_k in out for f in frames_k if f[0] == 0x283]
    assert tpdo2 == [(0x283, bytes([0xAC, 0x0D, 0x00, 0x00, 0x00, 0x00, 0x0A]))]
    assert (0x283, bytes([0xAC, 0x0D, 0x00, 0x00, 0x00, 0x00, 0x0A])) in out[3]   # the 10th SYNC


def test_torque_saturation_at_min_of_0x6072_and_0x6073(make) -> None:
    mech = ScriptedMechanism([0.0] * 4, [0.0] * 4)
    h = make(mech=mech)
    h.frames()
    h.configure_design_pdos(1)
    assert h.sdo_write(1, 0x6072, 0, 200, 2)[0] == 0x60
    enable_cst(h, 1, torque=900)
    # OE 0x1237 | internal limit active 0x0800 = 0x1A37; torque actual 200 = C8 00
    assert h.sync() == [(0x181, bytes([0x37, 0x1A, 0x00, 0x00, 0x00, 0x00, 0xC8, 0x00]))]
    assert mech.steps[-1][0][0] == pytest.approx(200e-3 * 0.5 * 10)
    assert h.sdo_write(1, 0x6073, 0, 150, 2)[0] == 0x60
    h.send(0x201, bytes([0x0F, 0x00, 0x78, 0xFC]))      # -904 = 0xFC78
    h.sync()
    # applied -150 = 0xFF6A
    assert h.sync() == [(0x181, bytes([0x37, 0x1A, 0x00, 0x00, 0x00, 0x00, 0x6A, 0xFF]))]
    h.send(0x201, bytes([0x0F, 0x00, 0x64, 0x00]))      # +100: inside the limits, bit 11 clear
    h.sync()
    assert h.sync() == [(0x181, bytes([0x37, 0x12, 0x00, 0x00, 0x00, 0x00, 0x64, 0x00]))]


def test_torque_is_zero_unless_operation_enabled(make) -> None:
    mech = ScriptedMechanism([0.0] * 4, [0.0] * 4)
    h = make(mech=mech)
    h.frames()
    h.configure_design_pdos(2)
    assert h.sdo_write(2, 0x6060, 0, 10, 1)[0] == 0x60
    h.send(0x000, bytes([0x01, 2]))
    for cw in (0x06, 0x07):                          # RTSO, SO: target torque ignored
        h.send(0x202, bytes([cw, 0x00, 0xE8, 0x03]))  # 1000 per mille
        h.sync()
    h.sync()
    assert all(tau == [0.0] * 4 for tau, _ in mech.steps)
    h.send(0x202, bytes([0x0F, 0x00, 0xE8, 0x03]))
    h.sync()
    h.sync()
    assert mech.steps[-1][0][1] == pytest.approx(5.0)
    h.send(0x202, bytes([0x07, 0x00, 0xE8, 0x03]))   # disable operation -> SWITCHED_ON
    h.sync()
    h.sync()
    assert mech.steps[-1][0][1] == 0.0


def test_emcy_on_drive_fault_and_reset_emcy(make) -> None:
    faults = [FaultSpec("drive_fault", cycle=2, node=4, params={"code": 0x2310, "info": 0x1234})]
    h = make(faults=faults)
    h.frames()
    h.configure_design_pdos(4)
    h.send(0x000, bytes([0x01, 4]))
    assert h.sync() == [(0x184, bytes([0x50, 0x02, 0, 0, 0, 0, 0, 0]))]
    # SYNC 2: EMCY 0x2310 = 10 23, register generic|current = 0x03, byte 3 = 0, info 0x1234 LE;
    # then TPDO1 with FAULT_REACTION_ACTIVE 0x000F | 0x0210 = 0x021F
    assert h.sync() == [(0x084, bytes([0x10, 0x23, 0x03, 0x00, 0x34, 0x12, 0x00, 0x00])),
                        (0x184, bytes([0x1F, 0x02, 0, 0, 0, 0, 0, 0]))]
    # FAULT 0x0008 | 0x0210 = 0x0218; TPDO2 not due
    assert h.sync() == [(0x184, bytes([0x18, 0x02, 0, 0, 0, 0, 0, 0]))]
    assert h.sdo_read(4, 0x603F) == 0x2310
    assert h.sdo_read(4, 0x1001) == 0x03
    assert h.sdo_read(4, 0x1003, 0) == 1
    assert h.sdo_read(4, 0x1003, 1) == 0x12342310     # code | info << 16
    h.send(0x204, bytes([0x80, 0x00, 0x00, 0x00]))   # fault reset (rising edge of bit 7)
    # reset EMCY: code 0000, register 0, byte 3 = 0, info = cleared code 0x2310 -> 10 23 00 00;
    # sent at the latch of SYNC 4 (after its TPDO1, still FAULT)
    assert h.sync() == [(0x184, bytes([0x18, 0x02, 0, 0, 0, 0, 0, 0])),
                        (0x084, bytes([0x00, 0x00, 0x00, 0x00, 0x10, 0x23, 0x00, 0x00]))]
    assert h.sync() == [(0x184, bytes([0x50, 0x02, 0, 0, 0, 0, 0, 0]))]   # SWITCH_ON_DISABLED


def test_heartbeat_consumer_timeout_emcy_and_quick_stop(make) -> None:
    mech = ScriptedMechanism([0.0] * 4, [0.0] * 4)
    h = make(mech=mech)
    h.frames()
    h.configure_design_pdos(1)
    # 0x1016:1 = controller 0x7F, 100 ms: 0x007F0064 (design.md 3); 0x6007 = 3 quick stop
    assert h.sdo_write(1, 0x1016, 1, 0x007F0064, 4)[0] == 0x60
    assert h.sdo_write(1, 0x6007, 0, 3, 2)[0] == 0x60
    enable_cst(h, 1, torque=100)
    h.sync()
    assert mech.steps[-1][0][0] == pytest.approx(0.5)
    # no heartbeat received yet: no supervision, however long
    h.clock.advance_ms(500)
    h.send(0x7E0, b"")
    assert h.frames() == []
    h.send(0x77F, b"\x05")                    # first controller heartbeat starts supervision
    h.clock.advance_ms(100)
    h.send(0x7E0, b"")
    assert h.frames() == []                   # exactly 100 ms is not late
    h.clock.advance_ms(0.001)
    h.send(0x7E0, b"")
    # EMCY 0x8130 = 30 81, register 0x11, info = the lost node 0x7F
    assert h.frames() == [(0x081, bytes([0x30, 0x81, 0x11, 0x00, 0x7F, 0x00, 0x00, 0x00]))]
    # quick stop (0x605A = 2): QUICK_STOP_ACTIVE 0x0007 | 0x0210 | warning 0x0080 = 0x0297,
    # torque removed at once; then SWITCH_ON_DISABLED with warning: 0x02D0
    assert h.sync() == [(0x181, bytes([0x97, 0x02, 0, 0, 0, 0, 0, 0]))]
    assert mech.steps[-1][0][0] == 0.0
    assert h.sync() == [(0x181, bytes([0xD0, 0x02, 0, 0, 0, 0, 0, 0]))]
    h.send(0x77F, b"\x05")                    # heartbeat back: reset EMCY (info = 0x8130)
    assert h.frames() == [(0x081, bytes([0x00, 0x00, 0x00, 0x00, 0x30, 0x81, 0x00, 0x00]))]
    assert h.sync() == [(0x181, bytes([0x50, 0x02, 0, 0, 0, 0, 0, 0]))]   # not re-enabled


def test_rpdo_event_timer_and_length_errors(make) -> None:
    h = make()
    h.frames()
    h.configure_design_pdos(2)
    assert h.sdo_write(2, 0x1400, 5, 20, 2)[0] == 0x60            # 0x1400:05 = 20 ms
    h.send(0x000, bytes([0x01, 2]))
    h.send(0x202, bytes([0x00, 0x00]))                              # 2 of 4 bytes
    # EMCY 0x8210 = 10 82, register 0x11, info = length 2
    assert h.frames() == [(0x082, bytes([0x10, 0x82, 0x11, 0x00, 0x02, 0x00, 0x00, 0x00]))]
    h.send(0x202, bytes([0x00, 0x00, 0x00, 0x00]))
    # a correct one clears it: EMCY 0x0000, register 0, info = 0x8210
    assert h.frames() == [(0x082, bytes([0x00, 0x00, 0x00, 0x00, 0x10, 0x82, 0x00, 0x00]))]
    h.clock.advance_ms(20)
    h.send(0x7E0, b"")
    assert h.frames() == []
    h.clock.advance_ms(0.5)
    h.send(0x7E0, b"")
    # EMCY 0x8250 = 50 82, register 0x11, info = RPDO number 1
    assert h.frames() == [(0x082, bytes([0x50, 0x82, 0x11, 0x00, 0x01, 0x00, 0x00, 0x00]))]
    h.send(0x202, bytes([0x00, 0x00, 0x00, 0x00]))
    assert h.frames() == [(0x082, bytes([0x00, 0x00, 0x00, 0x00, 0x50, 0x82, 0x00, 0x00]))]


def test_sync_window_drops_late_rpdos(make) -> None:
    mech = ScriptedMechanism([0.0] * 4, [0.0] * 4)
    h = make(mech=mech)
    h.frames()
    h.configure_design_pdos(1)
    assert h.sdo_write(1, 0x1007, 0, 1800, 4)[0] == 0x60
    enable_cst(h, 1, torque=100)
    h.sync()
    h.clock.advance_ms(1.799)
    h.send(0x201, bytes([0x0F, 0x00, 0xC8, 0x00]))       # 200 per mille, 1.799 ms after SYNC
    h.clock.advance_ms(0.201)
    h.sync()
    h.clock.advance_ms(1.801)
    h.send(0x201, bytes([0x0F, 0x00, 0x2C, 0x01]))       # 300 per mille, too late: dropped
    h.clock.advance_ms(0.199)
    h.sync()
    h.sync()
    # the periods [t4, t5], [t5, t6], [t6, t7] (each integrated right after its first SYNC), in
    # per mille (1 per mille = 0.5 mN m x 10 = 0.005 N m at the joint):
    # 100 latched at SYNC 3, 200 latched at SYNC 5, the late 300 never
    assert [round(s[0][0] / 0.005) for s in mech.steps[-4:-1]] == [100, 200, 200]
    assert h.emu.by_node[1].rpdo_window_drops == 1


def test_real_mechanism_counts_match_inverse_kinematics_and_truth_file(make, tmp_path: Path) -> None:
    offsets = (123, -4567, 2**31 - 10, -(2**31) + 5)
    truth = tmp_path / "truth.csv"
    h = make(real_mechanism=True, cfg=EmulatorConfig(power_on_offset=offsets, start_pose=(0.02, -0.01, 0.05)),
             truth=truth)
    h.frames()
    for node in (1, 2, 3, 4):
        h.send(0x000, bytes([0x01, node]))
    frames = h.sync()
    q = Kinematics(PARAMS).ik(0.02, -0.01, 0.05)
    for i, node in enumerate((1, 2, 3, 4)):
        raw = round(q[i] * CPR / (2 * math.pi)) + offsets[i]
        wrapped = (raw + 2**31) % 2**32 - 2**31                     # int32 wrap-around
        data = dict(frames)[0x180 + node]
        assert int.from_bytes(data[2:6], "little", signed=True) == wrapped
        assert h.sdo_read(node, 0x6063) == wrapped & 0xFFFFFFFF
    h.sync()
    h.emu.stop()
    t = read_truth(truth)
    assert list(t["cycle"]) == [1, 2]
    assert t["x"][0] == pytest.approx(0.02) and t["psi"][0] == pytest.approx(0.05)
    assert t["q1"][0] == pytest.approx(q[0], abs=1e-12)


def test_calibration_error_moves_the_mechanism_not_the_model(make) -> None:
    dev = {"drive_axes": [[0.0005, 0.0], [0.0, 0.0], [0.0, -0.0003], [0.0, 0.0]],
           "proximal_length": [0.0, 0.0002, 0.0, 0.0], "distal_length": 0.0001}
    cfg = EmulatorConfig.from_dict({"encoder": {"power_on_offset": [0, 0, 0, 0]}, "deviation": dev})
    h = make(real_mechanism=True, cfg=cfg)
    h.frames()
    h.send(0x000, bytes([0x01, 0]))
    frames = dict(h.sync())
    true = PARAMS.with_deviation(
        drive_axes=((0.3005, 0.3), (-0.3, 0.3), (-0.3, -0.3003), (0.3, -0.3)),
        l1=(0.3, 0.3002, 0.3, 0.3), l2=(0.3001,) * 4)
    q_true = Kinematics(true).ik(0.0, 0.0, 0.0)
    q_model = Kinematics(PARAMS).ik(0.0, 0.0, 0.0)
    for i in range(4):
        counts = int.from_bytes(frames[0x181 + i][2:6], "little", signed=True)
        assert counts == round(q_true[i] * CPR / (2 * math.pi))
    assert any(round(a * CPR / (2 * math.pi)) != round(b * CPR / (2 * math.pi))
               for a, b in zip(q_true, q_model, strict=True))


def test_switching_off_a_lost_heartbeat_supervision_clears_its_error(make) -> None:
    h = make()
    h.frames()
    assert h.sdo_write(1, 0x1016, 1, 0x007F0064, 4)[0] == 0x60
    h.send(0x77F, b"\x05")
    h.clock.advance_ms(150)
    h.send(0x7E0, b"")
    assert h.frames() == [(0x081, bytes([0x30, 0x81, 0x11, 0x00, 0x7F, 0x00, 0x00, 0x00]))]
    # 0x1016:1 = 0 (e.g. the master shutting down): reset EMCY 0000, register 0, info 0x8130
    # the SDO confirmation comes first, then the effect of the write
    h.send(0x601, bytes([0x23, 0x16, 0x10, 0x01, 0, 0, 0, 0]))
    assert h.frames() == [(0x581, bytes([0x60, 0x16, 0x10, 0x01, 0, 0, 0, 0])),
                          (0x081, bytes([0x00, 0x00, 0x00, 0x00, 0x30, 0x81, 0x00, 0x00]))]
    assert h.sdo_read(1, 0x1001) == 0


def test_real_time_clock_runs_the_heartbeat_by_itself() -> None:
    # default monotonic clock: the emulator thread sleeps until its own timers (no frame needed)
    channel = f"emu-frames-rt-{next(_channels)}"
    bus = can.Bus(interface="virtual", channel=channel)
    emu = Emulator(PARAMS, EmulatorConfig(power_on_offset=(0, 0, 0, 0)),
                   lambda: can.Bus(interface="virtual", channel=channel),
                   mechanism_factory=lambda p, X0, Xd0: ScriptedMechanism([0.0] * 4, [0.0] * 4))
    try:
        emu.start()
        assert emu.rx_time == "clock"
        # 0x1017 = 10 ms on node 4: 2B 17 10 00 0A 00 00 00
        bus.send(can.Message(arbitration_id=0x604, data=bytes([0x2B, 0x17, 0x10, 0, 10, 0, 0, 0]),
                             is_extended_id=False))
        beats = 0
        while beats < 3:
            m = bus.recv(10.0)
            assert m is not None, "no heartbeat within 10 s"
            if m.arbitration_id == 0x704 and bytes(m.data) != b"\x00":     # not the boot-up
                assert bytes(m.data) == b"\x7f"                              # pre-operational
                beats += 1
    finally:
        emu.stop()
        bus.shutdown()


def test_a_drives_live_values_are_its_getters():
    """The TPDO packer reads live objects without their getter methods: the same value for every
    live object, in a state with all of them non-trivial (errors active, torque limited)."""
    d = Drive(DrivePhysics(node_id=3, increments_per_motor_rev=4096, gear_ratio=12.5,
                           rated_torque_mNm=500, power_on_offset=1234), lambda cob, data: None)
    d.boot(0)
    d.sample(0.731, -2.4)
    d._target, d._cw_last, d._mode = -321, 0x0F, 10
    d._add_error(0x8130, 2)
    d.fault(0x2310, 0, 0)
    assert d._error_register() and d._error_code and d._pos and d._vel and d._raw
    # through the instance: compiled, a native class's class attribute is read through instances
    for index, name in d._LIVE_GETTERS.items():
        assert d._live(index) == getattr(d, name)(), hex(index)
