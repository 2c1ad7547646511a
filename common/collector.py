"""Collecting policy experience in fixed-length segments from one environment copy.

A collector keeps its episode running across calls (a segment may end mid-episode: it is then a
truncation and the value of the next observation bootstraps it). LBM acts through the modular
stack (GENERATE-TRAJ's per-tick StackDriver with the policy as decision agent); E2E emits controls
directly. Episode i of a collector uses seed ``seed + i * stride``, so copies never share a seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from moddec.common.batch import Batch
from moddec.common.scenarios import ScenarioConfig
from moddec.common.sim.outcome import Termination
from moddec.common.sim.scene import Scene
from moddec.common.stack.decision import DecisionMasks
from moddec.common.stack.observation import LocalMapObserver
from moddec.common.stack.rollout import AgentOutput, StackDriver


class Policy(Protocol):
    """What collecting needs of a policy: the Learner and an actor's ActingPolicy both are one."""

    algo: str

    def act(self, obs: np.ndarray, masks: list[np.ndarray] | None = None, deterministic: bool = False): ...


class PolicyAgent:
    """The learned decision policy as a DecisionAgent for the modular stack."""

    def __init__(self, learner: Policy, deterministic: bool = False) -> None:
        self.learner, self.deterministic = learner, deterministic

    def reset(self, scene: Scene) -> None:
        pass

    def act(self, obs: np.ndarray, masks: DecisionMasks, scene: Scene) -> AgentOutput:
        actions, log_prob = self.learner.act(obs, list(masks.heads()), self.deterministic)
        return AgentOutput(tuple(int(a) for a in actions[0]), tuple(float(x) for x in log_prob[0]))


@dataclass
class Segment:
    batch: Batch
    episodes: list[dict]   # metrics of the episodes that ended in this segment


class Collector:
    def __init__(self, scenario: ScenarioConfig, learner: Policy, seed: int, stride: int = 1_000_003, hold: int = 1) -> None:
        self.scene = Scene(scenario, visuals=False)
        self.learner = learner
        self.observer = LocalMapObserver()
        self.hold = hold
        self.stack = StackDriver(PolicyAgent(learner), observer=self.observer, hold=hold) if learner.algo == "lbm" else None
        self.seed, self.stride = seed, stride
        self.episode = 0
        self._start_episode()

    def _start_episode(self) -> None:
        self.scene.reset(self.seed + self.episode * self.stride)
        if self.stack is not None:
            self.stack.reset(self.scene)
        self.obs = self.observer.observe(self.scene)
        self.episode += 1

    def _act(self, obs: np.ndarray):
        if self.stack is not None:
            r = self.stack.tick(self.scene, obs)
            return (np.array(r.decision.as_tuple()), np.array(r.output.log_prob), [m.copy() for m in r.masks.heads()],
                    r.control, r.decided)
        actions, log_prob = self.learner.act(obs)
        a = actions[0]
        return a, log_prob[0], None, (float(np.clip(a[0], -1, 1)), float(np.clip(a[1], -1, 1))), True

    def collect(self, steps: int, on_tick=None) -> Segment:
        """``steps`` consecutive steps; ``on_tick()`` is called after every one (an actor's heartbeat)."""
        rec = {k: [] for k in ("obs", "act", "lp", "u", "done", "term", "reason", "final")}
        masks: list[list[np.ndarray]] = []
        decided: list[bool] = []
        starts, episodes = [0], []
        for t in range(steps):
            obs = self.obs
            action, log_prob, mask, u, sampled = self._act(obs)
            report = self.scene.step(u)
            nxt = self.observer.observe(self.scene)
            end = report.termination
            rec["obs"].append(obs)
            rec["act"].append(action)
            rec["lp"].append(log_prob)
            rec["u"].append(u)
            rec["final"].append(nxt)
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
                episodes.append(self.scene.metrics().as_dict())
                self._start_episode()
                if not last:
                    starts.append(t + 1)
            else:
                self.obs = nxt
        heads = [np.array([m[k] for m in masks]) for k in range(len(masks[0]))] if masks else None
        batch = Batch(np.array(rec["obs"], np.float32), np.array(rec["act"]), np.array(rec["lp"], np.float32),
                      np.array(rec["u"], np.float32), np.array(starts), np.array(rec["done"]), np.array(rec["term"]),
                      rec["reason"], np.array(rec["final"], np.float32), heads,
                      np.array(decided) if heads is not None and self.hold > 1 else None)
        return Segment(batch, episodes)

    def close(self) -> None:
        self.scene.close()
