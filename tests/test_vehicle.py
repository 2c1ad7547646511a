"""The ego car against real PyBullet (DIRECT): plausible dynamics, limits, validation, determinism."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Iterator

import pybullet as p
import pytest

from moddec.common.config import VEHICLE_MODELS, SimConfig, VehicleModel, vehicle_model
from moddec.common.sim import bullet
from moddec.common.sim.vehicle import (
    EgoVehicle,
    VehicleState,
    bicycle_steer_angle,
    create_ground,
)
from moddec.common.sim.bench import measure_tick_cost

SIM = SimConfig()
KMH = 1.0 / 3.6
G = SIM.gravity
STEER_JOINTS = (0, 2)  # front-left, front-right knuckles (see vehicle._build)
WHEEL_JOINTS = (1, 3, 4, 5)


@pytest.fixture
def client() -> Iterator[int]:
    c = bullet.connect()
    bullet.configure(c, SIM)
    create_ground(c)
    yield c
    bullet.disconnect(c)


def make_client(sim: SimConfig = SIM) -> int:
    c = bullet.connect()
    bullet.configure(c, sim)
    create_ground(c)
    return c


def tick(ego: EgoVehicle, client: int, steer: float, throttle_brake: float,
         per_substep: Callable[[], None] | None = None) -> VehicleState:
    """One scene tick, exactly as the scene's step loop drives the ego."""
    ego.apply_control(steer, throttle_brake)
    for _ in range(SIM.physics_substeps):
        ego.before_substep()
        p.stepSimulation(physicsClientId=client)
        if per_substep is not None:
            per_substep()
    return ego.state()


def drive(ego: EgoVehicle, client: int, controls: Iterable[tuple[float, float]]) -> list[VehicleState]:
    return [tick(ego, client, s, tb) for s, tb in controls]


def ticks(seconds: float) -> int:
    return round(seconds / SIM.tick)


def upright(states: list[VehicleState], limit: float = 0.02) -> bool:
    return max(max(abs(s.roll), abs(s.pitch)) for s in states) < limit


# -- longitudinal -----------------------------------------------------------------------------------


@pytest.mark.parametrize("model", VEHICLE_MODELS, ids=lambda m: m.name)
def test_full_throttle_top_speed_and_acceleration(client: int, model: VehicleModel) -> None:
    ego = EgoVehicle(client, model, SIM)
    ego.reset(0.0, 0.0, 0.0, 0.0)
    states = drive(ego, client, [(0.0, 1.0)] * ticks(150.0))
    t100 = next(i for i, s in enumerate(states) if s.speed >= 100 * KMH) * SIM.tick
    top = states[-1].speed / KMH
    assert 4.0 <= t100 <= 20.0, f"{model.name}: 0-100 km/h in {t100:.1f} s"
    assert 120.0 <= top <= 260.0, f"{model.name}: top speed {top:.0f} km/h"
    assert states[-1].speed - states[-ticks(10.0)].speed < 1.0 * KMH, "not yet at top speed"
    assert abs(states[-1].y) < 0.01 * states[-1].x, "full throttle pulled the car sideways"
    assert upright(states)


def test_power_cap_limits_torque_at_speed(client: int) -> None:
    """At speed the drive force is max_power / v, not max_drive_torque / r."""
    model = vehicle_model("sedan")
    ego = EgoVehicle(client, model, SIM)
    v0 = 40.0
    ego.reset(0.0, 0.0, 0.0, v0)
    s1 = tick(ego, client, 0.0, 1.0)
    accel = (s1.speed - v0) / SIM.tick
    wheel_inertia = 4 * 0.4 * model.wheel_mass * model.wheel_radius ** 2  # solid spheres
    m_eff = model.mass + wheel_inertia / model.wheel_radius ** 2
    resist = model.drag_coefficient * v0 ** 2 + model.rolling_resistance * model.mass * G
    drive_force = m_eff * accel + resist
    assert drive_force == pytest.approx(model.max_power / v0, rel=0.05)
    assert drive_force < 0.8 * model.max_drive_torque / model.wheel_radius  # the torque cap is not binding


@pytest.mark.parametrize("model", VEHICLE_MODELS, ids=lambda m: m.name)
def test_full_brake_from_50_kmh(client: int, model: VehicleModel) -> None:
    ego = EgoVehicle(client, model, SIM)
    v0 = 50 * KMH
    ego.reset(0.0, 0.0, 0.0, v0)
    states = drive(ego, client, [(0.0, -1.0)] * ticks(8.0))
    stop = next(i for i, s in enumerate(states) if s.speed < 0.01)
    distance = states[stop].x
    physical_min = v0 ** 2 / (2 * model.tyre_friction * G)
    assert physical_min <= distance <= 30.0, f"{model.name}: stopped in {distance:.2f} m"
    assert stop * SIM.tick < 4.0
    after = states[stop:]
    assert min(s.speed for s in states) > -1e-3, "the brake reversed the car"
    assert max(abs(s.speed) for s in after) < 0.01
    assert states[-1].x - states[stop].x < 0.01, "did not stay stopped"
    assert abs(states[-1].y) < 0.05 and abs(states[-1].yaw) < 0.01
    assert upright(states)


def test_brake_holds_a_car_at_rest_and_never_reverses(client: int) -> None:
    ego = EgoVehicle(client, vehicle_model("compact"), SIM)
    ego.reset(5.0, -3.0, 1.0, 0.0)
    states = drive(ego, client, [(0.0, -1.0)] * ticks(5.0) + [(0.0, -0.2)] * ticks(5.0))
    assert min(s.speed for s in states) > -1e-3
    assert math.hypot(states[-1].x - 5.0, states[-1].y + 3.0) < 0.01


def test_coasting_slows_down_and_stops_without_reversing(client: int) -> None:
    model = vehicle_model("compact")
    ego = EgoVehicle(client, model, SIM)
    ego.reset(0.0, 0.0, 0.0, 5.0)
    states = drive(ego, client, [(0.0, 0.0)] * ticks(60.0))
    decel = (5.0 - states[ticks(2.0)].speed) / 2.0
    expected = model.rolling_resistance * G + model.drag_coefficient * 25 / model.mass
    assert decel == pytest.approx(expected, rel=0.25)
    assert states[-1].speed == pytest.approx(0.0, abs=0.01)
    assert min(s.speed for s in states) > -1e-3


# -- lateral ----------------------------------------------------------------------------------------


def test_positive_steer_turns_left_negative_right(client: int) -> None:
    ego = EgoVehicle(client, vehicle_model("sedan"), SIM)
    ends = {}
    for steer in (0.4, -0.4):
        ego.reset(0.0, 0.0, 0.0, 30 * KMH)
        states = drive(ego, client, [(steer, 0.1)] * ticks(2.0))
        ends[steer] = states[-1]
        assert math.copysign(1.0, steer) * states[-1].yaw > 0.3
        assert math.copysign(1.0, steer) * states[-1].y > 1.0
        assert math.copysign(1.0, steer) * states[-1].yaw_rate > 0.0
        assert math.copysign(1.0, steer) * states[-1].steer_angle > 0.0
    left, right = ends[0.4], ends[-0.4]
    assert left.y == pytest.approx(-right.y, rel=0.02)  # mirror-symmetric
    assert left.yaw == pytest.approx(-right.yaw, rel=0.02)
    assert left.x == pytest.approx(right.x, rel=0.02)


@pytest.mark.parametrize("model", VEHICLE_MODELS, ids=lambda m: m.name)
def test_full_lock_turn_at_30_kmh_stays_upright(client: int, model: VehicleModel) -> None:
    ego = EgoVehicle(client, model, SIM)
    ego.reset(0.0, 0.0, 0.0, 30 * KMH)
    states = drive(ego, client, [(1.0, 0.2)] * ticks(10.0))
    assert upright(states)
    rest_z = states[0].z
    assert max(abs(s.z - rest_z) for s in states) < 0.01, "the car bounced or sank"
    last = states[-1]
    assert last.yaw_rate > 0.5
    radius = last.speed / last.yaw_rate
    # no tyre can beat the Ackermann full-lock circle; sliding makes the circle wider
    r_rear = model.wheelbase / math.tan(bicycle_steer_angle(model, model.max_steer_angle))
    kinematic = math.hypot(r_rear, 0.5 * model.wheelbase)
    assert 0.85 * kinematic <= radius <= 1.5 * kinematic, f"{model.name}: R={radius:.2f}, kinematic {kinematic:.2f}"


@pytest.mark.parametrize("model", VEHICLE_MODELS, ids=lambda m: m.name)
def test_lane_change_sweep_at_90_kmh_stays_upright(client: int, model: VehicleModel) -> None:
    ego = EgoVehicle(client, model, SIM)
    ego.reset(0.0, 0.0, 0.0, 90 * KMH)
    period = ticks(3.0)
    sweep = [(0.25 * math.sin(2 * math.pi * i / period), 0.3) for i in range(period)]
    states = drive(ego, client, sweep + [(0.0, 0.3)] * ticks(2.0))
    assert upright(states, 0.01)
    assert all(math.isfinite(v) for s in states for v in (s.x, s.y, s.speed))
    assert abs(states[-1].yaw) < 0.1
    assert states[-1].y > 1.0  # first left, then right: a net shift to the left


def test_steering_angle_and_rate_limits_hold(client: int) -> None:
    model = vehicle_model("sports")
    ego = EgoVehicle(client, model, SIM)
    ego.reset(0.0, 0.0, 0.0, 15.0)
    dt = SIM.physics_dt
    joint_angles: list[tuple[float, float]] = []

    def read() -> None:
        joint_angles.append(tuple(s[0] for s in p.getJointStates(ego.body_id, STEER_JOINTS, physicsClientId=client)))

    commands = [1.0] * 20 + [-1.0] * 30 + [1.0] * 3 + [-1.0] * 3 + [0.0] * 10
    commands += [math.sin(0.9 * i) for i in range(40)]
    previous = 0.0
    for steer in commands:
        s = tick(ego, client, steer, 0.2, per_substep=read)
        assert abs(s.steer_angle) <= model.max_steer_angle
        assert abs(s.steer_angle - previous) <= model.max_steer_rate * SIM.tick + 1e-12
        previous = s.steer_angle
        inner = joint_angles[-1][0] if s.steer_angle >= 0 else joint_angles[-1][1]
        assert inner == pytest.approx(s.steer_angle, abs=math.radians(0.2)), "wheel lags the command"
    assert max(abs(a) for pair in joint_angles for a in pair) <= model.max_steer_angle + math.radians(0.1)
    assert max(abs(a) for pair in joint_angles for a in pair) > model.max_steer_angle - math.radians(0.1)
    tol = 1.02 * model.max_steer_rate * dt + 1e-4
    for before, after in zip(joint_angles, joint_angles[1:]):
        assert abs(after[0] - before[0]) <= tol and abs(after[1] - before[1]) <= tol


def test_ackermann_geometry(client: int) -> None:
    model = vehicle_model("sedan")
    ego = EgoVehicle(client, model, SIM)
    ego.reset(0.0, 0.0, 0.0, 5.0)
    for _ in range(ticks(1.0)):
        s = tick(ego, client, 0.8, 0.0)
    left, right = (js[0] for js in p.getJointStates(ego.body_id, STEER_JOINTS, physicsClientId=client))
    assert left == pytest.approx(s.steer_angle, abs=1e-3)  # turning left: left wheel is the inner one
    assert 0.0 < right < left
    # both wheel axes and the rear axle meet in one point
    assert model.wheelbase / math.tan(right) - model.wheelbase / math.tan(left) == pytest.approx(model.track, rel=1e-3)
    small = math.radians(2.0)
    assert bicycle_steer_angle(model, small) == pytest.approx(small, rel=0.02)
    assert bicycle_steer_angle(model, -small) == -bicycle_steer_angle(model, small)
    assert bicycle_steer_angle(model, 0.0) == 0.0


def test_straight_with_steer_zero_stays_straight(client: int) -> None:
    for model in (vehicle_model("compact"), vehicle_model("suv")):
        ego = EgoVehicle(client, model, SIM)
        ego.reset(0.0, 0.0, 0.0, 10.0)
        s = ego.state()
        while s.x < 100.0:
            s = tick(ego, client, 0.0, 0.4)
        assert abs(s.y) < 0.2 and abs(s.yaw) < 0.005
        p.removeBody(ego.body_id, physicsClientId=client)


# -- API contract -----------------------------------------------------------------------------------


def test_reset_places_the_car(client: int) -> None:
    model = vehicle_model("suv")
    ego = EgoVehicle(client, model, SIM)
    assert ego.model is model and isinstance(ego.body_id, int)
    ego.reset(12.0, -4.0, 2.5, 7.0)
    s = ego.state()
    assert (s.x, s.y, s.yaw, s.speed) == pytest.approx((12.0, -4.0, 2.5, 7.0), abs=1e-9)
    assert (s.vx, s.vy) == pytest.approx((7.0 * math.cos(2.5), 7.0 * math.sin(2.5)), abs=1e-9)
    assert s.z == pytest.approx(ego.state().z) and s.z > model.wheel_radius
    assert s.lateral_speed == pytest.approx(0.0, abs=1e-9) and s.steer_angle == 0.0
    assert s.roll == pytest.approx(0.0, abs=1e-12) and s.pitch == pytest.approx(0.0, abs=1e-12)
    for joint in WHEEL_JOINTS:
        assert p.getJointState(ego.body_id, joint, physicsClientId=client)[1] == pytest.approx(7.0 / model.wheel_radius)
    # the car sits on the ground: a few idle ticks barely move it vertically
    ego.reset(0.0, 0.0, 0.0, 0.0)
    states = drive(ego, client, [(0.0, 0.0)] * 20)
    assert abs(states[-1].z - s.z) < 0.005 and abs(states[-1].x) < 1e-3
    with pytest.raises(ValueError, match="speed"):
        ego.reset(0.0, 0.0, 0.0, -1.0)
    with pytest.raises(ValueError, match="yaw"):
        ego.reset(0.0, 0.0, math.nan, 1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.x = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("steer", "throttle_brake", "match"),
    [
        (math.nan, 0.0, "steer must be finite"),
        (0.0, math.nan, "throttle_brake must be finite"),
        (math.inf, 0.0, "steer must be finite"),
        (0.0, -math.inf, "throttle_brake must be finite"),
        (1.0001, 0.0, r"steer must be in \[-1, 1\]"),
        (0.0, -1.5, r"throttle_brake must be in \[-1, 1\]"),
        ("left", 0.0, "steer must be a number"),
        (None, 0.0, "steer must be a number"),
    ],
)
def test_invalid_control_is_refused_and_changes_nothing(steer: object, throttle_brake: object, match: str) -> None:
    clients = [make_client(), make_client()]
    try:
        egos = [EgoVehicle(c, vehicle_model("sedan"), SIM) for c in clients]
        for ego, c in zip(egos, clients):
            ego.reset(0.0, 0.0, 0.0, 12.0)
            drive(ego, c, [(0.5, 0.3)] * 5)
        before = egos[0].state()
        with pytest.raises(ValueError, match=match):
            egos[0].apply_control(steer, throttle_brake)  # type: ignore[arg-type]
        assert egos[0].state() == before
        # the refused call left no trace: the twin that never saw it stays bit-identical
        controls = [(0.5, 0.3)] * 3 + [(-0.2, -0.5)] * 10
        assert drive(egos[0], clients[0], controls) == drive(egos[1], clients[1], controls)
    finally:
        for c in clients:
            bullet.disconnect(c)


def test_boundary_controls_are_accepted(client: int) -> None:
    ego = EgoVehicle(client, vehicle_model("compact"), SIM)
    for u in ((-1.0, -1.0), (1.0, 1.0), (0, 0), (-1, 1)):
        ego.apply_control(*u)


# -- determinism and isolation ----------------------------------------------------------------------


def episode(ego: EgoVehicle, client: int, pose: tuple[float, float, float, float],
            controls: list[tuple[float, float]]) -> list[VehicleState]:
    ego.reset(*pose)
    return drive(ego, client, controls)


CONTROLS = [(0.6 * math.sin(0.15 * i), 0.6 if i < 60 else -0.7) for i in range(100)]
POSE = (1.0, 2.0, 0.3, 8.0)


def test_episodes_are_bitwise_reproducible() -> None:
    model = vehicle_model("sports")
    c1, c2 = make_client(), make_client()
    try:
        ego1, ego2 = EgoVehicle(c1, model, SIM), EgoVehicle(c2, model, SIM)
        first = episode(ego1, c1, POSE, CONTROLS)
        # other episodes in the same client, one ending at rest exactly where the next one starts
        episode(ego1, c1, (-30.0, 5.0, 2.0, 20.0), [(-1.0, 1.0)] * 60 + [(0.3, -1.0)] * 30)
        episode(ego1, c1, (POSE[0], POSE[1], POSE[2], 0.0), [(0.0, -1.0)] * 20)
        again = episode(ego1, c1, POSE, CONTROLS)
        assert again == first  # exact float equality, field by field
        # a reset in the middle of a running episode, at the spot the car is at
        drive(ego1, c1, [(0.2, 0.5)] * 7)
        assert episode(ego1, c1, POSE, CONTROLS) == first
        # another client, holding visual-only bodies like the traffic cars
        box = p.createVisualShape(p.GEOM_BOX, halfExtents=(2.0, 0.9, 0.7), physicsClientId=c2)
        for k in range(3):
            p.createMultiBody(0.0, -1, box, (10.0 * k, 3.5, 0.7), physicsClientId=c2)
        assert episode(ego2, c2, POSE, CONTROLS) == first
        # and the trajectory is not trivially constant: a different control sequence differs
        changed = list(CONTROLS)
        changed[50] = (changed[50][0] + 0.01, changed[50][1])
        other = episode(ego2, c2, POSE, changed)
        assert other[:50] == first[:50] and other[50:] != first[50:]
    finally:
        bullet.disconnect(c1)
        bullet.disconnect(c2)


def test_vehicles_in_separate_clients_are_independent() -> None:
    models = [vehicle_model("compact"), vehicle_model("suv")]
    poses = [(0.0, 0.0, 0.0, 10.0), (5.0, 1.0, -1.0, 4.0)]
    plans = [[(0.3, 0.5)] * 60, [(-0.8, 1.0)] * 30 + [(0.0, -1.0)] * 30]
    solo = []
    for model, pose, plan in zip(models, poses, plans):
        c = make_client()
        solo.append(episode(EgoVehicle(c, model, SIM), c, pose, plan))
        bullet.disconnect(c)
    clients = [make_client(), make_client()]
    try:
        egos = [EgoVehicle(c, m, SIM) for c, m in zip(clients, models)]
        for ego, pose in zip(egos, poses):
            ego.reset(*pose)
        together: list[list[VehicleState]] = [[], []]
        for i in range(60):  # interleaved tick by tick
            for k in range(2):
                together[k].append(tick(egos[k], clients[k], *plans[k][i]))
        assert together == solo
    finally:
        for c in clients:
            bullet.disconnect(c)


def test_measure_tick_cost() -> None:
    cost = measure_tick_cost(n_ticks=200)
    assert 0.0 < cost < 0.005
