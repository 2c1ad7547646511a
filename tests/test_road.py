"""Lane-graph geometry, blocks, maps and routes."""

import math

import numpy as np
import pytest

from moddec.common.road.blocks import MapBuilder
from moddec.common.road.geometry import ArcGeometry, PolylineGeometry, StraightGeometry, wrap_angle
from moddec.common.road.maps import MAPS, build_map
from moddec.common.road.network import LineType, Turn
from moddec.common.road.route import Route

GEOMETRIES = {
    "straight": StraightGeometry((3.0, -2.0), (40.0, 25.0)),
    "arc_left": ArcGeometry((10.0, 5.0), 25.0, 0.3, 2.0),
    "arc_right": ArcGeometry((-4.0, 1.0), 12.0, 2.0, -1.5),
    "polyline": PolylineGeometry([(0, 0), (15, 2), (30, 10), (42, 25), (48, 45)]),
}


@pytest.mark.parametrize("name", GEOMETRIES)
def test_frenet_round_trip_within_a_centimetre(name):
    g = GEOMETRIES[name]
    rng = np.random.default_rng(1)
    for s, d in zip(rng.uniform(0, g.length, 200), rng.uniform(-3.5, 3.5, 200)):
        x, y = g.position(s, d)
        s2, d2 = g.project(x, y)
        assert abs(s2 - s) < 0.01 and abs(d2 - d) < 0.01, (s, d, s2, d2)


@pytest.mark.parametrize("name", GEOMETRIES)
def test_heading_is_the_direction_of_travel_and_d_is_to_the_left(name):
    g = GEOMETRIES[name]
    for s in np.linspace(0.5, g.length - 0.5, 7):
        a, b = g.position(s), g.position(s + 0.01)
        h = float(g.heading(s))
        assert abs(wrap_angle(math.atan2(b[1] - a[1], b[0] - a[0]) - h)) < 1e-2
        left = g.position(s, 1.0) - a
        assert abs(wrap_angle(math.atan2(left[1], left[0]) - (h + math.pi / 2))) < 1e-2


def test_curvature_sign_and_offset_and_reverse():
    arc = GEOMETRIES["arc_left"]
    assert float(arc.curvature(1.0)) == pytest.approx(1 / 25.0)
    assert float(GEOMETRIES["arc_right"].curvature(1.0)) == pytest.approx(-1 / 12.0)
    inner = arc.offset(2.0)  # left of a left turn: smaller radius
    assert inner.radius == pytest.approx(23.0)
    rev = arc.reversed()
    assert np.allclose(rev.position(0.0), arc.position(arc.length))
    assert abs(wrap_angle(float(rev.heading(0.0)) - float(arc.heading(arc.length)) - math.pi)) < 1e-9
    poly = GEOMETRIES["polyline"]
    off = poly.offset(-1.75)
    s, d = poly.project(*off.position(off.length / 2))
    assert d == pytest.approx(-1.75, abs=0.02)


def test_bad_geometry_is_refused():
    with pytest.raises(ValueError, match="zero length"):
        StraightGeometry((1, 1), (1, 1))
    with pytest.raises(ValueError, match="radius"):
        ArcGeometry((0, 0), 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="points"):
        PolylineGeometry([(0, 0)])


@pytest.mark.parametrize("map_name", list(MAPS))
def test_every_map_is_continuous_across_lanes_and_junctions(map_name):
    net = build_map(map_name)
    assert len(net.lanes) > 0
    for lane in net.lanes:
        end = lane.geometry.position(lane.length)
        for nxt_id in net.successors(lane.id):
            nxt = net.lane(nxt_id)
            assert np.hypot(*(end - nxt.geometry.position(0.0))) < 0.01, (lane.id, nxt_id)
            dh = wrap_angle(float(lane.geometry.heading(lane.length)) - float(nxt.geometry.heading(0.0)))
            assert abs(dh) < math.radians(1.0), (lane.id, nxt_id)
            assert lane.id in net.predecessors(nxt_id)


@pytest.mark.parametrize("town", ["town_a", "town_b"])
def test_towns_have_no_dead_ends_and_every_structure(town):
    net = build_map(town)
    net.validate()
    kinds = {j.split(":")[0] for j in net.junctions()}
    assert any(k.startswith("R") for k in kinds) and any(k.startswith("X") for k in kinds)
    assert any(type(l.geometry) is ArcGeometry and l.junction is None for l in net.lanes)  # curves
    # every lane reaches every other one (strongly connected), so random routes never get stuck
    seen, todo = {net.lanes[0].id}, [net.lanes[0].id]
    while todo:
        for n in net.successors(todo.pop()):
            if n not in seen:
                seen.add(n)
                todo.append(n)
    assert len(seen) == len(net.lanes)


def test_towns_differ():
    a, b = build_map("town_a"), build_map("town_b")
    assert {l.id for l in a.lanes} != {l.id for l in b.lanes}
    assert a.bounds() != b.bounds()


def test_neighbours_opposites_and_line_types_on_a_two_lane_road():
    net = build_map("following_two_lane")
    assert net.left_neighbour("road:f1.0") == "road:f0.0"
    assert net.right_neighbour("road:f0.0") == "road:f1.0"
    assert net.left_neighbour("road:f0.0") is None  # the other direction is not a neighbour
    assert net.opposite("road:f0.0") == "road:b0.2"
    assert net.section("road:f1.1") == ["road:f0.1", "road:f1.1"]
    f0, f1 = net.lane("road:f0.0"), net.lane("road:f1.0")
    assert f0.left_line is LineType.SOLID and f0.right_line is LineType.DASHED
    assert f1.right_line is LineType.EDGE
    s, d = f0.geometry.project(*f1.geometry.position(30.0))
    assert d == pytest.approx(-3.5, abs=1e-6)


def test_crossroad_connectors_and_priorities():
    net = build_map("crossroad")
    succ = set(net.successors("arm270:b0"))
    assert succ == {"X:270_0>0_0", "X:270_0>90_0", "X:270_0>180_0"}
    right, left = net.lane("X:270_0>0_0"), net.lane("X:270_0>180_0")
    assert right.junction == left.junction == "X"
    assert net.lane("X:180_0>0_0").priority > right.priority  # the major road has priority
    assert net.lane("X:90_0>270_0").priority > left.priority  # left turns yield to oncoming traffic


def test_route_turns_and_junction_distance():
    net = build_map("crossroad")
    for goal, turn in (("arm0:f0", Turn.RIGHT), ("arm90:f0", Turn.STRAIGHT), ("arm180:f0", Turn.LEFT)):
        route = Route(net, net.shortest_path("arm270:b0", goal))
        dist, t = route.next_junction(10.0)
        assert t is turn
        assert dist == pytest.approx(net.lane("arm270:b0").length - 10.0)
        assert route.next_junction(route.length - 1.0) == (math.inf, Turn.NONE)
    rb = build_map("roundabout")
    through = Route(rb, rb.shortest_path("arm0:b0", "arm180:f0"))
    assert through.next_junction(0.0)[1] is Turn.STRAIGHT
    three_quarters = Route(rb, rb.shortest_path("arm270:b0", "arm180:f0"))
    assert three_quarters.next_junction(0.0)[1] is Turn.LEFT


def test_route_next_position_and_projection():
    net = build_map("following_single")
    route = Route(net, net.shortest_path("road:f0.0", "road:f0.2"))
    pos = route.locate(*route.position(150.0, 1.0)[0])
    assert pos.s == pytest.approx(150.0, abs=0.01) and pos.d == pytest.approx(1.0, abs=0.01)
    lane, s = route.next(pos, 100.0)  # 200 m straight, then the bend
    assert lane == "road:f0.1" and s == pytest.approx(50.0, abs=0.01)
    far = route.locate(*route.position(300.0)[0], hint=0)
    assert far.index == 1 and far.s == pytest.approx(300.0, abs=0.01)
    assert route.next(pos, 1e6) == ("road:f0.2", pytest.approx(200.0))


def test_legal_region_spans_same_direction_lanes():
    net = build_map("three_lane")
    route = Route(net, net.shortest_path("road:f1.0", "road:f1.2"))
    assert route.legal_offsets(0) == pytest.approx((1.75 + 3.5, -1.75 - 3.5))
    left, right = route.legal_edges(np.array([50.0]))
    assert np.allclose(left[0], (50.0, -1.75 + 1.75 + 0.0), atol=1e-6)  # the centre line at y = 0
    assert np.allclose(right[0], (50.0, -3 * 3.5), atol=1e-6)           # the outer edge
    single = build_map("following_single")
    r = Route(single, ["road:f0.0"])
    assert r.legal_offsets(0) == pytest.approx((1.75, -1.75))


def test_route_search_uses_lane_changes_and_reports_missing_routes():
    net = build_map("three_lane")
    path = net.shortest_path("road:f2.0", "road:f0.2")
    # lane changes are collapsed into the lane driven after them: a chain of successors
    assert path[0] in net.section("road:f2.0") and path[-1] == "road:f0.2"
    assert all(b in net.successors(a) for a, b in zip(path, path[1:]))
    with pytest.raises(ValueError, match="no route"):
        net.shortest_path("road:f0.0", "road:b0.0")
    with pytest.raises(KeyError, match="no lane"):
        net.shortest_path("nope", "road:f0.0")


def test_locate_finds_the_lanes_under_a_point():
    net = build_map("town_a")
    lane = net.lane("x1_r:f0")
    x, y = lane.geometry.position(40.0, 0.5)
    hits = net.locate(x, y, yaw=float(lane.geometry.heading(40.0)))
    assert hits[0][0].id == "x1_r:f0" and hits[0][1] == pytest.approx(40.0, abs=1e-6)
    assert net.locate(x, y + 50.0) == []


def test_builder_refuses_bad_layouts():
    b = MapBuilder("bad")
    b.crossroad("A", (0, 0))
    b.crossroad("B", (100, 7))
    with pytest.raises(ValueError, match="not aligned"):
        b.road("r", "A.0", "B.180")
    with pytest.raises(ValueError, match="sockets without a road"):
        b.build()
    with pytest.raises(KeyError, match="unknown map"):
        build_map("atlantis")


@pytest.mark.parametrize("ends", ["natural", "clamped", "one clamped"])
def test_the_lane_spline_is_scipys_cubic_spline(ends):
    from scipy.interpolate import CubicSpline

    from moddec.common.road.spline import CubicSpline2D

    rng = np.random.default_rng(len(ends))
    x = np.concatenate([[0.0], np.cumsum(rng.uniform(0.5, 4.0, 30))])
    y = rng.normal(size=(31, 2)) * 5
    a, b = np.array([0.8, 0.6]), np.array([0.0, -1.0])
    mine, bc = {"natural": (CubicSpline2D(x, y), "natural"),
                "clamped": (CubicSpline2D(x, y, a, b), ((1, a), (1, b))),
                "one clamped": (CubicSpline2D(x, y, None, b), ((2, np.zeros(2)), (1, b)))}[ends]
    ref = CubicSpline(x, y, bc_type=bc)
    q = np.linspace(-2.0, x[-1] + 2.0, 1001)   # beyond the ends too: both continue the end pieces
    for nu in (0, 1, 2):
        assert np.allclose(mine(q, nu), ref(q, nu), atol=1e-9, rtol=0)
    assert mine(3.7).shape == (2,) and np.allclose(mine(3.7), ref(3.7), atol=1e-12)


@pytest.mark.parametrize("map_name", ["crossroad", "roundabout", "town_a"])
def test_one_station_heading_and_the_cached_sections_equal_the_vectorised_route(map_name):
    """``Route.heading`` of one float (the drivers' per-car question) takes a short path; it must
    give the same bits as the vectorised one at every station, lane joints and both ends included,
    and the once-computed sections must equal a fresh computation."""
    net = build_map(map_name)
    lanes = [ln for ln in net.lanes if ln.junction is None]
    lane_ids = [lanes[0].id]
    while len(lane_ids) < 8 and (nxt := sorted(net.successors(lane_ids[-1]))):
        lane_ids.append(nxt[0])
    route = Route(net, lane_ids)
    stations = np.concatenate([np.linspace(-5.0, route.length + 5.0, 2001), route.starts])
    for s in stations:
        assert route.heading(float(s)).tobytes() == route.heading(np.array([s])).tobytes(), s
    for i in range(len(route)):
        assert route.section_offsets(i) == tuple(route._section_offsets(i))
        assert route.section_offsets(i) is route.section_offsets(i)
