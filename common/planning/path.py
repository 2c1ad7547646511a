"""The paper's path: a cubic Bezier from the ego pose to a goal on the target lane, then that lane.

Control points: P0 = ego position, P3 = goal, l = |P3 - P0| (the chord), P1 = P0 + l/3 (cos h0, sin h0),
P2 = P3 - l/3 (cos h3, sin h3), with h0 the ego yaw and h3 the lane heading at the goal. The path
therefore starts exactly at the ego pose with its heading and meets the lane centre with the lane's
heading. Handles of l/3 make the parameterisation uniform on a straight line, which is what lets
the speed QP read the Bezier parameter as normalised time.

Beyond the goal the path follows the target lane's centre line (a ``LaneLine``: the route's
centre line shifted by the target lane's lateral offset, sampled once per route and offset) so it
covers the whole planning horizon.

Everything is evaluated analytically (positions, headings and curvature of the Bezier from its
derivatives; the lane's curvature from the road geometry, corrected for the offset), never by
finite differences, so there are no spikes at the joint. The joint itself is G1 (position and
heading continuous): the paper's construction cannot make the Bezier's end curvature match the
lane's, so curvature has a bounded step there equal to the difference of the two analytic values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from moddec.common.road.route import Route

# 3-point Gauss-Legendre rule on [0, 1]: exact arc length integration up to degree 5 per interval
_GL_X = 0.5 + 0.5 * np.array([-math.sqrt(0.6), 0.0, math.sqrt(0.6)])
_GL_W = np.array([5.0, 8.0, 5.0]) / 18.0


@dataclass(frozen=True)
class PathConfig:
    table_intervals: int = 32     # Bezier parameter intervals of the u -> arc length table
    bezier_step: float = 0.5      # m between arc-length samples on the Bezier

    def __post_init__(self) -> None:
        if self.table_intervals < 2 or self.bezier_step <= 0.0:
            raise ValueError("table_intervals >= 2 and positive sample steps are required")


@dataclass(frozen=True)
class Path:
    """Samples by arc length s (from the ego, increasing); heading is unwrapped (continuous)."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    bezier_length: float          # arc length of the Bezier part (the goal is at s = bezier_length)
    bezier_u: np.ndarray          # Bezier parameter table ...
    bezier_s: np.ndarray          # ... and its arc length
    control_points: np.ndarray    # (4, 2)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def s_at_u(self, u) -> np.ndarray:
        """Arc length at Bezier parameter(s) u in [0, 1]."""
        return np.interp(u, self.bezier_u, self.bezier_s)

    def sample(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading, curvature) at arc lengths s; beyond the end the path continues straight
        along the last heading (and before the start, along the first)."""
        s = np.asarray(s, dtype=float)
        x = np.interp(s, self.s, self.x)
        y = np.interp(s, self.s, self.y)
        h = np.interp(s, self.s, self.heading)
        k = np.interp(s, self.s, self.curvature)
        past = np.minimum(s, 0.0) + np.maximum(s - self.s[-1], 0.0)
        if np.any(past != 0.0):
            he = np.where(s < 0.0, self.heading[0], self.heading[-1])
            x = x + past * np.cos(he)
            y = y + past * np.sin(he)
            k = np.where(past != 0.0, 0.0, k)
        return x, y, h, k


def _route_curvature(route: Route, s: np.ndarray) -> np.ndarray:
    """Signed curvature of the route's centre line at route stations s (0 past its ends, where the
    road geometries extrapolate along the end tangent)."""
    idx = route.index_at(s)
    out = np.zeros(s.shape)
    inside = (s >= 0.0) & (s <= route.length)
    for i in np.unique(idx[inside]):
        m = inside & (idx == i)
        out[m] = route.lanes[i].geometry.curvature(s[m] - route.starts[i])
    return out


def _unwrap(h: np.ndarray) -> np.ndarray:
    """Continuous heading (np.unwrap without its generality, which costs more than the path)."""
    jumps = np.round(np.diff(h) / (2.0 * math.pi))
    out = h.copy()
    out[1:] -= 2.0 * math.pi * np.cumsum(jumps)
    return out


class LaneLine:
    """The target lane's centre line (route lane shifted by ``offset``), sampled once on a grid of
    route stations so each plan only slices it.

    Grid points are exact road points; between them (the goal itself) positions come from cubic
    Hermite interpolation with the exact tangents (error ~ step^4 * curvature^3, far below 1 mm)
    and heading/curvature from linear interpolation (exact on straights and arcs). The grid grows
    on demand when a plan needs stations past its end.
    """

    def __init__(self, route: Route, offset: float, step: float = 1.0, s_min: float = 0.0,
                 s_max: float | None = None) -> None:
        if not math.isfinite(offset):
            raise ValueError(f"offset is not finite: {offset}")
        self.route, self.offset, self.step = route, float(offset), float(step)
        self._build(s_min, route.length if s_max is None else s_max)

    def _build(self, s_min: float, s_max: float) -> None:
        k0, k1 = math.floor(s_min / self.step), math.ceil(s_max / self.step)
        st = self.step * np.arange(k0, k1 + 1, dtype=float)
        self.stations = st
        xy = self.route.position(st, self.offset)
        self.x, self.y = xy[:, 0].copy(), xy[:, 1].copy()
        self.heading = _unwrap(self.route.heading(st))
        kc = _route_curvature(self.route, st)
        self.curvature = kc / (1.0 - kc * self.offset)   # curvature of the parallel line at the offset
        # lane arc length per grid step (differs from the route station step on curves) and cumulated
        self.seg_len = np.hypot(np.diff(self.x), np.diff(self.y))
        self.arc = np.concatenate([[0.0], np.cumsum(self.seg_len)])

    def matches(self, route: Route, offset: float) -> bool:
        return route is self.route and offset == self.offset

    def ensure(self, s_from: float, s_to: float) -> None:
        """Make the grid cover [s_from, s_to] (rebuilding with room to spare when it does not)."""
        if s_from < self.stations[0] or s_to > self.stations[-1]:
            span = self.stations[-1] - self.stations[0]
            self._build(min(s_from, self.stations[0]) - 0.25 * span, max(s_to, self.stations[-1]) + 0.25 * span)

    def point(self, s: float) -> tuple[float, float, float, float]:
        """(x, y, heading, curvature) at route station s."""
        st = self.stations
        i = min(max(int((s - st[0]) // self.step), 0), len(st) - 2)
        f = (s - st[i]) / self.step
        L = self.seg_len[i]
        h0, h1 = self.heading[i], self.heading[i + 1]
        f2, f3 = f * f, f * f * f
        b0, b1 = 2 * f3 - 3 * f2 + 1, f3 - 2 * f2 + f
        b2, b3 = -2 * f3 + 3 * f2, f3 - f2
        x = b0 * self.x[i] + b1 * L * math.cos(h0) + b2 * self.x[i + 1] + b3 * L * math.cos(h1)
        y = b0 * self.y[i] + b1 * L * math.sin(h0) + b2 * self.y[i + 1] + b3 * L * math.sin(h1)
        h = h0 + f * (h1 - h0)
        k = self.curvature[i] + f * (self.curvature[i + 1] - self.curvature[i])
        return x, y, h, k

    def after(self, s: float, length: float, min_gap: float) -> slice:
        """Grid indices of the stations in (s + min_gap, s + length]."""
        st0 = self.stations[0]
        i0 = int(math.floor((s + min_gap - st0) / self.step)) + 1
        i1 = int(math.floor((s + length - st0) / self.step)) + 1
        return slice(max(i0, 0), max(min(i1, len(self.stations)), max(i0, 0)))


# [p0, a1, a2, a3] (power basis: B(u) = p0 + a1 u + a2 u^2 + a3 u^3) from the control points, and
# the power-basis coefficients of B' and B''; stacked so one product gives all three
_POS = np.array([[1.0, 0.0, 0.0, 0.0], [-3.0, 3.0, 0.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]])
_VEL = np.vstack([_POS[1:] * np.array([[1.0], [2.0], [3.0]]), np.zeros((1, 4))])
_ACC = np.vstack([_POS[2:] * np.array([[2.0], [6.0]]), np.zeros((2, 4))])
_ALL = np.concatenate([_POS, _VEL, _ACC])   # (12, 4)


class BezierPathBuilder:
    """Builds paths; holds the parameter tables that only depend on the configuration."""

    def __init__(self, cfg: PathConfig = PathConfig()) -> None:
        self.cfg = cfg
        nt = cfg.table_intervals
        self._u_tab = np.linspace(0.0, 1.0, nt + 1)
        self._u_tab.flags.writeable = False   # shared by every Path this builder makes
        uq = (self._u_tab[:-1, None] + _GL_X[None, :] / nt).ravel()
        self._uq_pow = uq[:, None] ** np.arange(4.0)     # Gauss nodes, power basis
        self._gl_w = np.tile(_GL_W / nt, (nt, 1))

    def build(self, x0: float, y0: float, yaw0: float, lane: LaneLine, s_goal: float, extension: float) -> Path:
        """Bezier from the ego pose to the lane point at route station s_goal, then ``extension``
        metres (in route stations) of that lane."""
        for name, val in (("x0", x0), ("y0", y0), ("yaw0", yaw0), ("s_goal", s_goal), ("extension", extension)):
            if not math.isfinite(val):
                raise ValueError(f"{name} is not finite: {val}")
        if extension < 0.0:
            raise ValueError(f"extension must be >= 0, got {extension}")
        lane.ensure(s_goal, s_goal + extension + lane.step)
        gx, gy, h3, _ = lane.point(s_goal)
        chord = math.hypot(gx - x0, gy - y0)
        if chord < 1e-3:
            raise ValueError("the goal coincides with the ego position (chord < 1 mm)")
        hl = chord / 3.0
        ctrl = np.array([[x0, y0], [x0 + hl * math.cos(yaw0), y0 + hl * math.sin(yaw0)],
                         [gx - hl * math.cos(h3), gy - hl * math.sin(h3)], [gx, gy]])
        # coef[:, 0:2] position, [:, 2:4] first, [:, 4:6] second derivative, in powers of u
        coef = (_ALL @ ctrl).reshape(3, 4, 2).transpose(1, 0, 2).reshape(4, 6)

        # u -> arc length table (3-point Gauss-Legendre per interval)
        dq = self._uq_pow @ coef[:, 2:4]
        s_tab = np.empty(self._u_tab.size)
        s_tab[0] = 0.0
        np.cumsum((np.hypot(dq[:, 0], dq[:, 1]).reshape(self._gl_w.shape) * self._gl_w).sum(axis=1), out=s_tab[1:])
        length = float(s_tab[-1])

        # resample at uniform arc length (u(s) from the table; the points lie exactly on the curve)
        nb = max(2, int(math.ceil(length / self.cfg.bezier_step)))
        sb = np.linspace(0.0, length, nb + 1)
        ev = (np.interp(sb, s_tab, self._u_tab)[:, None] ** np.arange(4.0)) @ coef
        dx, dy = ev[:, 2], ev[:, 3]
        sp = np.hypot(dx, dy)
        bh = _unwrap(np.arctan2(dy, dx))
        bk = (dx * ev[:, 5] - dy * ev[:, 4]) / np.maximum(sp, 1e-6 * chord) ** 3
        ev[-1, 0], ev[-1, 1] = gx, gy                               # exact joint
        turn = 2.0 * math.pi * round((bh[-1] - h3) / (2.0 * math.pi))  # lane heading on the Bezier's branch
        bh[-1] = h3 + turn

        # lane continuation: grid points after the goal (skip one closer than half a step)
        sl = lane.after(s_goal, extension, 0.5 * lane.step)
        ex, ey = lane.x[sl], lane.y[sl]
        ext_s = ex
        if ex.size:
            arc = lane.arc[sl]
            ext_s = (length + math.hypot(ex[0] - gx, ey[0] - gy) - arc[0]) + arc
        return Path(
            s=np.concatenate([sb, ext_s]),
            x=np.concatenate([ev[:, 0], ex]),
            y=np.concatenate([ev[:, 1], ey]),
            heading=np.concatenate([bh, lane.heading[sl] + turn]),
            curvature=np.concatenate([bk, lane.curvature[sl]]),
            bezier_length=length,
            bezier_u=self._u_tab,
            bezier_s=s_tab,
            control_points=ctrl,
        )


FRENET_SAMPLES = 32          # Bezier parameter intervals of a Frenet-frame path
MAX_FRENET_ANGLE = math.radians(60.0)  # start tangent clipped so s stays monotone along the Bezier
MAX_FRENET_START_SWING = 20.0 / 3.0    # m: the part of Q1's offset that passes the target or points away from it
                                       # has at most a 20 m goal's third as its lever. With a third of a
                                       # 40 m goal, 8 degrees between the body and the lane in a roundabout's ring
                                       # became a planned 1.5 m swing past the lane centre, which the receding horizon
                                       # then drove, off the road at the exit (docs/results.md, "Long goals through
                                       # tight curves"). Q1's lever along s stays l/3: it sets how the Bezier's
                                       # parameter runs along the path, which the speed QP's fit follows
_FRENET_U = np.linspace(0.0, 1.0, FRENET_SAMPLES + 1)
_FRENET_U.flags.writeable = False          # shared by every Frenet path (its bezier_u)
_FRENET_BASIS = np.stack([(1 - _FRENET_U) ** 3, 3 * (1 - _FRENET_U) ** 2 * _FRENET_U,
                          3 * (1 - _FRENET_U) * _FRENET_U ** 2, _FRENET_U ** 3], axis=1)  # Bernstein, (33, 4)


def frenet_bezier_path(route: Route, s_ego: float, d_ego: float, heading_rel: float, lane: LaneLine,
                       goal_distance: float, extension: float) -> Path:
    """The same cubic Bezier laid in the route's Frenet frame (s along the route, d to its left)
    and mapped to the world: Q0 = (0, d_ego), Q1 = Q0 + l/3 (cos a, sin a), Q2 = Q3 - (l/3, 0),
    Q3 = (l, d_target), with a the ego's heading relative to the route and l the goal distance;
    except that where Q1's offset would pass d_target or point away from it, that part of its
    lateral lever is at most MAX_FRENET_START_SWING: up to a 20 m goal, and for a heading that
    points at the target lane without passing it, the path starts along the ego's heading; a
    longer goal otherwise starts turned towards the lane, swinging no further than a 20 m goal would.

    On a straight road (up to a 20 m goal) this is the world-frame construction; on curves and
    inside junctions it follows the lane instead of cutting the chord (a 20 m chord across a
    10 m-radius turn would leave the road). The Frenet-to-world map makes the end tangent the lane's heading."""
    for name, val in (("s_ego", s_ego), ("d_ego", d_ego), ("heading_rel", heading_rel),
                      ("goal_distance", goal_distance), ("extension", extension)):
        if not math.isfinite(val):
            raise ValueError(f"{name} is not finite: {val}")
    if goal_distance <= 0.0:
        raise ValueError(f"goal_distance must be > 0, got {goal_distance}")
    a = max(-MAX_FRENET_ANGLE, min(MAX_FRENET_ANGLE, heading_rel))
    ell, d_t = float(goal_distance), lane.offset
    hl = ell / 3.0
    q1 = d_ego + hl * math.sin(a)                                   # Q1's offset along the ego's heading
    if not min(d_ego, d_t) <= q1 <= max(d_ego, d_t):                # ... past the target, or away from it:
        capped = d_ego + min(hl, MAX_FRENET_START_SWING) * math.sin(a)  # that part of the swing is capped
        q1 = min(max(q1, min(d_ego, d_t, capped)), max(d_ego, d_t, capped))
    ctrl = np.array([[0.0, d_ego], [hl * math.cos(a), q1], [ell - hl, d_t], [ell, d_t]])
    u = _FRENET_U
    sd = _FRENET_BASIS @ ctrl
    lane.ensure(s_ego, s_ego + ell + extension + lane.step)
    sl = lane.after(s_ego + ell, extension, 0.5 * lane.step)
    xy = np.concatenate([route.position(s_ego + sd[:, 0], sd[:, 1]), np.column_stack([lane.x[sl], lane.y[sl]])])
    dxy = np.diff(xy, axis=0)
    seg = np.hypot(dxy[:, 0], dxy[:, 1])
    s = np.concatenate([[0.0], np.cumsum(seg)])
    # heading at each point: the mean direction of its two chords (one at the ends)
    mid = np.empty_like(xy)
    mid[1:-1] = dxy[1:] + dxy[:-1]
    mid[0], mid[-1] = dxy[0], dxy[-1]
    heading = _unwrap(np.arctan2(mid[:, 1], mid[:, 0]))
    curvature = np.empty_like(heading)
    dh = np.diff(heading) / np.maximum(seg, 1e-9)
    curvature[1:-1] = 0.5 * (dh[1:] + dh[:-1])
    curvature[0], curvature[-1] = dh[0], dh[-1]
    n_b = len(u)
    return Path(s=s, x=xy[:, 0], y=xy[:, 1], heading=heading, curvature=curvature,
                bezier_length=float(s[n_b - 1]), bezier_u=u, bezier_s=s[:n_b].copy(),
                control_points=ctrl)


def bezier_path(x0: float, y0: float, yaw0: float, lane: LaneLine, s_goal: float, extension: float,
                cfg: PathConfig = PathConfig()) -> Path:
    """One-off ``BezierPathBuilder(cfg).build(...)`` (a planner keeps its builder)."""
    return BezierPathBuilder(cfg).build(x0, y0, yaw0, lane, s_goal, extension)
