"""A driving style drawn per episode, as the paper's experts varied their strategy each episode."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class DriverStyle:
    desired_speed: float       # m/s on free road (capped by the speed limit)
    time_headway: float        # s to the car ahead
    min_gap: float             # m, bumper to bumper when stopped
    max_accel: float           # m/s^2 the driver is willing to use
    comfort_brake: float       # m/s^2
    lateral_accel: float       # m/s^2 accepted in curves
    gap_time: float            # s: a crossing or merge is accepted when traffic arrives this much after the ego clears it
    patience: float            # s of waiting after which the accepted gap has shrunk to half
    approach_speed: float      # m/s towards a stop line with priority traffic about
    stop_margin: float         # m between the nose and the stop line when waiting
    reaction_delay: float      # s between seeing and acting (longitudinal)
    lookahead_time: float      # s of travel to the steering pursuit point
    lane_change_time: float    # s a lane change takes
    overtake_gap: float        # m: a slow leader this close makes the driver think of overtaking
    return_gap: float          # m in front of the overtaken car before cutting back in
    steer_noise: float         # std of the steering noise (Ornstein-Uhlenbeck, fraction of full lock)
    pedal_noise: float         # std of the pedal noise (fraction of full pedal)
    brisk_rate: float          # brisk moves per minute (harder acceleration and braking for a few seconds)

    def as_dict(self) -> dict:
        return {k: round(float(v), 6) for k, v in asdict(self).items()}


STYLE_RANGES: dict[str, tuple[float, float]] = {
    "desired_speed": (28 / 3.6, 40 / 3.6),
    "time_headway": (1.0, 2.2),
    "min_gap": (2.0, 4.0),
    "max_accel": (1.2, 2.4),
    "comfort_brake": (1.8, 3.0),
    "lateral_accel": (1.5, 2.8),
    "gap_time": (0.8, 2.0),
    "patience": (20.0, 60.0),
    "approach_speed": (14 / 3.6, 22 / 3.6),
    "stop_margin": (0.5, 2.0),
    "reaction_delay": (0.1, 0.4),
    "lookahead_time": (0.8, 1.3),
    "lane_change_time": (2.5, 4.5),
    "overtake_gap": (25.0, 45.0),
    "return_gap": (6.0, 14.0),
    "steer_noise": (0.003, 0.015),
    "pedal_noise": (0.02, 0.06),
    "brisk_rate": (0.0, 2.0),
}


def draw_style(rng: np.random.Generator) -> DriverStyle:
    """Every field uniform in its range (``STYLE_RANGES``), from the episode's own generator."""
    return DriverStyle(**{k: float(rng.uniform(lo, hi)) for k, (lo, hi) in STYLE_RANGES.items()})
