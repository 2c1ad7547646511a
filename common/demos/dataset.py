"""A dataset is a folder of episode MCAP files (``<label>/ep_<seed>.mcap``) with ``index.json``:
which sub-environments, how many episodes, how they were collected, and a content hash over every
file, so that a checkpoint can say exactly which demonstrations it learned from.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from moddec.common.demos.format import Episode, moddec_version, read_episode
from moddec.common.recording.mcap_file import RecordingError
from moddec.common.stack.observation import LAYOUT_VERSION

INDEX = "index.json"
DATASET_FORMAT, DATASET_VERSION = "moddec-dataset", 1


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def content_hash(variants: dict) -> str:
    lines = sorted(f"{label}/{f['name']}:{f['sha256']}" for label, v in variants.items() for f in v["files"])
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def write_index(out_dir: Path, configs, results: list[dict], protocol: dict, previous: dict | None = None) -> dict:
    """The dataset's index over ``results``; ``previous`` (variants of an index collected the same
    way) keeps the sub-environments this collection did not touch."""
    by_label = {c.label: c for c in configs}
    variants = {k: v for k, v in (previous or {}).items() if k not in {r["label"] for r in results}}
    for r in results:
        cfg = by_label[r["label"]]
        files = [{"name": k["file"], "seed": k["seed"], "ticks": k["ticks"],
                  "sha256": file_sha256(out_dir / r["label"] / k["file"])} for k in r["kept"]]
        variants[r["label"]] = {"scenario": cfg.name, "speed": cfg.speed, "episodes": len(files),
                                "attempted": r["attempted"], "rejected_by_reason": r["rejected_by_reason"],
                                "rejected": r["rejected"], "files": files}
    index = {"format": DATASET_FORMAT, "format_version": DATASET_VERSION, "layout_version": LAYOUT_VERSION,
             "moddec_version": moddec_version(), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
             "protocol": protocol, "variants": variants, "content_hash": content_hash(variants)}
    tmp = out_dir / (INDEX + ".tmp")
    tmp.write_text(json.dumps(index, indent=1))
    os.replace(tmp, out_dir / INDEX)
    return index


@dataclass
class DemoArrays:
    """Every step of the chosen episodes, concatenated; ``episode_start[i]`` is where episode i begins."""

    obs: np.ndarray
    control: np.ndarray
    speed: np.ndarray
    episode_start: np.ndarray
    labels: list[str]


class Dataset:
    """Opens a dataset folder; refuses one of another format or observation layout, naming both."""

    def __init__(self, root: Path, expected_layout: str = LAYOUT_VERSION) -> None:
        self.root = Path(root)
        path = self.root / INDEX
        if not path.is_file():
            raise RecordingError(f"{self.root}: not a moddec dataset (no {INDEX}); build one with `moddec demos collect`")
        try:
            self.index = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise RecordingError(f"{path}: corrupt index ({e})") from None
        if self.index.get("format") != DATASET_FORMAT or self.index.get("format_version") != DATASET_VERSION:
            raise RecordingError(f"{path}: not a {DATASET_FORMAT} v{DATASET_VERSION} index "
                                 f"(format {self.index.get('format')!r} v{self.index.get('format_version')!r})")
        if self.index.get("layout_version") != expected_layout:
            raise RecordingError(f"{self.root}: dataset recorded with observation layout version "
                                 f"{self.index.get('layout_version')!r}, but this moddec uses version {expected_layout!r}; "
                                 "re-collect it (`moddec demos collect`)")
        self.expected_layout = expected_layout

    @property
    def labels(self) -> list[str]:
        return list(self.index["variants"])

    @property
    def content_hash(self) -> str:
        return self.index["content_hash"]

    def files(self, labels: list[str] | None = None) -> list[Path]:
        out = []
        for label in labels or self.labels:
            if label not in self.index["variants"]:
                raise KeyError(f"{self.root}: no sub-environment {label!r}; it has {', '.join(self.labels)}")
            out += [self.root / label / f["name"] for f in self.index["variants"][label]["files"]]
        return out

    def verify(self) -> None:
        """Every indexed file present with the recorded hash."""
        for label, v in self.index["variants"].items():
            for f in v["files"]:
                path = self.root / label / f["name"]
                if not path.is_file():
                    raise RecordingError(f"{path}: listed in the index but missing")
                if file_sha256(path) != f["sha256"]:
                    raise RecordingError(f"{path}: content differs from the index (modified or corrupt)")
        if content_hash(self.index["variants"]) != self.content_hash:
            raise RecordingError(f"{self.root / INDEX}: content hash does not match its file list")

    def episodes(self, labels: list[str] | None = None, oracle: bool = False):
        for path in self.files(labels):
            yield read_episode(path, oracle=oracle, expected_layout=self.expected_layout)

    def arrays(self, labels: list[str] | None = None) -> DemoArrays:
        eps: list[Episode] = list(self.episodes(labels))
        if not eps:
            raise RecordingError(f"{self.root}: no episodes for {labels or 'any sub-environment'}")
        starts = np.cumsum([0] + [len(e) for e in eps[:-1]])
        return DemoArrays(np.concatenate([e.obs for e in eps]), np.concatenate([e.control for e in eps]).astype(np.float32),
                          np.concatenate([e.speed for e in eps]), starts, [e.label for e in eps])
