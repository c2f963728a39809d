"""The state and bitrate of a network interface, read from the kernel over rtnetlink.

One RTM_GETLINK request for one interface name and one reply: the interface flags (up, lower up),
the operational state, the link kind ("can" for a controller, "vcan" / "vxcan" for virtual ones)
and, for a CAN controller, its bit timing (the bitrate actually programmed, which `ip -details
link show` prints), its CAN state (error-active ... bus-off, stopped) and error counters. The
stdlib socket module is enough for this one query (struct layouts from linux/rtnetlink.h,
linux/if_link.h and linux/can/netlink.h); a netlink library would add a dependency to the service
for some sixty lines.
"""

from __future__ import annotations

import errno
import os
import socket
import struct
from dataclasses import dataclass, field

NETLINK_ROUTE = 0
RTM_NEWLINK, RTM_GETLINK = 16, 18
NLMSG_ERROR = 2
NLM_F_REQUEST = 0x1
IFLA_IFNAME, IFLA_TXQLEN, IFLA_OPERSTATE, IFLA_LINKINFO = 3, 13, 16, 18
IFLA_INFO_KIND, IFLA_INFO_DATA = 1, 2
IFLA_CAN_BITTIMING, IFLA_CAN_STATE, IFLA_CAN_RESTART_MS, IFLA_CAN_BERR_COUNTER = 1, 4, 6, 8
IFF_UP, IFF_RUNNING, IFF_LOWER_UP = 0x1, 0x40, 0x10000
NLA_TYPE_MASK = 0x3FFF          # without NLA_F_NESTED / NLA_F_NET_BYTEORDER

NLMSGHDR = struct.Struct("=IHHII")        # len, type, flags, seq, pid
IFINFOMSG = struct.Struct("=BxHiII")      # family, type, index, flags, change
RTATTR = struct.Struct("=HH")             # len, type

OPERSTATES = ("unknown", "notpresent", "down", "lowerlayerdown", "testing", "dormant", "up")
CAN_STATES = ("error-active", "error-warning", "error-passive", "bus-off", "stopped", "sleeping")
VIRTUAL_KINDS = ("vcan", "vxcan")


class LinkError(OSError):
    """The interface does not exist, or the kernel's answer could not be read."""


@dataclass(frozen=True)
class LinkInfo:
    name: str
    index: int
    flags: int
    operstate: str
    kind: str                       # "" when the driver reports none (e.g. lo)
    txqueuelen: int | None = None
    bitrate: int | None = None      # bit/s; None when the link has no bit timing (virtual)
    sample_point: float | None = None   # fraction of the bit time
    can_state: str | None = None
    restart_ms: int | None = None
    error_counters: tuple[int, int] | None = None   # (tx, rx)
    attributes: dict[int, bytes] = field(default_factory=dict, repr=False, compare=False)

    @property
    def up(self) -> bool:
        return bool(self.flags & IFF_UP) and bool(self.flags & (IFF_LOWER_UP | IFF_RUNNING)) \
            and self.can_state != "stopped"

    @property
    def virtual(self) -> bool:
        return self.kind in VIRTUAL_KINDS

    def describe(self) -> str:
        """One line for STATUS and the log, e.g. 'can0 up, can 1000 kbit/s, error-active'."""
        parts = [f"{self.name} {'up' if self.up else 'down'}"]
        if self.virtual:
            parts.append(f"{self.kind} (virtual: no bitrate)")
        elif self.bitrate:
            parts.append(f"{self.kind or 'link'} {self.bitrate / 1000:g} kbit/s")
        else:
            parts.append(f"{self.kind or 'link'} (no bitrate reported)")
        if self.can_state is not None:
            parts.append(self.can_state)
        return ", ".join(parts)

    def as_dict(self) -> dict[str, object]:
        return {"name": self.name, "up": self.up, "operstate": self.operstate, "kind": self.kind,
                "bitrate": self.bitrate, "sample_point": self.sample_point,
                "can_state": self.can_state, "restart_ms": self.restart_ms,
                "error_counters": list(self.error_counters) if self.error_counters else None,
                "txqueuelen": self.txqueuelen}


def _attrs(data: bytes) -> dict[int, bytes]:
    out: dict[int, bytes] = {}
    off = 0
    while off + RTATTR.size <= len(data):
        length, kind = RTATTR.unpack_from(data, off)
        if length < RTATTR.size or off + length > len(data):
            break
        out[kind & NLA_TYPE_MASK] = data[off + RTATTR.size: off + length]
        off += (length + 3) & ~3
    return out


def _u32(raw: bytes | None) -> int | None:
    return struct.unpack_from("=I", raw)[0] if raw is not None and len(raw) >= 4 else None


def _string(raw: bytes | None) -> str:
    return raw.split(b"\0", 1)[0].decode("ascii", "replace") if raw else ""


def request(name: str, seq: int = 1) -> bytes:
    """The RTM_GETLINK message asking for interface `name`."""
    ifname = name.encode() + b"\0"
    attr = RTATTR.pack(RTATTR.size + len(ifname), IFLA_IFNAME) + ifname
    attr += b"\0" * (-len(attr) % 4)
    body = IFINFOMSG.pack(socket.AF_UNSPEC, 0, 0, 0, 0) + attr
    return NLMSGHDR.pack(NLMSGHDR.size + len(body), RTM_GETLINK, NLM_F_REQUEST, seq, 0) + body


def parse_reply(data: bytes, name: str = "") -> LinkInfo:
    """The LinkInfo in a kernel reply (RTM_NEWLINK), or LinkError for NLMSG_ERROR / garbage."""
    if len(data) < NLMSGHDR.size:
        raise LinkError(errno.EIO, f"{name}: short netlink reply ({len(data)} bytes)")
    length, kind, _, _, _ = NLMSGHDR.unpack_from(data)
    msg = data[NLMSGHDR.size: min(length, len(data))]
    if kind == NLMSG_ERROR:
        code = -struct.unpack_from("=i", msg)[0] if len(msg) >= 4 else errno.EIO
        if code == errno.ENODEV:
            raise LinkError(code, f"{name}: no such network interface")
        raise LinkError(code, f"{name}: netlink: {os.strerror(code)}")
    if kind != RTM_NEWLINK or len(msg) < IFINFOMSG.size:
        raise LinkError(errno.EIO, f"{name}: unexpected netlink reply (type {kind})")
    _, _, index, flags, _ = IFINFOMSG.unpack_from(msg)
    attrs = _attrs(msg[IFINFOMSG.size:])
    oper = (attrs.get(IFLA_OPERSTATE) or b"\0")[0]
    linkinfo = _attrs(attrs.get(IFLA_LINKINFO, b""))
    kind_name = _string(linkinfo.get(IFLA_INFO_KIND))
    can = _attrs(linkinfo.get(IFLA_INFO_DATA, b"")) if kind_name == "can" else {}
    bitrate = sample_point = None
    timing = can.get(IFLA_CAN_BITTIMING)
    if timing is not None and len(timing) >= 8:
        bitrate_raw, sp = struct.unpack_from("=II", timing)
        bitrate = bitrate_raw or None
        sample_point = sp / 1000.0 if sp else None
    state = _u32(can.get(IFLA_CAN_STATE))
    berr = can.get(IFLA_CAN_BERR_COUNTER)
    return LinkInfo(
        name=_string(attrs.get(IFLA_IFNAME)) or name, index=index, flags=flags,
        operstate=OPERSTATES[oper] if oper < len(OPERSTATES) else str(oper), kind=kind_name,
        txqueuelen=_u32(attrs.get(IFLA_TXQLEN)), bitrate=bitrate, sample_point=sample_point,
        can_state=(CAN_STATES[state] if state < len(CAN_STATES) else str(state)) if state is not None
        else None,
        restart_ms=_u32(can.get(IFLA_CAN_RESTART_MS)),
        error_counters=struct.unpack_from("=HH", berr) if berr is not None and len(berr) >= 4 else None,
        attributes=attrs)


def query_link(name: str, timeout: float = 1.0) -> LinkInfo:
    """Ask the kernel about interface `name`; LinkError when it does not exist or netlink fails."""
    if not name or len(name) >= 16 or "/" in name or "\0" in name:
        raise LinkError(errno.EINVAL, f"{name!r}: not a network interface name")
    try:
        sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_ROUTE)
    except OSError as exc:
        raise LinkError(exc.errno or errno.EIO, f"{name}: netlink socket: {exc.strerror or exc}") from None
    with sock:
        sock.settimeout(timeout)
        try:
            sock.bind((0, 0))
            sock.send(request(name))
            data = sock.recv(65536)
        except OSError as exc:
            raise LinkError(exc.errno or errno.EIO, f"{name}: netlink: {exc.strerror or exc}") from None
    return parse_reply(data, name)
