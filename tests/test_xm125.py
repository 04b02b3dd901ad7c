"""The live XM125 through acconeer-exptool, run against the client's own mock (``Client.open(mock=True)``:
(3, 200) frames of the paper's configuration, one target at 0.5 m of amplitude 10000, noise sigma 20)."""

from __future__ import annotations

import json
import logging
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from glassnav.config import PeakConfig, RadarConfig
from glassnav.errors import ConfigError, GlassnavError, InputError, MissingExtraError
from glassnav.radar import find_peaks, make_profile
from glassnav.sensors import xm125
from glassnav.sensors.xm125 import PAPER_CONFIG_PATH, SensorError, XM125Radar, list_ports, load_session_config


@pytest.fixture
def a121():
    pytest.importorskip("acconeer.exptool")
    from acconeer.exptool import a121

    return a121


@pytest.fixture
def mock_radar(a121):
    with XM125Radar(mock=True, reconnect_delay_s=0.0) as radar:
        yield radar


def test_paper_json_round_trips(a121):
    text = PAPER_CONFIG_PATH.read_text()
    config = a121.SessionConfig.from_json(text)
    assert a121.SessionConfig.from_json(config.to_json()) == config
    expected = a121.SessionConfig(
        a121.SensorConfig(start_point=120, num_points=200, step_length=24, sweeps_per_frame=3, hwaas=64,
                          receiver_gain=13, profile=a121.Profile.PROFILE_4, prf=a121.PRF.PRF_8_7_MHz),
        update_rate=20.0)
    assert config == expected
    assert load_session_config() == expected


def test_mock_frames(mock_radar):
    frames = [mock_radar.read() for _ in range(4)]
    assert [f.index for f in frames] == [0, 1, 2, 3] and mock_radar.frames_read == 4
    for f in frames:
        assert f.iq.shape == (3, 200) and f.iq.dtype == np.complex64
        assert not (f.data_saturated or f.frame_delayed or f.calibration_needed) and f.trusted
        assert isinstance(f.temperature, int)
        assert f.sensor_time_s == pytest.approx(f.tick / 1e6)  # the mock counts microseconds
    assert all(b.tick > a.tick and b.stamp_ns >= a.stamp_ns for a, b in zip(frames, frames[1:]))


def test_radar_config_matches_json(mock_radar):
    sensor = json.loads(PAPER_CONFIG_PATH.read_text())["groups"][0]["1"]
    sub = sensor["subsweeps"][0]
    config = mock_radar.radar_config
    assert config == RadarConfig(start_point=sub["start_point"], num_points=sub["num_points"],
                                 step_length=sub["step_length"], base_step_length_m=0.0025, profile=4,
                                 sweeps_per_frame=sensor["sweeps_per_frame"], hwaas=sub["hwaas"],
                                 receiver_gain=sub["receiver_gain"], prf_hz=8.7e6)
    # The mock reports 2.5 mm exactly (the real sensor 2.50227 mm): 0.30 .. 12.24 m in 6 cm bins.
    assert config.distances_m()[[0, -1]] == pytest.approx([0.30, 12.24])


def test_mock_target_at_half_a_metre(mock_radar):
    # The mock's target is at 500 mm, between bins 3 (0.48 m) and 4 (0.54 m); its envelope is the
    # PROFILE_4 Gaussian that find_peaks's log-parabola fits exactly, and the SNR is ~56 dB, so the
    # range comes back within 1 mm (measured: 0.49998 m, sd 0.16 mm). The mock has no leakage worth
    # the name at 0.30 m (2000 * exp(-7) = 2), so peaks are sought from the first point.
    config = mock_radar.radar_config
    peaks = PeakConfig(min_range_m=float(config.distances_m()[0]))
    for _ in range(3):
        detection = find_peaks(make_profile(mock_radar.read().iq, config), peaks, config)
        assert len(detection.peaks) == 1
        assert detection.range_m == pytest.approx(0.5, abs=0.001)
        assert detection.peaks[0].amplitude == pytest.approx(10000, rel=0.02)


def test_saturated_frame_is_flagged(mock_radar, monkeypatch, caplog):
    import attrs

    client = mock_radar._client
    real_get_next = client.get_next
    monkeypatch.setattr(client, "get_next", lambda: attrs.evolve(real_get_next(), data_saturated=True))
    with caplog.at_level(logging.WARNING, logger="glassnav"):
        first, second = mock_radar.read(), mock_radar.read()
    assert first.data_saturated and second.data_saturated and not first.trusted
    assert sum("saturated" in r.getMessage() for r in caplog.records) == 1  # once, not every frame


def test_reconnects_when_the_client_raises(mock_radar, monkeypatch, caplog):
    def lost():
        raise OSError("read failed: device reports readiness to read but returned no data")

    monkeypatch.setattr(mock_radar._client, "get_next", lost)
    with caplog.at_level(logging.WARNING, logger="glassnav"):
        frame = mock_radar.read()
    assert frame.iq.shape == (3, 200) and mock_radar.reconnects == 1
    messages = [r.getMessage() for r in caplog.records]
    assert any("XM125 on mock: connection lost (OSError: read failed" in m and "attempt 1 of 3" in m for m in messages)
    assert any("reconnected" in m for m in messages)
    assert mock_radar.read().index == 1  # the new client streams on


def test_gives_up_after_bounded_reconnects(a121, monkeypatch, caplog):
    real_open = a121.Client.open
    opened = []

    def open_client(**kwargs):
        opened.append(kwargs)
        if len(opened) > 1:
            raise OSError(2, "could not open port /dev/ttyUSB-glassnav-test: No such file or directory")
        return real_open(mock=True)  # the first connection works

    monkeypatch.setattr(a121.Client, "open", open_client)
    radar = XM125Radar(serial_port="/dev/ttyUSB-glassnav-test", max_reconnects=2, reconnect_delay_s=0.0)
    assert opened == [{"serial_port": "/dev/ttyUSB-glassnav-test", "usb_device": None, "mock": None}]
    radar.read()

    def unplugged():
        raise a121.ClientError("link lost")

    monkeypatch.setattr(radar._client, "get_next", unplugged)
    with caplog.at_level(logging.WARNING, logger="glassnav"), pytest.raises(SensorError) as info:
        radar.read()
    message = str(info.value)
    assert "XM125 on /dev/ttyUSB-glassnav-test" in message and "2 reconnect attempt(s) failed" in message
    assert "the port has vanished" in message  # /dev/ttyUSB-glassnav-test does not exist here
    assert isinstance(info.value, GlassnavError) and len(opened) == 3
    assert sum("reconnecting" in r.getMessage() for r in caplog.records) == 2
    with pytest.raises(SensorError, match="closed"):
        radar.read()


def test_cannot_connect_names_the_port(a121, monkeypatch):
    def refuse(**kwargs):
        raise a121.ClientError("no exploration server answered")

    monkeypatch.setattr(a121.Client, "open", refuse)
    with pytest.raises(SensorError, match="XM125 on COM9: cannot connect .*no exploration server"):
        XM125Radar(serial_port="COM9")


def test_connection_choice_and_arguments(a121):
    with pytest.raises(InputError, match="choose one of serial_port, usb_device and mock"):
        XM125Radar(serial_port="/dev/ttyUSB0", mock=True)
    with pytest.raises(InputError, match="max_reconnects"):
        XM125Radar(mock=True, max_reconnects=-1)


def test_bad_config_files(a121, tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        XM125Radar(config_path=tmp_path / "absent.json", mock=True)
    broken = tmp_path / "broken.json"
    broken.write_text('{"groups": [')
    with pytest.raises(ConfigError, match=f"{broken}: not a valid a121.SessionConfig JSON"):
        XM125Radar(config_path=broken, mock=True)
    two = json.loads(PAPER_CONFIG_PATH.read_text())
    two["groups"][0]["1"]["subsweeps"] *= 2
    path = tmp_path / "two.json"
    path.write_text(json.dumps(two))
    with pytest.raises(ConfigError, match="one subsweep"):
        XM125Radar(config_path=path, mock=True)


def test_other_config_file(a121, tmp_path):
    config = json.loads(PAPER_CONFIG_PATH.read_text())
    config["groups"][0]["1"]["subsweeps"][0].update(start_point=80, num_points=40, profile="PROFILE_2")
    path = tmp_path / "short.json"
    path.write_text(json.dumps(config))
    with XM125Radar(config_path=path, mock=True) as radar:
        assert (radar.radar_config.start_point, radar.radar_config.profile) == (80, 2)
        assert radar.read().iq.shape == (3, 40)


def test_recalibrate_and_close(mock_radar):
    mock_radar.read()
    mock_radar.recalibrate()
    assert mock_radar.read().iq.shape == (3, 200)
    mock_radar.close()
    mock_radar.close()
    with pytest.raises(SensorError, match="XM125 on mock: the radar is closed"):
        mock_radar.read()


def test_missing_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "acconeer.exptool", None)
    monkeypatch.setitem(sys.modules, "acconeer.exptool.a121", None)
    with pytest.raises(MissingExtraError, match=r"glassnav\[xm125\]"):
        XM125Radar(mock=True)


def test_list_ports(monkeypatch):
    from serial.tools import list_ports as serial_list_ports

    fake = [SimpleNamespace(device="/dev/ttyUSB1", description="XM125", serial_number="A1", vid=0x10C4, pid=0xEA70),
            SimpleNamespace(device="/dev/ttyS0", description=None, serial_number=None, vid=None, pid=None)]
    monkeypatch.setattr(serial_list_ports, "comports", lambda: fake)
    ports = list_ports()
    assert [p.device for p in ports] == ["/dev/ttyS0", "/dev/ttyUSB1"]
    assert ports[1] == xm125.SerialPortInfo("/dev/ttyUSB1", "XM125", "A1", 0x10C4, 0xEA70)
    assert ports[0].description == ""
