"""Foxglove view of the log: scene channels, readable fields, the shipped layout, replay --scene, live.

Everything is decoded by independent decoders: mcap's reader, protobuf messages built from the
FileDescriptorSet stored in the file (google.protobuf, not foxglove-sdk), mcap-ros2-support for
CDR, json. The arm geometry is checked against inverse kinematics computed here in the tangent
half-angle form of robot.md 4 from robot.toml's numbers (the code uses the law of cosines).
"""

from __future__ import annotations

import base64
import contextlib
import json
import math
import re
import struct
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from test_integration import APP, CONFIGS, run

from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.scene import Trail, robot_picture
from rtcontrol.runtime import log_schema as ls
from rtcontrol.runtime.events import State
from rtcontrol.runtime.tick import Command
from rtcontrol.system import System

LAYOUT = CONFIGS / "foxglove/rtcontrol-layout.json"
TRAJ = CONFIGS / "trajectories/line_arc.toml"


# --- independent decoding -----------------------------------------------------------------------

def protobuf_class(schema_data: bytes, name: str):  # noqa: ANN201
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def read_channels(path: Path, json_meta: bool = True) -> tuple[dict[str, list], dict[str, dict], set[str]]:
    """topic -> [(message, decoded)], metadata (values JSON-decoded: log version 2), channel topics."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        topics = {ch.topic for ch in summary.channels.values()}
        classes = {}
        for sid, sch in summary.schemas.items():
            if sch.encoding == "protobuf":
                classes[sid] = protobuf_class(sch.data, sch.name)
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "protobuf":
                dec = classes[schema.id].FromString(message.data)
            elif channel.message_encoding == "json":
                dec = json.loads(message.data)
            else:
                continue
            out.setdefault(channel.topic, []).append((message, dec))
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        cdr = ["/estimate", "/truth", "/cycle"]
        for _s, channel, message, dec in reader.iter_decoded_messages(topics=cdr):
            out.setdefault(channel.topic, []).append((message, dec))
        meta = {m.name: {k: json.loads(v) if json_meta else v for k, v in m.metadata.items()}
                for m in reader.iter_metadata()}
    return out, meta, topics


class IndependentIK:
    """Elbow points from robot.toml's numbers: tangent half-angle form of robot.md 4,
    q = 2 atan((-S + sigma sqrt(S^2 + Q^2 - P^2)) / (P - Q))."""

    def __init__(self, robot_toml: str) -> None:
        g = tomllib.loads(robot_toml)["geometry"]
        self.A = np.array(g["drive_axes"], float)
        self.l1 = np.broadcast_to(np.asarray(g["proximal_length"], float), (4,))
        self.l2 = np.broadcast_to(np.asarray(g["distal_length"], float), (4,))
        ang = np.radians(np.asarray(g["attachment_angles_deg"], float))
        self.b = g["platform_radius"] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        self.sigma = np.asarray(g["working_mode"], float)

    def attachments(self, x: float, y: float, psi: float) -> np.ndarray:
        R = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
        return np.array([x, y]) + self.b @ R.T

    def elbows(self, x: float, y: float, psi: float) -> np.ndarray:
        d = self.attachments(x, y, psi) - self.A
        P = (d ** 2).sum(axis=1) + self.l1 ** 2 - self.l2 ** 2
        Q = -2 * self.l1 * d[:, 0]
        S = -2 * self.l1 * d[:, 1]
        q = 2 * np.arctan((-S + self.sigma * np.sqrt(S ** 2 + Q ** 2 - P ** 2)) / (P - Q))
        return self.A + self.l1[:, None] * np.stack([np.cos(q), np.sin(q)], axis=1)


def entity(update, eid: str):  # noqa: ANN001, ANN201
    (e,) = [e for e in update.entities if e.id == eid]
    return e


def line_points(prim) -> np.ndarray:  # noqa: ANN001
    return np.array([[p.x, p.y] for p in prim.points])


def message_topics(layout: dict) -> set[str]:
    """Every topic a Foxglove layout refers to (message paths `/topic.field[...]`, topic keys)."""
    found: set[str] = set()

    def topic_of(path: str) -> str:
        m = re.match(r"^(/[^.\[{]*)", path)
        assert m, path
        return m.group(1)

    def walk(node: object) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if k in ("value", "topicPath", "topicToRender") and isinstance(v, str) and v.startswith("/"):
                    found.add(topic_of(v))
                elif k == "topics" and isinstance(v, dict):
                    found.update(t for t in v if t.startswith("/"))
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(layout["configById"])
    return found


# --- a lockstep demo log ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def demo_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    recs, _system = run(d, trajectory=TRAJ)
    (f,) = sorted(d.glob("*.mcap"))
    return f, recs


def test_scene_channels_decode_and_arms_match_ik_of_the_estimate(demo_log):
    path, recs = demo_log
    msgs, meta, topics = read_channels(path)
    assert {"/scene", "/scene/path", "/status"} <= topics
    ik = IndependentIK(meta["config"]["robot.toml"])
    est = {int(d.cycle): np.array(d.x_est) for _m, d in msgs["/estimate"]}
    truth = {int(d.cycle): np.array(d.x_true) for _m, d in msgs["/truth"]}
    scene = msgs["/scene"]
    # decimated on the loop clock: ~scene_hz per second of loop time
    loop_s = (int(recs["t_ns"][-1]) - int(recs["t_ns"][0])) / 1e9
    hz = meta["rtcontrol"]["scene_hz"]
    assert abs(len(scene) - loop_s * hz) <= 2
    checked = 0
    for message, upd in scene:
        cycle = int(dict((kv.key, kv.value) for kv in entity(upd, "estimate").metadata)["cycle"])
        assert message.sequence == cycle
        x = est[cycle]
        frame = entity(upd, "frame")
        assert len(frame.cylinders) == 4
        axes = np.array([[c.pose.position.x, c.pose.position.y] for c in frame.cylinders])
        np.testing.assert_allclose(axes, ik.A, atol=1e-12)
        e = entity(upd, "estimate")
        if not np.isfinite(x).all():
            assert not e.lines
            continue
        prox, dist, plat = e.lines
        p = line_points(prox).reshape(4, 2, 2)       # (A_i, B_i) per leg
        dd = line_points(dist).reshape(4, 2, 2)      # (B_i, C_i)
        np.testing.assert_allclose(p[:, 0], ik.A, atol=1e-12)
        np.testing.assert_allclose(p[:, 1], ik.elbows(*x), atol=1e-9)
        np.testing.assert_allclose(dd[:, 0], ik.elbows(*x), atol=1e-9)
        np.testing.assert_allclose(dd[:, 1], ik.attachments(*x), atol=1e-12)
        np.testing.assert_allclose(line_points(plat), ik.attachments(*x), atol=1e-12)
        (arrow,) = e.arrows
        o = arrow.pose.orientation
        assert math.atan2(2 * o.w * o.z, 1 - 2 * o.z ** 2) == pytest.approx(x[2], abs=1e-12)
        # the emulator's true pose, drawn apart in another colour
        t = entity(upd, "truth")
        np.testing.assert_allclose(line_points(t.lines[0]).reshape(4, 2, 2)[:, 1], ik.elbows(*truth[cycle]),
                                   atol=1e-9)
        assert (t.lines[0].color.r, t.lines[0].color.g) != (prox.color.r, prox.color.g)
        checked += 1
    assert checked > 0.8 * len(scene)
    # the reference path: a line strip of x_ref while a trajectory ran, growing
    paths = [entity(u, "path") for _m, u in msgs["/scene/path"]]
    last = line_points(paths[-1].lines[0])
    moving = recs[recs["traj_phase"] > 0]
    assert len(last) > 50
    d = np.linalg.norm(moving["x_ref"][:, None, :2] - last[None, :, :], axis=2).min(axis=0)
    assert d.max() < 1e-9                              # every path point is a logged x_ref
    assert [len(p.lines[0].points) if p.lines else 0 for p in paths] == sorted(
        len(p.lines[0].points) if p.lines else 0 for p in paths)


def test_status_names_and_constants_match_the_numbers(demo_log):
    path, recs = demo_log
    msgs, meta, _topics = read_channels(path)
    by_cycle = {int(r["cycle"]): r for r in recs}
    status = [s for _m, s in msgs["/status"]]
    # a message at every change: consecutive records that differ in state have a status at the later one
    changes = np.flatnonzero(np.diff(recs["state"].astype(int))) + 1
    seen = {s["cycle"] for s in status}
    assert {int(recs["cycle"][i]) for i in changes} <= seen
    for s in status:
        r = by_cycle[s["cycle"]]
        assert s["state"] == State(int(r["state"])).name
        assert s["command"] == Command(int(r["command"])).name
    # the schema carries the names as ros2msg constants, which mcap_ros2 parses
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        schemas = {s.name: s.data.decode() for s in reader.get_summary().schemas.values()
                   if s.encoding == "ros2msg"}
    cycle_schema = schemas["rtcontrol_msgs/msg/Cycle"]
    for st_ in State:
        assert f"uint8 STATE_{st_.name}={int(st_)}" in cycle_schema
    assert "uint8 DRIVE_STATE_OPERATION_ENABLED=5" in schemas["rtcontrol_msgs/msg/Drives"]
    assert "uint8 TRAJ_PHASE_TRAJECTORY=2" in schemas["rtcontrol_msgs/msg/Reference"]


def test_lockstep_log_time_follows_the_loop_clock(demo_log):
    path, recs = demo_log
    msgs, meta, _topics = read_channels(path)
    assert meta["rtcontrol"]["lockstep"] is True and meta["rtcontrol"]["log_version"] == ls.LOG_VERSION
    span_log = msgs["/cycle"][-1][0].log_time - msgs["/cycle"][0][0].log_time
    assert span_log == int(recs["t_ns"][-1]) - int(recs["t_ns"][0])
    first = msgs["/cycle"][0][0]
    for m, _d in msgs["/scene"]:
        assert m.log_time - m.publish_time == first.log_time - first.publish_time


def test_layout_parses_and_names_only_channels_the_log_has(demo_log):
    path, _recs = demo_log
    layout = json.loads(LAYOUT.read_text())
    used = message_topics(layout)
    _msgs, _meta, topics = read_channels(path)
    assert used and used <= topics, used - topics
    kinds = {k.split("!")[0] for k in layout["configById"]}
    assert {"3D", "Plot", "StateTransitions", "RosOut"} <= kinds

    def leaves(node: object) -> set[str]:
        return {node} if isinstance(node, str) else leaves(node["first"]) | leaves(node["second"])

    assert leaves(layout["layout"]) == set(layout["configById"])


def test_replay_adds_the_scene_to_an_older_log(demo_log, tmp_path):
    """A version-1 style log (metadata as plain strings, no scene channels) gets the same scene
    the writer makes."""
    from mcap.writer import Writer

    from rtcontrol.runtime.scene_replay import add_scene

    path, _recs = demo_log
    old = tmp_path / "old.mcap"
    with open(path, "rb") as f, open(old, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(g)
        w.start()
        ids = {}
        for cid, ch in summary.channels.items():
            if ch.topic.startswith("/scene") or ch.topic == "/status":
                continue
            sch = summary.schemas[ch.schema_id]
            ids[cid] = w.register_channel(ch.topic, ch.message_encoding,
                                          w.register_schema(sch.name, sch.encoding, sch.data))
        for m in reader.iter_metadata():
            d = {k: json.loads(v) for k, v in m.metadata.items()}
            d.pop("log_version", None)
            w.add_metadata(m.name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in d.items()})
        for _s, ch, msg in reader.iter_messages():
            if ch.id in ids:
                w.add_message(ids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    out = tmp_path / "with-scene.mcap"
    rep = add_scene(old, out)
    assert rep.scene > 0 and not rep.cut_short
    new, _meta, _t = read_channels(out, json_meta=False)
    orig, _meta2, _t2 = read_channels(path)
    for topic in ("/scene", "/scene/path", "/status"):
        assert [m.data for m, _ in new[topic]] == [m.data for m, _ in orig[topic]], topic
        assert [m.log_time for m, _ in new[topic]] == [m.log_time for m, _ in orig[topic]], topic
    assert len(new["/cycle"]) == len(orig["/cycle"])


# --- pure geometry --------------------------------------------------------------------------

KIN = Kinematics(APP.robot)
LIM = APP.robot.limits


@settings(max_examples=200, deadline=None)
@given(st.floats(*LIM.x), st.floats(*LIM.y), st.floats(*LIM.psi))
def test_robot_picture_closes_every_leg(x, y, psi):
    pic = robot_picture(KIN, (x, y, psi))
    assert pic is not None
    p = APP.robot
    for i, ((a, b), (b2, c)) in enumerate(zip(pic.arms()[0::2], pic.arms()[1::2], strict=True)):
        assert b == b2
        assert math.dist(a, b) == pytest.approx(p.l1[i], abs=1e-12)
        assert math.dist(b, c) == pytest.approx(p.l2[i], abs=1e-9)
    (hx, hy), (tx, ty) = pic.heading
    assert math.atan2(ty - hy, tx - hx) == pytest.approx(psi, abs=1e-12)


def test_robot_picture_of_an_unassemblable_pose_is_none():
    assert robot_picture(KIN, (float("nan"), 0.0, 0.0)) is None
    assert robot_picture(KIN, (5.0, 0.0, 0.0)) is None


@given(st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), max_size=300),
       st.floats(1e-4, 0.1), st.integers(2, 50))
def test_trail_keeps_spacing_and_bound(points, spacing, max_points):
    t = Trail(spacing, max_points)
    for x, y in points:
        t.add(x, y)
    assert len(t.points) <= max_points
    for a, b in zip(t.points, t.points[1:], strict=False):
        assert math.dist(a, b) >= spacing


# --- live ---------------------------------------------------------------------------------------

class FoxgloveClient:
    """A foxglove.websocket.v1 client over `websockets` (sync API): subscribe, collect messages."""

    def __init__(self, ws) -> None:  # noqa: ANN001
        self.ws = ws
        assert ws.subprotocol == "foxglove.websocket.v1"
        self.channels: dict[str, dict] = {}
        self.received: dict[str, list[tuple[int, bytes]]] = {}
        self.sub_topic: dict[int, str] = {}

    def wait_channels(self, topics: set[str], timeout: float = 20.0) -> None:
        end = time.monotonic() + timeout
        while not topics <= set(self.channels):
            assert time.monotonic() < end, f"not advertised: {topics - set(self.channels)}"
            self._handle(self.ws.recv(timeout=max(0.1, end - time.monotonic())))

    def _handle(self, frame: str | bytes) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get("op") == "advertise":
                for ch in msg["channels"]:
                    self.channels[ch["topic"]] = ch
        elif frame[0] == 0x01:
            sub, ts = struct.unpack_from("<IQ", frame, 1)
            self.received.setdefault(self.sub_topic[sub], []).append((ts, bytes(frame[13:])))

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        for i, t in enumerate(topics, start=1):
            self.sub_topic[i] = t
            subs.append({"id": i, "channelId": self.channels[t]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def collect(self, want: dict[str, int], stop: threading.Event, timeout: float = 120.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not stop.is_set():
            if all(len(self.received.get(t, ())) >= n for t, n in want.items()):
                return
            try:
                self._handle(self.ws.recv(timeout=0.5))
            except TimeoutError:
                pass



def test_live_client_receives_scene_and_estimate_during_a_lockstep_demo(tmp_path, demo_log):
    n = 20
    stack = contextlib.ExitStack()
    from websockets.sync.client import connect

    system = System(APP, emulator=True, lockstep=True, log_dir=tmp_path, live="127.0.0.1:0")
    system.start()
    stop = threading.Event()
    try:
        assert system.recorder is not None and system.recorder.live_address
        ws = connect(f"ws://{system.recorder.live_address}", subprotocols=["foxglove.websocket.v1"],
                     open_timeout=10)
        stack.enter_context(ws)
        client = FoxgloveClient(ws)
        client.wait_channels({"/scene", "/estimate", "/events", "/status"})
        client.subscribe(["/scene", "/estimate"])
        collector = threading.Thread(target=client.collect, args=({"/scene": n, "/estimate": n}, stop))
        collector.start()
        end = time.monotonic() + 60
        while not (system.loop.io.cycle > 3 and all(math.isfinite(v) for v in system.loop.io.x_est)):
            assert time.monotonic() < end
            time.sleep(0.01)
        traj = system.load_trajectory(TRAJ)
        assert system.loop.submit(Command.ENABLE, timeout=30)[0]
        while system.loop.io.state != State.HOLDING:
            assert time.monotonic() < end
            time.sleep(0.01)
        assert system.loop.submit(Command.LOAD, traj, timeout=30)[0]
        assert system.loop.submit(Command.START, system.start_arg(), timeout=30)[0]
        collector.join(120)
        assert not collector.is_alive()
    finally:
        stop.set()
        problems = system.shutdown()
        stack.close()
    assert not problems, problems
    got = client.received
    assert len(got["/scene"]) >= n and len(got["/estimate"]) >= n
    sch = client.channels["/scene"]
    assert sch["schemaEncoding"] == "protobuf" and sch["encoding"] == "protobuf"
    cls = protobuf_class(base64.b64decode(sch["schema"]), sch["schemaName"])
    est_ch = client.channels["/estimate"]
    decode = DecoderFactory().decoder_for("cdr", Schema(id=1, name=est_ch["schemaName"], encoding="ros2msg",
                                                        data=est_ch["schema"].encode()))
    assert decode is not None
    kin = IndependentIK(APP.texts["robot.toml"])
    for _ts, data in got["/scene"][:n]:
        upd = cls.FromString(data)
        assert {e.id for e in upd.entities} >= {"frame", "estimate", "reference", "truth"}
    for _ts, data in got["/estimate"][:n]:
        d = decode(data)
        assert len(d.x_est) == 3 and d.cycle > 0
        if np.isfinite(d.x_est).all():
            assert kin.elbows(*d.x_est).shape == (4, 2)
    # with the client connected, as without (demo_log): no overrun, no drop
    (f,) = sorted(tmp_path.glob("*.mcap"))
    for log in (f, demo_log[0]):
        msgs, _meta, _t = read_channels(log)
        assert max(d.overruns for _m, d in msgs["/cycle"]) == 0
        assert max(d.skipped for _m, d in msgs["/cycle"]) == 0
        stats = msgs["/log_stats"][-1][1]
        assert stats["dropped"] == 0 and stats["events_dropped"] == 0 and stats["disk_dropped"] == 0


@pytest.mark.parametrize("text, want", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                        ("localhost:0", ("localhost", 0)), ("[::1]:8765", ("::1", 8765)),
                                        ("robot-pc.lan:8765", ("robot-pc.lan", 8765))])
def test_live_address_parses(text, want):
    from rtcontrol.runtime.live import parse_address

    assert parse_address(text) == want


@pytest.mark.parametrize("text", ["", "x", "70000", "-1", "::1:8765", "a b:1", "host:", "1.2.3.4:port"])
def test_live_address_refuses_garbage_with_one_line(text):
    from rtcontrol.core.validate import ConfigError
    from rtcontrol.runtime.live import LiveError, parse_address

    with pytest.raises(LiveError) as err:
        parse_address(text)
    assert "\n" not in str(err.value)
    with pytest.raises(ConfigError):
        System(APP, emulator=True, lockstep=True, live=text)


def test_live_port_in_use_stops_start_up_and_leaves_no_log(tmp_path):
    import socket

    from rtcontrol.core.validate import ConfigError

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        system = System(APP, emulator=True, lockstep=True, log_dir=tmp_path, live=f"127.0.0.1:{port}")
        with pytest.raises(ConfigError) as err:
            system.start()
        system.shutdown()
    assert "address already in use" in str(err.value) and "\n" not in str(err.value)
    assert not list(tmp_path.glob("*.mcap"))
