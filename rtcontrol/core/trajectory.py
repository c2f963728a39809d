"""Trajectory planning of the paper's section 3: segments, the time law of eqs. (4)-(15), sampling.

A trajectory is a chain of segments (line, circular arc, spiral, cubic spline through points, or a
rotation in place). Each segment moves the platform reference point along its path by the length
s of eq. (4a) and rotates the platform by psi_final - psi_initial of eq. (4b), both at the same time
and over the same segment duration t_final. Boundary speeds are given at the joins: the path speed
v (m/s, along the path) and the rotation rate w (rad/s).

Time law (one scalar axis: path length s or angle psi, over one segment of duration T):

    p(t) = v_i t + A tau^3 + B tau^4 + C tau^5,    tau = t / T,
    A = 10 h - 4 g,   B = 7 g - 15 h,   C = 6 h - 3 g,   h = D - v_i T,   g = (v_f - v_i) T,

the unique polynomial of this form with p(T) = D, p'(T) = v_f and p''(0) = p''(T) = 0 (the
conditions (10) and (14)). Its acceleration is a0 + a1 t + a2 t^2 + a3 t^3 with a0 = 0. The
paper's law (7)-(9) is the special case a3 = 0, which holds exactly when T = 2 D / (v_i + v_f), the
t1 / t2 of eq. (6); then C = 0, A = g, B = -g/2, i.e. a1 = 6 dv / T^2 and a2 = -6 dv / T^3. The
cubic term C = 6 (D - (v_i + v_f) T / 2) absorbs exactly the mismatch that appears when T is
rounded up to a multiple of Ts or taken from the other axis, so position and angle end exactly at
their targets, the boundary velocities are exactly the join values (velocity continuous across
segments) and the boundary path accelerations are exactly zero (acceleration of s and psi
continuous across segments). For v_i = v_f = 0 (start-stop, where eq. (6) has no finite answer)
the same formula gives the quintic 10 tau^3 - 15 tau^4 + 6 tau^5.

Duration of a segment: the largest of t1 (eq. 6a, when v_i + v_f > 0), t2 (eq. 6b, when
w_i + w_f != 0), for an axis that starts and ends at rest the time at which the quintic's peak
rate 15 D / (8 T) equals the file's v_max / w_max, and an optional per-segment minimum `duration`;
rounded UP to a whole number of samples (the paper says "rounded to the nearest"; rounding up
never shortens the time the law needs). A segment whose path speed would turn negative (the path
traversed backwards, which happens when T is much longer than eq. (6) asks for) is refused.

Cartesian motion: X = P(s(t)), Xd = T_hat s', Xdd = T_hat s'' + kappa_vec s'^2 (kappa_vec = d T_hat /
ds). Joins with a non-zero speed must be tangent (else the velocity would jump). Where the
curvature changes at a join (line into arc) the centripetal part of Xdd jumps by v^2 dkappa: that
is a property of the geometry (the paper's Figure 3 has it) and is reported in `Trajectory.joins`.

Pure: numpy/scipy only; files are read in `rtcontrol.trajectory_file`.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rtcontrol.core.validate import ConfigError, Table, check_number

FloatArray = NDArray[np.float64]

SEGMENT_TYPES = ("line", "arc", "spiral", "spline", "rotate")
RADIUS_LAWS = ("linear", "ease_out", "ease_in")
_EPS_LEN = 1e-9            # m: a shorter path counts as zero length
_EPS_ANGLE = 1e-9          # rad: a smaller rotation counts as none
_TANGENT_TOL = 1e-6        # rad: allowed kink at a join with non-zero speed
_MAX_SEGMENT_S = 3600.0    # s: longer segments are refused (near-zero boundary speeds, typos)
_QUINTIC_PEAK = 15.0 / 8.0  # peak rate of the rest-to-rest law = 15/8 * D / T


# --------------------------------------------------------------------------------------------
# time law
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AxisLaw:
    """One scalar axis over one segment: p(0) = 0, p(T) = D, rates v_i -> v_f, zero end accelerations."""

    T: float
    D: float
    v_i: float
    v_f: float
    A: float
    B: float
    C: float

    @staticmethod
    def solve(T: float, D: float, v_i: float, v_f: float) -> AxisLaw:
        if not T > 0.0:
            raise ValueError(f"segment duration must be > 0, got {T}")
        h = D - v_i * T
        g = (v_f - v_i) * T
        return AxisLaw(T, D, v_i, v_f, A=10.0 * h - 4.0 * g, B=7.0 * g - 15.0 * h, C=6.0 * h - 3.0 * g)

    def eval(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(p, p', p'') at local times t (clipped to [0, T])."""
        t = np.clip(t, 0.0, self.T)
        tau = t / self.T
        A, B, C, T = self.A, self.B, self.C, self.T
        p = self.v_i * t + tau ** 3 * (A + tau * (B + tau * C))
        v = self.v_i + tau ** 2 * (3.0 * A + tau * (4.0 * B + tau * 5.0 * C)) / T
        a = tau * (6.0 * A + tau * (12.0 * B + tau * 20.0 * C)) / (T * T)
        return p, v, a

    def eval_scalar(self, t: float) -> tuple[float, float, float]:
        """`eval` for one time, in plain floats (the real-time reference)."""
        T = self.T
        t = 0.0 if t < 0.0 else (T if t > T else t)
        tau = t / T
        A, B, C = self.A, self.B, self.C
        tau2 = tau * tau
        return (self.v_i * t + tau2 * tau * (A + tau * (B + tau * C)),
                self.v_i + tau2 * (3.0 * A + tau * (4.0 * B + tau * 5.0 * C)) / T,
                tau * (6.0 * A + tau * (12.0 * B + tau * 20.0 * C)) / (T * T))

    def min_rate(self) -> float:
        """Smallest p' over [0, T] (the stationary points of p' are roots of a quadratic in tau)."""
        cands = [0.0, 1.0]
        a2, a1, a0 = 20.0 * self.C, 12.0 * self.B, 6.0 * self.A   # p''(tau) ~ tau (a0 + a1 tau + a2 tau^2)
        if abs(a2) > 1e-300:
            disc = a1 * a1 - 4.0 * a2 * a0
            if disc >= 0.0:
                r = math.sqrt(disc)
                cands += [(-a1 + r) / (2.0 * a2), (-a1 - r) / (2.0 * a2)]
        elif abs(a1) > 1e-300:
            cands.append(-a0 / a1)
        taus = np.array([c for c in cands if 0.0 <= c <= 1.0])
        return float(np.min(self.eval(taus * self.T)[1]))

    @property
    def is_paper_law(self) -> bool:
        """True when the cubic term vanishes, i.e. T is eq. (6)'s t_final (to rounding)."""
        scale = abs(self.D) + abs(self.v_i * self.T) + abs(self.v_f * self.T) + 1e-300
        return abs(self.C) <= 1e-12 * scale


# --------------------------------------------------------------------------------------------
# paths, parametrised by arc length s in [0, length]
# --------------------------------------------------------------------------------------------
def _e(theta: FloatArray) -> FloatArray:
    return np.stack([np.cos(theta), np.sin(theta)], axis=-1)


def _rot90(v: FloatArray) -> FloatArray:
    """E v (90 degrees counter-clockwise), for (..., 2) arrays."""
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


class Path:
    """A planar curve by arc length: point, unit tangent and curvature vector dT/ds."""

    kind = "path"
    length: float
    p0: FloatArray
    p1: FloatArray

    def eval(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        raise NotImplementedError

    def eval_scalar(self, s: float) -> tuple[float, float, float, float, float, float]:
        """(px, py, tx, ty, kx, ky) at one arc length, in plain floats."""
        raise NotImplementedError

    def tangent_at(self, s: float) -> FloatArray:
        return self.eval(np.array([s]))[1][0]

    def curvature_at(self, s: float) -> FloatArray:
        return self.eval(np.array([s]))[2][0]


class PointPath(Path):
    """Zero length: the platform only rotates."""

    kind = "rotate"

    def __init__(self, p: ArrayLike) -> None:
        self.p0 = self.p1 = np.array(p, dtype=float)
        self.length = 0.0

    def eval(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        n = len(s)
        return np.tile(self.p0, (n, 1)), np.zeros((n, 2)), np.zeros((n, 2))

    def eval_scalar(self, s: float) -> tuple[float, float, float, float, float, float]:
        return float(self.p0[0]), float(self.p0[1]), 0.0, 0.0, 0.0, 0.0


class LinePath(Path):
    kind = "line"

    def __init__(self, p0: ArrayLike, p1: ArrayLike) -> None:
        self.p0 = np.array(p0, dtype=float)
        self.p1 = np.array(p1, dtype=float)
        d = self.p1 - self.p0
        self.length = float(np.hypot(d[0], d[1]))
        self.dir = d / self.length if self.length > 0.0 else np.zeros(2)
        self._f = (float(self.p0[0]), float(self.p0[1]), float(self.dir[0]), float(self.dir[1]))

    def eval(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        n = len(s)
        return self.p0 + s[:, None] * self.dir, np.tile(self.dir, (n, 1)), np.zeros((n, 2))

    def eval_scalar(self, s: float) -> tuple[float, float, float, float, float, float]:
        px, py, dx, dy = self._f
        return px + s * dx, py + s * dy, dx, dy, 0.0, 0.0


class ArcPath(Path):
    """Circle arc about `centre` from angle theta0, swept by `sweep` (rad, > 0 counter-clockwise)."""

    kind = "arc"

    def __init__(self, centre: ArrayLike, radius: float, theta0: float, sweep: float) -> None:
        self.centre = np.array(centre, dtype=float)
        self.radius = float(radius)
        self.theta0 = float(theta0)
        self.sweep = float(sweep)
        self.sign = 1.0 if sweep >= 0.0 else -1.0
        self.length = self.radius * abs(self.sweep)
        self.p0 = self.centre + self.radius * _e(np.array(self.theta0))
        self.p1 = self.centre + self.radius * _e(np.array(self.theta0 + self.sweep))

    def eval(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        th = self.theta0 + self.sign * s / self.radius
        er = _e(th)
        return self.centre + self.radius * er, self.sign * _rot90(er), -er / self.radius

    def eval_scalar(self, s: float) -> tuple[float, float, float, float, float, float]:
        R, sg = self.radius, self.sign
        th = self.theta0 + sg * s / R
        c, sn = math.cos(th), math.sin(th)
        return (float(self.centre[0]) + R * c, float(self.centre[1]) + R * sn, -sg * sn, sg * c,
                -c / R, -sn / R)


_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


class CurvePath(Path):
    """A regular curve P(u), u in [0, U], re-parametrised by arc length numerically.

    The length table uses 8-point Gauss-Legendre on sub-intervals aligned with the curve's own
    breakpoints. s -> u: cubic Hermite interpolation of the table (slopes du/ds = 1 / |P'| at the
    nodes), then Newton on L(u) - s, so positions, tangents and curvatures are exact to rounding
    for any s. `eval_scalar` does the same in plain floats (one Newton step) for the real-time tick.
    """

    def _setup(self, breaks: ArrayLike, per_piece: int) -> None:
        b = np.asarray(breaks, dtype=float)
        nodes = [b[0]]
        for lo, hi in zip(b[:-1], b[1:], strict=True):
            nodes.extend(np.linspace(lo, hi, per_piece + 1)[1:])
        self._u = np.array(nodes)
        seg = self._integral_vec(self._u[:-1], self._u[1:])
        self._L = np.concatenate([[0.0], np.cumsum(seg)])
        self._g = self._speed(self._u)
        self.length = float(self._L[-1])
        self.U = float(self._u[-1])
        self.p0 = self._p(np.array([0.0]))[0]
        self.p1 = self._p(np.array([self.U]))[0]
        self._u_list = self._u.tolist()
        self._L_list = self._L.tolist()
        self._g_list = self._g.tolist()
        # 4 points suffice on the short partial interval of the scalar path's Newton step
        x4, w4 = np.polynomial.legendre.leggauss(4)
        self._gl = list(zip(x4.tolist(), w4.tolist(), strict=True))

    # subclasses, scalar: P'(u) and (P, P', P'') as plain floats
    def _dp_s(self, u: float) -> tuple[float, float]:
        raise NotImplementedError

    def _all_s(self, u: float) -> tuple[float, float, float, float, float, float]:
        raise NotImplementedError

    # subclasses: vectorised P(u), P'(u), P''(u) for u of shape (n,)
    def _p(self, u: FloatArray) -> FloatArray:
        raise NotImplementedError

    def _dp(self, u: FloatArray) -> FloatArray:
        raise NotImplementedError

    def _ddp(self, u: FloatArray) -> FloatArray:
        raise NotImplementedError

    def _speed(self, u: FloatArray) -> FloatArray:
        d = self._dp(u)
        return np.hypot(d[:, 0], d[:, 1])

    def _integral(self, lo: float, hi: float) -> float:
        u = 0.5 * (hi - lo) * _GL_X + 0.5 * (hi + lo)
        return float(0.5 * (hi - lo) * np.dot(_GL_W, self._speed(u)))

    def _integral_vec(self, lo: FloatArray, hi: FloatArray) -> FloatArray:
        half = 0.5 * (hi - lo)
        u = half[:, None] * _GL_X[None, :] + (0.5 * (hi + lo))[:, None]
        g = self._speed(u.ravel()).reshape(u.shape)
        return half * (g @ _GL_W)

    def u_of_s(self, s: FloatArray) -> FloatArray:
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        k = np.clip(np.searchsorted(self._L, s, side="right") - 1, 0, len(self._u) - 2)
        h = self._L[k + 1] - self._L[k]
        w = (s - self._L[k]) / h
        w2, w3 = w * w, w * w * w
        u = ((2 * w3 - 3 * w2 + 1) * self._u[k] + (w3 - 2 * w2 + w) * h / self._g[k]
             + (-2 * w3 + 3 * w2) * self._u[k + 1] + (w3 - w2) * h / self._g[k + 1])
        for _ in range(3):
            k = np.clip(np.searchsorted(self._u, u, side="right") - 1, 0, len(self._u) - 2)
            L = self._L[k] + self._integral_vec(self._u[k], u)
            u = np.clip(u - (L - s) / self._speed(u), 0.0, self.U)
        return u

    def eval(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        u = self.u_of_s(s)
        d1 = self._dp(u)
        d2 = self._ddp(u)
        g = np.hypot(d1[:, 0], d1[:, 1])
        T = d1 / g[:, None]
        # dT/ds = (P'' - (T . P'') T) / g^2
        proj = np.sum(T * d2, axis=1)
        K = (d2 - proj[:, None] * T) / (g * g)[:, None]
        return self._p(u), T, K

    def _u_scalar(self, s: float) -> float:
        L, U, G = self._L_list, self._u_list, self._g_list
        s = 0.0 if s < 0.0 else (self.length if s > self.length else s)
        k = min(max(bisect_right(L, s) - 1, 0), len(U) - 2)
        h = L[k + 1] - L[k]
        w = (s - L[k]) / h
        w2 = w * w
        w3 = w2 * w
        u = ((2 * w3 - 3 * w2 + 1) * U[k] + (w3 - 2 * w2 + w) * h / G[k]
             + (-2 * w3 + 3 * w2) * U[k + 1] + (w3 - w2) * h / G[k + 1])
        # one Newton step on L(u) - s; the Hermite guess is already close (4th order)
        lo = U[k]
        half, mid = 0.5 * (u - lo), 0.5 * (u + lo)
        acc = 0.0
        for xg, wg in self._gl:
            dx, dy = self._dp_s(half * xg + mid)
            acc += wg * math.sqrt(dx * dx + dy * dy)
        dx, dy = self._dp_s(u)
        u -= (L[k] + half * acc - s) / math.sqrt(dx * dx + dy * dy)
        return 0.0 if u < 0.0 else (self.U if u > self.U else u)

    def eval_scalar(self, s: float) -> tuple[float, float, float, float, float, float]:
        px, py, d1x, d1y, d2x, d2y = self._all_s(self._u_scalar(s))
        g = math.sqrt(d1x * d1x + d1y * d1y)
        tx, ty = d1x / g, d1y / g
        proj = tx * d2x + ty * d2y
        g2 = g * g
        return px, py, tx, ty, (d2x - proj * tx) / g2, (d2y - proj * ty) / g2


def _radius_law(name: str, lam: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """f, f', f'' of the radius blend f(0) = 0, f(1) = 1."""
    if name == "linear":
        return lam, np.ones_like(lam), np.zeros_like(lam)
    if name == "ease_out":        # f'(1) = f''(1) = 0: ends tangent to its circle, same curvature
        m = 1.0 - lam
        return 1.0 - m ** 3, 3.0 * m ** 2, -6.0 * m
    if name == "ease_in":         # f'(0) = f''(0) = 0: leaves its start circle tangentially
        return lam ** 3, 3.0 * lam ** 2, 6.0 * lam
    raise ValueError(name)


class SpiralPath(CurvePath):
    """P = c + r(lambda) e(theta0 + sweep lambda), r = r0 + (r1 - r0) f(lambda), lambda in [0, 1].

    radius_law "linear" is the Archimedean spiral (r linear in the angle).
    """

    kind = "spiral"

    def __init__(self, centre: ArrayLike, r0: float, r1: float, theta0: float, sweep: float,
                 radius_law: str = "linear") -> None:
        self.centre = np.array(centre, dtype=float)
        self.r0, self.r1 = float(r0), float(r1)
        self.theta0, self.sweep = float(theta0), float(sweep)
        self.radius_law = radius_law
        # |P'| = 0 where r = 0 and dr/dlambda = 0: a cusp, no tangent, no arc-length parametrisation
        if ((radius_law == "ease_in" and self.r0 <= _EPS_LEN)
                or (radius_law == "ease_out" and self.r1 <= _EPS_LEN)):
            raise ValueError(f"radius_law {radius_law!r} with radius 0 at the "
                             f"{'start' if radius_law == 'ease_in' else 'end'} makes a cusp there")
        pieces = max(64, int(math.ceil(abs(sweep) / (2.0 * math.pi) * 256)))
        self._setup([0.0, 1.0], pieces)

    def _parts(self, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        f, df, ddf = _radius_law(self.radius_law, u)
        dr = self.r1 - self.r0
        return self.r0 + dr * f, dr * df, dr * ddf, _e(self.theta0 + self.sweep * u)

    def _p(self, u: FloatArray) -> FloatArray:
        r, _, _, e = self._parts(u)
        return self.centre + r[:, None] * e

    def _dp(self, u: FloatArray) -> FloatArray:
        r, dr, _, e = self._parts(u)
        return dr[:, None] * e + (r * self.sweep)[:, None] * _rot90(e)

    def _ddp(self, u: FloatArray) -> FloatArray:
        r, dr, ddr, e = self._parts(u)
        w = self.sweep
        return (ddr - r * w * w)[:, None] * e + (2.0 * dr * w)[:, None] * _rot90(e)

    def _parts_s(self, u: float) -> tuple[float, float, float, float, float]:
        law = self.radius_law
        if law == "linear":
            f, df, ddf = u, 1.0, 0.0
        elif law == "ease_out":
            m = 1.0 - u
            f, df, ddf = 1.0 - m * m * m, 3.0 * m * m, -6.0 * m
        else:
            f, df, ddf = u * u * u, 3.0 * u * u, 6.0 * u
        dr = self.r1 - self.r0
        th = self.theta0 + self.sweep * u
        return self.r0 + dr * f, dr * df, dr * ddf, math.cos(th), math.sin(th)

    def _dp_s(self, u: float) -> tuple[float, float]:
        r, dr, _, c, sn = self._parts_s(u)
        rw = r * self.sweep
        return dr * c - rw * sn, dr * sn + rw * c

    def _all_s(self, u: float) -> tuple[float, float, float, float, float, float]:
        r, dr, ddr, c, sn = self._parts_s(u)
        w = self.sweep
        rw = r * w
        a, b = ddr - r * w * w, 2.0 * dr * w
        cx, cy = float(self.centre[0]), float(self.centre[1])
        return (cx + r * c, cy + r * sn, dr * c - rw * sn, dr * sn + rw * c, a * c - b * sn, a * sn + b * c)


def cubic_spline_coefficients(u: FloatArray, y: FloatArray, d_start: FloatArray | None,
                              d_end: FloatArray | None) -> FloatArray:
    """C2 interpolating cubic through (u_i, y_i), y of shape (n, dim); end slopes given or natural.

    Returns c of shape (n - 1, 4, dim): on piece i, y(u) = ((c0 h + c1) h + c2) h + c3, h = u - u_i
    (Hermite form: c3 = y_i, c2 = the node slope m_i from the tridiagonal C2 system).
    """
    n = len(u)
    h = np.diff(u)
    delta = np.diff(y, axis=0) / h[:, None]
    M = np.zeros((n, n))
    rhs = np.zeros_like(y, dtype=float)
    if d_start is not None:
        M[0, 0] = 1.0
        rhs[0] = d_start
    else:                                   # natural: y''(u_0) = 0
        M[0, 0], M[0, 1] = 2.0, 1.0
        rhs[0] = 3.0 * delta[0]
    if d_end is not None:
        M[-1, -1] = 1.0
        rhs[-1] = d_end
    else:
        M[-1, -2], M[-1, -1] = 1.0, 2.0
        rhs[-1] = 3.0 * delta[-1]
    for i in range(1, n - 1):
        M[i, i - 1] = h[i]
        M[i, i] = 2.0 * (h[i - 1] + h[i])
        M[i, i + 1] = h[i - 1]
        rhs[i] = 3.0 * (h[i] * delta[i - 1] + h[i - 1] * delta[i])
    m = np.linalg.solve(M, rhs)
    c = np.empty((n - 1, 4, y.shape[1]))
    c[:, 0] = (m[:-1] + m[1:] - 2.0 * delta) / (h * h)[:, None]
    c[:, 1] = (3.0 * delta - 2.0 * m[:-1] - m[1:]) / h[:, None]
    c[:, 2] = m[:-1]
    c[:, 3] = y[:-1]
    return c


class SplinePath(CurvePath):
    """Interpolating cubic spline through points (piecewise Ferguson cubics, C2), by chord length.

    The parameter is the cumulative chord length, so a given end tangent (unit vector) is also
    the end derivative; without one the end is natural (zero second derivative).
    """

    kind = "spline"

    def __init__(self, points: FloatArray, start_tangent: FloatArray | None,
                 end_tangent: FloatArray | None) -> None:
        points = np.asarray(points, dtype=float)
        chords = np.hypot(*np.diff(points, axis=0).T)
        u = np.concatenate([[0.0], np.cumsum(chords)])
        self.points = points
        self._knots = u
        self._c = cubic_spline_coefficients(u, points, start_tangent, end_tangent)
        self._breaks = u.tolist()
        self._coef = [[[float(self._c[i, j, d]) for j in range(4)] for d in range(2)]
                      for i in range(len(u) - 1)]
        self._setup(u, 32)
        speeds = self._speed(np.linspace(0.0, self.U, 64 * len(points) + 1))
        if float(np.min(speeds)) < 1e-6 * float(np.max(speeds)):
            raise ValueError("the spline through these points has a cusp (it stops and turns)")

    def _pieces(self, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        i = np.clip(np.searchsorted(self._knots, u, side="right") - 1, 0, len(self._c) - 1)
        return (u - self._knots[i])[:, None], self._c[i]

    def _p(self, u: FloatArray) -> FloatArray:
        h, c = self._pieces(u)
        return ((c[:, 0] * h + c[:, 1]) * h + c[:, 2]) * h + c[:, 3]

    def _dp(self, u: FloatArray) -> FloatArray:
        h, c = self._pieces(u)
        return (3.0 * c[:, 0] * h + 2.0 * c[:, 1]) * h + c[:, 2]

    def _ddp(self, u: FloatArray) -> FloatArray:
        h, c = self._pieces(u)
        return 6.0 * c[:, 0] * h + 2.0 * c[:, 1]

    def _piece(self, u: float) -> tuple[float, list[list[float]]]:
        i = min(max(bisect_right(self._breaks, u) - 1, 0), len(self._coef) - 1)
        return u - self._breaks[i], self._coef[i]

    def _dp_s(self, u: float) -> tuple[float, float]:
        h, cf = self._piece(u)
        return tuple(3.0 * c[0] * h * h + 2.0 * c[1] * h + c[2] for c in cf)  # type: ignore[return-value]

    def _all_s(self, u: float) -> tuple[float, float, float, float, float, float]:
        h, (cx, cy) = self._piece(u)
        return (((cx[0] * h + cx[1]) * h + cx[2]) * h + cx[3], ((cy[0] * h + cy[1]) * h + cy[2]) * h + cy[3],
                3.0 * cx[0] * h * h + 2.0 * cx[1] * h + cx[2], 3.0 * cy[0] * h * h + 2.0 * cy[1] * h + cy[2],
                6.0 * cx[0] * h + 2.0 * cx[1], 6.0 * cy[0] * h + 2.0 * cy[1])


# --------------------------------------------------------------------------------------------
# segments and the trajectory
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Segment:
    """One planned segment. Times are absolute (s), samples k0 .. k0 + n at Ts."""

    index: int                 # 0-based position in the file
    kind: str
    path: Path
    psi0: float
    psi1: float
    t0: float
    k0: int
    n: int                     # duration in samples
    s_law: AxisLaw | None      # None for zero length
    psi_law: AxisLaw | None    # None for zero rotation
    v_start: float
    v_end: float
    w_start: float
    w_end: float
    t_eq6: float | None        # largest eq. (6) time before rounding (None: limits/duration set T)

    @property
    def duration(self) -> float:
        return self.t1 - self.t0

    @property
    def t1(self) -> float:
        return self.t0 + self._T

    @property
    def _T(self) -> float:
        law = self.s_law or self.psi_law
        return law.T if law is not None else 0.0

    @property
    def length(self) -> float:
        return self.path.length

    @property
    def label(self) -> str:
        return f"segment {self.index + 1} ({self.kind})"

    def eval(self, t_local: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(X, Xd, Xdd), each (n, 3), at local times in [0, duration]."""
        t_local = np.atleast_1d(np.asarray(t_local, dtype=float))
        n = len(t_local)
        X = np.empty((n, 3))
        Xd = np.zeros((n, 3))
        Xdd = np.zeros((n, 3))
        if self.s_law is not None:
            s, sd, sdd = self.s_law.eval(t_local)
            P, Tn, K = self.path.eval(s)
            X[:, :2] = P
            Xd[:, :2] = Tn * sd[:, None]
            Xdd[:, :2] = Tn * sdd[:, None] + K * (sd * sd)[:, None]
        else:
            X[:, :2] = self.path.p0
        if self.psi_law is not None:
            p, w, a = self.psi_law.eval(t_local)
            X[:, 2] = self.psi0 + p
            Xd[:, 2] = w
            Xdd[:, 2] = a
        else:
            X[:, 2] = self.psi0
        return X, Xd, Xdd


    def eval_scalar(self, tl: float) -> tuple[list[float], list[float], list[float]]:
        """`eval` at one local time, as lists of plain floats (the real-time reference)."""
        X = [0.0, 0.0, self.psi0]
        Xd = [0.0, 0.0, 0.0]
        Xdd = [0.0, 0.0, 0.0]
        if self.s_law is not None:
            s, sd, sdd = self.s_law.eval_scalar(tl)
            px, py, tx, ty, kx, ky = self.path.eval_scalar(s)
            sd2 = sd * sd
            X[0], X[1] = px, py
            Xd[0], Xd[1] = tx * sd, ty * sd
            Xdd[0], Xdd[1] = tx * sdd + kx * sd2, ty * sdd + ky * sd2
        else:
            X[0], X[1] = float(self.path.p0[0]), float(self.path.p0[1])
        if self.psi_law is not None:
            p, w, a = self.psi_law.eval_scalar(tl)
            X[2] = self.psi0 + p
            Xd[2], Xdd[2] = w, a
        return X, Xd, Xdd


@dataclass(frozen=True)
class Join:
    """The boundary between segments `before` and `before + 1` (0-based)."""

    before: int
    time: float
    speed: float               # path speed at the join, m/s
    rate: float                # psi rate at the join, rad/s
    kink: float                # angle between the tangents, rad (0 when the speed is 0 or tangent)
    accel_jump: float          # |Xdd after - Xdd before| at the join (centripetal part), m/s^2


@dataclass
class Trajectory:
    """A planned trajectory, pre-sampled at Ts (eq. 15): t (n,), X, Xd, Xdd (n, 3).

    Before t = 0 and after the end, the reference is the start / final pose at rest.
    """

    Ts: float
    start: FloatArray
    segments: list[Segment]
    joins: list[Join]
    name: str = ""
    source: str = ""
    t: FloatArray = field(init=False)
    X: FloatArray = field(init=False)
    Xd: FloatArray = field(init=False)
    Xdd: FloatArray = field(init=False)
    segment_index: NDArray[np.int64] = field(init=False)

    def __post_init__(self) -> None:
        self.start = np.asarray(self.start, dtype=float)
        n_total = sum(s.n for s in self.segments)
        self.t = np.arange(n_total + 1, dtype=np.float64) * float(self.Ts)
        self.X = np.empty((n_total + 1, 3))
        self.Xd = np.zeros((n_total + 1, 3))
        self.Xdd = np.zeros((n_total + 1, 3))
        self.segment_index = np.zeros(n_total + 1, dtype=np.int64)
        self.X[0] = self.start
        self._t0 = [s.t0 for s in self.segments]
        self._duration = float(self.t[-1])
        for j, seg in enumerate(self.segments):
            k = np.arange(seg.k0, seg.k0 + seg.n)
            X, Xd, Xdd = seg.eval(k * self.Ts - seg.t0)
            self.X[k], self.Xd[k], self.Xdd[k] = X, Xd, Xdd
            self.segment_index[k] = j
        if self.segments:
            last = self.segments[-1]
            X, Xd, Xdd = last.eval(np.array([last.duration]))
            self.X[-1], self.Xd[-1], self.Xdd[-1] = X[0], Xd[0], Xdd[0]
            self.segment_index[-1] = len(self.segments) - 1
        self._end = [float(v) for v in self.X[-1]]

    # -- facts ------------------------------------------------------------------------------
    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def n_samples(self) -> int:
        return len(self.t)

    @property
    def end(self) -> FloatArray:
        return self.X[-1].copy()

    @property
    def length(self) -> float:
        return float(sum(s.length for s in self.segments))

    def segment_at(self, t: float) -> int:
        """0-based index of the segment active at time t (clamped to the first / last)."""
        if not self.segments:
            return -1
        return max(0, min(len(self.segments) - 1, bisect_right(self._t0, t) - 1))

    # -- evaluation -------------------------------------------------------------------------
    def sample(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(X, Xd, Xdd) at any time t from the time law itself (not from the samples).

        At rest with the start pose before t = 0 and with the final pose after the end.
        """
        X, Xd, Xdd = self.sample_lists(t)
        return np.array(X), np.array(Xd), np.array(Xdd)

    def sample_lists(self, t: float) -> tuple[list[float], list[float], list[float]]:
        """`sample` as lists of plain floats (cheaper in the real-time tick)."""
        t = float(t)
        if not self.segments or t < 0.0:
            return [float(v) for v in self.X[0]], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        if t > self._duration:
            return list(self._end), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        seg = self.segments[max(0, bisect_right(self._t0, t) - 1)]
        return seg.eval_scalar(t - seg.t0)

    def window(self, k: int, n: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Samples k .. k + n - 1, padded with the final pose at rest after the end (a horizon)."""
        last = len(self.t) - 1
        idx = np.clip(np.arange(k, k + n), 0, last)
        X = self.X[idx]
        Xd = self.Xd[idx].copy()
        Xdd = self.Xdd[idx].copy()
        after = np.arange(k, k + n) > last
        Xd[after] = 0.0
        Xdd[after] = 0.0
        return X, Xd, Xdd

    def pairs(self) -> FloatArray:
        """The ordered pairs of eq. (15): rows [t, x, y, psi, xd, yd, psid, xdd, ydd, psidd]."""
        return np.column_stack([self.t, self.X, self.Xd, self.Xdd])


# --------------------------------------------------------------------------------------------
# planning
# --------------------------------------------------------------------------------------------
def _samples(T: float, Ts: float) -> int:
    """Whole samples covering T, rounded up (a hair of floating-point slack is not a sample)."""
    return max(1, int(math.ceil(T / Ts - 1e-9)))


@dataclass
class _SegmentSpec:
    index: int
    kind: str
    path: Path
    psi0: float
    psi1: float
    v_end: float
    w_end: float
    duration: float | None
    table: Table


def _axis_times(D: float, v_i: float, v_f: float, limit: float | None) -> tuple[float | None, float | None]:
    """(eq. 6 time, time from the rest-to-rest limit) for one axis; None where not defined."""
    if abs(D) <= 0.0:
        return None, None
    if v_i + v_f != 0.0:
        t = 2.0 * D / (v_i + v_f)
        return t, None
    if limit is not None:
        return None, _QUINTIC_PEAK * abs(D) / limit
    return None, None


def _plan(specs: list[_SegmentSpec], start: FloatArray, Ts: float, v_max: float | None,
          w_max: float | None, source: str, name: str) -> Trajectory:
    segments: list[Segment] = []
    joins: list[Join] = []
    v_prev, w_prev = 0.0, 0.0
    k0 = 0
    for spec in specs:
        seg_name = f"segment {spec.index + 1} ({spec.kind})"
        label = f"{seg_name} starting at t = {k0 * Ts:.3f} s"
        key = spec.table.path
        S = spec.path.length
        dpsi = spec.psi1 - spec.psi0
        has_s = S > 0.0
        has_psi = dpsi != 0.0
        if not has_s and abs(dpsi) <= _EPS_ANGLE:
            raise ConfigError(key, f"{label} has zero length and zero rotation", source)
        v_i, v_f = v_prev, spec.v_end
        if not has_s and (v_i != 0.0 or v_f != 0.0):
            raise ConfigError(key, f"{label} has zero length, so the path speed at both its ends must be 0 "
                              f"(got {v_i} and {v_f} m/s)", source)
        if not has_psi and (w_prev != 0.0 or spec.w_end != 0.0):
            raise ConfigError(key, f"{label} has no rotation, so the psi rate at both its ends must be 0 "
                              f"(got {w_prev} and {spec.w_end} rad/s)", source)
        t1, t1_lim = _axis_times(S, v_i, v_f, v_max) if has_s else (None, None)
        t2, t2_lim = _axis_times(dpsi, w_prev, spec.w_end, w_max) if has_psi else (None, None)
        for t_eq, axis, unit in ((t1, "path", "m/s"), (t2, "rotation", "rad/s")):
            if t_eq is not None and t_eq <= 0.0:
                raise ConfigError(key, f"{label}: eq. (6) gives a non-positive time for the {axis} "
                                  f"({t_eq:.4g} s); the boundary rates ({unit}) point against the motion",
                                  source)
        cands = [c for c in (t1, t2, t1_lim, t2_lim, spec.duration) if c is not None]
        if not cands:
            raise ConfigError(key, f"{label} starts and ends at rest, so eq. (6) gives no duration: give "
                              "`duration` for the segment or `v_max` / `w_max` for the file", source)
        T_need = max(cands)
        if T_need > _MAX_SEGMENT_S:
            raise ConfigError(key, f"{label} would take {T_need:.4g} s (limit {_MAX_SEGMENT_S:.0f} s): "
                              "boundary speeds near zero? (eq. 6: t = 2 s / (v_i + v_f))", source)
        n = _samples(T_need, Ts)
        T = n * Ts
        t_eq6 = max((c for c in (t1, t2) if c is not None), default=None)
        s_law = AxisLaw.solve(T, S, v_i, v_f) if has_s else None
        psi_law = AxisLaw.solve(T, dpsi, w_prev, spec.w_end) if has_psi else None
        if s_law is not None:
            vmin = s_law.min_rate()
            if vmin < -1e-9 * max(1.0, abs(v_i), abs(v_f)):
                eq6 = f"{t1:.4g} s" if t1 is not None else "none"
                raise ConfigError(key, f"{label}: with duration {T:.4g} s (eq. 6 for the path: {eq6}) "
                                  f"the path speed would turn negative ({vmin:.3g} m/s), i.e. run "
                                  "backwards; raise the boundary speeds or split the segment", source)
        # joins: tangency where the speed is non-zero, and the acceleration step
        if segments:
            prev = segments[-1]
            kink, jump = 0.0, 0.0
            if has_s and prev.length > _EPS_LEN:
                ta = prev.path.tangent_at(prev.length)
                tb = spec.path.tangent_at(0.0)
                kink = abs(math.atan2(ta[0] * tb[1] - ta[1] * tb[0], float(np.dot(ta, tb))))
                if v_i != 0.0 and kink > _TANGENT_TOL:
                    raise ConfigError(key, f"{seg_name} starts with a corner of {math.degrees(kink):.3f} deg "
                                      f"against segment {prev.index + 1} at t = {k0 * Ts:.4f} s while the "
                                      f"path speed there is {v_i} m/s (the velocity would jump): make the "
                                      "segments tangent or set v_end = 0 at the join", source)
                ka = prev.path.curvature_at(prev.length)
                kb = spec.path.curvature_at(0.0)
                jump = float(np.hypot(*(kb - ka))) * v_i * v_i
            joins.append(Join(before=prev.index, time=k0 * Ts, speed=v_i, rate=w_prev, kink=kink,
                              accel_jump=jump))
        segments.append(Segment(
            index=spec.index, kind=spec.kind, path=spec.path, psi0=spec.psi0, psi1=spec.psi1,
            t0=k0 * Ts, k0=k0, n=n, s_law=s_law, psi_law=psi_law, v_start=v_i, v_end=v_f,
            w_start=w_prev, w_end=spec.w_end, t_eq6=t_eq6))
        k0 += n
        v_prev, w_prev = v_f, spec.w_end
    if specs and (v_prev != 0.0 or w_prev != 0.0):
        last = specs[-1]
        raise ConfigError(last.table.path, f"segment {last.index + 1} ({last.kind}): the trajectory "
                          f"must end at rest (v_end = 0 and w_end = 0), got {v_prev} m/s and "
                          f"{w_prev} rad/s", source)
    return Trajectory(Ts=Ts, start=start, segments=segments, joins=joins, name=name, source=source)


def _check_Ts(Ts: float) -> float:
    return check_number(Ts, "Ts", "", positive=True)


def _heading_in(t: Table, name: str) -> FloatArray | None:
    if not t.has(name):
        return None
    a = math.radians(t.number(name))
    return np.array([math.cos(a), math.sin(a)])


def _parse_segment(t: Table, index: int, p: FloatArray, psi: float,
                   prev_tangent: FloatArray | None) -> _SegmentSpec:
    kind = t.string("type", choices=SEGMENT_TYPES)
    label = f"segment {index + 1} ({kind})"

    def bad(key: str, msg: str) -> ConfigError:
        return t.error(key, f"{label}: {msg}")

    path: Path
    if kind == "line":
        path = LinePath(p, t.vector("to", 2))
        if path.length <= _EPS_LEN:          # "to" the same point: a rotation in place
            path = PointPath(p)
    elif kind == "rotate":
        path = PointPath(p)
    elif kind == "arc":
        sweep = math.radians(t.number("sweep_deg"))
        if sweep == 0.0:
            raise bad("sweep_deg", "must not be 0")
        if t.has("centre"):
            if t.has("radius"):
                raise bad("radius", "give either `centre` or `radius` (a tangent arc), not both")
            c = np.array(t.vector("centre", 2))
            R = float(np.hypot(*(p - c)))
            if R <= _EPS_LEN:
                raise bad("centre", "the arc's centre is its start point (radius 0)")
        else:
            R = t.number("radius", positive=True)
            heading = _heading_in(t, "start_heading_deg")
            tan = heading if heading is not None else prev_tangent
            if tan is None:
                raise bad("radius", "a tangent arc needs a previous segment with a direction or "
                          "`start_heading_deg`; or give `centre`")
            left = np.array([-tan[1], tan[0]])
            c = p + (R if sweep > 0.0 else -R) * left
        theta0 = math.atan2(p[1] - c[1], p[0] - c[0])
        path = ArcPath(c, R, theta0, sweep)
    elif kind == "spiral":
        sweep = math.radians(t.number("sweep_deg"))
        if sweep == 0.0:
            raise bad("sweep_deg", "must not be 0")
        c = np.array(t.vector("centre", 2))
        r1 = t.number("radius_end", nonnegative=True)
        law = t.string("radius_law", "linear", choices=RADIUS_LAWS)
        r0 = float(np.hypot(*(p - c)))
        if r0 <= _EPS_LEN:
            r0 = 0.0
            if not t.has("start_angle_deg"):
                raise bad("start_angle_deg", "the spiral starts at its centre: give the start direction "
                          "`start_angle_deg`")
            theta0 = math.radians(t.number("start_angle_deg"))
        else:
            if t.has("start_angle_deg"):
                raise bad("start_angle_deg", "only for a spiral that starts at its centre (otherwise the "
                          "start point sets the angle)")
            theta0 = math.atan2(p[1] - c[1], p[0] - c[0])
        if abs(r1 - r0) <= _EPS_LEN:
            raise bad("radius_end", f"equals the start radius {r0:.6g} m: use an arc")
        try:
            path = SpiralPath(c, r0, r1, theta0, sweep, law)
        except ValueError as exc:
            raise bad("radius_law", str(exc)) from None
    else:  # spline
        raw = t.raw("points")
        if not isinstance(raw, list) or len(raw) < 1:
            raise bad("points", "expected a list of [x, y] points (the start point is the previous end)")
        pts = [p]
        for j, q in enumerate(raw):
            sub = Table({"p": q}, t.key(f"points[{j}]"), t.source)
            pts.append(np.array(sub.vector("p", 2)))
        P = np.array(pts)
        chords = np.hypot(*np.diff(P, axis=0).T)
        if np.any(chords <= _EPS_LEN):
            j = int(np.argmax(chords <= _EPS_LEN))
            raise bad(f"points[{j}]", "repeats the point before it")
        start_tan = _heading_in(t, "start_heading_deg")
        if start_tan is None:
            start_tan = prev_tangent
        end_tan = _heading_in(t, "end_heading_deg")
        try:
            path = SplinePath(P, start_tan, end_tan)
        except ValueError as exc:
            raise bad("points", str(exc)) from None
    psi1 = t.number("psi", psi)
    v_end = t.number("v_end", 0.0, nonnegative=True)
    w_end = t.number("w_end", 0.0)
    duration = t.number("duration", positive=True) if t.has("duration") else None
    unknown = t.unknown_keys()
    if unknown:
        raise ConfigError(unknown[0], f"{label}: unknown key (allowed for {kind}: "
                          f"{', '.join(_ALLOWED[kind])})", t.source)
    return _SegmentSpec(index, kind, path, psi, psi1, v_end, w_end, duration, t)


_COMMON_KEYS = ("type", "psi", "v_end", "w_end", "duration")
_ALLOWED = {
    "line": _COMMON_KEYS + ("to",),
    "rotate": _COMMON_KEYS,
    "arc": _COMMON_KEYS + ("sweep_deg", "centre", "radius", "start_heading_deg"),
    "spiral": _COMMON_KEYS + ("sweep_deg", "centre", "radius_end", "radius_law", "start_angle_deg"),
    "spline": _COMMON_KEYS + ("points", "start_heading_deg", "end_heading_deg"),
}


def trajectory_from_dict(data: Mapping[str, Any], source: str = "", Ts: float = 0.002) -> Trajectory:
    """Plan the trajectory described by a parsed TOML dict (format: docs/trajectory.md).

    Raises ConfigError naming the segment and key for any invalid or infeasible description.
    """
    Ts = check_number(Ts, "Ts", source, positive=True)
    root = Table(data, "", source)
    name = root.string("name", "")
    root.string("description", "")
    start = np.array(root.vector("start", 3), dtype=float)
    v_max = root.number("v_max", positive=True) if root.has("v_max") else None
    w_max = root.number("w_max", positive=True) if root.has("w_max") else None
    raw = root.raw("segments")
    if not isinstance(raw, list) or not raw:
        raise root.error("segments", "expected a non-empty array of tables ([[segments]])")
    unknown = root.unknown_keys()
    if unknown:
        raise ConfigError(unknown[0], "unknown key (allowed: name, description, start, v_max, w_max, "
                          "segments)", source)
    specs: list[_SegmentSpec] = []
    p = start[:2].copy()
    psi = float(start[2])
    tangent: FloatArray | None = None
    for i, item in enumerate(raw):
        t = Table(item, f"segments[{i}]", source)
        spec = _parse_segment(t, i, p, psi, tangent)
        specs.append(spec)
        p = np.array(spec.path.p1, dtype=float)
        psi = spec.psi1
        if spec.path.length > _EPS_LEN:
            tangent = spec.path.tangent_at(spec.path.length)
    return _plan(specs, start, Ts, v_max, w_max, source, name)


def plan_point_to_point(x_from: Sequence[float], x_to: Sequence[float], Ts: float, v_max: float,
                        w_max: float) -> Trajectory:
    """A rest-to-rest straight move with simultaneous rotation (e.g. move-to-start).

    Duration: the shortest whole number of samples in which neither the quintic's peak speed
    (15/8 s / T) exceeds v_max nor its peak rate exceeds w_max. Equal poses give a trajectory of
    duration 0 (one sample).
    """
    Ts = _check_Ts(Ts)
    v_max = check_number(v_max, "v_max", "", positive=True)
    w_max = check_number(w_max, "w_max", "", positive=True)
    a = np.asarray(x_from, dtype=float).reshape(3)
    b = np.asarray(x_to, dtype=float).reshape(3)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("poses must be finite")
    path: Path = LinePath(a[:2], b[:2])
    if path.length <= _EPS_LEN:
        path = PointPath(a[:2])
    if path.length == 0.0 and abs(b[2] - a[2]) <= _EPS_ANGLE:
        return Trajectory(Ts=Ts, start=a, segments=[], joins=[], name="hold", source="")
    spec = _SegmentSpec(0, path.kind, path, float(a[2]), float(b[2]), 0.0, 0.0, None,
                        Table({}, "move", ""))
    return _plan([spec], a, Ts, v_max, w_max, "", "move")
