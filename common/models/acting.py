"""Acting with a policy: what an actor needs (the algorithm, its policy network, the normaliser and
an RNG) and nothing that only learning needs. The learner acts through the same
``Algorithm.act``, so a policy acts identically in the trainer, in a remote actor and in an
evaluation."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from moddec.common.algorithms import Algorithm
from moddec.common.models.normalizer import RunningNorm


class ActingPolicy:
    """A policy as actors hold it: rebuilt from broadcast weights or a checkpoint, sampling with its
    own seeded RNG."""

    def __init__(self, algorithm: type[Algorithm], policy: nn.Module, norm: RunningNorm, seed: int = 0,
                 version: int = 0) -> None:
        self.algorithm, self.policy, self.norm, self.version = algorithm, policy, norm, version
        self.generator = torch.Generator().manual_seed(seed)

    def act(self, obs: np.ndarray, masks: list[np.ndarray] | None = None, deterministic: bool = False):
        return self.algorithm.act(self.policy, self.norm, self.generator, obs, masks, deterministic)

    def adopt(self, other: "ActingPolicy") -> None:
        """Take another's weights and version, keep this policy's RNG stream."""
        self.algorithm, self.policy, self.norm, self.version = other.algorithm, other.policy, other.norm, other.version
