"""Checkpoints: everything needed to act (policy + normaliser) and to resume (value, discriminator,
optimisers, RNG states, step counts), with versions and the dataset hash, written atomically.

No pickle of arbitrary objects: tensors go through ``torch.save`` with ``weights_only`` loading,
and everything else is plain data (numbers, strings, lists, dicts).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
from pathlib import Path

import torch

from moddec.common.models.normalizer import RunningNorm
from moddec.common.stack.observation import LAYOUT_VERSION
from moddec.learner.algo import Learner, LearnerConfig

CHECKPOINT_FORMAT, CHECKPOINT_VERSION = "moddec-checkpoint", 1
HEADER = b"MODDEC-CHECKPOINT sha256="
"""A checkpoint file is this header, the payload's sha256 in hex, a newline, then the payload
(``torch.save`` output): any damaged byte is detected before torch sees it."""


class CheckpointError(ValueError):
    pass


def _config_dict(cfg: LearnerConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(d: dict) -> LearnerConfig:
    from moddec.common.models.networks import NetConfig
    from moddec.learner.gail import GAILConfig
    from moddec.learner.ppo import PPOConfig

    net = NetConfig(**{**d["net"], "hidden": tuple(d["net"]["hidden"])})
    from moddec.learner.trpo import TRPOConfig

    return LearnerConfig(algo=d["algo"], net=net, ppo=PPOConfig(**d["ppo"]), gail=GAILConfig(**d["gail"]),
                         optimizer=d.get("optimizer", "ppo"), trpo=TRPOConfig(**d.get("trpo", {})))


def save_checkpoint(path: Path, learner: Learner, extra: dict) -> Path:
    """Write ``path`` atomically (temporary file, fsync, rename); refuses non-finite weights so a
    diverged run never leaves a poisoned checkpoint behind."""
    for name, module in (("policy", learner.policy), ("value", learner.value), ("discriminator", learner.disc)):
        for pname, p in module.state_dict().items():
            if not torch.isfinite(p).all():
                raise CheckpointError(f"refusing to save: {name}.{pname} contains NaN or infinity")
    state = {
        "format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "layout_version": LAYOUT_VERSION,
        "obs_size": learner.obs_size, "head_sizes": list(learner.head_sizes), "config": _config_dict(learner.cfg),
        "policy": learner.policy.state_dict(), "value": learner.value.state_dict(), "discriminator": learner.disc.state_dict(),
        "pv_optimizer": learner.pv_opt.state_dict(), "d_optimizer": learner.d_opt.state_dict(),
        "normalizer": learner.norm.state_dict(), "torch_rng": learner.generator.get_state(),
        "updates": learner.updates, "extra": json.loads(json.dumps(extra)),
    }
    buf = io.BytesIO()
    torch.save(state, buf)
    data = buf.getvalue()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(HEADER + hashlib.sha256(data).hexdigest().encode() + b"\n" + data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as e:  # a full disk: the previous checkpoint stays as it was
        tmp.unlink(missing_ok=True)
        raise CheckpointError(f"cannot write checkpoint {path} ({e}); the previous one is unchanged") from None
    return path


def load_checkpoint(path: Path, expected_layout: str = LAYOUT_VERSION) -> tuple[Learner, dict]:
    """The learner as saved and the trainer's extra state; a clear error for anything else."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    raw = path.read_bytes()
    if not raw.startswith(HEADER):
        raise CheckpointError(f"{path}: not a moddec checkpoint (no checkpoint header)")
    digest, _, data = raw[len(HEADER):].partition(b"\n")
    if hashlib.sha256(data).hexdigest().encode() != digest:
        raise CheckpointError(f"{path}: checksum mismatch (corrupt, truncated or modified)")
    try:
        state = torch.load(io.BytesIO(data), weights_only=True)
    except Exception as e:  # torch raises many types for a damaged file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a moddec checkpoint")
    if state.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {state.get('format_version')}, this moddec reads {CHECKPOINT_VERSION}")
    if state["layout_version"] != expected_layout:
        raise CheckpointError(f"{path}: trained on observation layout version {state['layout_version']!r}, "
                              f"but this moddec uses version {expected_layout!r}")
    learner = Learner(state["obs_size"], tuple(state["head_sizes"]), config_from_dict(state["config"]))
    learner.policy.load_state_dict(state["policy"])
    learner.value.load_state_dict(state["value"])
    learner.disc.load_state_dict(state["discriminator"])
    learner.pv_opt.load_state_dict(state["pv_optimizer"])
    learner.d_opt.load_state_dict(state["d_optimizer"])
    learner.norm = RunningNorm.from_state(state["normalizer"])
    learner.generator.set_state(state["torch_rng"])
    learner.updates = state["updates"]
    return learner, state["extra"]
