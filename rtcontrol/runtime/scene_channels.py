"""Foxglove scene channels of the log: the robot drawn from the logged records.

`SceneSource` takes batches of records (the writer's, or replay's for an older log), picks one
record per scene period (`hz`, on the loop clock), and returns ready messages:

- `/scene` (`foxglove.SceneUpdate`, protobuf): entity `frame` (frame outline, drive axes,
  workspace box), `estimate` (the eight arms from the inverse kinematics of x_est, elbows,
  platform, heading arrow), `reference` (x_ref as a point and heading), and, where the record
  has it, `truth` (the emulator's true pose, same drawing in another colour);
- `/scene/path` (`foxglove.SceneUpdate`): the reference path so far as a line strip (entity
  `path`), at most `path_hz` and only when it changed, and again at the start of every file;
- `/status` (JSON): the enum fields by name, at the scene rate and at every cycle where one changes.

Geometry is `rtcontrol.core.scene`; encoding is foxglove-sdk's generated protobuf messages
(`foxglove.messages`), whose schemas (FileDescriptorSets) go into the file, so any protobuf
decoder reads the channels.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics
from rtcontrol.core.scene import RobotPicture, StaticScene, Trail, heading_length, robot_picture, static_scene
from rtcontrol.runtime import log_schema as ls

SCENE_TOPIC = "/scene"
PATH_TOPIC = "/scene/path"
FRAME_ID = "base"          # the robot's base frame: origin at the frame centre, z up, plane z = 0
DEFAULT_HZ = 30.0

# RGBA
COLOR_FRAME = (0.45, 0.45, 0.50, 1.0)
COLOR_WORKSPACE = (0.60, 0.60, 0.65, 0.7)
COLOR_AXIS = (0.15, 0.15, 0.18, 1.0)
COLOR_ESTIMATE = (0.12, 0.47, 0.90, 1.0)
COLOR_TRUTH = (1.00, 0.55, 0.05, 0.9)
COLOR_REFERENCE = (0.10, 0.70, 0.30, 1.0)

# heights above the plane so that overlapping parts stay visible in 3D
Z_PROXIMAL, Z_DISTAL, Z_PLATFORM, Z_TRUTH_LIFT = 0.0, 0.006, 0.012, 0.003


@dataclass(frozen=True)
class SceneMessage:
    topic: str
    index: int             # row of the batch it belongs to (log time and cycle of that record)
    data: bytes


def _fg():  # type: ignore[no-untyped-def]
    import foxglove.messages as fm  # noqa: PLC0415 - optional heavy import, writer side only

    return fm


def schemas() -> dict[str, tuple[str, str, bytes]]:
    """topic -> (schema name, schema encoding, schema data) of the protobuf scene channels."""
    sc = _fg().SceneUpdate.get_schema()
    return {SCENE_TOPIC: (sc.name, sc.encoding, bytes(sc.data)),
            PATH_TOPIC: (sc.name, sc.encoding, bytes(sc.data))}


class SceneSource:
    def __init__(self, params: RobotParams, hz: float = DEFAULT_HZ, path_hz: float = 1.0,
                 path_spacing: float = 0.001) -> None:
        if not hz > 0 or not path_hz > 0:
            raise ValueError("scene: hz and path_hz must be > 0")
        self.fm = _fg()
        self.params = params
        self.kin = Kinematics(params)
        self.static: StaticScene = static_scene(params)
        self.heading = heading_length(params)
        self.period_ns = max(1, int(round(1e9 / hz)))
        self.path_period_ns = max(1, int(round(1e9 / path_hz)))
        self.last_bucket: int | None = None
        self.trail = Trail(spacing=path_spacing)
        self.path_sent = -1
        self.next_path_ns: int | None = None
        self.phase = 0
        self.status_key: tuple[int, ...] | None = None

    def file_started(self) -> None:
        """A new file: repeat the path at its first scene frame, so the file shows it alone."""
        self.path_sent = -1
        self.next_path_ns = None
        self.status_key = None

    # --- selection --------------------------------------------------------------------------
    def frames(self, batch: np.ndarray) -> np.ndarray:
        """Rows that start a new scene period on the loop clock (t_ns)."""
        if len(batch) == 0:
            return np.zeros(0, np.int64)
        bucket = batch["t_ns"].astype(np.int64) // self.period_ns
        prev = np.empty_like(bucket)
        prev[0] = bucket[0] - 1 if self.last_bucket is None else self.last_bucket
        prev[1:] = bucket[:-1]
        self.last_bucket = int(bucket[-1])
        return np.flatnonzero(bucket != prev)

    def _status_rows(self, batch: np.ndarray, frames: np.ndarray) -> np.ndarray:
        cols = [batch[f].reshape(len(batch), -1).astype(np.int64) for f in ls.STATUS_FIELDS]
        key = np.concatenate(cols, axis=1)
        changed = np.zeros(len(batch), bool)
        if len(batch):
            first = tuple(key[0].tolist())
            changed[0] = first != self.status_key
            changed[1:] = (key[1:] != key[:-1]).any(axis=1)
            self.status_key = tuple(key[-1].tolist())
        changed[frames] = True
        return np.flatnonzero(changed)

    def _feed_trail(self, batch: np.ndarray) -> None:
        phases = batch["traj_phase"].tolist()
        refs = batch["x_ref"][:, :2].tolist()
        for ph, (x, y) in zip(phases, refs, strict=True):
            if ph and not self.phase:
                self.trail.restart()          # a new motion begins a new path
            self.phase = ph
            if ph:
                self.trail.add(x, y)

    def messages(self, batch: np.ndarray, log_times: np.ndarray) -> list[SceneMessage]:
        """Scene and status messages for a batch of records (in cycle order), each tagged with
        the row it belongs to. `log_times` are the rows' MCAP log times."""
        if len(batch) == 0:
            return []
        frames = self.frames(batch)
        out: list[SceneMessage] = []
        status = set(self._status_rows(batch, frames).tolist())
        frame_set = set(frames.tolist())
        fed = 0
        for i in sorted(status | frame_set):
            rec = batch[i]
            if i in frame_set:
                self._feed_trail(batch[fed:i + 1])      # the path up to this cycle, never beyond
                fed = i + 1
                stamp = int(log_times[i])
                out.append(SceneMessage(SCENE_TOPIC, i, self.scene_update(rec, stamp)))
                t = int(rec["t_ns"])
                if self.trail.version != self.path_sent and (
                        self.next_path_ns is None or t >= self.next_path_ns):
                    out.append(SceneMessage(PATH_TOPIC, i, self.path_update(stamp)))
                    self.path_sent = self.trail.version
                    self.next_path_ns = t + self.path_period_ns
            if i in status:
                out.append(SceneMessage(ls.STATUS_TOPIC, i, ls.status_json(rec)))
        self._feed_trail(batch[fed:])
        return out

    # --- encoding ---------------------------------------------------------------------------
    def _stamp(self, ns: int):  # type: ignore[no-untyped-def]
        ns = max(0, int(ns))
        return self.fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def _color(self, rgba: tuple[float, float, float, float]):  # type: ignore[no-untyped-def]
        return self.fm.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])

    def _line(self, kind: str, pts: list[tuple[float, float, float]], width: float,
              rgba: tuple[float, float, float, float]):  # type: ignore[no-untyped-def]
        fm = self.fm
        return fm.LinePrimitive(type=getattr(fm.LinePrimitiveLineType, kind), thickness=width,
                                scale_invariant=False,
                                points=[fm.Point3(x=x, y=y, z=z) for x, y, z in pts],
                                color=self._color(rgba))

    def _pose(self, x: float, y: float, z: float, yaw: float = 0.0):  # type: ignore[no-untyped-def]
        fm = self.fm
        return fm.Pose(position=fm.Vector3(x=x, y=y, z=z),
                       orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))

    def _entity(self, eid: str, stamp: int, cycle: int, **prims):  # type: ignore[no-untyped-def]
        fm = self.fm
        return fm.SceneEntity(timestamp=self._stamp(stamp), frame_id=FRAME_ID, id=eid,
                              frame_locked=False,
                              metadata=[fm.KeyValuePair(key="cycle", value=str(cycle))], **prims)

    def _frame_entity(self, stamp: int, cycle: int):  # type: ignore[no-untyped-def]
        fm = self.fm
        st = self.static
        r = st.axis_radius
        axes = [fm.CylinderPrimitive(pose=self._pose(x, y, 0.0), size=fm.Vector3(x=2 * r, y=2 * r, z=0.02),
                                     bottom_scale=1.0, top_scale=1.0, color=self._color(COLOR_AXIS))
                for x, y in st.axes]
        lines = [self._line("LineStrip", [(x, y, -0.01) for x, y in st.frame], 0.012, COLOR_FRAME),
                 self._line("LineStrip", [(x, y, 0.0) for x, y in st.workspace], 0.002, COLOR_WORKSPACE)]
        return self._entity("frame", stamp, cycle, lines=lines, cylinders=axes)

    def _robot_entity(self, eid: str, pic: RobotPicture | None, stamp: int, cycle: int,
                      rgba: tuple[float, float, float, float], lift: float):  # type: ignore[no-untyped-def]
        if pic is None:
            return self._entity(eid, stamp, cycle)       # replaces the last drawing with nothing
        fm = self.fm
        width = 0.04 * self.heading if self.heading > 0 else 0.004
        width = max(0.004, min(width, 0.02))
        prox: list[tuple[float, float, float]] = []
        dist: list[tuple[float, float, float]] = []
        for (a, b), (_b, c) in zip(pic.arms()[0::2], pic.arms()[1::2], strict=True):
            prox += [(a[0], a[1], Z_PROXIMAL + lift), (b[0], b[1], Z_PROXIMAL + lift)]
            dist += [(b[0], b[1], Z_DISTAL + lift), (c[0], c[1], Z_DISTAL + lift)]
        plat = [(c[0], c[1], Z_PLATFORM + lift) for c in pic.attachments]
        lines = [self._line("LineList", prox, 1.5 * width, rgba),
                 self._line("LineList", dist, width, rgba),
                 self._line("LineLoop", plat, width, rgba)]
        d = 1.6 * width
        spheres = [fm.SpherePrimitive(pose=self._pose(b[0], b[1], Z_DISTAL + lift),
                                      size=fm.Vector3(x=d, y=d, z=d), color=self._color(rgba))
                   for b in pic.elbows]
        x, y, psi = pic.pose
        arrows = [self._arrow(x, y, Z_PLATFORM + lift, psi, rgba)]
        return self._entity(eid, stamp, cycle, lines=lines, spheres=spheres, arrows=arrows)

    def _arrow(self, x: float, y: float, z: float, psi: float,
               rgba: tuple[float, float, float, float]):  # type: ignore[no-untyped-def]
        h = self.heading
        return self.fm.ArrowPrimitive(pose=self._pose(x, y, z, psi), shaft_length=0.7 * h,
                                      shaft_diameter=0.08 * h, head_length=0.3 * h,
                                      head_diameter=0.2 * h, color=self._color(rgba))

    def _reference_entity(self, rec: np.ndarray | np.void, stamp: int, cycle: int):  # type: ignore[no-untyped-def]
        x, y, psi = (float(v) for v in rec["x_ref"])
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(psi)) or not int(rec["traj_phase"]):
            return self._entity("reference", stamp, cycle)
        fm = self.fm
        d = 0.15 * self.heading
        return self._entity("reference", stamp, cycle,
                            spheres=[fm.SpherePrimitive(pose=self._pose(x, y, Z_PLATFORM),
                                                        size=fm.Vector3(x=d, y=d, z=d),
                                                        color=self._color(COLOR_REFERENCE))],
                            arrows=[self._arrow(x, y, Z_PLATFORM, psi, COLOR_REFERENCE)])

    def pictures(self, rec: np.ndarray | np.void) -> tuple[RobotPicture | None, RobotPicture | None]:
        """(estimate, truth) drawings of one record; truth None where the record has none."""
        est = robot_picture(self.kin, rec["x_est"].tolist(), self.heading)
        xt = rec["x_true"].tolist()
        truth = robot_picture(self.kin, xt, self.heading) if all(math.isfinite(v) for v in xt) else None
        return est, truth

    def scene_update(self, rec: np.ndarray | np.void, stamp: int) -> bytes:
        cycle = int(rec["cycle"])
        est, truth = self.pictures(rec)
        entities = [self._frame_entity(stamp, cycle),
                    self._robot_entity("estimate", est, stamp, cycle, COLOR_ESTIMATE, 0.0),
                    self._reference_entity(rec, stamp, cycle)]
        if truth is not None:
            entities.append(self._robot_entity("truth", truth, stamp, cycle, COLOR_TRUTH, Z_TRUTH_LIFT))
        return bytes(self.fm.SceneUpdate(entities=entities).encode())

    def path_update(self, stamp: int) -> bytes:
        pts = [(x, y, 0.0) for x, y in self.trail.points]
        prims = {"lines": [self._line("LineStrip", pts, 0.002, COLOR_REFERENCE)]} if len(pts) >= 2 else {}
        ent = self.fm.SceneEntity(timestamp=self._stamp(stamp), frame_id=FRAME_ID, id="path", **prims)
        return bytes(self.fm.SceneUpdate(entities=[ent]).encode())


def robot_from_metadata(metadata: dict[str, dict[str, str]]) -> RobotParams | None:
    """The robot model from a log's `config` metadata (robot.toml), or None without one."""
    import tomllib  # noqa: PLC0415

    text = metadata.get(ls.META_CONFIG, {}).get("robot.toml")
    if not text:
        return None
    return RobotParams.from_dict(tomllib.loads(text), "robot.toml (log metadata)")


def iter_topics() -> Iterator[str]:
    yield SCENE_TOPIC
    yield PATH_TOPIC
    yield ls.STATUS_TOPIC
