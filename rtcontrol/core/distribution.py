"""Torque distribution over the four redundant drives (robot.md 5.3).

tau = J1 (J1^T J1)^-1 F + n lambda, with n the unit null vector of J1^T: the minimum-norm torques
plus an internal preload that moves nothing. With one redundant drive lambda is a scalar, so the
feasible preloads inside |tau_i| <= limit form one interval, computed in closed form. When the
interval is empty the wrench itself is scaled down (largest feasible scale, again closed form) and
saturation is flagged: the direction of the wrench is kept, which a per-drive clip would not do.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from rtcontrol.core.smallmath import (
    J12,
    Rows,
    as_rows,
    min_norm43_12,
    min_norm43_rows,
    null_jt4_12,
    null_jt_rows,
)

_EPS = 1e-12


@dataclass(slots=True)
class Distribution:
    tau: list[float]        # (4,) N m
    preload: float          # lambda actually applied, N m
    scale: float            # wrench scale in (0, 1]; 1 = the full wrench fits
    saturated: bool         # wrench scaled, or preload clamped away from its target
    null: list[float]       # n, unit null vector of J1^T


def preload_interval(tau0: Sequence[float], n: Sequence[float], limit: float) -> tuple[float, float]:
    """Interval of lambda with |tau0_i + n_i lambda| <= limit for all i (lo > hi when empty)."""
    if len(tau0) != len(n):
        raise ValueError(f"{len(tau0)} torques against a null vector of {len(n)}")
    return _preload_interval([float(v) for v in tau0], [float(v) for v in n], limit)


def _preload_interval(tau0: list[float], n: list[float], limit: float) -> tuple[float, float]:
    """`preload_interval` on lists of the same length."""
    lo, hi = -math.inf, math.inf
    for i in range(len(tau0)):   # indexed, not zip: a native loop when compiled
        t, ni = tau0[i], n[i]
        if abs(ni) < _EPS:
            if abs(t) > limit:
                return 1.0, -1.0
            continue
        a = (-limit - t) / ni
        b = (limit - t) / ni
        if a > b:
            a, b = b, a
        lo = max(lo, a)
        hi = min(hi, b)
    return lo, hi


def max_scale(tau0: Sequence[float], n: Sequence[float], limit: float) -> float:
    """Largest s in [0, 1] for which some lambda gives |s tau0_i + n_i lambda| <= limit.

    Each drive bounds lambda between (-L - s t_i)/n_i and (L - s t_i)/n_i (ordered by the sign of
    n_i); the intersection is non-empty iff every lower bound is below every upper bound, a set of
    pairwise conditions linear in s.
    """
    s_max = 1.0
    lows: list[tuple[float, float]] = []   # lower_i(s) = c + d s
    ups: list[tuple[float, float]] = []    # upper_j(s) = e + f s
    for t, ni in zip(tau0, n, strict=True):
        if abs(ni) < _EPS:
            if abs(t) > _EPS:  # lambda cannot help this drive: |s t| <= L
                s_max = min(s_max, limit / abs(t))
            continue
        a = (-limit / ni, -t / ni)
        b = (limit / ni, -t / ni)
        lo, up = (a, b) if ni > 0 else (b, a)
        lows.append(lo)
        ups.append(up)
    for c, d in lows:
        for e, f in ups:
            # c + d s <= e + f s  <=>  (d - f) s <= e - c, where e - c >= 0 since limit > 0
            k = d - f
            if k > _EPS:
                s_max = min(s_max, (e - c) / k)
    return max(0.0, s_max)


def distribute(J1: Sequence[Sequence[float]], F: Sequence[float], preload: float,
               limit: float, null: list[float] | None = None) -> Distribution:
    """Torques for wrench F with the preload target `preload`, inside |tau_i| <= limit.
    `null`: the unit null vector of J1^T when the caller has it already (smallmath.null_jt)."""
    return distribute_rows(as_rows(J1), float(F[0]), float(F[1]), float(F[2]), preload, limit,
                           None if null is None else [float(v) for v in null])


def distribute_rows(J1: Rows, F0: float, F1: float, F2: float, preload: float, limit: float,
                    null: list[float] | None = None) -> Distribution:
    """`distribute` for J1 as row lists and F = (F0, F1, F2) (the per-cycle call)."""
    if len(J1) != 4:
        raise ValueError(f"J1 needs 4 rows, got {len(J1)}")
    n = null if null is not None else null_jt_rows(J1)
    if len(n) != 4:
        raise ValueError(f"4 torques against a null vector of {len(n)}")
    return _distribute_tau0(min_norm43_rows(J1, F0, F1, F2), n, preload, limit)


def distribute12(J1: J12, F0: float, F1: float, F2: float, preload: float, limit: float,
                 null: list[float] | None = None) -> Distribution:
    """`distribute_rows` with J1 as its 12 entries row by row (smallmath.J12, the tick's call)."""
    if null is not None:
        n = null
    else:
        n0, n1, n2, n3 = null_jt4_12(J1)
        n = [n0, n1, n2, n3]
    if len(n) != 4:
        raise ValueError(f"4 torques against a null vector of {len(n)}")
    return _distribute_tau0(min_norm43_12(J1, F0, F1, F2), n, preload, limit)


def _distribute_tau0(tau0: list[float], n: list[float], preload: float, limit: float) -> Distribution:
    """The distribution from the minimum-norm torques tau0 and the unit null vector n."""
    lo, hi = _preload_interval(tau0, n, limit)
    scale = 1.0
    saturated = False
    if lo > hi:
        scale = max_scale(tau0, n, limit)
        tau0 = [tau0[0] * scale, tau0[1] * scale, tau0[2] * scale, tau0[3] * scale]
        lo, hi = _preload_interval(tau0, n, limit * (1.0 + 1e-12))
        if lo > hi:  # numerical corner: take the midpoint of the crossing bounds
            lo = hi = 0.5 * (lo + hi)
        saturated = True
    lam = min(max(preload, lo), hi)
    if lam != preload:
        saturated = True
    tau = [tau0[0] + n[0] * lam, tau0[1] + n[1] * lam, tau0[2] + n[2] * lam, tau0[3] + n[3] * lam]
    return Distribution(tau, lam, scale, saturated, n)
