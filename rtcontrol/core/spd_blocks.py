"""Symmetric positive-definite systems in 4x4 blocks (the predictive controller's Hessian).

A block is a native class of sixteen floats (a0..a15, row-major), a vector block one of four
(x0..x3), so when compiled every operation on them is straight-line C on unboxed doubles; lists
of floats box every entry written (a 24 x 24 Cholesky on lists takes ~30 us compiled, several
times LAPACK's call overhead at this size). The block Cholesky
factorisation below performs the same IEEE operations in the compiled and the pure build
(no fused multiply-add: tools/build-compiled), so both give bit-identical solutions.
"""

from __future__ import annotations

import math

__all__ = ["Block4", "Vec4", "block_cholesky_solve"]


class Vec4:
    """A block of four entries of a vector, as native floats."""

    def __init__(self, x0: float = 0.0, x1: float = 0.0, x2: float = 0.0, x3: float = 0.0) -> None:
        self.x0 = x0
        self.x1 = x1
        self.x2 = x2
        self.x3 = x3


class Block4:
    """A 4x4 block a0..a15 (row-major) of a symmetric positive-definite matrix, as native floats."""

    def __init__(self) -> None:
        self.a0 = 0.0
        self.a1 = 0.0
        self.a2 = 0.0
        self.a3 = 0.0
        self.a4 = 0.0
        self.a5 = 0.0
        self.a6 = 0.0
        self.a7 = 0.0
        self.a8 = 0.0
        self.a9 = 0.0
        self.a10 = 0.0
        self.a11 = 0.0
        self.a12 = 0.0
        self.a13 = 0.0
        self.a14 = 0.0
        self.a15 = 0.0

    def set_sum(self, c0: float, P: Block4, c1: float, V: Block4, c2: float, Q: Block4,
                d0: float, d1: float, d2: float, d3: float) -> None:
        """self = c0 P + c1 V + c2 Q + diag(d)."""
        self.a0 = c0 * P.a0 + c1 * V.a0 + c2 * Q.a0 + d0
        self.a1 = c0 * P.a1 + c1 * V.a1 + c2 * Q.a1
        self.a2 = c0 * P.a2 + c1 * V.a2 + c2 * Q.a2
        self.a3 = c0 * P.a3 + c1 * V.a3 + c2 * Q.a3
        self.a4 = c0 * P.a4 + c1 * V.a4 + c2 * Q.a4
        self.a5 = c0 * P.a5 + c1 * V.a5 + c2 * Q.a5 + d1
        self.a6 = c0 * P.a6 + c1 * V.a6 + c2 * Q.a6
        self.a7 = c0 * P.a7 + c1 * V.a7 + c2 * Q.a7
        self.a8 = c0 * P.a8 + c1 * V.a8 + c2 * Q.a8
        self.a9 = c0 * P.a9 + c1 * V.a9 + c2 * Q.a9
        self.a10 = c0 * P.a10 + c1 * V.a10 + c2 * Q.a10 + d2
        self.a11 = c0 * P.a11 + c1 * V.a11 + c2 * Q.a11
        self.a12 = c0 * P.a12 + c1 * V.a12 + c2 * Q.a12
        self.a13 = c0 * P.a13 + c1 * V.a13 + c2 * Q.a13
        self.a14 = c0 * P.a14 + c1 * V.a14 + c2 * Q.a14
        self.a15 = c0 * P.a15 + c1 * V.a15 + c2 * Q.a15 + d3

    def sub_abt(self, A: Block4, B: Block4) -> None:
        """self -= A B^T (operands read once into locals: fast in both builds)."""
        p0 = A.a0
        p1 = A.a1
        p2 = A.a2
        p3 = A.a3
        p4 = A.a4
        p5 = A.a5
        p6 = A.a6
        p7 = A.a7
        p8 = A.a8
        p9 = A.a9
        p10 = A.a10
        p11 = A.a11
        p12 = A.a12
        p13 = A.a13
        p14 = A.a14
        p15 = A.a15
        q0 = B.a0
        q1 = B.a1
        q2 = B.a2
        q3 = B.a3
        q4 = B.a4
        q5 = B.a5
        q6 = B.a6
        q7 = B.a7
        q8 = B.a8
        q9 = B.a9
        q10 = B.a10
        q11 = B.a11
        q12 = B.a12
        q13 = B.a13
        q14 = B.a14
        q15 = B.a15
        self.a0 -= p0 * q0 + p1 * q1 + p2 * q2 + p3 * q3
        self.a1 -= p0 * q4 + p1 * q5 + p2 * q6 + p3 * q7
        self.a2 -= p0 * q8 + p1 * q9 + p2 * q10 + p3 * q11
        self.a3 -= p0 * q12 + p1 * q13 + p2 * q14 + p3 * q15
        self.a4 -= p4 * q0 + p5 * q1 + p6 * q2 + p7 * q3
        self.a5 -= p4 * q4 + p5 * q5 + p6 * q6 + p7 * q7
        self.a6 -= p4 * q8 + p5 * q9 + p6 * q10 + p7 * q11
        self.a7 -= p4 * q12 + p5 * q13 + p6 * q14 + p7 * q15
        self.a8 -= p8 * q0 + p9 * q1 + p10 * q2 + p11 * q3
        self.a9 -= p8 * q4 + p9 * q5 + p10 * q6 + p11 * q7
        self.a10 -= p8 * q8 + p9 * q9 + p10 * q10 + p11 * q11
        self.a11 -= p8 * q12 + p9 * q13 + p10 * q14 + p11 * q15
        self.a12 -= p12 * q0 + p13 * q1 + p14 * q2 + p15 * q3
        self.a13 -= p12 * q4 + p13 * q5 + p14 * q6 + p15 * q7
        self.a14 -= p12 * q8 + p13 * q9 + p14 * q10 + p15 * q11
        self.a15 -= p12 * q12 + p13 * q13 + p14 * q14 + p15 * q15

    def cholesky(self) -> bool:
        """In place: the lower factor L with L L^T = self (upper part left as it is); False if
        self is not numerically positive definite."""
        d = self.a0
        if not d > 0.0:
            return False
        self.a0 = d = math.sqrt(d)
        self.a4 = (self.a4) / d
        self.a8 = (self.a8) / d
        self.a12 = (self.a12) / d
        d = self.a5 - self.a4 * self.a4
        if not d > 0.0:
            return False
        self.a5 = d = math.sqrt(d)
        self.a9 = (self.a9 - self.a8 * self.a4) / d
        self.a13 = (self.a13 - self.a12 * self.a4) / d
        d = self.a10 - self.a8 * self.a8 - self.a9 * self.a9
        if not d > 0.0:
            return False
        self.a10 = d = math.sqrt(d)
        self.a14 = (self.a14 - self.a12 * self.a8 - self.a13 * self.a9) / d
        d = self.a15 - self.a12 * self.a12 - self.a13 * self.a13 - self.a14 * self.a14
        if not d > 0.0:
            return False
        self.a15 = d = math.sqrt(d)
        return True

    def solve_right_lt(self, L: Block4) -> None:
        """self = self L^-T for a lower factor L (each row x solves L x = row)."""
        l0 = L.a0
        l4 = L.a4
        l5 = L.a5
        l8 = L.a8
        l9 = L.a9
        l10 = L.a10
        l12 = L.a12
        l13 = L.a13
        l14 = L.a14
        l15 = L.a15
        x0 = (self.a0) / l0
        x1 = (self.a1 - x0 * l4) / l5
        x2 = (self.a2 - x0 * l8 - x1 * l9) / l10
        x3 = (self.a3 - x0 * l12 - x1 * l13 - x2 * l14) / l15
        self.a0 = x0
        self.a1 = x1
        self.a2 = x2
        self.a3 = x3
        x0 = (self.a4) / l0
        x1 = (self.a5 - x0 * l4) / l5
        x2 = (self.a6 - x0 * l8 - x1 * l9) / l10
        x3 = (self.a7 - x0 * l12 - x1 * l13 - x2 * l14) / l15
        self.a4 = x0
        self.a5 = x1
        self.a6 = x2
        self.a7 = x3
        x0 = (self.a8) / l0
        x1 = (self.a9 - x0 * l4) / l5
        x2 = (self.a10 - x0 * l8 - x1 * l9) / l10
        x3 = (self.a11 - x0 * l12 - x1 * l13 - x2 * l14) / l15
        self.a8 = x0
        self.a9 = x1
        self.a10 = x2
        self.a11 = x3
        x0 = (self.a12) / l0
        x1 = (self.a13 - x0 * l4) / l5
        x2 = (self.a14 - x0 * l8 - x1 * l9) / l10
        x3 = (self.a15 - x0 * l12 - x1 * l13 - x2 * l14) / l15
        self.a12 = x0
        self.a13 = x1
        self.a14 = x2
        self.a15 = x3

    def sub_mv(self, v: Vec4, x: Vec4) -> None:
        """v -= self x."""
        x0, x1, x2, x3 = x.x0, x.x1, x.x2, x.x3
        v.x0 -= self.a0 * x0 + self.a1 * x1 + self.a2 * x2 + self.a3 * x3
        v.x1 -= self.a4 * x0 + self.a5 * x1 + self.a6 * x2 + self.a7 * x3
        v.x2 -= self.a8 * x0 + self.a9 * x1 + self.a10 * x2 + self.a11 * x3
        v.x3 -= self.a12 * x0 + self.a13 * x1 + self.a14 * x2 + self.a15 * x3

    def sub_mtv(self, v: Vec4, x: Vec4) -> None:
        """v -= self^T x."""
        x0, x1, x2, x3 = x.x0, x.x1, x.x2, x.x3
        v.x0 -= self.a0 * x0 + self.a4 * x1 + self.a8 * x2 + self.a12 * x3
        v.x1 -= self.a1 * x0 + self.a5 * x1 + self.a9 * x2 + self.a13 * x3
        v.x2 -= self.a2 * x0 + self.a6 * x1 + self.a10 * x2 + self.a14 * x3
        v.x3 -= self.a3 * x0 + self.a7 * x1 + self.a11 * x2 + self.a15 * x3

    def forward(self, v: Vec4) -> None:
        """v = L^-1 v for the lower factor L in self."""
        y0 = v.x0 / self.a0
        y1 = (v.x1 - self.a4 * y0) / self.a5
        y2 = (v.x2 - self.a8 * y0 - self.a9 * y1) / self.a10
        y3 = (v.x3 - self.a12 * y0 - self.a13 * y1 - self.a14 * y2) / self.a15
        v.x0 = y0
        v.x1 = y1
        v.x2 = y2
        v.x3 = y3

    def backward(self, v: Vec4) -> None:
        """v = L^-T v for the lower factor L in self."""
        x3 = v.x3 / self.a15
        x2 = (v.x2 - self.a14 * x3) / self.a10
        x1 = (v.x1 - self.a9 * x2 - self.a13 * x3) / self.a5
        x0 = (v.x0 - self.a4 * x1 - self.a8 * x2 - self.a12 * x3) / self.a0
        v.x0 = x0
        v.x1 = x1
        v.x2 = x2
        v.x3 = x3
    def set_gram(self, G: list[float], q0: float, q1: float, q2: float) -> None:
        """self = G^T diag(q) G for G (3x4, row-major)."""
        g0, g1, g2, g3 = G[0], G[1], G[2], G[3]
        g4, g5, g6, g7 = G[4], G[5], G[6], G[7]
        g8, g9, g10, g11 = G[8], G[9], G[10], G[11]
        self.a0 = g0 * q0 * g0 + g4 * q1 * g4 + g8 * q2 * g8
        self.a1 = g0 * q0 * g1 + g4 * q1 * g5 + g8 * q2 * g9
        self.a2 = g0 * q0 * g2 + g4 * q1 * g6 + g8 * q2 * g10
        self.a3 = g0 * q0 * g3 + g4 * q1 * g7 + g8 * q2 * g11
        self.a4 = g1 * q0 * g0 + g5 * q1 * g4 + g9 * q2 * g8
        self.a5 = g1 * q0 * g1 + g5 * q1 * g5 + g9 * q2 * g9
        self.a6 = g1 * q0 * g2 + g5 * q1 * g6 + g9 * q2 * g10
        self.a7 = g1 * q0 * g3 + g5 * q1 * g7 + g9 * q2 * g11
        self.a8 = g2 * q0 * g0 + g6 * q1 * g4 + g10 * q2 * g8
        self.a9 = g2 * q0 * g1 + g6 * q1 * g5 + g10 * q2 * g9
        self.a10 = g2 * q0 * g2 + g6 * q1 * g6 + g10 * q2 * g10
        self.a11 = g2 * q0 * g3 + g6 * q1 * g7 + g10 * q2 * g11
        self.a12 = g3 * q0 * g0 + g7 * q1 * g4 + g11 * q2 * g8
        self.a13 = g3 * q0 * g1 + g7 * q1 * g5 + g11 * q2 * g9
        self.a14 = g3 * q0 * g2 + g7 * q1 * g6 + g11 * q2 * g10
        self.a15 = g3 * q0 * g3 + g7 * q1 * g7 + g11 * q2 * g11

    def set_outer(self, n0: float, n1: float, n2: float, n3: float) -> None:
        """self = n n^T."""
        self.a0 = n0 * n0
        self.a1 = n0 * n1
        self.a2 = n0 * n2
        self.a3 = n0 * n3
        self.a4 = n1 * n0
        self.a5 = n1 * n1
        self.a6 = n1 * n2
        self.a7 = n1 * n3
        self.a8 = n2 * n0
        self.a9 = n2 * n1
        self.a10 = n2 * n2
        self.a11 = n2 * n3
        self.a12 = n3 * n0
        self.a13 = n3 * n1
        self.a14 = n3 * n2
        self.a15 = n3 * n3


def block_cholesky_solve(blocks: list[Block4], nb: int, v: list[Vec4]) -> bool:
    """Solve H x = v in place (v: nb blocks of four) for the symmetric positive-definite H of
    nb x nb blocks, given as its lower blocks (blocks[i * nb + j] for j <= i, each with all
    sixteen entries). The blocks are overwritten by the factor L (H = L L^T). False (v then
    undefined) if H is not numerically positive definite."""
    for j in range(nb):
        jn = j * nb
        d = blocks[jn + j]
        for k in range(j):
            b = blocks[jn + k]
            d.sub_abt(b, b)
        if not d.cholesky():
            return False
        for i in range(j + 1, nb):
            inb = i * nb
            b = blocks[inb + j]
            for k in range(j):
                b.sub_abt(blocks[inb + k], blocks[jn + k])
            b.solve_right_lt(d)
    for j in range(nb):
        jn = j * nb
        vj = v[j]
        for k in range(j):
            blocks[jn + k].sub_mv(vj, v[k])
        blocks[jn + j].forward(vj)
    for j in range(nb - 1, -1, -1):
        vj = v[j]
        for k in range(j + 1, nb):
            blocks[k * nb + j].sub_mtv(vj, v[k])
        blocks[j * nb + j].backward(vj)
    return True
