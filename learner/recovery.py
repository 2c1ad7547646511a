"""Planted-decision recovery: how often a trained LBM policy takes the decision the oracle expert
drove with, on states it did not train on (the oracle's channel, which training never reads)."""

from __future__ import annotations

import numpy as np

from moddec.common.demos.dataset import Dataset
from moddec.learner.algo import Learner

HEADS = ("lateral", "distance", "speed")


def decision_agreement(learner: Learner, dataset: Dataset, labels: list[str] | None = None) -> dict:
    """Per head: agreement of the greedy policy with the planted decisions, the agreement a
    constant guess of the most frequent planted class would get (the floor to beat), and the
    recall of every planted class with their mean (balanced agreement: a constant guess scores
    1 / classes planted, however rare the other classes are)."""
    if not learner.algorithm.acts_through_stack:
        raise ValueError(f"decision recovery needs a policy that takes decisions, this one is {learner.algorithm.name}")
    obs, planted, masks = [], [], [[], [], []]
    for ep in dataset.episodes(labels, oracle=True):
        obs.append(ep.obs)
        planted.append(ep.oracle)
        for k in range(3):
            masks[k].append(ep.oracle_masks[k])
    obs, planted = np.concatenate(obs), np.concatenate(planted)
    masks = [np.concatenate(m) for m in masks]
    greedy, _ = learner.act(obs, masks, deterministic=True)
    out = {"states": int(len(obs))}
    for k, name in enumerate(HEADS):
        counts = np.bincount(planted[:, k], minlength=learner.head_sizes[k])
        recall = [float((greedy[planted[:, k] == c, k] == c).mean()) if counts[c] else None for c in range(len(counts))]
        present = [r for r in recall if r is not None]
        out[name] = {"agreement": float((greedy[:, k] == planted[:, k]).mean()),
                     "recall_per_class": recall, "balanced_agreement": float(np.mean(present)),
                     "majority_baseline": float(counts.max() / counts.sum()),
                     "planted_distribution": (counts / counts.sum()).round(4).tolist()}
    return out
