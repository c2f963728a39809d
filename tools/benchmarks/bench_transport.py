"""CANopen master hot path: codec cost per cycle and CanTransport phases on the virtual bus.

    tools/bench transport            # 20 000 cycles
    tools/bench transport --quick    # 2 000 cycles
    tools/bench transport --socketcan=vcan0   # also over a SocketCAN interface that is up

1. codec per cycle: 4 x (TPDO1 decode + statusword + unwrap + SI scaling) and 4 x (torque scaling +
   RPDO1 pack), pure Python, no bus.
2. transport per cycle on python-can's virtual bus, lockstep: start_cycle (drain + SYNC +
   heartbeat), collect (frames of 4 drives; the responder's own time inside the barrier is
   subtracted), send (4 RPDO1); with the CAN filters installed (python-can filters the virtual
   bus in Python, SocketCAN in the kernel) and without. python-can's virtual bus deep-copies every
   frame it sends, which is most of `send`; SocketCAN packs the frame instead.
3. with --socketcan=IF: the same on SocketCAN interface IF (vcan0 on the controller PC; the
   responder is a second socket on it, the kernel filters installed), with python-can's
   SocketcanBus and with the loop's `FastSocketcanBus` (drivers/socketcan_fast.py), alternating
   in rounds so both see the same machine.
4. always: the bus objects' own cost per frame, python-can's SocketcanBus vs FastSocketcanBus,
   on an AF_UNIX datagram socket pair standing in for a CAN socket (same system calls: send,
   select / recvmsg with SO_TIMESTAMPNS; kernels without AF_CAN can run it; the buses are built
   around the pair without their socket set-up); and the whole transport cycle of item 2 with
   FastSocketcanBus on that pair (the responder packs its four TPDO1 onto the other end; its time
   is subtracted): the nearest this kernel comes to the SocketCAN figure. The kernel's work per
   frame differs between AF_UNIX and AF_CAN; the system calls and the Python work are the same.
Measures only; never passes or fails on a timing.
"""

from __future__ import annotations

import gc
import statistics
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from rtcontrol.drivers import cia402 as c  # noqa: E402
from rtcontrol.drivers.config import BusConfig  # noqa: E402
from rtcontrol.drivers.socketcan_fast import FastSocketcanBus  # noqa: E402
from rtcontrol.drivers.transport import CanTransport, NodeSetup  # noqa: E402
from rtcontrol.runtime.io import DriveRequest, Feedback  # noqa: E402


def _pct(values: list[int], p: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(p / 100.0 * len(s)))] / 1000.0


def _row(name: str, values: list[int]) -> str:
    return (f"| {name:<34} | {statistics.median(values) / 1000.0:8.1f} | {_pct(values, 99):8.1f} "
            f"| {_pct(values, 99.9):8.1f} | {max(values) / 1000.0:8.1f} |")


def bench_codec(cycles: int) -> list[int]:
    scaling = c.DriveScaling(units_per_rev=80000.0, gear_ratio=10.0, rated_torque_mnm=500, max_permille=1000)
    frames = [bytearray(c.TPDO1.pack(0x1237, 1000 * i - 2000, 17 * i)) for i in range(4)]
    bufs = [bytearray(4) for _ in range(4)]
    unpack = c.TPDO1.unpack_from
    pack = c.RPDO1.pack_into
    state = c.drive_state
    delta = c.int32_delta
    rpu = scaling.rad_per_unit
    npp = scaling.nm_per_permille
    to_pm = scaling.torque_to_permille
    prev = [0] * 4
    acc = [0] * 4
    q = [0.0] * 4
    tq = [0.0] * 4
    st = [0] * 4
    tau = [0.3, -0.2, 0.1, -0.4]
    out: list[int] = []
    clock = time.perf_counter_ns
    for _ in range(cycles):
        t0 = clock()
        for i in range(4):
            sw, pos, t = unpack(frames[i])
            st[i] = state(sw)
            acc[i] += delta(pos, prev[i])
            prev[i] = pos
            q[i] = acc[i] * rpu
            tq[i] = t * npp
        for i in range(4):
            pack(bufs[i], 0, 0x0F, to_pm(tau[i]))
        out.append(clock() - t0)
    return out


class _Responder:
    """Answers each SYNC with four TPDO1 from its own bus object; times itself."""

    def __init__(self, channel: str, interface: str = "virtual") -> None:
        self.bus = can.Bus(interface=interface, channel=channel)
        self.msgs = [can.Message(arbitration_id=0x180 + n, is_extended_id=False,
                                 data=c.TPDO1.pack(0x0250, 100 * n, 0)) for n in (1, 2, 3, 4)]
        self.spent = 0

    def barrier(self, k: int) -> None:
        t0 = time.perf_counter_ns()
        while self.bus.recv(0.0) is not None:
            pass
        for m in self.msgs:
            self.bus.send(m)
        self.spent = time.perf_counter_ns() - t0


def bench_transport(cycles: int, filters: bool, socketcan: str | None = None,
                    fast: bool = False) -> dict[str, list[int]]:
    with open(ROOT / "configs" / "bus.toml", "rb") as f:
        d = tomllib.load(f)
    d["bus"]["interface"] = "socketcan" if socketcan else "virtual"
    d["bus"]["channel"] = socketcan or "bench-transport"
    d["bus"]["hardware_filters"] = filters
    cfg = BusConfig.from_dict(d)
    responder = _Responder(cfg.channel, cfg.interface)
    bus = FastSocketcanBus(channel=cfg.channel) if fast else can.Bus(interface=cfg.interface,
                                                                      channel=cfg.channel)
    scaling = c.DriveScaling(units_per_rev=80000.0, gear_ratio=10.0, rated_torque_mnm=500, max_permille=1000)
    tr = CanTransport(bus, cfg, [NodeSetup(n, scaling) for n in (1, 2, 3, 4)], barrier=responder.barrier)
    try:
        return _timed_cycles(tr, cfg, responder, cycles)
    finally:
        tr.close()
        bus.shutdown()
        responder.bus.shutdown()


def _timed_cycles(tr: CanTransport, cfg: BusConfig, responder: object, cycles: int) -> dict[str, list[int]]:
    """Per-phase times of `cycles` lockstep cycles; the responder's time inside collect's barrier
    (its `spent`) is subtracted."""
    fb = Feedback()
    tau = [0.1, -0.1, 0.2, -0.2]
    res: dict[str, list[int]] = {"start_cycle": [], "collect": [], "send": [], "total": []}
    clock = time.perf_counter_ns
    t = 0
    gc.collect()
    gc.disable()
    try:
        for k in range(1, cycles + 1):
            t += cfg.period_ns
            t0 = clock()
            tr.start_cycle(k, t)
            t1 = clock()
            tr.collect(t + cfg.feedback_deadline_ns, fb)
            t2 = clock()
            tr.send(tau, DriveRequest.DISABLE, fb)
            t3 = clock()
            collect = t2 - t1 - responder.spent   # type: ignore[attr-defined]
            res["start_cycle"].append(t1 - t0)
            res["collect"].append(collect)
            res["send"].append(t3 - t2)
            res["total"].append(t1 - t0 + collect + t3 - t2)
            assert fb.fresh == [True, True, True, True]
    finally:
        gc.enable()
    return res


def bench_bus_standin(frames: int) -> list[tuple[str, list[int]]]:
    import socket

    from can.interfaces.socketcan import constants as k
    from can.interfaces.socketcan import socketcan as pc

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    for s in (a, b):
        s.setsockopt(socket.SOL_SOCKET, k.SO_TIMESTAMPNS, 1)

    def around(cls: type, sock: socket.socket) -> can.BusABC:
        bus = object.__new__(cls)
        bus.socket, bus.channel, bus._is_filtered, bus._filters = sock, "vcan0", True, None
        bus._rlist = [sock]
        return bus

    msg = can.Message(arbitration_id=0x201, data=bytes(6), is_extended_id=False)
    out: dict[str, list[int]] = {}
    clock = time.perf_counter_ns
    for _ in range(4):          # alternating rounds: both see the same machine
        for cls in (pc.SocketcanBus, FastSocketcanBus):
            tx, rx = around(cls, a), around(cls, b)
            name = cls.__name__
            send, recv, empty = (out.setdefault(f"{name}: {w}", []) for w in ("send", "recv", "empty recv"))
            for _ in range(frames // 4):
                t0 = clock()
                tx.send(msg)
                t1 = clock()
                got = rx.recv(0.0)
                t2 = clock()
                none = rx.recv(0.0)
                t3 = clock()
                assert got is not None and none is None and got.arbitration_id == 0x201
                send.append(t1 - t0)
                recv.append(t2 - t1)
                empty.append(t3 - t2)
    a.close()
    b.close()
    return sorted(out.items())


class _RawResponder:
    """bench_transport's responder on the far end of an AF_UNIX pair: packed frames, no bus."""

    def __init__(self, sock: object) -> None:
        from rtcontrol.drivers.socketcan_fast import pack_frame

        self.sock = sock
        self.frames = [pack_frame(can.Message(arbitration_id=0x180 + n, is_extended_id=False,
                                              data=c.TPDO1.pack(0x0250, 100 * n, 0)))
                       for n in (1, 2, 3, 4)]
        self.spent = 0
        self.syncs = 0

    def barrier(self, k: int) -> None:
        import socket

        t0 = time.perf_counter_ns()
        sock = self.sock
        try:
            while True:
                frame = sock.recv(72, socket.MSG_DONTWAIT)   # type: ignore[attr-defined]
                if len(frame) == 16 and frame[0] == 0x80 and frame[1] == 0 and frame[2] == 0:
                    self.syncs += 1
        except BlockingIOError:
            pass
        for f in self.frames:
            sock.send(f)    # type: ignore[attr-defined]
        self.spent = time.perf_counter_ns() - t0


def bench_transport_standin(cycles: int) -> dict[str, list[int]]:
    """CanTransport's cycle with FastSocketcanBus on an AF_UNIX datagram pair, host stamps."""
    import socket

    from can.interfaces.socketcan import constants as k

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    for s in (a, b):
        s.setsockopt(socket.SOL_SOCKET, k.SO_TIMESTAMPNS, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    bus = object.__new__(FastSocketcanBus)
    bus.socket, bus.channel, bus._is_filtered, bus._filters = a, "vcan0", True, None
    bus._rlist = [a]
    with open(ROOT / "configs" / "bus.toml", "rb") as f:
        d = tomllib.load(f)
    d["bus"]["interface"] = "socketcan"
    d["bus"]["channel"] = "vcan0"
    d["bus"]["hardware_filters"] = False    # the kernel would filter; no set_filters on AF_UNIX
    cfg = BusConfig.from_dict(d)
    responder = _RawResponder(b)
    scaling = c.DriveScaling(units_per_rev=80000.0, gear_ratio=10.0, rated_torque_mnm=500, max_permille=1000)
    tr = CanTransport(bus, cfg, [NodeSetup(n, scaling) for n in (1, 2, 3, 4)], barrier=responder.barrier,
                      frame_clock=time.time)
    try:
        res = _timed_cycles(tr, cfg, responder, cycles)
    finally:
        tr.close()
        a.close()
        b.close()
    assert responder.syncs >= cycles - 1
    return res


def main(argv: list[str]) -> int:
    cycles = 2000 if "--quick" in argv else 20000
    print(f"cycles: {cycles}, python {sys.version.split()[0]}, python-can {can.__version__}\n")
    print("| per cycle (us)                     |   median |      p99 |    p99.9 |      max |")
    print("|------------------------------------|---------:|---------:|---------:|---------:|")
    print(_row("codec: 4 TPDO1 decode + 4 RPDO1", bench_codec(cycles)))
    for filters in (True, False):
        res = bench_transport(cycles, filters)
        label = "filters" if filters else "no filters"
        for name in ("start_cycle", "collect", "send", "total"):
            print(_row(f"virtual bus, {label}: {name}", res[name]))
    iface = next((a.split("=", 1)[1] for a in argv if a.startswith("--socketcan=")), None)
    if iface:
        both: dict[bool, dict[str, list[int]]] = {False: {}, True: {}}
        rounds = 4
        for _ in range(rounds):
            for fast in (False, True):
                part = bench_transport(cycles // rounds, True, socketcan=iface, fast=fast)
                for name, values in part.items():
                    both[fast].setdefault(name, []).extend(values)
        for fast in (False, True):
            label = "FastSocketcanBus" if fast else "python-can SocketcanBus"
            for name in ("start_cycle", "collect", "send", "total"):
                print(_row(f"{iface} {label}: {name}", both[fast][name]))
    else:
        print("(SocketCAN: --socketcan=vcan0 with an interface that is up)")
    print("\nper frame (us), AF_UNIX datagram pair standing in for the CAN socket:")
    print("| bus object: call                   |   median |      p99 |    p99.9 |      max |")
    print("|------------------------------------|---------:|---------:|---------:|---------:|")
    for name, values in bench_bus_standin(cycles * 2):
        print(_row(name, values))
    print("\nper cycle (us), CanTransport with FastSocketcanBus on the AF_UNIX pair:")
    print("| phase                              |   median |      p99 |    p99.9 |      max |")
    print("|------------------------------------|---------:|---------:|---------:|---------:|")
    res = bench_transport_standin(cycles)
    for name in ("start_cycle", "collect", "send", "total"):
        print(_row(f"AF_UNIX stand-in: {name}", res[name]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
