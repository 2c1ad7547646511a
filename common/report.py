"""The paper's comparison: several agents on the same scenarios and seeds, as one Markdown table, a
bar chart, and per-scenario trajectory figures (one seed, every agent; like the paper's Fig. 4)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from moddec.common.evaluation import Summary, evaluate, plan_jobs, summarise
from moddec.common.road.maps import build_map
from moddec.common.sim.plots import draw_map, plt, save_figure

COLUMNS = (("collision_rate", "collision %"), ("success_rate", "success %"), ("time_mean", "time (s)"),
           ("accel_mean", "|acc| m/s²"), ("jerk_mean", "|jerk| m/s³"))


def checkpoint_for(checkpoints: dict[str, str] | None, scenario) -> str | None:
    """A checkpoint given for this sub-environment, for its scenario, or for every scenario ("*")."""
    if not checkpoints:
        return None
    for key in (scenario.label, scenario.name, "*"):
        if key in checkpoints:
            return checkpoints[key]
    raise KeyError(f"no checkpoint given for {scenario.label} (have {', '.join(checkpoints)})")


def run_agents(agents: dict[str, dict[str, str] | None], scenarios, episodes: int, seed: int, workers: int, progress=None,
               greedy: bool = False):
    """{agent: (summaries, results)} with results as (row, path) pairs. Each agent maps to its
    checkpoints by scenario (see ``checkpoint_for``) or to None for agents that need none. Every
    agent drives the same seeds."""
    out = {}
    for agent, checkpoints in agents.items():
        jobs = [j for sc in scenarios
                for j in plan_jobs(agent, [sc], episodes, seed, checkpoint=checkpoint_for(checkpoints, sc), greedy=greedy)]
        results = evaluate(jobs, workers, progress)
        out[agent] = (summarise([r for r, _ in results]), results)
    return out


def comparison_markdown(runs: dict) -> str:
    agents = list(runs)
    scenarios = [s.scenario for s in runs[agents[0]][0]]
    lines = ["| scenario | metric | " + " | ".join(agents) + " |", "|---|---|" + "---:|" * len(agents)]
    for name in scenarios:
        by_agent = {a: next(s for s in runs[a][0] if s.scenario == name) for a in agents}
        for field, title in COLUMNS:
            cells = []
            for a in agents:
                s: Summary = by_agent[a]
                v = getattr(s, field)
                if field == "time_mean":
                    cells.append("–" if math.isnan(v) else f"{v:.1f} ± {s.time_std:.1f}")
                elif field in ("accel_mean", "jerk_mean"):
                    cells.append(f"{v:.2f}")
                else:
                    cells.append(f"{v:.0f}")
            lines.append(f"| {name if field == 'collision_rate' else ''} | {title} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_comparison(runs: dict, out: Path) -> Path:
    agents = list(runs)
    scenarios = [s.scenario for s in runs[agents[0]][0]]
    fig, axes = plt.subplots(1, len(COLUMNS), figsize=(3.4 * len(COLUMNS), max(3.0, 0.5 * len(scenarios) + 1.5)), sharey=True)
    y = np.arange(len(scenarios))
    h = 0.8 / len(agents)
    for ax, (field, title) in zip(axes, COLUMNS):
        for k, a in enumerate(agents):
            vals = [getattr(next(s for s in runs[a][0] if s.scenario == n), field) for n in scenarios]
            ax.barh(y + (k - (len(agents) - 1) / 2) * h, np.nan_to_num(vals), h, label=a)
        ax.set_title(title, fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, scenarios, fontsize=8)
    axes[0].invert_yaxis()
    axes[-1].legend(fontsize=7)
    return save_figure(fig, out)


def plot_trajectories(runs: dict, scenario, out: Path, seed: int) -> Path:
    """One episode (the same seed) of every agent over the map, coloured by speed."""
    agents = list(runs)
    fig, axes = plt.subplots(1, len(agents), figsize=(4.2 * len(agents), 4.4), squeeze=False)
    network = build_map(scenario.map)
    for ax, a in zip(axes[0], agents):
        draw_map(ax, network)
        match = [(r, p) for r, p in runs[a][1] if r["scenario"] == scenario.label and r["seed"] == seed]
        if match:
            row, path = match[0]
            path = np.asarray(path)
            ax.plot(path[:, 0], path[:, 1], lw=2.0, color="#1f77b4", zorder=3)
            ax.plot(*path[0], "o", color="k", ms=4, zorder=4)
            lo, hi = path.min(axis=0) - 25, path.max(axis=0) + 25
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_title(f"{a}: {row['reason']}, jerk {row['mean_abs_jerk']:.2f}", fontsize=9)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    fig.suptitle(f"{scenario.title} @ {scenario.speed or '-'} km/h, seed {seed}", fontsize=10)
    return save_figure(fig, out)
