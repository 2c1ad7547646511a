"""An interpolating cubic spline of 2-D points, for the free-form lanes.

The spline of scipy's ``CubicSpline`` with natural or clamped (given first derivative) ends, in a
few lines of numpy: the slopes at the knots solve a tridiagonal system (Thomas' algorithm), and
each piece is a cubic in the distance from its left knot. Written here because importing
``scipy.interpolate`` costs an actor about 0.7 s of its start; a test checks it against scipy's.
"""

from __future__ import annotations

import numpy as np


class CubicSpline2D:
    """Points ``y`` (N × 2) at increasing knots ``x`` (N); ``start_slope`` / ``end_slope``: the
    first derivative (a 2-vector) at that end, or None for a natural end (second derivative 0).
    Beyond the knots each end piece's cubic continues."""

    def __init__(self, x, y, start_slope=None, end_slope=None) -> None:
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        n = len(x)
        if n < 2 or y.shape != (n, 2) or np.any(np.diff(x) <= 0):
            raise ValueError("a cubic spline needs N >= 2 increasing knots and an (N, 2) array of points")
        h = np.diff(x)
        delta = np.diff(y, axis=0) / h[:, None]
        # slopes m: sub[i] m[i-1] + diag[i] m[i] + sup[i] m[i+1] = rhs[i]
        sub, diag, sup = np.zeros(n), np.zeros(n), np.zeros(n)
        rhs = np.zeros((n, 2))
        sub[1:-1], diag[1:-1], sup[1:-1] = h[1:], 2 * (h[:-1] + h[1:]), h[:-1]
        rhs[1:-1] = 3 * (h[1:, None] * delta[:-1] + h[:-1, None] * delta[1:])
        for end, slope, inner, piece in ((0, start_slope, 1, 0), (n - 1, end_slope, n - 2, n - 2)):
            if slope is None:   # natural: 2 m_end + m_inner = 3 delta
                diag[end] = 2.0
                (sup if end == 0 else sub)[end] = 1.0
                rhs[end] = 3 * delta[piece]
            else:
                diag[end] = 1.0
                rhs[end] = np.asarray(slope, dtype=float)
        m = _tridiagonal(sub, diag, sup, rhs)
        self.x = x
        # per piece, coefficients of t**3, t**2, t, 1 with t = x - x_i
        c = np.empty((4, n - 1, 2))
        c[0] = (m[:-1] + m[1:] - 2 * delta) / h[:, None] ** 2
        c[1] = (3 * delta - 2 * m[:-1] - m[1:]) / h[:, None]
        c[2] = m[:-1]
        c[3] = y[:-1]
        self.c = c

    def __call__(self, u, nu: int = 0) -> np.ndarray:
        """The ``nu``-th derivative (0, 1 or 2) at ``u`` (any shape; the result has a last axis of 2)."""
        u = np.asarray(u, dtype=float)
        i = np.minimum(np.maximum(np.searchsorted(self.x, u, side="right") - 1, 0), len(self.x) - 2)
        t = (u - self.x[i])[..., None]
        c0, c1, c2, c3 = self.c[0][i], self.c[1][i], self.c[2][i], self.c[3][i]
        if nu == 0:
            return ((c0 * t + c1) * t + c2) * t + c3
        if nu == 1:
            return (3 * c0 * t + 2 * c1) * t + c2
        if nu == 2:
            return 6 * c0 * t + 2 * c1
        raise ValueError(f"derivative order {nu} is not 0, 1 or 2")

    def d1(self, u) -> np.ndarray:
        return self(u, 1)

    def d2(self, u) -> np.ndarray:
        return self(u, 2)


def _tridiagonal(sub: np.ndarray, diag: np.ndarray, sup: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve the tridiagonal system (Thomas' algorithm; the spline's is diagonally dominant)."""
    n = len(diag)
    c, d = np.zeros(n), np.zeros_like(rhs)
    c[0], d[0] = sup[0] / diag[0], rhs[0] / diag[0]
    for i in range(1, n):
        denom = diag[i] - sub[i] * c[i - 1]
        c[i] = sup[i] / denom
        d[i] = (rhs[i] - sub[i] * d[i - 1]) / denom
    out = np.empty_like(rhs)
    out[-1] = d[-1]
    for i in range(n - 2, -1, -1):
        out[i] = d[i] - c[i] * out[i + 1]
    return out
