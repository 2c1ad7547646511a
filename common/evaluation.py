"""The evaluation harness: run an agent on scenarios for many seeded episodes, in parallel worker
processes, and summarise the paper's way (collision rate, success rate, time taken, mean
|acceleration|, mean |jerk|).

An agent is named in ``AGENTS``: decision agents drive through the modular stack (``StackDriver``:
decision -> plan -> control, keeping no record, so observing only when deciding); control-level drivers (the scripted autopilot, the experts) drive directly; every
learning algorithm's trained policy is an agent under the algorithm's name, read from a
checkpoint (``moddec.common.models.checkpoint``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable
from concurrent.futures import as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from moddec.common.algorithms import ALGORITHMS, Algorithm
from moddec.common.collector import ControlPolicyDriver, PolicyAgent
from moddec.common.experts.scripted import ScriptedExpert
from moddec.common.models.checkpoint import load_policy
from moddec.common.scenarios import ScenarioConfig
from moddec.common.sim.autopilot import Autopilot
from moddec.common.sim.episode import drive_episode, run_episode
from moddec.common.sim.outcome import EpisodeMetrics
from moddec.common.sim.scene import Scene
from moddec.common.stack.modular import ModularDriver, stack_driver
from moddec.common.stack.observation import LocalMapObserver
from moddec.common.stack.rollout import StackDriver
from moddec.common.stack.rule_based import RuleBasedAgent
from moddec.common.workers import process_pool

EpisodeRunner = Callable[..., tuple[EpisodeMetrics, np.ndarray]]
"""run(scene, seed, on_tick=None, progress=None) -> (episode record, ego path)."""


def _rule_based(checkpoint: str | None = None, greedy: bool = False) -> EpisodeRunner:
    agent, driver = RuleBasedAgent(), ModularDriver()

    def run(scene: Scene, seed: int, on_tick=None, progress=None):
        return run_episode(scene, StackDriver(agent, driver, record=False), seed, on_tick, progress)

    return run


def _autopilot(checkpoint: str | None = None, greedy: bool = False) -> EpisodeRunner:
    driver = Autopilot()

    def run(scene: Scene, seed: int, on_tick=None, progress=None):
        return drive_episode(scene, driver.act, seed, on_tick=on_tick, progress=progress)

    return run


def _expert(checkpoint: str | None = None, greedy: bool = False) -> EpisodeRunner:
    expert = ScriptedExpert()

    def run(scene: Scene, seed: int, on_tick=None, progress=None):
        return drive_episode(scene, expert.act, seed, on_tick=on_tick, progress=progress, on_reset=expert.reset)

    return run


def policy_runner(policy, greedy: bool = False, hold: int = 1, safety_masks: bool = True,
                  commit: int = 0, junction_safety: bool | None = None) -> EpisodeRunner:
    """Episodes driven by a learned policy (an ``ActingPolicy``): through the modular stack when its algorithm acts through it (LBM), on the
    controls directly otherwise (E2E, BC). It samples its actions as in training, seeded by the
    episode seed so that episodes repeat, or takes the most likely ones with ``greedy`` (LBM: at
    a stop, and keeping its lane where it may change, it leaves at the median of the sampling
    policy's waiting time, ``PolicyAgent``)."""
    if policy.algorithm.acts_through_stack:
        driver = stack_driver(safety_masks, junction_safety)
        agent = PolicyAgent(policy, deterministic=greedy, waits=driver.space.waits)
        heads = policy.head_sizes
        if heads != driver.space.sizes:
            raise ValueError(f"the policy decides over heads of sizes {heads}, this decision space has {driver.space.sizes}"
                             " (a policy of another decision space: evaluate it with the moddec that trained it)")

        def run(scene: Scene, seed: int, on_tick=None, progress=None):
            policy.reseed(seed)
            stack = StackDriver(agent, driver, hold=hold, commit=commit, record=False)
            return run_episode(scene, stack, seed, on_tick, progress)
        return run
    driver, observer = ControlPolicyDriver(policy, deterministic=greedy), LocalMapObserver()

    def run_direct(scene: Scene, seed: int, on_tick=None, progress=None):
        policy.reseed(seed)
        return run_episode(scene, driver, seed, on_tick=on_tick, progress=progress, observation=observer)
    return run_direct


def _learned(algorithm: type[Algorithm]):
    """A trained policy of ``algorithm`` from a checkpoint (see ``policy_runner``)."""
    def factory(checkpoint: str | None = None, greedy: bool = False) -> EpisodeRunner:
        if checkpoint is None:
            raise ValueError(f"agent {algorithm.name} needs --checkpoint")
        policy, extra = load_policy(checkpoint)
        if policy.algorithm is not algorithm:
            raise ValueError(f"{checkpoint} holds a {policy.algorithm.name} policy, not {algorithm.name}")
        # decide as often as in training, under the masks it was trained with
        return policy_runner(policy, greedy, hold=extra.get("hold", 1), safety_masks=extra.get("safety_masks", True),
                             commit=int(extra.get("commit", 0)), junction_safety=bool(extra.get("junction_safety", False)))   # absent: trained without
    return factory


AGENTS: dict[str, Callable[..., EpisodeRunner]] = {
    "rule-based": _rule_based, "expert": _expert, "autopilot": _autopilot,
    **{name: _learned(algorithm) for name, algorithm in ALGORITHMS.items()}}


def make_runner(agent: str, checkpoint: str | None = None, greedy: bool = False) -> EpisodeRunner:
    if agent not in AGENTS:
        raise KeyError(f"unknown agent {agent!r}; valid: {', '.join(AGENTS)}")
    return AGENTS[agent](checkpoint, greedy)


@dataclass(frozen=True)
class Job:
    agent: str
    scenario: ScenarioConfig
    seeds: tuple[int, ...]
    checkpoint: str | None = None
    greedy: bool = False


def run_job(job: Job) -> list[tuple[dict, list]]:
    """One worker's share: episodes of one scenario (one Scene reused), as (row, path) pairs."""
    runner = make_runner(job.agent, job.checkpoint, job.greedy)
    scene = Scene(job.scenario, visuals=False)
    out = []
    try:
        for seed in job.seeds:
            metrics, path = runner(scene, seed)
            row = metrics.as_dict()
            row["agent"] = job.agent
            out.append((row, path[:: max(1, len(path) // 400)].tolist()))
    finally:
        scene.close()
    return out


def plan_jobs(agent: str, scenarios: Iterable[ScenarioConfig], episodes: int, seed: int,
              chunk: int = 10, checkpoint: str | None = None, greedy: bool = False) -> list[Job]:
    """Episode i of every scenario uses seed + i, so scenarios are comparable seed by seed."""
    jobs = []
    for cfg in scenarios:
        seeds = [seed + i for i in range(episodes)]
        for k in range(0, len(seeds), chunk):
            jobs.append(Job(agent, cfg, tuple(seeds[k:k + chunk]), checkpoint, greedy))
    return jobs


def evaluate(jobs: list[Job], workers: int, progress=None) -> list[tuple[dict, list]]:
    """Run the jobs (in ``workers`` processes when > 1); results in job order."""
    if workers <= 1:
        results = []
        for job in jobs:
            part = run_job(job)
            results.append(part)
            if progress is not None:
                progress.update(len(part))
        return [r for part in results for r in part]
    slots: list[list | None] = [None] * len(jobs)
    with process_pool(workers) as pool:
        futures = {pool.submit(run_job, job): i for i, job in enumerate(jobs)}
        for fut in as_completed(futures):
            slots[futures[fut]] = fut.result()
            if progress is not None:
                progress.update(len(slots[futures[fut]]))
    return [r for part in slots for r in part]


@dataclass(frozen=True)
class Summary:
    scenario: str
    episodes: int
    success_rate: float
    collision_rate: float
    time_mean: float
    time_std: float
    accel_mean: float
    accel_std: float
    jerk_mean: float
    jerk_std: float
    reasons: dict[str, int]


def summarise(rows: list[dict]) -> list[Summary]:
    """Per scenario; time taken over successful episodes (NaN when none succeeded), comfort over all."""
    out = []
    for name in dict.fromkeys(r["scenario"] for r in rows):
        rs = [r for r in rows if r["scenario"] == name]
        ok = [r["time_taken"] for r in rs if r["success"]]
        acc = [r["mean_abs_accel"] for r in rs]
        jerk = [r["mean_abs_jerk"] for r in rs]
        reasons: dict[str, int] = {}
        for r in rs:
            reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
        out.append(Summary(name, len(rs), 100.0 * len(ok) / len(rs), 100.0 * sum(r["collision"] for r in rs) / len(rs),
                           float(np.mean(ok)) if ok else math.nan, float(np.std(ok)) if ok else math.nan,
                           float(np.mean(acc)), float(np.std(acc)), float(np.mean(jerk)), float(np.std(jerk)),
                           reasons))
    return out


def summary_markdown(agent: str, summaries: list[Summary]) -> str:
    lines = [f"### {agent}", "",
             "| scenario | episodes | collision % | success % | time taken (s) | accel (m/s²) | jerk (m/s³) | outcomes |",
             "|---|---:|---:|---:|---:|---:|---:|---|"]
    for s in summaries:
        outcomes = ", ".join(f"{k} {v}" for k, v in sorted(s.reasons.items(), key=lambda kv: -kv[1]))
        time = "–" if math.isnan(s.time_mean) else f"{s.time_mean:.2f} ± {s.time_std:.2f}"
        lines.append(f"| {s.scenario} | {s.episodes} | {s.collision_rate:.1f} | {s.success_rate:.1f} | {time} | "
                     f"{s.accel_mean:.2f} ± {s.accel_std:.2f} | {s.jerk_mean:.2f} ± {s.jerk_std:.2f} | {outcomes} |")
    return "\n".join(lines) + "\n"


def plot_summary(agent: str, summaries: list[Summary], out: Path) -> Path:
    from moddec.common.sim.plots import plt, save_figure

    names = [s.scenario for s in summaries]
    fig, axes = plt.subplots(1, 4, figsize=(16, max(3.0, 0.45 * len(names) + 1.5)), sharey=True)
    y = np.arange(len(names))
    panels = [("collision / success (%)", None), ("time taken (s)", ("time_mean", "time_std")),
              ("mean |accel| (m/s²)", ("accel_mean", "accel_std")), ("mean |jerk| (m/s³)", ("jerk_mean", "jerk_std"))]
    for ax, (title, fields) in zip(axes, panels):
        if fields is None:
            ax.barh(y - 0.2, [s.collision_rate for s in summaries], 0.4, color="#d62728", label="collision")
            ax.barh(y + 0.2, [s.success_rate for s in summaries], 0.4, color="#2ca02c", label="success")
            ax.set_xlim(0, 100)
            ax.legend(fontsize=8)
        else:
            vals = [getattr(s, fields[0]) for s in summaries]
            errs = [getattr(s, fields[1]) for s in summaries]
            ax.barh(y, np.nan_to_num(vals), xerr=np.nan_to_num(errs), color="#1f77b4")
        ax.set_title(title, fontsize=10)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, names, fontsize=8)
    axes[0].invert_yaxis()
    fig.suptitle(f"{agent}: {summaries[0].episodes if summaries else 0} episodes per scenario")
    return save_figure(fig, out)


def write_rows(rows: list[dict], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    tmp.replace(path)
    return path
