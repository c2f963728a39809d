"""Operational-space controllers: wrench (F_x, F_y, M_psi) from the estimate and the reference.

The tick calls every controller (P, PD + FF here, predictive in core.predictive) through one
protocol, `Controller.torques(x, xd, J1, n_null, tau_prev, ref, preload, limit) -> ControlOutput`
(joint torques (4,) and the wrench, preload, scale and saturation the log keeps), plus `reset()`.
The wrench laws here share `update(x, xd, ref_x, ref_xd, ref_xdd) -> wrench (3,)` and get their
torques from the distribution; poses and velocities in SI. The torque computed at cycle k is
applied by the drives at SYNC k+1, so the controllers that compensate the delay predict the state
one period ahead.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from rtcontrol.core.distribution import Distribution, distribute12, distribute_rows
from rtcontrol.core.picklable import reduce_fields
from rtcontrol.core.smallmath import J12, as_rows

Vec3 = Sequence[float]
Ref3 = tuple[list[float], list[float], list[float]]


class ControlOutput:
    """One cycle's output of a controller: joint torques and what the log keeps of them."""

    __slots__ = ("tau", "wrench", "preload", "scale", "saturated")

    def __init__(self, tau: list[float], wrench: list[float], preload: float, scale: float,
                 saturated: bool) -> None:
        self.tau = tau              # (4,) N m for the next SYNC
        self.wrench = wrench        # (3,) the wrench these torques apply
        self.preload = preload      # null-space preload lambda, N m
        self.scale = scale          # wrench scale applied to fit the limits (1 = none)
        self.saturated = saturated


class Reference(Protocol):
    """The reference as a controller sees it: this cycle's sample and what lies ahead (at the
    current time scaling)."""

    x: list[float]
    xd: list[float]
    xdd: list[float]

    def ahead(self, lead: float) -> Ref3:
        """(x, xd, xdd) `lead` seconds ahead."""
        ...

    def window(self, n: int) -> tuple[Any, Any, Any]:
        """x, xd, xdd at t + Ts, ..., t + n Ts: (n, 3) arrays, or flat lists of 3 n floats."""
        ...


class Controller(Protocol):
    """One cycle of control, whatever the law: torques from the estimate and the reference.
    J1 and n_null are the linearisation at the estimate (n_null: unit null vector of J1^T);
    `preload` is the preload target and `limit` the drives' torque limit (N m)."""

    def torques(self, x: Vec3, xd: Vec3, J1: list[list[float]], n_null: list[float] | None,
                tau_prev: Sequence[float], ref: Reference, preload: float, limit: float) -> ControlOutput:
        ...

    def reset(self) -> None:
        """Forget anything kept from earlier cycles (a restore continues from a logged cycle)."""
        ...


def distributed(wrench: list[float], J1: list[list[float]], n_null: list[float] | None, preload: float,
                limit: float) -> ControlOutput:
    """A wrench law's torques: the distribution of its wrench (scaled down when it does not fit)."""
    d = distribute_rows(as_rows(J1), wrench[0], wrench[1], wrench[2], preload, limit, n_null)
    if d.scale != 1.0:
        sc = d.scale
        wrench = [wrench[0] * sc, wrench[1] * sc, wrench[2] * sc]
    return ControlOutput(d.tau, wrench, d.preload, d.scale, d.saturated)


def _output(d: Distribution, wrench: list[float]) -> ControlOutput:
    """`distributed`'s output for the wrench and its distribution d."""
    sc = d.scale
    if sc != 1.0:
        wrench = [wrench[0] * sc, wrench[1] * sc, wrench[2] * sc]
    return ControlOutput(d.tau, wrench, d.preload, sc, d.saturated)


@dataclass(frozen=True, slots=True)
class PGains:
    stiffness: tuple[float, float, float]   # N/m, N/m, N m/rad
    damping: tuple[float, float, float]     # N s/m, N s/m, N m s/rad

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return reduce_fields(self)   # pickles compiled too (core.picklable)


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
        return self.update_lists([float(v) for v in x], [float(v) for v in xd], [float(v) for v in ref_x],
                                 [float(v) for v in ref_xd])

    def update_lists(self, x: list[float], xd: list[float], ref_x: list[float],
                     ref_xd: list[float]) -> list[float]:
        """`update` on lists (the per-cycle call; the gains' tuples unpacked, not indexed in a loop)."""
        kp0, kp1, kp2 = self.kp
        kd0, kd1, kd2 = self.kd
        return [kp0 * (ref_x[0] - x[0]) + kd0 * (ref_xd[0] - xd[0]),
                kp1 * (ref_x[1] - x[1]) + kd1 * (ref_xd[1] - xd[1]),
                kp2 * (ref_x[2] - x[2]) + kd2 * (ref_xd[2] - xd[2])]

    def torques(self, x: Vec3, xd: Vec3, J1: list[list[float]], n_null: list[float] | None,
                tau_prev: Sequence[float], ref: Reference, preload: float, limit: float) -> ControlOutput:
        return distributed(self.update(x, xd, ref.x, ref.xd, ref.xdd), J1, n_null, preload, limit)

    def torques_lists(self, x: list[float], xd: list[float], J1: list[list[float]],
                      n_null: list[float] | None, ref_x: list[float], ref_xd: list[float], preload: float,
                      limit: float) -> ControlOutput:
        """`torques` with everything as lists: `distributed(update_lists(...))` without its
        as_rows pass (the same operations in the same order)."""
        w = self.update_lists(x, xd, ref_x, ref_xd)
        return _output(distribute_rows(J1, w[0], w[1], w[2], preload, limit, n_null), w)

    def torques12(self, x: list[float], xd: list[float], J1: J12, n_null: list[float] | None,
                  ref_x: list[float], ref_xd: list[float], preload: float, limit: float) -> ControlOutput:
        """`torques_lists` with J1 as its 12 entries row by row (smallmath.J12: the tick's call)."""
        w = self.update_lists(x, xd, ref_x, ref_xd)
        return _output(distribute12(J1, w[0], w[1], w[2], preload, limit, n_null), w)

    def reset(self) -> None:
        pass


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

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return reduce_fields(self)   # pickles compiled too (core.picklable)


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

    def torques(self, x: Vec3, xd: Vec3, J1: list[list[float]], n_null: list[float] | None,
                tau_prev: Sequence[float], ref: Reference, preload: float, limit: float) -> ControlOutput:
        # with delay compensation: against the reference at the instant the torque acts
        rx, rxd, rxdd = ref.ahead(self.Ts) if self.delay else (ref.x, ref.xd, ref.xdd)
        return distributed(self.update(x, xd, rx, rxd, rxdd), J1, n_null, preload, limit)

    def reset(self) -> None:
        pass
