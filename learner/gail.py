"""The adversarial part: train D_φ(s, u) to tell policy (label 1) from driver (label 0) samples, and
turn it into the policy's reward at training time.

Reward (the paper's Eq. 5): r = −log D(s, u), D the probability of "policy"; it is computed from
the current discriminator whenever a batch is trained on, never stored with the data, and clipped
to [0, ``reward_clip``]. Both the discriminator and the reward use the same pair (s_t, u_t) —
the released code trained on one pair and rewarded another. Terminal outcomes are explicit:
``terminal_penalty`` maps a termination reason (collision, off-road, ...) to a reward added at
that episode's last step; success and time limits add nothing. Reaching the goal bootstraps
from the final state's value like a time limit (``bootstrap_success``): the reward is positive,
so an episode that really ended there would pay the policy to stay short of the goal (measured:
with it off, a warm-started LBM learned to dawdle until the time limit).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from moddec.common.models.networks import Discriminator


@dataclass(frozen=True)
class GAILConfig:
    lr: float = 3e-4
    epochs: int = 2
    minibatch: int = 256
    grad_penalty: float = 0.05       # weight of the zero-centred gradient penalty on expert/policy interpolates
    entropy_bonus: float = 1e-3      # Bernoulli entropy of D's outputs, keeps D from saturating
    reward_clip: float = 10.0
    window: int = 1                  # controls the discriminator sees (the last `window`)
    bootstrap_success: bool = True   # the goal is not the end of the driving: V(final state), as at a time limit
    terminal_penalty: dict[str, float] = field(default_factory=lambda: {
        "collision": -5.0, "off_road": -5.0, "wrong_way": -5.0, "route_violation": -3.0,
        "legal_violation": -3.0, "stall": -1.0})

    def __post_init__(self) -> None:
        if self.window < 1 or self.grad_penalty < 0 or self.reward_clip <= 0:
            raise ValueError(f"GAILConfig: window ({self.window}) must be >= 1, grad_penalty ({self.grad_penalty}) >= 0 "
                             f"and reward_clip ({self.reward_clip}) > 0")


def control_windows(controls: np.ndarray, episode_start: np.ndarray, window: int) -> np.ndarray:
    """(T, window * 2): at each step the last ``window`` controls of its own episode, newest last;
    steps before the episode began are zeros (the car was at rest on the controls)."""
    controls = np.asarray(controls, dtype=np.float32)
    if window == 1:
        return controls.copy()
    t = len(controls)
    starts = np.zeros(t, dtype=np.int64)
    bounds = list(np.asarray(episode_start, dtype=np.int64)) + [t]
    for a, b in zip(bounds[:-1], bounds[1:]):
        starts[a:b] = a
    out = np.zeros((t, window, controls.shape[1]), dtype=np.float32)
    for k in range(window):  # k steps back
        src = np.arange(t) - k
        ok = src >= starts
        out[ok, window - 1 - k] = controls[src[ok]]
    return out.reshape(t, -1)


def discriminator_rewards(disc: Discriminator, obs: torch.Tensor, controls: torch.Tensor, clip: float) -> torch.Tensor:
    """r = −log D(s, u) = softplus(−logit), clipped to [0, clip]."""
    with torch.no_grad():
        return torch.clamp(F.softplus(-disc(obs, controls)), 0.0, clip)


def discriminator_update(disc: Discriminator, optimizer: torch.optim.Optimizer, policy_obs: torch.Tensor,
                         policy_u: torch.Tensor, expert_obs: torch.Tensor, expert_u: torch.Tensor,
                         cfg: GAILConfig, generator: torch.Generator) -> dict:
    """Minibatch BCE (policy 1, expert 0) with a zero-centred gradient penalty (keeps D smooth
    between the two data sets, so its reward does not saturate) and an entropy bonus; returns the
    loss and the accuracy on each side (how well D still tells them apart)."""
    n = min(len(policy_obs), len(expert_obs))
    losses, acc_p, acc_e = [], [], []
    for _ in range(cfg.epochs):
        pi = torch.randperm(len(policy_obs), generator=generator)[:n]
        ei = torch.randint(len(expert_obs), (n,), generator=generator)
        for start in range(0, n, cfg.minibatch):
            p_idx, e_idx = pi[start:start + cfg.minibatch], ei[start:start + cfg.minibatch]
            po, pu, eo, eu = policy_obs[p_idx], policy_u[p_idx], expert_obs[e_idx], expert_u[e_idx]
            lp, le = disc(po, pu), disc(eo, eu)
            bce = F.binary_cross_entropy_with_logits(lp, torch.ones_like(lp)) + \
                F.binary_cross_entropy_with_logits(le, torch.zeros_like(le))
            logits = torch.cat([lp, le])
            probs = torch.sigmoid(logits)
            entropy = -(probs * F.logsigmoid(logits) + (1 - probs) * F.logsigmoid(-logits)).mean()
            loss = bce - cfg.entropy_bonus * entropy
            if cfg.grad_penalty > 0:
                alpha = torch.rand(len(po), 1, generator=generator)
                mix_o = (alpha * po + (1 - alpha) * eo).requires_grad_(True)
                mix_u = (alpha * pu + (1 - alpha) * eu).requires_grad_(True)
                grads = torch.autograd.grad(disc(mix_o, mix_u).sum(), [mix_o, mix_u], create_graph=True)
                gnorm = torch.cat([g.reshape(len(po), -1) for g in grads], dim=1).norm(dim=1)
                loss = loss + cfg.grad_penalty * (gnorm ** 2).mean()  # smooth D: rewards stay informative
            if not torch.isfinite(loss):
                raise FloatingPointError(f"discriminator loss is {loss.item()}")
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(bce.item())
            acc_p.append((lp > 0).float().mean().item())
            acc_e.append((le < 0).float().mean().item())
    return {"disc_loss": float(np.mean(losses)), "disc_acc_policy": float(np.mean(acc_p)),
            "disc_acc_expert": float(np.mean(acc_e)), "disc_control_share": control_share(disc, po, pu)}


def control_share(disc: Discriminator, obs: torch.Tensor, controls: torch.Tensor) -> float:
    """How much D's judgement depends on the controls rather than the state: the mean |∂logit/∂x|
    per control input over the same per state input plus it, on (normalised) inputs ``obs``,
    ``controls`` (0: D ignores the controls; 0.5: one control input weighs as much as one state
    input)."""
    o, u = obs.detach().requires_grad_(True), controls.detach().requires_grad_(True)
    g_o, g_u = torch.autograd.grad(disc(o, u).sum(), [o, u])
    per_u, per_o = g_u.abs().mean().item(), g_o.abs().mean().item()
    return per_u / max(per_u + per_o, 1e-12)
