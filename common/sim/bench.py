"""Simulator speed: ticks per second per scenario, and how the cost grows with traffic.

Only ``Scene.step`` is timed (ego physics, traffic, outcome checks, visual sync); the driver's
own computation and episode resets are outside the clock.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from dataclasses import dataclass

from moddec.common.sim.bullet import p

from moddec.common.config import VEHICLE_MODELS, SimConfig, VehicleModel
from moddec.common.scenarios import SCENARIOS, ScenarioConfig, ZombieGroup
from moddec.common.sim import bullet
from moddec.common.sim.autopilot import Autopilot
from moddec.common.sim.scene import Scene
from moddec.common.sim.vehicle import EgoVehicle, create_ground


@dataclass(frozen=True)
class BenchResult:
    label: str
    zombies: int
    ticks: int
    seconds: float
    episodes: int = 1

    @property
    def ticks_per_s(self) -> float:
        return self.ticks / self.seconds

    @property
    def ms_per_tick(self) -> float:
        return 1000.0 * self.seconds / self.ticks


def time_scene(scene: Scene, ticks: int, seed: int = 0) -> tuple[float, int]:
    """Seconds spent inside ``scene.step`` over ``ticks`` ticks (resetting when an episode ends),
    and the number of episodes those ticks spanned."""
    driver = Autopilot()
    scene.reset(seed)
    spent, episodes = 0.0, 1
    for _ in range(ticks):
        u = driver.act(scene)
        t0 = time.perf_counter()
        report = scene.step(u)
        spent += time.perf_counter() - t0
        if report.termination is not None:
            seed += 1
            episodes += 1
            scene.reset(seed)
    return spent, episodes


def whole_episode_rate(run_episode, ticks: int, seed: int = 0) -> tuple[float, int]:
    """Ticks per second of ``run_episode(seed) -> ticks driven`` over whole episodes (seeds
    ``seed``, ``seed + 1``, ...) until at least ``ticks`` ticks, and the episodes it took."""
    done, episodes, t0 = 0, 0, time.perf_counter()
    while done < ticks:
        done += run_episode(seed + episodes)
        episodes += 1
    return done / (time.perf_counter() - t0), episodes


def pin_to_one_core() -> int | None:
    """Run the benchmark on a single core (the figure is "per core"); returns the core used."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def bench_scenario(cfg: ScenarioConfig, ticks: int, repeats: int = 3, visuals: bool = True) -> BenchResult:
    """Median over ``repeats`` timed runs of ``ticks`` ticks, after a warm-up; ``visuals`` False is
    the scene as training and evaluation run it (no visual bodies to move)."""
    scene = Scene(cfg, visuals=visuals)
    try:
        time_scene(scene, min(100, ticks))
        runs = [time_scene(scene, ticks, seed=r) for r in range(repeats)]
    finally:
        scene.close()
    return BenchResult(cfg.label, sum(g.count for g in cfg.zombies), ticks,
                       statistics.median(r[0] for r in runs), max(r[1] for r in runs))


def traffic_scaling_config(n: int) -> ScenarioConfig:
    """Roundabout Merge with ``n`` zombies queued on the three entries the ego does not use, flowing
    through the roundabout and respawning (so the count stays near ``n``)."""
    base = SCENARIOS["roundabout_merge"]
    arms = (90, 180, 270)
    per_arm = math.ceil(n / len(arms))
    groups = []
    left = n
    for deg in arms:
        count = min(per_arm, left)
        left -= count
        if count == 0:
            continue
        groups.append(ZombieGroup(path=(f"arm{deg}:b0", f"arm{(deg + 180) % 360}:f0"), count=count,
                                  first_s=3.0 + 9.0 * (count - 1), spacing=9.0, start_speed=20.0, speed=25.0,
                                  continuous=True, spawn_gap=9.0))
    return base.model_copy(update={"zombies": tuple(groups), "capacity": max(1, n), "speed": 25.0,
                                   "time_limit": 1e6, "stall_time": 1e6})


def bench_traffic(counts: tuple[int, ...], ticks: int) -> list[BenchResult]:
    return [bench_scenario(traffic_scaling_config(n), ticks) for n in counts]


def measure_tick_cost(n_ticks: int = 2000, model: VehicleModel | None = None, sim: SimConfig | None = None) -> float:
    """Seconds per tick (apply_control + sub-steps + state) for one ego on a plane, in a fresh client: the
    bare physics that every scene step contains, the reference ``moddec bench sim`` reports ratios against."""
    model = model or VEHICLE_MODELS[0]
    sim = sim or SimConfig()
    client = bullet.connect()
    try:
        bullet.configure(client, sim)
        create_ground(client)
        ego = EgoVehicle(client, model, sim)
        ego.reset(0.0, 0.0, 0.0, 15.0)
        substeps = sim.physics_substeps
        start = time.perf_counter()
        for i in range(n_ticks):
            # a gentle weave at part throttle: contacts, motors and steering all active
            ego.apply_control(0.3 * math.sin(0.02 * i), 0.3)
            for _ in range(substeps):
                ego.before_substep()
                p.stepSimulation(physicsClientId=client)
            ego.state()
        return (time.perf_counter() - start) / n_ticks
    finally:
        bullet.disconnect(client)


def bench_highway_env(seconds: float = 10.0, env_id: str = "roundabout-v0") -> float | None:
    """highway-env's real-time factor on this core (simulated seconds per wall second), driving
    its default action, or None when highway-env is not installed (a peer for the benchmark, not
    something moddec runs on: `pip install --no-deps highway-env`, since the pygame-ce it asks for
    would replace the pygame moddec's manual driving uses)."""
    try:
        import gymnasium
        import highway_env  # noqa: F401 - registers its environments
    except ImportError:
        return None
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gymnasium.make(env_id)
    period = 1.0 / env.unwrapped.config["policy_frequency"]   # simulated seconds per env.step
    env.reset(seed=0)
    for _ in range(3):   # warm-up
        env.step(1)
    spent, steps, episode = 0.0, 0, 0
    while spent < seconds:
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(1)   # IDLE: keep the lane and the speed
        spent += time.perf_counter() - t0
        steps += 1
        if terminated or truncated:
            episode += 1
            env.reset(seed=episode)
    env.close()
    return steps * period / spent
