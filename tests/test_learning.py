"""Learning components on tasks small enough to have a known answer: PPO on a multi-head identity
task, a discriminator on a fixed batch, GAIL through a stand-in planner recovering planted
decisions, GAE with termination versus truncation, and reproducibility."""

import numpy as np
import pytest
import torch

from moddec.common.models.networks import DecisionPolicy, Discriminator, ValueNet
from moddec.common.models.normalizer import RunningNorm
from moddec.common.batch import Batch
from moddec.learner.algo import Learner, LearnerConfig
from moddec.learner.gail import GAILConfig, control_windows, discriminator_update
from moddec.learner.ppo import PPOBatch, PPOConfig, compute_gae, ppo_update
from moddec.learner.trpo import TRPOConfig, trpo_update

HEADS = (3, 4)
STEER = np.array([0.6, 0.0, -0.6])          # lateral class -> steer
PEDAL = np.array([-0.6, -0.2, 0.2, 0.6])     # speed class -> throttle_brake


def planted(obs):
    """The hidden decision rule: lateral from the largest of the first three features, speed from
    the fourth feature's quartile."""
    return np.stack([obs[:, :3].argmax(1), np.digitize(obs[:, 3], [-0.67, 0.0, 0.67])], axis=1)


def stand_in_planner(decisions):
    """Decisions to controls without any knowledge of the state: a lookup, like g_s with a trivial planner."""
    return np.stack([STEER[decisions[:, 0]], PEDAL[decisions[:, 1]]], axis=1).astype(np.float32)


def one_step_batch(obs, actions, log_prob, controls):
    n = len(obs)
    return Batch(obs, actions, log_prob, controls, np.arange(n), np.ones(n, bool), np.ones(n, bool),
                 ["success"] * n, obs.copy(), masks=[np.ones((n, k), bool) for k in HEADS])


def test_gae_bootstraps_truncation_but_not_termination():
    r = np.array([1.0, 1.0, 1.0, 1.0])
    v = np.array([0.5, 0.5, 0.5, 0.5])
    dones = np.array([False, True, False, True])
    # step 1 terminated (next value 0); step 3 truncated (next value V(final) = 2)
    next_v = np.array([0.5, 0.0, 0.5, 2.0])
    adv, ret = compute_gae(r, v, next_v, dones, gamma=0.9, lam=1.0)
    assert ret[1] == pytest.approx(1.0) and ret[0] == pytest.approx(1 + 0.9 * 1.0)
    assert ret[3] == pytest.approx(1 + 0.9 * 2.0) and ret[2] == pytest.approx(1 + 0.9 * (1 + 0.9 * 2.0))
    assert np.allclose(adv, ret - v)


def _identity_task(update, iterations: int = 40, seed: int = 0):
    """Train a two-head policy to name which planted class each observation belongs to, with
    ``update(policy, value, evaluate, batch, generator)`` as the policy step; greedy held-out accuracy per head."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    policy, value = DecisionPolicy(6, HEADS), ValueNet(6)
    gen = torch.Generator().manual_seed(seed)
    results = []
    for _ in range(iterations):
        obs = rng.standard_normal((512, 6)).astype(np.float32)
        o = torch.as_tensor(obs)
        out = policy.act(o, generator=gen)
        reward = (out.actions.numpy() == planted(obs)).mean(axis=1)
        adv, ret = compute_gae(reward, value(o).detach().numpy(), np.zeros(512), np.ones(512, bool), 0.99, 0.95)
        batch = PPOBatch(out.log_prob, torch.as_tensor(adv), torch.as_tensor(ret), o)
        acts = out.actions
        results.append(update(policy, value, lambda idx: policy.evaluate(o[idx], acts[idx]), batch, gen))
    test = rng.standard_normal((2000, 6)).astype(np.float32)
    greedy = policy.act(torch.as_tensor(test), deterministic=True).actions.numpy()
    return (greedy == planted(test)).mean(axis=0), results


@pytest.mark.slow
def test_ppo_learns_a_multi_head_identity_task():
    cfg = PPOConfig(entropy_coef=0.001, minibatch=128, epochs=4)
    state = {}

    def update(policy, value, evaluate, batch, gen):
        if "opt" not in state:
            state["params"] = list(policy.parameters()) + list(value.parameters())
            state["opt"] = torch.optim.Adam(state["params"], lr=3e-3)
        return ppo_update(evaluate, value, state["opt"], state["params"], batch, cfg, gen)

    accuracy, _ = _identity_task(update)
    assert accuracy[0] > 0.9 and accuracy[1] > 0.85, accuracy


@pytest.mark.slow
def test_trpo_learns_a_multi_head_identity_task_within_its_kl_limit():
    ppo, cfg = PPOConfig(entropy_coef=0.001, epochs=2), TRPOConfig(max_kl=0.05)
    state = {}

    def update(policy, value, evaluate, batch, gen):
        state.setdefault("opt", torch.optim.Adam(value.parameters(), lr=3e-3))
        return trpo_update(evaluate, list(policy.parameters()), value, state["opt"], batch, ppo, cfg, gen)

    accuracy, stats = _identity_task(update)
    assert accuracy[0] > 0.85 and accuracy[1] > 0.8, accuracy
    assert max(s["kl"] for s in stats) <= cfg.max_kl                # every accepted step stayed inside the trust region
    assert np.mean([s["trpo_accepted"] for s in stats]) > 0.8


def test_masked_decisions_are_never_sampled_and_carry_no_probability():
    policy = DecisionPolicy(6, HEADS)
    obs = torch.randn(500, 6)
    masks = [torch.tensor([[True, False, True]] * 500), torch.tensor([[False, False, False, True]] * 500)]
    out = policy.act(obs, masks, generator=torch.Generator().manual_seed(1))
    assert set(out.actions[:, 0].tolist()) <= {0, 2} and set(out.actions[:, 1].tolist()) == {3}
    assert torch.allclose(out.log_prob[:, 1], torch.zeros(500))


def test_acting_gives_what_evaluating_the_same_actions_gives_to_the_last_bit():
    # act takes a fast path without distribution objects; evaluate (the training graph) goes through Categorical
    policy = DecisionPolicy(6, HEADS)
    obs = torch.randn(300, 6) * 3
    masks = [torch.rand(300, k) < 0.7 for k in HEADS]
    for m in masks:
        m[:, 0] = True
    for deterministic in (False, True):
        out = policy.act(obs, masks, deterministic=deterministic, generator=torch.Generator().manual_seed(2))
        with torch.no_grad():
            ref = policy.evaluate(obs, out.actions, masks)
        assert torch.equal(out.log_prob, ref.log_prob) and torch.equal(out.entropy, ref.entropy)


@pytest.mark.slow
def test_discriminator_loss_falls_on_a_fixed_batch():
    torch.manual_seed(0)
    disc = Discriminator(6, 2)
    opt = torch.optim.Adam(disc.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(512, 6)
    expert_u = torch.as_tensor(stand_in_planner(planted(obs.numpy())))
    policy_u = torch.rand(512, 2) * 2 - 1
    cfg = GAILConfig(epochs=1, minibatch=512)
    first = discriminator_update(disc, opt, obs, policy_u, obs, expert_u, cfg, gen)
    losses = [discriminator_update(disc, opt, obs, policy_u, obs, expert_u, cfg, gen)["disc_loss"] for _ in range(300)]
    last = discriminator_update(disc, opt, obs, policy_u, obs, expert_u, cfg, gen)
    assert last["disc_loss"] < 0.7 * first["disc_loss"]
    assert np.mean(losses[-50:]) < np.mean(losses[:50])
    assert last["disc_acc_policy"] > 0.7 and last["disc_acc_expert"] > 0.7
    assert last["disc_control_share"] > 0.7   # the same states on both sides: only the controls tell them apart
    u = torch.rand(512, 2) * 2 - 1
    for _ in range(300):   # other states on the two sides, the same controls: it keys on the state
        keyed = discriminator_update(disc, opt, obs + 1.0, u, obs - 1.0, u, cfg, gen)
    assert keyed["disc_control_share"] < 0.3


def _train_tiny_gail(seed, iterations):
    rng = np.random.default_rng(seed)
    expert_obs = rng.standard_normal((4000, 6)).astype(np.float32)
    expert_u = stand_in_planner(planted(expert_obs))
    cfg = LearnerConfig(ppo=PPOConfig(entropy_coef=0.003, lr=3e-3, epochs=4), gail=GAILConfig(lr=3e-3))
    learner = Learner(6, HEADS, cfg, seed=seed)
    learner.norm.update(expert_obs)
    curve = []
    for _ in range(iterations):
        obs = rng.standard_normal((512, 6)).astype(np.float32)
        actions, log_prob = learner.act(obs, [np.ones((512, k), bool) for k in HEADS])
        stats = learner.update(one_step_batch(obs, actions, log_prob, stand_in_planner(actions)),
                               expert_obs, expert_u, np.arange(len(expert_obs)))
        curve.append(stats["reward_mean"])
    return learner, curve, rng


@pytest.mark.slow
def test_gail_through_a_stand_in_planner_recovers_the_planted_decisions():
    learner, curve, rng = _train_tiny_gail(0, 100)
    held_out = rng.standard_normal((2000, 6)).astype(np.float32)
    greedy, _ = learner.act(held_out, [np.ones((2000, k), bool) for k in HEADS], deterministic=True)
    accuracy = (greedy == planted(held_out)).mean(axis=0)
    # chance is 1/3 and 1/4; the discriminator only ever saw controls
    assert accuracy[0] > 0.8 and accuracy[1] > 0.75, accuracy


def test_the_same_seed_gives_the_same_training_curve():
    _, a, _ = _train_tiny_gail(3, 4)
    _, b, _ = _train_tiny_gail(3, 4)
    _, c, _ = _train_tiny_gail(4, 4)
    assert a == b and a != c


def test_control_windows_stop_at_episode_starts():
    u = np.arange(10, dtype=np.float32).reshape(5, 2)
    w = control_windows(u, np.array([0, 3]), 2)
    assert w.shape == (5, 4)
    assert w[0].tolist() == [0, 0, 0, 1] and w[2].tolist() == [2, 3, 4, 5]
    assert w[3].tolist() == [0, 0, 6, 7]  # a new episode: nothing from the one before


def test_normaliser_matches_numpy_and_refuses_nan():
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.0, (1000, 4))
    norm = RunningNorm(4)
    for chunk in np.array_split(data, 7):
        norm.update(chunk)
    assert np.allclose(norm.mean, data.mean(0)) and np.allclose(norm.std, data.std(0, ddof=1), atol=1e-6)
    again = RunningNorm.from_state(norm.state_dict())
    assert np.array_equal(again(data[:5]), norm(data[:5]))
    with pytest.raises(ValueError, match="NaN"):
        norm.update(np.full((2, 4), np.nan))


def test_a_batch_with_nan_is_refused_with_the_field_named():
    obs = np.zeros((4, 6), np.float32)
    obs[2, 1] = np.nan
    with pytest.raises(ValueError, match="obs contains NaN"):
        one_step_batch(obs, np.zeros((4, 2), int), np.zeros((4, 2)), np.zeros((4, 2)))


def test_reaching_the_goal_bootstraps_while_crashes_end_the_return():
    from moddec.learner.algo import absorbing_steps
    from moddec.learner.gail import GAILConfig

    n = 4
    obs = np.zeros((n, 6), np.float32)
    batch = Batch(obs, np.zeros((n, 3), np.int64), np.zeros((n, 3), np.float32), np.zeros((n, 2), np.float32),
                  np.array([0]), np.ones(n, bool), np.array([True, True, False, True]),
                  ["success", "collision", "", "stall"], obs.copy())
    assert absorbing_steps(batch, GAILConfig()).tolist() == [False, True, False, True]
    assert absorbing_steps(batch, GAILConfig(bootstrap_success=False)).tolist() == [True, True, False, True]
