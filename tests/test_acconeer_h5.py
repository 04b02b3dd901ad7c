"""Acconeer A121 .h5 recordings: the four real files in shared/data/acconeer (no glass in them) and
small files written here in both layouts, plus broken ones."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from glassnav.config import PeakConfig, RadarConfig
from glassnav.errors import InputError, SessionError
from glassnav.radar import find_peaks, make_profile, synthetic_iq
from glassnav.sensors import acconeer_h5
from glassnav.sensors.acconeer_h5 import MAX_JSON_BYTES, min_range_for, read_recording

_DATA_DIRS = [Path(os.environ.get("GLASSNAV_ACCONEER_DATA", "/nonexistent")),
              Path(__file__).resolve().parents[1] / "shared" / "data" / "acconeer",
              Path("/work/shared/data/acconeer")]
BASE_STEP_M = 0.00250227400101721  # every real file's metadata
INT16_COMPLEX = np.dtype([("real", "<i2"), ("imag", "<i2")])


def data_file(name: str) -> Path:
    for folder in _DATA_DIRS:
        if (folder / name).is_file():
            return folder / name
    pytest.skip(f"recording {name} not found (set GLASSNAV_ACCONEER_DATA)")


def strongest_ranges(rec, subsweep: int = 0, method: str = "robust") -> list[float | None]:
    """Range of the strongest peak per frame (None: no peak), as `glassnav radar` finds them."""
    config = rec.radar_config(subsweep)
    peaks = dataclasses.replace(PeakConfig(), method=method, min_range_m=min_range_for(rec.subsweep(subsweep)))
    return [find_peaks(p, peaks, config).range_m for p in rec.profiles(subsweep)]


def cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="glassnav radar")
    acconeer_h5.add_arguments(parser)
    return parser.parse_args(argv)


# --- writing small recordings ----------------------------------------------------------------------

PAPER_SUBSWEEP = {"start_point": 120, "num_points": 200, "step_length": 24, "profile": "PROFILE_4",
                  "hwaas": 64, "receiver_gain": 13, "prf": "PRF_8_7_MHz"}


def to_int16_complex(iq: np.ndarray) -> np.ndarray:
    out = np.empty(iq.shape, dtype=INT16_COMPLEX)
    out["real"], out["imag"] = np.round(iq.real), np.round(iq.imag)
    return out


def write_entry(h5: h5py.File, entry: str, frames: np.ndarray, subsweeps: list[dict], sensor_id: int = 1,
                ticks: np.ndarray | None = None, saturated: tuple[int, ...] = (), delayed: tuple[int, ...] = (),
                calibration: tuple[int, ...] = ()) -> None:
    """One entry: frames complex (frames, sweeps, points), points = the subsweeps back to back."""
    n = frames.shape[0]
    lengths = [s["num_points"] for s in subsweeps]
    metadata = {"frame_data_length": frames.shape[1] * sum(lengths), "sweep_data_length": sum(lengths),
                "subsweep_data_offset": [int(v) for v in np.cumsum([0] + lengths[:-1])],
                "subsweep_data_length": lengths, "calibration_temperature": 25, "tick_period": 50,
                "base_step_length_m": BASE_STEP_M, "max_sweep_rate": 1000.0, "high_speed_mode": False}
    h5[f"{entry}/metadata"] = json.dumps(metadata)
    h5[f"{entry}/sensor_id"] = np.int64(sensor_id)
    h5[f"{entry}/result/frame"] = to_int16_complex(frames)
    h5[f"{entry}/result/tick"] = np.arange(n, dtype=np.int64) * 50 + 1000 if ticks is None else ticks
    h5[f"{entry}/result/temperature"] = np.full(n, 31, dtype=np.int64)
    for name, marked in (("data_saturated", saturated), ("frame_delayed", delayed), ("calibration_needed", calibration)):
        flags = np.zeros(n, dtype=bool)
        flags[list(marked)] = True
        h5[f"{entry}/result/{name}"] = flags


def session_config(groups: list[dict[int, tuple[int, list[dict]]]]) -> str:
    """groups: per group, sensor id -> (sweeps_per_frame, subsweeps)."""
    return json.dumps({"groups": [{str(sid): {"sweeps_per_frame": spf, "subsweeps": subs}
                                   for sid, (spf, subs) in g.items()} for g in groups],
                       "extended": False, "update_rate": 20.0})


def write_recording(path: Path, frames: np.ndarray, subsweeps: list[dict] | None = None,
                    layout: str = "sessions", **entry) -> Path:
    """A one-entry recording; layout 'sessions' (sessions/session_0) or 'session' (library 5.x)."""
    subsweeps = subsweeps or [PAPER_SUBSWEEP]
    session = "sessions/session_0" if layout == "sessions" else "session"
    with h5py.File(path, "w") as h5:
        h5["generation"] = "a121"
        h5["server_info"] = json.dumps({"ticks_per_second": 1000, "sensor_count": 1, "hardware_name": "xm125"})
        h5[f"{session}/session_config"] = session_config([{1: (frames.shape[1], subsweeps)}])
        write_entry(h5, f"{session}/group_0/entry_0", frames, subsweeps, **entry)
    return path


def paper_frames(n: int = 5, range_m: float = 2.0, seed: int = 0) -> np.ndarray:
    """n frames (n, 3, 200) of the paper's configuration, one reflector at ``range_m`` (amplitude 1000)."""
    config = RadarConfig()
    return np.stack([synthetic_iq(range_m, 1000.0, config, noise_sigma=5.0, rng=seed + i) for i in range(n)])


# --- the real recordings -----------------------------------------------------------------------------

# file: frames, ticks per second, seconds from first to last frame, subsweeps as
# (start_point, num_points, step_length, data offset, profile)
REAL_FILES = {
    "corner-reflector.h5": (113, 1000, 2.24, [(24, 54, 4, 0, 1), (120, 11, 12, 54, 3), (252, 3, 12, 65, 3),
                                              (288, 6, 12, 68, 3)]),
    "distance-5to200_no_cr_cancel.h5": (62, 1e6, 1.219995, [(-32, 107, 4, 0, 1), (120, 68, 12, 107, 3),
                                                            (264, 21, 24, 175, 5), (768, 17, 24, 196, 5)]),
    "distance_fixed_strength.h5": (93, 1e6, 18.399995, [(84, 33, 4, 0, 1)]),
    "parking_pole.h5": (86, 1e6, 14.166605, [(80, 47, 24, 0, 2)]),
}


@pytest.mark.parametrize("name", sorted(REAL_FILES))
def test_real_file_layout(name):
    frames, tps, duration_s, subsweeps = REAL_FILES[name]
    with read_recording(data_file(name)) as rec:
        assert len(rec) == frames and rec.sensor_id == 1 and rec.ticks_per_second == tps
        assert rec.time_s[0] == 0.0 and rec.time_s[-1] == pytest.approx(duration_s, abs=1e-9)
        assert np.all(np.diff(rec.time_s) > 0)
        assert [(s.start_point, s.num_points, s.step_length, s.data_offset, s.profile)
                for s in rec.subsweeps] == subsweeps
        assert all(s.radar_config.profile == s.profile for s in rec.subsweeps)
        for s in rec.subsweeps:
            i = np.arange(s.num_points)
            np.testing.assert_allclose(s.distances_m, (s.start_point + i * s.step_length) * BASE_STEP_M, rtol=0, atol=1e-12)
            assert not s.distances_m.flags.writeable
        frame = rec[-1]
        assert frame.index == frames - 1 and frame.time_s == rec.time_s[-1]
        assert [part.shape for part in frame.iq] == [(1, s[1]) for s in subsweeps]
        assert all(part.dtype == np.complex64 for part in frame.iq)
        # No flag is set anywhere in these recordings.
        assert not any(f.data_saturated or f.frame_delayed or f.calibration_needed for f in rec.frames())
        assert rec.session_config["groups"][0]["1"]["sweeps_per_frame"] == 1


def test_corner_reflector_radar_config_and_temperature():
    with read_recording(data_file("corner-reflector.h5")) as rec:
        assert rec.radar_config(0) == RadarConfig(start_point=24, num_points=54, step_length=4,
                                                  base_step_length_m=BASE_STEP_M, profile=1, sweeps_per_frame=1,
                                                  hwaas=2, receiver_gain=10, prf_hz=15.6e6)
        assert rec.server_info["hardware_name"] == "xm125"
        assert [f.temperature for f in rec.frames(0, 3)] == [33, 32, 32]
        assert rec[0].tick == 7092 and rec[-1].tick == 9332


def test_corner_reflector_peak():
    # Measured: strongest peak 0.2178 m (mean of 113 frames), frame-to-frame sd 0.6 mm, all frames
    # within 0.2163..0.2191 m. Each frame may lie 5 sd (3 mm) off, the mean 2 mm: room for another
    # sub-bin interpolation (a plain parabola's bias is ~1 mm here), while a one-bin (10 mm) error fails.
    with read_recording(data_file("corner-reflector.h5")) as rec:
        ranges = np.array(strongest_ranges(rec, 0), dtype=float)
        assert ranges.shape == (113,) and not np.isnan(ranges).any()
        assert np.mean(ranges) == pytest.approx(0.2178, abs=0.002)
        assert np.all(np.abs(ranges - 0.2178) < 0.003)
        # argmax gives the bin itself: point 16, (24 + 16 * 4) * base step.
        assert strongest_ranges(rec, 0, method="argmax") == [pytest.approx(88 * BASE_STEP_M)] * 113


def test_corner_reflector_double_bounce():
    # Measured: a second, weaker return at 0.443..0.450 m in every frame, about twice the range.
    with read_recording(data_file("corner-reflector.h5")) as rec:
        config, sub = rec.radar_config(0), rec.subsweep(0)
        peaks = dataclasses.replace(PeakConfig(), min_range_m=min_range_for(sub))
        seconds = [find_peaks(p, peaks, config).peaks[1] for p in rec.profiles(0)]
    assert all(0.440 < p.range_m < 0.452 for p in seconds)
    assert all(p.amplitude < 0.3 * 2300 for p in seconds)


def test_fixed_strength_target_near_30_cm():
    # Measured: 92 of 93 frames have a peak, median 0.3033 m, sd 10 mm (one frame at 0.253 m).
    with read_recording(data_file("distance_fixed_strength.h5")) as rec:
        ranges = [r for r in strongest_ranges(rec) if r is not None]
    assert len(ranges) >= 90
    assert np.median(ranges) == pytest.approx(0.303, abs=0.005)


def test_leakage_not_cancelled_is_kept_out_by_default():
    # PROFILE_1 from -0.08 m: the direct leakage (about 18000) sits at 0 m. Past 4 envelope widths
    # (0.16 m) the strongest return is at 0.181 m (measured median; sd 2.7 mm over 62 frames).
    with read_recording(data_file("distance-5to200_no_cr_cancel.h5")) as rec:
        sub, config = rec.subsweep(0), rec.radar_config(0)
        assert min_range_for(sub) == pytest.approx(0.16)
        ranges = strongest_ranges(rec)
        assert None not in ranges and np.median(ranges) == pytest.approx(0.181, abs=0.005)
        everything = dataclasses.replace(PeakConfig(), min_range_m=-1.0)
        leakage = find_peaks(next(rec.profiles(0)), everything, config).peaks[0]
    assert abs(leakage.range_m) < 0.01 and leakage.amplitude > 10000


def test_parking_pole_peak():
    # Measured (PROFILE_2, 6 cm bins, peaks from 0.30 m): 20 of 86 frames have a reflector, all
    # between 1.145 and 1.750 m; averaged coherently over all frames, the return peaks at 1.344 m.
    with read_recording(data_file("parking_pole.h5")) as rec:
        assert min_range_for(rec.subsweep(0)) == pytest.approx(0.30)
        found = [r for r in strongest_ranges(rec) if r is not None]
        config = rec.radar_config(0)
        mean_iq = np.mean([f.iq[0][0] for f in rec.frames()], axis=0)
    assert 10 <= len(found) <= 40
    assert all(1.10 < r < 1.80 for r in found)
    peaks = dataclasses.replace(PeakConfig(), min_range_m=0.30)
    assert find_peaks(make_profile(mean_iq, config), peaks, config).range_m == pytest.approx(1.344, abs=0.03)


def test_profiles_average_sweeps_coherently(tmp_path):
    frames = paper_frames(3, range_m=2.0)
    with read_recording(write_recording(tmp_path / "paper.h5", frames)) as rec:
        profiles = list(rec.profiles(0))
        assert len(profiles) == 3
        for frame, profile in zip(rec.frames(), profiles):
            assert frame.iq[0].shape == (3, 200)
            np.testing.assert_allclose(profile.amplitude, np.abs(frame.iq[0].astype(complex).mean(axis=0)), rtol=1e-6)
            np.testing.assert_array_equal(profile.distances_m, RadarConfig(base_step_length_m=BASE_STEP_M).distances_m())
        # The IQ comes back as written, to int16 rounding.
        np.testing.assert_allclose(rec[1].iq[0], frames[1], atol=0.71)
        assert strongest_ranges(rec) == [pytest.approx(2.0, abs=0.005)] * 3


# --- layouts -----------------------------------------------------------------------------------------

def test_old_session_layout(tmp_path):
    path = write_recording(tmp_path / "old.h5", paper_frames(4), layout="session")
    with read_recording(path) as rec:
        assert len(rec) == 4 and rec.time_s.tolist() == [0.0, 0.05, 0.1, 0.15]
        assert rec.radar_config(0) == RadarConfig(base_step_length_m=BASE_STEP_M)
    with pytest.raises(SessionError, match="no session 1: the file has 1"):
        read_recording(path, session=1)


def test_session_soft_link_as_newer_clients_write(tmp_path):
    path = write_recording(tmp_path / "new.h5", paper_frames(2))
    with h5py.File(path, "a") as h5:
        h5["session"] = h5py.SoftLink("/sessions/session_0")
    with read_recording(path) as rec:
        assert len(rec) == 2
    with pytest.raises(SessionError, match="no session 1: the file has 1"):
        read_recording(path, session=1)


def test_several_sessions_groups_entries_and_subsweeps(tmp_path):
    near = {"start_point": 40, "num_points": 20, "step_length": 4, "profile": "PROFILE_1", "hwaas": 8,
            "receiver_gain": 10, "prf": "PRF_19_5_MHz"}
    far = {"start_point": 400, "num_points": 30, "step_length": 24, "profile": "PROFILE_5", "hwaas": 16,
           "receiver_gain": 12, "prf": "PRF_6_5_MHz"}
    rng = np.random.default_rng(1)
    path = tmp_path / "multi.h5"
    with h5py.File(path, "w") as h5:
        h5["server_info"] = json.dumps({"ticks_per_second": 1000})
        h5["sessions/session_0/session_config"] = session_config([{1: (3, [PAPER_SUBSWEEP])}])
        write_entry(h5, "sessions/session_0/group_0/entry_0", paper_frames(2), [PAPER_SUBSWEEP])
        h5["sessions/session_1/session_config"] = session_config([{1: (3, [PAPER_SUBSWEEP])},
                                                                  {2: (1, [near]), 3: (2, [near, far])}])
        write_entry(h5, "sessions/session_1/group_0/entry_0", paper_frames(3), [PAPER_SUBSWEEP])
        write_entry(h5, "sessions/session_1/group_1/entry_0", 100 * rng.standard_normal((4, 1, 20)), [near], 2)
        write_entry(h5, "sessions/session_1/group_1/entry_1", 100 * rng.standard_normal((5, 2, 50)), [near, far], 3)
    with read_recording(path, session=1, group=1, entry=1) as rec:
        assert (len(rec), rec.sensor_id, rec.sweeps_per_frame, len(rec.subsweeps)) == (5, 3, 2, 2)
        assert [s.data_offset for s in rec.subsweeps] == [0, 20]
        assert rec.subsweep(1).distances_m[[0, -1]] == pytest.approx([400 * BASE_STEP_M, (400 + 29 * 24) * BASE_STEP_M])
        assert [p.shape for p in rec[4].iq] == [(2, 20), (2, 30)]
        assert rec.radar_config(1).profile == 5 and rec.radar_config(1).prf_hz == pytest.approx(6.5e6)
        assert next(rec.profiles(1)).amplitude.shape == (30,)
    with read_recording(path, session=1, group=1, entry=0) as rec:
        assert (len(rec), rec.sensor_id, rec.radar_config(0).prf_hz) == (4, 2, pytest.approx(19.5e6))
    with read_recording(path, session=0) as rec:
        assert len(rec) == 2
    for where, message in (({"session": 2}, "no session 2: the file has 2"),
                           ({"session": 1, "group": 2}, "no group 2: sessions/session_1 has 2"),
                           ({"session": 1, "group": 1, "entry": 2}, "no entry 2: sessions/session_1/group_1 has 2"),
                           ({"session": -1}, "no session -1")):
        with pytest.raises(SessionError, match=message) as info:
            read_recording(path, **where)
        assert str(path) in str(info.value)
    with read_recording(path, session=1, group=1, entry=1) as rec:
        with pytest.raises(SessionError, match=r"no subsweep 2: the entry has 2 \(0..1\)"):
            rec.subsweep(2)
    with pytest.raises(InputError):
        read_recording(path, session="1")


def test_flags_and_trust(tmp_path):
    path = write_recording(tmp_path / "flags.h5", paper_frames(5), saturated=(1,), delayed=(2,), calibration=(3, 4))
    with read_recording(path) as rec:
        frames = list(rec.frames())
    assert [f.data_saturated for f in frames] == [False, True, False, False, False]
    assert [f.frame_delayed for f in frames] == [False, False, True, False, False]
    assert [f.calibration_needed for f in frames] == [False, False, False, True, True]
    assert [f.trusted for f in frames] == [True, False, True, False, False]  # late is not wrong


def test_ticks_that_wrap_are_unwrapped(tmp_path):
    ticks = np.array([2**32 - 100, 2**32 - 50, 0, 50], dtype=np.int64)
    with read_recording(write_recording(tmp_path / "wrap.h5", paper_frames(4), ticks=ticks)) as rec:
        assert rec.time_s.tolist() == [0.0, 0.05, 0.1, 0.15]
        assert rec[2].tick == 2**32


def test_frames_read_in_blocks(tmp_path, monkeypatch):
    monkeypatch.setattr(acconeer_h5, "READ_BLOCK_FRAMES", 2)
    frames = paper_frames(5)
    with read_recording(write_recording(tmp_path / "blocks.h5", frames)) as rec:
        got = list(rec.frames(1, 4))
        assert [f.index for f in got] == [1, 2, 3]
        np.testing.assert_allclose(got[2].iq[0], frames[3], atol=0.71)
        assert rec[-5].index == 0
        with pytest.raises(IndexError):
            rec[5]


# --- broken files ------------------------------------------------------------------------------------

def test_missing_and_not_hdf5(tmp_path):
    with pytest.raises(SessionError, match="no such file") as info:
        read_recording(tmp_path / "absent.h5")
    assert str(tmp_path / "absent.h5") in str(info.value)
    with pytest.raises(SessionError, match="not a file"):
        read_recording(tmp_path)
    text = tmp_path / "notes.h5"
    text.write_text("not a recording\n")
    with pytest.raises(SessionError, match="not an HDF5 file") as info:
        read_recording(text)
    assert str(text) in str(info.value)


@pytest.mark.parametrize("fraction", [0.0, 0.05, 0.5, 0.95, 0.999])
def test_truncated_real_file(tmp_path, fraction):
    path = tmp_path / "corner.h5"
    shutil.copyfile(data_file("corner-reflector.h5"), path)
    with open(path, "r+b") as fh:
        fh.truncate(int(path.stat().st_size * fraction))
    with pytest.raises(SessionError) as info:
        read_recording(path)
    assert str(path) in str(info.value)


def test_corrupt_bytes_give_session_errors_only(tmp_path):
    """64 random bytes written over the real file at 40 places: it reads, or fails with SessionError."""
    source = data_file("corner-reflector.h5")
    size = source.stat().st_size
    rng = np.random.default_rng(7)
    failures = 0
    for offset in np.linspace(0, size - 64, 40).astype(int):
        path = tmp_path / f"corrupt-{offset}.h5"
        shutil.copyfile(source, path)
        with open(path, "r+b") as fh:
            fh.seek(offset)
            fh.write(rng.integers(0, 256, 64, dtype=np.uint8).tobytes())
        try:
            with read_recording(path) as rec:
                for frame in rec.frames():
                    pass
        except SessionError as exc:
            assert str(path) in str(exc)
            failures += 1
    assert failures > 0  # the superblock at offset 0 at least


def _rewrite(path: Path, name: str, value=None) -> None:
    with h5py.File(path, "a") as h5:
        del h5[name]
        if value is not None:
            h5[name] = value


@pytest.mark.parametrize("name, value, message", [
    ("sessions/session_0/group_0/entry_0/result/tick", None, "missing; expected one value per frame"),
    ("sessions/session_0/group_0/entry_0/result/data_saturated", np.zeros(2, bool), r"expected one value per frame, shape \(3,\)"),
    ("sessions/session_0/group_0/entry_0/result/temperature", np.array([31.0, np.nan, 31.0]),
     r"expected a finite temperature for every frame, got nan at frame 1 \(1 frame"),
    ("sessions/session_0/group_0/entry_0/result/frame", np.zeros((3, 200)), "expected complex samples"),
    ("sessions/session_0/group_0/entry_0/result/frame", np.zeros((3, 2, 200), INT16_COMPLEX), r"3 sweeps \(sweeps_per_frame\)"),
    ("sessions/session_0/group_0/entry_0/sensor_id", np.int64(4), "expected the config of sensor 4"),
    ("sessions/session_0/session_config", "{not json", "not valid JSON"),
    ("sessions/session_0/session_config", "[1, 2]", "expected a JSON object"),
    ("sessions/session_0/group_0/entry_0/metadata", json.dumps({"subsweep_data_length": [200]}), "base_step_length_m"),
    ("sessions/session_0/group_0/entry_0/metadata", json.dumps({"base_step_length_m": 0.0025, "subsweep_data_offset": [0],
                                                               "subsweep_data_length": [150]}), "num_points = 150"),
    ("server_info", json.dumps({"sensor_count": 1}), "ticks_per_second"),
    ("server_info", "x" * (MAX_JSON_BYTES + 1), "longer than the 1048576 bytes allowed"),
    ("generation", "a111", "expected an A121 recording"),
])
def test_malformed_entry(tmp_path, name, value, message):
    path = write_recording(tmp_path / "bad.h5", paper_frames(3))
    _rewrite(path, name, value)
    with pytest.raises(SessionError, match=message) as info:
        read_recording(path)
    assert str(path) in str(info.value) and name in str(info.value)


def test_wrong_layout(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as h5:
        h5["server_info"] = json.dumps({"ticks_per_second": 1000})
        h5["data"] = np.zeros(3)
    with pytest.raises(SessionError, match="expected a group 'sessions/session_0'"):
        read_recording(path)
    with h5py.File(path, "a") as h5:
        h5["sessions/session_0"] = np.zeros(3)  # a dataset where a group belongs
    with pytest.raises(SessionError, match="expected a session group"):
        read_recording(path)


def test_subsweep_without_radar_settings(tmp_path):
    bare = {"start_point": 120, "num_points": 200, "step_length": 24}
    with read_recording(write_recording(tmp_path / "bare.h5", paper_frames(2), [bare])) as rec:
        assert rec.subsweep(0).radar_config is None and rec.subsweep(0).profile is None
        assert rec.subsweep(0).distances_m[0] == pytest.approx(120 * BASE_STEP_M)
        with pytest.raises(SessionError, match="expected profile, hwaas, receiver_gain and prf"):
            next(rec.profiles(0))


def test_closed_recording(tmp_path):
    rec = read_recording(write_recording(tmp_path / "c.h5", paper_frames(2)))
    rec.close()
    with pytest.raises(SessionError, match="closed"):
        rec[0]


# --- the `glassnav radar` command --------------------------------------------------------------------

def test_cli_text_one_line_per_frame(capsys):
    path = data_file("corner-reflector.h5")
    assert acconeer_h5.run(cli([str(path)])) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert len(lines) == 113
    assert lines[0].split()[:4] == ["0", "0.000", "s", "ok"] and lines[-1].split()[:2] == ["112", "2.240"]
    assert float(lines[0].split()[4]) == pytest.approx(0.2178, abs=0.003)  # the strongest peak, m
    assert "113 frames" in err and "peaks from 0.160 m" in err


def test_cli_output_piped_into_head_is_no_error(tmp_path):
    """`glassnav radar FILE | head -1`: the reader closes the pipe early; no traceback, exit 0."""
    import subprocess
    import sys

    path = write_recording(tmp_path / "long.h5", paper_frames(2000))
    cmd = [sys.executable, "-c", "import sys; from glassnav.cli import main; sys.exit(main())", "radar", str(path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = proc.stdout.readline()
    proc.stdout.close()  # as head does after its line
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0 and first.split()[0] == b"0"
    assert "Traceback" not in err and "BrokenPipe" not in err


def test_cli_json_lines(capsys):
    path = data_file("parking_pole.h5")
    acconeer_h5.run(cli([str(path), "--json"]))
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(records) == 86 and [r["frame"] for r in records] == list(range(86))
    assert records[-1]["time_s"] == pytest.approx(14.166605)
    assert {tuple(sorted(r)) for r in records} == {("calibration_needed", "data_saturated", "frame", "frame_delayed",
                                                    "peaks", "temperature", "tick", "time_s", "trusted")}
    found = [r["peaks"][0] for r in records if r["peaks"]]
    assert found and all(1.10 < p["range_m"] < 1.80 and p["snr_db"] > 10 for p in found)


def test_cli_options(capsys):
    path = str(data_file("distance-5to200_no_cr_cancel.h5"))
    acconeer_h5.run(cli([path, "--json", "--min-range", "-0.1"]))
    first = json.loads(capsys.readouterr().out.splitlines()[0])
    assert abs(first["peaks"][0]["range_m"]) < 0.01  # the leakage, now inside the range
    acconeer_h5.run(cli([path, "--json", "--subsweep", "3", "--method", "argmax"]))
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 62 and all(len(json.loads(line)["peaks"]) == 1 for line in lines)
    with pytest.raises(SessionError, match="no subsweep 4"):
        acconeer_h5.run(cli([path, "--subsweep", "4"]))


def test_cli_flags_saturated_and_lost_frames(tmp_path, capsys):
    frames = paper_frames(4)
    frames[2] = 0  # a lost frame: all samples zero
    path = write_recording(tmp_path / "sat.h5", frames, saturated=(1,), delayed=(3,))
    acconeer_h5.run(cli([str(path)]))
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4
    assert "SATURATED" in lines[1] and "SATURATED" not in lines[0] + lines[2] + lines[3]
    assert "delayed" in lines[3] and "no data" in lines[2] and "2.00" in lines[0]
    acconeer_h5.run(cli([str(path), "--json"]))
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["data_saturated"] for r in records] == [False, True, False, False]
    assert [r["trusted"] for r in records] == [True, False, True, True]
    assert records[2]["peaks"] == [] and "all samples are zero" in records[2]["error"]


def test_glassnav_radar_command(capsys, tmp_path):
    from glassnav.cli import main

    assert main(["radar", str(data_file("parking_pole.h5")), "--json"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 86 and all(isinstance(json.loads(line), dict) for line in lines)
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    assert main(["radar", str(bad)]) == 2  # a clear error, no traceback
    assert str(bad) in capsys.readouterr().err
