"""The GAIL reward a trained LBM's discriminator pays per tick while the car stands (speed below
0.5 m/s) and while it moves: on the demonstrations it was trained against and on the policy's own
episodes (sampling, as trained), which tells whether waiting at a line pays more than driving.

    .venv/bin/python docs/driving/standing_reward.py CHECKPOINT DATASET SUB_ENV EPISODES [FIRST_SEED]

CHECKPOINT: a trained LBM run's checkpoint.pt (it holds the discriminator and the normaliser);
DATASET: the demonstration dataset it was trained on; the policy's episodes use seeds FIRST_SEED
(default 1000, development seeds) onwards.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from moddec.common.collector import PolicyAgent
from moddec.common.demos.dataset import Dataset
from moddec.common.models.checkpoint import load_policy
from moddec.common.scenarios import get_scenario
from moddec.common.sim.episode import run_episode
from moddec.common.sim.scene import Scene
from moddec.common.stack.modular import stack_driver
from moddec.common.stack.rollout import StackDriver
from moddec.learner.checkpoint import load_checkpoint
from moddec.learner.gail import control_windows, discriminator_rewards

STANDING = 0.5  # m/s


def rewards(learner, obs: np.ndarray, controls: np.ndarray, starts: np.ndarray) -> np.ndarray:
    o = torch.as_tensor(learner.norm(obs), dtype=torch.float32)
    u = torch.as_tensor(control_windows(controls, starts, learner.cfg.gail.window), dtype=torch.float32)
    return discriminator_rewards(learner.disc, learner._d(o), u, learner.cfg.gail.reward_clip, learner.disc_s).numpy()


def line(who: str, r: np.ndarray, standing: np.ndarray) -> str:
    return (f"{who}: {len(r)} ticks, {standing.mean():.1%} standing; reward per tick standing "
            f"{r[standing].mean():.3f}, moving {r[~standing].mean():.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("dataset")
    ap.add_argument("sub_env")
    ap.add_argument("episodes", type=int)
    ap.add_argument("first_seed", type=int, nargs="?", default=1000)
    args = ap.parse_args()
    learner, _ = load_checkpoint(args.checkpoint)
    ds = Dataset(args.dataset)
    for label in ds.labels:
        a = ds.arrays([label])
        print(line(f"demonstrations {label}", rewards(learner, a.obs, a.control, a.episode_start), a.speed < STANDING))

    policy, extra = load_policy(args.checkpoint)
    driver = stack_driver(extra.get("safety_masks", True), bool(extra.get("junction_safety", False)))
    agent = PolicyAgent(policy, deterministic=False, waits=driver.space.waits)
    scene = Scene(get_scenario(args.sub_env), visuals=False)
    all_r, all_s = [], []
    try:
        for seed in range(args.first_seed, args.first_seed + args.episodes):
            policy.reseed(seed)
            stack = StackDriver(agent, driver, hold=extra.get("hold", 1), commit=int(extra.get("commit", 0)), record=True)
            obs, controls, speeds = [], [], []

            def on_tick(sc, stack=stack, obs=obs, controls=controls, speeds=speeds):
                if stack.last is not None:   # after a tick: what was observed and done, and the speed it led to
                    obs.append(stack.last.obs)
                    controls.append(stack.last.control)
                    speeds.append(sc.state.speed)

            m, _ = run_episode(scene, stack, seed, on_tick)
            r = rewards(learner, np.array(obs), np.array(controls, dtype=np.float32), np.array([0]))
            s = np.array(speeds) < STANDING
            print(f"  seed {seed}: {m.reason} in {m.time_taken:.1f} s, {s.mean():.0%} standing, reward standing "
                  f"{r[s].mean() if s.any() else float('nan'):.3f}, moving {r[~s].mean():.3f}")
            all_r.append(r)
            all_s.append(s)
    finally:
        scene.close()
    print(line(f"policy {args.sub_env}", np.concatenate(all_r), np.concatenate(all_s)))


if __name__ == "__main__":
    main()
