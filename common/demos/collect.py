"""The paper's collection protocol: drive many seeded episodes, reject those with a collision, a
rule violation or no success, keep the requested number, and say why each rejected one was rejected.

Episode i of a sub-environment uses seed ``seed + i``. Work is split into blocks of consecutive
seeds that run in worker processes. A sub-environment gets a new block only while its accepted
episodes, with those still running counted at the acceptance rate seen so far, fall short of
``keep``, and blocks shrink towards the end so that the workers finish together instead of one
running a surplus block alone. The kept ones are always the first ``keep`` successes in seed order,
so the dataset does not depend on the number of workers.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass
from pathlib import Path

from moddec.common.demos.dataset import Dataset, write_index
from moddec.common.demos.drivers import ControlDriver, make_driver
from moddec.common.demos.format import EpisodeRecorder
from moddec.common.recording.mcap_file import RecordingError
from moddec.common.scenarios import ScenarioConfig
from moddec.common.sim.episode import EpisodeLoop, EpisodeObserver, SceneCallback
from moddec.common.sim.outcome import EpisodeMetrics
from moddec.common.sim.scene import Scene
from moddec.common.stack.observation import LocalMapObserver
from moddec.common.workers import process_pool

BLOCK = 10  # seeds per worker task at most


@dataclass(frozen=True)
class CollectConfig:
    episodes: int = 1000   # at most this many attempts per sub-environment
    keep: int = 100        # accepted episodes wanted per sub-environment
    seed: int = 0
    driver: str = "expert"
    workers: int = 1

    def __post_init__(self) -> None:
        if self.keep < 1 or self.episodes < self.keep:
            raise ValueError(f"need 1 <= keep <= episodes, got keep={self.keep}, episodes={self.episodes}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")

    def protocol(self) -> dict:
        """How the dataset was collected (its index keeps it; datasets collected alike can be extended)."""
        return {"driver": self.driver, "seed": self.seed, "episodes": self.episodes, "keep": self.keep}


def rejection(metrics: EpisodeMetrics) -> str | None:
    """Why an episode is not a demonstration (None: it is one)."""
    if metrics.success:
        return None
    if metrics.collision:
        return "collision"
    if metrics.reason in ("timeout", "stall"):
        return f"no success ({metrics.reason})"
    return f"rule violation ({metrics.reason})"


def episode_name(seed: int) -> str:
    return f"ep_{seed:06d}.mcap"


class DemoRecorder(EpisodeObserver):
    """Writes the episode of ``driver`` to ``path`` (an ``EpisodeRecorder``, opened at the reset
    when the vehicle drawn and the driver's episode description are known): every tick's
    observation and control, with the state they are applied in, and the oracle's decision."""

    def __init__(self, driver: ControlDriver, path: Path) -> None:
        self.driver, self.path = driver, path
        self.rec: EpisodeRecorder | None = None

    def on_reset(self, scene: Scene, seed: int | None) -> None:
        cfg = scene.config
        meta = {"scenario": cfg.name, "label": cfg.label, "seed": str(seed), "driver": self.driver.kind,
                "vehicle": scene.ego.model.name, **self.driver.describe()}
        self.rec = EpisodeRecorder(self.path, scene, meta, oracle=self.driver.kind == "oracle")

    def on_control(self, scene: Scene, index: int, obs, control) -> None:
        self.rec.step(index, obs, control, decision=self.driver.decision)


def record_episode(scene: Scene, driver: ControlDriver, seed: int, path: Path, keep_only_success: bool = True,
                   observer: LocalMapObserver | None = None, on_tick=None) -> tuple[EpisodeMetrics, Path | None]:
    """Drive and record one episode; the file is kept (under ``path``) unless it is rejected.
    ``on_tick(scene)`` is called after every tick."""
    recorder = DemoRecorder(driver, path)
    observers: list[EpisodeObserver] = [recorder] + ([SceneCallback(on_tick, at_reset=False)] if on_tick else [])
    loop = EpisodeLoop(scene, driver, observers, observation=observer or LocalMapObserver())
    try:
        metrics = loop.run(seed)
    except BaseException:
        if recorder.rec is not None:
            recorder.rec.abandon()  # what was recorded stays in the .partial file
        raise
    kept = recorder.rec.finish(metrics, keep=not keep_only_success or rejection(metrics) is None)
    return metrics, kept


def collect_block(scenario: ScenarioConfig, driver_kind: str, seeds: tuple[int, ...], out_dir: str) -> list[dict]:
    """One worker task: the given seeds of one sub-environment, recorded and filtered."""
    label = scenario.label
    scene = Scene(scenario, visuals=False)
    driver = make_driver(driver_kind)
    rows = []
    try:
        for seed in seeds:
            metrics, kept = record_episode(scene, driver, seed, Path(out_dir) / label / episode_name(seed))
            rows.append({"seed": seed, "rejected": rejection(metrics), "file": kept.name if kept else None,
                         "ticks": metrics.ticks, "metrics": metrics.as_dict()})
    finally:
        scene.close()
    return rows


@dataclass
class _Variant:
    config: ScenarioConfig
    rows: list[dict]
    issued: int = 0        # seeds handed to workers so far (seed + 0 ... seed + issued - 1)
    pending: int = 0       # of them, still running
    accepted: int = 0

    def next_block(self, cfg: CollectConfig) -> tuple[int, ...] | None:
        """The next seeds to run, or None while what is accepted and running should already be enough."""
        rate = self.accepted / len(self.rows) if self.rows else 1.0
        short = cfg.keep - self.accepted - self.pending * rate   # accepted episodes still to find
        left = cfg.episodes - self.issued
        if short <= 1e-9 or left <= 0:
            return None
        wanted = math.ceil(short / max(rate, 1.0 / BLOCK))          # attempts that should find them
        size = min(BLOCK, left, max(1, math.ceil(wanted / cfg.workers)))
        block = tuple(range(cfg.seed + self.issued, cfg.seed + self.issued + size))
        self.issued += size
        self.pending += size
        return block

    def absorb(self, rows: list[dict]) -> int:
        """A finished block's rows; how many of them were accepted."""
        self.rows.extend(rows)
        self.pending -= len(rows)
        new = sum(r["rejected"] is None for r in rows)
        self.accepted += new
        return new


def _settle(v: _Variant, keep: int, out_dir: Path) -> dict:
    """Keep the first ``keep`` accepted episodes in seed order; delete surplus files; the
    protocol's view of the run (attempts and rejections up to the last kept seed)."""
    rows = sorted(v.rows, key=lambda r: r["seed"])
    kept, considered = [], []
    for r in rows:
        if len(kept) < keep:
            considered.append(r)
            if r["rejected"] is None:
                kept.append(r)
        elif r["file"]:
            (out_dir / v.config.label / r["file"]).unlink(missing_ok=True)
    reasons = Counter(r["rejected"] for r in considered if r["rejected"])
    return {"label": v.config.label, "attempted": len(considered), "kept": kept,
            "rejected": [{"seed": r["seed"], "reason": r["rejected"]} for r in considered if r["rejected"]],
            "rejected_by_reason": dict(sorted(reasons.items()))}


def collect(variants: list[ScenarioConfig], out_dir: Path, cfg: CollectConfig, progress=None) -> dict:
    """Collect every sub-environment into ``out_dir/<label>/`` and write ``out_dir/index.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state = [_Variant(v, []) for v in variants]
    t0 = time.perf_counter()

    def next_task() -> tuple[_Variant, tuple[int, ...]] | None:
        for v in state:
            if (block := v.next_block(cfg)) is not None:
                return v, block
        return None

    def absorb(v: _Variant, rows: list[dict]) -> None:
        new = v.absorb(rows)
        if progress is not None:
            progress.update(min(new, max(0, cfg.keep - (v.accepted - new))))
            progress.set_postfix_str(f"{v.config.label} {v.accepted}/{len(v.rows)} accepted")

    if cfg.workers <= 1:
        while (task := next_task()) is not None:
            v, block = task
            absorb(v, collect_block(v.config, cfg.driver, block, str(out_dir)))
    else:
        with process_pool(cfg.workers) as pool:
            running: dict[Future, _Variant] = {}
            while True:
                # keep every worker busy with the blocks the sub-environments still need
                while len(running) < cfg.workers and (task := next_task()) is not None:
                    v, block = task
                    running[pool.submit(collect_block, v.config, cfg.driver, block, str(out_dir))] = v
                if not running:
                    break
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in done:
                    absorb(running.pop(fut), fut.result())
    results = [_settle(v, cfg.keep, out_dir) for v in state]
    protocol = cfg.protocol()
    index = write_index(out_dir, variants, results, protocol, previous=_same_protocol_variants(out_dir, protocol))
    index["wall_s"] = time.perf_counter() - t0
    (out_dir / "collect_report.json").write_text(json.dumps({"wall_s": index["wall_s"], "variants": results}, indent=1))
    return index


def _same_protocol_variants(out_dir: Path, protocol: dict) -> dict:
    """The sub-environments of a dataset already at ``out_dir`` collected the same way, intact; a
    new collection adds to them instead of dropping them from the index."""
    try:
        ds = Dataset(out_dir)
        if ds.index.get("protocol") != protocol:
            return {}
        ds.verify()
        return ds.index["variants"]
    except RecordingError:
        return {}


def ensure_dataset(variants: list[ScenarioConfig], root: Path, cfg: CollectConfig, progress=None):
    """The dataset at ``root`` if it already holds these sub-environments, collected the same way
    with this observation layout; otherwise collect it first (a cache for jobs that need demos)."""
    root = Path(root)
    have = set(_same_protocol_variants(root, cfg.protocol()))  # missing, other layout, modified: nothing to keep
    missing = [v for v in variants if v.label not in have]
    if missing:
        collect(missing, root, cfg, progress=progress)
    return Dataset(root)
