import numpy as np
import pytest

from glassnav.config import CameraConfig, GlassnavConfig, GridConfig
from glassnav.geometry import from_xy_yaw
from glassnav.scan import ScanExtractor

CAM = CameraConfig()
BASE_FROM_CAMERA = np.asarray(GlassnavConfig().base_from_camera)


def _wall_depth(distance_m: float) -> np.ndarray:
    """Depth image of a wall facing the camera: every pixel at the same z."""
    return np.full((CAM.height, CAM.width), distance_m, np.float32)


def test_wall_ahead_gives_hits_at_its_distance():
    extractor = ScanExtractor(CAM, GridConfig())
    world_from_camera = from_xy_yaw(1.0, 2.0, 0.0) @ BASE_FROM_CAMERA
    scan = extractor.extract(_wall_depth(3.0), world_from_camera)
    assert len(scan.end_xy_m) == CAM.width // 2
    assert scan.hit.all()
    assert scan.end_xy_m[:, 0] == pytest.approx(4.0, abs=1e-6)  # x of the wall in the world
    assert scan.sensor_xy_m == pytest.approx([1.0, 2.0])
    # Left edge of the image looks to +y (REP 103: y left).
    assert scan.end_xy_m[0, 1] > 2.0 > scan.end_xy_m[-1, 1]


def test_floor_only_clears_up_to_where_the_rays_leave_the_band():
    cfg = GridConfig()
    extractor = ScanExtractor(CAM, cfg)
    # Camera 0.3 m up, level: the floor is seen below the horizon at z = 0.3 * fy / (v - cy).
    v = np.arange(CAM.height, dtype=np.float32)[:, None]
    depth = np.where(v > CAM.cy + 1, 0.3 * CAM.fy / np.maximum(v - CAM.cy, 1e-3), 0.0)
    depth = np.broadcast_to(depth, (CAM.height, CAM.width)).astype(np.float32)
    depth = np.where(depth <= CAM.max_depth_m, depth, 0.0).astype(np.float32)
    scan = extractor.extract(depth, BASE_FROM_CAMERA)
    assert not scan.hit.any()  # the floor is below the obstacle band
    # The farthest floor point is at ~max depth; its ray leaves the band at 0.05 m height, 5/6 of the way.
    centre = len(scan.end_xy_m) // 2
    far = scan.end_xy_m[centre, 0]
    assert far <= cfg.raytrace_max_range_m + 1e-6
    assert far == pytest.approx(min(cfg.raytrace_max_range_m, 5.86 * (0.25 / 0.30)), rel=0.03)


def test_no_valid_depth_gives_no_rays():
    scan = ScanExtractor(CAM, GridConfig()).extract(np.zeros((CAM.height, CAM.width), np.float32),
                                                    BASE_FROM_CAMERA)
    assert len(scan.end_xy_m) == 0 and scan.valid_fraction == 0.0


def test_no_depth_pixels_are_skipped_even_with_no_minimum_range():
    camera = CameraConfig(min_depth_m=0.0)
    depth = np.full((camera.height, camera.width), 3.0, np.float32)
    depth[::7] = 0.0  # dropout rows: "no depth", not an obstacle at 0 m
    scan = ScanExtractor(camera, GridConfig()).extract(depth, BASE_FROM_CAMERA)
    assert len(scan.end_xy_m) == camera.width // 2 and scan.hit.all()
    assert scan.end_xy_m[:, 0] == pytest.approx(3.0 + BASE_FROM_CAMERA[0, 3], abs=1e-5)
    empty = ScanExtractor(camera, GridConfig()).extract(np.zeros_like(depth), BASE_FROM_CAMERA)
    assert len(empty.end_xy_m) == 0 and empty.valid_fraction == 0.0


def test_obstacle_beyond_raytrace_range_clears_but_does_not_mark():
    cfg = GridConfig(raytrace_max_range_m=3.0, obstacle_max_range_m=2.5)
    scan = ScanExtractor(CAM, cfg).extract(_wall_depth(4.0), BASE_FROM_CAMERA)
    assert not scan.hit.any()
    assert np.hypot(*scan.end_xy_m.T).max() == pytest.approx(3.0, abs=1e-6)


def test_the_level_row_clears_out_to_the_raytrace_range():
    """Row cy of a level camera has ray height 0 exactly: it stays in the band all the way."""
    cfg = GridConfig()
    depth = np.zeros((CAM.height, CAM.width), np.float32)
    row = int(CAM.cy)
    assert row == CAM.cy  # the default camera's principal point lies on a pixel row
    depth[row] = 5.5  # beyond the obstacle range: a free ray, no hit
    scan = ScanExtractor(CAM, cfg).extract(depth, BASE_FROM_CAMERA)
    assert len(scan.end_xy_m) == CAM.width // 2 and not scan.hit.any()
    assert np.hypot(*(scan.end_xy_m - scan.sensor_xy_m).T).min() == pytest.approx(cfg.raytrace_max_range_m)
    # a camera above the band sees none of its level row as free band
    high = from_xy_yaw(0.0, 0.0, 0.0) @ BASE_FROM_CAMERA
    high[2, 3] = cfg.max_height_m + 0.5
    assert len(ScanExtractor(CAM, cfg).extract(depth, high).end_xy_m) == 0
