"""Acting with a policy, in numpy: what an actor needs (the algorithm, the policy's parameters, the
normaliser and a seeded random generator) and nothing that only learning needs, so that no actor
imports torch. Every policy acts through ``ActingPolicy.act``: the trainer's collectors, remote
actors and evaluation alike, so a policy acts identically wherever it runs; the learner builds the
same networks in torch to learn them (``moddec.common.models.networks``), with the same parameter
names and layout (``moddec.common.models.mlp``).
"""

from __future__ import annotations

import numpy as np

from moddec.common.algorithms import Algorithm
from moddec.common.models.mlp import ACTIVATIONS, NetConfig, mlp_forward
from moddec.common.models.normalizer import RunningNorm


def module_params(module) -> dict[str, np.ndarray]:
    """A torch module's parameters as numpy arrays that share its memory (no copy)."""
    return {k: v.numpy() for k, v in module.state_dict().items()}


class ActingPolicy:
    """A policy as actors hold it: built from broadcast weights, a checkpoint or a learner's
    networks, sampling with its own seeded ``numpy.random.Generator``."""

    def __init__(self, algorithm: type[Algorithm], params: dict[str, np.ndarray], head_sizes: tuple[int, ...],
                 net: NetConfig, norm: RunningNorm, seed: int = 0, version: int = 0) -> None:
        if net.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {net.activation!r}; valid: {', '.join(ACTIVATIONS)}")
        want = algorithm.param_shapes(norm.size, tuple(head_sizes), net)
        got = {k: tuple(np.shape(v)) for k, v in params.items()}
        if got != want:
            raise ValueError(f"parameters {got} do not match a {algorithm.name} policy's {want}")
        self.algorithm, self.params, self.head_sizes, self.net = algorithm, params, tuple(head_sizes), net
        self.norm, self.version = norm, version
        self.rng = np.random.default_rng(seed)

    @classmethod
    def from_module(cls, algorithm: type[Algorithm], module, head_sizes: tuple[int, ...], net: NetConfig,
                    norm: RunningNorm, seed: int = 0, version: int = 0) -> "ActingPolicy":
        """A snapshot of a torch policy network (its parameters copied)."""
        params = {k: v.copy() for k, v in module_params(module).items()}
        return cls(algorithm, params, head_sizes, net, norm, seed, version)

    def act(self, obs: np.ndarray, masks: list[np.ndarray] | None = None,
            deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Actions and per-component log-probabilities for a batch of raw observations (the most
        likely actions with ``deterministic``, which draws nothing from the generator)."""
        out = mlp_forward(self.params, self.norm(np.atleast_2d(obs)), self.net)
        m = [np.atleast_2d(np.asarray(x, dtype=bool)) for x in masks] if masks is not None else None
        return self.algorithm.choose(out, self.params, self.head_sizes, m, deterministic, self.rng)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def adopt(self, other: "ActingPolicy") -> None:
        """Take another's weights and version, keep this policy's random stream."""
        self.algorithm, self.params, self.head_sizes, self.net = other.algorithm, other.params, other.head_sizes, other.net
        self.norm, self.version = other.norm, other.version
