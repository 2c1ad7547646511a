"""How fast the scripted expert collects demonstrations, recording included."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from common.demos.collect import record_episode
from common.demos.drivers import make_driver
from common.sim.scene import Scene


def bench_collect(scenario, ticks: int = 3000, seed: int = 0) -> tuple[float, float, int]:
    """(ticks per second, multiple of real time, episodes) over whole recorded episodes."""
    scene = Scene(scenario, visuals=False)
    driver = make_driver("expert")
    done = episodes = 0
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            while done < ticks:
                metrics, _ = record_episode(scene, driver, seed + episodes, Path(tmp) / f"{episodes}.mcap",
                                            keep_only_success=False)
                done += metrics.ticks
                episodes += 1
            elapsed = time.perf_counter() - t0
    finally:
        scene.close()
    rate = done / elapsed
    return rate, rate * scene.sim.tick, episodes
