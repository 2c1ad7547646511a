"""The rule-based decision module: RSS car following, RSS gap acceptance at merges and crossings,
and the paper's three-stage overtake (follow; change left when RSS distances allow; return right
when safe). It reads the scene's ground truth (perception is out of scope) and outputs decisions
for the same planner and controller as the learned module.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from moddec.common.sim.perception import Neighbour, lane_neighbours
from moddec.common.sim.scene import Scene
from moddec.common.stack.decision import KEEP, DecisionMasks, DecisionSpace
from moddec.common.stack.junction import conflicts_ahead
from moddec.common.stack.agent import AgentOutput
from moddec.common.stack import rss

LEFT, RIGHT = 0, 2


@dataclass(frozen=True)
class RuleConfig:
    rss: rss.RSSParams = field(default_factory=rss.RSSParams)
    cruise_speed: float = 30.0 / 3.6      # m/s, the basket driven on free road
    follow_margin: float = 1.5            # follow at the leader's speed inside margin * RSS distance ...
    follow_release: float = 2.5           # ... until the gap exceeds release * RSS distance
    close_release: float = 1.2            # closer than the RSS distance: no faster than the leader (rounded down)
    # until the gap exceeds this many RSS distances (at the bare distance the choice flipped every few ticks)
    junction_lookahead: float = 60.0      # m before a stop line where the ego starts to care
    decision_zone: float = 6.0            # m before the stop line where gaps are judged
    creep_zone: float = 12.0              # m before it: from here the ego approaches at creep_speed, so that
    creep_speed: float = 10.0 / 3.6       # m/s  a stop decided in the decision zone ends before the line
    approach_speed: float = 20.0 / 3.6    # m/s towards a stop line with priority traffic about
    crossing_margin: float = 1.5          # s between the ego clearing a crossing and a car arriving
    merge_response: float = 1.0           # s, response time granted to the car a junction merge puts behind us:
    # it has watched the ego wait at the stop line, unlike the car behind a lane change (rss.rho_other)
    overtake_trigger_gap: float = 45.0    # m: a slow leader this close starts an overtake
    overtake_speed_deficit: float = 5.0 / 3.6
    overtake_speed: float = 40.0 / 3.6
    basket_hysteresis: float = 0.6        # keep the last speed basket while the wanted speed stays within
    # this share of a basket step of it (a leader at 15 km/h must not flip the choice between 10 and 20)

    def __post_init__(self) -> None:
        if not 0.0 <= self.decision_zone <= self.creep_zone <= self.junction_lookahead:
            raise ValueError("need 0 <= decision_zone <= creep_zone <= junction_lookahead")
        if min(self.cruise_speed, self.creep_speed, self.approach_speed, self.merge_response) <= 0.0:
            raise ValueError("cruise, creep and approach speeds and merge_response must be > 0")
        if not 1.0 <= self.close_release <= self.follow_margin <= self.follow_release:
            raise ValueError("need 1 <= close_release <= follow_margin <= follow_release (multiples of the RSS distance)")
        if not 0.0 <= self.basket_hysteresis < 1.0:
            raise ValueError(f"basket_hysteresis must be in [0, 1), got {self.basket_hysteresis}")


def _nearest_basket(values, target: float, below: bool = False) -> int:
    values = np.asarray(values, dtype=float)
    if below:
        ok = np.flatnonzero(values <= target + 1e-6)
        if len(ok):
            return int(ok[np.argmax(values[ok])])
        return int(np.argmin(values))
    return int(np.argmin(np.abs(values - target)))


def _allowed_below(mask: np.ndarray, k: int) -> int:
    """``k`` if ``mask`` allows it, else the largest allowed index below it, else the smallest allowed
    (baskets are sorted: below is slower, or nearer)."""
    if mask[k]:
        return k
    allowed = np.flatnonzero(mask)
    return int(allowed[allowed < k].max()) if (allowed < k).any() else int(allowed.min())


class RuleBasedAgent:
    reads_observation = False   # it reads the scene (privileged), not the observation

    def __init__(self, space: DecisionSpace | None = None, cfg: RuleConfig | None = None) -> None:
        self.space = space or DecisionSpace()
        self.cfg = cfg or RuleConfig()
        self._baskets = np.asarray(self.space.target_speeds, dtype=float)
        levels = np.unique(self._baskets)
        self._basket_step = float(np.min(np.diff(levels))) if len(levels) > 1 else 1.0  # the hysteresis unit
        self.reset(None)

    def reset(self, scene: Scene | None) -> None:
        self.stage = "follow"   # overtake stage: follow -> left -> pass -> right -> follow
        self.overtaken: int | None = None
        self.following = False
        self.close = False
        self.speed_basket: int | None = None

    def _side_is_faster(self, scene: Scene, side, leader: Neighbour) -> bool:
        """Overtaking only pays if the lane beside is not held up by a car as slow as the leader."""
        lane, offset = side
        front, _ = lane_neighbours(scene, offset, lane.width)
        return front is None or front.speed > leader.speed + self.cfg.overtake_speed_deficit \
            or front.gap > self.cfg.overtake_trigger_gap + leader.gap

    def _passed(self, scene: Scene, side) -> bool:
        """The overtaken car is behind the ego in the lane to return to (or has left the road)."""
        if self.overtaken is None or not scene.traffic.active[self.overtaken]:
            return True
        lane, offset = side
        front, _ = lane_neighbours(scene, offset, lane.width)
        return front is None or front.slot != self.overtaken

    # ---- rules --------------------------------------------------------------------------------
    def _follow_speed(self, v_ego: float, leader: Neighbour | None, desired: float) -> tuple[float, bool]:
        """Target speed and whether it must be rounded down (closer than the RSS distance).

        Following starts inside ``follow_margin`` x the RSS distance and ends only beyond
        ``follow_release`` x it; being closer than the distance itself ends beyond ``close_release``
        x it (hysteresis, so the decision does not chatter between baskets)."""
        if leader is None:
            self.following = self.close = False
            return desired, False
        d_min = rss.longitudinal_same_direction(v_ego, max(leader.speed, 0.0), self.cfg.rss)
        self.close = leader.gap < (self.cfg.close_release if self.close else 1.0) * d_min
        if self.close:
            self.following = True
            # no faster than the leader (its speed rounded down to a basket) lets the gap open again;
            # below half the distance, stop (its speed minus a margin rounded down to 0 at every tick
            # the gap dipped under d_min, and the choice flipped between stop and 20 km/h)
            return (0.0 if leader.gap < 0.5 * d_min else max(0.0, leader.speed)), True
        limit = self.cfg.follow_release if self.following else self.cfg.follow_margin
        self.following = leader.gap < limit * d_min
        return (min(desired, leader.speed), False) if self.following else (desired, False)

    def _junction(self, scene: Scene) -> tuple[float | None, float | None]:
        """(distance to the stop line where the ego must wait or None, speed cap or None).

        Far from a stop line with priority traffic the ego approaches at ``approach_speed``, within
        ``creep_zone`` at ``creep_speed`` (the smallest goal distance is 10 m: a stop decided later
        at approach speed ran over the line); within ``decision_zone`` of it, it judges every
        conflict: a merge needs the RSS gap to the car that will be behind it once merged, a
        crossing needs the car to arrive ``crossing_margin`` after the ego has cleared the point.
        Several stop lines ahead: the lowest cap holds."""
        tr = scene.traffic
        cap = None
        for c in conflicts_ahead(scene, self.cfg.junction_lookahead):
            to_stop, to_point = c.to_stop, c.to_point
            if to_stop > self.cfg.decision_zone:
                v_cap = self.cfg.approach_speed if to_stop > self.cfg.creep_zone else self.cfg.creep_speed
                cap = v_cap if cap is None else min(cap, v_cap)
                continue
            v_avg = max(0.5 * (scene.state.speed + self.cfg.cruise_speed), 2.0)
            t_clear = (max(to_point, 0.0) + scene.ego.model.length + 2.0) / v_avg
            for i, dist in zip(c.slots, c.dists):
                v_z = float(tr.v[i])
                if dist < 0.0:
                    if c.merge and -dist < rss.longitudinal_same_direction(self.cfg.cruise_speed, v_z, self.cfg.rss):
                        return max(to_stop, 0.0), cap  # just merged ahead of us: let it get away first
                    continue
                if c.merge:
                    need = v_z * t_clear + rss.longitudinal_same_direction(v_z, self.cfg.cruise_speed, self.cfg.rss,
                                                                           rho=self.cfg.merge_response)  # it is behind us
                else:
                    need = v_z * (t_clear + self.cfg.crossing_margin)
                if dist < need:
                    return max(to_stop, 0.0), cap
        return None, cap

    def act(self, obs, masks: DecisionMasks, scene: Scene) -> AgentOutput:
        cfg, space = self.cfg, self.space
        route, rp, st = scene.route, scene.route_pos, scene.state
        lane, offset = route.lane_at(rp)
        limit = route.lanes[rp.index].speed_limit
        desired = min(cfg.cruise_speed, limit)
        leader, _ = lane_neighbours(scene, offset, lane.width)
        lateral = KEEP

        # overtake in the paper's three stages: follow; change left when the RSS distances to the
        # cars in the left lane allow; pass, and return right once the gap behind in the home lane is safe
        section = route.section_offsets(rp.index)
        idx = next(k for k, (ln, _) in enumerate(section) if ln is lane)
        home = next(k for k, (ln, _) in enumerate(section) if ln is route.lanes[rp.index])
        if self.stage == "follow" and idx == home and leader is not None and masks.lateral[LEFT] \
                and leader.gap < cfg.overtake_trigger_gap and leader.speed < desired - cfg.overtake_speed_deficit \
                and rss.side_is_safe(scene, section[idx - 1], st.speed, cfg.rss) \
                and self._side_is_faster(scene, section[idx - 1], leader):
            self.stage = "left"
            self.overtaken = leader.slot
        if self.stage == "left":
            if idx < home:
                self.stage = "pass"
            elif masks.lateral[LEFT]:
                lateral = LEFT
            else:
                self.stage = "follow"  # the lane change became illegal: give it up
        if self.stage == "pass":
            desired = min(max(desired, cfg.overtake_speed), limit)
            if idx >= home:
                self.stage = "follow"
            elif masks.lateral[RIGHT] and self._passed(scene, section[idx + 1]) \
                    and rss.side_is_safe(scene, section[idx + 1], st.speed, cfg.rss):
                self.stage = "right"
        if self.stage == "right":
            if idx >= home:
                self.stage = "follow"
            elif masks.lateral[RIGHT]:
                lateral = RIGHT
            else:
                self.stage = "pass"

        if lateral != KEEP:
            target_off = section[idx - 1][1] if lateral == LEFT else section[idx + 1][1]
            width = (section[idx - 1] if lateral == LEFT else section[idx + 1])[0].width
            leader, _ = lane_neighbours(scene, target_off, width)
        stop_at, cap = self._junction(scene)
        if cap is not None:
            desired = min(desired, cap)
        speed, round_down = self._follow_speed(st.speed, leader, desired)
        goal = 20.0
        if stop_at is not None:
            speed, round_down = 0.0, True
            goal = max(stop_at, 1.0)
        # where the safety masks are stricter: the fastest allowed speed below, the farthest allowed goal
        k = _allowed_below(masks.speed, self._speed_basket(speed * 3.6, round_down))
        self.speed_basket = k
        if space.target_speeds[k] == 0.0 and leader is not None and stop_at is None:
            goal = max(leader.gap - 3.0, 1.0)  # stopping for the car ahead: behind it
        g = _allowed_below(masks.distance, _nearest_basket(space.goal_distances, goal, below=True))
        return AgentOutput((lateral if masks.lateral[lateral] else KEEP, g, k))

    def _speed_basket(self, kmh: float, round_down: bool) -> int:
        """The basket for ``kmh``: the nearest (or the fastest not above it when ``round_down``), but
        the previous one while the wanted speed stays near it (hysteresis against chatter)."""
        baskets = self._baskets
        k = _nearest_basket(baskets, kmh, below=round_down)
        prev = self.speed_basket
        if prev is None or prev == k or (round_down and baskets[prev] > kmh + 1e-6):
            return k
        return prev if abs(kmh - baskets[prev]) <= self.cfg.basket_hysteresis * self._basket_step else k
