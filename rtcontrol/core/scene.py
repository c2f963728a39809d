"""Geometry of the robot as a picture: frame, drive axes, arms, platform, workspace, reference trail.

Pure: points in the robot's base frame (m, the plane z = 0), built from `RobotParams` and poses.
The log writer turns them into Foxglove scene messages (runtime/scene_channels.py); the same
numbers draw the picture in docs/foxglove.md. The arms come from the inverse kinematics of a pose
(robot.md 4): drive axis A_i, elbow B_i = A_i + l1 e(q_i), attachment C_i = [x, y] + Rot(psi) b_i.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics, Unreachable

Point = tuple[float, float]


@dataclass(frozen=True)
class StaticScene:
    """What does not move: the frame outline (closed), the drive axes, the workspace box (closed)."""

    frame: tuple[Point, ...]
    axes: tuple[Point, ...]
    workspace: tuple[Point, ...]
    axis_radius: float           # drawing size of a drive axis, m


@dataclass(frozen=True)
class RobotPicture:
    """One pose of the mechanism: per leg its drive axis, elbow and platform attachment."""

    pose: tuple[float, float, float]
    axes: tuple[Point, ...]           # A_i
    elbows: tuple[Point, ...]         # B_i
    attachments: tuple[Point, ...]    # C_i (platform corners, in leg order)
    heading: tuple[Point, Point]      # from the platform centre along psi

    def arms(self) -> list[tuple[Point, Point]]:
        """The eight arms as segments: proximal A_i -> B_i, then distal B_i -> C_i, per leg."""
        out: list[tuple[Point, Point]] = []
        for a, b, c in zip(self.axes, self.elbows, self.attachments, strict=True):
            out.append((a, b))
            out.append((b, c))
        return out


def _closed(points: Sequence[Point]) -> tuple[Point, ...]:
    return (*points, points[0])


def static_scene(params: RobotParams) -> StaticScene:
    axes = tuple((float(a[0]), float(a[1])) for a in params.drive_axes)
    xs = [a[0] for a in axes]
    ys = [a[1] for a in axes]
    size = max(max(xs) - min(xs), max(ys) - min(ys), 1e-3)
    m = 0.08 * size       # the frame sits a little outside the axes it carries
    frame = _closed([(min(xs) - m, min(ys) - m), (max(xs) + m, min(ys) - m),
                     (max(xs) + m, max(ys) + m), (min(xs) - m, max(ys) + m)])
    (x0, x1), (y0, y1) = params.limits.x, params.limits.y
    box = _closed([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
    return StaticScene(frame, axes, box, 0.04 * size)


def heading_length(params: RobotParams) -> float:
    r = max(math.hypot(bx, by) for bx, by in params.attachments)
    return 2.0 * r if r > 0.0 else 0.02


def robot_picture(kin: Kinematics, pose: Sequence[float],
                  heading_len: float | None = None) -> RobotPicture | None:
    """The mechanism at `pose` (x, y, psi), or None when the pose is not finite or cannot be
    assembled (before a start-up pose is found, or far outside the workspace)."""
    x, y, psi = (float(v) for v in pose)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(psi)):
        return None
    try:
        q = kin.ik(x, y, psi)
    except (Unreachable, ZeroDivisionError, ValueError):
        return None
    hl = heading_length(kin.params) if heading_len is None else heading_len
    axes = tuple((float(a[0]), float(a[1])) for a in kin.A)
    return RobotPicture((x, y, psi), axes, tuple(kin.elbows(q)), tuple(kin.attachment_points(x, y, psi)),
                        ((x, y), (x + hl * math.cos(psi), y + hl * math.sin(psi))))


class Trail:
    """The reference path as a polyline: a point is kept when it is `spacing` from the last one;
    at most `max_points` (the oldest go first). `restart()` begins a new path."""

    def __init__(self, spacing: float = 0.001, max_points: int = 5000) -> None:
        if not spacing > 0 or max_points < 2:
            raise ValueError("Trail: spacing must be > 0 and max_points >= 2")
        self.spacing = float(spacing)
        self.max_points = int(max_points)
        self.points: list[Point] = []
        self.version = 0      # bumped whenever the polyline changes

    def restart(self) -> None:
        if self.points:
            self.points = []
            self.version += 1

    def add(self, x: float, y: float) -> bool:
        if not (math.isfinite(x) and math.isfinite(y)):
            return False
        pts = self.points
        if pts and math.hypot(x - pts[-1][0], y - pts[-1][1]) < self.spacing:
            return False
        pts.append((float(x), float(y)))
        if len(pts) > self.max_points:
            del pts[: len(pts) - self.max_points]
        self.version += 1
        return True
