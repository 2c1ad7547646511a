"""Lane centre-line geometries with Frenet coordinates.

A geometry maps Frenet coordinates (s along the centre line, d to the left of it) to the world
plane and back. ``position`` and ``heading`` accept numpy arrays so whole sample sets (observation
slots, traffic paths, render strips) are computed in one call; ``project`` works on one point.

Sign conventions: yaw is counter-clockwise from +x; d > 0 is left of the direction of travel;
curvature > 0 turns left.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from moddec.common.road.spline import CubicSpline2D

TWO_PI = 2.0 * math.pi


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi). A Python float stays one (the same IEEE operations, without
    numpy's overhead on a scalar; the simulation calls this for single angles at every tick)."""
    if type(a) is float:
        return (a + math.pi) % TWO_PI - math.pi
    return (np.asarray(a) + math.pi) % TWO_PI - math.pi


class Geometry(ABC):
    """A centre line of finite length."""

    length: float

    @abstractmethod
    def position(self, s, d=0.0) -> np.ndarray:
        """World point(s) at (s, d): shape (..., 2). s outside [0, length] extrapolates tangentially."""

    @abstractmethod
    def heading(self, s) -> np.ndarray:
        """Direction of travel (yaw) at s."""

    @abstractmethod
    def curvature(self, s) -> np.ndarray:
        """Signed curvature at s (1/m, > 0 turning left)."""

    @abstractmethod
    def project(self, x: float, y: float) -> tuple[float, float]:
        """Frenet (s, d) of a world point; s may fall outside [0, length] for points past the ends."""

    @abstractmethod
    def offset(self, d: float) -> "Geometry":
        """The parallel centre line d metres to the left (used to build the lanes of one road)."""

    @abstractmethod
    def reversed(self) -> "Geometry":
        """The same line driven the other way."""

    def sample(self, step: float = 1.0) -> np.ndarray:
        """Centre-line stations every ~step metres including both ends, shape (n,)."""
        n = max(2, int(math.ceil(self.length / step)) + 1)
        return np.linspace(0.0, self.length, n)


def _xy(x, y) -> np.ndarray:
    """(..., 2) points from broadcastable x and y (np.stack of the broadcast pair, without its overhead)."""
    x, y = np.asarray(x), np.asarray(y)
    out = np.empty(np.broadcast_shapes(x.shape, y.shape) + (2,))
    out[..., 0], out[..., 1] = x, y
    return out


@dataclass(frozen=True)
class StraightGeometry(Geometry):
    start: tuple[float, float]
    end: tuple[float, float]
    length: float = field(init=False)
    _dir: tuple[float, float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        dx, dy = self.end[0] - self.start[0], self.end[1] - self.start[1]
        length = math.hypot(dx, dy)
        if length < 1e-6:
            raise ValueError(f"straight lane from {self.start} to {self.end} has zero length")
        object.__setattr__(self, "length", length)
        object.__setattr__(self, "_dir", (dx / length, dy / length))

    def position(self, s, d=0.0):
        s = np.asarray(s, dtype=float)
        d = np.asarray(d, dtype=float)
        ux, uy = self._dir
        x = self.start[0] + s * ux - d * uy
        y = self.start[1] + s * uy + d * ux
        return _xy(x, y)

    def heading(self, s):
        return np.full(np.shape(s), math.atan2(self._dir[1], self._dir[0]))

    def curvature(self, s):
        return np.zeros(np.shape(s))

    def project(self, x, y):
        ux, uy = self._dir
        rx, ry = x - self.start[0], y - self.start[1]
        return rx * ux + ry * uy, -rx * uy + ry * ux

    def offset(self, d):
        ux, uy = self._dir
        return StraightGeometry((self.start[0] - d * uy, self.start[1] + d * ux),
                                (self.end[0] - d * uy, self.end[1] + d * ux))

    def reversed(self):
        return StraightGeometry(self.end, self.start)


@dataclass(frozen=True)
class ArcGeometry(Geometry):
    """A circular arc around ``center``; ``sweep`` > 0 is counter-clockwise (a left turn)."""

    center: tuple[float, float]
    radius: float
    start_angle: float
    sweep: float
    length: float = field(init=False)

    def __post_init__(self) -> None:
        if self.radius <= 0.1:
            raise ValueError(f"arc radius {self.radius} must be > 0.1 m")
        if abs(self.sweep) < 1e-6 or abs(self.sweep) > TWO_PI:
            raise ValueError(f"arc sweep {self.sweep} must be non-zero and at most one turn")
        object.__setattr__(self, "length", self.radius * abs(self.sweep))

    @property
    def sign(self) -> float:
        return 1.0 if self.sweep > 0 else -1.0

    def _angle(self, s):
        return self.start_angle + self.sign * np.asarray(s, dtype=float) / self.radius

    def position(self, s, d=0.0):
        s = np.asarray(s, dtype=float)
        phi = self._angle(np.minimum(np.maximum(s, 0.0), self.length))
        r = self.radius - self.sign * np.asarray(d, dtype=float)
        x = self.center[0] + r * np.cos(phi)
        y = self.center[1] + r * np.sin(phi)
        out = _xy(x, y)
        beyond = np.minimum(s, 0.0) + np.maximum(s - self.length, 0.0)
        if np.any(beyond != 0.0):  # extend tangentially past the ends
            h = self.heading(s)
            out = out + np.stack([np.cos(h) * beyond, np.sin(h) * beyond], axis=-1)
        return out

    def heading(self, s):
        return wrap_angle(self._angle(np.minimum(np.maximum(s, 0.0), self.length)) + self.sign * math.pi / 2)

    def curvature(self, s):
        return np.full(np.shape(s), self.sign / self.radius)

    def project(self, x, y):
        rx, ry = x - self.center[0], y - self.center[1]
        r = math.hypot(rx, ry)
        mid = self.start_angle + self.sweep / 2
        # angle travelled from the arc's middle, unwrapped to (-pi, pi] so points near the ends stay continuous
        rel = float(wrap_angle(math.atan2(ry, rx) - mid)) * self.sign
        s = (rel + abs(self.sweep) / 2) * self.radius
        d = self.sign * (self.radius - r)
        return s, d

    def offset(self, d):
        return ArcGeometry(self.center, self.radius - self.sign * d, self.start_angle, self.sweep)

    def reversed(self):
        return ArcGeometry(self.center, self.radius, self.start_angle + self.sweep, -self.sweep)


class PolylineGeometry(Geometry):
    """A free-form centre line through given points, smoothed by an interpolating cubic spline.

    The spline (not the raw polygon) defines the lane, so the Frenet frame is smooth and
    ``project`` inverts ``position`` exactly (Newton iterations on the spline parameter).
    """

    _TABLE_STEP = 0.05  # m between arc-length table entries

    def __init__(self, points, start_heading: float | None = None, end_heading: float | None = None):
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError("a polyline lane needs an (N >= 2, 2) array of points")
        chord = np.hypot(*np.diff(pts, axis=0).T)
        if np.any(chord < 1e-6):
            raise ValueError("a polyline lane has repeated consecutive points")
        u = np.concatenate([[0.0], np.cumsum(chord)])
        if start_heading is None and end_heading is None:
            if len(pts) > 2:
                ends = (None, None)   # natural
            else:                     # a straight segment
                h = math.atan2(pts[1, 1] - pts[0, 1], pts[1, 0] - pts[0, 0])
                ends = ((math.cos(h), math.sin(h)),) * 2
        else:
            h0 = start_heading if start_heading is not None else math.atan2(*(pts[1] - pts[0])[::-1])
            h1 = end_heading if end_heading is not None else math.atan2(*(pts[-1] - pts[-2])[::-1])
            ends = ((math.cos(h0), math.sin(h0)), (math.cos(h1), math.sin(h1)))
        self._spline = CubicSpline2D(u, pts, *ends)
        table_u = np.linspace(0.0, u[-1], max(2, int(math.ceil(u[-1] / self._TABLE_STEP)) + 1))
        speed = np.hypot(*self._spline.d1(table_u).T)
        table_s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(table_u))])
        self._table_u, self._table_s = table_u, table_s
        self.length = float(table_s[-1])
        self.points = pts

    def _u(self, s):
        return np.interp(s, self._table_s, self._table_u)

    def _frame(self, s):
        s = np.asarray(s, dtype=float)
        u = self._u(np.minimum(np.maximum(s, 0.0), self.length))
        c = self._spline(u)
        t = self._spline.d1(u)
        t = t / np.linalg.norm(t, axis=-1, keepdims=True)
        beyond = np.minimum(s, 0.0) + np.maximum(s - self.length, 0.0)
        return c + t * beyond[..., None], t

    def position(self, s, d=0.0):
        c, t = self._frame(s)
        n = np.stack([-t[..., 1], t[..., 0]], axis=-1)
        return c + n * np.asarray(d, dtype=float)[..., None]

    def heading(self, s):
        _, t = self._frame(s)
        return np.arctan2(t[..., 1], t[..., 0])

    def curvature(self, s):
        u = self._u(np.minimum(np.maximum(np.asarray(s, dtype=float), 0.0), self.length))
        d1, d2 = self._spline.d1(u), self._spline.d2(u)
        return (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]) / np.linalg.norm(d1, axis=-1) ** 3

    def project(self, x, y):
        p = np.array([x, y])
        # coarse: nearest table station, then Newton on the spline parameter
        coarse = self._spline(self._table_u[:: max(1, int(1.0 / self._TABLE_STEP))])
        i = int(np.argmin(np.sum((coarse - p) ** 2, axis=1))) * max(1, int(1.0 / self._TABLE_STEP))
        u = float(self._table_u[min(i, len(self._table_u) - 1)])
        u_end = float(self._table_u[-1])
        for _ in range(20):
            r = self._spline(u) - p
            d1, d2 = self._spline.d1(u), self._spline.d2(u)
            g = r @ d1
            dg = d1 @ d1 + r @ d2
            step = g / dg if dg > 1e-9 else g / (d1 @ d1)
            u_new = min(max(u - step, 0.0), u_end)
            if abs(u_new - u) < 1e-10:
                u = u_new
                break
            u = u_new
        c = self._spline(u)
        t = self._spline.d1(u)
        t = t / np.linalg.norm(t)
        r = p - c
        s = float(np.interp(u, self._table_u, self._table_s))
        along = r @ t
        if (u <= 0.0 and along < 0) or (u >= u_end and along > 0):
            s += along  # past an end: continue along the end tangent
        return s, float(-r[0] * t[1] + r[1] * t[0])

    def offset(self, d):
        s = self.sample(1.0)
        pts = self.position(s, np.full_like(s, d))
        h = self.heading(np.array([0.0, self.length]))
        return PolylineGeometry(pts, start_heading=float(h[0]), end_heading=float(h[1]))

    def reversed(self):
        h = self.heading(np.array([0.0, self.length]))
        return PolylineGeometry(self.position(self.sample(1.0))[::-1],
                                start_heading=float(h[1] + math.pi), end_heading=float(h[0] + math.pi))
