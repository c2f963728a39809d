"""Fixtures of the socketcan group: RigRun objects (socketcan_rig.py) torn down per module."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from socketcan_rig import RigRun


def _workdir(tmp_path_factory: pytest.TempPathFactory, name: str) -> Path:
    base = os.environ.get("RTCONTROL_SOCKETCAN_ARTIFACTS")
    if base:
        d = Path(base) / name
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
        return d
    return tmp_path_factory.mktemp(name)


@pytest.fixture(scope="module")
def rig_factory(tmp_path_factory: pytest.TempPathFactory, vcan_channel: str
                ) -> Iterator[Callable[[str], RigRun]]:
    """Make RigRun objects for this module; they are torn down at the end of the module."""
    channel = vcan_channel
    for tool in ("candump", "cansend", "stdbuf"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not found (Debian: can-utils, coreutils)")
    rigs: list[RigRun] = []

    def make(name: str) -> RigRun:
        # Unix socket paths are limited to 107 bytes: keep them in a short temporary directory.
        sockdir = Path(os.environ.get("TMPDIR", "/tmp")) / f"rtc-{os.getpid()}-{len(rigs)}"
        sockdir.mkdir(exist_ok=True)
        rig = RigRun(channel, _workdir(tmp_path_factory, name), sockdir)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()
        shutil.rmtree(rig.control.parent, ignore_errors=True)
