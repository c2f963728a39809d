"""Shared test configuration.

Tests marked ``socketcan`` need a real SocketCAN interface that is up (``vcan0`` on a developer
machine after ``modprobe vcan``, or inside the VM that ``tools/vcan-vm`` boots). Without one they
are skipped with a reason saying how to get one; ``tools/test`` runs them as a separate stage and
fails when it was told they are mandatory (docs/socketcan.md).

``HYPOTHESIS_PROFILE=ci`` (set by ``.ci/run``) makes the property tests deterministic.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# Property tests: random examples by default (failures are kept in .hypothesis/ and replayed
# first); HYPOTHESIS_PROFILE=ci draws the same examples on every run, so a CI verdict can be
# reproduced bit for bit on a developer machine with the same variable.
settings.register_profile("dev", print_blob=True)
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))

ARPHRD_CAN = 280  # include/uapi/linux/if_arp.h
IFF_UP = 0x1

HOW_TO_GET_VCAN = (
    "no SocketCAN interface is up; on Linux: `sudo modprobe vcan && sudo ip link add dev vcan0 type vcan "
    "&& sudo ip link set up vcan0`, or run `tools/vcan-vm .venv/bin/python -m pytest -m socketcan "
    "tests/socketcan` (docs/socketcan.md)"
)


def can_interfaces_up() -> list[str]:
    """Names of the CAN network interfaces (vcan or real) that are administratively up."""
    found = []
    net = Path("/sys/class/net")
    if not net.is_dir():
        return found
    for dev in sorted(net.iterdir()):
        try:
            kind = int((dev / "type").read_text())
            flags = int((dev / "flags").read_text(), 16)
        except (OSError, ValueError):
            continue
        if kind == ARPHRD_CAN and flags & IFF_UP:
            found.append(dev.name)
    return found


def preferred_can_channel() -> str | None:
    """The interface the socketcan tests use: $RTCONTROL_VCAN if set, else vcan0, else None.

    Only virtual interfaces are picked on their own: the tests put foreign frames on the bus and
    must never do that on a real ``can0`` with drives attached.
    """
    up = can_interfaces_up()
    wanted = os.environ.get("RTCONTROL_VCAN")
    if wanted:
        return wanted if wanted in up else None
    if "vcan0" in up:
        return "vcan0"
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    channel = preferred_can_channel()
    if channel is not None:
        return
    wanted = os.environ.get("RTCONTROL_VCAN")
    reason = f"RTCONTROL_VCAN={wanted} is not an up CAN interface" if wanted else HOW_TO_GET_VCAN
    skip = pytest.mark.skip(reason=reason)
    for item in items:
        if "socketcan" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """Name of the virtual CAN interface to use (vcan0 unless $RTCONTROL_VCAN names another)."""
    channel = preferred_can_channel()
    if channel is None:
        pytest.skip(HOW_TO_GET_VCAN)
    return channel

