"""Start-up of the four drives through canopen, against drives on an in-process virtual bus.

The drives here are a MINIMAL RESPONDER built on canopen's LocalNode (not the project's emulator):
an object dictionary typed from CiA 301 / CiA 402 (so a wrongly sized write is refused by the SDO
server), the ordering rules the design relies on (0x1019 only while 0x1006 = 0, PDO mapping only
while the PDO is disabled and sub0 = 0), 0x6061 following 0x6060, and canopen's NMT slave with
heartbeats. Expected values are written literally from design.md section 3.
"""

from __future__ import annotations

import itertools
import struct
import tomllib
from pathlib import Path

import can
import canopen
import pytest
from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt
from canopen.sdo.exceptions import SdoAbortedError

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.validate import ConfigError
from rtcontrol.drivers.config import BusConfig
from rtcontrol.drivers.master import DriveMaster, StartupError

ROOT = Path(__file__).resolve().parent.parent
U8, U16, U32 = dt.UNSIGNED8, dt.UNSIGNED16, dt.UNSIGNED32
I8, I16, I32 = dt.INTEGER8, dt.INTEGER16, dt.INTEGER32
_channel = itertools.count()


def bus_dict() -> dict:
    with open(ROOT / "configs" / "bus.toml", "rb") as f:
        return tomllib.load(f)


def robot_params(**drive) -> RobotParams:
    with open(ROOT / "configs" / "robot.toml", "rb") as f:
        data = tomllib.load(f)
    data["drive"].update(drive)
    return RobotParams.from_dict(data)


def bus_config(channel: str, **timing) -> BusConfig:
    d = bus_dict()
    d["bus"]["channel"] = channel
    d["timing"].update({"boot_timeout_s": 2.0, "sdo_timeout_s": 0.3, "sdo_retries": 2})
    d["timing"].update(timing)
    return BusConfig.from_dict(d)


# --- the minimal LocalNode responder -------------------------------------------------------------------
def drive_objects(nid: int, rated_mnm: int) -> dict[tuple[int, int], tuple[int, int]]:
    objs: dict[tuple[int, int], tuple[int, int]] = {
        (0x1000, 0): (U32, 0x00020192),
        (0x1006, 0): (U32, 0), (0x1007, 0): (U32, 0), (0x1017, 0): (U16, 0), (0x1019, 0): (U8, 0),
        (0x1016, 0): (U8, 1), (0x1016, 1): (U32, 0),
        (0x1018, 0): (U8, 4), (0x1018, 1): (U32, 0x000000AB), (0x1018, 2): (U32, 0x00000402),
        (0x1018, 3): (U32, 0x00010000), (0x1018, 4): (U32, 1000 + nid),
        (0x6007, 0): (I16, 1), (0x605A, 0): (I16, 0), (0x6060, 0): (I8, 0), (0x6061, 0): (I8, 0),
        (0x6072, 0): (U16, 3000), (0x6073, 0): (U16, 3000), (0x6076, 0): (U32, rated_mnm),
        (0x607C, 0): (I32, 0),
        (0x608F, 0): (U8, 2), (0x608F, 1): (U32, 8000), (0x608F, 2): (U32, 1),
        (0x6091, 0): (U8, 2), (0x6091, 1): (U32, 10), (0x6091, 2): (U32, 1),
        (0x6092, 0): (U8, 2), (0x6092, 1): (U32, 80000), (0x6092, 2): (U32, 1),
        (0x60C2, 0): (U8, 2), (0x60C2, 1): (U8, 1), (0x60C2, 2): (I8, -3),
        (0x6502, 0): (U32, 0x00000200),
    }
    for k, base in enumerate((0x200, 0x300, 0x400, 0x500)):
        objs[(0x1400 + k, 0)] = (U8, 5)
        objs[(0x1400 + k, 1)] = (U32, base + nid)
        objs[(0x1400 + k, 2)] = (U8, 255)
    objs[(0x1400, 5)] = (U16, 0)
    for k, base in enumerate((0x180, 0x280, 0x380, 0x480)):
        objs[(0x1800 + k, 0)] = (U8, 5)
        objs[(0x1800 + k, 1)] = (U32, base + nid)
        objs[(0x1800 + k, 2)] = (U8, 255)
    for mapping in (0x1600, 0x1601, 0x1602, 0x1603, 0x1A00, 0x1A01, 0x1A02, 0x1A03):
        objs[(mapping, 0)] = (U8, 0)
        for s in range(1, 9):
            objs[(mapping, s)] = (U32, 0)
    return objs


def build_od(objs: dict[tuple[int, int], tuple[int, int]]) -> ObjectDictionary:
    od = ObjectDictionary()
    for index in sorted({i for i, _ in objs}):
        subs = sorted(s for i, s in objs if i == index)
        if subs == [0]:
            v = ODVariable(f"obj{index:04X}", index, 0)
            v.data_type, v.default = objs[(index, 0)]
            v.access_type = "rw"
            od.add_object(v)
            continue
        rec = ODRecord(f"rec{index:04X}", index)
        for s in subs:
            v = ODVariable(f"obj{index:04X}sub{s}", index, s)
            v.data_type, v.default = objs[(index, s)]
            v.access_type = "rw"
            rec.add_member(v)
        od.add_object(rec)
    return od


class LocalDrives:
    """Four (or fewer) LocalNode drives on their own python-can bus object."""

    ABORT_STATE = 0x08000022     # data cannot be transferred because of the present device state

    def __init__(self, channel: str, ids=(1, 2, 3, 4), rated_mnm: int = 500) -> None:
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel)
        self.nodes: dict[int, canopen.LocalNode] = {}
        self.writes: list[tuple[int, int, int, bytes]] = []
        self.silent: set[tuple[int, int]] = set()      # (node, index): SDO responses dropped
        self.refuse: dict[tuple[int, int], int] = {}    # (node, index) -> abort code on write
        for nid in ids:
            node = canopen.LocalNode(nid, build_od(drive_objects(nid, rated_mnm)))
            self.network.add_node(node)
            node.add_write_callback(self._rules(node))
            node.add_read_callback(self._mode_display(node))
            self._maybe_silence(node)
            self.nodes[nid] = node

    def boot(self) -> None:
        for node in self.nodes.values():
            node.nmt.state = "INITIALISING"      # sends the boot-up message
            node.nmt.state = "PRE-OPERATIONAL"

    def value(self, nid: int, index: int, sub: int, fmt: str) -> int:
        return struct.unpack(fmt, self.nodes[nid].get_data(index, sub))[0]

    def entries(self, nid: int, index: int, n: int) -> list[int]:
        """A PDO mapping: sub0 (u8) and n entries (u32)."""
        return [self.value(nid, index, s, "<I" if s else "<B") for s in range(n + 1)]

    def _rules(self, node):
        def on_write(index, subindex, od, data):
            self.writes.append((node.id, index, subindex, bytes(data)))
            if (node.id, index) in self.refuse:
                raise SdoAbortedError(self.refuse[(node.id, index)])
            if index == 0x1019 and struct.unpack("<I", node.get_data(0x1006, 0))[0] != 0:
                raise SdoAbortedError(self.ABORT_STATE)
            if index in (0x1600, 0x1A00, 0x1A01):
                comm = {0x1600: 0x1400, 0x1A00: 0x1800, 0x1A01: 0x1801}[index]
                cob = struct.unpack("<I", node.get_data(comm, 1))[0]
                if not cob & 0x80000000:
                    raise SdoAbortedError(self.ABORT_STATE)      # mapping of a valid PDO
                if subindex > 0 and node.get_data(index, 0) != b"\x00":
                    raise SdoAbortedError(self.ABORT_STATE)      # entries only while sub0 = 0
        return on_write

    def _mode_display(self, node):
        def on_read(index, subindex, od):
            if index == 0x6061:
                return struct.unpack("<b", node.get_data(0x6060, 0))[0]
            return None
        return on_read

    def _maybe_silence(self, node):
        send = node.sdo.send_response

        def send_response(response):
            index = int.from_bytes(bytes(response[1:3]), "little")
            if (node.id, index) in self.silent:
                return
            send(response)
        node.sdo.send_response = send_response

    def close(self) -> None:
        for node in self.nodes.values():
            node.nmt.stop_heartbeat()
        self.network.disconnect()


@pytest.fixture
def channel():
    return f"startup-{next(_channel)}"


def run_startup(channel, drives, cfg=None, robot=None):
    cfg = cfg or bus_config(channel)
    bus = can.Bus(interface="virtual", channel=channel)
    master = DriveMaster(bus, cfg, robot or robot_params())
    try:
        return master, master.startup()
    except BaseException:
        master._stop_notifier()
        bus.shutdown()
        raise


def test_startup_configures_and_reads_back(channel):
    drives = LocalDrives(channel)
    drives.boot()
    master, report = run_startup(channel, drives)
    try:
        for nid in (1, 2, 3, 4):
            v = drives.value
            assert v(nid, 0x1006, 0, "<I") == 2000
            assert v(nid, 0x1019, 0, "<B") == 16
            assert v(nid, 0x1007, 0, "<I") == 1800
            assert (v(nid, 0x60C2, 1, "<B"), v(nid, 0x60C2, 2, "<b")) == (2, -3)
            assert v(nid, 0x1400, 1, "<I") == 0x200 + nid
            assert v(nid, 0x1400, 2, "<B") == 1
            assert v(nid, 0x1400, 5, "<H") == bus_dict()["timing"]["rpdo_timeout_ms"]
            assert drives.entries(nid, 0x1600, 2) == [2, 0x60400010, 0x60710010]
            assert v(nid, 0x1800, 1, "<I") == 0x180 + nid and v(nid, 0x1800, 2, "<B") == 1
            assert drives.entries(nid, 0x1A00, 3) == [3, 0x60410010, 0x60640020, 0x60770010]
            assert v(nid, 0x1801, 1, "<I") == 0x280 + nid and v(nid, 0x1801, 2, "<B") == 10
            assert drives.entries(nid, 0x1A01, 3) == [3, 0x606C0020, 0x603F0010, 0x60610008]
            # unused PDOs the EDS (rtdrive.eds) lists are off; the others are not touched
            assert v(nid, 0x1401, 1, "<I") == 0x80000000 | (0x300 + nid)
            for comm, base in ((0x1402, 0x400), (0x1403, 0x500), (0x1802, 0x380), (0x1803, 0x480)):
                assert v(nid, comm, 1, "<I") == base + nid
            assert v(nid, 0x1017, 0, "<H") == 50
            assert v(nid, 0x1016, 1, "<I") == 0x007F0064                    # node 0x7F, 100 ms
            assert v(nid, 0x6007, 0, "<h") == 3 and v(nid, 0x605A, 0, "<h") == 2
            assert v(nid, 0x6072, 0, "<H") == 1000 and v(nid, 0x6073, 0, "<H") == 1000
            assert v(nid, 0x6060, 0, "<b") == 10
            # home offset = -(raw absolute count at q = 0) from robot.toml's calibration
            assert v(nid, 0x607C, 0, "<i") == -robot_params().drive.zero_counts[nid - 1]
            assert drives.nodes[nid].nmt.state == "OPERATIONAL"
            rb = report.readback[nid]
            assert rb["0x6076:00"] == 500 and rb["0x6061:00"] == 10 and rb["0x1000:00"] == 0x00020192
            assert report.identity[nid]["serial"] == 1000 + nid
            assert report.identity[nid]["vendor_id"] == 0xAB
            assert report.scaling[nid]["units_per_rev"] == 80000.0
        # order of design.md section 3 on one node: 0x1006 = 0 before 0x1019, mapping before
        # 0x1017, 0x1016 after 0x1017, limits before the mode, 0x6060 last
        order = [(i, s) for n, i, s, _ in drives.writes if n == 2]
        first = {k: order.index(k) for k in reversed(order)}
        assert first[(0x1006, 0)] < first[(0x1019, 0)] < first[(0x1007, 0)] < first[(0x60C2, 1)]
        assert first[(0x60C2, 1)] < first[(0x1400, 1)] < first[(0x1017, 0)] < first[(0x1016, 1)]
        assert first[(0x1016, 1)] < first[(0x6007, 0)] < first[(0x6072, 0)] < first[(0x6060, 0)]
        assert order[-1] == (0x6060, 0)
        assert "sdo_readback" in report.as_dict()
    finally:
        master.shutdown()
        master.bus.shutdown()
        drives.close()


def test_home_offset_from_calibration(channel):
    drives = LocalDrives(channel)
    drives.boot()
    with open(ROOT / "configs" / "robot.toml", "rb") as f:
        data = tomllib.load(f)
    data["encoder"]["zero_counts"] = [1234, -5, 0, 80000]
    master, report = run_startup(channel, drives, robot=RobotParams.from_dict(data))
    try:
        assert [drives.value(n, 0x607C, 0, "<i") for n in (1, 2, 3, 4)] == [-1234, 5, 0, -80000]
    finally:
        master.shutdown()
        master.bus.shutdown()
        drives.close()


def test_drive_that_never_boots(channel):
    drives = LocalDrives(channel, ids=(1, 2, 4))
    drives.boot()
    cfg = bus_config(channel, boot_timeout_s=0.4)
    try:
        with pytest.raises(StartupError) as err:
            run_startup(channel, drives, cfg)
        assert err.value.node == 3 and err.value.index == 0x1000
        assert "node 3" in str(err.value) and "never booted" in str(err.value)
    finally:
        drives.close()


def test_wrong_rated_torque_is_refused(channel):
    drives = LocalDrives(channel, rated_mnm=400)
    drives.boot()
    try:
        with pytest.raises(StartupError) as err:
            run_startup(channel, drives)
        assert err.value.index == 0x6076 and err.value.node == 1
        assert "0x6076" in str(err.value) and "400" in str(err.value)
        # refused before the mode is selected
        assert drives.value(1, 0x6060, 0, "<b") == 0
    finally:
        drives.close()


def test_wrong_gear_ratio_is_refused(channel):
    drives = LocalDrives(channel)
    drives.boot()
    try:
        with pytest.raises(StartupError) as err:
            run_startup(channel, drives, robot=robot_params(gear_ratio=12.0))
        assert err.value.index == 0x6091 and "gear ratio" in str(err.value)
    finally:
        drives.close()


def test_sdo_timeout_names_node_and_object(channel):
    drives = LocalDrives(channel)
    drives.silent.add((3, 0x1007))
    drives.boot()
    cfg = bus_config(channel, sdo_timeout_s=0.05, sdo_retries=2)
    try:
        with pytest.raises(StartupError) as err:
            run_startup(channel, drives, cfg)
        assert (err.value.node, err.value.index, err.value.subindex) == (3, 0x1007, 0)
        assert "node 3, object 0x1007:00" in str(err.value) and "no SDO response" in str(err.value)
    finally:
        drives.close()


def test_device_type_low_word_only(channel):
    """0x1000: the low word is the device profile (402); the upper word is the vendor's."""
    drives = LocalDrives(channel)
    for nid in (1, 2, 3, 4):
        drives.nodes[nid].set_data(0x1000, 0, struct.pack("<I", 0x00060192))
    drives.nodes[3].set_data(0x1000, 0, struct.pack("<I", 0x00020191))
    drives.writes.clear()
    drives.boot()
    try:
        with pytest.raises(StartupError) as err:
            run_startup(channel, drives)
        assert (err.value.node, err.value.index) == (3, 0x1000)
        assert "0x00020191" in str(err.value) and "not CiA 402" in str(err.value)
        assert not drives.writes                 # nothing written on any node
    finally:
        drives.close()


# --- configuration errors name the key -----------------------------------------------------------------
@pytest.mark.parametrize("section, key, value, named", [
    ("timing", "sync_counter_overflow", 1, "timing.sync_counter_overflow"),
    ("timing", "sync_counter_overflow", 241, "timing.sync_counter_overflow"),
    ("timing", "feedback_deadline_us", 2000, "timing.feedback_deadline_us"),
    ("timing", "controller_heartbeat_timeout_ms", 20, "timing.controller_heartbeat_timeout_ms"),
    ("timing", "interpolation_period_ms", 3, "timing.interpolation_period_ms"),
    ("timing", "rpdo_timeout_ms", 1, "timing.rpdo_timeout_ms"),
    ("nodes", "ids", [1, 2, 3], "nodes.ids"),
    ("nodes", "ids", [1, 2, 2, 4], "nodes.ids"),
    ("nodes", "controller_id", 2, "nodes.controller_id"),
    ("bus", "interface", 5, "bus.interface"),
    ("bus", "bitrat", 5, "bus.bitrat"),
    ("supervision", "abort_connection_option", 7, "supervision.abort_connection_option"),
])
def test_config_errors_name_the_key(section, key, value, named):
    d = bus_dict()
    d[section][key] = value
    with pytest.raises(ConfigError) as err:
        BusConfig.from_dict(d)
    assert err.value.key == named


def test_config_scaled_profile():
    cfg = BusConfig.from_dict(bus_dict())
    vm = cfg.scaled(200_000)
    assert vm.period_us == 200_000 and vm.feedback_deadline_us == 100_000
    assert vm.interpolation_period_ms == 200 and vm.sync_window_us == 180_000
    assert vm.controller_heartbeat_ms == 2000 and vm.controller_heartbeat_timeout_ms == 10000
    assert vm.enable_step_timeout_ms == 20000 and vm.drive_heartbeat_timeout_ms == 15000
    assert BusConfig.from_dict(bus_dict()) == cfg      # shipped bus.toml is valid


# --- against the project's drive emulator (drivers/emulator) -------------------------------------------
def start_emulator(channel: str, **cfg):
    from rtcontrol.drivers.emulator.config import EmulatorConfig
    from rtcontrol.drivers.emulator.emulator import Emulator

    emu_cfg = EmulatorConfig(channel=channel, **cfg)
    emu = Emulator.from_config(robot_params(), emu_cfg)
    emu.start()
    return emu


def test_startup_against_emulator(channel):
    emu = start_emulator(channel)
    try:
        master, report = run_startup(channel, None)
        try:
            for i, nid in enumerate((1, 2, 3, 4)):
                assert report.identity[nid]["product_code"] == 0x402
                assert report.identity[nid]["serial"] == 1 + i
                rb = report.readback[nid]
                assert rb["0x1019:00"] == 16 and rb["0x1006:00"] == 2000 and rb["0x6061:00"] == 10
                assert rb["0x1016:01"] == 0x007F0064 and rb["0x6076:00"] == 500
                assert rb["0x1A00:01"] == 0x60410010 and rb["0x1600:02"] == 0x60710010
        finally:
            master.shutdown()
            master.bus.shutdown()
    finally:
        emu.stop()


def test_emulator_wrong_rated_torque_refused(channel):
    emu = start_emulator(channel, rated_torque_mNm=450)
    try:
        with pytest.raises(StartupError) as err:
            run_startup(channel, None)
        assert err.value.index == 0x6076 and "450" in str(err.value)
    finally:
        emu.stop()


def test_emulator_missing_node(channel):
    emu = start_emulator(channel, node_ids=(1, 2, 3, 5))
    try:
        with pytest.raises(StartupError) as err:
            run_startup(channel, None, bus_config(channel, boot_timeout_s=0.4))
        assert err.value.node == 4 and "never booted" in str(err.value)
    finally:
        emu.stop()


def test_torque_limit_below_model_is_reported(channel):
    drives = LocalDrives(channel)
    drives.boot()
    d = bus_dict()
    d["bus"]["channel"] = channel
    d["supervision"]["max_torque_permille"] = 500      # 500 x 0.005 N m = 2.5 N m < 5 N m
    cfg = BusConfig.from_dict(d)
    master = DriveMaster.open(cfg, robot_params())
    try:
        report = master.startup()
        assert drives.value(1, 0x6072, 0, "<H") == 500
        hits = [w for w in report.warnings if "0x6072" in w]
        assert len(hits) == 4 and "2.5 N m" in hits[0]
        assert report.bus["interface"] == "virtual"
    finally:
        master.shutdown()
        master.bus.shutdown()
        drives.close()


def test_sdo_abort_names_node_object_and_code(channel):
    drives = LocalDrives(channel)
    drives.refuse[(2, 0x6007)] = 0x06090030            # value range of parameter exceeded
    drives.boot()
    try:
        with pytest.raises(StartupError) as err:
            run_startup(channel, drives)
        assert (err.value.node, err.value.index, err.value.subindex) == (2, 0x6007, 0)
        assert "refused by the drive" in str(err.value) and "0x06090030" in str(err.value)
    finally:
        drives.close()
