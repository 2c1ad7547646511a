"""``moddec train``: the single-process trainer."""

from __future__ import annotations

from pathlib import Path

import click

from moddec.errors import ModdecError, scenario_list
from moddec.options import config_option


TC = "moddec.learner.trainer:TrainConfig"   # the defaults of every training option


def _train_option(flag: str, field: str, help: str, *decls, env: bool = True, **kw):
    """An option of TrainConfig's ``field`` (dotted into nested configs); env var MODDEC_<FLAG>."""
    envvar = "MODDEC_" + flag.split("/")[0].lstrip("-").replace("-", "_").upper() if env else None
    return config_option(flag, *decls, source=f"{TC}.{field}", help=help, envvar=envvar, **kw)


TRAIN_OPTIONS = [
    _train_option("--scenario", "scenarios", "Scenario name or NAME@SPEED; repeat to mix several into one policy "
                  "(distillation).", "-s", "scenarios", multiple=True),
    _train_option("--algo", "algo", "lbm: GAIL through the planner and controller; e2e: GAIL on controls; "
                  "bc: behaviour cloning.", type=click.Choice(["lbm", "e2e", "bc"])),
    _train_option("--steps", "steps", "Environment steps (bc: ignored)."),
    _train_option("--batch", "batch", "Steps per update."),
    _train_option("--seed", "seed", "Training seed."),
    _train_option("--dataset", "dataset", "An existing demonstration dataset (default: the one in --demos-dir).",
                  type=click.Path(file_okay=False)),
    _train_option("--demos-dir", "demos_dir", "Where demonstrations are collected on first use and then reused.",
                  type=click.Path(file_okay=False)),
    _train_option("--demo-keep", "demo_keep", "Demonstrations per sub-environment when collecting (the paper: 100 of 1000)."),
    click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
                 help="Run folder (default outputs/train/ALGO_SCENARIOS)."),
    _train_option("--window", "learner.gail.window",
                  "Controls the discriminator sees (the last N); > 1 helps it tell goal distances apart."),
    _train_option("--grad-penalty", "learner.gail.grad_penalty",
                  "Weight of the discriminator's zero-centred gradient penalty (larger: a smoother, weaker D)."),
    _train_option("--disc-replay", "learner.gail.policy_replay",
                  "Batches of policy steps the discriminator draws from (this update's and the N-1 before): one batch "
                  "covers one stretch of road; more spread D over many road positions (1: this update's only)."),
    _train_option("--state-baseline/--no-state-baseline", "learner.gail.state_baseline",
                  "Reward -log D(s, u) + log D_s(s), D_s a state-only discriminator: what the control adds to the "
                  "state's judgement."),
    _train_option("--disc-inputs", "learner.gail.disc_inputs",
                  "What the discriminator sees of the state, comma-separated: blocks (lanes, vehicles, ego, route) or "
                  "elements (ego.speed; default all), repeatable. Without lanes it cannot tell where on the road the car is.",
                  multiple=True),
    _train_option("--optimizer", "learner.optimizer", "Policy step: PPO (clipped) or TRPO (the paper's; KL limit 0.01).",
                  type=click.Choice(["ppo", "trpo"])),
    _train_option("--eval-every", "eval_every",
                  "Updates between held-out evaluations (success, collisions, jerk in metrics.csv; 0: none)."),
    _train_option("--eval-episodes", "eval_episodes", "Episodes per sub-environment per evaluation."),
    _train_option("--warm-start", "warm_start",
                  "LBM: epochs of pre-training on decisions inferred from the demonstrations before GAIL (0: none)."),
    _train_option("--bc-warm-start", "bc_warm_start",
                  "E2E: epochs of behaviour cloning of the demonstrations' controls before GAIL (0: none)."),
    _train_option("--safety-masks/--no-safety-masks", "safety_masks",
                  "LBM: mask RSS-unsafe speeds and lane changes (moddec's; --no-safety-masks: the road's rules only, as in "
                  "the paper; single process only).", env=False),
    _train_option("--junction-safety/--no-junction-safety", "junction_safety",
                  "LBM: the safety masks also yield at junctions to traffic with priority, stopping at the line "
                  "(--no-junction-safety: single process only).", env=False),
    _train_option("--anchor", "anchor",
                  "LBM with warm start: weight of the inferred decisions' likelihood after each update, halved every "
                  "25 updates down to --anchor-floor (behaviour cloning as a regulariser; 0: none)."),
    _train_option("--anchor-floor", "anchor_floor",
                  "The fraction of --anchor that its halving stops at (1: constant; 0: fades out)."),
    _train_option("--hold", "hold",
                  "LBM: a new decision every N ticks (re-planned every tick in between; held ticks train the value only)."),
    _train_option("--commit", "commit",
                  "LBM: a decision holds until its goal is driven, another car is ahead, a junction is entered or left "
                  "or the masks forbid it, N ticks at most (0: no commitment, a decision every --hold ticks)."),
    _train_option("--infer-episodes", "infer.max_episodes",
                  "Warm start: demonstrations per sub-environment to infer decisions from (0: all; cached)."),
]


def train_options(f):
    """The options every training entry point shares (single process, distributed learner, launcher)."""
    for option in reversed(TRAIN_OPTIONS):
        f = option(f)
    return f


def train_config(scenarios, algo, steps, batch, seed, dataset, demos_dir, demo_keep, out, window, grad_penalty, optimizer,
                 eval_every, eval_episodes, warm_start, anchor, anchor_floor, infer_episodes, disc_replay,
                 state_baseline, disc_inputs, **rest):
    """One TrainConfig from the shared options; ValueError names what is wrong."""
    from moddec.common.demos.inference import InferenceConfig
    from moddec.learner.algo import LearnerConfig
    from moddec.learner.gail import GAILConfig
    from moddec.learner.trainer import TrainConfig

    if window < 1:
        raise ValueError(f"--window must be at least 1, got {window}")
    out = out or Path("outputs/train") / f"{algo}_{'+'.join(s.replace('@', '_') for s in scenarios)}"
    disc_inputs = tuple(x.strip() for item in disc_inputs for x in item.split(",") if x.strip())
    gail = GAILConfig(window=window, grad_penalty=grad_penalty, policy_replay=disc_replay,
                      state_baseline=state_baseline, disc_inputs=tuple(disc_inputs))  # the configs validate the values
    return TrainConfig(scenarios=tuple(scenarios), algo=algo, steps=steps, batch=batch, seed=seed, dataset=dataset or None,
                       demos_dir=demos_dir, demo_keep=demo_keep, eval_every=eval_every, eval_episodes=eval_episodes,
                       infer=InferenceConfig(max_episodes=infer_episodes), anchor=anchor, anchor_floor=anchor_floor,
                       warm_start=warm_start, out=str(out), learner=LearnerConfig(gail=gail, optimizer=optimizer), **rest)


def _given(**options) -> dict:
    """The options given on the command line; the others keep their config's default."""
    return {k: v for k, v in options.items() if v is not None}


@click.command()
@train_options
@config_option("--envs", source=f"{TC}.envs", help="Environment copies in this process.")
@config_option("--epochs", source=f"{TC}.bc_epochs", help="bc: passes over the demonstrations.")
@click.option("--resume", type=click.Path(dir_okay=False, path_type=Path), default=None, help="Checkpoint to continue from.")
@config_option("--checkpoint-every", source=f"{TC}.checkpoint_every", help="Iterations between checkpoints.")
@click.option("--actors", type=int, default=0, show_default=True,
              help="Distributed on this host: router, learner, N actor processes, watchdog and recorder over Zenoh.")
@config_option("--run", "run_id", source="moddec.launch:Launch.run", help="Run id (distributed: part of every key).")
@config_option("--port", source="moddec.launch:Launch.port", help="Distributed: the router's port on 127.0.0.1.")
@config_option("--chunk-steps", source="moddec.launch:Launch.chunk_steps", help="Distributed: steps per published chunk.")
@config_option("--hang-timeout", source="moddec.launch:Launch.watchdog.hang_timeout_s",
               help="Distributed: seconds a running actor may go without heartbeat or progress before its restart.")
def train(envs, epochs, resume, checkpoint_every, actors, run_id, port, chunk_steps, hang_timeout, **opts) -> None:
    """Train a policy from demonstrations; checkpoints, metrics.csv, TensorBoard and a learning curve.

    With --actors N the same training runs as a distributed system on this host (the learner
    resumes from the run folder's checkpoint if there is one)."""
    import torch

    from moddec.common.progress import Stages, progress
    from moddec.common.recording.mcap_file import RecordingError
    from moddec.learner.checkpoint import CheckpointError
    from moddec.learner.trainer import Trainer

    torch.set_num_threads(1)  # small networks: the simulation, not torch, is the cost
    try:
        cfg = train_config(envs=envs, bc_epochs=epochs, checkpoint_every=checkpoint_every, **opts)
        if actors:
            from moddec.launch import Launch, launch_single_host

            if not cfg.algorithm.has_rollouts:
                raise ValueError(f"--actors: {cfg.algo} has no rollouts to distribute; train it without --actors")
            if resume is not None:
                raise ValueError("--actors resumes from the run folder's checkpoint by itself; leave out --resume")
            from moddec.actor.watchdog import WatchdogConfig

            code = launch_single_host(Launch(cfg, actors=actors, run=run_id, port=port, chunk_steps=chunk_steps,
                                             watchdog=WatchdogConfig(hang_timeout_s=hang_timeout)))
            raise SystemExit(code)
        trainer = Trainer(cfg, resume=resume, on_progress=Stages(units={"warm start": "epoch"})).prepare()
    except (KeyError, ValueError, RecordingError, CheckpointError) as e:
        raise ModdecError(str(e).strip('"')) from None
    out = Path(cfg.out)
    try:
        with progress(total=trainer.iterations, initial=trainer.iteration, desc=f"train {cfg.algo}", unit="update") as bar:
            history = trainer.train(progress=bar)
    except (FloatingPointError, CheckpointError) as e:
        raise ModdecError(f"training stopped: {e}") from None
    finally:
        trainer.close()
    last = history[-1] if history else {}
    click.echo(f"{trainer.iteration} updates, {trainer.env_steps} environment steps; last: "
               + ", ".join(f"{k} {v:.3g}" for k, v in last.items() if isinstance(v, float)))
    click.echo(f"wrote {out / 'checkpoint.pt'}, metrics.csv, tb/ and learning_curve.png in {out}/")


@click.command()
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("outputs/curves.png"), show_default=True)
def curves(runs, out) -> None:
    """Learning curves of several runs (their metrics.csv) on shared axes, e.g. distributed vs single process."""
    from moddec.learner.trainer import plot_runs

    missing = [str(r) for r in runs if not (r / "metrics.csv").exists()]
    if missing:
        raise ModdecError(f"no metrics.csv in {', '.join(missing)}")
    click.echo(f"wrote {plot_runs({r.name: r for r in runs}, out)}")


@click.command("update")
@click.option("--batch", type=int, default=512, show_default=True)
@click.option("--repeats", type=int, default=5, show_default=True)
def bench_update(batch: int, repeats: int) -> None:
    """Time of one learner update (discriminator + PPO) on a batch of synthetic steps, one core."""
    import time

    import numpy as np

    from moddec.common.sim.bench import pin_to_one_core
    from moddec.common.stack.decision import DecisionSpace
    from moddec.common.stack.observation import LAYOUT
    from moddec.common.batch import Batch
    from moddec.learner.algo import Learner, LearnerConfig

    import torch

    torch.set_num_threads(1)  # one core: more threads than cores only thrash
    click.echo(f"pinned to core {pin_to_one_core()}, 1 torch thread; batch {batch}, {repeats} updates after one warm-up")
    rng = np.random.default_rng(0)
    sizes = DecisionSpace().sizes
    for algo in ("lbm", "e2e"):
        learner = Learner(LAYOUT.size, sizes, LearnerConfig(algo=algo))
        decides = learner.algorithm.acts_through_stack
        obs = rng.standard_normal((batch, LAYOUT.size)).astype(np.float32)
        expert = rng.standard_normal((4 * batch, LAYOUT.size)).astype(np.float32)
        expert_u = rng.uniform(-1, 1, (4 * batch, 2)).astype(np.float32)
        actions = np.stack([rng.integers(0, k, batch) for k in sizes], 1) if decides else rng.standard_normal((batch, 2))
        lp = np.full((batch, 3 if decides else 2), -1.0, np.float32)
        dones = np.zeros(batch, bool)
        dones[-1] = True
        b = Batch(obs, actions, lp, rng.uniform(-1, 1, (batch, 2)).astype(np.float32), np.array([0]), dones,
                  np.zeros(batch, bool), [""] * batch, obs, [np.ones((batch, k), bool) for k in sizes] if decides else None)
        learner.update(b, expert, expert_u, np.array([0]))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            learner.update(b, expert, expert_u, np.array([0]))
            times.append(time.perf_counter() - t0)
        click.echo(f"{algo}: median {1000 * np.median(times):.0f} ms per update (min {1000 * min(times):.0f})")


@click.command()
@click.option("--scenario", "-s", "scenarios", multiple=True, required=True, help="Scenario name or NAME@SPEED (repeatable).")
@click.option("--lbm", multiple=True, help="LBM checkpoint: PATH for every scenario, or SCENARIO=PATH (repeatable).")
@click.option("--e2e", multiple=True, help="End-to-end GAIL checkpoint(s), as --lbm.")
@click.option("--bc", multiple=True, help="Behaviour-cloning checkpoint(s), as --lbm.")
@click.option("--episodes", "-n", type=int, default=50, show_default=True)
@click.option("--seed", type=int, default=1000, show_default=True, help="Episode i uses seed + i (held out from training).")
@click.option("--workers", "-j", type=int, default=2, show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("outputs/report"), show_default=True)
@click.option("--greedy", is_flag=True, help="Learned policies take their most likely action (default: sample, as trained).")
def report(scenarios, lbm, e2e, bc, episodes, seed, workers, out, greedy) -> None:
    """The paper's comparison table (LBM, E2E, BC, rule-based, expert) as Markdown and PNG, with
    trajectory figures per scenario."""
    configs = _configs(scenarios)
    agents: dict[str, dict[str, str] | None] = {}
    for algo, given in (("lbm", lbm), ("e2e", e2e), ("bc", bc)):
        if given:
            agents[algo] = dict(g.split("=", 1) if "=" in g else ("*", g) for g in given)
    write_report(configs, agents, episodes, seed, workers, out, greedy)


def _configs(scenarios):
    return [c for name in scenarios for c in scenario_list(name, None)]


def write_report(configs, agents: dict, episodes: int, seed: int, workers: int, out: Path, greedy: bool = False) -> dict:
    """Evaluate the given learned agents with the rule-based module and the expert on the same
    seeds; comparison.md, comparison.png and trajectory figures in ``out``."""
    from moddec.common.progress import progress

    from moddec.common.evaluation import AGENTS
    from moddec.common.report import checkpoint_for, comparison_markdown, plot_comparison, plot_trajectories, run_agents
    from moddec.learner.checkpoint import CheckpointError

    for a, ckpts in agents.items():
        try:
            for cfg in configs:
                AGENTS[a](checkpoint_for(ckpts, cfg))  # fail here, once, rather than in every worker
        except (CheckpointError, ValueError, KeyError) as e:
            raise ModdecError(str(e).strip('"')) from None
    agents = {**agents, "rule-based": None, "expert": None}
    with progress(total=len(agents) * len(configs) * episodes, desc="report", unit="episode") as bar:
        runs = run_agents(agents, configs, episodes, seed, workers, progress=bar, greedy=greedy)
    table = (f"Learned policies {'take their most likely action' if greedy else 'sample their actions (seeded per episode)'}; "
             f"{episodes} episodes per sub-environment, seeds {seed}..{seed + episodes - 1}.\n\n" + comparison_markdown(runs))
    out.mkdir(parents=True, exist_ok=True)
    (out / "comparison.md").write_text(table)
    plot_comparison(runs, out / "comparison.png")
    for cfg in configs:
        plot_trajectories(runs, cfg, out / f"trajectories_{cfg.label.replace('@', '_')}.png", seed)
    click.echo(table)
    click.echo(f"wrote comparison.md, comparison.png and trajectory figures to {out}/")
    return runs


@click.command()
@click.option("--checkpoint", type=click.Path(dir_okay=False), required=True, help="An LBM checkpoint.")
@click.option("--dataset", type=click.Path(file_okay=False), required=True,
              help="Held-out oracle demonstrations (`moddec demos collect --driver oracle --seed ...`).")
@click.option("--scenario", "-s", "labels", multiple=True, help="Only these sub-environments (default all).")
def recovery(checkpoint, dataset, labels) -> None:
    """Planted-decision recovery: agreement of LBM's greedy decisions with the oracle's, per head."""
    import json

    from moddec.common.demos.dataset import Dataset
    from moddec.common.recording.mcap_file import RecordingError
    from moddec.learner.checkpoint import CheckpointError, load_checkpoint
    from moddec.learner.recovery import decision_agreement

    try:
        learner, _ = load_checkpoint(checkpoint)
        result = decision_agreement(learner, Dataset(dataset), list(labels) or None)
    except (CheckpointError, RecordingError, ValueError, KeyError) as e:
        raise ModdecError(str(e).strip('"')) from None
    click.echo(f"{result['states']} held-out states")
    for head in ("lateral", "distance", "speed"):
        r = result[head]
        recall = ", ".join("-" if x is None else f"{100 * x:.0f}" for x in r["recall_per_class"])
        click.echo(f"{head:9s} agreement {100 * r['agreement']:5.1f} %  (always-the-most-frequent: {100 * r['majority_baseline']:5.1f} %)"
                   f"  balanced {100 * r['balanced_agreement']:5.1f} %  recall per class [{recall}] %")
    (Path(checkpoint).parent / "recovery.json").write_text(json.dumps(result, indent=1))


@click.command()
@click.option("--scenario", "-s", "scenarios", multiple=True, default=("single_lane_following", "crossroad_merge"),
              show_default=True, help="Scenario name (repeatable); each is trained on all its speed sub-environments.")
@click.option("--steps", type=int, default=50_000, show_default=True, help="Environment steps per training run.")
@click.option("--warm-start", type=int, default=None,
              help="LBM's decision-inference warm start, in epochs (default: TrainConfig's, 20; 0: GAIL from scratch).")
@click.option("--seed", type=int, default=0, show_default=True, help="Training seed.")
@click.option("--episodes", "-n", type=int, default=50, show_default=True, help="Evaluation episodes per sub-environment.")
@click.option("--eval-seed", type=int, default=1000, show_default=True, help="Evaluation episode i uses eval-seed + i.")
@click.option("--eval-every", type=int, default=10, show_default=True,
              help="Updates between held-out evaluations during training (the sample-efficiency curves).")
@click.option("--eval-episodes", type=int, default=5, show_default=True, help="Episodes per sub-environment per evaluation.")
@click.option("--dataset", type=click.Path(file_okay=False), default=None, envvar="MODDEC_DATASET",
              help="An existing demonstration dataset (default: the one in --demos-dir, collected on first use).")
@click.option("--demos-dir", type=click.Path(file_okay=False), default="outputs/demos/expert", show_default=True,
              envvar="MODDEC_DEMOS_DIR")
@click.option("--workers", "-j", type=int, default=2, show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("outputs/compare"), show_default=True)
def compare(scenarios, steps, warm_start, seed, episodes, eval_seed, eval_every, eval_episodes, dataset, demos_dir, workers,
            out) -> None:
    """LBM against end-to-end GAIL with the same budget, per scenario, then the comparison table
    with the rule-based module and the expert, and sample-efficiency curves.

    Trains whatever is not trained yet in OUT (a finished run with the same settings is reused),
    then evaluates everything on the same held-out seeds."""
    import dataclasses
    import json

    from moddec.common.recording.mcap_file import RecordingError
    from moddec.learner.checkpoint import CheckpointError
    from moddec.learner.trainer import TrainConfig, load_expert, sample_efficiency, train_runs

    runs: dict[str, dict[str, Path]] = {}
    todo = []
    try:
        for name in scenarios:
            for algo in ("lbm", "e2e"):
                cfg = TrainConfig(scenarios=(name,), algo=algo, steps=steps, seed=seed, dataset=dataset,
                                  demos_dir=demos_dir, **_given(warm_start=warm_start),
                                  eval_every=eval_every, eval_episodes=eval_episodes,
                                  out=str(out / f"{algo}_{name.replace('@', '_')}"))
                folder = Path(cfg.out)
                runs.setdefault(name, {})[algo] = folder
                if (folder / "config.json").exists() and json.loads((folder / "config.json").read_text()) == cfg.summary():
                    click.echo(f"{algo} on {name}: trained already ({folder}), reused")
                else:
                    todo.append(cfg)
        if todo:
            # collect once, before the runs share it
            load_expert(dataclasses.replace(todo[0], scenarios=tuple(scenarios)), progress=True)
            train_runs(todo, parallel=workers)
    except (KeyError, ValueError, RecordingError, CheckpointError, FloatingPointError) as e:
        raise ModdecError(str(e).strip('"')) from None
    configs = _configs(scenarios)
    agents = {algo: {name: str(runs[name][algo] / "checkpoint.pt") for name in scenarios} for algo in ("lbm", "e2e")}
    results = write_report(configs, agents, episodes, eval_seed, workers, out)
    expert = {s.scenario: s.success_rate / 100.0 for s in results["expert"][0]}  # summaries are in %; curves in [0, 1]
    lines = ["| scenario | expert success % | " + " | ".join(f"{a}: steps to reach it" for a in ("lbm", "e2e")) + " |",
             "|---|---:|---:|---:|"]
    for name in scenarios:
        labels = [c.label for c in _configs([name])]
        target = min(expert[lb] for lb in labels)  # the expert's rate on the hardest sub-environment
        reached = [sample_efficiency(runs[name][a] / "metrics.csv", target) for a in ("lbm", "e2e")]
        lines.append(f"| {name} | {100 * target:.0f} | " + " | ".join("not reached" if r is None else f"{r:,}" for r in reached) + " |")
        plot_runs_with_target(runs[name], target, out / f"sample_efficiency_{name}.png")
    text = ("Sample efficiency: environment steps until the held-out evaluation during training (every "
            f"{eval_every} updates) first reaches the expert's success rate.\n\n" + "\n".join(lines) + "\n")
    (out / "sample_efficiency.md").write_text(text)
    click.echo(text)
    click.echo(f"wrote sample_efficiency.md and sample_efficiency_*.png to {out}/")


def plot_runs_with_target(runs: dict[str, Path], target: float, out: Path) -> Path:
    from moddec.learner.trainer import plot_runs

    return plot_runs(runs, out, window=1, target={"eval_success_rate": target})


COMMANDS = (train, curves, report, recovery, compare)
BENCH_COMMANDS = (bench_update,)
