"""Registered gymnasium environments, one per scenario in two flavours, for other RL libraries.

    import gymnasium
    import moddec.common.gym_envs  # registers the ids below

    env = gymnasium.make("moddec/CrossroadMerge-v0", speed=25)          # decisions through the stack
    env = gymnasium.make("moddec/CrossroadMergeControls-v0", speed=25)  # (steer, throttle_brake)

Without importing moddec first, name the module in the id (gymnasium imports it):
``gymnasium.make("moddec.common.gym_envs:moddec/CrossroadMerge-v0", speed=25)``. Gymnasium 1.x
has no plugin entry points (its ``load_env_plugins`` went with 0.29), so the ``module:id`` form
is the way to make an environment from a bare ``import gymnasium``.

The ids are the CamelCase of the scenario names (``ENV_IDS``): ``moddec/<Name>-v0`` takes a
decision, ``moddec/<Name>Controls-v0`` a control.

- **Decisions** (``DecisionEnv``): ``MultiDiscrete((3, 4, 5))`` over the heads of
  ``DecisionSpace`` (lateral {left, keep, right}, goal distance, target speed). Each step the
  project's ``ModularDriver`` plans and controls the decision for one tick (a decision every tick,
  the stack's receding horizon). The masks of the state the agent decides in come as one flat
  boolean array, the three heads' masks concatenated in that order (3 + 4 + 5 values), in
  ``info["action_masks"]`` and from the method ``action_masks()`` — the form and the method
  sb3-contrib's ``MaskablePPO`` reads for a MultiDiscrete space (through wrappers it calls
  ``env.get_wrapper_attr("action_masks")()``; by hand, ``env.unwrapped.action_masks()``).
  ``decision_masks()`` gives them per head (``DecisionMasks``: ``lateral``, ``distance``, ``speed``).
  A masked choice (``masked_action``):
    * ``"replace"`` (default): the stack executes the nearest allowed choice instead — lateral
      keep (always allowed); distance and speed the allowed value nearest at or below the one asked
      for, else the smallest allowed above it (so a masked speed becomes the fastest allowed one
      below it, as the rule-based module does). ``info["masked_action"]`` says it happened and
      ``info["decision"]`` is what was executed. Every element of the action space is then a
      valid input to ``step``, which is what random agents, gymnasium's env checker, vector-env
      autoreset and libraries without action masking rely on; a masked decision still never
      reaches the planner.
    * ``"raise"``: the project's ``check_decision`` ``ValueError``, for agents that must never
      choose a masked action (e.g. to catch a masking bug in a ``MaskablePPO`` set-up).
  An action outside the action space raises ``ValueError`` in both modes.
- **Controls** (``ControlsEnv``): ``Box(-1, 1, (2,), float32)``, u = (steer, throttle_brake) as in
  ``DrivingEnv``; NaN, infinity or out-of-range values are refused with ``ValueError``.

Observation (both): the stack's named float32 vector (``observation.LAYOUT``, 270 values,
``Box(-inf, inf)``: positions and speeds have no natural bound).

Reward (both): moddec itself learns from demonstrations and has no task reward, but a library
trains on one, so the environments give a simple, documented one — route progress, normalised so
that driving from the start to the goal region sums to 1 (the episode metrics' route completion),
plus ``success_reward`` on reaching the goal and minus ``failure_penalty`` on a failure
(collision, off road, wrong way, route or legal-region violation, stall); a timeout adds nothing.
Progress alone would pay for rushing into a collision; the outcome terms keep the scenario's own
success criterion in the return. ``info["termination"]``, ``info["metrics"]`` (the episode
record) and ``info["is_success"]`` (read by stable-baselines3's monitors) come on the last step.

``terminated`` is the scenario's outcome (success or a failure); ``truncated`` its time limit
(the scenario's ``time_limit``; there is no extra ``TimeLimit`` wrapper). ``reset(seed=s)``
reproduces an episode exactly (vehicle model, traffic, route, planner and controller state).
``render_mode="rgb_array"`` gives the headless bird's-eye frame (``camera="chase"`` for the chase
camera). ``close()`` disconnects the episode's PyBullet client.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from moddec.common.config import SimConfig
from moddec.common.env import DrivingEnv
from moddec.common.scenarios import SCENARIOS, ScenarioConfig, get_scenario
from moddec.common.sim.outcome import Termination
from moddec.common.stack.decision import KEEP, DecisionMasks, DecisionSpace, check_decision, compute_masks
from moddec.common.stack.modular import ModularDriver
from moddec.common.stack.observation import LocalMapObserver

NAMESPACE = "moddec"
VERSION = 0
MASKED_ACTIONS = ("replace", "raise")


def camel_case(scenario: str) -> str:
    return "".join(part.capitalize() for part in scenario.split("_"))


def env_id(scenario: str, controls: bool = False) -> str:
    """The registered id of a scenario's environment, e.g. ``moddec/CrossroadMerge-v0``."""
    if scenario not in SCENARIOS:
        raise KeyError(f"unknown scenario {scenario!r}; valid: {', '.join(SCENARIOS)}")
    return f"{NAMESPACE}/{camel_case(scenario)}{'Controls' if controls else ''}-v{VERSION}"


ENV_IDS: dict[str, tuple[str, str]] = {name: (env_id(name), env_id(name, controls=True)) for name in SCENARIOS}
"""scenario name -> (decisions id, controls id)."""


def select_scenario(scenario: str | ScenarioConfig, speed: float | None) -> ScenarioConfig:
    """The scenario at sub-environment ``speed`` (km/h); None keeps the scenario's default. An
    unseen speed (``ScenarioConfig.unseen_speeds``) is accepted, for driving a trained policy there;
    any other speed that is not a sub-environment, or any speed for a scenario without
    sub-environments, is refused."""
    cfg = get_scenario(scenario) if isinstance(scenario, str) else scenario
    if speed is None:
        return cfg
    try:
        value = float(speed)
    except (TypeError, ValueError):
        raise ValueError(f"{cfg.name}: speed must be a number of km/h (its sub-environments: "
                         f"{list(cfg.speed_envs) or 'none'}); got {speed!r}") from None
    return cfg.variant(value)  # refuses a speed that is not a sub-environment, listing the valid ones


class _ScenarioEnv(DrivingEnv):
    """What both flavours share: scenario selection, the stack's observation, the reward and info."""

    def __init__(self, scenario: str | ScenarioConfig, speed: float | None = None, render_mode: str | None = None,
                 camera: str = "birdseye", success_reward: float = 1.0, failure_penalty: float = 1.0,
                 sim: SimConfig | None = None) -> None:
        if camera not in ("birdseye", "chase"):
            raise ValueError(f"camera must be 'birdseye' or 'chase', got {camera!r}")
        super().__init__(select_scenario(scenario, speed), sim, observer=LocalMapObserver(), render_mode=render_mode,
                         visuals=False, camera=camera)
        self.success_reward, self.failure_penalty = float(success_reward), float(failure_penalty)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = super().reset(seed=seed, options=options)
        scene = self.scene
        self._start_s = self._last_s = scene.route_pos.s
        self._span = max(1e-6, scene.route.length - self.config.goal_length - scene.route_pos.s)
        info["route_completion"] = 0.0
        return obs, info

    def _advance(self, u):
        """One tick of the scene under control u, with this module's reward and info."""
        obs, _, terminated, truncated, info = super().step(u)
        s = self.scene.route_pos.s
        reward = (s - self._last_s) / self._span
        self._last_s = s
        done = self.scene.done
        if done is Termination.SUCCESS:
            reward += self.success_reward
        elif done is not None and done.is_failure:
            reward -= self.failure_penalty
        info["route_completion"] = (s - self._start_s) / self._span
        if done is not None:
            info["is_success"] = done is Termination.SUCCESS
        return obs, float(reward), terminated, truncated, info


class ControlsEnv(_ScenarioEnv):
    """A scenario driven by the control u = (steer, throttle_brake), for end-to-end agents."""

    def step(self, action):
        return self._advance(action)


class DecisionEnv(_ScenarioEnv):
    """A scenario driven by decisions, planned and controlled by the project's ModularDriver."""

    def __init__(self, scenario: str | ScenarioConfig, speed: float | None = None, render_mode: str | None = None,
                 camera: str = "birdseye", success_reward: float = 1.0, failure_penalty: float = 1.0,
                 masked_action: str = "replace", decision_space: DecisionSpace | None = None,
                 sim: SimConfig | None = None) -> None:
        if masked_action not in MASKED_ACTIONS:
            raise ValueError(f"masked_action must be one of {MASKED_ACTIONS}, got {masked_action!r}")
        super().__init__(scenario, speed, render_mode, camera, success_reward, failure_penalty, sim)
        self.masked_action = masked_action
        self.driver = ModularDriver(space=decision_space or DecisionSpace())
        self.action_space = gym.spaces.MultiDiscrete(np.array(self.driver.space.sizes, dtype=np.int64))
        self._masks: DecisionMasks | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = super().reset(seed=seed, options=options)
        self.driver.reset()
        self._masks = compute_masks(self.driver.space, self.scene)
        info["action_masks"] = self.action_masks()
        return obs, info

    def decision_masks(self) -> DecisionMasks:
        """The masks of the state the next action is taken in, one boolean array per head."""
        if self._masks is None:
            raise RuntimeError("call reset() before asking for the masks")
        return self._masks

    def action_masks(self) -> np.ndarray:
        """The masks as one flat boolean array (lateral, then distance, then speed): MaskablePPO's form."""
        return np.concatenate(self.decision_masks().heads()).astype(bool)

    def step(self, action):
        masks = self.decision_masks()
        decision, replaced = self._allowed(action, masks)
        _, _, out = self.driver.execute(decision, masks, self.scene)
        obs, reward, terminated, truncated, info = self._advance(out.u)
        info["decision"] = decision
        info["masked_action"] = replaced
        info["planner_fallback"] = bool(self.driver.last_plan.used_fallback)
        if self.scene.done is None:
            self._masks = compute_masks(self.driver.space, self.scene)
        info["action_masks"] = self.action_masks()
        return obs, reward, terminated, truncated, info

    def _allowed(self, action, masks: DecisionMasks) -> tuple[tuple[int, int, int], bool]:
        """The decision to execute and whether a masked choice was replaced (see the module docstring)."""
        try:
            values = np.asarray(action, dtype=float)
        except (TypeError, ValueError):
            values = np.empty(0)
        ints = np.rint(values).astype(np.int64) if values.shape == (3,) and np.isfinite(values).all() else None
        if ints is None or not np.array_equal(values, ints) or not self.action_space.contains(ints):
            raise ValueError(f"action must be three integers in {self.action_space} (lateral, distance, speed), "
                             f"got {action!r}")
        decision = tuple(int(v) for v in ints)
        if self.masked_action == "raise":
            try:
                check_decision(self.driver.space, decision, masks)
            except ValueError as e:
                raise ValueError(f"{e}; choose where info['action_masks'] is True, or make the environment "
                                 f"with masked_action='replace'") from None
            return decision, False
        chosen = nearest_allowed_decision(self.driver.space, decision, masks)
        return chosen, chosen != decision


def nearest_allowed_decision(space: DecisionSpace, decision: tuple[int, int, int],
                             masks: DecisionMasks) -> tuple[int, int, int]:
    """The decision with each masked choice replaced: lateral by keep (never masked), distance and
    speed by the allowed value nearest at or below the one asked for, else the smallest allowed
    (a masked follow class, no car ahead, counts as faster than every fixed speed)."""
    lateral, distance, speed = decision
    return (lateral if masks.lateral[lateral] else KEEP,
            _nearest_allowed(space.goal_distances, masks.distance, distance),
            _nearest_allowed((*space.target_speeds, math.inf)[:len(masks.speed)], masks.speed, speed))


def _nearest_allowed(values: tuple[float, ...], mask: np.ndarray, index: int) -> int:
    """``index`` if allowed; else the allowed value nearest at or below values[index], else the smallest above."""
    if mask[index]:
        return index
    allowed = np.flatnonzero(mask)
    vals = np.asarray(values, dtype=float)[allowed]
    below = vals <= values[index]
    if below.any():
        return int(allowed[below][np.argmax(vals[below])])
    return int(allowed[np.argmin(vals)])


def register_envs() -> list[str]:
    """Register every scenario's two environments (idempotent); the ids registered."""
    for name, (decisions, controls) in ENV_IDS.items():
        for id_, cls in ((decisions, "DecisionEnv"), (controls, "ControlsEnv")):
            if id_ not in gym.registry:
                gym.register(id=id_, entry_point=f"{__name__}:{cls}", kwargs={"scenario": name})
    return [i for pair in ENV_IDS.values() for i in pair]


register_envs()
