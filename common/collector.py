"""Collecting policy experience in fixed-length segments from one environment copy.

A collector keeps its episode running across calls (a segment may end mid-episode: it is then a
truncation and the value of the next observation bootstraps it). A policy whose algorithm acts
through the stack (LBM) drives GENERATE-TRAJ's per-tick StackDriver as its decision agent; the
others (E2E) emit controls directly. Episode i of a collector uses seed ``seed + i * stride``, so
copies never share a seed. Episodes run through the shared episode loop
(``moddec.common.sim.episode``), tick by tick, because a segment ends wherever its step count does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from moddec.common.algorithms import Algorithm
from moddec.common.batch import Batch
from moddec.common.models.acting import greedy_wait
from moddec.common.scenarios import ScenarioConfig
from moddec.common.sim.episode import EpisodeLoop
from moddec.common.sim.outcome import Termination
from moddec.common.sim.scene import Scene
from moddec.common.stack.agent import AgentOutput
from moddec.common.stack.decision import DecisionMasks
from moddec.common.stack.modular import stack_driver
from moddec.common.stack.observation import LocalMapObserver
from moddec.common.stack.rollout import StackDriver


class Policy(Protocol):
    """What collecting needs of a policy: the Learner and an actor's ActingPolicy both are one."""

    algorithm: type[Algorithm]

    def act(self, obs: np.ndarray, masks: list[np.ndarray] | None = None, deterministic: bool = False): ...


class PolicyAgent:
    """The learned decision policy as a DecisionAgent for the modular stack: it samples its
    decisions, or with ``deterministic`` takes the most likely ones, except where it would wait:
    there it leaves at the median of the sampling policy's waiting time (``greedy_wait``).
    ``waits``: the (head, class) pairs that wait, ``DecisionSpace.waits`` (standing at a stop,
    keeping the lane); empty: the most likely decision throughout."""

    def __init__(self, learner: Policy, deterministic: bool = False, waits: tuple[tuple[int, int], ...] = ()) -> None:
        self.learner, self.deterministic, self.waits = learner, deterministic, tuple(waits)
        self.waiting = {head: 1.0 for head, _ in self.waits}

    def reset(self, scene: Scene) -> None:
        self.waiting = {head: 1.0 for head, _ in self.waits}

    def act(self, obs: np.ndarray, masks: DecisionMasks, scene: Scene) -> AgentOutput:
        heads = list(masks.heads())
        actions, log_prob = self.learner.act(obs, heads, self.deterministic)
        decision, log_prob = [int(a) for a in actions[0]], [float(x) for x in log_prob[0]]
        if self.deterministic:
            logp = None
            for head, stay in self.waits:
                if decision[head] != stay:
                    self.waiting[head] = 1.0
                    continue
                if logp is None:
                    logp = self.learner.log_probs(obs, heads)[0]
                other, self.waiting[head] = greedy_wait(logp[head], heads[head], stay, self.waiting[head])
                if other is not None:
                    decision[head], log_prob[head] = other, float(logp[head][other])
        return AgentOutput(tuple(decision), tuple(log_prob))


class ControlPolicyDriver:
    """A policy that emits controls (E2E, BC) as an episode loop's driver: it acts on the loop's
    observation; ``last`` keeps the sampled action and its log-probability."""

    def __init__(self, policy: Policy, deterministic: bool = False) -> None:
        self.policy, self.deterministic = policy, deterministic

    def reset(self, scene: Scene, seed: int | None) -> None:
        self.last: tuple[np.ndarray, np.ndarray] | None = None

    def act(self, scene: Scene, obs: np.ndarray) -> tuple[float, float]:
        actions, log_prob = self.policy.act(obs, deterministic=self.deterministic)
        self.last = (actions[0], log_prob[0])
        return self.policy.algorithm.to_control(actions[0])


@dataclass
class Segment:
    batch: Batch
    episodes: list[dict]   # metrics of the episodes that ended in this segment


class Collector:
    def __init__(self, scenario: ScenarioConfig, learner: Policy, seed: int, stride: int = 1_000_003, hold: int = 1,
                 first_episode: int = 0, safety_masks: bool = True, commit: int = 0,
                 junction_safety: bool | None = None) -> None:
        """``first_episode``: the index of the episode to start with (a resumed run continues
        with the seeds its collectors had not used yet); ``safety_masks`` False leaves the
        decisions masked by the road's rules only (the paper's decision space), ``junction_safety``
        says whether they check junctions (None: the stack's default; ``stack_driver``); ``hold`` and
        ``commit``: when the policy decides (``StackDriver``)."""
        self.scene = Scene(scenario, visuals=False)
        self.learner = learner
        self.observer = LocalMapObserver()
        self.hold, self.commit = hold, commit
        if learner.algorithm.acts_through_stack:
            self.stack: StackDriver | None = StackDriver(PolicyAgent(learner), stack_driver(safety_masks, junction_safety),
                                                         observer=self.observer, hold=hold, commit=commit)
            driver = self.stack
        else:
            self.stack, driver = None, ControlPolicyDriver(learner)
        self.driver = driver
        self.loop = EpisodeLoop(self.scene, driver, observation=self.observer)
        self.seed, self.stride = seed, stride
        self.episode = first_episode
        self._start_episode()

    def _start_episode(self) -> None:
        self.loop.reset(self.seed + self.episode * self.stride)
        self.episode += 1

    def _taken(self):
        """What the policy did at the last tick: action, per-component log-probability, the masks
        it chose under (None without the stack) and whether it took a new decision."""
        if self.stack is not None:
            r = self.stack.last
            return np.array(r.decision.as_tuple()), np.array(r.output.log_prob), [m.copy() for m in r.masks.heads()], \
                r.decided
        action, log_prob = self.driver.last
        return action, log_prob, None, True

    def collect(self, steps: int, on_tick=None) -> Segment:
        """``steps`` consecutive steps; ``on_tick()`` is called after every one (an actor's heartbeat)."""
        rec = {k: [] for k in ("obs", "act", "lp", "u", "done", "term", "reason", "final")}
        masks: list[list[np.ndarray]] = []
        decided: list[bool] = []
        starts, episodes = [0], []
        for t in range(steps):
            tick = self.loop.tick()
            action, log_prob, mask, sampled = self._taken()
            end = tick.report.termination
            rec["obs"].append(tick.obs)
            rec["act"].append(action)
            rec["lp"].append(log_prob)
            rec["u"].append(tick.control)
            rec["final"].append(tick.next_obs)
            if mask is not None:
                masks.append(mask)
                decided.append(sampled)
            if on_tick is not None:
                on_tick()
            last = t == steps - 1
            rec["done"].append(end is not None or last)
            rec["term"].append(end is not None and end is not Termination.TIMEOUT)
            rec["reason"].append(end.value if end is not None else "")
            if end is not None:
                episodes.append(self.loop.metrics.as_dict())
                self._start_episode()
                if not last:
                    starts.append(t + 1)
        heads = [np.array([m[k] for m in masks]) for k in range(len(masks[0]))] if masks else None
        batch = Batch(np.array(rec["obs"], np.float32), np.array(rec["act"]), np.array(rec["lp"], np.float32),
                      np.array(rec["u"], np.float32), np.array(starts), np.array(rec["done"]), np.array(rec["term"]),
                      rec["reason"], np.array(rec["final"], np.float32), heads,
                      np.array(decided) if heads is not None and (self.hold > 1 or self.commit > 0) else None)
        return Segment(batch, episodes)

    def close(self) -> None:
        self.scene.close()
