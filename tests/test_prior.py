import math

import numpy as np
import pytest

from glassnav.config import CameraConfig, PriorConfig
from glassnav.prior import radar_prior, radar_roi

CAM = CameraConfig(fx=390.0, fy=300.0)  # fx != fy tells the ROI's axes apart
BEAM = 40.0


def test_roi_size_and_centre_from_intrinsics():
    u0, v0, u1, v1 = radar_roi(CAM, np.eye(4), 3.0, BEAM)
    theta = math.radians(BEAM)
    assert (u1 - u0) == pytest.approx(theta * CAM.fx, abs=2)
    assert (v1 - v0) == pytest.approx(theta * CAM.fy, abs=2)
    assert ((u0 + u1 - 1) / 2, (v0 + v1 - 1) / 2) == pytest.approx((CAM.cx, CAM.cy), abs=1)


def test_paper_roi_is_a_square_from_fx_at_the_principal_point():
    offset = np.eye(4)
    offset[0, 3] = 0.3  # ignored by the paper's node
    u0, v0, u1, v1 = radar_roi(CAM, offset, 3.0, BEAM, mode="paper")
    assert u1 - u0 == v1 - v0 == pytest.approx(math.radians(BEAM) * CAM.fx, abs=2)
    assert (u0 + u1 - 1) / 2 == pytest.approx(CAM.cx, abs=1)


def test_roi_follows_the_extrinsic():
    offset = np.eye(4)
    offset[0, 3] = 0.10  # radar 10 cm right of the camera
    base = radar_roi(CAM, np.eye(4), 2.0, BEAM)
    moved = radar_roi(CAM, offset, 2.0, BEAM)
    assert moved[0] - base[0] == pytest.approx(CAM.fx * 0.10 / 2.0, abs=1)


def test_prior_on_a_hand_made_depth_image():
    depth = np.full((480, 640), 3.0, np.float32)  # a wall the radar and the camera agree on
    depth[200:240, 300:340] = 0.0  # no depth (glass dropout), inside the ROI
    depth[250:290, 350:390] = 4.5  # camera sees past the radar's 3.0 m: glass
    depth[100:140, 20:60] = 0.0  # outside the ROI: no radar evidence there
    depth[300:302, 250:252] = 0.0  # 2x2 speckle: removed by the opening
    depth[220:230, 420:430] = 3.05  # within tau of d_r: not glass
    mask = radar_prior(depth, 3.0, CAM, np.eye(4), PriorConfig(), BEAM)
    expected = np.zeros_like(mask)
    expected[200:240, 300:340] = 1
    expected[250:290, 350:390] = 1
    assert mask.dtype == np.uint8
    assert np.array_equal(mask, expected)


def test_nan_depth_is_no_depth_and_no_reflector_gives_an_empty_mask():
    depth = np.full((480, 640), 2.0, np.float32)
    depth[200:260, 300:360] = np.nan
    mask = radar_prior(depth, 2.0, CAM, np.eye(4), PriorConfig(), BEAM)
    assert mask[200:260, 300:360].all() and mask.sum() == 60 * 60
    assert radar_prior(depth, None, CAM, np.eye(4), PriorConfig(), BEAM).sum() == 0


def test_tau_sets_the_disagreement_margin():
    depth = np.full((480, 640), 3.2, np.float32)  # 0.2 m past d_r everywhere
    for tau, marked in ((0.1, True), (0.15, True), (0.25, False), (0.3, False)):
        for step in (None, 0.1):  # with and without the surface step (no surface at d_r to step along)
            prior = radar_prior(depth, 3.0, CAM, np.eye(4), PriorConfig(tau_m=tau, surface_step_rel=step), BEAM)
            assert prior.any() == marked, (tau, step)


def test_surface_step_drops_the_reflector_seen_farther_along_but_keeps_what_is_behind_a_pane():
    # an oblique wall: 2 m at the left edge to 6 m at the right, the radar's reflector at 2.5 m
    depth = np.tile(np.linspace(2.0, 6.0, 640, dtype=np.float32), (480, 1))
    depth[200:260, 330:380] = 9.0  # a pane in that wall: the room behind it, a depth jump away
    depth[300:340, 330:380] = 0.0  # a pane with no depth through it
    plain = radar_prior(depth, 2.5, CAM, np.eye(4), PriorConfig(surface_step_rel=None), BEAM)
    mask = radar_prior(depth, 2.5, CAM, np.eye(4), PriorConfig(surface_step_rel=0.1), BEAM)
    assert plain[150:190, 400:450].all()  # the paper's prior marks the far part of the wall
    expected = np.zeros_like(mask)
    expected[200:260, 330:380] = 1
    expected[300:340, 330:380] = 1
    assert np.array_equal(mask, expected)
    # a wall that steps by more than the share between neighbours is two surfaces: kept
    steps = np.where(np.arange(640) < 320, 2.5, 4.0).astype(np.float32)
    depth = np.tile(steps, (480, 1))
    assert radar_prior(depth, 2.5, CAM, np.eye(4), PriorConfig(surface_step_rel=0.1), BEAM)[:, 320:].any()
    assert not radar_prior(depth, 2.5, CAM, np.eye(4), PriorConfig(surface_step_rel=0.7), BEAM).any()


def test_surface_step_must_be_a_share():
    from glassnav.errors import ConfigError

    with pytest.raises(ConfigError, match="surface_step_rel"):
        PriorConfig(surface_step_rel=1.5).validate()


def _detection(*peaks):
    from glassnav.radar import RadarDetection, RadarPeak

    return RadarDetection(tuple(RadarPeak(r, a, s) for r, a, s in peaks), None)


def test_d_r_is_the_nearest_strong_reflector_not_clutter():
    from glassnav.prior import prior_range

    config = PriorConfig()
    # A pane at 2.0 m (strong), the wall behind at 3.5 m, and diffuse clutter at 0.9 m.
    detection = _detection((3.5, 900.0, 45.0), (2.0, 1500.0, 50.0), (0.9, 30.0, 16.0))
    assert prior_range(detection, config) == 2.0
    # Clutter 25 dB under the strongest is no candidate even when it clears min_snr_db.
    detection = _detection((5.0, 800.0, 45.0), (1.1, 40.0, 21.0))
    assert prior_range(detection, config) == 5.0
    assert prior_range(detection, PriorConfig(near_margin_db=30.0)) == 1.1
    assert prior_range(_detection((2.0, 60.0, 15.0)), config) is None  # nothing strong enough
    assert prior_range(_detection(), config) is None
    assert prior_range(detection, PriorConfig(range_select="strongest")) == 5.0
    assert prior_range(_detection((2.0, 60.0, 15.0)), config, method="argmax") == 2.0


@pytest.mark.parametrize("range_m", [float("nan"), float("inf"), -float("inf"), np.float64("nan"), "3.0", True])
def test_a_range_that_is_not_a_finite_number_is_an_input_error(range_m):
    from glassnav.errors import InputError

    depth = np.ones((480, 640), np.float32)
    with pytest.raises(InputError, match="range_m: expected a finite range in metres or None"):
        radar_prior(depth, range_m, CAM, np.eye(4), PriorConfig(), BEAM)
    with pytest.raises(InputError, match="range_m: expected a finite range in metres"):
        radar_roi(CAM, np.eye(4), range_m, BEAM)


@pytest.mark.parametrize("shape", [(720, 1280), (240, 320), (640, 480), (480, 640, 1), (480,)])
def test_depth_of_another_size_than_the_camera_is_an_input_error(shape):
    """Else the beam's box lands in the wrong pixel grid: a misplaced or clipped mask, silently."""
    from glassnav.errors import InputError

    depth = np.ones(shape, np.float32)
    with pytest.raises(InputError, match=r"depth_m: expected an array of shape \(camera.height, camera.width\) "
                                         r"= \(480, 640\)"):
        radar_prior(depth, 1.0, CAM, np.eye(4), PriorConfig(), BEAM)
    with pytest.raises(InputError, match="depth_m"):  # no reflector still needs a depth of the camera's size
        radar_prior(depth, None, CAM, np.eye(4), PriorConfig(), BEAM)


def test_finite_ranges_of_any_number_type_still_build_the_prior():
    depth = np.full((480, 640), 2.0, np.float32)
    depth[200:260, 300:360] = 0.0
    masks = [radar_prior(depth, r, CAM, np.eye(4), PriorConfig(), BEAM) for r in (2.0, 2, np.float64(2.0),
                                                                                 np.float32(2.0))]
    assert all(np.array_equal(m, masks[0]) for m in masks) and masks[0].sum() == 60 * 60


@pytest.mark.parametrize("kernel_px", [2, 4, 6, 2.5])
def test_the_prior_kernel_must_be_an_odd_integer(kernel_px):
    """An even rectangle shifts OpenCV's opening and closing (a block moves by 2 px); 2.5 crashed OpenCV."""
    from glassnav.errors import ConfigError

    with pytest.raises(ConfigError, match="prior.kernel_px must be an odd integer >= 1"):
        PriorConfig(kernel_px=kernel_px).validate()


@pytest.mark.parametrize("kernel_px", [1, 3, 5, 7])
def test_odd_kernels_keep_the_mask_in_place(kernel_px):
    config = PriorConfig(kernel_px=kernel_px, surface_step_rel=None)
    config.validate()
    depth = np.full((480, 640), 1.0, np.float32)
    depth[200:280, 280:360] = np.nan
    ys, xs = np.nonzero(radar_prior(depth, 1.0, CameraConfig(), np.eye(4), config, BEAM))
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (200, 279, 280, 359)


@pytest.mark.parametrize("beamwidth_deg", [-40.0, 0.0, 180.0, 200.0])
def test_the_prior_beam_width_must_be_a_beam(beamwidth_deg):
    """A beam of zero or negative width gave an empty prior, silently."""
    from glassnav.errors import ConfigError

    with pytest.raises(ConfigError, match="prior.beamwidth_deg must be None"):
        PriorConfig(beamwidth_deg=beamwidth_deg).validate()
    PriorConfig(beamwidth_deg=None).validate()  # None: the radar's
    PriorConfig(beamwidth_deg=25.0).validate()
