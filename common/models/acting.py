"""Acting with a policy, in numpy: what an actor needs (the algorithm, the policy's parameters, the
normaliser and a seeded random generator) and nothing that only learning needs, so that no actor
imports torch. Every policy acts through ``ActingPolicy.act``: the trainer's collectors, remote
actors and evaluation alike, so a policy acts identically wherever it runs; the learner builds the
same networks in torch to learn them (``moddec.common.models.networks``), with the same parameter
names and layout (``moddec.common.models.mlp``).
"""

from __future__ import annotations

import math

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
        out, m = self._forward(obs, masks)
        return self.algorithm.choose(out, self.params, self.head_sizes, m, deterministic, self.rng)

    def log_probs(self, obs: np.ndarray, masks: list[np.ndarray] | None = None) -> np.ndarray:
        """Every decision class's log-probability, (B, heads, widest head), for policies over the
        stack's decisions (``DecisionAlgorithm.log_probs``)."""
        if not hasattr(self.algorithm, "log_probs"):
            raise TypeError(f"a {self.algorithm.name} policy has no decision classes")
        out, m = self._forward(obs, masks)
        return self.algorithm.log_probs(out, self.head_sizes, m)

    def _forward(self, obs: np.ndarray, masks) -> tuple[np.ndarray, list[np.ndarray] | None]:
        """The network's output for a batch of raw observations, and the masks as batches."""
        out = mlp_forward(self.params, self.norm(np.atleast_2d(obs)), self.net)
        return out, [np.atleast_2d(np.asarray(x, dtype=bool)) for x in masks] if masks is not None else None

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def adopt(self, other: "ActingPolicy") -> None:
        """Take another's weights and version, keep this policy's random stream."""
        self.algorithm, self.params, self.head_sizes, self.net = other.algorithm, other.params, other.head_sizes, other.net
        self.norm, self.version = other.norm, other.version


def greedy_wait(log_probs: np.ndarray, allowed: np.ndarray, stay: int, waiting: float) -> tuple[int | None, float]:
    """The greedy policy's answer where it would wait, a pure function with explicit state: at a
    stop (the speed head's ``stay`` is the stop) or keeping its lane where it may change (the
    lateral head's ``stay`` is "keep"). ``log_probs``: that head's log-probabilities; ``waiting``:
    the chance that the sampling policy, deciding as often, would still be waiting (1 when a wait
    begins).

    Taken literally, the most likely decision at a stop line is to go only where more than half of
    the drivers would go at once; drivers differ in the gaps they accept (the policy cannot see
    whose style it imitates), so for gaps most of them take after a while the most likely decision
    stays "stop" at every decision and the greedy policy waits forever where sampling goes; so it
    is with a lane change that drivers begin at different moments behind a slow car. Here the greedy
    policy leaves at the median of the sampling policy's waiting time instead: each decision
    whose most likely class is ``stay`` multiplies ``waiting`` by its probability (the chance that
    sampling stays), and once that falls below one half the most likely allowed other class is
    taken; a decision with no other class allowed leaves it as it is. Returns (the class to take
    instead of ``stay``, or None to stay; the new ``waiting``)."""
    p_stay = math.exp(log_probs[stay])
    other = allowed.copy()
    other[stay] = False
    if not other.any():
        return None, waiting
    waiting *= p_stay   # sampling stays with that probability
    if waiting >= 0.5:
        return None, waiting
    return int(np.flatnonzero(other)[np.argmax(log_probs[:len(allowed)][other])]), 1.0
