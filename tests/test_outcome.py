"""How episodes end (through the real Scene: PyBullet ego, lane graph, zombies), the overlap test, the
episode metrics, and refusing bad controls without touching the simulation."""

import math

import numpy as np
import pybullet as p
import pytest

from moddec.common.config import SimConfig
from moddec.common.road.geometry import StraightGeometry
from moddec.common.road.maps import MAPS
from moddec.common.road.network import Lane, RoadNetwork
from moddec.common.scenarios import ZombieGroup, get_scenario
from moddec.common.sim.outcome import (
    COLLISION_INFLATE,
    EpisodeMetrics,
    MetricsAccumulator,
    Termination,
    boxes_overlap,
)
from moddec.common.sim.scene import Scene

KMH = 1 / 3.6
SINGLE = ("road:f0.0", "road:f0.2")  # following_single: 200 m east at y=-1.75, U-bend, 200 m west


# ---- helpers ------------------------------------------------------------------------------------------
def scene_for(base: str, **update) -> Scene:
    return Scene(get_scenario(base).model_copy(update=update), visuals=False)


def keep_speed(scene: Scene, speed: float, steer: float = 0.0) -> tuple[float, float]:
    return steer, float(np.clip(0.5 * (speed - scene.state.speed), -1.0, 1.0))


def run(scene: Scene, policy, max_ticks: int):
    """Step until the episode ends; returns the termination and the states after every tick."""
    states = [scene.state]
    for _ in range(max_ticks):
        report = scene.step(policy(scene))
        states.append(scene.state)
        if report.termination is not None:
            return report.termination, states
    raise AssertionError(f"no termination within {max_ticks} ticks")


def ego_box(scene: Scene, st=None):
    st = st or scene.state
    m = scene.ego.model
    return st.x, st.y, st.yaw, m.length, m.width


# ---- boxes_overlap -------------------------------------------------------------------------------------
def overlap(a, b, inflate=1.0) -> bool:
    x, y, yaw, length, width = b
    return bool(boxes_overlap(a, [x], [y], [yaw], [length], [width], inflate=inflate)[0])


def test_boxes_overlap_axis_aligned_cases():
    ego = (0.0, 0.0, 0.0, 4.0, 2.0)
    assert overlap(ego, (0.0, 0.0, 0.0, 4.0, 2.0))                 # identical
    assert overlap(ego, (3.9, 0.0, 0.0, 4.0, 2.0))                 # 10 cm overlap end to end
    assert overlap(ego, (4.0, 0.0, 0.0, 4.0, 2.0))                 # touching: closed boxes
    assert not overlap(ego, (4.01, 0.0, 0.0, 4.0, 2.0))            # 1 cm apart
    assert overlap(ego, (0.0, 1.99, 0.0, 4.0, 2.0))                # side by side, 1 cm overlap
    assert not overlap(ego, (0.0, -2.01, 0.0, 4.0, 2.0))
    assert overlap(ego, (0.0, 0.0, 0.0, 1.0, 1.0))                 # one inside the other
    assert overlap((0.0, 0.0, 0.0, 1.0, 1.0), (0.0, 0.0, 0.0, 6.0, 3.0))


def test_boxes_overlap_uses_both_boxes_axes():
    # a 2 x 2 square turned 45 deg near the ego's corner (2, 1): their bounding boxes overlap, but the
    # diamond |x - 3.3| + |y - 1.3| <= sqrt(2) misses the corner; only the square's own axes separate
    ego = (0.0, 0.0, 0.0, 4.0, 2.0)
    diamond = (3.3, 1.3, math.pi / 4, 2.0, 2.0)
    assert not overlap(ego, diamond)
    assert overlap(ego, (3.3 - 0.25, 1.3 - 0.25, math.pi / 4, 2.0, 2.0))  # moved in by 0.35 m
    # the same configuration with the roles swapped: only the ego's axes separate
    assert not overlap(diamond, ego)
    # a long box crossing the ego at right angles overlaps although no corner is inside the other
    assert overlap(ego, (0.0, 0.0, math.pi / 2, 8.0, 0.5))
    # rotation by 180 deg changes nothing
    assert overlap(ego, (3.9, 0.0, math.pi, 4.0, 2.0)) and not overlap(ego, (4.01, 0.0, -math.pi, 4.0, 2.0))


def test_boxes_overlap_inflation_and_vectorised_answers():
    ego = (10.0, -3.0, 0.0, 4.5, 1.8)
    # end to end with a gap g: inflating both 4.5 m boxes by 15 % closes gaps below 0.675 m
    gaps = np.array([0.0, 0.3, 0.6, 0.7, 1.0])
    xs = 10.0 + 4.5 + gaps
    n = len(gaps)
    args = (xs, np.full(n, -3.0), np.zeros(n), np.full(n, 4.5), np.full(n, 1.8))
    assert boxes_overlap(ego, *args).tolist() == [True, True, True, False, False]
    assert COLLISION_INFLATE == 1.15
    assert boxes_overlap(ego, *args, inflate=1.0).tolist() == [True, False, False, False, False]
    # side by side 2.0 m apart (centres): the 1.8 m boxes only touch once inflated (2.07 m)
    assert overlap(ego, (10.0, -1.0, 0.0, 4.5, 1.8), inflate=COLLISION_INFLATE)
    assert not overlap(ego, (10.0, -1.0, 0.0, 4.5, 1.8), inflate=1.0)
    empty = boxes_overlap(ego, [], [], [], [], [])
    assert empty.shape == (0,) and empty.dtype == bool


# ---- metrics ---------------------------------------------------------------------------------------------
def _profile(tick):
    """Speed after each tick: 1 s at +2 m/s^2 from rest, then 1 s constant, then 0.5 s at -4 m/s^2."""
    n1, n2, n3 = round(1 / tick), round(1 / tick), round(0.5 / tick)
    v = [2.0 * tick * k for k in range(1, n1 + 1)]
    v += [v[-1]] * n2
    v += [v[-1] - 4.0 * tick * k for k in range(1, n3 + 1)]
    return np.array(v), (n1 - 1, n2, n3)


@pytest.mark.parametrize("tick", [0.05, 0.1])
def test_mean_abs_accel_and_jerk_use_the_true_tick(tick):
    v, (a_up, a_flat, a_down) = _profile(tick)
    acc = MetricsAccumulator(tick)
    for k, speed in enumerate(v):
        acc.add(speed, 0.1 if k == 3 else 0.0, 30.0 - k * 0.1, math.inf if k != 7 else 4.0)
    m = acc.finish(EpisodeMetrics("s", 1, "compact", None), Termination.SUCCESS, 2.5, 1.3, 42.0)
    diffs = a_up + a_flat + a_down                  # number of accelerations
    assert m.mean_abs_accel == pytest.approx((a_up * 2.0 + a_down * 4.0) / diffs)
    # jerk: one step 2 -> 0 (40 or 20 m/s^3) and one step 0 -> -4 (80 or 40 m/s^3)
    assert m.mean_abs_jerk == pytest.approx((2.0 / tick + 4.0 / tick) / (diffs - 1))
    assert m.ticks == len(v) and m.max_speed == pytest.approx(2.0) and m.mean_speed == pytest.approx(v.mean())
    assert m.peak_lat_accel == pytest.approx(v[3] * 0.1)
    assert m.min_gap == pytest.approx(30.0 - (len(v) - 1) * 0.1) and m.min_ttc == 4.0
    assert m.success and not m.collision and m.reason == "success"
    assert m.route_completion == 1.0 and m.time_taken == 2.5 and m.distance == 42.0


def test_metrics_of_a_one_tick_episode_are_zero_not_nan():
    acc = MetricsAccumulator(0.05)
    acc.add(3.0, 0.0, math.inf, math.inf)
    m = acc.finish(EpisodeMetrics("s", None, "compact", None), Termination.COLLISION, 0.05, -0.2, 0.1)
    assert m.mean_abs_accel == 0.0 and m.mean_abs_jerk == 0.0
    assert m.collision and not m.success and m.route_completion == 0.0
    assert Termination.COLLISION.is_failure and not Termination.TIMEOUT.is_failure
    assert not Termination.SUCCESS.is_failure


@pytest.mark.parametrize("tick", [0.05, 0.1])
def test_scene_metrics_match_the_recorded_kinematics(tick):
    cfg = get_scenario("single_lane_following").model_copy(update={"time_limit": 3.0})
    scene = Scene(cfg, sim=SimConfig(tick=tick), visuals=False)
    try:
        scene.reset(5)
        controls = [(0.0, 1.0)] * round(1.0 / tick) + [(0.0, -0.6)] * round(1.0 / tick) + [(0.0, 0.2)] * 100
        speeds, gaps, xy = [], [], [(scene.state.x, scene.state.y)]
        for u in controls:
            report = scene.step(u)
            speeds.append(scene.state.speed)
            gaps.append(scene.gap_ahead()[0])
            xy.append((scene.state.x, scene.state.y))
            if report.termination is not None:
                break
        assert report.termination is Termination.TIMEOUT
        m = scene.metrics()
        v = np.array(speeds)
        acc = np.diff(v) / tick
        assert m.ticks == len(v) == round(3.0 / tick)
        assert m.time_taken == pytest.approx(3.0)
        assert m.mean_abs_accel == pytest.approx(np.abs(acc).mean())
        assert m.mean_abs_jerk == pytest.approx(np.abs(np.diff(acc) / tick).mean())
        assert m.mean_abs_accel > 1.0  # full throttle then braking: a real signal, not noise
        assert m.min_gap == pytest.approx(min(gaps)) and math.isfinite(m.min_gap)
        assert m.distance == pytest.approx(np.sum(np.hypot(*np.diff(np.array(xy), axis=0).T)))
        assert m.reason == "timeout" and not m.success and m.scenario == "single_lane_following"
        assert 0.0 < m.route_completion < 0.2
    finally:
        scene.close()


# ---- terminations through the scene ------------------------------------------------------------------------
@pytest.fixture
def following():
    """Single-lane following with no traffic; tests add what they need."""
    scenes = []

    def make(**update):
        update.setdefault("zombies", ())
        scene = scene_for("single_lane_following", **update)
        scenes.append(scene)
        return scene

    yield make
    for s in scenes:
        s.close()


@pytest.mark.parametrize("zombie_kmh", [1.0, 10.0])
def test_driving_into_a_slow_leader_is_a_collision(following, zombie_kmh):
    scene = following(zombies=(ZombieGroup(path=SINGLE, count=1, first_s=45.0, start_speed=zombie_kmh,
                                            speed=zombie_kmh, speed_std=0.0),), ego_start_speed=30.0)
    scene.reset(0)
    end, states = run(scene, lambda s: (0.0, 0.6), 400)
    assert end is Termination.COLLISION
    t = scene.traffic
    xy, yaw = t.poses()
    others = (xy[t.active, 0], xy[t.active, 1], yaw[t.active], t.length[t.active], t.width[t.active])
    assert boxes_overlap(ego_box(scene), *others).any()
    assert not boxes_overlap(ego_box(scene, states[-2]), *others).any() or len(states) == 2
    # it is a real impact: the ego is on its lane, moving, and the uninflated boxes are within a metre
    gap = (scene.route.locate(*xy[t.active][0]).s - scene.route_pos.s
           - 0.5 * (scene.ego.model.length + t.length[t.active][0]))
    assert -0.5 < gap < 1.0 and scene.state.speed > 5.0
    assert abs(scene.route_pos.d) < 0.5


def test_steering_off_the_road_is_off_road(following):
    scene = following()
    scene.reset(1)
    end, states = run(scene, lambda s: keep_speed(s, 8.0, steer=-0.3), 400)
    assert end is Termination.OFF_ROAD
    net = scene.network
    assert not net.locate(states[-1].x, states[-1].y) and net.locate(states[-2].x, states[-2].y)
    assert states[-1].y < -3.5 < states[-2].y + 0.5  # crossed the road's right edge (y = -3.5)


def test_steering_into_the_oncoming_lane_is_wrong_way(following):
    scene = following()
    scene.reset(2)
    end, states = run(scene, lambda s: keep_speed(s, 8.0, steer=0.3), 400)
    assert end is Termination.WRONG_WAY
    on = scene.network.locate(states[-1].x, states[-1].y)
    assert [lane.id for lane, _, _ in on] == ["road:b0.2"]   # centre just over the centre line
    assert 0.0 < states[-1].y < 0.6


def test_placed_in_the_opposite_lane_heading_against_it_is_wrong_way(following):
    scene = following()
    scene.reset(3)
    scene.place_ego(100.0, 1.75, 0.0, 8.0)  # on road:b0.2 (which runs west), heading east
    end, _ = run(scene, lambda s: keep_speed(s, 8.0), 5)
    assert end is Termination.WRONG_WAY
    assert scene.time == pytest.approx(scene.sim.tick)


def test_at_rest_in_the_opposite_lane_is_a_route_violation_not_wrong_way(following):
    """Wrong way needs motion (> 1 m/s); a car standing there is simply off its route's corridor."""
    scene = following()
    scene.reset(3)
    scene.place_ego(100.0, 1.75, 0.0, 0.0)
    end, _ = run(scene, lambda s: (0.0, -1.0), 5)
    assert end is Termination.ROUTE_VIOLATION


def test_braking_to_rest_is_a_stall_after_stall_time(following):
    scene = following(stall_time=1.0, stall_speed=0.5)
    scene.reset(4)
    end, states = run(scene, lambda s: (0.0, -1.0), 400)
    assert end is Termination.STALL
    slow = [k for k, st in enumerate(states) if k > 0 and st.speed < 0.5]
    ticks_slow = len(states) - slow[0]
    assert ticks_slow == round(1.0 / scene.sim.tick)     # exactly stall_time below stall_speed
    assert all(st.speed < 0.5 for st in states[slow[0]:])


def test_reaching_the_goal_on_a_short_route_is_success(following):
    scene = following(ego_route=("road:f0.2",), ego_start_s=150.0, ego_start_speed=30.0, goal_length=20.0)
    scene.reset(5)
    assert scene.route.length == pytest.approx(200.0)
    end, states = run(scene, lambda s: keep_speed(s, 30 * KMH), 400)
    assert end is Termination.SUCCESS
    assert scene.route_pos.s >= 180.0
    assert scene.route.locate(states[-2].x, states[-2].y).s < 180.0
    m = scene.metrics()
    assert m.success and m.route_completion == pytest.approx(1.0) and m.reason == "success"


def test_time_limit_is_a_timeout(following):
    scene = following(time_limit=1.0)
    scene.reset(6)
    end, states = run(scene, lambda s: keep_speed(s, 25 * KMH), 400)
    assert end is Termination.TIMEOUT
    assert len(states) - 1 == round(1.0 / scene.sim.tick) and scene.time == pytest.approx(1.0)
    assert not scene.metrics().success
    with pytest.raises(RuntimeError, match="already ended"):
        scene.step((0.0, 0.0))


def test_going_straight_where_the_route_turns_left_is_a_route_violation():
    scene = scene_for("crossroad_turn_left", zombies=(), time_limit=60.0)
    try:
        scene.reset(7)
        assert scene.route.lane_ids[1] == "X:270_0>180_0"  # the left turn
        end, states = run(scene, lambda s: keep_speed(s, 8.0), 600)
        assert end is Termination.ROUTE_VIOLATION
        on = [lane.id for lane, _, _ in scene.network.locate(states[-1].x, states[-1].y)]
        assert "X:270_0>90_0" in on and "X:270_0>180_0" not in on  # on the straight connector only
        assert abs(states[-1].yaw - math.pi / 2) < 0.05            # still heading north, no swerve
    finally:
        scene.close()


def _junction_with_lane_neighbours() -> RoadNetwork:
    """Two same-direction lanes through a junction whose connectors are declared neighbours: the only
    kind of place where the corridor holds a lane that is outside the legal region."""
    net = RoadNetwork("legal_test")
    for name, (x0, x1, junction) in {"a": (0.0, 60.0, None), "j": (60.0, 90.0, "J"), "b": (90.0, 200.0, None)}.items():
        for k, y in ((0, -1.75), (1, -5.25)):
            net.add_lane(Lane(f"{name}{k}", StraightGeometry((x0, y), (x1, y)), junction=junction))
        net.set_neighbours(f"{name}0", f"{name}1")
    for k in (0, 1):
        net.connect(f"a{k}", f"j{k}")
        net.connect(f"j{k}", f"b{k}")
    return net


@pytest.mark.parametrize("x, expected", [(75.0, Termination.LEGAL_VIOLATION), (30.0, None)])
def test_changing_lane_inside_a_junction_is_a_legal_violation(monkeypatch, x, expected):
    monkeypatch.setitem(MAPS, "legal_test", _junction_with_lane_neighbours)
    cfg = get_scenario("single_lane_following").model_copy(update={
        "map": "legal_test", "ego_route": ("a1", "b1"), "zombies": (), "ego_start_s": 5.0})
    scene = Scene(cfg, visuals=False)
    try:
        scene.reset(8)
        assert scene.route.lane_ids == ["a1", "j1", "b1"]
        scene.place_ego(x, -1.75, 0.0, 5.0)   # on the left lane: in the junction (j0) or before it (a0)
        report = scene.step(keep_speed(scene, 5.0))
        assert report.termination is expected
    finally:
        scene.close()


# ---- bad controls ------------------------------------------------------------------------------------------
BAD_CONTROLS = [
    (math.nan, 0.0), (0.0, math.nan), (math.inf, 0.0), (0.0, -math.inf),
    (1.5, 0.0), (0.0, -1.01), (-1.0000001, 0.5),
    (0.1,), (0.1, 0.2, 0.3), (), np.zeros(3), [[0.1, 0.2], [0.3, 0.4]],
    "ab", None, ("left", 0.5), object(),
]


def _snapshot(scene: Scene):
    body, c = scene.ego.body_id, scene.client
    joints = [p.getJointState(body, j, physicsClientId=c)[:2] for j in range(p.getNumJoints(body, physicsClientId=c))]
    t = scene.traffic
    return (p.getBasePositionAndOrientation(body, physicsClientId=c), p.getBaseVelocity(body, physicsClientId=c),
            joints, scene.time, scene.state, scene.route_pos, t.s.tolist(), t.v.tolist(), t.a.tolist(),
            t.active.tolist(), len(scene._acc.speeds), scene.done)


def test_bad_controls_are_refused_and_leave_the_scene_untouched():
    base = get_scenario("crossroad_turn_left")
    scene = Scene(base, visuals=False)
    twin = Scene(base, visuals=False)
    try:
        scene.reset(9)
        twin.reset(9)
        for _ in range(10):  # moving, steering, traffic around
            scene.step((0.3, 0.5))
            twin.step((0.3, 0.5))
        before = _snapshot(scene)
        for u in BAD_CONTROLS:
            with pytest.raises(ValueError):
                scene.step(u)
            assert _snapshot(scene) == before, u
        # nothing leaked into the next tick either (e.g. a half-applied steering command)
        for _ in range(5):
            scene.step((-0.2, 0.1))
            twin.step((-0.2, 0.1))
        assert _snapshot(scene) == _snapshot(twin)
    finally:
        scene.close()
        twin.close()


def test_bad_control_messages_say_what_is_wrong():
    scene = scene_for("single_lane_following")
    try:
        scene.reset(0)
        with pytest.raises(ValueError, match="NaN or infinity"):
            scene.step((math.nan, 0.0))
        with pytest.raises(ValueError, match="out of range"):
            scene.step((0.0, 2.0))
        with pytest.raises(ValueError, match="2 values"):
            scene.step((0.0, 0.0, 0.0))
        with pytest.raises(ValueError, match="two numbers"):
            scene.step("ab")
    finally:
        scene.close()


def test_boxes_that_overlap_always_lie_within_the_scenes_prefilter_distance():
    from moddec.common.sim.outcome import COLLISION_INFLATE

    rng = np.random.default_rng(0)
    n = 20000
    length, width = rng.uniform(3.0, 12.0, n), rng.uniform(1.5, 2.6, n)
    x, y, yaw = rng.uniform(-9, 9, n), rng.uniform(-9, 9, n), rng.uniform(-np.pi, np.pi, n)
    ego = (0.0, 0.0, 0.3, 4.6, 1.9)
    hit = boxes_overlap(ego, x, y, yaw, length, width)
    reach = 0.5 * COLLISION_INFLATE * (np.hypot(4.6, 1.9) + np.hypot(length, width))   # Scene._check's
    assert hit.sum() > 1000 and (np.hypot(x, y)[hit] <= reach[hit]).all()
    assert (np.hypot(x, y)[hit] > 0.8 * reach[hit]).any()    # the bound is tight enough to matter
