"""Pure safety verdicts of one cycle (design.md section 4).

Each check returns a reason code (an int of rtcontrol.runtime.events.Reason's numbering, kept as
plain ints here so core depends on nothing above it) or 0. The tick decides what to do with it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from rtcontrol.core.picklable import reduce_fields

# Reason numbers (mirrors rtcontrol.runtime.events.Reason; a test keeps them in step)
FEEDBACK_LOST = 3
DK_RESIDUAL = 9
DK_FAILURE = 10
WORKSPACE = 11
SINGULARITY = 12
FOLLOWING_ERROR = 13
VELOCITY_LIMIT = 14
TORQUE_RATE = 15
SATURATION = 16
NON_FINITE = 20


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    x: tuple[float, float]
    y: tuple[float, float]
    psi: tuple[float, float]
    workspace_margin: float           # m / rad tolerated beyond the box before stopping
    min_leg_singularity: float
    min_jacobian_sigma: float
    max_joint_velocity: float
    max_platform_speed: float
    max_platform_rate: float
    max_residual_counts: float
    max_following_error: float
    max_following_error_psi: float
    max_torque_rate: float
    max_saturation_cycles: int
    max_missed_feedback: int

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return reduce_fields(self)   # pickles compiled too (core.picklable)


def leg_sin_from_jacobian(J1: Sequence[Sequence[float]], l1: Sequence[float]) -> float:
    """min |sin(beta_i - q_i)| recovered from J1: row_i = [u_i, r_i x u_i] / (l1 s_i), |u_i| = 1."""
    if len(J1) != len(l1):
        raise ValueError(f"J1 has {len(J1)} rows for {len(l1)} legs")
    return leg_sin_rows([[float(v) for v in r] for r in J1], [float(v) for v in l1])


def leg_sin_rows(J1: list[list[float]], l1: list[float]) -> float:
    """`leg_sin_from_jacobian` on row lists, one row per leg (the per-cycle call)."""
    if len(J1) != len(l1):
        raise ValueError(f"J1 has {len(J1)} rows for {len(l1)} legs")
    m = math.inf
    for i in range(len(J1)):   # indexed, not zip: a native loop when compiled
        row = J1[i]
        g = math.hypot(row[0], row[1])
        m = min(m, 1.0 / (l1[i] * g) if g > 0.0 else 0.0)
    return m


def check_pose(lim: SafetyLimits, x: Sequence[float]) -> int:
    m = lim.workspace_margin
    x0, x1, x2 = x[0], x[1], x[2]
    if len(x) > 3 and not all(math.isfinite(v) for v in x):
        return DK_FAILURE
    # v - v == 0.0 exactly when v is finite: no call per value in the compiled build
    if not (x0 - x0 == 0.0 and x1 - x1 == 0.0 and x2 - x2 == 0.0):
        return DK_FAILURE
    (xlo, xhi), (ylo, yhi), (plo, phi) = lim.x, lim.y, lim.psi
    if not (xlo - m <= x0 <= xhi + m and ylo - m <= x1 <= yhi + m and plo - m <= x2 <= phi + m):
        return WORKSPACE
    return 0


def check_conditioning(lim: SafetyLimits, min_abs_sin: float, sigma_ok: bool) -> int:
    """sigma_ok: sigma_min(J1) >= limits.min_jacobian_sigma (smallmath.sigma_min_at_least43)."""
    if min_abs_sin < lim.min_leg_singularity or not sigma_ok:
        return SINGULARITY
    return 0


def check_velocity(lim: SafetyLimits, qd: Sequence[float], xd: Sequence[float]) -> int:
    vmax = lim.max_joint_velocity
    for i in range(len(qd)):   # indexed, not a generator: a native loop when compiled
        if abs(qd[i]) > vmax:
            return VELOCITY_LIMIT
    if math.hypot(xd[0], xd[1]) > lim.max_platform_speed or abs(xd[2]) > lim.max_platform_rate:
        return VELOCITY_LIMIT
    return 0


def check_following(lim: SafetyLimits, err: Sequence[float]) -> int:
    if math.hypot(err[0], err[1]) > lim.max_following_error or abs(err[2]) > lim.max_following_error_psi:
        return FOLLOWING_ERROR
    return 0


def check_residual(lim: SafetyLimits, residual_counts: float) -> int:
    return DK_RESIDUAL if abs(residual_counts) > lim.max_residual_counts else 0


def check_torque_rate(lim: SafetyLimits, tau: Sequence[float], tau_prev: Sequence[float], dt: float) -> int:
    if len(tau) != len(tau_prev):
        raise ValueError(f"{len(tau)} torques against {len(tau_prev)} previous ones")
    step = lim.max_torque_rate * dt
    for i in range(len(tau)):   # indexed, not zip: a native loop when compiled
        if abs(tau[i] - tau_prev[i]) > step:
            return TORQUE_RATE
    return 0
