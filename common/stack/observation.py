"""The decision module's input: the local map and traffic around the ego, as one float32 vector.

The layout follows the paper: lane points at exponentially spaced slots ahead (slot i at 1.3^i m,
1.3 … 66.5 m) for the ego lane's two lines and the legal region's two edges, in the ego frame and
in 3D; the 6 nearest vehicles within 70 m with a presence flag (no magic padding values); the ego's
own motion and last control; what the route does at the next junction; and the traffic with
priority at the nearest stop line ahead, its crossings and its merges apart: how far the line and
the conflict points are, how soon the first car with priority (by its indicators) reaches a
crossing point (0 while one is still in it) and a merge point, how far ahead of the merge point the
last car past it is, and how long the ego has stood there — what a driver reads to take a gap (a
merge needs a longer one: the ego must reach the point further on and get up to speed there; a
driver who has waited long takes a shorter one). ``LAYOUT`` names every index, and
``LAYOUT_VERSION`` changes whenever the layout does (datasets record it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from moddec.common.road.network import Turn
from moddec.common.stack.junction import JUNCTION_SLACK, conflicts_ahead

LAYOUT_VERSION = "3"
SLOT_BASE = 1.3
N_SLOTS = 16
LANE_LINES = ("ego_left", "ego_right", "legal_left", "legal_right")
N_VEHICLES = 6
VEHICLE_RANGE = 70.0
VEHICLE_FIELDS = ("present", "x", "y", "cos_yaw", "sin_yaw", "vx", "vy", "ax", "ay", "length", "width")
EGO_FIELDS = ("speed", "accel", "lateral_speed", "yaw_rate", "steer", "throttle_brake")
JUNCTION_HORIZON = 100.0
GOAL_HORIZON = 200.0
ROUTE_FIELDS = ("junction_distance", "turn_straight", "turn_left", "turn_right", "turn_u", "goal_distance")
JUNCTION_FIELDS = ("present", "stop_distance", "cross_distance", "cross_arrival", "merge_distance", "merge_arrival",
                   "merge_passed_gap", "waited")
JUNCTION_RANGE = 60.0    # m: stop lines this close are described
ARRIVAL_HORIZON = 12.0   # s: an arrival later than this (or none) reads as this; the scripted drivers take merge gaps
                         # of up to about 11 s at the left turn (the time to clear, a margin and a headway)
PASSED_HORIZON = 50.0    # m: no car past the point (or one further ahead) reads as this
WAIT_HORIZON = 60.0      # s: a longer wait at the line reads as this
_J = {name: i for i, name in enumerate(JUNCTION_FIELDS)}   # the junction block's index of each field
SLOT_DISTANCES = SLOT_BASE ** np.arange(1, N_SLOTS + 1)


@dataclass(frozen=True)
class ObservationLayout:
    """Named blocks of the observation vector; ``names`` gives one name per element."""

    blocks: tuple[tuple[str, tuple[int, ...]], ...]
    names: tuple[str, ...] = field(init=False)
    slices: dict[str, slice] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        names: list[str] = []
        slices, start = {}, 0
        for block, shape in self.blocks:
            for idx in np.ndindex(*shape):
                names.append(".".join([block, *(self._label(block, i, n) for i, n in enumerate(idx))]))
            slices[block] = slice(start, len(names))
            start = len(names)
        object.__setattr__(self, "names", tuple(names))
        object.__setattr__(self, "slices", slices)

    @staticmethod
    def _label(block: str, axis: int, n: int) -> str:
        if block == "lanes":
            return LANE_LINES[n] if axis == 0 else (str(n) if axis == 1 else "xyz"[n])
        if block == "vehicles":
            return str(n) if axis == 0 else VEHICLE_FIELDS[n]
        if block == "ego":
            return EGO_FIELDS[n]
        if block == "route":
            return ROUTE_FIELDS[n]
        if block == "junction":
            return JUNCTION_FIELDS[n]
        return str(n)

    @property
    def size(self) -> int:
        return len(self.names)

    def slice(self, block: str) -> slice:
        try:
            return self.slices[block]
        except KeyError:
            raise KeyError(f"no block {block!r}; blocks: {[b for b, _ in self.blocks]}") from None

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no observation element {name!r}") from None

    def view(self, obs: np.ndarray, block: str) -> np.ndarray:
        """The block of one observation, in its natural shape (e.g. lanes: (4, 16, 3))."""
        shape = dict(self.blocks)[block]
        return obs[self.slice(block)].reshape(shape)


LAYOUT = ObservationLayout((
    ("lanes", (len(LANE_LINES), N_SLOTS, 3)),
    ("vehicles", (N_VEHICLES, len(VEHICLE_FIELDS))),
    ("ego", (len(EGO_FIELDS),)),
    ("route", (len(ROUTE_FIELDS),)),
    ("junction", (len(JUNCTION_FIELDS),)),
))


def validate_observation(obs) -> np.ndarray:
    """The observation as float32, or a clear error for a wrong size or a non-finite value."""
    arr = np.asarray(obs, dtype=np.float32)
    if arr.shape != (LAYOUT.size,):
        raise ValueError(f"observation must have shape ({LAYOUT.size},) (layout v{LAYOUT_VERSION}), got {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if len(bad):
        raise ValueError(f"observation has non-finite values at {[LAYOUT.names[i] for i in bad[:5]]}")
    return arr


class LocalMapObserver:
    """Builds the observation from a Scene (the ground truth stands in for perception)."""

    def __init__(self) -> None:
        self.space = gym.spaces.Box(-np.inf, np.inf, shape=(LAYOUT.size,), dtype=np.float32)
        self.layout = LAYOUT

    def observe(self, scene) -> np.ndarray:
        st, route, rp = scene.state, scene.route, scene.route_pos
        out = np.zeros(LAYOUT.size, dtype=np.float32)
        c, s = math.cos(st.yaw), math.sin(st.yaw)

        def to_ego(pts: np.ndarray) -> np.ndarray:
            rel = pts - (st.x, st.y)
            return np.stack([rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c], axis=-1)

        stations = rp.s + SLOT_DISTANCES
        lane, offset = route.lane_at(rp)
        width = lane.width
        legal = route.legal_offsets_at(stations)
        offsets = np.concatenate([np.full(N_SLOTS, offset + width / 2), np.full(N_SLOTS, offset - width / 2),
                                  legal[:, 0], legal[:, 1]])  # in LANE_LINES order, one call for all four
        pts = route.position(np.tile(stations, len(LANE_LINES)), offsets)
        lanes = np.zeros((len(LANE_LINES), N_SLOTS, 3))
        lanes[:, :, :2] = to_ego(pts).reshape(len(LANE_LINES), N_SLOTS, 2)
        out[LAYOUT.slice("lanes")] = lanes.ravel()

        out[LAYOUT.slice("vehicles")] = self._vehicles(scene, to_ego, c, s).ravel()
        steer, throttle = scene.last_control
        out[LAYOUT.slice("ego")] = (st.speed, scene.ego_accel, st.lateral_speed, st.yaw_rate, steer, throttle)

        dist, turn = scene.next_junction()
        route_block = np.zeros(len(ROUTE_FIELDS))
        route_block[0] = min(dist, JUNCTION_HORIZON)
        one_hot = {Turn.STRAIGHT: 1, Turn.LEFT: 2, Turn.RIGHT: 3, Turn.U_TURN: 4}
        if turn in one_hot:
            route_block[one_hot[turn]] = 1.0
        route_block[5] = min(route.length - scene.config.goal_length - rp.s, GOAL_HORIZON)
        out[LAYOUT.slice("route")] = route_block
        out[LAYOUT.slice("junction")] = junction_block(scene)
        return out

    def _vehicles(self, scene, to_ego, c: float, s: float) -> np.ndarray:
        block = np.zeros((N_VEHICLES, len(VEHICLE_FIELDS)))
        tr = scene.traffic
        act = np.flatnonzero(tr.active)
        if len(act) == 0:
            return block
        xy, yaw = scene.traffic_xy[act], scene.traffic_yaw[act]
        st = scene.state
        dist = np.hypot(xy[:, 0] - st.x, xy[:, 1] - st.y)
        keep = dist <= VEHICLE_RANGE
        if not keep.any():
            return block
        order = np.argsort(dist[keep], kind="stable")[:N_VEHICLES]
        idx = act[keep][order]
        rel = to_ego(xy[keep][order])
        dyaw = yaw[keep][order] - st.yaw
        v, a = tr.v[idx], tr.a[idx]
        n = len(idx)
        block[:n, 0] = 1.0
        block[:n, 1:3] = rel
        block[:n, 3], block[:n, 4] = np.cos(dyaw), np.sin(dyaw)
        block[:n, 5], block[:n, 6] = v * np.cos(dyaw), v * np.sin(dyaw)
        block[:n, 7], block[:n, 8] = a * np.cos(dyaw), a * np.sin(dyaw)
        block[:n, 9], block[:n, 10] = tr.length[idx], tr.width[idx]
        return block


def junction_block(scene) -> np.ndarray:
    """The ``junction`` block: the nearest stop line within ``JUNCTION_RANGE`` (or up to
    ``JUNCTION_SLACK`` m behind) whose conflict points have cars with priority approaching, by their
    indicators, its crossings and merges described apart. ``stop_distance`` is the m from the ego to
    the line; ``cross_distance`` and ``merge_distance`` to the nearest crossing and merge point;
    ``cross_arrival`` and ``merge_arrival`` the s until the first of the cars reaches its point (its
    front, at its speed, at least 0.5 m/s), ``cross_arrival`` 0 while a car is still in a crossing
    (past its point by less than its length and the clearing margin); ``merge_passed_gap`` the m the
    nearest car already past a merge point is ahead of it; ``waited`` the s the ego has stood
    (``Scene.stopped_time``: below the stall speed, up to ``WAIT_HORIZON``). What is absent reads
    as nothing there: present 0, distances ``JUNCTION_RANGE``, arrivals and the gap at their
    horizons, waited 0."""
    nothing = {"present": 0.0, "stop_distance": JUNCTION_RANGE, "cross_distance": JUNCTION_RANGE,
               "cross_arrival": ARRIVAL_HORIZON, "merge_distance": JUNCTION_RANGE, "merge_arrival": ARRIVAL_HORIZON,
               "merge_passed_gap": PASSED_HORIZON, "waited": 0.0}
    block = np.array([nothing[name] for name in JUNCTION_FIELDS])
    conflicts = list(conflicts_ahead(scene, JUNCTION_RANGE, behind=JUNCTION_SLACK, signalled=True))
    if not conflicts:
        return block
    nearest = min(c.to_stop for c in conflicts)
    tr = scene.traffic
    block[_J["present"]], block[_J["stop_distance"]] = 1.0, nearest
    block[_J["waited"]] = min(scene.stopped_time, WAIT_HORIZON)
    for c in conflicts:
        if c.to_stop != nearest:
            continue
        kind = "merge" if c.merge else "cross"
        dist, arrival = _J[f"{kind}_distance"], _J[f"{kind}_arrival"]
        block[dist] = min(block[dist], c.to_point)
        ahead = c.dists >= 0.0
        if ahead.any():
            front = c.dists[ahead] - 0.5 * tr.length[c.slots[ahead]]
            block[arrival] = min(block[arrival],
                                 float(np.min(np.maximum(front, 0.0) / np.maximum(tr.v[c.slots[ahead]], 0.5))))
        if (~ahead).any():
            if c.merge:   # the car to merge behind
                block[_J["merge_passed_gap"]] = min(block[_J["merge_passed_gap"]], float(np.min(-c.dists[~ahead])))
            else:         # a car is still in the crossing
                block[arrival] = 0.0
    return block
