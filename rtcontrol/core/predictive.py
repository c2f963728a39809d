"""Model-based predictive control in operational space (issue 9, robot.md 3 and 5).

Prediction model
    The rigid-body model of `dynamics.py`, Mx Xdd + C Xd = J1^T (u - tau_f), written for the
    error e = z - z_ref, z = [X; Xd], about the planned reference (known over the horizon):

        d/dt e_X = e_Xd,   d/dt e_Xd = G u - Mx^-1 F_drift - Xdd_ref,   G = Mx^-1 J1^T,
        F_drift = C(X_ref, Xd_ref) Xd_ref + J1^T tau_f(J1 Xd_ref)

    The drift (velocity terms, friction at the reference joint speeds, the reference
    acceleration) is evaluated at every horizon sample: the full model (`Dynamics.evaluate`) at
    a few reference samples ("linearisation nodes", default 2: first and last) interpolated
    linearly, the Coulomb tanh at every sample. The input matrix G is held at its value over the
    first decision interval: it changes by ~1 % over a 50 ms horizon, which moves only the far
    predictions (no measurable effect on tracking, see docs/predictive.md) and makes the
    Hessian a sum of Kronecker products of constant block patterns with 4x4 matrices. Not
    linearised: the position dependence of Mx, J1, C about the reference (errors are
    micrometres, ~1e-5 of the inertial force) and the friction slope d tau_f / d qd (modelled
    in a first version: no difference in tracking, at four times the cost). Each period is
    integrated exactly for a zero-order-hold torque, the drift averaged over the period
    (trapezoid), so the reference is followed without a lag of half a period.

Timing (one-cycle torque delay)
    At cycle k the estimate is at t_k and the drives already hold tau_prev for [t_k, t_{k+1}];
    the torque computed now acts over [t_{k+1}, t_{k+2}]. ref_X[j] is the reference at
    t_{k+1+j}, j = 0..N-1. The prediction starts from (X_est, Xd_est) at t_k, applies tau_prev
    over the first period, and the decision variables u_0..u_{N-2} (grouped into blocks of
    constant torque, "move blocking") act on the remaining N - 1 periods. `velocity_lag`
    (default 0.5) says by how many periods Xd_est lags the true velocity: the estimators
    difference the counts, so Xd_est is the mean over the last period (half a period old); the
    reference acceleration times that lag is added.

Cost (incremental form)
    sum_{j=1}^{N-1} ||W_p e_X(t_{k+1+j})||^2 + ||W_v e_Xd||^2
      + sum_b ||W_du (u_b - u_{b-1})||^2          (u_{-1} = tau_prev: penalises the torque change)
      + w_n sum_b len_b (n^T u_b - lambda*)^2      (preload along the null space n of J1^T)
      + w_u sum_b len_b ||u_b||^2                  (optional; 0 by default)
    The four torques are the decision variables, so the split over the redundant drive is the
    optimiser's: the range part of u is set by tracking, the null-space part by the preload term,
    and the torque limits may trade the two.

Constraints and solver
    |u_i| <= torque_limit on every block. The condensed problem is a small box-constrained QP
    (4 x blocks variables, 24 by default) with a positive-definite Hessian (the torque-change
    term alone makes it so). It is solved by a primal active-set method for simple bounds (the
    textbook method, Nocedal & Wright section 16.5, specialised to bounds): each iteration is one
    solve on the free variables; it terminates finitely, needs no tuning, and the usual case
    costs nothing extra (the unconstrained optimum is feasible: zero iterations). Every iterate
    is feasible and the cost never increases, so reaching the iteration cap still gives torques
    inside the limits. A general QP solver (or scipy's bvls, ~1.4 ms here) buys nothing for box
    constraints; a primal-dual active set (semismooth Newton) was tried first and can cycle on
    dense Hessians.

Cost per cycle (what the compiled build spends its time on)
    Everything is scalar code on native floats, which mypyc compiles to C; numpy and LAPACK only
    on the rare paths (bounds active, or a Hessian not numerically positive definite). The node
    models and the Hessian's 4x4 blocks are native classes (`_Node`, spd_blocks.Block4): a list
    of floats boxes every entry written, which at these sizes costs more than the arithmetic (a
    24x24 Cholesky on lists ~30 us compiled, LAPACK's call ~5 us, the blocks ~2 us). The drift
    is interpolated per sample (friction tanh formed from exp, a native operation there); the
    gradient's projection onto the blocks is two sweeps along the horizon per axis (the free
    response forward, the adjoint sums backward), O(N) with no (blocks x N) product; the Hessian
    is assembled block by block from the constant patterns and three 4x4 matrices G^T W_p^2 G,
    G^T W_v^2 G, n n^T, then factorised by a block Cholesky. An exact solve in a few 4x4
    operations does not exist: the tracking, torque-change and preload patterns are not
    simultaneously diagonalisable. The reference window comes from the tick as flat lists (no
    conversion); (N, 3) arrays are accepted and converted (~6 us for three).

Determinism
    `update` is a pure function of its arguments: no warm start, no state from earlier cycles
    (`reset` only clears the read-outs; the preallocated blocks are scratch, every entry written
    before it is read in each cycle). A log replays bit for bit on the same numpy/BLAS; the
    compiled and the pure build perform the same IEEE operations. `ALGORITHM` numbers the
    operations' order: a log records it, and a re-run of a log of another version says why its
    torques differ in the last bits.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.linalg.lapack import dposv as _dposv

from rtcontrol.core.control import ControlOutput, Reference
from rtcontrol.core.dynamics import Dynamics
from rtcontrol.core.geometry import RobotParams
from rtcontrol.core.kinematics import Kinematics, Unreachable
from rtcontrol.core.spd_blocks import Block4, Vec4, block_cholesky_solve
from rtcontrol.core.validate import ConfigError, Table

__all__ = ["ALGORITHM", "PredictiveController", "PredictiveError", "default_blocks"]

CONFIG_KEY = "controller.predictive"

# Version of the computation's floating-point operations, recorded in the log's metadata
# (rtcontrol/predictive_algorithm): a log written by another version re-runs with differences in
# the last bits of the torques, and the re-run says why. 1: per-sample numpy arrays (logs without
# the key); 2: scalar loops along the horizon, tanh from exp; 3: the gradient by sweeps along the
# horizon (no Lam matrix products), the Hessian assembled and factorised in 4x4 blocks of native
# floats (no numpy, no LAPACK on the usual path). The same problem, the same solution to ~1e-14
# relative (tests/test_predictive_qp.py).
ALGORITHM = 3


class PredictiveError(ValueError):
    """The controller cannot compute a torque (bad input or a reference it cannot model)."""


def default_blocks(n_intervals: int) -> list[int]:
    """Move blocking: fine steps first (they decide the applied torque), coarser later."""
    pattern = [1, 1, 2, 4, 8, 8]
    out: list[int] = []
    rest = n_intervals
    for b in pattern:
        if rest <= 0:
            break
        out.append(min(b, rest))
        rest -= out[-1]
    while rest > 0:
        out.append(min(8, rest))
        rest -= out[-1]
    return out


def _det3(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float,
          c0: float, c1: float, c2: float) -> float:
    return a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)


class _Node:
    """The full model at one linearisation node, as native floats: Mx^-1 (m, 3x3), G = Mx^-1 J1^T
    (g, 3x4), J1 (j, 4x3), C Xd (h) and the unit null vector n of J1^T (sign: n[0] >= 0), all
    row-major. The inverse (cofactors) and the null vector (generalised cross product) as in
    core.smallmath's inv3 and null_jt, on scalars; ZeroDivisionError where they are singular."""

    def __init__(self, M: list[list[float]], J: list[list[float]], h: list[float]) -> None:
        a, b, c = M[0][0], M[0][1], M[0][2]
        d, e, f = M[1][0], M[1][1], M[1][2]
        g, hh, k = M[2][0], M[2][1], M[2][2]
        c00 = e * k - f * hh
        c01 = f * g - d * k
        c02 = d * hh - e * g
        det = a * c00 + b * c01 + c * c02
        if not (det != 0.0 and det - det == 0.0):
            raise ZeroDivisionError("singular 3x3 matrix")
        inv = 1.0 / det
        self.m0, self.m1, self.m2 = c00 * inv, (c * hh - b * k) * inv, (b * f - c * e) * inv
        self.m3, self.m4, self.m5 = c01 * inv, (a * k - c * g) * inv, (c * d - a * f) * inv
        self.m6, self.m7, self.m8 = c02 * inv, (b * g - a * hh) * inv, (a * e - b * d) * inv
        r0, r1, r2, r3 = J[0], J[1], J[2], J[3]
        self.j0, self.j1, self.j2 = r0[0], r0[1], r0[2]
        self.j3, self.j4, self.j5 = r1[0], r1[1], r1[2]
        self.j6, self.j7, self.j8 = r2[0], r2[1], r2[2]
        self.j9, self.j10, self.j11 = r3[0], r3[1], r3[2]
        self.h0, self.h1, self.h2 = h[0], h[1], h[2]
        self.g: list[float] = [
            self.m0 * self.j0 + self.m1 * self.j1 + self.m2 * self.j2,
            self.m0 * self.j3 + self.m1 * self.j4 + self.m2 * self.j5,
            self.m0 * self.j6 + self.m1 * self.j7 + self.m2 * self.j8,
            self.m0 * self.j9 + self.m1 * self.j10 + self.m2 * self.j11,
            self.m3 * self.j0 + self.m4 * self.j1 + self.m5 * self.j2,
            self.m3 * self.j3 + self.m4 * self.j4 + self.m5 * self.j5,
            self.m3 * self.j6 + self.m4 * self.j7 + self.m5 * self.j8,
            self.m3 * self.j9 + self.m4 * self.j10 + self.m5 * self.j11,
            self.m6 * self.j0 + self.m7 * self.j1 + self.m8 * self.j2,
            self.m6 * self.j3 + self.m7 * self.j4 + self.m8 * self.j5,
            self.m6 * self.j6 + self.m7 * self.j7 + self.m8 * self.j8,
            self.m6 * self.j9 + self.m7 * self.j10 + self.m8 * self.j11]
        n0 = _det3(self.j3, self.j4, self.j5, self.j6, self.j7, self.j8, self.j9, self.j10, self.j11)
        n1 = -_det3(self.j0, self.j1, self.j2, self.j6, self.j7, self.j8, self.j9, self.j10, self.j11)
        n2 = _det3(self.j0, self.j1, self.j2, self.j3, self.j4, self.j5, self.j9, self.j10, self.j11)
        n3 = -_det3(self.j0, self.j1, self.j2, self.j3, self.j4, self.j5, self.j6, self.j7, self.j8)
        norm = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
        if norm == 0.0:
            raise ZeroDivisionError("J1 has rank < 3: no unique null direction")
        s = 1.0 / norm if n0 >= 0.0 else -1.0 / norm
        self.n: list[float] = [n0 * s, n1 * s, n2 * s, n3 * s]

    def row(self) -> list[float]:
        """[Mx^-1 (9), G (12), J1 (12), C Xd (3), n (4)]."""
        return ([self.m0, self.m1, self.m2, self.m3, self.m4, self.m5, self.m6, self.m7, self.m8]
                + self.g + [self.j0, self.j1, self.j2, self.j3, self.j4, self.j5, self.j6, self.j7,
                            self.j8, self.j9, self.j10, self.j11, self.h0, self.h1, self.h2] + self.n)


class PredictiveController:
    """Predictive torque control of the 4-RRR; see the module docstring.

    Config keys (table `[controller.predictive]`, all optional): horizon (samples, 25),
    blocks (block lengths summing to horizon - 1), position_weight [x, y, psi] (1/m, 1/rad),
    velocity_weight [x, y, psi], torque_change_weight (1/(N m), one or four), preload_weight,
    torque_weight, linearisation_nodes (>= 2), velocity_lag (periods), friction (bool),
    torque_limit (N m, at most the drive's), max_iterations.
    """

    name = "predictive"

    def __init__(self, params: RobotParams, dynamics: Dynamics | None, kinematics: Kinematics | None,
                 Ts: float, config: Mapping[str, Any] | None = None, source: str = "controller.toml") -> None:
        if not (isinstance(Ts, (int, float)) and math.isfinite(Ts) and Ts > 0.0):
            raise ValueError(f"Ts: expected a positive sample time in s, got {Ts!r}")
        self.params = params
        self.kin = kinematics if kinematics is not None else Kinematics(params)
        self.dyn = dynamics if dynamics is not None else Dynamics(params, self.kin)
        self.Ts = float(Ts)
        t = Table(dict(config or {}), CONFIG_KEY, source)
        N = t.integer("horizon", 25, min=3, max=200)
        n_int = N - 1
        blocks_raw = t.raw("blocks", None)
        if blocks_raw is None:
            blocks = default_blocks(n_int)
        else:
            if (not isinstance(blocks_raw, list) or not blocks_raw
                    or any(isinstance(b, bool) or not isinstance(b, int) or b < 1 for b in blocks_raw)):
                raise t.error("blocks", f"expected a list of positive integers, got {blocks_raw!r}")
            if sum(blocks_raw) != n_int:
                raise t.error("blocks", f"block lengths must sum to horizon - 1 = {n_int}, "
                                        f"got {sum(blocks_raw)}")
            blocks = [int(b) for b in blocks_raw]
        self.horizon = N
        self.blocks = blocks
        self.position_weight = t.vector("position_weight", 3, [1.0e4, 1.0e4, 1.0e3], nonnegative=True)
        self.velocity_weight = t.vector("velocity_weight", 3, [10.0, 10.0, 0.3], nonnegative=True)
        self.torque_change_weight = t.vector("torque_change_weight", 4, 10.0, broadcast=True, positive=True)
        self.preload_weight = t.number("preload_weight", 10.0, nonnegative=True)
        self.torque_weight = t.number("torque_weight", 0.0, nonnegative=True)
        n_nodes = t.integer("linearisation_nodes", 2, min=2, max=N)
        self.velocity_lag = t.number("velocity_lag", 0.5, min=0.0, max=2.0)
        self.friction = t.boolean("friction", True)
        drive_limit = params.drive.torque_limit
        self.torque_limit = t.number("torque_limit", drive_limit, positive=True)
        if self.torque_limit > drive_limit:
            raise t.error("torque_limit", f"{self.torque_limit} exceeds the drive limit {drive_limit} N m")
        self.max_iterations = t.integer("max_iterations", 20, min=1, max=1000)
        unknown = t.unknown_keys()
        if unknown:
            raise ConfigError(unknown[0], "unknown key (allowed: horizon, blocks, position_weight, "
                              "velocity_weight, torque_change_weight, preload_weight, torque_weight, "
                              "linearisation_nodes, velocity_lag, friction, torque_limit, max_iterations)",
                              source)
        self._precompute(n_nodes)
        self.reset()

    # -- constant parts of the problem -------------------------------------------------------
    def _precompute(self, n_nodes: int) -> None:
        N = self.horizon
        nb = len(self.blocks)
        self.nu = 4 * nb
        # linearisation nodes (reference samples) and linear interpolation weights (N, nodes)
        nodes = sorted({round(i * (N - 1) / (n_nodes - 1)) for i in range(n_nodes)})
        self.nodes = nodes
        W = np.zeros((N, len(nodes)))
        for j in range(N):
            for a in range(len(nodes) - 1):
                lo, hi = nodes[a], nodes[a + 1]
                if lo <= j <= hi:
                    f = (j - lo) / (hi - lo)
                    W[j, a] = 1.0 - f
                    W[j, a + 1] = f
                    break
        self._interp = W
        # the same interpolation as (segment, fraction) per sample, for the scalar loops
        self._seg: list[int] = []
        self._frac: list[float] = []
        for j in range(N):
            for a in range(len(nodes) - 1):
                lo, hi = nodes[a], nodes[a + 1]
                if lo <= j <= hi:
                    self._seg.append(a)
                    self._frac.append((j - lo) / (hi - lo))
                    break
        # which block each decision interval belongs to (intervals 0..N-2 after the known one)
        nI = N - 1
        block_of = np.repeat(np.arange(nb), self.blocks)
        self._block_len = np.array(self.blocks, dtype=float)
        # torque-change term: D U - d0 with d0 = [tau_prev, 0, ...]
        D = np.eye(self.nu)
        for b in range(1, nb):
            D[4 * b:4 * b + 4, 4 * (b - 1):4 * b] = -np.eye(4)
        r = np.tile(np.array(self.torque_change_weight) ** 2, nb)
        self._r_du0 = np.array(self.torque_change_weight) ** 2
        self._H_fixed = D.T @ (r[:, None] * D) + self.torque_weight * np.kron(np.diag(self._block_len),
                                                                               np.eye(4))
        self._qp = np.array(self.position_weight) ** 2
        self._qv = np.array(self.velocity_weight) ** 2
        # errors at samples j = 1..N-1 from the accelerations a_i of intervals i = 0..N-2:
        # e_v(j) = e_v(0) + Ts sum_{i<j} a_i,  e_p(j) = e_p(0) + j Ts e_v(0) + Ts^2 sum_{i<j} (j-i-1/2) a_i
        jj = np.arange(1, nI + 1)[:, None]
        ii = np.arange(nI)[None, :]
        L1 = self.Ts * (ii < jj).astype(float)
        L2 = self.Ts * self.Ts * np.where(ii < jj, jj - ii - 0.5, 0.0)
        jTs = self.Ts * np.arange(1, nI + 1, dtype=float)
        Bsel = np.zeros((nI, nb))
        Bsel[np.arange(nI), block_of] = 1.0
        Lam1 = L1 @ Bsel                      # (nI, nb): response of e_v(j) to block b's acceleration
        Lam2 = L2 @ Bsel
        self._L1, self._L2, self._jTs = L1, L2, jTs
        self._A1 = Lam1.T @ Lam1              # Kronecker factors of the tracking Hessian
        self._A2 = Lam2.T @ Lam2
        self._Lam1, self._Lam2 = Lam1, Lam2
        self._wl = self.preload_weight * self._block_len
        self._lo = -self.torque_limit
        self._hi = self.torque_limit
        # plain-float copies for the scalar loops
        # where each block's intervals start (and, last, where the horizon ends)
        self._block_start: list[int] = [sum(self.blocks[:b]) for b in range(nb + 1)]
        self._A1_l: list[float] = self._A1.reshape(-1).tolist()
        self._A2_l: list[float] = self._A2.reshape(-1).tolist()
        # the torque-change and torque terms: every 4x4 block of H_fixed is diagonal
        hf = self._H_fixed.reshape(nb, 4, nb, 4).transpose(0, 2, 1, 3)
        assert np.array_equal(hf, hf * np.eye(4)), "H_fixed blocks are diagonal by construction"
        self._hf_l: list[float] = np.diagonal(hf, axis1=2, axis2=3).reshape(-1).tolist()
        # scratch for the Hessian blocks (lower ones) and the three 4x4 matrices of a cycle: every
        # entry is written before it is read in each cycle, nothing carries over
        self._hblocks: list[Block4] = [Block4() for _ in range(nb * nb)]
        self._Mp, self._Mv, self._Mn = Block4(), Block4(), Block4()
        self._vblocks: list[Vec4] = [Vec4() for _ in range(nb)]
        self._rhs: list[Vec4] = [Vec4() for _ in range(nb)]
        self._qp_l: list[float] = self._qp.tolist()
        self._qv_l: list[float] = self._qv.tolist()
        self._wl_l: list[float] = self._wl.tolist()
        self._r_du0_l: list[float] = self._r_du0.tolist()

    def reset(self, X: Sequence[float] | None = None, Xd: Sequence[float] | None = None,
              tau_prev: Sequence[float] | None = None) -> None:
        """Clear the read-outs. The controller keeps no state between cycles, so (X, Xd, tau_prev)
        are accepted for the interface and only validated."""
        if X is not None:
            _vec(X, 3, "X")
        if Xd is not None:
            _vec(Xd, 3, "Xd")
        if tau_prev is not None:
            _vec(tau_prev, 4, "tau_prev")
        self._wrench: list[float] = [0.0, 0.0, 0.0]
        self.preload = 0.0
        self.saturated = False
        self.iterations = 0
        self.converged = True
        self._U: list[float] = [0.0] * (4 * len(self.blocks))
        self._last: tuple[list[float], list[float], list[float], list[float], list[float]] | None = None

    @property
    def predicted_error(self) -> np.ndarray:
        """(N, 6) predicted [X - X_ref, Xd - Xd_ref] at t_{k+1} .. t_{k+N} for the last plan."""
        N = self.horizon
        pe = np.zeros((N, 6))
        if self._last is None:
            return pe
        Ul, Gl, epl, evl, wl = self._last
        nb = len(self.blocks)
        U = np.array(Ul).reshape(nb, 4)
        G = np.array(Gl).reshape(3, 4)
        ep, ev = np.array(epl), np.array(evl)
        w = np.array(wl).reshape(N, 3)
        wi = 0.5 * (w[:-1] + w[1:])
        Ub = U @ G.T                                                 # block accelerations (nb, 3)
        pe[0, 0:3] = ep
        pe[0, 3:6] = ev
        pe[1:, 0:3] = ep + self._jTs[:, None] * ev + self._Lam2 @ Ub - self._L2 @ wi
        pe[1:, 3:6] = ev + self._Lam1 @ Ub - self._L1 @ wi
        return pe

    # -- the model along the reference -------------------------------------------------------
    def _nodes(self, RX: list[float], RV: list[float]) -> list[_Node]:
        """The full model at the linearisation nodes."""
        dyn = self.dyn
        out: list[_Node] = []
        for j in self.nodes:
            k = 3 * j
            try:
                tm = dyn.evaluate(RX[k], RX[k + 1], RX[k + 2], RV[k], RV[k + 1], RV[k + 2], need_q=False)
                node = _Node(tm.M, tm.J1, tm.h)
            except Unreachable as exc:
                raise PredictiveError(f"reference sample {j} ({RX[k]:.5f}, {RX[k + 1]:.5f}, {RX[k + 2]:.5f}) "
                                      f"is out of reach: {exc}") from None
            except ZeroDivisionError:
                raise PredictiveError(f"reference sample {j} is at a singularity") from None
            out.append(node)
        return out

    def _reference_model(self, RX: Any, RV: Any) -> np.ndarray:
        """The node rows [Mx^-1 (9), G (12), J1 (12), C Xd (3), n (4)] interpolated to every
        sample (N, 40) (for inspection and tests)."""
        N = self.horizon
        rows = [nd.row() for nd in self._nodes(_ref(RX, N, "ref_X"), _ref(RV, N, "ref_Xd"))]
        out = []
        for j in range(self.horizon):
            r0 = rows[self._seg[j]]
            r1 = rows[self._seg[j] + 1]
            c1 = self._frac[j]
            c0 = 1.0 - c1
            out.append([c0 * r0[k] + c1 * r1[k] for k in range(40)])
        return np.array(out)

    def _drift(self, nodes: list[_Node], RV: list[float], RA: list[float]) -> list[float]:
        """Drift plus reference acceleration w (3 per sample, flat (3 N)) along the horizon: the
        node models interpolated linearly, friction (tanh) at every sample's reference joint speed."""
        N = self.horizon
        seg = self._seg
        frac = self._frac
        fric = self.friction
        bv = self.dyn.b_v
        tc = self.dyn.tau_c
        inv_vs = 1.0 / self.dyn.v_s
        w = [0.0] * (3 * N)
        for j in range(N):
            A = nodes[seg[j]]
            B = nodes[seg[j] + 1]
            c1 = frac[j]
            c0 = 1.0 - c1
            F0 = c0 * A.h0 + c1 * B.h0
            F1 = c0 * A.h1 + c1 * B.h1
            F2 = c0 * A.h2 + c1 * B.h2
            j3 = 3 * j
            if fric:
                vx = RV[j3]
                vy = RV[j3 + 1]
                vp = RV[j3 + 2]
                # the four drives' rows of J1 (unrolled: native attributes, no list traffic)
                ja, jb, jc = c0 * A.j0 + c1 * B.j0, c0 * A.j1 + c1 * B.j1, c0 * A.j2 + c1 * B.j2
                qd = ja * vx + jb * vy + jc * vp
                tf = bv * qd + tc * _tanh(qd * inv_vs)
                F0 += ja * tf
                F1 += jb * tf
                F2 += jc * tf
                ja, jb, jc = c0 * A.j3 + c1 * B.j3, c0 * A.j4 + c1 * B.j4, c0 * A.j5 + c1 * B.j5
                qd = ja * vx + jb * vy + jc * vp
                tf = bv * qd + tc * _tanh(qd * inv_vs)
                F0 += ja * tf
                F1 += jb * tf
                F2 += jc * tf
                ja, jb, jc = c0 * A.j6 + c1 * B.j6, c0 * A.j7 + c1 * B.j7, c0 * A.j8 + c1 * B.j8
                qd = ja * vx + jb * vy + jc * vp
                tf = bv * qd + tc * _tanh(qd * inv_vs)
                F0 += ja * tf
                F1 += jb * tf
                F2 += jc * tf
                ja, jb, jc = c0 * A.j9 + c1 * B.j9, c0 * A.j10 + c1 * B.j10, c0 * A.j11 + c1 * B.j11
                qd = ja * vx + jb * vy + jc * vp
                tf = bv * qd + tc * _tanh(qd * inv_vs)
                F0 += ja * tf
                F1 += jb * tf
                F2 += jc * tf
            w[j3] = ((c0 * A.m0 + c1 * B.m0) * F0 + (c0 * A.m1 + c1 * B.m1) * F1
                     + (c0 * A.m2 + c1 * B.m2) * F2 + RA[j3])
            w[j3 + 1] = ((c0 * A.m3 + c1 * B.m3) * F0 + (c0 * A.m4 + c1 * B.m4) * F1
                         + (c0 * A.m5 + c1 * B.m5) * F2 + RA[j3 + 1])
            w[j3 + 2] = ((c0 * A.m6 + c1 * B.m6) * F0 + (c0 * A.m7 + c1 * B.m7) * F1
                         + (c0 * A.m8 + c1 * B.m8) * F2 + RA[j3 + 2])
        return w

    def _gradient_sweeps(self, ep: list[float], ev: list[float], w: list[float]) -> list[float]:
        """y (3 per block, flat) = [Lam2^T Qp c_p + Lam1^T Qv c_v] for the free response c (no
        decision torques, the drift w per interval by the trapezoid). Per axis two sweeps, no
        (blocks x N) matrix product and no stored trajectory: forward to the free response at the
        last sample; backward from there, undoing one interval at a time, with the adjoint sums
        lambda_i = sum_{j>i} Ts^2 (j-i-1/2) Qp c_p(j) + Ts Qv c_v(j), summed per block."""
        Ts = self.Ts
        h2 = 0.5 * Ts * Ts
        Ts2 = Ts * Ts
        nI = self.horizon - 1
        starts = self._block_start
        nb = len(self.blocks)
        qp = self._qp_l
        qv = self._qv_l
        y = [0.0] * (3 * nb)
        for r in range(3):
            p = ep[r]
            v = ev[r]
            wp = w[r]
            for i in range(nI):
                wn = w[3 * i + 3 + r]
                a = -0.5 * (wp + wn)
                p = p + Ts * v + h2 * a
                v = v + Ts * a
                wp = wn
            sa = 0.0
            sb = 0.0
            sc = 0.0
            qpr = qp[r]
            qvr = qv[r]
            wn = w[3 * nI + r]
            for b in range(nb - 1, -1, -1):
                acc = 0.0
                for i in range(starts[b + 1] - 1, starts[b] - 1, -1):
                    sa += qpr * p                       # (p, v): the free response at sample i + 1
                    sb += sa
                    sc += qvr * v
                    acc += Ts2 * (sb - 0.5 * sa) + Ts * sc
                    wp = w[3 * i + r]
                    a = -0.5 * (wp + wn)
                    v = v - Ts * a
                    p = p - Ts * v - h2 * a
                    wn = wp
                y[3 * b + r] = acc
        return y

    # -- one cycle -----------------------------------------------------------------------------
    def update(self, X_est: Sequence[float], Xd_est: Sequence[float], tau_prev: Sequence[float],
               ref_X: Any, ref_Xd: Any, ref_Xdd: Any, preload_target: float = 0.0) -> np.ndarray:
        """Joint torques (4,) for the next SYNC; see the module docstring for the timing."""
        return np.array(self._solve(X_est, Xd_est, tau_prev, ref_X, ref_Xd, ref_Xdd, preload_target))

    @property
    def wrench(self) -> np.ndarray:
        """J1^T tau (3,) at sample 0 for the last torques."""
        return np.array(self._wrench)

    @property
    def plan(self) -> np.ndarray:
        """(blocks, 4) planned torques of the last cycle (row 0 is the torque returned)."""
        return np.array(self._U).reshape(len(self.blocks), 4)

    def _solve(self, X_est: Sequence[float], Xd_est: Sequence[float], tau_prev: Sequence[float],
               ref_X: Any, ref_Xd: Any, ref_Xdd: Any, preload_target: float) -> list[float]:
        """`update` in plain floats (the tick's path: no numpy on the way in or out)."""
        N = self.horizon
        Ts = self.Ts
        x0 = _vec(X_est, 3, "X_est")
        v0 = _vec(Xd_est, 3, "Xd_est")
        u_prev = _vec(tau_prev, 4, "tau_prev")
        RX = _ref(ref_X, N, "ref_X")
        RV = _ref(ref_Xd, N, "ref_Xd")
        RA = _ref(ref_Xdd, N, "ref_Xdd")
        lam = float(preload_target)
        if not lam - lam == 0.0:                                        # NaN or inf
            raise PredictiveError(f"preload_target: expected a finite number, got {preload_target!r}")

        nodes = self._nodes(RX, RV)
        w = self._drift(nodes, RV, RA)
        # the first decision interval: mean of samples 0 and 1 (sample 0 is node 0 itself)
        A0 = nodes[0]
        B1 = nodes[self._seg[1] + 1]
        c1 = self._frac[1]
        c0 = 1.0 - c1
        ga, gb = A0.g, B1.g
        G = [0.5 * (ga[k] + (c0 * ga[k] + c1 * gb[k])) for k in range(12)]
        na, nb1 = A0.n, B1.n
        n = [0.5 * (na[k] + (c0 * na[k] + c1 * nb1[k])) for k in range(4)]
        s = 1.0 / math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2] + n[3] * n[3])
        n = [n[0] * s, n[1] * s, n[2] * s, n[3] * s]

        # error at t_k against the reference extrapolated back one period, then the first period
        # with the torque already sent -> error at sample 0 (t_{k+1})
        h2 = 0.5 * Ts * Ts
        lag = self.velocity_lag * Ts
        ep, ev = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        for i in range(3):
            rx, rv, ra = RX[i], RV[i], RA[i]
            e_x = x0[i] - (rx - rv * Ts + h2 * ra)
            if i == 2:
                e_x = _wrap(e_x)
            e_v = v0[i] + lag * ra - (rv - ra * Ts)
            k = 4 * i                                                   # G at t_{k+1}: node 0
            a = (ga[k] * u_prev[0] + ga[k + 1] * u_prev[1] + ga[k + 2] * u_prev[2]
                 + ga[k + 3] * u_prev[3] - w[i])
            ep[i] = e_x + Ts * e_v + h2 * a
            ev[i] = e_v + Ts * a

        # gradient: G^T [Lam2^T Qp c_p + Lam1^T Qv c_v] per block, the preload and torque-change
        # parts; its negative goes into the blocks of v (solved in place)
        nb = len(self.blocks)
        y = self._gradient_sweeps(ep, ev, w)
        wl = self._wl_l
        rdu = self._r_du0_l
        g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11 = (G[0], G[1], G[2], G[3], G[4], G[5], G[6],
                                                            G[7], G[8], G[9], G[10], G[11])
        n0, n1, n2, n3 = n[0], n[1], n[2], n[3]
        v = self._vblocks
        for b in range(nb):
            y0 = y[3 * b]
            y1 = y[3 * b + 1]
            y2 = y[3 * b + 2]
            wlam = wl[b] * lam
            vb = v[b]
            vb.x0 = wlam * n0 - (y0 * g0 + y1 * g4 + y2 * g8)
            vb.x1 = wlam * n1 - (y0 * g1 + y1 * g5 + y2 * g9)
            vb.x2 = wlam * n2 - (y0 * g2 + y1 * g6 + y2 * g10)
            vb.x3 = wlam * n3 - (y0 * g3 + y1 * g7 + y2 * g11)
        v0b = v[0]
        v0b.x0 += rdu[0] * u_prev[0]
        v0b.x1 += rdu[1] * u_prev[1]
        v0b.x2 += rdu[2] * u_prev[2]
        v0b.x3 += rdu[3] * u_prev[3]
        rhs = self._rhs                                                 # -g kept for the rare paths
        for b in range(nb):
            vb = v[b]
            rb = rhs[b]
            rb.x0, rb.x1, rb.x2, rb.x3 = vb.x0, vb.x1, vb.x2, vb.x3
        # Hessian blocks H_ab = A2_ab G^T Qp G + A1_ab G^T Qv G + [a = b] w_l,a n n^T + H_fixed,ab
        qp = self._qp_l
        qv = self._qv_l
        Mp, Mv, Mn = self._Mp, self._Mv, self._Mn
        Mp.set_gram(G, qp[0], qp[1], qp[2])
        Mv.set_gram(G, qv[0], qv[1], qv[2])
        Mn.set_outer(n0, n1, n2, n3)
        A1 = self._A1_l
        A2 = self._A2_l
        hf = self._hf_l
        blocks = self._hblocks
        for ia in range(nb):
            for ib in range(ia + 1):
                ab = ia * nb + ib
                f = 4 * ab
                blocks[ab].set_sum(A2[ab], Mp, A1[ab], Mv, wl[ia] if ia == ib else 0.0, Mn,
                                   hf[f], hf[f + 1], hf[f + 2], hf[f + 3])
        lo = self._lo
        hi = self._hi
        Ul: list[float] = []
        inside = True
        if block_cholesky_solve(blocks, nb, v):
            for vb in v:
                Ul.append(vb.x0)
                Ul.append(vb.x1)
                Ul.append(vb.x2)
                Ul.append(vb.x3)
                if min(vb.x0, vb.x1, vb.x2, vb.x3) < lo or max(vb.x0, vb.x1, vb.x2, vb.x3) > hi:
                    inside = False
        else:   # not numerically positive definite: the general solver on the dense matrix
            Ul = np.linalg.solve(self._dense_hessian(G, n), _flat(rhs)).tolist()
            inside = min(Ul) >= lo and max(Ul) <= hi
        iters = 0
        converged = True
        if not inside:
            U, iters, converged = _active_set(self._dense_hessian(G, n), -_flat(rhs), np.array(Ul),
                                              lo, hi, self.max_iterations)
            Ul = U.tolist()
        t0, t1, t2, t3 = Ul[0], Ul[1], Ul[2], Ul[3]
        # read-outs for the log: wrench and preload at the pose where tau acts (sample 0 = t_{k+1})
        self._wrench = [t0 * A0.j0 + t1 * A0.j3 + t2 * A0.j6 + t3 * A0.j9,
                        t0 * A0.j1 + t1 * A0.j4 + t2 * A0.j7 + t3 * A0.j10,
                        t0 * A0.j2 + t1 * A0.j5 + t2 * A0.j8 + t3 * A0.j11]
        n00, n01, n02, n03 = na[0], na[1], na[2], na[3]
        self.preload = ((n00 * t0 + n01 * t1 + n02 * t2 + n03 * t3)
                        / math.sqrt(n00 * n00 + n01 * n01 + n02 * n02 + n03 * n03))
        self.saturated = max(abs(t0), abs(t1), abs(t2), abs(t3)) >= self.torque_limit * (1.0 - 1e-9)
        self.iterations = iters
        self.converged = converged
        self._U = Ul
        self._last = (Ul, G, ep, ev, w)
        return [t0, t1, t2, t3]

    def _dense_hessian(self, G: list[float], n: list[float]) -> np.ndarray:
        """The Hessian as one (4 blocks)^2 matrix (the active set works on it; rare)."""
        Gm = np.array(G).reshape(3, 4)
        nv = np.array(n)
        return (np.kron(self._A2, Gm.T @ (self._qp[:, None] * Gm))
                + np.kron(self._A1, Gm.T @ (self._qv[:, None] * Gm))
                + np.kron(np.diag(self._wl), np.outer(nv, nv)) + self._H_fixed)

    def torques(self, x: Sequence[float], xd: Sequence[float], J1: list[list[float]],
                n_null: list[float] | None, tau_prev: Sequence[float], ref: Reference, preload: float,
                limit: float) -> ControlOutput:
        """The core.control.Controller protocol: `update` over the reference window ahead (the
        distribution is part of the problem; its own torque limit is at most `limit`)."""
        RX, RXd, RXdd = ref.window(self.horizon)
        tau = self._solve(x, xd, tau_prev, RX, RXd, RXdd, preload)
        return ControlOutput(tau, list(self._wrench), self.preload, 1.0, self.saturated)


def _box_qp(H: np.ndarray, g: np.ndarray, lo: float, hi: float,
            max_iter: int) -> tuple[np.ndarray, int, bool]:
    """min 1/2 U^T H U + g^T U subject to lo <= U <= hi (H symmetric positive definite).

    Primal active-set method for simple bounds: start from the unconstrained minimiser clipped
    to the box, then per iteration solve the equality-constrained problem on the free variables,
    step towards it until a bound blocks (that bound joins the working set) or, at its minimiser,
    release the bound whose multiplier has the wrong sign. Every iterate is feasible and the cost
    never increases, so stopping at the cap still gives torques inside the limits. Returns
    (U, iterations, converged); iterations = 0 when the unconstrained minimiser is feasible.
    """
    U = _spd_solve(H, -g)
    if float(U.min()) >= lo and float(U.max()) <= hi:
        return U, 0, True
    return _active_set(H, g, U, lo, hi, max_iter)


def _active_set(H: np.ndarray, g: np.ndarray, U: np.ndarray, lo: float, hi: float,
                max_iter: int) -> tuple[np.ndarray, int, bool]:
    """The iterations of `_box_qp` from its unconstrained minimiser U (outside the box)."""
    n = len(g)
    at_hi = U >= hi
    at_lo = U <= lo
    x = np.clip(U, lo, hi)
    tol = 1e-12 * max(1.0, float(np.abs(g).max()))
    for it in range(1, max_iter + 1):
        work = at_hi | at_lo
        free = ~work
        if np.any(free):
            xf = _spd_solve(H[np.ix_(free, free)], -(g[free] + H[np.ix_(free, work)] @ x[work]))
            p = np.zeros(n)
            p[free] = xf - x[free]
        else:
            p = np.zeros(n)
        if float(np.abs(p).max()) <= 1e-15 * max(1.0, float(np.abs(x).max())):
            grad = H @ x + g
            # optimal at an upper bound needs grad <= 0, at a lower bound grad >= 0
            viol = np.where(at_hi, grad, 0.0) - np.where(at_lo, grad, 0.0)
            k = int(np.argmax(viol))
            if viol[k] <= tol:
                return x, it, True
            at_hi[k] = False
            at_lo[k] = False
            continue
        # longest feasible step along p (at most 1)
        alpha = 1.0
        block = -1
        for i in np.flatnonzero(free & (p != 0.0)):
            bound = hi if p[i] > 0.0 else lo
            a_i = (bound - x[i]) / p[i]
            if a_i < alpha:
                alpha, block = a_i, int(i)
        x = x + alpha * p
        if block >= 0:
            if p[block] > 0.0:
                at_hi[block] = True
                x[block] = hi
            else:
                at_lo[block] = True
                x[block] = lo
    return np.clip(x, lo, hi), max_iter, False


def _spd_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A x = b for symmetric positive definite A: LAPACK dposv (Cholesky), several times cheaper
    than numpy's general solver at this size; the general solver if A is not numerically SPD."""
    _, x, info = _dposv(A, b)
    if info != 0:
        return np.asarray(np.linalg.solve(A, b))
    return np.asarray(x)


def _flat(v: list[Vec4]) -> np.ndarray:
    return np.array([e for b in v for e in (b.x0, b.x1, b.x2, b.x3)])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _vec(v: Any, n: int, name: str) -> list[float]:
    try:
        out = [float(e) for e in v]
    except (TypeError, ValueError):
        raise PredictiveError(f"{name}: expected {n} numbers, got {v!r}") from None
    if len(out) != n:
        raise PredictiveError(f"{name}: expected {n} finite numbers, got {v!r}")
    for e in out:
        if not e - e == 0.0:                 # NaN or inf (math.isfinite is a Python call when compiled)
            raise PredictiveError(f"{name}: expected {n} finite numbers, got {v!r}")
    return out


def _ref(a: Any, N: int, name: str) -> list[float]:
    """An (N, 3) reference window (an array, or flat: sample j at 3j..3j+2) as 3 N finite floats,
    flat. A flat list of floats (the tick's window) is used as it is."""
    if isinstance(a, list) and len(a) == 3 * N and _finite_floats(a):
        return a
    arr = np.asarray(a, dtype=float)
    if arr.shape != (N, 3) and arr.shape != (3 * N,):
        raise PredictiveError(f"{name}: expected shape ({N}, 3) (the horizon), got {arr.shape}")
    flat: list[float] = arr.reshape(-1).tolist()
    if not _finite_floats(flat):
        raise PredictiveError(f"{name}: non-finite reference values")
    return flat


def _finite_floats(a: list[Any]) -> bool:
    for e in a:
        if not isinstance(e, float):
            return False
        f: float = e
        if not f - f == 0.0:                 # NaN or inf
            return False
    return True


def _tanh(x: float) -> float:
    """tanh from exp (a native operation when compiled; math.tanh is a Python call there), within
    4e-16 of math.tanh in absolute terms: exp is within an ulp, 1 - t is exact for t in [1/2, 1]
    (Sterbenz), the division rounds once."""
    t = math.exp(-2.0 * abs(x))
    r = (1.0 - t) / (1.0 + t)
    return r if x >= 0.0 else -r
