"""Planner timing on a closed loop: a vehicle on the three-lane map follows its own plans (replanning
every 0.1 s) while the targets change (lane changes left and right, new speeds), so every solve is
warm-started from the previous cycle as in the simulator.

``python -m moddec.common.planning.bench`` prints the table.
"""

from __future__ import annotations

import time

import numpy as np

from moddec.common.planning.planner import Planner, PlannerConfig
from moddec.common.planning.speed_qp import SpeedQP
from moddec.common.road.maps import build_map
from moddec.common.road.route import Route

REPLAN_S = 0.1


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "max_ms": float(a.max()),
            "n": int(a.size)}


def _closed_loop_calls(n_calls: int, seed: int, cfg: PlannerConfig) -> tuple[list[dict], int]:
    """Drive the loop with Planner.plan; returns the plan arguments of every cycle (replayed for the
    timings) and how many plans used the fallback."""
    net = build_map("three_lane")
    route = Route(net, net.shortest_path("road:f1.0", "road:f1.2"))
    vlim = route.lanes[0].speed_limit
    rng = np.random.default_rng(seed)
    planner = Planner(cfg)
    k = int(round(REPLAN_S / cfg.speed.dt))
    calls, fallbacks = [], 0
    offset, target = 0.0, 12.0
    state = None
    for i in range(n_calls):
        if state is None:      # (re)start near the beginning of the route
            s0 = 10.0
            x, y = route.position(s0)[0]
            state = (float(x), float(y), float(route.heading(s0)[0]), float(rng.uniform(0.0, 12.0)), 0.0)
        if i % 80 == 0:
            offset = float(rng.choice([-3.5, 0.0, 3.5]))
        if i % 50 == 0:
            target = float(rng.uniform(4.0, vlim))
        x, y, yaw, v, a = state
        s_ego = route.locate(x, y).s
        args = dict(ego_x=x, ego_y=y, ego_yaw=yaw, v_now=v, a_now=a, route=route, s_ego=s_ego,
                    target_offset=offset, goal_distance=float(np.clip(3.0 * v, 20.0, 50.0)),
                    target_speed=target, v_limit=vlim)
        traj = planner.plan(**args)
        calls.append(args)
        fallbacks += traj.used_fallback
        state = (float(traj.x[k]), float(traj.y[k]), float(traj.heading[k]), float(traj.v[k]), float(traj.a[k]))
        if s_ego > route.length - 80.0:
            state = None
    return calls, fallbacks


def _replay_plans(calls: list[dict], cfg: PlannerConfig) -> list[float]:
    """Milliseconds of each plan when a fresh planner replays the same inputs (same warm starts)."""
    planner, ms = Planner(cfg), []
    for args in calls:
        t0 = time.perf_counter()
        planner.plan(**args)
        ms.append((time.perf_counter() - t0) * 1e3)
    return ms


def bench_planner(n_calls: int = 2000, seed: int = 0, cfg: PlannerConfig = PlannerConfig(),
                  repeats: int = 5) -> dict:
    """Median / p95 / max milliseconds of warm full plans, their path and QP parts (replayed on the
    same inputs), and the cold costs; plus QP iteration counts and how many plans fell back.

    The closed loop records the inputs; fresh planners then replay them ``repeats`` times (the same
    warm-start sequence each time) and the quietest repeat (lowest median) is reported with every
    repeat's median beside it: on a shared machine other load only ever adds time, and the spread
    shows how much it did."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    calls, fallbacks = _closed_loop_calls(n_calls, seed, cfg)
    runs = [_replay_plans(calls, cfg) for _ in range(repeats)]   # alike: each a fresh planner on the same inputs
    medians = [float(np.median(r)) for r in runs]
    plan_ms = runs[int(np.argmin(medians))]

    # replay the same inputs through the two parts separately (same warm-start sequence)
    replay = Planner(cfg)
    path_ms, qp_ms, iters, exact = [], [], [], 0
    for args in calls:
        v_now = max(args["v_now"], 0.0)
        v_goal = min(args["target_speed"], args["v_limit"])
        extension = max(v_now, v_goal, args["v_limit"]) * cfg.speed.horizon_s + cfg.extension_margin
        t0 = time.perf_counter()
        path = replay.build_path(args["ego_x"], args["ego_y"], args["ego_yaw"], args["route"], args["s_ego"],
                                 args["target_offset"], args["goal_distance"], extension)
        t1 = time.perf_counter()
        prof = replay.speed_qp.solve(v_now, args["a_now"], v_goal, args["v_limit"], path.bezier_s, path.bezier_u)
        t2 = time.perf_counter()
        path_ms.append((t1 - t0) * 1e3)
        qp_ms.append((t2 - t1) * 1e3)
        if prof.solver == "kkt":
            exact += 1
        else:
            iters.append(prof.iterations)

    # cold: building the fixed matrices, the OSQP setup with the first solve, and a fresh planner's
    # first plan (which also samples the target lane once)
    build_qp, cold_qp, cold_plan = [], [], []
    for args in calls[:: max(1, len(calls) // 50)]:
        v_goal = min(args["target_speed"], args["v_limit"])
        s_ref = np.linspace(0.0, args["goal_distance"], cfg.speed.n_segments + 1)
        t0 = time.perf_counter()
        qp = SpeedQP(cfg.speed)
        t1 = time.perf_counter()
        qp.solve(max(args["v_now"], 0.0), args["a_now"], v_goal, args["v_limit"], s_ref)
        t2 = time.perf_counter()
        Planner(cfg).plan(**args)
        t3 = time.perf_counter()
        build_qp.append((t1 - t0) * 1e3)
        cold_qp.append((t2 - t1) * 1e3)
        cold_plan.append((t3 - t2) * 1e3)

    return {
        "plan_warm": _stats(plan_ms),
        "plan_warm_medians": medians,
        f"path_{cfg.frame}": _stats(path_ms),
        "qp_warm": _stats(qp_ms),
        "qp_matrix_build": _stats(build_qp),
        "qp_cold_setup_solve": _stats(cold_qp),
        "plan_cold": _stats(cold_plan),
        "qp_exact_share": exact / max(1, len(calls)),
        "qp_iterations_median": float(np.median(iters)) if iters else 0.0,   # of the plans OSQP solved
        "qp_iterations_p95": float(np.percentile(iters, 95)) if iters else 0.0,
        "fallbacks": int(fallbacks),
        "n_calls": len(calls),
    }


def format_bench(result: dict) -> str:
    lines = [f"{'':24s}{'median ms':>10s}{'p95 ms':>10s}{'max ms':>10s}{'n':>7s}"]
    path_key = next(k for k in result if k.startswith("path_"))
    for key in ("plan_warm", path_key, "qp_warm", "qp_matrix_build", "qp_cold_setup_solve", "plan_cold"):
        r = result[key]
        lines.append(f"{key:24s}{r['median_ms']:10.3f}{r['p95_ms']:10.3f}{r['max_ms']:10.3f}{r['n']:7d}")
    lines.append("plan_warm median per repeat: " + " ".join(f"{m:.3f}" for m in result["plan_warm_medians"])
                 + " ms (the quietest is the row above)")
    lines.append(f"QP: {100 * result['qp_exact_share']:.0f} % exact (no bound active, no OSQP);"
                 f" OSQP iterations median {result['qp_iterations_median']:.0f}, p95 {result['qp_iterations_p95']:.0f};"
                 f" fallbacks {result['fallbacks']} of {result['n_calls']}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_bench(bench_planner()))
