"""A route: the lane sequence one vehicle intends to drive, with route-level Frenet coordinates.

The route is what makes the *legal region* well defined: at every point it is the route lane plus
its drivable same-direction neighbours, so the observation, the outcome checks and the metrics all
read the same corridor.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from moddec.common.road.geometry import wrap_angle
from moddec.common.road.network import Lane, RoadNetwork, Turn

TURN_THRESHOLD_RAD = math.radians(30.0)


@dataclass(frozen=True, slots=True)
class RoutePosition:
    index: int      # which route lane
    s_lane: float   # along that lane
    s: float        # along the whole route
    d: float        # left of the route lane's centre line


class Route:
    def __init__(self, network: RoadNetwork, lane_ids: list[str]) -> None:
        if not lane_ids:
            raise ValueError("a route needs at least one lane")
        self.network = network
        self.lanes: list[Lane] = [network.lane(i) for i in lane_ids]
        self.lane_ids = list(lane_ids)
        self.starts = np.concatenate([[0.0], np.cumsum([lane.length for lane in self.lanes])])
        self.length = float(self.starts[-1])
        self._starts = self.starts.tolist()
        self._sections: dict[int, tuple[tuple[Lane, float], ...]] = {}
        self._legal = [self._legal_offsets(i) for i in range(len(self.lanes))]
        self._legal_array = np.array(self._legal)
        self._turns: dict[int, Turn] = {}     # route lane -> the turn of the junction it is in (fixed)

    def __len__(self) -> int:
        return len(self.lanes)

    # ---- route coordinates ------------------------------------------------------------------
    def index_at(self, s) -> np.ndarray:
        return np.minimum(np.maximum(np.searchsorted(self.starts, s, side="right") - 1, 0), len(self.lanes) - 1)

    def position(self, s, d=0.0) -> np.ndarray:
        """World points at route coordinates (vectorised; s beyond the ends extrapolates)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        d = np.broadcast_to(np.asarray(d, dtype=float), s.shape)
        idx = self.index_at(s)
        if idx.size and idx.min() == idx.max():   # the usual case (one lane): no masking
            i = int(idx[0])
            return self.lanes[i].geometry.position(s - self.starts[i], d)
        out = np.empty(s.shape + (2,))
        for i in np.unique(idx):
            m = idx == i
            out[m] = self.lanes[i].geometry.position(s[m] - self.starts[i], d[m])
        return out

    def heading(self, s) -> np.ndarray:
        return self._along(s, "heading")

    def curvature(self, s) -> np.ndarray:
        """1/m, signed (left > 0), of the route's lanes at stations s (vectorised)."""
        return self._along(s, "curvature")

    def _along(self, s, quantity: str) -> np.ndarray:
        """A lane geometry's ``quantity`` (heading, curvature) at route stations s."""
        if isinstance(s, float):   # one station (drivers ask per car): no searchsorted and masking
            i = min(max(bisect.bisect_right(self._starts, s) - 1, 0), len(self.lanes) - 1)
            return np.atleast_1d(getattr(self.lanes[i].geometry, quantity)(s - self._starts[i]))
        s = np.atleast_1d(np.asarray(s, dtype=float))
        idx = self.index_at(s)
        if idx.size and idx.min() == idx.max():
            i = int(idx[0])
            return getattr(self.lanes[i].geometry, quantity)(s - self.starts[i])
        out = np.empty(s.shape)
        for i in np.unique(idx):
            m = idx == i
            out[m] = getattr(self.lanes[i].geometry, quantity)(s[m] - self.starts[i])
        return out

    def locate(self, x: float, y: float, hint: int = 0) -> RoutePosition:
        """Project a point onto the route, searching forward and backward from route lane ``hint``."""
        i = min(max(int(hint), 0), len(self.lanes) - 1)
        best = None
        for _ in range(len(self.lanes)):
            lane = self.lanes[i]
            s, d = lane.geometry.project(x, y)
            if s > lane.length and i + 1 < len(self.lanes):
                nxt = self.lanes[i + 1].geometry.project(x, y)
                if nxt[0] >= 0.0 or abs(nxt[1]) <= abs(d):
                    i += 1
                    continue
            if s < 0.0 and i > 0 and (best is None or best[0] != i - 1):
                prv = self.lanes[i - 1].geometry.project(x, y)
                if prv[0] <= self.lanes[i - 1].length:
                    best = (i, s, d)
                    i -= 1
                    continue
            best = (i, s, d)
            break
        i, s, d = best
        return RoutePosition(i, s, float(self.starts[i] + s), d)

    def next(self, position: RoutePosition, distance: float) -> tuple[str, float]:
        """The (lane id, s on it) ``distance`` metres further along the route (clamped at its end)."""
        s = min(position.s + distance, self.length)
        i = int(self.index_at(s))
        return self.lane_ids[i], float(s - self.starts[i])

    # ---- legal region ------------------------------------------------------------------------
    def _legal_offsets(self, index: int) -> tuple[float, float]:
        """(left, right) lateral offsets of the legal region's borders from route lane ``index``:
        the outer borders of its section."""
        section = self.section_offsets(index)
        return (max(off + ln.width / 2 for ln, off in section), min(off - ln.width / 2 for ln, off in section))

    def section_offsets(self, index: int) -> tuple[tuple[Lane, float], ...]:
        """The same-direction lanes beside route lane ``index`` (itself included; none inside a
        junction) with their centre-line offsets from it, left to right (fixed: worked out once)."""
        cached = self._sections.get(index)
        if cached is None:
            cached = self._sections[index] = tuple(self._section_offsets(index))
        return cached

    def _section_offsets(self, index: int) -> list[tuple[Lane, float]]:
        lane = self.lanes[index]
        out = [(lane, 0.0)]
        if lane.junction is not None:
            return out
        net = self.network
        edge, n = lane.width / 2, net.left_neighbour(lane.id)
        while n is not None:
            ln = net.lane(n)
            out.insert(0, (ln, edge + ln.width / 2))
            edge += ln.width
            n = net.left_neighbour(n)
        edge, n = -lane.width / 2, net.right_neighbour(lane.id)
        while n is not None:
            ln = net.lane(n)
            out.append((ln, edge - ln.width / 2))
            edge -= ln.width
            n = net.right_neighbour(n)
        return out

    def lane_at(self, pos: RoutePosition) -> tuple[Lane, float]:
        """The lane of the section the point is in (nearest centre line) and its offset."""
        return min(self.section_offsets(pos.index), key=lambda lo: abs(lo[1] - pos.d))

    def legal_offsets(self, index: int) -> tuple[float, float]:
        return self._legal[index]

    def legal_offsets_at(self, s) -> np.ndarray:
        """(n, 2): the legal region's (left, right) border offsets at route stations s."""
        return self._legal_array[self.index_at(np.atleast_1d(np.asarray(s, dtype=float)))]

    def legal_edges(self, s) -> tuple[np.ndarray, np.ndarray]:
        """World points of the legal region's left and right borders at route stations s."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        offs = self.legal_offsets_at(s)
        pts = self.position(np.concatenate([s, s]), np.concatenate([offs[:, 0], offs[:, 1]]))
        return pts[: len(s)], pts[len(s):]

    def in_legal_region(self, pos: RoutePosition) -> bool:
        left, right = self._legal[pos.index]
        return right <= pos.d <= left

    # ---- junctions ---------------------------------------------------------------------------
    def next_junction(self, s: float) -> tuple[float, Turn]:
        """Distance to the next junction entry (0 inside one) and the turn taken there."""
        i = int(self.index_at(s))
        while i < len(self.lanes) and self.lanes[i].junction is None:
            i += 1
        if i >= len(self.lanes):
            return math.inf, Turn.NONE
        return max(0.0, float(self.starts[i] - s)), self._turn_from(i)

    def _turn_from(self, i: int) -> Turn:
        turn = self._turns.get(i)
        if turn is None:
            turn = self._turns[i] = self._junction_turn(i)
        return turn

    def _junction_turn(self, i: int) -> Turn:
        junction = self.lanes[i].junction
        while i > 0 and self.lanes[i - 1].junction == junction:
            i -= 1
        j = i
        while j + 1 < len(self.lanes) and self.lanes[j + 1].junction == junction:
            j += 1
        change = 0.0
        for lane in self.lanes[i:j + 1]:  # accumulate per lane so turns beyond 180 deg stay signed
            change += float(wrap_angle(lane.geometry.heading(lane.length) - lane.geometry.heading(0.0)))
        if abs(change) < TURN_THRESHOLD_RAD:
            return Turn.STRAIGHT
        if abs(change) > math.radians(150.0) and abs(wrap_angle(change)) > math.radians(150.0):
            return Turn.U_TURN
        return Turn.LEFT if wrap_angle(change) > 0 else Turn.RIGHT
