"""How a driving scene looks: road surfaces, lane markings, ground and car bodies as visual-only bodies.

The road network hands over plain numpy geometry (``Surface`` strips and ``Marking`` polylines); this
module merges everything of one colour into as few triangle meshes as PyBullet allows, so a town of
a few hundred lanes costs a handful of bodies and renders quickly with the CPU TinyRenderer.

Nothing here has a collision shape or mass: physics never sees these bodies.
"""

from __future__ import annotations

import contextlib
import gc
import math
import sys
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal, Sequence

import numpy as np
from moddec.common.sim.bullet import p

# --- colours (RGBA, 0..1) -----------------------------------------------------------------------
ASPHALT_RGBA = (0.23, 0.23, 0.25, 1.0)
WHITE_RGBA = (0.95, 0.95, 0.95, 1.0)
YELLOW_RGBA = (0.97, 0.78, 0.12, 1.0)
GROUND_RGBA = (0.42, 0.58, 0.33, 1.0)  # grass
CABIN_SHADE = 0.45  # the cabin is the body colour times this: reads as windows from above and behind
MARKING_RGBA = MappingProxyType({"white": WHITE_RGBA, "yellow": YELLOW_RGBA})

# --- heights (m): layers 1 cm apart so the z-buffer never mixes them up ---------------------------
GROUND_Z = 0.002  # just above a physics plane at z=0, so it wins if that plane has its own visual
ASPHALT_Z = 0.01
MARKING_Z = MappingProxyType({"white": 0.020, "yellow": 0.022})  # yellow on top where a centre line meets a white one
GROUND_MARGIN_M = 80.0  # the ground reaches this far past the road's bounding box

# --- car body proportions (fractions of the footprint / total height) -----------------------------
BODY_HEIGHT_FRACTION = 0.55  # with a cabin, the body box is this much of the total height
CABIN_LENGTH_FRACTION = 0.50
CABIN_WIDTH_FRACTION = 0.86
CABIN_REARWARD_FRACTION = 0.08  # the cabin sits a little behind the centre, as on most cars

# --- PyBullet's per-mesh limits for createVisualShape(GEOM_MESH, vertices=..., indices=...) -------
# B3_MAX_NUM_VERTICES / B3_MAX_NUM_INDICES in SharedMemoryPublic.h. Measured with pybullet 3.2.7 on
# Linux: 131072 vertices pass and 131073 raise; 524288 indices pass and 524289 fail. The header gives
# Apple builds a smaller pair (not measured here).
if sys.platform == "darwin":
    MAX_MESH_VERTICES, MAX_MESH_INDICES = 8192, 32768
else:
    MAX_MESH_VERTICES, MAX_MESH_INDICES = 131072, 524288

MIN_SEGMENT_M = 1e-6  # consecutive polyline points closer than this are one point
MITER_LIMIT = 2.0  # a marking never widens more than this at a sharp corner

MarkingKind = Literal["solid", "dashed", "edge"]
MarkingColor = Literal["white", "yellow"]


def _frozen_points(points: np.ndarray, name: str) -> np.ndarray:
    arr = np.array(points, dtype=float)  # a private copy, so the caller's array can't change it later
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 2:
        raise ValueError(f"{name} must be an (N, 2) array with N >= 2, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)  # eq=False: numpy fields make value equality ambiguous
class Marking:
    """A painted line: a polyline in world metres drawn as a strip of ``width`` metres."""

    points: np.ndarray
    kind: MarkingKind
    color: MarkingColor = "white"
    width: float = 0.15

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", _frozen_points(self.points, "Marking.points"))
        if self.kind not in ("solid", "dashed", "edge"):
            raise ValueError(f"unknown marking kind {self.kind!r}; valid: solid, dashed, edge")
        if self.color not in MARKING_RGBA:
            raise ValueError(f"unknown marking color {self.color!r}; valid: {', '.join(MARKING_RGBA)}")
        if not (self.width > 0.0 and math.isfinite(self.width)):
            raise ValueError(f"marking width must be positive, got {self.width}")


@dataclass(frozen=True, eq=False)
class Surface:
    """A drivable strip between two borders sampled at the same stations (a lane's left and right)."""

    left: np.ndarray
    right: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "left", _frozen_points(self.left, "Surface.left"))
        object.__setattr__(self, "right", _frozen_points(self.right, "Surface.right"))
        if self.left.shape != self.right.shape:
            raise ValueError(f"Surface.left {self.left.shape} and Surface.right {self.right.shape} "
                             "must be sampled at the same stations")


@dataclass(frozen=True)
class RoadVisuals:
    """Body ids that ``add_road_visuals`` created, by layer (handy for removing or recolouring)."""

    asphalt: tuple[int, ...] = ()
    markings: tuple[int, ...] = ()
    ground: tuple[int, ...] = ()
    vertex_count: int = 0
    triangle_count: int = 0
    all_ids: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "all_ids", self.ground + self.asphalt + self.markings)


# --- mesh building (pure numpy, no PyBullet) ------------------------------------------------------

def _strip_triangles(left: np.ndarray, right: np.ndarray, run_id: np.ndarray, z: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate many strips at once: points i and i+1 of the same run bound one quad.

    Vertices are interleaved (left_i, right_i); every triangle is wound counter-clockwise seen from
    above, whatever side the caller called left, because TinyRenderer culls back faces.
    """
    m = left.shape[0]
    verts = np.empty((2 * m, 3))
    verts[0::2, :2] = left
    verts[1::2, :2] = right
    verts[:, 2] = z
    i = np.flatnonzero(run_id[:-1] == run_id[1:])
    l0, r0, l1, r1 = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
    # the two triangles of a quad stay adjacent, so a run of triangles uses a compact run of vertices
    tris = np.stack([np.stack([l0, r0, r1], 1), np.stack([l0, r1, l1], 1)], 1).reshape(-1, 3)
    a, b, c = verts[tris[:, 0], :2], verts[tris[:, 1], :2], verts[tris[:, 2], :2]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    flip = cross < 0.0
    tris[flip, 1], tris[flip, 2] = tris[flip, 2], tris[flip, 1].copy()
    return verts, tris


def _dedupe(points: np.ndarray) -> np.ndarray:
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > MIN_SEGMENT_M
    return points[keep]


def _dash_runs(points: np.ndarray, dash: float, gap: float) -> list[np.ndarray]:
    """Cut a polyline into dashes of ``dash`` metres every ``dash + gap`` metres of arc length."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    period = dash + gap
    starts = np.arange(0.0, s[-1], period)
    ends = np.minimum(starts + dash, s[-1])
    s_all = np.unique(np.concatenate([s, starts, ends]))
    s_all = s_all[np.concatenate([[True], np.diff(s_all) > MIN_SEGMENT_M])]
    pts = np.stack([np.interp(s_all, s, points[:, 0]), np.interp(s_all, s, points[:, 1])], 1)
    i0 = np.searchsorted(s_all, starts - MIN_SEGMENT_M, side="left")
    i1 = np.searchsorted(s_all, ends + MIN_SEGMENT_M, side="right")
    return [pts[a:b] for a, b in zip(i0, i1) if b - a >= 2]


def _offset_runs(runs: Sequence[np.ndarray], widths: Sequence[float]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left and right borders of constant-width strips centred on many polylines at once (mitred)."""
    pts = np.concatenate(runs)
    run_id = np.repeat(np.arange(len(runs)), [len(r) for r in runs])
    half = np.repeat(np.asarray(widths, dtype=float) / 2.0, [len(r) for r in runs])
    seg = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    same = run_id[:-1] == run_id[1:]
    unit = np.where(same[:, None], seg / np.maximum(seg_len, MIN_SEGMENT_M)[:, None], 0.0)
    prev_dir = np.zeros_like(pts)
    next_dir = np.zeros_like(pts)
    prev_dir[1:] = unit
    next_dir[:-1] = unit
    tangent = prev_dir + next_dir
    norm = np.linalg.norm(tangent, axis=1)
    # a hairpin (opposite segments) cancels out: fall back to the outgoing segment
    bad = norm < 1e-9
    tangent[bad] = np.where(np.linalg.norm(next_dir[bad], axis=1, keepdims=True) > 0, next_dir[bad], prev_dir[bad])
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1), 1e-12)[:, None]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    # miter: widen by 1/cos(half the turn) so the strip keeps its width through a bend
    seg_dir = np.where(np.linalg.norm(next_dir, axis=1, keepdims=True) > 0, next_dir, prev_dir)
    cos_half = np.abs(np.einsum("ij,ij->i", tangent, seg_dir))
    scale = np.minimum(1.0 / np.maximum(cos_half, 1e-9), MITER_LIMIT)
    offset = normal * (half * scale)[:, None]
    return pts + offset, pts - offset, run_id


def surface_mesh(surfaces: Sequence[Surface], z: float = ASPHALT_Z) -> tuple[np.ndarray, np.ndarray]:
    """One triangle mesh (vertices (V,3), triangles (T,3)) covering every surface."""
    if not surfaces:
        return np.empty((0, 3)), np.empty((0, 3), dtype=np.int64)
    left = np.concatenate([s.left for s in surfaces])
    right = np.concatenate([s.right for s in surfaces])
    run_id = np.repeat(np.arange(len(surfaces)), [len(s.left) for s in surfaces])
    return _strip_triangles(left, right, run_id, z)


def marking_mesh(markings: Sequence[Marking], z: float, dash_length: float = 3.0, gap_length: float = 6.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """One triangle mesh of thin strips for the given markings (dashed ones cut along arc length)."""
    runs: list[np.ndarray] = []
    widths: list[float] = []
    for m in markings:
        pts = _dedupe(m.points)
        if len(pts) < 2:
            continue
        pieces = _dash_runs(pts, dash_length, gap_length) if m.kind == "dashed" else [pts]
        runs.extend(pieces)
        widths.extend([m.width] * len(pieces))
    if not runs:
        return np.empty((0, 3)), np.empty((0, 3), dtype=np.int64)
    left, right, run_id = _offset_runs(runs, widths)
    return _strip_triangles(left, right, run_id, z)


def chunk_mesh(verts: np.ndarray, tris: np.ndarray, max_vertices: int = MAX_MESH_VERTICES,
               max_indices: int = MAX_MESH_INDICES) -> list[tuple[np.ndarray, np.ndarray]]:
    """Split a mesh into pieces PyBullet accepts, each with its own compact vertex array."""
    if max_vertices < 3 or max_indices < 3:
        raise ValueError("a mesh piece needs room for at least one triangle")
    if len(verts) <= max_vertices and tris.size <= max_indices:
        return [(verts, tris)] if len(tris) else []
    max_tris = max_indices // 3
    chunks = []
    start = 0
    step = max_tris
    while start < len(tris):
        stop = min(start + step, len(tris))
        used, local = np.unique(tris[start:stop], return_inverse=True)
        if len(used) > max_vertices and stop - start > 1:
            # too many distinct vertices: shrink in proportion (with a margin) and try again
            step = max(1, min(stop - start - 1, int((stop - start) * max_vertices / len(used) * 0.95)))
            continue
        chunks.append((verts[used], local.reshape(-1, 3)))
        start = stop
        step = max_tris
    return chunks


# --- PyBullet bodies ------------------------------------------------------------------------------

@contextlib.contextmanager
def _gc_paused():
    """Pause the cyclic garbage collector while big nested lists are built for PyBullet.

    ``ndarray.tolist()`` of ~10^5 rows allocates ~10^5 small lists, which triggers collections that
    walk the whole heap: in a process with a large heap that made mesh upload 3x slower.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


UP = (0.0, 0.0, 1.0)


def _add_mesh_bodies(client: int, verts: np.ndarray, tris: np.ndarray, rgba: Sequence[float]) -> list[int]:
    """Flat, upward-facing mesh(es) as visual-only bodies; normals are given so lighting is uniform
    (without them TinyRenderer shades the mesh with ambient light only)."""
    ids = []
    for v, t in chunk_mesh(verts, tris):
        with _gc_paused():
            shape = p.createVisualShape(
                p.GEOM_MESH,
                vertices=v.tolist(),  # nested lists convert faster than handing PyBullet the arrays
                indices=t.ravel().tolist(),
                normals=[UP] * len(v),
                rgbaColor=list(rgba),
                specularColor=[0.0, 0.0, 0.0],
                physicsClientId=client,
            )
        if shape < 0:
            raise RuntimeError(f"PyBullet refused a mesh of {len(v)} vertices / {t.size} indices")
        ids.append(p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=shape,
                                     physicsClientId=client))
    return ids


def add_ground_visual(client: int, center_xy: Sequence[float], half_size: float,
                      rgba: Sequence[float] = GROUND_RGBA, z: float = GROUND_Z) -> int:
    """A flat coloured square for when the physics ground plane has no visual of its own."""
    cx, cy = float(center_xy[0]), float(center_xy[1])
    h = float(half_size)
    verts = np.array([[cx - h, cy - h, z], [cx + h, cy - h, z], [cx + h, cy + h, z], [cx - h, cy + h, z]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    return _add_mesh_bodies(client, verts, tris, rgba)[0]


def add_road_visuals(client: int, surfaces: Sequence[Surface], markings: Sequence[Marking],
                     dash_length: float = 3.0, gap_length: float = 6.0,
                     ground_rgba: Sequence[float] | None = GROUND_RGBA) -> list[int]:
    """Add asphalt, markings and (unless ``ground_rgba`` is None) a ground square; return body ids.

    One mesh per colour (split only past PyBullet's per-mesh limits), so a few bodies cover a town.
    """
    return list(build_road_visuals(client, surfaces, markings, dash_length, gap_length, ground_rgba).all_ids)


def build_road_visuals(client: int, surfaces: Sequence[Surface], markings: Sequence[Marking],
                       dash_length: float = 3.0, gap_length: float = 6.0,
                       ground_rgba: Sequence[float] | None = GROUND_RGBA) -> RoadVisuals:
    """Like ``add_road_visuals`` but returns the ids by layer and the mesh size."""
    if not (dash_length > 0.0 and gap_length >= 0.0):
        raise ValueError(f"dash_length must be > 0 and gap_length >= 0, got {dash_length}, {gap_length}")
    n_verts = n_tris = 0
    asphalt: list[int] = []
    v, t = surface_mesh(surfaces)
    if len(t):
        asphalt = _add_mesh_bodies(client, v, t, ASPHALT_RGBA)
        n_verts, n_tris = n_verts + len(v), n_tris + len(t)
    painted: list[int] = []
    for color, rgba in MARKING_RGBA.items():
        v, t = marking_mesh([m for m in markings if m.color == color], MARKING_Z[color], dash_length, gap_length)
        if len(t):
            painted += _add_mesh_bodies(client, v, t, rgba)
            n_verts, n_tris = n_verts + len(v), n_tris + len(t)
    ground: list[int] = []
    if ground_rgba is not None:
        all_pts = [s.left for s in surfaces] + [s.right for s in surfaces] + [m.points for m in markings]
        if all_pts:
            pts = np.concatenate(all_pts)
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            center, half = (lo + hi) / 2.0, float(np.max(hi - lo)) / 2.0 + GROUND_MARGIN_M
        else:
            center, half = np.zeros(2), GROUND_MARGIN_M
        ground = [add_ground_visual(client, center, half, ground_rgba)]
    return RoadVisuals(asphalt=tuple(asphalt), markings=tuple(painted), ground=tuple(ground),
                       vertex_count=n_verts, triangle_count=n_tris)


def add_vehicle_visual(client: int, length: float, width: float, height: float,
                       rgba: Sequence[float], cabin: bool = True) -> int:
    """A visual-only car: a body box, and a darker cabin box on top unless ``cabin`` is False.

    The base frame is the ground centre of the footprint (x forward), so placing it at a car's
    (x, y, yaw) on the road needs no offsets. The visual fills z in [0, height].
    """
    if min(length, width, height) <= 0.0:
        raise ValueError(f"vehicle size must be positive, got {length} x {width} x {height}")
    rgba = [float(c) for c in rgba]
    if len(rgba) == 3:
        rgba.append(1.0)
    body_h = height * BODY_HEIGHT_FRACTION if cabin else height
    extents = [[length / 2, width / 2, body_h / 2]]
    positions = [[0.0, 0.0, body_h / 2]]
    colors = [rgba]
    if cabin:
        cabin_h = height - body_h
        extents.append([length * CABIN_LENGTH_FRACTION / 2, width * CABIN_WIDTH_FRACTION / 2, cabin_h / 2])
        positions.append([-length * CABIN_REARWARD_FRACTION, 0.0, body_h + cabin_h / 2])
        colors.append([c * CABIN_SHADE for c in rgba[:3]] + [rgba[3]])
    shape = p.createVisualShapeArray(
        shapeTypes=[p.GEOM_BOX] * len(extents), halfExtents=extents, visualFramePositions=positions,
        rgbaColors=colors, physicsClientId=client,
    )
    if shape < 0:
        raise RuntimeError("PyBullet refused the vehicle visual shape")
    return p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=shape,
                             physicsClientId=client)


def yaw_quaternions(yaw: np.ndarray) -> np.ndarray:
    """(N, 4) xyzw quaternions for rotations about +z; numpy beats a getQuaternionFromEuler per car."""
    half = np.asarray(yaw, dtype=float) / 2.0
    q = np.zeros(half.shape + (4,))
    q[..., 2] = np.sin(half)
    q[..., 3] = np.cos(half)
    return q


def move_vehicle_visuals(client: int, body_ids: Sequence[int], x, y, yaw, z=None) -> None:
    """Place many car visuals at once; x, y, yaw (and z, default ground level) broadcast per car."""
    n = len(body_ids)
    if n == 0:
        return
    pos = np.zeros((n, 3))
    pos[:, 0] = np.broadcast_to(np.asarray(x, dtype=float), (n,))
    pos[:, 1] = np.broadcast_to(np.asarray(y, dtype=float), (n,))
    if z is not None:
        pos[:, 2] = np.broadcast_to(np.asarray(z, dtype=float), (n,))
    quat = yaw_quaternions(np.broadcast_to(np.asarray(yaw, dtype=float), (n,)))
    for body, pp, qq in zip(body_ids, pos.tolist(), quat.tolist()):
        p.resetBasePositionAndOrientation(body, pp, qq, physicsClientId=client)
