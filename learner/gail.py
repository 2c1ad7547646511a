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
    policy_replay: int = 8           # batches of policy steps D draws its policy samples from: this update's and
                                     # the `policy_replay - 1` before it (1: this update's only). One batch covers
                                     # a few seconds of one stretch of road: D trained on it alone swung between
                                     # 0 and 100 % accuracy from update to update, on 8 it stays within 52-83 %
    state_baseline: bool = False     # reward -log D(s, u) + log D_s(s), D_s a state-only discriminator trained on
                                     # the same samples: what the control adds to the state's judgement (0 where
                                     # D ignores the control), clipped to [-reward_clip, reward_clip]
    disc_inputs: tuple[str, ...] = ()  # what D and D_s see of the state: blocks of the observation layout (lanes,
                                     # vehicles, ego, route) or elements (ego.speed); empty: all. Without "lanes"
                                     # D cannot tell where on the road the car is from the lane geometry ahead;
                                     # without ego.steer and ego.throttle_brake it cannot read the previous control
    bootstrap_success: bool = True   # the goal is not the end of the driving: V(final state), as at a time limit
    terminal_penalty: dict[str, float] = field(default_factory=lambda: {
        "collision": -5.0, "off_road": -5.0, "wrong_way": -5.0, "route_violation": -3.0,
        "legal_violation": -3.0, "stall": -1.0})

    def __post_init__(self) -> None:
        object.__setattr__(self, "disc_inputs", tuple(self.disc_inputs))   # a list from JSON: the same config
        if self.window < 1 or self.grad_penalty < 0 or self.reward_clip <= 0 or self.policy_replay < 1:
            raise ValueError(f"GAILConfig: window ({self.window}) must be >= 1, grad_penalty ({self.grad_penalty}) >= 0, "
                             f"reward_clip ({self.reward_clip}) > 0 and policy_replay ({self.policy_replay}) >= 1")


def disc_columns(inputs: tuple[str, ...], obs_size: int) -> np.ndarray | None:
    """The observation columns the discriminator sees: those of ``inputs``, each a block of the
    observation layout (``ego``) or one element of it (``ego.speed``), in layout order (None: every
    column)."""
    if not inputs:
        return None
    from moddec.common.stack.observation import LAYOUT

    if obs_size != LAYOUT.size:
        raise ValueError(f"disc_inputs need the observation layout's {LAYOUT.size} inputs, got {obs_size}")
    blocks = [b for b, _ in LAYOUT.blocks]
    if unknown := [x for x in inputs if x not in blocks and x not in LAYOUT.names]:
        raise ValueError(f"disc_inputs: no block or element {', '.join(unknown)} (blocks: {', '.join(blocks)}; "
                         f"elements as in {LAYOUT.names[-1]})")
    seen = np.zeros(LAYOUT.size, dtype=bool)
    for x in inputs:
        seen[LAYOUT.slice(x) if x in blocks else LAYOUT.index(x)] = True
    return np.flatnonzero(seen)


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


def discriminator_rewards(disc: Discriminator, obs: torch.Tensor, controls: torch.Tensor, clip: float,
                          baseline: Discriminator | None = None) -> torch.Tensor:
    """r = −log D(s, u) = softplus(−logit), clipped to [0, clip]; with a state-only ``baseline``
    D_s, r = −log D(s, u) + log D_s(s), clipped to [−clip, clip]."""
    with torch.no_grad():
        r = F.softplus(-disc(obs, controls))
        if baseline is None:
            return torch.clamp(r, 0.0, clip)
        return torch.clamp(r - F.softplus(-baseline(obs, controls[:, :0])), -clip, clip)


def discriminator_update(disc: Discriminator, optimizer: torch.optim.Optimizer, policy_obs: torch.Tensor,
                         policy_u: torch.Tensor, expert_obs: torch.Tensor, expert_u: torch.Tensor,
                         cfg: GAILConfig, generator: torch.Generator) -> dict:
    """Minibatch BCE (policy 1, expert 0) with a zero-centred gradient penalty (keeps D smooth
    between the two data sets, so its reward does not saturate) and an entropy bonus; returns the
    loss and the accuracy on each side (how well D still tells them apart). With controls of width
    0 it trains a state-only discriminator (the state baseline's D_s)."""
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
    out = {"disc_loss": float(np.mean(losses)), "disc_acc_policy": float(np.mean(acc_p)),
           "disc_acc_expert": float(np.mean(acc_e))}
    if pu.shape[1]:   # a state-only discriminator (controls of width 0) has no control share
        out["disc_control_share"] = control_share(disc, po, pu)
    return out


def control_share(disc: Discriminator, obs: torch.Tensor, controls: torch.Tensor) -> float:
    """How much D's judgement depends on the controls rather than the state: the mean |∂logit/∂x|
    per control input over the same per state input plus it, on (normalised) inputs ``obs``,
    ``controls`` (0: D ignores the controls; 0.5: one control input weighs as much as one state
    input)."""
    o, u = obs.detach().requires_grad_(True), controls.detach().requires_grad_(True)
    g_o, g_u = torch.autograd.grad(disc(o, u).sum(), [o, u])
    per_u, per_o = g_u.abs().mean().item(), g_o.abs().mean().item()
    return per_u / max(per_u + per_o, 1e-12)


def reward_control_share(disc: Discriminator, obs: torch.Tensor, controls: torch.Tensor, clip: float,
                         baseline: Discriminator | None = None, k: int = 16, n: int = 256) -> float:
    """How much the reward depends on the control rather than on the state: the share of the
    reward's variance that is left at a fixed state when only the control changes. At each of the
    first ``n`` states the reward of ``k`` controls of other rows (the same rows' controls, shifted;
    no random draw) is computed; the result is the mean variance over the controls at a state,
    over the variance of all those rewards (0: the reward is the state's alone; 1: the control's)."""
    n = min(n, len(obs))
    if n < 2:
        return float("nan")
    rows = torch.arange(n)
    shifts = torch.arange(k) * max(1, n // k)
    idx = (rows[:, None] + shifts[None, :]) % n                 # (n, k): control j at state i
    r = discriminator_rewards(disc, obs[:n].repeat_interleave(k, 0), controls[:n][idx.reshape(-1)], clip,
                              baseline).reshape(n, k)
    total = r.var().item()
    return float(r.var(dim=1).mean().item() / total) if total > 1e-12 else 0.0
