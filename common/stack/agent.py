"""What a decision agent is: anything that, given the observation, the decision masks and the
scene, returns a decision (and its per-head log-probability). The rule-based module and the
learned policy are agents; GENERATE-TRAJ's StackDriver drives the planner and controller with one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from moddec.common.sim.scene import Scene
from moddec.common.stack.decision import DecisionMasks


@dataclass(frozen=True)
class AgentOutput:
    decision: tuple[int, int, int]
    log_prob: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Per-head log-probability of the decision (0 for deterministic agents)."""


class DecisionAgent(Protocol):
    """``act`` sees the observation, the masks and the scene. An agent may set
    ``reads_observation = False`` (the rule-based module) when it decides from the scene alone; a
    stack that keeps no record then makes no observation for it (``StackDriver``)."""

    def reset(self, scene: Scene) -> None: ...

    def act(self, obs: np.ndarray, masks: DecisionMasks, scene: Scene) -> AgentOutput: ...
