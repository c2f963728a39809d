"""Pure safety verdicts of one cycle (design.md section 4).

Each check returns a reason code (an int of rtcontrol.runtime.events.Reason's numbering, kept as
plain ints here so core depends on nothing above it) or 0. The tick decides what to do with it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

from rtcontrol.core.picklable import reduce_fields
from rtcontrol.core.smallmath import J12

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

# math.hypot held once (compiled: a C static, not a look-up in the math module per call)
_HYPOT: Final = math.hypot
# Relative band around a threshold inside which a comparison is decided by math.hypot itself:
# outside it, sqrt(a*a + b*b) (a few ulps from hypot, ~1e-15 relative) decides it the same way.
_BAND: Final = 1e-9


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


def legs_clear_rows(J1: list[list[float]], l1: list[float], t: float) -> bool:
    """`not leg_sin_rows(J1, l1) < t` (no leg nearer its singularity than t), the same verdict and
    the same exceptions, without math.hypot for a leg whose sin estimate from r0^2 + r1^2 is clear
    of t by more than the band (in the ranges where nothing under- or overflows)."""
    if len(J1) != len(l1):
        raise ValueError(f"J1 has {len(J1)} rows for {len(l1)} legs")
    ok = True
    for i in range(len(J1)):   # every leg, as leg_sin_rows (its exceptions too)
        row = J1[i]
        if not _leg_clear(row[0], row[1], l1[i], t):
            ok = False
    return ok


def legs_clear12(J1: J12, l1: list[float], t: float) -> bool:
    """`legs_clear_rows` with J1 as its 12 entries row by row (smallmath.J12)."""
    if len(l1) != 4:
        raise ValueError(f"J1 has 4 rows for {len(l1)} legs")
    a0, a1, _, b0, b1, _, c0, c1, _, d0, d1, _ = J1
    k0 = _leg_clear(a0, a1, l1[0], t)
    k1 = _leg_clear(b0, b1, l1[1], t)
    k2 = _leg_clear(c0, c1, l1[2], t)
    k3 = _leg_clear(d0, d1, l1[3], t)
    return k0 and k1 and k2 and k3


def _leg_clear(r0: float, r1: float, li: float, t: float) -> bool:
    """One leg of legs_clear_rows: not 1 / (l1 |(r0, r1)|) < t (0 where |(r0, r1)| is not > 0)."""
    if 1e-100 < t < 1e100 and 1e-50 < li < 1e50:
        g2 = r0 * r0 + r1 * r1
        if 1e-150 < g2 < 1e150:
            v = 1.0 / (li * math.sqrt(g2))
            if v < t * (1.0 - _BAND):
                return False
            if v > t * (1.0 + _BAND):
                return True
    g = _HYPOT(r0, r1)
    return not (1.0 / (li * g) if g > 0.0 else 0.0) < t


def hypot_above(a: float, b: float, limit: float) -> bool:
    """`math.hypot(a, b) > limit`, decided by a*a + b*b where that is clear of limit^2 by more
    than the band (limit in a range where nothing under- or overflows), else by math.hypot."""
    if 1e-100 < limit < 1e100:
        h2 = a * a + b * b
        l2 = limit * limit
        if h2 < l2 * (1.0 - _BAND):
            return False
        if h2 > l2 * (1.0 + _BAND):
            return True
    return _HYPOT(a, b) > limit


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


def check_conditioning_flags(legs_ok: bool, sigma_ok: bool) -> int:
    """`check_conditioning` with the leg test done (legs_ok: legs_clear_rows at
    limits.min_leg_singularity)."""
    return 0 if legs_ok and sigma_ok else SINGULARITY


def check_velocity(lim: SafetyLimits, qd: Sequence[float], xd: Sequence[float]) -> int:
    vmax = lim.max_joint_velocity
    for i in range(len(qd)):   # indexed, not a generator: a native loop when compiled
        if abs(qd[i]) > vmax:
            return VELOCITY_LIMIT
    if hypot_above(xd[0], xd[1], lim.max_platform_speed) or abs(xd[2]) > lim.max_platform_rate:
        return VELOCITY_LIMIT
    return 0


def check_following(lim: SafetyLimits, err: Sequence[float]) -> int:
    if hypot_above(err[0], err[1], lim.max_following_error) or abs(err[2]) > lim.max_following_error_psi:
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
