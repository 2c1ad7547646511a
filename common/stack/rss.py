"""Responsibility-Sensitive Safety distances (Shalev-Shwartz, Shammah, Shashua 2017).

All magnitudes are positive; rho is the response time, during which a car may still accelerate
at ``accel_max`` before braking. ``[x]+`` is max(x, 0).
"""

from __future__ import annotations

from dataclasses import dataclass

from moddec.common.sim.perception import lane_neighbours


@dataclass(frozen=True)
class RSSParams:
    rho: float = 1.0                 # s, response time of the ego
    rho_other: float = 2.0           # s, response time assumed for other cars
    accel_max: float = 3.5           # m/s^2 during the response time
    brake_min: float = 4.0           # m/s^2 the rear car is sure to brake with
    brake_max: float = 8.0           # m/s^2 the front car may brake with
    brake_min_correct: float = 3.0   # m/s^2, the car in its correct lane (opposite directions)
    lat_accel_max: float = 0.2       # m/s^2
    lat_brake_min: float = 0.8       # m/s^2
    mu: float = 0.1                  # m, lateral fluctuation margin


def longitudinal_same_direction(v_rear: float, v_front: float, p: RSSParams = RSSParams(), rho: float | None = None) -> float:
    """Minimal gap behind a car ahead driving the same way:
    [v_r rho + a rho^2/2 + (v_r + rho a)^2 / (2 b_min) - v_f^2 / (2 b_max)]+"""
    r = p.rho if rho is None else rho
    d = (v_rear * r + 0.5 * p.accel_max * r * r + (v_rear + r * p.accel_max) ** 2 / (2 * p.brake_min)
         - v_front ** 2 / (2 * p.brake_max))
    return max(d, 0.0)


def lane_gap_is_safe(v_ego: float, front: tuple[float, float] | None, rear: tuple[float, float] | None,
                     p: RSSParams = RSSParams()) -> bool:
    """Whether the ego may take a lane with a car ``front`` = (gap, speed) ahead and ``rear`` =
    (gap, speed) behind (gaps positive): the ego responds within ``rho`` to the car ahead; the car
    behind is another driver, who responds within ``rho_other``."""
    return ((front is None or front[0] > longitudinal_same_direction(v_ego, max(front[1], 0.0), p))
            and (rear is None or rear[0] > longitudinal_same_direction(max(rear[1], 0.0), v_ego, p, rho=p.rho_other)))


def longitudinal_opposite(v1: float, v2: float, p: RSSParams = RSSParams()) -> float:
    """Minimal distance between two cars driving towards each other, car 1 in its correct lane:
    (v1 + v1_rho)/2 rho + v1_rho^2/(2 b_min,correct) + (v2 + v2_rho)/2 rho + v2_rho^2/(2 b_min)."""
    r = p.rho
    v1r = v1 + r * p.accel_max
    v2r = abs(v2) + r * p.accel_max
    return ((v1 + v1r) / 2 * r + v1r ** 2 / (2 * p.brake_min_correct)
            + (abs(v2) + v2r) / 2 * r + v2r ** 2 / (2 * p.brake_min))


def lateral(v1: float, v2: float, p: RSSParams = RSSParams()) -> float:
    """Minimal lateral distance, car 1 left of car 2, lateral speeds positive to the right (towards car 2):
    mu + [ (v1 + v1_rho)/2 rho + v1_rho^2/(2 b) - ((v2 + v2_rho)/2 rho - v2_rho^2/(2 b)) ]+
    with v1_rho = v1 + rho a, v2_rho = v2 - rho a."""
    r = p.rho
    v1r = v1 + r * p.lat_accel_max
    v2r = v2 - r * p.lat_accel_max
    inner = ((v1 + v1r) / 2 * r + v1r ** 2 / (2 * p.lat_brake_min)
             - ((v2 + v2r) / 2 * r - v2r ** 2 / (2 * p.lat_brake_min)))
    return p.mu + max(inner, 0.0)


def side_is_safe(scene, side, v_ego: float, p: RSSParams = RSSParams()) -> bool:
    """RSS distances hold to the cars ahead and behind in the lane ``side`` = (lane, offset)."""
    lane, offset = side
    front, rear = lane_neighbours(scene, offset, lane.width)
    return lane_gap_is_safe(v_ego, front and (front.gap, front.speed), rear and (-rear.gap, rear.speed), p)
