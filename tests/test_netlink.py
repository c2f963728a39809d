"""The rtnetlink link query: against this machine's kernel (every interface it has, compared with
sysfs, an independent view), and against CAN replies packed here from the kernel's struct layouts
(no CAN controller exists on a CI machine; vcan is covered in tests/socketcan)."""

from __future__ import annotations

import errno
import socket
import struct
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rtcontrol.drivers import bus as busmod
from rtcontrol.drivers.bus import BusError, check_link, open_bus
from rtcontrol.drivers.config import BusConfig
from rtcontrol.drivers.netlink import LinkError, parse_reply, query_link
from rtcontrol.runtime.tomlfile import read_toml

REPO = Path(__file__).resolve().parents[1]
SYS_NET = Path("/sys/class/net")


def bus_config(**changes: object) -> BusConfig:
    data, _ = read_toml(REPO / "configs" / "bus.toml")
    return replace(BusConfig.from_dict(data, "bus.toml"), **changes)  # type: ignore[arg-type]


# -- against the kernel ----------------------------------------------------------------------------

def test_every_interface_agrees_with_sysfs() -> None:
    names = sorted(p.name for p in SYS_NET.iterdir())
    assert "lo" in names
    for name in names:
        link = query_link(name)
        sysfs = SYS_NET / name
        assert link.name == name
        assert link.index == int((sysfs / "ifindex").read_text())
        assert bool(link.flags & 0x1) == bool(int((sysfs / "flags").read_text(), 16) & 0x1), name
        assert link.operstate == (sysfs / "operstate").read_text().strip(), name
        assert link.txqueuelen == int((sysfs / "tx_queue_len").read_text()), name
        if (sysfs / "carrier").exists() and link.flags & 0x1:
            try:
                carrier = int((sysfs / "carrier").read_text())
            except OSError:    # EINVAL while the device is down
                continue
            assert bool(link.flags & 0x10000) == bool(carrier), name
    lo = query_link("lo")
    assert lo.up and lo.kind == "" and lo.bitrate is None and lo.can_state is None


@pytest.mark.parametrize("name", ["rtc-none0", "", "x" * 16, "a/b"])
def test_missing_or_impossible_names(name: str) -> None:
    with pytest.raises(LinkError) as err:
        query_link(name)
    assert err.value.errno in (errno.ENODEV, errno.EINVAL)


def test_open_bus_refuses_a_missing_socketcan_interface_before_opening() -> None:
    with pytest.raises(BusError, match="rtc-none0: no such network interface"):
        open_bus(bus_config(interface="socketcan", channel="rtc-none0"))


# -- CAN replies, packed independently from linux/rtnetlink.h, if_link.h, can/netlink.h ------------

def rta(kind: int, payload: bytes) -> bytes:
    raw = struct.pack("=HH", 4 + len(payload), kind) + payload
    return raw + b"\0" * (-len(raw) % 4)


def newlink(name: str, flags: int, operstate: int, kind: str, info_data: bytes = b"") -> bytes:
    linkinfo = rta(1, kind.encode() + b"\0") + (rta(2 | 0x8000, info_data) if info_data else b"")
    body = struct.pack("=BxHiII", socket.AF_UNSPEC, 280, 7, flags, 0)
    body += rta(3, name.encode() + b"\0") + rta(13, struct.pack("=I", 10)) \
        + rta(16, bytes([operstate])) + rta(18 | 0x8000, linkinfo)
    return struct.pack("=IHHII", 16 + len(body), 16, 0, 1, 0) + body


def can_data(bitrate: int, state: int, sample_point_permille: int = 875) -> bytes:
    timing = struct.pack("=8I", bitrate, sample_point_permille, 50, 6, 7, 2, 1, 4)
    return rta(1, timing) + rta(4, struct.pack("=I", state)) + rta(6, struct.pack("=I", 100)) \
        + rta(8, struct.pack("=HH", 3, 1))


UP = 0x1 | 0x40 | 0x10000
DOWN = 0x0


def test_can_controller_up_at_1_mbit() -> None:
    link = parse_reply(newlink("can0", UP, 6, "can", can_data(1_000_000, 0)))
    assert (link.name, link.index, link.kind, link.operstate) == ("can0", 7, "can", "up")
    assert link.up and not link.virtual
    assert link.bitrate == 1_000_000 and link.sample_point == pytest.approx(0.875)
    assert link.can_state == "error-active" and link.restart_ms == 100 and link.error_counters == (3, 1)
    assert link.describe() == "can0 up, can 1000 kbit/s, error-active"
    assert check_link_with(link, bus_config(interface="socketcan", channel="can0")) is link


def test_down_bus_off_and_wrong_bitrate_are_refused() -> None:
    cfg = bus_config(interface="socketcan", channel="can0")
    down = parse_reply(newlink("can0", DOWN, 2, "can", can_data(1_000_000, 4)))
    assert not down.up and down.can_state == "stopped"
    with pytest.raises(BusError, match=r"can0 is down .*ip link set can0 up type can bitrate 1000000"):
        check_link_with(down, cfg)
    bus_off = parse_reply(newlink("can0", UP, 6, "can", can_data(1_000_000, 3)))
    with pytest.raises(BusError, match="can0 is bus-off"):
        check_link_with(bus_off, cfg)
    slow = parse_reply(newlink("can0", UP, 6, "can", can_data(500_000, 0)))
    with pytest.raises(BusError, match="runs at 500000 bit/s, bus.toml says bitrate = 1000000"):
        check_link_with(slow, cfg)
    for err in (down, bus_off, slow):
        with pytest.raises(BusError) as info:
            check_link_with(err, cfg)
        assert "\n" not in str(info.value)


def test_virtual_can_has_no_bitrate() -> None:
    link = parse_reply(newlink("vcan0", UP, 0, "vcan"))
    assert link.up and link.virtual and link.bitrate is None and link.can_state is None
    assert link.describe() == "vcan0 up, vcan (virtual: no bitrate)"
    check_link_with(link, bus_config(interface="socketcan", channel="vcan0"))


def test_kernel_errors_and_garbage() -> None:
    nlerr = struct.pack("=IHHII", 36, 2, 0, 1, 0) + struct.pack("=i", -errno.ENODEV) + bytes(16)
    with pytest.raises(LinkError) as err:
        parse_reply(nlerr, "can7")
    assert err.value.errno == errno.ENODEV and "can7: no such network interface" in str(err.value)
    with pytest.raises(LinkError):
        parse_reply(b"\x01\x02", "can7")
    # a truncated attribute stops the walk instead of reading past the message
    cut = newlink("can0", UP, 6, "can", can_data(1_000_000, 0))
    link = parse_reply(cut[:40], "can0")
    assert link.name == "can0" and link.bitrate is None


@given(st.binary(max_size=200), st.integers(0, 199))
def test_any_reply_parses_or_raises_link_error(noise: bytes, cut: int) -> None:
    """Whatever the socket returns (garbage, truncation), the answer is a LinkInfo or a LinkError."""
    for data in (noise, newlink("can0", UP, 6, "can", can_data(1_000_000, 0))[:cut],
                 struct.pack("=IHHII", 16 + len(noise), 16, 0, 1, 0) + noise):
        try:
            parse_reply(data, "can0")
        except LinkError:
            pass


def check_link_with(link, cfg):  # type: ignore[no-untyped-def]
    """check_link with the kernel's answer replaced by `link` (what a CAN controller would say)."""
    saved = busmod.query_link
    busmod.query_link = lambda name: link
    try:
        return check_link(cfg)
    finally:
        busmod.query_link = saved
