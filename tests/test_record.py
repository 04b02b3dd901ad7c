import csv
import json
import os
import signal
from types import SimpleNamespace

import numpy as np
import pytest

from glassnav.config import CameraConfig, RadarConfig
from glassnav.errors import GlassnavError
from glassnav.record import record
from glassnav.session import Session

W, H = 64, 48


class FakeCamera:
    """Frames every 33 ms whose pixels encode their number; ``on_frame(n)`` runs before frame n."""

    def __init__(self, count=10, on_frame=None):
        self.camera_config = CameraConfig().scaled_to(W, H)
        self.count, self.n, self.on_frame = count, 0, on_frame

    def read(self):
        if self.n >= self.count:
            return None
        if self.on_frame:
            self.on_frame(self.n)
        n, self.n = self.n, self.n + 1
        rgb = np.full((H, W, 3), n, np.uint8)
        depth = np.full((H, W), 1000 + n, np.uint16)
        return SimpleNamespace(stamp_ns=n * 33_000_000, rgb=rgb, depth=depth)

    def close(self):
        pass


class FakeRadar:
    """Frames stamped with the host time of arrival, as XM125Radar does; every third saturated."""

    def __init__(self, camera):
        self.radar_config, self.camera, self.n = RadarConfig(), camera, 0

    def read(self):
        import time

        time.sleep(0.002)
        self.n += 1
        iq = np.full((3, self.radar_config.num_points), self.n, np.complex64)
        return SimpleNamespace(stamp_ns=time.time_ns(), iq=iq,
                               data_saturated=self.n % 3 == 0, frame_delayed=False, calibration_needed=False,
                               temperature=25)

    def close(self):
        pass


def _wait_for_radar(camera):
    """Hold the first frame until the radar thread has delivered one."""
    import time

    def hook(n):
        if n == 0:
            time.sleep(0.05)
        camera.hook_calls = n

    return hook


def test_records_every_frame_complete_with_radar_flags(tmp_path):
    camera = FakeCamera(count=8)
    camera.on_frame = _wait_for_radar(camera)
    summary = record(tmp_path / "rec", camera, FakeRadar(camera), max_radar_age_ms=1000)
    assert summary.stopped_by == "end of input"
    assert summary.camera_frames == 8 and summary.frames + summary.no_radar == 8 and summary.frames >= 7
    session = Session.open(tmp_path / "rec")
    assert len(session) == summary.frames
    for i in range(len(session)):
        frame = session[i]
        n = int(frame.rgb[0, 0, 0])
        assert frame.depth[0, 0] == 1000 + n and frame.stamp_ns == n * 33_000_000
        assert frame.radar.shape == (3, RadarConfig().num_points)
    with open(tmp_path / "rec" / "radar_flags.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["index"]) for r in rows] == list(range(summary.frames))
    assert all(r["trusted"] == str(1 - int(r["data_saturated"])) for r in rows)
    saved = json.loads((tmp_path / "rec" / "record.json").read_text())
    assert saved["frames"] == summary.frames and saved["radar_frames"] >= 1


def test_sigint_stops_between_frames_and_keeps_every_written_frame(tmp_path):
    def interrupt(n):
        if n == 0:
            import time

            time.sleep(0.05)
        if n == 5:  # a Ctrl-C while the camera is delivering frame 5
            os.kill(os.getpid(), signal.SIGINT)

    camera = FakeCamera(count=50, on_frame=interrupt)
    previous = signal.getsignal(signal.SIGINT)
    summary = record(tmp_path / "rec", camera, FakeRadar(camera), max_radar_age_ms=1000)
    assert signal.getsignal(signal.SIGINT) is previous  # handlers restored
    assert summary.stopped_by == "signal"
    session = Session.open(tmp_path / "rec")
    assert len(session) == summary.frames and 4 <= summary.frames <= 6
    for i in range(len(session)):  # every listed frame reads back whole
        assert session[i].rgb.shape == (H, W, 3)
    assert sorted(p.name for p in (tmp_path / "rec" / "rgb").iterdir()) == [f"{i:06d}.png" for i in range(len(session))]


def test_stale_radar_drops_the_camera_frame_and_counts_it(tmp_path):
    camera = FakeCamera(count=4)
    radar = FakeRadar(camera)
    radar.read_original = radar.read

    def old_frame():
        frame = radar.read_original()
        frame.stamp_ns -= 10_000_000_000  # 10 s old
        return frame

    radar.read = old_frame
    camera.on_frame = _wait_for_radar(camera)
    summary = record(tmp_path / "rec", camera, radar, max_radar_age_ms=100)
    assert summary.frames == 0 and summary.no_radar == 4


def test_refuses_a_folder_that_holds_a_recording(tmp_path):
    camera = FakeCamera(count=2)
    camera.on_frame = _wait_for_radar(camera)
    record(tmp_path / "rec", camera, FakeRadar(camera), max_radar_age_ms=1000)
    camera2 = FakeCamera(count=2)
    with pytest.raises(GlassnavError, match="already holds a recording"):
        record(tmp_path / "rec", camera2, FakeRadar(camera2))


def test_max_frames(tmp_path):
    camera = FakeCamera(count=20)
    camera.on_frame = _wait_for_radar(camera)
    summary = record(tmp_path / "rec", camera, FakeRadar(camera), max_frames=3, max_radar_age_ms=1000)
    assert summary.frames == 3 and summary.stopped_by == "frames"


def test_glassnav_record_from_a_realsense_recording_and_the_mock_xm125(tmp_path, capsys):
    """The real clients end to end: the SDK's software-device recording played back as the camera, the
    acconeer-exptool mock as the radar, through `glassnav record`."""
    pytest.importorskip("pyrealsense2", reason="needs the realsense extra")
    pytest.importorskip("acconeer.exptool", reason="needs the xm125 extra")
    from glassnav.cli import main
    from tests.test_realsense import colour_pattern, depth_pattern
    from tests.test_realsense import record as record_db3

    db3 = record_db3(tmp_path / "cam.db3", [colour_pattern(k) for k in range(6)], [depth_pattern(k) for k in range(6)])
    out = tmp_path / "rec"
    # The mock radar runs at 20 Hz while playback is as fast as it can read: allow a generous age.
    assert main(["record", str(out), "--radar-mock", "--camera-playback", str(db3), "--size", "32x24",
                 "--max-radar-age-ms", "2000"]) == 0
    session = Session.open(out)
    summary = json.loads((out / "record.json").read_text())
    assert summary["stopped_by"] == "end of input" and summary["camera_frames"] == 6
    assert len(session) == summary["frames"] >= 1
    frame = session[0]
    assert frame.rgb.shape == (24, 32, 3) and frame.radar.shape == (3, 200)
    assert session.radar.start_point == 120 and session.radar.step_length == 24  # the paper's configuration
    assert session.camera.width == 32 and session.camera.fx == 30.0  # from the recording
    assert "frames written" in capsys.readouterr().out


class SlowStartRadar(FakeRadar):
    """A radar whose first frame takes ``first_s`` (start-up, calibration)."""

    def __init__(self, camera, first_s: float):
        super().__init__(camera)
        self.first_s = first_s

    def read(self):
        import time

        if self.n == 0:
            time.sleep(self.first_s)
        return super().read()


def test_a_slow_radar_start_costs_no_camera_frames(tmp_path):
    camera = FakeCamera(count=3)  # a short playback, read as fast as it goes
    summary = record(tmp_path / "rec", camera, SlowStartRadar(camera, 0.3), max_radar_age_ms=1000)
    assert summary.camera_frames == 3 and summary.frames == 3 and summary.no_radar == 0


def test_a_radar_that_never_delivers_is_a_clear_error(tmp_path):
    camera = FakeCamera(count=3)
    with pytest.raises(GlassnavError, match=r"radar: no frame within 0.1 s"):
        record(tmp_path / "rec", camera, SlowStartRadar(camera, 0.6), radar_start_timeout_s=0.1)
    assert camera.n == 0  # the camera was never read


class StampedCamera(FakeCamera):
    """FakeCamera with the given stamps (ms), in the order given."""

    def __init__(self, stamps_ms):
        super().__init__(count=len(stamps_ms))
        self.stamps_ms = stamps_ms

    def read(self):
        frame = super().read()
        if frame is not None:
            frame.stamp_ns = self.stamps_ms[self.n - 1] * 1_000_000
        return frame


def test_frames_not_after_the_last_are_dropped_and_counted(tmp_path):
    camera = StampedCamera([0, 33, 66, 66, 99, 50, 132])
    camera.on_frame = _wait_for_radar(camera)
    summary = record(tmp_path / "rec", camera, FakeRadar(camera), max_radar_age_ms=1000)
    assert summary.frames == 5 and summary.out_of_order == 2
    frames = list(Session.open(tmp_path / "rec").frames())
    assert [f.stamp_ns // 1_000_000 for f in frames] == [0, 33, 66, 99, 132]  # every one readable


def test_an_error_mid_recording_keeps_the_frames_and_says_why(tmp_path):
    def fail(n):
        if n == 0:
            import time

            time.sleep(0.05)
        if n == 4:
            raise GlassnavError("camera unplugged")

    camera = FakeCamera(count=10, on_frame=fail)
    with pytest.raises(GlassnavError, match="camera unplugged"):
        record(tmp_path / "rec", camera, FakeRadar(camera), max_radar_age_ms=1000)
    summary = json.loads((tmp_path / "rec" / "record.json").read_text())
    assert summary["stopped_by"] == "error: camera unplugged" and summary["frames"] == 4
    assert len(list(Session.open(tmp_path / "rec").frames())) == 4


def test_a_folder_that_cannot_be_made_is_named_and_gets_no_record_json(tmp_path):
    (tmp_path / "afile").write_text("a file")
    camera = FakeCamera(count=2)
    with pytest.raises(GlassnavError, match="afile/rec: cannot create the session folder"):
        record(tmp_path / "afile" / "rec", camera, FakeRadar(camera))
    held = tmp_path / "held"
    record(held, camera := FakeCamera(count=2, on_frame=_wait_for_radar(FakeCamera())), FakeRadar(camera),
           max_radar_age_ms=1000)
    before = (held / "record.json").read_bytes()
    with pytest.raises(GlassnavError, match="already holds a recording"):
        record(held, FakeCamera(count=2), FakeRadar(camera))
    assert (held / "record.json").read_bytes() == before  # the refused run writes nothing
