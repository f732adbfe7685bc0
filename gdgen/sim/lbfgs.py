"""Quasi-Newton (BFGS) inverse-Hessian products on top of an initial inverse H0 (the inverse of
the reduced solver's lagged Newton matrix): :class:`InverseBFGS` keeps the full-memory BFGS
inverse as an explicit symmetric matrix (the small dense case: one rank-2 update per pair, one
mat-vec per product), :class:`SecantHistory` the limited-memory form for an H0 that is only
available as a solve (it may change between products).

Limited memory, in matrix form:

The textbook two-loop recursion (Nocedal & Wright, Alg. 7.4) costs 4m dot/axpy calls per
product; from Python on 100-vectors that is ~1.5 us each, more than the whole product's
arithmetic (16 pairs: ~0.14 ms per Newton iteration of the reduced solver). The same recursion
is written here with the pair matrices S, Y (m, n) and the inverses of two m x m
unit-triangular matrices kept up to date as pairs are added (bordering, ~15 us): one product is
then 6 small matrix-vector products and one H0 application (~8 us + H0 at m = 16, against
~70 us for the two loops), and equals the two-loop result to rounding
(:func:`two_loop_reference`, tested).

Derivation: the first loop's alpha_i = rho_i s_i^T q_i with q_i = q - sum_{j > i} alpha_j y_j, so
alpha solves (I + diag(rho) U) alpha = rho * (S q), U the strictly upper triangle of S Y^T
(U_ij = s_i^T y_j, j > i); the second loop's r_i = r0 + sum_{j < i} (alpha_j - beta_j) s_j with
beta_i = rho_i y_i^T r_i, so gamma = alpha - beta solves (I + diag(rho) L) gamma = alpha -
rho * (Y r0), L the strictly lower triangle of Y S^T (L_ij = y_i^T s_j, j < i), and the result is
r0 + S^T gamma (pairs ordered oldest first).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg.blas import dsymv, dsyr2


class SecantHistory:
    """At most ``m`` secant pairs (s, y) of vectors of length n, oldest first.

    Storage is preallocated (m, n) / (m, m) and shifted in place when the oldest pair is
    dropped: :meth:`add` is ~10 NumPy calls on views, no array is allocated per pair."""

    def __init__(self, m: int, n: int):
        self.m = m = int(m)
        self._k = 0
        self._S = np.zeros((m, n))
        self._Y = np.zeros((m, n))
        self._rho = np.zeros(m)        # 1 / (s_i . y_i)
        # inverses of the unit-triangular I + diag(rho) U (upper) and I + diag(rho) L (lower)
        self._Tu = np.zeros((m, m))
        self._Tl = np.zeros((m, m))

    def __len__(self) -> int:
        return self._k

    # views of the k stored pairs (oldest first)
    @property
    def S(self) -> np.ndarray:
        return self._S[:self._k]

    @property
    def Y(self) -> np.ndarray:
        return self._Y[:self._k]

    @property
    def rho(self) -> np.ndarray:
        return self._rho[:self._k]

    def add(self, s: np.ndarray, y: np.ndarray) -> None:
        """Append a pair (the caller checks the curvature condition s . y > 0); the oldest pair
        is dropped beyond m. The triangular inverses are bordered, not recomputed: appending
        row/column k to a unit-triangular T appends -T^-1 u (upper) or -c T^-1 (lower) to its
        inverse, and dropping the first pair keeps the trailing block of both inverses."""
        k, m = self._k, self.m
        S, Y, rho, Tu, Tl = self._S, self._Y, self._rho, self._Tu, self._Tl
        if k == m:  # drop the oldest: shift everything one slot up (NumPy buffers overlapping copies)
            S[:-1] = S[1:]
            Y[:-1] = Y[1:]
            rho[:-1] = rho[1:]
            Tu[:-1, :-1] = Tu[1:, 1:]
            Tl[:-1, :-1] = Tl[1:, 1:]
            k = m - 1
        rho_new = 1.0 / float(s @ y)
        u = rho[:k] * (S[:k] @ y)            # (I + diag(rho) U)[i, new] = rho_i s_i . y_new
        c = rho_new * (Y[:k] @ s)            # (I + diag(rho) L)[new, j] = rho_new y_new . s_j
        Tu[:k, k] = -(Tu[:k, :k] @ u)
        Tu[k, :k] = 0.0
        Tu[k, k] = 1.0
        Tl[k, :k] = -(c @ Tl[:k, :k])
        Tl[:k, k] = 0.0
        Tl[k, k] = 1.0
        S[k] = s
        Y[k] = y
        rho[k] = rho_new
        self._k = k + 1

    def apply(self, q: np.ndarray, h0_apply) -> np.ndarray:
        """H q for the L-BFGS inverse-Hessian approximation H built on ``h0_apply(v) = H0 v``."""
        k = self._k
        if k == 0:
            return h0_apply(q)
        rho, S, Y = self._rho[:k], self._S[:k], self._Y[:k]
        alpha = self._Tu[:k, :k] @ (rho * (S @ q))
        r0 = h0_apply(q - alpha @ Y)
        gamma = self._Tl[:k, :k] @ (alpha - rho * (Y @ r0))
        return r0 + gamma @ S


class InverseBFGS:
    """Full-memory BFGS inverse-Hessian approximation H (n x n), kept explicitly.

    Starts from a given symmetric positive-definite H0 and applies, per secant pair (s, y) with
    s . y > 0 (the caller checks it), the BFGS inverse update (Nocedal & Wright, eq. 6.17)

        H <- (I - rho s y^T) H (I - rho y s^T) + rho s s^T,   rho = 1 / (s . y)
           = H + s u^T + u s^T,   u = -rho H y + (rho + rho^2 y^T H y) / 2 s

    as one symmetric rank-2 update (BLAS syr2, lower triangle only; products by symv). For n ~ 100
    an update is ~4 BLAS calls and a product one mat-vec (~2 us), against ~15 + ~10 us for the
    16-pair limited-memory form; and no pair is ever dropped (the limited-memory result with
    m >= the number of pairs, :func:`two_loop_reference`, is the same matrix: tested). Keeps
    positive definiteness in exact arithmetic for s . y > 0."""

    def __init__(self, H0_lower: np.ndarray):
        """H0_lower: (n, n), only its lower triangle is read (e.g. LAPACK potri's output)."""
        self.H = np.array(H0_lower, dtype=np.float64, order="F")  # own copy, lower triangle valid
        self._k = 0

    def __len__(self) -> int:
        return self._k

    def add(self, s: np.ndarray, y: np.ndarray) -> None:
        sy = float(s @ y)
        rho = 1.0 / sy
        Hy = dsymv(1.0, self.H, y, lower=1)
        u = (0.5 * (rho + rho * rho * float(y @ Hy))) * s - rho * Hy
        self.H = dsyr2(1.0, s, u, lower=1, a=self.H, overwrite_a=1)
        self._k += 1

    def apply(self, q: np.ndarray, h0_apply=None) -> np.ndarray:
        """H q (``h0_apply`` is ignored: H0 is part of H; the argument keeps the interface of
        :meth:`SecantHistory.apply`)."""
        return dsymv(1.0, self.H, q, lower=1)

    def matrix(self) -> np.ndarray:
        """H as a full symmetric (n, n) array (for tests)."""
        L = np.tril(self.H)
        return L + np.tril(L, -1).T


def two_loop_reference(q: np.ndarray, pairs: list[tuple[np.ndarray, np.ndarray]], h0_apply) -> np.ndarray:
    """The textbook two-loop recursion (Nocedal & Wright, Alg. 7.4): slow reference of
    :meth:`SecantHistory.apply`; pairs oldest first."""
    q = q.copy()
    coef = []
    for s, y in reversed(pairs):
        rho = 1.0 / float(y @ s)
        a = rho * float(s @ q)
        q -= a * y
        coef.append((rho, a))
    r = h0_apply(q)
    for (s, y), (rho, a) in zip(pairs, reversed(coef)):
        b = rho * float(y @ r)
        r += (a - b) * s
    return r
