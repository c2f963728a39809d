"""Operational-space dynamics of the planar 4-RRR (robot.md section 5).

    Mx(X) Xdd + C(X, Xd) Xd = J1^T (tau - tau_f),      tau_f = b_v qd + tau_c tanh(qd / v_s)

X = (x, y, psi) are the independent coordinates, tau the four joint torques (N m), qd = J1 Xd.
Each leg is a two-link chain in absolute angles (q_i, beta_i) with the joint-space mass matrix
[[P, Q c_i], [Q c_i, R]], P = I1A + J_r + m2 l1^2, Q = m2 l1 c2, R = I2c + m2 c2^2,
c_i = cos(beta_i - q_i); mapping its velocities through J1 and J2 (virtual work) gives
Mx = sum_i P J1_i J1_i^T + Q c_i (J1_i J2_i^T + J2_i J1_i^T) + R J2_i J2_i^T + diag(mp, mp, Ip)
and C Xd from the drift accelerations qdd0, betadd0 of section 4 plus the leg's own
velocity-product torques Q s_i (-betad_i^2, qd_i^2). Gravity is absent (horizontal plane).

The hot paths (`evaluate`, `forward`, `inverse`) are scalar Python: at 3 and 4 elements numpy's
per-call overhead dominates. Public results are numpy arrays; `evaluate` returns plain floats
for the integrator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics, LegSolution, Unreachable, unwrap_to

__all__ = ["Dynamics", "ModelTerms", "Unreachable"]

Vector = Sequence[float] | np.ndarray
# math.tanh held once (compiled: a C static, not a look-up in the math module per call)
_TANH: Final = math.tanh
# tanh(u) for |u| > 22 is within 2 exp(-44) ~ 1.6e-19 of +-1, far inside half an ulp of 1
# (5.5e-17): libm returns +-1.0 exactly there (glibc and musl short-cut at 22 and 20), so it is
# not called (tests/test_unboxed_variants.py checks against math.tanh)
TANH_ONE: Final = 22.0


@dataclass(slots=True)
class ModelTerms:
    """The model at one state, in plain floats (what the integrator and the tick need)."""

    q: list[float]               # drive angles (unwrapped towards the reference given)
    qd: list[float]              # J1 Xd
    J1: list[list[float]]        # 4x3
    M: list[list[float]]         # Mx, 3x3 symmetric
    h: list[float]               # C(X, Xd) Xd
    min_abs_sin: float           # min |sin(beta_i - q_i)| (leg-singularity margin)


def _solve_sym3(M: list[list[float]], b: list[float]) -> list[float]:
    """x with M x = b for a symmetric positive definite 3x3 M (cofactors)."""
    a, d, e = M[0][0], M[0][1], M[0][2]
    f, g = M[1][1], M[1][2]
    k = M[2][2]
    c00 = f * k - g * g
    c01 = e * g - d * k
    c02 = d * g - e * f
    det = a * c00 + d * c01 + e * c02
    if not det > 0.0 or not math.isfinite(det):
        raise ZeroDivisionError(f"mass matrix not positive definite (det = {det!r})")
    c11 = a * k - e * e
    c12 = d * e - a * g
    c22 = a * f - d * d
    b0, b1, b2 = b[0], b[1], b[2]
    inv = 1.0 / det
    return [(c00 * b0 + c01 * b1 + c02 * b2) * inv,
            (c01 * b0 + c11 * b1 + c12 * b2) * inv,
            (c02 * b0 + c12 * b1 + c22 * b2) * inv]


class Dynamics:
    """The rigid-body model of one robot (a `RobotParams`), with joint friction.

    `friction` is the default for the methods that take a `friction` argument.
    """

    def __init__(self, params: RobotParams, kinematics: Kinematics | None = None,
                 friction: bool = True) -> None:
        self.params = params
        self.kin = kinematics if kinematics is not None else Kinematics(params)
        if self.kin.params is not params and self.kin.params != params:
            raise ValueError("Dynamics: the kinematics given was built from other robot parameters")
        ine = params.inertia
        jr = params.drive.reflected_inertia
        m2, c2 = ine.distal_mass, ine.distal_com
        self.l1 = [float(v) for v in params.l1]
        self.l2 = [float(v) for v in params.l2]
        self.A = [(float(a[0]), float(a[1])) for a in params.drive_axes]
        self.b = [(float(p[0]), float(p[1])) for p in params.attachments]
        self.sigma = [float(s) for s in params.sigma]
        # leg mass matrix coefficients in absolute angles (q_i, beta_i)
        self.P = [ine.proximal_inertia_axis + jr + m2 * l1 * l1 for l1 in self.l1]
        self.Q = [m2 * l1 * c2 for l1 in self.l1]
        self.R = ine.distal_inertia_com + m2 * c2 * c2
        self.mp = ine.platform_mass
        self.Ip = ine.platform_inertia
        self.b_v = params.friction.viscous
        self.tau_c = params.friction.coulomb
        self.v_s = params.friction.smoothing_velocity
        self.friction_on = friction
        # per leg (bx, by, ax, ay, l1, l2, sigma, P, Q) in one tuple: compiled, one list read per leg
        self._legs: list[tuple[float, float, float, float, float, float, float, float, float]] = [
            (self.b[i][0], self.b[i][1], self.A[i][0], self.A[i][1], self.l1[i], self.l2[i], self.sigma[i],
             self.P[i], self.Q[i]) for i in range(4)]

    # -- friction ------------------------------------------------------------------------------
    def friction_scalar(self, qd: Vector) -> list[float]:
        bv, tc, inv_vs = self.b_v, self.tau_c, 1.0 / self.v_s
        return [bv * w + tc * math.tanh(w * inv_vs) for w in qd]

    def friction_torque(self, qd: Vector) -> np.ndarray:
        """tau_f = b_v qd + tau_c tanh(qd / v_s) at the joints (4,)."""
        return np.array(self.friction_scalar(qd))

    def friction_slope(self, qd: Vector) -> np.ndarray:
        """d tau_f / d qd per joint (4,): b_v + tau_c / v_s (1 - tanh^2)."""
        inv_vs = 1.0 / self.v_s
        return np.array([self.b_v + self.tau_c * inv_vs * (1.0 - math.tanh(w * inv_vs) ** 2)
                         for w in qd])

    # -- the model -----------------------------------------------------------------------------
    def _accumulate(self, legs: list[tuple[float, ...]], xd: float, yd: float,
                    psid: float) -> tuple[list[float], list[list[float]], list[list[float]], list[float]]:
        """Mx and C Xd from per-leg (cq, sq, ux, uy, rx, ry, s, c); also qd and J1."""
        m00 = self.mp
        m11 = self.mp
        m22 = self.Ip
        m01 = m02 = m12 = 0.0
        h0 = h1 = h2 = 0.0
        w2 = psid * psid
        R = self.R
        qd_out = [0.0, 0.0, 0.0, 0.0]
        J1: list[list[float]] = [[], [], [], []]
        for i in range(4):
            cq, sq, ux, uy, rx, ry, s, c = legs[i]
            l1, l2 = self.l1[i], self.l2[i]
            k1 = 1.0 / (l1 * s)
            k2 = -1.0 / (l2 * s)
            a0, a1, a2 = ux * k1, uy * k1, (rx * uy - ry * ux) * k1          # J1_i
            b0, b1, b2 = cq * k2, sq * k2, (rx * sq - ry * cq) * k2          # J2_i
            qd = a0 * xd + a1 * yd + a2 * psid
            bd = b0 * xd + b1 * yd + b2 * psid
            acx, acy = -w2 * rx, -w2 * ry
            qdd0 = (ux * acx + uy * acy + l1 * qd * qd * c + l2 * bd * bd) * k1
            bdd0 = (cq * acx + sq * acy + l1 * qd * qd + l2 * bd * bd * c) * k2
            P, Qc, Qs = self.P[i], self.Q[i] * c, self.Q[i] * s
            # M_leg = [[P, Qc], [Qc, R]] mapped by [J1_i; J2_i]
            m00 += P * a0 * a0 + 2.0 * Qc * a0 * b0 + R * b0 * b0
            m11 += P * a1 * a1 + 2.0 * Qc * a1 * b1 + R * b1 * b1
            m22 += P * a2 * a2 + 2.0 * Qc * a2 * b2 + R * b2 * b2
            m01 += P * a0 * a1 + Qc * (a0 * b1 + b0 * a1) + R * b0 * b1
            m02 += P * a0 * a2 + Qc * (a0 * b2 + b0 * a2) + R * b0 * b2
            m12 += P * a1 * a2 + Qc * (a1 * b2 + b1 * a2) + R * b1 * b2
            tq = P * qdd0 + Qc * bdd0 - Qs * bd * bd
            tb = R * bdd0 + Qc * qdd0 + Qs * qd * qd
            h0 += a0 * tq + b0 * tb
            h1 += a1 * tq + b1 * tb
            h2 += a2 * tq + b2 * tb
            qd_out[i] = qd
            J1[i] = [a0, a1, a2]
        M = [[m00, m01, m02], [m01, m11, m12], [m02, m12, m22]]
        return qd_out, J1, M, [h0, h1, h2]

    @staticmethod
    def _legs_from_solution(sol: LegSolution) -> list[tuple[float, ...]]:
        return [(math.cos(sol.q[i]), math.sin(sol.q[i]), sol.u[i][0], sol.u[i][1],
                 sol.r[i][0], sol.r[i][1], sol.s[i], sol.c[i]) for i in range(4)]

    def evaluate(self, x: float, y: float, psi: float, xd: float, yd: float, psid: float,
                 q_ref: Sequence[float] | None = None, need_q: bool = True) -> ModelTerms:
        """Mx, C Xd, q, qd and J1 at the state (X, Xd) in one pass (raises `Unreachable`).

        Inverse kinematics fused with `_accumulate` (the integrator's inner loop): e(q_i) comes
        from e(phi_i) rotated by alpha_i without trigonometry; q_i itself (atan2, acos) only when
        `need_q` (else `q` is empty).
        """
        cp, sp = math.cos(psi), math.sin(psi)
        qs: list[float] = [0.0, 0.0, 0.0, 0.0] if need_q else []
        m00 = m11 = self.mp
        m22 = self.Ip
        m01 = m02 = m12 = 0.0
        h0 = h1 = h2 = 0.0
        w2 = psid * psid
        R = self.R
        qd_out = [0.0, 0.0, 0.0, 0.0]
        J1: list[list[float]] = [[], [], [], []]
        smin = 1.0
        for i in range(4):
            bx, by = self.b[i]
            ax, ay = self.A[i]
            rx = cp * bx - sp * by
            ry = sp * bx + cp * by
            dx = x + rx - ax
            dy = y + ry - ay
            l1, l2 = self.l1[i], self.l2[i]
            rho = math.sqrt(dx * dx + dy * dy)
            ca = (l1 * l1 + rho * rho - l2 * l2) / (2.0 * l1 * rho) if rho > 0.0 else 2.0
            if not -1.0 <= ca <= 1.0:
                raise Unreachable(i, rho, abs(l1 - l2), l1 + l2)
            sa = self.sigma[i] * math.sqrt(1.0 - ca * ca)
            cf, sf = dx / rho, dy / rho
            cq = cf * ca - sf * sa
            sq = sf * ca + cf * sa
            if need_q:
                q = math.atan2(dy, dx) + self.sigma[i] * math.acos(ca)
                qs[i] = unwrap_to(q, q_ref[i]) if q_ref is not None else q
            ux = (dx - l1 * cq) / l2
            uy = (dy - l1 * sq) / l2
            s = cq * uy - sq * ux
            c = cq * ux + sq * uy
            if abs(s) < smin:
                smin = abs(s)
            k1 = 1.0 / (l1 * s)
            k2 = -1.0 / (l2 * s)
            a0, a1, a2 = ux * k1, uy * k1, (rx * uy - ry * ux) * k1          # J1_i
            b0, b1, b2 = cq * k2, sq * k2, (rx * sq - ry * cq) * k2          # J2_i
            qd = a0 * xd + a1 * yd + a2 * psid
            bd = b0 * xd + b1 * yd + b2 * psid
            acx, acy = -w2 * rx, -w2 * ry
            qq, bb = qd * qd, bd * bd
            qdd0 = (ux * acx + uy * acy + l1 * qq * c + l2 * bb) * k1
            bdd0 = (cq * acx + sq * acy + l1 * qq + l2 * bb * c) * k2
            P, Qc, Qs = self.P[i], self.Q[i] * c, self.Q[i] * s
            m00 += P * a0 * a0 + 2.0 * Qc * a0 * b0 + R * b0 * b0
            m11 += P * a1 * a1 + 2.0 * Qc * a1 * b1 + R * b1 * b1
            m22 += P * a2 * a2 + 2.0 * Qc * a2 * b2 + R * b2 * b2
            m01 += P * a0 * a1 + Qc * (a0 * b1 + b0 * a1) + R * b0 * b1
            m02 += P * a0 * a2 + Qc * (a0 * b2 + b0 * a2) + R * b0 * b2
            m12 += P * a1 * a2 + Qc * (a1 * b2 + b1 * a2) + R * b1 * b2
            tq = P * qdd0 + Qc * bdd0 - Qs * bb
            tb = R * bdd0 + Qc * qdd0 + Qs * qq
            h0 += a0 * tq + b0 * tb
            h1 += a1 * tq + b1 * tb
            h2 += a2 * tq + b2 * tb
            qd_out[i] = qd
            J1[i] = [a0, a1, a2]
        M = [[m00, m01, m02], [m01, m11, m12], [m02, m12, m22]]
        return ModelTerms(qs, qd_out, J1, M, [h0, h1, h2], smin)

    def terms(self, sol_or_X: LegSolution | Vector, Xd: Vector) -> ModelTerms:
        """`evaluate` for a `LegSolution` (no inverse kinematics) or a pose (3,)."""
        xd, yd, psid = _vec3(Xd, "Xd")
        if isinstance(sol_or_X, LegSolution):
            qd, J1, M, h = self._accumulate(self._legs_from_solution(sol_or_X), xd, yd, psid)
            return ModelTerms(list(sol_or_X.q), qd, J1, M, h, sol_or_X.min_abs_sin)
        x, y, psi = _vec3(sol_or_X, "X")
        return self.evaluate(x, y, psi, xd, yd, psid)

    def mass_matrix(self, sol_or_X: LegSolution | Vector) -> np.ndarray:
        """Mx(X), 3x3 symmetric positive definite (reflected rotor inertia included)."""
        return np.array(self.terms(sol_or_X, (0.0, 0.0, 0.0)).M)

    def velocity_terms(self, sol_or_X: LegSolution | Vector, Xd: Vector) -> np.ndarray:
        """C(X, Xd) Xd (3,): velocity-product forces (no friction)."""
        return np.array(self.terms(sol_or_X, Xd).h)

    def coriolis(self, sol_or_X: LegSolution | Vector, Xd: Vector) -> np.ndarray:
        """Alias of `velocity_terms` (a method, not a class-level alias: compiled classes have none)."""
        return self.velocity_terms(sol_or_X, Xd)

    def kinetic_energy(self, sol_or_X: LegSolution | Vector, Xd: Vector) -> float:
        """1/2 Xd^T Mx Xd (rotors included)."""
        M = self.terms(sol_or_X, (0.0, 0.0, 0.0)).M
        v = _vec3(Xd, "Xd")
        return 0.5 * sum(v[i] * M[i][j] * v[j] for i in range(3) for j in range(3))

    def accel_from_terms(self, t: ModelTerms, tau: Vector,
                         friction: bool | None = None) -> list[float]:
        """Xdd = Mx^-1 (J1^T (tau - tau_f) - C Xd) from precomputed terms (plain floats)."""
        use_f = self.friction_on if friction is None else friction
        if use_f:
            tf = self.friction_scalar(t.qd)
            e = [tau[i] - tf[i] for i in range(4)]
        else:
            e = [tau[0], tau[1], tau[2], tau[3]]
        J = t.J1
        rhs = [J[0][j] * e[0] + J[1][j] * e[1] + J[2][j] * e[2] + J[3][j] * e[3] - t.h[j]
               for j in range(3)]
        return _solve_sym3(t.M, rhs)

    def accel_from_wrench(self, t: ModelTerms, F: Sequence[float]) -> list[float]:
        """Xdd = Mx^-1 (F - J1^T tau_f(qd) - C Xd) for an operational wrench F (3,) from precomputed
        terms (friction as configured)."""
        J, h = t.J1, t.h
        F0, F1, F2 = float(F[0]), float(F[1]), float(F[2])
        if self.friction_on:
            # friction_scalar(t.qd), unrolled (the observer's per-cycle call)
            qd = t.qd
            bv, tc, inv_vs = self.b_v, self.tau_c, 1.0 / self.v_s
            w0, w1, w2, w3 = qd[0], qd[1], qd[2], qd[3]
            tf0 = bv * w0 + tc * math.tanh(w0 * inv_vs)
            tf1 = bv * w1 + tc * math.tanh(w1 * inv_vs)
            tf2 = bv * w2 + tc * math.tanh(w2 * inv_vs)
            tf3 = bv * w3 + tc * math.tanh(w3 * inv_vs)
            J0, J1, J2, J3 = J[0], J[1], J[2], J[3]
            rhs = [F0 - (J0[0] * tf0 + J1[0] * tf1 + J2[0] * tf2 + J3[0] * tf3) - h[0],
                   F1 - (J0[1] * tf0 + J1[1] * tf1 + J2[1] * tf2 + J3[1] * tf3) - h[1],
                   F2 - (J0[2] * tf0 + J1[2] * tf1 + J2[2] * tf2 + J3[2] * tf3) - h[2]]
        else:
            rhs = [F0 - h[0], F1 - h[1], F2 - h[2]]
        return _solve_sym3(t.M, rhs)

    def accel_at(self, x: float, y: float, psi: float, xd: float, yd: float, psid: float,
                 F0: float, F1: float, F2: float) -> tuple[float, float, float]:
        """`accel_from_wrench(evaluate(x, y, psi, xd, yd, psid, need_q=False), (F0, F1, F2))` in
        one pass (the observer's per-cycle call): the same operations in the same order, but the
        model's J1, Mx and C Xd stay local floats (compiled: unboxed, no lists, no ModelTerms)."""
        cp, sp = math.cos(psi), math.sin(psi)
        m00 = m11 = self.mp
        m22 = self.Ip
        m01 = m02 = m12 = 0.0
        h0 = h1 = h2 = 0.0
        w2 = psid * psid
        R = self.R
        fr = self.friction_on
        bv, tc = self.b_v, self.tau_c
        inv_vs = 1.0 / self.v_s if fr else 0.0
        f0 = f1 = f2 = 0.0      # J1^T tau_f, summed leg by leg from leg 0's term (as unrolled)
        legs = self._legs
        for i in range(4):
            bx, by, ax, ay, l1, l2, sg, P, Q = legs[i]
            rx = cp * bx - sp * by
            ry = sp * bx + cp * by
            dx = x + rx - ax
            dy = y + ry - ay
            rho = math.sqrt(dx * dx + dy * dy)
            ca = (l1 * l1 + rho * rho - l2 * l2) / (2.0 * l1 * rho) if rho > 0.0 else 2.0
            if not -1.0 <= ca <= 1.0:
                raise Unreachable(i, rho, abs(l1 - l2), l1 + l2)
            sa = sg * math.sqrt(1.0 - ca * ca)
            cf, sf = dx / rho, dy / rho
            cq = cf * ca - sf * sa
            sq = sf * ca + cf * sa
            ux = (dx - l1 * cq) / l2
            uy = (dy - l1 * sq) / l2
            s = cq * uy - sq * ux
            c = cq * ux + sq * uy
            k1 = 1.0 / (l1 * s)
            k2 = -1.0 / (l2 * s)
            a0, a1, a2 = ux * k1, uy * k1, (rx * uy - ry * ux) * k1          # J1_i
            b0, b1, b2 = cq * k2, sq * k2, (rx * sq - ry * cq) * k2          # J2_i
            qd = a0 * xd + a1 * yd + a2 * psid
            bd = b0 * xd + b1 * yd + b2 * psid
            acx, acy = -w2 * rx, -w2 * ry
            qq, bb = qd * qd, bd * bd
            qdd0 = (ux * acx + uy * acy + l1 * qq * c + l2 * bb) * k1
            bdd0 = (cq * acx + sq * acy + l1 * qq + l2 * bb * c) * k2
            Qc, Qs = Q * c, Q * s
            m00 += P * a0 * a0 + 2.0 * Qc * a0 * b0 + R * b0 * b0
            m11 += P * a1 * a1 + 2.0 * Qc * a1 * b1 + R * b1 * b1
            m22 += P * a2 * a2 + 2.0 * Qc * a2 * b2 + R * b2 * b2
            m01 += P * a0 * a1 + Qc * (a0 * b1 + b0 * a1) + R * b0 * b1
            m02 += P * a0 * a2 + Qc * (a0 * b2 + b0 * a2) + R * b0 * b2
            m12 += P * a1 * a2 + Qc * (a1 * b2 + b1 * a2) + R * b1 * b2
            tq = P * qdd0 + Qc * bdd0 - Qs * bb
            tb = R * bdd0 + Qc * qdd0 + Qs * qq
            h0 += a0 * tq + b0 * tb
            h1 += a1 * tq + b1 * tb
            h2 += a2 * tq + b2 * tb
            if fr:
                u = qd * inv_vs
                tf = bv * qd + tc * (1.0 if u > TANH_ONE else -1.0 if u < -TANH_ONE else _TANH(u))
                if i == 0:
                    f0, f1, f2 = a0 * tf, a1 * tf, a2 * tf
                else:
                    f0, f1, f2 = f0 + a0 * tf, f1 + a1 * tf, f2 + a2 * tf
        if fr:
            r0, r1, r2 = F0 - f0 - h0, F1 - f1 - h1, F2 - f2 - h2
        else:
            r0, r1, r2 = F0 - h0, F1 - h1, F2 - h2
        # _solve_sym3(Mx, rhs), its cofactors in its order
        a, d, e = m00, m01, m02
        f, g = m11, m12
        k = m22
        c00 = f * k - g * g
        c01 = e * g - d * k
        c02 = d * g - e * f
        det = a * c00 + d * c01 + e * c02
        if not det > 0.0 or not det - det == 0.0:   # (det - det == 0.0: finite, no call compiled)
            raise ZeroDivisionError(f"mass matrix not positive definite (det = {det!r})")
        c11 = a * k - e * e
        c12 = d * e - a * g
        c22 = a * f - d * d
        inv = 1.0 / det
        return ((c00 * r0 + c01 * r1 + c02 * r2) * inv,
                (c01 * r0 + c11 * r1 + c12 * r2) * inv,
                (c02 * r0 + c12 * r1 + c22 * r2) * inv)

    def forward(self, sol_or_X: LegSolution | Vector, Xd: Vector,
                tau: Vector, friction: bool | None = None) -> np.ndarray:
        """Forward dynamics: Xdd (3,) for joint torques tau (4,)."""
        tau4 = _vec4(tau, "tau")
        return np.array(self.accel_from_terms(self.terms(sol_or_X, Xd), tau4, friction))

    def inverse(self, sol_or_X: LegSolution | Vector, Xd: Vector,
                Xdd: Vector, friction: bool | None = None) -> np.ndarray:
        """Inverse dynamics: the wrench F (3,) with J1^T tau = F giving Xdd,
        F = Mx Xdd + C Xd (+ J1^T tau_f(J1 Xd) when friction is modelled)."""
        return np.array(self.inverse_scalar(self.terms(sol_or_X, Xd), Xdd, friction))

    def inverse_scalar(self, t: ModelTerms, Xdd: Vector, friction: bool | None = None) -> list[float]:
        """`inverse` from precomputed terms (plain floats)."""
        a0, a1, a2 = _vec3(Xdd, "Xdd")
        M, h = t.M, t.h
        F = [M[j][0] * a0 + M[j][1] * a1 + M[j][2] * a2 + h[j] for j in range(3)]
        if self.friction_on if friction is None else friction:
            tf = self.friction_scalar(t.qd)
            J = t.J1
            for j in range(3):
                F[j] += J[0][j] * tf[0] + J[1][j] * tf[1] + J[2][j] * tf[2] + J[3][j] * tf[3]
        return F

    def inverse_friction_at(self, X: Sequence[float], Xd: Sequence[float], Xdd: Sequence[float],
                            Xd_friction: Sequence[float] | None) -> tuple[list[float], list[list[float]]]:
        """(F, J1) with F = Mx Xdd + C(X, Xd) Xd + J1^T tau_f(J1 Xd_friction): inverse dynamics with
        the friction taken at another velocity (a controller feeds friction forward at the
        reference velocity; tanh of a quantised measured one would chatter). None = no friction."""
        t = self.evaluate(X[0], X[1], X[2], Xd[0], Xd[1], Xd[2], need_q=False)
        F = self.inverse_scalar(t, Xdd, friction=False)
        J = t.J1
        if Xd_friction is not None:
            v = Xd_friction
            qd = [J[i][0] * v[0] + J[i][1] * v[1] + J[i][2] * v[2] for i in range(4)]
            tf = self.friction_scalar(qd)
            for j in range(3):
                F[j] += J[0][j] * tf[0] + J[1][j] * tf[1] + J[2][j] * tf[2] + J[3][j] * tf[3]
        return F, J

    # -- linearisation ---------------------------------------------------------------------------
    def state_derivative(self, z: Vector, tau: Vector,
                         friction: bool | None = None) -> np.ndarray:
        """f(z, tau) for z = [X; Xd]: zd = [Xd; Xdd] (6,)."""
        x, y, psi, xd, yd, psid = (float(v) for v in z)
        t = self.evaluate(x, y, psi, xd, yd, psid)
        a = self.accel_from_terms(t, _vec4(tau, "tau"), friction)
        return np.array([xd, yd, psid, a[0], a[1], a[2]])

    def linearise(self, z: Vector, tau: Vector, friction: bool | None = None,
                  eps_x: float = 1e-6, eps_v: float = 1e-7) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous-time linearisation zd ~ f0 + A (z - z0) + B (tau - tau0) at (z0, tau0).

        B = [0; Mx^-1 J1^T] is exact; A by central differences (position steps eps_x m/rad,
        velocity steps eps_v m/s: small, because the Coulomb tanh has a slope of tau_c / v_s).
        Returns (A (6,6), B (6,4), f0 (6,)).
        """
        z0 = np.asarray(z, dtype=float).reshape(6)
        tau0 = np.asarray(_vec4(tau, "tau"))
        t = self.evaluate(float(z0[0]), float(z0[1]), float(z0[2]),
                          float(z0[3]), float(z0[4]), float(z0[5]))
        f0 = np.concatenate([z0[3:], self.accel_from_terms(t, tau0.tolist(), friction)])
        A = np.zeros((6, 6))
        A[0:3, 3:6] = np.eye(3)
        for j in range(6):
            h = eps_x if j < 3 else eps_v
            dz = np.zeros(6)
            dz[j] = h
            fp = self.state_derivative(z0 + dz, tau0, friction)
            fm = self.state_derivative(z0 - dz, tau0, friction)
            A[3:6, j] = (fp[3:] - fm[3:]) / (2.0 * h)
        Minv = np.linalg.inv(np.array(t.M))
        B = np.zeros((6, 4))
        B[3:6, :] = Minv @ np.array(t.J1).T
        return A, B, f0


def _vec3(v: Vector, name: str) -> tuple[float, float, float]:
    try:
        if len(v) != 3:
            raise ValueError
        a, b, c = float(v[0]), float(v[1]), float(v[2])
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected 3 numbers, got {v!r}") from None
    return a, b, c


def _vec4(v: Vector, name: str) -> list[float]:
    try:
        if len(v) != 4:
            raise ValueError
        out = [float(v[0]), float(v[1]), float(v[2]), float(v[3])]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected 4 numbers, got {v!r}") from None
    return out
