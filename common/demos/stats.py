"""The paper's "Statistics of Expert Data" table, computed from the recorded steps themselves
(speeds and times as stored, not the recorder's own summary), and pictures of the trajectories."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from moddec.common.demos.dataset import Dataset
from moddec.common.road.maps import build_map
from moddec.common.scenarios import get_scenario
from moddec.common.sim.plots import draw_map, plt, save_figure


@dataclass(frozen=True)
class VariantStats:
    label: str
    episodes: int
    attempted: int
    collision_rate: float           # among kept episodes (the dataset)
    collision_rate_raw: float       # among all attempts up to the last kept one (before filtering)
    rejected: dict[str, int]
    time_mean: float
    time_std: float
    accel_mean: float               # mean over episodes of mean |dv/dt|
    jerk_mean: float                # mean over episodes of mean |d2v/dt2|
    ticks: int


def episode_comfort(speed: np.ndarray, tick: float) -> tuple[float, float]:
    acc = np.diff(speed) / tick
    jerk = np.diff(acc) / tick
    return (float(np.mean(np.abs(acc))) if len(acc) else 0.0, float(np.mean(np.abs(jerk))) if len(jerk) else 0.0)


def dataset_stats(ds: Dataset) -> tuple[list[VariantStats], dict[str, list[np.ndarray]]]:
    """Per sub-environment statistics, and each episode's (x, y) path for the pictures."""
    rows, paths = [], {}
    for label in ds.labels:
        info = ds.index["variants"][label]
        times, accs, jerks, collisions, ticks = [], [], [], 0, 0
        paths[label] = []
        for ep in ds.episodes([label]):
            tick = float(ep.meta["tick"])
            times.append(len(ep) * tick)
            a, j = episode_comfort(ep.speed, tick)
            accs.append(a)
            jerks.append(j)
            collisions += int(ep.outcome is not None and ep.outcome["reason"] == "collision")
            ticks += len(ep)
            paths[label].append(ep.pose[:, :2])
        n = len(times)
        raw = info["rejected_by_reason"].get("collision", 0)
        rows.append(VariantStats(label, n, info["attempted"], collisions / n if n else math.nan,
                                 raw / info["attempted"] if info["attempted"] else math.nan, info["rejected_by_reason"],
                                 float(np.mean(times)) if n else math.nan, float(np.std(times)) if n else math.nan,
                                 float(np.mean(accs)) if n else math.nan, float(np.mean(jerks)) if n else math.nan, ticks))
    return rows, paths


def stats_table(rows: list[VariantStats]) -> str:
    """The table in the paper's columns, plus what filtering removed."""
    head = (f"{'scenario':26s} {'kept':>5s} {'tried':>6s} {'coll %':>7s} {'raw coll %':>10s} {'time (s)':>14s} "
            f"{'|acc| m/s2':>10s} {'|jerk| m/s3':>11s}  rejected")
    lines = [head, "-" * len(head)]
    for r in rows:
        rej = ", ".join(f"{k}: {v}" for k, v in r.rejected.items()) or "-"
        lines.append(f"{r.label:26s} {r.episodes:5d} {r.attempted:6d} {100 * r.collision_rate:7.1f} "
                     f"{100 * r.collision_rate_raw:10.1f} {r.time_mean:7.1f} ± {r.time_std:4.1f} "
                     f"{r.accel_mean:10.2f} {r.jerk_mean:11.2f}  {rej}")
    return "\n".join(lines)


def plot_dataset(ds: Dataset, paths: dict[str, list[np.ndarray]], out: Path, per_variant: int = 30) -> Path:
    """One panel per sub-environment: its map and up to ``per_variant`` trajectories."""
    labels = list(paths)
    cols = min(4, len(labels))
    rows = math.ceil(len(labels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    for ax in axes.flat[len(labels):]:
        ax.axis("off")
    for ax, label in zip(axes.flat, labels):
        network = build_map(get_scenario(label).map)
        draw_map(ax, network)
        chosen = paths[label][:per_variant]
        for k, p in enumerate(chosen):
            ax.plot(p[:, 0], p[:, 1], lw=0.8, alpha=0.7, color=plt.get_cmap("viridis")(k / max(1, len(chosen) - 1)), zorder=3)
        if chosen:
            pts = np.concatenate(chosen)
            lo, hi = pts.min(axis=0) - 20, pts.max(axis=0) + 20
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title(f"{label} ({len(paths[label])} episodes)", fontsize=9)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"Demonstrations in {ds.root.name}", fontsize=11)
    return save_figure(fig, out)


def plot_comfort(rows: list[VariantStats], out: Path) -> Path:
    """The table's comfort columns as bars, with the paper's expert range shaded."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    labels = [r.label for r in rows]
    y = np.arange(len(rows))
    for ax, values, name, band in ((axes[0], [r.accel_mean for r in rows], "mean |acceleration| (m/s²)", (1.6, 5.0)),
                                   (axes[1], [r.jerk_mean for r in rows], "mean |jerk| (m/s³)", (1.5, 7.1))):
        ax.axvspan(*band, color="#f3d9a4", alpha=0.5, label="paper's human experts")
        ax.barh(y, values, color="#4c72b0")
        ax.set_yticks(y, labels, fontsize=8)
        ax.set_xlabel(name)
        ax.invert_yaxis()
        ax.legend(fontsize=7, loc="lower right")
    return save_figure(fig, out)
