"""Zombie traffic on the real lane graph: speed keeping, car following, yielding, the pool, bad input.

Everything runs ``Traffic`` directly on ``build_map`` networks (or a map built with ``MapBuilder``),
except the tests marked "through Scene", which run the real PyBullet scene with the ego braking.
"""

import math

import numpy as np
import pytest

from moddec.common.road.blocks import MapBuilder
from moddec.common.road.maps import build_map
from moddec.common.scenarios import ZombieGroup, get_scenario
from moddec.common.sim.outcome import boxes_overlap
from moddec.common.sim.scene import Scene
from moddec.common.sim.traffic import IDMParams, OccupancyEntry, Traffic

DT = 0.05
KMH = 1 / 3.6
SINGLE = ["road:f0.0", "road:f0.1", "road:f0.2"]  # 200 m straight, 131 m arc (U-bend), 200 m straight


def lane_start(network, path, lane_id):
    """Path s where ``lane_id`` starts on ``path``."""
    return sum(network.lane(x).length for x in path[: path.index(lane_id)])


def overlapping_pairs(traffic, inflate=1.0):
    """Pairs of active zombies whose boxes overlap (the outcome module's separating-axis test)."""
    xy, yaw = traffic.poses()
    act = np.flatnonzero(traffic.active)
    out = []
    for n, a in enumerate(act[:-1]):
        o = act[n + 1:]
        hit = boxes_overlap((xy[a, 0], xy[a, 1], yaw[a], traffic.length[a], traffic.width[a]),
                            xy[o, 0], xy[o, 1], yaw[o], traffic.length[o], traffic.width[o], inflate=inflate)
        out += [(int(a), int(b)) for b in o[hit]]
    return out


def bumper_gap(traffic, leader, follower, leader_offset=0.0):
    """Bumper-to-bumper distance along the follower's path (``leader_offset``: where the leader's
    path starts on the follower's path)."""
    return (leader_offset + traffic.s[leader] - traffic.s[follower]
            - 0.5 * (traffic.length[leader] + traffic.length[follower]))


# ---- speed keeping on free road ------------------------------------------------------------------
FREE_PATHS = {
    "single_u_bend": ("following_single", SINGLE),
    "two_lane_curve": ("following_two_lane", ["road:f1.0", "road:f1.1", "road:f1.2"]),
    "three_lane_curve": ("three_lane", ["road:f2.0", "road:f2.1", "road:f2.2"]),
    # crossroad, T-junction and roundabout connectors, ring arcs, corner curves: many lane boundaries
    "town_a_tour": ("town_a", None),
}


def free_path(name):
    map_name, path = FREE_PATHS[name]
    net = build_map(map_name)
    if path is None:
        path = net.shortest_path("x1_x2:f0", "x2_r:f0.2")
        path += net.shortest_path(path[-1], "x1_r:b0")[1:]
    return net, path


@pytest.mark.parametrize("name", FREE_PATHS)
def test_a_car_spawned_at_target_speed_holds_it_everywhere(name):
    """Measured from the world poses (not the internal v), so the path tables' resampling across arcs
    and lane boundaries is part of what is checked."""
    net, path = free_path(name)
    total = sum(net.lane(x).length for x in path)
    assert len(path) >= 3 and total > 300
    t = Traffic(net, 2)
    i = t.spawn(path, 0.0, 40 * KMH, 40 * KMH)
    xy0, _ = t.poses()
    speeds = []
    while t.active[i] and t.s[i] < total - 2.0:
        t.step(DT)
        xy, _ = t.poses()
        speeds.append(np.hypot(*(xy[i] - xy0[i])) / DT / KMH)
        xy0 = xy
    speeds = np.array(speeds[:-1])  # the last tick may stop at the despawn point
    assert len(speeds) * DT > 0.9 * total / (40 * KMH)
    assert np.all(np.abs(speeds - 40.0) < 1.0), (speeds.min(), speeds.max())


def test_a_car_from_10_kmh_reaches_and_holds_its_target_within_1_kmh():
    net, path = free_path("town_a_tour")
    t = Traffic(net, 1)
    i = t.spawn(path, 0.0, 10 * KMH, 50 * KMH)
    xy0, _ = t.poses()
    k = 0
    while t.active[i] and t.s[i] < t.path_len[i] - 2.0:
        t.step(DT)
        k += 1
        xy, _ = t.poses()
        world = np.hypot(*(xy[i] - xy0[i])) / DT / KMH
        xy0 = xy
        if k * DT >= 30.0:
            assert abs(t.v[i] / KMH - 50.0) < 1.0, (k * DT, t.v[i] / KMH)
            assert abs(world - 50.0) < 1.0, (k * DT, world)
    assert k * DT > 40.0  # at least 10 s of checks after the first 30


# ---- car following ---------------------------------------------------------------------------------
def test_a_queue_behind_a_leader_braking_hard_to_a_stop_never_touches():
    net = build_map("following_single")
    t = Traffic(net, 6)
    cars = [t.spawn(SINGLE, 120.0 - 14.0 * k, 50 * KMH, 50 * KMH) for k in range(5)]
    min_gap = math.inf
    for k in range(int(30 / DT)):
        if k == int(4 / DT):
            t.v_target[cars[0]] = 0.0  # the leader brakes as hard as the model allows
        t.step(DT, ())
        gaps = [bumper_gap(t, a, b) for a, b in zip(cars, cars[1:])]
        min_gap = min(min_gap, *gaps)
        assert min(gaps) > 0.0, (k * DT, gaps)
        assert not overlapping_pairs(t), k * DT
    # the whole queue came to rest (a target of 0 leaves IDM creeping at ~0.1 m/s, see the report)
    assert np.all(t.v[cars] < 0.2), t.v[cars]
    assert min_gap > 0.5                        # and nobody needed the last-resort cap to get there
    gaps = [bumper_gap(t, a, b) for a, b in zip(cars, cars[1:])]
    assert all(g >= IDMParams().min_gap - 0.3 for g in gaps), gaps


def test_a_leader_on_the_next_lane_segment_is_seen_and_not_hit():
    """The leader's path starts on the follower's second lane: it is found through the lane offsets."""
    net = build_map("following_single")
    t = Traffic(net, 2)
    lead = t.spawn(SINGLE[1:], 5.0, 0.0, 0.1 * KMH)    # all but stopped at the start of the arc
    foll = t.spawn(SINGLE, 100.0, 50 * KMH, 50 * KMH)
    offset = lane_start(net, SINGLE, SINGLE[1])
    for _ in range(int(25 / DT)):
        t.step(DT)
        assert bumper_gap(t, lead, foll, offset) > 0.0
        assert not overlapping_pairs(t)
    assert t.v[foll] < 0.1
    assert 1.5 < bumper_gap(t, lead, foll, offset) < 4.0  # stopped at about the standstill gap


def test_a_fast_car_closing_on_a_slow_car_far_ahead_settles_behind_it():
    net = build_map("following_single")
    t = Traffic(net, 2)
    slow = t.spawn(SINGLE, 130.0, 15 * KMH, 15 * KMH)
    fast = t.spawn(SINGLE, 5.0, 60 * KMH, 60 * KMH)
    hardest = 0.0
    for _ in range(int(40 / DT)):
        t.step(DT)
        hardest = min(hardest, t.a[fast])
        assert bumper_gap(t, slow, fast) > 0.0
        assert not overlapping_pairs(t)
    assert -4.0 < hardest < -0.5  # it saw the slow car from afar and braked early, not in a panic
    assert abs(t.v[fast] - t.v[slow]) < 0.5 * KMH            # following at the leader's speed
    assert bumper_gap(t, slow, fast) < 20.0                   # close behind, not hanging back


@pytest.mark.parametrize("ego_lane", [0, 1])
def test_a_stopped_ego_in_the_lane_is_a_leader(ego_lane):
    """The ego given as an OccupancyEntry, on the follower's lane or on the next lane of its path."""
    net = build_map("following_single")
    t = Traffic(net, 1)
    foll = t.spawn(SINGLE, 20.0, 50 * KMH, 50 * KMH)
    ego = OccupancyEntry(net.lane(SINGLE[ego_lane]).index, 150.0 if ego_lane == 0 else 10.0, 0.0, 4.7)
    ego_s = lane_start(net, SINGLE, SINGLE[ego_lane]) + ego.s
    for _ in range(int(25 / DT)):
        t.step(DT, [ego])
        gap = ego_s - t.s[foll] - 0.5 * (t.length[foll] + ego.length)
        assert gap > 0.0
    assert t.v[foll] < 0.1 and 1.5 < gap < 4.0


def test_through_scene_a_zombie_behind_the_braking_ego_stops_without_collision():
    cfg = get_scenario("single_lane_following").model_copy(update={
        "ego_start_s": 60.0, "ego_start_speed": 40.0, "stall_time": 100.0,
        "zombies": (ZombieGroup(path=("road:f0.0", "road:f0.2"), count=1, first_s=15.0,
                                start_speed=50.0, speed=50.0, speed_std=0.0),)})
    scene = Scene(cfg, visuals=False)
    try:
        scene.reset(3)
        m = scene.ego.model
        for _ in range(int(15 / DT)):
            report = scene.step((0.0, -1.0))
            assert report.termination is None
            z = scene.traffic
            xy, _ = z.poses()
            ego_rear = scene.route.locate(scene.state.x, scene.state.y).s - m.length / 2
            zombie_front = scene.route.locate(*xy[0]).s + z.length[0] / 2
            assert ego_rear - zombie_front > 0.0
        assert scene.state.speed < 0.1 and z.v[0] < 0.1 and z.active[0]
        assert 1.0 < ego_rear - zombie_front < 5.0
    finally:
        scene.close()


# ---- yielding ----------------------------------------------------------------------------------------
def test_roundabout_entry_waits_for_the_ring_car_then_enters_behind_it():
    net = build_map("roundabout")
    enter = net.shortest_path("arm0:b0", "arm90:f0")    # enters at 0 deg, leaves at 90
    ring = net.shortest_path("arm270:b0", "arm90:f0")   # already on the ring when it passes 0 deg
    assert "R:ring7" in ring and "R:ring7" not in enter
    stop_line = lane_start(net, enter, "R:in0.0")
    merge_enter = lane_start(net, enter, "R:ring0")
    merge_ring = lane_start(net, ring, "R:ring0")
    t = Traffic(net, 2)
    e = t.spawn(enter, stop_line - 15.0, 25 * KMH, 25 * KMH)
    r = t.spawn(ring, merge_ring - 20.0, 12 * KMH, 12 * KMH)  # inside the entry's acceptance window
    waited = ring_passed_at = entered_at = None
    for k in range(int(30 / DT)):
        t.step(DT)
        front = t.s[e] + t.length[e] / 2
        if ring_passed_at is None:
            assert front <= stop_line, "entered while the ring car was approaching"
            if t.v[e] < 0.05:
                waited = k
            if t.s[r] > merge_ring:
                ring_passed_at = k
        if entered_at is None and t.s[e] > merge_enter:
            entered_at = k
        assert not overlapping_pairs(t)
    assert waited is not None, "the entering car never stopped"
    assert ring_passed_at is not None and entered_at is not None and entered_at > ring_passed_at
    assert (entered_at - ring_passed_at) * DT < 10.0  # it went once the ring was clear
    # once both are on the ring the entering car follows the other
    assert bumper_gap(t, r, e, merge_enter - merge_ring) > 0.0


def crossroad(major):
    b = MapBuilder("crossroad_test")
    b.crossroad("X", (0.0, 0.0), major=major)
    for deg in (0, 90, 180, 270):
        b.dead_end(f"arm{deg}", f"X.{deg}", 120.0)
    return b.build(allow_dead_ends=True)


@pytest.mark.parametrize("major", [(0, 180), (90, 270)])
def test_crossroad_minor_road_car_yields_to_the_major_road_car(major):
    """Two straight-on cars that would meet in the middle; which one waits follows ``major``."""
    net = crossroad(major)
    east_west = net.shortest_path("arm0:b0", "arm180:f0")
    north_south = net.shortest_path("arm90:b0", "arm270:f0")
    t = Traffic(net, 2)
    ew = t.spawn(east_west, 0.0, 40 * KMH, 40 * KMH)
    ns = t.spawn(north_south, 0.0, 40 * KMH, 40 * KMH)
    prio, minor = (ew, ns) if major == (0, 180) else (ns, ew)
    t.s[prio], t.s[minor] = 70.0, 90.0  # the minor car is nearer the crossing and would be first
    prio_path = east_west if prio == ew else north_south
    # the middle of the junction, on the priority car's path
    prio_connector = prio_path[1]
    crossing = lane_start(net, prio_path, prio_connector) + net.lane(prio_connector).length / 2
    v_prio, v_minor = [], []
    minor_entered = None
    for k in range(int(20 / DT)):
        t.step(DT)
        v_prio.append(t.v[prio])
        v_minor.append(t.v[minor])
        if minor_entered is None and t.s[minor] + t.length[minor] / 2 > 120.0:
            minor_entered = k
            assert t.s[prio] > crossing, "the minor car entered before the major car had crossed"
        assert not overlapping_pairs(t)
    assert min(v_prio) > 39 * KMH                # the major car never slowed down
    assert min(v_minor) < 1 * KMH                # the minor car (all but) stopped at its line
    assert minor_entered is not None             # and went on afterwards


def test_a_car_that_cannot_stop_before_its_stop_line_goes_on_and_the_major_car_lets_it():
    net = build_map("crossroad")  # east-west is the major road
    minor_path = net.shortest_path("arm90:b0", "arm270:f0")
    major_path = net.shortest_path("arm0:b0", "arm180:f0")
    p = IDMParams()
    t = Traffic(net, 2)
    # 40 km/h with its front 4 m before the stop point: it needs 7.7 m to stop at the hardest braking
    minor = t.spawn(minor_path, 120.0 - p.stop_margin - 4.0 - 2.25, 40 * KMH, 40 * KMH)
    # the major car is well inside the acceptance window (the conflict is blocked)
    major = t.spawn(major_path, 120.0 - 10.0, 40 * KMH, 40 * KMH)
    v_minor, v_major = [], []
    for _ in range(int(8 / DT)):
        t.step(DT)
        v_minor.append(t.v[minor])
        v_major.append(t.v[major])
        assert not overlapping_pairs(t)
    assert min(v_minor) > 39 * KMH                 # committed: it never braked
    assert t.s[minor] > 120.0 + 19.0               # and is through the junction
    assert min(v_major) < 38 * KMH                 # the major car slowed for the car in the junction


def test_the_same_car_further_back_stops_at_its_stop_line_instead():
    net = build_map("crossroad")
    minor_path = net.shortest_path("arm90:b0", "arm270:f0")
    major_path = net.shortest_path("arm0:b0", "arm180:f0")
    t = Traffic(net, 2)
    minor = t.spawn(minor_path, 120.0 - 1.0 - 15.0 - 2.25, 40 * KMH, 40 * KMH)  # 15 m: it can stop
    major = t.spawn(major_path, 120.0 - 25.0, 30 * KMH, 30 * KMH)
    crossing = 120.0 + net.lane(major_path[1]).length / 2
    v_minor, v_major = [], []
    for _ in range(int(12 / DT)):
        t.step(DT)
        v_minor.append(t.v[minor])
        v_major.append(t.v[major])
        if t.s[major] < crossing:
            assert t.s[minor] + t.length[minor] / 2 <= 120.0
    assert min(v_minor) < 0.05 and min(v_major) > 29 * KMH
    assert t.s[minor] > 120.0 + 19.0  # and crossed once the major car was through


@pytest.mark.slow
@pytest.mark.parametrize("speed, least", [(26.0, (3, 3)), (42.0, (3, 3))])
def test_through_scene_crossroad_turn_left_traffic_keeps_flowing_on_both_streams(speed, least):
    """60 s of the scenario's continuous traffic (the ego waits at its stop line): no deadlock, no two
    zombies ever overlap, and cars keep crossing the junction on both streams (each spawns with a
    5-13 s headway at its speed, so 60 s sees a handful of cars per stream)."""
    cfg = get_scenario(f"crossroad_turn_left@{speed:g}").model_copy(update={"time_limit": 60.0, "stall_time": 100.0})
    scene = Scene(cfg, visuals=False)
    junction_exit = 120.0 + 19.0  # both streams: a 120 m arm, then a 19 m straight connector
    try:
        for seed in (0, 1):
            scene.reset(seed)
            t = scene.traffic
            crossed = [0, 0]
            while True:
                before, was_active = t.s.copy(), t.active.copy()
                report = scene.step((0.0, -1.0))
                for i in np.flatnonzero(was_active & ~t.active):
                    assert t.s[i] >= t.path_len[i] - 0.5  # left at the end of its path, not elsewhere
                for i in np.flatnonzero(was_active & t.active & (before <= junction_exit) & (t.s > junction_exit)):
                    crossed[scene.zombie_group(i)] += 1
                assert not overlapping_pairs(t), scene.time
                if report.termination is not None:
                    break
            assert report.termination.value == "timeout"
            assert crossed[0] >= least[0] and crossed[1] >= least[1], (seed, crossed)
    finally:
        scene.close()


# ---- the pool and bad input ---------------------------------------------------------------------------
def test_a_car_despawns_at_the_end_of_its_path_and_its_slot_is_reused():
    net = build_map("following_single")
    t = Traffic(net, 1)
    total = sum(net.lane(x).length for x in SINGLE)
    i = t.spawn(SINGLE, total - 20.0, 36 * KMH, 36 * KMH)
    ticks = 0
    while t.active[i]:
        t.step(DT)
        ticks += 1
        assert ticks < 100
    assert 1.7 < ticks * DT < 2.3        # 20 m at 10 m/s
    assert t.s[i] >= total - 0.5
    assert t.spawn(SINGLE, 0.0, 0.0, 10.0) == i and t.active[i] and t.s[i] == 0.0


def test_the_pool_refuses_cars_when_full_and_accepts_them_after_a_despawn():
    net = build_map("following_single")
    t = Traffic(net, 3)
    slots = [t.spawn(SINGLE, 10.0 + 20 * k, 5.0, 10.0) for k in range(3)]
    assert sorted(slots) == [0, 1, 2]
    assert t.spawn(SINGLE, 100.0, 5.0, 10.0) == -1
    assert t.active.sum() == 3
    t.despawn(slots[1])
    assert t.spawn(SINGLE, 100.0, 5.0, 10.0) == slots[1]
    t.clear()
    assert not t.active.any()
    t.step(DT)  # an empty pool steps without error


def test_bad_paths_are_refused_with_a_clear_message():
    net = build_map("following_single")
    t = Traffic(net, 2)
    with pytest.raises(ValueError, match=r"'road:f0\.2' does not follow 'road:f0\.0'"):
        t.spawn(["road:f0.0", "road:f0.2"], 0.0, 5.0, 10.0)
    with pytest.raises(ValueError, match="does not follow"):
        t.spawn(["road:f0.0", "road:b0.1"], 0.0, 5.0, 10.0)
    total = sum(net.lane(x).length for x in SINGLE)
    for s in (-1.0, total, total + 5.0, math.nan):
        with pytest.raises(ValueError, match="outside its path"):
            t.spawn(SINGLE, s, 5.0, 10.0)
    with pytest.raises(ValueError, match="empty"):
        t.spawn([], 0.0, 5.0, 10.0)
    with pytest.raises(KeyError, match="no lane 'nowhere'"):
        t.spawn(["nowhere"], 0.0, 5.0, 10.0)
    assert not t.active.any()  # nothing half-spawned
    # a bad path is an error even when the pool is full (not a silent -1)
    t.spawn(SINGLE, 10.0, 5.0, 10.0)
    t.spawn(SINGLE, 30.0, 5.0, 10.0)
    with pytest.raises(ValueError):
        t.spawn(["road:f0.0", "road:f0.2"], 0.0, 5.0, 10.0)


def test_fifty_cars_step_together():
    """A sanity check that a large pool works (timing belongs to the benchmarks, not here)."""
    net = build_map("town_a")
    rng = np.random.default_rng(0)
    starts = [ln.id for ln in net.lanes if ln.junction is None and ln.length > 100]
    t = Traffic(net, 50)
    for k in range(50):
        lane = starts[k % len(starts)]
        path = [lane]
        while sum(net.lane(x).length for x in path) < 400:
            path.append(sorted(net.successors(path[-1]))[int(rng.integers(len(net.successors(path[-1]))))])
        assert t.spawn(path, 10.0 + 15.0 * (k // len(starts)), 20 * KMH, 40 * KMH) == k
    s0 = t.s.copy()
    for _ in range(100):
        t.step(DT)
        assert np.all(np.isfinite(t.s)) and np.all(np.isfinite(t.v)) and np.all(t.v >= 0)
    assert t.active.sum() == 50
    assert np.all(t.s - s0 > 10.0)  # every car moved (5 s from 20 km/h)


def test_priority_traffic_stops_for_an_ego_already_inside_the_junction():
    """An ego on a yielding junction lane, short of the conflict point, is committed: the priority car
    sees it mirrored and stops well before the point instead of driving into its side."""
    net = build_map("crossroad")
    t = Traffic(net, 4)
    k = next(i for i, c in enumerate(t.conflicts)
             if c.yield_lane == "X:270_0>180_0" and c.priority_lane == "X:90_0>270_0")
    c = t.conflicts[k]
    path = ["arm90:b0"] + net.shortest_path("arm90:b0", "arm270:f0")[1:]
    slot = t.spawn(path, 60.0, 26 / 3.6, 26 / 3.6)
    ego = OccupancyEntry(net.lane(c.yield_lane).index, c.yield_s - 3.0, 0.0, 4.5)  # stopped 3 m short of the point
    lane_index = net.lane(c.priority_lane).index
    for _ in range(400):
        t.step(0.05, [ego])
    lane, s_lane = t.lane_positions()
    assert int(lane[slot]) != lane_index or s_lane[slot] + t.length[slot] / 2 < c.priority_s - 3.0
    assert t.v[slot] < 0.1
    # without the ego the same car drives through
    t2 = Traffic(net, 4)
    slot2 = t2.spawn(path, 60.0, 26 / 3.6, 26 / 3.6)
    for _ in range(400):
        t2.step(0.05, [])
    assert not t2.active[slot2] or t2.s[slot2] > t.s[slot]


def test_priority_traffic_does_not_yield_to_an_ego_waiting_with_its_nose_over_the_line():
    net = build_map("crossroad")
    t = Traffic(net, 4)
    c = next(c for c in t.conflicts if c.yield_lane == "X:270_0>180_0" and c.priority_lane == "X:90_0>270_0")
    path = ["arm90:b0"] + net.shortest_path("arm90:b0", "arm270:f0")[1:]
    slot = t.spawn(path, 60.0, 26 / 3.6, 26 / 3.6)
    waiting = OccupancyEntry(net.lane(c.yield_lane).index, -1.2, 0.0, 4.5)  # centre 1.2 m before the junction lane
    for _ in range(400):
        t.step(0.05, [waiting])
    assert not t.active[slot] or t.s[slot] > 60.0 + 100.0  # drove on through
