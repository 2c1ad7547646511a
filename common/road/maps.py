"""The maps moddec drives on: one small map per scenario family and two towns.

Towns are assembled from blocks (crossroads, a roundabout, curves, straights) so that Empty Town
visits every road structure; ``town_b`` is laid out differently on purpose, for the paper's
"trained in one town, works in another" check.
"""

from __future__ import annotations

from collections.abc import Callable

from moddec.common.road.blocks import MapBuilder
from moddec.common.road.network import RoadNetwork

ARM = 120.0  # length of the open roads around a single junction, m


def following_single() -> RoadNetwork:
    """A two-way single-lane road: 200 m, a U-bend of radius 40 m, 200 m back (the paper's route
    turns 180 degrees)."""
    b = MapBuilder("following_single")
    b.free_road("road", (0.0, 0.0), 0.0, [("straight", 200.0), ("arc", 40.0, 180.0), ("straight", 200.0)])
    return b.build(allow_dead_ends=True)


def following_two_lane() -> RoadNetwork:
    """A four-lane dual carriageway (two lanes each way) with a gentle curve."""
    b = MapBuilder("following_two_lane")
    b.free_road("road", (0.0, 0.0), 0.0, [("straight", 250.0), ("arc", 150.0, 30.0), ("straight", 200.0)], lanes=2)
    return b.build(allow_dead_ends=True)


def crossroad() -> RoadNetwork:
    """One four-way crossing; the east-west road has priority."""
    b = MapBuilder("crossroad")
    b.crossroad("X", (0.0, 0.0), major=(0, 180))
    for deg in (0, 90, 180, 270):
        b.dead_end(f"arm{deg}", f"X.{deg}", ARM)
    return b.build(allow_dead_ends=True)


def roundabout() -> RoadNetwork:
    """One four-arm single-lane roundabout."""
    b = MapBuilder("roundabout")
    b.roundabout("R", (0.0, 0.0), radius=20.0)
    for deg in (0, 90, 180, 270):
        b.dead_end(f"arm{deg}", f"R.{deg}", ARM)
    return b.build(allow_dead_ends=True)


def three_lane() -> RoadNetwork:
    """A one-way three-lane road (slow, medium, fast lanes) for overtaking, with the oncoming
    carriageway beside it."""
    b = MapBuilder("three_lane", speed_limit=60 / 3.6)
    b.free_road("road", (0.0, 0.0), 0.0, [("straight", 300.0), ("arc", 300.0, 20.0), ("straight", 200.0)],
                lanes=3, lanes_back=3)
    return b.build(allow_dead_ends=True)


def town_a() -> RoadNetwork:
    """Empty Town: a crossing, a T-junction, a roundabout, a corner curve and U-bends, every arm connected."""
    b = MapBuilder("town_a")
    b.crossroad("X1", (0.0, 0.0))
    b.crossroad("X2", (0.0, 220.0), arms=(0, 180, 270), major=(0, 180))  # a T-junction
    b.roundabout("R", (240.0, 0.0), arms=(90, 180, 270))
    b.road("x1_r", "X1.0", "R.180")
    b.road("x1_x2", "X1.90", "X2.270")
    b.road("x2_r", "X2.0", "R.90")           # corner curve
    b.road("x1_r_south", "X1.270", "R.270")  # U below
    b.road("x1_x2_west", "X1.180", "X2.180")  # U to the west
    return b.build()


def town_b() -> RoadNetwork:
    """A second, different town: a four-arm roundabout in the middle, two T-junctions, long corner curves."""
    b = MapBuilder("town_b")
    b.roundabout("R", (0.0, 0.0), radius=16.0)
    b.crossroad("X1", (-260.0, 0.0), arms=(0, 90, 270), major=(90, 270))
    b.crossroad("X2", (0.0, 300.0), arms=(0, 180, 270), major=(0, 180))
    b.road("r_x1", "R.180", "X1.0")
    b.road("r_x2", "R.90", "X2.270")
    b.road("x1_x2", "X1.90", "X2.180")        # corner curve
    b.road("x1_r_south", "X1.270", "R.270")   # corner curve
    b.road("r_x2_east", "R.0", "X2.0")        # U to the east
    return b.build()


MAPS: dict[str, Callable[[], RoadNetwork]] = {
    "following_single": following_single,
    "following_two_lane": following_two_lane,
    "crossroad": crossroad,
    "roundabout": roundabout,
    "three_lane": three_lane,
    "town_a": town_a,
    "town_b": town_b,
}


def build_map(name: str) -> RoadNetwork:
    try:
        return MAPS[name]()
    except KeyError:
        raise KeyError(f"unknown map {name!r}; valid: {', '.join(MAPS)}") from None
