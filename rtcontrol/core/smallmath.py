"""Fixed-size linear algebra for 4x3 Jacobians in scalar Python.

At these sizes plain floats beat numpy several times over (call overhead dominates), and the
real-time tick calls these every 2 ms. Matrices are row lists: J[i][j], i = drive, j = (x, y, psi).

The public functions take any sequences; the `*_rows` variants take `Rows` (a list of row lists,
what the kinematics returns) and are what the per-cycle code calls: compiled, their element reads
are plain list reads (a `Sequence` parameter is read through the generic item protocol), and the
6-float `jtj6` comes back as an unboxed tuple. Both run the same operations in the same order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Mat43 = Sequence[Sequence[float]]
Mat33 = list[list[float]]
Rows = list[list[float]]
Sym6 = tuple[float, float, float, float, float, float]   # a00, a01, a02, a11, a12, a22
Vec3t = tuple[float, float, float]
Vec4t = tuple[float, float, float, float]
# a 4x3 matrix as its 12 entries row by row (J[3 i + j]): compiled, an unboxed C struct
J12 = tuple[float, float, float, float, float, float, float, float, float, float, float, float]


def rows12(J: J12) -> Rows:
    """The 12-tuple as row lists."""
    a0, a1, a2, b0, b1, b2, c0, c1, c2, d0, d1, d2 = J
    return [[a0, a1, a2], [b0, b1, b2], [c0, c1, c2], [d0, d1, d2]]


def jtj6_12(J: J12) -> Sym6:
    """`jtj6` of the 12-tuple: the same sums, row by row from 0.0."""
    a0, a1, a2, b0, b1, b2, c0, c1, c2, d0, d1, d2 = J
    return (0.0 + a0 * a0 + b0 * b0 + c0 * c0 + d0 * d0,
            0.0 + a0 * a1 + b0 * b1 + c0 * c1 + d0 * d1,
            0.0 + a0 * a2 + b0 * b2 + c0 * c2 + d0 * d2,
            0.0 + a1 * a1 + b1 * b1 + c1 * c1 + d1 * d1,
            0.0 + a1 * a2 + b1 * b2 + c1 * c2 + d1 * d2,
            0.0 + a2 * a2 + b2 * b2 + c2 * c2 + d2 * d2)


def as_rows(J: Mat43) -> Rows:
    """J as a list of row lists (J itself when it is one already, else a copy in floats)."""
    if isinstance(J, list):
        for r in J:
            if not isinstance(r, list):
                break
        else:
            return J
    return [[float(v) for v in r] for r in J]


def jtj6(J: Rows) -> Sym6:
    """The six distinct entries of J^T J, (a00, a01, a02, a11, a12, a22)."""
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for i in range(len(J)):   # indexed, not iterated: a native loop when compiled
        r = J[i]
        r0, r1, r2 = r[0], r[1], r[2]
        a00 += r0 * r0
        a01 += r0 * r1
        a02 += r0 * r2
        a11 += r1 * r1
        a12 += r1 * r2
        a22 += r2 * r2
    return a00, a01, a02, a11, a12, a22


def jtj(J: Mat43) -> Mat33:
    """J^T J (3x3, symmetric)."""
    a00, a01, a02, a11, a12, a22 = jtj6(as_rows(J))
    return [[a00, a01, a02], [a01, a11, a12], [a02, a12, a22]]


def jt_v(J: Mat43, v: Sequence[float]) -> list[float]:
    """J^T v (3,)."""
    s0 = s1 = s2 = 0.0
    for r, vi in zip(J, v, strict=True):
        s0 += r[0] * vi
        s1 += r[1] * vi
        s2 += r[2] * vi
    return [s0, s1, s2]


def j_v(J: Mat43, x: Sequence[float]) -> list[float]:
    """J x (4,)."""
    x0, x1, x2 = x[0], x[1], x[2]
    return [r[0] * x0 + r[1] * x1 + r[2] * x2 for r in J]


def inv3(A: Mat33) -> Mat33:
    """Inverse of a 3x3 matrix by cofactors; raises ZeroDivisionError when singular."""
    A0, A1, A2 = A[0], A[1], A[2]
    a, b, c = A0[0], A0[1], A0[2]
    d, e, f = A1[0], A1[1], A1[2]
    g, h, k = A2[0], A2[1], A2[2]
    c00 = e * k - f * h
    c01 = f * g - d * k
    c02 = d * h - e * g
    det = a * c00 + b * c01 + c * c02
    if det == 0.0 or not math.isfinite(det):
        raise ZeroDivisionError("singular 3x3 matrix")
    inv = 1.0 / det
    return [
        [c00 * inv, (c * h - b * k) * inv, (b * f - c * e) * inv],
        [c01 * inv, (a * k - c * g) * inv, (c * d - a * f) * inv],
        [c02 * inv, (b * g - a * h) * inv, (a * e - b * d) * inv],
    ]


def mat3_v(A: Sequence[Sequence[float]], v: Sequence[float]) -> list[float]:
    return [A[0][0] * v[0] + A[0][1] * v[1] + A[0][2] * v[2],
            A[1][0] * v[0] + A[1][1] * v[1] + A[1][2] * v[2],
            A[2][0] * v[0] + A[2][1] * v[1] + A[2][2] * v[2]]


def pinv_apply(J: Mat43, M: Mat33, v: Sequence[float]) -> list[float]:
    """J^+ v = (J^T J)^-1 J^T v with M = (J^T J)^-1 already at hand."""
    return mat3_v(M, jt_v(J, v))


def pinv_apply2(J: Mat43, M: Mat33, v: Sequence[float],
                w: Sequence[float]) -> tuple[list[float], list[float]]:
    """(J^+ v, J^+ w) in one pass over J (the estimators' hot path: velocity and feedback)."""
    return pinv_apply2_rows(as_rows(J), as_rows(M), [float(x) for x in v], [float(x) for x in w])


def pinv_apply2_rows(J: Rows, M: Rows, v: list[float], w: list[float]) -> tuple[list[float], list[float]]:
    """`pinv_apply2` on row lists."""
    s0 = s1 = s2 = t0 = t1 = t2 = 0.0
    for i in range(4):
        r = J[i]
        r0, r1, r2 = r[0], r[1], r[2]
        vi, wi = v[i], w[i]
        s0 += r0 * vi
        s1 += r1 * vi
        s2 += r2 * vi
        t0 += r0 * wi
        t1 += r1 * wi
        t2 += r2 * wi
    m0, m1, m2 = M[0], M[1], M[2]
    return ([m0[0] * s0 + m0[1] * s1 + m0[2] * s2, m1[0] * s0 + m1[1] * s1 + m1[2] * s2,
             m2[0] * s0 + m2[1] * s1 + m2[2] * s2],
            [m0[0] * t0 + m0[1] * t1 + m0[2] * t2, m1[0] * t0 + m1[1] * t1 + m1[2] * t2,
             m2[0] * t0 + m2[1] * t1 + m2[2] * t2])


def pinv_apply2_sym12(J: J12, M: Sym6, v: list[float], w: list[float]) -> tuple[list[float], Vec3t]:
    """`pinv_apply2_rows` with J as its 12 entries and M symmetric as its six (m00, m01, m02, m11,
    m12, m22), the second result an unboxed tuple: the same sums, row by row from 0.0."""
    a0, a1, a2, b0, b1, b2, c0, c1, c2, d0, d1, d2 = J
    v0, v1, v2, v3 = v[0], v[1], v[2], v[3]
    w0, w1, w2, w3 = w[0], w[1], w[2], w[3]
    s0 = 0.0 + a0 * v0 + b0 * v1 + c0 * v2 + d0 * v3
    s1 = 0.0 + a1 * v0 + b1 * v1 + c1 * v2 + d1 * v3
    s2 = 0.0 + a2 * v0 + b2 * v1 + c2 * v2 + d2 * v3
    t0 = 0.0 + a0 * w0 + b0 * w1 + c0 * w2 + d0 * w3
    t1 = 0.0 + a1 * w0 + b1 * w1 + c1 * w2 + d1 * w3
    t2 = 0.0 + a2 * w0 + b2 * w1 + c2 * w2 + d2 * w3
    m00, m01, m02, m11, m12, m22 = M
    return ([m00 * s0 + m01 * s1 + m02 * s2, m01 * s0 + m11 * s1 + m12 * s2,
             m02 * s0 + m12 * s1 + m22 * s2],
            (m00 * t0 + m01 * t1 + m02 * t2, m01 * t0 + m11 * t1 + m12 * t2,
             m02 * t0 + m12 * t1 + m22 * t2))


def lstsq43(J: Mat43, v: Sequence[float]) -> list[float]:
    """Left pseudo-inverse applied to v: (J^T J)^-1 J^T v (eq. 25)."""
    return pinv_apply(J, inv3(jtj(J)), v)


def min_norm43(J: Mat43, F: Sequence[float]) -> list[float]:
    """Minimum-norm solution tau of J^T tau = F: tau = J (J^T J)^-1 F."""
    return j_v(J, mat3_v(inv3(jtj(J)), F))


def solve_sym6(S: Sym6, F0: float, F1: float, F2: float) -> Vec3t:
    """x = S^-1 F for the symmetric 3x3 S = (a00, a01, a02, a11, a12, a22), by inv3's cofactors
    (the same operations as inv3 on the full matrix, then inv @ F); ZeroDivisionError as inv3."""
    a, b, c, e, f, k = S
    d, g, h = b, c, f          # symmetric: inv3's d, g, h
    c00 = e * k - f * h
    c01 = f * g - d * k
    c02 = d * h - e * g
    det = a * c00 + b * c01 + c * c02
    if det == 0.0 or not det - det == 0.0:   # zero, or not finite (inv3)
        raise ZeroDivisionError("singular 3x3 matrix")
    inv = 1.0 / det
    i00, i01, i02 = c00 * inv, (c * h - b * k) * inv, (b * f - c * e) * inv
    i10, i11, i12 = c01 * inv, (a * k - c * g) * inv, (c * d - a * f) * inv
    i20, i21, i22 = c02 * inv, (b * g - a * h) * inv, (a * e - b * d) * inv
    return (i00 * F0 + i01 * F1 + i02 * F2,
            i10 * F0 + i11 * F1 + i12 * F2,
            i20 * F0 + i21 * F1 + i22 * F2)


def min_norm43_rows(J: Rows, F0: float, F1: float, F2: float) -> list[float]:
    """`min_norm43` on row lists, F = (F0, F1, F2): inv3 of J^T J by the same cofactors, no
    intermediate matrices."""
    x0, x1, x2 = solve_sym6(jtj6(J), F0, F1, F2)
    r0, r1, r2, r3 = J[0], J[1], J[2], J[3]
    return [r0[0] * x0 + r0[1] * x1 + r0[2] * x2, r1[0] * x0 + r1[1] * x1 + r1[2] * x2,
            r2[0] * x0 + r2[1] * x1 + r2[2] * x2, r3[0] * x0 + r3[1] * x1 + r3[2] * x2]


def min_norm43_12(J: J12, F0: float, F1: float, F2: float) -> list[float]:
    """`min_norm43_rows` of the 12-tuple."""
    x0, x1, x2 = solve_sym6(jtj6_12(J), F0, F1, F2)
    r00, r01, r02, r10, r11, r12, r20, r21, r22, r30, r31, r32 = J
    return [r00 * x0 + r01 * x1 + r02 * x2, r10 * x0 + r11 * x1 + r12 * x2,
            r20 * x0 + r21 * x1 + r22 * x2, r30 * x0 + r31 * x1 + r32 * x2]


def _det3(a: list[float], b: list[float], c: list[float]) -> float:
    """det of the 3x3 matrix with rows a, b, c (module level: a closure is a Python call)."""
    return (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))


def null_jt(J: Mat43) -> list[float]:
    """Unit vector n with J^T n = 0 (the 1-D null space of J^T for a rank-3 4x3 J).

    n_i = (-1)^i det(J without row i): the generalised cross product of J's three columns.
    Sign fixed so that n[0] >= 0, which keeps it continuous along a path away from n[0] = 0.
    """
    return null_jt_rows(as_rows(J))


def null_jt_rows(J: Rows) -> list[float]:
    """`null_jt` on row lists."""
    r0, r1, r2, r3 = J[0], J[1], J[2], J[3]
    n = [_det3(r1, r2, r3), -_det3(r0, r2, r3), _det3(r0, r1, r3), -_det3(r0, r1, r2)]
    norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2] + n[3] * n[3])
    if norm == 0.0:
        raise ZeroDivisionError("J1 has rank < 3: no unique null direction")
    s = 1.0 / norm if n[0] >= 0.0 else -1.0 / norm
    return [n[0] * s, n[1] * s, n[2] * s, n[3] * s]


def null_jt4_12(J: J12) -> Vec4t:
    """`null_jt_rows` of the 12-tuple as an unboxed tuple: the same operations in the same order."""
    a0, a1, a2, b0, b1, b2, c0, c1, c2, d0, d1, d2 = J
    # _det3(r1, r2, r3), -_det3(r0, r2, r3), _det3(r0, r1, r3), -_det3(r0, r1, r2)
    n0 = b0 * (c1 * d2 - c2 * d1) - b1 * (c0 * d2 - c2 * d0) + b2 * (c0 * d1 - c1 * d0)
    n1 = -(a0 * (c1 * d2 - c2 * d1) - a1 * (c0 * d2 - c2 * d0) + a2 * (c0 * d1 - c1 * d0))
    n2 = a0 * (b1 * d2 - b2 * d1) - a1 * (b0 * d2 - b2 * d0) + a2 * (b0 * d1 - b1 * d0)
    n3 = -(a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0))
    norm = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
    if norm == 0.0:
        raise ZeroDivisionError("J1 has rank < 3: no unique null direction")
    s = 1.0 / norm if n0 >= 0.0 else -1.0 / norm
    return n0 * s, n1 * s, n2 * s, n3 * s


def sym3_min_eig(A: Mat33) -> float:
    """Smallest eigenvalue of a symmetric 3x3 matrix (closed form, trigonometric).

    Accurate to rounding of ||A|| where the eigenvalues are well apart; where the two smallest
    (nearly) coincide, acos() sits at its branch point and the error grows to ~sqrt(eps) ||A||
    (~1e-8 relative). The callers compare against singularity margins, for which that is far
    below anything that matters; an SVD would cost ~10x more per tick.
    """
    p1 = A[0][1] ** 2 + A[0][2] ** 2 + A[1][2] ** 2
    q = (A[0][0] + A[1][1] + A[2][2]) / 3.0
    if p1 == 0.0:
        return min(A[0][0], A[1][1], A[2][2])
    p2 = (A[0][0] - q) ** 2 + (A[1][1] - q) ** 2 + (A[2][2] - q) ** 2 + 2.0 * p1
    p = math.sqrt(p2 / 6.0)
    B = [[(A[i][j] - (q if i == j else 0.0)) / p for j in range(3)] for i in range(3)]
    detb = (B[0][0] * (B[1][1] * B[2][2] - B[1][2] * B[2][1])
            - B[0][1] * (B[1][0] * B[2][2] - B[1][2] * B[2][0])
            + B[0][2] * (B[1][0] * B[2][1] - B[1][1] * B[2][0]))
    r = max(-1.0, min(1.0, detb / 2.0))
    phi = math.acos(r) / 3.0
    return q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)


def sigma_min43(J: Mat43) -> float:
    """Smallest singular value of a 4x3 matrix."""
    return math.sqrt(max(0.0, sym3_min_eig(jtj(J))))


def sigma_min_at_least43(J: Mat43, t: float) -> bool:
    """sigma_min(J) >= t without an eigenvalue solve: J^T J - t^2 I must be positive
    semi-definite, i.e. (Sylvester) its leading principal minors are >= 0 ... checked as > 0 on
    the 1x1 and 2x2 minors and >= 0 on the determinant."""
    return sigma_min_at_least43_rows(as_rows(J), t)


def sigma_min_at_least43_rows(J: Rows, t: float) -> bool:
    """`sigma_min_at_least43` on row lists."""
    return sigma_min_at_least6(jtj6(J), t)


def sigma_min_at_least43_12(J: J12, t: float) -> bool:
    """`sigma_min_at_least43` of the 12-tuple."""
    return sigma_min_at_least6(jtj6_12(J), t)


def sigma_min_at_least6(A: Sym6, t: float) -> bool:
    """`sigma_min_at_least43` from J^T J's six entries."""
    a00, a01, a02, a11, a12, a22 = A
    t2 = t * t
    a, b, c = a00 - t2, a01, a02
    d, e = a11 - t2, a12
    f = a22 - t2
    if a <= 0.0:
        return False
    m2 = a * d - b * b
    if m2 <= 0.0:
        return False
    return a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c) >= 0.0
