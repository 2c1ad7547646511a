"""Drive one episode of a scene with any control-level driver (a callable scene -> u)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from moddec.common.sim.outcome import EpisodeMetrics
from moddec.common.sim.scene import Scene

Driver = Callable[[Scene], tuple[float, float]]


def drive_episode(scene: Scene, driver: Driver, seed: int, on_tick: Callable[[Scene], None] | None = None,
                  progress=None, on_reset: Callable[[Scene, int], None] | None = None) -> tuple[EpisodeMetrics, np.ndarray]:
    """Reset with ``seed``, drive until the episode ends; returns its record and the ego's path
    (N, 2). ``on_tick`` sees the scene after reset and after every tick (for video frames);
    ``progress`` is anything with ``update(n)`` (a tqdm bar); ``on_reset(scene, seed)`` lets a
    driver with episode state start afresh after the scene has been reset."""
    scene.reset(seed)
    if on_reset is not None:
        on_reset(scene, seed)
    path = [(scene.state.x, scene.state.y)]
    if on_tick is not None:
        on_tick(scene)
    while True:
        report = scene.step(driver(scene))
        path.append((scene.state.x, scene.state.y))
        if progress is not None:
            progress.update(1)
        if on_tick is not None:
            on_tick(scene)
        if report.termination is not None:
            return scene.metrics(), np.array(path)
