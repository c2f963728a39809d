"""Direct kinematics of the planar 4-RRR: Newton (eqs. 16-21) and the feedback estimators (eqs. 26-35).

Two families, both on measured drive angles q1M (rad, unwrapped, shape (4,)):

* `newton`: Gauss-Newton on the *reduced* closure system of robot.md section 4, 4 equations
  g_i(X) = |C_i(X) - B_i(q_i)|^2 - l2_i^2 in the 3 unknowns X = (x, y, psi), each divided by
  dg_i/dq_i so that inconsistent counts are resolved in drive-angle space like eq. (25). The
  paper keeps the passive angles as unknowns too (8 equations, 7 unknowns); eliminating them
  gives the same X with a 3x3 instead of a 7x7 solve. Stop rule |dX| <= tol (the paper's
  |dZ| <= eps): with inconsistent (quantised) counts the residual never reaches zero, the step
  does. `newton_rates` gives velocities and accelerations (eq. 20); `startup_pose` solves with
  no prior from several seeds and checks the assembly against the configured working mode.
* Feedback estimators (one linearisation per sample, no iteration), common interface
  `reset(x0, q1M_prev=None)`, `step(q1M, q1M_dot) -> [x, y, psi]`, and after each step `.x`,
  `.xd`, `.residual` (4,), `.residual_n`, `.error_norm`, `.iterations`:

  ====================  =====================================================================
  FeedbackLiteral       eq. (35) exactly as printed: feedback on q1M(t_k) - q1(x(t_{k-1})) plus
                        q1M_dot(t_k) Ts, so one sample of motion is counted twice and the
                        estimate runs one sample ahead in steady motion (robot.md 6).
  FeedbackConsistent    eq. (35) with consistent time indices: feedback on
                        q1M(t_{k-1}) - q1(x(t_{k-1})); reaches the quantisation floor when
                        q1M_dot(t_k) Ts is the measured increment (differenced counts).
                        The controller's default.
  FeedbackGaussNewton   predict with J1^+ q1M_dot Ts, then one damped Gauss-Newton correction
                        K Ts (q1M(t_k) - q1(x_pred)) against the *current* sample; with k Ts = 1
                        it is one full Gauss-Newton step per sample.
  OpenLoopDesired       eq. (26): integrate J1^+(x_d(t_k)) q1M_dot (needs x_desired).
  OpenLoop              eq. (27): integrate J1^+(x(t_{k-1})) q1M_dot; drifts.
  NewtonEstimator       `newton` every sample, warm-started from the previous estimate moved by
                        J1^+ q1M_dot Ts.
  ====================  =====================================================================

Failure policy: an estimator never returns a pose it cannot vouch for. `step` raises `DKFault`
(a ValueError with a machine-readable `.reason`: "unreachable", "singular", "nonfinite",
"not_converged") and leaves its state at the previous sample, so the caller can turn it into a
safe stop. `newton` itself never raises on numerical trouble: it returns a DKResult with
converged=False and a reason.

Scalar Python on purpose (see kinematics.py): a feedback step is a handful of 4x3 operations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Final

from rtcontrol.core.kinematics import TWO_PI, Kinematics, Unreachable
from rtcontrol.core.smallmath import (
    J12,
    Rows,
    Sym6,
    as_rows,
    jt_v,
    jtj6,
    jtj6_12,
    mat3_v,
    null_jt4_12,
    null_jt_rows,
    pinv_apply,
    pinv_apply2,
    pinv_apply2_sym12,
    rows12,
)

# FeedbackConsistent's _J and _M: it keeps J1 and (J1^T J1)^-1 unboxed (_J12, _lin_J12, _lin_M6)
_ROWS_UNUSED: Final[list[list[float]]] = []
_ZERO12: Final = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
# math.hypot held once (compiled: a C static, not a look-up in the math module per call)
_HYPOT: Final = math.hypot

METHODS = ("feedback_consistent", "feedback_literal", "feedback_gn", "eq26", "eq27", "newton")


class DKFault(ValueError):
    """The direct kinematics cannot give a trustworthy pose; `.reason` is a short code."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"direct kinematics ({reason}): {message}")


# ---------------------------------------------------------------------------------------------
# Newton (Gauss-Newton on the reduced closure equations)
# ---------------------------------------------------------------------------------------------

@dataclass(slots=True)
class DKResult:
    """Outcome of `newton`.

    x: the last iterate (meaningful only when converged); iterations: Gauss-Newton steps taken;
    residual: Euclidean norm over the legs of |C_i - B_i| - l2_i at x (m), the loop-closure
    error left by inconsistent measurements; step: |dX| of the last step; reason: why it stopped
    without converging ("" when converged).
    """

    x: tuple[float, float, float]
    converged: bool
    iterations: int
    residual: float
    step: float = math.inf
    reason: str = ""


def _closure_residual(kin: Kinematics, x: float, y: float, psi: float,
                      B: Sequence[tuple[float, float]]) -> float:
    cp, sp = math.cos(psi), math.sin(psi)
    acc = 0.0
    for i in range(4):
        bx, by = kin.b[i]
        dx = x + cp * bx - sp * by - B[i][0]
        dy = y + sp * bx + cp * by - B[i][1]
        d = math.sqrt(dx * dx + dy * dy) - kin.l2[i]
        acc += d * d
    return math.sqrt(acc)


def newton(kin: Kinematics, q1M: Sequence[float], x0: Sequence[float], tol: float = 1e-9,
           max_iter: int = 20, max_step: float | None = None, max_growth: int = 3,
           min_sigma: float | None = None) -> DKResult:
    """Solve g_i(X) = |C_i(X) - B_i(q1M_i)|^2 - l2_i^2 = 0 (i = 1..4) for X by Gauss-Newton.

    X <- X - (G^T G)^-1 G^T g with G_i = 2 [(C_i - B_i)^T, (C_i - B_i)^T E r_i], each equation
    divided by dg_i/dq_i so that the least-squares solution of inconsistent counts is the one in
    drive-angle space (that of J1^+, eq. 25); starting at x0 (warm start: the previous
    sample). Converged when |dX| <= tol (Euclidean over x, y, psi in
    m and rad). Divergence guard, each ending the iteration with converged=False:
    "left reachable set" (a leg's drive-to-attachment distance outside [|l1-l2|, l1+l2]),
    "step too large" (a position step above max_step, default the largest reach l1+l2, or a
    psi step above pi), "diverging" (|dX| grew
    max_growth times in a row), "singular" (the scaled G, which equals -J1 at a solution, has
    sigma_min below min_sigma, default half of limits.min_jacobian_sigma, or a leg is at
    dg_i/dq_i = 0), "nonfinite" (NaN/inf in the input or the iterate), "max_iter".
    """
    q = [float(v) for v in q1M]
    X = [float(v) for v in x0]
    if len(q) != 4 or len(X) != 3:
        raise ValueError(f"newton: q1M needs 4 values and x0 3, got {len(q)} and {len(X)}")
    if max_step is None:
        max_step = max(kin.l1[i] + kin.l2[i] for i in range(4))
    if min_sigma is None:
        min_sigma = 0.5 * kin.params.limits.min_jacobian_sigma
    min_sigma2 = min_sigma * min_sigma
    if not all(math.isfinite(v) for v in q) or not all(math.isfinite(v) for v in X):
        return DKResult((X[0], X[1], X[2]), False, 0, math.nan, math.nan, "nonfinite")
    A, l1s, l2s, bs = kin.A, kin.l1, kin.l2, kin.b
    cq = [math.cos(v) for v in q]
    sq = [math.sin(v) for v in q]
    B = [(A[i][0] + l1s[i] * cq[i], A[i][1] + l1s[i] * sq[i]) for i in range(4)]
    reach = [((l1s[i] - l2s[i]) ** 2, (l1s[i] + l2s[i]) ** 2) for i in range(4)]
    x, y, psi = X
    prev = math.inf
    grown = 0
    step = math.inf
    for it in range(1, max_iter + 1):
        cp, sp = math.cos(psi), math.sin(psi)
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        v0 = v1 = v2 = 0.0
        for i in range(4):
            bx, by = bs[i]
            rx = cp * bx - sp * by
            ry = sp * bx + cp * by
            cx, cy = x + rx, y + ry
            ax, ay = cx - A[i][0], cy - A[i][1]
            rho2 = ax * ax + ay * ay
            if not reach[i][0] <= rho2 <= reach[i][1]:
                reason = "nonfinite" if not math.isfinite(rho2) else "left reachable set"
                return DKResult((x, y, psi), False, it - 1, math.nan, step, reason)
            dx, dy = cx - B[i][0], cy - B[i][1]
            # Row i scaled by 1 / (dg_i/dq_i): g_i / (dg_i/dq_i) is, to first order, the drive
            # angle error of leg i, so the least-squares fixed point is the one in drive space
            # (the one the feedback estimators converge to), not one weighted by sin(beta_i - q_i).
            w = -2.0 * l1s[i] * (dy * cq[i] - dx * sq[i])
            if not abs(w) > 1e-12:
                reason = "nonfinite" if not math.isfinite(w) else "singular"
                return DKResult((x, y, psi), False, it - 1, math.nan, step, reason)
            w = 1.0 / w
            g = (dx * dx + dy * dy - l2s[i] * l2s[i]) * w
            w *= 2.0
            g0, g1, g2 = dx * w, dy * w, (ry * -dx + rx * dy) * w
            a00 += g0 * g0
            a01 += g0 * g1
            a02 += g0 * g2
            a11 += g1 * g1
            a12 += g1 * g2
            a22 += g2 * g2
            v0 += g0 * g
            v1 += g1 * g
            v2 += g2 * g
        c00 = a11 * a22 - a12 * a12
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        det = a00 * c00 + a01 * c01 + a02 * c02
        if det == 0.0 or not math.isfinite(det):
            return DKResult((x, y, psi), False, it - 1, math.nan, step, "singular")
        c11 = a00 * a22 - a02 * a02
        c12 = a01 * a02 - a00 * a12
        c22 = a00 * a11 - a01 * a01
        # the scaled rows are -J1 rows: same conditioning guard as the estimators
        if det < min_sigma2 * (c00 + c11 + c22):
            return DKResult((x, y, psi), False, it - 1, math.nan, step, "singular")
        # dX = -(G^T G)^-1 G^T g (both scaled rows)
        s = -1.0 / det
        d0 = s * (c00 * v0 + c01 * v1 + c02 * v2)
        d1 = s * (c01 * v0 + c11 * v1 + c12 * v2)
        d2 = s * (c02 * v0 + c12 * v1 + c22 * v2)
        step = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if not math.isfinite(step):
            return DKResult((x, y, psi), False, it - 1, math.nan, step, "nonfinite")
        # cold starts legitimately take psi steps near 1 rad; more than half a turn is lost
        if d0 * d0 + d1 * d1 > max_step * max_step or abs(d2) > math.pi:
            return DKResult((x, y, psi), False, it - 1, math.nan, step, "step too large")
        x += d0
        y += d1
        psi += d2
        if step <= tol:
            return DKResult((x, y, psi), True, it, _closure_residual(kin, x, y, psi, B), step)
        grown = grown + 1 if step > prev else 0
        if grown >= max_growth:
            return DKResult((x, y, psi), False, it, math.nan, step, "diverging")
        prev = step
    return DKResult((x, y, psi), False, max_iter, _closure_residual(kin, x, y, psi, B), step, "max_iter")


def newton_rates(kin: Kinematics, x: Sequence[float], q1M_dot: Sequence[float],
                 q1M_ddot: Sequence[float] | None = None) -> tuple[list[float], list[float] | None]:
    """Pose velocity and acceleration from drive rates at a solved pose (eq. 20, reduced form).

    With q1 = f1(X): q1_dot = J1 X_dot and q1_ddot = J1 X_ddot + J1_dot X_dot, solved in the
    least-squares sense with the left pseudo-inverse (eq. 25). Returns (xd, xdd or None).
    """
    sol = kin.solve(float(x[0]), float(x[1]), float(x[2]))
    M = normal_inverse(sol.J1, 0.0)
    xd = mat3_v(M, jt_v(sol.J1, q1M_dot))
    if q1M_ddot is None:
        return xd, None
    Jd = kin.jacobian_dot(sol, xd[0], xd[1], xd[2])
    rhs = [q1M_ddot[i] - (Jd[i][0] * xd[0] + Jd[i][1] * xd[1] + Jd[i][2] * xd[2]) for i in range(4)]
    return xd, mat3_v(M, jt_v(sol.J1, rhs))


# ---------------------------------------------------------------------------------------------
# Start-up: Newton without a prior, assembly-mode check
# ---------------------------------------------------------------------------------------------

@dataclass
class StartupResult:
    """Outcome of `startup_pose`.

    ok: exactly one distinct pose reproduces the measured angles in the configured working mode
    inside the workspace box (widened by the margins), or exactly one exists at all; x: that
    pose (None unless ok); result: the Newton result that found it; solutions: all distinct
    consistent poses, inside the box first (ambiguous = more than one of them inside);
    other_mode: converged poses whose angles need another elbow side (mechanism not assembled
    as configured, or an encoder off by a lot); inconsistent: least-squares minima that miss
    the measured angles by more than max_residual_counts (see startup_pose); drive_residual:
    q1M - q1(x) (rad) at x; in_workspace: x inside the workspace box; reason: why not ok (or a
    warning when ok but outside the box or with other assemblies outside it).
    """

    ok: bool
    x: tuple[float, float, float] | None
    result: DKResult | None = None
    solutions: list[tuple[float, float, float]] = field(default_factory=list)
    other_mode: list[tuple[float, float, float]] = field(default_factory=list)
    inconsistent: list[tuple[float, float, float]] = field(default_factory=list)
    drive_residual: list[float] | None = None
    in_workspace: bool = False
    reason: str = ""

    n_inside: int = 0

    @property
    def ambiguous(self) -> bool:
        return self.n_inside > 1 or (self.n_inside == 0 and len(self.solutions) > 1)


def default_seeds(kin: Kinematics) -> list[tuple[float, float, float]]:
    """Home, then the centre, faces and corners of the workspace box (27 points)."""
    lim = kin.params.limits
    seeds = [tuple(float(v) for v in kin.params.home)]
    for fx in (0.5, 0.0, 1.0):
        for fy in (0.5, 0.0, 1.0):
            for fp in (0.5, 0.0, 1.0):
                seeds.append((lim.x[0] + fx * (lim.x[1] - lim.x[0]),
                              lim.y[0] + fy * (lim.y[1] - lim.y[0]),
                              lim.psi[0] + fp * (lim.psi[1] - lim.psi[0])))
    return seeds  # type: ignore[return-value]


def classify_solution(kin: Kinematics, q1M: Sequence[float], x: Sequence[float],
                      max_residual_counts: float = 5.0,
                      mode_tol: float = 1e-2) -> tuple[str, list[float] | None]:
    """("ok" | "other_mode" | "inconsistent" | "unreachable", q1M - q1(x)) for a converged pose.

    A converged X satisfies the closure equations in the least-squares sense whatever the elbow
    sides are, and with four legs the least-squares problem has spurious minima (on the default
    robot one near psi = -1.55 rad that misses the angles by ~15 counts). So the inverse
    kinematics with the configured sigma must give back the measured angles:
    max_i |q1M_i - q1_i(X)| <= max_residual_counts encoder counts ("ok"). Otherwise, if every
    leg that misses is matched (within mode_tol rad) by the other elbow side, q = phi - sigma
    alpha, the mechanism is in another working mode ("other_mode"); else the pose does not
    explain the encoders ("inconsistent").
    """
    try:
        q_ik = kin.ik(x[0], x[1], x[2], q_ref=q1M)
    except Unreachable:
        return "unreachable", None
    dq = [q1M[i] - q_ik[i] for i in range(4)]
    tol = max_residual_counts * kin.params.drive.rad_per_count
    if max(abs(v) for v in dq) <= tol:
        return "ok", dq
    C = kin.attachment_points(x[0], x[1], x[2])
    for i in range(4):
        if abs(dq[i]) <= tol:
            continue
        phi = math.atan2(C[i][1] - kin.A[i][1], C[i][0] - kin.A[i][0])
        flipped = 2.0 * phi - q_ik[i]          # phi - sigma alpha
        miss = q1M[i] - flipped
        if abs(miss - TWO_PI * round(miss / TWO_PI)) > mode_tol:
            return "inconsistent", dq
    return "other_mode", dq


def startup_pose(kin: Kinematics, q1M: Sequence[float],
                 seeds: Sequence[Sequence[float]] | None = None, tol: float = 1e-9, max_iter: int = 30,
                 max_residual_counts: float = 5.0, mode_tol: float = 1e-2, distinct: float = 1e-6,
                 margin: float = 0.005, margin_psi: float = 0.02) -> StartupResult:
    """Pose from absolute encoders with no prior: Newton from several seeds (default_seeds),
    each converged pose classified by `classify_solution`; poses closer than `distinct` (psi
    modulo 2 pi) count as one.

    Even four encoders do not always fix the assembly: at symmetric poses (x = y = 0 on the
    default robot) all four closure equations coincide and a second exact assembly in the same
    working mode exists about 1.9 rad away in psi. The workspace box decides then: ok when
    exactly one consistent pose lies inside the box widened by margin (m) and margin_psi (rad),
    or when exactly one consistent pose exists at all (reason then warns it is outside).
    """
    q = [float(v) for v in q1M]
    if len(q) != 4 or not all(math.isfinite(v) for v in q):
        return StartupResult(False, None, None, reason=f"q1M must be 4 finite angles, got {list(q1M)!r}")
    found: list[tuple[float, float, float]] = []
    results: list[DKResult] = []
    residuals: list[list[float]] = []
    other: list[tuple[float, float, float]] = []
    inconsistent: list[tuple[float, float, float]] = []
    for seed in seeds if seeds is not None else default_seeds(kin):
        res = newton(kin, q, seed, tol=tol, max_iter=max_iter)
        if not res.converged:
            continue
        # psi and psi + 2 pi are one pose of the platform
        psi = res.x[2] - TWO_PI * math.floor((res.x[2] + math.pi) / TWO_PI)
        x = (res.x[0], res.x[1], psi)
        if any(_dist(x, f) <= distinct for f in found + other + inconsistent):
            continue
        verdict, dq = classify_solution(kin, q, x, max_residual_counts, mode_tol)
        if verdict == "ok" and dq is not None:
            found.append(x)
            results.append(DKResult(x, True, res.iterations, res.residual, res.step))
            residuals.append(dq)
        elif verdict == "other_mode":
            other.append(x)
        elif verdict == "inconsistent":
            inconsistent.append(x)
    lim = kin.params.limits

    def inside(x: tuple[float, float, float]) -> bool:
        return (lim.x[0] - margin <= x[0] <= lim.x[1] + margin
                and lim.y[0] - margin <= x[1] <= lim.y[1] + margin
                and lim.psi[0] - margin_psi <= x[2] <= lim.psi[1] + margin_psi)

    order = sorted(range(len(found)), key=lambda i: not inside(found[i]))
    found = [found[i] for i in order]
    results = [results[i] for i in order]
    residuals = [residuals[i] for i in order]
    n_inside = sum(1 for f in found if inside(f))
    if not (n_inside == 1 or len(found) == 1):
        if found:
            where = "inside the workspace" if n_inside else "all outside the workspace"
            reason = f"{len(found)} distinct poses fit the encoders, {where} (assembly ambiguous)"
        elif other:
            reason = "no solution in the configured working mode (a leg is on the other elbow side)"
        elif inconsistent:
            reason = (f"no pose reproduces the encoders within {max_residual_counts:g} counts: the "
                      "geometry or the encoder zeros in robot.toml do not fit the mechanism (calibrate: "
                      "`rtcontrol calibrate`, docs/calibration.md), or an encoder is faulty")
        else:
            reason = "Newton converged from no seed"
        return StartupResult(False, None, None, found, other, inconsistent, reason=reason, n_inside=n_inside)
    x = found[0]
    in_box = lim.in_workspace(*x)
    reason = "" if in_box else "pose outside the workspace box"
    if len(found) > 1:
        reason = (reason + "; " if reason else "") + (
            f"{len(found) - 1} other assembly(ies) outside the workspace fit too, e.g. {found[1]}")
    return StartupResult(True, x, results[0], found, other, inconsistent, residuals[0], in_box,
                         reason, n_inside)


def _dist(a: Sequence[float], b: Sequence[float]) -> float:
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


# ---------------------------------------------------------------------------------------------
# Feedback estimators
# ---------------------------------------------------------------------------------------------

def normal_inverse(J: Sequence[Sequence[float]], min_sigma: float) -> list[list[float]]:
    """(J^T J)^-1 for the left pseudo-inverse (eq. 25), refusing near-singular J.

    Guard without an eigenvalue solve: with lambda_1 >= lambda_2 >= lambda_3 of J^T J, the sum
    of its principal 2x2 minors m = l1 l2 + l1 l3 + l2 l3 lies in [l1 l2, 3 l1 l2], so
    det / m <= lambda_3 <= 3 det / m. Refusing det / m < min_sigma^2 trips no later than
    sigma_min(J) < min_sigma and no earlier than sigma_min(J) < sqrt(3) min_sigma.
    """
    return normal_inverse_rows(as_rows(J), min_sigma)


def normal_inverse_rows(J: Rows, min_sigma: float) -> list[list[float]]:
    """`normal_inverse` on row lists."""
    c00, c01, c02, c11, c12, c22 = normal_inverse6(J, min_sigma)
    return [[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]


def normal_inverse6(J: Rows, min_sigma: float) -> Sym6:
    """`normal_inverse` on row lists as its six distinct entries (m00, m01, m02, m11, m12, m22),
    an unboxed tuple."""
    return normal_inverse_of6(jtj6(J), min_sigma)


def normal_inverse6_12(J: J12, min_sigma: float) -> Sym6:
    """`normal_inverse6` with J as its 12 entries row by row (smallmath.J12: the per-cycle call)."""
    return normal_inverse_of6(jtj6_12(J), min_sigma)


def normal_inverse_of6(A: Sym6, min_sigma: float) -> Sym6:
    """`normal_inverse6` from J^T J's six entries."""
    a00, a01, a02, a11, a12, a22 = A
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    minors = c00 + c11 + c22
    # 'not >=' also catches NaN
    if not det > 0.0 or not det >= min_sigma * min_sigma * minors:
        if not det - det == 0.0:   # not finite
            raise DKFault("nonfinite", "J1 is not finite")
        bound = math.sqrt(max(0.0, det / minors)) if minors > 0.0 else 0.0
        raise DKFault("singular", f"J1 nearly singular: sigma_min <= {math.sqrt(3.0) * bound:.3g}, "
                                  f"guard {min_sigma:.3g}")
    inv = 1.0 / det
    c11 *= inv
    c12 = (a01 * a02 - a00 * a12) * inv
    c22 *= inv
    c00 *= inv
    c01 *= inv
    c02 *= inv
    return c00, c01, c02, c11, c12, c22


def _ik_fault(exc: Exception, x: float, y: float, psi: float, q_ref: list[float]) -> DKFault:
    """The DKFault for an error of the inverse kinematics at (x, y, psi) (unwrapped towards q_ref)."""
    if isinstance(exc, Unreachable):
        if not math.isfinite(exc.rho):
            return DKFault("nonfinite", f"non-finite estimate ({x}, {y}, {psi})")
        return DKFault("unreachable", f"estimate ({x:.6g}, {y:.6g}, {psi:.6g}): {exc}")
    if isinstance(exc, ZeroDivisionError):
        return DKFault("singular", f"leg singularity at ({x:.6g}, {y:.6g}, {psi:.6g})")
    # ValueError or OverflowError: unwrapping towards a NaN/inf measurement
    return DKFault("nonfinite", f"non-finite measurement {list(q_ref)}")


def check_sample_time(Ts: float) -> float:
    if isinstance(Ts, bool) or not isinstance(Ts, (int, float)) or not math.isfinite(Ts) or Ts <= 0.0:
        raise ValueError(f"sample time Ts must be a positive number of seconds, got {Ts!r}")
    return float(Ts)


def check_gain(gain: float | Sequence[float], Ts: float) -> list[float]:
    """K = diag(k_i) from a scalar or four values; each k_i Ts must lie in (0, 2)."""
    check_sample_time(Ts)
    if isinstance(gain, (int, float)) and not isinstance(gain, bool):
        k = [float(gain)] * 4
    else:
        try:
            k = [float(v) for v in gain]  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise ValueError(f"estimator gain must be a number or 4 numbers (1/s), got {gain!r}") from None
        if len(k) != 4:
            raise ValueError(f"estimator gain must be a number or 4 numbers (1/s), got {len(k)} values")
    for i, ki in enumerate(k):
        if not (math.isfinite(ki) and 0.0 < ki * Ts < 2.0):
            raise ValueError(f"estimator gain k[{i}] = {ki!r} 1/s gives k*Ts = {ki * Ts:.6g} at Ts = {Ts} s; "
                             f"stability needs 0 < k*Ts < 2, i.e. 0 < k < {2.0 / Ts:.6g} 1/s "
                             f"(k*Ts = 1 is deadbeat)")
    return k


class Estimator:
    """Common state and read-outs of the direct-kinematics estimators.

    After `step`: `x` pose estimate, `xd` = J1^+ q1M_dot at the pose where J1 was evaluated,
    `residual` = the drive-angle residual (rad) the step evaluated (each class says at which
    time indices), `residual_n` its component along the unit null vector n of J1^T in encoder
    counts (what no pose change can explain: the fourth-encoder check), `error_norm` |residual|
    (rad), `iterations` the corrections against measured positions this step.
    """

    name = "estimator"

    def __init__(self, kin: Kinematics, Ts: float, x0: Sequence[float],
                 min_sigma: float | None = None) -> None:
        self.kin = kin
        self.Ts = check_sample_time(Ts)
        if min_sigma is None:
            min_sigma = 0.5 * kin.params.limits.min_jacobian_sigma
        self.min_sigma = float(min_sigma)
        self._A = kin.A
        self._b = kin.b
        self._reach = [(abs(kin.l1[i] - kin.l2[i]), kin.l1[i] + kin.l2[i]) for i in range(4)]
        self._r_max = max(math.hypot(bx, by) for bx, by in kin.b)
        self._margin = 0.0
        self._counts_per_rad = 1.0 / kin.params.drive.rad_per_count
        self.x: list[float] = [0.0, 0.0, 0.0]
        self.xd: list[float] = [0.0, 0.0, 0.0]
        self.residual: list[float] = [0.0, 0.0, 0.0, 0.0]
        self.iterations = 0
        self._J: list[list[float]] = []
        self._M: list[list[float]] = []
        self._q_prev: list[float] | None = None
        self.reset(x0)

    def reset(self, x0: Sequence[float], q1M_prev: Sequence[float] | None = None) -> None:
        """Restart from pose x0; q1M_prev, when given, is the measurement taken at x0 (the
        index-consistent forms then compare against it on the next step)."""
        x = [float(v) for v in x0]
        if len(x) != 3 or not all(math.isfinite(v) for v in x):
            raise ValueError(f"x0 must be 3 finite numbers (x, y, psi), got {list(x0)!r}")
        try:
            _, J = self.kin.ik_jacobian(x[0], x[1], x[2])
        except Unreachable as exc:
            raise DKFault("unreachable", f"initial pose {x}: {exc}") from None
        except ZeroDivisionError:
            raise DKFault("singular", f"initial pose {x} is at a leg singularity") from None
        self._M = normal_inverse(J, self.min_sigma)
        self._J = J
        self._check_reach(x)
        self.x = x
        self.xd = [0.0, 0.0, 0.0]
        self.residual = [0.0, 0.0, 0.0, 0.0]
        self.iterations = 0
        self._q_prev = None
        # q1, J1 and (J1^T J1)^-1 at the estimate _lin_x, left by FeedbackConsistent.step
        self._lin_x: list[float] | None = None
        self._lin_q: list[float] = []
        self._lin_M6: Sym6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._lin_J12: J12 = _ZERO12
        self._J12: J12 = _ZERO12
        if q1M_prev is not None:
            qp = [float(v) for v in q1M_prev]
            if len(qp) != 4 or not all(math.isfinite(v) for v in qp):
                raise ValueError(f"q1M_prev must be 4 finite angles, got {list(q1M_prev)!r}")
            self._q_prev = qp

    @property
    def residual_n(self) -> float:
        """n^T residual in encoder counts, n the unit null vector of J1^T (sign: n[0] >= 0)."""
        return self._residual_counts()

    def _residual_counts(self) -> float:
        n = null_jt_rows(self._J)
        r = self.residual
        return (n[0] * r[0] + n[1] * r[1] + n[2] * r[2] + n[3] * r[3]) * self._counts_per_rad

    @property
    def error_norm(self) -> float:
        r = self.residual
        return math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3])

    def _linearise(self, x: float, y: float, psi: float,
                   q_ref: list[float]) -> tuple[list[float], list[list[float]], list[list[float]]]:
        q, J = self._ik(x, y, psi, q_ref)
        return q, J, normal_inverse_rows(J, self.min_sigma)

    def _ik(self, x: float, y: float, psi: float,
            q_ref: list[float]) -> tuple[list[float], list[list[float]]]:
        """q1(x) and J1(x), the kinematics' errors as DKFault."""
        try:
            q, J = self.kin.ik_jacobian_list(x, y, psi, q_ref)   # a native call when compiled
        except (ValueError, ZeroDivisionError, OverflowError) as exc:   # (Unreachable: a ValueError)
            raise _ik_fault(exc, x, y, psi, q_ref) from None
        return q, J

    def _ik12(self, x: float, y: float, psi: float, q_ref: list[float]) -> tuple[list[float], J12]:
        """`_ik` with J1 as its 12 entries row by row (smallmath.J12)."""
        try:
            q, J = self.kin.ik_jacobian12(x, y, psi, q_ref)
        except (ValueError, ZeroDivisionError, OverflowError) as exc:   # (Unreachable: a ValueError)
            raise _ik_fault(exc, x, y, psi, q_ref) from None
        return q, J

    def _commit(self, x: list[float], xd: list[float], e: list[float], J: list[list[float]],
                M: list[list[float]], q1M: list[float], iterations: int) -> list[float]:
        x0, x1, x2, v0, v1, v2 = x[0], x[1], x[2], xd[0], xd[1], xd[2]
        # v - v == 0.0 exactly when v is finite (inf - inf and NaN give NaN): a comparison in the
        # compiled build, where math.isfinite is a call into Python
        if not (x0 - x0 == 0.0 and x1 - x1 == 0.0 and x2 - x2 == 0.0
                and v0 - v0 == 0.0 and v1 - v1 == 0.0 and v2 - v2 == 0.0):
            raise DKFault("nonfinite", f"non-finite estimate {x} (input q1M or q1M_dot not finite?)")
        # An estimate no leg can reach is certainly wrong (garbage rates, encoder jump). Each
        # attachment point moves by at most |dp| + r_max |dpsi|, so while the steps since the
        # last full check stay inside its reach margin the new pose is reachable too.
        old = self.x
        moved = _HYPOT(x0 - old[0], x1 - old[1]) + self._r_max * abs(x2 - old[2])
        if moved < self._margin:
            self._margin -= moved
        else:
            self._check_reach(x)
        self.x = x
        self.xd = xd
        self.residual = e
        self._J = J
        self._M = M
        self._q_prev = q1M
        self.iterations = iterations
        return x

    def _check_reach(self, x: Sequence[float]) -> None:
        """Raise unless every leg reaches its attachment point at x; remember the margin (m)."""
        cp, sp = math.cos(x[2]), math.sin(x[2])
        margin = math.inf
        for i in range(4):
            bx, by = self._b[i]
            ax, ay = self._A[i]
            rho = math.hypot(x[0] + cp * bx - sp * by - ax, x[1] + sp * bx + cp * by - ay)
            lo, hi = self._reach[i]
            m = min(rho - lo, hi - rho)
            if not m >= 0.0:
                raise DKFault("unreachable", f"estimate ({x[0]:.6g}, {x[1]:.6g}, {x[2]:.6g}) cannot be "
                                             f"assembled (leg {i + 1} out of reach)")
            margin = min(margin, m)
        self._margin = margin

    def _measurement_before(self, qm: list[float], q1M_dot: Sequence[float]) -> list[float]:
        """q1M(t_{k-1}) for the index-consistent forms: the stored one, or right after a reset
        (none stored) q1M(t_k) - q1M_dot(t_k) Ts."""
        qp = self._q_prev
        if qp is None:
            Ts = self.Ts
            qp = [qm[0] - q1M_dot[0] * Ts, qm[1] - q1M_dot[1] * Ts, qm[2] - q1M_dot[2] * Ts,
                  qm[3] - q1M_dot[3] * Ts]
        return qp

    def step(self, q1M: Sequence[float], q1M_dot: Sequence[float]) -> list[float]:  # pragma: no cover
        raise NotImplementedError


class _FeedbackEstimator(Estimator):
    """An estimator with a position-feedback gain K (scalar or per drive, 0 < k Ts < 2)."""

    def __init__(self, kin: Kinematics, gain: float | Sequence[float], Ts: float, x0: Sequence[float],
                 min_sigma: float | None = None) -> None:
        self.K = check_gain(gain, Ts)
        super().__init__(kin, Ts, x0, min_sigma)


class FeedbackLiteral(_FeedbackEstimator):
    """Eq. (35) as printed: x_k = x_{k-1} + J1^+(x_{k-1}) [q1M_dot(t_k) + K (q1M(t_k) - q1(x_{k-1}))] Ts.

    residual = q1M(t_k) - q1(x(t_{k-1})), the printed feedback term. In steady motion it goes to
    ~0 while the estimate leads the true pose by one sample (v Ts): the motion enters twice.
    """

    name = "feedback_literal"

    def step(self, q1M: Sequence[float], q1M_dot: Sequence[float]) -> list[float]:
        x0, x1, x2 = self.x
        qm = [q1M[0], q1M[1], q1M[2], q1M[3]]
        q, J, M = self._linearise(x0, x1, x2, qm)
        K = self.K
        e = [qm[0] - q[0], qm[1] - q[1], qm[2] - q[2], qm[3] - q[3]]
        xd, c = pinv_apply2(J, M, q1M_dot, [K[0] * e[0], K[1] * e[1], K[2] * e[2], K[3] * e[3]])
        Ts = self.Ts
        return self._commit([x0 + (xd[0] + c[0]) * Ts, x1 + (xd[1] + c[1]) * Ts, x2 + (xd[2] + c[2]) * Ts],
                            xd, e, J, M, qm, 1)


class FeedbackConsistent(_FeedbackEstimator):
    """Eq. (35) with consistent indices (robot.md 6), the controller's default:

        x_k = x_{k-1} + J1^+(x_{k-1}) [q1M_dot(t_k) Ts + K Ts (q1M(t_{k-1}) - q1(x_{k-1}))].

    The feedback compares a measurement and an estimate of the same instant; q1M_dot(t_k) Ts
    carries the motion from t_{k-1} to t_k. Exact (up to the curvature of q1(x) over one sample)
    when q1M_dot is the differenced counts (q1M(t_k) - q1M(t_{k-1})) / Ts; an instantaneous
    velocity instead leaves a lag of about |q1_ddot| Ts / (2 k). On the first step after reset,
    q1M(t_{k-1}) is taken as q1M(t_k) - q1M_dot(t_k) Ts. residual = q1M(t_{k-1}) - q1(x_{k-1}),
    one sample old.
    """

    name = "feedback_consistent"

    def step(self, q1M: Sequence[float], q1M_dot: Sequence[float]) -> list[float]:
        Ts = self.Ts
        # a list copied in one call (compiled, indexing a Sequence is a generic call per item)
        qm = list(q1M) if isinstance(q1M, list) and len(q1M) == 4 else [q1M[0], q1M[1], q1M[2], q1M[3]]
        qp = self._measurement_before(qm, q1M_dot)
        xo = self.x
        x0, x1, x2 = xo[0], xo[1], xo[2]
        if self._lin_x is xo:   # linearised at this estimate by the last step
            q, J, M = self._lin_q, self._lin_J12, self._lin_M6
        else:
            q, J = self._ik12(x0, x1, x2, qp)
            M = normal_inverse6_12(J, self.min_sigma)
        K = self.K
        e = [qp[0] - q[0], qp[1] - q[1], qp[2] - q[2], qp[3] - q[3]]
        qd = [float(v) for v in q1M_dot] if not isinstance(q1M_dot, list) else q1M_dot
        xd, c = pinv_apply2_sym12(J, M, qd, [K[0] * e[0], K[1] * e[1], K[2] * e[2], K[3] * e[3]])
        c0, c1, c2 = c
        n0, n1, n2 = x0 + (xd[0] + c0) * Ts, x1 + (xd[1] + c1) * Ts, x2 + (xd[2] + c2) * Ts
        x = [n0, n1, n2]
        # The next step needs q1(x_k), J1(x_k) (unwrapped towards q1M(t_k)): compute them now, so
        # a caller gets the residual and J1 at the current estimate for free (`at_estimate`).
        # (v - v == 0.0: v finite, see _commit)
        if n0 - n0 == 0.0 and n1 - n1 == 0.0 and n2 - n2 == 0.0:
            nq, nJ = self._ik12(n0, n1, n2, qm)
            nM = normal_inverse6_12(nJ, self.min_sigma)
        else:
            nq, nJ, nM = q, J, M
        # J1 and (J1^T J1)^-1 live unboxed in _J12 / _lin_J12 and _lin_M6, not in the base's
        # row lists _J / _M (residual_n reads _J12)
        out = self._commit(x, xd, e, _ROWS_UNUSED, _ROWS_UNUSED, qm, 1)
        self._J12 = J
        self._lin_x = self.x
        self._lin_q, self._lin_J12, self._lin_M6 = nq, nJ, nM
        return out

    def _residual_counts(self) -> float:
        """residual_n with J1 where the last step linearised (at the reset pose before any step)."""
        if self._lin_x is None:
            n = null_jt_rows(self._J)
            r = self.residual
            return (n[0] * r[0] + n[1] * r[1] + n[2] * r[2] + n[3] * r[3]) * self._counts_per_rad
        n0, n1, n2, n3 = null_jt4_12(self._J12)
        r = self.residual
        return (n0 * r[0] + n1 * r[1] + n2 * r[2] + n3 * r[3]) * self._counts_per_rad

    def at_estimate(self) -> tuple[list[float], list[list[float]]] | None:
        """(q1(x_k), J1(x_k)) at the current estimate, computed by the last step (None before)."""
        if self._lin_x is not self.x:
            return None
        return self._lin_q, rows12(self._lin_J12)

    def linearised(self) -> bool:
        """The last step left q1, J1 at the current estimate (lin_q, lin_J12)."""
        return self._lin_x is self.x

    def lin_q(self) -> list[float]:
        """q1(x_k) at the current estimate (valid when `linearised`)."""
        return self._lin_q

    def lin_J12(self) -> J12:
        """J1(x_k) at the current estimate as its 12 entries row by row (valid when `linearised`)."""
        return self._lin_J12


class FeedbackGaussNewton(_FeedbackEstimator):
    """Prediction plus one damped Gauss-Newton correction on the current sample:

        x_pred = x_{k-1} + J1^+ q1M_dot(t_k) Ts          (J1 of the previous step)
        x_k    = x_pred + J1^+(x_pred) K Ts (q1M(t_k) - q1(x_pred))

    Same cost as eq. (35) (one inverse kinematics + J1 per step). The correction uses the newest
    measurement, so with k Ts = 1 it is one Gauss-Newton step from a predicted start and lands on
    the quantisation floor whatever the velocity source; k Ts < 1 filters count noise.
    residual = q1M(t_k) - q1(x_pred); xd = J1^+(x_pred) q1M_dot.
    """

    name = "feedback_gn"

    def step(self, q1M: Sequence[float], q1M_dot: Sequence[float]) -> list[float]:
        Ts = self.Ts
        qm = [q1M[0], q1M[1], q1M[2], q1M[3]]
        p = pinv_apply(self._J, self._M, q1M_dot)
        x0, x1, x2 = self.x[0] + p[0] * Ts, self.x[1] + p[1] * Ts, self.x[2] + p[2] * Ts
        q, J, M = self._linearise(x0, x1, x2, qm)
        K = self.K
        e = [qm[0] - q[0], qm[1] - q[1], qm[2] - q[2], qm[3] - q[3]]
        xd, c = pinv_apply2(J, M, q1M_dot, [K[0] * Ts * e[0], K[1] * Ts * e[1], K[2] * Ts * e[2],
                                             K[3] * Ts * e[3]])
        return self._commit([x0 + c[0], x1 + c[1], x2 + c[2]], xd, e, J, M, qm, 1)


class OpenLoop(Estimator):
    """Eq. (27): x_k = x_{k-1} + J1^+(x_{k-1}) q1M_dot(t_k) Ts; positions are never fed back, so it drifts.

    residual = q1M(t_{k-1}) - q1(x_{k-1}) is only monitored (it shows the drift).
    """

    name = "eq27"

    def step(self, q1M: Sequence[float], q1M_dot: Sequence[float]) -> list[float]:
        Ts = self.Ts
        qm = [q1M[0], q1M[1], q1M[2], q1M[3]]
        qp = self._measurement_before(qm, q1M_dot)
        x0, x1, x2 = self.x
        q, J, M = self._linearise(x0, x1, x2, qp)
        e = [qp[0] - q[0], qp[1] - q[1], qp[2] - q[2], qp[3] - q[3]]
        xd = pinv_apply(J, M, q1M_dot)
        return self._commit([x0 + xd[0] * Ts, x1 + xd[1] * Ts, x2 + xd[2] * Ts], xd, e, J, M, qm, 0)


class OpenLoopDesired(Estimator):
    """Eq. (26): x_k = x_{k-1} + J1^+(x_d(t_k)) q1M_dot(t_k) Ts, J1 at the desired pose of the same sample.

    step() needs x_desired. residual = q1M(t_{k-1}) - q1(x_{k-1}), monitored only; residual_n
    uses J1(x_d).
    """

    name = "eq26"

    def step(self, q1M: Sequence[float], q1M_dot: Sequence[float],
             x_desired: Sequence[float] | None = None) -> list[float]:
        if x_desired is None:
            raise ValueError("eq. (26) needs the desired pose x_desired(t_k) at every step")
        Ts = self.Ts
        qm = [q1M[0], q1M[1], q1M[2], q1M[3]]
        qp = self._measurement_before(qm, q1M_dot)
        _, J, M = self._linearise(float(x_desired[0]), float(x_desired[1]), float(x_desired[2]), qp)
        x0, x1, x2 = self.x
        try:
            q = self.kin.ik(x0, x1, x2, qp)
        except Unreachable as exc:
            raise DKFault("unreachable", f"estimate ({x0:.6g}, {x1:.6g}, {x2:.6g}): {exc}") from None
        except (ValueError, OverflowError):
            raise DKFault("nonfinite", f"non-finite measurement {list(qp)}") from None
        e = [qp[0] - q[0], qp[1] - q[1], qp[2] - q[2], qp[3] - q[3]]
        xd = pinv_apply(J, M, q1M_dot)
        return self._commit([x0 + xd[0] * Ts, x1 + xd[1] * Ts, x2 + xd[2] * Ts], xd, e, J, M, qm, 0)


class NewtonEstimator(Estimator):
    """`newton` warm-started every sample (the paper's section 4.1).

    The start is the previous estimate, or with predict=True (default) the previous estimate
    moved by J1^+ q1M_dot(t_k) Ts (J1 of the previous solution), which saves about one
    iteration in motion. Raises DKFault("not_converged") when Newton fails (iteration cap or
    divergence guard). residual = q1M(t_k) - q1(x_k); iterations = Gauss-Newton steps of this sample.
    """

    name = "newton"

    def __init__(self, kin: Kinematics, Ts: float, x0: Sequence[float], tol: float = 1e-9,
                 max_iter: int = 20, min_sigma: float | None = None, predict: bool = True) -> None:
        self.tol = float(tol)
        self.max_iter = int(max_iter)
        self.predict = bool(predict)
        self.last: DKResult | None = None
        super().__init__(kin, Ts, x0, min_sigma)

    def step(self, q1M: Sequence[float], q1M_dot: Sequence[float]) -> list[float]:
        qm = [q1M[0], q1M[1], q1M[2], q1M[3]]
        start = self.x
        if self.predict:
            p = pinv_apply(self._J, self._M, q1M_dot)
            Ts = self.Ts
            start = [start[0] + p[0] * Ts, start[1] + p[1] * Ts, start[2] + p[2] * Ts]
        res = newton(self.kin, qm, start, self.tol, self.max_iter)
        self.last = res
        if not res.converged:
            raise DKFault("not_converged", f"Newton stopped after {res.iterations} iterations: {res.reason}")
        x0, x1, x2 = res.x
        q, J, M = self._linearise(x0, x1, x2, qm)
        e = [qm[0] - q[0], qm[1] - q[1], qm[2] - q[2], qm[3] - q[3]]
        xd = pinv_apply(J, M, q1M_dot)
        return self._commit([x0, x1, x2], xd, e, J, M, qm, res.iterations)


def make_estimator(method: str, kin: Kinematics, gain: float | Sequence[float], Ts: float,
                   x0: Sequence[float], **options: float) -> Estimator:
    """Build an estimator by name (see METHODS); options go to the class (min_sigma; tol, max_iter)."""
    if method == "feedback_consistent":
        return FeedbackConsistent(kin, gain, Ts, x0, **options)
    if method == "feedback_literal":
        return FeedbackLiteral(kin, gain, Ts, x0, **options)
    if method == "feedback_gn":
        return FeedbackGaussNewton(kin, gain, Ts, x0, **options)
    check_sample_time(Ts)
    if method == "eq26":
        return OpenLoopDesired(kin, Ts, x0, **options)
    if method == "eq27":
        return OpenLoop(kin, Ts, x0, **options)
    if method == "newton":
        return NewtonEstimator(kin, Ts, x0, **options)  # type: ignore[arg-type]
    raise ValueError(f"unknown direct-kinematics method {method!r}; choose one of {', '.join(METHODS)}")

