"""The ``moddec`` command line. Each subcommand imports what it needs when it runs, so
``moddec --help`` stays fast."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from moddec import demos_cli, services_cli, soak, suite, train_cli
from moddec.errors import ModdecError, scenario_list


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="moddec")
def main() -> None:
    """moddec: learn a driving decision module by imitating drivers' controls."""


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print the full configurations as JSON.")
def scenarios(as_json: bool) -> None:
    """List the scenarios and their speed sub-environments."""
    from moddec.common.scenarios import SCENARIOS

    if as_json:
        click.echo(json.dumps({k: v.model_dump() for k, v in SCENARIOS.items()}, indent=2))
        return
    click.echo(f"{'name':24} {'map':20} {'zombies':>7} {'ego km/h':>8} {'limit s':>7}  speeds (km/h)")
    for cfg in SCENARIOS.values():
        speeds = ", ".join(f"{v:g}" for v in cfg.speed_envs) or "-"
        speeds += "".join(f", ({v:g} unseen)" for v in cfg.unseen_speeds)
        zombies = sum(g.count for g in cfg.zombies)
        cont = "+" if any(g.continuous for g in cfg.zombies) else ""
        click.echo(f"{cfg.name:24} {cfg.map:20} {str(zombies) + cont:>7} {cfg.ego_start_speed:8.2f} "
                   f"{cfg.time_limit:7.0f}  {speeds}")
    click.echo("('+': continuous traffic; NAME@SPEED selects one sub-environment, e.g. roundabout_merge@25; an "
               "unseen speed is for evaluation only: nothing is demonstrated or trained there)")


@main.command()
@click.option("--scenario", "-s", "name", default="roundabout_merge", show_default=True,
              help="Scenario name, NAME@SPEED, or 'all'.")
@click.option("--speed", type=float, default=None, help="Sub-environment speed (km/h).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--episodes", "-n", type=int, default=1, show_default=True, help="Episodes per sub-environment.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("outputs/sim"),
              show_default=True, help="Folder for videos, path plots and metrics.")
@click.option("--video", type=click.Choice(["gif", "mp4", "none"]), default="gif", show_default=True,
              help="Video of each sub-environment's first episode.")
@click.option("--camera", type=click.Choice(["chase", "birdseye"]), default="birdseye", show_default=True)
@click.option("--fps", type=int, default=10, show_default=True, help="Video frames per simulated second.")
@click.option("--time-limit", type=float, default=None, help="Override the scenarios' time limits (s).")
@click.option("--agent", "-a", default="rule-based", show_default=True,
              help="rule-based (the modular stack with RSS decisions) or autopilot (a scripted lane follower).")
@click.option("--gui", is_flag=True, help="Show the PyBullet GUI (needs a display).")
def sim(name, speed, seed, episodes, out, video, camera, fps, time_limit, agent, gui) -> None:
    """Drive scenarios with an agent; write videos, path plots and per-episode metrics."""
    from moddec.common.progress import progress
    from moddec.common.evaluation import AGENTS, make_runner
    from moddec.common.sim.plots import plot_paths
    from moddec.common.sim.render import VideoWriter, annotate, birdseye_frame, chase_frame
    from moddec.common.sim.scene import Scene

    if episodes < 1:
        raise ModdecError("--episodes must be at least 1")
    if fps < 1 or fps > 20:
        raise ModdecError("--fps must be between 1 and 20")
    if time_limit is not None and time_limit <= 0:
        raise ModdecError("--time-limit must be positive")
    configs = scenario_list(name, speed)
    if time_limit is not None:
        configs = [c.model_copy(update={"time_limit": time_limit}) for c in configs]
    if agent not in AGENTS:
        raise ModdecError(f"unknown agent {agent!r}; valid: {', '.join(AGENTS)}")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    runner = make_runner(agent)
    for cfg in configs:
        try:
            scene = Scene(cfg, gui=gui)
        except RuntimeError as e:
            raise ModdecError(str(e)) from None
        every = max(1, round(1.0 / (fps * scene.sim.tick)))
        stem = cfg.label.replace("@", "_")
        paths = []
        for ep in range(episodes):
            writer = VideoWriter(out / f"{stem}.{video}", fps=fps) if video != "none" and ep == 0 else None

            def record(sc: Scene, writer=writer) -> None:
                if writer is None or round(sc.time / sc.sim.tick) % every:
                    return
                st = sc.state
                frame = (birdseye_frame(sc.client, (st.x, st.y), 70.0) if camera == "birdseye"
                         else chase_frame(sc.client, st.x, st.y, st.yaw))
                writer.add(annotate(frame, [cfg.title, f"t {sc.time:5.1f} s  v {st.speed * 3.6:4.1f} km/h"]))

            with progress(total=round(cfg.time_limit / scene.sim.tick), desc=f"{cfg.label} ep{ep}", unit="tick",
                      leave=False) as bar:
                try:
                    metrics, path = runner(scene, seed + ep, on_tick=record, progress=bar)
                except BaseException:
                    if writer is not None:
                        writer.abort()
                    raise
            if writer is not None:
                writer.close()
            m = metrics.as_dict()
            rows.append(m)
            paths.append(path)
            click.echo(f"{cfg.label:28} seed {seed + ep:<4} {m['reason']:16} t={m['time_taken']:6.1f}s "
                       f"completion={m['route_completion']:.2f} |a|={m['mean_abs_accel']:.2f} "
                       f"|jerk|={m['mean_abs_jerk']:.2f} vehicle={m['vehicle']}")
        plot_paths(scene.network, paths, [f"seed {seed + i}: {r['reason']}" for i, r in enumerate(rows[-episodes:])],
                   out / f"{stem}_paths.png", title=f"{cfg.title} — {agent}")
        scene.close()
    path = out / "metrics.jsonl"
    with path.open("w") as f:
        for m in rows:
            f.write(json.dumps(m) + "\n")
    click.echo(f"wrote {len(rows)} episode records to {path}, path plots" + (" and videos" if video != "none" else "")
               + f" to {out}/")


@main.command()
@click.option("--agent", "-a", default="rule-based", show_default=True,
              help="rule-based, expert, autopilot, or a trained lbm, e2e or bc policy (with --checkpoint).")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None, help="Checkpoint of a trained policy.")
@click.option("--greedy", is_flag=True, help="A learned policy takes its most likely action (LBM: at a stop, and keeping its lane where "
              "it may change, it leaves at the median of the sampling policy's waiting time); default: sample, as trained.")
@click.option("--scenario", "-s", "name", default="all", show_default=True,
              help="Scenario name, NAME@SPEED, or 'all' (every scenario and speed sub-environment).")
@click.option("--all", "all_", is_flag=True, help="Same as --scenario all.")
@click.option("--episodes", "-n", type=int, default=100, show_default=True, help="Episodes per sub-environment.")
@click.option("--seed", type=int, default=0, show_default=True, help="Episode i uses seed + i.")
@click.option("--workers", "-j", type=int, default=2, show_default=True, help="Worker processes.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder (default outputs/eval/AGENT).")
def evaluate(agent, checkpoint, greedy, name, all_, episodes, seed, workers, out) -> None:
    """Evaluate an agent: one JSON row per episode, the paper's summary table, plots."""
    from moddec.common.progress import progress
    import numpy as np

    from moddec.common.evaluation import AGENTS, evaluate as run_eval, plan_jobs, plot_summary, summarise, summary_markdown, write_rows
    from moddec.common.road.maps import build_map
    from moddec.common.sim.plots import plot_paths

    if agent not in AGENTS:
        raise ModdecError(f"unknown agent {agent!r}; valid: {', '.join(AGENTS)}")
    if episodes < 1 or workers < 1:
        raise ModdecError("--episodes and --workers must be at least 1")
    if agent in ("lbm", "e2e", "bc"):
        from moddec.learner.checkpoint import CheckpointError

        try:
            AGENTS[agent](checkpoint)  # fail here, once, rather than in every worker
        except (CheckpointError, ValueError) as e:
            raise ModdecError(str(e)) from None
    configs = scenario_list("all" if all_ else name, None)
    out = out or Path("outputs/eval") / agent
    jobs = plan_jobs(agent, configs, episodes, seed, checkpoint=checkpoint, greedy=greedy)
    with progress(total=len(configs) * episodes, desc=f"evaluate {agent}", unit="episode") as bar:
        results = run_eval(jobs, workers, progress=bar)
    rows = [r for r, _ in results]
    write_rows(rows, out / "episodes.jsonl")
    summaries = summarise(rows)
    table = summary_markdown(agent, summaries)
    (out / "summary.md").write_text(table)
    plot_summary(agent, summaries, out / "summary.png")
    for cfg in configs:
        mine = [(r, p) for r, p in results if r["scenario"] == cfg.label][:10]
        plot_paths(build_map(cfg.map), [np.asarray(p) for _, p in mine], [f"seed {r['seed']}: {r['reason']}" for r, _ in mine],
                   out / f"paths_{cfg.label.replace('@', '_')}.png", title=f"{cfg.title} — {agent}")
    click.echo(table)
    click.echo(f"wrote {len(rows)} rows to {out / 'episodes.jsonl'}, summary.md, summary.png and path plots to {out}/")


@main.group()
def bench() -> None:
    """Benchmarks; each prints what it measured."""


@bench.command("sim")
@click.option("--ticks", type=int, default=2000, show_default=True, help="Timed ticks per measurement.")
@click.option("--zombies", default="1,5,10,20,50", show_default=True, help="Traffic sizes for the scaling run.")
@click.option("--scenario", "-s", "name", default="all", show_default=True)
@click.option("--peer/--no-peer", default=True, show_default=True,
              help="Also time highway-env's roundabout on the same core, when it is installed (pip install --no-deps highway-env).")
def bench_sim(ticks: int, zombies: str, name: str, peer: bool) -> None:
    """Scene step rate per scenario on one core, its growth with the number of zombies, and the
    real-time factor against highway-env's roundabout measured in the same run."""
    from moddec.common.sim.bench import (bench_highway_env, bench_scenario, bench_traffic, measure_tick_cost,
                                         pin_to_one_core)

    core = pin_to_one_core()
    click.echo(f"pinned to core {core}; median of 3 runs of {ticks} ticks each; only Scene.step is timed")
    try:
        counts = tuple(int(z) for z in zombies.split(",") if z.strip())
    except ValueError:
        raise ModdecError(f"--zombies must be comma-separated integers, got {zombies!r}") from None
    # the reference measured in this run (machine speed varies from day to day): the ego's physics alone
    bare = measure_tick_cost(ticks)
    click.echo(f"reference: the ego car's physics alone on a plane, {1 / bare:.0f} ticks/s ({1000 * bare:.3f} ms/tick)")
    click.echo(f"{'scenario':28} {'zombies':>7} {'ticks/s':>9} {'ms/tick':>8} {'episodes':>8} {'x physics':>9}")
    for cfg in scenario_list(name, None):
        r = bench_scenario(cfg, ticks)
        click.echo(f"{r.label:28} {r.zombies:7d} {r.ticks_per_s:9.0f} {r.ms_per_tick:8.3f} {r.episodes:8d}"
                   f" {r.ms_per_tick / (1000 * bare):9.2f}")
    if peer:
        from moddec.common.scenarios import get_scenario
        from moddec.common.stack.rollout import bench_loop

        peer_rtf = bench_highway_env()
        if peer_rtf is None:
            click.echo("\nhighway-env is not installed (pip install --no-deps highway-env; its pygame-ce would replace "
                       "moddec's pygame): no peer comparison")
        else:
            from moddec.common.config import SimConfig

            cfg, tick = get_scenario("roundabout_merge@25"), SimConfig().tick
            scene_rtf = bench_scenario(cfg, ticks, visuals=False).ticks_per_s * tick   # as training runs it
            loop_rtf = bench_loop(cfg, ticks, record=False)[0] * tick
            click.echo(f"\nreal-time factor on this core: highway-env roundabout-v0 {peer_rtf:.1f}x; moddec "
                       f"roundabout_merge@25 scene step {scene_rtf:.1f}x ({scene_rtf / peer_rtf:.2f} times highway-env's), "
                       f"full rule-based loop as evaluation runs it {loop_rtf:.1f}x ({loop_rtf / peer_rtf:.2f} times)")
    if counts:
        click.echo("\ntraffic scaling on roundabout_merge (zombies queued on the other three entries):")
        results = bench_traffic(counts, ticks)
        base = next((r for r in results if r.zombies == 5), results[0])
        for r in results:
            click.echo(f"{'zombies=' + str(r.zombies):28} {r.zombies:7d} {r.ticks_per_s:9.0f} {r.ms_per_tick:8.3f}"
                       f" {r.episodes:8d}  x{r.ms_per_tick / base.ms_per_tick:.2f} vs {base.zombies}")


@bench.command("plan")
@click.option("--calls", type=int, default=2000, show_default=True, help="Warm-started planning calls.")
@click.option("--repeats", type=click.IntRange(min=1), default=5, show_default=True,
              help="Times the warm plans are timed; the quietest repeat is reported.")
def bench_plan(calls: int, repeats: int) -> None:
    """Planning time (Bezier path + OSQP speed QP): median and p95, warm and cold."""
    from moddec.common.planning.bench import bench_planner, format_bench
    from moddec.common.sim.bench import pin_to_one_core

    click.echo(f"pinned to core {pin_to_one_core()}")
    click.echo(format_bench(bench_planner(calls, repeats=repeats)))


@bench.command("loop")
@click.option("--ticks", type=int, default=2000, show_default=True, help="At least this many ticks per scenario.")
@click.option("--scenario", "-s", "name", default="all", show_default=True)
def bench_loop_cmd(ticks: int, name: str) -> None:
    """Full-loop ticks/s with the rule-based agent (decide, plan, control, step), as evaluation runs
    it and as training records it (observing every tick), against the bare scene step."""
    from moddec.common.sim.bench import bench_scenario, pin_to_one_core
    from moddec.common.stack.rollout import bench_loop

    click.echo(f"pinned to core {pin_to_one_core()}; whole episodes, resets included; the reference, measured in "
               "the same run: the bare scene step (Scene.step alone, the same scenario, no visual bodies, as the "
               "loop runs it).\n'evaluated': the loop as evaluation runs it (no record; the rule-based module reads "
               "the scene, so nothing is observed); 'recorded': GENERATE-TRAJ as training runs it (the observation "
               "made and every tick recorded)")
    click.echo(f"{'scenario':28} {'evaluated/s':>11} {'recorded/s':>10} {'scene step/s':>12} {'evaluated/scene':>15}"
               f" {'recorded/scene':>14}")
    for cfg in scenario_list(name, None):
        evaluated = bench_loop(cfg, ticks, record=False)[0]
        recorded = bench_loop(cfg, ticks)[0]
        scene = bench_scenario(cfg, ticks, visuals=False).ticks_per_s
        click.echo(f"{cfg.label:28} {evaluated:11.0f} {recorded:10.0f} {scene:12.0f} {evaluated / scene:15.0%}"
                   f" {recorded / scene:14.0%}")


# the other modules' commands, added explicitly (they import nothing from this module)
for command in (*train_cli.COMMANDS, *demos_cli.COMMANDS, *services_cli.COMMANDS, soak.soak, suite.paper):
    main.add_command(command)
for command in (*train_cli.BENCH_COMMANDS, *demos_cli.BENCH_COMMANDS, *services_cli.BENCH_COMMANDS):
    bench.add_command(command)

if __name__ == "__main__":
    sys.exit(main())
