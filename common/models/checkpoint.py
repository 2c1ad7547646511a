"""The checkpoint file: its format (header, checksum, ``torch.save`` payload of plain data and
tensors), written atomically and read with every check, and the acting policy a checkpoint holds.

Reading a policy to drive with needs nothing of learning (no value net, discriminator or
optimisers), so it lives here where evaluation can use it; the learner's checkpoints
(``moddec.learner.checkpoint``) write and read the full training state through the same file
functions. Torch is imported only to read or write the payload (an acting policy is numpy). No
pickle of arbitrary objects: tensors go through ``torch.save`` with ``weights_only``
loading, and everything else is plain data (numbers, strings, lists, dicts).
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path

from moddec.common.algorithms import get_algorithm
from moddec.common.models.acting import ActingPolicy
from moddec.common.models.mlp import NetConfig
from moddec.common.models.normalizer import RunningNorm
from moddec.common.stack.observation import LAYOUT_VERSION

CHECKPOINT_FORMAT, CHECKPOINT_VERSION = "moddec-checkpoint", 1
HEADER = b"MODDEC-CHECKPOINT sha256="
"""A checkpoint file is this header, the payload's sha256 in hex, a newline, then the payload
(``torch.save`` output): any damaged byte is detected before torch sees it."""


class CheckpointError(ValueError):
    pass


class CheckpointWriteError(CheckpointError, OSError):
    """The disk refused the checkpoint (full, read-only): an OSError, so a caller may wait and retry."""


def net_config_from_dict(d: dict) -> NetConfig:
    return NetConfig(**{**d, "hidden": tuple(d["hidden"])})


def write_checkpoint_file(path: Path, state: dict) -> Path:
    """Write ``state`` to ``path`` atomically (temporary file, fsync, rename)."""
    state = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "layout_version": LAYOUT_VERSION,
             **state}
    import torch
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
        raise CheckpointWriteError(f"cannot write checkpoint {path} ({e}); the previous one is unchanged") from None
    return path


def read_checkpoint_file(path: Path, expected_layout: str = LAYOUT_VERSION) -> dict:
    """The state a checkpoint file holds, after checking header, checksum, format and observation
    layout; a clear CheckpointError for anything else."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    raw = path.read_bytes()
    if not raw.startswith(HEADER):
        raise CheckpointError(f"{path}: not a moddec checkpoint (no checkpoint header)")
    digest, _, data = raw[len(HEADER):].partition(b"\n")
    if hashlib.sha256(data).hexdigest().encode() != digest:
        raise CheckpointError(f"{path}: checksum mismatch (corrupt, truncated or modified)")
    import torch
    try:
        state = torch.load(io.BytesIO(data), weights_only=True)
    except Exception as e:  # torch raises many types for a damaged file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a moddec checkpoint")
    if state.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {state.get('format_version')}, "
                              f"this moddec reads {CHECKPOINT_VERSION}")
    if state["layout_version"] != expected_layout:
        raise CheckpointError(f"{path}: trained on observation layout version {state['layout_version']!r}, "
                              f"but this moddec uses version {expected_layout!r}")
    return state


def load_policy(path: Path, seed: int = 0) -> tuple[ActingPolicy, dict]:
    """The acting policy a checkpoint holds (its algorithm, policy weights and normaliser) and the
    trainer's extra state (e.g. ``hold``)."""
    state = read_checkpoint_file(path)
    cfg = state["config"]
    algorithm = get_algorithm(cfg["algo"])
    params = {k: v.numpy() for k, v in state["policy"].items()}
    try:
        policy = ActingPolicy(algorithm, params, tuple(state["head_sizes"]), net_config_from_dict(cfg["net"]),
                              RunningNorm.from_state(state["normalizer"]), seed=seed)
    except ValueError as e:
        raise CheckpointError(f"{path}: {e}") from None
    return policy, state["extra"]
