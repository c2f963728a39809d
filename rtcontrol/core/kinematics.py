"""Inverse kinematics, Jacobians and singularity measures of the planar 4-RRR (robot.md section 4).

Scalar Python on purpose: a pose is 3 numbers and a leg 2 angles, and per-call numpy overhead
would dominate the 2 ms tick. Pose X = (x, y, psi); drive angles q_i measured at A_i from +x;
distal arm angles beta_i; all angles in rad.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.smallmath import J12, sigma_min43

TWO_PI = 2.0 * math.pi
# math's atan2 and acos held once (compiled: a C static, not a look-up in the math module per call;
# the same functions, so the same results)
_ATAN2: Final = math.atan2
_ACOS: Final = math.acos


class Unreachable(ValueError):
    """The pose cannot be assembled: a leg is stretched beyond l1 + l2 or folded below |l1 - l2|."""

    def __init__(self, leg: int, rho: float, lo: float, hi: float) -> None:
        self.leg = leg
        self.rho = rho
        super().__init__(f"leg {leg + 1}: distance drive-to-platform {rho:.4f} m outside "
                         f"[{lo:.4f}, {hi:.4f}] m")


def unwrap_to(angle: float, ref: float) -> float:
    """angle + 2 pi k closest to ref."""
    return angle + TWO_PI * round_half_even((ref - angle) / TWO_PI)


def round_half_even(u: float) -> int:
    """round(u) (ties to even; ValueError for NaN, OverflowError for +-inf, as round raises) from
    math.floor, which the compiled build calls natively (round() is a call into Python)."""
    if -0.5 < u < 0.5:
        return 0
    f = math.floor(u)
    d = u - f        # exact: floor(u) and u are within a factor of 2 of each other (Sterbenz)
    if d > 0.5:
        return f + 1
    if d < 0.5:
        return f
    return f + (f & 1)


@dataclass(slots=True)
class LegSolution:
    """Everything the inverse kinematics knows about one pose (lists of four, one per leg)."""

    q: list[float]          # drive angles
    beta: list[float]       # distal-arm absolute angles
    s: list[float]          # sin(beta_i - q_i)
    c: list[float]          # cos(beta_i - q_i)
    u: list[tuple[float, float]]   # unit vector of the distal arm, e(beta_i)
    r: list[tuple[float, float]]   # attachment vector Rot(psi) b_i
    J1: list[list[float]]   # 4x3, qd = J1 Xd
    J2: list[list[float]]   # 4x3, betad = J2 Xd

    @property
    def min_abs_sin(self) -> float:
        return min(abs(v) for v in self.s)


class Kinematics:
    """Kinematics of one robot model. Cheap to construct; holds plain floats."""

    def __init__(self, params: RobotParams) -> None:
        self.params = params
        # fixed-length tuples: compiled, unpacking one is two reads, not a generic iteration
        self.A: list[tuple[float, float]] = [(float(a[0]), float(a[1])) for a in params.drive_axes]
        self.l1 = [float(v) for v in params.l1]
        self.l2 = [float(v) for v in params.l2]
        self.b: list[tuple[float, float]] = [(float(p[0]), float(p[1])) for p in params.attachments]
        self.sigma = [float(s) for s in params.sigma]
        # per leg (bx, by, ax, ay, l1, l2, sigma) in one tuple: compiled, one list read per leg
        self._legs: list[tuple[float, float, float, float, float, float, float]] = [
            (self.b[i][0], self.b[i][1], self.A[i][0], self.A[i][1], self.l1[i], self.l2[i], self.sigma[i])
            for i in range(4)]

    # -- position level ---------------------------------------------------------------------
    def ik(self, x: float, y: float, psi: float, q_ref: Sequence[float] | None = None) -> list[float]:
        """q1 = f1(X) (eq. 22): the four drive angles, unwrapped towards q_ref when given."""
        cp, sp = math.cos(psi), math.sin(psi)
        out = [0.0, 0.0, 0.0, 0.0]
        for i in range(4):
            bx, by = self.b[i]
            ax, ay = self.A[i]
            dx = x + cp * bx - sp * by - ax
            dy = y + sp * bx + cp * by - ay
            l1, l2 = self.l1[i], self.l2[i]
            rho = math.sqrt(dx * dx + dy * dy)
            ca = (l1 * l1 + rho * rho - l2 * l2) / (2.0 * l1 * rho) if rho > 0.0 else 2.0
            if not -1.0 <= ca <= 1.0:
                raise Unreachable(i, rho, abs(l1 - l2), l1 + l2)
            q = math.atan2(dy, dx) + self.sigma[i] * math.acos(ca)
            if q_ref is not None:
                q = unwrap_to(q, q_ref[i])
            out[i] = q
        return out

    def ik_jacobian(self, x: float, y: float, psi: float,
                    q_ref: Sequence[float] | None = None) -> tuple[list[float], list[list[float]]]:
        """q1(X) and J1(X) in one pass (the feedback DK needs both at the same pose)."""
        return self.ik_jacobian_list(x, y, psi, None if q_ref is None else [float(v) for v in q_ref])

    def ik_jacobian_list(self, x: float, y: float, psi: float,
                         q_ref: list[float] | None) -> tuple[list[float], list[list[float]]]:
        """`ik_jacobian` with q_ref a list."""
        cp, sp = math.cos(psi), math.sin(psi)
        qs = [0.0, 0.0, 0.0, 0.0]
        J: list[list[float]] = [[], [], [], []]
        for i in range(4):
            q, j0, j1, j2 = self._leg(i, x, y, cp, sp)
            J[i] = [j0, j1, j2]
            if q_ref is not None:
                q = unwrap_to(q, q_ref[i])
            qs[i] = q
        return qs, J

    def ik_jacobian12(self, x: float, y: float, psi: float,
                      q_ref: list[float] | None) -> tuple[list[float], J12]:
        """`ik_jacobian_list` with J1 as one unboxed tuple of its 12 entries, row by row (the
        per-cycle call): the same operations, leg by leg in the same order."""
        cp, sp = math.cos(psi), math.sin(psi)
        q0, a0, a1, a2 = self._leg(0, x, y, cp, sp)
        if q_ref is not None:
            q0 = unwrap_to(q0, q_ref[0])
        q1, b0, b1, b2 = self._leg(1, x, y, cp, sp)
        if q_ref is not None:
            q1 = unwrap_to(q1, q_ref[1])
        q2, c0, c1, c2 = self._leg(2, x, y, cp, sp)
        if q_ref is not None:
            q2 = unwrap_to(q2, q_ref[2])
        q3, d0, d1, d2 = self._leg(3, x, y, cp, sp)
        if q_ref is not None:
            q3 = unwrap_to(q3, q_ref[3])
        return [q0, q1, q2, q3], (a0, a1, a2, b0, b1, b2, c0, c1, c2, d0, d1, d2)

    def _leg(self, i: int, x: float, y: float, cp: float, sp: float) -> tuple[float, float, float, float]:
        """Leg i at the pose (x, y, psi), cp, sp = cos psi, sin psi: (q_i, not unwrapped, its J1 row)."""
        bx, by, ax, ay, l1, l2, sg = self._legs[i]
        rx = cp * bx - sp * by
        ry = sp * bx + cp * by
        cx, cy = x + rx, y + ry
        dx, dy = cx - ax, cy - ay
        rho = math.sqrt(dx * dx + dy * dy)
        ca = (l1 * l1 + rho * rho - l2 * l2) / (2.0 * l1 * rho) if rho > 0.0 else 2.0
        if not -1.0 <= ca <= 1.0:
            raise Unreachable(i, rho, abs(l1 - l2), l1 + l2)
        q = _ATAN2(dy, dx) + sg * _ACOS(ca)
        cq, sq = math.cos(q), math.sin(q)
        ux = (cx - ax - l1 * cq) / l2
        uy = (cy - ay - l1 * sq) / l2
        # sin(beta - q) = cross(e(q), u)
        s = cq * uy - sq * ux
        k = 1.0 / (l1 * s)
        return q, ux * k, uy * k, (rx * uy - ry * ux) * k

    def solve(self, x: float, y: float, psi: float, q_ref: Sequence[float] | None = None) -> LegSolution:
        """Full inverse kinematics: drive and passive angles, J1, J2 and the leg conditions."""
        cp, sp = math.cos(psi), math.sin(psi)
        q_out, beta_out, s_out, c_out = [], [], [], []
        u_out: list[tuple[float, float]] = []
        r_out: list[tuple[float, float]] = []
        J1: list[list[float]] = []
        J2: list[list[float]] = []
        qs = self.ik(x, y, psi, q_ref)
        for i in range(4):
            bx, by = self.b[i]
            ax, ay = self.A[i]
            rx = cp * bx - sp * by
            ry = sp * bx + cp * by
            l1, l2 = self.l1[i], self.l2[i]
            q = qs[i]
            cq, sq = math.cos(q), math.sin(q)
            ux = (x + rx - ax - l1 * cq) / l2
            uy = (y + ry - ay - l1 * sq) / l2
            beta = unwrap_to(math.atan2(uy, ux), q)
            s = cq * uy - sq * ux
            c = cq * ux + sq * uy
            k1 = 1.0 / (l1 * s)
            k2 = -1.0 / (l2 * s)
            q_out.append(q)
            beta_out.append(beta)
            s_out.append(s)
            c_out.append(c)
            u_out.append((ux, uy))
            r_out.append((rx, ry))
            J1.append([ux * k1, uy * k1, (rx * uy - ry * ux) * k1])
            J2.append([cq * k2, sq * k2, (rx * sq - ry * cq) * k2])
        return LegSolution(q_out, beta_out, s_out, c_out, u_out, r_out, J1, J2)

    def jacobian(self, x: float, y: float, psi: float) -> list[list[float]]:
        return self.ik_jacobian(x, y, psi)[1]

    # -- velocity and acceleration level ---------------------------------------------------
    def rates(self, sol: LegSolution, xd: float, yd: float, psid: float) -> tuple[list[float], list[float]]:
        """(qd, betad) for the pose velocity Xd."""
        qd = [row[0] * xd + row[1] * yd + row[2] * psid for row in sol.J1]
        bd = [row[0] * xd + row[1] * yd + row[2] * psid for row in sol.J2]
        return qd, bd

    def jacobian_dot(self, sol: LegSolution, xd: float, yd: float, psid: float) -> list[list[float]]:
        """dJ1/dt along Xd (4x3), from row_i = G_i / (l1 s_i)."""
        qd, bd = self.rates(sol, xd, yd, psid)
        out = []
        for i in range(4):
            ux, uy = sol.u[i]
            rx, ry = sol.r[i]
            s, c = sol.s[i], sol.c[i]
            l1 = self.l1[i]
            # u' = betad E u, r' = psid E r, s' = cos(beta - q)(betad - qd)
            udx, udy = -bd[i] * uy, bd[i] * ux
            rdx, rdy = -psid * ry, psid * rx
            sd = c * (bd[i] - qd[i])
            g = (ux, uy, rx * uy - ry * ux)
            gd = (udx, udy, rdx * uy + rx * udy - rdy * ux - ry * udx)
            k = 1.0 / (l1 * s)
            out.append([gd[j] * k - g[j] * sd * k / s for j in range(3)])
        return out

    def drift(self, sol: LegSolution, xd: float, yd: float,
              psid: float) -> tuple[list[float], list[float], list[float], list[float]]:
        """Velocity-product accelerations at Xdd = 0: (qd, betad, qdd0, betadd0) (robot.md 4)."""
        qd, bd = self.rates(sol, xd, yd, psid)
        qdd0, bdd0 = [], []
        for i in range(4):
            ux, uy = sol.u[i]
            rx, ry = sol.r[i]
            cq, sq = math.cos(sol.q[i]), math.sin(sol.q[i])
            s, c = sol.s[i], sol.c[i]
            l1, l2 = self.l1[i], self.l2[i]
            acx, acy = -psid * psid * rx, -psid * psid * ry
            qdd0.append((ux * acx + uy * acy + l1 * qd[i] ** 2 * c + l2 * bd[i] ** 2) / (l1 * s))
            bdd0.append(-(cq * acx + sq * acy + l1 * qd[i] ** 2 + l2 * bd[i] ** 2 * c) / (l2 * s))
        return qd, bd, qdd0, bdd0

    # -- conditions --------------------------------------------------------------------------
    def singularity_measures(self, x: float, y: float, psi: float) -> tuple[float, float]:
        """(min |sin(beta_i - q_i)|, sigma_min(J1)); both shrink towards a singularity."""
        sol = self.solve(x, y, psi)
        return sol.min_abs_sin, sigma_min43(sol.J1)

    def elbows(self, q: Sequence[float]) -> list[tuple[float, float]]:
        """Elbow points B_i = A_i + l1 e(q_i)."""
        return [(self.A[i][0] + self.l1[i] * math.cos(q[i]), self.A[i][1] + self.l1[i] * math.sin(q[i]))
                for i in range(4)]

    def attachment_points(self, x: float, y: float, psi: float) -> list[tuple[float, float]]:
        """Platform attachment points C_i = [x, y] + Rot(psi) b_i."""
        cp, sp = math.cos(psi), math.sin(psi)
        return [(x + cp * bx - sp * by, y + sp * bx + cp * by) for bx, by in self.b]

    def closure_residual(self, x: float, y: float, psi: float, q: Sequence[float]) -> list[float]:
        """g_i = |C_i(X) - B_i(q_i)|^2 - l2^2 (zero when the loops close)."""
        C = self.attachment_points(x, y, psi)
        B = self.elbows(q)
        return [(C[i][0] - B[i][0]) ** 2 + (C[i][1] - B[i][1]) ** 2 - self.l2[i] ** 2 for i in range(4)]
