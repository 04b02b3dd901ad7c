"""The shipped weights, end to end: simulator -> radar prior -> network -> metrics.

Two of the test scenes of the dataset the shipped models are evaluated on (docs/model.md: `glassnav
simulate --dataset DATA --no-builtin --generated 160 --frames 8 --size 320x240 --seed 2`, whose test
split holds generated scenes 200002 and 200004, the first two by name) are rendered again, 8 frames
under each lighting, and scored as `glassnav evaluate` scores them. A change to the simulator, the prior
or the segmentation path that moves these numbers also moves every model figure in the docs, so the
figures must then be measured again. The bands allow for another CPU's float rounding: on an AMD
EPYC the full test split gave the docs' table (measured on a Xeon) within 0.001 IoU.
"""

import pytest

from glassnav.model.evaluate import RADAR_OVERLAY, evaluate
from glassnav.segmenter import models_dir
from glassnav.sim import library
from glassnav.sim.dataset import simulate_dataset

GLASSFORMER = models_dir() / "glassformer_b0_fast.safetensors"
RGB_ONLY = models_dir() / "segformer_rgb_b0_fast.safetensors"
SCENE_SEEDS = (200002, 200004)

pytestmark = pytest.mark.skipif(not (GLASSFORMER.is_file() and RGB_ONLY.is_file()),
                                reason="no shipped models in models/")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    scenes = [library.generate(seed) for seed in SCENE_SEEDS]
    root = simulate_dataset(tmp_path_factory.mktemp("two_test_scenes"), scenes, frames_per_scene=8,
                            size=(320, 240), seed=2)  # two scenes: too few to split, all in train/
    models = {"glassformer": str(GLASSFORMER), "rgb_only": str(RGB_ONLY), RADAR_OVERLAY: RADAR_OVERLAY}
    return evaluate(root, models, splits=("mixed", "low_light", "dark"), data_split="train")


def _iou(report, subset):
    return {name: m["iou"] for name, m in report["metrics"][subset].items()}


def test_the_frames_are_the_test_split_subsets(report):
    assert report["frames"] == {"mixed": 80, "low_light": 32, "dark": 16}


def test_the_shipped_pair_scores_as_measured(report):
    # measured 2026-12-16: mixed 0.869 / 0.840 / 0.204, low light 0.857 / 0.793, dark 0.761 / 0.731
    mixed, low, dark = _iou(report, "mixed"), _iou(report, "low_light"), _iou(report, "dark")
    assert mixed["glassformer"] == pytest.approx(0.869, abs=0.01)
    assert mixed["rgb_only"] == pytest.approx(0.840, abs=0.01)
    assert mixed[RADAR_OVERLAY] == pytest.approx(0.204, abs=0.005)  # no network: rendering and prior only
    assert low["glassformer"] == pytest.approx(0.857, abs=0.01)
    assert low["rgb_only"] == pytest.approx(0.793, abs=0.01)
    assert dark["glassformer"] == pytest.approx(0.761, abs=0.015)
    assert dark["rgb_only"] == pytest.approx(0.731, abs=0.015)


def test_the_radar_prior_is_what_lifts_glassformer_in_low_light(report):
    mixed, low = _iou(report, "mixed"), _iou(report, "low_light")
    assert low["glassformer"] - low["rgb_only"] > mixed["glassformer"] - mixed["rgb_only"] > 0
    assert low[RADAR_OVERLAY] == mixed[RADAR_OVERLAY]  # the radar does not see the light
