"""Conflict points inside junctions: where two lanes cross or merge and who gives way.

Derived from the lane graph once per map: for every pair of lanes of one junction whose centre
lines cross, or that share a successor (a merge), the lane with the lower ``priority`` yields.
Equal priorities never conflict by design of the blocks (opposite straights do not cross).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from moddec.common.road.network import RoadNetwork

SAMPLE_STEP = 0.5


@dataclass(frozen=True)
class Conflict:
    yield_lane: str
    yield_s: float       # where the yielding lane reaches the conflict point
    priority_lane: str
    priority_s: float    # where the priority lane reaches it
    stop_lane: str = ""  # where a yielding car waits: the start of its junction lane chain

    def __post_init__(self) -> None:
        if not self.stop_lane:
            object.__setattr__(self, "stop_lane", self.yield_lane)


def _segment_crossings(pa: np.ndarray, pb: np.ndarray) -> list[tuple[int, float, int, float]]:
    """Crossings of two polylines as (segment i of a, fraction, segment j of b, fraction)."""
    a0, a1 = pa[:-1], pa[1:]
    b0, b1 = pb[:-1], pb[1:]
    da = a1 - a0
    db = b1 - b0
    denom = da[:, None, 0] * db[None, :, 1] - da[:, None, 1] * db[None, :, 0]
    r = b0[None, :, :] - a0[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (r[..., 0] * db[None, :, 1] - r[..., 1] * db[None, :, 0]) / denom
        u = (r[..., 0] * da[:, None, 1] - r[..., 1] * da[:, None, 0]) / denom
    hit = (np.abs(denom) > 1e-12) & (t >= 0) & (t < 1) & (u >= 0) & (u < 1)
    return [(int(i), float(t[i, j]), int(j), float(u[i, j])) for i, j in zip(*np.nonzero(hit))]


def _entry_of(network: RoadNetwork, lane_id: str) -> str:
    """The first lane of the junction chain that leads into ``lane_id`` (its stop line)."""
    junction = network.lane(lane_id).junction
    while True:
        preds = [q for q in network.predecessors(lane_id) if network.lane(q).junction == junction]
        if len(preds) != 1 or network.lane(preds[0]).priority != network.lane(lane_id).priority:
            return lane_id
        lane_id = preds[0]


def find_conflicts(network: RoadNetwork) -> list[Conflict]:
    out: list[Conflict] = []
    for lane_ids in network.junctions().values():
        lanes = [network.lane(i) for i in lane_ids]
        samples = {}
        for lane in lanes:
            s = lane.geometry.sample(SAMPLE_STEP)
            samples[lane.id] = (s, lane.geometry.position(s))
        for ia, la in enumerate(lanes):
            for lb in lanes[ia + 1:]:
                if la.priority == lb.priority:
                    continue
                low, high = (la, lb) if la.priority < lb.priority else (lb, la)
                # merge: both lead into the same lane
                if set(network.successors(low.id)) & set(network.successors(high.id)):
                    out.append(Conflict(low.id, low.length, high.id, high.length, _entry_of(network, low.id)))
                    continue
                if set(network.predecessors(low.id)) & set(network.predecessors(high.id)):
                    continue  # a diverge: both leave one lane, they never meet again
                sl, pl = samples[low.id]
                sh, ph = samples[high.id]
                for i, t, j, u in _segment_crossings(pl, ph):
                    ys = sl[i] + t * (sl[i + 1] - sl[i])
                    ps = sh[j] + u * (sh[j + 1] - sh[j])
                    if ys < 0.5 and ps < 0.5 or ys > low.length - 0.5 and ps > high.length - 0.5:
                        continue  # touching at a shared start/end point, not a crossing
                    out.append(Conflict(low.id, ys, high.id, ps, _entry_of(network, low.id)))
    return out
