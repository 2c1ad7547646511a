"""The decision space: which lane, how far, how fast — three independent categoricals.

A decision is three indices (lateral, goal distance, target speed). The speed head holds fixed
speeds and, with ``follow``, a last class that follows the car ahead: its speed, corrected
towards a time gap (``follow_speed``), so that one decision, held, follows a leader at any speed
(with fixed speeds alone a leader between two of them is followed only by switching between
them). Masks remove what is illegal
at the current state (no lane on that side, a solid line, inside or close to a junction, a speed
above the limit) and, with ``safety``, what is unsafe by RSS: while the gap to the car ahead is
below the RSS distance only speeds up to the leader's stay allowed (below half of it only the
lowest), and a lane change needs an RSS-safe gap in the lane it goes to; with ``junction_safety``
also, before a stop line where a car with priority would reach the conflict point before the ego
has cleared it (a crossing, with ``safety_response`` to spare) or would be closer than the RSS
distance behind or ahead of it (a merge), only speeds from which the ego can still stop before
the line (``safety_response`` then ``safety_brake``) and goal distances up to the line; and once
the ego is committed (past the line, or too fast to stop before it even braking hard) no speed
too slow to clear the conflict point before such a car arrives there. ``check_decision``
refuses a masked or out-of-range decision, so a masked decision can never reach the planner.

The safety masks are the modular pipeline's hard constraint (the paper's "strict enforcement of
physical and logical constraints"): whatever the policy learned, the stack does not drive into a
car it sees ahead. Their RSS parameters are a safety envelope, milder than the rule-based
module's driving rules, so they rarely bind where the drivers drove.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
from pydantic import Field, field_validator

from moddec.common.config import Frozen
from moddec.common.planning.planner import CURVE_DECEL, LATERAL_ACCEL_MAX
from moddec.common.road.network import LineType
from moddec.common.sim.perception import lane_neighbours
from moddec.common.stack import rss
from moddec.common.stack.junction import JUNCTION_SLACK, conflicts_ahead

LATERAL = ("left", "keep", "right")
KEEP = 1


class DecisionSpace(Frozen):
    goal_distances: tuple[float, ...] = Field((10.0, 20.0, 30.0, 40.0), min_length=1,
                                              description="m along the target lane")
    target_speeds: tuple[float, ...] = Field((0.0, 10.0, 20.0, 30.0, 40.0), min_length=1, description="km/h")
    junction_clearance: float = Field(20.0, ge=0.0, description="no lane change this close to a junction, m")
    safety: bool = Field(True, description="mask RSS-unsafe speeds and lane changes (see the module docstring)")
    safety_response: float = Field(0.5, ge=0.0, description="s, RSS response time of the safety masks")
    safety_accel: float = Field(2.0, ge=0.0, description="m/s^2, RSS acceleration during the response time")
    junction_safety: bool = Field(True, description="safety masks also at junctions: yield to priority traffic at the "
                                  "conflict points (see the module docstring)")
    junction_range: float = Field(60.0, gt=0.0, description="m: stop lines this close are checked by junction_safety")
    safety_brake: float = Field(3.0, gt=0.0, description="m/s^2, the braking junction_safety counts on to stop before a line")
    emergency_brake: float = Field(6.0, gt=0.0, description="m/s^2: junction_safety takes the ego as committed to a line "
                                   "only when even this braking no longer stops it before the line")
    follow: bool = Field(True, description="the speed head's last class follows the car ahead (see the module docstring)")
    follow_range: float = Field(80.0, gt=0.0, description="m: the follow class is allowed with a car ahead within this")
    follow_headway: float = Field(1.5, gt=0.0, description="s, the time gap to the car ahead the follow class keeps")
    follow_min_gap: float = Field(3.0, ge=0.0, description="m, bumper to bumper, the follow class's gap at standstill")
    follow_close_time: float = Field(4.0, gt=0.0, description="s in which the follow class closes a gap error")

    @field_validator("goal_distances")
    @classmethod
    def _positive(cls, v):
        if any(d <= 0 for d in v):
            raise ValueError("goal distances must be positive")
        return v

    @field_validator("target_speeds")
    @classmethod
    def _non_negative(cls, v):
        if any(s < 0 for s in v):
            raise ValueError("target speeds must be non-negative")
        return v

    @property
    def sizes(self) -> tuple[int, int, int]:
        return len(LATERAL), len(self.goal_distances), len(self.target_speeds) + int(self.follow)

    @property
    def stop_index(self) -> int | None:
        """The speed head's class that stops (target speed 0), None without one."""
        return self.target_speeds.index(0.0) if 0.0 in self.target_speeds else None

    @property
    def waits(self) -> tuple[tuple[int, int], ...]:
        """The (head, class) pairs of waiting: keeping the lane (where a change may come) and,
        with a stop class, standing; the greedy policy leaves them at the median of the sampling
        policy's wait (``moddec.common.models.acting.greedy_wait``)."""
        stop = self.stop_index
        return ((0, KEEP),) + (((2, stop),) if stop is not None else ())

    @property
    def follow_index(self) -> int | None:
        """The speed head's follow class, None without one."""
        return len(self.target_speeds) if self.follow else None

    @property
    def rss(self) -> rss.RSSParams:
        return rss.RSSParams(rho=self.safety_response, rho_other=self.safety_response, accel_max=self.safety_accel)


@dataclass(frozen=True)
class Decision:
    lateral: int
    distance: int
    speed: int

    def as_tuple(self) -> tuple[int, int, int]:
        return self.lateral, self.distance, self.speed


@dataclass(frozen=True)
class DecisionMasks:
    """True where a choice is allowed, one boolean array per head."""

    lateral: np.ndarray
    distance: np.ndarray
    speed: np.ndarray

    def heads(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.lateral, self.distance, self.speed


def compute_masks(space: DecisionSpace, scene) -> DecisionMasks:
    """What may be decided now: lane changes need a same-direction lane on that side behind a
    dashed line and no junction within ``junction_clearance``; speeds may not exceed the limit;
    with ``space.safety`` also the RSS masks of the module docstring. The lowest speed is always allowed."""
    route, rp, net = scene.route, scene.route_pos, scene.network
    lane = route.lanes[rp.index]
    lateral = np.array([False, True, False])
    dist_to_junction, _ = route.next_junction(rp.s)
    if lane.junction is None and dist_to_junction > space.junction_clearance:
        current, _ = route.lane_at(rp)
        left, right = net.left_neighbour(current.id), net.right_neighbour(current.id)
        lateral[0] = left is not None and current.left_line is LineType.DASHED
        lateral[2] = right is not None and current.right_line is LineType.DASHED
        if space.safety:
            _mask_unsafe_lane_changes(space, scene, lateral)
    limit_kmh = lane.speed_limit * 3.6 + 1e-6
    speeds = np.asarray(space.target_speeds, dtype=float)
    speed = speeds <= limit_kmh
    leader = _leader(scene)
    junction = space.safety and space.junction_safety
    stop = junction_stop(space, scene) if junction else None
    if space.safety:
        speed &= speeds <= _safe_speed_cap(space, scene, leader, stop) * 3.6 + 1e-6
    if junction and (need := clearing_speed(space, scene)) > 0.0 and speed.any():
        # clear the point, do not stop in it: the speeds fast enough, or else the fastest allowed
        fast = speed & (speeds >= min(need, limit_kmh / 3.6) * 3.6 - 1e-6)
        speed = fast if fast.any() else speed & (speeds == speeds[speed].max())
    if not speed.any():
        speed[int(np.argmin(space.target_speeds))] = True
    distance = np.ones(len(space.goal_distances), dtype=bool)
    if stop is not None:
        goals = np.asarray(space.goal_distances, dtype=float)
        distance = goals <= max(stop + JUNCTION_SLACK, float(goals.min())) + 1e-9
    if space.follow:
        speed = np.append(speed, leader is not None and leader.gap <= space.follow_range)
    return DecisionMasks(lateral, distance, speed)


def _leader(scene):
    """The car ahead in the ego's lane (a Neighbour), or None; once per state of the scene (the
    masks, the follow class and the junction check all ask)."""
    def find():
        lane, offset = scene.route.lane_at(scene.route_pos)
        return lane_neighbours(scene, offset, lane.width)[0]
    return scene.memo("decision.leader", find)


def follow_speed(space: DecisionSpace, leader) -> float:
    """m/s, the follow class's target behind ``leader`` (a Neighbour ahead): the leader's speed
    plus the gap's error against ``follow_min_gap + follow_headway * leader speed``, closed in
    ``follow_close_time``; never below 0."""
    v = max(leader.speed, 0.0)
    desired = space.follow_min_gap + space.follow_headway * v
    return max(0.0, v + (leader.gap - desired) / space.follow_close_time)


def follow_target(space: DecisionSpace, scene, offset: float | None = None) -> float:
    """m/s, the follow class made concrete: behind the car ahead in the lane at ``offset`` from the
    route lane (the ego's lane when None or when that lane has none within ``follow_range``),
    capped by the safety masks' speed cap; the ego's speed if no lane has one (the mask allowed the
    class, so this happens only when the target lane's car is out of range)."""
    route, rp = scene.route, scene.route_pos
    own, own_offset = route.lane_at(rp)
    leader = None
    if offset is not None and abs(offset - own_offset) > 1e-9:
        leader, _ = lane_neighbours(scene, offset, own.width)
        leader = leader if leader is not None and leader.gap <= space.follow_range else None
    own_leader = _leader(scene)
    leader = leader or own_leader
    if leader is None:
        return max(scene.state.speed, 0.0)
    v = follow_speed(space, leader)
    if not space.safety:
        return v
    stop = junction_stop(space, scene) if space.junction_safety else None
    return min(v, _safe_speed_cap(space, scene, own_leader, stop))


def _safe_speed_cap(space: DecisionSpace, scene, leader, stop: float | None) -> float:
    """m/s: no cap while the gap to ``leader`` (the car ahead in the ego's lane, or None) is
    RSS-safe; the leader's speed inside the RSS distance (brake to match it); 0 inside half of it.
    With a stop line ``stop`` m ahead to yield at (``junction_stop``), also the fastest speed from
    which the ego still stops before it."""
    cap = float("inf") if stop is None else stoppable_speed(space, stop + JUNCTION_SLACK)
    if leader is None:
        return cap
    d_min = rss.longitudinal_same_direction(max(scene.state.speed, 0.0), max(leader.speed, 0.0), space.rss)
    if leader.gap >= d_min:
        return cap
    return min(cap, 0.0 if leader.gap < 0.5 * d_min else max(leader.speed, 0.0))


def stopping_distance(space: DecisionSpace, v: float) -> float:
    """m driven from speed ``v`` (m/s) to rest: the response time at v, then ``safety_brake``."""
    return v * space.safety_response + v * v / (2.0 * space.safety_brake)


def _committed(space: DecisionSpace, v: float, to_stop: float) -> bool:
    """Past the point of no return for a stop line ``to_stop`` m ahead: even braking at once at
    ``emergency_brake`` the ego would stop beyond the line's slack. (No response time: the stack
    brakes the tick the masks say so; with one, a yielding ego creeping up to its line at walking
    pace counted as committed and was sent across.)"""
    return v * v / (2.0 * space.emergency_brake) > to_stop + JUNCTION_SLACK


def stoppable_speed(space: DecisionSpace, distance: float) -> float:
    """m/s, the fastest speed whose ``stopping_distance`` is at most ``distance`` (0 if none)."""
    if distance <= 0.0:
        return 0.0
    b, rho = space.safety_brake, space.safety_response
    return b * (-rho + math.sqrt(rho * rho + 2.0 * distance / b))


def clearing_profile(scene, d: float, v: float, a: float, v_max: float, step: float = 1.0) -> tuple[float, float]:
    """(s, m/s): the time to drive the next ``d`` m of the route from speed ``v``, accelerating
    at ``a`` up to ``v_max`` but, as the planner does, no faster through a curve than
    sqrt(LATERAL_ACCEL_MAX / |curvature|) and braking at CURVE_DECEL before it; and the speed at
    the end. Counting on the lane's limit instead overstated the speed through a roundabout's
    entry (about 5 m/s) and the junction check sent the ego in front of a ring car it had judged
    it would clear (docs/results.md, "Clearing a conflict point at the curve's speed")."""
    n = max(2, int(math.ceil(d / step)) + 1)
    s = np.linspace(0.0, max(d, 0.0), n)
    k = np.abs(scene.route.curvature(scene.route_pos.s + s))
    cap2 = np.minimum(max(v_max, 0.1) ** 2, LATERAL_ACCEL_MAX / np.maximum(k, 1e-6))
    # braking ahead of a cap: v(s)^2 <= min over s' >= s of cap(s')^2 + 2 b (s' - s)
    b = 2.0 * CURVE_DECEL
    cap2 = np.minimum.accumulate((cap2 + b * s)[::-1])[::-1] - b * s
    # accelerating from v: v(s)^2 = min(v^2 + 2 a s, min over s' <= s of cap(s')^2 + 2 a (s - s'))
    v2 = 2.0 * a * s + np.minimum(v * v, np.minimum.accumulate(cap2 - 2.0 * a * s))
    vel = np.sqrt(np.maximum(v2, 0.0))
    vel[0] = v
    mean = np.maximum(0.5 * (vel[1:] + vel[:-1]), 0.05)
    return float(np.sum(np.diff(s) / mean)), float(vel[-1])


def clearing_speed(space: DecisionSpace, scene) -> float:
    """m/s, the average speed the committed ego needs to clear a conflict point (its length and
    2 m past it) ``safety_response`` before a car with priority gets there (0 if none needs it):
    for conflicts whose stop line the ego is past, or can no longer stop before at ``emergency_brake``."""
    v = max(scene.state.speed, 0.0)
    tr, length = scene.traffic, scene.ego.model.length
    need = 0.0
    for c in conflicts_ahead(scene, space.junction_range, behind=space.junction_range):
        d = c.to_point + length + 2.0
        if d <= 0.0 or not _committed(space, v, c.to_stop):
            continue   # cleared, or not committed yet (junction_stop decides)
        for i, dist in zip(c.slots, c.dists):
            v_z = float(tr.v[i])
            if dist >= 0.0 and v_z > 0.1:
                t = dist / v_z - space.safety_response
                need = max(need, d / t if t > 0.0 else math.inf)
    return need


def next_stop_line(space: DecisionSpace, scene) -> float | None:
    """m to the nearest stop line ahead (the ego's centre, >= 0) that traffic approaches and that
    the ego can still stop before at ``emergency_brake``, or None: where a decision to stop ends,
    at the line rather than in the junction beyond it."""
    v = max(scene.state.speed, 0.0)
    lines = [max(c.to_stop, 0.0) for c in conflicts_ahead(scene, space.junction_range, behind=JUNCTION_SLACK)
             if not _committed(space, v, c.to_stop)]
    return min(lines) if lines else None


def junction_stop(space: DecisionSpace, scene) -> float | None:
    """m to the nearest stop line ahead (the ego's centre, >= 0) where the ego must yield now, or
    None: a crossing car with priority that reaches the conflict point before the ego has cleared
    it (its length and 2 m past the point, accelerating at ``safety_accel`` up to the limit and
    no faster than the curves on the way allow: ``clearing_profile``) with
    ``safety_response`` to spare; at a merge, a car that would be closer than the RSS distance
    behind the ego there, or is that close ahead of it. The ego clears no faster than the car ahead
    on its route lets it, where that car is not yet past the point by the distance to clear. A line
    the ego can no longer stop before even at ``emergency_brake`` is not checked: it is committed
    (a yielding ego creeping up to its line is not)."""
    v = max(scene.state.speed, 0.0)
    tr, length = scene.traffic, scene.ego.model.length
    limit = scene.route.lanes[scene.route_pos.index].speed_limit
    leader = _leader(scene)
    a = max(space.safety_accel, 0.1)
    stop = None
    for c in conflicts_ahead(scene, space.junction_range, behind=JUNCTION_SLACK):
        if _committed(space, v, c.to_stop):
            continue
        d = max(c.to_point, 0.0) + length + 2.0
        v_max = limit if leader is None or leader.gap > 2.0 * d else min(limit, max(leader.speed, 0.0))
        t_clear, v_out = clearing_profile(scene, d, v, a, v_max)
        for i, dist in zip(c.slots, c.dists):
            v_z = max(float(tr.v[i]), 0.0)
            if c.merge:
                blocked = (-dist < rss.longitudinal_same_direction(v_out, v_z, space.rss) if dist < 0.0 else
                           dist < v_z * t_clear + rss.longitudinal_same_direction(v_z, v_out, space.rss))
            else:
                blocked = 0.0 <= dist < v_z * (t_clear + space.safety_response)
            if blocked:
                stop = max(c.to_stop, 0.0) if stop is None else min(stop, max(c.to_stop, 0.0))
                break
    return stop


def _mask_unsafe_lane_changes(space: DecisionSpace, scene, lateral: np.ndarray) -> None:
    """A lane change stays allowed only into an RSS-safe gap (to the car ahead and behind there)."""
    route, rp = scene.route, scene.route_pos
    lane, _ = route.lane_at(rp)
    section = route.section_offsets(rp.index)
    i = next(k for k, (ln, _) in enumerate(section) if ln is lane)
    for head, j in ((0, i - 1), (2, i + 1)):
        if lateral[head] and 0 <= j < len(section):
            lateral[head] = rss.side_is_safe(scene, section[j], max(scene.state.speed, 0.0), space.rss)


def check_decision(space: DecisionSpace, decision, masks: DecisionMasks) -> Decision:
    """A valid, allowed decision, or a ValueError that says which head is wrong and why."""
    try:
        values = decision.as_tuple() if isinstance(decision, Decision) else tuple(decision)
        if len(values) != 3 or any(float(x) != int(x) for x in values):
            raise ValueError
        d = Decision(*[int(x) for x in values])
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"a decision is three integers (lateral, distance, speed), got {decision!r}") from None
    for head, value, size, mask in zip(("lateral", "distance", "speed"), d.as_tuple(), space.sizes, masks.heads()):
        if not 0 <= value < size:
            raise ValueError(f"decision {head} index {value} out of range [0, {size})")
        if not mask[value]:
            raise ValueError(f"decision {head}={value} is masked (not allowed here)")
    return d
