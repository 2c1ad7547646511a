"""Decision inference: invert g_s on demonstrations to label their steps with decisions.

Drivers' decisions are never recorded, only their controls. The modular stack g_s is a known
program, so a demonstration step can be labelled with the legal decision whose plan and control,
from that step's state, come closest to the control the driver applied. The episode is re-created
from its scenario and seed and replayed with the recorded controls (the simulator is deterministic,
and the replay checks that it reproduces the recorded observations), so every candidate is planned
from exactly the state the driver was in. The labels warm-start the decision policy before GAIL.

A driver's pedal answers a decision after a reaction time, while the stack's controller answers at
once. So the candidates' throttle/brake at tick t is compared with the driver's ``reaction`` seconds
later (``DRIVER_REACTION``, 0.25 s, the middle of the scripted drivers' 0.1-0.4 s; the oracle,
which is the stack, needs 0). Without it, a driver who waited at a stop line and saw the way clear
was labelled "speed 0" for as long as their foot took to move, and the labels for "stopped, the
way clear" split between going and staying. Steering is compared unshifted: the scripted drivers steer without a delay. (Estimating
the delay per episode, as the shift that fits an episode best, does not recover the scripted
drivers' delays: the stack's pedal differs from a driver's by more than the shift explains.)

The stack's controller keeps state (integrators, previous errors); along the replay it evolves as
if the stack had driven the inferred decisions, which is the state the policy will later act from.
The replay runs through the shared episode loop (``moddec.common.sim.episode``) with a driver that
labels the tick and returns the recorded control; it steps the loop itself, since it stops where
the replay drifts from the recording (checked at every labelled tick).

Speed: the candidates of a tick are planned together (``ModularDriver.closest``): those that
differ only in speed share their path, and their speed profiles come from one vectorised exact
solve (``SpeedQP.solve_many``; OSQP only where a bound is active); the pedal's error alone, which
needs only a candidate's speed profile, bounds its whole error from below, so a candidate's path is
sampled and its steering worked out only while that bound is below the best error found (on car
following for about one candidate in ten). ``moddec bench infer`` measures it against planning every
candidate alone with OSQP, in the same run, and compares the labels.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import itertools
import json
import warnings
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from moddec.common.control.pid import ControllerConfig
from moddec.common.demos.dataset import Dataset, content_hash
from moddec.common.provenance import closure_hash
from moddec.common.planning.planner import PlannerConfig
from moddec.common.planning.speed_qp import SpeedQPConfig
from moddec.common.demos.format import Episode, read_episode
from moddec.common.recording.mcap_file import RecordingError
from moddec.common.scenarios import expand_scenarios
from moddec.common.sim.episode import EpisodeLoop
from moddec.common.sim.scene import Scene
from moddec.common.stack.decision import KEEP, Decision, DecisionSpace, compute_masks
from moddec.common.stack.modular import ModularDriver
from moddec.common.stack.observation import LocalMapObserver
from moddec.common.workers import process_pool


DRIVER_REACTION = 0.25  # s, the pedal delay assumed for a driver: the middle of the scripted drivers' 0.1-0.4 s


@dataclass(frozen=True)
class InferenceConfig:
    stride: int = 4                 # label every stride-th tick; the held label is re-planned in between
    max_episodes: int = 10          # per sub-environment (the first ones of the dataset); 0: all. Ten car-following
                                    # demonstrations give about 6,000 labels; the results suite uses 30
    steer_weight: float = 1.0       # squared-error weights of the two controls
    throttle_weight: float = 1.0
    replay_tolerance: float = 0.05  # largest observation difference a faithful replay may show (the replay applies
                                    # the recorded float64 controls and reproduces the recording exactly)
    reaction: float | None = None   # s, the driver's pedal delay: a tick's candidates are compared with the pedal this
                                    # much later (rounded to ticks); None: DRIVER_REACTION, 0 for the oracle (the stack)
    lane_change_lookahead: float = 1.0  # s: a tick labelled "keep" takes the lane change the driver's labels begin
                                    # within the next lookahead / (stride ticks) labels (about this many s: a label
                                    # comes every stride ticks, and where the held one turns illegal), the masks
                                    # allowing, so that a committed decision,
                                    # taken about once a second (TrainConfig.commit, 20 ticks), sees a driver's
                                    # pulling out as often as the driver does it; 0: each tick's own label
                                    # (docs/results.md, overtake at layout 3). Not for the oracle (the stack),
                                    # whose labels are its committed decisions already
    set_off_lookahead: float = 1.0  # s: a tick where the ego stands, labelled "stop" (speed 0), takes the go speed the
                                    # driver's labels begin within the next lookahead / (stride ticks) labels, the
                                    # masks allowing: a standing driver's setting off is one label among the stops of
                                    # its wait, while the committed policy, standing, re-decides about once a second
                                    # (its stop holds TrainConfig.commit ticks), so each tick's own label makes the
                                    # policy wait about five times longer than the driver (docs/results.md, the left
                                    # turn); 0: each tick's own label. Not for the oracle
    plan_together: bool = True      # the candidates of a tick are planned together (shared paths, one exact
                                    # vectorised speed solve); False: each alone with OSQP, the reference that
                                    # `moddec bench infer` compares against (labels the same; fit errors within 1e-9)

    def __post_init__(self) -> None:
        if self.stride < 1 or self.max_episodes < 0 or (self.reaction is not None and self.reaction < 0) \
                or self.lane_change_lookahead < 0 or self.set_off_lookahead < 0:
            raise ValueError("stride must be >= 1, max_episodes >= 0, reaction >= 0, lane_change_lookahead >= 0 "
                             "and set_off_lookahead >= 0")


@dataclass
class InferredLabels:
    """Labelled demonstration steps: the observation, the inferred decision, the masks it was
    chosen under and how far its control was from the driver's (the fit of the inversion)."""

    obs: np.ndarray        # (N, obs) float32
    decision: np.ndarray   # (N, 3) int64
    masks: list[np.ndarray]  # per head (N, size) bool
    error: np.ndarray      # (N,) squared control error of the best decision
    planted: np.ndarray | None = None  # (N, 3) the oracle's decisions where the dataset has them

    def __len__(self) -> int:
        return len(self.decision)


def candidate_decisions(masks) -> list[Decision]:
    return [Decision(a, b, c) for a, b, c in itertools.product(*(np.flatnonzero(m) for m in masks.heads()))]


def _allowed(d: Decision, masks) -> bool:
    return all(m[i] for m, i in zip(masks.heads(), d.as_tuple()))


def best_decision(driver: ModularDriver, scene: Scene, masks, control: np.ndarray, weights: np.ndarray,
                  together: bool = True):
    """The legal decision whose control from this state comes closest to ``control``: (decision,
    weighted squared error, the controller's output for it). The controller does not advance.
    ``together``: plan all candidates in one call (``ModularDriver.closest``), else one by one."""
    candidates = candidate_decisions(masks)
    targets = [driver.target(d, scene) for d in candidates]
    if together:
        i, err, out = driver.closest(targets, scene, control, weights)
        return (None if i is None else candidates[i]), err, out
    best = (None, np.inf, None)
    for d, t in zip(candidates, targets):
        out = driver.preview(t, scene)
        err = float(np.sum(weights * (np.array(out.u) - control) ** 2))
        if err < best[1]:
            best = (d, err, out)
    return best


class ReplayDriftWarning(UserWarning):
    """A demonstration's replay left its recording part-way: only the part before is labelled."""


class ReplayDrift(Exception):
    """The replay's state left the recording's at ``tick`` (observations differ by ``drift``)."""

    def __init__(self, tick: int, drift: float) -> None:
        super().__init__(tick, drift)
        self.tick, self.drift = tick, drift


class ReplayLabeller:
    """The driver of a demonstration's replay: at every tick it labels the state with the legal
    decision that fits the recorded control best (every ``stride``-th tick, and whenever the held
    label becomes illegal; the held label is re-planned in between), lets the stack's controller
    follow that decision, and returns the control the driver recorded. The recorded control a tick
    is compared with is its steer and the pedal ``cfg.reaction`` later.

    Before it labels a tick (and at each of the first ``checked_start`` ticks) it checks that the
    replay still reproduces the recorded observation and raises ``ReplayDrift`` when it does not;
    the ticks in between carry no label, so they need no observation."""

    checked_start = 20

    def __init__(self, ep: Episode, cfg: InferenceConfig) -> None:
        self.ep, self.cfg = ep, cfg
        if cfg.plan_together:
            self.driver = ModularDriver()
        else:
            self.driver = ModularDriver(planner_config=PlannerConfig(speed=SpeedQPConfig(exact_path=False)))
            self.driver.planner.reuse_paths = False
        self.observer = LocalMapObserver()
        self.weights = np.array([cfg.steer_weight, cfg.throttle_weight])
        self.rows: dict[str, list] = {k: [] for k in ("obs", "decision", "masks", "error", "planted", "standing")}

    def reset(self, scene: Scene, seed: int | None) -> None:
        self.held: Decision | None = None
        self.t = 0
        reaction = self.cfg.reaction
        if reaction is None:
            reaction = 0.0 if self.ep.meta.get("driver") == "oracle" else DRIVER_REACTION
        self.lead = int(round(reaction / scene.sim.tick))

    def target_control(self, t: int) -> np.ndarray:
        """The recorded control tick ``t``'s candidates are compared with: its steer and the pedal
        ``lead`` ticks later."""
        return np.array([self.ep.control[t, 0], self.ep.control[min(t + self.lead, len(self.ep) - 1), 1]])

    def _check_replay(self, scene: Scene) -> None:
        drift = float(np.abs(self.observer.observe(scene) - self.ep.obs[self.t]).max())
        if drift > self.cfg.replay_tolerance:
            raise ReplayDrift(self.t, drift)

    def act(self, scene: Scene, obs: np.ndarray | None) -> tuple[float, float]:
        t, ep, driver, rows = self.t, self.ep, self.driver, self.rows
        masks = compute_masks(driver.space, scene)
        label = t % self.cfg.stride == 0 or self.held is None or not _allowed(self.held, masks)
        if label or t < self.checked_start:
            self._check_replay(scene)
        if label:
            target = self.target_control(t)
            self.held, err, out = best_decision(driver, scene, masks, target, self.weights,
                                                together=self.cfg.plan_together)
            rows["obs"].append(ep.obs[t])
            rows["decision"].append(self.held.as_tuple())
            rows["masks"].append(masks.heads())
            rows["error"].append(err)
            rows["standing"].append(scene.stopped_time > 0.0)
            if ep.oracle is not None:
                rows["planted"].append(ep.oracle[t])
        else:
            out = driver.preview(driver.target(self.held, scene), scene)
        driver.commit(out)  # the stack's controller follows the inferred decisions
        self.t += 1
        return tuple(float(x) for x in ep.control[t])


def infer_episode(ep: Episode, cfg: InferenceConfig, labeller: type[ReplayLabeller] | None = None) -> InferredLabels:
    """Replay one demonstration and label every ``stride``-th tick with its best-fitting decision
    (``labeller``: the replay's driver, a ``ReplayLabeller`` by default)."""
    label, seed = ep.meta.get("label"), ep.meta.get("seed")
    if label is None or seed is None:
        raise RecordingError(f"{ep.path}: no label/seed metadata; the episode cannot be re-created")
    variant = {v.label: v for v in expand_scenarios([label])}[label]
    scene = Scene(variant, visuals=False)
    labeller = (labeller or ReplayLabeller)(ep, cfg)
    loop = EpisodeLoop(scene, labeller)
    try:
        loop.reset(int(seed))
        for _ in range(len(ep)):
            loop.tick()
    except ReplayDrift as e:
        if e.tick < labeller.checked_start:
            raise RecordingError(f"{ep.path}: the replay diverged from the recording at tick {e.tick} (observation "
                                 f"differs by {e.drift:.3g}); the simulator or scenario changed since it was recorded")
        # late drift: label the faithful part only, and say so (a dataset recorded by other code
        # than this replays faithfully up to where the difference first shows)
        warnings.warn(f"{ep.path}: the replay left the recording at tick {e.tick} of {len(ep)} (observation differs "
                      f"by {e.drift:.3g}); only the ticks before it are labelled", ReplayDriftWarning, stacklevel=2)
    finally:
        scene.close()
    rows, space = labeller.rows, labeller.driver.space
    if ep.meta.get("driver") != "oracle":   # the oracle's labels are its committed decisions already
        per_label = cfg.stride * scene.sim.tick   # s between labels
        rows["decision"] = changes_ahead(rows["decision"], rows["masks"], round(cfg.lane_change_lookahead / per_label),
                                         head=0, stay=KEEP)
        if space.stop_index is not None:
            rows["decision"] = changes_ahead(rows["decision"], rows["masks"], round(cfg.set_off_lookahead / per_label),
                                             head=2, stay=space.stop_index, where=rows["standing"])
    sizes = space.sizes
    return InferredLabels(np.array(rows["obs"], dtype=np.float32).reshape(-1, ep.obs.shape[1]),
                          np.array(rows["decision"], dtype=np.int64).reshape(-1, 3),
                          [np.array([m[k] for m in rows["masks"]], dtype=bool).reshape(-1, n) for k, n in enumerate(sizes)],
                          np.array(rows["error"], dtype=np.float64),
                          np.array(rows["planted"], dtype=np.int64).reshape(-1, 3) if ep.oracle is not None else None)


def changes_ahead(decisions: list[tuple[int, int, int]], masks: list, window: int, head: int, stay: int,
                  where: list[bool] | None = None) -> list[tuple[int, int, int]]:
    """One episode's labels with every label whose ``head`` is ``stay`` (at the labels ``where``
    says, all by default) that another value of that head follows within ``window`` labels (the
    next ``window - 1``) labelled with that value, where its masks allow it: lane changes after
    "keep" (head 0), a setting-off after "stop" (head 2, where the ego stands). A window of 1 or
    less changes nothing."""
    out = list(decisions)
    for i, d in enumerate(decisions):
        if d[head] != stay or (where is not None and not where[i]):
            continue
        nxt = next((decisions[j][head] for j in range(i + 1, min(i + window, len(decisions)))
                    if decisions[j][head] != stay), None)
        if nxt is not None and masks[i][head][nxt]:
            out[i] = tuple(nxt if k == head else v for k, v in enumerate(d))
    return out


def _infer_file(path: str, cfg: InferenceConfig, oracle: bool) -> InferredLabels:
    return infer_episode(read_episode(Path(path), oracle=oracle), cfg)


def concat_labels(parts: list[InferredLabels]) -> InferredLabels:
    planted = [p.planted for p in parts]
    return InferredLabels(np.concatenate([p.obs for p in parts]), np.concatenate([p.decision for p in parts]),
                          [np.concatenate([p.masks[k] for p in parts]) for k in range(3)],
                          np.concatenate([p.error for p in parts]),
                          np.concatenate(planted) if all(x is not None for x in planted) else None)


@functools.cache
def _common_code() -> str:
    return closure_hash(__name__, ("moddec.common",))


def _cache_path(ds: Dataset, label: str, cfg: InferenceConfig) -> Path:
    subset = content_hash({label: ds.index["variants"][label]})  # other sub-environments do not matter
    # the labels are what this planner and controller needed to reproduce the driver: they key the cache
    # too, and so does the code of moddec.common this module can reach (the stack, the masks, the replay)
    settings = {k: v for k, v in asdict(cfg).items() if k != "plan_together"}   # the same labels either way
    key = {"dataset": subset, "labels": [label], "space": DecisionSpace().model_dump(), **settings,
           "code": _common_code(),
           "planner": asdict(PlannerConfig()), "controller": asdict(ControllerConfig()),
           "stitch_tolerance": ModularDriver.stitch_tolerance}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return ds.root / "inferred" / f"decisions-{digest}.npz"


def _episode_files(ds: Dataset, label: str, cfg: InferenceConfig) -> list[Path]:
    files = ds.files([label])
    return files[:cfg.max_episodes] if cfg.max_episodes else files


def infer_dataset(ds: Dataset, labels: list[str] | None = None, cfg: InferenceConfig = InferenceConfig(),
                  workers: int = 2, progress=None, cache: bool = True) -> InferredLabels:
    """Labels for the chosen sub-environments, from ``cfg.max_episodes`` episodes of each; each
    sub-environment's are cached next to the dataset under a key of its files' hashes and the
    inference settings, so a run that mixes sub-environments reuses what single runs inferred."""
    return concat_labels([_infer_label(ds, lb, cfg, workers, progress, cache) for lb in labels or ds.labels])


def _read_cache(path: Path) -> InferredLabels | None:
    """The cached labels, or None when there are none or the file is unreadable (then they are inferred again)."""
    try:
        with np.load(path) as z:
            planted = z["planted"] if "planted" in z.files else None
            return InferredLabels(z["obs"], z["decision"], [z["mask_0"], z["mask_1"], z["mask_2"]], z["error"], planted)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None


def _infer_label(ds: Dataset, label: str, cfg: InferenceConfig, workers: int, progress, cache: bool) -> InferredLabels:
    path = _cache_path(ds, label, cfg)
    files = [str(p) for p in _episode_files(ds, label, cfg)]
    if cache and (cached := _read_cache(path)) is not None:
        if progress is not None:
            progress.update(len(files))
        return cached
    oracle = ds.index.get("protocol", {}).get("driver") == "oracle"
    parts: list[InferredLabels] = []
    with contextlib.ExitStack() as stack:
        pool = stack.enter_context(process_pool(workers)) \
            if workers > 1 else None
        for part in (pool.map if pool else map)(_infer_file, files, itertools.repeat(cfg), itertools.repeat(oracle)):
            parts.append(part)
            if progress is not None:
                progress.update(1)
    out = concat_labels(parts)
    if cache:
        path.parent.mkdir(exist_ok=True)
        arrays = {"obs": out.obs, "decision": out.decision, "error": out.error,
                  **{f"mask_{k}": m for k, m in enumerate(out.masks)}}
        if out.planted is not None:
            arrays["planted"] = out.planted
        tmp = path.with_suffix(".partial.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)
    return out


def episode_count(ds: Dataset, labels: list[str] | None, cfg: InferenceConfig) -> int:
    return sum(len(_episode_files(ds, lb, cfg)) for lb in labels or ds.labels)


def agreement_with_planted(inferred: InferredLabels) -> dict:
    """Per head: how often the inferred decision is the planted one (oracle datasets only)."""
    if inferred.planted is None:
        raise ValueError("these demonstrations have no planted decisions (not an oracle dataset)")
    heads = ("lateral", "distance", "speed")
    return {h: float((inferred.decision[:, k] == inferred.planted[:, k]).mean()) for k, h in enumerate(heads)}
