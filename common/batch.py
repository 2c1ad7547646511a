"""Experience as the learner consumes it: a batch of steps cut into segments. Collectors in the
trainer and remote actors produce it; the learner's update reads it; the wire format carries it."""

from __future__ import annotations

from dataclasses import InitVar, dataclass

import numpy as np


@dataclass
class Batch:
    """Steps from one or more episode segments, in order."""

    obs: np.ndarray            # (T, obs)
    actions: np.ndarray        # (T, heads) int for LBM, (T, 2) float for E2E
    log_prob: np.ndarray       # (T, heads) for LBM, (T, 2) for E2E: per component, at collection
    controls: np.ndarray       # (T, 2) what the car received
    segment_start: np.ndarray  # indices where a segment (an episode or a piece of one) begins
    dones: np.ndarray          # (T,) the step ended its segment
    terminated: np.ndarray     # (T,) ... and the episode ended for real (no bootstrap)
    reasons: list[str]         # (T,) termination reason at terminated steps, "" elsewhere
    final_obs: np.ndarray      # (T, obs) the observation after the step, used where done & ~terminated
    masks: list[np.ndarray] | None = None  # per head (T, size) bool, LBM only
    decided: np.ndarray | None = None      # (T,) bool, LBM with a hold period: a decision was sampled here
    finite: InitVar[bool] = False          # the caller has checked obs, log_prob, controls, final_obs finite

    def __post_init__(self, finite: bool = False) -> None:
        t = len(self.obs)
        for name in ("actions", "log_prob", "controls", "dones", "terminated", "final_obs"):
            if len(getattr(self, name)) != t:
                raise ValueError(f"batch field {name} has {len(getattr(self, name))} rows, obs has {t}")
        if self.decided is not None and len(self.decided) != t:
            raise ValueError(f"batch field decided has {len(self.decided)} rows, obs has {t}")
        for name in () if finite else ("obs", "log_prob", "controls", "final_obs"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"batch field {name} contains NaN or infinity")


def concat_batches(batches: list[Batch]) -> Batch:
    """One batch from several collectors' segments (each keeps its own segment boundaries)."""
    offset, starts = 0, []
    for b in batches:
        starts.append(b.segment_start + offset)
        offset += len(b.obs)
    masks = None
    if batches[0].masks is not None:
        masks = [np.concatenate([b.masks[k] for b in batches]) for k in range(len(batches[0].masks))]
    return Batch(np.concatenate([b.obs for b in batches]), np.concatenate([b.actions for b in batches]),
                 np.concatenate([b.log_prob for b in batches]), np.concatenate([b.controls for b in batches]),
                 np.concatenate(starts), np.concatenate([b.dones for b in batches]),
                 np.concatenate([b.terminated for b in batches]), [r for b in batches for r in b.reasons],
                 np.concatenate([b.final_obs for b in batches]), masks,
                 _concat_decided(batches), finite=True)   # each piece was checked finite when it was made


def _concat_decided(batches: list[Batch]) -> np.ndarray | None:
    """Decision ticks of the whole batch: a piece without them (no hold period) decided at every step."""
    if all(b.decided is None for b in batches):
        return None
    return np.concatenate([b.decided if b.decided is not None else np.ones(len(b.obs), bool) for b in batches])
