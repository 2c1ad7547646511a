"""The rule-based decision module on the paper's scenarios, and the RSS distances it uses."""

import numpy as np
import pytest

from moddec.common.config import vehicle_model
from moddec.common.scenarios import ZombieGroup, get_scenario
from moddec.common.sim.scene import ZOMBIE_SIZE, Scene
from moddec.common.stack import rss
from moddec.common.stack.rollout import generate_traj
from moddec.common.stack.rule_based import LEFT, RIGHT, RuleBasedAgent, RuleConfig

SEEDS = (0, 1, 2)
LANE_WIDTH = 3.5


def _run(cfg, seed, pin=None, lanes=False):
    """One rule-based episode; per tick (time, route s, route d, speed, route lane index, slot 0's path s),
    and (``lanes``) the lanes of the active zombies."""
    scene = Scene(cfg, visuals=False)
    track, zombies = [], []

    def on_tick(sc):
        if pin is not None:
            pin(sc)
        rp = sc.route_pos
        track.append((sc.time, rp.s, rp.d, sc.state.speed, rp.index, sc.traffic.s[0]))
        if lanes:
            idx, _ = sc.traffic.lane_positions()
            zombies.append([sc.network.lanes[int(idx[i])].id for i in np.flatnonzero(sc.traffic.active)])

    try:
        r = generate_traj(scene, RuleBasedAgent(), seed, on_tick=on_tick)
        return r, np.array(track), zombies, scene.route
    finally:
        scene.close()


_cache: dict = {}


def episode(name: str, seed: int):
    if (name, seed) not in _cache:
        _cache[name, seed] = _run(get_scenario(name), seed)
    return _cache[name, seed]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["single_lane_following", "two_lane_following", "overtake"])
@pytest.mark.parametrize("seed", SEEDS)
def test_reaches_the_goal_without_collision(name, seed):
    r, track, _, _ = episode(name, seed)
    assert r.termination == "success", r.metrics
    assert not r.metrics.collision and r.metrics.min_gap > 1.0
    assert r.planner_fallbacks == 0


@pytest.mark.parametrize("seed", SEEDS)
def test_overtake_changes_to_the_left_lane_and_back(seed):
    r, track, _, _ = episode("overtake", seed)
    d = track[:, 2]
    lat = r.decision[:, 0]
    first_left = int(np.argmax(lat == LEFT))
    assert lat[first_left] == LEFT
    in_left = np.flatnonzero(np.abs(d - LANE_WIDTH) < 0.3)   # centred in the fast lane
    assert len(in_left) * 0.05 > 3.0                          # ... for a while
    back = np.flatnonzero((np.arange(len(d)) > in_left[-1]) & (np.abs(d) < 0.3))
    first_right = int(np.flatnonzero(lat == RIGHT).min())
    assert len(back) and first_right > first_left
    ahead = track[first_right, 1] - track[first_right, 5]       # the slow leader drives the ego's route
    assert ahead > 5.0                                          # back right only once it is passed
    assert np.abs(d[-50:]).max() < 0.3                        # finishes in its own lane
    assert d.max() < LANE_WIDTH + 0.5 and d.min() > -0.5      # never strays beyond either lane


def test_overtake_decisions_do_not_chatter():
    for seed in SEEDS:
        lat = episode("overtake", seed)[0].decision[:, 0]
        assert np.sum(lat[1:] != lat[:-1]) <= 4  # keep, left, keep, right, keep


@pytest.mark.parametrize("seed", SEEDS)
def test_two_lane_following_does_not_drive_on_the_lane_line(seed):
    r, track, _, _ = episode("two_lane_following", seed)
    on_line = np.abs(np.abs(track[:, 2]) - LANE_WIDTH / 2) < 0.6
    assert on_line.sum() * 0.05 < 5.0
    lat = r.decision[:, 0]
    assert np.sum(lat[1:] != lat[:-1]) <= 10


@pytest.mark.parametrize("seed", SEEDS)
def test_following_a_car_between_two_baskets_does_not_flip_the_speed_decision(seed):
    speed = episode("two_lane_following", seed)[0].decision[:, 2]  # leaders at 18 +- 1 km/h
    assert np.mean(speed[1:] != speed[:-1]) < 0.05  # it flipped at 18-57 % of ticks at the bare RSS distance


def test_closer_than_the_rss_distance_holds_until_the_gap_has_opened_by_the_release():
    from moddec.common.sim.perception import Neighbour
    agent = RuleBasedAgent()
    v, v_lead = 5.0, 5.0
    d_min = rss.longitudinal_same_direction(v, v_lead, agent.cfg.rss)
    at = lambda gap: agent._follow_speed(v, Neighbour(0, gap, v_lead), 30 / 3.6)  # noqa: E731
    assert at(1.1 * d_min) == (v_lead, False)   # not yet close: follow, nearest basket
    assert at(0.9 * d_min) == (v_lead, True)    # close: rounded down
    assert at(1.1 * d_min) == (v_lead, True)    # still close inside close_release (1.2) x d_min
    assert at(1.3 * d_min) == (v_lead, False)   # released
    assert at(0.4 * d_min) == (0.0, True)       # below half of it: stop


@pytest.mark.slow
@pytest.mark.parametrize("name,seed", [("crossroad_merge@21", 0), ("crossroad_merge@25", 1)])
def test_yields_at_the_stop_line_and_merges_safely(name, seed):
    """The ego approaches the stop line slowly, enters only when the RSS gap to the car that will
    be behind it holds, and merges without a collision."""
    cfg = get_scenario(name)
    r, track, zombies, route = _run(cfg, seed, lanes=True)
    assert r.termination == "success" and not r.metrics.collision
    junction = next(i for i, ln in enumerate(route.lanes) if ln.junction is not None)
    stop_s = route.starts[junction]
    s, v = track[:, 1], track[:, 3]
    at_line = (s > stop_s - 6.0) & (s < stop_s)
    assert at_line.any() and v[at_line].min() < 15 / 3.6          # slowed to the approach speed or below
    enter = int(np.argmax(s > stop_s + 1.0))
    assert v[enter] < 20 / 3.6                                    # crept in, did not barrel through


def test_stops_behind_a_stopped_leader():
    base = get_scenario("single_lane_following")
    group = ZombieGroup(path=base.ego_route, count=1, first_s=70.0, start_speed=0.0, speed=1.0, speed_std=0.0)
    cfg = base.model_copy(update={"zombies": (group,), "time_limit": 25.0})

    def pin(sc):  # hold the leader exactly where it started
        sc.traffic.s[0], sc.traffic.v[0] = 70.0, 0.0
        sc.traffic_xy, sc.traffic_yaw = sc.traffic.poses()

    r, track, _, _ = _run(cfg, 0, pin)
    assert not r.metrics.collision and r.termination in ("timeout", "stall")
    v = track[:, 3]
    assert v[-100:].max() < 0.1                                 # at rest for the last 5 s
    gap = 70.0 - track[-1, 1] - (ZOMBIE_SIZE[0] + vehicle_model(r.metrics.vehicle).length) / 2
    assert 1.0 < gap < 12.0 and r.metrics.min_gap > 1.0
    assert r.control[-100:, 1].max() < 0.0                      # held on the brake


# ---- RSS: the formulas, computed by hand ------------------------------------------------------

def test_rss_same_direction_by_hand():
    p = rss.RSSParams()  # rho 1, a 3.5, b_min 4, b_max 8
    # 10*1 + 3.5/2 + 13.5^2/8 - 10^2/16 = 10 + 1.75 + 22.78125 - 6.25
    assert rss.longitudinal_same_direction(10.0, 10.0, p) == pytest.approx(28.28125)
    # 0 + 1.75 + 3.5^2/8 - 20^2/16 = 1.75 + 1.53125 - 25 < 0 -> clipped to 0
    assert rss.longitudinal_same_direction(0.0, 20.0, p) == 0.0
    # rho override 2: 5*2 + 3.5*4/2 + (5+7)^2/8 - 0 = 10 + 7 + 18
    assert rss.longitudinal_same_direction(5.0, 0.0, p, rho=2.0) == pytest.approx(35.0)
    q = rss.RSSParams(rho=0.5, accel_max=2.0, brake_min=5.0, brake_max=10.0)
    # 20*0.5 + 2*0.25/2 + 21^2/10 - 15^2/20 = 10 + 0.25 + 44.1 - 11.25
    assert rss.longitudinal_same_direction(20.0, 15.0, q) == pytest.approx(43.1)


def test_a_lane_change_gap_gives_the_car_behind_the_longer_response_time():
    p = rss.RSSParams()  # rho 1 (ego), rho_other 2
    behind_at_rho1 = rss.longitudinal_same_direction(15.0, 10.0, p)             # 53.3 m
    behind_at_rho2 = rss.longitudinal_same_direction(15.0, 10.0, p, rho=2.0)    # 91.3 m
    gap = 0.5 * (behind_at_rho1 + behind_at_rho2)  # enough for a 1 s driver, not for a 2 s one
    assert not rss.lane_gap_is_safe(10.0, None, (gap, 15.0), p)
    assert rss.lane_gap_is_safe(10.0, None, (behind_at_rho2 + 0.1, 15.0), p)
    ahead = rss.longitudinal_same_direction(10.0, 15.0, p)  # the ego behind the car ahead: rho 1
    assert rss.lane_gap_is_safe(10.0, (ahead + 0.1, 15.0), None, p) and not rss.lane_gap_is_safe(10.0, (ahead - 0.1, 15.0), None, p)


def test_rss_opposite_directions_by_hand():
    p = rss.RSSParams()  # rho 1, a 3.5, b_min 4, b_min_correct 3
    # v1 10 -> 13.5, |v2| 5 -> 8.5: 23.5/2 + 13.5^2/6 + 13.5/2 + 8.5^2/8
    assert rss.longitudinal_opposite(10.0, -5.0, p) == pytest.approx(11.75 + 30.375 + 6.75 + 9.03125)
    assert rss.longitudinal_opposite(10.0, 5.0, p) == rss.longitudinal_opposite(10.0, -5.0, p)
    # both at rest: 3.5/2 + 3.5^2/6 + 3.5/2 + 3.5^2/8
    assert rss.longitudinal_opposite(0.0, 0.0, p) == pytest.approx(1.75 + 12.25 / 6 + 1.75 + 12.25 / 8)


def test_rss_lateral_by_hand():
    p = rss.RSSParams()  # rho 1, a_lat 0.2, b_lat 0.8, mu 0.1
    # towards each other: v1 0.5 -> 0.7, v2 -0.3 -> -0.5:
    # 0.1 + [1.2/2 + 0.49/1.6 - (-0.8/2 - 0.25/1.6)] = 0.1 + 0.6 + 0.30625 + 0.4 + 0.15625
    assert rss.lateral(0.5, -0.3, p) == pytest.approx(1.5625)
    # apart: v1 -1 -> -0.8, v2 1 -> 0.8: [-1.8/2 + 0.64/1.6 - (1.8/2 - 0.64/1.6)] = -1 -> clipped: mu only
    assert rss.lateral(-1.0, 1.0, p) == pytest.approx(0.1)
    q = rss.RSSParams(rho=0.5, lat_accel_max=1.0, lat_brake_min=2.0, mu=0.3)
    # v1 1 -> 1.5, v2 0 -> -0.5: 0.3 + [2.5/2*0.5 + 2.25/4 - (-0.5/2*0.5 - 0.25/4)]
    assert rss.lateral(1.0, 0.0, q) == pytest.approx(0.3 + 0.625 + 0.5625 + 0.125 + 0.0625)


def test_speed_baskets_keep_their_choice_near_it_but_never_above_a_round_down():
    agent = RuleBasedAgent()                          # baskets 0, 10, 20, 30, 40 km/h; hysteresis 0.6 x 10
    assert agent._speed_basket(15.0, False) == 1      # a tie, first time: the nearest
    agent.speed_basket = 2
    assert agent._speed_basket(15.0, False) == 2      # a leader at 15 km/h does not flip 20 -> 10 ...
    assert agent._speed_basket(13.0, False) == 1      # ... until it is 7 km/h away
    assert agent._speed_basket(15.0, True) == 1       # closer than the RSS distance: never above the wish
    agent.speed_basket = 1
    assert agent._speed_basket(15.5, False) == 1 and agent._speed_basket(16.5, False) == 2


def test_rule_config_refuses_inconsistent_zones():
    with pytest.raises(ValueError, match="creep_zone"):
        RuleConfig(creep_zone=3.0)
    with pytest.raises(ValueError, match="basket_hysteresis"):
        RuleConfig(basket_hysteresis=1.0)
    with pytest.raises(ValueError, match="close_release"):
        RuleConfig(close_release=0.9)
