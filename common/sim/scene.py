"""One driving scene: a map, the ego car, zombie traffic and the outcome checks, in one PyBullet client.

``Scene.reset(seed)`` draws everything random from one generator (vehicle model, zombie target
speeds, spawn jitter, random route), so the same seed always gives the same episode; ``step(u)``
advances one tick (physics sub-steps, traffic, checks) and reports how the episode stands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from moddec.common.sim.bullet import p

from moddec.common.config import VEHICLE_MODELS, SimConfig, VehicleModel
from moddec.common.road.maps import build_map
from moddec.common.road.network import RoadNetwork, Turn
from moddec.common.road.route import Route, RoutePosition
from moddec.common.scenarios import ScenarioConfig, ZombieGroup
from moddec.common.sim import bullet
from moddec.common.sim.outcome import (
    COLLISION_INFLATE,
    WRONG_WAY_RAD,
    EpisodeMetrics,
    MetricsAccumulator,
    Termination,
    boxes_overlap,
)
from moddec.common.sim.traffic import OccupancyEntry, Traffic
from moddec.common.sim.vehicle import EgoVehicle, VehicleState, create_ground
from moddec.common.sim.visuals import add_road_visuals, add_vehicle_visual, move_vehicle_visuals
from moddec.common.sim.paint import road_paint
from moddec.common.road.geometry import wrap_angle

ZOMBIE_SIZE = (4.5, 1.8, 1.5)
ZOMBIE_COLOUR = (0.85, 0.25, 0.2, 1.0)
EGO_COLOUR = (0.2, 0.45, 0.9, 1.0)
PARKED = (0.0, 0.0, -50.0)  # where inactive zombie visuals wait
GAP_CORRIDOR = 0.3           # m of lateral slack when deciding that a car is "ahead in my lane"


def validate_control(u) -> tuple[float, float]:
    """The control must be two finite numbers in [-1, 1]; anything else is refused before the
    simulation is touched."""
    try:
        arr = np.asarray(u, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"control must be two numbers (steer, throttle_brake), got {u!r}") from None
    if arr.shape != (2,):
        raise ValueError(f"control must have 2 values (steer, throttle_brake), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"control contains NaN or infinity: {arr.tolist()}")
    if np.any(np.abs(arr) > 1.0):
        raise ValueError(f"control out of range [-1, 1]: steer={arr[0]:.3g}, throttle_brake={arr[1]:.3g}")
    return float(arr[0]), float(arr[1])


@dataclass(frozen=True)
class StepReport:
    termination: Termination | None
    route: RoutePosition
    time: float


class Scene:
    def __init__(self, scenario: ScenarioConfig, sim: SimConfig | None = None, gui: bool = False,
                 visuals: bool = True) -> None:
        self.config = scenario
        self.sim = sim or SimConfig()
        self.network: RoadNetwork = build_map(scenario.map)
        self.client = bullet.connect(gui)
        bullet.configure(self.client, self.sim)
        create_ground(self.client)
        self.visuals = visuals
        if visuals:
            surfaces, markings = road_paint(self.network)
            add_road_visuals(self.client, surfaces, markings)
        self.traffic = Traffic(self.network, scenario.capacity)
        self._zombie_bodies: list[int] = []
        if visuals:
            self._zombie_bodies = [add_vehicle_visual(self.client, *ZOMBIE_SIZE, ZOMBIE_COLOUR)
                                   for _ in range(scenario.capacity)]
        self._group_paths = [self._resolve(g.path) for g in scenario.zombies]
        self._fixed_route = Route(self.network, self._resolve(scenario.ego_route)) if scenario.ego_route else None
        self.ego: EgoVehicle | None = None
        self.rng = np.random.default_rng()
        self.route: Route | None = None
        self.state: VehicleState | None = None
        self._route_conflicts: tuple[Route, list] | None = None

    # ---- setup ----------------------------------------------------------------------------------
    def _resolve(self, waypoints) -> list[str]:
        lanes: list[str] = [waypoints[0]]
        for a, b in zip(waypoints, waypoints[1:]):
            lanes += self.network.shortest_path(a, b)[1:]
        return lanes

    def _random_route(self) -> list[str]:
        starts = [ln for ln in self.network.lanes if ln.junction is None and ln.length > 30.0]
        lane = starts[int(self.rng.integers(len(starts)))]
        lanes, total = [lane.id], lane.length
        while total < self.config.random_route_length:
            nxt = sorted(self.network.successors(lanes[-1]))
            if not nxt:
                break
            lanes.append(nxt[int(self.rng.integers(len(nxt)))])
            total += self.network.lane(lanes[-1]).length
        return lanes

    def _draw_model(self) -> VehicleModel:
        return VEHICLE_MODELS[int(self.rng.integers(len(VEHICLE_MODELS)))]

    def memo(self, key: str, compute):
        """``compute()``, once per state of the scene: what several drivers and checks ask about the
        same tick (the traffic on the route, seen from the ego) is worked out once. A value is kept
        while the ego's state and the traffic poses are the same objects: a step, a reset or a moved
        ego replaces the state, and new poses (``traffic_xy`` replaced, as crafted situations do) the
        poses."""
        entry = self._memo.get(key)
        if entry is None or entry[0] is not self.traffic_xy or entry[1] is not self.state:
            entry = self._memo[key] = (self.traffic_xy, self.state, compute())
        return entry[2]

    def route_conflicts(self) -> list[tuple[int, tuple[int, ...], int, int]]:
        """The traffic's conflicts the ego's route yields at, fixed for an episode: (conflict index,
        every route lane index of its yielding lane, the first of them, the route lane index of its
        stop lane). Worked out once per route."""
        if self._route_conflicts is None or self._route_conflicts[0] is not self.route:
            ids = self.route.lane_ids
            table = [(k, tuple(i for i, lid in enumerate(ids) if lid == c.yield_lane), ids.index(c.yield_lane),
                      ids.index(c.stop_lane))
                     for k, c in enumerate(self.traffic.conflicts) if c.yield_lane in ids and c.stop_lane in ids]
            self._route_conflicts = (self.route, table)
        return self._route_conflicts[1]

    def reset(self, seed: int | None = None) -> StepReport:
        self._memo: dict = {}   # (what the memo was computed from is checked on every use)
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        cfg = self.config
        model = self._draw_model()
        if self.ego is None or self.ego.model != model:
            if self.ego is not None:
                self.ego.remove()
            self.ego = EgoVehicle(self.client, model, self.sim)
            if self.visuals:
                p.changeVisualShape(self.ego.body_id, -1, rgbaColor=EGO_COLOUR, physicsClientId=self.client)
        self.route = self._fixed_route or Route(self.network, self._random_route())
        s0 = min(cfg.ego_start_s, self.route.length - cfg.goal_length - 1.0)
        x, y = self.route.position(s0)[0]
        yaw = float(self.route.heading(s0)[0])
        self.ego.reset(x, y, yaw, cfg.ego_start_speed / 3.6)
        self._spawn_traffic()
        self.traffic_xy, self.traffic_yaw = self.traffic.poses()
        self._parked = np.zeros(self.traffic.capacity, dtype=bool)  # forces a full sync below
        self.time = 0.0
        self.route_pos = self.route.locate(x, y, 0)
        self._start_s = self.route_pos.s
        self.stopped_time = 0.0  # s the ego has been below the scenario's stall_speed without a break
        self._distance = 0.0
        self.state = self.ego.state()
        self.last_control = (0.0, 0.0)
        self.ego_accel = 0.0  # longitudinal, from the speed change over the last tick
        self._metrics = EpisodeMetrics(cfg.label, seed, model.name, cfg.speed)
        self._acc = MetricsAccumulator(self.sim.tick)
        self.done: Termination | None = None
        self._sync_visuals()
        return StepReport(None, self.route_pos, self.time)

    def place_ego(self, x: float, y: float, yaw: float, speed: float) -> None:
        """Put the ego somewhere else mid-episode (crafted situations, tests): the route position is
        searched from the start and the progress counters (stall, distance, start) restart."""
        self.ego.reset(x, y, yaw, speed)
        self.state = self.ego.state()
        best = min((self.route.locate(x, y, i) for i in range(len(self.route))),
                   key=lambda rp: abs(rp.d) + max(0.0, -rp.s_lane) + max(0.0, rp.s_lane - self.route.lanes[rp.index].length))
        self.route_pos = best
        self._start_s = best.s
        self.stopped_time = 0.0
        self._distance = 0.0

    def zombie_group(self, slot: int) -> int:
        """Which of the scenario's zombie groups a traffic slot belongs to (-1: none)."""
        return int(self._group_of[slot])

    def _group_speed(self, g: ZombieGroup) -> float:
        base = g.speed if g.speed is not None else (self.config.speed or (self.config.speed_envs or (25.0,))[0])
        return base

    def _spawn_traffic(self) -> None:
        self.traffic.clear()
        self._next_spawn_gap = []
        self._group_of = np.full(self.traffic.capacity, -1)
        for gi, (g, path) in enumerate(zip(self.config.zombies, self._group_paths)):
            base = self._group_speed(g)
            s = g.first_s
            for k in range(g.count):
                if s < 0:
                    break
                offset = g.speed_offsets[k] if k < len(g.speed_offsets) else (g.speed_offsets[-1] if g.speed_offsets else 0.0)
                target = max(1.0, base + offset + g.speed_std * float(self.rng.standard_normal()))
                slot = self.traffic.spawn(path, s, g.start_speed / 3.6, target / 3.6, *ZOMBIE_SIZE[:2])
                if slot >= 0:
                    self._group_of[slot] = gi
                s -= g.spacing + g.spawn_jitter * float(self.rng.random())
            self._next_spawn_gap.append(self._spawn_gap(g))

    def _spawn_gap(self, g: ZombieGroup) -> float:
        """Free entry (m) the next car of a continuous group needs: a distance plus a headway."""
        u = float(self.rng.random())
        return g.spawn_gap + g.spawn_jitter * u + self._group_speed(g) / 3.6 * (g.spawn_headway + g.spawn_headway_jitter * u)

    def _respawn(self) -> None:
        for gi, (g, path) in enumerate(zip(self.config.zombies, self._group_paths)):
            if not g.continuous:
                continue
            mine = self.traffic.active & (self._group_of == gi)
            last = self.traffic.s[mine].min() if mine.any() else math.inf
            if last < self._next_spawn_gap[gi]:
                continue
            target = max(1.0, self._group_speed(g) + g.speed_std * float(self.rng.standard_normal()))
            # enter no faster than the group's last car, so a queue ahead does not force a hard brake
            entry = min(target / 3.6, float(self.traffic.v[mine][np.argmin(self.traffic.s[mine])])) if mine.any() else target / 3.6
            slot = self.traffic.spawn(path, 0.0, entry, target / 3.6, *ZOMBIE_SIZE[:2])
            if slot >= 0:
                self._group_of[slot] = gi
            self._next_spawn_gap[gi] = self._spawn_gap(g)

    # ---- stepping -------------------------------------------------------------------------------
    def _ego_occupancy(self) -> list[OccupancyEntry]:
        st, m = self.state, self.ego.model
        out = []
        for lane in self.network.lanes_near(st.x, st.y):
            s, d = lane.geometry.project(st.x, st.y)
            if -m.length / 2 <= s <= lane.length + m.length / 2 and abs(d) <= (lane.width + m.width) / 2:
                along = st.speed * math.cos(float(wrap_angle(st.yaw - lane.geometry.heading(s))))
                out.append(OccupancyEntry(lane.index, s, max(along, 0.0), m.length))
        return out

    def step(self, u) -> StepReport:
        if self.done is not None:
            raise RuntimeError(f"episode already ended ({self.done.value}); call reset()")
        steer, throttle = validate_control(u)
        self.ego.apply_control(steer, throttle)
        for _ in range(self.sim.physics_substeps):
            self.ego.before_substep()
            p.stepSimulation(physicsClientId=self.client)
        self.traffic.step(self.sim.tick, self._ego_occupancy())
        self._respawn()
        self.traffic_xy, self.traffic_yaw = self.traffic.poses()
        prev = self.state
        self.state = self.ego.state()
        self.last_control = (steer, throttle)
        self.ego_accel = (self.state.speed - prev.speed) / self.sim.tick
        self.time += self.sim.tick
        self._distance += math.hypot(self.state.x - prev.x, self.state.y - prev.y)
        self.route_pos = self.route.locate(self.state.x, self.state.y, self.route_pos.index)
        gap, ttc = self.gap_ahead()
        self._acc.add(self.state.speed, self.state.yaw_rate, gap, ttc)
        self.done = self._check()
        self._sync_visuals()
        return StepReport(self.done, self.route_pos, self.time)

    def gap_ahead(self) -> tuple[float, float]:
        """Bumper gap and time-to-collision to the nearest car ahead in the ego's path."""
        act = self.traffic.active
        if not act.any():
            return math.inf, math.inf
        st, m = self.state, self.ego.model
        xy, yaw = self.traffic_xy, self.traffic_yaw
        rel = xy[act] - (st.x, st.y)
        c, s = math.cos(st.yaw), math.sin(st.yaw)
        lon = rel[:, 0] * c + rel[:, 1] * s
        lat = -rel[:, 0] * s + rel[:, 1] * c
        ahead = (lon > 0) & (np.abs(lat) < (m.width + self.traffic.width[act]) / 2 + GAP_CORRIDOR)
        if not ahead.any():
            return math.inf, math.inf
        gaps = lon[ahead] - (m.length + self.traffic.length[act][ahead]) / 2
        v_other = self.traffic.v[act][ahead] * np.cos(yaw[act][ahead] - st.yaw)
        closing = st.speed - v_other
        ttc = np.where(closing > 0.1, np.maximum(gaps, 0.0) / np.maximum(closing, 1e-9), np.inf)
        return float(max(gaps.min(), 0.0)), float(ttc.min())

    def _check(self) -> Termination | None:
        cfg, st, m = self.config, self.state, self.ego.model
        act = self.traffic.active
        if act.any():
            xy, yaw = self.traffic_xy, self.traffic_yaw
            # boxes whose circumscribed circles do not meet cannot overlap: the separating-axis test
            # runs only for the cars within the sum of the two (inflated) half-diagonals
            reach = 0.5 * COLLISION_INFLATE * (math.hypot(m.length, m.width)
                                               + np.hypot(self.traffic.length, self.traffic.width))
            near = act & (np.hypot(xy[:, 0] - st.x, xy[:, 1] - st.y) <= reach)
            if near.any() and boxes_overlap((st.x, st.y, st.yaw, m.length, m.width), xy[near, 0], xy[near, 1],
                                            yaw[near], self.traffic.length[near], self.traffic.width[near]).any():
                return Termination.COLLISION
        on = self.network.locate(st.x, st.y)
        if not on:
            return Termination.OFF_ROAD
        moving = st.speed > 1.0
        if moving and all(abs(float(wrap_angle(lane.geometry.heading(s) - st.yaw))) > WRONG_WAY_RAD for lane, s, _ in on):
            return Termination.WRONG_WAY
        rp = self.route_pos
        corridor = self._corridor(rp.index)
        if not any(lane.id in corridor for lane, _, _ in on):
            return Termination.ROUTE_VIOLATION
        if not self.route.in_legal_region(rp):
            return Termination.LEGAL_VIOLATION
        if rp.s >= self.route.length - cfg.goal_length:
            return Termination.SUCCESS
        self.stopped_time = self.stopped_time + self.sim.tick if st.speed < cfg.stall_speed else 0.0
        if self.stopped_time >= cfg.stall_time:
            return Termination.STALL
        if self.time >= cfg.time_limit - 1e-9:
            return Termination.TIMEOUT
        return None

    def _corridor(self, index: int) -> set[str]:
        """Lanes the ego may be on at route lane ``index``: the route lanes around it and their sections."""
        lo, hi = max(0, index - 1), min(len(self.route), index + 2)
        out: set[str] = set()
        for lane_id in self.route.lane_ids[lo:hi]:
            out.update(self.network.section(lane_id))
        return out

    def _sync_visuals(self) -> None:
        """Move the active zombies' bodies; park newly inactive ones once."""
        if not self._zombie_bodies:
            return
        act = self.traffic.active
        move = act | ~self._parked
        if not move.any():
            return
        idx = np.flatnonzero(move)
        xy, yaw = self.traffic_xy[idx], self.traffic_yaw[idx]
        x = np.where(act[idx], xy[:, 0], PARKED[0])
        y = np.where(act[idx], xy[:, 1], PARKED[1])
        z = np.where(act[idx], 0.0, PARKED[2])
        move_vehicle_visuals(self.client, [self._zombie_bodies[i] for i in idx], x, y, yaw, z)
        self._parked = ~act

    # ---- results --------------------------------------------------------------------------------
    def metrics(self) -> EpisodeMetrics:
        """The episode record so far (final once ``done`` is set)."""
        completion = (self.route_pos.s - self._start_s) / max(1e-6, self.route.length - self.config.goal_length - self._start_s)
        reason = self.done or Termination.TIMEOUT
        return self._acc.finish(self._metrics, reason, self.time, completion, self._distance)

    def next_junction(self) -> tuple[float, Turn]:
        return self.route.next_junction(self.route_pos.s)

    def close(self) -> None:
        bullet.disconnect(self.client)
