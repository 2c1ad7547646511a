"""The learner: one update (the paper's Algorithm 1, lines 4-7) for every algorithm.

LBM: the policy emits decisions; the planner and controller turned them into the controls in the
batch; the discriminator judges (s, u) only. E2E: the policy emits the controls itself. Both share
the discriminator, the reward, GAE and PPO; only the policy and how its actions are re-evaluated
differ, and the algorithm's class (``moddec.common.algorithms``) says how. BC fits the policy to
the drivers' controls instead. The single-process trainer and the distributed learner call
``update`` alike.
"""

from __future__ import annotations

from collections.abc import Callable
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from moddec.common.algorithms import get_algorithm
from moddec.common.batch import Batch
from moddec.common.models.acting import ActingPolicy, module_params
from moddec.common.models.mlp import NetConfig
from moddec.common.models.networks import Discriminator, ValueNet
from moddec.common.models.normalizer import RunningNorm
from moddec.learner.gail import (GAILConfig, control_windows, disc_columns, discriminator_rewards,
                                 discriminator_update, reward_control_share)
from moddec.learner.ppo import PPOBatch, PPOConfig, compute_gae, ppo_update
from moddec.learner.trpo import TRPOConfig, trpo_update


@dataclass(frozen=True)
class LearnerConfig:
    algo: str = "lbm"              # a name in moddec.common.algorithms.ALGORITHMS: lbm | e2e | bc
    net: NetConfig = field(default_factory=NetConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    gail: GAILConfig = field(default_factory=GAILConfig)
    optimizer: str = "ppo"         # ppo | trpo (the paper's): how the policy steps; GAE and rewards are shared
    trpo: TRPOConfig = field(default_factory=TRPOConfig)


def absorbing_steps(batch: Batch, cfg: GAILConfig) -> np.ndarray:
    """Steps after which nothing follows (value 0): terminations, except reaching the goal when
    ``cfg.bootstrap_success`` (see learner/gail.py)."""
    ends = np.asarray(batch.terminated, dtype=bool)
    if cfg.bootstrap_success:
        ends = ends & (np.asarray(batch.reasons) != "success")
    return ends


class Learner:
    """Policy, value, discriminator, shared normaliser and their optimisers, for the algorithm
    ``cfg.algo`` names (``self.algorithm``, its class)."""

    def __init__(self, obs_size: int, head_sizes: tuple[int, ...], cfg: LearnerConfig, seed: int = 0) -> None:
        self.algorithm = get_algorithm(cfg.algo)
        if cfg.optimizer not in ("ppo", "trpo"):
            raise ValueError(f"unknown policy optimizer {cfg.optimizer!r}; valid: ppo, trpo")
        self.cfg, self.obs_size, self.head_sizes = cfg, obs_size, tuple(head_sizes)
        with torch.random.fork_rng(devices=[]):  # seeded initial weights without touching the caller's RNG
            torch.manual_seed(seed)
            self.policy = self.algorithm.make_policy(obs_size, head_sizes, cfg.net)
            self.value = ValueNet(obs_size, cfg.net)
            self.d_cols = disc_columns(cfg.gail.disc_inputs, obs_size)   # what D sees of the state (None: all)
            d_size = obs_size if self.d_cols is None else len(self.d_cols)
            self.disc = Discriminator(d_size, 2, cfg.gail.window, cfg.net)
            # the state baseline's state-only discriminator D_s(s) (controls of width 0)
            self.disc_s = Discriminator(d_size, 0, 1, cfg.net) if cfg.gail.state_baseline else None
        self.norm = RunningNorm(obs_size)
        self.pv_params = list(self.policy.parameters()) + list(self.value.parameters())
        self.pv_opt = torch.optim.Adam(self.pv_params, lr=cfg.ppo.lr)
        self.d_opt = torch.optim.Adam(self.disc.parameters(), lr=cfg.gail.lr)
        self.ds_opt = torch.optim.Adam(self.disc_s.parameters(), lr=cfg.gail.lr) if self.disc_s is not None else None
        # the policy steps (raw observations, control windows) of the last `policy_replay` updates' batches
        self.policy_replay: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=cfg.gail.policy_replay)
        self.generator = torch.Generator().manual_seed(seed)
        self.acting = ActingPolicy(self.algorithm, module_params(self.policy), self.head_sizes, cfg.net, self.norm, seed=seed)
        """How the learner's own policy acts (the trainer's collectors): the numpy path every actor
        takes, on the live parameters, with its own random stream."""
        self._acting_storage = tuple(p.data_ptr() for p in self.policy.parameters())
        self.updates = 0

    # ---- helpers ------------------------------------------------------------------------------
    def _t(self, x, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), dtype=dtype)

    def _d(self, obs: torch.Tensor) -> torch.Tensor:
        """The part of (normalised) observations the discriminator sees."""
        return obs if self.d_cols is None else obs[:, self.d_cols]

    def rewards(self, batch: Batch, obs: torch.Tensor | None = None, u: torch.Tensor | None = None) -> np.ndarray:
        """The policy reward of every step from the current discriminator, plus terminal penalties;
        ``obs`` and ``u``, the batch's normalised observations and control windows, when the caller
        has them already."""
        obs = self._t(self.norm(batch.obs)) if obs is None else obs
        u = self._t(control_windows(batch.controls, batch.segment_start, self.cfg.gail.window)) if u is None else u
        r = discriminator_rewards(self.disc, self._d(obs), u, self.cfg.gail.reward_clip, self.disc_s).numpy().astype(np.float64)
        for t in np.flatnonzero(batch.terminated):
            r[t] += self.cfg.gail.terminal_penalty.get(batch.reasons[t], 0.0)
        return r

    def update(self, batch: Batch, expert_obs: np.ndarray, expert_controls: np.ndarray, expert_starts: np.ndarray,
               expert_windows: np.ndarray | None = None, scale: int = 1) -> dict:
        """Discriminator step, then PPO on rewards from the updated discriminator.

        The discriminator sees as many expert steps as policy steps, drawn afresh each update;
        ``expert_windows`` (the control windows of every expert step, computed once by the caller)
        saves recomputing them for a large dataset. ``scale``: a batch ``scale`` times the usual size
        (a distributed learner taking what many actors sent) costs about what a usual batch's update
        costs, so that the learner keeps up with the rate the data comes in: PPO passes over it
        ``epochs / scale`` times (at least once) in minibatches of the usual size (beyond ``epochs``
        times the usual size, minibatches as many times larger than usual), and the
        discriminator trains on a usual batch's number of samples, drawn from its replay, which
        keeps ``policy_replay`` usual batches' worth of steps. (A batch that many actors filled
        covers many stretches of road at once; the replay is there for a batch that covers one.)"""
        self.norm.update(batch.obs)
        g = self.cfg.gail
        ppo = self.cfg.ppo      # at a scale beyond its epochs, minibatches as many times larger: as many gradient steps
        ppo_cfg = ppo if scale == 1 else replace(ppo, epochs=max(1, ppo.epochs // scale),
                                                 minibatch=ppo.minibatch * max(1, round(scale / ppo.epochs)))
        n_d = len(batch.obs) // scale     # the discriminator's samples of each side: a usual batch's
        p_obs = self._t(self.norm(batch.obs))
        u_now = control_windows(batch.controls, batch.segment_start, g.window)
        p_u = self._t(u_now)
        pick = torch.randint(len(expert_obs), (n_d,), generator=self.generator).numpy()
        windows = expert_windows if expert_windows is not None else control_windows(expert_controls, expert_starts, g.window)
        e_obs = self._t(self.norm(expert_obs[pick]))
        e_u = self._t(windows[pick])
        d_obs, d_u, e_obs = self._d(p_obs), p_u, self._d(e_obs)
        if g.policy_replay > 1:   # D's policy samples: a usual batch's number, drawn from the last batches
            self._remember(np.asarray(batch.obs, dtype=np.float32), u_now, g.policy_replay * n_d)
            sizes = np.array([len(o) for o, _ in self.policy_replay])
            starts = np.cumsum(sizes) - sizes
            at = torch.randint(int(sizes.sum()), (n_d,), generator=self.generator).numpy()
            which = np.searchsorted(starts, at, side="right") - 1      # the rows drawn, gathered batch by
            r_obs = np.empty((len(at), batch.obs.shape[1]), dtype=np.float32)  # batch (no copy of the replay)
            r_u = np.empty((len(at), u_now.shape[1]), dtype=np.float32)
            for k, (o, w) in enumerate(self.policy_replay):
                m = which == k
                r_obs[m], r_u[m] = o[at[m] - starts[k]], w[at[m] - starts[k]]
            d_obs, d_u = self._d(self._t(self.norm(r_obs))), self._t(r_u)
        elif scale > 1:           # this update's steps only: a usual batch's number of them
            sub = torch.randperm(len(batch.obs), generator=self.generator)[:n_d]
            d_obs, d_u = d_obs[sub], d_u[sub]
        stats = discriminator_update(self.disc, self.d_opt, d_obs, d_u, e_obs, e_u, g, self.generator)
        if self.disc_s is not None:
            s_stats = discriminator_update(self.disc_s, self.ds_opt, d_obs, d_u[:, :0], e_obs, e_u[:, :0], g, self.generator)
            stats.update({k.replace("disc_", "disc_s_"): v for k, v in s_stats.items()})

        stats["reward_control_share"] = reward_control_share(self.disc, d_obs, d_u, g.reward_clip, self.disc_s)
        rewards = self.rewards(batch, p_obs, p_u)
        with torch.no_grad():
            values = self.value(p_obs).numpy()
            next_v = self.value(self._t(self.norm(batch.final_obs))).numpy()
        next_values = np.where(absorbing_steps(batch, g), 0.0, next_v)
        # within a segment, the next state's value is the next row's value
        inner = ~batch.dones
        next_values[:-1][inner[:-1]] = values[1:][inner[:-1]]
        adv, ret = compute_gae(rewards, values, next_values, batch.dones, self.cfg.ppo.gamma, self.cfg.ppo.gae_lambda)
        weight = self._t(batch.decided) if batch.decided is not None else None
        ppo_batch = PPOBatch(self._t(batch.log_prob), self._t(adv), self._t(ret), p_obs, weight)
        actions = self.algorithm.action_tensor(batch.actions)
        masks = [self._t(m, torch.bool) for m in batch.masks] if batch.masks is not None else None
        evaluate = lambda idx: self.algorithm.evaluate(self.policy, p_obs[idx], actions[idx],  # noqa: E731
                                                       [m[idx] for m in masks] if masks else None)
        if self.cfg.optimizer == "trpo":  # the value net's parameters are the only ones the loss reaches in pv_opt
            stats.update(trpo_update(evaluate, list(self.policy.parameters()), self.value, self.pv_opt, ppo_batch,
                                     ppo_cfg, self.cfg.trpo, self.generator))
        else:
            stats.update(ppo_update(evaluate, self.value, self.pv_opt, self.pv_params, ppo_batch, ppo_cfg,
                                    self.generator))
        stats["reward_mean"] = float(rewards.mean())
        stats["reward_std"] = float(rewards.std())
        self.updates += 1
        return stats

    def _remember(self, obs: np.ndarray, windows: np.ndarray, cap: int) -> None:
        """Add a batch's policy steps to the discriminator's replay, which keeps the newest
        ``cap`` steps of at most ``policy_replay`` batches."""
        self.policy_replay.append((obs, windows))
        while len(self.policy_replay) > 1 and sum(len(o) for o, _ in self.policy_replay) > cap:
            self.policy_replay.popleft()
        if len(obs) > cap:
            self.policy_replay[-1] = (obs[-cap:], windows[-cap:])

    def bc_update(self, expert_obs: np.ndarray, expert_controls: np.ndarray, epochs: int = 1, minibatch: int = 256) -> dict:
        """Behaviour cloning: maximum likelihood of the drivers' controls under the Gaussian policy."""
        if self.algorithm.has_rollouts:
            raise ValueError(f"bc_update fits the demonstrations alone; {self.algorithm.name} learns from rollouts")
        stats = self._fit_controls(expert_obs, expert_controls, epochs, minibatch, self.pv_opt)
        self.updates += 1
        return stats

    def pretrain_controls(self, expert_obs: np.ndarray, expert_controls: np.ndarray, epochs: int, minibatch: int = 256,
                          on_epoch: Callable[[int], None] | None = None) -> dict:
        """E2E's warm start: behaviour cloning of the drivers' controls before GAIL, with an optimiser
        of its own (the policy step's state starts fresh with GAIL), as LBM pre-trains its decisions."""
        if self.algorithm.acts_through_stack:
            raise ValueError(f"{self.algorithm.name} emits decisions: its warm start is pretrain_decisions")
        opt = torch.optim.Adam(self.policy.parameters(), lr=self.cfg.ppo.lr)
        return {f"pretrain_{k[3:]}": v for k, v in
                self._fit_controls(expert_obs, expert_controls, epochs, minibatch, opt, on_epoch).items()}

    def _fit_controls(self, expert_obs, expert_controls, epochs: int, minibatch: int, opt, on_epoch=None) -> dict:
        obs, u = self._t(self.norm(expert_obs)), self._t(expert_controls)
        losses = []
        for _ in range(epochs):
            perm = torch.randperm(len(obs), generator=self.generator)
            for start in range(0, len(obs), minibatch):
                idx = perm[start:start + minibatch]
                loss = -self.policy.evaluate(obs[idx], u[idx]).log_prob.sum(dim=-1).mean()
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"behaviour-cloning loss is {loss.item()}")
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(loss.item())
            if on_epoch is not None:
                on_epoch(1)
        with torch.no_grad():
            mse = ((self.policy.distribution(obs).mean - u) ** 2).mean().item()
        return {"bc_nll": float(np.mean(losses)) if losses else float("nan"), "bc_mse": mse}

    def pretrain_decisions(self, obs: np.ndarray, decisions: np.ndarray, masks: list[np.ndarray], epochs: int,
                           minibatch: int = 256, on_epoch: Callable[[int], None] | None = None) -> dict:
        """Warm start: maximum likelihood of decisions inferred from the demonstrations (each step
        labelled with the decision whose control fits the driver's best), under the masks the label
        was chosen from; returns the last epoch's loss and the greedy agreement with the labels per
        head. ``on_epoch(1)`` is called after every epoch (a progress count)."""
        o, a, m = self._decision_labels(obs, decisions, masks)
        opt = torch.optim.Adam(self.policy.parameters(), lr=self.cfg.ppo.lr)
        epoch_losses = []
        for _ in range(epochs):
            perm = torch.randperm(len(o), generator=self.generator)
            epoch_losses = [self._decision_nll_step(o[idx], a[idx], [x[idx] for x in m], opt, 1.0)
                            for idx in torch.split(perm, minibatch)]
            if on_epoch is not None:
                on_epoch(1)
        greedy, _ = self.act(obs, masks, deterministic=True)
        return {"pretrain_nll": float(np.mean(epoch_losses)) if epoch_losses else float("nan"),
                "pretrain_agreement": (greedy == np.asarray(decisions)).mean(axis=0).tolist()}

    def anchor_decisions(self, obs: np.ndarray, decisions: np.ndarray, masks: list[np.ndarray], weight: float,
                         steps: int = 4, minibatch: int = 256) -> float:
        """A few weighted likelihood steps on the inferred decisions after a GAIL update, with the
        policy's own optimiser: keeps the policy near the drivers' decisions while the
        discriminator's reward is still uninformative (behaviour cloning as a regulariser). Only
        the sampled rows are normalised (the normaliser moves, the labels do not)."""
        losses = []
        for _ in range(steps):
            idx = torch.randint(len(obs), (minibatch,), generator=self.generator).numpy()
            o, a, m = self._decision_labels(obs[idx], decisions[idx], [x[idx] for x in masks])
            losses.append(self._decision_nll_step(o, a, m, self.pv_opt, weight))
        return float(np.mean(losses))

    def _decision_labels(self, obs, decisions, masks):
        if not self.algorithm.warm_starts:
            raise ValueError(f"decision labels are for a policy that warm-starts on decisions, "
                             f"not {self.algorithm.name}")
        return (self._t(self.norm(obs)), self._t(decisions, torch.long), [self._t(x, torch.bool) for x in masks])

    def _decision_nll_step(self, o, a, m, optimizer, weight: float) -> float:
        loss = -self.policy.evaluate(o, a, m).log_prob.sum(dim=-1).mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"decision likelihood loss is {loss.item()}")
        optimizer.zero_grad()
        (weight * loss).backward()
        optimizer.step()
        return loss.item()

    # ---- acting -------------------------------------------------------------------------------
    def snapshot(self, seed: int = 0) -> ActingPolicy:
        """The policy as it is now, as an actor holds it (parameters copied), with its own stream."""
        return ActingPolicy.from_module(self.algorithm, self.policy, self.head_sizes, self.cfg.net, self.norm, seed=seed)

    def act(self, obs: np.ndarray, masks: list[np.ndarray] | None = None, deterministic: bool = False):
        """Actions and per-component log-probabilities for a batch of raw observations, through
        the acting path every actor takes. The acting policy's arrays share the parameters'
        memory, so in-place updates reach it; an update that replaces a parameter's storage (TRPO's
        step does) gives new views, and a resume a new normaliser."""
        storage = tuple(p.data_ptr() for p in self.policy.parameters())
        if storage != self._acting_storage:
            self.acting.params, self._acting_storage = module_params(self.policy), storage
        self.acting.norm = self.norm
        return self.acting.act(obs, masks, deterministic)
