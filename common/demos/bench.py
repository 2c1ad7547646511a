"""How fast the scripted expert collects demonstrations, recording included."""

from __future__ import annotations

import tempfile
from pathlib import Path

from moddec.common.demos.collect import record_episode
from moddec.common.demos.drivers import make_driver
from moddec.common.sim.bench import whole_episode_rate
from moddec.common.sim.scene import Scene


def bench_collect(scenario, ticks: int = 3000, seed: int = 0) -> tuple[float, float, int]:
    """(ticks per second, multiple of real time, episodes) over whole recorded episodes."""
    scene = Scene(scenario, visuals=False)
    driver = make_driver("expert")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            def run(s: int) -> int:
                metrics, _ = record_episode(scene, driver, s, Path(tmp) / f"{s}.mcap", keep_only_success=False)
                return metrics.ticks

            rate, episodes = whole_episode_rate(run, ticks, seed)
    finally:
        scene.close()
    return rate, rate * scene.sim.tick, episodes
