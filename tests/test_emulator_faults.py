"""Drive emulator: fault scripts produce exactly the scripted frames, cycle by cycle, and stop.

Expected frames are built in the test from an independent model of the drives' factory TPDO1
(statusword u16 0x0250 = SWITCH_ON_DISABLED | voltage enabled | remote, then 0x6064 i32) and a
mechanism TEST DOUBLE whose joints move a whole number of counts per SYNC.
"""

from __future__ import annotations

import itertools
import math
import struct
import sys
import tomllib
from pathlib import Path

import can
import pytest

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.validate import ConfigError
from rtcontrol.drivers.emulator import (
    Emulator,
    EmulatorConfig,
    FaultScript,
    FaultSpec,
    load_fault_file,
    parse_cli_fault,
    parse_faults,
)

ROOT = Path(__file__).resolve().parent.parent
PARAMS = RobotParams.from_dict(tomllib.loads((ROOT / "configs/robot.toml").read_text()))
CPR = 80000
_channels = itertools.count()
START = [100, 200, 300, 400]           # counts at SYNC 1
RATE = [1, -2, 3, 5]                   # counts per SYNC
SOD = 0x0250


class MovingMechanism:
    """TEST DOUBLE for drivers.emulator.mechanism.Mechanism: joint i moves RATE[i] counts per
    step; records the torques applied."""

    def __init__(self) -> None:
        self.counts = [float(c) for c in START]
        self.X = [0.0] * 3
        self.Xd = [0.0] * 3
        self.taus: list[list[float]] = []

    @property
    def q(self) -> list[float]:
        return [c * 2 * math.pi / CPR for c in self.counts]

    @property
    def qd(self) -> list[float]:
        return [0.0] * 4

    def step(self, tau: list[float], dt: float) -> None:
        self.taus.append(list(tau))
        self.counts = [c + r for c, r in zip(self.counts, RATE, strict=True)]

    def set_state(self, X: object, Xd: object) -> None:
        pass


def position(node: int, k: int) -> int:
    return START[node - 1] + RATE[node - 1] * (k - 1)


def tpdo1(node: int, k: int, sw: int = SOD, pos: int | None = None) -> tuple[int, bytes]:
    return (0x180 + node, struct.pack("<Hi", sw, position(node, k) if pos is None else pos))


class Rig:
    def __init__(self, faults: list[FaultSpec]) -> None:
        self.channel = f"emu-faults-{next(_channels)}"
        self.t = [1_000_000_000]
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.mech = MovingMechanism()
        self.emu = Emulator(PARAMS, EmulatorConfig(power_on_offset=(0, 0, 0, 0)),
                            lambda: can.Bus(interface="virtual", channel=self.channel),
                            clock=lambda: self.t[0], faults=faults,
                            mechanism_factory=lambda p, X0, Xd0: self.mech)
        self.emu.start()
        self.k = 0
        self.frames()

    def close(self) -> None:
        self.emu.stop()
        self.bus.shutdown()

    def advance_ms(self, ms: float) -> None:
        self.t[0] += int(round(ms * 1e6))

    def send(self, cob: int, data: bytes) -> None:
        n = self.emu.frames_rx
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        assert self.emu.wait_received(n + 1, 10.0)

    def sdo(self, node: int, index: int, sub: int, value: int, size: int) -> None:
        cmd = 0x23 | ((4 - size) << 2)       # expedited download, size indicated
        self.send(0x600 + node, bytes([cmd, index & 0xFF, index >> 8, sub])
                  + (value & 0xFFFFFFFF).to_bytes(4, "little"))
        resp = [d for c, d in self.frames() if c == 0x580 + node]
        assert resp and resp[0][0] == 0x60, resp

    def sync(self) -> list[tuple[int, bytes]]:
        self.bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        self.k += 1
        assert self.emu.wait_answered(self.k, 10.0)
        return self.frames()

    def frames(self) -> list[tuple[int, bytes]]:
        out = []
        while (m := self.bus.recv(0)) is not None:
            out.append((m.arbitration_id, bytes(m.data)))
        return out


@pytest.fixture
def rig():
    made: list[Rig] = []

    def factory(faults: list[FaultSpec]) -> Rig:
        r = Rig(faults)
        made.append(r)
        return r
    yield factory
    for r in made:
        r.close()


def start_all(r: Rig) -> None:
    r.send(0x000, bytes([0x01, 0x00]))


def test_script_produces_exactly_the_scripted_frames_and_stops(rig) -> None:
    script = parse_faults([
        {"kind": "tpdo_drop", "node": 2, "cycle": 5, "cycles": 3},
        {"kind": "encoder_jump", "node": 1, "cycle": 4, "counts": -5000},
        {"kind": "encoder_freeze", "node": 4, "cycle": 3, "cycles": 4},
        {"kind": "bus_silence", "cycle": 10, "cycles": 2},
        {"kind": "drive_fault", "node": 3, "cycle": 13, "code": 0x7500, "info": 9},
    ])
    r = rig(script)
    start_all(r)
    got = [sorted(r.sync()) for _ in range(20)]
    expected = []
    for k in range(1, 21):
        frames = []
        if k in (10, 11):                           # bus silence: nothing at all
            expected.append(frames)
            continue
        for node in (1, 2, 3, 4):
            if node == 2 and k in (5, 6, 7):
                continue
            pos = position(node, k)
            if node == 1 and k >= 4:
                pos -= 5000
            if node == 4 and 3 <= k <= 6:
                pos = position(4, 2)                # frozen at the last sample before
            sw = SOD
            if node == 3 and k == 13:
                sw = 0x021F                         # FAULT_REACTION_ACTIVE
                # EMCY 0x7500 = 00 75, register 0x01 (generic), byte 3 = 0, info 9 LE
                frames.append((0x083, bytes([0x00, 0x75, 0x01, 0x00, 0x09, 0x00, 0x00, 0x00])))
            elif node == 3 and k > 13:
                sw = 0x0218                         # FAULT
            frames.append(tpdo1(node, k, sw, pos))
        expected.append(sorted(frames))
    for k in range(20):
        assert got[k] == expected[k], f"SYNC {k + 1}"
    assert FaultScript(script, (1, 2, 3, 4)).finished(14)
    assert not FaultScript(script, (1, 2, 3, 4)).finished(13)


def test_tpdo_delay_holds_frames_for_whole_cycles(rig) -> None:
    r = rig([FaultSpec("tpdo_delay", cycle=4, cycles=2, node=3, params={"delay": 3, "pdo": [1]})])
    start_all(r)
    got = [[f for f in r.sync() if f[0] == 0x183] for _ in range(10)]
    expected = []
    for k in range(1, 11):
        frames = []
        if k in (7, 8):                              # the frames of SYNC 4 and 5, before their own
            frames.append(tpdo1(3, k - 3))
        if k not in (4, 5):
            frames.append(tpdo1(3, k))
        expected.append(frames)
    assert got == expected


def test_late_response_is_sent_late_and_dropped_beyond_the_sync_window(rig) -> None:
    r = rig([FaultSpec("late_response", cycle=2, cycles=1, node=0, params={"delay_us": 1200})])
    r.sdo(1, 0x1007, 0, 1000, 4)                     # drive 1: window 1.0 ms < 1.2 ms delay
    start_all(r)
    assert sorted(r.sync()) == [tpdo1(n, 1) for n in (1, 2, 3, 4)]
    assert r.sync() == []                            # SYNC 2: nothing yet
    r.advance_ms(1.199)
    r.send(0x7E0, b"")
    assert r.frames() == []
    r.advance_ms(0.001)
    r.send(0x7E0, b"")
    assert sorted(r.frames()) == [tpdo1(n, 2) for n in (2, 3, 4)]   # drive 1 dropped its TPDO
    r.advance_ms(0.8)
    assert sorted(r.sync()) == [tpdo1(n, 3) for n in (1, 2, 3, 4)]  # the fault has stopped
    assert r.emu.by_node[1].tpdo_window_drops == 1


def test_heartbeat_stop(rig) -> None:
    r = rig([FaultSpec("heartbeat_stop", cycle=3, cycles=4, node=2)])
    for n in (1, 2, 3, 4):
        r.sdo(n, 0x1017, 0, 2, 2)                    # heartbeat every 2 ms from now
    start_all(r)
    beats = []
    for _ in range(9):
        r.advance_ms(1)
        r.sync()                                     # SYNC k at t0 + 2k - 1 ms
        r.advance_ms(1)
        r.send(0x7E0, b"")                           # t0 + 2k ms: every producer is due
        beats.append(sorted(f for f in r.frames() if 0x700 < f[0] < 0x780))
    for k, b in enumerate(beats, 1):
        nodes = [1, 3, 4] if 3 <= k <= 6 else [1, 2, 3, 4]
        assert b == [(0x700 + n, b"\x05") for n in nodes], f"SYNC {k}"


def test_torque_limit_derating(rig) -> None:
    r = rig([FaultSpec("torque_limit", cycle=5, cycles=2, node=1, params={"permille": 100})])
    # RPDO1 = controlword + target torque (CiA 301 mapping procedure), mode 10
    r.sdo(1, 0x1400, 1, 0x80000201, 4)
    r.sdo(1, 0x1600, 0, 0, 1)
    r.sdo(1, 0x1600, 1, 0x60400010, 4)
    r.sdo(1, 0x1600, 2, 0x60710010, 4)
    r.sdo(1, 0x1600, 0, 2, 1)
    r.sdo(1, 0x1400, 1, 0x201, 4)
    r.sdo(1, 0x6060, 0, 10, 1)
    start_all(r)
    sws = []
    for k in range(1, 10):
        cw = {1: 0x06, 2: 0x07}.get(k, 0x0F)
        r.send(0x201, struct.pack("<Hh", cw, 500))
        sws.append(dict(r.sync())[0x181][:2])
    # latched at SYNC 3 (enabled), 4: 500; at 5, 6: limited to 100; at 7, 8: 500 again.
    # the period after SYNC k (integrated right after it) uses the torque latched at SYNC k;
    # 1 per mille = 0.005 N m
    assert [round(t[0] / 0.005) for t in r.mech.taus] == [0, 0, 500, 500, 100, 100, 500, 500, 500]
    # statusword: OE in CST 0x1237, internal limit 0x0800 while saturated (SYNC 6, 7 report it)
    assert [int.from_bytes(s, "little") for s in sws[3:9]] == [0x1237, 0x1237, 0x1A37, 0x1A37,
                                                                0x1237, 0x1237]


def test_fault_file_and_command_line_give_the_same_script(tmp_path: Path) -> None:
    f = tmp_path / "faults.toml"
    f.write_text('[[fault]]\nkind = "tpdo_drop"\nnode = 2\ncycle = 500\ncycles = 3\npdo = [1]\n'
                 '[[fault]]\nkind = "drive_fault"\nnode = 4\ncycle = 9\ncode = 0x3210\n')
    from_file = load_fault_file(f)
    from_cli = [parse_cli_fault("tpdo_drop:node=2,cycle=500,cycles=3,pdo=1"),
                parse_cli_fault("drive_fault:node=4,cycle=9,code=0x3210")]
    assert from_file == from_cli
    assert from_file[0].params["pdo"] == [1]
    assert from_file[1].params == {"code": 0x3210, "info": 0}
    cfg = EmulatorConfig.from_dict({"fault": [{"kind": "bus_silence", "cycle": 3}]})
    assert cfg.faults == (FaultSpec("bus_silence", cycle=3, cycles=1),)


@pytest.mark.parametrize("text, key", [
    ("nonsense:cycle=1", "--fault.kind"),
    ("tpdo_drop:cycle=1", "--fault.node"),
    ("tpdo_drop:node=1", "--fault.cycle"),
    ("tpdo_drop:node=1,cycle=0", "--fault.cycle"),
    ("tpdo_drop:node=1,cycle=2,pdo=3", "--fault.pdo"),
    ("tpdo_drop:node=1,cycle=2,colour=3", "--fault"),
    ("late_response:cycle=2", "--fault.delay_us"),
    ("torque_limit:node=1,cycle=2,permille=-1", "--fault.permille"),
    ("drive_fault:node=1,cycle=2,code=0x10", "--fault.code"),
    ("tpdo_drop:node=1,cycle=x", "--fault"),
])
def test_bad_fault_specs_name_the_key(text: str, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_cli_fault(text)
    assert info.value.key == key


def test_fault_for_an_unknown_node_is_refused() -> None:
    with pytest.raises(ConfigError, match="node 9"):
        Emulator(PARAMS, EmulatorConfig(), faults=[FaultSpec("tpdo_drop", cycle=1, node=9)])


def test_emulate_command_runs_until_sigterm(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess

    truth = tmp_path / "truth.csv"
    faults = tmp_path / "faults.toml"
    faults.write_text('[[fault]]\nkind = "bus_silence"\ncycle = 1\ncycles = 2\n')
    cmd = [sys.executable, "-m", "rtcontrol", "emulate", "--interface", "virtual", "--channel",
           f"emu-cli-{os.getpid()}", "--config", str(ROOT / "configs/emulator.toml"),
           "--robot", str(ROOT / "configs/robot.toml"), "--faults", str(faults),
           "--fault", "tpdo_drop:node=2,cycle=5", "--truth", str(truth)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()            # printed once the drives have booted
        assert "drives [1, 2, 3, 4]" in line and "2 fault(s)" in line, line
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert truth.read_text().startswith("cycle,t,x,y,psi,")


def test_emulate_command_refuses_a_bad_fault_spec() -> None:
    import subprocess

    out = subprocess.run([sys.executable, "-m", "rtcontrol", "emulate", "--fault", "tpdo_drop:cycle=3"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 3
    assert "--fault.node" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize("data, key", [
    ({"encoder": {"nosie_counts": 1.0}}, "encoder.nosie_counts"),
    ({"nodes": {"ids": [1, 2, 3, 3]}}, "nodes.ids"),
    ({"encoder": {"power_on_offset": [1, 2, 3]}}, "encoder.power_on_offset"),
    ({"deviation": {"drive_axes": [[0.0, 0.0]] * 3}}, "deviation.drive_axes"),
    ({"mechanism": {"substeps": 0}}, "mechanism.substeps"),
    ({"fault": [{"kind": "tpdo_drop", "cycle": 1}]}, "fault[0].node"),
    ({"mechanics": {}}, "mechanics"),
])
def test_bad_emulator_config_names_the_key(data: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        EmulatorConfig.from_dict(data, "emulator.toml")
    assert info.value.key == key


def test_shipped_emulator_config_is_valid_and_ideal() -> None:
    cfg = EmulatorConfig.from_toml(ROOT / "configs/emulator.toml")
    assert cfg.deviation.is_zero and cfg.faults == () and cfg.node_ids == (1, 2, 3, 4)
    assert cfg.deviation.apply(PARAMS) is PARAMS
    assert cfg.rated_torque_for(PARAMS) == 500 and cfg.offsets_for(PARAMS) == PARAMS.drive.zero_counts


def test_directly_built_fault_specs_get_their_defaults() -> None:
    script = FaultScript([FaultSpec("tpdo_drop", cycle=3, node=1)], (1, 2, 3, 4))
    assert script.specs[0].params == {"pdo": [1, 2]}
    with pytest.raises(ConfigError, match="counts"):
        FaultScript([FaultSpec("encoder_jump", cycle=3, node=1)], (1, 2, 3, 4))
