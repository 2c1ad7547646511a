"""The PID controller (the paper's g_s after the planner): tracking on real roads in PyBullet,
stopping, purity, output bounds and anti-windup."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from moddec.common.config import VEHICLE_MODELS
from moddec.common.control.pid import ControllerConfig, ControllerState, PIDGains, _pid, control
from moddec.common.scenarios import get_scenario
from moddec.common.sim.scene import Scene
from moddec.common.stack.decision import KEEP, Decision, compute_masks
from moddec.common.stack.modular import ModularDriver
from moddec.common.stack.agent import AgentOutput
from moddec.common.stack.rollout import generate_traj

# |route d| of the ego (m) while tracking a keep-lane plan; measured maxima in brackets
STRAIGHT_CROSS_TRACK_MAX = 0.10  # three_lane straight at 30 km/h [0.06]
U_BEND_CROSS_TRACK_MAX = 0.50    # following_single U-bend, radius 40 m, at 30 km/h [0.43]
TURN_CROSS_TRACK_MAX = 1.50      # crossroad right turn (radius 7.75 m) at the speed the planner allows [1.40]
JUNCTION_CROSS_TRACK_MAX = 1.3  # roundabout ring and exit, the left turn: any goal distance, fastest speed allowed
                                # [1.15, the 20 m goal; with a third of the goal as Q1's lateral lever the 40 m
                                # goal swung 1.6 m at the roundabout's exit or left the road there]
STEER_STEP_MAX = 0.005           # mean |steer change| per tick on the straight: no tick-to-tick chatter
REST_SPEED = 0.1                 # m/s
PLANNER_A_MIN = 4.0              # m/s^2, the speed QP's braking bound

# one seed per vehicle model, so that every model is tracked
MODEL_SEEDS = {m.name: next(s for s in range(100) if VEHICLE_MODELS[int(np.random.default_rng(s).integers(4))] is m)
               for m in VEHICLE_MODELS}
SEEDS = sorted(MODEL_SEEDS.values())
SPEED_30 = 3   # index of 30 km/h in the default decision space
DIST_20 = 1    # index of 20 m


class FixedAgent:
    """Keeps the lane at a fixed goal distance; speed: a fixed basket, or the fastest allowed."""

    def __init__(self, distance: int = DIST_20, speed: int | None = SPEED_30) -> None:
        self.distance, self.speed = distance, speed

    def reset(self, scene) -> None:
        pass

    def act(self, obs, masks, scene) -> AgentOutput:
        speed = self.speed if self.speed is not None else int(np.flatnonzero(masks.speed).max())
        return AgentOutput((KEEP, self.distance, speed))


def drive(name: str, seed: int, agent: FixedAgent, **overrides):
    """An empty-road episode; returns the rollout and per-tick (route s, route d, speed)."""
    cfg = get_scenario(name).model_copy(update={"zombies": (), **overrides})
    scene = Scene(cfg, visuals=False)
    track = []
    try:
        r = generate_traj(scene, agent, seed, on_tick=lambda sc: track.append(
            (sc.route_pos.s, sc.route_pos.d, sc.state.speed)))
        return r, np.array(track), scene.route
    finally:
        scene.close()


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_lane_keeping_on_straight_bend_and_turn(seed):
    r, tr, _ = drive("overtake", seed, FixedAgent(), time_limit=15.0)
    assert r.termination == "timeout" and tr[-1, 0] - tr[0, 0] > 100.0
    assert np.abs(tr[:, 1]).max() < STRAIGHT_CROSS_TRACK_MAX
    assert np.abs(np.diff(r.control[:, 0])).mean() < STEER_STEP_MAX
    assert tr[-1, 2] * 3.6 == pytest.approx(30.0, abs=1.5)

    # the U-bend runs from s = 200 to 200 + 40 pi
    r, tr, _ = drive("single_lane_following", seed, FixedAgent(), ego_start_s=150.0, time_limit=25.0)
    bend = (tr[:, 0] > 200.0) & (tr[:, 0] < 200.0 + 40.0 * math.pi)
    assert r.termination == "timeout" and tr[-1, 0] > 200.0 + 40.0 * math.pi + 10.0
    assert tr[bend, 2].min() * 3.6 > 27.0  # taken at about 30 km/h
    assert np.abs(tr[:, 1]).max() < U_BEND_CROSS_TRACK_MAX

    r, tr, route = drive("crossroad_merge@21", seed, FixedAgent(speed=None))
    junction = next(i for i, ln in enumerate(route.lanes) if ln.junction is not None)
    assert r.termination == "success" and tr[-1, 0] > route.starts[junction + 1]
    assert np.abs(tr[:, 1]).max() < TURN_CROSS_TRACK_MAX


@pytest.mark.parametrize("name", ["roundabout_merge@25", "crossroad_turn_left@26"])
def test_the_longest_goal_keeps_the_lane_through_tight_curves(name):
    """A 40 m goal through a roundabout's ring into its exit (radius about 10 m) and through the
    left turn keeps the lane: the lateral lever of the plan's start is no longer than a 20 m
    goal's, so a few degrees between the body and the lane are not stretched into a swing across it."""
    longest = len(ModularDriver().space.goal_distances) - 1
    r, tr, _ = drive(name, MODEL_SEEDS["suv"], FixedAgent(distance=longest, speed=None), time_limit=120.0)
    assert r.termination == "success"
    assert np.abs(tr[:, 1]).max() < JUNCTION_CROSS_TRACK_MAX


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_every_goal_distance_keeps_the_lane_through_tight_curves(seed):
    for name in ("roundabout_merge@25", "crossroad_turn_left@26"):
        for distance in range(len(ModularDriver().space.goal_distances)):
            r, tr, _ = drive(name, seed, FixedAgent(distance=distance, speed=None), time_limit=120.0)
            assert r.termination == "success", (name, distance)
            assert np.abs(tr[:, 1]).max() < JUNCTION_CROSS_TRACK_MAX, (name, distance)


def _stop_run(seed: int, ticks: int = 300, driver: ModularDriver | None = None):
    cfg = get_scenario("overtake").model_copy(update={"zombies": (), "time_limit": 30.0})
    scene = Scene(cfg, visuals=False)
    try:
        scene.reset(seed)
        driver = driver or ModularDriver()
        rows = []  # (throttle_brake, speed after the tick, route s, accel)
        for _ in range(ticks):
            _, _, out = driver.execute((KEEP, 3, 0), compute_masks(driver.space, scene), scene)
            scene.step(out.u)
            assert scene.done is None
            rows.append((out.throttle_brake, scene.state.speed, scene.route_pos.s, scene.ego_accel))
        return np.array(rows)
    finally:
        scene.close()


@pytest.mark.parametrize("seed", [MODEL_SEEDS["compact"], MODEL_SEEDS["suv"]])
def test_a_stop_decision_brakes_to_rest_and_holds_there(seed):
    rows = _stop_run(seed)
    throttle, speed, s = rows[:, 0], rows[:, 1], rows[:, 2]
    rest = int(np.argmax(speed < REST_SPEED))
    assert speed[rest] < REST_SPEED and rest < 200          # at rest within 10 s
    assert np.all(throttle[:rest + 1] < 0.0)                 # braking all the way, never throttle
    assert throttle[:rest].min() < -0.3
    assert np.all(speed[rest:] < REST_SPEED)                 # stays at rest ...
    assert s[-1] - s[rest] < 0.05                            # ... without creeping
    assert np.allclose(throttle[rest + 1:], -ControllerConfig().hold_brake)


def test_a_stop_decision_brakes_no_harder_than_the_planner_allows():
    rows = _stop_run(MODEL_SEEDS["sedan"], ticks=120)
    assert -rows[:, 3].min() < PLANNER_A_MIN + 0.5


def test_planning_from_the_measured_acceleration_escalates_the_braking():
    """Why plans start from the committed plan's acceleration: from the measured one, the speed
    PID's correction feeds back into every new plan (the same stop decision brakes far harder)."""
    stitched = _stop_run(MODEL_SEEDS["sedan"], ticks=120)
    measured = _stop_run(MODEL_SEEDS["sedan"], ticks=120, driver=ModularDriver(stitch_tolerance=0.0))
    assert -measured[:, 3].min() > PLANNER_A_MIN + 1.0 > -stitched[:, 3].min() + 1.0
    rest = [int(np.argmax(r[:, 1] < REST_SPEED)) for r in (stitched, measured)]
    assert stitched[rest[0], 2] - stitched[0, 2] > measured[rest[1], 2] - measured[0, 2] + 3.0  # stops later, gentler


# ---- control() as a pure function -------------------------------------------------------------

@pytest.fixture(scope="module")
def moving_scene():
    scene = Scene(get_scenario("overtake").model_copy(update={"zombies": ()}), visuals=False)
    scene.reset(MODEL_SEEDS["sedan"])
    driver = ModularDriver()
    for _ in range(40):
        _, _, out = driver.execute((KEEP, DIST_20, SPEED_30), compute_masks(driver.space, scene), scene)
        scene.step(out.u)
    yield scene, driver
    scene.close()


def test_control_is_a_pure_function(moving_scene):
    scene, driver = moving_scene
    plan = driver.plan(driver.target(Decision(0, 1, 4), scene), scene)  # a lane change: nonzero errors
    cfg, model, dt = ControllerConfig(), scene.ego.model, scene.sim.tick
    cs = ControllerState(0.01, 0.02, 0.3, -0.1)
    copies = {k: getattr(plan, k).copy() for k in ("x", "y", "heading", "curvature", "v", "a")}
    a = control(cfg, model, dt, plan, scene.state, cs)
    b = control(cfg, model, dt, plan, scene.state, cs)
    assert a == b and a.state == b.state and a.u == b.u
    assert all(np.array_equal(getattr(plan, k), v) for k, v in copies.items())
    assert cs == ControllerState(0.01, 0.02, 0.3, -0.1)
    assert a.state != cs  # the next state is returned, not stored
    other = control(cfg, model, dt, plan, scene.state, ControllerState())
    assert other.u != a.u  # ... and the state it is given matters


def test_preview_does_not_advance_the_controller_but_commit_does(moving_scene):
    scene, driver = moving_scene
    before = driver.controller_state
    target = driver.target(Decision(KEEP, 0, 4), scene)
    first = driver.preview(target, scene)
    for other in ((0, 3, 0), (2, 1, 2)):
        driver.preview(driver.target(Decision(*other), scene), scene)
    again = driver.preview(target, scene)
    assert driver.controller_state is before
    # the planner warm-starts OSQP from its last solve, so a repeat agrees to solver tolerance
    assert again.u == pytest.approx(first.u, abs=1e-6)

    fresh = [ModularDriver(), ModularDriver()]
    for d in fresh:
        d.controller_state = before
    outs = [d.preview(d.target(Decision(KEEP, 0, 4), scene), scene) for d in fresh]
    assert outs[0] == outs[1]  # the same state and decision: the same control, exactly

    u = driver.commit(first)
    assert u == first.u and driver.controller_state == first.state != before


def test_closest_gives_the_best_of_previewing_every_target(moving_scene):
    """``ModularDriver.closest`` (decision inference: the pedal's error bounds the whole error, so
    most targets' steering is never worked out) picks what comparing every target's preview picks:
    the same index, error and control, the first target on a tie."""
    scene, driver = moving_scene
    masks = compute_masks(driver.space, scene)
    decisions = [Decision(a, b, c) for a in range(3) for b in range(len(masks.distance)) for c in range(len(masks.speed))
                 if masks.lateral[a] and masks.distance[b] and masks.speed[c]]
    assert len(decisions) > 10
    weights = np.array([1.0, 1.0])

    def pair(cs):   # two drivers with the same solver history: the same plans to the bit
        fresh = [ModularDriver(), ModularDriver()]
        for d in fresh:
            d.controller_state = cs
        return fresh

    for cs in (ControllerState(), ControllerState(0.01, 0.02, 0.3, -0.1)):
        a, b = pair(cs)
        outs = b.preview_many([b.target(x, scene) for x in decisions], scene)
        for ref in (np.array([0.0, 0.2]), np.array([-0.3, -0.5]), np.array(outs[7].u), np.array(outs[-1].u)):
            a, b = pair(cs)
            targets = [a.target(x, scene) for x in decisions]
            outs = b.preview_many(targets, scene)
            errs = [float(np.sum(weights * (np.array(o.u) - ref) ** 2)) for o in outs]
            i, err, out = a.closest(targets, scene, ref, weights)
            assert i == int(np.argmin(errs)) and err == min(errs) and out.u == outs[i].u and out.state == outs[i].state
        a, _ = pair(cs)
        targets = [a.target(x, scene) for x in decisions]
        tie = np.array(outs[3].u)      # every target twice: the first of the two wins
        assert a.closest(targets + targets, scene, tie, weights)[0] < len(targets)


# ---- bounds and anti-windup --------------------------------------------------------------------

@pytest.fixture(scope="module")
def plans(moving_scene):
    scene, driver = moving_scene
    return [driver.plan(driver.target(Decision(*d), scene), scene) for d in ((KEEP, 1, 3), (0, 0, 4), (KEEP, 0, 0))], scene


finite = dict(allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(k=st.integers(0, 2), model=st.sampled_from(VEHICLE_MODELS), dx=st.floats(-20, 20, **finite),
       dy=st.floats(-20, 20, **finite), yaw=st.floats(-math.pi, math.pi, **finite), speed=st.floats(0, 40, **finite),
       yaw_rate=st.floats(-2, 2, **finite), lat_i=st.floats(-0.3, 0.3, **finite), lat_prev=st.floats(-5, 5, **finite),
       lon_i=st.floats(-2, 2, **finite), lon_prev=st.floats(-20, 20, **finite))
def test_outputs_stay_in_range_for_any_state(plans, k, model, dx, dy, yaw, speed, yaw_rate, lat_i, lat_prev,
                                             lon_i, lon_prev):
    (plan_list, scene) = plans
    plan = plan_list[k]
    s0 = scene.state
    state = replace(s0, x=s0.x + dx, y=s0.y + dy, yaw=yaw, speed=speed, yaw_rate=yaw_rate)
    cfg = ControllerConfig()
    out = control(cfg, model, 0.05, plan, state, ControllerState(lat_i, lat_prev, lon_i, lon_prev))
    assert -1.0 <= out.steer <= 1.0 and -1.0 <= out.throttle_brake <= 1.0
    assert all(math.isfinite(v) for v in (out.steer, out.throttle_brake, out.cross_track_error, out.speed_error))
    assert abs(out.state.lat_integral) <= cfg.lateral.integral_limit + 1e-12
    assert abs(out.state.lon_integral) <= cfg.longitudinal.integral_limit + 1e-12


def test_pid_integral_is_clipped_and_frozen_while_saturated():
    gains = PIDGains(kp=1.0, ki=0.5, kd=0.0, integral_limit=0.3)
    integral = 0.0
    for _ in range(1000):  # unsaturated (wide output range): clipped at the limit
        _, integral = _pid(gains, 10.0, integral, None, 0.05, 0.0, -1e9, 1e9)
        assert abs(integral) <= gains.integral_limit
    assert integral == pytest.approx(gains.integral_limit)
    integral = 0.1
    for _ in range(1000):  # saturated and pushing further: the integrator does not move
        out, integral = _pid(gains, 10.0, integral, None, 0.05, 0.0, -1.0, 1.0)
        assert out == 1.0
    assert integral == 0.1
    # saturated by the feed-forward but the error pulls back: it integrates (unwinds) at once
    out, new = _pid(gains, -0.5, integral, None, 0.05, 2.0, -1.0, 1.0)
    assert out == 1.0 and new == pytest.approx(0.1 - 0.5 * 0.05)


def test_no_windup_under_a_long_saturation(moving_scene):
    """A car held far off a fast plan for 100 s: pedal and steering saturate, the integrators do not
    wind up, and the first tick after the saturation ends already commands the other way."""
    scene, driver = moving_scene
    plan = driver.plan(driver.target(Decision(KEEP, 1, 4), scene), scene)
    cfg, model = ControllerConfig(), scene.ego.model
    stuck = replace(scene.state, speed=0.5, y=scene.state.y - 4.0, yaw_rate=0.0)
    cs = ControllerState()
    for _ in range(2000):
        out = control(cfg, model, 0.05, plan, stuck, cs)
        assert out.throttle_brake == 1.0 and out.steer == 1.0
        cs = out.state
        assert abs(cs.lon_integral) <= cfg.longitudinal.integral_limit
        assert abs(cs.lat_integral) <= cfg.lateral.integral_limit
    assert cs.lon_integral == 0.0 and cs.lat_integral == 0.0  # saturated from the start: never integrated
    past = replace(scene.state, speed=float(plan.v[5]) + 1.0, yaw_rate=0.0)
    assert control(cfg, model, 0.05, plan, past, cs).throttle_brake < 0.0
