"""Pose-rate observer: the platform velocity from the quantised pose estimate and the wrench the
drives applied, without the noise of differenced counts and without a filter's lag.

Differenced encoder counts quantise the velocity to one count per period (~0.039 rad/s at the
joint); the controllers' damping terms turn that into torque chatter at rest. A low-pass filter
removes the noise but its lag destabilises a stiff loop. This observer predicts each period with
the model acceleration of the applied wrench, a = Mx0^-1 F (Mx0: the operational mass matrix at
one pose; friction, Coriolis terms and the variation of Mx are model error, corrected like any
disturbance), and corrects with the measured pose, per coordinate, as an alpha-beta filter with a
double pole at exp(-2 pi f Ts):

    x- = x^ + dt v^ + dt^2 / 2 a,   v- = v^ + dt a,   r = x_meas - x-
    x^ = x- + alpha r,              v^ = v- + beta / dt r,   alpha = 1 - l^2, beta = (1 - l)^2

The loop sees the model's velocity response at once (as the plant's own), so the observer
bandwidth f can sit below the control bandwidth; the quantisation reaches the velocity only
through the correction, attenuated by roughly (2 pi f Ts)^1.5.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


class VelocityObserver:
    __slots__ = ("Ts", "alpha", "beta", "minv")

    def __init__(self, Ts: float, bandwidth_hz: float, inverse_mass: Sequence[Sequence[float]]) -> None:
        if not 0.0 < bandwidth_hz < 0.5 / Ts:
            raise ValueError(f"observer bandwidth must be in (0, {0.5 / Ts:g}) Hz, got {bandwidth_hz}")
        lam = math.exp(-2.0 * math.pi * bandwidth_hz * Ts)
        self.Ts = Ts
        self.alpha = 1.0 - lam * lam
        self.beta = (1.0 - lam) * (1.0 - lam)
        self.minv = [[float(v) for v in row] for row in inverse_mass]

    def step(self, x_hat: Sequence[float], v_hat: Sequence[float], x_meas: Sequence[float],
             wrench: Sequence[float], dt: float) -> tuple[list[float], list[float]]:
        """One period: (x^, v^) at this sample from the previous ones, the measured pose and the
        wrench applied since the previous sample."""
        m = self.minv
        f0, f1, f2 = wrench[0], wrench[1], wrench[2]
        al, bd = self.alpha, self.beta / dt
        h = 0.5 * dt * dt
        xo = [0.0, 0.0, 0.0]
        vo = [0.0, 0.0, 0.0]
        for j in range(3):
            a = m[j][0] * f0 + m[j][1] * f1 + m[j][2] * f2
            xp = x_hat[j] + dt * v_hat[j] + h * a
            r = x_meas[j] - xp
            xo[j] = xp + al * r
            vo[j] = v_hat[j] + dt * a + bd * r
        return xo, vo
