"""A deliberately simple scripted driver for smoke runs and demos of the simulator.

Pure pursuit on the route's centre line and a proportional speed law that keeps a time gap to the
car ahead. It is not the demonstration expert (that one has its own styles and gap acceptance) and
it does not yield at junctions: it exists to show the world working end to end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from moddec.common.sim.scene import Scene


@dataclass(frozen=True)
class Autopilot:
    cruise_speed: float = 30 / 3.6   # m/s
    lookahead_time: float = 1.0      # s of travel to the pursuit point
    min_lookahead: float = 5.0       # m
    time_gap: float = 1.8            # s to the car ahead
    standstill_gap: float = 5.0      # m
    speed_gain: float = 0.5          # throttle per m/s of error

    def act(self, scene: Scene) -> tuple[float, float]:
        st, m = scene.state, scene.ego.model
        look = max(self.min_lookahead, st.speed * self.lookahead_time)
        tx, ty = scene.route.position(scene.route_pos.s + look)[0]
        dx, dy = tx - st.x, ty - st.y
        alpha = math.atan2(dy, dx) - st.yaw
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        wheel = math.atan2(2.0 * m.wheelbase * math.sin(alpha), math.hypot(dx, dy))
        steer = max(-1.0, min(1.0, wheel / m.max_steer_angle))
        lane = scene.route.lanes[scene.route_pos.index]
        target = min(self.cruise_speed, lane.speed_limit)
        gap, _ = scene.gap_ahead()
        if math.isfinite(gap):
            target = min(target, max(0.0, (gap - self.standstill_gap) / self.time_gap))
        throttle = max(-1.0, min(1.0, self.speed_gain * (target - st.speed)))
        return steer, throttle
