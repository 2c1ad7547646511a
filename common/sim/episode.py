"""The episode loop: ``EpisodeLoop`` runs the episodes of evaluation, the simulator's runs,
GENERATE-TRAJ, demonstration recording, the learner's collectors and the replay of a
demonstration for decision inference, whoever drives and whatever each records. (The simulator
benchmark times ``Scene.step`` alone, and the gymnasium environment leaves stepping to its caller.)

A tick is: the driver chooses a control from the scene (and the observation, when the loop has an
observation function), observers see it before it is applied (``on_control``: a recorder writes
the state the control is applied in), the scene steps, the next observation is taken, observers
see the step (``on_tick``), and when the step ended the episode its metrics are taken and
observers see them (``on_end``). ``reset`` starts an episode (``on_reset``). ``run`` drives one
episode to its end; a caller that cuts episodes into fixed-length pieces (the collector) or stops
early (the inference replay) calls ``reset`` and ``tick`` itself.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from moddec.common.sim.outcome import EpisodeMetrics
from moddec.common.sim.scene import Scene, StepReport

Control = tuple[float, float]


class Driver(Protocol):
    """A control-level driver: ``reset`` once the scene has been reset, then ``act`` every tick."""

    def reset(self, scene: Scene, seed: int | None) -> None: ...

    def act(self, scene: Scene, obs: np.ndarray | None) -> Control: ...


class Observation(Protocol):
    def observe(self, scene: Scene) -> np.ndarray: ...


@dataclass(frozen=True)
class Tick:
    index: int                    # the tick of the episode, from 0
    obs: np.ndarray | None        # the observation the driver acted on (None: the loop observes nothing)
    control: Control              # what the car received
    report: StepReport            # the step's outcome; ``report.termination`` ends the episode
    next_obs: np.ndarray | None   # the observation after the step


class EpisodeObserver:
    """What an episode's observers may hook; each hook does nothing unless overridden."""

    def on_reset(self, scene: Scene, seed: int | None) -> None:
        """The scene was reset and the driver has started its episode."""

    def on_control(self, scene: Scene, index: int, obs: np.ndarray | None, control: Control) -> None:
        """The driver chose ``control``; the scene has not stepped yet."""

    def on_tick(self, scene: Scene, tick: Tick) -> None:
        """The scene stepped."""

    def on_end(self, scene: Scene, metrics: EpisodeMetrics) -> None:
        """The episode ended with ``metrics``."""


class EpisodeLoop:
    def __init__(self, scene: Scene, driver: Driver, observers: Sequence[EpisodeObserver] = (),
                 observation: Observation | None = None) -> None:
        self.scene, self.driver, self.observers, self.observation = scene, driver, list(observers), observation
        self.obs: np.ndarray | None = None
        self.index = 0
        self.metrics: EpisodeMetrics | None = None

    def _observe(self) -> np.ndarray | None:
        return None if self.observation is None else self.observation.observe(self.scene)

    def reset(self, seed: int | None) -> None:
        """Start an episode: reset the scene with ``seed``, then the driver, then tell the observers."""
        self.scene.reset(seed)
        self.driver.reset(self.scene, seed)
        self.obs, self.index, self.metrics = self._observe(), 0, None
        for o in self.observers:
            o.on_reset(self.scene, seed)

    def tick(self) -> Tick:
        """One tick of the running episode (see the module docstring for its order)."""
        scene = self.scene
        u = self.driver.act(scene, self.obs)
        for o in self.observers:
            o.on_control(scene, self.index, self.obs, u)
        report = scene.step(u)
        tick = Tick(self.index, self.obs, u, report, self._observe())
        self.obs, self.index = tick.next_obs, self.index + 1
        for o in self.observers:
            o.on_tick(scene, tick)
        if report.termination is not None:
            self.metrics = scene.metrics()
            for o in self.observers:
                o.on_end(scene, self.metrics)
        return tick

    def run(self, seed: int | None) -> EpisodeMetrics:
        """One whole episode: reset, then tick until it ends."""
        self.reset(seed)
        while self.tick().report.termination is None:
            pass
        return self.metrics


class FunctionDriver:
    """A driver from a function of the scene (the autopilot's or the scripted expert's ``act``),
    with an optional ``reset(scene, seed)`` for drivers with episode state."""

    def __init__(self, act: Callable[[Scene], Control],
                 reset: Callable[[Scene, int | None], None] | None = None) -> None:
        self._act, self._reset = act, reset

    def reset(self, scene: Scene, seed: int | None) -> None:
        if self._reset is not None:
            self._reset(scene, seed)

    def act(self, scene: Scene, obs: np.ndarray | None) -> Control:
        return self._act(scene)


class PathRecorder(EpisodeObserver):
    """The ego's positions: after the reset and after every tick."""

    def on_reset(self, scene: Scene, seed: int | None) -> None:
        self.points = [(scene.state.x, scene.state.y)]

    def on_tick(self, scene: Scene, tick: Tick) -> None:
        self.points.append((scene.state.x, scene.state.y))

    @property
    def path(self) -> np.ndarray:
        return np.array(self.points)


class SceneCallback(EpisodeObserver):
    """``fn(scene)`` after every tick and, with ``at_reset``, after the reset (a video's frames)."""

    def __init__(self, fn: Callable[[Scene], None], at_reset: bool = True) -> None:
        self.fn, self.at_reset = fn, at_reset

    def on_reset(self, scene: Scene, seed: int | None) -> None:
        if self.at_reset:
            self.fn(scene)

    def on_tick(self, scene: Scene, tick: Tick) -> None:
        self.fn(scene)


class TickCounter(EpisodeObserver):
    """``progress.update(1)`` after every tick (a tqdm bar)."""

    def __init__(self, progress) -> None:
        self.progress = progress

    def on_tick(self, scene: Scene, tick: Tick) -> None:
        self.progress.update(1)


def run_episode(scene: Scene, driver: Driver, seed: int, on_tick: Callable[[Scene], None] | None = None,
                progress=None, observation: Observation | None = None) -> tuple[EpisodeMetrics, np.ndarray]:
    """One episode with ``driver``: its record and the ego's path (N, 2). ``on_tick`` sees the
    scene after reset and after every tick (for video frames); ``progress`` is anything with
    ``update(n)`` (a tqdm bar); ``observation`` gives the driver an observation every tick."""
    path = PathRecorder()
    extra = [TickCounter(progress)] if progress is not None else []
    extra += [SceneCallback(on_tick)] if on_tick is not None else []
    metrics = EpisodeLoop(scene, driver, [path, *extra], observation).run(seed)
    return metrics, path.path


def drive_episode(scene: Scene, driver: Callable[[Scene], Control], seed: int,
                  on_tick: Callable[[Scene], None] | None = None, progress=None,
                  on_reset: Callable[[Scene, int], None] | None = None) -> tuple[EpisodeMetrics, np.ndarray]:
    """``run_episode`` for a driver that is a function of the scene; ``on_reset(scene, seed)``
    lets a driver with episode state start afresh after the scene has been reset."""
    return run_episode(scene, FunctionDriver(driver, on_reset), seed, on_tick, progress)
