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
        try:
            t = self.dynamics.evaluate(x[0], x[1], x[2], v[0], v[1], v[2], q_ref, need_q)
        except Unreachable as exc:
            raise MechanismError(f"mechanism driven out of reach at X = ({x[0]:.5f}, {x[1]:.5f}, "
                                 f"{x[2]:.5f}): {exc}") from None
        except ZeroDivisionError:
            raise MechanismError(f"mechanism at a leg singularity at X = ({x[0]:.5f}, {x[1]:.5f}, "
                                 f"{x[2]:.5f})") from None
        if t.min_abs_sin < self.min_leg_sin:
            raise MechanismError(f"mechanism driven into a leg singularity at X = ({x[0]:.5f}, "
                                 f"{x[1]:.5f}, {x[2]:.5f}): min |sin(beta - q)| = {t.min_abs_sin:.4f} "
                                 f"< {self.min_leg_sin}")
        return t

    def _accel(self, t: ModelTerms, tau: list[float]) -> list[float]:
        try:
            return self.dynamics.accel_from_terms(t, tau, self.friction)
        except ZeroDivisionError:
            raise MechanismError("mechanism mass matrix singular (leg singularity)") from None

    def step(self, tau: Vector, dt: float) -> None:
        """Advance by dt with the joint torques tau (4,) held constant. On a `MechanismError`
        the state is left as it was before the call."""
        tau4 = _vec(tau, 4, "tau")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt: expected a positive time in s, got {dt!r}")
        h = float(dt) / self.substeps
        h2, h6 = 0.5 * h, h / 6.0
        x, v, t1 = self._X, self._V, self._terms
        ev, acc = self._eval, self._accel
        for _ in range(self.substeps):
            a1 = acc(t1, tau4)
            x2 = [x[j] + h2 * v[j] for j in range(3)]
            v2 = [v[j] + h2 * a1[j] for j in range(3)]
            a2 = acc(ev(x2, v2, None, False), tau4)
            x3 = [x[j] + h2 * v2[j] for j in range(3)]
            v3 = [v[j] + h2 * a2[j] for j in range(3)]
            a3 = acc(ev(x3, v3, None, False), tau4)
            x4 = [x[j] + h * v3[j] for j in range(3)]
            v4 = [v[j] + h * a3[j] for j in range(3)]
            a4 = acc(ev(x4, v4, None, False), tau4)
            x = [x[j] + h6 * (v[j] + 2.0 * v2[j] + 2.0 * v3[j] + v4[j]) for j in range(3)]
            v = [v[j] + h6 * (a1[j] + 2.0 * a2[j] + 2.0 * a3[j] + a4[j]) for j in range(3)]
            t1 = ev(x, v, t1.q)
        self._X, self._V, self._terms, self._tau = x, v, t1, tau4
        self.t += float(dt)


def _vec(v: Vector, n: int, name: str) -> list[float]:
    try:
        out = [float(e) for e in v]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected {n} numbers, got {v!r}") from None
    if len(out) != n or not all(math.isfinite(e) for e in out):
        raise ValueError(f"{name}: expected {n} finite numbers, got {v!r}")
    return out
