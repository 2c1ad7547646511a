"""The planner the decision module drives: Bezier path + QP speed profile -> a timed trajectory.

One ``Planner`` per vehicle: it owns the OSQP workspace, so consecutive plans warm-start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from moddec.common.planning.path import BezierPathBuilder, LaneLine, Path, PathConfig, frenet_bezier_path
from moddec.common.planning.speed_qp import SpeedProfile, SpeedQP, SpeedQPConfig
from moddec.common.road.geometry import wrap_angle
from moddec.common.road.route import Route


LATERAL_ACCEL_MAX = 2.5
"""m/s^2, the planner's default bound on lateral acceleration."""
CURVE_DECEL = 2.0
"""m/s^2, the planner's default braking ahead of a curve. The junction check (the stack's
``junction_stop``) drives its clearing profile under the same two bounds."""


@dataclass(frozen=True)
class PlannerConfig:
    path: PathConfig = field(default_factory=PathConfig)
    speed: SpeedQPConfig = field(default_factory=SpeedQPConfig)
    lane_step: float = 1.0
    """m between the target lane's centre-line samples."""
    extension_margin: float = 10.0
    """Metres of lane beyond the farthest distance the horizon can need (max speed * horizon)."""
    v_now_tolerance: float = 0.1
    """Measured speeds in [-tolerance, 0) are treated as 0 (standstill noise); below that is an error."""
    lateral_accel_max: float = LATERAL_ACCEL_MAX
    """m/s^2: the path's curvature caps the speed at sqrt(a_lat / |curvature|) ..."""
    curve_decel: float = CURVE_DECEL
    """m/s^2: ... and the speed now at what can still brake down to that cap where it applies."""
    frame: str = "frenet"
    """Where the Bezier is laid: "frenet" (route frame, follows curves; the default) or "world"
    (the paper's literal construction, which cuts the chord of tight turns)."""
    standstill_speed: float = 0.05
    """Below this speed a negative a_now (brakes held at a stop) is planned from as 0."""

    def __post_init__(self) -> None:
        if self.lane_step <= 0.0 or self.extension_margin < 0.0:
            raise ValueError("lane_step must be > 0 and extension_margin >= 0")
        if self.v_now_tolerance < 0.0 or self.standstill_speed < 0.0:
            raise ValueError("v_now_tolerance and standstill_speed must be >= 0")
        if self.frame not in ("frenet", "world"):
            raise ValueError(f"PlannerConfig.frame must be 'frenet' or 'world', got {self.frame!r}")
        if self.lateral_accel_max <= 0.0 or self.curve_decel <= 0.0:
            raise ValueError("lateral_accel_max and curve_decel must be > 0")


@dataclass(frozen=True)
class Trajectory:
    """Samples every ``dt`` over the horizon (t[0] = 0 is the current state); ``s`` is the arc
    length along ``path``. ``heading`` is continuous (unwrapped), not wrapped to [-pi, pi)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    v: np.ndarray
    a: np.ndarray
    s: np.ndarray
    path: Path
    speed: SpeedProfile

    @property
    def used_fallback(self) -> bool:
        return self.speed.used_fallback


def _check_finite(**values: float) -> None:
    for name, val in values.items():
        if not math.isfinite(val):
            raise ValueError(f"{name} is not finite: {val}")


class Planner:
    def __init__(self, cfg: PlannerConfig = PlannerConfig()) -> None:
        self.cfg = cfg
        self.speed_qp = SpeedQP(cfg.speed)
        self.path_builder = BezierPathBuilder(cfg.path)
        self._lane: LaneLine | None = None
        # the paths built from one ego state, by (target offset, goal distance): candidates of one
        # tick that differ only in speed share their path (decision inference plans every candidate)
        self._paths_from: tuple | None = None
        self._paths: dict[tuple[float, float], Path] = {}
        self.reuse_paths = True

    def lane_line(self, route: Route, offset: float) -> LaneLine:
        """The target lane's sampled centre line, kept while route (the same object) and offset (the
        same value) stay the same; a new one costs about a millisecond per 600 m of route."""
        if self._lane is None or not self._lane.matches(route, offset):
            self._lane = LaneLine(route, offset, self.cfg.lane_step)
        return self._lane

    def build_path(self, ego_x: float, ego_y: float, ego_yaw: float, route: Route, s_ego: float,
                   target_offset: float, goal_distance: float, extension: float) -> Path:
        """The Bezier to the goal on the target lane, then that lane, in the configured frame. A
        path is a pure function of these arguments: one already built from the same ego state is
        returned again (``reuse_paths``)."""
        state = (id(route), ego_x, ego_y, ego_yaw, s_ego, extension, self.cfg.frame)
        if state != self._paths_from:
            self._paths_from, self._paths = state, {}
        key = (target_offset, goal_distance)
        if self.reuse_paths and key in self._paths:
            return self._paths[key]
        self._paths[key] = path = self._build_path(ego_x, ego_y, ego_yaw, route, s_ego, target_offset, goal_distance,
                                                   extension)
        return path

    def _build_path(self, ego_x: float, ego_y: float, ego_yaw: float, route: Route, s_ego: float,
                    target_offset: float, goal_distance: float, extension: float) -> Path:
        lane = self.lane_line(route, target_offset)
        if self.cfg.frame == "frenet":
            rp = route.locate(ego_x, ego_y, int(route.index_at(s_ego)))
            rel = float(wrap_angle(ego_yaw - route.heading(rp.s)[0]))
            return frenet_bezier_path(route, rp.s, rp.d, rel, lane, goal_distance, extension)
        return self.path_builder.build(ego_x, ego_y, ego_yaw, lane, s_ego + goal_distance, extension)

    def curve_speed_limit(self, path: Path, v_limit: float) -> float:
        """The speed limit for this plan: the road's, lowered ahead of curves so that the car can
        brake comfortably to sqrt(a_lat,max / |curvature|) by the time it reaches each of them."""
        k = np.abs(path.curvature)
        v_curve = np.sqrt(self.cfg.lateral_accel_max / np.maximum(k, 1e-6))
        envelope = np.sqrt(v_curve ** 2 + 2.0 * self.cfg.curve_decel * np.maximum(path.s, 0.0))
        return float(min(v_limit, envelope.min()))

    def plan(self, ego_x: float, ego_y: float, ego_yaw: float, v_now: float, a_now: float, route: Route,
             s_ego: float, target_offset: float, goal_distance: float, target_speed: float,
             v_limit: float) -> Trajectory:
        """Trajectory from the ego state to the target lane ``goal_distance`` metres ahead (route
        station s_ego + goal_distance, lateral offset ``target_offset`` from the route lane: 0 keep,
        +width one lane left, -width right), ending at min(target_speed, v_limit)."""
        return self.plan_many(ego_x, ego_y, ego_yaw, v_now, a_now, route, s_ego,
                              [(target_offset, goal_distance, target_speed)], v_limit)[0]

    def plan_many(self, ego_x: float, ego_y: float, ego_yaw: float, v_now: float, a_now: float, route: Route,
                  s_ego: float, targets, v_limit: float) -> list[Trajectory]:
        """``plan`` for many (target_offset, goal_distance, target_speed) targets from one state, as
        it would plan them one by one: the speed profiles are solved together (``SpeedQP.solve_many``)."""
        paths, profiles = self.profiles_many(ego_x, ego_y, ego_yaw, v_now, a_now, route, s_ego, targets, v_limit)
        return [trajectory(path, prof) for path, prof in zip(paths, profiles)]

    def profiles_many(self, ego_x: float, ego_y: float, ego_yaw: float, v_now: float, a_now: float, route: Route,
                      s_ego: float, targets, v_limit: float) -> tuple[list[Path], list[SpeedProfile]]:
        """``plan_many``'s paths and speed profiles, before the profiles are laid along the paths
        (``trajectory``): what a caller needs that looks at the speeds first."""
        _check_finite(ego_x=ego_x, ego_y=ego_y, ego_yaw=ego_yaw, v_now=v_now, a_now=a_now, s_ego=s_ego,
                      v_limit=v_limit)
        if v_limit <= 0.0:
            raise ValueError(f"v_limit must be > 0, got {v_limit}")
        if v_now < -self.cfg.v_now_tolerance:
            raise ValueError(f"v_now must be >= 0 (reversing is not planned), got {v_now}")
        v_now = max(v_now, 0.0)
        if v_now < self.cfg.standstill_speed:
            a_now = max(a_now, 0.0)   # a stopped vehicle does not roll backwards: no braking to plan from
        scfg = self.cfg.speed
        paths, requests, limits = [], [], {}
        for target_offset, goal_distance, target_speed in targets:
            _check_finite(target_offset=target_offset, goal_distance=goal_distance, target_speed=target_speed)
            if goal_distance <= 0.0:
                raise ValueError(f"goal_distance must be > 0, got {goal_distance}")
            if target_speed < 0.0:
                raise ValueError(f"target_speed must be >= 0, got {target_speed}")
            v_goal = min(target_speed, v_limit)
            extension = max(v_now, v_goal, v_limit) * scfg.horizon_s + self.cfg.extension_margin
            path = self.build_path(ego_x, ego_y, ego_yaw, route, s_ego, target_offset, goal_distance, extension)
            limit = limits.get(id(path))
            if limit is None:      # candidates sharing a path share its curve limit
                limit = limits[id(path)] = self.curve_speed_limit(path, v_limit)
            paths.append(path)
            requests.append((min(v_goal, limit), limit, path.bezier_s, path.bezier_u))
        return paths, self.speed_qp.solve_many(v_now, a_now, requests)


def trajectory(path: Path, prof: SpeedProfile) -> Trajectory:
    """A speed profile laid along its path: the timed trajectory."""
    x, y, h, k = path.sample(prof.s)
    return Trajectory(prof.t, x, y, h, k, prof.v, prof.a, prof.s, path, prof)
