"""Drive emulator: the CiA 402 power state machine against the standard's transition table.

Each case boots a fresh emulator on its own virtual bus, drives node 1 into the start state with
controlwords by RPDO1 (factory mapping: 0x6040 only), sends the controlword under test, and reads
the resulting state from the statusword in TPDO1 (factory mapping: 0x6041, 0x6064), decoded with
the masks of CiA 402 (IEC 61800-7-201) table "state coding". The mechanism is a TEST DOUBLE.
"""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path

import can
import pytest

from rtcontrol.core.geometry import RobotParams
from rtcontrol.drivers.emulator import Emulator, EmulatorConfig, FaultSpec

ROOT = Path(__file__).resolve().parent.parent
PARAMS = RobotParams.from_dict(tomllib.loads((ROOT / "configs/robot.toml").read_text()))
_channels = itertools.count()

NRTSO, SOD, RTSO, SO, OE, QSA, FRA, FAULT = ("NOT_READY", "SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON",
                                             "SWITCHED_ON", "OPERATION_ENABLED", "QUICK_STOP_ACTIVE",
                                             "FAULT_REACTION_ACTIVE", "FAULT")


def decode(sw: int) -> str:
    """Statusword -> state, CiA 402 state coding (x = don't care):
    xxxx xxxx x0xx 0000 not ready, x1xx 0000 switch on disabled, x01x 0001 ready to switch on,
    x01x 0011 switched on, x01x 0111 operation enabled, x00x 0111 quick stop active,
    x0xx 1111 fault reaction active, x0xx 1000 fault."""
    for mask, value, state in ((0x4F, 0x00, NRTSO), (0x4F, 0x40, SOD), (0x6F, 0x21, RTSO),
                               (0x6F, 0x23, SO), (0x6F, 0x27, OE), (0x6F, 0x07, QSA),
                               (0x4F, 0x0F, FRA), (0x4F, 0x08, FAULT)):
        if sw & mask == value:
            return state
    raise AssertionError(f"statusword 0x{sw:04X} codes no state")


class ScriptedMechanism:
    """TEST DOUBLE for drivers.emulator.mechanism.Mechanism: the robot does not move."""

    q = [0.0] * 4
    qd = [0.0] * 4
    X = [0.0] * 3
    Xd = [0.0] * 3

    def __init__(self) -> None:
        self.taus: list[list[float]] = []

    def step(self, tau: list[float], dt: float) -> None:
        self.taus.append(list(tau))

    def set_state(self, X: object, Xd: object) -> None:
        pass


class Drive1:
    """Controller side for node 1 on a fresh emulator."""

    def __init__(self, faults: list[FaultSpec] | None = None, quick_stop_option: int | None = None,
                 mode: int = 0) -> None:
        self.channel = f"emu-402-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.mech = ScriptedMechanism()
        self.t = [0]                         # fake clock, ns
        self.emu = Emulator(PARAMS, EmulatorConfig(power_on_offset=(0, 0, 0, 0)),
                            lambda: can.Bus(interface="virtual", channel=self.channel),
                            clock=lambda: self.t[0], faults=faults,
                            mechanism_factory=lambda p, X0, Xd0: self.mech)
        self.emu.start()
        self.k = 0
        if quick_stop_option is not None:   # expedited download 0x605A i16: 2B 5A 60 00 vv 00 00 00
            self.send(0x601, bytes([0x2B, 0x5A, 0x60, 0x00, quick_stop_option, 0, 0, 0]))
        if mode:                            # 0x6060 i8: 2F 60 60 00 vv 00 00 00
            self.send(0x601, bytes([0x2F, 0x60, 0x60, 0x00, mode, 0, 0, 0]))
        self.send(0x000, bytes([0x01, 1]))
        self.statuswords: list[int] = []

    def close(self) -> None:
        self.emu.stop()
        self.bus.shutdown()

    def send(self, cob: int, data: bytes) -> None:
        n = self.emu.frames_rx
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        assert self.emu.wait_received(n + 1, 10.0)

    def sync(self) -> int:
        """SYNC; returns the statusword of node 1's TPDO1 (sampled before this SYNC's latch)."""
        self.bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        self.k += 1
        assert self.emu.wait_answered(self.k, 10.0)
        sws = []
        while (m := self.bus.recv(0)) is not None:
            if m.arbitration_id == 0x181:
                sws.append(int.from_bytes(m.data[0:2], "little"))
        assert len(sws) == 1
        self.statuswords.append(sws[0])
        return sws[0]

    def command(self, cw: int) -> str:
        """RPDO1 with the controlword, latched at the next SYNC; the state after it."""
        self.send(0x201, cw.to_bytes(2, "little"))
        self.sync()
        return decode(self.sync())

    def state(self) -> str:
        return decode(self.sync())


PATHS = {   # controlwords that lead from SWITCH_ON_DISABLED to the state
    SOD: [], RTSO: [0x06], SO: [0x06, 0x07], OE: [0x06, 0x07, 0x0F], QSA: [0x06, 0x07, 0x0F, 0x02],
}

SHUTDOWN, SWITCH_ON, ENABLE, DISABLE_VOLTAGE, QUICK_STOP, FAULT_RESET = 0x06, 0x07, 0x0F, 0x00, 0x02, 0x80

# CiA 402 transitions (numbers of the standard's state diagram); everything not listed leaves
# the state unchanged. QUICK_STOP_ACTIVE with 0x605A = 6 (stay in quick stop, transition 16 allowed).
EXPECTED = {
    SOD: {SHUTDOWN: RTSO},                                                   # 2
    RTSO: {SWITCH_ON: SO, ENABLE: OE, DISABLE_VOLTAGE: SOD, QUICK_STOP: SOD},  # 3, 3+4, 7, 7
    SO: {SHUTDOWN: RTSO, ENABLE: OE, DISABLE_VOLTAGE: SOD, QUICK_STOP: SOD},   # 6, 4, 10, 10
    OE: {SWITCH_ON: SO, SHUTDOWN: RTSO, DISABLE_VOLTAGE: SOD, QUICK_STOP: QSA},  # 5, 8, 9, 11
    QSA: {DISABLE_VOLTAGE: SOD, ENABLE: OE},                                 # 12, 16
    FAULT: {FAULT_RESET: SOD},                                               # 15
}
COMMANDS = [SHUTDOWN, SWITCH_ON, ENABLE, DISABLE_VOLTAGE, QUICK_STOP, FAULT_RESET]
# don't-care bits of the command coding: shutdown 0xxx x110, disable voltage 0xxx xx0x,
# quick stop 0xxx x01x, switch on 0xxx 0111 with bits 4-6 (operation mode specific) set
VARIANTS = {0x0E: SHUTDOWN, 0x0D: DISABLE_VOLTAGE, 0x0B: QUICK_STOP, 0x77: SWITCH_ON, 0x7F: ENABLE}


@pytest.fixture
def drive1():
    made: list[Drive1] = []

    def factory(**kw: object) -> Drive1:
        d = Drive1(**kw)  # type: ignore[arg-type]
        made.append(d)
        return d
    yield factory
    for d in made:
        d.close()


def reach(drive1, start: str) -> Drive1:
    if start == FAULT:
        d = drive1(faults=[FaultSpec("drive_fault", cycle=1, node=1, params={"code": 0x5530, "info": 0})])
        assert d.state() == FRA        # SYNC 1: the fault occurs, reaction reported
        assert d.state() == FAULT      # 14: fault reaction completed
        return d
    d = drive1(quick_stop_option=6 if start == QSA else None)
    assert d.state() == SOD
    for cw in PATHS[start]:
        d.send(0x201, cw.to_bytes(2, "little"))
        d.sync()
    assert d.state() == start
    return d


@pytest.mark.parametrize("start", list(EXPECTED))
@pytest.mark.parametrize("cw", COMMANDS + list(VARIANTS))
def test_transition_table(drive1, start: str, cw: int) -> None:
    d = reach(drive1, start)
    meaning = VARIANTS.get(cw, cw)
    expected = EXPECTED[start].get(meaning, start)
    assert d.command(cw) == expected


def test_statusword_values_of_every_state(drive1) -> None:
    # hand-computed: state bits | voltage enabled 0x0010 | remote 0x0200 (| CST follows 0x1000)
    d = drive1(mode=10)
    assert d.sync() == 0x0250                               # SWITCH_ON_DISABLED
    values = []
    for cw in (0x06, 0x07, 0x0F):
        d.send(0x201, cw.to_bytes(2, "little"))
        d.sync()
        values.append(d.sync())
    assert values == [0x0231, 0x0233, 0x1237]               # RTSO, SO, OE in CST
    d.send(0x201, (0x02).to_bytes(2, "little"))            # quick stop, 0x605A = 2 (factory)
    d.sync()
    assert [d.sync(), d.sync()] == [0x0217, 0x0250]          # QSA, then 12 by itself -> SOD
    f = drive1(faults=[FaultSpec("drive_fault", cycle=2, node=1, params={"code": 0x4310, "info": 0})])
    assert [f.sync(), f.sync(), f.sync()] == [0x0250, 0x021F, 0x0218]   # SOD, FRA, FAULT


def test_quick_stop_option_0_disables_at_once(drive1) -> None:
    d = drive1(quick_stop_option=0)
    for cw in PATHS[OE]:
        d.send(0x201, cw.to_bytes(2, "little"))
        d.sync()
    assert d.state() == OE
    assert d.command(QUICK_STOP) == SOD
    assert QSA not in [decode(s) for s in d.statuswords]


def test_fault_from_operation_enabled(drive1) -> None:
    fault = FaultSpec("drive_fault", cycle=6, node=1, params={"code": 0x2310, "info": 0})
    d = drive1(mode=10, faults=[fault])
    for cw in PATHS[OE]:
        d.send(0x201, cw.to_bytes(2, "little"))
        d.sync()                                            # SYNC 1..3
    assert d.state() == OE                                  # SYNC 4
    assert d.state() == OE                                  # SYNC 5
    assert d.state() == FRA                                 # SYNC 6: 13
    assert d.state() == FAULT                               # SYNC 7: 14
    d.send(0x201, (0x0F).to_bytes(2, "little"))        # enable is no way out of FAULT
    assert d.state() == FAULT


def test_fault_reset_needs_a_rising_edge(drive1) -> None:
    d = drive1(faults=[FaultSpec("drive_fault", cycle=3, node=1, params={"code": 0x5530, "info": 0})])
    d.send(0x201, (0x80).to_bytes(2, "little"))            # bit 7 high before the fault
    d.sync()                                                # SYNC 1, latch: no fault, no effect
    assert d.state() == SOD                                 # SYNC 2
    assert d.state() == FRA                                 # SYNC 3
    d.send(0x201, (0x80).to_bytes(2, "little"))            # still high: no edge
    assert d.command(0x80) == FAULT
    assert d.command(0x00) == FAULT
    assert d.command(0x80) == SOD                           # 0 -> 1: transition 15


def test_fault_reset_refused_while_the_cause_persists(drive1) -> None:
    d = drive1(faults=[FaultSpec("drive_fault", cycle=1, node=1, cycles=6,
                                 params={"code": 0x4310, "info": 0})])
    assert d.state() == FRA                                 # SYNC 1
    assert d.command(0x80) == FAULT                         # reset latched at SYNC 2: cause active
    assert d.command(0x00) == FAULT                         # SYNC 4, 5
    d.sync()                                                # SYNC 6 (last SYNC of the cause)
    assert d.command(0x80) == SOD                           # latched at SYNC 7: cause gone


def test_heartbeat_loss_with_option_1_faults_and_resets_after_recovery(drive1) -> None:
    d = drive1()
    # 0x6007 = 1 (fault): 2B 07 60 00 01 00 00 00; 0x1016:1 = 0x007F0064: 23 16 10 01 64 00 7F 00
    d.send(0x601, bytes([0x2B, 0x07, 0x60, 0x00, 0x01, 0, 0, 0]))
    d.send(0x601, bytes([0x23, 0x16, 0x10, 0x01, 0x64, 0x00, 0x7F, 0x00]))
    for cw in PATHS[OE]:
        d.send(0x201, cw.to_bytes(2, "little"))
        d.sync()
    d.send(0x77F, b"\x05")
    d.t[0] += 101_000_000
    d.send(0x7E0, b"")
    assert d.state() == FRA
    assert d.state() == FAULT
    assert d.command(0x80) == FAULT                         # heartbeat still missing: refused
    d.send(0x77F, b"\x05")
    assert d.command(0x00) == FAULT
    assert d.command(0x80) == SOD
