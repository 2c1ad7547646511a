"""What the lane graph looks like painted on the ground: asphalt strips and lane markings.

Each line is painted once: a lane paints its right border; its left border only when no
same-direction neighbour shares it, and a centre line between two directions is painted by one
of the two lanes, in yellow.
"""

from __future__ import annotations

import numpy as np

from moddec.common.road.network import LineType, RoadNetwork
from moddec.common.sim.visuals import Marking, Surface

PAINT_STEP = 2.0  # m between painted stations


def road_paint(network: RoadNetwork) -> tuple[list[Surface], list[Marking]]:
    surfaces: list[Surface] = []
    markings: list[Marking] = []
    for lane in network.lanes:
        g = lane.geometry
        s = g.sample(PAINT_STEP)
        half = np.full_like(s, lane.width / 2)
        left, right = g.position(s, half), g.position(s, -half)
        surfaces.append(Surface(left=left, right=right))
        if lane.junction is not None and lane.right_line in (LineType.NONE,):
            continue
        if lane.right_line is not LineType.NONE:
            markings.append(Marking(points=right, kind=_kind(lane.right_line)))
        if lane.left_line is LineType.NONE or network.left_neighbour(lane.id) is not None:
            continue
        opposite = network.opposite(lane.id)
        if opposite is not None:
            if lane.id < opposite:  # the pair's first lane paints the shared centre line
                markings.append(Marking(points=left, kind=_kind(lane.left_line), color="yellow"))
        else:
            markings.append(Marking(points=left, kind=_kind(lane.left_line)))
    return surfaces, markings


def _kind(line: LineType) -> str:
    return {LineType.DASHED: "dashed", LineType.SOLID: "solid", LineType.EDGE: "edge"}[line]
