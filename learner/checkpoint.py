"""The learner's checkpoints: everything needed to act (policy + normaliser) and to resume (value,
discriminator, optimisers, RNG states, step counts), with versions and the dataset hash, in the
checkpoint file format of ``moddec.common.models.checkpoint`` (which also reads the acting policy
alone, for evaluation)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch

from moddec.common.models.checkpoint import (CheckpointError, net_config_from_dict, read_checkpoint_file,
                                             write_checkpoint_file)
from moddec.common.models.normalizer import RunningNorm
from moddec.common.stack.observation import LAYOUT_VERSION
from moddec.learner.algo import Learner, LearnerConfig
from moddec.learner.gail import GAILConfig
from moddec.learner.ppo import PPOConfig
from moddec.learner.trpo import TRPOConfig


def _config_dict(cfg: LearnerConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(d: dict) -> LearnerConfig:
    return LearnerConfig(algo=d["algo"], net=net_config_from_dict(d["net"]), ppo=PPOConfig(**d["ppo"]),
                         gail=GAILConfig(**d["gail"]), optimizer=d.get("optimizer", "ppo"),
                         trpo=TRPOConfig(**d.get("trpo", {})))


def save_checkpoint(path: Path, learner: Learner, extra: dict) -> Path:
    """Write ``path`` atomically; refuses non-finite weights so a diverged run never leaves a
    poisoned checkpoint behind."""
    modules = [("policy", learner.policy), ("value", learner.value), ("discriminator", learner.disc)]
    for name, module in modules + ([("state_discriminator", learner.disc_s)] if learner.disc_s is not None else []):
        for pname, p in module.state_dict().items():
            if not torch.isfinite(p).all():
                raise CheckpointError(f"refusing to save: {name}.{pname} contains NaN or infinity")
    return write_checkpoint_file(path, {
        "obs_size": learner.obs_size, "head_sizes": list(learner.head_sizes), "config": _config_dict(learner.cfg),
        "policy": learner.policy.state_dict(), "value": learner.value.state_dict(), "discriminator": learner.disc.state_dict(),
        "pv_optimizer": learner.pv_opt.state_dict(), "d_optimizer": learner.d_opt.state_dict(),
        "normalizer": learner.norm.state_dict(), "torch_rng": learner.generator.get_state(),
        "acting_rng": json.dumps(learner.acting.rng.bit_generator.state),
        "updates": learner.updates, "extra": json.loads(json.dumps(extra)),
        **({"state_discriminator": learner.disc_s.state_dict(), "ds_optimizer": learner.ds_opt.state_dict()}
           if learner.disc_s is not None else {}),
        **({"policy_replay": [[torch.from_numpy(o), torch.from_numpy(u)] for o, u in learner.policy_replay]}
           if learner.policy_replay else {}),
    })


def load_checkpoint(path: Path, expected_layout: str = LAYOUT_VERSION) -> tuple[Learner, dict]:
    """The learner as saved and the trainer's extra state; a clear error for anything else."""
    state = read_checkpoint_file(path, expected_layout)
    learner = Learner(state["obs_size"], tuple(state["head_sizes"]), config_from_dict(state["config"]))
    learner.policy.load_state_dict(state["policy"])
    learner.value.load_state_dict(state["value"])
    learner.disc.load_state_dict(state["discriminator"])
    learner.pv_opt.load_state_dict(state["pv_optimizer"])
    learner.d_opt.load_state_dict(state["d_optimizer"])
    learner.norm = RunningNorm.from_state(state["normalizer"])
    learner.generator.set_state(state["torch_rng"])
    if "acting_rng" in state:   # a checkpoint written without the acting stream starts a fresh one
        learner.acting.rng.bit_generator.state = json.loads(state["acting_rng"])
    learner.updates = state["updates"]
    if learner.disc_s is not None:
        learner.disc_s.load_state_dict(state["state_discriminator"])
        learner.ds_opt.load_state_dict(state["ds_optimizer"])
    learner.policy_replay.extend((o.numpy(), u.numpy()) for o, u in state.get("policy_replay", []))
    return learner, state["extra"]
