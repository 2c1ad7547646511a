"""The conflict points ahead on the ego's route with the priority traffic approaching them: what
the rule-based module's gap acceptance and the safety masks' junction check both read."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

ROUTE_LANES_AHEAD = 6   # conflicts are looked for on this many route lanes from the ego's
JUNCTION_SLACK = 1.0   # m past the stop line (the ego's centre) that a yielding stop may end; the conflict point is further


@dataclass(frozen=True)
class ConflictAhead:
    k: int               # index into the traffic's conflicts
    to_stop: float       # m from the ego to the stop line where a yielding car waits (< 0: past it)
    to_point: float      # m from the ego to the conflict point
    merge: bool          # the lanes merge at the point (else they cross)
    slots: np.ndarray    # priority cars approaching the point ...
    dists: np.ndarray    # ... and their distances to it (m, negative once past)


def conflicts_ahead(scene, lookahead: float, behind: float = 0.5, signalled: bool = False) -> Iterator[ConflictAhead]:
    """Every conflict the ego's route yields at, whose stop line is at most ``lookahead`` m ahead
    and at most ``behind`` m behind (further past it the ego is committed), with cars approaching it
    (with ``signalled`` only those whose indicators say they take the priority lane)."""
    route, rp, tr = scene.route, scene.route_pos, scene.traffic
    for k, c in enumerate(tr.conflicts):
        if c.yield_lane not in route.lane_ids[rp.index:rp.index + ROUTE_LANES_AHEAD] or c.stop_lane not in route.lane_ids:
            continue
        yield_idx = route.lane_ids.index(c.yield_lane)
        to_stop = route.starts[route.lane_ids.index(c.stop_lane)] - rp.s
        if to_stop > lookahead or to_stop < -behind:
            continue
        slots, dists = tr.approach_distances(k, signalled)
        if len(slots) == 0:
            continue
        yield ConflictAhead(k, to_stop, route.starts[yield_idx] + c.yield_s - rp.s,
                            math.isclose(c.yield_s, route.lanes[yield_idx].length), slots, dists)
