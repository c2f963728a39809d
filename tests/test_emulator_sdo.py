"""Drive emulator: SDO behaviour at the object level, with the `canopen` package's RemoteNode /
SdoClient as the client: what the controller writes is what the drive then does.

The mechanism is a TEST DOUBLE with fixed joint angles chosen as whole encoder counts.
"""

from __future__ import annotations

import itertools
import math
import struct
import tomllib
from pathlib import Path

import can
import canopen
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from rtcontrol.core.geometry import RobotParams
from rtcontrol.drivers.emulator import EDS_PATH, Emulator, EmulatorConfig, FaultSpec

ROOT = Path(__file__).resolve().parent.parent
PARAMS = RobotParams.from_dict(tomllib.loads((ROOT / "configs/robot.toml").read_text()))
CPR = 80000
_channels = itertools.count()

RAW = [1000, -2000, 30000, 4]          # joint angles of the double in counts (power-on offset 0)


class ScriptedMechanism:
    """TEST DOUBLE for drivers.emulator.mechanism.Mechanism: fixed joint angles, records steps."""

    def __init__(self) -> None:
        self.q = [c * 2 * math.pi / CPR for c in RAW]
        self.qd = [0.0] * 4
        self.X = [0.0] * 3
        self.Xd = [0.0] * 3
        self.steps: list[tuple[list[float], float]] = []

    def step(self, tau: list[float], dt: float) -> None:
        self.steps.append((list(tau), dt))

    def set_state(self, X: object, Xd: object) -> None:
        pass


class Setup:
    def __init__(self, cfg: EmulatorConfig | None = None, faults: list[FaultSpec] | None = None) -> None:
        self.channel = f"emu-sdo-{next(_channels)}"
        self.mech = ScriptedMechanism()
        self.emu = Emulator(PARAMS, cfg or EmulatorConfig(power_on_offset=(0, 0, 0, 0)),
                            lambda: can.Bus(interface="virtual", channel=self.channel),
                            clock=lambda: 0, faults=faults, mechanism_factory=lambda p, X0, Xd0: self.mech)
        self.emu.start()
        self.net = canopen.Network()
        self.net.NOTIFIER_CYCLE = 0.05            # quick disconnect at teardown
        self.net.connect(interface="virtual", channel=self.channel)
        self.nodes = {}
        for n in (1, 2, 3, 4):
            node = canopen.RemoteNode(n, str(EDS_PATH))
            node.sdo.RESPONSE_TIMEOUT = 5.0
            self.net.add_node(node)
            self.nodes[n] = node
        self.bus = can.Bus(interface="virtual", channel=self.channel)   # observer
        self.k = 0

    def close(self) -> None:
        self.net.disconnect()
        self.emu.stop()
        self.bus.shutdown()

    def sdo(self, n: int) -> canopen.sdo.SdoClient:
        return self.nodes[n].sdo

    def send(self, cob: int, data: bytes) -> None:
        m = self.emu.frames_rx
        self.net.send_message(cob, data)
        assert self.emu.wait_received(m + 1, 10.0)

    def sync(self, data: bytes = b"") -> dict[int, bytes]:
        self.bus.recv(0)
        while self.bus.recv(0) is not None:
            pass
        self.net.send_message(0x80, data)
        self.k += 1
        assert self.emu.wait_answered(self.k, 10.0)
        out = {}
        while (m := self.bus.recv(0)) is not None:
            if 0x180 < m.arbitration_id < 0x500:
                out[m.arbitration_id] = bytes(m.data)
        return out


@pytest.fixture
def setup():
    made: list[Setup] = []

    def factory(**kw: object) -> Setup:
        s = Setup(**kw)  # type: ignore[arg-type]
        made.append(s)
        return s
    yield factory
    for s in made:
        s.close()


def abort_code(fn) -> int:  # type: ignore[no-untyped-def]
    with pytest.raises(SdoAbortedError) as info:
        fn()
    return info.value.code


def test_identity_and_drive_data(setup) -> None:
    s = setup(cfg=EmulatorConfig(power_on_offset=(0, 0, 0, 0), vendor_id=0x1234, product_code=0x42,
                                 revision=0x00020003, serial_base=100, rated_current_mA=2500))
    sdo = s.sdo(2)
    assert sdo[0x1000].raw == 0x00020192                      # CiA 402, servo drive
    assert [sdo[0x1018][i].raw for i in (1, 2, 3, 4)] == [0x1234, 0x42, 0x00020003, 101]
    assert sdo[0x1008].raw == "rtdrive"                       # segmented upload
    assert sdo[0x6076].raw == 500                             # robot.toml 0.5 N m at the motor
    assert sdo[0x6075].raw == 2500
    assert (sdo[0x608F][1].raw, sdo[0x608F][2].raw) == (8000, 1)   # 2000 lines x 4 per motor rev
    assert (sdo[0x6091][1].raw, sdo[0x6091][2].raw) == (10, 1)     # gear 10
    assert (sdo[0x6092][1].raw, sdo[0x6092][2].raw) == (80000, 1)  # user units per joint rev
    assert sdo[0x6502].raw == 0x00000200                      # bit 9: cyclic synchronous torque
    assert sdo[0x6064].raw == RAW[1]
    assert abort_code(lambda: setattr(sdo[0x6041], "raw", 6)) == 0x06010002   # read only
    assert abort_code(lambda: setattr(sdo[0x6076], "raw", 400)) == 0x06010002


def test_design_start_up_sequence_reads_back_and_takes_effect(setup) -> None:
    s = setup()
    sdo = s.sdo(1)
    writes = [
        (sdo[0x1006], 0), (sdo[0x1019], 16), (sdo[0x1006], 2000), (sdo[0x1007], 1800),
        (sdo[0x60C2][1], 2), (sdo[0x60C2][2], -3),
    ]
    for var, value in writes:
        var.raw = value
        assert var.raw == value
    for comm, mapping, cob, entries, ttype in (
            (0x1800, 0x1A00, 0x181, [0x60410010, 0x60640020, 0x60770010], 1),
            (0x1801, 0x1A01, 0x281, [0x606C0020, 0x603F0010, 0x60610008], 10),
            (0x1400, 0x1600, 0x201, [0x60400010, 0x60710010], 1)):
        sdo[comm][1].raw = 0x80000000 | cob
        sdo[mapping][0].raw = 0
        for i, e in enumerate(entries, 1):
            sdo[mapping][i].raw = e
        sdo[mapping][0].raw = len(entries)
        sdo[comm][2].raw = ttype
        sdo[comm][1].raw = cob
        assert [sdo[mapping][i].raw for i in range(1, len(entries) + 1)] == entries
        assert (sdo[comm][1].raw, sdo[comm][2].raw) == (cob, ttype)
    for var, value in [(sdo[0x1400][5], 20), (sdo[0x1017], 50), (sdo[0x1016][1], 0x007F0064),
                       (sdo[0x6007], 3), (sdo[0x605A], 2), (sdo[0x6072], 1000), (sdo[0x6073], 1000),
                       (sdo[0x6060], 10)]:
        var.raw = value
        assert var.raw == value
    assert sdo[0x6061].raw == 10
    s.send(0x000, bytes([0x01, 1]))
    # SYNC carries a counter now (0x1019 = 16); TPDO1 is statusword, position, torque (8 bytes)
    frames = s.sync(bytes([1]))
    assert struct.unpack("<HiH", frames[0x181]) == (0x0250, RAW[0], 0)
    frames = s.sync(b"")                        # no counter: rejected, no TPDO
    assert 0x181 not in frames
    for k in range(2, 11):
        frames = s.sync(bytes([k]))
    # the 10th accepted SYNC carries TPDO2: velocity i32, error code u16, mode display i8
    assert struct.unpack("<iHb", frames[0x281]) == (0, 0, 10)


def test_sync_counter_overflow_rules(setup) -> None:
    sdo = setup().sdo(3)
    sdo[0x1006].raw = 2000
    assert abort_code(lambda: setattr(sdo[0x1019], "raw", 16)) == 0x08000022
    sdo[0x1006].raw = 0
    for bad in (1, 241, 255):
        assert abort_code(lambda v=bad: setattr(sdo[0x1019], "raw", v)) == 0x06090030
    for good in (0, 2, 240):
        sdo[0x1019].raw = good
        assert sdo[0x1019].raw == good


def test_pdo_mapping_procedure_is_enforced(setup) -> None:
    s = setup()
    sdo = s.sdo(1)
    # mapping of a valid PDO cannot change
    assert abort_code(lambda: setattr(sdo[0x1A00][1], "raw", 0x60640020)) == 0x06010000
    assert abort_code(lambda: setattr(sdo[0x1A00][0], "raw", 1)) == 0x06010000
    # nor the COB-ID of a valid PDO
    assert abort_code(lambda: setattr(sdo[0x1800][1], "raw", 0x191)) == 0x06090030
    sdo[0x1800][1].raw = 0x80000181
    # entries only while sub 0 = 0
    assert abort_code(lambda: setattr(sdo[0x1A00][1], "raw", 0x60640020)) == 0x06010000
    sdo[0x1A00][0].raw = 0
    assert abort_code(lambda: setattr(sdo[0x1A00][1], "raw", 0x60730010)) == 0x06040041  # not mappable
    assert abort_code(lambda: setattr(sdo[0x1A00][1], "raw", 0x60410020)) == 0x06040043  # wrong length
    assert abort_code(lambda: setattr(sdo[0x1A00][1], "raw", 0x12340010)) == 0x06040041  # no object
    for i, e in enumerate([0x60640020, 0x60630020, 0x606C0020], 1):
        sdo[0x1A00][i].raw = e
    assert abort_code(lambda: setattr(sdo[0x1A00][0], "raw", 3)) == 0x06040042           # 96 bits
    assert abort_code(lambda: setattr(sdo[0x1800][2], "raw", 0)) == 0x06090030           # acyclic
    assert abort_code(lambda: setattr(sdo[0x1800][2], "raw", 254)) == 0x06090030         # event
    # RPDO: a read-only object cannot be received
    sdo[0x1400][1].raw = 0x80000201
    sdo[0x1600][0].raw = 0
    assert abort_code(lambda: setattr(sdo[0x1600][1], "raw", 0x60410010)) == 0x06040041


def test_new_tpdo_layout_is_what_the_drive_sends(setup) -> None:
    s = setup()
    sdo = s.sdo(2)
    sdo[0x607C].raw = 7
    sdo[0x1800][1].raw = 0x80000182
    sdo[0x1A00][0].raw = 0
    sdo[0x1A00][1].raw = 0x60640020          # position first, then statusword, then mode display
    sdo[0x1A00][2].raw = 0x60410010
    sdo[0x1A00][3].raw = 0x60610008
    sdo[0x1A00][0].raw = 3
    sdo[0x1800][2].raw = 3                    # every 3rd SYNC
    sdo[0x1800][1].raw = 0x1C2                # another COB-ID while invalid is allowed
    s.send(0x000, bytes([0x01, 2]))
    got = [s.sync().get(0x1C2) for _ in range(6)]
    frame = struct.pack("<iHb", RAW[1] + 7, 0x0250, 0)
    assert got == [None, None, frame, None, None, frame]


def test_new_rpdo_layout_is_what_the_drive_reads(setup) -> None:
    s = setup()
    sdo = s.sdo(4)
    sdo[0x1400][1].raw = 0x80000204
    sdo[0x1600][0].raw = 0
    sdo[0x1600][1].raw = 0x60710010          # target torque first, then controlword
    sdo[0x1600][2].raw = 0x60400010
    sdo[0x1600][0].raw = 2
    sdo[0x1400][1].raw = 0x204
    sdo[0x6060].raw = 10
    s.send(0x000, bytes([0x01, 4]))
    for cw in (0x06, 0x07, 0x0F):
        s.send(0x204, struct.pack("<hH", -400, cw))
        s.sync()
    s.sync()
    assert s.mech.steps[-1][0][3] == pytest.approx(-400e-3 * 0.5 * 10)
    assert sdo[0x6041].raw & 0x6F == 0x27
    assert sdo[0x6071].raw == -400 and sdo[0x6077].raw == -400


def test_factor_group_and_home_offset_behind_0x6064(setup) -> None:
    s = setup()
    sdo = s.sdo(3)                                    # raw position 30000
    sdo[0x607C].raw = -500
    s.sync()
    assert sdo[0x6064].raw == 30000 - 500
    assert sdo[0x6063].raw == 30000
    sdo[0x6092][1].raw = 40000                        # feed: half the user units per joint rev
    s.sync()
    assert sdo[0x6064].raw == 15000 - 500
    sdo[0x6091][1].raw = 5                            # gear 5:1 in the factor group -> factor 1
    s.sync()
    assert sdo[0x6064].raw == 30000 - 500
    sdo[0x608F][1].raw = 4000                         # resolution halved -> factor 2
    s.sync()
    assert sdo[0x6064].raw == 60000 - 500
    assert abort_code(lambda: setattr(sdo[0x6091][2], "raw", 0)) == 0x06090032


def test_cycle_period_sets_the_physics_step(setup) -> None:
    s = setup()
    s.sync()
    s.sync()
    s.sdo(1)[0x1006].raw = 4000
    s.sync()
    # each period is integrated right after its first SYNC, with the 0x1006 in force then
    assert [dt for _, dt in s.mech.steps] == [pytest.approx(0.002), pytest.approx(0.002),
                                               pytest.approx(0.004)]


def test_mode_of_operation(setup) -> None:
    sdo = setup().sdo(1)
    assert sdo[0x6061].raw == 0
    assert abort_code(lambda: setattr(sdo[0x6060], "raw", 8)) == 0x06090030   # CSP: not supported
    sdo[0x6060].raw = 10
    assert sdo[0x6061].raw == 10


def test_fault_history(setup) -> None:
    s = setup(faults=[FaultSpec("drive_fault", cycle=1, node=1, params={"code": 0x4310, "info": 0x0007})])
    sdo = s.sdo(1)
    s.send(0x000, bytes([0x01, 1]))
    s.sync()
    assert sdo[0x1003][0].raw == 1
    assert sdo[0x1003][1].raw == 0x00074310
    assert abort_code(lambda: sdo.upload(0x1003, 2)) == 0x08000024
    assert abort_code(lambda: setattr(sdo[0x1003][0], "raw", 1)) == 0x06090030
    sdo[0x1003][0].raw = 0
    assert sdo[0x1003][0].raw == 0
    assert sdo[0x603F].raw == 0x4310


def test_heartbeat_consumer_entries(setup) -> None:
    sdo = setup().sdo(1)
    sdo[0x1016][1].raw = 0x007F0064
    assert abort_code(lambda: setattr(sdo[0x1016][2], "raw", 0x007F0032)) == 0x06040043   # same node
    sdo[0x1016][2].raw = 0x00050032
    assert abort_code(lambda: setattr(sdo[0x1016][3], "raw", 0x01050032)) == 0x06090030   # reserved bits


def test_nmt_resets_restore_defaults(setup) -> None:
    s = setup()
    sdo = s.sdo(2)
    sdo[0x1017].raw = 100
    sdo[0x607C].raw = 1234
    s.send(0x000, bytes([0x82, 2]))                    # reset communication: 0x1000-0x1FFF only
    assert sdo[0x1017].raw == 0
    assert sdo[0x607C].raw == 1234
    s.send(0x000, bytes([0x81, 2]))                    # reset node: everything
    assert sdo[0x607C].raw == 0


def test_no_sdo_in_nmt_stopped(setup) -> None:
    s = setup()
    sdo = s.sdo(1)
    sdo.RESPONSE_TIMEOUT = 0.2
    s.send(0x000, bytes([0x02, 1]))
    with pytest.raises(SdoCommunicationError):
        sdo[0x1000].raw  # noqa: B018
    s.send(0x000, bytes([0x80, 1]))                    # pre-operational: served again
    sdo.RESPONSE_TIMEOUT = 5.0
    assert sdo[0x1000].raw == 0x00020192
