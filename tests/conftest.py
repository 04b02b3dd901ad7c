import numpy as np
import pytest

from glassnav.config import CameraConfig

PANE_SCENE = {
    "format": "glassnav-scene", "version": 1, "name": "pane", "seed": 3, "lighting": "indoor",
    "walls": [{"from": [-1, -3], "to": [6, -3]}, {"from": [6, -3], "to": [6, 3], "material": "concrete"},
              {"from": [6, 3], "to": [-1, 3]}, {"from": [-1, 3], "to": [-1, -3]}],
    "glass": [{"from": [3, -1], "to": [3, 1], "kind": "wall", "top": 2.2, "frame_m": 0.0}],
    "trajectory": {"waypoints": [[0.5, -1.6, 0], [0.5, 1.6, 0]], "speed_m_s": 0.5, "rate_hz": 3.75},
}


def pane_scene():
    """A room 7 m x 6 m; a 2 m glass pane at x = 3 m stands 3 m in front of the far wall; the robot
    drives past it at x = 0.5 m, facing it: 25 frames."""
    from glassnav.sim.scene import parse_scene

    return parse_scene(PANE_SCENE)


@pytest.fixture
def small_camera() -> CameraConfig:
    """The default D455 intrinsics at 320 x 240, to keep rendering cheap in tests."""
    return CameraConfig().scaled_to(320, 240)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module of tiny-input model tests: they gain nothing from intra-op threads,
    and on a shared 2-core machine OpenMP threads that spin against other processes make the suite
    several times slower."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
