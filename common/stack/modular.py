"""The downstream of the decision: decision -> Bezier + QP plan -> PID control (the paper's g_s).

``ModularDriver.execute`` refuses a masked decision, resolves it to a concrete target (lane
offset, goal distance, speed), plans from the current state and returns the control. The
controller state advances only through ``commit``, so ``preview`` can evaluate any decision from
the same state (used to invert g_s for decision inference).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from moddec.common.control.pid import (
    ControllerConfig,
    ControllerState,
    ControlOutput,
    control,
    longitudinal,
)
from moddec.common.planning.planner import Planner, PlannerConfig, Trajectory, trajectory
from moddec.common.stack.decision import (
    KEEP,
    Decision,
    DecisionMasks,
    DecisionSpace,
    check_decision,
    follow_target,
    junction_stop,
    next_stop_line,
)

YIELD_GOAL = 0.25   # m: the shortest goal of a stop at a line the ego is at (a plan needs a goal ahead)
APPROACH_DECEL = 1.0   # m/s^2: a decision to go that must yield at a line drives up to it no faster than it
                       # can brake to rest there at this rate (a stop plan's own braking), from a standstill too
APPROACH_MARGIN = 1.0  # m before the line where that approach comes to rest


@dataclass(frozen=True)
class Target:
    """A decision made concrete at the state where it was taken."""

    lateral_offset: float  # of the target lane's centre from the route lane's, m
    goal_distance: float   # m
    speed: float           # m/s


@dataclass
class ModularDriver:
    space: DecisionSpace = field(default_factory=DecisionSpace)
    planner_config: PlannerConfig = field(default_factory=PlannerConfig)
    controller_config: ControllerConfig = field(default_factory=ControllerConfig)
    stitch_tolerance: float = 1.0
    """m/s: while the car's speed is within this of what the committed plan expected now, the next
    plan starts from that plan's acceleration instead of the measured one. Planning from the measured
    acceleration fed the speed PID's correction back into every new plan, so braking escalated tick
    by tick (a 40 m stop decision from 33 km/h braked at 6 m/s^2 and stopped within 9 m).
    0: always plan from the measured acceleration."""

    def __post_init__(self) -> None:
        if self.stitch_tolerance < 0.0:
            raise ValueError(f"stitch_tolerance must be >= 0, got {self.stitch_tolerance}")
        self.reset()

    def reset(self) -> None:
        """A fresh episode: controller state and the planner's warm start both restart, so an
        episode depends only on its own seed, not on the episodes this driver drove before."""
        self.planner = Planner(self.planner_config)
        self.controller_state = ControllerState()
        self.last_plan: Trajectory | None = None
        self.committed_plan: Trajectory | None = None

    def target(self, decision: Decision, scene) -> Target:
        route, rp = scene.route, scene.route_pos
        lane, offset = route.lane_at(rp)
        if decision.lateral != KEEP:
            section = route.section_offsets(rp.index)
            i = next(k for k, (ln, _) in enumerate(section) if ln is lane)
            j = i - 1 if decision.lateral == 0 else i + 1  # section runs left to right
            offset = section[j][1]
        if decision.speed == self.space.follow_index:
            speed = follow_target(self.space, scene, offset)
        else:
            speed = self.space.target_speeds[decision.speed] / 3.6
        return Target(offset, self.space.goal_distances[decision.distance], speed)

    def now(self, target: Target, decision: Decision, scene) -> Target:
        """The target a decision drives at this tick: a follow decision's speed tracks the car
        ahead as it is now; with junction safety, a goal beyond a stop line the ego must yield at
        (``junction_stop``) ends at the line (the shortest goal distance can lie past a near line,
        and a plan to it would stop inside the junction), at rest for a decision to stop and, for
        one to go, at no more than the speed that still brakes to rest ``APPROACH_MARGIN`` before
        the line at ``APPROACH_DECEL``: the ego drives up to the line, from a standstill too (a
        plan at rest from rest does not move, and an ego that had stopped short waited there, its
        gaps to clear longer by as much). A decision to stop before a line with traffic
        (``next_stop_line``) also ends at the line: one that rolled over its line slowly left the
        ego in the roundabout's entry in front of a ring car."""
        space = self.space
        if decision.speed == space.follow_index:
            target = replace(target, speed=follow_target(space, scene, target.lateral_offset))
        if space.safety and space.junction_safety:
            stop = junction_stop(space, scene)
            if stop is None and target.speed == 0.0:
                stop = next_stop_line(space, scene)   # a stop ends at the line, never in the junction
            if stop is not None and target.goal_distance > max(stop, YIELD_GOAL):
                speed = min(target.speed, math.sqrt(2.0 * APPROACH_DECEL * max(stop - APPROACH_MARGIN, 0.0)))
                target = replace(target, goal_distance=max(stop, YIELD_GOAL), speed=speed)
        return target

    def plan(self, target: Target, scene) -> Trajectory:
        """Re-plan from the measured pose and speed (receding horizon, as the authors did) and from
        the acceleration the committed plan expects now, while the car keeps to that plan's speed."""
        return self.plan_many([target], scene)[0]

    def plan_many(self, targets: list[Target], scene) -> list[Trajectory]:
        """``plan`` for many targets from the same state, planned together."""
        return self.planner.plan_many(*self._plan_args(targets, scene))

    def _plan_args(self, targets: list[Target], scene) -> tuple:
        st, rp = scene.state, scene.route_pos
        limit = scene.route.lanes[rp.index].speed_limit
        return (st.x, st.y, st.yaw, max(st.speed, 0.0), self._start_accel(scene), scene.route, rp.s,
                [(t.lateral_offset, t.goal_distance, t.speed) for t in targets], limit)

    def _start_accel(self, scene) -> float:
        c = self.committed_plan
        if c is None or self.stitch_tolerance == 0.0:
            return scene.ego_accel
        k = min(int(round(scene.sim.tick / (c.t[1] - c.t[0]))), len(c.t) - 1)  # one tick into that plan
        return float(c.a[k]) if abs(float(c.v[k]) - scene.state.speed) <= self.stitch_tolerance else scene.ego_accel

    def preview(self, target: Target, scene) -> ControlOutput:
        """The control this target would give now, without advancing the controller."""
        return self.preview_many([target], scene)[0]

    def preview_many(self, targets: list[Target], scene) -> list[ControlOutput]:
        """``preview`` for many targets from the same state (decision inference), planned together."""
        plans = self.plan_many(targets, scene)
        if plans:
            self.last_plan = plans[-1]
        return [control(self.controller_config, scene.ego.model, scene.sim.tick, plan, scene.state,
                        self.controller_state) for plan in plans]

    def closest(self, targets: list[Target], scene, control_ref, weights) -> tuple[int | None, float, ControlOutput | None]:
        """The target whose control from this state comes closest to ``control_ref`` (the weighted
        squared error over steer and pedal; the first such target on a tie): its index, the error
        and its control, or (None, inf, None). The controller does not advance. The same answer as
        comparing every target's ``preview_many`` (decision inference), found with less work: the
        pedal needs only a target's speed profile, and its error alone bounds the whole error from
        below, so a target's path is sampled and its steering worked out only while that bound
        does not already exceed the best error found."""
        cfg, model, dt, st, cs = self.controller_config, scene.ego.model, scene.sim.tick, scene.state, self.controller_state
        paths, profiles = self.planner.profiles_many(*self._plan_args(targets, scene))
        ref, w = np.asarray(control_ref, dtype=float), np.asarray(weights, dtype=float)
        pedal = np.array([longitudinal(cfg, model, dt, prof, st, cs)[0] for prof in profiles])
        bound = w[1] * (pedal - ref[1]) ** 2        # the pedal's term of the error, as the error computes it
        best: tuple[int | None, float, ControlOutput | None] = (None, np.inf, None)
        for i in np.argsort(bound, kind="stable").tolist():
            if bound[i] > best[1]:
                break                                # every later bound is at least this one
            if bound[i] == best[1] and i > best[0]:
                continue
            out = control(cfg, model, dt, trajectory(paths[i], profiles[i]), st, cs)
            err = float(np.sum(w * (np.array(out.u) - ref) ** 2))
            if err < best[1] or (err == best[1] and i < best[0]):
                best = (i, err, out)
        return best

    def commit(self, out: ControlOutput) -> tuple[float, float]:
        self.controller_state = out.state
        self.committed_plan = out.plan
        return out.u

    def execute(self, decision, masks: DecisionMasks, scene) -> tuple[Decision, Target, ControlOutput]:
        """Check, resolve, plan and control; the controller state advances."""
        d = check_decision(self.space, decision, masks)
        target = self.target(d, scene)
        out = self.preview(self.now(target, d, scene), scene)
        self.commit(out)
        return d, target, out


def stack_driver(safety_masks: bool = True, junction_safety: bool | None = None) -> ModularDriver:
    """The stack a learned decision policy drives through, in training and in evaluation alike:
    with the RSS safety masks (moddec's default) or with the road's rules alone (the paper's);
    ``junction_safety``: whether the safety masks also yield at junctions (None: the decision
    space's default; no effect without the safety masks)."""
    if junction_safety is None:
        return ModularDriver(space=DecisionSpace(safety=safety_masks))
    return ModularDriver(space=DecisionSpace(safety=safety_masks, junction_safety=junction_safety))
