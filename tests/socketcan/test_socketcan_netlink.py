"""The link check at start-up against the kernel's SocketCAN stack: vcan reports no bitrate, and an
interface that exists but is down is refused with exit code 4 before the bus is opened."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from rtcontrol.drivers.bus import BusError, open_bus
from rtcontrol.drivers.netlink import query_link
from rtcontrol.exitcodes import ExitCode

pytestmark = pytest.mark.socketcan

PROFILE = Path(__file__).resolve().parent / "vm_profile"
DOWN = "rtcdown0"


def test_vcan_is_up_and_has_no_bitrate(vcan_channel: str) -> None:
    link = query_link(vcan_channel)
    assert link.up and link.kind == "vcan" and link.virtual
    assert link.bitrate is None and link.can_state is None
    assert link.describe() == f"{vcan_channel} up, vcan (virtual: no bitrate)"


@pytest.fixture
def down_interface(vcan_channel: str) -> Iterator[str]:
    """A vcan interface that exists but is not up (creating one needs root, as in the VM)."""
    ip = shutil.which("ip") or "/usr/sbin/ip"
    if os.geteuid() != 0:
        pytest.skip("creating a network interface needs root (the CI VM runs as root)")
    subprocess.run([ip, "link", "add", "dev", DOWN, "type", "vcan"], check=True, timeout=60)
    try:
        yield DOWN
    finally:
        subprocess.run([ip, "link", "del", "dev", DOWN], timeout=60)


def test_a_down_interface_is_refused_by_the_bus_and_the_service(down_interface: str,
                                                                 tmp_path: Path) -> None:
    from dataclasses import replace

    from rtcontrol.config import load_config_dir

    link = query_link(down_interface)
    assert not link.up and link.kind == "vcan"
    bus_cfg = replace(load_config_dir(PROFILE).bus, channel=down_interface)
    with pytest.raises(BusError, match=f"CAN interface {down_interface} is down"):
        open_bus(bus_cfg)

    proc = subprocess.run([sys.executable, "-m", "rtcontrol", "run", "--config", str(PROFILE),
                           "--channel", down_interface, "--socket", str(tmp_path / "c.sock"),
                           "--log-dir", str(tmp_path / "logs")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == ExitCode.BUS, proc.stderr
    # one line (logging's time and level before the shared prefix), naming the interface
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert f"rtcontrol run: bus error: CAN interface {down_interface} is down" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not list((tmp_path / "logs").glob("*.mcap")), "no log for a service that never started"
