"""Maps assembled from blocks: crossroads, roundabouts and the roads (straight, curve, U) between them.

A block exposes *sockets*: points on its arms' centre lines at the block's edge, heading outwards.
``MapBuilder.road(a, b)`` lays a two-way road between two sockets (straight when they face each
other, a curve when they are perpendicular, a U when they are parallel), so a town is a list of
blocks and the roads joining their sockets. Right-hand traffic throughout.

Lane ids: ``<road>:f<k>`` / ``<road>:b<k>`` for the two directions of a road (k = 0 next to the
centre line), with ``.<piece>`` when the road has several geometric pieces;
``<junction>:<arm>_<lane>><arm>_<lane>`` for connectors inside a crossing, ``<junction>:in<arm>``,
``<junction>:out<arm>`` and ``<junction>:ring<i>`` inside a roundabout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from moddec.common.road.geometry import ArcGeometry, Geometry, StraightGeometry, wrap_angle
from moddec.common.road.network import Lane, LineType, RoadNetwork

DEFAULT_LANE_WIDTH = 3.5
URBAN_SPEED_LIMIT = 50 / 3.6


def _dir(theta: float) -> np.ndarray:
    return np.array([math.cos(theta), math.sin(theta)])


def _left(theta: float) -> np.ndarray:
    return np.array([-math.sin(theta), math.cos(theta)])


@dataclass
class Socket:
    """An arm's attachment point. ``outbound[k]``/``inbound[k]``: the block's lane ids that leave /
    enter the block through lane k (k = 0 next to the road's centre line)."""

    name: str
    x: float
    y: float
    heading: float
    lanes: int
    priority: int = 0
    outbound: list[list[str]] = field(default_factory=list)
    inbound: list[list[str]] = field(default_factory=list)
    used: bool = False

    @property
    def point(self) -> np.ndarray:
        return np.array([self.x, self.y])


class MapBuilder:
    def __init__(self, name: str, lane_width: float = DEFAULT_LANE_WIDTH, speed_limit: float = URBAN_SPEED_LIMIT):
        self.network = RoadNetwork(name)
        self.lane_width = lane_width
        self.speed_limit = speed_limit
        self.sockets: dict[str, Socket] = {}

    # ---- low-level helpers ------------------------------------------------------------------
    def _lane(self, lane_id: str, geometry: Geometry, **kw) -> str:
        kw.setdefault("width", self.lane_width)
        kw.setdefault("speed_limit", self.speed_limit)
        self.network.add_lane(Lane(lane_id, geometry, **kw))
        return lane_id

    def _chain(self, base_id: str, pieces: list[Geometry], **kw) -> list[str]:
        """Consecutive pieces become consecutive lanes (connected)."""
        ids = []
        for i, g in enumerate(pieces):
            lane_id = base_id if len(pieces) == 1 else f"{base_id}.{i}"
            ids.append(self._lane(lane_id, g, **kw))
            if i:
                self.network.connect(ids[-2], ids[-1])
        return ids

    def _socket(self, name: str, point: np.ndarray, heading: float, lanes: int, priority: int) -> Socket:
        if name in self.sockets:
            raise ValueError(f"duplicate socket {name!r}")
        sock = Socket(name, float(point[0]), float(point[1]), float(wrap_angle(heading)), lanes, priority,
                      [[] for _ in range(lanes)], [[] for _ in range(lanes)])
        self.sockets[name] = sock
        return sock

    def _lane_point(self, sock: Socket, k: int, inbound: bool) -> np.ndarray:
        off = (k + 0.5) * self.lane_width
        return sock.point + (off if inbound else -off) * _left(sock.heading)

    # ---- roads ------------------------------------------------------------------------------
    def _two_way(self, name: str, pieces: list[Geometry], lanes_fwd: int,
                 lanes_bwd: int) -> tuple[list[list[str]], list[list[str]]]:
        """Lanes on both sides of a reference line made of pieces. Returns (forward, backward)
        lane chains per lane index k (forward follows the pieces, backward runs against them)."""
        w = self.lane_width
        fwd, bwd = [], []
        for k in range(lanes_fwd):
            left = (LineType.SOLID if lanes_bwd else LineType.EDGE) if k == 0 else LineType.DASHED
            right = LineType.EDGE if k == lanes_fwd - 1 else LineType.DASHED
            fwd.append(self._chain(f"{name}:f{k}", [g.offset(-(k + 0.5) * w) for g in pieces],
                                   left_line=left, right_line=right))
        for k in range(lanes_bwd):
            left = (LineType.SOLID if lanes_fwd else LineType.EDGE) if k == 0 else LineType.DASHED
            right = LineType.EDGE if k == lanes_bwd - 1 else LineType.DASHED
            bwd.append(self._chain(f"{name}:b{k}", [g.offset((k + 0.5) * w).reversed() for g in reversed(pieces)],
                                   left_line=left, right_line=right))
        for chains in (fwd, bwd):
            for k in range(1, len(chains)):
                for left_id, right_id in zip(chains[k - 1], chains[k]):
                    self.network.set_neighbours(left_id, right_id)
        if fwd and bwd:
            for a, b in zip(fwd[0], reversed(bwd[0])):
                self.network.set_opposite(a, b)
        return fwd, bwd

    def straight_road(self, name: str, start, heading: float, length: float, lanes: int = 1,
                      lanes_back: int | None = None) -> tuple[list[list[str]], list[list[str]]]:
        """A free-standing road (open at both ends): forward lanes run from ``start`` along ``heading``."""
        start = np.asarray(start, dtype=float)
        ref = StraightGeometry(tuple(start), tuple(start + length * _dir(heading)))
        return self._two_way(name, [ref], lanes, lanes if lanes_back is None else lanes_back)

    def free_road(self, name: str, start, heading: float, pieces: list[tuple], lanes: int = 1,
                  lanes_back: int | None = None) -> tuple[list[list[str]], list[list[str]]]:
        """An open road from a list of ("straight", length) / ("arc", radius, degrees left) pieces."""
        p = np.asarray(start, dtype=float)
        h = float(heading)
        geoms: list[Geometry] = []
        for piece in pieces:
            if piece[0] == "straight":
                q = p + piece[1] * _dir(h)
                geoms.append(StraightGeometry(tuple(p), tuple(q)))
                p = q
            elif piece[0] == "arc":
                radius, sweep = float(piece[1]), math.radians(piece[2])
                centre = p + math.copysign(radius, sweep) * _left(h)
                arc = ArcGeometry(tuple(centre), radius, math.atan2(*(p - centre)[::-1]), sweep)
                geoms.append(arc)
                p = arc.position(arc.length)
                h = float(arc.heading(arc.length))
            else:
                raise ValueError(f"unknown road piece {piece[0]!r}: use 'straight' or 'arc'")
        return self._two_way(name, geoms, lanes, lanes if lanes_back is None else lanes_back)

    def road(self, name: str, a: str, b: str, max_radius: float = 60.0) -> None:
        """Lay a two-way road from socket a to socket b and connect it to both blocks."""
        sa, sb = self.sockets[a], self.sockets[b]
        if sa.used or sb.used:
            raise ValueError(f"socket {a if sa.used else b!r} already has a road")
        if sa.lanes != sb.lanes:
            raise ValueError(f"sockets {a!r} ({sa.lanes} lanes) and {b!r} ({sb.lanes} lanes) differ")
        pieces = self._reference_pieces(sa, sb, max_radius)
        fwd, bwd = self._two_way(name, pieces, sa.lanes, sa.lanes)
        for k in range(sa.lanes):
            for block_lane in sa.outbound[k]:
                self.network.connect(block_lane, fwd[k][0])
            for block_lane in sb.inbound[k]:
                self.network.connect(fwd[k][-1], block_lane)
            for block_lane in sb.outbound[k]:
                self.network.connect(block_lane, bwd[k][0])
            for block_lane in sa.inbound[k]:
                self.network.connect(bwd[k][-1], block_lane)
        sa.used = sb.used = True

    def _reference_pieces(self, sa: Socket, sb: Socket, max_radius: float) -> list[Geometry]:
        pa, pb = sa.point, sb.point
        ha, hb = sa.heading, sb.heading
        rel = float(wrap_angle(hb - ha))
        delta = pb - pa
        if abs(abs(rel) - math.pi) < 1e-6:  # facing each other: straight
            lateral = float(delta @ _left(ha))
            if abs(lateral) > 1e-3 or float(delta @ _dir(ha)) <= 0:
                raise ValueError(f"sockets {sa.name!r} and {sb.name!r} face each other but are not aligned")
            return [StraightGeometry(tuple(pa), tuple(pb))]
        if abs(abs(rel) - math.pi / 2) < 1e-6:  # perpendicular: straight, 90 deg arc, straight
            # rays pa + t1 * dir(ha) and pb + t2 * dir(hb) meet at the corner
            m = np.column_stack([_dir(ha), -_dir(hb)])
            t1, t2 = np.linalg.solve(m, delta)
            if t1 <= 0 or t2 <= 0:
                raise ValueError(f"sockets {sa.name!r} and {sb.name!r} point away from each other")
            r = min(t1, t2, max_radius)
            corner = pa + t1 * _dir(ha)
            arc_start = corner - r * _dir(ha)
            arc_end = corner + r * _dir(hb + math.pi)
            turn = 1.0 if float(wrap_angle((hb + math.pi) - ha)) > 0 else -1.0
            centre = arc_start + turn * r * _left(ha)
            start_angle = math.atan2(*(arc_start - centre)[::-1])
            pieces: list[Geometry] = []
            if t1 - r > 1e-3:
                pieces.append(StraightGeometry(tuple(pa), tuple(arc_start)))
            pieces.append(ArcGeometry(tuple(centre), r, start_angle, turn * math.pi / 2))
            if t2 - r > 1e-3:
                pieces.append(StraightGeometry(tuple(arc_end), tuple(pb)))
            return pieces
        if abs(rel) < 1e-6:  # parallel, same outward heading: a U
            along = float(delta @ _dir(ha))
            lateral = float(delta @ _left(ha))
            r = abs(lateral) / 2
            if r < 2 * sa.lanes * self.lane_width:
                raise ValueError(f"sockets {sa.name!r} and {sb.name!r} are too close for a U-turn road")
            turn = 1.0 if lateral > 0 else -1.0
            p1 = pa + max(along, 0.0) * _dir(ha)
            centre = p1 + turn * r * _left(ha)
            pieces = []
            if along > 1e-3:
                pieces.append(StraightGeometry(tuple(pa), tuple(p1)))
            pieces.append(ArcGeometry(tuple(centre), r, math.atan2(*(p1 - centre)[::-1]), turn * math.pi))
            p2 = p1 + 2 * turn * r * _left(ha)
            if along < -1e-3:
                pieces.append(StraightGeometry(tuple(p2), tuple(pb)))
            return pieces
        raise ValueError(f"cannot lay a road between sockets at {math.degrees(rel):.0f} deg")

    def dead_end(self, name: str, socket: str, length: float) -> tuple[list[list[str]], list[list[str]]]:
        """An open road leaving a socket (the map ends there)."""
        s = self.sockets[socket]
        fwd, bwd = self.straight_road(name, s.point, s.heading, length, s.lanes)
        for k in range(s.lanes):
            for block_lane in s.outbound[k]:
                self.network.connect(block_lane, fwd[k][0])
            for block_lane in s.inbound[k]:
                self.network.connect(bwd[k][-1], block_lane)
        s.used = True
        return fwd, bwd

    # ---- crossroad --------------------------------------------------------------------------
    def crossroad(self, name: str, center, lanes: int = 1, arms: tuple[float, ...] = (0, 90, 180, 270),
                  major: tuple[float, ...] = (0, 180), size: float | None = None) -> dict[float, Socket]:
        """A four-way (or three-way) crossing. ``arms``: outward headings in degrees; ``major``: the
        arms of the priority road (minor arms yield; left turns yield to the opposite direction)."""
        c = np.asarray(center, dtype=float)
        w = self.lane_width
        half = size if size is not None else lanes * w + 6.0
        socks = {}
        for deg in arms:
            th = math.radians(deg)
            socks[deg] = self._socket(f"{name}.{int(deg)}", c + half * _dir(th), th, lanes,
                                      priority=1 if deg in major else 0)
        for din, sin in socks.items():
            for dout, sout in socks.items():
                if din == dout:
                    continue
                rel = (dout - din) % 360  # outward headings: +90 is a right turn, 180 straight, 270 left
                if rel == 180:
                    pairs, kind = [(k, k) for k in range(lanes)], "straight"
                elif rel == 90:
                    pairs, kind = [(lanes - 1, lanes - 1)], "right"
                elif rel == 270:
                    pairs, kind = [(0, 0)], "left"
                else:
                    continue
                for kin, kout in pairs:
                    p = self._lane_point(sin, kin, inbound=True)
                    q = self._lane_point(sout, kout, inbound=False)
                    pieces = _fillet(p, sin.heading + math.pi, q, sout.heading)
                    priority = 2 * sin.priority + (0 if kind == "left" else 1)
                    ids = self._chain(f"{name}:{int(din)}_{kin}>{int(dout)}_{kout}", pieces,
                                      junction=name, priority=priority,
                                      left_line=LineType.NONE, right_line=LineType.NONE)
                    sin.inbound[kin].append(ids[0])
                    sout.outbound[kout].append(ids[-1])
        return socks

    # ---- roundabout -------------------------------------------------------------------------
    def roundabout(self, name: str, center, radius: float = 18.0, arms: tuple[float, ...] = (0, 90, 180, 270),
                   size: float | None = None, fillet: float = 10.0) -> dict[float, Socket]:
        """A single-lane counter-clockwise roundabout; entries yield to the ring."""
        c = np.asarray(center, dtype=float)
        w = self.lane_width
        half = size if size is not None else radius + w + fillet + 8.0
        socks: dict[float, Socket] = {}
        joins: list[tuple[float, str, str]] = []  # (ring angle, "in"/"out", lane id)
        for deg in arms:
            th = math.radians(deg)
            sock = self._socket(f"{name}.{int(deg)}", c + half * _dir(th), th, 1, priority=0)
            socks[deg] = sock
            off = 0.5 * w
            # entry: along the inbound line, then a right-turning fillet onto the ring
            h_in = th + math.pi
            p0 = sock.point + off * _left(th)
            t = _tangent_param(p0, h_in, -_left(h_in), c, radius, fillet, first=True)
            p1 = p0 + t * _dir(h_in)
            cf = p1 - fillet * _left(h_in)
            touch = c + radius * (cf - c) / np.linalg.norm(cf - c)
            a0 = math.atan2(*(p1 - cf)[::-1])
            a1 = math.atan2(*(touch - cf)[::-1])
            entry = self._chain(f"{name}:in{int(deg)}", [StraightGeometry(tuple(p0), tuple(p1)),
                                ArcGeometry(tuple(cf), fillet, a0, float(wrap_angle(a1 - a0)))],
                                junction=name, priority=0, left_line=LineType.NONE, right_line=LineType.NONE)
            sock.inbound[0].append(entry[0])
            joins.append((math.atan2(*(touch - c)[::-1]), "in", entry[-1]))
            # exit: a right-turning fillet off the ring onto the outbound line, then to the socket
            q_end = sock.point - off * _left(th)
            base = c - off * _left(th)  # the outbound line through the centre's offset
            t = _tangent_param(base, th, -_left(th), c, radius, fillet, first=False)
            q1 = base + t * _dir(th)
            cf = q1 - fillet * _left(th)
            touch = c + radius * (cf - c) / np.linalg.norm(cf - c)
            a0 = math.atan2(*(touch - cf)[::-1])
            a1 = math.atan2(*(q1 - cf)[::-1])
            exit_ = self._chain(f"{name}:out{int(deg)}", [ArcGeometry(tuple(cf), fillet, a0, float(wrap_angle(a1 - a0))),
                                StraightGeometry(tuple(q1), tuple(q_end))],
                                junction=name, priority=0, left_line=LineType.NONE, right_line=LineType.NONE)
            sock.outbound[0].append(exit_[-1])
            joins.append((math.atan2(*(touch - c)[::-1]), "out", exit_[0]))
        joins.sort(key=lambda j: j[0] % (2 * math.pi))
        ring = []
        for i, (ang, _, _) in enumerate(joins):
            nxt = joins[(i + 1) % len(joins)][0]
            sweep = (nxt - ang) % (2 * math.pi)
            ring.append(self._lane(f"{name}:ring{i}", ArcGeometry(tuple(c), radius, ang, sweep), junction=name,
                                   priority=1, left_line=LineType.EDGE, right_line=LineType.EDGE))
        for i, (_, kind, lane_id) in enumerate(joins):
            before, after = ring[i - 1], ring[i]
            self.network.connect(before, after)
            if kind == "in":
                self.network.connect(lane_id, after)
            else:
                self.network.connect(before, lane_id)
        return socks

    def build(self, allow_dead_ends: bool = False) -> RoadNetwork:
        unused = [s.name for s in self.sockets.values() if not s.used]
        if unused and not allow_dead_ends:
            raise ValueError(f"map {self.network.name!r}: sockets without a road: {', '.join(unused)}")
        if not allow_dead_ends:
            self.network.validate()
        return self.network


def _tangent_param(p0, heading, side, c, radius, fillet, first: bool) -> float:
    """Parameter t along the line p0 + t*dir(heading) where a fillet circle of radius ``fillet``
    whose centre sits on ``side`` of the line touches the ring circle from outside."""
    q = p0 + fillet * side - c
    u = _dir(heading)
    # |q + t u|^2 = (radius + fillet)^2
    b = 2 * float(q @ u)
    cc = float(q @ q) - (radius + fillet) ** 2
    disc = b * b - 4 * cc
    if disc < 0:
        raise ValueError("roundabout fillet does not reach the ring: widen the ring or shrink the fillet")
    roots = sorted([(-b - math.sqrt(disc)) / 2, (-b + math.sqrt(disc)) / 2])
    return roots[0] if first else roots[1]


def _fillet(p: np.ndarray, h_in: float, q: np.ndarray, h_out: float) -> list[Geometry]:
    """Straight/arc/straight from p (heading h_in) to q (heading h_out)."""
    turn = float(wrap_angle(h_out - h_in))
    if abs(turn) < 1e-6:
        return [StraightGeometry(tuple(p), tuple(q))]
    m = np.column_stack([_dir(h_in), _dir(h_out)])  # corner = p + t1*d_in = q - t2*d_out
    t1, t2 = np.linalg.solve(m, q - p)
    tan_half = math.tan(abs(turn) / 2)
    t = min(t1, t2)
    r = t / tan_half
    corner = p + t1 * _dir(h_in)
    a_start = corner - t * _dir(h_in)
    a_end = corner + t * _dir(h_out)
    sign = 1.0 if turn > 0 else -1.0
    centre = a_start + sign * r * _left(h_in)
    pieces: list[Geometry] = []
    if t1 - t > 1e-3:
        pieces.append(StraightGeometry(tuple(p), tuple(a_start)))
    pieces.append(ArcGeometry(tuple(centre), r, math.atan2(*(a_start - centre)[::-1]), turn))
    if t2 - t > 1e-3:
        pieces.append(StraightGeometry(tuple(a_end), tuple(q)))
    return pieces
