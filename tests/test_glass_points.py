import math

import numpy as np
import pytest

from glassnav.config import CameraConfig, GlassPointsConfig
from glassnav.glass_points import glass_points
from glassnav.planes import boresight_plane, fit_plane_ransac, pixel_rays

CAM = CameraConfig()


def _mask(v0=180, v1=300, u0=260, u1=380):
    m = np.zeros((CAM.height, CAM.width), np.uint8)
    m[v0:v1, u0:u1] = 1
    return m


def test_points_lie_on_the_plane_perpendicular_to_the_boresight_at_d_r():
    depth = np.zeros((CAM.height, CAM.width), np.float32)  # no depth anywhere: nothing to fit
    result = glass_points(_mask(), depth, 2.5, CAM, np.eye(4), GlassPointsConfig())
    assert result.plane.source == "boresight"
    assert len(result.points_camera) == (120 // 4) * (120 // 4)
    assert (result.weights(0.5) == 0.5).all()  # that plane's orientation is a guess
    assert result.points_camera[:, 2] == pytest.approx(2.5, abs=1e-5)
    # The pixel (260, 180) back-projects along its ray.
    p = result.points_camera[0]
    assert p[0] == pytest.approx((260 - CAM.cx) / CAM.fx * 2.5, abs=1e-5)
    assert p[1] == pytest.approx((180 - CAM.cy) / CAM.fy * 2.5, abs=1e-5)


def test_boresight_plane_follows_the_radar_extrinsic():
    yaw = math.radians(10)
    m = np.eye(4)
    m[:3, :3] = [[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]]
    m[:3, 3] = [0.05, 0.0, 0.0]
    plane = boresight_plane(m, 2.0)
    boresight_point = m[:3, 3] + 2.0 * m[:3, 2]
    assert plane.normal @ boresight_point == pytest.approx(plane.offset_m)


def _tilted_depth(yaw_deg: float, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth image of a plane crossing the optical axis at distance_m, turned by yaw_deg about y."""
    yaw = math.radians(yaw_deg)
    normal = np.array([math.sin(yaw), 0.0, math.cos(yaw)])
    v, u = np.mgrid[0:CAM.height, 0:CAM.width]
    rays = pixel_rays(CAM, u.ravel().astype(float), v.ravel().astype(float))
    z = (normal[2] * distance_m) / (rays @ normal)
    return z.reshape(CAM.height, CAM.width).astype(np.float32), normal


def test_frame_plane_is_used_when_it_agrees_with_d_r():
    depth, normal = _tilted_depth(25.0, 2.5)
    mask = _mask()
    depth[mask.astype(bool)] = 0.0  # the pane itself: no depth; its frame around it: valid
    result = glass_points(mask, depth, 2.5, CAM, np.eye(4), GlassPointsConfig())
    assert result.plane.source == "frame"
    assert result.plane.normal @ normal == pytest.approx(1.0, abs=1e-4)
    residual = result.points_camera @ normal - normal[2] * 2.5
    assert np.abs(residual).max() < 2e-3


def test_frame_plane_is_refused_when_it_disagrees_with_d_r():
    depth, _ = _tilted_depth(25.0, 4.0)  # the wall behind, 1.5 m past the radar's reflector
    mask = _mask()
    result = glass_points(mask, depth, 2.5, CAM, np.eye(4), GlassPointsConfig())
    assert result.plane.source == "boresight"
    assert result.points_camera[:, 2] == pytest.approx(2.5, abs=1e-5)


def test_a_pane_turned_from_the_radar_is_placed_on_its_frame_at_the_perpendicular_range():
    """A specular pane echoes from the foot of the perpendicular: turned 20 deg at 3.0 m it crosses
    the boresight at 3.19 m, and the frame's plane was refused (glass 17 cm off the pane)."""
    yaw = 20.0
    depth, normal = _tilted_depth(yaw, 3.0 / math.cos(math.radians(yaw)))
    mask = _mask()
    depth[mask.astype(bool)] = 0.0
    result = glass_points(mask, depth, 3.0, CAM, np.eye(4), GlassPointsConfig())
    assert result.plane.source == "frame"
    assert np.abs(result.points_camera @ normal - 3.0).max() < 2e-3


def test_the_radar_range_is_measured_from_the_radar_not_the_camera():
    """The radar 0.3 m ahead of the camera: the plane the camera sees 2.5 m away along the axis is
    2.2 m from the radar, which is the d_r it reports."""
    depth, normal = _tilted_depth(20.0, 2.5)
    mask = _mask()
    depth[mask.astype(bool)] = 0.0
    camera_from_radar = np.eye(4)
    camera_from_radar[2, 3] = 0.3
    result = glass_points(mask, depth, 2.2, CAM, camera_from_radar, GlassPointsConfig())
    assert result.plane.source == "frame"
    assert np.abs(result.points_camera @ normal - normal[2] * 2.5).max() < 2e-3
    far = glass_points(mask, depth, 2.5, CAM, camera_from_radar, GlassPointsConfig())  # 0.3 m off: refused
    assert far.plane.source == "boresight"


def test_no_glass_point_lies_beyond_the_camera_range():
    """A plane 44 deg from the boresight (within max_tilt_deg) seen to the image's edge: rays that
    graze it used to put glass up to 18 m away."""
    depth, normal = _tilted_depth(44.0, 2.5)
    mask = np.zeros((CAM.height, CAM.width), np.uint8)
    mask[180:300, 20:340] = 1
    depth[mask.astype(bool)] = 0.0
    result = glass_points(mask, depth, 2.5, CAM, np.eye(4), GlassPointsConfig())
    assert result.plane.source == "frame" and len(result.points_camera) > 100
    assert result.points_camera[:, 2].max() <= CAM.max_depth_m
    assert np.abs(result.points_camera @ normal - normal[2] * 2.5).max() < 2e-3


def test_ransac_ignores_outliers(rng):
    plane_pts = np.c_[rng.uniform(-1, 1, (300, 2)), np.full(300, 2.0)]
    outliers = rng.uniform(-1, 3, (100, 3))
    normal, offset, inliers = fit_plane_ransac(np.r_[plane_pts, outliers], 0.01, rng)
    # A few of the 100 outliers fall within the 1 cm band; they may tilt the fit by micrometres.
    assert abs(normal[2]) == pytest.approx(1.0, abs=1e-5)
    assert abs(offset) == pytest.approx(2.0, abs=1e-4)
    assert inliers[:300].all()


def test_no_range_or_empty_mask_gives_no_points():
    depth = np.zeros((CAM.height, CAM.width), np.float32)
    assert len(glass_points(_mask(), depth, None, CAM, np.eye(4), GlassPointsConfig()).points_camera) == 0
    assert len(glass_points(_mask() * 0, depth, 2.0, CAM, np.eye(4), GlassPointsConfig()).points_camera) == 0


def test_mask_pixels_whose_depth_ends_in_front_of_the_pane_are_dropped():
    depth = np.full((CAM.height, CAM.width), 5.0, np.float32)  # the room behind the pane at 2.5 m
    depth[180:300, 260:300] = 1.0  # a person in front of the pane, inside the mask
    result = glass_points(_mask(), depth, 2.5, CAM, np.eye(4), GlassPointsConfig(plane_fit=False))
    u = result.points_camera[:, 0] / result.points_camera[:, 2] * CAM.fx + CAM.cx
    assert len(result.points_camera) == (120 // 4) * (80 // 4)
    assert u.min() >= 300 - 1e-3
    assert result.points_camera[:, 2] == pytest.approx(2.5, abs=1e-5)


def test_whether_d_r_is_a_pane_is_judged_inside_the_radar_beam():
    depth = np.full((CAM.height, CAM.width), 2.5, np.float32)  # the wall the radar sees at d_r ...
    depth[200:280, 300:340] = 6.0  # ... except through a pane in the beam
    mask = _mask(100, 400, 100, 540)  # the segmenter's mask spills far beyond the pane
    whole = glass_points(mask, depth, 2.5, CAM, np.eye(4), GlassPointsConfig(plane_fit=False))
    beam = glass_points(mask, depth, 2.5, CAM, np.eye(4), GlassPointsConfig(plane_fit=False),
                        beam_box_px=(290, 190, 350, 290))
    assert len(whole.points_camera) == 0  # most of the mask sees the wall: d_r looks like the wall
    assert len(beam.points_camera) > 0 and beam.plane.source == "boresight"


# A camera 1 m above the floor looking along world x (camera x = -world y, camera y = -world z).
WORLD_FROM_CAMERA = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.0], [0, 0, 0, 1]], float)


def test_a_pane_out_of_the_radar_beam_is_placed_on_the_plane_of_its_frame():
    # A window wall at 40 degrees to the view, 2.5 m ahead on the axis; the pane in it sees 8 m through.
    depth, normal = _tilted_depth(40.0, 2.5)
    mask = _mask(150, 330, 120, 300)
    depth[mask.astype(bool)] = 8.0
    config = GlassPointsConfig()
    result = glass_points(mask, depth, None, CAM, np.eye(4), config, WORLD_FROM_CAMERA, (0.15, 1.8))
    assert result.plane.source == "framed" and len(result.panes) == 1
    assert abs(result.plane.normal @ normal) == pytest.approx(1.0, abs=1e-3)
    residual = result.points_camera @ normal - normal[2] * 2.5
    assert np.abs(residual).max() < 0.02
    assert len(result.points_camera) == (180 // 4) * (180 // 4)
    assert result.normals_camera().shape == (len(result.points_camera), 3)
    assert (result.weights(0.5) == 1.0).all()
    # Without the pose (or with framed_panes off) there is nothing to place the pane with.
    assert len(glass_points(mask, depth, None, CAM, np.eye(4), config).points_camera) == 0
    off = GlassPointsConfig(framed_panes=False)
    assert len(glass_points(mask, depth, None, CAM, np.eye(4), off, WORLD_FROM_CAMERA, (0.15, 1.8)).points_camera) == 0


def test_a_framed_part_that_depth_does_not_see_through_is_not_glass():
    depth, _ = _tilted_depth(40.0, 2.5)  # the mask lies on the wall itself: a false detection
    result = glass_points(_mask(150, 330, 120, 300), depth, None, CAM, np.eye(4), GlassPointsConfig(),
                          WORLD_FROM_CAMERA, (0.15, 1.8))
    assert len(result.points_camera) == 0


def test_unplaced_glass_pixels_go_on_the_tracked_pane_their_rays_cross():
    from glassnav.placement import points_on_tracked_panes

    # A tracked pane at world x = 3 m (theta 0: n = (1, 0), d = 3), known for y in [-0.5, 0.5] (s = y),
    # and a second one behind it at x = 4 m: each ray goes on the nearer.
    panes = [(0.0, 4.0, -3.0, 3.0), (0.0, 3.0, -0.5, 0.5)]
    depth = np.full((CAM.height, CAM.width), 8.0, np.float32)  # depth sees through both
    mask = np.ones((CAM.height, CAM.width), np.uint8)
    config = GlassPointsConfig()
    none = np.zeros((0, 3))
    world, which = points_on_tracked_panes(mask, depth, CAM, config, WORLD_FROM_CAMERA, panes, none,
                                           reach_m=0.5, max_range_m=4.5)
    near = which == 1
    assert world[near, 0] == pytest.approx(3.0, abs=1e-9) and world[~near, 0] == pytest.approx(4.0, abs=1e-9)
    assert world[near, 1].min() >= -1.0 - 1e-9 and world[near, 1].max() <= 1.0 + 1e-9  # extent + reach
    assert world[near, 1].min() < -0.9 and world[near, 1].max() > 0.9
    assert (np.abs(world[~near, 1]) > 4.0 / 3.0 * 0.9).all()  # the far pane only outside the near one's shadow
    # Pixels whose depth ends before the pane are left alone.
    depth[:, : CAM.width // 2] = 2.0
    half, _ = points_on_tracked_panes(mask, depth, CAM, config, WORLD_FROM_CAMERA, panes[1:], none, 0.5, 4.5)
    assert len(half) > 0 and (half[:, 1] <= 1e-9).all()  # camera x = -world y: only the right half remains
    # Pixels this frame already placed are left alone.
    camera_from_world = np.linalg.inv(WORLD_FROM_CAMERA)
    placed = (camera_from_world[:3, :3] @ world.T + camera_from_world[:3, 3:4]).T
    again, _ = points_on_tracked_panes(mask, np.full_like(depth, 8.0), CAM, config, WORLD_FROM_CAMERA, panes,
                                       placed, 0.5, 4.5)
    assert len(again) == 0
    # Out of reach of the camera: nothing.
    far, _ = points_on_tracked_panes(mask, np.full_like(depth, 8.0), CAM, config, WORLD_FROM_CAMERA, panes[1:],
                                     none, 0.5, 2.5)
    assert len(far) == 0


def test_only_mask_parts_reaching_into_the_radar_beam_are_placed_at_d_r():
    depth = np.full((CAM.height, CAM.width), 8.0, np.float32)
    mask = _mask(200, 280, 280, 360) | _mask(40, 100, 20, 100)  # a pane in the beam, a blob far from it
    result = glass_points(mask, depth, 2.5, CAM, np.eye(4), GlassPointsConfig(plane_fit=False),
                          beam_box_px=(270, 190, 370, 290))
    u = result.points_camera[:, 0] / result.points_camera[:, 2] * CAM.fx + CAM.cx
    assert len(result.points_camera) == (80 // 4) * (80 // 4) and u.min() >= 280 - 1e-3
    everything = glass_points(mask, depth, 2.5, CAM, np.eye(4), GlassPointsConfig(plane_fit=False, beam_parts_only=False),
                              beam_box_px=(270, 190, 370, 290))
    assert len(everything.points_camera) == len(result.points_camera) + (60 // 4) * (80 // 4)


def _pitched_depth(pitch_deg: float, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth image of a plane crossing the optical axis at distance_m, leaning back by pitch_deg."""
    pitch = math.radians(pitch_deg)
    normal = np.array([0.0, -math.sin(pitch), math.cos(pitch)])
    v, u = np.mgrid[0:CAM.height, 0:CAM.width]
    rays = pixel_rays(CAM, u.ravel().astype(float), v.ravel().astype(float))
    z = (normal[2] * distance_m) / (rays @ normal)
    return z.reshape(CAM.height, CAM.width).astype(np.float32), normal


def test_with_the_pose_the_frame_plane_is_made_vertical_through_its_boresight_crossing():
    depth, normal = _pitched_depth(8.0, 2.5)  # a frame fit that leans 8 degrees
    mask = _mask()
    depth[mask.astype(bool)] = 0.0
    free = glass_points(mask, depth, 2.5, CAM, np.eye(4), GlassPointsConfig(framed_panes=False))
    assert free.plane.source == "frame" and abs(free.plane.normal @ normal) == pytest.approx(1.0, abs=1e-3)
    upright = glass_points(mask, depth, 2.5, CAM, np.eye(4), GlassPointsConfig(), WORLD_FROM_CAMERA, (0.15, 1.8),
                           beam_box_px=(0, 0, CAM.width, CAM.height))
    assert upright.plane.source == "frame"
    assert upright.plane.normal == pytest.approx([0.0, 0.0, 1.0], abs=1e-3)  # camera y is the world's down
    assert upright.plane.offset_m == pytest.approx(2.5, abs=0.02)


def test_a_tracked_pane_that_meets_the_boresight_at_d_r_places_the_mask():
    from glassnav.planes import Plane

    depth = np.zeros((CAM.height, CAM.width), np.float32)  # no frame to fit
    yaw = math.radians(30)
    n = np.array([math.sin(yaw), 0.0, math.cos(yaw)])
    near = Plane(n, float(n @ [0, 0, 2.5]), "tracked")
    far = Plane(n, float(n @ [0, 0, 3.5]), "tracked")
    result = glass_points(_mask(), depth, 2.5, CAM, np.eye(4), GlassPointsConfig(), tracked_planes=(far, near))
    assert result.plane is near
    assert np.abs(result.points_camera @ n - near.offset_m).max() < 1e-5
    other = glass_points(_mask(), depth, 2.5, CAM, np.eye(4), GlassPointsConfig(), tracked_planes=(far,))
    assert other.plane.source == "boresight"


def test_a_mask_spilling_onto_a_nearer_floor_keeps_the_pane_it_sees_through():
    """Depth 6 m through the pane at d_r = 2.5 m; the mask also covers more of the image (a floor at
    1.5 m) than the pane. Those pixels end before the plane: no evidence against d_r, and not placed."""
    cfg = GlassPointsConfig(plane_fit=False)
    depth = np.full((CAM.height, CAM.width), 6.0, np.float32)
    mask = _mask(v0=100, v1=400)
    depth[240:400] = 1.5  # the lower part of the mask is a floor nearer than the plane
    result = glass_points(mask, depth, 2.5, CAM, np.eye(4), cfg)
    assert len(result.points_camera) == (140 // 4) * (120 // 4)  # rows 100..239 only
    assert result.points_camera[:, 2] == pytest.approx(2.5, abs=1e-5)
    # A surface at d_r under most of the mask still means the echo is that surface: nothing placed.
    depth[100:240] = 2.5
    depth[100:130] = 6.0
    assert len(glass_points(mask, depth, 2.5, CAM, np.eye(4), cfg).points_camera) == 0


# A camera 1 m up looking along world +x (optical z forward, x right, y down).
WORLD_FROM_CAMERA = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.0], [0, 0, 0, 1]], float)


def test_framed_panes_drop_pixels_that_see_a_nearer_object():
    """A pane turned 40 degrees in a wall 2.5 m away, seen through to 8 m, with a person 1 m away in
    front of its left part: those pixels are the person, not glass (as on the d_r path)."""
    yaw = math.radians(40)
    normal = np.array([math.sin(yaw), 0.0, math.cos(yaw)])
    v, u = np.mgrid[0:CAM.height, 0:CAM.width]
    rays = pixel_rays(CAM, u.ravel().astype(float), v.ravel().astype(float))
    depth = (normal[2] * 2.5 / (rays @ normal)).reshape(CAM.height, CAM.width).astype(np.float32)
    mask = _mask(150, 330, 120, 300)
    depth[mask.astype(bool)] = 8.0
    depth[150:330, 120:160] = 1.0
    result = glass_points(mask, depth, None, CAM, np.eye(4), GlassPointsConfig(), WORLD_FROM_CAMERA, (0.15, 1.8))
    assert result.plane.source == "framed"
    u_of = result.points_camera[:, 0] / result.points_camera[:, 2] * CAM.fx + CAM.cx
    assert u_of.min() == pytest.approx(160, abs=1e-3)  # none from the person's columns
    assert len(result.points_camera) == (180 // 4) * (140 // 4)
    assert result.points_camera @ normal == pytest.approx(normal[2] * 2.5, abs=1e-4)  # on the pane


def test_a_tracked_pane_beside_or_behind_the_radar_is_not_the_echo():
    """d_r = 1.5 m; glass side walls 1.5 m to the right and a pane 1.5 m behind are at that distance
    too, but only a pane ahead, facing the radar, can be the one that echoed."""
    from glassnav.planes import Plane

    depth = np.full((CAM.height, CAM.width), 6.0, np.float32)
    config = GlassPointsConfig(plane_fit=False)
    side = Plane(np.array([1.0, 0.0, 0.0]), 1.5, "tracked")
    behind = Plane(np.array([0.0, 0.0, -1.0]), 1.5, "tracked")
    turned = Plane(np.array([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))]), 1.5, "tracked")
    # turned 60 degrees (its foot within the beam's reach) it can be the echo; 80 degrees, it cannot
    steep = np.array([math.sin(math.radians(60)), 0.0, math.cos(math.radians(60))])
    crossing = Plane(steep, 1.5 * steep[2], "tracked")
    grazing = np.array([math.sin(math.radians(80)), 0.0, math.cos(math.radians(80))])
    too_steep = Plane(grazing, 1.5, "tracked")
    for tracked, source in [((side,), "boresight"), ((behind,), "boresight"), ((side, behind), "boresight"),
                            ((side, turned), "tracked"), ((too_steep,), "boresight"), ((crossing,), "tracked")]:
        for box in ((180, 300, 260, 380), (180, 300, 520, 640)):  # the centre, the right of the image
            result = glass_points(_mask(*box), depth, 1.5, CAM, np.eye(4), config, tracked_planes=tracked)
            assert result.plane.source == source
            assert len(result.points_camera) == 30 * 30
            assert result.points_camera @ result.plane.normal == pytest.approx(result.plane.offset_m, abs=1e-4)
            assert result.plane.offset_m == pytest.approx(crossing.offset_m if tracked[0] is crossing else 1.5)
