"""Drive start-up per profile on python-can's virtual bus: the emulator (its own thread, real time)
impersonates the profile, the master plans and runs the start-up of four drives. Prints wall time
(median of the repeats) and the SDO requests the drives served (uploads + downloads) and downloads.

    tools/bench startup         # or: .venv/bin/python tools/benchmarks/bench_startup.py [--quick]
"""

from __future__ import annotations

import itertools
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
_channel = itertools.count()


def _once(app, profile: str) -> tuple[float, int, int, int]:  # type: ignore[no-untyped-def]
    from dataclasses import replace

    import can

    from rtcontrol.drivers.emulator import Emulator, EmulatorConfig
    from rtcontrol.drivers.master import DriveMaster

    channel = f"bench-startup-{next(_channel)}"
    emu = Emulator(app.robot, EmulatorConfig(profile=profile, channel=channel),
                   lambda: can.Bus(interface="virtual", channel=channel))
    emu.start()
    bus = can.Bus(interface="virtual", channel=channel)
    cfg = replace(app.bus.with_profile(profile), channel=channel)
    master = DriveMaster(bus, cfg, app.robot)
    try:
        t0 = time.perf_counter()
        report = master.startup()
        dt = time.perf_counter() - t0
        requests = sum(d.sdo_requests for d in emu.drives)
        writes = sum(d.sdo_writes for d in emu.drives)
        counter = int(report.bus.get("sync_counter_overflow", 0))  # type: ignore[call-overload]
    finally:
        master.shutdown()
        bus.shutdown()
        emu.stop()
    return dt, requests, writes, counter


def main(argv: list[str]) -> int:
    from rtcontrol.config import load_config_dir
    from rtcontrol.drivers.profile import shipped_profiles

    repeat = 1 if "--quick" in argv else 3
    app = load_config_dir(ROOT / "configs")
    print(f"{'profile':12s} {'start-up [s]':>13} {'SDO requests':>13} {'SDO writes':>11} "
          f"{'per drive':>10} {'SYNC counter':>13}")
    for name in shipped_profiles():
        runs = [_once(app, name) for _ in range(repeat)]
        dt = statistics.median(r[0] for r in runs)
        _, req, wr, counter = runs[-1]
        print(f"{name:12s} {dt:13.3f} {req:13d} {wr:11d} {req / 4:10.1f} "
              f"{counter if counter else 'none':>13}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
