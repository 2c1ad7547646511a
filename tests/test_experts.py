"""The scripted demonstration experts: independent of the stack, reproducible, and able to drive
every scenario the way the paper's experts did (follow, merge, turn left, overtake)."""

import subprocess
import sys

import numpy as np
import pytest

from moddec.common.experts.scripted import ScriptedExpert
from moddec.common.experts.style import STYLE_RANGES, draw_style
from moddec.common.scenarios import get_scenario
from moddec.common.sim.scene import Scene

STACK_MODULES = ("moddec.common.stack", "moddec.common.planning", "moddec.common.control")


def test_experts_import_nothing_from_the_decision_planner_or_controller():
    code = ("import sys, moddec.common.experts.scripted, moddec.common.experts.style, moddec.common.demos.human; "
            f"print([m for m in sys.modules if m.startswith({STACK_MODULES!r})])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]", out


def _drive(label, seed, ticks=None, on_tick=None, **overrides):
    cfg = get_scenario(label)
    if overrides:
        cfg = cfg.model_copy(update=overrides)
    scene = Scene(cfg, visuals=False)
    expert = ScriptedExpert()
    try:
        scene.reset(seed)
        expert.reset(scene, seed)
        controls, track = [], []
        while True:
            u = expert.act(scene)
            controls.append(u)
            report = scene.step(u)
            track.append((scene.time, scene.route_pos.s, scene.route_pos.d, scene.state.speed))
            if on_tick is not None:
                on_tick(scene)
            if report.termination is not None or (ticks and len(controls) >= ticks):
                return np.array(controls), np.array(track), scene.metrics(), expert
    finally:
        scene.close()


def test_styles_are_drawn_within_their_ranges_and_differ_between_episodes():
    rng = np.random.default_rng(0)
    styles = [draw_style(rng) for _ in range(50)]
    for name, (lo, hi) in STYLE_RANGES.items():
        values = np.array([getattr(s, name) for s in styles])
        assert values.min() >= lo and values.max() <= hi, name
        assert values.std() > 0.1 * (hi - lo), f"{name} barely varies"


def test_same_seed_same_controls_and_other_seed_other_driving():
    a, _, _, ea = _drive("roundabout_merge@25", 3, ticks=300)
    b, _, _, eb = _drive("roundabout_merge@25", 3, ticks=300)
    c, _, _, ec = _drive("roundabout_merge@25", 4, ticks=300)
    assert np.array_equal(a, b) and ea.style == eb.style
    assert ea.style != ec.style and not np.array_equal(a, c)


def test_controls_stay_in_range_and_use_the_brake():
    u, track, m, _ = _drive("crossroad_merge@21", 0)
    assert np.all(np.abs(u) <= 1.0)
    assert (u[:, 1] < -0.05).any(), "the expert never braked before a stop line"
    assert m.reason == "success"


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_car_following_keeps_a_gap_and_succeeds(seed):
    gaps = []
    _, track, m, expert = _drive("single_lane_following", seed, on_tick=lambda sc: gaps.append(sc.gap_ahead()[0]))
    assert m.reason == "success", m.reason
    gaps = np.array(gaps)
    assert gaps.min() > 2.0, f"closest bumper gap {gaps.min():.1f} m"
    # following a 15 km/h leader: the ego settles at its speed, not at its own desired speed
    late = track[len(track) // 3: 2 * len(track) // 3, 3]
    assert abs(np.median(late) - 15 / 3.6) < 1.0


def test_overtake_changes_lane_passes_and_returns():
    _, track, m, _ = _drive("overtake", 0)
    assert m.reason == "success", m.reason
    d = track[:, 2]
    assert d.max() > 2.5, "never moved into the left lane"
    assert abs(d[-1]) < 0.6, "did not return to its lane"
    assert m.time_taken < 70.0  # the slow leader alone would take far longer


@pytest.mark.slow
def test_turning_left_across_continuous_traffic_accepts_gaps_without_collisions():
    outcomes = [_drive("crossroad_turn_left@26", seed)[2].reason for seed in range(4)]
    assert "collision" not in outcomes, outcomes
    assert outcomes.count("success") >= 2, outcomes


def test_roundabout_merge_succeeds():
    assert _drive("roundabout_merge@35", 1)[2].reason == "success"


def test_empty_town_follows_a_random_route_through_junctions():
    _, _, m, _ = _drive("empty_town", 1, time_limit=100.0)
    assert m.reason in ("success", "timeout"), m.reason
    assert m.distance > 500.0
