"""The two pieces of dense linear algebra the birotor loop's design needs, in numpy alone.

The daemon designs its controllers at start (and again for a measured link delay), so these run
on the companion computer.  SciPy has both (``scipy.linalg.expm``, ``scipy.linalg.solve_discrete_are``),
but it is 143 MB of the daemon's install (of 351 MB with it) and importing ``scipy.linalg`` alone takes
about 0.5 s of every restart (measured, issue 21).  These are the same published algorithms on the
small matrices of the design (at most about ten states), and the tests cross-check both against
SciPy's on every shipped design and on random systems (tests/test_linalg.py).

* :func:`expm`: scaling and squaring with Pade approximants of degree 3 to 13 (Higham, "The scaling
  and squaring method for the matrix exponential revisited", SIAM J. Matrix Anal. Appl. 26(4), 2005,
  Algorithm 2.3; the algorithm of ``scipy.linalg.expm``).
* :func:`solve_discrete_are`: the stabilizing solution of the discrete algebraic Riccati equation
  ``X = A' X A - A' X B (R + B' X B)^-1 B' X A + Q`` by the structure-preserving doubling algorithm
  (Chu, Fan, Lin, Wang, "Structure-preserving algorithms for periodic discrete-time algebraic Riccati
  equations", Int. J. Control 77(8), 2004), which converges quadratically and, unlike the eigenvector
  methods that numpy could do, needs no invertible A (a loop delay makes the design's A singular); then
  Newton (Hewer) steps refine it to the accuracy the problem's conditioning allows.
"""

from __future__ import annotations

import math

import numpy as np

# Higham (2005) Table 2.3: the largest 1-norm for which the Pade approximant of degree m is accurate to unit roundoff
_THETA = {3: 1.495585217958292e-2, 5: 2.539398330063230e-1, 7: 9.504178996162932e-1, 9: 2.097847961257068, 13: 5.371920351148152}
_PADE = {
    3: (120.0, 60.0, 12.0, 1.0),
    5: (30240.0, 15120.0, 3360.0, 420.0, 30.0, 1.0),
    7: (17297280.0, 8648640.0, 1995840.0, 277200.0, 25200.0, 1512.0, 56.0, 1.0),
    9: (17643225600.0, 8821612800.0, 2075673600.0, 302702400.0, 30270240.0, 2162160.0, 110880.0, 3960.0, 90.0, 1.0),
    13: (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0, 129060195264000.0,
         10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0),
}  # fmt: skip


class LinalgError(ValueError):
    """A matrix these methods cannot take (not square, not finite, or a Riccati equation with no stabilizing solution)."""


def _square(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise LinalgError(f"{name} has shape {a.shape} (allowed: a square matrix)")
    if not np.all(np.isfinite(a)):
        raise LinalgError(f"{name} is not finite (allowed: finite entries)")
    return a


def _pade(a: np.ndarray, m: int) -> np.ndarray:
    c = _PADE[m]
    ident = np.eye(a.shape[0])
    a2 = a @ a
    if m == 13:
        a4 = a2 @ a2
        a6 = a4 @ a2
        u = a @ (a6 @ (c[13] * a6 + c[11] * a4 + c[9] * a2) + c[7] * a6 + c[5] * a4 + c[3] * a2 + c[1] * ident)
        v = a6 @ (c[12] * a6 + c[10] * a4 + c[8] * a2) + c[6] * a6 + c[4] * a4 + c[2] * a2 + c[0] * ident
    else:
        powers = [ident, a2]
        while len(powers) <= m // 2:
            powers.append(powers[-1] @ a2)
        u = a @ sum(c[2 * k + 1] * powers[k] for k in range(m // 2 + 1))
        v = sum(c[2 * k] * powers[k] for k in range(m // 2 + 1))
    return np.linalg.solve(v - u, v + u)


def expm(a) -> np.ndarray:
    """The matrix exponential of the square matrix ``a``."""
    a = _square(a, "expm's matrix")
    norm = float(np.linalg.norm(a, 1))
    for m in (3, 5, 7, 9):
        if norm <= _THETA[m]:
            return _pade(a, m)
    s = max(0, math.ceil(math.log2(norm / _THETA[13])))
    e = _pade(a / 2.0**s, 13)
    for _ in range(s):
        e = e @ e
    return e


def solve_discrete_are(a, b, q, r, *, tol: float = 1e-13, max_iter: int = 200) -> np.ndarray:
    """The stabilizing solution X of ``X = A' X A - A' X B (R + B' X B)^-1 B' X A + Q`` (``q`` symmetric
    positive semidefinite, ``r`` symmetric positive definite, (A, B) stabilizable, (A, Q) detectable)."""
    a = _square(a, "A")
    n = a.shape[0]
    b = np.asarray(b, dtype=float).reshape(n, -1)
    q = _square(q, "Q")
    r = _square(r, "R")
    if q.shape != (n, n) or r.shape != (b.shape[1], b.shape[1]) or not np.all(np.isfinite(b)):
        raise LinalgError(
            f"A {a.shape}, B {b.shape}, Q {q.shape}, R {r.shape} do not fit (allowed: A n x n, B n x m, Q n x n, R m x m, finite)"
        )
    ak, gk, hk = a.copy(), b @ np.linalg.solve(r, b.T), q.copy()
    gk, hk = 0.5 * (gk + gk.T), 0.5 * (hk + hk.T)
    ident = np.eye(n)
    with np.errstate(over="ignore", invalid="ignore"):  # an unstabilizable pair grows A_k without bound: caught below
        for _ in range(max_iter):
            w = ident + gk @ hk
            w_a = np.linalg.solve(w, ak)  # W^-1 A_k
            w_g = np.linalg.solve(w, gk)  # W^-1 G_k
            h_next = hk + ak.T @ hk @ w_a
            gk = gk + ak @ w_g @ ak.T
            ak = ak @ w_a
            gk, h_next = 0.5 * (gk + gk.T), 0.5 * (h_next + h_next.T)
            if not (np.all(np.isfinite(h_next)) and np.all(np.isfinite(ak)) and np.all(np.isfinite(gk))):
                raise LinalgError("the Riccati equation has no finite stabilizing solution (is (A, B) stabilizable?)")
            done = np.linalg.norm(h_next - hk, 1) <= tol * max(1.0, float(np.linalg.norm(h_next, 1)))
            hk = h_next
            if done:
                return _refine(a, b, q, r, hk)
    raise LinalgError(f"the Riccati equation did not converge in {max_iter} doubling steps (no stabilizing solution?)")


def _refine(a, b, q, r, x, steps: int = 2) -> np.ndarray:
    """Newton (Hewer) steps from the doubling's solution: each solves the closed loop's Stein equation
    ``X = Ac' X Ac + Q + K' R K`` exactly (Kronecker form: the design's n is small), which recovers the
    accuracy doubling loses on ill-conditioned problems; a step that does not lower the residual is not taken."""
    n = a.shape[0]
    if n > 20:
        return x

    def residual(xx):
        k = np.linalg.solve(r + b.T @ xx @ b, b.T @ xx @ a)
        return float(np.max(np.abs(a.T @ xx @ a - a.T @ xx @ b @ k + q - xx))), k

    res, k = residual(x)
    for _ in range(steps):
        ac = a - b @ k
        rhs = q + k.T @ r @ k
        try:
            x_new = np.linalg.solve(np.eye(n * n) - np.kron(ac.T, ac.T), rhs.reshape(-1)).reshape(n, n)
        except np.linalg.LinAlgError:
            return x
        x_new = 0.5 * (x_new + x_new.T)
        res_new, k_new = residual(x_new)
        if not (np.all(np.isfinite(x_new)) and res_new < res):
            return x
        x, res, k = x_new, res_new, k_new
    return x
