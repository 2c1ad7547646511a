"""Learning components on tasks small enough to have a known answer: PPO on a multi-head identity
task, a discriminator on a fixed batch, GAIL through a stand-in planner recovering planted
decisions, GAE with termination versus truncation, and reproducibility."""

import numpy as np
import pytest
import torch

from moddec.common.algorithms import ALGORITHMS, LBM
from moddec.common.models.acting import ActingPolicy, module_params
from moddec.common.models.mlp import NetConfig, mlp_forward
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


def acting(policy, algorithm=LBM, seed: int = 0, net: NetConfig = NetConfig()) -> ActingPolicy:
    """The numpy acting path on a torch policy's live parameters, with an identity normaliser."""
    heads = getattr(policy, "head_sizes", ())
    return ActingPolicy(algorithm, module_params(policy), heads, net, RunningNorm(policy.obs_size, clip=1e9, eps=0.0),
                        seed=seed)


def _identity_task(update, iterations: int = 40, seed: int = 0):
    """Train a two-head policy to name which planted class each observation belongs to, with
    ``update(policy, value, evaluate, batch, generator)`` as the policy step; greedy held-out accuracy per head."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    policy, value = DecisionPolicy(6, HEADS), ValueNet(6)
    gen = torch.Generator().manual_seed(seed)
    actor = acting(policy, seed=seed)
    results = []
    for _ in range(iterations):
        obs = rng.standard_normal((512, 6)).astype(np.float32)
        o = torch.as_tensor(obs)
        actor.params = module_params(policy)   # TRPO's step replaces the parameters' storage
        actions, log_prob = actor.act(obs)
        reward = (actions == planted(obs)).mean(axis=1)
        adv, ret = compute_gae(reward, value(o).detach().numpy(), np.zeros(512), np.ones(512, bool), 0.99, 0.95)
        batch = PPOBatch(torch.as_tensor(log_prob), torch.as_tensor(adv), torch.as_tensor(ret), o)
        acts = torch.as_tensor(actions)
        results.append(update(policy, value, lambda idx: policy.evaluate(o[idx], acts[idx]), batch, gen))
    test = rng.standard_normal((2000, 6)).astype(np.float32)
    actor.params = module_params(policy)
    greedy, _ = actor.act(test, deterministic=True)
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
    actor = acting(DecisionPolicy(6, HEADS), seed=1)
    obs = np.random.default_rng(0).standard_normal((500, 6)) * 5
    masks = [np.array([[True, False, True]] * 500), np.array([[False, False, False, True]] * 500)]
    actions, log_prob = actor.act(obs, masks)
    assert set(actions[:, 0].tolist()) == {0, 2} and set(actions[:, 1].tolist()) == {3}
    assert np.all(log_prob[:, 1] == 0.0)


def test_a_decision_policy_acts_in_numpy_with_the_log_probabilities_torch_evaluates():
    torch.manual_seed(0)
    policy = DecisionPolicy(6, HEADS)
    with torch.no_grad():   # logits far from uniform, so that a wrong sign or head would show
        for p in policy.parameters():
            p.mul_(40.0)
    obs = np.random.default_rng(3).standard_normal((300, 6)).astype(np.float32) * 3
    masks = [np.random.default_rng(4).random((300, k)) < 0.7 for k in HEADS]
    for m in masks:
        m[:, 0] = True
    for deterministic in (False, True):
        actions, log_prob = acting(policy, seed=2).act(obs, masks, deterministic)
        with torch.no_grad():
            ref = policy.evaluate(torch.as_tensor(obs), torch.as_tensor(actions), [torch.as_tensor(m) for m in masks])
        # torch's float32 log-softmax of logits in the hundreds is good to about 1e-5 of them (the
        # numpy path works in float64); a wrong sign or head would be off by tens
        assert np.allclose(log_prob, ref.log_prob.numpy(), atol=2e-3, rtol=1e-5)
        if deterministic:   # the most likely class of every head
            for k in range(len(HEADS)):
                lg = np.where(masks[k], policy.net(torch.as_tensor(obs)).detach().numpy()[:, sum(HEADS[:k]):sum(HEADS[:k + 1])], -np.inf)
                assert np.array_equal(actions[:, k], lg.argmax(axis=1))


def test_sampled_decisions_follow_the_policys_probabilities():
    policy = DecisionPolicy(6, HEADS)
    with torch.no_grad():
        for p in policy.parameters():
            p.mul_(20.0)
    obs = np.tile(np.random.default_rng(5).standard_normal((1, 6)).astype(np.float32), (40_000, 1))
    actions, _ = acting(policy, seed=6).act(obs)
    with torch.no_grad():
        logits = torch.split(policy.net(torch.as_tensor(obs[:1])), HEADS, dim=-1)
    for k, lg in enumerate(logits):
        p = torch.softmax(lg[0].double(), dim=-1).numpy()
        freq = np.bincount(actions[:, k], minlength=HEADS[k]) / len(actions)
        assert np.all(np.abs(freq - p) < 4 * np.sqrt(p * (1 - p) / len(actions)) + 1e-9), (freq, p)


def test_a_control_policy_acts_in_numpy_with_the_log_densities_torch_evaluates():
    e2e = ALGORITHMS["e2e"]
    policy = e2e.make_policy(6, (), NetConfig())
    obs = np.random.default_rng(7).standard_normal((20_000, 6)).astype(np.float32)
    actions, log_prob = acting(policy, e2e, seed=8).act(obs)
    with torch.no_grad():
        ref = policy.evaluate(torch.as_tensor(obs), torch.as_tensor(actions))
        mean = policy.distribution(torch.as_tensor(obs)).mean.numpy()
    assert actions.dtype == np.float32 and np.allclose(log_prob, ref.log_prob.numpy(), atol=1e-5)
    assert np.allclose((actions - mean).std(axis=0), np.exp(-0.7), rtol=0.03)   # the initial log-std
    greedy, _ = acting(policy, e2e).act(obs, deterministic=True)
    assert np.allclose(greedy, mean, atol=1e-6)


@pytest.mark.parametrize("net", [NetConfig(), NetConfig(hidden=(16, 8, 4), activation="tanh")])
@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_the_numpy_layout_is_the_torch_networks_layout(algo, net):
    algorithm = ALGORITHMS[algo]
    policy = algorithm.make_policy(9, (3, 4, 6), net)
    assert algorithm.param_shapes(9, (3, 4, 6), net) == {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    x = np.random.default_rng(9).standard_normal((5, 9)).astype(np.float32)
    with torch.no_grad():
        assert np.allclose(mlp_forward(module_params(policy), x, net), policy.net(torch.as_tensor(x)).numpy(), atol=1e-6)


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
    # i.i.d. states: there is no stretch of road for a replay of past batches to spread D over, and
    # stale batches of a policy that changes this fast only slow D down (at 8: 0.80 / 0.65 accuracy)
    cfg = LearnerConfig(ppo=PPOConfig(entropy_coef=0.003, lr=3e-3, epochs=4), gail=GAILConfig(lr=3e-3, policy_replay=1))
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


def test_the_learner_acts_with_its_current_parameters_after_in_place_and_replacing_updates():
    from torch.nn.utils import parameters_to_vector, vector_to_parameters

    learner = Learner(6, HEADS, LearnerConfig(optimizer="trpo"))
    obs = np.random.default_rng(10).standard_normal((64, 6))
    before = learner.act(obs, deterministic=True)[1]
    vector_to_parameters(parameters_to_vector(learner.policy.parameters()) * 30.0, learner.policy.parameters())
    replaced = learner.act(obs, deterministic=True)[1]   # TRPO's step: new storage for every parameter
    assert not np.allclose(before, replaced)
    assert np.array_equal(replaced, learner.snapshot().act(obs, deterministic=True)[1])
    with torch.no_grad():                                 # an optimiser's step: in place
        for p in learner.policy.parameters():
            p.mul_(0.5)
    assert np.array_equal(learner.act(obs, deterministic=True)[1], learner.snapshot().act(obs, deterministic=True)[1])


def _tiny_learner(gail: GAILConfig, seed: int = 0):
    rng = np.random.default_rng(seed)
    expert_obs = rng.standard_normal((2000, 6)).astype(np.float32)
    expert_u = stand_in_planner(planted(expert_obs))
    learner = Learner(6, HEADS, LearnerConfig(ppo=PPOConfig(epochs=1), gail=gail), seed=seed)

    def update(shift: float = 0.0) -> dict:
        obs = (rng.standard_normal((256, 6)) + shift).astype(np.float32)
        actions, log_prob = learner.act(obs, [np.ones((256, k), bool) for k in HEADS])
        return learner.update(one_step_batch(obs, actions, log_prob, stand_in_planner(actions)),
                              expert_obs, expert_u, np.arange(len(expert_obs)))
    return learner, update


def test_the_discriminator_draws_its_policy_samples_from_the_last_batches_and_a_checkpoint_keeps_them(tmp_path):
    from moddec.learner.checkpoint import load_checkpoint, save_checkpoint

    learner, update = _tiny_learner(GAILConfig(policy_replay=3))
    for shift in (10.0, 20.0, 30.0, 40.0):   # each batch on its own stretch of "road"
        update(shift)
    assert len(learner.policy_replay) == 3
    assert [round(float(o.mean())) for o, _ in learner.policy_replay] == [20, 30, 40]   # the oldest dropped
    saved = save_checkpoint(tmp_path / "c.pt", learner, {})
    again, _ = load_checkpoint(saved)
    assert [np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
            for a, b in zip(again.policy_replay, learner.policy_replay)] == [True] * 3
    fresh, update_fresh = _tiny_learner(GAILConfig(policy_replay=1))
    update_fresh()
    assert len(fresh.policy_replay) == 0                        # this update's batch only: nothing kept
    with pytest.raises(ValueError, match="policy_replay"):
        GAILConfig(policy_replay=0)


def test_the_state_baseline_rewards_only_what_the_control_adds_to_the_state(tmp_path):
    from moddec.learner.checkpoint import load_checkpoint, save_checkpoint
    from moddec.learner.gail import discriminator_rewards

    learner, update = _tiny_learner(GAILConfig(state_baseline=True))
    stats = update()
    assert {"disc_s_loss", "disc_s_acc_policy", "disc_s_acc_expert"} <= set(stats) and "disc_s_control_share" not in stats
    obs, u = torch.randn(64, 6), torch.rand(64, 2) * 2 - 1
    with torch.no_grad():   # a D that ignores the control and judges the state as D_s does: no reward at all
        first_d, first_s = learner.disc.net[0], learner.disc_s.net[0]
        first_d.weight[:, :6] = first_s.weight
        first_d.weight[:, 6:] = 0.0
        first_d.bias[:] = first_s.bias
        for a, b in zip(list(learner.disc.net.parameters())[2:], list(learner.disc_s.net.parameters())[2:]):
            a.copy_(b)
    assert torch.allclose(discriminator_rewards(learner.disc, obs, u, 10.0, learner.disc_s), torch.zeros(64), atol=1e-6)
    without = discriminator_rewards(learner.disc, obs, u, 10.0)
    assert (without > 0).all()                                  # the plain reward still pays for the state
    again, _ = load_checkpoint(save_checkpoint(tmp_path / "c.pt", learner, {}))
    assert torch.equal(again.disc_s.net[0].weight, learner.disc_s.net[0].weight)


def test_the_reward_control_share_tells_a_reward_of_the_state_from_one_of_the_control():
    from moddec.learner.gail import reward_control_share

    obs, u = torch.randn(256, 6), torch.rand(256, 2) * 2 - 1
    disc = Discriminator(6, 2)
    with torch.no_grad():
        first = disc.net[0]
        first.weight[:, 6:] = 0.0                       # a D of the state alone
        assert reward_control_share(disc, obs, u, 10.0) < 1e-9
        first.weight[:, 6:] = torch.randn_like(first.weight[:, 6:])
        first.weight[:, :6] = 0.0                       # a D of the control alone
        assert reward_control_share(disc, obs, u, 10.0) > 0.8


def test_the_discriminator_sees_only_the_parts_of_the_state_it_is_given(tmp_path):
    from moddec.common.stack.observation import LAYOUT
    from moddec.learner.checkpoint import load_checkpoint, save_checkpoint
    from moddec.learner.gail import disc_columns

    cols = disc_columns(("ego", "vehicles"), LAYOUT.size)
    size = {b: LAYOUT.slice(b).stop - LAYOUT.slice(b).start for b in ("vehicles", "ego")}
    assert [LAYOUT.names[c].split(".")[0] for c in cols] == ["vehicles"] * size["vehicles"] + ["ego"] * size["ego"]
    assert disc_columns((), LAYOUT.size) is None
    assert LAYOUT.names[disc_columns(("route", "ego.speed"), LAYOUT.size)[0]] == "ego.speed"
    with pytest.raises(ValueError, match="no block or element lane"):
        disc_columns(("lane",), LAYOUT.size)
    with pytest.raises(ValueError, match="observation layout"):
        Learner(6, HEADS, LearnerConfig(gail=GAILConfig(disc_inputs=("ego",))))
    learner = Learner(LAYOUT.size, HEADS, LearnerConfig(gail=GAILConfig(disc_inputs=("vehicles", "ego", "route"))))
    kept = ("vehicles", "ego", "route")
    assert learner.disc.obs_size == sum(LAYOUT.slice(b).stop - LAYOUT.slice(b).start for b in kept)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((64, LAYOUT.size)).astype(np.float32)
    actions, log_prob = learner.act(obs, [np.ones((64, k), bool) for k in HEADS])
    batch = one_step_batch(obs, actions, log_prob, stand_in_planner(actions))
    before = learner.rewards(batch)
    changed = obs.copy()
    changed[:, LAYOUT.slice("lanes")] += 5.0              # the lanes it does not see change nothing
    assert np.array_equal(learner.rewards(one_step_batch(changed, actions, log_prob, batch.controls)), before)
    again, _ = load_checkpoint(save_checkpoint(tmp_path / "c.pt", learner, {}))
    assert again.cfg.gail.disc_inputs == ("vehicles", "ego", "route")
    assert np.array_equal(again.rewards(batch), before)


def test_a_batch_several_times_the_usual_size_costs_about_one_usual_update():
    """A distributed learner taking many actors' steps at once: PPO passes over them epochs / scale
    times (at least once), in the usual minibatches until the scale passes the epochs; the
    discriminator's replay keeps the usual batches' worth of steps."""
    rng = np.random.default_rng(5)
    expert_obs = rng.standard_normal((2000, 6)).astype(np.float32)
    expert_u = stand_in_planner(planted(expert_obs))
    learner = Learner(6, HEADS, LearnerConfig(ppo=PPOConfig(epochs=4, minibatch=128, target_kl=None),
                                              gail=GAILConfig(policy_replay=8)), seed=0)

    def update(n: int, scale: int) -> dict:
        obs = rng.standard_normal((n, 6)).astype(np.float32)
        actions, log_prob = learner.act(obs, [np.ones((n, k), bool) for k in HEADS])
        return learner.update(one_step_batch(obs, actions, log_prob, stand_in_planner(actions)),
                              expert_obs, expert_u, np.arange(len(expert_obs)), scale=scale)

    usual = update(256, 1)                       # 4 epochs of 2 minibatches
    assert usual["minibatch_steps"] == 8
    for _ in range(8):
        update(256, 1)
    assert [len(o) for o, _ in learner.policy_replay] == [256] * 8
    twice = update(512, 2)                       # 2 epochs of 4: the same steps, the same samples passed
    assert twice["minibatch_steps"] == 8
    assert sum(len(o) for o, _ in learner.policy_replay) <= 8 * 256
    eight = update(2048, 8)                      # once over them, in minibatches of 256
    assert eight["minibatch_steps"] == 8
    assert [len(o) for o, _ in learner.policy_replay] == [2048]   # the newest 8 usual batches' worth
    for k, v in eight.items():
        assert not isinstance(v, float) or np.isfinite(v), k
