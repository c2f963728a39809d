"""Robot parameters of the planar 4-RRR: geometry, working mode, inertia, drives, limits.

Pure: built from an already parsed TOML dict (see `rtcontrol.robot.Robot.from_toml` for files).
All values SI and joint side unless named otherwise. Per-leg quantities are tuples of four, so a
calibration error of one arm is just a different tuple.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from rtcontrol.core.picklable import reduce_fields
from rtcontrol.core.validate import ConfigError, Table

Vec2 = tuple[float, float]


@dataclass(frozen=True)
class Inertia:
    proximal_mass: float
    proximal_com: float
    proximal_inertia_com: float
    distal_mass: float
    distal_com: float
    distal_inertia_com: float
    platform_mass: float
    platform_inertia: float

    @property
    def proximal_inertia_axis(self) -> float:
        """I1A = I1c + m1 c1^2, about the drive axis."""
        return self.proximal_inertia_com + self.proximal_mass * self.proximal_com ** 2

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return reduce_fields(self)   # pickles compiled too (core.picklable)


@dataclass(frozen=True)
class DriveData:
    rotor_inertia: float        # kg m^2 at the motor
    gear_ratio: float           # motor turns per joint turn
    rated_torque_motor: float   # N m at the motor (0x6076)
    torque_limit: float         # N m at the joint
    encoder_lines: int
    encoder_quadrature: int
    zero_counts: tuple[int, int, int, int]

    @property
    def reflected_inertia(self) -> float:
        """J_r = N^2 J_m at the joint."""
        return self.gear_ratio ** 2 * self.rotor_inertia

    @property
    def counts_per_rev(self) -> float:
        """Joint-side encoder counts per joint revolution."""
        return self.encoder_lines * self.encoder_quadrature * self.gear_ratio

    @property
    def rad_per_count(self) -> float:
        return 2.0 * math.pi / self.counts_per_rev

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return reduce_fields(self)   # pickles compiled too (core.picklable)


@dataclass(frozen=True)
class Friction:
    viscous: float
    coulomb: float
    smoothing_velocity: float

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return reduce_fields(self)   # pickles compiled too (core.picklable)


@dataclass(frozen=True)
class Limits:
    x: Vec2
    y: Vec2
    psi: Vec2
    min_leg_singularity: float
    min_jacobian_sigma: float
    max_joint_velocity: float
    max_platform_speed: float
    max_platform_rate: float
    arm_clearance: float

    def in_workspace(self, x: float, y: float, psi: float) -> bool:
        return (self.x[0] <= x <= self.x[1] and self.y[0] <= y <= self.y[1]
                and self.psi[0] <= psi <= self.psi[1])

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return reduce_fields(self)   # pickles compiled too (core.picklable)


@dataclass(frozen=True)
class RobotParams:
    drive_axes: tuple[Vec2, Vec2, Vec2, Vec2]        # A_i
    l1: tuple[float, float, float, float]
    l2: tuple[float, float, float, float]
    attachments: tuple[Vec2, Vec2, Vec2, Vec2]       # b_i in the platform frame
    sigma: tuple[int, int, int, int]                 # working mode
    home: tuple[float, float, float]
    inertia: Inertia
    drive: DriveData
    friction: Friction
    limits: Limits

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str = "robot.toml") -> RobotParams:
        """The parameters, every field checked; that the home pose is reachable and clear of the
        leg singularities needs the kinematics: `rtcontrol.core.robot_config.parse_robot`
        checks both (the way configuration files are loaded)."""
        root = Table(data, "", source)
        g = root.table("geometry")
        axes_raw = g.raw("drive_axes")
        if not isinstance(axes_raw, list) or len(axes_raw) != 4:
            raise g.error("drive_axes", "expected a list of four [x, y] points")
        axes = []
        for i, p in enumerate(axes_raw):
            if not isinstance(p, list) or len(p) != 2:
                raise g.error(f"drive_axes[{i}]", "expected [x, y]")
            sub = Table({f"drive_axes[{i}]": p}, g.path, source)
            axes.append(sub.vector(f"drive_axes[{i}]", 2))
        l1 = g.vector("proximal_length", 4, broadcast=True, positive=True)
        l2 = g.vector("distal_length", 4, broadcast=True, positive=True)
        attachments = _attachments(g)
        sigma_raw = g.raw("working_mode")
        if (not isinstance(sigma_raw, list) or len(sigma_raw) != 4
                or any(s not in (1, -1) or isinstance(s, bool) for s in sigma_raw)):
            raise g.error("working_mode", f"expected four values of +1 or -1, got {sigma_raw!r}")

        w = root.table("workspace")
        bx = _interval(w, "x")
        by = _interval(w, "y")
        bpsi = _interval(w, "psi")
        home = w.vector("home", 3, default=[0.0, 0.0, 0.0])

        it = root.table("inertia")
        inertia = Inertia(
            proximal_mass=it.number("proximal_mass", nonnegative=True),
            proximal_com=it.number("proximal_com", nonnegative=True),
            proximal_inertia_com=it.number("proximal_inertia_com", nonnegative=True),
            distal_mass=it.number("distal_mass", nonnegative=True),
            distal_com=it.number("distal_com", nonnegative=True),
            distal_inertia_com=it.number("distal_inertia_com", nonnegative=True),
            platform_mass=it.number("platform_mass", positive=True),
            platform_inertia=it.number("platform_inertia", positive=True),
        )
        d = root.table("drive")
        e = root.table("encoder")
        zero = e.raw("zero_counts", [0, 0, 0, 0])
        if (not isinstance(zero, list) or len(zero) != 4
                or any(isinstance(z, bool) or not isinstance(z, int) for z in zero)):
            raise e.error("zero_counts", f"expected four integers, got {zero!r}")
        drive = DriveData(
            rotor_inertia=d.number("rotor_inertia", nonnegative=True),
            gear_ratio=d.number("gear_ratio", positive=True),
            rated_torque_motor=d.number("rated_torque_motor", positive=True),
            torque_limit=d.number("torque_limit", positive=True),
            encoder_lines=e.integer("lines", min=1),
            encoder_quadrature=e.integer("quadrature", min=1, max=4),
            zero_counts=(int(zero[0]), int(zero[1]), int(zero[2]), int(zero[3])),
        )
        f = root.table("friction")
        friction = Friction(
            viscous=f.number("viscous", nonnegative=True),
            coulomb=f.number("coulomb", nonnegative=True),
            smoothing_velocity=f.number("smoothing_velocity", positive=True),
        )
        lim = root.table("limits")
        limits = Limits(
            x=bx, y=by, psi=bpsi,
            min_leg_singularity=lim.number("min_leg_singularity", min=0.0, max=1.0),
            min_jacobian_sigma=lim.number("min_jacobian_sigma", nonnegative=True),
            max_joint_velocity=lim.number("max_joint_velocity", positive=True),
            max_platform_speed=lim.number("max_platform_speed", positive=True),
            max_platform_rate=lim.number("max_platform_rate", positive=True),
            arm_clearance=lim.number("arm_clearance", nonnegative=True),
        )
        params = RobotParams(
            drive_axes=(axes[0], axes[1], axes[2], axes[3]),  # type: ignore[arg-type]
            l1=l1, l2=l2,  # type: ignore[arg-type]
            attachments=attachments,  # type: ignore[arg-type]
            sigma=tuple(int(s) for s in sigma_raw),  # type: ignore[arg-type]
            home=home,  # type: ignore[arg-type]
            inertia=inertia, drive=drive, friction=friction, limits=limits,
        )
        x, y, psi = params.home
        if not params.limits.in_workspace(x, y, psi):
            raise ConfigError("workspace.home", f"home pose {params.home} lies outside the workspace box",
                              source)
        return params

    def with_deviation(self, *, drive_axes: tuple[Vec2, ...] | None = None,
                       l1: tuple[float, ...] | None = None, l2: tuple[float, ...] | None = None,
                       attachments: tuple[Vec2, ...] | None = None) -> RobotParams:
        """A copy with other geometry (calibration error between model and mechanism)."""
        changes: dict[str, Any] = {}
        for name, value, size in (("drive_axes", drive_axes, 4), ("l1", l1, 4), ("l2", l2, 4),
                                  ("attachments", attachments, 4)):
            if value is not None:
                if len(value) != size:
                    raise ValueError(f"{name}: expected {size} values, got {len(value)}")
                changes[name] = tuple(value)
        return replace(self, **changes)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return reduce_fields(self)   # pickles compiled too (core.picklable)


def _attachments(g: Table) -> tuple[Vec2, ...]:
    """b_i from `attachment_points` (four [x, y] in the platform frame, as a calibration writes
    them) or from `platform_radius` and `attachment_angles_deg` (a drawing's circle); not both."""
    if g.has("attachment_points"):
        for other in ("platform_radius", "attachment_angles_deg"):
            if g.has(other):
                raise g.error(other, "give either attachment_points or platform_radius with "
                                     "attachment_angles_deg, not both")
        raw = g.raw("attachment_points")
        if not isinstance(raw, list) or len(raw) != 4:
            raise g.error("attachment_points", "expected a list of four [x, y] points")
        pts = []
        for i, p in enumerate(raw):
            if not isinstance(p, list) or len(p) != 2:
                raise g.error(f"attachment_points[{i}]", "expected [x, y]")
            sub = Table({f"attachment_points[{i}]": p}, g.path, g.source)
            pts.append(sub.vector(f"attachment_points[{i}]", 2))
        if any(math.hypot(x, y) <= 0.0 for x, y in pts):
            raise g.error("attachment_points", "an attachment point at the platform's reference point "
                                               "leaves psi uncontrollable")
        return tuple(pts)  # type: ignore[arg-type]
    r = g.number("platform_radius", positive=True)
    angles = g.vector("attachment_angles_deg", 4)
    return tuple((r * math.cos(math.radians(a)), r * math.sin(math.radians(a))) for a in angles)


def _interval(t: Table, name: str) -> Vec2:
    lo, hi = t.vector(name, 2)
    if not lo < hi:
        raise t.error(name, f"expected [low, high] with low < high, got [{lo}, {hi}]")
    return (lo, hi)
