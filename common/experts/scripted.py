"""A scripted demonstration driver that acts on the pedals and the wheel directly.

Its laws are its own, deliberately unlike moddec's stack: pure pursuit on a lateral path it plans
itself (a smoothstep lane change, not a Bezier), IDM-style speed keeping with a reaction delay, a
braking envelope for curves and speed limits, time-gap acceptance at stop lines (not RSS), and a
change-left / pass / change-right overtake. Pedal commands come from the car's own force balance
(the driver "knows its car"), plus Ornstein-Uhlenbeck noise on wheel and pedal. Everything random
is drawn from the episode's seed, so the same seed drives the same way.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from moddec.common.experts.style import DriverStyle, draw_style
from moddec.common.road.geometry import wrap_angle
from moddec.common.road.network import LineType
from moddec.common.sim.perception import lane_neighbours
from moddec.common.sim.scene import Scene

STYLE_STREAM = 0x5E1EC7     # keeps the expert's random stream apart from the scene's
BRISK = 1.6                 # accel and braking factor of a brisk move (also used to take a gap)
PREVIEW_STEP = 2.0          # m between curvature samples ahead
EMERGENCY_BRAKE = 6.0       # m/s^2: past this braking need the driver commits instead of stopping
LANE_CHANGE_CLEARANCE = 40.0  # m before a junction where lane changes stop
NOISE_TIME = 0.5            # s, correlation time of the wheel and pedal noise


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class ScriptedExpert:
    """``reset(scene, seed)`` before each episode, then ``act(scene)`` every tick."""

    def __init__(self, style: DriverStyle | None = None) -> None:
        self.fixed_style = style
        self.style: DriverStyle | None = style

    # ---- episode state --------------------------------------------------------------------------
    def reset(self, scene: Scene, seed: int | None) -> None:
        self.rng = np.random.default_rng([0 if seed is None else int(seed), STYLE_STREAM])
        self.style = self.fixed_style or draw_style(self.rng)
        delay = max(1, round(self.style.reaction_delay / scene.sim.tick))
        self._accel_queue: deque[float] = deque([0.0] * delay, maxlen=delay)
        self._steer_noise = self._pedal_noise = 0.0
        self._lat_from, self._lat_to, self._lat_start, self._lat_len = 0.0, 0.0, 0.0, 1.0
        self._stage = "cruise"   # overtake: cruise -> left -> pass -> right -> cruise
        self._overtaken: int | None = None
        self._committed: set[str] = set()
        self._brisk_until = -1.0
        self._waited = 0.0       # s stopped at a stop line (the driver grows impatient)

    # ---- lateral: where the wheel points ----------------------------------------------------------
    def _lateral_offset(self, s: float) -> float:
        return self._lat_from + (self._lat_to - self._lat_from) * _smoothstep((s - self._lat_start) / self._lat_len)

    def _change_lane(self, scene: Scene, to: float) -> None:
        s = scene.route_pos.s
        self._lat_from, self._lat_to = self._lateral_offset(s), to
        self._lat_start, self._lat_len = s, max(15.0, scene.state.speed * self.style.lane_change_time)

    def _steer(self, scene: Scene) -> float:
        st, m, route = scene.state, scene.ego.model, scene.route
        look = max(4.0, st.speed * self.style.lookahead_time)
        s_look = scene.route_pos.s + look
        tx, ty = route.position(s_look, self._lateral_offset(s_look))[0]
        alpha = float(wrap_angle(math.atan2(ty - st.y, tx - st.x) - st.yaw))
        wheel = math.atan2(2.0 * m.wheelbase * math.sin(alpha), math.hypot(tx - st.x, ty - st.y))
        return wheel / m.max_steer_angle

    # ---- longitudinal: how fast -------------------------------------------------------------------
    def _allowed_speeds(self, scene: Scene, horizon: float) -> tuple[np.ndarray, np.ndarray]:
        """(distances ahead, the speed each curve and speed limit allows there)."""
        route, s = scene.route, scene.route_pos.s
        ahead = np.arange(0.0, horizon + PREVIEW_STEP, PREVIEW_STEP)
        kappa = np.abs(np.asarray(wrap_angle(np.diff(route.heading(s + ahead))))) / PREVIEW_STEP
        v_curve = np.sqrt(self.style.lateral_accel / np.maximum(kappa, 1e-6))
        limits = np.array([route.lanes[i].speed_limit for i in route.index_at(s + ahead[1:])])
        return ahead[:-1], np.minimum(v_curve, limits)

    def _envelope_speed(self, scene: Scene, desired: float, brake: float) -> float:
        """The fastest speed from which every curve and speed limit ahead can be met at ``brake``."""
        v = max(scene.state.speed, 0.0)
        ahead, allowed = self._allowed_speeds(scene, v * v / (2 * brake) + 20.0)
        return float(min(desired, np.sqrt(allowed ** 2 + 2.0 * brake * ahead).min()))

    def _idm(self, v: float, v0: float, gap: float, dv: float, a_max: float, b: float) -> float:
        st = self.style
        free = 1.0 - (v / max(v0, 0.1)) ** 4
        if not math.isfinite(gap):
            return a_max * free
        s_star = st.min_gap + max(0.0, v * st.time_headway + v * dv / (2.0 * math.sqrt(a_max * b)))
        return a_max * (free - (s_star / max(gap, 0.1)) ** 2)

    def _time_to_cover(self, distance: float, v: float, a: float, v_max: float) -> float:
        """Seconds to drive ``distance`` accelerating at ``a`` from ``v`` up to ``v_max``."""
        v_max = max(v_max, v, 0.5)
        t_acc = (v_max - v) / a
        d_acc = v * t_acc + 0.5 * a * t_acc ** 2
        if d_acc >= distance:
            return (-v + math.sqrt(v * v + 2 * a * distance)) / a
        return t_acc + (distance - d_acc) / v_max

    def _stop_lines(self, scene: Scene, desired: float) -> tuple[float, float | None]:
        """(gap from the nose to where the driver must wait, inf if nowhere; approach speed cap).

        For each stop line ahead the driver accepts the gap when every priority car arrives at its
        conflict point at least ``gap_time`` after the ego has cleared it (plus a headway when it
        will end up behind the ego at a merge). Once it has accepted and can no longer stop
        comfortably, or it is past the line, it is committed and looks only at the car ahead."""
        route, rp, tr, st = scene.route, scene.route_pos, scene.traffic, self.style
        ego_len, v = scene.ego.model.length, max(scene.state.speed, 0.0)
        verdict: dict[str, bool] = {}
        to_stop: dict[str, float] = {}
        cap = None
        upcoming = route.lane_ids[rp.index:rp.index + 6]
        for k, c in enumerate(tr.conflicts):
            if c.yield_lane not in upcoming or c.stop_lane not in route.lane_ids or c.stop_lane in self._committed:
                continue
            dist_stop = float(route.starts[route.lane_ids.index(c.stop_lane)] - rp.s)
            if dist_stop < 0.0:
                self._committed.add(c.stop_lane)
                continue
            if dist_stop > 60.0:
                continue
            slots, dists = tr.approach_distances(k, signalled=True)
            if len(slots) == 0:
                verdict.setdefault(c.stop_lane, True)
                continue
            to_stop[c.stop_lane] = dist_stop
            yield_idx = route.lane_ids.index(c.yield_lane)
            merge = math.isclose(c.yield_s, route.lanes[yield_idx].length)
            to_clear = float(route.starts[yield_idx] + c.yield_s - rp.s) + ego_len / 2 + 2.0
            _, allowed = self._allowed_speeds(scene, max(to_clear, PREVIEW_STEP))
            t_clear = self._time_to_cover(max(to_clear, 0.0), v, BRISK * st.max_accel, min(desired, float(allowed.min())))
            margin = st.gap_time * max(0.5, 1.0 - 0.5 * self._waited / st.patience)  # impatience
            ok = True
            for i, dist in zip(slots, dists):
                v_z = float(tr.v[i])
                if dist < 0.0:  # already at or past the point
                    ok = ok and merge and -dist > st.min_gap + v_z * st.time_headway
                    continue
                need = t_clear + margin + (st.time_headway if merge else 0.0)
                front = dist - 0.5 * float(tr.length[i]) - 0.5 * scene.ego.model.width - 1.0
                ok = ok and front / max(v_z, 0.5) > need
            verdict[c.stop_lane] = verdict.get(c.stop_lane, True) and ok
            if dist_stop > 12.0:
                cap = st.approach_speed if cap is None else min(cap, st.approach_speed)
        wait = math.inf
        for lane_id, go in verdict.items():
            if lane_id not in to_stop:
                continue
            nose_gap = to_stop[lane_id] - ego_len / 2 - st.stop_margin
            if go:
                if v * v / (2 * st.comfort_brake) > nose_gap:
                    self._committed.add(lane_id)
                    if v < 2.0:  # setting off into a gap: briskly
                        self._brisk_until = scene.time + 3.0
            elif v * v / (2 * EMERGENCY_BRAKE) > nose_gap + st.stop_margin:
                self._committed.add(lane_id)  # too late to stop before the line: clear it instead
            else:
                wait = min(wait, max(nose_gap, 0.0))
        return wait, cap

    # ---- overtaking ---------------------------------------------------------------------------------
    def _overtake(self, scene: Scene, leader, desired: float) -> float:
        """Advance the overtake state machine; returns the desired speed for this tick."""
        route, rp, st = scene.route, scene.route_pos, self.style
        section = route.section_offsets(rp.index)
        lane, offset = route.lane_at(rp)
        here = next(k for k, (ln, _) in enumerate(section) if ln is lane)
        v = scene.state.speed
        junction_far = route.next_junction(rp.s)[0] > LANE_CHANGE_CLEARANCE and lane.junction is None
        if self._stage == "cruise":
            left_ok = here > 0 and lane.left_line is LineType.DASHED  # section_offsets lists left neighbours first
            if junction_far and left_ok and leader is not None and leader.gap < st.overtake_gap \
                    and leader.speed < desired - 5 / 3.6:
                side_lane, side_off = section[here - 1]
                front, rear = lane_neighbours(scene, side_off, side_lane.width)
                worth = front is None or front.speed > leader.speed + 5 / 3.6 or front.gap > leader.gap + st.overtake_gap
                if worth and self._side_free(front, rear, v):
                    self._stage, self._overtaken = "left", leader.slot
                    self._change_lane(scene, side_off)
        elif self._stage == "left":
            if abs(rp.d - self._lat_to) < 0.3:
                self._stage = "pass"
        elif self._stage == "pass":
            front, rear = lane_neighbours(scene, 0.0, route.lanes[rp.index].width)
            passed = self._overtaken is None or not scene.traffic.active[self._overtaken] or (
                rear is not None and rear.slot == self._overtaken and -rear.gap > st.return_gap)
            if passed and junction_far and self._side_free(front, rear, v):
                self._stage = "right"
                self._change_lane(scene, 0.0)
        elif self._stage == "right" and abs(rp.d) < 0.3:
            self._stage, self._overtaken = "cruise", None
        if self._stage in ("left", "pass"):
            return min(desired + 8 / 3.6, route.lanes[rp.index].speed_limit)
        return desired

    def _side_free(self, front, rear, v: float) -> bool:
        """A lane-change gap by time headways: room ahead at the ego's speed, room behind at the rear car's."""
        st = self.style
        ahead_ok = front is None or front.gap > st.min_gap + max(v - front.speed, 0.0) * 3.0 + v * 0.8 * st.time_headway
        behind_ok = rear is None or -rear.gap > st.min_gap + max(rear.speed - v, 0.0) * 3.0 + rear.speed * 0.6
        return ahead_ok and behind_ok

    # ---- pedals -------------------------------------------------------------------------------------
    def _pedal(self, scene: Scene, accel: float) -> float:
        """The pedal position that produces ``accel`` from the car's force balance."""
        m, st = scene.ego.model, scene.state
        v = max(st.speed, 0.0)
        if v < 0.3 and accel <= 0.05:
            return -0.4  # hold the car at rest
        resist = m.drag_coefficient * v * v + (m.rolling_resistance * m.mass * scene.sim.gravity if v > 0.3 else 0.0)
        force = m.mass * accel + resist
        if force >= 0.0:
            omega = max(v / m.wheel_radius, 1e-3)
            drive = min(m.max_drive_torque, m.max_power / omega) / m.wheel_radius
            return force / drive
        return force / (m.max_brake_torque / m.wheel_radius)

    def _ou(self, x: float, sigma: float, dt: float) -> float:
        theta = 1.0 / NOISE_TIME
        return x - theta * x * dt + sigma * math.sqrt(2.0 * theta * dt) * float(self.rng.standard_normal())

    # ---- one tick -----------------------------------------------------------------------------------
    def act(self, scene: Scene) -> tuple[float, float]:
        st, route, rp, dt = self.style, scene.route, scene.route_pos, scene.sim.tick
        v = max(scene.state.speed, 0.0)
        if scene.time >= self._brisk_until and self.rng.random() < st.brisk_rate / 60.0 * dt:
            self._brisk_until = scene.time + float(self.rng.uniform(2.0, 4.0))
        boost = BRISK if scene.time < self._brisk_until else 1.0
        a_max, brake = st.max_accel * boost, st.comfort_brake * boost

        lane = route.lanes[rp.index]
        desired = min(st.desired_speed, lane.speed_limit)
        width = lane.width
        leader, _ = lane_neighbours(scene, self._lateral_offset(rp.s), width)
        desired = self._overtake(scene, leader, desired)
        if self._stage in ("left", "right"):  # mid-change: mind both lanes
            other, _ = lane_neighbours(scene, self._lat_to, width)
            if other is not None and (leader is None or other.gap < leader.gap):
                leader = other
        v0 = self._envelope_speed(scene, desired, brake)
        wait, cap = self._stop_lines(scene, desired)
        if cap is not None:
            v0 = min(v0, cap)
        accel = self._idm(v, v0, leader.gap if leader else math.inf, v - leader.speed if leader else 0.0, a_max, brake)
        self._waited = self._waited + dt if math.isfinite(wait) and v < 0.5 else 0.0
        if math.isfinite(wait):
            accel = min(accel, self._idm(v, v0, wait, v, a_max, brake))
        accel = max(accel, -8.0)
        self._accel_queue.append(accel)
        delayed = self._accel_queue[0]

        self._steer_noise = self._ou(self._steer_noise, st.steer_noise, dt)
        self._pedal_noise = self._ou(self._pedal_noise, st.pedal_noise, dt)
        steer = self._steer(scene) + self._steer_noise
        pedal = self._pedal(scene, delayed) + (self._pedal_noise if v > 0.3 else 0.0)
        return float(np.clip(steer, -1.0, 1.0)), float(np.clip(pedal, -1.0, 1.0))
