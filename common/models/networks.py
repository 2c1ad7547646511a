"""The learned parts, in torch, for learning: a decision policy with three masked categorical
heads, a value network, a Gaussian control policy (the end-to-end baseline) and a discriminator on
(state, control). Actors run the policy networks in numpy (``moddec.common.models.acting``) from
the same layout (``moddec.common.models.mlp``).

Defaults follow the paper's appendix: two hidden layers of 32 ReLU units.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.distributions import Categorical, Normal

from moddec.common.models.mlp import LOG_STD_RANGE, MASKED_LOGIT, NetConfig

TORCH_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


def mlp(inputs: int, outputs: int, cfg: NetConfig, out_gain: float = 1.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = inputs
    for h in cfg.hidden:
        lin = nn.Linear(width, h)
        nn.init.orthogonal_(lin.weight, gain=2 ** 0.5)
        nn.init.zeros_(lin.bias)
        layers += [lin, TORCH_ACTIVATIONS[cfg.activation]()]
        width = h
    out = nn.Linear(width, outputs)
    nn.init.orthogonal_(out.weight, gain=out_gain)
    nn.init.zeros_(out.bias)
    return nn.Sequential(*layers, out)


@dataclass
class HeadOutput:
    actions: torch.Tensor     # (B, heads) long
    log_prob: torch.Tensor    # (B, heads)
    entropy: torch.Tensor     # (B, heads)


class DecisionPolicy(nn.Module):
    """π_θ(d | s): one trunk, one categorical head per decision component (lateral, goal
    distance, target speed). Masks are applied as logits of -1e9, so a masked class is never
    sampled and carries no probability mass in the log-probability or entropy."""

    def __init__(self, obs_size: int, head_sizes: tuple[int, ...], cfg: NetConfig = NetConfig()) -> None:
        super().__init__()
        self.obs_size, self.head_sizes = obs_size, tuple(head_sizes)
        self.net = mlp(obs_size, sum(head_sizes), cfg, out_gain=0.01)

    def _logits(self, obs: torch.Tensor, masks: list[torch.Tensor] | None) -> list[torch.Tensor]:
        """Per head, the logits with masked classes at ``MASKED_LOGIT``."""
        raw = self.net(obs)
        if not torch.isfinite(raw).all():   # what Categorical's argument check caught: stop with a clear error
            raise FloatingPointError("the decision policy's logits are not finite (NaN or inf in its weights or input)")
        heads = torch.split(raw, self.head_sizes, dim=-1)
        if masks is None:
            return list(heads)
        return [torch.where(masks[k], lg, torch.full_like(lg, MASKED_LOGIT)) for k, lg in enumerate(heads)]

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor, masks: list[torch.Tensor] | None = None) -> HeadOutput:
        """Log-probabilities and entropies of ``actions``, differentiable. Through torch's
        ``Categorical``: its graph fixes the order in which gradients add up, so training is the
        same to the last bit as it has always been (a hand-written graph with the same values
        sums the gradients in another order)."""
        dists = [Categorical(logits=lg, validate_args=False) for lg in self._logits(obs, masks)]
        lp = torch.stack([d.log_prob(actions[:, k]) for k, d in enumerate(dists)], dim=-1)
        ent = torch.stack([d.entropy() for d in dists], dim=-1)
        return HeadOutput(actions, lp, ent)


class GaussianControlPolicy(nn.Module):
    """The end-to-end baseline: a Gaussian over absolute controls (steer, throttle_brake) with a
    state-independent log-std kept within ``LOG_STD_RANGE``."""

    def __init__(self, obs_size: int, action_size: int = 2, cfg: NetConfig = NetConfig(), init_log_std: float = -0.7) -> None:
        super().__init__()
        self.obs_size = obs_size
        self.net = mlp(obs_size, action_size, cfg, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((action_size,), init_log_std))

    def distribution(self, obs: torch.Tensor) -> Normal:
        log_std = torch.clamp(self.log_std, *LOG_STD_RANGE)
        return Normal(self.net(obs), log_std.exp().expand(obs.shape[0], -1))

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor) -> HeadOutput:
        d = self.distribution(obs)
        return HeadOutput(actions, d.log_prob(actions), d.entropy())


class ValueNet(nn.Module):
    def __init__(self, obs_size: int, cfg: NetConfig = NetConfig()) -> None:
        super().__init__()
        self.net = mlp(obs_size, 1, cfg)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class Discriminator(nn.Module):
    """D_φ(s, u): the probability that (state, control) came from the policy rather than from a
    driver. It sees the state and the last ``window`` controls — never the decision."""

    def __init__(self, obs_size: int, control_size: int = 2, window: int = 1, cfg: NetConfig = NetConfig()) -> None:
        super().__init__()
        self.obs_size, self.control_size, self.window = obs_size, control_size, window
        self.net = mlp(obs_size + control_size * window, 1, cfg)

    def forward(self, obs: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """Logit of "policy"; ``controls`` is (B, window * control_size), newest last."""
        return self.net(torch.cat([obs, controls], dim=-1)).squeeze(-1)
