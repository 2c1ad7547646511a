"""The rule-based decision module: RSS car following, RSS gap acceptance at merges and crossings,
and the paper's three-stage overtake (follow; change left when RSS distances allow; return right
when safe). It reads the scene's ground truth (perception is out of scope) and outputs decisions
for the same planner and controller as the learned module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.sim.scene import Scene
from common.stack.decision import KEEP, DecisionMasks, DecisionSpace
from common.stack.rollout import AgentOutput
from common.stack import rss

LEFT, RIGHT = 0, 2


@dataclass(frozen=True)
class RuleConfig:
    rss: rss.RSSParams = field(default_factory=rss.RSSParams)
    cruise_speed: float = 30.0 / 3.6      # m/s, the basket driven on free road
    follow_margin: float = 1.5            # follow at the leader's speed inside margin * RSS distance
    junction_lookahead: float = 60.0      # m before a stop line where yielding starts
    crossing_margin: float = 1.5          # s between the ego clearing a crossing and a car arriving
    overtake_trigger_gap: float = 45.0    # m: a slow leader this close starts an overtake
    overtake_speed_deficit: float = 5.0 / 3.6
    overtake_speed: float = 40.0 / 3.6


@dataclass(frozen=True)
class Neighbour:
    slot: int
    gap: float     # bumper to bumper along the route, > 0 ahead, < 0 behind
    speed: float   # along the route


def _nearest_basket(values, target: float, below: bool = False) -> int:
    values = np.asarray(values, dtype=float)
    if below:
        ok = np.flatnonzero(values <= target + 1e-6)
        if len(ok):
            return int(ok[np.argmax(values[ok])])
        return int(np.argmin(values))
    return int(np.argmin(np.abs(values - target)))


class RuleBasedAgent:
    def __init__(self, space: DecisionSpace | None = None, cfg: RuleConfig | None = None) -> None:
        self.space = space or DecisionSpace()
        self.cfg = cfg or RuleConfig()
        self.overtaking = False

    def reset(self, scene: Scene) -> None:
        self.overtaking = False

    # ---- perception from the scene ------------------------------------------------------------
    def _lane_neighbours(self, scene: Scene, offset: float, width: float) -> tuple[Neighbour | None, Neighbour | None]:
        """Nearest car ahead and behind in the lane at ``offset`` from the route lane."""
        tr, route, rp = scene.traffic, scene.route, scene.route_pos
        act = np.flatnonzero(tr.active)
        ahead = behind = None
        for i in act:
            x, y = scene.traffic_xy[i]
            if math.hypot(x - scene.state.x, y - scene.state.y) > 100.0:
                continue
            zp = route.locate(x, y, rp.index)
            if abs(zp.d - offset) > width / 2 + 0.3 or zp.s_lane < -5.0 or zp.s_lane > route.lanes[zp.index].length + 5.0:
                continue
            gap = zp.s - rp.s
            half = (scene.ego.model.length + tr.length[i]) / 2
            v = tr.v[i] * math.cos(float(scene.traffic_yaw[i] - route.heading(zp.s)[0]))
            if gap > 0 and (ahead is None or gap - half < ahead.gap):
                ahead = Neighbour(int(i), gap - half, v)
            elif gap <= 0 and (behind is None or gap + half > behind.gap):
                behind = Neighbour(int(i), gap + half, v)
        return ahead, behind

    # ---- rules --------------------------------------------------------------------------------
    def _follow_speed(self, v_ego: float, leader: Neighbour | None, desired: float) -> float:
        if leader is None:
            return desired
        d_min = rss.longitudinal_same_direction(v_ego, max(leader.speed, 0.0), self.cfg.rss)
        if leader.gap < d_min:
            return 0.0 if leader.gap < 0.5 * d_min else max(0.0, leader.speed - 2.0)
        if leader.gap < self.cfg.follow_margin * d_min:
            return min(desired, leader.speed)
        return desired

    def _junction_blocked(self, scene: Scene) -> float | None:
        """Distance to the stop line where the ego must wait, or None when it may go."""
        route, rp, tr = scene.route, scene.route_pos, scene.traffic
        v_ego = max(scene.state.speed, 1.0)
        for k, c in enumerate(tr.conflicts):
            if c.yield_lane not in route.lane_ids[rp.index:rp.index + 6]:
                continue
            stop_idx = route.lane_ids.index(c.stop_lane) if c.stop_lane in route.lane_ids else None
            yield_idx = route.lane_ids.index(c.yield_lane)
            to_stop = (route.starts[stop_idx] - rp.s) if stop_idx is not None else -1.0
            to_point = route.starts[yield_idx] + c.yield_s - rp.s
            if to_point < -(scene.ego.model.length + 2.0) or to_stop > self.cfg.junction_lookahead:
                continue
            braking = v_ego ** 2 / (2 * self.cfg.rss.brake_min)
            if to_stop < braking - 1.0 and to_stop < 0.0 or to_stop < -0.5:
                continue  # committed: past the stop line
            slots, dists = tr.approach_distances(k)
            # time the ego needs to reach and clear the point from here (starting slowly if stopped)
            v_avg = max(0.5 * (scene.state.speed + self.cfg.cruise_speed), 2.0)
            t_clear = (max(to_point, 0.0) + scene.ego.model.length + 2.0) / v_avg
            merge = math.isclose(c.yield_s, route.lanes[yield_idx].length)
            for i, dist in zip(slots, dists):
                v_z = float(tr.v[i])
                if dist < 0.0:
                    if merge and -dist < rss.longitudinal_same_direction(self.cfg.cruise_speed, v_z, self.cfg.rss):
                        return max(to_stop, 0.0)  # just merged ahead of us: keep the RSS gap
                    continue
                if merge:
                    need = v_z * t_clear + rss.longitudinal_same_direction(v_z, self.cfg.cruise_speed, self.cfg.rss)
                else:
                    need = v_z * (t_clear + self.cfg.crossing_margin)
                if dist < need:
                    return max(to_stop, 0.0)
        return None

    def act(self, obs, masks: DecisionMasks, scene: Scene) -> AgentOutput:
        cfg, space = self.cfg, self.space
        route, rp, st = scene.route, scene.route_pos, scene.state
        lane, offset = route.lane_at(rp)
        limit = route.lanes[rp.index].speed_limit
        desired = min(cfg.cruise_speed, limit)
        leader, _ = self._lane_neighbours(scene, offset, lane.width)
        lateral = KEEP

        # overtake: stage 1 follow; stage 2 change left when RSS allows; stage 3 return right
        section = route.section_offsets(rp.index)
        idx = next(k for k, (ln, _) in enumerate(section) if ln is lane)
        home = next(k for k, (ln, _) in enumerate(section) if ln is route.lanes[rp.index])
        if idx > home or (not self.overtaking and leader is not None and leader.gap < cfg.overtake_trigger_gap
                          and leader.speed < desired - cfg.overtake_speed_deficit and masks.lateral[LEFT]):
            left_lane, left_off = section[idx - 1] if idx > 0 else (None, None)
            if left_lane is not None and masks.lateral[LEFT]:
                front, rear = self._lane_neighbours(scene, left_off, left_lane.width)
                ok_front = front is None or front.gap > rss.longitudinal_same_direction(st.speed, front.speed, cfg.rss)
                ok_rear = rear is None or -rear.gap > rss.longitudinal_same_direction(rear.speed, st.speed, cfg.rss)
                if ok_front and ok_rear:
                    lateral = LEFT
                    self.overtaking = True
        elif self.overtaking and idx < home and masks.lateral[RIGHT]:
            right_lane, right_off = section[idx + 1]
            front, rear = self._lane_neighbours(scene, right_off, right_lane.width)
            ok_front = front is None or front.gap > rss.longitudinal_same_direction(st.speed, front.speed, cfg.rss)
            ok_rear = rear is None or -rear.gap > rss.longitudinal_same_direction(rear.speed, st.speed, cfg.rss)
            if ok_front and ok_rear:
                lateral = RIGHT
        if self.overtaking and idx < home:
            desired = min(max(desired, cfg.overtake_speed), limit)
        if self.overtaking and idx == home and lateral == KEEP:
            self.overtaking = False

        if lateral != KEEP:
            target_off = section[idx - 1][1] if lateral == LEFT else section[idx + 1][1]
            width = (section[idx - 1] if lateral == LEFT else section[idx + 1])[0].width
            leader, _ = self._lane_neighbours(scene, target_off, width)
        speed = self._follow_speed(st.speed, leader, desired)
        goal = 20.0
        stop_at = self._junction_blocked(scene)
        if stop_at is not None:
            speed = 0.0
            goal = max(stop_at, 1.0)
        if speed == 0.0 and leader is not None and stop_at is None:
            goal = max(leader.gap - 3.0, 1.0)
        return AgentOutput((lateral, _nearest_basket(space.goal_distances, goal, below=True),
                            _nearest_basket(space.target_speeds, speed * 3.6, below=True)))
