"""How an episode ends, and the per-episode record the paper's tables are computed from."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from enum import Enum

import numpy as np

COLLISION_INFLATE = 1.15
"""Vehicle boxes are inflated by this factor for the overlap test (as the authors' code did)."""
WRONG_WAY_RAD = math.radians(100.0)


class Termination(str, Enum):
    SUCCESS = "success"                  # goal region reached
    COLLISION = "collision"              # boxes of the ego and another vehicle overlap
    OFF_ROAD = "off_road"                # ego centre on no lane at all
    WRONG_WAY = "wrong_way"              # ego centre only on lanes running against its heading
    ROUTE_VIOLATION = "route_violation"  # on the road, but on lanes outside the route's corridor
    LEGAL_VIOLATION = "legal_violation"  # ego centre beyond the legal region's edge
    STALL = "stall"                      # too slow for too long
    TIMEOUT = "timeout"                  # time limit (a truncation, not a failure of the driver)

    @property
    def is_failure(self) -> bool:
        return self not in (Termination.SUCCESS, Termination.TIMEOUT)


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = np.asarray(length) / 2, np.asarray(width) / 2
    local = np.stack([np.stack([hl, hw], -1), np.stack([-hl, hw], -1),
                      np.stack([-hl, -hw], -1), np.stack([hl, -hw], -1)], -2)  # (..., 4, 2)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)           # (..., 2, 2)
    return np.einsum("...ij,...kj->...ki", rot, local) + np.stack([x, y], -1)[..., None, :]


def boxes_overlap(ego: tuple, others_x, others_y, others_yaw, others_len, others_wid,
                  inflate: float = COLLISION_INFLATE) -> np.ndarray:
    """Separating-axis test of one box against many; returns a bool per other box."""
    ex, ey, eyaw, elen, ewid = ego
    n = len(others_x)
    if n == 0:
        return np.zeros(0, dtype=bool)
    a = box_corners(np.full(n, ex), np.full(n, ey), np.full(n, eyaw), np.full(n, elen * inflate),
                    np.full(n, ewid * inflate))
    b = box_corners(np.asarray(others_x), np.asarray(others_y), np.asarray(others_yaw),
                    np.asarray(others_len) * inflate, np.asarray(others_wid) * inflate)
    axes = np.concatenate([
        np.stack([np.cos(np.full(n, eyaw)), np.sin(np.full(n, eyaw))], -1)[:, None],
        np.stack([-np.sin(np.full(n, eyaw)), np.cos(np.full(n, eyaw))], -1)[:, None],
        np.stack([np.cos(others_yaw), np.sin(others_yaw)], -1)[:, None],
        np.stack([-np.sin(others_yaw), np.cos(others_yaw)], -1)[:, None]], axis=1)  # (n, 4, 2)
    pa = np.einsum("nkd,nad->nak", a, axes)  # (n, axes, corners)
    pb = np.einsum("nkd,nad->nak", b, axes)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)


@dataclass
class EpisodeMetrics:
    """One row per episode: everything the paper's tables and our reports need."""

    scenario: str
    seed: int | None
    vehicle: str
    zombie_speed: float | None
    reason: str = ""
    success: bool = False
    collision: bool = False
    time_taken: float = 0.0
    route_completion: float = 0.0
    distance: float = 0.0
    mean_abs_accel: float = 0.0
    mean_abs_jerk: float = 0.0
    peak_lat_accel: float = 0.0
    mean_speed: float = 0.0
    max_speed: float = 0.0
    min_gap: float = math.inf
    min_ttc: float = math.inf
    ticks: int = 0

    def as_dict(self) -> dict:
        """JSON-safe: an unbounded gap or time-to-collision (no car ever ahead) becomes None."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


@dataclass
class MetricsAccumulator:
    """Collects per-tick kinematics; accelerations and jerks use the true tick length."""

    tick: float
    speeds: list[float] = field(default_factory=list)
    lat_accels: list[float] = field(default_factory=list)
    min_gap: float = math.inf
    min_ttc: float = math.inf

    def add(self, speed: float, yaw_rate: float, gap: float, ttc: float) -> None:
        self.speeds.append(speed)
        self.lat_accels.append(speed * yaw_rate)
        self.min_gap = min(self.min_gap, gap)
        self.min_ttc = min(self.min_ttc, ttc)

    def finish(self, m: EpisodeMetrics, reason: Termination, time_taken: float, completion: float,
               distance: float) -> EpisodeMetrics:
        v = np.asarray(self.speeds)
        acc = np.diff(v) / self.tick if len(v) > 1 else np.zeros(1)
        jerk = np.diff(acc) / self.tick if len(acc) > 1 else np.zeros(1)
        m.reason = reason.value
        m.success = reason is Termination.SUCCESS
        m.collision = reason is Termination.COLLISION
        m.time_taken = time_taken
        m.route_completion = float(np.clip(completion, 0.0, 1.0))
        m.distance = distance
        m.mean_abs_accel = float(np.mean(np.abs(acc)))
        m.mean_abs_jerk = float(np.mean(np.abs(jerk)))
        m.peak_lat_accel = float(np.max(np.abs(self.lat_accels))) if self.lat_accels else 0.0
        m.mean_speed = float(v.mean()) if len(v) else 0.0
        m.max_speed = float(v.max()) if len(v) else 0.0
        m.min_gap, m.min_ttc = self.min_gap, self.min_ttc
        m.ticks = len(v)
        return m
