"""Proximal policy optimisation (clipped objective, GAE, entropy bonus per head), written to be read.

The policy may have several independent heads: the joint log-probability is the sum over heads,
and the entropy bonus is weighted per head so that a head that stops exploring shows in the logs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from moddec.common.models.networks import HeadOutput


@dataclass(frozen=True)
class PPOConfig:
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    epochs: int = 10
    minibatch: int = 128
    lr: float = 3e-4
    entropy_coef: float = 0.01      # per head; the paper's 0.1 kept LBM's heads near uniform after
                                    # advantage normalisation (measured: speed-head entropy 1.50 of 1.61 after 72k steps)
    value_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float | None = 0.05  # stop the epoch loop early past this approximate KL


def compute_gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray, dones: np.ndarray,
                gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns. ``next_values[t]`` is V(s_{t+1}), already 0 where step t ended the
    episode by termination (a crash or the goal) and V(final state) where it was truncated (a time
    limit, or the end of a batch segment); ``dones[t]`` marks either end so nothing leaks across."""
    rewards, values, next_values = (np.asarray(a, dtype=np.float64) for a in (rewards, values, next_values))
    adv = np.zeros_like(rewards)
    last = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * lam * (0.0 if dones[t] else 1.0) * last
        adv[t] = last
    return adv.astype(np.float32), (adv + values).astype(np.float32)


@dataclass
class PPOBatch:
    old_log_prob: torch.Tensor   # (B, heads)
    advantages: torch.Tensor     # (B,)
    returns: torch.Tensor        # (B,)
    obs: torch.Tensor            # (B, obs) normalised
    policy_weight: torch.Tensor | None = None  # (B,) 1 where the action was sampled, 0 where a decision was held


def ppo_update(evaluate: Callable[[torch.Tensor], HeadOutput], value: nn.Module, optimizer: torch.optim.Optimizer,
               params: list[nn.Parameter], batch: PPOBatch, cfg: PPOConfig, generator: torch.Generator) -> dict:
    """Several epochs of clipped-surrogate minibatch updates. ``evaluate(idx)`` re-evaluates the
    batch's actions at rows ``idx`` under the current policy. Returns mean statistics."""
    n = len(batch.advantages)
    adv = batch.advantages
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    weight = batch.policy_weight if batch.policy_weight is not None else torch.ones(n)

    def wmean(x, w):  # the policy terms count only where an action was sampled
        return (x * w).sum() / w.sum().clamp(min=1.0)
    stats = {"policy_loss": [], "value_loss": [], "kl": [], "clip_frac": []}
    entropy_sum = None
    steps = 0
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=generator)
        kls = []
        for start in range(0, n, cfg.minibatch):
            idx = perm[start:start + cfg.minibatch]
            out = evaluate(idx)
            log_ratio = (out.log_prob - batch.old_log_prob[idx]).sum(dim=-1)
            ratio = log_ratio.exp()
            surrogate = torch.min(ratio * adv[idx], torch.clamp(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv[idx])
            w = weight[idx]
            policy_loss = -wmean(surrogate, w)
            value_loss = 0.5 * ((value(batch.obs[idx]) - batch.returns[idx]) ** 2).mean()
            entropy = (out.entropy * w[:, None]).sum(dim=0) / w.sum().clamp(min=1.0)  # per head
            loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy.sum()
            if not torch.isfinite(loss):
                raise FloatingPointError(f"PPO loss is {loss.item()} (policy {policy_loss.item()}, value {value_loss.item()})")
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
            with torch.no_grad():
                kl = wmean((ratio - 1) - log_ratio, w).item()
            kls.append(kl)
            stats["policy_loss"].append(policy_loss.item())
            stats["value_loss"].append(value_loss.item())
            stats["kl"].append(kl)
            stats["clip_frac"].append(wmean(((ratio - 1).abs() > cfg.clip).float(), w).item())
            entropy_sum = entropy.detach() if entropy_sum is None else entropy_sum + entropy.detach()
            steps += 1
        if cfg.target_kl is not None and np.mean(kls) > cfg.target_kl:
            break
    out = {k: float(np.mean(v)) for k, v in stats.items()}
    out["entropy"] = (entropy_sum / steps).tolist()
    out["minibatch_steps"] = steps
    return out
