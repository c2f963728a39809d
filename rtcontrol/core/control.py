"""Operational-space controllers: wrench (F_x, F_y, M_psi) from the estimate and the reference.

All controllers share one call, `update(x, xd, ref_x, ref_xd, ref_xdd) -> wrench (3,)`, with poses
and velocities in SI. The torque computed at cycle k is applied by the drives at SYNC k+1, so the
controllers that compensate the delay predict the state one period ahead.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

Vec3 = Sequence[float]


@dataclass(frozen=True, slots=True)
class PGains:
    stiffness: tuple[float, float, float]   # N/m, N/m, N m/rad
    damping: tuple[float, float, float]     # N s/m, N s/m, N m s/rad


class ProportionalController:
    """The paper's proportional control with a velocity-damping term.

    F = Kp (x_d - x) + Kd (xd_d - xd). On torque-mode drives a pure P loop is undamped (joint
    friction alone gives a damping ratio near 8e-4), so the damping term is not optional.
    """

    name = "p"
    # Age (periods) of the velocity the law expects: its gains were tuned on differenced counts,
    # the mean over the last period. That half period is a lead of Kd Ts / 2 on the acceleration
    # (~11 % of the inertia here) which a P law without feedforward needs; a velocity observer
    # therefore reports its velocity half a period back (docs/safety.md).
    velocity_lag = 0.5

    def __init__(self, gains: PGains) -> None:
        self.kp = gains.stiffness
        self.kd = gains.damping

    def update(self, x: Vec3, xd: Vec3, ref_x: Vec3, ref_xd: Vec3, ref_xdd: Vec3) -> list[float]:
        kp, kd = self.kp, self.kd
        return [kp[j] * (ref_x[j] - x[j]) + kd[j] * (ref_xd[j] - xd[j]) for j in range(3)]


@dataclass(frozen=True, slots=True)
class PDGains:
    natural_frequency_hz: float
    damping_ratio: float
    friction_feedforward: bool
    delay_compensation: bool

    @property
    def kp(self) -> float:
        wn = 2.0 * math.pi * self.natural_frequency_hz
        return wn * wn

    @property
    def kd(self) -> float:
        return 2.0 * self.damping_ratio * 2.0 * math.pi * self.natural_frequency_hz


# inverse_dynamics(X, Xd, Xdd, Xd_friction) -> F: Mx(X) Xdd + C(X, Xd) Xd + J1^T tau_f(J1 Xd_friction)
# (Xd_friction None = no friction term)
InverseDynamics = Callable[[Vec3, Vec3, Vec3, "Vec3 | None"], list[float]]


class ComputedTorqueController:
    """PD with model and friction feedforward in operational space (computed torque).

    F = Mx(x) (xdd_d + Kd (xd_d - xd) + Kp (x_d - x)) + C(x, xd) xd + J1^T tau_f. Friction is fed
    forward at the reference velocity: the estimated velocity is quantised, and tanh(qd / 0.01)
    of a noisy qd would chatter between +-tau_c. With delay compensation the state is predicted one
    period ahead (x + xd Ts) and compared with the reference one period ahead, the instant at
    which the drives apply this torque.
    """

    name = "pd_ff"
    # Age (periods) of the velocity the law expects: the delay compensation predicts x + xd Ts
    # from the sample instant.
    velocity_lag = 0.0

    def __init__(self, gains: PDGains, inverse_dynamics: InverseDynamics, Ts: float) -> None:
        self.kp = gains.kp
        self.kd = gains.kd
        self.friction = gains.friction_feedforward
        self.delay = gains.delay_compensation
        self.inverse_dynamics = inverse_dynamics
        self.Ts = Ts

    def update(self, x: Vec3, xd: Vec3, ref_x: Vec3, ref_xd: Vec3, ref_xdd: Vec3) -> list[float]:
        if self.delay:
            Ts = self.Ts
            x = [x[j] + xd[j] * Ts for j in range(3)]
        kp, kd = self.kp, self.kd
        a = [ref_xdd[j] + kd * (ref_xd[j] - xd[j]) + kp * (ref_x[j] - x[j]) for j in range(3)]
        return self.inverse_dynamics(x, xd, a, ref_xd if self.friction else None)
