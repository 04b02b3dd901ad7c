import math

import cv2
import numpy as np
import pytest

from glassnav.config import CameraConfig
from glassnav.sim import camera as sim_camera
from glassnav.sim.geometry import GLASS, MIRROR, build
from glassnav.sim.scene import parse_scene

CAMERA = CameraConfig().scaled_to(320, 240)
# Camera axes in the world when looking along world +x: z -> +x, x (right) -> -y, y (down) -> -z.
_LOOK_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def pose(x=0.0, y=0.0, z=1.0, yaw_deg=0.0) -> np.ndarray:
    """world_from_camera of a level camera at (x, y, z) m looking along world yaw_deg."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    m = np.eye(4)
    m[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ _LOOK_X
    m[:3, 3] = (x, y, z)
    return m


def geometry(walls=(), glass=(), boxes=()):
    return build(parse_scene({"format": "glassnav-scene", "version": 1, "walls": list(walls),
                              "glass": list(glass), "boxes": list(boxes)}))


def wall(a, b, material="plaster"):
    return {"from": list(a), "to": list(b), "material": material}


def render(geom, lighting="daylight", seed=0, at=None, texture_seed=0, camera=CAMERA):
    return sim_camera.render(geom, camera, pose() if at is None else at, lighting, np.random.default_rng(seed),
                             texture_seed)


def interior(mask: np.ndarray, px: int = 3) -> np.ndarray:
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)


def pixel_rays(at: np.ndarray, camera=CAMERA) -> tuple[np.ndarray, np.ndarray]:
    """World origins and directions (H * W, 3) through pixel centres, scaled so camera z = 1."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].reshape(2, -1).astype(np.float64)
    d = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=1)
    return np.broadcast_to(at[:3, 3], d.shape), d @ at[:3, :3].T


def depth_m(frame) -> np.ndarray:
    return frame.depth.astype(np.float64) * CAMERA.depth_scale_m


# A pane 2 m ahead, frameless, in front of a brick wall 4 m ahead; a wood wall 2 m behind the camera.
PANE = {"from": [2.0, 1.5], "to": [2.0, -1.5], "bottom": 0.0, "top": 2.2, "kind": "wall", "frame_m": 0.0}
ROOM = [wall((4, 4), (4, -4), "brick"), wall((-2, -4), (-2, 4), "wood"), wall((-2, 4), (4, 4)),
        wall((4, -4), (-2, -4))]


def test_frame_types_and_shapes():
    frame = render(geometry(ROOM, [PANE]))
    assert frame.rgb.shape == (240, 320, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (240, 320) and frame.depth.dtype == np.uint16
    assert frame.glass_mask.dtype == bool and frame.true_depth_m.dtype == np.float32
    with pytest.raises(ValueError, match="lighting"):
        render(geometry(ROOM), lighting="moonlight")


def test_glass_depth_is_the_background_or_zero_never_the_pane():
    geom = geometry(ROOM, [PANE])
    frame = render(geom)
    inside = interior(frame.glass_mask)
    assert inside.sum() > 5000
    assert frame.true_depth_m[inside] == pytest.approx(2.0, abs=1e-3)  # ground truth: the pane
    behind_z, _ = geom.cast(*pixel_rays(pose()), which="opaque")  # wall, floor, ceiling behind it
    d, behind_z = depth_m(frame)[inside], behind_z.reshape(240, 320)[inside]
    zero = d == 0
    assert 0.15 < zero.mean() < 0.55  # patches of no depth, about a third
    assert np.abs(d - behind_z)[~zero].max() < 5 * 0.005 * behind_z[~zero].max() ** 2  # within noise
    assert (np.abs(d - behind_z)[~zero] < 0.005 * behind_z[~zero] ** 2).mean() > 0.6  # about 1 sigma
    far = ~zero & (behind_z > 2.5)  # low in the pane the floor just behind it is as near as the pane
    assert far.sum() > 0.5 * (~zero).sum() and (d[far] > 2.2).all()  # never the pane at 2 m
    # Dropouts come in patches, not salt and pepper: most zero pixels have zero neighbours.
    holes = (depth_m(frame) == 0) & inside
    neighbours = cv2.blur(holes.astype(np.float32), (3, 3))
    assert neighbours[holes].mean() > 0.85


def test_depth_noise_grows_with_distance_squared():
    for x_m in (2.0, 4.0):
        frame = render(geometry([wall((x_m, 3), (x_m, -3))]), seed=3)
        d = depth_m(frame)[interior(np.abs(frame.true_depth_m - x_m) < 1e-3)]
        assert len(d) > 20000 and (d > 0).mean() > 0.99
        assert d.std() == pytest.approx(0.005 * x_m ** 2, rel=0.15)
        assert d.mean() == pytest.approx(x_m, abs=0.01)


def projected(geom, kind: int, at: np.ndarray) -> np.ndarray:
    """(H, W) bool: the one surface of this kind, its 4 corners projected with the intrinsics and filled."""
    s = geom.surfaces
    (sid,) = np.flatnonzero(s.kind == kind)
    corners = s.origin[sid] + np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) @ np.stack([s.u[sid], s.v[sid]])
    camera_from_world = np.linalg.inv(at)
    p = corners @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    px = np.stack([CAMERA.fx * p[:, 0] / p[:, 2] + CAMERA.cx, CAMERA.fy * p[:, 1] / p[:, 2] + CAMERA.cy], axis=1)
    filled = np.zeros((CAMERA.height, CAMERA.width), np.uint8)
    cv2.fillPoly(filled, [np.rint(px * 256).astype(np.int32)], 1, shift=8)
    return filled.astype(bool)


def assert_same_region(mask: np.ndarray, expected: np.ndarray) -> None:
    """IoU above 0.98 and every mismatch on the expected region's 1 px border."""
    assert (expected & mask).sum() / (expected | mask).sum() > 0.98
    filled = expected.astype(np.uint8)
    border = cv2.dilate(filled, np.ones((3, 3))) != cv2.erode(filled, np.ones((3, 3)))
    assert not (mask ^ expected)[~border].any()


def test_glass_mask_is_the_projected_pane():
    pane = {"from": [2.0, 1.0], "to": [3.0, -1.2], "bottom": 0.4, "top": 1.8, "kind": "window", "frame_m": 0.05}
    geom = geometry(ROOM, [pane])
    frame = render(geom, at=pose(yaw_deg=-5))
    assert_same_region(frame.glass_mask, projected(geom, GLASS, pose(yaw_deg=-5)))


def test_a_mirror_hung_on_a_wall_is_the_whole_mirror():
    # In one plane with the wall: the ray caster alone would show the wall through half of it.
    mirror = {"from": [3.0, 1.0], "to": [3.0, -1.0], "bottom": 0.3, "top": 1.9, "kind": "mirror", "frame_m": 0.03}
    geom = geometry([wall((3, 3), (3, -3)), wall((-2, -3), (-2, 3), "brick")], [mirror])
    frame = render(geom, at=pose(yaw_deg=10))
    assert_same_region(frame.glass_mask, projected(geom, MIRROR, pose(yaw_deg=10)))
    d = depth_m(frame)[interior(frame.glass_mask)]
    assert (d[d > 0] > 4.0).all()  # the mirrored brick wall, never the wall the mirror hangs on


def test_darker_lighting_gives_darker_noisier_frames():
    geom = geometry(ROOM, boxes=[{"center": [2.5, 0.5], "size": [0.6, 0.6, 0.8]}])
    mean, noise = {}, {}
    for lighting in ("daylight", "indoor", "dim", "dark"):
        a = render(geom, lighting, seed=1).rgb.astype(np.float64)
        b = render(geom, lighting, seed=2).rgb.astype(np.float64)  # same pose, other noise
        mean[lighting], noise[lighting] = a.mean(), (a - b).std() / math.sqrt(2)
    assert mean["daylight"] > mean["indoor"] > mean["dim"] > mean["dark"]
    assert mean["dark"] < 0.5 * mean["daylight"]
    assert noise["dark"] > 1.4 * noise["dim"] > 1.4 * noise["daylight"]
    assert mean["dark"] / noise["dark"] < 0.2 * mean["daylight"] / noise["daylight"]


def test_same_rng_same_frame_other_rng_other_noise():
    geom = geometry(ROOM, [PANE])
    a, b, c = render(geom, seed=7), render(geom, seed=7), render(geom, seed=8)
    for name in ("rgb", "depth", "glass_mask", "true_depth_m"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.rgb, c.rgb) and not np.array_equal(a.depth, c.depth)
    assert np.array_equal(a.glass_mask, c.glass_mask) and np.array_equal(a.true_depth_m, c.true_depth_m)


def test_texture_seed_sets_the_colours():
    geom = geometry(ROOM)
    a = render(geom, seed=1, texture_seed=0).rgb.astype(np.float64)
    assert np.array_equal(a, render(geom, seed=1, texture_seed=0).rgb)
    other_colours = render(geom, seed=1, texture_seed=1).rgb.astype(np.float64)  # the same noise draws
    other_noise = render(geom, seed=2, texture_seed=0).rgb.astype(np.float64)
    assert np.abs(a - other_colours).mean() > 2 * np.abs(a - other_noise).mean()


def test_materials_have_their_textures():
    contrast = {}
    for material in ("plaster", "brick", "wood", "concrete"):
        frame = render(geometry([wall((2.5, 3), (2.5, -3), material)]), "daylight")
        crop = frame.rgb[40:160, 60:260].astype(np.float64).mean(axis=2)
        contrast[material] = crop.std()
    assert contrast["brick"] > 3 * contrast["plaster"]
    assert contrast["wood"] > 2 * contrast["plaster"]
    assert contrast["concrete"] > contrast["plaster"]


def test_nothing_beyond_max_depth_or_before_min_depth():
    near_box = {"center": [0.45, 0.0], "size": [0.3, 0.3, 0.8]}  # its face is 0.3 m from the camera
    frame = render(geometry([wall((9, 5), (9, -5))], boxes=[near_box]), at=pose(z=0.7))
    d, truth = depth_m(frame), frame.true_depth_m
    assert d.max() <= CAMERA.max_depth_m
    assert not d[truth > CAMERA.max_depth_m + 1.0].any()  # 1 m: over 5 sigma of noise at 6 m
    assert not d[truth < CAMERA.min_depth_m - 0.02].any()
    assert ((d > 0) & (truth < 6.0)).sum() > 1000  # the floor in between still has depth


def test_depth_holes_on_the_far_side_of_edges():
    box = {"center": [2.0, 0.0], "size": [0.4, 0.8, 2.0]}  # a pillar 1.8 m ahead, wall 4 m
    frame = render(geometry([wall((4, 4), (4, -4))], boxes=[box]), seed=4)
    d = depth_m(frame)
    rows = slice(60, 180)
    pillar = np.abs(frame.true_depth_m[120] - 1.8) < 0.05
    left, right = np.flatnonzero(pillar)[[0, -1]]
    assert not d[rows, left - 1].any() and not d[rows, right + 1].any()  # wall pixels next to the pillar
    assert (d[rows, left] > 0).mean() > 0.95 and (d[rows, right] > 0).mean() > 0.95  # the pillar keeps its edge
    assert (d[rows, left - 4] > 0).mean() > 0.95 and (d[rows, right + 4] > 0).mean() > 0.95


def test_mirror_depth_is_the_mirrored_path_or_zero():
    mirror = {"from": [2.0, 1.0], "to": [2.0, -1.0], "bottom": 0.3, "top": 1.9, "kind": "mirror", "frame_m": 0.0}
    geom = geometry([wall((-1.5, -3), (-1.5, 3), "brick")], [mirror])
    frame = render(geom)
    inside = interior(frame.glass_mask)
    assert inside.sum() > 3000
    assert frame.true_depth_m[inside] == pytest.approx(2.0, abs=1e-3)
    # The virtual image: from the mirrored camera at x = 4 m along mirrored rays, behind the mirror.
    mirrored = np.diag([-1.0, 1.0, 1.0, 1.0]) @ pose()
    mirrored[0, 3] += 4.0
    virtual_z, _ = geom.cast(*pixel_rays(mirrored), which="opaque")
    d, virtual_z = depth_m(frame)[inside], virtual_z.reshape(240, 320)[inside]
    valid = d > 0
    assert 0.4 < valid.mean() < 0.85
    assert (virtual_z > 2.4).all() and (d[valid] > 2.4).all()  # never the mirror's own 2 m
    assert np.abs(d - virtual_z)[valid].max() < 5 * 0.005 * virtual_z.max() ** 2
    on_wall = valid & (np.abs(virtual_z - 5.5) < 1e-3)
    assert on_wall.sum() > 1000
    assert np.median(d[on_wall]) == pytest.approx(2.0 + 3.5, abs=0.03)  # to the mirror, back to the wall


def _glass_cue(lighting: str) -> float:
    """Mean |with glass - without| over the pane, in units of the same for two renders without glass."""
    with_glass, without = geometry(ROOM, [PANE]), geometry(ROOM)
    a = render(with_glass, lighting, seed=11)
    b = render(without, lighting, seed=12).rgb.astype(np.float64)
    c = render(without, lighting, seed=13).rgb.astype(np.float64)
    inside = interior(a.glass_mask)
    return np.abs(a.rgb.astype(np.float64) - b)[inside].mean() / np.abs(c - b)[inside].mean()


def test_glass_cue_in_rgb_shrinks_in_the_dark():
    day, dark = _glass_cue("daylight"), _glass_cue("dark")
    assert day > 1.4  # tint and reflection stand out of the noise
    assert dark < 1.15  # buried in it
    assert day > dark + 0.3


def test_glare_saturates_reflections():
    mirror = {"from": [3.0, 1.0], "to": [3.0, -1.0], "bottom": 0.3, "top": 1.9, "kind": "mirror", "frame_m": 0.0}
    geom = geometry([wall((-2, -3), (-2, 3)), wall((4, 3), (4, -3))], [mirror])
    saturated = {}
    for lighting in ("daylight", "glare"):
        frame = render(geom, lighting)
        saturated[lighting] = ((frame.rgb == 255).all(axis=2) & frame.glass_mask).sum()
    assert saturated["daylight"] == 0
    assert saturated["glare"] > 20


def test_texture_coordinates_are_those_of_local_uv_m():
    geom = geometry(ROOM, [PANE], boxes=[{"center": [1.0, -1.0], "size": [0.5, 0.7, 0.9], "yaw_deg": 30}])
    rng = np.random.default_rng(0)
    sid = rng.integers(0, len(geom.surfaces), 500)
    s = geom.surfaces
    points = s.origin[sid] + rng.random((500, 1)) * s.u[sid] + rng.random((500, 1)) * s.v[sid]
    baked = sim_camera._baked(geom)
    _, _, uv = sim_camera._surface_coords(np.take(baked.table, sid, axis=1), points.T.astype(np.float32))
    assert uv.T == pytest.approx(s.local_uv_m(sid, points), abs=2e-4)


def _partition_scene(glass):
    """A partition wall at x = 3 between two rooms, the trajectory (where the scene is seen from) in
    the room at x < 3."""
    return build(parse_scene({"format": "glassnav-scene", "version": 1,
                              "walls": [wall((3, 3), (3, -3)), wall((-2, -3), (-2, 3), "brick"),
                                        wall((8, -3), (8, 3), "brick")],
                              "glass": [glass], "trajectory": {"waypoints": [[0, 0, 0], [1, 0, 0]]}}))


def test_a_mirror_hung_on_a_wall_shows_the_wall_from_behind():
    geom = _partition_scene({"from": [3.0, 1.0], "to": [3.0, -1.0], "bottom": 0.3, "top": 1.9, "kind": "mirror",
                             "frame_m": 0.03})
    front = render(geom, at=pose(x=0.5))
    assert front.glass_mask.mean() > 0.1
    back = render(geom, at=pose(x=5.0, yaw_deg=180))
    assert not back.glass_mask.any()  # the bare back of the wall, 2 m away
    d = depth_m(back)[projected(geom, MIRROR, pose(x=5.0, yaw_deg=180))]
    assert np.median(d[d > 0]) == pytest.approx(2.0, abs=0.05)


def test_a_window_drawn_over_a_wall_is_seen_through():
    """A pane lying in a wall's plane is a window through it, on every cast: it renders as the same
    pane in a gap of the wall does (before, rays cast again past it stopped on the wall, at the
    pane's own depth)."""
    pane = {"from": [3.0, 1.0], "to": [3.0, -1.0], "bottom": 0.0, "top": 2.2, "kind": "wall", "frame_m": 0.0}
    room = [wall((-2, -3), (-2, 3), "brick"), wall((-2, 3), (3, 3)), wall((3, -3), (-2, -3))]
    tall = lambda w: {**w, "height": 2.2}  # noqa: E731 - the walls as high as the pane: no lintel to draw
    drawn_over = geometry([tall(w) for w in room + [wall((3, 3), (3, -3))]], [pane])
    in_a_gap = geometry([tall(w) for w in room + [wall((3, 3), (3, 1)), wall((3, -1), (3, -3))]], [pane])
    a, b = render(drawn_over, at=pose(x=0.5)), render(in_a_gap, at=pose(x=0.5))
    assert np.array_equal(a.glass_mask, b.glass_mask) and a.glass_mask.mean() > 0.1
    differ = np.abs(depth_m(a) - depth_m(b)) > 0.01
    assert differ[a.glass_mask].mean() < 0.01
