"""Ground-truth perception shared by every scripted driver (the rule-based decision module, the
demonstration experts): which cars are ahead of and behind the ego in a lane of its route.

Perception itself is out of scope; drivers read the scene's true state through these queries so
that "the car ahead in that lane" means the same thing for all of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from moddec.common.sim.scene import Scene

SEARCH_RADIUS = 100.0  # m: cars farther than this are ignored
LANE_SLACK = 0.3       # m beyond half a lane width that still counts as "in the lane"


@dataclass(frozen=True)
class Neighbour:
    slot: int
    gap: float     # bumper to bumper along the route, > 0 ahead, < 0 behind
    speed: float   # along the route


def lane_neighbours(scene: Scene, offset: float, width: float) -> tuple[Neighbour | None, Neighbour | None]:
    """Nearest car ahead and behind in the lane at lateral ``offset`` from the route lane."""
    rp = scene.route_pos
    ahead = behind = None
    for i, zp, half, v in scene.memo("perception.route_traffic", lambda: _route_traffic(scene)):
        if abs(zp.d - offset) > width / 2 + LANE_SLACK:
            continue
        gap = zp.s - rp.s
        if gap > 0 and (ahead is None or gap - half < ahead.gap):
            ahead = Neighbour(i, gap - half, v)
        elif gap <= 0 and (behind is None or gap + half > behind.gap):
            behind = Neighbour(i, gap + half, v)
    return ahead, behind


def _route_traffic(scene: Scene) -> list[tuple]:
    """The active cars within ``SEARCH_RADIUS`` that are on the route's lanes (within 5 m of their
    ends): (slot, route position, half the bumper-to-bumper length with the ego, speed along the
    route). The same for every lane a driver asks about in one tick."""
    tr, route, rp = scene.traffic, scene.route, scene.route_pos
    out = []
    for i in tr.active.nonzero()[0]:
        x, y = scene.traffic_xy[i]
        if math.hypot(x - scene.state.x, y - scene.state.y) > SEARCH_RADIUS:
            continue
        zp = route.locate(x, y, rp.index)
        if zp.s_lane < -5.0 or zp.s_lane > route.lanes[zp.index].length + 5.0:
            continue
        half = (scene.ego.model.length + tr.length[i]) / 2
        v = tr.v[i] * math.cos(float(scene.traffic_yaw[i] - route.heading(zp.s)[0]))
        out.append((int(i), zp, half, v))
    return out
