"""GENERATE-TRAJ (the paper's Algorithm 2): observe, decide, plan, control, step — the modular
stack as a driver of the shared episode loop (``moddec.common.sim.episode``), for evaluation,
the oracle demonstrations and the learner's collectors alike.

Each tick records the observation s, the decision d with its per-head log-probability and the
masks it was taken under, and the control u that the planner and controller produced; the episode
ends with its termination and metrics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from moddec.common.sim.bench import whole_episode_rate
from moddec.common.sim.episode import (EpisodeLoop, EpisodeObserver, PathRecorder, SceneCallback, Tick, TickCounter,
                                       run_episode)
from moddec.common.sim.outcome import EpisodeMetrics
from moddec.common.sim.perception import lane_neighbours
from moddec.common.sim.scene import Scene
from moddec.common.stack.agent import AgentOutput, DecisionAgent
from moddec.common.stack.decision import Decision, DecisionMasks, check_decision, compute_masks
from moddec.common.stack.modular import ModularDriver, Target
from moddec.common.stack.observation import LocalMapObserver, validate_observation
from moddec.common.stack.rule_based import RuleBasedAgent


@dataclass
class Rollout:
    obs: np.ndarray        # (T, obs) float32
    decision: np.ndarray   # (T, 3) int
    log_prob: np.ndarray   # (T, 3) float32
    decided: np.ndarray    # (T,) bool: a new decision was taken at this tick
    mask_lateral: np.ndarray
    mask_distance: np.ndarray
    mask_speed: np.ndarray
    control: np.ndarray    # (T, 2) float32
    path: np.ndarray       # (T + 1, 2) ego positions
    metrics: EpisodeMetrics
    planner_fallbacks: int

    @property
    def termination(self) -> str:
        return self.metrics.reason

    def __len__(self) -> int:
        return len(self.control)


@dataclass(frozen=True)
class TickRecord:
    obs: np.ndarray | None        # None: not observed (``StackDriver(record=False)`` between decisions)
    masks: DecisionMasks
    decision: Decision
    output: AgentOutput
    decided: bool
    control: tuple[float, float]


class StackDriver:
    """The modular stack as a control-level driver: every tick observe, decide when a decision is
    due, plan and control. GENERATE-TRAJ, the oracle demonstration expert and the learner's
    collectors drive through it; as an episode loop's driver (``reset``, ``act``) it keeps the last
    tick's record in ``last``.

    When a decision is due: every ``hold`` ticks; with ``commit`` > 0, instead, when the held
    decision is done or the situation it was taken in has gone (``commitment_over``), and after
    ``commit`` ticks at the latest. Either way at once when the masks forbid the held decision.

    ``record`` False is for a caller that keeps no record of the ticks (evaluation): the
    observation is then made only when a decision is due, and never for an agent that does not
    read it (``reads_observation`` False: the rule-based module reads the scene). The episode is
    the same; ``last.obs`` is None on the ticks without one."""

    def __init__(self, agent: DecisionAgent, driver: ModularDriver | None = None,
                 observer: LocalMapObserver | None = None, hold: int = 1, commit: int = 0,
                 record: bool = True) -> None:
        check_schedule(hold, commit)
        self.agent, self.hold, self.commit, self.record = agent, hold, commit, record
        self.driver = driver or ModularDriver()
        self.observer = observer or LocalMapObserver()
        self._reads = getattr(agent, "reads_observation", True)

    def reset(self, scene: Scene, seed: int | None = None) -> None:
        self.driver.reset()
        self.agent.reset(scene)
        self._held: tuple[Decision, Target, AgentOutput] | None = None
        self._taken: Situation | None = None
        self._tick = self._since = 0
        self.fallbacks = 0
        self.last: TickRecord | None = None

    def act(self, scene: Scene, obs: np.ndarray | None = None) -> tuple[float, float]:
        """``tick`` as a driver: the control; the record is in ``last``."""
        self.last = self.tick(scene, obs)
        return self.last.control

    def _due(self, scene: Scene, masks: DecisionMasks) -> bool:
        if self._held is None:
            return True
        try:
            check_decision(self.driver.space, self._held[0], masks)
        except ValueError:
            return True
        if not self.commit:
            return self._tick % self.hold == 0
        return self._since >= self.commit or commitment_over(self._taken, situation(scene), self._held[1])

    def tick(self, scene: Scene, obs: np.ndarray | None = None) -> TickRecord:
        """One tick's decision and control (the controller state advances; the scene does not)."""
        masks = compute_masks(self.driver.space, scene)
        decide = self._due(scene, masks)
        if obs is None and (self.record or (decide and self._reads)):
            obs = self.observer.observe(scene)
        if obs is not None:
            obs = validate_observation(obs)
        space = self.driver.space
        if decide:
            out = self.agent.act(obs, masks, scene)
            d = check_decision(space, out.decision, masks)
            if np.shape(out.log_prob) != (3,):
                raise ValueError(f"log_prob must be three numbers (one per head), got {out.log_prob!r}")
            self._held = (d, self.driver.target(d, scene), out)
            self._since = 0
            if self.commit:
                self._taken = situation(scene)
        d, target, out = self._held
        control = self.driver.preview(self.driver.now(target, d, scene), scene)
        self.fallbacks += int(self.driver.last_plan.used_fallback)
        u = self.driver.commit(control)
        self._tick += 1
        self._since += 1
        return TickRecord(obs, masks, d, out, decide, u)


def check_schedule(hold: int, commit: int) -> None:
    """When decisions are taken: every ``hold`` >= 1 ticks, or committed for ``commit`` ticks at
    most (0: no commitment; then ``hold`` must be 1)."""
    if hold < 1:
        raise ValueError(f"hold must be >= 1 tick, got {hold}")
    if commit < 0:
        raise ValueError(f"commit must be >= 0 ticks (0: no commitment), got {commit}")
    if commit and hold != 1:
        raise ValueError(f"commit ({commit}) and hold ({hold}) are two schedules; give one of them "
                         "(--commit 0 to decide every --hold ticks)")


@dataclass(frozen=True)
class Situation:
    """What a committed decision was taken in: where along the route, behind which car, whether
    inside a junction."""

    s: float
    leader: int | None
    in_junction: bool


def situation(scene: Scene) -> Situation:
    lane, offset = scene.route.lane_at(scene.route_pos)
    leader, _ = lane_neighbours(scene, offset, lane.width)
    rp = scene.route_pos
    return Situation(rp.s, None if leader is None else leader.slot, scene.route.lanes[rp.index].junction is not None)


def commitment_over(taken: Situation, now: Situation, target: Target) -> bool:
    """A committed decision is done when the ego has driven its goal distance, and void when the
    car ahead is another one (or none, or one where there was none) or the ego has entered or
    left a junction."""
    return now.s - taken.s >= target.goal_distance or now.leader != taken.leader or now.in_junction != taken.in_junction


class RolloutRecorder(EpisodeObserver):
    """What GENERATE-TRAJ keeps of every tick: the stack's record (observation, decision, its
    log-probability, whether it was new, the masks) and the control."""

    def __init__(self, stack: StackDriver) -> None:
        self.stack = stack

    def on_reset(self, scene: Scene, seed: int | None) -> None:
        self.rows: dict[str, list] = {k: [] for k in ("obs", "decision", "log_prob", "decided", "ml", "md", "ms", "u")}

    def on_tick(self, scene: Scene, tick: Tick) -> None:
        r, rec = self.stack.last, self.rows
        rec["obs"].append(r.obs)
        rec["decision"].append(r.decision.as_tuple())
        rec["log_prob"].append(r.output.log_prob)
        rec["decided"].append(r.decided)
        rec["ml"].append(r.masks.lateral)
        rec["md"].append(r.masks.distance)
        rec["ms"].append(r.masks.speed)
        rec["u"].append(r.control)

    def rollout(self, path: np.ndarray, metrics: EpisodeMetrics) -> Rollout:
        rec = self.rows
        return Rollout(np.array(rec["obs"], dtype=np.float32), np.array(rec["decision"], dtype=np.int64),
                       np.array(rec["log_prob"], dtype=np.float32), np.array(rec["decided"]),
                       np.array(rec["ml"]), np.array(rec["md"]), np.array(rec["ms"]),
                       np.array(rec["u"], dtype=np.float32), path, metrics, self.stack.fallbacks)


def generate_traj(scene: Scene, agent: DecisionAgent, seed: int, driver: ModularDriver | None = None,
                  observer: LocalMapObserver | None = None, hold: int = 1,
                  on_tick: Callable[[Scene], None] | None = None, progress=None, commit: int = 0) -> Rollout:
    """One episode. A decision is taken when due (``StackDriver``: every ``hold`` ticks, or with
    ``commit`` when it is done or void, ``commit`` ticks at most) and re-planned from the current state every tick in
    between. ``on_tick`` sees the scene after reset and after every tick; ``progress`` counts the ticks."""
    stack = StackDriver(agent, driver, observer, hold, commit)
    recorder, path = RolloutRecorder(stack), PathRecorder()
    observers: list[EpisodeObserver] = [recorder, path]
    observers += [TickCounter(progress)] if progress is not None else []
    observers += [SceneCallback(on_tick)] if on_tick is not None else []
    metrics = EpisodeLoop(scene, stack, observers).run(seed)
    return recorder.rollout(path.path, metrics)


def bench_loop(scenario, ticks: int = 2000, seed: int = 0, record: bool = True) -> tuple[float, int]:
    """Full-loop rate with the rule-based agent: ticks per second over at least ``ticks`` ticks of
    whole episodes, and the episodes it took. ``record`` True: GENERATE-TRAJ as training runs it
    (observe, decide, plan, control, step, every tick recorded); False: as evaluation runs it (no
    record, and so no observation: the rule-based module reads the scene)."""
    scene = Scene(scenario, visuals=False)
    agent, driver = RuleBasedAgent(), ModularDriver()

    def episode(s: int) -> int:
        if record:
            return len(generate_traj(scene, agent, s, driver=driver))
        return len(run_episode(scene, StackDriver(agent, driver, record=False), s)[1]) - 1

    try:
        return whole_episode_rate(episode, ticks, seed)
    finally:
        scene.close()
