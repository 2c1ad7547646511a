"""Who drives a demonstration: the scripted expert, a person, or the oracle.

Every driver is control-level — ``reset(scene, seed)`` then ``act(scene) -> (steer, throttle_brake)``
— so the recorder treats them alike. The oracle drives through the modular stack with a known
(planted) decision policy and exposes the decision it took, which the recorder writes to a
channel the learner never reads: the learning issue measures whether those decisions are recovered.
"""

from __future__ import annotations

import json
from typing import Protocol

from moddec.common.experts.scripted import ScriptedExpert
from moddec.common.sim.scene import Scene
from moddec.common.stack.rollout import StackDriver
from moddec.common.stack.rule_based import RuleBasedAgent


class ControlDriver(Protocol):
    kind: str
    decision: tuple | None
    """After ``act``: the planted (decision, newly decided, masks) for the oracle channel; None for
    drivers that take no decisions."""

    def reset(self, scene: Scene, seed: int | None) -> None: ...

    def act(self, scene: Scene, obs) -> tuple[float, float]:
        """The control for this tick; ``obs`` is the recorded observation (for drivers that read it)."""
        ...

    def describe(self) -> dict[str, str]:
        """Metadata that lets the episode be re-created (the style drawn, the decision space)."""
        ...


class ExpertDriver:
    kind = "expert"

    def __init__(self) -> None:
        self.expert = ScriptedExpert()
        self.decision = None

    def reset(self, scene: Scene, seed: int | None) -> None:
        self.expert.reset(scene, seed)

    def act(self, scene: Scene, obs=None) -> tuple[float, float]:
        return self.expert.act(scene)

    def describe(self) -> dict[str, str]:
        return {"style": json.dumps(self.expert.style.as_dict())}


class OracleDriver:
    """The rule-based decision module through the planner and controller; ``decision`` holds the
    (decision, newly decided, masks per head) of the last tick."""

    kind = "oracle"

    def __init__(self, hold: int = 1) -> None:
        self.stack = StackDriver(RuleBasedAgent(), hold=hold)
        self.decision: tuple[tuple[int, int, int], bool, list[list[bool]]] | None = None

    def reset(self, scene: Scene, seed: int | None) -> None:
        self.stack.reset(scene)
        self.decision = None

    def act(self, scene: Scene, obs=None) -> tuple[float, float]:
        r = self.stack.tick(scene, obs)
        self.decision = (r.decision.as_tuple(), r.decided, [m.tolist() for m in r.masks.heads()])
        return r.control

    def describe(self) -> dict[str, str]:
        space = self.stack.driver.space
        return {"policy": "rule-based", "hold": str(self.stack.hold),
                "decision_space": space.model_dump_json()}


DRIVERS = {"expert": ExpertDriver, "oracle": OracleDriver}


def make_driver(kind: str) -> ControlDriver:
    if kind not in DRIVERS:
        raise ValueError(f"unknown demonstration driver {kind!r}; valid: {', '.join(DRIVERS)}")
    return DRIVERS[kind]()
