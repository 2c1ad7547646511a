"""Acting with a policy: what an actor needs (policy network, normaliser, RNG) and nothing that
only learning needs. The learner acts through the same function, so a policy acts identically in
the trainer, in a remote actor and in an evaluation."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from moddec.common.models.networks import DecisionPolicy, GaussianControlPolicy, NetConfig
from moddec.common.models.normalizer import RunningNorm


def build_policy(algo: str, obs_size: int, head_sizes: tuple[int, ...], net: NetConfig) -> nn.Module:
    """LBM: masked decision heads; E2E and BC: a Gaussian over (steer, throttle_brake)."""
    return DecisionPolicy(obs_size, head_sizes, net) if algo == "lbm" else GaussianControlPolicy(obs_size, 2, net)


def policy_act(policy: nn.Module, norm: RunningNorm, algo: str, generator: torch.Generator, obs: np.ndarray,
               masks: list[np.ndarray] | None = None, deterministic: bool = False):
    """Actions and per-component log-probabilities for a batch of raw observations."""
    o = torch.as_tensor(norm(np.atleast_2d(obs)), dtype=torch.float32)
    if algo == "lbm":
        m = [torch.as_tensor(np.atleast_2d(x), dtype=torch.bool) for x in masks] if masks is not None else None
        out = policy.act(o, m, deterministic, generator)
    else:
        out = policy.act(o, deterministic, generator)
    return out.actions.numpy(), out.log_prob.numpy()


class ActingPolicy:
    """A policy as actors hold it: rebuilt from broadcast weights, sampling with its own seeded RNG."""

    def __init__(self, algo: str, policy: nn.Module, norm: RunningNorm, seed: int = 0, version: int = 0) -> None:
        self.algo, self.policy, self.norm, self.version = algo, policy, norm, version
        self.generator = torch.Generator().manual_seed(seed)

    def act(self, obs: np.ndarray, masks: list[np.ndarray] | None = None, deterministic: bool = False):
        return policy_act(self.policy, self.norm, self.algo, self.generator, obs, masks, deterministic)

    def adopt(self, other: "ActingPolicy") -> None:
        """Take another's weights and version, keep this policy's RNG stream."""
        self.algo, self.policy, self.norm, self.version = other.algo, other.policy, other.norm, other.version
