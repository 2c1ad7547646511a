"""``moddec demos ...`` and ``moddec drive``: collecting, inspecting and repairing demonstrations."""

from __future__ import annotations

import json
from pathlib import Path

import click

from moddec.errors import ModdecError, scenario_list

DEFAULT_DATASET = Path("outputs/demos/expert")


@click.group()
def demos() -> None:
    """Driver demonstrations: collect, statistics, salvage."""


@demos.command()
@click.option("--scenario", "-s", "name", default=None, help="Scenario name, NAME@SPEED (default every speed of it).")
@click.option("--all", "all_", is_flag=True, help="Every scenario and speed sub-environment.")
@click.option("--episodes", "-n", type=int, default=1000, show_default=True, help="At most this many attempts per sub-environment.")
@click.option("--keep", "-k", type=int, default=100, show_default=True, help="Accepted episodes wanted per sub-environment.")
@click.option("--seed", type=int, default=0, show_default=True, help="Episode i uses seed + i.")
@click.option("--driver", type=click.Choice(["expert", "oracle"]), default="expert", show_default=True,
              help="expert: scripted control-level drivers; oracle: the rule-based stack with its decisions recorded.")
@click.option("--workers", "-j", type=int, default=2, show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Dataset folder (default outputs/demos/DRIVER).")
def collect(name, all_, episodes, keep, seed, driver, workers, out) -> None:
    """Run episodes, reject collisions, rule violations and failures, keep the requested number."""
    from moddec.common.progress import progress
    from moddec.common.scenarios import unseen_speed_problem
    from moddec.common.demos.collect import CollectConfig, collect as run_collect
    from moddec.common.demos.dataset import Dataset
    from moddec.common.demos.stats import dataset_stats, stats_table

    if not all_ and not name:
        raise ModdecError("give --scenario NAME or --all")
    try:
        cfg = CollectConfig(episodes=episodes, keep=keep, seed=seed, driver=driver, workers=workers)
    except ValueError as e:
        raise ModdecError(str(e)) from None
    configs = scenario_list("all" if all_ else name, None)
    if (problem := unseen_speed_problem(configs, "demonstrated")) is not None:
        raise ModdecError(problem)
    out = out or Path("outputs/demos") / driver
    with progress(total=keep * len(configs), desc=f"collect {driver}", unit="episode") as bar:
        index = run_collect(configs, out, cfg, progress=bar)
    rows, _ = dataset_stats(Dataset(out))
    click.echo(stats_table(rows))
    short = [label for label, v in index["variants"].items() if v["episodes"] < keep]
    click.echo(f"dataset {out} ({index['content_hash'][:12]}) in {index['wall_s']:.0f} s")
    if short:
        click.echo(f"warning: fewer than {keep} accepted episodes in {episodes} attempts for: {', '.join(short)}")


@demos.command()
@click.argument("dataset", type=click.Path(path_type=Path), default=DEFAULT_DATASET)
@click.option("--png", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Trajectory picture (default DATASET/trajectories.png; comfort bars beside it).")
@click.option("--verify/--no-verify", default=True, show_default=True, help="Check every file against the index hashes.")
def stats(dataset, png, verify) -> None:
    """The "Statistics of Expert Data" table and pictures of the trajectories."""
    from moddec.common.demos.dataset import Dataset
    from moddec.common.demos.stats import dataset_stats, plot_comfort, plot_dataset, stats_table
    from moddec.common.recording.mcap_file import RecordingError

    try:
        ds = Dataset(dataset)
        if verify:
            ds.verify()
        rows, paths = dataset_stats(ds)
    except RecordingError as e:
        raise ModdecError(str(e)) from None
    click.echo(stats_table(rows))
    png = png or dataset / "trajectories.png"
    plot_dataset(ds, paths, png)
    comfort = plot_comfort(rows, png.with_name("comfort.png"))
    (dataset / "stats.json").write_text(json.dumps([r.__dict__ for r in rows], indent=1))
    click.echo(f"wrote {png}, {comfort} and {dataset / 'stats.json'}")


@demos.command()
@click.argument("files", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
def salvage(files) -> None:
    """Rewrite MCAP files truncated by a crash (``*.partial``) up to their last complete chunk."""
    from moddec.common.recording.mcap_file import RecordingError, salvage as run_salvage

    for f in files:
        try:
            out, n = run_salvage(f)
        except RecordingError as e:
            raise ModdecError(str(e)) from None
        click.echo(f"{f} -> {out}: {n} messages recovered")


@click.command()
@click.option("--scenario", "-s", "name", required=True, help="Scenario name or NAME@SPEED.")
@click.option("--input", "device", type=click.Choice(["keyboard", "joystick"]), default="keyboard", show_default=True)
@click.option("--mapping", default="gamepad", show_default=True, help="Joystick axis mapping preset: gamepad or g29.")
@click.option("--episodes", "-n", type=int, default=1, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("outputs/demos/human"), show_default=True)
def drive(name, device, mapping, episodes, seed, out) -> None:
    """Drive a scenario yourself in the PyBullet window; every episode is recorded.

    Keyboard: arrow keys steer, throttle and brake; q quits. Joystick: see --mapping."""
    from moddec.common.sim.bullet import p

    from moddec.common.demos.human import HumanDriver, JoystickInput, KeyboardInput, drive_session, follow_camera, get_mapping
    from moddec.common.sim.scene import Scene

    configs = scenario_list(name, None)
    if len(configs) != 1:
        raise ModdecError(f"{name} has several speed sub-environments; pick one as NAME@SPEED")
    try:
        scene = Scene(configs[0], gui=True)
    except Exception as e:  # no display
        raise ModdecError(f"cannot open the PyBullet window ({e}); `moddec drive` needs a display") from None
    try:
        if device == "keyboard":
            source = KeyboardInput(lambda: p.getKeyboardEvents(physicsClientId=scene.client), scene.sim.tick)
        else:
            try:
                source = JoystickInput(get_mapping(mapping))
            except ValueError as e:
                raise ModdecError(str(e)) from None
        results = drive_session(scene, HumanDriver(source), out, episodes, seed, realtime=True, on_tick=follow_camera)
    finally:
        scene.close()
    for r in results:
        click.echo(json.dumps(r))


@click.command("collect")
@click.option("--ticks", type=int, default=3000, show_default=True, help="At least this many ticks per scenario.")
@click.option("--scenario", "-s", "name", default="all", show_default=True)
def bench_collect(ticks: int, name: str) -> None:
    """Demonstration collection speed with the scripted expert (recording included), one core."""
    from moddec.common.demos.bench import bench_collect as run
    from moddec.common.sim.bench import pin_to_one_core

    click.echo(f"pinned to core {pin_to_one_core()}; whole episodes recorded to MCAP; target >= 20x real time")
    click.echo(f"{'scenario':28} {'ticks/s':>9} {'x real time':>11} {'episodes':>8}")
    for cfg in scenario_list(name, None):
        rate, realtime, n = run(cfg, ticks)
        click.echo(f"{cfg.label:28} {rate:9.0f} {realtime:11.1f} {n:8d}")


@click.command("infer")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--scenario", "-s", "label", default=None, help="NAME@SPEED of the dataset (default: its first).")
@click.option("--episodes", "-n", type=int, default=4, show_default=True, help="The first N episodes of that sub-environment.")
def bench_infer(dataset: Path, label: str | None, episodes: int) -> None:
    """Decision inference on one core: episodes/s with the candidates of a tick planned together
    against each candidate planned alone with OSQP (the reference), measured in the same run, and
    whether the labels agree."""
    import time

    import numpy as np

    from moddec.common.demos.dataset import Dataset
    from moddec.common.demos.format import read_episode
    from moddec.common.demos.inference import InferenceConfig, infer_episode
    from moddec.common.sim.bench import pin_to_one_core

    from moddec.common.recording.mcap_file import RecordingError

    try:
        ds = Dataset(dataset)
    except RecordingError as e:
        raise ModdecError(str(e)) from None
    label = label or ds.labels[0]
    if label not in ds.labels:
        raise ModdecError(f"{label!r} is not in {dataset} (it has {', '.join(ds.labels)})")
    eps = [read_episode(f) for f in ds.files([label])[:episodes]]
    click.echo(f"pinned to core {pin_to_one_core()}; {len(eps)} episodes of {label}, {sum(len(e) for e in eps)} ticks, "
               f"every {InferenceConfig().stride}th labelled")
    runs = {}
    for name, cfg in (("reference (each candidate alone)", InferenceConfig(plan_together=False)),
                      ("moddec", InferenceConfig())):
        t = time.perf_counter()
        runs[name] = ([infer_episode(e, cfg) for e in eps], time.perf_counter() - t)
        click.echo(f"{name:32} {len(eps) / runs[name][1]:8.2f} episodes/s")
    (ref, t_ref), (new, t_new) = runs.values()
    total = sum(len(a) for a in ref)
    if any(len(a) != len(b) for a, b in zip(ref, new)):   # a different label held longer or shorter
        click.echo(f"speed-up {t_ref / t_new:.2f}x; labels differ: {total} against {sum(len(b) for b in new)} labelled ticks")
    else:
        same = sum(int((a.decision == b.decision).all(axis=1).sum()) for a, b in zip(ref, new))
        err = max(float(np.abs(a.error - b.error).max(initial=0.0)) for a, b in zip(ref, new))
        click.echo(f"speed-up {t_ref / t_new:.2f}x; labels identical: {same} of {total}; "
                   f"largest fit-error difference {err:.1e}")
    # the labels chain (the stack's controller follows them), so one tie decided the other way
    # changes the state every later label is taken from: compare both at the same states too
    agree, ticks, gap = lockstep_labels(eps)
    click.echo(f"at the same states: {agree} of {ticks} labels identical; where they differ, the two best fits' "
               f"errors differ by at most {gap:.1e} (ties within the solvers' tolerance)" if agree < ticks else
               f"at the same states: {agree} of {ticks} labels identical")


def lockstep_labels(eps) -> tuple[int, int, float]:
    """Replay each episode labelling as moddec does and, at every labelled tick, also label the
    same state (scene, controller state, committed plan) with each candidate planned alone by
    OSQP: how many labels agree, of how many, and the largest difference between the two best
    fits' errors where they do not."""
    from moddec.common.demos.inference import InferenceConfig, ReplayLabeller, best_decision, infer_episode
    from moddec.common.planning.planner import PlannerConfig
    from moddec.common.planning.speed_qp import SpeedQPConfig
    from moddec.common.stack.decision import compute_masks
    from moddec.common.stack.modular import ModularDriver

    stats = {"agree": 0, "ticks": 0, "gap": 0.0}

    class Lockstep(ReplayLabeller):
        def act(self, scene, obs):
            if self.t % self.cfg.stride:
                return super().act(scene, obs)
            alone = getattr(self, "alone", None)
            if alone is None:     # one reference driver per replay, put in this state at every label
                alone = self.alone = ModularDriver(planner_config=PlannerConfig(speed=SpeedQPConfig(exact_path=False)))
                alone.planner.reuse_paths = False
            alone.controller_state, alone.committed_plan = self.driver.controller_state, self.driver.committed_plan
            ref = best_decision(alone, scene, compute_masks(alone.space, scene), self.target_control(self.t),
                                self.weights, together=False)
            u = super().act(scene, obs)
            stats["ticks"] += 1
            if ref[0] is not None and tuple(self.rows["decision"][-1]) == ref[0].as_tuple():
                stats["agree"] += 1
            else:
                stats["gap"] = max(stats["gap"], abs(self.rows["error"][-1] - ref[1]))
            return u

    for ep in eps:
        infer_episode(ep, InferenceConfig(lane_change_lookahead=0.0, set_off_lookahead=0.0), labeller=Lockstep)
    return stats["agree"], stats["ticks"], stats["gap"]


COMMANDS = (demos, drive)
BENCH_COMMANDS = (bench_collect, bench_infer)
