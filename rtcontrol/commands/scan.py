"""`rtcontrol scan`: commissioning on a real bus with nothing enabled and nothing written.

Listens for boot-up and heartbeat messages, probes 0x1000 by SDO upload on every node of the range,
reads 0x1000, 0x1018 and 0x6502 of each drive found, picks its profile (by 0x1018 identity, else
bus.toml's description of that node), then computes the start-up plan as a dry run: the read-only
checks are done for real (rated torque, position resolution, CST support), every SDO it would
write is listed. Only SDO uploads and no NMT command go on the bus.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from rtcontrol.commands.common import add_config_argument, config_dir

HELP = "discover the drives on a CAN bus and show each one's start-up plan (writes nothing)"

EXIT_CONFIG = 3      # rtcontrol.exitcodes.ExitCode.CONFIG
EXIT_BUS = 4         # ExitCode.BUS
EXIT_DRIVE = 5       # ExitCode.DRIVE: no drive found, or one would not start


def _node_range(text: str) -> list[int]:
    out: set[int] = set()
    for part in text.split(","):
        a, _, b = part.strip().partition("-")
        try:
            lo, hi = int(a, 0), int(b, 0) if b else int(a, 0)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected node ids like 1-127 or 1,3,5-7, got {text!r}") from None
        if not 1 <= lo <= hi <= 127:
            raise argparse.ArgumentTypeError(f"node ids must be in 1..127, got {part!r}")
        out.update(range(lo, hi + 1))
    return sorted(out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--interface", help="python-can interface, e.g. socketcan (default: bus.toml's)")
    parser.add_argument("--channel", help="bus channel, e.g. can0 (default: bus.toml's)")
    parser.add_argument("--bitrate", type=int, help="bit/s, for interfaces that set it (not socketcan)")
    parser.add_argument("--nodes", type=_node_range, default=list(range(1, 128)),
                        help="node ids to probe, e.g. 1-127 or 1,2,5-8 (default: 1-127)")
    add_config_argument(parser)
    parser.add_argument("--listen", type=float, default=0.5,
                        help="seconds to listen for boot-up/heartbeat before probing (default: %(default)s)")
    parser.add_argument("--sdo-timeout", type=float, default=0.1,
                        help="SDO probe timeout per node, s (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def run(args: argparse.Namespace) -> int:
    import can

    from rtcontrol.config import load_config_dir
    from rtcontrol.exitcodes import CommandError, ExitCode

    app = load_config_dir(config_dir(args).path)     # a ConfigError is reported by the dispatcher
    interface = args.interface or app.bus.interface
    channel = args.channel or app.bus.channel
    kwargs = {"bitrate": args.bitrate} if args.bitrate else {}
    try:
        bus = can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise CommandError(ExitCode.BUS, f"cannot open {interface} {channel}: {exc}") from None
    try:
        result = scan(bus, app, args.nodes, listen_s=args.listen, sdo_timeout_s=args.sdo_timeout)
    finally:
        bus.shutdown()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print("\n".join(format_scan(result)))
    return 0 if result["nodes"] and all(n["verdict"] == "ok" for n in result["nodes"]) else EXIT_DRIVE


def scan(bus: Any, app: Any, node_ids: list[int], *, listen_s: float = 0.5,
         sdo_timeout_s: float = 0.1) -> dict[str, Any]:
    """Discovery, identity and the dry-run plan of every node answering in `node_ids`."""
    import canopen
    from canopen.objectdictionary import ObjectDictionary

    t0 = time.monotonic()
    heard: dict[int, str] = {}
    end = time.monotonic() + listen_s
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is None:
            break
        cob = msg.arbitration_id
        if (not msg.is_extended_id and not msg.is_remote_frame and 0x701 <= cob <= 0x77F
                and len(msg.data) == 1 and cob - 0x700 in node_ids):
            heard[cob - 0x700] = "boot-up" if msg.data[0] == 0 else f"heartbeat 0x{msg.data[0] & 0x7F:02X}"
    answers = _probe(bus, sorted(set(node_ids)), max(sdo_timeout_s, 0.05))
    net = canopen.Network(bus)
    net.connect()
    found: list[dict[str, Any]] = []
    try:
        remotes = {}
        for nid in sorted(set(node_ids)):
            data = answers.get(nid)
            if data is None:
                if nid in heard:
                    found.append({"node": nid, "seen": heard[nid], "verdict": "no SDO answer",
                                  "plan": [], "checks": []})
                continue
            if data[0] == 0x80:
                code = int.from_bytes(bytes(data[4:8]), "little")
                found.append({"node": nid, "seen": heard.get(nid, "SDO"), "plan": [], "checks": [],
                              "verdict": f"0x1000 refused, abort code 0x{code:08X}"})
                continue
            remote = net.add_node(nid, ObjectDictionary())
            remote.sdo.RESPONSE_TIMEOUT = max(sdo_timeout_s, app.bus.sdo_timeout_s)
            remote.sdo.MAX_RETRIES = app.bus.sdo_retries
            remotes[nid] = remote
            found.append({"node": nid, "seen": heard.get(nid, "SDO"),
                          "device_type": int.from_bytes(bytes(data[4:8]), "little")})
        _plan_all(found, remotes, app)
    finally:
        if net.notifier is not None:         # the bus stays the caller's
            net.notifier.stop(net.NOTIFIER_SHUTDOWN_TIMEOUT)
            net.notifier = None
    return {"interface": getattr(bus, "channel_info", ""), "nodes": found,
            "duration_s": round(time.monotonic() - t0, 3)}


def _probe(bus: Any, node_ids: list[int], timeout_s: float) -> dict[int, bytes]:
    """Expedited SDO upload requests of 0x1000 to every node at once; -> node: response frame
    (an upload response or an abort). Nodes that do not answer are simply not in the result."""
    import can

    request = bytes((0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0))
    for nid in node_ids:
        bus.send(can.Message(arbitration_id=0x600 + nid, data=request, is_extended_id=False))
    out: dict[int, bytes] = {}
    end = time.monotonic() + timeout_s
    while len(out) < len(node_ids) and (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is None:
            break
        nid = msg.arbitration_id - 0x580
        if (not msg.is_extended_id and nid in node_ids and len(msg.data) == 8
                and bytes(msg.data[1:4]) == b"\x00\x10\x00" and (msg.data[0] & 0xE0 == 0x40
                                                              or msg.data[0] == 0x80)):
            out[nid] = bytes(msg.data)
    return out


def _read(remote: Any, index: int, sub: int, size: int = 4) -> int | None:
    from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

    try:
        data = remote.sdo.upload(index, sub)
    except (SdoAbortedError, SdoCommunicationError):
        return None
    signed = False
    return int.from_bytes(bytes(data[:size]).ljust(size, b"\0"), "little", signed=signed)


def _plan_all(found: list[dict[str, Any]], remotes: dict[int, Any], app: Any) -> None:
    from rtcontrol.core.validate import ConfigError
    from rtcontrol.drivers.config import eds_path
    from rtcontrol.drivers.master import _import_od
    from rtcontrol.drivers.profile import load_profile, match_profile
    from rtcontrol.drivers.startup_plan import (
        CST_BIT,
        DEVICE_PROFILE_402,
        PlanError,
        build_plan,
        check_eds,
        read_key,
        required_reads,
        sync_counter_for,
    )

    cfg = app.bus
    search = Path(cfg.source).parent if cfg.source else None
    ready: list[tuple[dict[str, Any], Any, Any]] = []
    for entry in found:
        nid = entry["node"]
        remote = remotes.get(nid)
        if remote is None:
            continue
        vendor = _read(remote, 0x1018, 1)
        product = _read(remote, 0x1018, 2)
        entry["identity"] = {"vendor_id": vendor, "product_code": product,
                             "revision": _read(remote, 0x1018, 3), "serial": _read(remote, 0x1018, 4)}
        modes = _read(remote, 0x6502, 0)
        entry["supported_modes"] = modes
        entry["cst"] = bool(modes is not None and modes & CST_BIT)
        if entry["device_type"] & 0xFFFF != DEVICE_PROFILE_402:
            entry["verdict"] = f"device profile {entry['device_type'] & 0xFFFF} is not CiA 402"
            continue
        configured = nid in cfg.node_ids
        profile = match_profile(vendor or 0, product or 0, search)
        how = "0x1018 identity"
        eds = profile.eds if profile is not None else None
        if configured:
            named = load_profile(cfg.drive(nid).profile, search)
            if profile is None or named.name == profile.name:
                profile, how, eds = named, "bus.toml", eds_path(cfg, nid)
            else:
                entry["note"] = (f"bus.toml names profile {named.name}; the identity matches "
                                 f"{profile.name}: fix bus.toml [drives] before start-up")
        if profile is None or eds is None:
            entry["verdict"] = "no drive profile matches this identity (add one: docs/drives.md)"
            continue
        entry["profile"] = profile.name
        entry["profile_from"] = how
        entry["eds"] = str(eds)
        try:
            od = _import_od(eds, nid)
            check_eds(nid, od, profile)
        except (PlanError, ConfigError) as exc:
            entry["verdict"] = f"refused: {exc}"
            continue
        ready.append((entry, od, profile))
    counter = sync_counter_for([r[1] for r in ready], [r[2] for r in ready], cfg) if ready else 0
    for entry, od, profile in ready:
        nid = entry["node"]
        remote = remotes[nid]
        readings = {}
        for index, sub, kind in required_reads(od, profile):
            readings[read_key(index, sub)] = _read(remote, index, sub, int(kind[1:]) // 8)
        index_in_robot = cfg.node_ids.index(nid) if nid in cfg.node_ids else 0
        try:
            plan = build_plan(nid, index_in_robot, od, profile, cfg, app.robot, readings, counter)
        except PlanError as exc:
            entry["verdict"] = f"refused: {exc}"
            continue
        entry.update(plan.as_dict())
        entry["sdo_writes_planned"] = len(plan.writes)
        entry["lines"] = plan.lines()
        entry["verdict"] = "ok"
    for entry in found:
        if entry.get("verdict") is None:
            entry["verdict"] = "not planned"


def format_scan(result: dict[str, Any]) -> list[str]:
    nodes = result["nodes"]
    out = [f"scan: {len(nodes)} node(s) found in {result['duration_s']:g} s"]
    for n in nodes:
        ident = n.get("identity") or {}
        head = f"node {n['node']} ({n.get('seen', '?')})"
        if "device_type" in n:
            head += f": 0x1000 = 0x{n['device_type']:08X}"
        if ident:
            head += (f", vendor 0x{(ident.get('vendor_id') or 0):08X}, product "
                     f"0x{(ident.get('product_code') or 0):08X}")
        if n.get("supported_modes") is not None:
            head += f", 0x6502 = 0x{n['supported_modes']:08X} (CST {'yes' if n.get('cst') else 'no'})"
        out.append(head)
        if n.get("profile"):
            out.append(f"  profile {n['profile']} (by {n.get('profile_from')}), EDS {n.get('eds')}")
        if n.get("note"):
            out.append(f"  note: {n['note']}")
        for line in n.get("lines", [])[1:]:
            out.append("  " + line)
        out.append(f"  verdict: {n['verdict']}")
    return out
