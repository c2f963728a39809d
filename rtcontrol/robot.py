"""The scripting facade: one robot model, its kinematics and direct kinematics, numpy in and out.

    from rtcontrol import Robot
    robot = Robot.from_toml("configs/robot.toml")
    q = robot.inverse_kinematics([0.03, -0.02, 0.1])        # (4,) rad
    res = robot.direct_kinematics(q, x0=[0.0, 0.0, 0.0])     # res.x (3,), res.converged, ...
    est = robot.estimator("feedback_consistent", gain=10.0, Ts=0.002, x0=res.x)
    x = est.step(q, np.zeros(4))

SI units throughout: poses (x, y, psi) in m, m, rad; drive angles in rad; rates per second.
Bad input (wrong shape, NaN, unreachable or singular poses) raises ValueError with a message
that says what was wrong; a direct-kinematics solve that fails returns converged=False instead.
The real-time loop uses `rtcontrol.core` directly (scalar Python, no numpy per call).
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtcontrol.core import direct_kinematics as dk
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics, LegSolution, Unreachable
from rtcontrol.core.robot_config import parse_robot
from rtcontrol.core.smallmath import null_jt
from rtcontrol.core.validate import ConfigError


@dataclass(frozen=True)
class DirectKinematicsResult:
    """x (3,) pose; converged; iterations (Gauss-Newton steps); residual: loop-closure error
    (m, norm over the legs of |C_i - B_i| - l2); drive_residual (4,) q - q1(x) in rad (None when
    not converged); reason why it did not converge ("" when it did)."""

    x: np.ndarray
    converged: bool
    iterations: int
    residual: float
    drive_residual: np.ndarray | None = None
    reason: str = ""


@dataclass(frozen=True)
class SingularityMeasures:
    """min_i |sin(beta_i - q_i)| (leg singularity at 0) and sigma_min(J1) (platform singularity at 0)."""

    min_leg_sine: float
    sigma_min: float


def _vector(value: Any, n: int, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {n} numbers, got {value!r}") from None
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


class Robot:
    """A robot model (RobotParams) with numpy-friendly kinematics and direct kinematics."""

    def __init__(self, params: RobotParams) -> None:
        self.params = params
        self.kinematics = Kinematics(params)

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_toml(cls, path: str | Path) -> Robot:
        """Load a robot.toml. Any problem raises ConfigError naming the file and the key (or line)."""
        source = str(path)
        try:
            text = Path(path).read_bytes().decode("utf-8")
        except OSError as exc:
            raise ConfigError("<file>", f"cannot read the file: {exc.strerror or exc}", source) from None
        except UnicodeDecodeError as exc:
            raise ConfigError("<file>", f"not UTF-8 text: {exc.reason}", source) from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            msg = str(exc).splitlines()[0] if str(exc) else "invalid TOML"
            m = re.search(r"line (\d+)", msg)
            raise ConfigError(f"line {m.group(1)}" if m else "<syntax>", f"TOML syntax error: {msg}",
                              source) from None
        return cls.from_dict(data, source)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "robot.toml") -> Robot:
        """Build from an already parsed TOML document (same checks as from_toml)."""
        try:
            params = parse_robot(data, source)
        except ConfigError:
            raise
        except (ArithmeticError, ValueError) as exc:
            # A degenerate but well-typed geometry (e.g. the home pose exactly at a leg singularity)
            raise ConfigError("geometry", f"degenerate geometry: {exc}", source) from None
        return cls(params)

    # -- kinematics --------------------------------------------------------------------------
    def _solve(self, x: Any, q_ref: Sequence[float] | None = None) -> LegSolution:
        X = _vector(x, 3, "pose x")
        try:
            return self.kinematics.solve(float(X[0]), float(X[1]), float(X[2]), q_ref)
        except Unreachable as exc:
            raise ValueError(f"pose {X.tolist()} is unreachable: {exc}") from None
        except ZeroDivisionError:
            raise ValueError(f"pose {X.tolist()} is at a leg singularity (sin(beta - q) = 0)") from None

    def inverse_kinematics(self, x: Any, q_ref: Any = None) -> np.ndarray:
        """Drive angles q1 = f1(x), shape (4,), rad; unwrapped towards q_ref (4,) when given."""
        X = _vector(x, 3, "pose x")
        ref = None if q_ref is None else [float(v) for v in _vector(q_ref, 4, "q_ref")]
        try:
            return np.array(self.kinematics.ik(float(X[0]), float(X[1]), float(X[2]), ref))
        except Unreachable as exc:
            raise ValueError(f"pose {X.tolist()} is unreachable: {exc}") from None

    def jacobian(self, x: Any) -> np.ndarray:
        """J1 (4, 3): q1_dot = J1 x_dot."""
        return np.array(self._solve(x).J1)

    def passive_jacobian(self, x: Any) -> np.ndarray:
        """J2 (4, 3): beta_dot = J2 x_dot."""
        return np.array(self._solve(x).J2)

    def jacobian_dot(self, x: Any, xd: Any) -> np.ndarray:
        """dJ1/dt (4, 3) at pose x moving with x_dot = xd."""
        sol = self._solve(x)
        V = _vector(xd, 3, "pose velocity xd")
        return np.array(self.kinematics.jacobian_dot(sol, float(V[0]), float(V[1]), float(V[2])))

    def passive_angles(self, x: Any) -> np.ndarray:
        """Absolute angles beta_i (4,) of the distal arms, rad."""
        return np.array(self._solve(x).beta)

    def singularity_measures(self, x: Any) -> SingularityMeasures:
        sol = self._solve(x)
        from rtcontrol.core.smallmath import sigma_min43

        return SingularityMeasures(sol.min_abs_sin, sigma_min43(sol.J1))

    def null_vector(self, x: Any) -> np.ndarray:
        """Unit n (4,) with J1^T n = 0: the preload direction and the fourth-encoder direction."""
        try:
            return np.array(null_jt(self._solve(x).J1))
        except ZeroDivisionError:
            raise ValueError(f"J1 at {list(x)} has rank < 3 (platform singularity)") from None

    # -- direct kinematics -------------------------------------------------------------------
    def direct_kinematics(self, q: Any, x0: Any = None, tol: float = 1e-9, max_iter: int = 20,
                          max_residual_counts: float = 5.0) -> DirectKinematicsResult:
        """Pose from drive angles q (4,) by Gauss-Newton on the reduced closure equations.

        With x0 the solve is warm-started there; without, several seeds over the workspace are
        tried (start-up case) and exactly one consistent solution must exist. A converged pose
        that does not give back q in the configured working mode within max_residual_counts
        encoder counts (another elbow side, or a spurious least-squares minimum) is reported
        as converged=False with the reason, never as a pose.
        """
        Q = [float(v) for v in _vector(q, 4, "drive angles q")]
        if x0 is None:
            start = dk.startup_pose(self.kinematics, Q, tol=tol, max_iter=max(max_iter, 30),
                                    max_residual_counts=max_residual_counts)
            if not start.ok or start.result is None:
                return DirectKinematicsResult(np.full(3, np.nan), False, 0, math.nan, None, start.reason)
            res = start.result
        else:
            X0 = _vector(x0, 3, "initial pose x0")
            res = dk.newton(self.kinematics, Q, [float(v) for v in X0], tol=tol, max_iter=max_iter)
        x = np.array(res.x)
        if not res.converged:
            return DirectKinematicsResult(x, False, res.iterations, res.residual, None, res.reason)
        verdict, dq = dk.classify_solution(self.kinematics, Q, res.x, max_residual_counts)
        if verdict != "ok" or dq is None:
            why = {"other_mode": "the pose needs another working mode than configured",
                   "inconsistent": f"the pose misses the drive angles by > {max_residual_counts:g} counts",
                   "unreachable": "the pose is unreachable"}[verdict]
            return DirectKinematicsResult(x, False, res.iterations, res.residual,
                                          None if dq is None else np.array(dq), why)
        return DirectKinematicsResult(x, True, res.iterations, res.residual, np.array(dq))

    def direct_kinematics_rates(self, x: Any, q_dot: Any,
                                q_ddot: Any = None) -> tuple[np.ndarray, np.ndarray | None]:
        """(x_dot, x_ddot or None) from drive rates at a solved pose x (eq. 20, least squares)."""
        X = _vector(x, 3, "pose x")
        qd = _vector(q_dot, 4, "q_dot").tolist()
        qdd = None if q_ddot is None else _vector(q_ddot, 4, "q_ddot").tolist()
        self._solve(X)  # same reachability / singularity errors as the other calls
        try:
            xd, xdd = dk.newton_rates(self.kinematics, X.tolist(), qd, qdd)
        except dk.DKFault as exc:
            raise ValueError(str(exc)) from None
        return np.array(xd), None if xdd is None else np.array(xdd)

    def startup_pose(self, q: Any, **options: Any) -> dk.StartupResult:
        """Start-up pose from absolute encoders with no prior (see core.direct_kinematics.startup_pose)."""
        return dk.startup_pose(self.kinematics, _vector(q, 4, "drive angles q").tolist(), **options)

    def estimator(self, method: str = "feedback_consistent", gain: float | Sequence[float] = 100.0,
                  Ts: float = 0.002, x0: Any = None, **options: Any) -> PoseEstimator:
        """A direct-kinematics estimator (core.direct_kinematics.METHODS) started at x0 (default: home).

        gain: k of K = k I (1/s) or four values; 0 < k Ts < 2. The default 100 1/s (k Ts = 0.2
        at 2 ms) reaches the quantisation floor; the paper's 10 1/s leaves a visible lag.
        """
        X0 = _vector(self.params.home if x0 is None else x0, 3, "initial pose x0")
        if method not in dk.METHODS:
            raise ValueError(f"unknown estimator method {method!r}; choose one of {', '.join(dk.METHODS)}")
        try:
            core = dk.make_estimator(method, self.kinematics, gain, Ts, X0.tolist(), **options)
        except dk.DKFault as exc:
            raise ValueError(str(exc)) from None
        return PoseEstimator(core)


class PoseEstimator:
    """numpy wrapper of a core estimator: checked inputs, arrays out.

    step() raises core.direct_kinematics.DKFault (a ValueError) when no trustworthy pose exists
    (unreachable, singular, non-finite); the estimator then keeps the previous sample's state.
    """

    def __init__(self, core: dk.Estimator) -> None:
        self.core = core
        self.method = core.name

    def reset(self, x0: Any, q1M_prev: Any = None) -> None:
        """Restart at pose x0, optionally with the drive angles (4,) measured there."""
        qp = None if q1M_prev is None else _vector(q1M_prev, 4, "q1M_prev").tolist()
        self.core.reset(_vector(x0, 3, "initial pose x0").tolist(), qp)

    def step(self, q1M: Any, q1M_dot: Any, x_desired: Any = None) -> np.ndarray:
        """One sample: measured drive angles (4,) rad and rates (4,) rad/s -> pose estimate (3,)."""
        q = _vector(q1M, 4, "q1M").tolist()
        qd = _vector(q1M_dot, 4, "q1M_dot").tolist()
        if isinstance(self.core, dk.OpenLoopDesired):
            xdes = None if x_desired is None else _vector(x_desired, 3, "x_desired").tolist()
            return np.array(self.core.step(q, qd, xdes))
        return np.array(self.core.step(q, qd))

    @property
    def x(self) -> np.ndarray:
        return np.array(self.core.x)

    @property
    def xd(self) -> np.ndarray:
        return np.array(self.core.xd)

    @property
    def residual(self) -> np.ndarray:
        """Drive-angle residual q1M - q1(x) (4,) rad, at the time indices the method uses."""
        return np.array(self.core.residual)

    @property
    def residual_n(self) -> float:
        """Fourth-encoder residual along the null vector of J1^T, encoder counts."""
        return self.core.residual_n

    @property
    def error_norm(self) -> float:
        return self.core.error_norm

    @property
    def iterations(self) -> int:
        return self.core.iterations
