"""Pictures of maps and driven paths (matplotlib, headless)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from moddec.common.road.network import RoadNetwork  # noqa: E402

ROAD_COLOUR = "#b8b8b8"
JUNCTION_COLOUR = "#d8d8d8"


def save_figure(fig, out: Path, dpi: int = 100) -> Path:
    """Lay out, write (creating the folder) and close a figure."""
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def draw_map(ax, network: RoadNetwork) -> None:
    """Lanes as grey strips (junction lanes lighter), drawn under everything else."""
    for lane in network.lanes:
        s = lane.geometry.sample(2.0)
        pts = lane.geometry.position(s)
        ax.plot(pts[:, 0], pts[:, 1], color=JUNCTION_COLOUR if lane.junction else ROAD_COLOUR,
                lw=2.0, solid_capstyle="butt", zorder=1)


def plot_paths(network: RoadNetwork, paths: Sequence[np.ndarray], labels: Sequence[str], out: Path,
               title: str = "", focus: np.ndarray | None = None, margin: float = 40.0) -> Path:
    """Driven paths (each an (N, 2) array) over the map, one colour per path, start and end marked.
    ``focus`` limits the view to the points given (default: the paths themselves)."""
    fig, ax = plt.subplots(figsize=(7, 7))
    draw_map(ax, network)
    cmap = plt.get_cmap("tab10")
    for i, (path, label) in enumerate(zip(paths, labels)):
        if len(path) == 0:
            continue
        colour = cmap(i % 10)
        ax.plot(path[:, 0], path[:, 1], color=colour, lw=1.6, label=label, zorder=3)
        ax.plot(*path[0], "o", color=colour, ms=5, zorder=4)
        ax.plot(*path[-1], "x", color=colour, ms=7, mew=2, zorder=4)
    pts = focus if focus is not None else (np.concatenate([p for p in paths if len(p)]) if any(len(p) for p in paths) else None)
    if pts is not None and len(pts):
        lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title)
    if len(paths) <= 12:
        ax.legend(loc="best", fontsize=8)
    return save_figure(fig, out, dpi=110)
