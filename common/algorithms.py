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

import math
from functools import lru_cache
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from moddec.common.models.mlp import LOG_STD_RANGE, MASKED_LOGIT, NetConfig, mlp_shapes

if TYPE_CHECKING:   # learning's side: torch is imported where a network is built or evaluated
    import torch
    from torch import nn

    from moddec.common.models.networks import HeadOutput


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
    action_dtype: ClassVar[str]
    """How a batch's actions enter the policy: the name of a torch dtype (decision indices or
    control values)."""

    # ---- learning (torch) -----------------------------------------------------------------------
    @staticmethod
    def make_policy(obs_size: int, head_sizes: tuple[int, ...], net: NetConfig) -> nn.Module:
        raise NotImplementedError

    @staticmethod
    def evaluate(policy: nn.Module, obs: torch.Tensor, actions: torch.Tensor,
                 masks: list[torch.Tensor] | None) -> HeadOutput:
        """Log-probabilities and entropies of given actions (the policy-gradient step re-evaluates them)."""
        raise NotImplementedError

    @classmethod
    def action_tensor(cls, actions) -> torch.Tensor:
        import torch
        return torch.as_tensor(np.asarray(actions), dtype=getattr(torch, cls.action_dtype))

    # ---- acting (numpy) -------------------------------------------------------------------------
    @staticmethod
    def param_shapes(obs_size: int, head_sizes: tuple[int, ...], net: NetConfig) -> dict[str, tuple[int, ...]]:
        """The policy network's parameters, by name and shape, as its torch ``state_dict`` has them."""
        raise NotImplementedError

    @staticmethod
    def choose(out: np.ndarray, params: dict[str, np.ndarray], head_sizes: tuple[int, ...],
               masks: list[np.ndarray] | None, deterministic: bool,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Actions and per-component log-probabilities from the policy network's output ``out``
        (B × outputs): sampled from ``rng``, or the most likely ones with ``deterministic``. The
        values equal the torch network's ``evaluate`` of the same actions (a test checks them)."""
        raise NotImplementedError


class DecisionAlgorithm(Algorithm):
    """A policy over the modular stack's decisions: masked categorical heads."""

    acts_through_stack = True
    action_dtype = "long"

    @staticmethod
    def make_policy(obs_size: int, head_sizes: tuple[int, ...], net: NetConfig) -> nn.Module:
        from moddec.common.models.networks import DecisionPolicy
        return DecisionPolicy(obs_size, head_sizes, net)

    @staticmethod
    def evaluate(policy, obs, actions, masks) -> HeadOutput:
        return policy.evaluate(obs, actions, masks)

    @staticmethod
    def param_shapes(obs_size, head_sizes, net):
        return mlp_shapes(obs_size, sum(head_sizes), net)

    @staticmethod
    def choose(out, params, head_sizes, masks, deterministic, rng):
        """All heads at once, each a row of a (B, heads, widest head) array padded with -inf:
        logits (masked ones at ``MASKED_LOGIT``), their log-softmax in float64, and the class whose
        cumulative probability first exceeds a uniform draw (a class of probability 0, masked or
        padding, is never drawn)."""
        rows = len(out)
        logits, logp = DecisionAlgorithm._head_logits(out, head_sizes, masks)
        if deterministic:
            actions = logits.argmax(axis=2)
        else:
            cum = np.cumsum(np.exp(logp), axis=2)
            draws = rng.random((rows, len(head_sizes), 1)) * cum[:, :, -1:]
            actions = (cum <= draws).sum(axis=2)
        log_prob = np.take_along_axis(logp, actions[:, :, None], axis=2)[:, :, 0]
        return actions.astype(np.int64), log_prob.astype(np.float32)

    @staticmethod
    def log_probs(out, head_sizes, masks) -> np.ndarray:
        """Every class's log-probability under the masks, (B, heads, widest head), float64; padding
        slots are -inf (what ``choose`` samples from)."""
        return DecisionAlgorithm._head_logits(out, head_sizes, masks)[1]

    @staticmethod
    def _head_logits(out, head_sizes, masks) -> tuple[np.ndarray, np.ndarray]:
        if not np.all(np.isfinite(out)):
            raise FloatingPointError("the decision policy's logits are not finite (NaN or inf in its weights or input)")
        index, real = _head_layout(tuple(head_sizes))
        rows = len(out)
        logits = np.where(real, out.astype(np.float64)[:, index], -np.inf)
        if masks is not None:
            allowed = np.concatenate([np.broadcast_to(m, (rows, n)) for m, n in zip(masks, head_sizes)], axis=1)[:, index]
            logits = np.where(allowed | ~real, logits, MASKED_LOGIT)
        z = logits - logits.max(axis=2, keepdims=True)
        return logits, z - np.log(np.exp(z).sum(axis=2, keepdims=True))


@lru_cache(maxsize=None)
def _head_layout(head_sizes: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """For the heads' concatenated outputs: the column of every (head, class) slot of the padded
    array, and which slots are real classes."""
    widest = max(head_sizes)
    starts = np.cumsum((0,) + head_sizes[:-1])
    cls = np.arange(widest)
    real = cls[None, :] < np.asarray(head_sizes)[:, None]
    index = np.where(real, starts[:, None] + cls[None, :], 0)
    return index, real


class ControlAlgorithm(Algorithm):
    """A policy over the controls themselves: a Gaussian over (steer, throttle_brake), clipped to
    [-1, 1] when driven. Decision masks do not apply to it."""

    acts_through_stack = False
    warm_starts = False
    action_dtype = "float32"

    @staticmethod
    def make_policy(obs_size: int, head_sizes: tuple[int, ...], net: NetConfig) -> nn.Module:
        from moddec.common.models.networks import GaussianControlPolicy
        return GaussianControlPolicy(obs_size, 2, net)

    @staticmethod
    def evaluate(policy, obs, actions, masks) -> HeadOutput:
        return policy.evaluate(obs, actions)

    @staticmethod
    def param_shapes(obs_size, head_sizes, net):
        return {"log_std": (2,), **mlp_shapes(obs_size, 2, net)}

    @staticmethod
    def choose(out, params, head_sizes, masks, deterministic, rng):
        """The Gaussian's mean, or the mean plus its std times a standard normal draw; the
        log-density of the (float32) action taken."""
        log_std = np.clip(params["log_std"].astype(np.float64), *LOG_STD_RANGE)
        mean = out.astype(np.float64)
        a = mean if deterministic else mean + np.exp(log_std) * rng.standard_normal(mean.shape)
        a = a.astype(np.float32)
        log_prob = -((a - mean) ** 2) / (2 * np.exp(2 * log_std)) - log_std - 0.5 * math.log(2 * math.pi)
        return a, log_prob.astype(np.float32)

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
