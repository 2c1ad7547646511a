"""Running observation normalisation, shared by policy, value and discriminator.

One normaliser per run; its statistics travel with the weights and checkpoints so that actors and
learner always see the same inputs (the paper's released code normalised with ``x - mean / std``, an
operator-precedence slip, and never sent the statistics to its actors).
"""

from __future__ import annotations

import numpy as np


class RunningNorm:
    """Welford mean/variance over every observation seen; ``(x - mean) / std`` clipped to ±clip."""

    def __init__(self, size: int, clip: float = 10.0, eps: float = 1e-8) -> None:
        self.size, self.clip, self.eps = size, clip, eps
        self.count = 0
        self.mean = np.zeros(size, dtype=np.float64)
        self.m2 = np.zeros(size, dtype=np.float64)

    @property
    def std(self) -> np.ndarray:
        var = self.m2 / max(self.count - 1, 1) if self.count > 1 else np.ones(self.size)
        return np.sqrt(np.maximum(var, 0.0)) + self.eps

    def update(self, batch: np.ndarray) -> None:
        batch = np.asarray(batch, dtype=np.float64).reshape(-1, self.size)
        if not np.all(np.isfinite(batch)):
            raise ValueError("observation batch contains NaN or infinity; the normaliser refuses it")
        n = len(batch)
        if n == 0:
            return
        b_mean = batch.mean(axis=0)
        b_m2 = ((batch - b_mean) ** 2).sum(axis=0)
        total = self.count + n
        delta = b_mean - self.mean
        self.mean = self.mean + delta * n / total
        self.m2 = self.m2 + b_m2 + delta ** 2 * self.count * n / total
        self.count = total

    def __call__(self, x):
        """Normalise a numpy array or a torch tensor (same type out; torch is not imported for arrays)."""
        if type(x).__module__.startswith("torch"):
            import torch

            mean = torch.as_tensor(self.mean, dtype=x.dtype)
            std = torch.as_tensor(self.std, dtype=x.dtype)
            return torch.clamp((x - mean) / std, -self.clip, self.clip)
        key = (self.count, id(self.mean), id(self.m2))   # every change replaces the arrays or the count
        if getattr(self, "_key", None) != key:
            self._key, self._mean, self._std = key, self.mean.copy(), self.std
        y = (np.asarray(x, dtype=np.float64) - self._mean) / self._std
        return np.minimum(np.maximum(y, -self.clip), self.clip).astype(np.float32)

    def state_dict(self) -> dict:
        return {"size": self.size, "clip": self.clip, "count": self.count, "mean": self.mean.tolist(), "m2": self.m2.tolist()}

    @classmethod
    def from_state(cls, state: dict) -> "RunningNorm":
        norm = cls(int(state["size"]), float(state["clip"]))
        norm.count = int(state["count"])
        norm.mean = np.asarray(state["mean"], dtype=np.float64)
        norm.m2 = np.asarray(state["m2"], dtype=np.float64)
        if norm.mean.shape != (norm.size,) or norm.m2.shape != (norm.size,):
            raise ValueError(f"normaliser state has {norm.mean.shape} statistics for size {norm.size}")
        return norm
