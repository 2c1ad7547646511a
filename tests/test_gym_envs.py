"""The registered gymnasium environments (moddec/<Name>-v0 decisions, moddec/<Name>Controls-v0
controls), against real PyBullet: the API checker, masks, rewards, outcomes and reproducibility."""

import math
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env

from moddec.common import gym_envs
from moddec.common.gym_envs import ENV_IDS, env_id, nearest_allowed_decision
from moddec.common.scenarios import SCENARIOS, get_scenario
from moddec.common.sim.outcome import Termination
from moddec.common.stack.decision import DecisionMasks, DecisionSpace
from moddec.common.stack.observation import LAYOUT, SLOT_DISTANCES

ALL_IDS = [i for pair in ENV_IDS.values() for i in pair]
# The observation Box is honestly unbounded (positions, speeds); the checker warns about that and nothing else.
UNBOUNDED = ("observation space minimum value is -infinity", "observation space maximum value is infinity")
SPEED = LAYOUT.index("ego.speed")


def short(name: str, seconds: float):
    """The scenario with a shorter time limit, so episodes end within a test's budget."""
    return get_scenario(name).model_copy(update={"time_limit": seconds})


def masked_random(env, rng: np.random.Generator) -> np.ndarray:
    """A decision drawn uniformly among the allowed choices of each head."""
    masks = env.unwrapped.decision_masks()
    return np.array([rng.choice(np.flatnonzero(m)) for m in masks.heads()], dtype=np.int64)


def lane_keeper(obs: np.ndarray, cruise: float = 20 / 3.6) -> np.ndarray:
    """Drive from the observation alone: pursue the ego lane's centre a second ahead, stop for a car ahead."""
    lanes = LAYOUT.view(obs, "lanes")
    speed = float(obs[SPEED])
    k = int(np.argmin(np.abs(SLOT_DISTANCES - max(6.0, 1.2 * speed))))
    x, y = (lanes[0, k, :2] + lanes[1, k, :2]) / 2  # ego_left and ego_right
    veh = LAYOUT.view(obs, "vehicles")
    ahead = (veh[:, 0] > 0) & (veh[:, 1] > 0) & (veh[:, 1] < 25) & (np.abs(veh[:, 2]) < 2.5)
    target = 0.0 if ahead.any() else cruise
    return np.array([np.clip(1.5 * math.atan2(y, x), -1, 1), np.clip(0.5 * (target - speed), -1, 1)], np.float32)


def check_outcome(info, reward_sum, terminated, truncated):
    """The episode ended with a valid outcome, flagged the gymnasium way, and the return adds up."""
    term = Termination(info["termination"])
    assert truncated == (term is Termination.TIMEOUT) and terminated == (term is not Termination.TIMEOUT)
    assert info["is_success"] == (term is Termination.SUCCESS)
    bonus = 1.0 if term is Termination.SUCCESS else (-1.0 if term.is_failure else 0.0)
    assert reward_sum == pytest.approx(info["route_completion"] + bonus, abs=1e-6)
    assert info["metrics"]["reason"] == term.value
    return term


def test_every_scenario_registered_in_both_flavours():
    assert set(ENV_IDS) == set(SCENARIOS)
    assert ENV_IDS["crossroad_merge"] == ("moddec/CrossroadMerge-v0", "moddec/CrossroadMergeControls-v0")
    assert env_id("empty_town_b", controls=True) == "moddec/EmptyTownBControls-v0"
    assert gym_envs.register_envs() == ALL_IDS  # idempotent
    for i in ALL_IDS:
        assert i in gym.registry
    with pytest.raises(KeyError, match="valid:"):
        env_id("nowhere")


def test_spaces():
    env = gym.make("moddec/Overtake-v0")
    try:
        assert isinstance(env.action_space, gym.spaces.MultiDiscrete)
        assert tuple(env.action_space.nvec) == DecisionSpace().sizes == (3, 4, 6)   # five speeds and follow
        assert env.observation_space.shape == (LAYOUT.size,) and env.observation_space.dtype == np.float32
        _, info = env.reset(seed=0)
        masks = info["action_masks"]
        assert masks.dtype == bool and masks.shape == (13,)
        per_head = env.unwrapped.decision_masks()
        assert np.array_equal(masks, np.concatenate(per_head.heads()))
        assert np.array_equal(env.get_wrapper_attr("action_masks")(), masks)  # how MaskablePPO reads it
    finally:
        env.close()
    env = gym.make("moddec/OvertakeControls-v0")
    try:
        assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        assert env.observation_space.shape == (LAYOUT.size,)
    finally:
        env.close()


@pytest.mark.parametrize("id_", ALL_IDS)
def test_gymnasium_env_checker_passes(id_):
    env = gym.make(id_)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped, skip_render_check=True)  # the render path is checked once, below
        unexpected = [str(w.message) for w in caught if not any(u in str(w.message) for u in UNBOUNDED)]
        assert not unexpected
    finally:
        env.close()


@pytest.mark.filterwarnings("ignore:.*observation space m.*infinity")
def test_rgb_array_render_and_close():
    env = gym.make("moddec/RoundaboutMerge-v0", speed=35, render_mode="rgb_array")
    client = env.unwrapped.scene.client
    try:
        check_env(env.unwrapped)  # with the render checks, which make the env again per render mode
        env.reset(seed=1)
        frame = env.render()
        assert frame.shape == (320, 320, 3) and frame.dtype == np.uint8 and frame.std() > 1.0
    finally:
        env.close()
    assert not p.getConnectionInfo(physicsClientId=client)["isConnected"]
    env.close()  # a second close is harmless


def test_speed_selects_the_sub_environment():
    env = gym.make("moddec/CrossroadMerge-v0", speed=25)
    try:
        assert env.unwrapped.config.speed == 25.0 and env.unwrapped.config.label == "crossroad_merge@25"
    finally:
        env.close()
    env = gym.make("moddec/CrossroadMergeControls-v0")  # no speed: the scenario's default
    try:
        assert env.unwrapped.config.speed == SCENARIOS["crossroad_merge"].speed
    finally:
        env.close()
    with pytest.raises(ValueError, match=r"speed 30.0 km/h is not a sub-environment; valid: \[21.0, 25.0\]"):
        gym.make("moddec/CrossroadMerge-v0", speed=30)
    with pytest.raises(ValueError, match="has no speed sub-environments"):
        gym.make("moddec/EmptyTownControls-v0", speed=25)
    with pytest.raises(ValueError, match="number of km/h"):
        gym.make("moddec/RoundaboutMerge-v0", speed="fast")


def test_an_unseen_speed_is_drivable_but_no_sub_environment():
    """Crossroad Merge at 15 km/h (the paper's unseen speed): a scene drives it, with the zombies at
    about 15 km/h, but no list of sub-environments (demonstrations, training, Table 1) holds it."""
    from moddec.common.scenarios import ScenarioConfig, all_variants, expand_scenarios, get_scenario
    from moddec.common.sim.scene import Scene
    cfg = get_scenario("crossroad_merge@15")
    assert cfg.speed == 15.0 and cfg.label == "crossroad_merge@15"
    assert "crossroad_merge@15" not in {c.label for c in all_variants()}
    assert [c.label for c in expand_scenarios(["crossroad_merge"])] == ["crossroad_merge@21", "crossroad_merge@25"]
    scene = Scene(cfg, visuals=False)
    try:
        scene.reset(0)
        targets = scene.traffic.v_target[scene.traffic.active] * 3.6
        assert len(targets) and np.all(np.abs(targets - 15.0) < 6.0), targets
    finally:
        scene.close()
    with pytest.raises(ValueError, match=r"valid: \[21.0, 25.0\], or unseen \(evaluation only\): \[15.0\]"):
        get_scenario("crossroad_merge@16")
    with pytest.raises(ValueError, match="must not be sub-environments"):
        ScenarioConfig(name="x", title="x", map="crossroad", speed_envs=(21.0,), unseen_speeds=(21.0,))
    with pytest.raises(ValueError, match="need speed sub-environments"):
        ScenarioConfig(name="x", title="x", map="crossroad", unseen_speeds=(15.0,))
    with pytest.raises(ValueError, match="overtake has no speed sub-environments"):
        get_scenario("overtake@3")                  # its zombies keep their own speeds: no speed to select
    with pytest.raises(ValueError, match="needs speed sub-environments"):
        ScenarioConfig(name="x", title="x", map="crossroad", speed=3.0)
    from moddec.learner.trainer import TrainConfig
    with pytest.raises(ValueError, match="crossroad_merge@15 is an unseen speed, for evaluation only: nothing is trained"):
        TrainConfig(scenarios=("crossroad_merge@15",))


def test_masked_actions_are_replaced_or_refused():
    env = gym.make("moddec/SingleLaneFollowing-v0")  # one lane each way: no lane change is ever allowed
    strict = gym.make("moddec/SingleLaneFollowing-v0", masked_action="raise")
    try:
        _, info = env.reset(seed=0)
        assert not info["action_masks"][0] and not info["action_masks"][2]
        _, _, _, _, info = env.step([0, 2, 2])
        assert info["masked_action"] and info["decision"] == (1, 2, 2)
        _, _, _, _, info = env.step([1, 2, 2])
        assert not info["masked_action"] and info["decision"] == (1, 2, 2)
        strict.reset(seed=0)
        with pytest.raises(ValueError, match="lateral=0 is masked.*action_masks"):
            strict.step([0, 2, 2])
        for bad in ([3, 0, 0], [1, 0.5, 1], [1, np.nan, 1], [1, 1]):
            with pytest.raises(ValueError, match="three integers"):
                env.step(bad)
        with pytest.raises(ValueError):
            gym.make("moddec/Overtake-v0", masked_action="ignore")
    finally:
        env.close()
        strict.close()


def test_replacement_rule():
    space = DecisionSpace()  # speeds 0, 10, 20, 30, 40 km/h
    masks = DecisionMasks(np.array([False, True, True]), np.array([False, True, True, False]),
                          np.array([True, True, False, False, False]))
    assert nearest_allowed_decision(space, (0, 3, 4), masks) == (1, 2, 1)  # fastest allowed below 40
    assert nearest_allowed_decision(space, (2, 0, 1), masks) == (2, 1, 1)  # nothing below 10 m: the smallest above
    assert nearest_allowed_decision(space, (1, 1, 0), masks) == (1, 1, 0)  # allowed stays


def test_controls_refuse_bad_controls():
    env = gym.make("moddec/EmptyTownControls-v0")
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError):
            env.unwrapped.step([np.nan, 0.0])
        with pytest.raises(ValueError):
            env.unwrapped.step([0.0, 1.5])
    finally:
        env.close()


def _trajectory(env, seed: int, ticks: int, decisions: bool):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rows = [obs]
    rewards = []
    for _ in range(ticks):
        if decisions:
            action = masked_random(env, rng)
        else:
            action = np.clip(lane_keeper(obs) + rng.normal(0, 0.05, 2), -1, 1).astype(np.float32)
        obs, r, terminated, truncated, _ = env.step(action)
        rows.append(obs)
        rewards.append(r)
        if terminated or truncated:
            break
    return np.array(rows), np.array(rewards)


@pytest.mark.parametrize("decisions", [True, False], ids=["decisions", "controls"])
def test_same_seed_same_trajectory(decisions):
    env = gym.make(env_id("crossroad_turn_left", controls=not decisions), speed=42)  # continuous traffic
    try:
        a = _trajectory(env, 5, 80, decisions)
        other = _trajectory(env, 6, 40, decisions)  # an episode in between must not leak into the next
        b = _trajectory(env, 5, 80, decisions)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        assert not np.array_equal(a[0][:len(other[0])], other[0])
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_masked_random_agent_drives_every_scenario(name):
    env = gym.make(env_id(name), scenario=short(name, 6.0))
    rng = np.random.default_rng(0)
    try:
        obs, info = env.reset(seed=11)
        ret, episodes, steps = 0.0, [], 0
        while steps < 240:
            action = masked_random(env, rng)
            assert info["action_masks"][np.array([0, 3, 7]) + action].all()
            obs, r, terminated, truncated, info = env.step(action)
            steps += 1
            ret += r
            assert env.observation_space.contains(obs) and np.isfinite(obs).all() and math.isfinite(r)
            assert not info["masked_action"] and info["decision"] == tuple(action)
            if terminated or truncated:
                episodes.append(check_outcome(info, ret, terminated, truncated))
                obs, info = env.reset()
                ret = 0.0
        assert episodes  # a 6 s limit ends an episode within 120 ticks at the latest
    finally:
        env.close()


# Scenarios without traffic crossing the ego's lane: keeping the lane must not end in any failure.
LANE_ONLY = {"empty_town", "empty_town_b", "single_lane_following", "two_lane_following", "overtake"}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_scripted_lane_keeper_drives_every_scenario(name):
    env = gym.make(env_id(name, controls=True), scenario=short(name, 10.0))
    try:
        obs, info = env.reset(seed=3)
        ret, steps = 0.0, 0
        while True:
            obs, r, terminated, truncated, info = env.step(lane_keeper(obs))
            steps += 1
            ret += r
            assert np.isfinite(obs).all()
            if terminated or truncated:
                break
        term = check_outcome(info, ret, terminated, truncated)
        assert steps <= 200 and term in (Termination.TIMEOUT, Termination.SUCCESS, Termination.COLLISION)
        if name in LANE_ONLY:
            # the observation's lane lines are what it steers by: a wrong frame would leave the road
            # (20 m: behind a 15 km/h leader the keeper stops 25 m short of it)
            assert term is Termination.TIMEOUT and info["route_s"] - get_scenario(name).ego_start_s > 20.0
    finally:
        env.close()


@pytest.mark.slow
def test_gym_env_is_the_projects_stack():
    """The rule-based module driving through the gym env gives GENERATE-TRAJ's episode, control for
    control, and the goal pays the success reward."""
    from moddec.common.sim.scene import Scene
    from moddec.common.stack.rollout import generate_traj
    from moddec.common.stack.rule_based import RuleBasedAgent

    env = gym.make("moddec/CrossroadMerge-v0", speed=25)
    scene = Scene(get_scenario("crossroad_merge@25"), visuals=False)
    try:
        u = env.unwrapped
        obs, _ = env.reset(seed=4)
        agent = RuleBasedAgent()
        agent.reset(u.scene)
        controls, ret = [], 0.0
        while True:
            out = agent.act(obs, u.decision_masks(), u.scene)
            obs, r, terminated, truncated, info = env.step(out.decision)
            controls.append(u.scene.last_control)
            ret += r
            if terminated or truncated:
                break
        assert check_outcome(info, ret, terminated, truncated) is Termination.SUCCESS
        reference = generate_traj(scene, RuleBasedAgent(), 4)
        assert np.array_equal(np.array(controls, dtype=np.float32), reference.control)
    finally:
        env.close()
        scene.close()


def test_made_from_a_bare_gymnasium_import():
    """``module:id`` makes gymnasium import the registering module itself (gymnasium 1.x has no plugins)."""
    code = ("import sys, gymnasium\n"
            "assert not any(m.startswith('moddec') for m in sys.modules)\n"
            "env = gymnasium.make('moddec.common.gym_envs:moddec/CrossroadMerge-v0', speed=25)\n"
            "obs, info = env.reset(seed=0)\n"
            "from moddec.common.stack.observation import LAYOUT\n"
            "assert env.unwrapped.config.speed == 25.0 and obs.shape == (LAYOUT.size,)\n"
            "env.close()\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
