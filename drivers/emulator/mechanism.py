"""The emulated mechanism: the planar 4-RRR's rigid-body motion under four joint torques.

State = the independent coordinates X = (x, y, psi) and Xd. The joint angles are recovered by
inverse kinematics at every sub-step (continuously unwrapped), so the loop closure
|C_i(X) - B_i(q_i)| = l2_i holds to rounding at all times: nothing is integrated that the
constraints could drift away from.

Integrator: classical RK4 with fixed sub-steps inside each control period. Why RK4 and not a
semi-implicit (symplectic) Euler: in X the mass matrix depends on the pose, so a semi-implicit
Euler in (X, Xd) is not symplectic and its energy error is first order in h; RK4's is fourth order.
The stiff part is the Coulomb term tau_c tanh(qd / v_s): its slope tau_c / v_s (5 N m s/rad by
default) gives a decay rate of at most tau_c / (v_s (I1A + J_r)) (~300 1/s; ~55 1/s at the
default pose), so h = 1 ms keeps lambda h <= 0.3, deep inside RK4's stability region
(|lambda h| < 2.78 on the real axis), and two sub-steps per 2 ms resolve the ~1 ms friction
reversal when a joint changes direction. The stage accelerations are evaluated with the torque
held over the period (zero-order hold, as a drive applies it from one SYNC to the next).

A calibration error is a mechanism built from `params.with_deviation(...)` while the controller
keeps the nominal parameters.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from rtcontrol.core.dynamics import Dynamics, ModelTerms, Vector
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Unreachable
from rtcontrol.drivers.emulator.errors import MechanismError

__all__ = ["Mechanism", "MechanismError"]


class Mechanism:
    """Rigid-body simulation of the robot built from `params` (the *true* geometry).

    `substeps` RK4 steps per `step(tau, dt)`; `friction` switches the joint friction model;
    `min_leg_sin` is the smallest |sin(beta_i - q_i)| accepted before the mechanism refuses
    (the arm is then nearly stretched or folded and the equations become singular).
    """

    def __init__(self, params: RobotParams, X0: Vector, Xd0: Vector = (0.0, 0.0, 0.0),
                 substeps: int = 2, friction: bool = True, min_leg_sin: float = 0.02) -> None:
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps: expected an integer >= 1, got {substeps!r}")
        if not 0.0 <= min_leg_sin < 1.0:
            raise ValueError(f"min_leg_sin: expected a value in [0, 1), got {min_leg_sin!r}")
        self.params = params
        self.dynamics = Dynamics(params, friction=friction)
        self.substeps = substeps
        self.friction = friction
        self.min_leg_sin = float(min_leg_sin)
        x = _vec(X0, 3, "X0")
        v = _vec(Xd0, 3, "Xd0")
        self._X = x
        self._V = v
        self.t = 0.0
        self._terms = self._eval(x, v, None)
        self._tau = [0.0, 0.0, 0.0, 0.0]

    # -- state ---------------------------------------------------------------------------------
    @property
    def X(self) -> np.ndarray:
        """Pose (x, y, psi), m and rad."""
        return np.array(self._X)

    @property
    def Xd(self) -> np.ndarray:
        return np.array(self._V)

    @property
    def q(self) -> np.ndarray:
        """Drive angles (4,), rad, continuous (unwrapped along the motion)."""
        return np.array(self._terms.q)

    @property
    def qd(self) -> np.ndarray:
        """Drive rates J1 Xd (4,), rad/s."""
        return np.array(self._terms.qd)

    def joint_state(self) -> tuple[list[float], list[float]]:
        """(q, qd) as new lists of floats: what the drives sample at every SYNC (no arrays)."""
        t = self._terms
        return list(t.q), list(t.qd)

    def pose_state(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(X, Xd) as tuples of floats."""
        return tuple(self._X), tuple(self._V)

    @property
    def tau_friction(self) -> np.ndarray:
        """Joint friction torque at the current state (4,), N m (zero with friction off)."""
        if not self.friction:
            return np.zeros(4)
        return np.array(self.dynamics.friction_scalar(self._terms.qd))

    @property
    def tau_applied(self) -> np.ndarray:
        """The joint torques of the last step (4,), N m."""
        return np.array(self._tau)

    @property
    def min_leg_sin_now(self) -> float:
        return self._terms.min_abs_sin

    def energy(self) -> float:
        """Kinetic energy 1/2 Xd^T Mx Xd, J (horizontal plane: no potential energy)."""
        M, v = self._terms.M, self._V
        return 0.5 * sum(v[i] * M[i][j] * v[j] for i in range(3) for j in range(3))

    def set_state(self, X: Vector, Xd: Vector = (0.0, 0.0, 0.0)) -> None:
        """Place the mechanism (e.g. at start-up); q is unwrapped towards the current q."""
        x = _vec(X, 3, "X")
        v = _vec(Xd, 3, "Xd")
        self._terms = self._eval(x, v, self._terms.q)
        self._X, self._V = x, v

    # -- integration ---------------------------------------------------------------------------
    def _eval(self, x: list[float], v: list[float], q_ref: Sequence[float] | None,
              need_q: bool = True) -> ModelTerms:
        return self._eval6(x[0], x[1], x[2], v[0], v[1], v[2], q_ref, need_q)

    def _eval6(self, x0: float, x1: float, x2: float, v0: float, v1: float, v2: float,
               q_ref: Sequence[float] | None, need_q: bool) -> ModelTerms:
        try:
            t = self.dynamics.evaluate(x0, x1, x2, v0, v1, v2, q_ref, need_q)
        except Unreachable as exc:
            raise MechanismError(f"mechanism driven out of reach at X = ({x0:.5f}, {x1:.5f}, "
                                 f"{x2:.5f}): {exc}") from None
        except ZeroDivisionError:
            raise MechanismError(f"mechanism at a leg singularity at X = ({x0:.5f}, {x1:.5f}, "
                                 f"{x2:.5f})") from None
        if t.min_abs_sin < self.min_leg_sin:
            raise MechanismError(f"mechanism driven into a leg singularity at X = ({x0:.5f}, "
                                 f"{x1:.5f}, {x2:.5f}): min |sin(beta - q)| = {t.min_abs_sin:.4f} "
                                 f"< {self.min_leg_sin}")
        return t

    def _accel(self, t: ModelTerms, tau: list[float]) -> list[float]:
        try:
            return self.dynamics.accel_from_terms(t, tau, self.friction)
        except ZeroDivisionError:
            raise MechanismError("mechanism mass matrix singular (leg singularity)") from None

    def _stage_accel(self, x: float, y: float, psi: float, xd: float, yd: float, psid: float,
                     tau: list[float]) -> tuple[float, float, float]:
        """Xdd at an RK4 stage's state: `Dynamics.evaluate(..., need_q=False)` and
        `accel_from_terms` fused, with their IEEE operations in their order (bit for bit the same
        result, tests/test_mechanism.py), without the model terms' lists: the three inner stages
        of a step need the acceleration only. Raises what `_eval` and `_accel` raise."""
        dyn = self.dynamics
        cp, sp = math.cos(psi), math.sin(psi)
        m00 = m11 = dyn.mp
        m22 = dyn.Ip
        m01 = m02 = m12 = 0.0
        h0 = h1 = h2 = 0.0
        r0 = r1 = r2 = 0.0          # J1^T (tau - tau_f), summed over the legs in their order
        w2 = psid * psid
        R = dyn.R
        friction = self.friction
        bv, tc = dyn.b_v, dyn.tau_c
        inv_vs = 1.0 / dyn.v_s if friction else 0.0
        smin = 1.0
        for i in range(4):
            bx, by = dyn.b[i]
            ax, ay = dyn.A[i]
            rx = cp * bx - sp * by
            ry = sp * bx + cp * by
            dx = x + rx - ax
            dy = y + ry - ay
            l1, l2 = dyn.l1[i], dyn.l2[i]
            rho = math.sqrt(dx * dx + dy * dy)
            ca = (l1 * l1 + rho * rho - l2 * l2) / (2.0 * l1 * rho) if rho > 0.0 else 2.0
            if not -1.0 <= ca <= 1.0:
                raise MechanismError(f"mechanism driven out of reach at X = ({x:.5f}, {y:.5f}, "
                                     f"{psi:.5f}): {Unreachable(i, rho, abs(l1 - l2), l1 + l2)}")
            sa = dyn.sigma[i] * math.sqrt(1.0 - ca * ca)
            try:
                cf, sf = dx / rho, dy / rho
                cq = cf * ca - sf * sa
                sq = sf * ca + cf * sa
                ux = (dx - l1 * cq) / l2
                uy = (dy - l1 * sq) / l2
                s = cq * uy - sq * ux
                c = cq * ux + sq * uy
                if abs(s) < smin:
                    smin = abs(s)
                k1 = 1.0 / (l1 * s)
                k2 = -1.0 / (l2 * s)
            except ZeroDivisionError:
                raise MechanismError(f"mechanism at a leg singularity at X = ({x:.5f}, {y:.5f}, "
                                     f"{psi:.5f})") from None
            a0, a1, a2 = ux * k1, uy * k1, (rx * uy - ry * ux) * k1          # J1_i
            b0, b1, b2 = cq * k2, sq * k2, (rx * sq - ry * cq) * k2          # J2_i
            qd = a0 * xd + a1 * yd + a2 * psid
            bd = b0 * xd + b1 * yd + b2 * psid
            acx, acy = -w2 * rx, -w2 * ry
            qq, bb = qd * qd, bd * bd
            qdd0 = (ux * acx + uy * acy + l1 * qq * c + l2 * bb) * k1
            bdd0 = (cq * acx + sq * acy + l1 * qq + l2 * bb * c) * k2
            P, Qc, Qs = dyn.P[i], dyn.Q[i] * c, dyn.Q[i] * s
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
            e = tau[i] - (bv * qd + tc * math.tanh(qd * inv_vs)) if friction else tau[i]
            if i == 0:      # the first product starts the sum (0.0 + -0.0 would lose the sign)
                r0, r1, r2 = a0 * e, a1 * e, a2 * e
            else:
                r0, r1, r2 = r0 + a0 * e, r1 + a1 * e, r2 + a2 * e
        if smin < self.min_leg_sin:
            raise MechanismError(f"mechanism driven into a leg singularity at X = ({x:.5f}, "
                                 f"{y:.5f}, {psi:.5f}): min |sin(beta - q)| = {smin:.4f} "
                                 f"< {self.min_leg_sin}")
        r0, r1, r2 = r0 - h0, r1 - h1, r2 - h2
        # _solve_sym3 on Mx = [[m00, m01, m02], [m01, m11, m12], [m02, m12, m22]]
        c00 = m11 * m22 - m12 * m12
        c01 = m02 * m12 - m01 * m22
        c02 = m01 * m12 - m02 * m11
        det = m00 * c00 + m01 * c01 + m02 * c02
        if not det > 0.0 or math.isinf(det):
            raise MechanismError("mechanism mass matrix singular (leg singularity)")
        c11 = m00 * m22 - m02 * m02
        c12 = m01 * m02 - m00 * m12
        c22 = m00 * m11 - m01 * m01
        inv = 1.0 / det
        return ((c00 * r0 + c01 * r1 + c02 * r2) * inv,
                (c01 * r0 + c11 * r1 + c12 * r2) * inv,
                (c02 * r0 + c12 * r1 + c22 * r2) * inv)

    def step(self, tau: Vector, dt: float) -> None:
        """Advance by dt with the joint torques tau (4,) held constant. On a `MechanismError`
        the state is left as it was before the call."""
        tau4 = _vec4(tau)
        if not (isinstance(dt, (int, float)) and _finite(float(dt)) and dt > 0.0):
            raise ValueError(f"dt: expected a positive time in s, got {dt!r}")
        h = float(dt) / self.substeps
        h2, h6 = 0.5 * h, h / 6.0
        # the state as scalars (unboxed when compiled); each stage in the operations and order of
        # x + h2 * v etc. per coordinate, so the result is bit for bit the list-based RK4's
        X, V, t1 = self._X, self._V, self._terms
        x0, x1, x2 = X[0], X[1], X[2]
        v0, v1, v2 = V[0], V[1], V[2]
        stage = self._stage_accel
        for _ in range(self.substeps):
            a1 = self._accel(t1, tau4)
            a10, a11, a12 = a1[0], a1[1], a1[2]
            p0, p1, p2 = x0 + h2 * v0, x1 + h2 * v1, x2 + h2 * v2
            w0, w1, w2 = v0 + h2 * a10, v1 + h2 * a11, v2 + h2 * a12
            a20, a21, a22 = stage(p0, p1, p2, w0, w1, w2, tau4)
            p0, p1, p2 = x0 + h2 * w0, x1 + h2 * w1, x2 + h2 * w2
            u0, u1, u2 = v0 + h2 * a20, v1 + h2 * a21, v2 + h2 * a22
            a30, a31, a32 = stage(p0, p1, p2, u0, u1, u2, tau4)
            p0, p1, p2 = x0 + h * u0, x1 + h * u1, x2 + h * u2
            r0, r1, r2 = v0 + h * a30, v1 + h * a31, v2 + h * a32
            a40, a41, a42 = stage(p0, p1, p2, r0, r1, r2, tau4)
            x0 = x0 + h6 * (v0 + 2.0 * w0 + 2.0 * u0 + r0)
            x1 = x1 + h6 * (v1 + 2.0 * w1 + 2.0 * u1 + r1)
            x2 = x2 + h6 * (v2 + 2.0 * w2 + 2.0 * u2 + r2)
            v0 = v0 + h6 * (a10 + 2.0 * a20 + 2.0 * a30 + a40)
            v1 = v1 + h6 * (a11 + 2.0 * a21 + 2.0 * a31 + a41)
            v2 = v2 + h6 * (a12 + 2.0 * a22 + 2.0 * a32 + a42)
            t1 = self._eval6(x0, x1, x2, v0, v1, v2, t1.q, True)
        self._X, self._V, self._terms, self._tau = [x0, x1, x2], [v0, v1, v2], t1, tau4
        self.t += float(dt)


def _finite(e: float) -> bool:
    return not (math.isinf(e) or math.isnan(e))   # both compile natively; isfinite does not


def _vec4(v: Vector) -> list[float]:
    """tau as four finite floats (a list of floats, as the emulator passes it, without a copy
    through a generator)."""
    try:
        n = len(v)
    except TypeError:
        raise ValueError(f"tau: expected 4 numbers, got {v!r}") from None
    if n != 4:
        raise ValueError(f"tau: expected 4 finite numbers, got {v!r}")
    try:
        out = [float(v[0]), float(v[1]), float(v[2]), float(v[3])]
    except (TypeError, ValueError):
        raise ValueError(f"tau: expected 4 numbers, got {v!r}") from None
    if not (_finite(out[0]) and _finite(out[1]) and _finite(out[2]) and _finite(out[3])):
        raise ValueError(f"tau: expected 4 finite numbers, got {v!r}")
    return out


def _vec(v: Vector, n: int, name: str) -> list[float]:
    try:
        out = [float(e) for e in v]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected {n} numbers, got {v!r}") from None
    if len(out) != n or not all(math.isfinite(e) for e in out):
        raise ValueError(f"{name}: expected {n} finite numbers, got {v!r}")
    return out
