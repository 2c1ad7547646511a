"""The learning algorithms as classes: LBM, end-to-end GAIL (E2E) and behaviour cloning (BC).

A class says everything in which one algorithm differs from another, for every part of the
system: how its policy network is built and acts (actors, evaluation, the learner), whether it
drives through the modular stack and what its actions look like in a batch and on the wire (the
collector, the wire format), and what the trainer does with it (GAIL on its own rollouts or a fit
to the demonstrations; a warm start on decisions inferred from them). Code outside these classes
never asks which algorithm it runs: it asks the class.

``ALGORITHMS`` is the one place that turns a name, as configs, checkpoints and messages carry it,
into a class; ``get_algorithm`` is how everything else does it. The classes are used as classes
(their attributes and methods need no instance): a policy's state lives in its network and
normaliser, a learner's in the learner.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch
from torch import nn

from moddec.common.models.networks import DecisionPolicy, GaussianControlPolicy, HeadOutput, NetConfig
from moddec.common.models.normalizer import RunningNorm


class Algorithm:
    name: ClassVar[str]
    acts_through_stack: ClassVar[bool]
    """The policy emits decisions (one index per head, under the decision masks) that the planner
    and controller turn into controls; otherwise it emits the controls (steer, throttle_brake)."""
    has_rollouts: ClassVar[bool]
    """It learns from experience it collects with its own policy (GAIL: the trainer's collectors or
    remote actors); otherwise from the demonstrations alone (no environment steps)."""
    warm_starts: ClassVar[bool]
    """Before GAIL its policy is pre-trained on decisions inferred from the demonstrations, and
    anchored to them after each update (``TrainConfig.warm_start``, ``anchor``)."""
    action_dtype: ClassVar[torch.dtype]
    """How a batch's actions enter the policy (decision indices or control values)."""

    @staticmethod
    def make_policy(obs_size: int, head_sizes: tuple[int, ...], net: NetConfig) -> nn.Module:
        raise NotImplementedError

    @staticmethod
    def sample(policy: nn.Module, obs: torch.Tensor, masks: list[torch.Tensor] | None, deterministic: bool,
               generator: torch.Generator | None) -> HeadOutput:
        """Actions for normalised observations (the most likely ones with ``deterministic``)."""
        raise NotImplementedError

    @staticmethod
    def evaluate(policy: nn.Module, obs: torch.Tensor, actions: torch.Tensor,
                 masks: list[torch.Tensor] | None) -> HeadOutput:
        """Log-probabilities and entropies of given actions (the policy-gradient step re-evaluates them)."""
        raise NotImplementedError

    @classmethod
    def act(cls, policy: nn.Module, norm: RunningNorm, generator: torch.Generator, obs: np.ndarray,
            masks: list[np.ndarray] | None = None, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Actions and per-component log-probabilities for a batch of raw observations: the one
        function every policy acts through, so a policy acts identically in the trainer, in a
        remote actor and in an evaluation."""
        o = torch.as_tensor(norm(np.atleast_2d(obs)), dtype=torch.float32)
        m = [torch.as_tensor(np.atleast_2d(x), dtype=torch.bool) for x in masks] if masks is not None else None
        out = cls.sample(policy, o, m, deterministic, generator)
        return out.actions.numpy(), out.log_prob.numpy()

    @classmethod
    def action_tensor(cls, actions) -> torch.Tensor:
        return torch.as_tensor(np.asarray(actions), dtype=cls.action_dtype)


class DecisionAlgorithm(Algorithm):
    """A policy over the modular stack's decisions: masked categorical heads."""

    acts_through_stack = True
    action_dtype = torch.long

    @staticmethod
    def make_policy(obs_size: int, head_sizes: tuple[int, ...], net: NetConfig) -> nn.Module:
        return DecisionPolicy(obs_size, head_sizes, net)

    @staticmethod
    def sample(policy, obs, masks, deterministic, generator) -> HeadOutput:
        return policy.act(obs, masks, deterministic, generator)

    @staticmethod
    def evaluate(policy, obs, actions, masks) -> HeadOutput:
        return policy.evaluate(obs, actions, masks)


class ControlAlgorithm(Algorithm):
    """A policy over the controls themselves: a Gaussian over (steer, throttle_brake), clipped to
    [-1, 1] when driven. Decision masks do not apply to it."""

    acts_through_stack = False
    warm_starts = False
    action_dtype = torch.float32

    @staticmethod
    def make_policy(obs_size: int, head_sizes: tuple[int, ...], net: NetConfig) -> nn.Module:
        return GaussianControlPolicy(obs_size, 2, net)

    @staticmethod
    def sample(policy, obs, masks, deterministic, generator) -> HeadOutput:
        return policy.act(obs, deterministic, generator)

    @staticmethod
    def evaluate(policy, obs, actions, masks) -> HeadOutput:
        return policy.evaluate(obs, actions)

    @staticmethod
    def to_control(action: np.ndarray) -> tuple[float, float]:
        """The control the car receives for one sampled action (the Gaussian is unbounded)."""
        return float(np.clip(action[0], -1, 1)), float(np.clip(action[1], -1, 1))


class LBM(DecisionAlgorithm):
    """GAIL through the planner and controller: the policy decides, the stack drives, the
    discriminator judges the controls (the paper's method)."""

    name = "lbm"
    has_rollouts = True
    warm_starts = True


class E2E(ControlAlgorithm):
    """End-to-end GAIL: the policy emits the controls and the discriminator judges them."""

    name = "e2e"
    has_rollouts = True


class BC(ControlAlgorithm):
    """Behaviour cloning: the end-to-end policy fitted to the drivers' controls by maximum likelihood."""

    name = "bc"
    has_rollouts = False


ALGORITHMS: dict[str, type[Algorithm]] = {cls.name: cls for cls in (LBM, E2E, BC)}


def get_algorithm(name: str) -> type[Algorithm]:
    """The class of the algorithm called ``name``; a ValueError names the valid ones."""
    try:
        return ALGORITHMS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown algorithm {name!r}; valid: {', '.join(ALGORITHMS)}") from None
