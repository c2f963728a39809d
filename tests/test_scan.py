"""`rtcontrol scan` against the emulator on the virtual bus: it finds the four drives, matches
their profiles, prints each start-up plan, and writes nothing (no SDO download, no NMT command).
Also node guarding as the emulated drives do it (the supervision of iPOS- and Ingenia-like drives)."""

from __future__ import annotations

import itertools
import json
import struct
import threading
from pathlib import Path

import can
import canopen
import pytest

from rtcontrol.cli import main
from rtcontrol.config import load_config_dir
from rtcontrol.drivers.emulator import Emulator, EmulatorConfig
from rtcontrol.drivers.emulator.drive import Nmt
from rtcontrol.drivers.profile import load_profile

ROOT = Path(__file__).resolve().parents[1]
APP = load_config_dir(ROOT / "configs")
_channel = itertools.count()


class Recorder(can.Listener):
    """Every frame on the bus, as seen by an observer."""

    def __init__(self) -> None:
        self.frames: list[can.Message] = []
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self.frames.append(msg)


@pytest.fixture
def emulated():
    made = []

    def start(profile: str):
        channel = f"scan-{next(_channel)}"
        emu = Emulator(APP.robot, EmulatorConfig(profile=profile, channel=channel),
                       lambda: can.Bus(interface="virtual", channel=channel))
        emu.start()
        obs = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        rec = Recorder()
        notifier = can.Notifier(obs, [rec])
        made.append((emu, obs, notifier))
        return channel, emu, rec

    yield start
    for emu, obs, notifier in made:
        notifier.stop()
        obs.shutdown()
        emu.stop()


@pytest.mark.parametrize("profile", ["ingenia", "rtdrive"])
def test_scan_finds_matches_plans_and_writes_nothing(emulated, capsys, profile):
    channel, emu, rec = emulated(profile)
    rc = main(["scan", "--interface", "virtual", "--channel", channel, "--nodes", "1-10",
               "--listen", "0.1", "--json", "--config", str(ROOT / "configs")])
    out = json.loads(capsys.readouterr().out)
    nodes = out["nodes"]
    assert [n["node"] for n in nodes] == [1, 2, 3, 4]
    assert all(n["profile"] == profile and n["verdict"] == "ok" for n in nodes), nodes
    assert rc == 0
    want = load_profile(profile)
    for n in nodes:
        assert n["device_type"] & 0xFFFF == 0x192 and n["cst"]
        assert n["identity"]["vendor_id"] == (want.vendor_id or 0)
        writes = [s for s in n["steps"] + n["post_start"] if s["action"] == "write"]
        assert n["sdo_writes_planned"] == len(writes) > 20
        assert {"0x1600:01", "0x1A00:02", "0x6060:00"} <= {s["object"] for s in writes}
    # nothing written, nothing commanded: only SDO uploads (and the drives' answers) on the bus
    assert emu.sdo_writes == 0
    assert all(d.nmt == Nmt.PRE_OPERATIONAL and d.node.data_store == {} for d in emu.drives)
    with rec.lock:
        sent = [m for m in rec.frames if 0x600 < m.arbitration_id <= 0x67F]
        assert not [m for m in rec.frames if m.arbitration_id == 0x000]      # no NMT
    assert sent and all(m.data[0] == 0x40 for m in sent)                      # upload requests only


def test_scan_text_output_names_profile_plan_and_verdict(emulated, capsys):
    channel, emu, _ = emulated("ipos")
    rc = main(["scan", "--interface", "virtual", "--channel", channel, "--nodes", "1-4",
               "--listen", "0.1", "--config", str(ROOT / "configs")])
    text = capsys.readouterr().out
    assert rc == 0
    assert text.count("profile ipos (by 0x1018 identity)") == 4
    assert text.count("verdict: ok") == 4
    assert "write 0x100C:00 = 20" in text and "skip  0x6076:00" in text
    assert "note: bus.toml names profile rtdrive" in text       # configured wrongly for these drives
    assert emu.sdo_writes == 0


def test_node_guarding_stops_the_drive_when_the_controller_goes_silent():
    """Ingenia-like drive: guarding configured over SDO, answered with the toggle bit; once guard
    requests stop for 0x100C x 0x100D ms, EMCY 0x8130 and the drive leaves operation enabled."""
    now = [0]
    channel = f"guard-{next(_channel)}"
    emu = Emulator(APP.robot, EmulatorConfig(profile="ingenia", channel=channel),
                   lambda: can.Bus(interface="virtual", channel=channel), clock=lambda: now[0])
    emu.start()
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    obs = can.Bus(interface="virtual", channel=channel)
    try:
        node = net.add_node(1, str(load_profile("ingenia").eds))
        sdo = node.sdo
        sdo[0x100C].raw = 20
        sdo[0x100D].raw = 5
        sdo[0x1017].raw = 0
        for cw in (0x06, 0x07, 0x0F):
            sdo[0x6040].raw = cw
        assert sdo[0x6041].raw & 0x6F == 0x27                     # operation enabled
        net.send_message(0x000, bytes((0x01, 1)))                 # NMT start

        def guard() -> bytes:
            while obs.recv(0) is not None:
                pass
            obs.send(can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False))
            while True:
                m = obs.recv(5.0)
                assert m is not None
                if m.arbitration_id == 0x701 and not m.is_remote_frame:
                    return bytes(m.data)

        assert guard() == bytes((0x05,)) and guard() == bytes((0x85,))   # state + toggle
        now[0] = 99_000_000                                            # 99 ms: within 20 x 5
        m0 = emu.frames_rx
        obs.send(can.Message(arbitration_id=0x123, data=b"", is_extended_id=False))   # wake the thread
        assert emu.wait_received(m0 + 1, 5.0)
        assert sdo[0x6041].raw & 0x6F == 0x27
        now[0] = 101_000_000                                           # life time passed
        emcy = None
        obs.send(can.Message(arbitration_id=0x123, data=b"", is_extended_id=False))
        for _ in range(50):
            m = obs.recv(1.0)
            if m is not None and m.arbitration_id == 0x81:
                emcy = struct.unpack_from("<H", m.data)[0]
                break
        assert emcy == 0x8130
        assert sdo[0x6041].raw & 0x4F in (0x08, 0x0F)                  # fault (no 0x6007: option 1)
    finally:
        net.disconnect()
        obs.shutdown()
        emu.stop()
