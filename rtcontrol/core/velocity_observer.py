"""Pose-rate observer: the platform's pose and velocity between encoder counts, from the measured
pose and the wrench the drives applied, without the noise of differenced counts and without a
filter's lag.

Differenced encoder counts quantise the velocity to one count per period (~0.039 rad/s at the
joint) and the pose estimate toggles between quantisation levels; the controllers' damping and
stiffness terms turn both into torque chatter at rest. A low-pass filter removes the noise but its
lag destabilises a stiff loop. This observer predicts each period with the model acceleration a of
the applied wrench (given by the caller: the rigid-body model at the observed state, see
`Tick._observe`) plus a disturbance state d (the acceleration the model misses: unmodelled forces,
friction and mass errors), and corrects with the measured pose, per coordinate, in the current
(predict, then correct) form:

    x- = x^ + dt v^ + dt^2 / 2 (a + d^),   v- = v^ + dt (a + d^),   d- = d^,   r = x_meas - x-
    x^ = x- + g r,   v^ = v- + h / dt r,   d^ = d- + k / dt^2 r

The error dynamics (scaled by 1, dt, dt^2) have the characteristic polynomial
z^3 + (g + h + k/2 - 3) z^2 + (3 - 2g - h + k/2) z + (g - 1); placing its roots at p1, p2, p3
(e1, e2, e3 their elementary symmetric sums) gives

    g = 1 - e3,   h = (3 + 3 e3 - e2 - e1) / 2,   k = (1 - p1)(1 - p2)(1 - p3)

Here a double pole at exp(-2 pi f Ts) (the observer bandwidth f) and a slower one at
exp(-2 pi f_d Ts) for the disturbance: a constant disturbance leaves no steady-state error in the
pose or the velocity (without d, a constant model error d0 biases the velocity by 2 d0 / (2 pi f),
which the damping term turns into a static force of 2 Kd d0 / (2 pi f)). With f_d = 0 the
disturbance state is off and the filter is the alpha-beta filter (g = 1 - l^2, h = (1 - l)^2) of
the double pole. The loop sees the model's response to its own wrench at once, so f can sit below
the control bandwidth; the quantisation reaches the velocity only through the correction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


def observer_gains(Ts: float, bandwidth_hz: float, disturbance_hz: float = 0.0) -> tuple[float, float, float]:
    """(g, h, k) placing the poles at exp(-2 pi f Ts) (double) and exp(-2 pi f_d Ts); k = 0 when
    f_d = 0 (no disturbance state)."""
    if not 0.0 < bandwidth_hz < 0.5 / Ts:
        raise ValueError(f"observer bandwidth must be in (0, {0.5 / Ts:g}) Hz, got {bandwidth_hz}")
    if not 0.0 <= disturbance_hz < 0.5 / Ts:
        raise ValueError(f"observer disturbance bandwidth must be in [0, {0.5 / Ts:g}) Hz, "
                         f"got {disturbance_hz}")
    lam = math.exp(-2.0 * math.pi * bandwidth_hz * Ts)
    if disturbance_hz == 0.0:       # the closed form of the double pole (bit for bit as before)
        return 1.0 - lam * lam, (1.0 - lam) * (1.0 - lam), 0.0
    mu = math.exp(-2.0 * math.pi * disturbance_hz * Ts)
    e1 = 2.0 * lam + mu
    e2 = lam * lam + 2.0 * lam * mu
    e3 = lam * lam * mu
    return 1.0 - e3, 0.5 * (3.0 + 3.0 * e3 - e2 - e1), (1.0 - lam) * (1.0 - lam) * (1.0 - mu)


class VelocityObserver:
    __slots__ = ("Ts", "alpha", "beta", "gamma", "minv")

    def __init__(self, Ts: float, bandwidth_hz: float, inverse_mass: Sequence[Sequence[float]] | None = None,
                 disturbance_hz: float = 0.0) -> None:
        """inverse_mass: a constant Mx^-1 that `step` applies to the wrench (the earlier model, the
        mass matrix at one pose); None = `step_accel` with the caller's acceleration."""
        self.Ts = Ts
        self.alpha, self.beta, self.gamma = observer_gains(Ts, bandwidth_hz, disturbance_hz)
        eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        self.minv = [[float(v) for v in row] for row in (inverse_mass if inverse_mass is not None else eye)]

    def step(self, x_hat: Sequence[float], v_hat: Sequence[float], x_meas: Sequence[float],
             wrench: Sequence[float], dt: float) -> tuple[list[float], list[float]]:
        """One period without the disturbance state, the acceleration the constant Mx^-1 of the
        wrench applied since the previous sample: (x^, v^) at this sample."""
        m = self.minv
        f0, f1, f2 = wrench[0], wrench[1], wrench[2]
        a = [m[j][0] * f0 + m[j][1] * f1 + m[j][2] * f2 for j in range(3)]
        x, v, _ = self.step_accel(x_hat, v_hat, [0.0, 0.0, 0.0], x_meas, a, dt)
        return x, v

    def step_accel(self, x_hat: Sequence[float], v_hat: Sequence[float], d_hat: Sequence[float],
                   x_meas: Sequence[float], accel: Sequence[float],
                   dt: float) -> tuple[list[float], list[float], list[float]]:
        """One period: (x^, v^, d^) at this sample from the previous ones, the measured pose and the
        model acceleration over the period since the previous sample."""
        return self.step_accel_lists([float(v) for v in x_hat], [float(v) for v in v_hat],
                                     [float(v) for v in d_hat], [float(v) for v in x_meas],
                                     [float(v) for v in accel], dt)

    def step_accel_lists(self, x_hat: list[float], v_hat: list[float], d_hat: list[float],
                         x_meas: list[float], accel: list[float],
                         dt: float) -> tuple[list[float], list[float], list[float]]:
        """`step_accel` on lists of three (the tick's per-cycle call)."""
        g, hd, kd = self.alpha, self.beta / dt, self.gamma / (dt * dt)
        h = 0.5 * dt * dt
        xo = [0.0, 0.0, 0.0]
        vo = [0.0, 0.0, 0.0]
        do = [0.0, 0.0, 0.0]
        for j in range(3):
            a = accel[j] + d_hat[j]
            xp = x_hat[j] + dt * v_hat[j] + h * a
            r = x_meas[j] - xp
            xo[j] = xp + g * r
            vo[j] = v_hat[j] + dt * a + hd * r
            do[j] = d_hat[j] + kd * r
        return xo, vo, do
