"""glassnav's robust peaks against Acconeer's own distance detector, on two real recordings.

corner-reflector.h5 and distance_fixed_strength.h5 were recorded by Acconeer's distance detector
application, so they keep its config and calibration context under ``algo/``; exptool replays its
detector on them offline, the way its Exploration Tool opens a file: ``_load_algo_data`` reads the
config and context, a ``_ReplayingClient`` serves the recorded frames, and ``Detector`` runs as it
would on the sensor. Neither is public API, so their absence skips the live tests.

What the detector runs (acconeer-exptool 7.18.2):

- corner-reflector.h5: two processors, subsweep 0 (PROFILE_1, 10 mm steps, 0.10..0.55 m once its
  distance filter's margins are cut) and subsweeps 1-3 together (PROFILE_3, from 0.45 m). Peaks of
  the two closer than an envelope width are merged (mean) and the list is sorted closest first.
  The reflector at 0.224 m lies where only subsweep 0's processor looks: its strongest distance is
  that processor's own estimate in every frame, not a merge.
- distance_fixed_strength.h5: one processor, subsweep 0 (PROFILE_1, 0.25..0.49 m). Its fixed
  strength threshold (-10 dB) passes the target at 0.304 m in 34 of the 93 frames; glassnav's CFAR
  threshold is lower and finds a weaker peak in most other frames too (not compared).

glassnav looks at subsweep 0 as ``glassnav radar`` does (default PeakConfig, ``min_range_for``) and
its strongest peak is compared with the detector's strongest distance, frame by frame, wherever the
detector reports one. The acceptance bound is one envelope width (FWHM) of the subsweep's profile.
The measured difference is far smaller and has two parts:

- Acconeer subtracts ``offset_m``, a per-unit range offset from the loopback measurement in the
  calibration context (-4.83 mm for the first file, +1.61 mm for the second); glassnav has no such
  calibration, so its ranges differ by that much on average.
- The rest (median -1.0 and -1.3 mm, each frame within 3 mm) comes from Acconeer's low-pass
  distance filter, which moves the peak by about 1 mm on these profiles, and from noise (glassnav's
  frame-to-frame sd is 0.6 mm on the corner reflector).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import numpy as np
import pytest

from glassnav.config import PeakConfig
from glassnav.radar import find_peaks
from glassnav.sensors.acconeer_h5 import min_range_for, read_recording

_DATA_DIRS = [Path(os.environ.get("GLASSNAV_ACCONEER_DATA", "/nonexistent")),
              Path(__file__).resolve().parents[1] / "shared" / "data" / "acconeer",
              Path("/work/shared/data/acconeer")]

#: Envelope width (FWHM) of each profile in points of 2.5 mm: the acceptance bound.
ENVELOPE_FWHM_POINTS = {1: 16, 2: 30, 3: 54, 4: 76, 5: 132}
POINT_M = 0.0025
# Each frame's difference, once offset_m is accounted for, may be 4 mm: 40 % of the 10 mm bins of
# these subsweeps, above the 3.0 mm measured (filter shift plus noise), while a one-bin error fails.
# Their median may be 2 mm, twice the 1 mm the distance filter accounts for.
FRAME_RESIDUAL_M = 0.004
MEDIAN_RESIDUAL_M = 0.002

# Acconeer's distance detector replayed on each file: the subsweeps of each of its processors, the
# offset_m of the processor of subsweep 0 (mm) and, per frame, the distance of the strongest
# reflector it reported (mm; nan: none). Recorded 2026-12-13 with acconeer-exptool 7.18.2 by
#     python tests/test_acconeer_reference.py
# which replays each file with run_acconeer_detector below and prints this table.
nan = float("nan")
ACCONEER_DETECTOR = {
    "corner-reflector.h5": ([(0,), (1, 2, 3)], -4.83, [
        223.50, 224.19, 224.28, 223.54, 223.73, 223.96, 223.38, 223.78, 223.60, 223.52, 224.07, 223.79,
        223.76, 223.83, 224.03, 223.86, 224.03, 223.95, 224.27, 224.02, 223.47, 224.16, 223.13, 223.82,
        224.33, 223.99, 223.80, 223.29, 223.53, 223.21, 224.47, 224.15, 223.34, 223.86, 223.55, 224.04,
        223.13, 223.81, 223.17, 224.21, 223.29, 223.79, 224.01, 223.63, 223.95, 223.18, 223.24, 223.86,
        223.61, 223.92, 224.10, 223.94, 223.58, 223.79, 224.10, 223.56, 223.44, 223.81, 223.28, 224.21,
        223.73, 223.76, 224.25, 223.97, 223.75, 223.62, 224.06, 223.34, 223.61, 223.79, 223.97, 223.72,
        224.15, 224.25, 223.73, 223.57, 223.97, 223.57, 223.60, 223.75, 223.68, 224.17, 223.12, 223.69,
        223.87, 224.10, 223.87, 223.24, 224.11, 223.22, 223.81, 224.26, 223.64, 223.74, 223.57, 224.73,
        223.80, 223.19, 223.80, 224.15, 224.00, 223.29, 224.09, 224.05, 223.68, 224.10, 223.91, 223.58,
        223.11, 222.79, 223.24, 223.48, 223.16]),
    "distance_fixed_strength.h5": ([(0,)], 1.61, [
        nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, 303.40, nan, nan, nan,
        304.09, nan, nan, nan, nan, nan, nan, nan, nan, nan, 304.87, nan, nan, nan, nan, 304.00, nan, nan,
        nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan,
        304.81, 303.71, 304.01, 303.70, 304.39, nan, 304.51, 303.83, 304.91, 304.30, nan, 303.89, nan,
        304.99, 304.57, 304.18, 303.90, 304.98, 304.68, 304.58, 303.79, 305.16, nan, 303.74, 304.39,
        304.05, 304.55, 304.69, 304.35, nan, nan, nan, 304.24, 304.67, 304.35, 304.82, 303.75]),
}
RECORDINGS = sorted(ACCONEER_DETECTOR)


@dataclasses.dataclass(frozen=True, eq=False)
class DetectorReplay:
    """What Acconeer's detector reported on one file.

    processor_subsweeps: the subsweeps of each of its processors. offset_m: the range offset the
    processor of subsweep 0 subtracts, metres. strongest_m: (frames,) its strongest distance per
    frame, metres, nan where it reported none. profile: the profile number of subsweep 0's processor.
    """

    processor_subsweeps: list[tuple[int, ...]]
    offset_m: float
    strongest_m: np.ndarray
    profile: int


@pytest.fixture(scope="module")
def exptool():
    """acconeer.exptool, or a skip: only the live tests need it, the recorded-numbers test does not."""
    module = pytest.importorskip("acconeer.exptool", reason="needs acconeer-exptool, the xm125 extra "
                                 "(pip install 'glassnav[xm125]'), to replay Acconeer's distance detector")
    try:
        from acconeer.exptool import a121
        from acconeer.exptool.a121.algo.distance import _detector

        for owner, attr in ((a121, "_ReplayingClient"), (a121, "_StopReplay"), (_detector, "_load_algo_data")):
            getattr(owner, attr)
    except (ImportError, AttributeError) as exc:
        pytest.skip(f"acconeer-exptool {module.__version__} lacks what replays a detector recording ({exc})")
    return module


def data_file(name: str) -> Path:
    for folder in _DATA_DIRS:
        if (folder / name).is_file():
            return folder / name
    pytest.skip(f"recording {name} not found (set GLASSNAV_ACCONEER_DATA)")


@functools.lru_cache(maxsize=None)
def run_acconeer_detector(path: Path) -> DetectorReplay:
    """Replay Acconeer's distance detector, with the config and calibration context recorded in the
    file, on every frame of ``path`` (a file the detector application recorded)."""
    from acconeer.exptool import a121
    from acconeer.exptool.a121.algo.distance import Detector
    from acconeer.exptool.a121.algo.distance._detector import _load_algo_data

    with a121.open_record(path) as record:
        sensor_ids, config, context = _load_algo_data(record.get_algo_group("distance_detector"))
        (sensor_id,) = sensor_ids
        client = a121._ReplayingClient(record, realtime_replay=False)
        detector = Detector(client=client, sensor_ids=sensor_ids, detector_config=config, context=context)
        detector.start()
        results = []
        while True:
            try:
                results.append(detector.get_next()[sensor_id])
            except a121._StopReplay:
                break
        detector.stop()

    groups = [tuple(spec.subsweep_indexes) for spec in detector.processor_specs]
    k = groups.index((0,))
    processor = detector.aggregators[sensor_id].processors[k]
    strongest = []
    for result in results:
        if result.distances is None or result.distances.size == 0:
            strongest.append(np.nan)
            continue
        distance = float(result.distances[np.argmax(result.strengths)])
        # Subsweep 0's own estimate, not a merge with another processor's.
        assert np.isclose(result.processor_results[k].estimated_distances, distance, rtol=0, atol=1e-9).any()
        strongest.append(distance)
    return DetectorReplay(groups, float(processor.offset_m), np.array(strongest), processor.profile.value)


def glassnav_strongest_m(path: Path) -> tuple[np.ndarray, int]:
    """Range of glassnav's strongest robust peak per frame of subsweep 0 (metres, nan: none), found as
    ``glassnav radar`` finds it, and the subsweep's profile number."""
    with read_recording(path) as rec:
        sub, radar = rec.subsweep(0), rec.radar_config(0)
        peaks = dataclasses.replace(PeakConfig(), min_range_m=min_range_for(sub))
        ranges = [find_peaks(p, peaks, radar).range_m for p in rec.profiles(0)]
    return np.array([np.nan if r is None else r for r in ranges]), sub.profile


def check_against_acconeer(glassnav_m: np.ndarray, acconeer_m: np.ndarray, offset_m: float, profile: int) -> None:
    """Wherever the detector reports a reflector glassnav reports one too, within one envelope width,
    and within FRAME_RESIDUAL_M (median MEDIAN_RESIDUAL_M) once the detector's offset is undone."""
    assert glassnav_m.shape == acconeer_m.shape
    reported = ~np.isnan(acconeer_m)
    assert reported.any()
    missed = np.flatnonzero(reported & np.isnan(glassnav_m))
    assert missed.size == 0, f"glassnav reports no peak in frames {missed.tolist()}"
    diff_m = glassnav_m[reported] - acconeer_m[reported]
    fwhm_m = ENVELOPE_FWHM_POINTS[profile] * POINT_M
    assert np.all(np.abs(diff_m) <= fwhm_m), f"largest difference {np.abs(diff_m).max() * 1000:.2f} mm"
    # The detector reports (its peak - offset_m); glassnav applies no offset.
    residual_m = diff_m - offset_m
    assert np.all(np.abs(residual_m) <= FRAME_RESIDUAL_M), f"largest {np.abs(residual_m).max() * 1000:.2f} mm"
    assert abs(np.median(residual_m)) <= MEDIAN_RESIDUAL_M


@pytest.mark.parametrize("name", RECORDINGS)
def test_glassnav_matches_recorded_acconeer_detector(name):
    """Against the detector's numbers as recorded above: runs without acconeer-exptool."""
    _, offset_mm, strongest_mm = ACCONEER_DETECTOR[name]
    glassnav_m, profile = glassnav_strongest_m(data_file(name))
    assert profile == 1
    check_against_acconeer(glassnav_m, np.array(strongest_mm) / 1000, offset_mm / 1000, profile)


@pytest.mark.parametrize("name", RECORDINGS)
def test_glassnav_matches_acconeer_detector_live(exptool, name):
    path = data_file(name)
    replay = run_acconeer_detector(path)
    glassnav_m, profile = glassnav_strongest_m(path)
    assert replay.profile == profile
    check_against_acconeer(glassnav_m, replay.strongest_m, replay.offset_m, profile)


@pytest.mark.parametrize("name", RECORDINGS)
def test_acconeer_detector_replay_matches_recorded_numbers(exptool, name):
    """The table above is what the installed exptool reports; if not, print it anew (see above)."""
    groups, offset_mm, strongest_mm = ACCONEER_DETECTOR[name]
    replay = run_acconeer_detector(data_file(name))
    assert replay.processor_subsweeps == groups
    assert replay.offset_m * 1000 == pytest.approx(offset_mm, abs=0.006)
    np.testing.assert_allclose(replay.strongest_m * 1000, strongest_mm, rtol=0, atol=0.006, equal_nan=True)


def _print_table() -> None:
    for name in RECORDINGS:
        folder = next(f for f in _DATA_DIRS if (f / name).is_file())
        replay = run_acconeer_detector(folder / name)
        values = ", ".join("nan" if np.isnan(d) else f"{d * 1000:.2f}" for d in replay.strongest_m)
        print(f"{name!r}: ({replay.processor_subsweeps}, {replay.offset_m * 1000:.2f}, [{values}]),")


if __name__ == "__main__":
    _print_table()
