"""Zombie traffic: kinematic cars on lane-graph paths, IDM car following and junction yielding.

Everything is a numpy array over cars, so the per-tick cost stays near-flat in the number of cars:
each car's path is resampled every ``PATH_STEP`` metres into one padded table, leaders are found
through a (car x lane) matrix of lane start offsets along each path, and yielding checks a
(conflict x lane) matrix of distances to each conflict point. Whatever occupies a lane — another
zombie, the ego (on every lane its footprint covers) — is a potential leader. A car that has
committed to a conflict (it can no longer stop, or has set off from its stop line) and the priority
zombies see each other mirrored across the conflict point, as if the two approaches were one lane,
so neither drives into the other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from moddec.common.road.conflicts import Conflict, find_conflicts
from moddec.common.road.network import RoadNetwork

PATH_STEP = 0.5           # m between path table samples
LOOKAHEAD = 120.0         # m: leaders further away are ignored
WATCH_DISTANCE = 80.0     # m upstream of a conflict point that a yielding car looks at
STOP_SLACK = 0.5          # m past its stop point where a yielding car may still come to rest
CLEAR_MARGIN = 2.0        # m past a conflict point that a crossing car's rear must reach to be clear


@dataclass(frozen=True)
class IDMParams:
    """Intelligent Driver Model (Treiber et al. 2000) plus gap acceptance at yield points."""

    max_accel: float = 1.5        # m/s^2
    comfort_brake: float = 2.0    # m/s^2
    max_brake: float = 8.0        # m/s^2, physical limit of the kinematic update
    time_headway: float = 1.2     # s
    min_gap: float = 2.5          # m, bumper to bumper at standstill
    delta: float = 4.0
    accept_time_gap: float = 3.5  # s: a conflict is free when priority traffic is farther than this
    stop_margin: float = 1.0      # m before a conflict point where a yielding car stops


@dataclass(frozen=True)
class _PathTables:
    xy: np.ndarray             # (samples, 2) every PATH_STEP metres
    yaw: np.ndarray            # (samples,) unwrapped
    lane_at: np.ndarray        # (samples,) lane index under each sample
    lane_start_at: np.ndarray  # (samples,) path s where that lane starts
    lane_offset: np.ndarray    # (lanes,) path s of each lane's start, NaN if not on the path
    length: float
    stops: list[tuple[float, int]]  # (path s of the stop line, conflict index) for yield points


@dataclass
class OccupancyEntry:
    """Something other than a zombie on a lane (the ego): lane index, s on that lane, speed along
    the lane, length."""

    lane: int
    s: float
    v: float
    length: float


class Traffic:
    """A fixed-capacity pool of zombie cars; inactive slots are parked and skipped."""

    def __init__(self, network: RoadNetwork, capacity: int, params: IDMParams | None = None) -> None:
        self.network = network
        self.capacity = capacity
        self.params = params or IDMParams()
        n_lanes = len(network.lanes)
        self.active = np.zeros(capacity, dtype=bool)
        self._rows = np.arange(capacity)
        self.s = np.zeros(capacity)
        self.v = np.zeros(capacity)
        self.a = np.zeros(capacity)
        self.v_target = np.zeros(capacity)
        self.length = np.full(capacity, 4.5)
        self.width = np.full(capacity, 1.8)
        self.path_len = np.zeros(capacity)
        self._lane_offset = np.full((capacity, n_lanes), np.nan)
        self._max_samples = 2
        self._xy = np.zeros((capacity, 2, 2))
        self._yaw = np.zeros((capacity, 2))
        self._lane_at = np.zeros((capacity, 2), dtype=np.int64)
        self._lane_start_at = np.zeros((capacity, 2))
        self.conflicts: list[Conflict] = find_conflicts(network)
        self._watch = self._watch_matrix()
        lane_index = lambda lane_id: self.network.lane(lane_id).index  # noqa: E731
        self._yield_lane = np.array([lane_index(c.yield_lane) for c in self.conflicts], dtype=np.int64)
        self._yield_s = np.array([c.yield_s for c in self.conflicts], dtype=float)
        self._priority_lane = np.array([lane_index(c.priority_lane) for c in self.conflicts], dtype=np.int64)
        self._priority_s = np.array([c.priority_s for c in self.conflicts], dtype=float)
        # per-car conflict points on its path: flattened (owner, path s, conflict index)
        self._stop_owner = np.zeros(0, dtype=np.int64)
        self._stop_s = np.zeros(0)
        self._stop_conflict = np.zeros(0, dtype=np.int64)
        self._paths: dict[tuple[str, ...], _PathTables] = {}
        self._slot_path: list[_PathTables | None] = [None] * capacity

    # ---- setup --------------------------------------------------------------------------------
    def _watch_matrix(self) -> np.ndarray:
        """W[k, lane]: distance from the start of ``lane`` to conflict k's point along the priority
        approach (NaN where the lane is not upstream within WATCH_DISTANCE)."""
        w = np.full((len(self.conflicts), len(self.network.lanes)), np.nan)
        for k, c in enumerate(self.conflicts):
            frontier = [(c.priority_lane, c.priority_s)]
            while frontier:
                lane_id, dist = frontier.pop()
                idx = self.network.lane(lane_id).index
                if not np.isnan(w[k, idx]) and w[k, idx] <= dist:
                    continue
                w[k, idx] = dist
                for pred in self.network.predecessors(lane_id):
                    d = dist + self.network.lane(pred).length
                    if d - self.network.lane(pred).length < WATCH_DISTANCE:
                        frontier.append((pred, d))
        return w

    def _grow_tables(self, samples: int) -> None:
        if samples <= self._max_samples:
            return
        pad = samples - self._max_samples
        self._xy = np.pad(self._xy, ((0, 0), (0, pad), (0, 0)), mode="edge")
        self._yaw = np.pad(self._yaw, ((0, 0), (0, pad)), mode="edge")
        self._lane_at = np.pad(self._lane_at, ((0, 0), (0, pad)), mode="edge")
        self._lane_start_at = np.pad(self._lane_start_at, ((0, 0), (0, pad)), mode="edge")
        self._max_samples = samples

    def _path_tables(self, path: tuple[str, ...]) -> _PathTables:
        """Resampled geometry of a path, computed once per distinct path (continuous traffic
        respawns on the same few paths)."""
        cached = self._paths.get(path)
        if cached is not None:
            return cached
        if not path:
            raise ValueError("zombie path is empty: give at least one lane id")
        lanes = [self.network.lane(lid) for lid in path]
        for a, b in zip(path, path[1:]):
            if b not in self.network.successors(a):
                raise ValueError(f"zombie path: {b!r} does not follow {a!r}")
        starts = np.concatenate([[0.0], np.cumsum([ln.length for ln in lanes])])
        total = float(starts[-1])
        st = np.minimum(np.arange(int(math.ceil(total / PATH_STEP)) + 2) * PATH_STEP, total)
        idx = np.clip(np.searchsorted(starts, st, side="right") - 1, 0, len(lanes) - 1)
        xy = np.empty((len(st), 2))
        yaw = np.empty(len(st))
        for j, ln in enumerate(lanes):
            m = idx == j
            xy[m] = ln.geometry.position(st[m] - starts[j])
            yaw[m] = ln.geometry.heading(st[m] - starts[j])
        offsets = np.full(len(self.network.lanes), np.nan)
        for j, ln in enumerate(lanes):
            if np.isnan(offsets[ln.index]):
                offsets[ln.index] = starts[j]
        stops = [(float(offsets[self.network.lane(c.stop_lane).index]), k)
                 for k, c in enumerate(self.conflicts)
                 if not np.isnan(offsets[self.network.lane(c.yield_lane).index])
                 and not np.isnan(offsets[self.network.lane(c.stop_lane).index])]
        tables = _PathTables(xy, np.unwrap(yaw), np.array([lanes[j].index for j in idx], dtype=np.int64),
                             starts[idx], offsets, total, stops)
        self._paths[path] = tables
        return tables

    def spawn(self, path: list[str] | tuple[str, ...], s: float, speed: float, target_speed: float,
              length: float = 4.5, width: float = 1.8) -> int:
        """Put a car on ``path`` (lane ids, each a successor of the one before) at distance s.
        Returns its slot, or -1 when the pool is full."""
        tables = self._path_tables(tuple(path))
        if not 0.0 <= s < tables.length:
            raise ValueError(f"zombie start s={s:.1f} outside its path (length {tables.length:.1f} m)")
        free = np.flatnonzero(~self.active)
        if len(free) == 0:
            return -1
        i = int(free[0])
        n = len(tables.xy)
        self._grow_tables(n)
        self._xy[i, :n], self._xy[i, n:] = tables.xy, tables.xy[-1]
        self._yaw[i, :n], self._yaw[i, n:] = tables.yaw, tables.yaw[-1]
        self._lane_at[i, :n], self._lane_at[i, n:] = tables.lane_at, tables.lane_at[-1]
        self._lane_start_at[i, :n], self._lane_start_at[i, n:] = tables.lane_start_at, tables.lane_start_at[-1]
        self._lane_offset[i] = tables.lane_offset
        self._slot_path[i] = tables
        self.active[i] = True
        self.s[i], self.v[i], self.a[i] = s, speed, 0.0
        self.v_target[i], self.length[i], self.width[i] = target_speed, length, width
        self.path_len[i] = tables.length
        self._rebuild_stops()
        return i

    def despawn(self, i: int) -> None:
        self.active[i] = False
        self._lane_offset[i] = np.nan
        self._slot_path[i] = None
        self._rebuild_stops()

    def clear(self) -> None:
        self.active[:] = False
        self._lane_offset[:] = np.nan
        self._slot_path = [None] * self.capacity
        self._rebuild_stops()

    def _rebuild_stops(self) -> None:
        """Yield points on each car's path: it waits at the stop line (the entry of the junction
        lane chain), not at the conflict point itself, so a waiting car never blocks the junction."""
        owners, ss, ks = [], [], []
        for i in np.flatnonzero(self.active):
            for stop_s, k in self._slot_path[i].stops:
                owners.append(i)
                ss.append(stop_s)
                ks.append(k)
        self._stop_owner = np.array(owners, dtype=np.int64)
        self._stop_s = np.array(ss)
        self._stop_conflict = np.array(ks, dtype=np.int64)

    # ---- state --------------------------------------------------------------------------------
    def _sample(self, table: np.ndarray, s: np.ndarray) -> np.ndarray:
        # np.minimum/np.maximum rather than np.clip: the same values without np.clip's per-call overhead
        f = s / PATH_STEP
        k = np.minimum(np.maximum(f.astype(np.int64), 0), self._max_samples - 2)
        t = np.minimum(np.maximum(f - k, 0.0), 1.0)
        rows = self._rows
        lo, hi = table[rows, k], table[rows, k + 1]
        if table.ndim == 3:
            t = t[:, None]
        return lo + (hi - lo) * t

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) and yaw of every slot (inactive slots hold stale values)."""
        return self._sample(self._xy, self.s), self._sample(self._yaw, self.s)

    def lane_positions(self) -> tuple[np.ndarray, np.ndarray]:
        """(lane index, s on that lane) of every slot."""
        k = np.minimum(np.maximum((self.s / PATH_STEP).astype(np.int64), 0), self._max_samples - 1)
        rows = self._rows
        lane = self._lane_at[rows, k]
        return lane, self.s - self._lane_start_at[rows, k]

    def approach_distances(self, k: int, signalled: bool = False,
                           positions: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Active cars approaching conflict k along its priority lane (or past it by up to a car
        length): their slots and their distances to the conflict point (negative once past).
        ``signalled`` keeps only cars whose path takes the priority lane, as their indicators
        would tell a driver (a car going straight does not threaten a turning lane's conflict).
        ``positions``: ``lane_positions()`` where the caller already has them for this state."""
        lane, s_lane = positions if positions is not None else self.lane_positions()
        act = np.flatnonzero(self.active)
        if signalled:
            act = act[~np.isnan(self._lane_offset[act, self.network.lane(self.conflicts[k].priority_lane).index])]
        dist = self._watch[k, lane[act]] - s_lane[act]
        keep = ~np.isnan(dist) & (dist >= -(self.length[act] + CLEAR_MARGIN))
        return act[keep], dist[keep]

    # ---- dynamics -----------------------------------------------------------------------------
    def _idm(self, v, v0, gap, dv) -> np.ndarray:
        p = self.params
        free = 1.0 - (v / np.maximum(v0, 0.1)) ** p.delta
        s_star = p.min_gap + np.maximum(0.0, v * p.time_headway + v * dv / (2 * math.sqrt(p.max_accel * p.comfort_brake)))
        inter = (s_star / np.maximum(gap, 0.1)) ** 2
        return p.max_accel * (free - np.where(np.isfinite(gap), inter, 0.0))

    def _committed_occupant_images(self, others) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Images on priority lanes of the occupants driving a yielding junction lane (their centre on
        it), placed as far before each conflict point as the occupant is (lane, s, v, length)."""
        lanes, ss, vs, lens = [], [], [], []
        for o in others:
            if o.s < 0.0:
                continue  # its centre is not in the junction yet: a car waiting at the line (nose over it) has not committed
            ks = np.flatnonzero(self._yield_lane == o.lane)
            for k in ks:
                to_point = self._yield_s[k] - o.s
                if to_point > -(0.5 * o.length + CLEAR_MARGIN):
                    lanes.append(self._priority_lane[k])
                    ss.append(self._priority_s[k] - to_point)
                    vs.append(o.v)
                    lens.append(o.length)
        return (np.array(lanes, dtype=np.int64), np.array(ss, dtype=float), np.array(vs, dtype=float),
                np.array(lens, dtype=float))

    def step(self, dt: float, others: list[OccupancyEntry] = ()) -> None:
        """Advance every active car by dt; ``others`` are non-zombie occupants such as the ego."""
        act = self.active
        if not act.any():
            return
        p = self.params
        rows = self._rows
        lane, s_lane = self.lane_positions()
        zi = np.flatnonzero(act)
        e_lane = np.concatenate([lane[zi], [o.lane for o in others]]).astype(np.int64)
        e_s = np.concatenate([s_lane[zi], [o.s for o in others]])
        e_v = np.concatenate([self.v[zi], [o.v for o in others]])
        e_len = np.concatenate([self.length[zi], [o.length for o in others]])
        e_owner = np.concatenate([zi, np.full(len(others), -1)])

        # yielding: a conflict is blocked while priority traffic is close to its point
        stopping = None
        img_lane, img_s, img_v, img_len, img_owner = (np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0),
                                                      np.zeros(0), np.zeros(0, dtype=np.int64))
        seen_gap, seen_v = np.full((self.capacity, 0), np.inf), np.zeros(0)
        if len(self._stop_owner):
            dist = self._watch[:, e_lane] - e_s[None, :]                   # (conflicts, entries)
            near = (dist >= -(e_len[None, :] + 2.0)) & (dist <= e_v[None, :] * p.accept_time_gap + 5.0)
            blocked = np.any(near, axis=1)
            own, k = self._stop_owner, self._stop_conflict
            stop_gap = self._stop_s - self.s[own] - 0.5 * self.length[own] - p.stop_margin
            v_own = self.v[own]
            # a car has committed once it cannot stop near its stop point any more, or has set off
            # from it (accelerating there: a car stopping for the point is braking or at rest)
            set_off = (stop_gap < STOP_SLACK) & (self.a[own] > 0.0)
            can_stop = (stop_gap > v_own ** 2 / (2 * p.max_brake) - STOP_SLACK) & ~set_off
            stopping = blocked[k] & can_stop
            # a committed car and the priority traffic see each other mirrored across the conflict
            # point, as if both approaches were one lane, until the crosser's rear has cleared it
            to_point = self._lane_offset[own, self._yield_lane[k]] + self._yield_s[k] - self.s[own]
            crossing = ~can_stop & (to_point > -(0.5 * self.length[own] + CLEAR_MARGIN))
            c_own, c_k, c_to = own[crossing], k[crossing], to_point[crossing]
            # ... the crosser as an image on the priority lane, for the priority traffic behind it
            img_lane, img_s, img_owner = self._priority_lane[c_k], self._priority_s[c_k] - c_to, c_own
            img_v, img_len = self.v[c_own], self.length[c_own]
            # ... and the priority zombies nearer the point than the crosser, as leaders on its path
            nz = len(zi)
            d_prio = dist[c_k, :nz]                                          # (crossers, zombies)
            on_priority_path = ~np.isnan(self._lane_offset[zi[None, :], self._priority_lane[c_k][:, None]])
            ahead = on_priority_path & (d_prio < c_to[:, None]) & (zi[None, :] != c_own[:, None])
            g = c_to[:, None] - d_prio - 0.5 * (self.length[c_own][:, None] + e_len[None, :nz])
            g = np.where(ahead, g, np.inf)
            jb = np.argmin(g, axis=1)
            seen_gap = np.full((self.capacity, len(c_own)), np.inf)     # (cars, crossers)
            seen_gap[c_own, np.arange(len(c_own))] = g[np.arange(len(c_own)), jb]
            seen_v = e_v[jb]

        # a non-zombie occupant (the ego) inside a junction lane that crosses or merges into a
        # priority lane is committed: the priority traffic sees it mirrored too, until it has cleared
        o_lane, o_s, o_v, o_len = self._committed_occupant_images(others)
        img_lane, img_s = np.concatenate([img_lane, o_lane]), np.concatenate([img_s, o_s])
        img_v, img_len = np.concatenate([img_v, o_v]), np.concatenate([img_len, o_len])
        img_owner = np.concatenate([img_owner, np.full(len(o_lane), -1)])

        # leaders: where each entry (and each crosser's image) sits along each car's path
        l_lane = np.concatenate([e_lane, img_lane])
        l_s = np.concatenate([e_s, img_s])
        l_len = np.concatenate([e_len, img_len])
        l_owner = np.concatenate([e_owner, img_owner])
        along = self._lane_offset[:, l_lane] + l_s[None, :]             # (cars, entries)
        gap = along - self.s[:, None] - 0.5 * (self.length[:, None] + l_len[None, :])
        raw = along - self.s[:, None]
        ok = (raw > 0.0) & (raw < LOOKAHEAD) & (l_owner[None, :] != rows[:, None])
        gap = np.hstack([np.where(ok, gap, np.inf), seen_gap])
        l_v = np.concatenate([e_v, img_v, seen_v])
        j = np.argmin(gap, axis=1)
        accel = self._idm(self.v, self.v_target, gap[rows, j], self.v - l_v[j])
        # the hard cap below is for real leaders only: images are braked for, never jumped to a stop
        lead_gap = gap[:, :len(e_lane)].min(axis=1)

        if stopping is not None and stopping.any():
            a_stop = self._idm(v_own[stopping], self.v_target[own[stopping]],
                               np.maximum(stop_gap[stopping], 0.0) + p.min_gap, v_own[stopping])
            np.minimum.at(accel, own[stopping], a_stop)

        accel = np.minimum(np.maximum(accel, -p.max_brake), p.max_accel)
        v_new = np.maximum(self.v + accel * dt, 0.0)
        ds = 0.5 * (self.v + v_new) * dt
        # never drive into the leader: cap the advance by the free gap
        ds = np.minimum(ds, np.maximum(lead_gap - 0.2, 0.0))
        v_new = np.where(ds <= 0.0, 0.0, v_new)
        self.a = np.where(act, (v_new - self.v) / dt, 0.0)
        self.v = np.where(act, v_new, self.v)
        self.s = np.where(act, self.s + ds, self.s)
        done = act & (self.s >= self.path_len - 0.5)
        for i in np.flatnonzero(done):
            self.despawn(int(i))
