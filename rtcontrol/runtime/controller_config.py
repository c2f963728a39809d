"""configs/controller.toml: loop period, estimator, controller choice and gains, safety limits."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from rtcontrol.core.control import PDGains, PGains
from rtcontrol.core.validate import Table

ESTIMATORS = ("feedback_consistent", "feedback_literal", "feedback_gn", "eq26", "eq27", "newton")
CONTROLLERS = ("p", "pd_ff", "predictive")
OBSERVER_MODELS = ("dynamics", "home_mass")


@dataclass(frozen=True)
class SafetyConfig:
    max_missed_feedback: int
    max_stall_s: float
    late_wake_s: float
    max_residual_counts: float
    max_following_error: float
    max_following_error_psi: float
    max_torque_rate: float
    max_saturation_s: float
    braking_deceleration: float
    braking_angular_deceleration: float
    hold_before_disable_s: float
    workspace_margin: float
    start_tolerance: float
    start_tolerance_psi: float
    miss_window_cycles: int = 64        # intermittent loss: the last M cycles per drive ...
    max_misses_in_window: int = 8       # ... may hold at most N on-time misses
    startup_residual_counts: float = 5.0   # start-up pose must reproduce every encoder this well


@dataclass(frozen=True)
class ControllerConfig:
    period_s: float
    estimator: str
    estimator_gain: float
    velocity_filter_hz: float
    controller: str
    p: PGains
    pd_ff: PDGains
    predictive: dict[str, Any]
    preload: float
    safety: SafetyConfig
    move_speed: float = 0.05          # m/s for the planned move-to-start
    move_rate: float = 0.2            # rad/s
    velocity_observer_hz: float = 0.0  # 0 = velocity from differenced counts (or the low-pass)
    controller_observer_hz: dict[str, float] = field(default_factory=dict)  # per controller type
    # [observer]: the model of the observer's prediction ("home_mass": Mx at home, no velocity
    # terms, no disturbance state: the observer of logs without an [observer] table), the
    # bandwidth of its disturbance state (0 = none), and per controller whether the stiffness
    # term acts on the observer's pose instead of the estimate
    observer_model: str = "home_mass"
    observer_disturbance_hz: float = 0.0
    observer_pose: dict[str, bool] = field(default_factory=dict)

    @property
    def observer_hz(self) -> float:
        """Bandwidth of the velocity observer for the controller in use (0 = none)."""
        return self.velocity_observer_hz or self.controller_observer_hz.get(self.controller, 0.0)

    @property
    def observer_on_pose(self) -> bool:
        """The controller in use takes the observer's pose for its stiffness term."""
        return self.observer_hz > 0.0 and self.observer_pose.get(self.controller, False)
    raw: dict[str, Any] = field(default_factory=dict, compare=False)

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str = "controller.toml") -> ControllerConfig:
        root = Table(data, "", source)
        loop = root.table("loop")
        period = loop.number("period_s", positive=True, max=1.0)
        est = root.table("estimator")
        method = est.string("method", "feedback_consistent", choices=ESTIMATORS)
        gain = est.number("gain", 10.0, positive=True)
        if method.startswith("feedback") and not 0.0 < gain * period < 2.0:
            raise est.error("gain", f"k Ts = {gain * period:g} outside (0, 2): the feedback DK would be "
                                    "unstable (k Ts = 1 is deadbeat)")
        vf = est.number("velocity_filter_hz", 0.0, nonnegative=True)
        if vf > 0.0 and vf >= 0.5 / period:
            raise est.error("velocity_filter_hz", f"must be below the Nyquist frequency {0.5 / period:g} Hz")
        vo = est.number("velocity_observer_hz", 0.0, nonnegative=True)
        if vo > 0.0 and vo >= 0.5 / period:
            raise est.error("velocity_observer_hz",
                            f"must be below the Nyquist frequency {0.5 / period:g} Hz")
        if vo > 0.0 and vf > 0.0:
            raise est.error("velocity_observer_hz", "use either the observer or velocity_filter_hz, not both")
        ctl = root.table("controller")
        kind = ctl.string("type", "p", choices=CONTROLLERS)
        p = ctl.table("p")
        pd = ctl.table("pd_ff")
        predictive = dict(ctl.raw("predictive", {}))
        # the observer per controller ([controller.p] / [controller.pd_ff]) unless [estimator] sets it
        p_obs = p.number("velocity_observer_hz", 0.0, nonnegative=True)
        pd_obs = pd.number("velocity_observer_hz", 0.0, nonnegative=True)
        for table, value in ((p, p_obs), (pd, pd_obs)):
            if value >= 0.5 / period:
                raise table.error("velocity_observer_hz",
                                  f"must be below the Nyquist frequency {0.5 / period:g} Hz")
        observer_hz = {"p": p_obs, "pd_ff": pd_obs, "predictive": 0.0}
        obs = root.table("observer", {})
        obs_present = "observer" in data
        obs_model = obs.string("model", "dynamics" if obs_present else "home_mass", choices=OBSERVER_MODELS)
        obs_dist = obs.number("disturbance_hz", 0.0, nonnegative=True)
        if obs_dist >= 0.5 / period:
            raise obs.error("disturbance_hz", f"must be below the Nyquist frequency {0.5 / period:g} Hz")
        obs_pose: dict[str, bool] = {}
        for kind_name in CONTROLLERS:
            sub = obs.table(kind_name, {})
            bw = sub.number("bandwidth_hz", 0.0, nonnegative=True)
            if bw >= 0.5 / period:
                raise sub.error("bandwidth_hz", f"must be below the Nyquist frequency {0.5 / period:g} Hz")
            if bw > 0.0:
                if observer_hz[kind_name] > 0.0:
                    raise sub.error("bandwidth_hz", f"also set as [controller.{kind_name}] "
                                                    "velocity_observer_hz: set it in one place")
                observer_hz[kind_name] = bw
            obs_pose[kind_name] = sub.boolean("pose", False)
            if obs_pose[kind_name] and obs_model == "home_mass":
                raise sub.error("pose", "needs model = \"dynamics\" (the home-mass model is too coarse "
                                        "for the stiffness term)")
        if obs_dist > 0.0 and obs_model == "home_mass":
            raise obs.error("disturbance_hz", "needs model = \"dynamics\"")
        dist = root.table("distribution")
        s = root.table("safety")
        move = root.table("move_to_start", {})
        max_missed = s.integer("max_missed_feedback", 2, min=0, max=100)
        window = s.integer("miss_window_cycles", 64, min=1, max=64)
        # a tolerated run of consecutive misses is also tolerated within the window
        window_misses = s.integer("max_misses_in_window", max(8, max_missed), min=0, max=1000)
        return ControllerConfig(
            period_s=period,
            estimator=method,
            estimator_gain=gain,
            velocity_filter_hz=vf,
            controller=kind,
            p=PGains(stiffness=p.vector("stiffness", 3, nonnegative=True),  # type: ignore[arg-type]
                     damping=p.vector("damping", 3, nonnegative=True)),  # type: ignore[arg-type]
            pd_ff=PDGains(natural_frequency_hz=pd.number("natural_frequency_hz", positive=True),
                          damping_ratio=pd.number("damping_ratio", positive=True),
                          friction_feedforward=pd.boolean("friction_feedforward", True),
                          delay_compensation=pd.boolean("delay_compensation", True)),
            predictive=predictive,
            preload=dist.number("preload", 0.0),
            safety=SafetyConfig(
                max_missed_feedback=max_missed,
                max_stall_s=s.number("max_stall_s", 0.05, positive=True),
                late_wake_s=s.number("late_wake_s", 0.0005, positive=True),
                max_residual_counts=s.number("max_residual_counts", 3.0, positive=True),
                max_following_error=s.number("max_following_error", 0.005, positive=True),
                max_following_error_psi=s.number("max_following_error_psi", 0.05, positive=True),
                max_torque_rate=s.number("max_torque_rate", 2000.0, positive=True),
                max_saturation_s=s.number("max_saturation_s", 0.1, positive=True),
                braking_deceleration=s.number("braking_deceleration", 2.0, positive=True),
                braking_angular_deceleration=s.number("braking_angular_deceleration", 10.0, positive=True),
                hold_before_disable_s=s.number("hold_before_disable_s", 0.2, nonnegative=True),
                workspace_margin=s.number("workspace_margin", 0.005, nonnegative=True),
                start_tolerance=s.number("start_tolerance", 0.001, positive=True),
                start_tolerance_psi=s.number("start_tolerance_psi", 0.01, positive=True),
                miss_window_cycles=window,
                max_misses_in_window=window_misses,
                startup_residual_counts=s.number("startup_residual_counts", 5.0, positive=True),
            ),
            move_speed=move.number("speed", 0.05, positive=True),
            move_rate=move.number("rate", 0.2, positive=True),
            velocity_observer_hz=vo,
            controller_observer_hz=observer_hz,
            observer_model=obs_model,
            observer_disturbance_hz=obs_dist,
            observer_pose=obs_pose,
            raw=dict(data),
        )
