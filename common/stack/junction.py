"""The conflict points ahead on the ego's route with the priority traffic approaching them: what
the rule-based module's gap acceptance and the safety masks' junction check both read."""

from __future__ import annotations

import math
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


def conflicts_ahead(scene, lookahead: float, behind: float = 0.5, signalled: bool = False) -> list[ConflictAhead]:
    """Every conflict the ego's route yields at, whose stop line is at most ``lookahead`` m ahead
    and at most ``behind`` m behind (further past it the ego is committed), with cars approaching it
    (with ``signalled`` only those whose indicators say they take the priority lane). Worked out
    once per state of the scene (``Scene.memo``): the masks, the observation and the rule-based
    module ask the same question several times a tick. The list and its arrays are shared: read only."""
    return scene.memo(f"junction.conflicts_ahead:{lookahead}:{behind}:{signalled}",
                      lambda: _conflicts_ahead(scene, lookahead, behind, signalled))


def _conflicts_ahead(scene, lookahead: float, behind: float, signalled: bool) -> list[ConflictAhead]:
    route, rp, tr = scene.route, scene.route_pos, scene.traffic
    out = []
    for k, occurs, yield_idx, stop_idx in scene.route_conflicts():
        if not any(rp.index <= i < rp.index + ROUTE_LANES_AHEAD for i in occurs):
            continue
        to_stop = route.starts[stop_idx] - rp.s
        if to_stop > lookahead or to_stop < -behind:
            continue
        slots, dists = scene.memo(f"traffic.approach_distances:{k}:{signalled}", lambda: tr.approach_distances(
            k, signalled, scene.memo("traffic.lane_positions", tr.lane_positions)))
        if len(slots) == 0:
            continue
        c = tr.conflicts[k]
        out.append(ConflictAhead(k, to_stop, route.starts[yield_idx] + c.yield_s - rp.s,
                                 math.isclose(c.yield_s, route.lanes[yield_idx].length), slots, dists))
    return out
