"""Feasibility of a planned trajectory on a robot model, checked at every sample before use.

Checks (limits from robot.toml `[workspace]`, `[limits]`, `[drive]`):
- workspace box of (x, y, psi);
- reach: every leg can be assembled (|l1 - l2| <= rho_i <= l1 + l2);
- singularity margins: min_i |sin(beta_i - q_i)| >= min_leg_singularity (leg type) and
  sigma_min(J1) >= min_jacobian_sigma (platform type);
- joint velocity |qd_i| = |(J1 Xd)_i| <= max_joint_velocity; platform speed |(xd, yd)| and rate |psid|;
- torque feasibility when a dynamics model is given: the inverse-dynamics wrench F (with the
  model's friction) must be producible within +-torque_limit. All torque vectors giving F are
  tau = tau0 + lambda n (tau0 = J1 (J1^T J1)^-1 F the minimum-norm one, n the null vector of
  J1^T), so F is feasible iff the four intervals of lambda with |tau0_i + lambda n_i| <= limit
  intersect; the reported peak is the minimum-norm one;
- arm collisions: the distance between the arm segments (A_i B_i proximal, B_i C_i distal) of
  neighbouring legs i and i + 1 against arm_clearance. In the default pinwheel mode (all
  sigma = +1) the binding pair is the two distal arms, which converge on the platform (about
  0.055 m apart at the closest over the default workspace, against ~0.23 m for any pair with a
  proximal arm); all four arm pairs of each neighbouring leg pair are checked anyway, because
  another geometry or working mode changes which pair comes closest.

Violations of one kind on consecutive samples are merged into one entry (first time, last time,
worst value), so a failing check names the time, the segment and the reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics, Unreachable
from rtcontrol.core.smallmath import min_norm43, null_jt, sigma_min43, sigma_min_at_least43
from rtcontrol.core.trajectory import Trajectory

ARM_NAMES = ("proximal", "distal")


@dataclass(frozen=True)
class Violation:
    time: float            # s, first sample of the run
    segment: int           # 0-based segment index (-1: trajectory without segments)
    kind: str              # workspace, reach, leg_singularity, jacobian_sigma, joint_velocity,
    #                        platform_speed, platform_rate, torque, arm_collision
    reason: str
    t_end: float = math.nan  # s, last sample of the run
    value: float = math.nan  # worst value over the run
    limit: float = math.nan

    def __str__(self) -> str:
        seg = f"segment {self.segment + 1}" if self.segment >= 0 else "hold"
        span = (f"t = {self.time:.3f} s" if not self.t_end > self.time
                else f"t = {self.time:.3f} .. {self.t_end:.3f} s")
        return f"{span}, {seg}: {self.reason}"


@dataclass(frozen=True)
class Extreme:
    """The worst value of one measure over the trajectory, where it happened."""

    value: float
    time: float
    segment: int
    detail: str = ""


@dataclass
class CheckReport:
    violations: list[Violation]
    extremes: dict[str, Extreme]          # keys as in MEASURES
    samples_checked: int
    torque_checked: bool
    limits: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.violations


#: measure -> (description, unit, "min" or "max" is the worst direction)
MEASURES: dict[str, tuple[str, str, str]] = {
    "workspace_margin": ("distance to the workspace box (x, y in m; psi in rad)", "", "min"),
    "leg_singularity": ("min |sin(beta_i - q_i)|", "", "min"),
    "jacobian_sigma": ("sigma_min(J1)", "", "min"),
    "arm_distance": ("min distance between arms of neighbouring legs", "m", "min"),
    "joint_velocity": ("max |qd_i|", "rad/s", "max"),
    "platform_speed": ("max |(xd, yd)|", "m/s", "max"),
    "platform_rate": ("max |psid|", "rad/s", "max"),
    "platform_accel": ("max |(xdd, ydd)|", "m/s^2", "max"),
    "platform_ang_accel": ("max |psidd|", "rad/s^2", "max"),
    "torque": ("max |tau_i| (minimum-norm distribution)", "N m", "max"),
}


class TrajectoryInfeasible(ValueError):
    """A trajectory failed its checks; the message lists the violations."""

    def __init__(self, violations: Sequence[Violation], name: str = "") -> None:
        self.violations = list(violations)
        super().__init__(format_violations(self.violations, name))


def format_violations(violations: Sequence[Violation], name: str = "", limit: int = 10) -> str:
    head = f"trajectory {name!r}" if name else "trajectory"
    lines = [f"{head} refused: {len(violations)} violation(s)"]
    lines += [f"  {v}" for v in violations[:limit]]
    if len(violations) > limit:
        lines.append(f"  ... and {len(violations) - limit} more")
    return "\n".join(lines)


def raise_on_violations(violations: Sequence[Violation], name: str = "") -> None:
    """Raise TrajectoryInfeasible when there is any violation."""
    if violations:
        raise TrajectoryInfeasible(violations, name)


# --------------------------------------------------------------------------------------------
def segment_distance(p1: Sequence[float], p2: Sequence[float], q1: Sequence[float],
                     q2: Sequence[float]) -> float:
    """Shortest distance between the planar segments p1-p2 and q1-q2 (0 when they cross)."""
    if _segments_intersect(p1, p2, q1, q2):
        return 0.0
    return min(_point_segment(p1, q1, q2), _point_segment(p2, q1, q2),
               _point_segment(q1, p1, p2), _point_segment(q2, p1, p2))


def _point_segment(p: Sequence[float], a: Sequence[float], b: Sequence[float]) -> float:
    abx, aby = b[0] - a[0], b[1] - a[1]
    apx, apy = p[0] - a[0], p[1] - a[1]
    den = abx * abx + aby * aby
    t = 0.0 if den == 0.0 else max(0.0, min(1.0, (apx * abx + apy * aby) / den))
    return math.hypot(apx - t * abx, apy - t * aby)


def _orient(a: Sequence[float], b: Sequence[float], c: Sequence[float]) -> float:
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _segments_intersect(p1: Sequence[float], p2: Sequence[float], q1: Sequence[float],
                        q2: Sequence[float]) -> bool:
    d1, d2 = _orient(q1, q2, p1), _orient(q1, q2, p2)
    d3, d4 = _orient(p1, p2, q1), _orient(p1, p2, q2)
    return ((d1 > 0.0) != (d2 > 0.0) and d1 != 0.0 and d2 != 0.0
            and (d3 > 0.0) != (d4 > 0.0) and d3 != 0.0 and d4 != 0.0)


def torque_feasible(tau0: Sequence[float], n: Sequence[float], limit: float) -> bool:
    """Is there a lambda with |tau0_i + lambda n_i| <= limit for all four drives?"""
    lo, hi = -math.inf, math.inf
    for t0, ni in zip(tau0, n, strict=True):
        if ni == 0.0:
            if abs(t0) > limit:
                return False
            continue
        a, b = (-limit - t0) / ni, (limit - t0) / ni
        if a > b:
            a, b = b, a
        lo, hi = max(lo, a), min(hi, b)
    return lo <= hi


def segment_distance_vec(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """`segment_distance` for arrays of segments (..., 2) -> (...)."""
    def point_seg(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        ab = b - a
        ap = p - a
        den = np.sum(ab * ab, axis=-1)
        t = np.clip(np.sum(ap * ab, axis=-1) / np.where(den > 0.0, den, 1.0), 0.0, 1.0)
        d = ap - t[..., None] * ab
        return np.hypot(d[..., 0], d[..., 1])

    def orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        return ((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1])
                - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]))

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    cross = ((d1 > 0.0) != (d2 > 0.0)) & (d1 != 0.0) & (d2 != 0.0) & ((d3 > 0.0) != (d4 > 0.0)) \
        & (d3 != 0.0) & (d4 != 0.0)
    d = np.minimum(np.minimum(point_seg(p1, q1, q2), point_seg(p2, q1, q2)),
                   np.minimum(point_seg(q1, p1, p2), point_seg(q2, p1, p2)))
    return np.where(cross, 0.0, d)


#: the 16 arm pairs of neighbouring legs: (leg i, leg j, arm of i, arm of j), 0-based, 0 = proximal
ARM_PAIRS = tuple((i, (i + 1) % 4, a, b) for i in range(4) for a in range(2) for b in range(2))


def arm_distances(kin: Kinematics, x: float, y: float, psi: float, q: Sequence[float]
                  ) -> list[tuple[float, int, int, str, str]]:
    """(distance, leg i, leg j, arm of i, arm of j) for every arm pair of neighbouring legs (0-based)."""
    A = kin.A
    B = kin.elbows(q)
    C = kin.attachment_points(x, y, psi)
    arms = [((A[i], B[i]), (B[i], C[i])) for i in range(4)]
    out = []
    for i in range(4):
        j = (i + 1) % 4
        for a in range(2):
            for b in range(2):
                d = segment_distance(arms[i][a][0], arms[i][a][1], arms[j][b][0], arms[j][b][1])
                out.append((d, i, j, ARM_NAMES[a], ARM_NAMES[b]))
    return out


# --------------------------------------------------------------------------------------------
class _Runs:
    """Merge per-sample violations of one kind into runs of consecutive samples."""

    def __init__(self) -> None:
        self.open: dict[str, dict[str, Any]] = {}
        self.done: list[Violation] = []

    def hit(self, kind: str, k: int, t: float, seg: int, value: float, limit: float, reason: str,
            worse: bool) -> None:
        run = self.open.get(kind)
        if run is not None and run["k_last"] == k - 1:
            run["k_last"], run["t_end"] = k, t
            if worse == (value > run["value"]) and value != run["value"]:
                run["value"] = value
            return
        if run is not None:
            self._close(kind)
        self.open[kind] = dict(k_last=k, time=t, t_end=t, seg=seg, value=value, limit=limit,
                               reason=reason)

    def _close(self, kind: str) -> None:
        r = self.open.pop(kind)
        self.done.append(Violation(time=r["time"], segment=r["seg"], kind=kind, reason=r["reason"],
                                   t_end=r["t_end"], value=r["value"], limit=r["limit"]))

    def finish(self) -> list[Violation]:
        for kind in list(self.open):
            self._close(kind)
        return sorted(self.done, key=lambda v: (v.time, v.kind))


def analyze_trajectory(traj: Trajectory, kinematics: Kinematics, dynamics: Any = None,
                       params: RobotParams | None = None, stride: int = 1,
                       friction: bool | None = None) -> CheckReport:
    """Check every `stride`-th sample (and the last) of `traj`; return violations and extremes.

    `dynamics` is an object with `terms(sol, Xd)` and `inverse_scalar(terms, Xdd)` or with
    `inverse(sol, Xd, Xdd) -> F (3,)` (rtcontrol.core.dynamics.Dynamics); without one the
    torque check is skipped and the report says so.
    """
    p = params if params is not None else kinematics.params
    lim = p.limits
    tau_max = p.drive.torque_limit
    kin = kinematics
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    n = traj.n_samples
    ks = list(range(0, n, stride))
    if ks[-1] != n - 1:
        ks.append(n - 1)

    inverse = _inverse_dynamics(dynamics, friction)
    runs = _Runs()
    ext: dict[str, Extreme] = {}

    def track(name: str, value: float, t: float, seg: int, detail: str = "") -> None:
        worst_is_min = MEASURES[name][2] == "min"
        cur = ext.get(name)
        if cur is None or (value < cur.value if worst_is_min else value > cur.value):
            ext[name] = Extreme(value, t, seg, detail)

    X, Xd, Xdd, T = traj.X, traj.Xd, traj.Xdd, traj.t
    segs = traj.segment_index if traj.segments else None
    q_ref: list[float] | None = None
    # joints of every assembled sample, for the vectorised arm-distance pass after the loop
    arm_k: list[int] = []
    arm_pts: list[list[tuple[float, float]]] = []
    for k in ks:
        t = float(T[k])
        seg = int(segs[k]) if segs is not None else -1
        x, y, psi = (float(v) for v in X[k])
        xd, yd, psid = (float(v) for v in Xd[k])
        xdd, ydd, psidd = (float(v) for v in Xdd[k])

        # workspace box
        margins = (x - lim.x[0], lim.x[1] - x, y - lim.y[0], lim.y[1] - y,
                   psi - lim.psi[0], lim.psi[1] - psi)
        m = min(margins)
        track("workspace_margin", m, t, seg)
        if m < 0.0:
            which = ("x", "x", "y", "y", "psi", "psi")[margins.index(m)]
            box = {"x": lim.x, "y": lim.y, "psi": lim.psi}[which]
            val = {"x": x, "y": y, "psi": psi}[which]
            unit = "rad" if which == "psi" else "m"
            runs.hit("workspace", k, t, seg, m, 0.0,
                     f"{which} = {val:.4f} {unit} outside the workspace [{box[0]}, {box[1]}]", worse=False)

        speed = math.hypot(xd, yd)
        track("platform_speed", speed, t, seg)
        track("platform_rate", abs(psid), t, seg)
        track("platform_accel", math.hypot(xdd, ydd), t, seg)
        track("platform_ang_accel", abs(psidd), t, seg)
        if speed > lim.max_platform_speed:
            runs.hit("platform_speed", k, t, seg, speed, lim.max_platform_speed,
                     f"platform speed {speed:.3f} m/s above max_platform_speed {lim.max_platform_speed}",
                     worse=True)
        if abs(psid) > lim.max_platform_rate:
            runs.hit("platform_rate", k, t, seg, abs(psid), lim.max_platform_rate,
                     f"platform rate |psid| = {abs(psid):.3f} rad/s above max_platform_rate "
                     f"{lim.max_platform_rate}", worse=True)

        try:
            sol = kin.solve(x, y, psi, q_ref)
        except Unreachable as exc:
            runs.hit("reach", k, t, seg, exc.rho, 0.0, f"unreachable pose ({exc})", worse=True)
            q_ref = None
            continue
        q_ref = sol.q

        s_min = sol.min_abs_sin
        leg = min(range(4), key=lambda i: abs(sol.s[i]))
        track("leg_singularity", s_min, t, seg, f"leg {leg + 1}")
        if s_min < lim.min_leg_singularity:
            runs.hit("leg_singularity", k, t, seg, s_min, lim.min_leg_singularity,
                     f"near a leg singularity: |sin(beta - q)| of leg {leg + 1} = {s_min:.3f} below "
                     f"min_leg_singularity {lim.min_leg_singularity}", worse=False)
        sig = sigma_min43(sol.J1) if s_min > 0.0 else 0.0
        track("jacobian_sigma", sig, t, seg)
        if sig < lim.min_jacobian_sigma:
            runs.hit("jacobian_sigma", k, t, seg, sig, lim.min_jacobian_sigma,
                     f"near a singularity: sigma_min(J1) = {sig:.4f} below min_jacobian_sigma "
                     f"{lim.min_jacobian_sigma}", worse=False)

        if s_min > 0.0:
            qd = [r[0] * xd + r[1] * yd + r[2] * psid for r in sol.J1]
            i_q = max(range(4), key=lambda i: abs(qd[i]))
            track("joint_velocity", abs(qd[i_q]), t, seg, f"drive {i_q + 1}")
            if abs(qd[i_q]) > lim.max_joint_velocity:
                runs.hit("joint_velocity", k, t, seg, abs(qd[i_q]), lim.max_joint_velocity,
                         f"drive {i_q + 1} velocity {qd[i_q]:.2f} rad/s beyond max_joint_velocity "
                         f"{lim.max_joint_velocity}", worse=True)
            if inverse is not None:
                F = inverse(sol, (xd, yd, psid), (xdd, ydd, psidd))
                tau = min_norm43(sol.J1, F)
                i_t = max(range(4), key=lambda i: abs(tau[i]))
                track("torque", abs(tau[i_t]), t, seg, f"drive {i_t + 1}")
                if abs(tau[i_t]) > tau_max and not torque_feasible(tau, null_jt(sol.J1), tau_max):
                    runs.hit("torque", k, t, seg, abs(tau[i_t]), tau_max,
                             f"wrench not producible within the torque limit {tau_max} N m: drive "
                             f"{i_t + 1} needs {tau[i_t]:.2f} N m with minimum-norm torques and no "
                             "preload brings all four within the limit", worse=True)

        arm_k.append(k)
        arm_pts.append(kin.elbows(sol.q) + kin.attachment_points(x, y, psi))

    if arm_k:
        pts = np.array(arm_pts)                       # (m, 8, 2): B_1..4, C_1..4
        A = np.array(kin.A, dtype=float)
        ends = np.empty((len(arm_k), 4, 2, 2, 2))     # sample, leg, arm, end, xy
        ends[:, :, 0, 0] = A[None]
        ends[:, :, 0, 1] = pts[:, :4]
        ends[:, :, 1, 0] = pts[:, :4]
        ends[:, :, 1, 1] = pts[:, 4:]
        ii, jj, aa, bb = (np.array(v) for v in zip(*ARM_PAIRS, strict=True))
        D = segment_distance_vec(ends[:, ii, aa, 0], ends[:, ii, aa, 1],
                                 ends[:, jj, bb, 0], ends[:, jj, bb, 1])
        best = np.argmin(D, axis=1)
        for m, k in enumerate(arm_k):
            d = float(D[m, best[m]])
            i, j, a, b = ARM_PAIRS[int(best[m])]
            t = float(T[k])
            seg = int(segs[k]) if segs is not None else -1
            pair = f"{ARM_NAMES[a]} arm of leg {i + 1} / {ARM_NAMES[b]} arm of leg {j + 1}"
            track("arm_distance", d, t, seg, pair)
            if d < lim.arm_clearance:
                runs.hit("arm_collision", k, t, seg, d, lim.arm_clearance,
                         f"arm collision: {pair} {d * 1000:.1f} mm apart, below arm_clearance "
                         f"{lim.arm_clearance * 1000:.1f} mm", worse=False)

    return CheckReport(
        violations=runs.finish(), extremes=ext, samples_checked=len(ks), torque_checked=inverse is not None,
        limits={
            "leg_singularity": lim.min_leg_singularity, "jacobian_sigma": lim.min_jacobian_sigma,
            "arm_distance": lim.arm_clearance, "joint_velocity": lim.max_joint_velocity,
            "platform_speed": lim.max_platform_speed, "platform_rate": lim.max_platform_rate,
            "torque": tau_max, "workspace_margin": 0.0,
        })


def _inverse_dynamics(dynamics: Any, friction: bool | None) -> Any:
    if dynamics is None:
        return None
    if hasattr(dynamics, "terms") and hasattr(dynamics, "inverse_scalar"):
        def inv(sol: Any, Xd: Sequence[float], Xdd: Sequence[float]) -> list[float]:
            return list(dynamics.inverse_scalar(dynamics.terms(sol, Xd), Xdd, friction))
        return inv
    if hasattr(dynamics, "inverse"):
        def inv2(sol: Any, Xd: Sequence[float], Xdd: Sequence[float]) -> list[float]:
            return [float(v) for v in dynamics.inverse(sol, Xd, Xdd)]
        return inv2
    raise TypeError("dynamics must offer inverse(sol, Xd, Xdd) -> F (3,)")


def check_trajectory(traj: Trajectory, kinematics: Kinematics, dynamics: Any = None,
                     params: RobotParams | None = None, stride: int = 1,
                     friction: bool | None = None) -> list[Violation]:
    """The violations of `traj` on this robot (empty when feasible); see `analyze_trajectory`."""
    return analyze_trajectory(traj, kinematics, dynamics, params, stride, friction).violations


# --------------------------------------------------------------------------------------------
# One pose at a time (the jog checks each reference pose before it uses it)
POSE_OK, POSE_WORKSPACE, POSE_REACH, POSE_LEG_SINGULARITY, POSE_JACOBIAN_SIGMA, POSE_ARM_COLLISION, \
    POSE_JOINT_VELOCITY = range(7)
POSE_KINDS = ("ok", "workspace", "reach", "leg_singularity", "jacobian_sigma", "arm_collision",
              "joint_velocity")


def pose_violation(kin: Kinematics, x: float, y: float, psi: float,
                   velocity: Sequence[float] | None = None,
                   params: RobotParams | None = None) -> tuple[int, float]:
    """The static checks of `analyze_trajectory` for one pose: workspace box, reach, leg
    singularity, sigma_min(J1), arm clearance (every arm pair of neighbouring legs) and, with a
    velocity, the joint velocity limit. Returns (kind, excess): kind is POSE_OK (excess 0) or the
    first failing check (POSE_* constant), excess how far beyond its limit the pose is in that
    check's unit (inf for an unreachable pose), so a caller can tell a move that gets worse from
    one that gets better."""
    lim = (params if params is not None else kin.params).limits
    over = max(lim.x[0] - x, x - lim.x[1], lim.y[0] - y, y - lim.y[1], lim.psi[0] - psi,
               psi - lim.psi[1])
    if over > 0.0 or over != over:
        return POSE_WORKSPACE, over if over == over else math.inf
    try:
        q, J1 = kin.ik_jacobian(x, y, psi)
    except (Unreachable, ZeroDivisionError):
        return POSE_REACH, math.inf
    # |sin(beta_i - q_i)| from J1's rows (u_i / (l1_i s_i), |u_i| = 1), as solve() has it
    s_min = math.inf
    for row, l1 in zip(J1, kin.l1, strict=True):
        g = math.hypot(row[0], row[1])
        s_min = min(s_min, 1.0 / (l1 * g) if g > 0.0 else 0.0)
    if s_min < lim.min_leg_singularity:
        return POSE_LEG_SINGULARITY, lim.min_leg_singularity - s_min
    if not sigma_min_at_least43(J1, lim.min_jacobian_sigma):
        return POSE_JACOBIAN_SIGMA, lim.min_jacobian_sigma - sigma_min43(J1)
    d_min = min_arm_distance(kin, q, x, y, psi, lim.arm_clearance)
    if d_min < lim.arm_clearance:
        return POSE_ARM_COLLISION, lim.arm_clearance - d_min
    if velocity is not None:
        xd, yd, psid = float(velocity[0]), float(velocity[1]), float(velocity[2])
        qd = 0.0
        for r in J1:
            qd = max(qd, abs(r[0] * xd + r[1] * yd + r[2] * psid))
        if qd > lim.max_joint_velocity:
            return POSE_JOINT_VELOCITY, qd - lim.max_joint_velocity
    return POSE_OK, 0.0


def min_arm_distance(kin: Kinematics, q: Sequence[float], x: float, y: float, psi: float,
                     clearance: float) -> float:
    """The smallest distance between arms of neighbouring legs where it is below `clearance`,
    else a value >= clearance. A pair whose midpoints are farther apart than clearance plus the
    two half-lengths cannot be closer than clearance (every point of a segment lies within its
    half-length of the midpoint): only the other pairs get the exact segment distance."""
    A = kin.A
    B = kin.elbows(q)
    C = kin.attachment_points(x, y, psi)
    arms = [((A[i], B[i]), (B[i], C[i])) for i in range(4)]
    mids = [[((s[0][0] + s[1][0]) * 0.5, (s[0][1] + s[1][1]) * 0.5,
              0.5 * math.hypot(s[1][0] - s[0][0], s[1][1] - s[0][1])) for s in leg] for leg in arms]
    best = math.inf
    for i, j, a, b in ARM_PAIRS:
        mi, mj = mids[i][a], mids[j][b]
        bound = math.hypot(mi[0] - mj[0], mi[1] - mj[1]) - mi[2] - mj[2]
        if bound >= clearance:
            best = min(best, bound)
            continue
        best = min(best, segment_distance(arms[i][a][0], arms[i][a][1], arms[j][b][0], arms[j][b][1]))
    return best
