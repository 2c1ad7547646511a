"""The single-process trainer (the paper's Algorithm 1), one readable loop.

Constructing a ``Trainer`` is cheap; ``prepare`` does the slow part, in explicit steps that report
their progress through a callback: load the demonstrations (collecting them on first use), build
the learner (or restore it from a checkpoint), infer the decisions behind the demonstrations and
warm-start the policy on them (algorithms that warm-start: LBM), start the environment copies.
``train`` prepares, then loops. Per iteration: every environment copy collects ``batch / envs``
steps with the current policy; the learner updates the discriminator and then the policy on
rewards from it; statistics go to CSV and TensorBoard; a checkpoint is written every ``checkpoint_every`` iterations and at the end.
Several scenarios (and speed sub-environments) can be mixed into one policy (distillation):
environment copy i drives scenario i mod len(scenarios), and the expert data mixes them all.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from moddec.common.algorithms import Algorithm, get_algorithm
from moddec.common.batch import Batch, concat_batches
from moddec.common.collector import Collector
from moddec.common.demos.collect import CollectConfig, ensure_dataset
from moddec.common.demos.dataset import Dataset
from moddec.common.demos.inference import InferenceConfig, InferredLabels, episode_count, infer_dataset
from moddec.common.evaluation import policy_runner
from moddec.common.scenarios import expand_scenarios, get_scenario, unseen_speed_problem
from moddec.common.sim.scene import Scene
from moddec.common.stack.decision import DecisionSpace
from moddec.common.stack.observation import LAYOUT
from moddec.common.stack.rollout import check_schedule
from moddec.learner.algo import Learner, LearnerConfig
from moddec.learner.checkpoint import load_checkpoint, save_checkpoint
from moddec.learner.gail import control_windows

log = logging.getLogger(__name__)


EVAL_KEYS = ("eval_success_rate", "eval_collision_rate", "eval_jerk")


@dataclass(frozen=True)
class TrainConfig:
    scenarios: tuple[str, ...] = ("single_lane_following",)
    algo: str = "lbm"              # a name in moddec.common.algorithms.ALGORITHMS (checkpoints keep it)
    steps: int = 20_480            # environment steps in total, 40 updates (0 with a warm start: the warm start alone,
                                   # no GAIL); LBM's held-out success on car following and the merge reaches the
                                   # expert's within the first 5,120 (docs/results.md, Sample efficiency)
    batch: int = 512               # steps per update (the paper's batch)
    envs: int = 2                  # environment copies in this process (0: experience comes from remote actors)
    safety_masks: bool = True      # LBM: RSS safety masks on the decisions (moddec's; False: the road's rules only,
                                   # as in the paper). Single-process training only
    junction_safety: bool = True   # LBM: the safety masks also yield at junctions to traffic with priority, stopping at
                                   # the line (DecisionSpace.junction_safety). Off: single-process training only
    hold: int = 1                  # LBM: a new decision every `hold` ticks (re-planned every tick); held ticks train
                                   # the value only, the policy learns from the ticks where it decided
    commit: int = 20               # LBM: a decision holds until done or void (its goal driven, another car ahead, a
                                   # junction entered or left, masked), this many ticks at most (0: no commitment)
    seed: int = 0
    dataset: str | None = None     # an existing dataset; None: the one in demos_dir, collected on first use
    demos_dir: str = "outputs/demos/expert"
    demo_keep: int = 30            # demonstrations per sub-environment when building the dataset (the paper and the
                                   # results suite: 100); the warm start infers decisions from the first infer.max_episodes
    demo_attempts: int = 1000
    bc_epochs: int = 50
    warm_start: int = 20           # LBM: epochs of pre-training on decisions inferred from the demonstrations (0: none)
    bc_warm_start: int = 0         # E2E: epochs of behaviour cloning of the controls before GAIL, on the same
                                   # demonstrations (the baseline with LBM's advantage of a warm start; 0: none)
    infer: InferenceConfig = field(default_factory=InferenceConfig)  # which demonstration steps get labelled, how
    anchor: float = 1.0            # LBM with warm start: weight of the inferred decisions' likelihood after each
                                   # update (behaviour cloning as a regulariser; 0: none) ...
    anchor_halflife: int = 25      # ... halved every this many updates ...
    anchor_floor: float = 1.0      # ... down to this fraction of it (1: it stays). Faded to 1/16 a car-following
                                   # policy drifted into time-outs, and with a floor of 0.25 still drove slow
    checkpoint_every: int = 10
    eval_every: int = 0            # updates between held-out evaluations (0: none); they cost simulation time
    eval_episodes: int = 5         # per sub-environment, seeds eval_seed, eval_seed + 1, ... (the same each time)
    eval_seed: int = 1_000_000     # far from training seeds (seed * 7919 + copy + episode * 1_000_003 ...)
    out: str = "outputs/train/run"
    learner: LearnerConfig = field(default_factory=LearnerConfig)

    @property
    def algorithm(self) -> type[Algorithm]:
        return get_algorithm(self.algo)

    @property
    def uses_inferred_decisions(self) -> bool:
        """The run warm-starts on decisions inferred from the demonstrations (and anchors to them)."""
        return self.algorithm.warm_starts and self.warm_start > 0

    def summary(self) -> dict:
        """What defines the run (config.json; ``moddec compare`` reuses a finished run whose summary matches)."""
        warm = self.algorithm.warm_starts
        return {"scenarios": list(self.scenarios), "algo": self.algo, "steps": self.steps, "batch": self.batch,
                "envs": self.envs, "seed": self.seed, "hold": self.hold, "commit": self.commit,
                "warm_start": self.warm_start if warm else 0,
                "dataset": self.dataset or self.demos_dir, "eval_every": self.eval_every,
                "eval_episodes": self.eval_episodes, "window": self.learner.gail.window,
                "grad_penalty": self.learner.gail.grad_penalty, "optimizer": self.learner.optimizer,
                "anchor": self.anchor if warm else 0.0, "anchor_halflife": self.anchor_halflife,
                "anchor_floor": self.anchor_floor if warm else 0.0,
                **({"bc_warm_start": self.bc_warm_start} if self.bc_warm_start else {}),
                **({} if self.safety_masks else {"safety_masks": False}),
                "disc_replay": self.learner.gail.policy_replay,
                **({"state_baseline": True} if self.learner.gail.state_baseline else {}),
                **({"disc_inputs": list(self.learner.gail.disc_inputs)} if self.learner.gail.disc_inputs else {}),
                **({"junction_safety": True} if self.junction_safety and self.safety_masks else {})}

    def anchor_weight(self, iteration: int) -> float:
        """The anchor's weight after ``iteration`` updates: halving, but never below the floor."""
        return self.anchor * max(self.anchor_floor, 0.5 ** (iteration / self.anchor_halflife))

    def __post_init__(self) -> None:
        get_algorithm(self.algo)  # an unknown name fails here, listing the valid ones
        if self.envs and self.batch % self.envs:
            raise ValueError(f"batch ({self.batch}) must be a multiple of envs ({self.envs})")
        if self.bc_warm_start < 0:
            raise ValueError(f"bc_warm_start must be >= 0 epochs, got {self.bc_warm_start}")
        if self.bc_warm_start and (self.algorithm.acts_through_stack or not self.algorithm.has_rollouts):
            raise ValueError(f"bc_warm_start is E2E's warm start (behaviour cloning before GAIL); {self.algo} "
                             f"{'warm-starts with --warm-start' if self.algorithm.acts_through_stack else 'is behaviour cloning'}")
        if self.warm_start < 0 or self.anchor < 0 or self.anchor_halflife < 1:
            raise ValueError(f"warm_start ({self.warm_start}) and anchor ({self.anchor}) must be >= 0, "
                             f"anchor_halflife ({self.anchor_halflife}) >= 1")
        if not 0.0 <= self.anchor_floor <= 1.0:
            raise ValueError(f"anchor_floor must be a fraction in [0, 1] of the anchor's weight, got {self.anchor_floor}")
        check_schedule(self.hold, self.commit)
        if self.steps < self.batch and not (self.steps == 0 and self.uses_inferred_decisions):
            raise ValueError(f"steps ({self.steps}) must be at least one batch ({self.batch}), or 0 for the warm "
                             "start alone (no GAIL; LBM with --warm-start > 0)")
        try:
            configs = [get_scenario(name) for name in self.scenarios]
        except KeyError as e:   # an unknown name: the message lists the valid ones
            raise ValueError(str(e).strip('"')) from None
        if (problem := unseen_speed_problem(configs, "trained")) is not None:
            raise ValueError(problem)


def sample_efficiency(metrics_csv: Path, target: float, key: str = "eval_success_rate") -> int | None:
    """Environment steps at the first held-out evaluation that reached ``target`` (None: never)."""
    with open(metrics_csv) as fh:
        for row in csv.DictReader(fh):
            v = row.get(key)
            if v not in (None, "") and math.isfinite(float(v)) and float(v) >= target - 1e-9:
                return int(row["env_steps"])
    return None


def check_dataset(cfg: TrainConfig) -> Dataset | None:
    """The given dataset (``cfg.dataset``), checked cheaply (its index only) for what the run needs:
    a clear error at start-up, before any connection or collection; None when the run collects its own."""
    if not cfg.dataset:
        return None
    root = Path(cfg.dataset)
    if not root.exists():
        raise ValueError(f"dataset {root} does not exist; collect one with `moddec demos collect --out {root}`, "
                         "or leave out --dataset to collect demonstrations on first use")
    ds = Dataset(root)
    missing = [v.label for v in expand_scenarios(cfg.scenarios) if v.label not in ds.labels]
    if missing:
        raise ValueError(f"dataset {root} has no demonstrations for {', '.join(missing)} (it has {', '.join(ds.labels)})")
    return ds


def load_expert(cfg: TrainConfig, progress=None) -> Dataset:
    """The run's demonstrations: its ``--dataset``, or those in ``demos_dir``, collected there first
    where missing; ``progress`` True shows a bar of its own (log lines when not on a terminal)."""
    if progress is True:
        from moddec.common.progress import progress as bar
        with bar(total=cfg.demo_keep * len(expand_scenarios(cfg.scenarios)), desc="demonstrations", unit="episode") as b:
            return load_expert(cfg, progress=b)
    variants = expand_scenarios(cfg.scenarios)
    if cfg.dataset:
        return check_dataset(cfg)
    return ensure_dataset(variants, Path(cfg.demos_dir),
                          CollectConfig(episodes=cfg.demo_attempts, keep=cfg.demo_keep, workers=2), progress=progress)


def inferred_decisions(cfg: TrainConfig, dataset: Dataset, progress=None) -> InferredLabels:
    """The warm start's labels for this run's sub-environments, inferred once and then read from
    the dataset's cache; ``progress`` (anything with ``update(n)``) counts the episodes."""
    return infer_dataset(dataset, [v.label for v in expand_scenarios(cfg.scenarios)], cfg.infer, progress=progress)


def inference_episodes(cfg: TrainConfig, dataset: Dataset) -> int:
    """How many demonstrations the warm start infers decisions from."""
    return episode_count(dataset, [v.label for v in expand_scenarios(cfg.scenarios)], cfg.infer)


@dataclass(frozen=True)
class Progress:
    """How far one step of ``Trainer.prepare`` has come: ``done`` of ``total`` (demonstrations
    kept, demonstrations whose decisions were inferred, warm-start epochs)."""

    stage: str
    done: int
    total: int
    detail: str = ""


ProgressCallback = Callable[[Progress], None]


class _StageCounter:
    """One stage's count, reported to the callback: what ``collect`` and ``infer_dataset`` take as
    their ``progress`` (``update(n)``, ``set_postfix_str(text)``, as a tqdm bar has)."""

    def __init__(self, stage: str, total: int, callback: ProgressCallback | None) -> None:
        self.stage, self.total, self.callback = stage, total, callback
        self.done, self.detail = 0, ""

    def update(self, n: int = 1) -> None:
        self.done += n
        self._report()

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self.detail = text
        self._report()

    def finish(self) -> None:
        """The stage is over: a stage that reported anything reports its end (a partly collected
        dataset ends below its total)."""
        if self.done or self.detail:
            self.done = max(self.done, self.total)
            self._report()

    def _report(self) -> None:
        if self.callback is not None:
            self.callback(Progress(self.stage, self.done, self.total, self.detail))


class Trainer:
    """The training run of ``cfg``: cheap to construct; ``prepare`` (or ``train``, which calls it)
    does the slow steps in order, reporting each through ``on_progress``; ``resume`` continues from
    a checkpoint; ``dataset`` is the demonstrations when the caller has them already."""

    def __init__(self, cfg: TrainConfig, resume: Path | None = None, dataset: Dataset | None = None,
                 on_progress: ProgressCallback | None = None) -> None:
        self.cfg = cfg
        self.algorithm = cfg.algorithm
        self.out = Path(cfg.out)
        self.resume = None if resume is None else Path(resume)
        self.dataset = dataset
        self.on_progress = on_progress
        self.learner: Learner | None = None
        self.iteration, self.env_steps, self.history = 0, 0, []
        self.checkpoint_extra: dict = {}   # what a caller wants kept with every checkpoint (the service's version)
        self.anchor_labels: InferredLabels | None = None  # the inferred decisions of the warm start, for the anchor
        self.collectors: list[Collector] = []
        self.prepared = False

    # ---- preparation: the steps before the first update, in the order prepare() takes them ----
    def prepare(self) -> "Trainer":
        """Demonstrations, learner (fresh or restored), inferred decisions and warm start, the
        environment copies; once (later calls return at once)."""
        if self.prepared:
            return self
        self.out.mkdir(parents=True, exist_ok=True)
        self.load_demonstrations()
        if self.resume is None:
            self.start_learner()
            if self.cfg.uses_inferred_decisions:
                self.warm_start()
            elif self.cfg.bc_warm_start:
                self.bc_warm_start()
            first_episodes: list[int] = []
        else:
            first_episodes = self.restore(self.resume)
            if self.cfg.uses_inferred_decisions and self.cfg.anchor > 0:  # the anchor's labels, from the cache
                self.infer_decisions()
        self.start_collectors(first_episodes)
        self.prepared = True
        return self

    def load_demonstrations(self) -> Dataset:
        """The expert data (collected first if the demonstrations folder lacks it) and its arrays."""
        if self.dataset is None:
            counter = _StageCounter("demonstrations", self.cfg.demo_keep * len(expand_scenarios(self.cfg.scenarios)),
                                    self.on_progress)
            self.dataset = load_expert(self.cfg, progress=counter)
            counter.finish()
        expert = self.dataset.arrays([v.label for v in expand_scenarios(self.cfg.scenarios)])
        self.expert_obs, self.expert_u, self.expert_starts = expert.obs, expert.control, expert.episode_start
        self.expert_windows = control_windows(self.expert_u, self.expert_starts, self.cfg.learner.gail.window)
        return self.dataset

    def start_learner(self) -> Learner:
        """A fresh learner, seeded, with the normaliser started on the expert's observations."""
        learner_cfg = dataclasses.replace(self.cfg.learner, algo=self.cfg.algo)
        self.learner = Learner(LAYOUT.size, DecisionSpace().sizes, learner_cfg, seed=self.cfg.seed)
        self.learner.norm.update(self.expert_obs)
        return self.learner

    def restore(self, path: Path) -> list[int]:
        """The learner and the run's counts from a checkpoint of this run; returns how many
        episodes each environment copy had started (they continue with the next seeds)."""
        self.learner, extra = load_checkpoint(path)
        if self.learner.algorithm is not self.algorithm:
            raise ValueError(f"{path} holds a {self.learner.algorithm.name} learner, "
                             f"this run trains {self.algorithm.name}")
        self.checkpoint_extra = extra.get("caller", {})
        if extra.get("dataset_hash") != self.dataset.content_hash:
            raise ValueError(f"{path} was trained on dataset {extra.get('dataset_hash', '?')[:12]}, "
                             f"this run has {self.dataset.content_hash[:12]}")
        self.iteration, self.env_steps = extra["iteration"], extra["env_steps"]
        if "history" in extra:   # a checkpoint that carries the rows itself
            self.history = extra["history"]
        else:
            csv_path = path.parent / "metrics.csv"
            self.history = read_history(csv_path, self.iteration)
            if len(self.history) < self.iteration:   # rows lost to a full disk, or the file removed: the curve only
                log.warning("%s holds %d of the %d rows before this checkpoint; the learning curve lacks the others",
                            csv_path, len(self.history), self.iteration)
            if csv_path.resolve() == (self.out / "metrics.csv").resolve():
                self._rewrite_csv()   # rows written after this checkpoint are written again as the run continues
        return extra.get("collector_episodes", [])

    def infer_decisions(self) -> InferredLabels:
        """The decisions behind the demonstrations (inferred once, then read from the dataset's cache)."""
        counter = _StageCounter("inferring decisions", inference_episodes(self.cfg, self.dataset), self.on_progress)
        self.anchor_labels = inferred_decisions(self.cfg, self.dataset, progress=counter)
        counter.finish()
        return self.anchor_labels

    def warm_start(self) -> dict:
        """Pre-train the decision policy on decisions inferred from the demonstrations (cached with
        the dataset); what it reached is kept in warm_start.json."""
        inferred = self.infer_decisions()
        counter = _StageCounter("warm start", self.cfg.warm_start, self.on_progress)
        stats = self.learner.pretrain_decisions(inferred.obs, inferred.decision, inferred.masks, self.cfg.warm_start,
                                                on_epoch=counter.update)
        counter.finish()
        stats.update(labels=len(inferred), epochs=self.cfg.warm_start,
                     label_distribution=[np.bincount(inferred.decision[:, k], minlength=n).tolist()
                                         for k, n in enumerate(self.learner.head_sizes)])
        (self.out / "warm_start.json").write_text(json.dumps(stats, indent=1))
        return stats

    def bc_warm_start(self) -> dict:
        """E2E's warm start: behaviour cloning of the demonstrations' controls before GAIL; what it
        reached is kept in warm_start.json."""
        counter = _StageCounter("warm start", self.cfg.bc_warm_start, self.on_progress)
        stats = self.learner.pretrain_controls(self.expert_obs, self.expert_u, self.cfg.bc_warm_start,
                                               on_epoch=counter.update)
        counter.finish()
        stats.update(steps=len(self.expert_obs), epochs=self.cfg.bc_warm_start)
        (self.out / "warm_start.json").write_text(json.dumps(stats, indent=1))
        return stats

    def start_collectors(self, first_episodes: Sequence[int] = ()) -> None:
        """This process's environment copies (none for an algorithm without rollouts); copy i drives
        scenario i mod len(scenarios), starting at episode ``first_episodes[i]`` when given."""
        if not self.algorithm.has_rollouts:
            return
        scenarios = expand_scenarios(self.cfg.scenarios)
        for i in range(self.cfg.envs):
            self.collectors.append(Collector(scenarios[i % len(scenarios)], self.learner, seed=self.cfg.seed * 7919 + i,
                                             hold=self.cfg.hold, commit=self.cfg.commit, safety_masks=self.cfg.safety_masks,
                                             junction_safety=self.cfg.junction_safety, first_episode=first_episodes[i] if i < len(first_episodes) else 0))

    def _require_prepared(self) -> None:
        if not self.prepared:
            raise RuntimeError("the trainer is not prepared: call prepare() (train() does) before this")

    @property
    def iterations(self) -> int:
        return self.cfg.steps // self.cfg.batch if self.algorithm.has_rollouts else self.cfg.bc_epochs

    def checkpoint(self, name: str = "checkpoint.pt") -> Path:
        self._require_prepared()
        extra = {"iteration": self.iteration, "env_steps": self.env_steps, "dataset_hash": self.dataset.content_hash,
                 "scenarios": list(self.cfg.scenarios), "algo": self.cfg.algo,
                 "hold": self.cfg.hold, "commit": self.cfg.commit, "safety_masks": self.cfg.safety_masks,
                 "junction_safety": self.cfg.junction_safety,
                 "collector_episodes": [c.episode for c in self.collectors], "caller": self.checkpoint_extra}
        return save_checkpoint(self.out / name, self.learner, extra)

    def step(self) -> dict:
        """One iteration: collect a batch from this process's environment copies, update, log."""
        self._require_prepared()
        t0 = time.perf_counter()
        if not self.algorithm.has_rollouts:
            return self.learn(None, [], t0)
        per_env = self.cfg.batch // self.cfg.envs
        segments = [c.collect(per_env) for c in self.collectors]
        return self.learn(concat_batches([s.batch for s in segments]), [e for s in segments for e in s.episodes], t0)

    def learn(self, batch: Batch | None, episodes: list[dict], t0: float | None = None) -> dict:
        """The update and its history row, whoever collected the batch (this process's collectors or
        remote actors): the single-process trainer and the distributed learner share it."""
        self._require_prepared()
        t0 = time.perf_counter() if t0 is None else t0
        if not self.algorithm.has_rollouts:
            stats = self.learner.bc_update(self.expert_obs, self.expert_u)
        else:
            self.env_steps += len(batch.obs)
            t1 = time.perf_counter()
            # a batch several times --batch (a distributed learner taking many actors' steps) costs about one batch's update
            stats = self.learner.update(batch, self.expert_obs, self.expert_u, self.expert_starts, self.expert_windows,
                                        scale=max(1, len(batch.obs) // self.cfg.batch))
            if self.anchor_labels is not None and self.cfg.anchor > 0:
                w = self.cfg.anchor_weight(self.iteration)
                lab = self.anchor_labels
                stats["anchor_nll"] = self.learner.anchor_decisions(lab.obs, lab.decision, lab.masks, w)
            stats["update_s"] = time.perf_counter() - t1
        for k, v in list(stats.items()):
            if isinstance(v, float) and not math.isfinite(v):
                raise FloatingPointError(f"iteration {self.iteration}: {k} is {v}; stopping without writing a checkpoint")
        self.iteration += 1
        row = {"iteration": self.iteration, "env_steps": self.env_steps, "wall_s": time.perf_counter() - t0,
               "episodes": len(episodes),
               "success_rate": float(np.mean([e["success"] for e in episodes])) if episodes else float("nan"),
               "collision_rate": float(np.mean([e["collision"] for e in episodes])) if episodes else float("nan"),
               **{k: v for k, v in stats.items() if not isinstance(v, list)}}
        for k, v in stats.items():
            if isinstance(v, list):
                for j, x in enumerate(v):
                    row[f"{k}_{j}"] = x
        # the columns in every row: metrics.csv keeps the first row's
        if self.cfg.eval_every and self.algorithm.has_rollouts:
            due = self.iteration % self.cfg.eval_every == 0
            row.update(self.evaluate() if due else dict.fromkeys(EVAL_KEYS, float("nan")))
        self.history.append(row)
        return row

    def evaluate(self) -> dict:
        """The current policy on held-out seeds (sampling, as it trains, with an RNG of its own so
        training's random stream is untouched): success and collision rates, mean |jerk|."""
        runner = policy_runner(self.learner.snapshot(), hold=self.cfg.hold, commit=self.cfg.commit,
                               safety_masks=self.cfg.safety_masks, junction_safety=self.cfg.junction_safety)
        metrics = []
        for variant in expand_scenarios(self.cfg.scenarios):
            scene = Scene(variant, visuals=False)
            try:
                metrics += [runner(scene, self.cfg.eval_seed + i)[0].as_dict() for i in range(self.cfg.eval_episodes)]
            finally:
                scene.close()
        return dict(zip(EVAL_KEYS, (float(np.mean([m["success"] for m in metrics])),
                                    float(np.mean([m["collision"] for m in metrics])),
                                    float(np.nanmean([m["mean_abs_jerk"] for m in metrics])))))

    def train(self, progress=None, tensorboard: bool = True) -> list[dict]:
        """Prepare, then update until ``iterations``; ``progress`` (a tqdm bar) counts the updates."""
        self.prepare()
        writer = self.open_writer(tensorboard)
        try:
            while self.iteration < self.iterations:
                self.record(self.step(), writer, progress)
            self.checkpoint()
        finally:
            if writer is not None:
                writer.close()
        self.finish()
        return self.history

    def open_writer(self, tensorboard: bool):
        if not tensorboard:
            return None
        from torch.utils.tensorboard import SummaryWriter
        return SummaryWriter(str(self.out / "tb"))

    @property
    def checkpoint_due(self) -> bool:
        return self.iteration % self.cfg.checkpoint_every == 0

    def record(self, row: dict, writer=None, progress=None, checkpoint: bool = True) -> None:
        """CSV, TensorBoard, progress bar and (``checkpoint``) the periodic checkpoint for one iteration's row."""
        self._log_csv(row)
        if writer is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and k != "iteration" and math.isfinite(v):
                    writer.add_scalar(k, v, row["env_steps"] or row["iteration"])
        if progress is not None:
            progress.update(1)
            progress.set_postfix_str(f"steps {row['env_steps']} success {row['success_rate']:.2f}")
        if checkpoint and self.checkpoint_due:
            self.checkpoint()

    def finish(self) -> None:
        """The learning curve and the run's configuration, at the end of a run."""
        if self.history:
            plot_learning_curve(self.history, self.out / "learning_curve.png", self.cfg)
        (self.out / "config.json").write_text(json.dumps(self.cfg.summary(), indent=1))

    def _rewrite_csv(self) -> None:
        path = self.out / "metrics.csv"
        tmp = path.with_suffix(".csv.partial")
        with open(tmp, "w", newline="") as fh:
            if self.history:
                w = csv.DictWriter(fh, fieldnames=list(self.history[0]), extrasaction="ignore")
                w.writeheader()
                w.writerows(self.history)
        tmp.replace(path)

    def _log_csv(self, row: dict) -> None:
        path = self.out / "metrics.csv"
        new = not path.exists()
        with open(path, "a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(row), extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)

    def close(self) -> None:
        for c in self.collectors:
            c.close()


def read_history(path: Path, rows: int) -> list[dict]:
    """Up to the first ``rows`` rows of a run's ``metrics.csv`` as the trainer wrote them (its
    history: a checkpoint keeps the count, not the rows, so that writing one costs the same at
    every iteration); numbers as numbers, an empty cell left out; no file: none."""
    def number(text: str) -> int | float:
        try:
            return int(text)
        except ValueError:
            return float(text)
    out: list[dict] = []
    if rows and path.exists():
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                if len(out) == rows:
                    break
                out.append({k: number(v) for k, v in row.items() if v not in ("", None)})
    return out


def plot_learning_curve(history: list[dict], out: Path, cfg: TrainConfig) -> Path:
    from moddec.common.sim.plots import plt, save_figure

    x = [h["env_steps"] or h["iteration"] for h in history]
    keys = [k for k in ("success_rate", "collision_rate", "eval_success_rate", "eval_collision_rate", "reward_mean",
                        "disc_acc_expert", "disc_acc_policy", "bc_mse")
            if any(k in h for h in history)]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.2), squeeze=False)
    for ax, k in zip(axes[0], keys):
        y = np.array([h.get(k, np.nan) for h in history], dtype=float)
        ax.plot(x, y, lw=0.8, alpha=0.5)
        ok = np.isfinite(y)
        if ok.sum() >= 5:  # a 5-point running mean over the iterations that have a value
            ax.plot(np.array(x)[ok][2:-2], np.convolve(y[ok], np.ones(5) / 5, "valid"), lw=1.6)
        ax.set_title(k, fontsize=9)
        ax.set_xlabel("environment steps" if cfg.algorithm.has_rollouts else "epoch", fontsize=8)
    fig.suptitle(f"{cfg.algo} on {', '.join(cfg.scenarios)}", fontsize=10)
    return save_figure(fig, out)


CURVE_KEYS = ("eval_success_rate", "eval_collision_rate", "reward_mean", "disc_acc_expert", "disc_acc_policy",
              "success_rate", "collision_rate")


def plot_runs(runs: dict[str, Path], out: Path, window: int = 9, target: dict[str, float] | None = None) -> Path:
    """Several runs' metrics.csv on shared axes (running means over ``window`` updates); ``target``
    draws a reference level on the named panels (e.g. the expert's success rate)."""
    from moddec.common.sim.plots import plt, save_figure

    fig, axes = plt.subplots(1, len(CURVE_KEYS), figsize=(3.6 * len(CURVE_KEYS), 3.2), squeeze=False)
    for label, folder in runs.items():
        with open(Path(folder) / "metrics.csv") as fh:
            rows = list(csv.DictReader(fh))
        x = np.array([float(r["env_steps"]) for r in rows])
        for ax, k in zip(axes[0], CURVE_KEYS):
            y = np.array([float(r[k]) if r.get(k) not in (None, "") else np.nan for r in rows])
            ok = np.isfinite(y)
            if ok.sum() >= window:
                ax.plot(x[ok][window - 1:], np.convolve(y[ok], np.ones(window) / window, "valid"), lw=1.5, label=label)
            elif ok.any():
                ax.plot(x[ok], y[ok], lw=1.0, label=label)
            ax.set_title(k, fontsize=9)
            ax.set_xlabel("environment steps", fontsize=8)
    for ax, k in zip(axes[0], CURVE_KEYS):
        if target and k in target:
            ax.axhline(target[k], color="k", ls="--", lw=0.8, label="expert")
    axes[0][0].legend(fontsize=7)
    return save_figure(fig, out)


def _train_run(cfg) -> int:
    """One training run in a worker process (one core each)."""
    import torch

    torch.set_num_threads(1)
    trainer = Trainer(cfg)
    try:
        trainer.train()
    finally:
        trainer.close()
    return trainer.iteration


def train_runs(cfgs, parallel: int = 2) -> None:
    """Train several runs, ``parallel`` at a time in worker processes, with one progress bar over
    all their updates (read from each run's metrics.csv)."""
    from moddec.common.workers import process_pool

    def done_updates() -> int:  # rows of every run's metrics.csv so far
        n = 0
        for c in cfgs:
            path = Path(c.out) / "metrics.csv"
            if path.exists():
                with open(path) as fh:
                    n += max(0, sum(1 for _ in fh) - 1)
        return n

    for c in cfgs:  # a run trained again starts afresh
        (Path(c.out) / "metrics.csv").unlink(missing_ok=True)
    total = sum(c.steps // c.batch for c in cfgs)
    with process_pool(parallel) as pool, \
            tqdm(total=total, desc=f"training {len(cfgs)} runs", unit="update", disable=None) as bar:
        futures = [pool.submit(_train_run, c) for c in cfgs]
        while not all(f.done() for f in futures):
            time.sleep(2.0)
            bar.update(done_updates() - bar.n)
        for f in futures:
            f.result()  # a failed run raises here
        bar.update(done_updates() - bar.n)
