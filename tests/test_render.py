"""Scene visuals and headless cameras against a real PyBullet DIRECT client, plus video writing."""

from __future__ import annotations

import math

import imageio.v3 as iio
import numpy as np
import pybullet as p
import pytest

from moddec.common.sim import bullet
from moddec.common.sim.render import (SKY_RGB, VideoWriter, annotate, birdseye_frame, birdseye_pixel,
                               chase_frame)
from moddec.common.sim.visuals import (Marking, Surface, add_road_visuals, add_vehicle_visual, chunk_mesh,
                                marking_mesh, move_vehicle_visuals, surface_mesh)

ROAD_X = (-40.0, 40.0)
LANE_W = 3.5
DASH, GAP = 3.0, 6.0
CAR_RGBA = (0.85, 0.1, 0.1, 1.0)
BEV_CENTER = (0.0, -1.75)
BEV_EXTENT = 24.0  # 0.075 m per pixel at 320 px: a 0.15 m marking is 2 px wide


def _line(y: float, n: int = 41) -> np.ndarray:
    xs = np.linspace(*ROAD_X, n)
    return np.stack([xs, np.full(n, y)], axis=1)


@pytest.fixture(scope="module")
def scene():
    """Three lanes along x: one westbound above y=0, two eastbound below; a red car."""
    client = bullet.connect()
    surfaces = [Surface(_line(LANE_W), _line(0.0)), Surface(_line(0.0), _line(-LANE_W)),
                Surface(_line(-LANE_W), _line(-2 * LANE_W))]
    markings = [Marking(_line(0.0), "solid", "yellow"), Marking(_line(-LANE_W), "dashed"),
                Marking(_line(LANE_W), "edge"), Marking(_line(-2 * LANE_W), "edge")]
    road = add_road_visuals(client, surfaces, markings, dash_length=DASH, gap_length=GAP)
    car = add_vehicle_visual(client, 4.5, 1.8, 1.4, CAR_RGBA)
    yield client, road, car
    bullet.disconnect(client)


def _px(frame: np.ndarray, x: float, y: float) -> np.ndarray:
    col, row = birdseye_pixel(BEV_CENTER, BEV_EXTENT, (x, y), frame.shape[1::-1])
    return frame[int(round(row)), int(round(col))].astype(int)


def _near(frame: np.ndarray, x: float, y: float, test, radius: int = 2) -> bool:
    """Whether any pixel within ``radius`` px of the world point passes ``test`` (1-px line jitter)."""
    col, row = (int(round(v)) for v in birdseye_pixel(BEV_CENTER, BEV_EXTENT, (x, y), frame.shape[1::-1]))
    patch = frame[row - radius:row + radius + 1, col - radius:col + radius + 1].astype(int)
    return bool(np.any([test(c) for c in patch.reshape(-1, 3)]))


def is_asphalt(c) -> bool:
    return 25 < c.min() and c.max() < 100 and c.max() - c.min() < 12


def is_white(c) -> bool:
    return c.min() > 200


def is_yellow(c) -> bool:
    return c[0] > 180 and c[1] > 130 and c[2] < 90


def is_grass(c) -> bool:
    return c[1] > c[0] + 15 and c[1] > c[2] + 15


def is_car(c) -> bool:
    """The car's lit top (bird's-eye)."""
    return c[0] > 140 and c[1] < 60 and c[2] < 60


def is_car_any_face(c) -> bool:
    """Any face of the red car or its darker cabin: sides get less light than the top."""
    return c[0] > 70 and c[0] > 2.5 * max(c[1], c[2])


def test_visuals_are_few_visual_only_bodies(scene):
    client, road, car = scene
    assert len(road) == 4  # ground, asphalt, white, yellow
    for body in road + [car]:
        assert p.getCollisionShapeData(body, -1, physicsClientId=client) == ()
        assert p.getDynamicsInfo(body, -1, physicsClientId=client)[0] == 0.0  # mass


def test_birdseye_shows_road_markings_and_car(scene):
    client, _, car = scene
    move_vehicle_visuals(client, [car], 5.0, 1.75, 0.0)
    frame = birdseye_frame(client, BEV_CENTER, BEV_EXTENT)
    assert frame.shape == (320, 320, 3) and frame.dtype == np.uint8
    assert is_asphalt(_px(frame, -8.0, -1.75)) and is_asphalt(_px(frame, -8.0, -5.25))
    assert is_grass(_px(frame, 0.0, 6.0)) and is_grass(_px(frame, 0.0, -9.5))
    assert _near(frame, -8.0, 0.0, is_yellow)  # centre line between opposite directions
    assert _near(frame, -8.0, LANE_W, is_white) and _near(frame, -8.0, -2 * LANE_W, is_white)
    # dashes start at the polyline's start (x=-40) every 9 m: [-4, -1] is paint, (-1, 5) is a gap
    assert _near(frame, -2.5, -LANE_W, is_white)
    assert not _near(frame, 2.0, -LANE_W, is_white) and is_asphalt(_px(frame, 2.0, -LANE_W))
    # the car's bonnet (the cabin is a darker box over its middle)
    assert is_car(_px(frame, 6.6, 1.75))
    assert not is_car(_px(frame, -5.0, -5.25))


def test_moving_the_car_moves_its_pixels(scene):
    client, _, car = scene
    move_vehicle_visuals(client, [car], 5.0, 1.75, 0.0)
    before = birdseye_frame(client, BEV_CENTER, BEV_EXTENT)
    move_vehicle_visuals(client, [car], -5.0, -5.25, math.pi / 2)  # now pointing +y
    after = birdseye_frame(client, BEV_CENTER, BEV_EXTENT)
    assert is_car(_px(before, 6.6, 1.75)) and is_asphalt(_px(after, 6.6, 1.75))
    assert is_car(_px(after, -5.0, -5.25 + 1.8))  # bonnet, ahead along +y
    assert is_asphalt(_px(after, -5.0 + 1.8, -5.25))  # beside it: the car is 1.8 m wide
    red = np.argwhere([[is_car(c) for c in row] for row in after.astype(int)])
    (row_lo, col_lo), (row_hi, col_hi) = red.min(0), red.max(0)
    assert row_hi - row_lo > col_hi - col_lo  # long axis is vertical in the image


def test_chase_frame_shows_road_ahead_and_sky(scene):
    client, _, car = scene
    move_vehicle_visuals(client, [car], -8.0, -1.75, 0.0)
    frame = chase_frame(client, -8.0, -1.75, 0.0)
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert tuple(frame[0, 160]) == SKY_RGB
    bottom = frame[200:, 40:280].reshape(-1, 3).astype(int)
    assert np.mean([is_asphalt(c) for c in bottom]) > 0.5
    centre = frame[110:165, 135:185].reshape(-1, 3).astype(int)
    assert np.mean([is_car_any_face(c) for c in centre]) > 0.3  # the car we chase, in front of the camera
    assert chase_frame(client, 0.0, 0.0, 0.0, size_px=(160, 120)).shape == (120, 160, 3)


def test_surface_triangles_face_up_whichever_border_is_left():
    xs = np.linspace(0, 10, 5)
    a, b = np.stack([xs, np.zeros(5)], 1), np.stack([xs, np.ones(5)], 1)
    for left, right in ((a, b), (b, a)):
        verts, tris = surface_mesh([Surface(left, right)])
        e1, e2 = verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]]
        assert len(tris) == 8 and np.all(np.cross(e1, e2)[:, 2] > 0)


def test_dashes_follow_arc_length():
    pts = np.stack([np.linspace(0, 30, 7), np.zeros(7)], 1)
    verts, tris = marking_mesh([Marking(pts, "dashed", width=0.2)], z=0.02, dash_length=3.0, gap_length=6.0)
    x = verts[:, 0]
    in_dash = np.zeros(len(x), dtype=bool)
    for start in (0.0, 9.0, 18.0, 27.0):
        in_dash |= (x >= start - 1e-9) & (x <= start + 3.0 + 1e-9)
    assert np.all(in_dash)
    assert {round(v, 6) for v in x} >= {0.0, 3.0, 9.0, 12.0, 18.0, 21.0, 27.0, 30.0}
    assert np.allclose(np.abs(verts[:, 1]), 0.1) and np.allclose(verts[:, 2], 0.02)


def test_chunk_mesh_respects_limits_and_keeps_every_triangle():
    rng = np.random.default_rng(0)
    verts = rng.random((500, 3))
    i = np.arange(249)
    tris = np.stack([np.stack([2 * i, 2 * i + 1, 2 * i + 3], 1), np.stack([2 * i, 2 * i + 3, 2 * i + 2], 1)],
                    1).reshape(-1, 3)
    chunks = chunk_mesh(verts, tris, max_vertices=64, max_indices=90)
    assert len(chunks) > 1
    assert all(len(v) <= 64 and t.size <= 90 for v, t in chunks)
    rebuilt = np.concatenate([v[t] for v, t in chunks])
    assert np.array_equal(rebuilt, verts[tris])


def test_geometry_is_validated():
    with pytest.raises(ValueError, match="N, 2"):
        Marking(np.zeros((3, 3)), "solid")
    with pytest.raises(ValueError, match="kind"):
        Marking(np.zeros((3, 2)), "dotted")
    with pytest.raises(ValueError, match="same stations"):
        Surface(np.zeros((3, 2)), np.zeros((4, 2)))


def _frames(n: int, w: int = 64, h: int = 48) -> list[np.ndarray]:
    frames = []
    for k in range(n):
        f = np.full((h, w, 3), 40, dtype=np.uint8)
        f[:, k * 4:k * 4 + 8] = (220, 30, 30)
        frames.append(f)
    return frames


def test_gif_round_trip(tmp_path):
    path = tmp_path / "clip.gif"
    with VideoWriter(path, fps=10) as video:
        for f in _frames(7):
            video.add(f)
    back = iio.imread(path, index=None)
    assert back.shape[:3] == (7, 48, 64)
    assert np.array_equal(back[3][..., :3], _frames(7)[3])  # few colours: the palette is exact
    assert sorted(q.name for q in tmp_path.iterdir()) == ["clip.gif"]  # no temp file left


def test_mp4_round_trip(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    path = tmp_path / "clip.mp4"
    with VideoWriter(path, fps=10) as video:
        for f in _frames(6, 64, 48):
            video.add(f)
    assert iio.imread(path, index=None).shape[:3] == (6, 48, 64)


def test_exception_inside_with_leaves_no_file(tmp_path):
    path = tmp_path / "crash.gif"
    with pytest.raises(RuntimeError, match="boom"):
        with VideoWriter(path) as video:
            video.add(_frames(1)[0])
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_bad_suffix_and_no_frames_are_refused(tmp_path):
    with pytest.raises(ValueError, match="suffix"):
        VideoWriter(tmp_path / "clip.avi")
    with pytest.raises(ValueError, match="no frames"):
        with VideoWriter(tmp_path / "empty.gif"):
            pass
    assert list(tmp_path.iterdir()) == []
    video = VideoWriter(tmp_path / "sizes.gif")
    video.add(_frames(1)[0])
    with pytest.raises(ValueError, match="differs"):
        video.add(np.zeros((10, 10, 3), dtype=np.uint8))
    video.abort()


def test_annotate_draws_in_the_corner_without_touching_the_input():
    frame = np.full((120, 160, 3), 90, dtype=np.uint8)
    out = annotate(frame, ["v = 12.3 m/s", "t = 4.5 s"])
    assert out.shape == frame.shape and out.dtype == np.uint8
    assert np.all(frame == 90)
    changed = np.argwhere(np.any(out != frame, axis=2))
    assert changed.size and changed[:, 0].max() < 60 and changed[:, 1].max() < 120  # top-left
    assert np.any(out[:60, :120].min(axis=2) > 200)  # white text
    assert np.array_equal(out[80:, :], frame[80:, :])
    br = annotate(frame, ["x"], corner="bottom-right")
    assert np.argwhere(np.any(br != frame, axis=2)).min(axis=0).tolist() >= [60, 80]


def test_birdseye_pixel_matches_the_rendered_image():
    client = bullet.connect()
    try:
        shape = p.createVisualShape(p.GEOM_BOX, halfExtents=[5.25, 5.25, 0.1], rgbaColor=[1, 0, 0, 1],
                                    physicsClientId=client)
        p.createMultiBody(0, -1, shape, basePosition=[5, 5, 0], physicsClientId=client)  # x, y in [-0.25, 10.25]
        for size in ((64, 64), (80, 48)):
            frame = birdseye_frame(client, (1.0, 2.0), 64.0, size)
            red = np.argwhere((frame[..., 0] > 150) & (frame[..., 1] < 50))
            (col0, row0), (col1, row1) = birdseye_pixel((1.0, 2.0), 64.0, [(0.0, 10.0), (10.0, 0.0)], size)
            assert red[:, 0].min() == math.ceil(row0 - 0.2) and red[:, 0].max() == math.floor(row1 + 0.2)
            assert red[:, 1].min() == math.ceil(col0 - 0.2) and red[:, 1].max() == math.floor(col1 + 0.2)
    finally:
        bullet.disconnect(client)


def test_mp4_without_imageio_ffmpeg_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "imageio_ffmpeg", None)  # makes the import fail
    with pytest.raises(RuntimeError, match="imageio-ffmpeg"):
        VideoWriter(tmp_path / "clip.mp4")
