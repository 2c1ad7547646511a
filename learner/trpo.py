"""Trust-region policy optimisation, the paper's optimiser: a natural-gradient step found by
conjugate gradient, scaled to the KL limit and shrunk by a line search until the surrogate improves
within it. The value network is fitted separately by minibatch regression, as in PPO.

KL is estimated on the batch's own actions with k3 = (r - 1) - log r (r the probability ratio):
it is never negative, and its Hessian at the old policy is the (empirical) Fisher matrix, so the
Fisher-vector products are those of a positive semi-definite matrix.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from moddec.common.models.networks import HeadOutput
from moddec.learner.ppo import PPOBatch, PPOConfig


@dataclass(frozen=True)
class TRPOConfig:
    max_kl: float = 0.01          # the paper's KL limit
    cg_iters: int = 10
    damping: float = 0.1
    backtrack_iters: int = 10
    backtrack_coef: float = 0.5


def _flat(tensors) -> torch.Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


def _set_flat(params: list[nn.Parameter], flat: torch.Tensor) -> None:
    i = 0
    with torch.no_grad():
        for p in params:
            p.copy_(flat[i:i + p.numel()].view_as(p))
            i += p.numel()


def conjugate_gradient(mvp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int) -> torch.Tensor:
    """x with A x ≈ b for the symmetric positive semi-definite A behind ``mvp``."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iters):
        ap = mvp(p)
        alpha = rr / (p @ ap + 1e-10)
        x += alpha * p
        r -= alpha * ap
        new_rr = r @ r
        if new_rr < 1e-10:
            break
        p = r + (new_rr / rr) * p
        rr = new_rr
    return x


def trpo_update(evaluate: Callable[[torch.Tensor], HeadOutput], policy_params: list[nn.Parameter], value: nn.Module,
                value_opt: torch.optim.Optimizer, batch: PPOBatch, ppo: PPOConfig, cfg: TRPOConfig,
                generator: torch.Generator) -> dict:
    """One trust-region step of the policy, then ``ppo.epochs`` epochs of value regression."""
    n = len(batch.advantages)
    everything = torch.arange(n)
    adv = (batch.advantages - batch.advantages.mean()) / (batch.advantages.std() + 1e-8)
    old_lp = batch.old_log_prob.sum(dim=-1)
    w = batch.policy_weight if batch.policy_weight is not None else torch.ones(n)
    w = w / w.sum().clamp(min=1.0)  # the policy terms count only where an action was sampled

    def surrogate() -> tuple[torch.Tensor, torch.Tensor, HeadOutput]:
        out = evaluate(everything)
        log_ratio = out.log_prob.sum(dim=-1) - old_lp
        ratio = log_ratio.exp()
        objective = (ratio * adv * w).sum() + ppo.entropy_coef * (out.entropy.sum(dim=-1) * w).sum()
        kl = (((ratio - 1) - log_ratio) * w).sum()
        return objective, kl, out

    objective, _, out = surrogate()
    if not torch.isfinite(objective):
        raise FloatingPointError(f"TRPO surrogate is {objective.item()}")
    grad = _flat(torch.autograd.grad(objective, policy_params))

    def fisher_vector(v: torch.Tensor) -> torch.Tensor:
        _, kl, _ = surrogate()
        g = _flat(torch.autograd.grad(kl, policy_params, create_graph=True))
        return _flat(torch.autograd.grad(g @ v, policy_params)) + cfg.damping * v

    direction = conjugate_gradient(fisher_vector, grad, cfg.cg_iters)
    shs = direction @ fisher_vector(direction)
    step = direction * torch.sqrt(2 * cfg.max_kl / (shs + 1e-10))
    old = _flat([p.detach() for p in policy_params])
    accepted, kl_value, improvement = False, 0.0, 0.0
    for k in range(cfg.backtrack_iters):
        _set_flat(policy_params, old + cfg.backtrack_coef ** k * step)
        with torch.no_grad():
            new_objective, kl, _ = surrogate()
        if torch.isfinite(new_objective) and kl <= cfg.max_kl and new_objective > objective:
            accepted, kl_value, improvement = True, kl.item(), (new_objective - objective).item()
            break
    if not accepted:
        _set_flat(policy_params, old)

    value_losses = []
    for _ in range(ppo.epochs):
        perm = torch.randperm(n, generator=generator)
        for start in range(0, n, ppo.minibatch):
            idx = perm[start:start + ppo.minibatch]
            loss = 0.5 * ((value(batch.obs[idx]) - batch.returns[idx]) ** 2).mean()
            if not torch.isfinite(loss):
                raise FloatingPointError(f"value loss is {loss.item()}")
            value_opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(list(value.parameters()), ppo.max_grad_norm)
            value_opt.step()
            value_losses.append(loss.item())
    return {"policy_loss": -objective.item(), "value_loss": float(np.mean(value_losses)), "kl": kl_value,
            "trpo_accepted": float(accepted), "trpo_improvement": improvement,
            "entropy": out.entropy.detach().mean(dim=0).tolist()}
