"""Gymnasium environment around a Scene: ``reset(seed=...)``, ``step(u)`` at a 20 Hz tick.

The action is the low-level control u = (steer, throttle_brake), both in [-1, 1]. What the agent
observes is pluggable: the default observer returns the ego's own kinematics and route progress
(named by ``EgoObserver.FIELDS``); the modular stack plugs its local-map observer in instead.
There is no task reward (moddec learns from demonstrations): ``reward`` is always 0 and the
outcome is in ``info``.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from moddec.common.config import SimConfig
from moddec.common.road.network import Turn
from moddec.common.scenarios import ScenarioConfig, get_scenario
from moddec.common.sim.outcome import Termination
from moddec.common.sim.scene import Scene


class Observer(Protocol):
    space: gym.spaces.Box

    def observe(self, scene: Scene) -> np.ndarray: ...


TURN_CODES = {Turn.NONE: 0.0, Turn.STRAIGHT: 0.0, Turn.LEFT: 1.0, Turn.RIGHT: -1.0, Turn.U_TURN: 2.0}


class EgoObserver:
    """The ego's kinematics and route progress as float32, in this order."""

    FIELDS = ("speed", "lateral_speed", "yaw_rate", "steer_angle", "route_d", "heading_error",
              "route_remaining", "junction_distance", "junction_turn")
    JUNCTION_HORIZON = 100.0

    def __init__(self) -> None:
        self.space = gym.spaces.Box(-np.inf, np.inf, shape=(len(self.FIELDS),), dtype=np.float32)

    def observe(self, scene: Scene) -> np.ndarray:
        st, rp = scene.state, scene.route_pos
        dist, turn = scene.next_junction()
        heading_error = float((st.yaw - scene.route.heading(rp.s)[0] + math.pi) % (2 * math.pi) - math.pi)
        return np.array([st.speed, st.lateral_speed, st.yaw_rate, st.steer_angle, rp.d, heading_error,
                         scene.route.length - rp.s, min(dist, self.JUNCTION_HORIZON), TURN_CODES[turn]],
                        dtype=np.float32)


class DrivingEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, scenario: str | ScenarioConfig, sim: SimConfig | None = None,
                 observer: Observer | None = None, render_mode: str | None = None, gui: bool = False,
                 visuals: bool = True, camera: str = "chase") -> None:
        self.config = get_scenario(scenario) if isinstance(scenario, str) else scenario
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.camera = camera
        self.scene = Scene(self.config, sim, gui=gui, visuals=visuals or render_mode is not None)
        self.observer = observer or EgoObserver()
        self.observation_space = self.observer.space
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31))
        self.scene.reset(seed)
        return self.observer.observe(self.scene), self._info()

    def step(self, action):
        report = self.scene.step(action)
        obs = self.observer.observe(self.scene)
        terminated = report.termination is not None and report.termination is not Termination.TIMEOUT
        truncated = report.termination is Termination.TIMEOUT
        return obs, 0.0, terminated, truncated, self._info()

    def _info(self) -> dict[str, Any]:
        scene = self.scene
        info: dict[str, Any] = {"time": scene.time, "route_s": scene.route_pos.s, "seed": scene.seed,
                                "vehicle": scene.ego.model.name}
        if scene.done is not None:
            info["termination"] = scene.done.value
            info["metrics"] = scene.metrics().as_dict()
        return info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from moddec.common.sim.render import birdseye_frame, chase_frame

        st = self.scene.state
        if self.camera == "birdseye":
            return birdseye_frame(self.scene.client, (st.x, st.y), 60.0)
        return chase_frame(self.scene.client, st.x, st.y, st.yaw)

    def close(self) -> None:
        self.scene.close()
