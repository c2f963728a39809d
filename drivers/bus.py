"""Open the python-can bus named in bus.toml and set up its socket (design.md section 3).

SO_RCVBUF is silently capped by net.core.rmem_max, so SO_RCVBUFFORCE (CAP_NET_ADMIN) is tried
first and the value the kernel granted is read back; txqueuelen of a real interface is read and
reported (ENOBUFS on a short queue is counted by the transport). A SocketCAN interface is looked
up over netlink before it is opened: a missing or down link, bus-off, or a bitrate other than
bus.toml's is refused with a BusError naming the interface.
"""

from __future__ import annotations

import errno
import logging
import socket
from dataclasses import dataclass
from pathlib import Path

import can

from rtcontrol.drivers.cia402 import COB_EMCY, COB_HEARTBEAT, COB_SDO_TX, COB_TPDO1, COB_TPDO2
from rtcontrol.drivers.config import BusConfig
from rtcontrol.drivers.netlink import LinkError, LinkInfo, query_link
from rtcontrol.drivers.socketcan_fast import FastSocketcanBus

SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


class BusError(RuntimeError):
    """The bus cannot be opened or set up; the message names interface and channel."""


@dataclass
class BusInfo:
    interface: str
    channel: str
    receive_buffer_requested: int = 0
    receive_buffer_granted: int = 0     # as read back (Linux reports twice the usable size)
    receive_buffer_forced: bool = False  # SO_RCVBUFFORCE accepted (CAP_NET_ADMIN)
    txqueuelen: int | None = None
    warnings: tuple[str, ...] = ()
    link: LinkInfo | None = None        # SocketCAN only: the kernel's view of the interface

    @property
    def link_text(self) -> str:
        """One line for STATUS and the log: e.g. 'can0 up, can 1000 kbit/s, error-active'."""
        if self.link is not None:
            return self.link.describe()
        return f"{self.interface} {self.channel}"

    def as_dict(self) -> dict[str, object]:
        return {
            "interface": self.interface, "channel": self.channel, "link": self.link_text,
            "bitrate": self.link.bitrate if self.link is not None else None,
            "receive_buffer_requested": self.receive_buffer_requested,
            "receive_buffer_granted": self.receive_buffer_granted,
            "receive_buffer_forced": self.receive_buffer_forced,
            "txqueuelen": self.txqueuelen, "warnings": list(self.warnings),
        }


def open_bus(cfg: BusConfig, **extra: object) -> tuple[can.BusABC, BusInfo]:
    """A python-can bus for `cfg` with the socket options applied. Extra keyword arguments go to
    `can.Bus` (e.g. receive_own_messages for tests)."""
    kwargs: dict[str, object] = {"interface": cfg.interface, "channel": cfg.channel}
    if cfg.interface not in ("virtual", "socketcan"):
        kwargs["bitrate"] = cfg.bitrate
    kwargs.update(extra)
    warnings: list[str] = []
    link = None
    if cfg.interface == "socketcan":
        try:
            link = check_link(cfg)
        except LinkError as exc:
            if exc.errno in (errno.ENODEV, errno.EINVAL):
                raise BusError(f"{exc.strerror or exc}") from None
            # netlink itself unavailable (a sandbox): the bus opens unchecked, with a warning
            warnings.append(f"{cfg.channel}: link state not checked ({exc.strerror or exc})")
    where = f"interface={cfg.interface!r} channel={cfg.channel!r}"
    notes = _CanLogNotes()
    bus: can.BusABC
    try:
        with notes:
            if cfg.interface == "socketcan":
                # python-can's SocketCAN bus with a cheaper per-frame send/recv (socketcan_fast.py)
                extra_kwargs = {k: v for k, v in kwargs.items() if k not in ("interface", "channel")}
                bus = FastSocketcanBus(channel=cfg.channel, **extra_kwargs)
            else:
                bus = can.Bus(**kwargs)  # type: ignore[arg-type]
    except Exception as exc:  # noqa: BLE001 - a missing vendor library fails in any way (NameError)
        raise BusError(f"cannot open CAN bus {where}: {_why(exc)}{notes.text()}") from None
    try:
        info = _configure(bus, cfg, link, warnings)
    except Exception as exc:  # noqa: BLE001
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001, S110 - the open failed already; that is the message
            pass
        raise BusError(f"cannot set up CAN bus {where}: {_why(exc)}") from None
    return bus, info


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if isinstance(exc, (NameError, AttributeError, ImportError, TypeError)):
        # python-can's interface module broke on a missing vendor library or a bad argument
        return f"{type(exc).__name__}: {text} (is the interface's vendor library installed?)"
    return text or type(exc).__name__


class _CanLogNotes(logging.Handler):
    """Collects what python-can logs while an interface loads (e.g. "Kvaser canlib is
    unavailable."), so it becomes part of the one error line instead of lines of its own."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []
        self._logger = logging.getLogger("can")
        self._propagate = True

    def emit(self, record: logging.LogRecord) -> None:
        if record.levelno >= logging.WARNING:
            self.messages.append(" ".join(record.getMessage().split()))

    def __enter__(self) -> _CanLogNotes:
        self._propagate = self._logger.propagate
        self._logger.addHandler(self)
        self._logger.propagate = False
        return self

    def __exit__(self, *exc: object) -> None:
        self._logger.removeHandler(self)
        self._logger.propagate = self._propagate

    def text(self) -> str:
        return f" (python-can: {'; '.join(self.messages)})" if self.messages else ""


def _configure(bus: can.BusABC, cfg: BusConfig, link: LinkInfo | None, warnings: list[str]) -> BusInfo:
    info = BusInfo(cfg.interface, cfg.channel, link=link)
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket) and cfg.receive_buffer_bytes:
        info.receive_buffer_requested = cfg.receive_buffer_bytes
        info.receive_buffer_forced, info.receive_buffer_granted = set_receive_buffer(
            sock, cfg.receive_buffer_bytes)
        # Linux doubles the value for bookkeeping; less than requested means rmem_max capped it.
        if info.receive_buffer_granted < cfg.receive_buffer_bytes:
            warnings.append(
                f"SO_RCVBUF: requested {cfg.receive_buffer_bytes} B, granted {info.receive_buffer_granted} B "
                "(no CAP_NET_ADMIN and net.core.rmem_max too small: raise it with sysctl)")
    if cfg.interface == "socketcan":
        info.txqueuelen = read_txqueuelen(cfg.channel)
        if (info.txqueuelen is not None and not cfg.channel.startswith("vcan")
                and info.txqueuelen < cfg.min_txqueuelen):
            warnings.append(
                f"{cfg.channel}: txqueuelen {info.txqueuelen} < {cfg.min_txqueuelen}; raise it "
                f"(ip link set {cfg.channel} txqueuelen {cfg.min_txqueuelen}) or expect ENOBUFS")
    info.warnings = tuple(warnings)
    return info


def check_link(cfg: BusConfig) -> LinkInfo:
    """The interface's state from the kernel; BusError when it cannot carry the bus."""
    link = query_link(cfg.channel)
    if not link.up:
        why = "bus-off" if link.can_state == "bus-off" else "down"
        hint = (f"ip link set {cfg.channel} up type can bitrate {cfg.bitrate}" if not link.virtual
                else f"ip link set {cfg.channel} up")
        raise BusError(f"CAN interface {cfg.channel} is {why} (state {link.can_state or link.operstate}): "
                       f"bring it up first, e.g. {hint}")
    if link.can_state == "bus-off":
        raise BusError(f"CAN interface {cfg.channel} is bus-off: check wiring and termination, then "
                       f"ip link set {cfg.channel} type can restart")
    if link.bitrate is not None and link.bitrate != cfg.bitrate:
        raise BusError(f"CAN interface {cfg.channel} runs at {link.bitrate} bit/s, bus.toml says "
                       f"bitrate = {cfg.bitrate}: ip link set {cfg.channel} down; ip link set "
                       f"{cfg.channel} up type can bitrate {cfg.bitrate}")
    return link


def set_receive_buffer(sock: socket.socket, size: int) -> tuple[bool, int]:
    """Try SO_RCVBUFFORCE, fall back to SO_RCVBUF; -> (forced, granted size read back)."""
    forced = True
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size)
    except OSError:
        forced = False
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
        except OSError:
            pass
    return forced, sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def read_txqueuelen(channel: str) -> int | None:
    try:
        return int(Path(f"/sys/class/net/{channel}/tx_queue_len").read_text().strip())
    except (OSError, ValueError):
        return None


def drive_filters(node_ids: tuple[int, ...], with_sdo: bool = False) -> list[dict[str, object]]:
    """Acceptance filters for what the loop reads: EMCY, TPDO1, TPDO2, heartbeat (and SDO responses
    while a node is being reconfigured) of the configured nodes. Error frames are not filtered."""
    bases = [COB_EMCY, COB_TPDO1, COB_TPDO2, COB_HEARTBEAT] + ([COB_SDO_TX] if with_sdo else [])
    return [{"can_id": base + n, "can_mask": 0x7FF, "extended": False} for base in bases for n in node_ids]
