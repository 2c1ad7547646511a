"""The gymnasium environment and scenario configuration, against real PyBullet."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pydantic import ValidationError

from moddec.common.config import SimConfig, VehicleModel
from moddec.common.env import DrivingEnv, EgoObserver
from moddec.common.scenarios import SCENARIOS, ScenarioConfig, ZombieGroup, all_variants, get_scenario
from moddec.common.sim.autopilot import Autopilot


def rollout(env: DrivingEnv, seed: int, ticks: int):
    obs, info = env.reset(seed=seed)
    driver = Autopilot()
    poses, observations = [], [obs]
    for _ in range(ticks):
        obs, reward, terminated, truncated, info = env.step(driver.act(env.scene))
        st = env.scene.state
        xy, _ = env.scene.traffic.poses()
        poses.append(np.concatenate([[st.x, st.y, st.yaw, st.speed], xy[env.scene.traffic.active].ravel()]))
        observations.append(obs)
        if terminated or truncated:
            break
    return np.array(poses), np.array(observations), info


@pytest.fixture(scope="module")
def env():
    e = DrivingEnv("crossroad_merge@25", visuals=False)
    yield e
    e.close()


def test_same_seed_same_episode_and_different_seeds_differ(env):
    a, obs_a, _ = rollout(env, 7, 150)
    rollout(env, 3, 60)  # another episode in between must not leak into the next one
    b, obs_b, _ = rollout(env, 7, 150)
    assert a.shape == b.shape and np.array_equal(a, b) and np.array_equal(obs_a, obs_b)
    other = DrivingEnv("crossroad_merge@25", visuals=False)  # and in a separate client
    try:
        c, _, _ = rollout(other, 7, 150)
        d, _, _ = rollout(other, 8, 150)
    finally:
        other.close()
    assert np.array_equal(a, c)
    assert not (d.shape == a.shape and np.array_equal(a, d))


def test_gymnasium_api(env):
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert obs.shape == (len(EgoObserver.FIELDS),)
    assert info["seed"] == 1 and info["vehicle"]
    obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.2], dtype=np.float32))
    assert reward == 0.0 and not terminated and not truncated
    assert info["time"] == pytest.approx(0.05)


def test_episode_end_reports_termination_and_metrics():
    cfg = get_scenario("crossroad_merge@21").model_copy(update={"time_limit": 2.0})
    env = DrivingEnv(cfg, visuals=False)
    try:
        env.reset(seed=0)
        for _ in range(100):
            _, _, terminated, truncated, info = env.step([0.0, 0.3])
            if terminated or truncated:
                break
        assert truncated and not terminated
        assert info["termination"] == "timeout"
        m = info["metrics"]
        assert m["time_taken"] == pytest.approx(2.0) and m["ticks"] == 40
        assert m["scenario"] == "crossroad_merge@21" and m["zombie_speed"] == 21.0
        with pytest.raises(RuntimeError, match="already ended"):
            env.step([0.0, 0.0])
    finally:
        env.close()


def test_several_environments_in_one_process_are_independent():
    envs = [DrivingEnv(name, visuals=False) for name in ("overtake", "overtake", "roundabout_merge@21")]
    try:
        for e in envs:
            e.reset(seed=5)
        for _ in range(40):
            envs[0].step([0.0, 1.0])
            envs[1].step([0.0, -1.0])
            envs[2].step([0.0, 0.5])
        assert envs[0].scene.state.speed > envs[1].scene.state.speed + 3.0
        assert envs[0].scene.client != envs[1].scene.client
    finally:
        for e in envs:
            e.close()


def test_every_scenario_and_sub_environment_runs():
    for cfg in all_variants():
        env = DrivingEnv(cfg, visuals=False)
        try:
            env.reset(seed=0)
            for _ in range(20):
                _, _, terminated, truncated, info = env.step(Autopilot().act(env.scene))
                assert not terminated, (cfg.label, info)
        finally:
            env.close()


def test_render_returns_frames():
    env = DrivingEnv("overtake", render_mode="rgb_array", camera="birdseye")
    try:
        env.reset(seed=0)
        frame = env.render()
        assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
        assert frame.std() > 5  # not a blank image
    finally:
        env.close()


def test_unknown_scenario_lists_the_valid_ones():
    with pytest.raises(KeyError) as e:
        get_scenario("motorway_madness")
    for name in SCENARIOS:
        assert name in str(e.value)
    with pytest.raises(ValueError, match="not a sub-environment"):
        get_scenario("roundabout_merge@30")
    with pytest.raises(ValueError, match="bad sub-environment speed"):
        get_scenario("roundabout_merge@fast")


def test_invalid_configuration_names_the_field():
    with pytest.raises(ValidationError, match="time_limit"):
        SCENARIOS["overtake"].model_validate({**SCENARIOS["overtake"].model_dump(), "time_limit": -1})
    with pytest.raises(ValidationError, match="spacing"):
        ZombieGroup(path=("a",), spacing=0)
    with pytest.raises(ValidationError, match="physics_substeps"):
        SimConfig(physics_substeps=0)
    with pytest.raises(ValidationError, match="wheelbase"):
        VehicleModel(name="x", length=3.0, wheelbase=3.5)
    with pytest.raises(ValidationError, match="unexpected_field|Extra inputs"):
        ScenarioConfig(name="x", title="x", map="crossroad", unexpected_field=1)
    bad_map = SCENARIOS["overtake"].model_copy(update={"map": "atlantis"})
    with pytest.raises(KeyError, match="unknown map"):
        DrivingEnv(bad_map, visuals=False)
