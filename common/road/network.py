"""The lane graph: the single source of truth for geometry, traffic paths, observations and metrics.

Every lane carries its centre line, width, speed limit and the types of its two border lines;
the network stores successors, predecessors, same-direction neighbours and junction membership,
and answers spatial queries (which lanes are near a point) through a coarse grid index.
"""

from __future__ import annotations

import heapq
import math
from collections import defaultdict
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from moddec.common.road.geometry import Geometry, wrap_angle

CONTINUITY_TOLERANCE_M = 0.02
"""Largest gap allowed between a lane's end and its successor's start."""
CONTINUITY_TOLERANCE_RAD = math.radians(2.0)
GRID_CELL_M = 20.0


class LineType(str, Enum):
    NONE = "none"      # inside a junction: no painted line
    DASHED = "dashed"  # may be crossed (lane change allowed)
    SOLID = "solid"    # must not be crossed
    EDGE = "edge"      # the road's outer border


class Turn(str, Enum):
    STRAIGHT = "straight"
    LEFT = "left"
    RIGHT = "right"
    U_TURN = "u_turn"
    NONE = "none"  # no junction ahead on the route


@dataclass(eq=False)
class Lane:
    id: str
    geometry: Geometry
    width: float = 3.5
    speed_limit: float = 50 / 3.6  # m/s
    left_line: LineType = LineType.DASHED
    right_line: LineType = LineType.EDGE
    junction: str | None = None
    priority: int = 0
    """At a conflict inside a junction the lane with the lower priority yields."""
    index: int = field(default=-1, init=False)
    """Dense position in the network (filled when added), used by vectorised code."""

    @property
    def length(self) -> float:
        return self.geometry.length

    def on_lane(self, s: float, d: float, margin: float = 0.0) -> bool:
        return -margin <= s <= self.length + margin and abs(d) <= self.width / 2 + margin


class RoadNetwork:
    def __init__(self, name: str = "map") -> None:
        self.name = name
        self.lanes: list[Lane] = []
        self._by_id: dict[str, Lane] = {}
        self._succ: dict[str, list[str]] = defaultdict(list)
        self._pred: dict[str, list[str]] = defaultdict(list)
        self._left: dict[str, str] = {}
        self._right: dict[str, str] = {}
        self._opposite: dict[str, str] = {}
        self._grid: dict[tuple[int, int], list[int]] | None = None

    # ---- building -----------------------------------------------------------------------------
    def add_lane(self, lane: Lane) -> Lane:
        if lane.id in self._by_id:
            raise ValueError(f"duplicate lane id {lane.id!r}")
        lane.index = len(self.lanes)
        self.lanes.append(lane)
        self._by_id[lane.id] = lane
        self._grid = None
        return lane

    def connect(self, a: str, b: str) -> None:
        """Make b a successor of a; refuses a gap or kink between them."""
        la, lb = self.lane(a), self.lane(b)
        end = la.geometry.position(la.length)
        start = lb.geometry.position(0.0)
        gap = float(np.hypot(*(end - start)))
        kink = abs(float(wrap_angle(la.geometry.heading(la.length) - lb.geometry.heading(0.0))))
        if gap > CONTINUITY_TOLERANCE_M or kink > CONTINUITY_TOLERANCE_RAD:
            raise ValueError(f"lanes {a!r} -> {b!r} do not join: gap {gap:.3f} m, kink {math.degrees(kink):.1f} deg")
        if b not in self._succ[a]:
            self._succ[a].append(b)
            self._pred[b].append(a)

    def set_neighbours(self, left: str, right: str) -> None:
        """Declare two same-direction lanes side by side (``left`` is to the left of ``right``)."""
        self._left[right] = left
        self._right[left] = right

    def set_opposite(self, a: str, b: str) -> None:
        """Declare two lanes of opposite directions sharing their left border (a two-way road)."""
        self._opposite[a] = b
        self._opposite[b] = a

    # ---- queries ------------------------------------------------------------------------------
    def lane(self, lane_id: str) -> Lane:
        try:
            return self._by_id[lane_id]
        except KeyError:
            raise KeyError(f"no lane {lane_id!r} in map {self.name!r}") from None

    def __contains__(self, lane_id: str) -> bool:
        return lane_id in self._by_id

    def successors(self, lane_id: str) -> list[str]:
        return list(self._succ.get(lane_id, ()))

    def predecessors(self, lane_id: str) -> list[str]:
        return list(self._pred.get(lane_id, ()))

    def left_neighbour(self, lane_id: str) -> str | None:
        return self._left.get(lane_id)

    def right_neighbour(self, lane_id: str) -> str | None:
        return self._right.get(lane_id)

    def opposite(self, lane_id: str) -> str | None:
        return self._opposite.get(lane_id)

    def section(self, lane_id: str) -> list[str]:
        """All same-direction lanes side by side with this one, ordered left to right."""
        left = [lane_id]
        while (n := self._left.get(left[0])) is not None:
            left.insert(0, n)
        while (n := self._right.get(left[-1])) is not None:
            left.append(n)
        return left

    def junctions(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = defaultdict(list)
        for lane in self.lanes:
            if lane.junction is not None:
                out[lane.junction].append(lane.id)
        return dict(out)

    def validate(self) -> None:
        """Checks that hold for any drivable map: no dead ends, neighbours are parallel."""
        for lane in self.lanes:
            if not self._succ.get(lane.id):
                raise ValueError(f"lane {lane.id!r} in map {self.name!r} has no successor (dead end)")
            if not self._pred.get(lane.id):
                raise ValueError(f"lane {lane.id!r} in map {self.name!r} has no predecessor")
        for right, left in self._left.items():
            lr, ll = self.lane(right), self.lane(left)
            mid = lr.geometry.position(lr.length / 2)
            s, d = ll.geometry.project(*mid)
            expected = (lr.width + ll.width) / 2
            if abs(-d - expected) > 0.05:
                raise ValueError(f"neighbours {left!r}/{right!r} are {-d:.2f} m apart, expected {expected:.2f}")

    # ---- spatial index ------------------------------------------------------------------------
    def _build_grid(self) -> dict[tuple[int, int], list[int]]:
        grid: dict[tuple[int, int], set[int]] = defaultdict(set)
        for lane in self.lanes:
            s = lane.geometry.sample(GRID_CELL_M / 4)
            margin = lane.width / 2 + 3.0
            for dd in (-margin, 0.0, margin):
                for x, y in lane.geometry.position(s, np.full_like(s, dd)):
                    grid[(int(math.floor(x / GRID_CELL_M)), int(math.floor(y / GRID_CELL_M)))].add(lane.index)
        return {k: sorted(v) for k, v in grid.items()}

    def lanes_near(self, x: float, y: float) -> list[Lane]:
        """Lanes whose surface (plus ~3 m) may contain the point; a superset, never misses one."""
        if self._grid is None:
            self._grid = self._build_grid()
        key = (int(math.floor(x / GRID_CELL_M)), int(math.floor(y / GRID_CELL_M)))
        return [self.lanes[i] for i in self._grid.get(key, ())]

    def locate(self, x: float, y: float, yaw: float | None = None) -> list[tuple[Lane, float, float]]:
        """Every lane whose surface contains the point, as (lane, s, d), best heading match first."""
        found = []
        for lane in self.lanes_near(x, y):
            s, d = lane.geometry.project(x, y)
            if lane.on_lane(s, d):
                found.append((lane, s, d))
        if yaw is not None:
            found.sort(key=lambda t: abs(float(wrap_angle(t[0].geometry.heading(t[1]) - yaw))) + 0.01 * abs(t[2]))
        return found

    def bounds(self) -> tuple[float, float, float, float]:
        pts = np.concatenate([lane.geometry.position(lane.geometry.sample(5.0)) for lane in self.lanes])
        return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())

    # ---- routing ------------------------------------------------------------------------------
    def shortest_path(self, start: str, goal: str, lane_change_cost: float = 30.0) -> list[str]:
        """Cheapest lane sequence from start to goal (Dijkstra on length; lane changes where the line
        between two neighbours is dashed, at a fixed extra cost). Lane changes are collapsed so the
        result is a chain of successors when one exists."""
        self.lane(start), self.lane(goal)
        dist = {start: 0.0}
        prev: dict[str, str] = {}
        heap = [(0.0, start)]
        while heap:
            cost, lane_id = heapq.heappop(heap)
            if lane_id == goal:
                break
            if cost > dist.get(lane_id, math.inf):
                continue
            lane = self.lane(lane_id)
            moves = [(n, lane.length) for n in self.successors(lane_id)]
            for side, line in ((self._left.get(lane_id), lane.left_line), (self._right.get(lane_id), lane.right_line)):
                if side is not None and line == LineType.DASHED:
                    moves.append((side, lane_change_cost))
            for nxt, step in moves:
                c = cost + step
                if c < dist.get(nxt, math.inf):
                    dist[nxt] = c
                    prev[nxt] = lane_id
                    heapq.heappush(heap, (c, nxt))
        if goal not in dist:
            raise ValueError(f"no route from {start!r} to {goal!r} in map {self.name!r}")
        path = [goal]
        while path[-1] != start:
            path.append(prev[path[-1]])
        path.reverse()
        # collapse lane changes: keep the lane driven after the change
        chain: list[str] = []
        for lane_id in path:
            if chain and lane_id not in self.successors(chain[-1]):
                chain.pop()
            chain.append(lane_id)
        return chain
