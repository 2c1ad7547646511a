"""The paper's controller: two discrete PIDs, steering on the lateral error against the plan and
throttle/brake on the speed error, capped by the vehicle's mechanical limits.

The controller is a pure function ``(config, vehicle, plan, vehicle state, controller state) ->
(control, next controller state)``: the integrators and previous errors are explicit state, so the
same state and decision always give the same control (the paper's g_s), and a caller can ask what
any decision *would* command without disturbing the real controller (decision inference).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from moddec.common.config import VehicleModel
from moddec.common.planning.planner import Trajectory
from moddec.common.sim.vehicle import VehicleState

GRAVITY = 9.81


@dataclass(frozen=True)
class PIDGains:
    kp: float
    ki: float
    kd: float
    integral_limit: float
    """|integral| never exceeds this (anti-windup, with conditional integration)."""


@dataclass(frozen=True)
class ControllerConfig:
    lateral: PIDGains = PIDGains(kp=0.9, ki=0.05, kd=0.0, integral_limit=0.3)
    """On the lateral error (rad) -> front wheel angle (rad), added to the curvature feed-forward.
    No derivative term: the error already leads by the yaw-rate preview, and a derivative on top of
    it made the steering alternate sign every tick (a period-2 limit cycle, about +-0.035 at 30 km/h)."""
    cross_track_gain: float = 2.0   # Stanley-style weight of the cross-track error, 1/s
    cross_track_softening: float = 1.0  # m/s added to the speed in the cross-track term
    preview_time: float = 0.2       # s of travel to the preview point (covers the steering lag)
    min_preview: float = 0.5        # m
    longitudinal: PIDGains = PIDGains(kp=1.2, ki=0.15, kd=0.0, integral_limit=2.0)
    """On the speed error (m/s) -> acceleration command (m/s^2), added to the plan's acceleration."""
    speed_preview: float = 0.25     # s ahead on the plan where the speed reference is read
    accel_feedforward: float = 1.0
    hold_speed: float = 0.3         # m/s: the car is held at rest while the plan stays below this ...
    hold_horizon: float = 1.0       # s ... over this much of its start
    hold_brake: float = 0.4         # brake used to hold the car at rest


@dataclass(frozen=True)
class ControllerState:
    lat_integral: float = 0.0
    lat_prev: float | None = None
    lon_integral: float = 0.0
    lon_prev: float | None = None


@dataclass(frozen=True)
class ControlOutput:
    steer: float
    throttle_brake: float
    cross_track_error: float
    heading_error: float
    speed_error: float
    state: ControllerState = field(repr=False)
    plan: Trajectory | None = field(default=None, repr=False, compare=False)  # the plan this control tracks

    @property
    def u(self) -> tuple[float, float]:
        return self.steer, self.throttle_brake


def _pid(gains: PIDGains, error: float, integral: float, prev: float | None, dt: float,
         feedforward: float, lo: float, hi: float) -> tuple[float, float]:
    """One discrete PID step with conditional integration; returns (output, new integral)."""
    derivative = 0.0 if prev is None else (error - prev) / dt
    trial = integral + error * dt
    trial = max(-gains.integral_limit, min(gains.integral_limit, trial))
    out = feedforward + gains.kp * error + gains.ki * trial + gains.kd * derivative
    if (out > hi and error > 0) or (out < lo and error < 0):
        trial = integral  # saturated and pushing further: freeze the integrator
        out = feedforward + gains.kp * error + gains.ki * trial + gains.kd * derivative
    return max(lo, min(hi, out)), trial


def _nearest(plan: Trajectory, x: float, y: float) -> int:
    return int(np.argmin((plan.x - x) ** 2 + (plan.y - y) ** 2))


def control(cfg: ControllerConfig, model: VehicleModel, dt: float, plan: Trajectory, st: VehicleState,
            cs: ControllerState) -> ControlOutput:
    """The control that tracks ``plan`` from vehicle state ``st`` and controller state ``cs``: the
    steering of ``lateral`` and the pedal of ``longitudinal``, each on its own error."""
    steer, cross_track, heading_error, lat_error, lat_integral = lateral(cfg, model, dt, plan, st, cs)
    throttle, speed_error, lon_integral = longitudinal(cfg, model, dt, plan, st, cs)
    new = ControllerState(lat_integral, lat_error, lon_integral, speed_error)
    return ControlOutput(steer, throttle, cross_track, heading_error, speed_error, new, plan)


def lateral(cfg: ControllerConfig, model: VehicleModel, dt: float, plan: Trajectory, st: VehicleState,
            cs: ControllerState) -> tuple[float, float, float, float, float]:
    """Steering on the previewed pose's errors against the plan's path: (steer in [-1, 1],
    cross-track error, heading error, the PID's error, its new integral)."""
    # the preview point is where the ego will be after ``preview_time`` on its current heading;
    # steering corrects that point's cross-track and heading error, on top of the curvature there
    # (the ego keeps turning at its yaw rate meanwhile, so the preview compares like with like on curves)
    ahead = max(cfg.min_preview, max(st.speed, 0.0) * cfg.preview_time)
    turn = st.yaw_rate * ahead / max(st.speed, 0.5)
    yaw_p = st.yaw + turn
    px, py = st.x + ahead * math.cos(st.yaw + turn / 2), st.y + ahead * math.sin(st.yaw + turn / 2)
    j = _nearest(plan, px, py)
    hj = plan.heading[j]
    cross_track = -(px - plan.x[j]) * math.sin(hj) + (py - plan.y[j]) * math.cos(hj)  # > 0: left of the plan
    heading_error = (hj - yaw_p + math.pi) % (2 * math.pi) - math.pi
    lat_error = heading_error + math.atan2(-cfg.cross_track_gain * cross_track,
                                           max(st.speed, 0.0) + cfg.cross_track_softening)
    feedforward = math.atan(model.wheelbase * plan.curvature[j])
    limit = model.max_steer_angle
    wheel, lat_integral = _pid(cfg.lateral, lat_error, cs.lat_integral, cs.lat_prev, dt, feedforward, -limit, limit)
    return max(-1.0, min(1.0, wheel / limit)), cross_track, heading_error, lat_error, lat_integral


def longitudinal(cfg: ControllerConfig, model: VehicleModel, dt: float, plan, st: VehicleState,
                 cs: ControllerState) -> tuple[float, float, float]:
    """Throttle (> 0) or brake (< 0) on the speed error against the plan's speed profile: (pedal in
    [-1, 1], speed error, the PID's new integral). ``plan`` needs only ``t``, ``v`` and ``a`` (a
    ``Trajectory`` or its ``SpeedProfile``)."""
    k = min(int(round(cfg.speed_preview / max(plan.t[1] - plan.t[0], 1e-6))), len(plan.t) - 1)
    v_ref, a_ref = float(plan.v[k]), float(plan.a[k])
    speed_error = v_ref - st.speed
    soon = plan.v[: max(2, int(round(cfg.hold_horizon / max(plan.t[1] - plan.t[0], 1e-6))))]
    if float(soon.max()) < cfg.hold_speed and st.speed < cfg.hold_speed:
        throttle = -cfg.hold_brake
        lon_integral = 0.0
    else:
        a_cmd, lon_integral = _pid(cfg.longitudinal, speed_error, cs.lon_integral, cs.lon_prev, dt,
                                   cfg.accel_feedforward * a_ref, -12.0, 12.0)
        throttle = _pedal(model, st.speed, a_cmd)
        if abs(throttle) >= 1.0 and (throttle > 0) == (speed_error > 0):
            lon_integral = cs.lon_integral  # the pedal is saturated: no windup
    return max(-1.0, min(1.0, throttle)), speed_error, lon_integral


def _pedal(model: VehicleModel, speed: float, accel: float) -> float:
    """Throttle (> 0) or brake (< 0) that gives ``accel`` at ``speed`` under the vehicle's limits."""
    v = max(speed, 0.0)
    resist = model.drag_coefficient * v * v + (model.rolling_resistance * model.mass * GRAVITY if v > 0.5 else 0.0)
    force = model.mass * accel + resist
    if force >= 0.0:
        omega = max(v / model.wheel_radius, 1e-3)
        torque = min(model.max_drive_torque, model.max_power / omega)
        return force / (torque / model.wheel_radius)
    return force / (model.max_brake_torque / model.wheel_radius)
