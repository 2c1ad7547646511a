"""The experiment suite: the paper's evaluation as units of work, resumable at any moment.

A suite file (TOML; ``moddec/paper.toml`` is the paper's) names agents and experiments. It expands
into units of three kinds:

- ``demos``: the expert demonstrations of one scenario (all its sub-environments) or of a joint
  policy's scenarios, collected deterministically into ``OUT/demos/<key>`` (regenerated, never
  committed);
- ``train``: one training run (a ``TrainConfig``) of one agent on one scenario with one seed;
- ``eval``: held-out episodes of one agent (a trained run, or a fixed one: rule-based, expert) on
  one sub-environment, sampling or greedy.

Each unit is keyed by the hash of its full configuration and of the code that computes it (the
syntax trees of ``moddec.common`` and ``moddec.learner``, so comments and docstrings do not
count), and its dependencies' keys. A finished unit has ``OUT/units/<key>.json`` in state
``done`` and is never run again; an interrupted training run resumes from its last checkpoint, an
interrupted evaluation from its next episode (episodes are written as they finish, and each is
seeded, so a resumed evaluation gives exactly the rows an uninterrupted one would). Units run side
by side in ``--jobs`` worker processes, each on one torch thread. ``moddec paper --status``
lists every unit with its state and its measured or estimated cost; ``--only`` runs some experiments,
``--agent`` and ``--seed`` some of their agents and training seeds (a first pass of a table).

The report (``--report``, also after every run) reads whatever evaluations are done and writes
``results.json`` (one row per table cell: table, scenario, agent, metric, mean, std over training
seeds, seeds, episodes) and the suite's section of ``results.md``, where a missing cell says why.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import click

from moddec.common.provenance import closure_hash

SUITE_FILE = Path(__file__).with_name("paper.toml")
FIXED_AGENTS = ("rule-based", "expert")
METRICS = {   # metric -> (column title, digits); per episode, then averaged per run, then over seeds
    "collision": ("collision %", 1), "success": ("success %", 1), "time_taken": ("time (s)", 1),
    "mean_abs_accel": ("\\|acc\\| m/s²", 2), "mean_abs_jerk": ("\\|jerk\\| m/s³", 2),
    "route_completion": ("route %", 1), "min_ttc": ("min TTC (s)", 1)}
BEGIN, END = "<!-- moddec paper: begin -->", "<!-- moddec paper: end -->"


class SuiteError(ValueError):
    """A suite file that cannot be run, naming what is wrong."""


# ---- the suite file ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    scenarios: tuple[str, ...]          # trained on, one policy per scenario over all its speeds
    agents: dict[str, tuple[int, ...]]  # trained agent -> training seeds
    fixed: tuple[str, ...] = FIXED_AGENTS
    greedy: tuple[str, ...] = ()        # trained agents also evaluated taking their most likely action
    claim: str = ""                     # what the table is to show (printed under it)
    transfer: dict[str, tuple[str, ...]] = field(default_factory=dict)  # scenario -> sub-environments it is
    # also evaluated on, never trained on (another town, other scenarios)
    joint: bool = False                 # one policy over all the scenarios (distillation, several speeds)
    unseen: tuple[str, ...] = ()        # joint: sub-environments the policy is evaluated on, never trained on
    curves: tuple[int, int] | None = None  # (every, episodes): the trained agents evaluate held-out episodes every
    # `every` updates while they train; the experiment reports learning curves instead of final evaluations

    def policies(self) -> list[tuple[str, tuple[str, ...], list[str]]]:
        """(name, scenarios trained on, sub-environments evaluated on) of each trained policy."""
        from moddec.common.scenarios import expand_scenarios

        if self.joint:
            return [("+".join(self.scenarios), self.scenarios,
                     [v.label for v in expand_scenarios([*self.scenarios, *self.unseen])])]
        return [(s, (s,), [v.label for v in expand_scenarios([s, *self.transfer.get(s, ())])]) for s in self.scenarios]

    def all_labels(self) -> list[str]:
        return list(dict.fromkeys(label for _, _, labels in self.policies() for label in labels))

    def policy_of(self, label: str) -> str:
        """The policy that is evaluated on ``label`` in this experiment (the first that is)."""
        return next(name for name, _, labels in self.policies() if label in labels)


def _curves(spec, path, name) -> tuple[int, int] | None:
    if spec is None:
        return None
    try:
        every, episodes = int(spec["every"]), int(spec["episodes"])
    except (KeyError, TypeError, ValueError):
        raise SuiteError(f"{path}: experiment {name!r}: curves must be {{ every = UPDATES, episodes = N }}, got {spec!r}") from None
    if every < 1 or episodes < 1:
        raise SuiteError(f"{path}: experiment {name!r}: curves' every and episodes must be >= 1")
    return every, episodes


def eval_name(agent: str, label: str, policy: str | None = None, seed: int | None = None, greedy: bool = False) -> str:
    """A unit's readable name: a fixed agent's evaluation, or a trained policy's (by its training scenarios)."""
    if policy is None:
        return f"eval/{agent}/{label}"
    return f"eval/{agent}{'-greedy' if greedy else ''}/{policy}/{label}/seed{seed}"


@dataclass(frozen=True)
class Suite:
    agents: dict[str, dict]             # name -> TrainConfig fields
    experiments: tuple[Experiment, ...]
    steps: int
    episodes: int                       # evaluation episodes per sub-environment
    eval_seed: int                      # evaluation episode i has seed eval_seed + i
    demo_keep: int
    demo_attempts: int
    infer_episodes: int | None = None   # demonstrations per sub-environment whose decisions are inferred for the
                                        # warm start (None: TrainConfig's default)


def load_suite(path: Path = SUITE_FILE) -> Suite:
    """Read and check a suite file; every problem is a ``SuiteError`` naming the field."""
    import tomllib

    from moddec.common.scenarios import expand_scenarios, unseen_speed_problem
    from moddec.learner.trainer import TrainConfig

    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise SuiteError(f"{path}: {e}") from None
    d = data.get("defaults", {})
    agents = {}
    for name, spec in data.get("agents", {}).items():
        agents[name] = {k: v for k, v in spec.items() if k != "description"}
        build_config(TrainConfig, {"scenarios": ["single_lane_following"], **agents[name]},
                     f"{path}: agent {name!r}")   # every setting checked now, not in a worker hours later
    experiments = []
    for e in data.get("experiments", []):
        name = e.get("name") or "?"
        try:
            trained_on = expand_scenarios(e["scenarios"])
        except (KeyError, ValueError) as err:
            raise SuiteError(f"{path}: experiment {name!r}: {str(err).strip(chr(34))}") from None
        if (problem := unseen_speed_problem(trained_on, "demonstrated or trained")) is not None:
            raise SuiteError(f"{path}: experiment {name!r}: {problem}; drive a policy there with "
                             "'transfer' or 'unseen'")
        trained = {a: tuple(int(s) for s in seeds) for a, seeds in e.get("train", {}).items()}
        for a in (*trained, *e.get("greedy", [])):
            if a not in agents:
                raise SuiteError(f"{path}: experiment {name!r} trains {a!r}, which [agents] does not define "
                                 f"(it defines {', '.join(agents) or 'none'})")
        for a in e.get("fixed", FIXED_AGENTS):
            if a not in FIXED_AGENTS:
                raise SuiteError(f"{path}: experiment {name!r}: fixed agent {a!r} is not one of {', '.join(FIXED_AGENTS)}")
        transfer = {k: tuple(v) for k, v in e.get("transfer", {}).items()}
        unseen = tuple(e.get("unseen", ()))
        try:
            expand_scenarios([x for v in transfer.values() for x in v] + list(unseen))
        except (KeyError, ValueError) as err:
            raise SuiteError(f"{path}: experiment {name!r} transfer or unseen: {str(err).strip(chr(34))}") from None
        if unseen and not e.get("joint"):
            raise SuiteError(f"{path}: experiment {name!r}: 'unseen' is for a joint policy (joint = true); "
                             "per-scenario policies name theirs in 'transfer'")
        experiments.append(Experiment(name, e.get("title", name), tuple(e["scenarios"]), trained,
                                      tuple(e.get("fixed", FIXED_AGENTS)), tuple(e.get("greedy", [])), e.get("claim", ""),
                                      transfer, bool(e.get("joint", False)), unseen, _curves(e.get("curves"), path, name)))
    names = [e.name for e in experiments]
    if len(set(names)) != len(names):
        raise SuiteError(f"{path}: experiment names repeat: {names}")
    infer_episodes = d.get("infer_episodes")
    if infer_episodes is not None and (not isinstance(infer_episodes, int) or infer_episodes < 0):
        raise SuiteError(f"{path}: defaults.infer_episodes must be an integer >= 0 (0: every demonstration), "
                         f"got {infer_episodes!r}")
    return Suite(agents, tuple(experiments), int(d.get("steps", 256_000)), int(d.get("episodes", 100)),
                 int(d.get("eval_seed", 500_000)), int(d.get("demo_keep", 100)), int(d.get("demo_attempts", 1000)),
                 infer_episodes)


# ---- units ------------------------------------------------------------------------------------
RESULTS_CODE = ("moddec.common", "moddec.learner")   # the packages whose code computes results


def code_version() -> str:
    """A hash of what computes results: the syntax trees, without docstrings, of the modules of
    moddec.common and moddec.learner that running a unit can import (``import_closure`` from this
    module). Editing a comment or a docstring keeps every finished unit, and so does changing a
    module no unit can reach: the wire, the learner service, the benchmarks."""
    return closure_hash(__name__, RESULTS_CODE)


@dataclass(frozen=True)
class Unit:
    kind: str                 # demos | train | eval
    name: str                 # readable: train/lbm/single_lane_following/seed0
    config: dict
    deps: tuple[str, ...] = ()
    code: str = ""
    key: str = field(init=False)

    def __post_init__(self) -> None:
        blob = json.dumps({"kind": self.kind, "config": self.config, "deps": self.deps, "code": self.code},
                          sort_keys=True)
        object.__setattr__(self, "key", hashlib.sha256(blob.encode()).hexdigest()[:16])


def plan_units(suite: Suite, code: str, only: tuple[str, ...] = ()) -> list[Unit]:
    """Every unit the suite's experiments (or those named in ``only``) need, dependencies first."""
    from moddec.common.scenarios import expand_scenarios

    experiments = [e for e in suite.experiments if not only or e.name in only]
    unknown = set(only) - {e.name for e in suite.experiments}
    if unknown:
        raise SuiteError(f"no experiment named {', '.join(sorted(unknown))} (the suite has "
                         f"{', '.join(e.name for e in suite.experiments)})")
    units: dict[str, Unit] = {}
    priority: dict[str, tuple[int, int]] = {}   # key -> (training seed, scenario's place in the suite)

    def add(u: Unit, seed: int = 0) -> Unit:
        priority.setdefault(u.key, (seed, scenario_index))
        return units.setdefault(u.key, u)

    scenario_index = 0
    for e in experiments:
        for policy, trained_on, labels in e.policies():
            scenario_index += 1
            variants = [v.label for v in expand_scenarios(list(trained_on))]
            if e.agents:    # the demonstrations the trained agents learn from
                demos = add(Unit("demos", f"demos/{policy}",
                                 {"scenario": policy, "variants": variants, "keep": suite.demo_keep,
                                  "attempts": suite.demo_attempts}, (), code))
            for agent, seeds in e.agents.items():
                for seed in seeds:
                    cfg = {**suite.agents[agent], "scenarios": list(trained_on), "seed": seed}
                    cfg.setdefault("steps", suite.steps)
                    if suite.infer_episodes is not None:   # an agent's own infer settings add to it
                        cfg["infer"] = {"max_episodes": suite.infer_episodes, **cfg.get("infer", {})}
                    if e.curves:
                        cfg["eval_every"], cfg["eval_episodes"] = e.curves
                    train = add(Unit("train", f"train/{agent}/{policy}/seed{seed}" + ("/curve" if e.curves else ""),
                                     {"agent": agent, "train": cfg, "dataset": demos.key}, (demos.key,), code), seed)
                    for label in () if e.curves else labels:
                        for greedy in (False, True) if agent in e.greedy else (False,):
                            add(Unit("eval", eval_name(agent, label, policy, seed, greedy),
                                     {"agent": agent, "algo": cfg.get("algo", "lbm"), "run": train.key,
                                      "scenario": label, "greedy": greedy, "episodes": suite.episodes,
                                      "seed": suite.eval_seed}, (train.key,), code), seed)
            for agent in e.fixed:
                for label in labels:
                    add(Unit("eval", eval_name(agent, label),
                             {"agent": agent, "algo": agent, "run": None, "scenario": label, "greedy": False,
                              "episodes": suite.episodes, "seed": suite.eval_seed}, (), code))
    # a first complete table early: training seed 0 scenario by scenario (a scenario's demonstrations,
    # runs, evaluations; the next scenario's units fill free workers meanwhile), then seed 1, ...
    order = {"demos": 0, "train": 1, "eval": 2}
    return sorted(units.values(), key=lambda u: (*priority[u.key], order[u.kind]))


def select_units(units: list[Unit], agents: tuple[str, ...] = (), seeds: tuple[int, ...] = ()) -> list[Unit]:
    """The units of ``agents`` (trained or fixed; all when empty) and of the training ``seeds`` (all
    when empty; fixed agents have none and are kept), with what they need; the plan's order kept."""
    by_key = {u.key: u for u in units}

    def wanted(u: Unit) -> bool:
        if u.kind == "demos":
            return False                     # kept only where a selected unit needs them
        seed = u.config["train"]["seed"] if u.kind == "train" else \
            (by_key[u.config["run"]].config["train"]["seed"] if u.config.get("run") else None)
        return (not agents or u.config["agent"] in agents) and (not seeds or seed is None or seed in seeds)

    keep: set[str] = set()
    stack = [u.key for u in units if wanted(u)]
    while stack:
        k = stack.pop()
        if k not in keep:
            keep.add(k)
            stack.extend(by_key[k].deps)
    return [u for u in units if u.key in keep]


# ---- state ------------------------------------------------------------------------------------
def state_path(root: Path, u: Unit) -> Path:
    return root / "units" / f"{u.key}.json"


def read_state(root: Path, u: Unit) -> dict:
    try:
        return json.loads(state_path(root, u).read_text())
    except (OSError, ValueError):
        return {}


def _write_state(root: Path, u: Unit, **fields) -> None:
    path = state_path(root, u)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {**read_state(root, u), "key": u.key, "name": u.name, "kind": u.kind, "config": u.config,
             "deps": list(u.deps), "code": u.code, **fields}
    tmp = path.with_suffix(".partial")
    tmp.write_text(json.dumps(state, indent=1))
    tmp.replace(path)


def is_done(root: Path, u: Unit) -> bool:
    return read_state(root, u).get("state") == "done"


def units_to_run(units: list[Unit], root: Path) -> list[Unit]:
    """The units of the plan that are not done and that something not done needs: every unit nothing
    in the plan depends on, and, through the dependencies of those not done, what they need. A
    dependency whose dependants are all done is left alone: a campaign folder restored from its
    committed results has the finished runs but not the demonstrations they were trained on
    (datasets are regenerated, never committed), and collecting them again would change nothing."""
    by_key = {u.key: u for u in units}
    done = {u.key for u in units if is_done(root, u)}
    needed_by_some = {d for u in units for d in u.deps}
    stack = [u.key for u in units if u.key not in needed_by_some]
    seen: set[str] = set()
    while stack:
        k = stack.pop()
        if k in seen or k not in by_key:
            continue
        seen.add(k)
        if k not in done:
            stack.extend(by_key[k].deps)
    return [u for u in units if u.key in seen and u.key not in done]


def _pid_alive(pid: int | None) -> bool:
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    return True


def unit_status(root: Path, u: Unit) -> str:
    """done, running (a live process on this host works on it), interrupted, failed or pending. A
    unit left "running" by another host (a folder carried to another machine) counts as interrupted:
    its pid means nothing here."""
    s = read_state(root, u)
    if s.get("state") == "done":
        return "done"
    if s.get("state") == "running":
        here = s.get("host", socket.gethostname()) == socket.gethostname()
        return "running" if here and _pid_alive(s.get("pid")) else "interrupted"
    return "failed" if s.get("state") == "failed" else "pending"


def unit_folder(root: Path, u: Unit) -> Path:
    return _folder(root, u.kind, u.key)


def _folder(root: Path, kind: str, key: str) -> Path:
    """Where the unit of ``kind`` keyed ``key`` keeps its files (also a dependency's, by its key)."""
    return root / kind / key


def _rate_keys(u: Unit) -> list[str]:
    """Where a unit's measured rate is looked up, most specific first: its kind and algorithm on its
    sub-environment (Empty Town's episodes last five times a merge's; E2E trains faster than LBM),
    its kind and algorithm, its kind."""
    if u.kind == "train":
        algo, where = u.config["train"].get("algo", "lbm"), "+".join(u.config["train"]["scenarios"])
    elif u.kind == "eval":
        algo, where = u.config["algo"], u.config["scenario"]
    else:
        return ["demos"]
    return [f"{u.kind}:{algo}:{where}", f"{u.kind}:{algo}", u.kind]


def _size(u: Unit) -> float:
    if u.kind == "train":
        return u.config["train"]["steps"]
    if u.kind == "eval":
        return u.config["episodes"]
    return u.config["keep"] * len(u.config["variants"])


DEFAULT_RATES = {"train": 1 / 250.0, "eval": 4.0, "demos": 5.0}   # s per step, per episode, per demonstration


def estimate_s(u: Unit, rates: dict[str, float]) -> float:
    """Seconds one core needs for the unit: from the rates measured on this suite's finished units
    (per environment step, per evaluation episode, per demonstration; the most specific one there
    is), else rough defaults."""
    rate = next((rates[k] for k in _rate_keys(u) if k in rates), DEFAULT_RATES[u.kind])
    return _size(u) * rate + (120.0 if u.kind == "train" else 0.0)


def measured_rates(root: Path, units: list[Unit]) -> dict[str, float]:
    totals: dict[str, list[float]] = {}
    for u in units:
        s = read_state(root, u)
        if s.get("state") != "done" or not s.get("wall_s"):
            continue
        for key in _rate_keys(u):
            t = totals.setdefault(key, [0.0, 0.0])
            t[0] += s["wall_s"]
            t[1] += _size(u)
    return {k: w / n for k, (w, n) in totals.items() if n}


# ---- running one unit (in a worker process) ---------------------------------------------------
def run_unit(u: Unit, root: Path, commit: str) -> dict:
    """Run (or resume) one unit; its state file says ``running`` with this process while it does."""
    import torch

    torch.set_num_threads(1)
    started = time.time()
    _write_state(root, u, state="running", pid=os.getpid(), host=socket.gethostname(), started=started)
    folder = unit_folder(root, u)
    folder.mkdir(parents=True, exist_ok=True)
    log = open(folder / "unit.log", "a")
    try:
        if u.kind == "demos":
            _run_demos(u, root, folder)
        elif u.kind == "train":
            _run_train(u, root, folder)
        else:
            _run_eval(u, root, folder, log)
    finally:
        log.close()
    wall = time.time() - started   # of the attempt that finished it (a resumed unit: the rest only)
    _write_state(root, u, state="done", pid=None, wall_s=wall, finished=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 commit=commit)
    return {"key": u.key, "wall_s": wall}


def _run_demos(u: Unit, root: Path, folder: Path) -> None:
    from moddec.common.demos.collect import CollectConfig, ensure_dataset
    from moddec.common.scenarios import expand_scenarios

    ensure_dataset(expand_scenarios(u.config["variants"]), folder,
                   CollectConfig(episodes=u.config["attempts"], keep=u.config["keep"], workers=1))


def build_config(cls, values: dict, where: str = ""):
    """``cls`` (a config dataclass) from a table of the suite file: nested tables fill nested
    configs (``learner = {optimizer = "trpo"}``), lists become tuples; an unknown name is an error."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for name, value in values.items():
        if name not in fields:
            raise SuiteError(f"{where or cls.__name__} has no setting {name!r} (it has {', '.join(fields)})")
        f = fields[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if isinstance(value, dict) and dataclasses.is_dataclass(default):
            nested = build_config(type(default), value, f"{where or cls.__name__}.{name}")
            value = dataclasses.replace(default, **{k: getattr(nested, k) for k in value})
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise SuiteError(f"{where or cls.__name__}: {e}") from None


def _train_config(u: Unit, root: Path):
    from moddec.learner.trainer import TrainConfig

    values = {**u.config["train"], "dataset": str(_folder(root, "demos", u.config["dataset"])),
              "out": str(unit_folder(root, u))}
    return build_config(TrainConfig, values, u.name)


def _run_train(u: Unit, root: Path, folder: Path) -> None:
    from moddec.learner.trainer import Trainer

    cfg = _train_config(u, root)
    checkpoint = folder / "checkpoint.pt"
    resume = checkpoint if checkpoint.exists() else None
    if resume is None:
        (folder / "metrics.csv").unlink(missing_ok=True)
    trainer = Trainer(cfg, resume=resume)
    try:
        trainer.prepare()
        if resume is not None:      # rows logged after the checkpoint are logged again as the run repeats them
            _truncate_metrics(folder / "metrics.csv", trainer.iteration)
        trainer.train(tensorboard=False)
    finally:
        trainer.close()
    _drop_replay(checkpoint)


def _drop_replay(path: Path) -> None:
    """A finished run's checkpoint without the discriminator's replay of recent policy batches (about
    4.5 MB of a 5 MB checkpoint): only a resumed run needs it, and a finished unit is never resumed,
    so the checkpoints a campaign commits stay at about 0.4 MB."""
    from moddec.common.models.checkpoint import read_checkpoint_file, write_checkpoint_file

    if path.exists():
        state = read_checkpoint_file(path)
        if state.pop("policy_replay", None) is not None:
            write_checkpoint_file(path, state)


def _truncate_metrics(path: Path, iterations: int) -> None:
    if not path.exists():
        return
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:1 + iterations]))


def _episode_rows(path: Path) -> list[dict]:
    """The episodes written so far (a line cut short by a kill is dropped: it is run again)."""
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except ValueError:
                break
    return rows


def _run_eval(u: Unit, root: Path, folder: Path, log) -> None:
    from moddec.common.evaluation import make_runner
    from moddec.common.scenarios import expand_scenarios
    from moddec.common.sim.scene import Scene

    c = u.config
    checkpoint = None if c["run"] is None else str(_folder(root, "train", c["run"]) / "checkpoint.pt")
    runner = make_runner(c["algo"], checkpoint, c["greedy"])
    path = folder / "episodes.jsonl"
    rows = _episode_rows(path)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))   # without a torn last line
    variant = expand_scenarios([c["scenario"]])[0]
    scene = Scene(variant, visuals=False)
    try:
        with open(path, "a") as fh:
            for i in range(len(rows), c["episodes"]):
                metrics, ego_path = runner(scene, c["seed"] + i)
                row = metrics.as_dict()
                if i == 0:   # the trajectory figure's path, every ``path_stride`` ticks
                    stride = max(1, len(ego_path) // 400)
                    row["path"] = [[round(float(x), 3), round(float(y), 3)] for x, y in ego_path[::stride]]   # mm: speeds from it
                    row["path_stride"] = stride
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
                print(f"{u.name}: episode {i + 1}/{c['episodes']} {row['reason']}", file=log, flush=True)
    finally:
        scene.close()


# ---- the scheduler ----------------------------------------------------------------------------
def git_commit() -> str:
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).parent)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10, cwd=Path(__file__).parent).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_suite(units: list[Unit], root: Path, jobs: int, progress=None, echo=print) -> list[str]:
    """Run every unit that is not done, ``jobs`` at a time, each once its dependencies are done;
    returns the keys of the units that failed (their dependants are skipped)."""
    from concurrent.futures import FIRST_COMPLETED, wait

    from moddec.common.workers import process_pool

    commit = git_commit()
    by_key = {u.key: u for u in units}
    todo = units_to_run(units, root)
    rates = measured_rates(root, units)
    failed: set[str] = set()
    running: dict = {}
    with process_pool(jobs) as pool:
        while todo or running:
            for u in list(todo):
                if len(running) >= max(1, jobs):
                    break
                status = unit_status(root, u)
                if status == "done":     # finished meanwhile (another suite process on the same folder)
                    todo.remove(u)
                    echo(f"done {u.name} already")
                    if progress is not None:
                        progress.update(1)
                elif status == "running":   # another suite process works on it: left to that one
                    continue
                elif any(d in failed for d in u.deps):
                    todo.remove(u)
                    failed.add(u.key)
                    echo(f"skipped {u.name}: a unit it needs failed")
                elif all(is_done(root, by_key[d]) for d in u.deps):
                    todo.remove(u)
                    running[pool.submit(run_unit, u, root, commit)] = u
                    echo(f"started {u.name} ({u.key}; about {_duration(estimate_s(u, rates))})")
            if not running:
                elsewhere = [u for u in todo if unit_status(root, u) == "running"]
                if elsewhere:     # wait for the other process, then take what it leaves
                    time.sleep(5.0)
                    continue
                if todo:   # what is left waits on units outside this plan
                    for u in todo:
                        echo(f"skipped {u.name}: it needs units that are not done")
                break
            finished, _ = wait(list(running), timeout=5.0, return_when=FIRST_COMPLETED)
            for fut in finished:
                u = running.pop(fut)
                try:
                    res = fut.result()
                    echo(f"done {u.name} in {_duration(res['wall_s'])}")
                    if progress is not None:
                        progress.update(1)
                except Exception as e:       # noqa: BLE001 - one failed unit must not stop the others
                    failed.add(u.key)
                    _write_state(root, u, state="failed", pid=None, error=f"{type(e).__name__}: {e}")
                    echo(f"FAILED {u.name}: {type(e).__name__}: {e}")
    return sorted(failed)


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h"


def _share_done(root: Path, u: Unit) -> float:
    """How far a started unit has come: updates logged of a training run, episodes of an evaluation."""
    folder = unit_folder(root, u)
    try:
        if u.kind == "train":
            t = u.config["train"]
            total = t["steps"] // t.get("batch", 512)
            with open(folder / "metrics.csv") as fh:
                return min(1.0, max(0, sum(1 for _ in fh) - 1) / total) if total else 0.0
        if u.kind == "eval":
            return min(1.0, len(_episode_rows(folder / "episodes.jsonl")) / u.config["episodes"])
    except OSError:
        pass
    return 0.0


def status_lines(units: list[Unit], root: Path, jobs: int) -> list[str]:
    rates = measured_rates(root, units)
    lines, left = [], 0.0
    counts: dict[str, int] = {}
    to_run = {u.key for u in units_to_run(units, root)}
    for u in units:
        st = unit_status(root, u)
        if st != "done" and u.key not in to_run:
            st = "not needed"     # what it would make is made: every unit that needs it is done
        counts[st] = counts.get(st, 0) + 1
        if st == "not needed":
            lines.append(f"{st:11s} {u.kind:5s} {u.name:58s} {u.key}  its dependants are done")
            continue
        s = read_state(root, u)
        share = 0.0 if st == "done" else _share_done(root, u)
        cost = (f"took {_duration(s['wall_s'])}" if st == "done" else
                f"about {_duration(estimate_s(u, rates))}" + (f", {100 * share:.0f} % done" if share else ""))
        if st != "done":
            left += (1.0 - share) * estimate_s(u, rates)
        lines.append(f"{st:11s} {u.kind:5s} {u.name:58s} {u.key}  {cost}")
    summary = ", ".join(f"{n} {k}" for k, n in sorted(counts.items()))
    lines.append(f"{len(units)} units: {summary}; left: about {_duration(left)} of one core, "
                 f"{_duration(left / max(1, jobs))} on {jobs} workers")
    return lines


# ---- the report -------------------------------------------------------------------------------
def _episode_metric(rows: list[dict], metric: str) -> float:
    """One run's value of ``metric`` over its episodes (``_episode_values``, NaN left out): rates
    in %, time taken over successes, the minimum time-to-collision as the median over the episodes
    that had a car to collide with (a mean would be ruled by a few episodes that only ever saw a
    distant, barely closing car), the others as means."""
    import numpy as np

    vals = _episode_values(rows, metric)
    vals = vals[np.isfinite(vals)]
    if not len(vals):
        return math.nan
    return float(np.median(vals) if metric == "min_ttc" else vals.mean())


def report_rows(suite: Suite, units: list[Unit], root: Path) -> tuple[list[dict], dict]:
    """Rows of results.json for the finished evaluations, and per (table, scenario, agent) why a cell
    is missing."""
    by_name = {u.name: u for u in units}
    rows, missing = [], {}
    for e in suite.experiments:
        pooled: dict[tuple[str, str], list[list[dict]]] = {}   # (label, agent) -> episodes per training seed
        labels = e.all_labels()
        agents = ([] if e.curves else [(a, False) for a in e.agents] + [(a, True) for a in e.greedy]) \
            + [(a, False) for a in e.fixed]
        for label in labels:
            for agent, greedy in agents:
                shown = agent + (" (greedy)" if greedy else "")
                names = ([eval_name(agent, label)] if agent in e.fixed else
                         [eval_name(agent, label, e.policy_of(label), s, greedy) for s in e.agents[agent]])
                per_seed, episodes = [], 0
                for n in names:
                    u = by_name.get(n)
                    if u is None or not is_done(root, u):
                        continue
                    ep = _episode_rows(unit_folder(root, u) / "episodes.jsonl")
                    per_seed.append(ep)
                    episodes = len(ep)
                if len(per_seed) < len(names):
                    missing[(e.name, label, shown)] = (len(per_seed), len(names))   # runs evaluated, runs planned
                if not per_seed:
                    continue
                pooled[(label, shown)] = per_seed
                for metric in METRICS:
                    vals = [_episode_metric(ep, metric) for ep in per_seed]
                    finite = [v for v in vals if math.isfinite(v)]
                    mean = sum(finite) / len(finite) if finite else math.nan
                    std = math.sqrt(sum((v - mean) ** 2 for v in finite) / len(finite)) if len(finite) > 1 else 0.0
                    rows.append({"table": e.name, "scenario": label, "agent": shown, "metric": metric,
                                 "mean": None if not math.isfinite(mean) else round(mean, 4),
                                 "std": None if not finite else round(std, 4), "seeds": len(per_seed),
                                 "episodes": episodes})
        if e.curves:
            rows += _curve_rows(e, by_name, root, rows)
        elif "lbm" in e.agents:
            rows += _differences(e, labels, pooled)
    return rows, missing


def _learning_curves(e: Experiment, by_name: dict, root: Path, policy: str, agent: str) -> list[list[dict]]:
    """The held-out evaluations logged while each finished training run of ``agent`` trained (per seed)."""
    import csv

    out = []
    for seed in e.agents[agent]:
        u = by_name.get(f"train/{agent}/{policy}/seed{seed}/curve")
        if u is None or not is_done(root, u):
            continue
        with open(unit_folder(root, u) / "metrics.csv") as fh:
            rows, wall = [], 0.0
            for r in csv.DictReader(fh):
                wall += float(r["wall_s"])
                value = r.get("eval_success_rate") or "nan"     # "nan" on the updates without an evaluation
                if math.isfinite(float(value)):
                    rows.append({"env_steps": int(r["env_steps"]), "wall_s": wall,
                                 "success": 100.0 * float(r["eval_success_rate"]), "jerk": float(r["eval_jerk"])})
        out.append(rows)
    return out


def _curve_rows(e: Experiment, by_name: dict, root: Path, rows: list[dict]) -> list[dict]:
    """Per trained policy and agent: environment steps until the held-out success during training
    first reached 90 % of the expert's (on the policy's hardest sub-environment), mean over the seeds
    that reached it; ``reached`` says how many of the finished seeds did."""
    expert = {r["scenario"]: r["mean"] for r in rows
              if r["table"] == e.name and r["agent"] == "expert" and r["metric"] == "success"}
    out = []
    for policy, _, labels in e.policies():
        if not all(lb in expert for lb in labels):
            continue
        target = 0.9 * min(expert[lb] for lb in labels)
        for agent in e.agents:
            curves = _learning_curves(e, by_name, root, policy, agent)
            if not curves:
                continue
            hits = [next((r["env_steps"] for r in c if r["success"] >= target - 1e-9), None) for c in curves]
            reached = [h for h in hits if h is not None]
            mean = sum(reached) / len(reached) if reached else None
            std = math.sqrt(sum((h - mean) ** 2 for h in reached) / len(reached)) if reached else None
            out.append({"table": e.name, "scenario": policy, "agent": agent, "metric": "steps_to_90pct_expert_success",
                        "mean": mean, "std": std, "seeds": len(curves), "episodes": e.curves[1], "reached": len(reached),
                        "target": round(target, 2)})
    return out


def plot_curves(suite: Suite, units: list[Unit], root: Path, folder: Path) -> list[Path]:
    """Learning curves of the experiments with ``curves``: held-out success and jerk against
    environment steps and against wall-clock, mean over seeds with the min-max band;
    ``folder/curves_<policy>.png``."""
    import numpy as np

    from moddec.common.sim.plots import plt, save_figure

    by_name = {u.name: u for u in units}
    written = []
    for e in suite.experiments:
        if not e.curves:
            continue
        for policy, _, _ in e.policies():
            per_agent = {a: c for a in e.agents if (c := _learning_curves(e, by_name, root, policy, a))}
            if not per_agent:
                continue
            fig, axes = plt.subplots(2, 2, figsize=(11, 7), squeeze=False)
            for agent, curves in per_agent.items():
                n = min(len(c) for c in curves)
                if n == 0:
                    continue
                for row, key in enumerate(("success", "jerk")):
                    y = np.array([[r[key] for r in c[:n]] for c in curves])
                    for col, xkey in enumerate(("env_steps", "wall_s")):
                        x = np.mean([[r[xkey] for r in c[:n]] for c in curves], axis=0)
                        ax = axes[row][col]
                        (line,) = ax.plot(x, y.mean(axis=0), lw=1.4, label=f"{agent} ({len(curves)} seeds)")
                        ax.fill_between(x, y.min(axis=0), y.max(axis=0), color=line.get_color(), alpha=0.2)
            for row, name in enumerate(("held-out success %", "held-out |jerk| m/s³")):
                axes[row][0].set_ylabel(name)
            axes[1][0].set_xlabel("environment steps")
            axes[1][1].set_xlabel("wall-clock s (one core)")
            axes[0][0].legend(fontsize=7)
            fig.suptitle(f"{policy}: every {e.curves[0]} updates, {e.curves[1]} episodes per sub-environment", fontsize=10)
            written.append(save_figure(fig, folder / f"curves_{policy.replace('@', '_').replace('+', '-')}.png"))
    return written


DIFF_METRICS = ("success", "collision", "time_taken", "mean_abs_jerk")
BOOTSTRAP = 2000


def _episode_values(rows: list[dict], metric: str):
    """Per-episode values of ``metric``, NaN where an episode has none: rates as 0 or 100, time
    taken NaN where the episode failed, route completion in %."""
    import numpy as np

    if metric in ("collision", "success"):
        return np.array([100.0 * bool(r[metric]) for r in rows])
    if metric == "time_taken":
        return np.array([r["time_taken"] if r["success"] else np.nan for r in rows], dtype=float)
    scale = 100.0 if metric == "route_completion" else 1.0
    return np.array([np.nan if r.get(metric) is None else scale * r[metric] for r in rows], dtype=float)


def _differences(e: Experiment, labels: list[str], pooled: dict) -> list[dict]:
    """LBM minus each other agent, per sub-environment, for success, collision, time and jerk: the
    observed difference of the agents' values (run values averaged over training seeds) with a
    95 % hierarchical bootstrap interval (training seeds resampled, then episodes within each; a
    fixed seed, so the report is reproducible). Rows of table ``<experiment>:lbm-minus``."""
    import warnings

    import numpy as np

    rng = np.random.default_rng(0)
    out = []

    def table(runs: list[list[dict]], metric: str):
        n = max(len(r) for r in runs)
        x = np.full((len(runs), n), np.nan)
        for i, r in enumerate(runs):
            x[i, :len(r)] = _episode_values(r, metric)
        return x, np.array([len(r) for r in runs])

    def observed(x):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return float(np.nanmean(np.nanmean(x, axis=1)))

    def boot(x, sizes):
        seeds = rng.integers(len(sizes), size=(BOOTSTRAP, len(sizes)))                     # (B, S)
        eps = (rng.random((BOOTSTRAP, len(sizes), x.shape[1])) * sizes[seeds][..., None]).astype(np.intp)
        vals = x[seeds[..., None], eps]                                                     # (B, S, n)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmean(np.nanmean(vals, axis=2), axis=1)                             # (B,)

    for label in labels:
        lbm = pooled.get((label, "lbm"))
        if not lbm:
            continue
        for (other_label, agent), runs in pooled.items():
            if other_label != label or agent == "lbm":
                continue
            for metric in DIFF_METRICS:
                (xa, na), (xb, nb) = table(lbm, metric), table(runs, metric)
                diff = observed(xa) - observed(xb)
                d = boot(xa, na) - boot(xb, nb)
                d = d[np.isfinite(d)]
                fin = math.isfinite(diff) and len(d) > 0
                lo, hi = np.percentile(d, [2.5, 97.5]) if fin else (math.nan, math.nan)
                out.append({"table": f"{e.name}:lbm-minus", "scenario": label, "agent": agent, "metric": metric,
                            "mean": round(diff, 4) if fin else None, "std": round(float(d.std()), 4) if fin else None,
                            "seeds": len(lbm), "episodes": len(lbm[0]),
                            "ci_low": round(float(lo), 4) if fin else None, "ci_high": round(float(hi), 4) if fin else None})
    return out


def evaluate_command(u: Unit, out: str = "OUT") -> str:
    """The ``moddec evaluate`` command that drives an evaluation unit's episodes again (the same
    seeds, the checkpoint of its training run under the suite's output folder ``out``), writing
    to ``outputs/recreated/KEY``: its rows are the unit's, field for field, at the unit's commit."""
    import shlex

    c = u.config
    checkpoint = "" if c["run"] is None else " --checkpoint " + shlex.quote(f"{out}/train/{c['run']}/checkpoint.pt")
    return (f"moddec evaluate -a {c['algo']}{checkpoint} -s {c['scenario']} -n {c['episodes']} --seed {c['seed']}"
            + (" --greedy" if c["greedy"] else "") + f" --out outputs/recreated/{u.key}")


def _commands(e: Experiment, by_name: dict, root: Path, out: str) -> list[str]:
    """The commands that re-create a table's cells from its finished evaluations."""
    lines = []
    agents = [(a, False) for a in e.agents] + [(a, True) for a in e.greedy] + [(a, False) for a in e.fixed]
    for label in e.all_labels():
        for agent, greedy in agents:
            names = ([eval_name(agent, label)] if agent in e.fixed else
                     [eval_name(agent, label, e.policy_of(label), s, greedy) for s in e.agents[agent]])
            for n in names:
                u = by_name.get(n)
                if u is not None and is_done(root, u):
                    lines.append(f"{n}: {evaluate_command(u, out)}")
    return lines


def report_markdown(suite: Suite, rows: list[dict], missing: dict, units: list[Unit], root: Path,
                    out_name: str = "OUT") -> str:
    cell = {(r["table"], r["scenario"], r["agent"], r["metric"]): r for r in rows}
    by_name = {u.name: u for u in units}
    done = [read_state(root, u) for u in units if is_done(root, u)]
    commits = sorted({s.get("commit", "?") for s in done})
    dates = sorted(s.get("finished", "")[:10] for s in done if s.get("finished"))
    out = [BEGIN, "", "## The paper's evaluation (`moddec paper`)", "",
           f"Written by `moddec paper --report` from the units in its output folder: commit(s) "
           f"{', '.join(commits) or '–'}, finished {dates[0] if dates else '–'} to {dates[-1] if dates else '–'}. "
           f"{suite.episodes} held-out episodes per sub-environment (seeds {suite.eval_seed}–"
           f"{suite.eval_seed + suite.episodes - 1}, disjoint from demonstrations and training); trained agents "
           f"as mean ± std over their training seeds (the number planned in the agent's column head, the number "
           f"measured after a cell that has fewer); per run, rates over all "
           f"episodes, time over successes, comfort over all, route completion over all, minimum time-to-collision "
           f"the median over episodes with a car ahead; a dash is a cell "
           f"whose evaluations are not done yet, and the list under each table says which.", ""]
    for e in suite.experiments:
        labels = e.all_labels()
        trained = [] if e.curves else ([(a, f"{a} (n={len(s)})") for a, s in e.agents.items()]
                                       + [(f"{a} (greedy)", f"{a} greedy (n={len(e.agents[a])})") for a in e.greedy])
        agents = trained + [(a, a) for a in e.fixed]
        out += [f"### {e.title}", ""]
        if not any(r["table"] in (e.name, f"{e.name}:lbm-minus") for r in rows):
            out += ["None of this table's evaluations is done yet.", ""] + ([e.claim, ""] if e.claim else [])
            continue
        if e.curves:
            reach = [r for r in rows if r["table"] == e.name and r["metric"] == "steps_to_90pct_expert_success"]
            out += [f"Environment steps until the held-out success during training (every {e.curves[0]} updates, "
                    f"{e.curves[1]} episodes per sub-environment) first reached 90 % of the expert's success on the "
                    "policy's hardest sub-environment; mean ± std over the seeds that reached it.", "",
                    "| policy | agent | target % | steps | seeds that reached it |", "|---|---|---:|---:|---:|"]
            for r in reach:
                steps = "not reached" if r["mean"] is None else f"{r['mean']:,.0f} ± {r['std']:,.0f}"
                out.append(f"| {r['scenario']} | {r['agent']} | {r['target']:.0f} | {steps} | {r['reached']} of {r['seeds']} |")
            if not reach:
                out.append("| – | – | – | not measured yet | – |")
            out += ["", "The expert's success, for the targets:", ""]
        out += ["| scenario | metric | " + " | ".join(h for _, h in agents) + " |",
                "|---|---|" + "---:|" * len(agents)]
        for label in labels:
            if not any((e.name, label, a, m) in cell for a, _ in agents for m in METRICS):
                continue    # nothing measured here yet: the list under the table names it
            for k, (metric, (title, digits)) in enumerate(METRICS.items()):
                cells = []
                for a, _ in agents:
                    r = cell.get((e.name, label, a, metric))
                    if r is None or r["mean"] is None:
                        cells.append("–")
                    else:
                        planned = len(e.agents.get(a.replace(" (greedy)", ""), (0,)))
                        text = (f"{r['mean']:.{digits}f} ± {r['std']:.{digits}f}" if r["seeds"] > 1
                                else f"{r['mean']:.{digits}f}")
                        cells.append(text + (f" (n={r['seeds']})" if r["seeds"] < planned else ""))
                out.append(f"| {label if k == 0 else ''} | {title} | " + " | ".join(cells) + " |")
        diffs = [r for r in rows if r["table"] == f"{e.name}:lbm-minus"]
        if diffs:
            others = list(dict.fromkeys(r["agent"] for r in diffs))
            by = {(r["scenario"], r["agent"], r["metric"]): r for r in diffs}
            out += ["", "LBM minus each agent (95 % hierarchical bootstrap interval over training seeds and episodes):", "",
                    "| scenario | metric | " + " | ".join(f"lbm − {a}" for a in others) + " |",
                    "|---|---|" + "---:|" * len(others)]
            for label in labels:
                if not any((label, a, m) in by for a in others for m in DIFF_METRICS):
                    continue
                for k, metric in enumerate(DIFF_METRICS):
                    title, digits = METRICS[metric]
                    cells = []
                    for a in others:
                        r = by.get((label, a, metric))
                        cells.append("–" if r is None or r["mean"] is None else
                                     f"{r['mean']:+.{digits}f} [{r['ci_low']:+.{digits}f}, {r['ci_high']:+.{digits}f}]")
                    out.append(f"| {label if k == 0 else ''} | {title} | " + " | ".join(cells) + " |")
        gaps: dict[str, list[tuple[str, int, int]]] = {}   # agent -> (sub-environment, runs evaluated, planned)
        for (t, label, agent), (got, planned) in missing.items():
            if t == e.name:
                gaps.setdefault(agent, []).append((label, got, planned))
        out.append("")
        if e.claim:
            out += [e.claim, ""]
        if gaps:
            def gap(agent: str, ls: list[tuple[str, int, int]]) -> str:
                none = [lb for lb, got, _ in ls if got == 0]
                if len(none) == len(labels):
                    return f"{agent}: not evaluated yet"
                part = [f"{lb} ({got} of {planned} training seeds)" for lb, got, planned in ls if got]
                return f"{agent}: " + "; ".join(([f"nothing yet on {', '.join(none)}"] if none else []) + part)
            out += ["Not yet measured (evaluations not done), per agent: " + " · ".join(
                gap(agent, ls) for agent, ls in gaps.items()) + ".", ""]
        commands = [] if e.curves else _commands(e, by_name, root, out_name)
        if commands:
            out += ["<details><summary>The commands that re-create this table's cells (at the commit of their "
                    f"units; {out_name}: the suite's output folder)</summary>", "", "```",
                    *commands, "```", "", "</details>", ""]
    out.append(END)
    return "\n".join(out) + "\n"


def plot_trajectories(suite: Suite, units: list[Unit], root: Path, folder: Path) -> list[Path]:
    """The paper's Fig. 4 per sub-environment: the first evaluation episode of each agent (training
    seed 0), its path and its speed over time, overlaid; ``folder/trajectories_<label>.png``."""
    import numpy as np

    from moddec.common.config import SimConfig
    from moddec.common.sim.plots import plt, save_figure

    tick = SimConfig().tick
    by_name = {u.name: u for u in units}
    written, drawn = [], set()
    for e in suite.experiments:
        for label in e.all_labels():
            if label in drawn:    # one figure per sub-environment: the first experiment's (Table 1's)
                continue
            curves = []
            for agent in [*e.agents, *e.fixed]:
                name = (eval_name(agent, label) if agent in e.fixed
                        else eval_name(agent, label, e.policy_of(label), e.agents[agent][0]))
                u = by_name.get(name)
                if u is None or not is_done(root, u):
                    continue
                first = next(iter(_episode_rows(unit_folder(root, u) / "episodes.jsonl")), None)
                if first and first.get("path"):
                    curves.append((agent, first))
            if not curves:
                continue
            drawn.add(label)
            fig, (ax_xy, ax_v) = plt.subplots(1, 2, figsize=(11, 4.5))
            for agent, row in curves:
                xy = np.asarray(row["path"], dtype=float)
                dt = row.get("path_stride", 1) * tick
                speed = np.hypot(*np.diff(xy, axis=0).T) / dt * 3.6
                (line,) = ax_xy.plot(xy[:, 0], xy[:, 1], lw=1.4, label=f"{agent} ({row['reason']})")
                ax_v.plot(np.arange(1, len(xy)) * dt, speed, lw=1.2, color=line.get_color())
            ax_xy.set_aspect("equal", adjustable="datalim")
            ax_xy.set_xlabel("x (m)")
            ax_xy.set_ylabel("y (m)")
            ax_xy.legend(fontsize=7)
            ax_v.set_xlabel("time (s)")
            ax_v.set_ylabel("speed (km/h)")
            fig.suptitle(f"{label}: episode seed {suite.eval_seed}", fontsize=10)
            written.append(save_figure(fig, folder / f"trajectories_{label.replace('@', '_')}.png"))
    return written


def write_report(suite: Suite, units: list[Unit], root: Path, results: Path) -> tuple[Path, Path]:
    """``results/results.json`` (the rows), the suite's section of ``results/results.md`` and the
    trajectory figures in ``results/paper/``."""
    rows, missing = report_rows(suite, units, root)
    figures = plot_trajectories(suite, units, root, results / "paper") + plot_curves(suite, units, root, results / "paper")
    results.mkdir(parents=True, exist_ok=True)
    js = results / "results.json"
    js.write_text(json.dumps(rows, indent=1) + "\n")
    md = results / "results.md"
    section = report_markdown(suite, rows, missing, units, root, str(root))
    if figures:   # the figures, linked under the section's last table
        links = " · ".join(f"[{f.stem}](paper/{f.name})" for f in figures)
        section = section.replace(END, f"Figures (trajectories: the paper's Fig. 4, each agent's first evaluation episode; "
                                       f"curves: learning curves): {links}\n\n{END}")
    text = md.read_text() if md.exists() else ""
    if BEGIN in text and END in text:
        text = text[:text.index(BEGIN)] + section + text[text.index(END) + len(END) + 1:]
    else:
        text = text + ("\n" if text and not text.endswith("\n") else "") + section
    md.write_text(text)
    return js, md


# ---- the command ------------------------------------------------------------------------------


@click.command("paper")
@click.option("--suite", "suite_file", type=click.Path(dir_okay=False, path_type=Path), default=SUITE_FILE,
              show_default=True, help="The suite file (TOML): agents and experiments.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("outputs/paper"), show_default=True,
              help="Where units keep their state, runs, evaluations and demonstrations.")
@click.option("--results", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the report writes results.json and its section of results.md (default: docs for the "
                   "packaged suite, OUT/report for another suite file, so that a trial suite leaves docs alone).")
@click.option("--only", multiple=True, help="Only this experiment (repeatable).")
@click.option("--agent", "agents", multiple=True,
              help="Only this agent's units (repeatable; trained or fixed, e.g. lbm, rule-based): a first pass of a table.")
@click.option("--seed", "seeds", type=int, multiple=True, help="Only this training seed's units (repeatable).")
@click.option("--jobs", "-j", type=int, default=os.cpu_count() or 1, show_default=True,
              help="Units run side by side, one core each.")
@click.option("--status", is_flag=True, help="List every unit with its state and cost; run nothing.")
@click.option("--report", "report_only", is_flag=True, help="Write the report from what is done; run nothing.")
@click.option("--code", default=None, metavar="VERSION",
              help="With --report or --status: the units of this code version (the \"code\" of a unit's state file) "
                   "instead of this checkout's, to report a pass made at another commit (a committed campaign folder).")
def paper(suite_file, out, results, only, agents, seeds, jobs, status, report_only, code) -> None:
    """The paper's evaluation: every training run and evaluation of the suite as a unit keyed by its
    configuration and code; finished units are kept, interrupted ones resume. Stop it at any moment
    (Ctrl-C) and run it again to continue."""
    from moddec.common.progress import progress
    from moddec.errors import ModdecError

    if code is not None and not (status or report_only):
        raise ModdecError("--code is for --report and --status only: units run with this checkout's code")
    try:
        suite = load_suite(suite_file)
        units = plan_units(suite, code or code_version(), tuple(only))
        known = {*suite.agents, *(a for e in suite.experiments for a in e.fixed)}
        if set(agents) - known:
            raise SuiteError(f"no agent named {', '.join(sorted(set(agents) - known))} (the suite has "
                             f"{', '.join(sorted(known))})")
    except SuiteError as e:
        raise ModdecError(str(e)) from None
    chosen = select_units(units, tuple(agents), tuple(seeds))
    if status:
        for line in status_lines(chosen, out, jobs):
            click.echo(line)
        return
    if not report_only:
        todo = units_to_run(chosen, out)
        click.echo(status_lines(chosen, out, jobs)[-1])
        with progress(total=len(todo), desc="units", unit="unit") as bar:
            failed = run_suite(chosen, out, jobs, progress=bar, echo=click.echo)
        if failed:
            click.echo(f"{len(failed)} units failed or were skipped; their logs are in {out}/<kind>/<key>/unit.log")
    if results is None:
        results = Path("docs") if Path(suite_file).resolve() == Path(SUITE_FILE).resolve() else out / "report"
    js, md = write_report(suite, units, out, results)
    click.echo(f"wrote {js} and the suite's section of {md}")
