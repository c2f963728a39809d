"""Geometric self-calibration of the planar 4-RRR from its own encoders (docs/calibration.md).

Model. Per leg i seven parameters, in this order: the drive axis A_i (x, y), the proximal and
distal lengths l1_i, l2_i, the attachment point b_i (x, y, platform frame) and the encoder zero
offset z_i (rad; measured angle = model angle + z_i). 28 in all, the vector `p`. A sample k is
one set of four measured drive angles qm_k (one SYNC) and, optionally, an external measurement
of the same pose.

Residuals (variable projection). For a given p every sample's pose X_k is the weighted
least-squares fit of its own measurements (encoder angles, plus the external pose when there is
one), so the poses are never free parameters of the outer problem. What is left per sample is
r_k = [(qm_k - q(X_k; p)) / s_q ; W (Xm_k - X_k)]; without an external pose it lies along the
null direction n of J1^T, i.e. it is the fourth-encoder residual. Its Jacobian with respect to p
is the projected one, (I - F_X F_X^+) F_p (Kaufman's form of the variable-projection
derivative), with F_X, F_p the derivatives of r_k with respect to X_k and p at the inner
optimum.

Observability: the SVD of that Jacobian in scaled parameters (lengths in m, zero offsets as arcs
at the elbow, l1 z) gives the identifiable combinations. With encoders alone there are seven
exact gauge freedoms (frame translation x, y, frame rotation with all encoder zeros, scale, the
platform frame's origin x, y and orientation). They are never fitted: each is fixed by one
condition (below) and named in the report; directions observed too weakly (standard deviation
above `max_std`) are fixed at the start values as well and named. External poses remove the
gauges.

Gauge conditions (a choice, documented): frame rotation -> the mean encoder zero offset keeps its
configured value (the frame's x axis is the one the zeros define); every other gauge -> the
change has no component along it (minimum norm: the mean drive-axis position, the overall scale
and the mean attachment point and its orientation stay as configured).

Pure numpy/scipy; no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from rtcontrol.core.geometry import RobotParams

LEG_KEYS = ("A.x", "A.y", "l1", "l2", "b.x", "b.y", "zero")
NP = 7 * 4
ZERO_STD_COUNTS = 0.25       # zero offsets less certain than this stay as configured
AX, AY, L1, L2, BX, BY, Z = range(7)


class CalibrationError(ValueError):
    """The data cannot be used for an identification (unreachable poses, too few samples, ...)."""


def param_names() -> list[str]:
    return [f"{k.replace('.', f'{i + 1}.') if '.' in k else f'{k}[{i + 1}]'}"
            for i in range(4) for k in LEG_KEYS]


NAMES = param_names()


def index(name: str) -> int:
    try:
        return NAMES.index(name)
    except ValueError:
        raise CalibrationError(f"unknown parameter {name!r}; known: {', '.join(NAMES)}") from None


def vector_from_params(params: RobotParams, zero_offsets: Sequence[float] = (0.0,) * 4) -> np.ndarray:
    """The parameter vector p (28,) of a robot model; zero offsets in rad (default none)."""
    p = np.zeros((4, 7))
    for i in range(4):
        p[i] = (*params.drive_axes[i], params.l1[i], params.l2[i], *params.attachments[i], zero_offsets[i])
    return p.ravel()


def params_from_vector(params: RobotParams, p: np.ndarray) -> RobotParams:
    """A copy of `params` with the geometry of p (the zero offsets are not part of RobotParams)."""
    P = np.asarray(p, dtype=float).reshape(4, 7)
    return params.with_deviation(
        drive_axes=tuple((float(P[i, AX]), float(P[i, AY])) for i in range(4)),
        l1=tuple(float(P[i, L1]) for i in range(4)),
        l2=tuple(float(P[i, L2]) for i in range(4)),
        attachments=tuple((float(P[i, BX]), float(P[i, BY])) for i in range(4)),
    )


def units(p: np.ndarray) -> np.ndarray:
    """Scale of each parameter for the SVD: 1 for lengths, 1 / l1_i for a zero offset (so one
    scaled unit is one metre everywhere, at the elbow for the zeros)."""
    u = np.ones(NP)
    P = np.asarray(p).reshape(4, 7)
    for i in range(4):
        u[7 * i + Z] = 1.0 / P[i, L1]
    return u


# -------------------------------------------------------------------------------------------
# Kinematics, vectorised over samples
# -------------------------------------------------------------------------------------------

def leg_terms(p: np.ndarray, X: np.ndarray, sigma: Sequence[int],
              derivatives: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """q(X; p) incl. zero offsets (N, 4), J1 = dq/dX (N, 4, 3), and dq_i/dp_leg_i (N, 4, 7).

    From the closure |C_i - A_i - l1 e(q_i)| = l2 differentiated: with u the unit distal arm
    vector and s = sin(beta - q), c = cos(beta - q):
    dq = [u . (dC - dA) - c dl1 - dl2] / (l1 s),  dC = dp + E r dpsi + Rot(psi) db.
    """
    P = np.asarray(p, dtype=float).reshape(4, 7)
    X = np.atleast_2d(np.asarray(X, dtype=float))
    Ax, Ay, l1, l2, bx, by, z = (P[:, j] for j in range(7))
    cp, sp = np.cos(X[:, 2:3]), np.sin(X[:, 2:3])
    rx = cp * bx - sp * by
    ry = sp * bx + cp * by
    dx = X[:, 0:1] + rx - Ax
    dy = X[:, 1:2] + ry - Ay
    rho = np.hypot(dx, dy)
    with np.errstate(divide="ignore", invalid="ignore"):
        ca = (l1 * l1 + rho * rho - l2 * l2) / (2.0 * l1 * rho)
    if not np.all(np.abs(ca) <= 1.0):
        bad = np.argwhere(~(np.abs(ca) <= 1.0))[0]
        raise CalibrationError(f"sample {bad[0]}: leg {bad[1] + 1} cannot reach pose "
                               f"{np.round(X[bad[0]], 6).tolist()} with these parameters")
    q = np.arctan2(dy, dx) + np.asarray(sigma, dtype=float) * np.arccos(ca)
    cq, sq = np.cos(q), np.sin(q)
    ux = (dx - l1 * cq) / l2
    uy = (dy - l1 * sq) / l2
    s = cq * uy - sq * ux
    k = 1.0 / (l1 * s)
    J1 = np.stack([ux * k, uy * k, (rx * uy - ry * ux) * k], axis=-1)
    D = None
    if derivatives:
        c = cq * ux + sq * uy
        D = np.stack([-ux * k, -uy * k, -c * k, -k, (cp * ux + sp * uy) * k, (cp * uy - sp * ux) * k,
                      np.ones_like(k)], axis=-1)
    return q + z, J1, D


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# -------------------------------------------------------------------------------------------
# Data
# -------------------------------------------------------------------------------------------

@dataclass
class Samples:
    """Measured drive angles qm (N, 4) rad, start poses X0 (N, 3) for the pose fits (e.g. the
    logged estimate), optional external poses Xm (N, 3) with a mask `measured` (N,)."""

    qm: np.ndarray
    X0: np.ndarray
    Xm: np.ndarray | None = None
    measured: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.qm = np.asarray(self.qm, dtype=float).reshape(-1, 4)
        self.X0 = np.asarray(self.X0, dtype=float).reshape(-1, 3)
        n = len(self.qm)
        if len(self.X0) != n:
            raise CalibrationError(f"{n} encoder samples but {len(self.X0)} start poses")
        if self.Xm is None:
            self.Xm = np.zeros((n, 3))
            self.measured = np.zeros(n, dtype=bool)
        else:
            self.Xm = np.asarray(self.Xm, dtype=float).reshape(-1, 3)
            self.measured = (np.ones(n, dtype=bool) if self.measured is None
                             else np.asarray(self.measured, dtype=bool))
        if not (np.all(np.isfinite(self.qm)) and np.all(np.isfinite(self.X0))):
            raise CalibrationError("encoder samples and start poses must be finite")
        assert self.measured is not None
        if len(self.measured) != n or len(self.Xm) != n:
            raise CalibrationError(f"{n} encoder samples but {len(self.Xm)} external pose rows")
        if not np.all(np.isfinite(self.Xm[self.measured])):
            raise CalibrationError("external poses must be finite")
        self.Xm = np.where(self.measured[:, None], self.Xm, 0.0)   # unmeasured rows carry no weight

    def __len__(self) -> int:
        return len(self.qm)

    @property
    def n_measured(self) -> int:
        assert self.measured is not None
        return int(self.measured.sum())

    @staticmethod
    def concat(parts: Sequence[Samples]) -> Samples:
        return Samples(np.concatenate([s.qm for s in parts]), np.concatenate([s.X0 for s in parts]),
                       np.concatenate([s.Xm for s in parts]),  # type: ignore[misc]
                       np.concatenate([s.measured for s in parts]))  # type: ignore[misc]


@dataclass(frozen=True)
class Noise:
    """Measurement standard deviations: encoder angle (rad), external pose (m, m, rad)."""

    encoder: float
    pose: tuple[float, float, float] = (5e-6, 5e-6, 5e-5)

    @staticmethod
    def quantisation(rad_per_count: float, pose: tuple[float, float, float] = (5e-6, 5e-6, 5e-5)) -> Noise:
        """Rounding to whole counts: uniform over one count, standard deviation 1 / sqrt(12)."""
        return Noise(rad_per_count / math.sqrt(12.0), pose)


def solve_poses(p: np.ndarray, sigma: Sequence[int], data: Samples, noise: Noise,
                X0: np.ndarray | None = None, max_iter: int = 30, tol: float = 1e-13) -> np.ndarray:
    """Every sample's pose: Gauss-Newton on its weighted residuals (encoders, external pose)."""
    X = np.array(data.X0 if X0 is None else X0, dtype=float)
    assert data.measured is not None and data.Xm is not None
    w2 = (data.measured[:, None] / np.square(noise.pose))  # (N, 3), 0 where not measured
    inv_sq2 = 1.0 / noise.encoder ** 2
    for _ in range(max_iter):
        q, J1, _ = leg_terms(p, X, sigma, derivatives=False)
        r = wrap(data.qm - q)
        H = np.einsum("nia,nib->nab", J1, J1) * inv_sq2
        H[:, [0, 1, 2], [0, 1, 2]] += w2
        g = np.einsum("nia,ni->na", J1, r) * inv_sq2 + w2 * (data.Xm - X)
        try:
            dX = np.linalg.solve(H, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            raise CalibrationError("pose fit singular (a sample at a singular pose?)") from None
        X += dX
        if not np.all(np.isfinite(X)):
            raise CalibrationError("pose fit diverged (parameters far from the mechanism?)")
        if np.max(np.abs(dX)) < tol:
            break
    return X


def residuals(p: np.ndarray, sigma: Sequence[int], data: Samples, noise: Noise,
              X0: np.ndarray | None = None,
              jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(r, dr/dp, poses): normalised residuals of all samples at their fitted poses and the
    variable-projection Jacobian (M, 28)."""
    X = solve_poses(p, sigma, data, noise, X0)
    q, J1, D = leg_terms(p, X, sigma, derivatives=jacobian)
    assert data.measured is not None and data.Xm is not None
    m = data.measured
    W = 1.0 / np.asarray(noise.pose)
    rq = wrap(data.qm - q) / noise.encoder
    rx = (W * (data.Xm - X))[m]
    r = np.concatenate([rq.ravel(), rx.ravel()])
    if not jacobian:
        return r, None, X
    assert D is not None
    n = len(X)
    Fq_p = np.zeros((n, 4, NP))
    for i in range(4):
        Fq_p[:, i, 7 * i:7 * i + 7] = -D[:, i, :] / noise.encoder
    Fq_X = -J1 / noise.encoder                                  # (N, 4, 3)
    H = np.einsum("nia,nib->nab", Fq_X, Fq_X)
    H[:, [0, 1, 2], [0, 1, 2]] += m[:, None] * W ** 2
    T = np.linalg.solve(H, np.einsum("nia,nik->nak", Fq_X, Fq_p))   # (N, 3, 28) = -dX/dp
    Jq = Fq_p - np.einsum("nia,nak->nik", Fq_X, T)
    Jx = (W[None, :, None] * T)[m]                               # d(W (Xm - X))/dp = W T
    return r, np.concatenate([Jq.reshape(-1, NP), Jx.reshape(-1, NP)]), X


def degrees_of_freedom(data: Samples, n_free: int) -> int:
    """Residuals minus fitted unknowns (3 per pose and the free parameter combinations)."""
    return 4 * len(data) + 3 * data.n_measured - 3 * len(data) - n_free


# -------------------------------------------------------------------------------------------
# Observability
# -------------------------------------------------------------------------------------------

GAUGE_NAMES = ("frame translation x", "frame translation y", "frame rotation (all encoder zeros with it)",
               "scale", "platform reference point x", "platform reference point y",
               "platform frame orientation")


def gauge_vectors(p: np.ndarray) -> np.ndarray:
    """The seven exact symmetries of the encoder-only problem as parameter changes (7, 28):
    each changes the mechanism and all poses so that no encoder angle changes."""
    P = np.asarray(p).reshape(4, 7)
    G = np.zeros((7, 4, 7))
    for i in range(4):
        ax, ay, l1, l2, bx, by, _ = P[i]
        G[0, i, AX] = 1.0
        G[1, i, AY] = 1.0
        G[2, i, AX], G[2, i, AY], G[2, i, Z] = -ay, ax, -1.0
        G[3, i, [AX, AY, L1, L2, BX, BY]] = ax, ay, l1, l2, bx, by
        G[4, i, BX] = 1.0
        G[5, i, BY] = 1.0
        G[6, i, BX], G[6, i, BY] = -by, bx
    return G.reshape(7, NP)


@dataclass
class Observability:
    """SVD of the scaled identification Jacobian over the free parameters.

    singular: all singular values; rank: how many are identifiable; condition: s_max / s_min over
    the identifiable ones; null: named unidentifiable combinations (name, scaled unit vector over
    the free parameters); weak: identifiable in exact arithmetic but with a standard deviation
    above the limit (name, vector, std in m).
    """

    free: np.ndarray                       # indices into the 28 parameters
    singular: np.ndarray
    V: np.ndarray                          # right singular vectors (rows), scaled space
    rank: int
    condition: float
    null: list[tuple[str, np.ndarray]] = field(default_factory=list)
    weak: list[tuple[str, np.ndarray, float]] = field(default_factory=list)

    @property
    def n_identifiable(self) -> int:
        return self.rank - len(self.weak)


def _describe(v: np.ndarray, free: np.ndarray, top: int = 4) -> str:
    order = np.argsort(-np.abs(v))[:top]
    return " ".join(f"{v[j]:+.2f} {NAMES[free[j]]}" for j in order if abs(v[j]) > 0.05)


def analyse(J: np.ndarray, p: np.ndarray, free: np.ndarray, noise_scale: float = 1.0,
            max_std: float = 5e-5, rtol: float = 1e-7) -> Observability:
    """Observability of the free parameters from the (normalised) Jacobian J (M, 28).

    Directions with singular value below rtol * s_max are unidentifiable; they are matched
    against the known gauges (a gauge counts when it lies in the free parameters and in the
    numerical null space). Directions whose standard deviation noise_scale / s exceeds max_std
    (scaled units: m) are reported as weak.
    """
    u = units(p)[free]
    Js = J[:, free] * u
    _, S, Vt = np.linalg.svd(Js, full_matrices=False)
    tol = rtol * S[0] if len(S) else 0.0
    rank = int(np.sum(S > tol))
    null_basis = Vt[rank:]
    null: list[tuple[str, np.ndarray]] = []
    G = gauge_vectors(p)
    fixed = np.setdiff1d(np.arange(NP), free)
    named: list[np.ndarray] = []
    for name, g in zip(GAUGE_NAMES, G, strict=True):
        if np.any(np.abs(g[fixed]) > 0.0):
            continue          # a fixed parameter breaks this symmetry
        gs = g[free] / u
        gs = gs / np.linalg.norm(gs)
        if null_basis.shape[0] and np.linalg.norm(null_basis @ gs) > 1.0 - 1e-6:
            null.append((name, gs))
            named.append(gs)
    # null directions that no named gauge explains
    if null_basis.shape[0] > len(named):
        Q = np.linalg.qr(np.array(named).T)[0] if named else np.zeros((len(free), 0))
        rest = null_basis - (null_basis @ Q) @ Q.T
        Ur, Sr, Vr = np.linalg.svd(rest, full_matrices=False)
        for k in range(null_basis.shape[0] - len(named)):
            v = Vr[k]
            null.append((f"unnamed: {_describe(v, free)}", v))
    weak: list[tuple[str, np.ndarray, float]] = []
    for j in range(rank):
        std = noise_scale / S[j]
        if std > max_std:
            weak.append((_describe(Vt[j], free), Vt[j], float(std)))
    strong = S[:rank - len(weak)] if rank > len(weak) else S[:0]
    cond = float(strong[0] / strong[-1]) if len(strong) else math.inf
    return Observability(free, S, Vt, rank, cond, null, weak)


# -------------------------------------------------------------------------------------------
# Identification
# -------------------------------------------------------------------------------------------

@dataclass
class Identification:
    p0: np.ndarray                         # start (nominal) parameters
    p: np.ndarray                          # identified parameters (28,)
    std: np.ndarray                        # standard deviations (28,), 0 for fixed
    cov: np.ndarray                        # (28, 28)
    observability: Observability           # at the solution
    fixed: list[str]                       # parameters held (by request)
    constraints: list[str]                 # what was held because it cannot be identified
    rms_before: float                      # residual RMS (normalised: 1 = noise level)
    rms_after: float
    sigma2: float                          # residual variance factor
    dof: int
    poses: np.ndarray                      # fitted poses (N, 3)
    nfev: int
    basis: np.ndarray                      # (28, r) p = p0 + basis @ delta

    def zero_counts(self, rad_per_count: float) -> list[int]:
        """Zero offsets in whole counts (to add to robot.toml's zero_counts)."""
        return [int(round(self.p[7 * i + Z] / rad_per_count)) for i in range(4)]


def _basis(p0: np.ndarray, free: np.ndarray, obs: Observability) -> tuple[np.ndarray, list[str]]:
    """Columns spanning the parameter changes allowed: orthogonal (scaled space) to one condition
    per unidentifiable direction. Frame rotation: the mean zero offset is held; others: minimum
    norm."""
    u = units(p0)[free]
    conds: list[np.ndarray] = []
    names: list[str] = []
    zero_cols = np.array([k for k, j in enumerate(free) if j % 7 == Z])
    for name, v in obs.null:
        if name.startswith("frame rotation") and len(zero_cols):
            c = np.zeros(len(free))
            c[zero_cols] = 1.0           # the zeros' sum, in scaled units
            conds.append(c / np.linalg.norm(c))
            names.append(f"{name}: held by keeping the mean encoder zero offset")
        else:
            conds.append(v)
            names.append(f"{name}: held at the start value (no change along it)")
    for name, v, std in obs.weak:
        conds.append(v)
        names.append(f"weakly observed ({std * 1e6:.0f} um std): {name}: held at the start value")
    if conds:
        C = np.array(conds).T
        Q, _ = np.linalg.qr(C)
        # orthogonal complement of span(C)
        full = np.linalg.svd(np.eye(len(free)) - Q @ Q.T)[0][:, :len(free) - C.shape[1]]
    else:
        full = np.eye(len(free))
    B = np.zeros((NP, full.shape[1]))
    B[free] = full * u[:, None]
    return B, names


def identify(nominal: RobotParams, data: Samples, noise: Noise, *, fixed: Sequence[str] = (),
             p_start: np.ndarray | None = None, max_std: float = 5e-5,
             max_nfev: int = 50) -> Identification:
    """Nonlinear least squares (scipy least_squares) on the identifiable combinations.

    The observability analysis runs first at the start parameters; the unidentifiable and weak
    directions are held (see `_basis`) and the rest is fitted. Standard deviations come from
    sigma2 (J^T J)^-1 with sigma2 the residual variance factor (residual sum of squares over
    degrees of freedom, in units of the stated noise).
    """
    if len(data) < 10:
        raise CalibrationError(f"only {len(data)} samples: too few for an identification")
    sigma = nominal.sigma
    p0 = vector_from_params(nominal) if p_start is None else np.asarray(p_start, dtype=float).copy()
    fixed_idx = sorted({index(n) for n in fixed})
    free = np.array([j for j in range(NP) if j not in fixed_idx])
    r0, J0, X = residuals(p0, sigma, data, noise)
    assert J0 is not None
    obs0 = analyse(J0, p0, free, 1.0, max_std)
    B, constraints = _basis(p0, free, obs0)
    if B.shape[1] == 0:
        raise CalibrationError("no parameter combination is observed well enough by these data "
                               "(run the excitation trajectory, or add external poses)")
    poses = [X]

    def fun(d: np.ndarray) -> np.ndarray:
        r, _, Xk = residuals(p0 + B @ d, sigma, data, noise, poses[0], jacobian=False)
        return r

    def jac(d: np.ndarray) -> np.ndarray:
        _, J, Xk = residuals(p0 + B @ d, sigma, data, noise, poses[0])
        poses[0] = Xk
        assert J is not None
        return J @ B

    sol = least_squares(fun, np.zeros(B.shape[1]), jac=jac, method="lm", x_scale="jac",
                        max_nfev=max_nfev * (B.shape[1] + 1), xtol=1e-12, ftol=1e-12)
    p = p0 + B @ sol.x
    r, J, X = residuals(p, sigma, data, noise, poses[0])
    assert J is not None
    dof = degrees_of_freedom(data, B.shape[1])
    if dof <= 0:
        raise CalibrationError(f"{len(data)} samples leave no degrees of freedom for "
                               f"{B.shape[1]} parameter combinations")
    sigma2 = float(r @ r / dof)
    JB = J @ B
    try:
        cov_d = sigma2 * np.linalg.inv(JB.T @ JB)
    except np.linalg.LinAlgError:
        raise CalibrationError("the fitted combinations became unobservable at the solution") from None
    cov = B @ cov_d @ B.T
    obs = analyse(J, p, free, math.sqrt(sigma2), max_std)
    return Identification(p0=p0, p=p, std=np.sqrt(np.clip(np.diag(cov), 0.0, None)), cov=cov,
                          observability=obs, fixed=[NAMES[j] for j in fixed_idx], constraints=constraints,
                          rms_before=float(np.sqrt(np.mean(r0 ** 2))),
                          rms_after=float(np.sqrt(np.mean(r ** 2))),
                          sigma2=sigma2, dof=dof, poses=X, nfev=int(sol.nfev), basis=B)


def identify_with_whole_zeros(nominal: RobotParams, data: Samples, noise: Noise, rad_per_count: float,
                              **options: object) -> tuple[Identification, Identification, list[int]]:
    """Two passes: everything (zero offsets free), then the zero offsets rounded to whole counts
    (robot.toml holds integers) and fixed while the geometry is fitted again around them.
    Returns (first pass, final, zero offsets in counts)."""
    fixed = list(options.pop("fixed", ()))  # type: ignore[call-overload]
    first = identify(nominal, data, noise, fixed=fixed, **options)  # type: ignore[arg-type]
    counts = first.zero_counts(rad_per_count)
    for i in range(4):
        # a zero offset known no better than a quarter count cannot be rounded meaningfully:
        # keep the configured zero (the geometry fit around it absorbs what it can)
        if not first.std[7 * i + Z] <= ZERO_STD_COUNTS * rad_per_count:
            counts[i] = 0
    p1 = first.p.copy()
    for i in range(4):
        p1[7 * i + Z] = counts[i] * rad_per_count
    zeros = [f"zero[{i + 1}]" for i in range(4)]
    final = identify(nominal, data, noise, fixed=sorted(set(fixed) | set(zeros)), p_start=p1,
                     **options)  # type: ignore[arg-type]
    final.p0 = first.p0
    return first, final, counts


def predicted_pose_error(nominal: RobotParams, p_true: np.ndarray, p_model: np.ndarray,
                         X_true: np.ndarray) -> np.ndarray:
    """Pose error (N, 3) of the least-squares direct kinematics with model p_model on exact
    encoder angles of a mechanism p_true at poses X_true (no quantisation)."""
    q, _, _ = leg_terms(p_true, X_true, nominal.sigma, derivatives=False)
    data = Samples(q, X_true)
    X = solve_poses(p_model, nominal.sigma, data, Noise(1.0))
    return X - X_true


def noise_free_estimate(nominal: RobotParams, p_true: np.ndarray, poses: np.ndarray, noise: Noise,
                        rad_per_count: float, max_std: float = 5e-5) -> np.ndarray:
    """What the identification converges to on these poses without quantisation or noise:
    the true parameters seen through the gauge conditions and the held weak directions (its
    pose error is the bound the observability analysis predicts for encoders alone)."""
    q, _, _ = leg_terms(p_true, poses, nominal.sigma, derivatives=False)
    exact = Samples(q, poses)
    _, final, _ = identify_with_whole_zeros(nominal, exact, noise, rad_per_count, max_std=max_std)
    return final.p


# -------------------------------------------------------------------------------------------
# Encoder zeros from a known pose
# -------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ZeroResult:
    """Zero offsets from a pinned pose: counts to add to zero_counts, and the encoders' misfit
    at that pose before and after (q1M - q1(pose), counts, per drive)."""

    offsets: tuple[int, int, int, int]
    exact: tuple[float, float, float, float]     # the offsets before rounding, counts
    before: tuple[float, float, float, float]
    after: tuple[float, float, float, float]


def zeros_from_pose(params: RobotParams, q_mean: Sequence[float], pose: Sequence[float],
                    rad_per_count: float) -> ZeroResult:
    """Encoder zero offsets that make the model's inverse kinematics at the pinned `pose`
    reproduce the mean measured angles `q_mean` (4,), rad, rounded to whole counts."""
    q, _, _ = leg_terms(vector_from_params(params), np.array([pose], dtype=float), params.sigma,
                        derivatives=False)
    miss = wrap(np.asarray(q_mean, dtype=float) - q[0]) / rad_per_count
    counts = np.round(miss).astype(int)
    after = miss - counts
    return ZeroResult(tuple(int(c) for c in counts), tuple(float(v) for v in miss),  # type: ignore[arg-type]
                      tuple(float(v) for v in miss), tuple(float(v) for v in after))  # type: ignore[arg-type]
