"""The decision module's inputs and outputs: the local-map observation and the masked decision space."""

import math

import numpy as np
import pytest

from moddec.common.scenarios import ZombieGroup, get_scenario
from moddec.common.sim.perception import Neighbour, lane_neighbours
from moddec.common.sim.scene import Scene
from moddec.common.stack.agent import AgentOutput
from moddec.common.stack.decision import Decision, DecisionSpace, check_decision, compute_masks, follow_speed
from moddec.common.stack.modular import ModularDriver
from moddec.common.stack.rollout import generate_traj
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION, SLOT_DISTANCES, LocalMapObserver, validate_observation


@pytest.fixture
def overtake():
    scene = Scene(get_scenario("overtake"), visuals=False)
    scene.reset(0)
    yield scene
    scene.close()


def test_layout_names_every_index():
    assert LAYOUT.size == 4 * 16 * 3 + 6 * 11 + 6 + 6 + 8 == len(set(LAYOUT.names))
    assert LAYOUT.index("lanes.ego_left.0.x") == 0
    assert LAYOUT.index("vehicles.0.present") == 192
    assert LAYOUT.names[LAYOUT.slice("ego")][0] == "ego.speed"
    assert LAYOUT.names[LAYOUT.slice("route")][-1] == "route.goal_distance" and LAYOUT.names[-1] == "junction.waited"
    assert SLOT_DISTANCES[0] == pytest.approx(1.3) and SLOT_DISTANCES[-1] == pytest.approx(66.54, abs=0.01)
    assert LAYOUT_VERSION
    with pytest.raises(KeyError, match="no observation element"):
        LAYOUT.index("lanes.ego_middle.0.x")


def test_lane_points_in_the_ego_frame_on_a_straight_three_lane_road(overtake):
    obs = LocalMapObserver().observe(overtake)
    lanes = LAYOUT.view(obs, "lanes")  # (line, slot, xyz)
    assert np.allclose(lanes[:, :, 0], SLOT_DISTANCES[None, :], atol=0.05)  # straight ahead
    assert np.allclose(lanes[0, :, 1], 1.75, atol=0.02) and np.allclose(lanes[1, :, 1], -1.75, atol=0.02)
    assert np.allclose(lanes[2, :, 1], 5.25, atol=0.02) and np.allclose(lanes[3, :, 1], -5.25, atol=0.02)
    assert np.all(lanes[:, :, 2] == 0.0)


def test_nearest_vehicles_with_presence_flags(overtake):
    obs = LocalMapObserver().observe(overtake)
    veh = LAYOUT.view(obs, "vehicles")
    present = veh[:, 0] == 1.0
    assert present.sum() == 2 and np.all(veh[~present] == 0.0)
    leader, fast = veh[0], veh[1]
    assert leader[1] == pytest.approx(30.0, abs=0.5) and leader[2] == pytest.approx(0.0, abs=0.05)
    assert fast[1] == pytest.approx(60.0, abs=0.5) and fast[2] == pytest.approx(3.5, abs=0.05)
    assert leader[9:11].tolist() == pytest.approx([4.5, 1.8])


def test_ego_and_route_blocks():
    scene = Scene(get_scenario("crossroad_merge@21"), visuals=False)
    try:
        scene.reset(0)
        for _ in range(5):
            scene.step((0.0, -0.5))
        obs = LocalMapObserver().observe(scene)
        ego = LAYOUT.view(obs, "ego")
        assert ego[0] == pytest.approx(scene.state.speed, abs=1e-5)
        assert ego[1] < -1.0  # braking
        assert ego[5] == pytest.approx(-0.5)
        route = LAYOUT.view(obs, "route")
        assert 0.0 < route[0] < 100.0 and route[3] == 1.0 and route[1] == route[2] == 0.0  # a right turn ahead
        validate_observation(obs)
    finally:
        scene.close()


def test_bad_observations_are_refused():
    with pytest.raises(ValueError, match="shape"):
        validate_observation(np.zeros(10))
    bad = np.zeros(LAYOUT.size)
    bad[LAYOUT.index("ego.speed")] = math.nan
    with pytest.raises(ValueError, match="ego.speed"):
        validate_observation(bad)


def test_masks_follow_lanes_lines_and_junctions(overtake):
    space = DecisionSpace()
    m = compute_masks(space, overtake)  # middle of three same-direction lanes
    assert m.lateral.tolist() == [True, True, True]
    overtake.place_ego(50.0, -8.75, 0.0, 8.0)  # the rightmost lane: nothing to the right
    assert compute_masks(space, overtake).lateral.tolist() == [True, True, False]
    overtake.place_ego(50.0, -1.75, 0.0, 8.0)  # the fast lane: the solid centre line is to the left
    assert compute_masks(space, overtake).lateral.tolist() == [False, True, True]
    single = Scene(get_scenario("crossroad_merge@21"), visuals=False)
    try:
        single.reset(0)
        assert compute_masks(space, single).lateral.tolist() == [False, True, False]
    finally:
        single.close()
    limited = DecisionSpace(target_speeds=(0.0, 30.0, 70.0), follow=False)
    assert compute_masks(limited, overtake).speed.tolist() == [True, True, False]  # 60 km/h road


def test_no_lane_change_close_to_or_inside_a_junction():
    scene = Scene(get_scenario("two_lane_following"), visuals=False)
    try:
        scene.reset(0)
        assert compute_masks(DecisionSpace(), scene).lateral.tolist() == [True, True, False]
    finally:
        scene.close()
    town = Scene(get_scenario("empty_town"), visuals=False)
    try:
        town.reset(0)
        space = DecisionSpace()
        for _ in range(200):
            dist, _ = town.route.next_junction(town.route_pos.s)
            m = compute_masks(space, town)
            if dist <= space.junction_clearance:
                assert m.lateral.tolist() == [False, True, False]
            town.step((0.0, 0.2))
            if town.done:
                break
    finally:
        town.close()


def test_check_decision_refuses_masked_and_out_of_range(overtake):
    space = DecisionSpace()
    overtake.place_ego(50.0, -1.75, 0.0, 8.0)
    m = compute_masks(space, overtake)
    assert check_decision(space, (2, 0, 4), m).as_tuple() == (2, 0, 4)
    with pytest.raises(ValueError, match="lateral=0 is masked"):
        check_decision(space, (0, 0, 0), m)
    with pytest.raises(ValueError, match="distance index 4 out of range"):
        check_decision(space, (1, 4, 0), m)
    with pytest.raises(ValueError, match="three integers"):
        check_decision(space, (1, 2), m)
    with pytest.raises(ValueError, match="positive"):
        DecisionSpace(goal_distances=(0.0, 10.0))


def _behind(first_s: float, speed_kmh: float, time_limit: float = 60.0):
    """Single-lane following with one leader at ``first_s`` m along the ego's route, at a constant speed."""
    base = get_scenario("single_lane_following")
    group = ZombieGroup(path=base.ego_route, count=1, first_s=first_s, start_speed=speed_kmh, speed=speed_kmh,
                        speed_std=0.0)
    return base.model_copy(update={"zombies": (group,), "time_limit": time_limit})


def test_the_follow_class_targets_the_leaders_speed_corrected_towards_a_time_gap():
    space = DecisionSpace()
    f = space.follow_index
    assert f == len(space.target_speeds) and space.sizes[2] == f + 1
    scene = Scene(_behind(60.0, 15.0), visuals=False)
    try:
        scene.reset(0)
        lane, offset = scene.route.lane_at(scene.route_pos)
        leader, _ = lane_neighbours(scene, offset, lane.width)
        assert leader is not None and leader.gap < space.follow_range
        assert compute_masks(space, scene).speed[f]
        v = leader.speed   # about 15 km/h; by hand: 3 m + 1.5 s of the leader's speed, the error closed in 4 s
        expected = v + (leader.gap - (3.0 + 1.5 * v)) / 4.0
        assert follow_speed(space, leader) == pytest.approx(expected)
        target = ModularDriver(space=DecisionSpace(safety=False)).target(Decision(1, 0, f), scene)
        assert target.speed == pytest.approx(expected)
        # with the safety masks: never above it (capped where the gap is below their RSS distance)
        assert ModularDriver(space=space).target(Decision(1, 0, f), scene).speed <= max(expected, 0.0)
    finally:
        scene.close()
    assert follow_speed(space, Neighbour(0, 1.0, 5.0)) == pytest.approx(5.0 + (1.0 - 10.5) / 4.0)  # slower than it
    assert follow_speed(space, Neighbour(0, 1.0, 0.0)) == 0.0       # a stopped car 1 m ahead: stand, never reverse
    far = Scene(_behind(180.0, 15.0), visuals=False)   # a car beyond follow_range: nothing to follow
    try:
        far.reset(0)
        assert not compute_masks(space, far).speed[f]
        assert compute_masks(DecisionSpace(follow=False), far).speed.shape == (len(space.target_speeds),)
    finally:
        far.close()


class _Follow:
    """One decision for the whole episode: keep the lane, 20 m, follow."""

    def reset(self, scene):
        pass

    def act(self, obs, masks, scene):
        assert masks.speed[DecisionSpace().follow_index]
        return AgentOutput((1, 1, DecisionSpace().follow_index))


@pytest.mark.slow
@pytest.mark.parametrize("speed_kmh", [12.0, 27.0])
def test_one_held_follow_decision_follows_a_leader_between_the_fixed_speeds(speed_kmh):
    scene, track = Scene(_behind(40.0, speed_kmh, 50.0), visuals=False), []

    def on_tick(sc):
        lane, offset = sc.route.lane_at(sc.route_pos)
        leader, _ = lane_neighbours(sc, offset, lane.width)
        track.append((sc.time, sc.state.speed, leader.gap, leader.speed))

    try:
        r = generate_traj(scene, _Follow(), 0, on_tick=on_tick)
    finally:
        scene.close()
    assert not r.metrics.collision and (r.decision[:, 2] == DecisionSpace().follow_index).all()
    t, v, gap, v_lead = np.array(track).T
    late = t > t[-1] - 15.0
    assert np.abs(v[late] - v_lead[late]).max() < 0.5 / 3.6          # at the leader's speed ...
    desired = 3.0 + 1.5 * v_lead[late]
    assert np.abs(gap[late] - desired).max() < 1.5                     # ... at about the time gap
    assert r.metrics.mean_abs_jerk < 0.3, r.metrics   # the expert drives at 1.0-1.9


def _at_a_junction(name: str, to_stop: float, ego_speed: float, car_before_point: float | None, car_speed: float,
                   crossing: bool | None = None):
    """A scene of ``name`` without its traffic: the ego ``to_stop`` m before the stop line of the
    first conflict its route yields at (with ``crossing``, the first crossing or, False, merge), and
    (unless None) one car on the priority lane that many m before the conflict point. Returns the
    scene and the conflict."""
    cfg = get_scenario(name).model_copy(update={"zombies": ()})
    scene = Scene(cfg, visuals=False)
    scene.reset(0)
    route, tr, net = scene.route, scene.traffic, scene.network

    def kind_ok(c) -> bool:   # a merge's point is the yielding lane's end, as conflicts_ahead reads it
        return crossing is None or crossing != math.isclose(c.yield_s, net.lane(c.yield_lane).length)
    k, c = next((k, c) for k, c in enumerate(tr.conflicts)
                if c.yield_lane in route.lane_ids and c.stop_lane in route.lane_ids and kind_ok(c))
    if car_before_point is not None:
        path, behind = [c.priority_lane], 0.0   # back along the priority lane's predecessors far enough
        while behind + c.priority_s < car_before_point + 1.0:
            path.insert(0, net.predecessors(path[0])[0])
            behind += net.lane(path[0]).length
        path += net.successors(c.priority_lane)[:1]
        tr.spawn(path, behind + c.priority_s - car_before_point, car_speed, car_speed)
        scene.traffic_xy, scene.traffic_yaw = tr.poses()
    s = route.starts[route.lane_ids.index(c.stop_lane)] - to_stop
    x, y = route.position(s)[0]
    scene.place_ego(float(x), float(y), float(route.heading(s)[0]), ego_speed)
    return scene, c


JUNCTIONS = ["crossroad_merge@25", "crossroad_turn_left@26", "roundabout_merge@25"]


@pytest.mark.parametrize("name", JUNCTIONS)
def test_junction_safety_masks_yield_to_a_car_with_priority_near_the_conflict_point(name):
    from moddec.common.stack.decision import junction_stop, stoppable_speed
    space = DecisionSpace(junction_safety=True)
    scene, c = _at_a_junction(name, 15.0, 4.0, 15.0, 8.0)   # it reaches the point in about 2 s, the ego needs more
    try:
        assert junction_stop(space, scene) == pytest.approx(15.0, abs=0.3)
        m = compute_masks(space, scene)
        cap_kmh = stoppable_speed(space, 15.0 + 1.0) * 3.6
        speeds = np.asarray(space.target_speeds)
        assert m.speed[:len(speeds)].tolist() == (speeds <= cap_kmh).tolist() and m.speed[0]
        assert not m.speed[:len(speeds)].all()
        assert m.distance.tolist() == (np.asarray(space.goal_distances) <= 16.0).tolist()
        off = compute_masks(DecisionSpace(junction_safety=False), scene)   # without the junction check
        assert off.distance.all() and off.speed[:len(speeds)].sum() > m.speed[:len(speeds)].sum()
    finally:
        scene.close()


@pytest.mark.parametrize("name", JUNCTIONS)
def test_junction_safety_masks_stay_open_for_a_far_car_an_empty_junction_and_a_committed_ego(name):
    from moddec.common.stack.decision import junction_stop
    space = DecisionSpace(junction_safety=True)
    for setup in [(15.0, 4.0, 120.0, 8.0),    # the car is 15 s away
                  (15.0, 4.0, None, 0.0),     # nobody
                  (3.0, 10.0, 15.0, 8.0)]:    # 3 m before the line at 36 km/h: too late to stop, committed
        scene, _ = _at_a_junction(name, *setup)
        try:
            assert junction_stop(space, scene) is None, setup
            m = compute_masks(space, scene)
            assert m.distance.all()
        finally:
            scene.close()


@pytest.mark.parametrize("name", JUNCTIONS)
def test_a_yielding_ego_creeping_up_to_its_line_still_yields(name):
    from moddec.common.stack.decision import clearing_speed, junction_stop
    space = DecisionSpace(junction_safety=True)
    # 1.5 m before the line at 10 km/h: comfortable braking would end past it, hard braking does not
    for to_stop, v in [(1.5, 2.8), (0.3, 2.1)]:   # and at walking pace 0.3 m before it
        scene, _ = _at_a_junction(name, to_stop, v, 15.0, 6.3)
        try:
            assert junction_stop(space, scene) == pytest.approx(to_stop, abs=0.3), (to_stop, v)
            assert clearing_speed(space, scene) == 0.0 and compute_masks(space, scene).speed[0]
        finally:
            scene.close()


@pytest.mark.parametrize("name", JUNCTIONS)
def test_a_committed_ego_may_not_dawdle_in_front_of_a_car_with_priority(name):
    from moddec.common.stack.decision import clearing_speed
    space = DecisionSpace(junction_safety=True)
    scene, c = _at_a_junction(name, -1.0, 3.0, 25.0, 8.0)   # 1 m past the stop line; the car is 3 s away
    try:
        need = clearing_speed(space, scene)
        assert need > 3.0
        m = compute_masks(space, scene)
        speeds = np.asarray(space.target_speeds)
        allowed = speeds[m.speed[:len(speeds)]]
        assert not m.speed[0] and len(allowed) >= 1          # no stopping in its way ...
        assert allowed.min() >= min(need * 3.6, allowed.max()) - 1e-6   # ... and nothing too slow to clear it
        assert compute_masks(DecisionSpace(junction_safety=False), scene).speed[0]   # without the check: not checked
    finally:
        scene.close()
    scene, _ = _at_a_junction(name, -1.0, 3.0, None, 0.0)    # nobody coming: no hurry
    try:
        assert clearing_speed(space, scene) == 0.0 and compute_masks(space, scene).speed[0]
    finally:
        scene.close()


def test_junction_safety_counts_on_no_more_speed_than_the_car_ahead_allows():
    from moddec.common.stack.decision import junction_stop
    space = DecisionSpace(junction_safety=True)
    # free road beyond the merge: a car with priority 75 m away leaves time to clear (driven
    # without the check, longest goal and fastest speed, that car never brakes below 7.5 m/s; from
    # 45 m it had to brake from 8 to 1.6 m/s, the ego through the turn at its curve's speed)
    scene, c = _at_a_junction("crossroad_merge@25", 15.0, 4.0, 75.0, 8.0)
    try:
        assert junction_stop(space, scene) is None
        route = scene.route   # now a slow car just ahead on the ego's own way through the merge
        path = route.lane_ids[route.lane_ids.index(c.stop_lane):]
        scene.traffic.spawn(path, 6.0, 2.0, 2.0)
        scene.traffic_xy, scene.traffic_yaw = scene.traffic.poses()
        lane, offset = route.lane_at(scene.route_pos)
        assert lane_neighbours(scene, offset, lane.width)[0] is not None
        assert junction_stop(space, scene) == pytest.approx(15.0, abs=0.3)   # behind it the ego cannot clear in time
    finally:
        scene.close()


class _Hasty:
    """Takes the longest goal and the fastest fixed speed the masks allow."""

    def reset(self, scene) -> None:
        pass

    def act(self, obs, masks, scene) -> AgentOutput:
        speeds = masks.speed[:len(DecisionSpace().target_speeds)]
        return AgentOutput((1, int(np.flatnonzero(masks.distance)[-1]), int(np.flatnonzero(speeds)[-1])), (0.0, 0.0, 0.0))


def test_the_clearing_profile_accelerates_to_the_limit_on_a_straight_and_keeps_to_a_curves_speed():
    from moddec.common.planning.planner import LATERAL_ACCEL_MAX
    from moddec.common.stack.decision import clearing_profile
    scene = Scene(get_scenario("single_lane_following"), visuals=False)
    scene.reset(0)
    try:   # straight: 4 s from 2 to 10 m/s over 24 m, then 6 m at 10 m/s
        t, v_out = clearing_profile(scene, 30.0, 2.0, 2.0, 10.0)
        assert t == pytest.approx(4.6, rel=0.01) and v_out == pytest.approx(10.0)
    finally:
        scene.close()
    scene, _ = _at_a_junction("roundabout_merge@25", 8.0, 6.5, None, 0.0)
    try:   # 21 m of straight entry, then the ring (10 m radius: 5 m/s at the planner's lateral bound)
        s = scene.route_pos.s + np.linspace(0.0, 30.0, 31)
        v_ring = math.sqrt(LATERAL_ACCEL_MAX / np.abs(scene.route.curvature(s)).max())
        t, v_out = clearing_profile(scene, 30.0, 6.5, 2.0, 13.9)
        at_the_limit = (-6.5 + math.sqrt(6.5 ** 2 + 2.0 * 2.0 * 30.0)) / 2.0
        assert v_ring == pytest.approx(5.0, abs=0.3) and v_out == pytest.approx(v_ring)
        assert t > 1.4 * at_the_limit   # up to what still brakes to the ring speed, then that speed
    finally:
        scene.close()


@pytest.mark.parametrize("name", JUNCTIONS)
def test_the_clearing_time_is_the_time_the_stack_takes_to_clear(name):
    """From the line at rest and from 8 m before it at 23 km/h, the fastest decision driven
    through the conflict point (its length and 2 m past it) takes no more than 10 % longer, and
    no less than 20 % shorter, than ``clearing_profile`` works out (it drops to a curve's speed at
    once, so it errs towards caution); the lane's limit as the ceiling undercut the driven time
    by up to 35 %. ``-s`` prints the three."""
    from moddec.common.stack.decision import clearing_profile
    from moddec.common.stack.junction import conflicts_ahead
    from moddec.common.stack.rollout import StackDriver
    space = DecisionSpace(junction_safety=False)
    for to_stop, speed in ((1.0, 0.0), (8.0, 6.5)):
        scene, _ = _at_a_junction(name, to_stop, speed, 60.0, 0.0)   # a car standing far back: the point is read
        try:
            c = min(conflicts_ahead(scene, space.junction_range, behind=2.0), key=lambda c: c.to_point)
            d = max(c.to_point, 0.0) + scene.ego.model.length + 2.0
            limit = scene.route.lanes[scene.route_pos.index].speed_limit
            estimate, _ = clearing_profile(scene, d, speed, space.safety_accel, limit)
            at_limit = (-speed + math.sqrt(speed ** 2 + 2.0 * space.safety_accel * d)) / space.safety_accel
            stack = StackDriver(_Hasty(), ModularDriver(space=space))
            stack.reset(scene)
            s0, ticks = scene.route_pos.s, 0
            while scene.route_pos.s - s0 < d and ticks < 400:
                scene.step(stack.act(scene))
                ticks += 1
            driven = ticks * scene.sim.tick
            print(f"{name} from {to_stop} m at {speed} m/s: {d:.1f} m, driven {driven:.2f} s, "
                  f"clearing_profile {estimate:.2f} s, at the limit {at_limit:.2f} s")
            assert 0.9 * driven <= estimate <= 1.2 * driven and at_limit < min(estimate, driven)
        finally:
            scene.close()


def test_junction_safety_counts_on_no_more_speed_than_the_ring_allows():
    """8 m before a roundabout's entry at 23 km/h, a ring car 30 m before the point at 25 km/h:
    clearing at the lane's limit the ego would be through in time, but the plan keeps to the ring's
    curve speed (5 m/s) and, driven without the check, the ring car runs into it."""
    from moddec.common.stack.decision import junction_stop
    from moddec.common.stack.rollout import StackDriver
    from moddec.common.sim.outcome import Termination
    scene, _ = _at_a_junction("roundabout_merge@25", 8.0, 6.5, 30.0, 6.9)
    try:
        assert junction_stop(DecisionSpace(junction_safety=True), scene) == pytest.approx(8.0, abs=0.3)
        stack = StackDriver(_Hasty(), ModularDriver(space=DecisionSpace(junction_safety=False)))
        stack.reset(scene)
        for _ in range(150):
            if scene.done is not None:
                break
            scene.step(stack.act(scene))
        assert scene.done is Termination.COLLISION
    finally:
        scene.close()


@pytest.mark.parametrize("name", JUNCTIONS)
def test_a_yielding_ego_stops_at_a_near_line_though_the_shortest_goal_lies_past_it(name):
    from moddec.common.stack.decision import JUNCTION_SLACK, junction_stop
    from moddec.common.stack.rollout import StackDriver
    space = DecisionSpace(junction_safety=True)
    scene, c = _at_a_junction(name, 3.0, 3.0, 15.0, 8.0)   # 3 m before the line at 11 km/h; a car 2 s from the point
    try:
        assert min(space.goal_distances) > 3.0 + JUNCTION_SLACK    # no decision's goal is before the line
        line = scene.route.starts[scene.route.lane_ids.index(c.stop_lane)]
        stack = StackDriver(_Hasty(), ModularDriver(space=space))
        stack.reset(scene)
        past, yielded = [], 0
        for _ in range(100):
            if junction_stop(space, scene) is None:
                break                                   # the car has gone by: the ego may go
            yielded += 1
            scene.step(stack.act(scene))
            past.append(scene.route_pos.s - line)
        assert yielded >= 10 and max(past) <= JUNCTION_SLACK + 0.3, (yielded, max(past))
        # it yielded until the car had gone by, not until it was too close to stop (committed)
        _, dists = scene.traffic.approach_distances(scene.traffic.conflicts.index(c))
        assert np.all(dists < 0.0), dists
    finally:
        scene.close()


@pytest.mark.parametrize("name", JUNCTIONS)
@pytest.mark.parametrize("to_stop, speed", [(7.6, 0.0), (25.0, 6.0)])
def test_a_decision_to_go_that_must_yield_drives_up_to_the_line(name, to_stop, speed):
    """Standing 7.6 m short of the line, or coming at 22 km/h from 25 m, with a car with priority
    about 6 s from the point: a decision to go drives up to the line and rests just before it
    (from a standstill, "at rest at the line" used to keep the ego where it stood)."""
    from moddec.common.stack.decision import JUNCTION_SLACK, junction_stop
    from moddec.common.stack.rollout import StackDriver
    space = DecisionSpace(junction_safety=True)
    scene, c = _at_a_junction(name, to_stop, speed, 48.0, 8.0)
    try:
        line = scene.route.starts[scene.route.lane_ids.index(c.stop_lane)]
        stack = StackDriver(_Hasty(), ModularDriver(space=space))
        stack.reset(scene)
        past = []
        while junction_stop(space, scene) is not None and len(past) < 200:
            scene.step(stack.act(scene))
            past.append(scene.route_pos.s - line)
        assert len(past) >= 60 and -1.5 < past[-1] and max(past) <= JUNCTION_SLACK, (len(past), past[-1], max(past))
        assert scene.state.speed < 0.2
    finally:
        scene.close()


class _StopFar:
    """Decides to stop, with the farthest goal the masks allow, every tick."""

    def reset(self, scene) -> None:
        pass

    def act(self, obs, masks, scene) -> AgentOutput:
        return AgentOutput((1, int(np.flatnonzero(masks.distance)[-1]), 0), (0.0, 0.0, 0.0))


@pytest.mark.parametrize("name", JUNCTIONS)
def test_a_decision_to_stop_before_a_line_stops_at_the_line_not_in_the_junction(name):
    """3 m before the line at 12 km/h with the car with priority 10 s from the point (no need to
    yield): a stop with a 40 m goal would come to rest past the line, in the junction; it ends at
    the line."""
    from moddec.common.stack.decision import JUNCTION_SLACK, junction_stop, next_stop_line
    from moddec.common.stack.rollout import StackDriver
    space = DecisionSpace(junction_safety=True)
    scene, c = _at_a_junction(name, 3.0, 3.4, 80.0, 8.0)
    try:
        assert junction_stop(space, scene) is None and next_stop_line(space, scene) == pytest.approx(3.0, abs=0.3)
        line = scene.route.starts[scene.route.lane_ids.index(c.stop_lane)]
        stack = StackDriver(_StopFar(), ModularDriver(space=space))
        stack.reset(scene)
        past = []
        for _ in range(80):
            scene.step(stack.act(scene))
            past.append(scene.route_pos.s - line)
        assert max(past) <= JUNCTION_SLACK + 0.3 and scene.state.speed < 0.2, (max(past), scene.state.speed)
    finally:
        scene.close()


@pytest.mark.parametrize("name", JUNCTIONS)
def test_the_observation_reads_the_traffic_with_priority_at_the_next_stop_line(name):
    from moddec.common.stack.junction import conflicts_ahead
    from moddec.common.stack.observation import (ARRIVAL_HORIZON, JUNCTION_FIELDS, JUNCTION_RANGE, LAYOUT,
                                                 PASSED_HORIZON, LocalMapObserver)
    scene, c = _at_a_junction(name, 10.0, 3.0, 15.0, 8.0)   # 10 m before the line; a car 15 m before the point at 8 m/s
    try:
        block = dict(zip(JUNCTION_FIELDS, LocalMapObserver().observe(scene)[LAYOUT.slice("junction")]))
        (ahead,) = [a for a in conflicts_ahead(scene, 60.0, signalled=True) if scene.traffic.conflicts[a.k] is c]
        car_length = float(scene.traffic.length[ahead.slots[0]])
        kind, other = ("merge", "cross") if ahead.merge else ("cross", "merge")
        assert block["present"] == 1.0
        assert block["stop_distance"] == pytest.approx(10.0, abs=0.05)
        assert block[f"{kind}_distance"] == pytest.approx(ahead.to_point, abs=0.05) and ahead.to_point > 10.0
        assert block[f"{kind}_arrival"] == pytest.approx((15.0 - car_length / 2) / 8.0, abs=0.05)
        assert block[f"{other}_distance"] == JUNCTION_RANGE and block[f"{other}_arrival"] == ARRIVAL_HORIZON
        assert block["merge_passed_gap"] == PASSED_HORIZON
        assert block["waited"] == 0.0   # it is moving
        scene.place_ego(scene.state.x, scene.state.y, scene.state.yaw, 0.0)
        for _ in range(20):             # standing on the brake for 1 s
            scene.step((0.0, -1.0))
        block = dict(zip(JUNCTION_FIELDS, LocalMapObserver().observe(scene)[LAYOUT.slice("junction")]))
        assert scene.stopped_time == pytest.approx(1.0) and block["waited"] == pytest.approx(1.0)
    finally:
        scene.close()
    scene, _ = _at_a_junction(name, 10.0, 3.0, None, 0.0)    # nobody coming: the block reads "nothing"
    try:
        block = LocalMapObserver().observe(scene)[LAYOUT.slice("junction")]
        assert block.tolist() == [0.0, JUNCTION_RANGE, JUNCTION_RANGE, ARRIVAL_HORIZON, JUNCTION_RANGE, ARRIVAL_HORIZON,
                                  PASSED_HORIZON, 0.0]
    finally:
        scene.close()


def test_a_car_still_in_a_crossing_reads_as_arriving_now_and_an_approaching_one_by_its_time():
    """The left turn crosses the oncoming lanes: while the car that reached the crossing point is
    still in it (past the point by less than its length) the crossing is not free, as the drivers
    see it; a car before the point reads as its time to get there, and the merge stays empty."""
    from moddec.common.stack.junction import conflicts_ahead
    from moddec.common.stack.observation import ARRIVAL_HORIZON, JUNCTION_FIELDS, JUNCTION_RANGE, LAYOUT, LocalMapObserver
    observe = LocalMapObserver().observe
    for before, arrival in ((-2.0, 0.0), (16.0, None)):
        scene, c = _at_a_junction("crossroad_turn_left@26", 10.0, 0.0, before, 8.0, crossing=True)
        try:
            block = dict(zip(JUNCTION_FIELDS, observe(scene)[LAYOUT.slice("junction")]))
            (ahead,) = [a for a in conflicts_ahead(scene, 60.0, signalled=True) if scene.traffic.conflicts[a.k] is c]
            assert not ahead.merge and ahead.dists.tolist() == pytest.approx([before], abs=0.05)
            length = float(scene.traffic.length[ahead.slots[0]])
            want = (before - length / 2) / 8.0 if arrival is None else arrival
            assert block["cross_arrival"] == pytest.approx(want, abs=0.05)
            assert block["cross_distance"] == pytest.approx(ahead.to_point, abs=0.05)
            assert block["merge_distance"] == JUNCTION_RANGE and block["merge_arrival"] == ARRIVAL_HORIZON
        finally:
            scene.close()


@pytest.mark.parametrize("name", JUNCTIONS)
def test_the_junction_answers_of_a_tick_follow_the_scene_as_it_steps(name):
    """``conflicts_ahead`` is worked out once per state of the scene: along a driven episode (and
    after moving the ego) it must equal a fresh computation at every tick, never a stale one."""
    from moddec.common.stack import junction
    from moddec.common.stack.rule_based import RuleBasedAgent

    def fresh(scene, *args):
        return [(c.k, c.to_stop, c.to_point, c.merge, c.slots.tolist(), c.dists.tolist())
                for c in junction._conflicts_ahead(scene, *args)]

    cached = []

    def check(scene):
        for args in ((60.0, 1.0, False), (60.0, 1.0, True), (60.0, 60.0, False)):
            got = [(c.k, c.to_stop, c.to_point, c.merge, c.slots.tolist(), c.dists.tolist())
                   for c in junction.conflicts_ahead(scene, *args)]
            assert got == fresh(scene, *args)
            cached.append(bool(got))

    scene = Scene(get_scenario(name), visuals=False)
    try:
        generate_traj(scene, RuleBasedAgent(), 3, driver=ModularDriver(), on_tick=check)
        assert any(cached)   # the episode met priority traffic
    finally:
        scene.close()
    scene, _ = _at_a_junction(name, 10.0, 3.0, 15.0, 8.0)
    try:
        before = fresh(scene, 60.0, 1.0, True)
        assert [c.k for c in junction.conflicts_ahead(scene, 60.0, 1.0, True)] == [c[0] for c in before]
        scene.place_ego(scene.state.x, scene.state.y, scene.state.yaw, 0.0)   # a moved ego is a new state
        scene.traffic.s[:] += 5.0                                               # and so are new poses
        scene.traffic_xy, scene.traffic_yaw = scene.traffic.poses()
        check(scene)
    finally:
        scene.close()
