"""Live sensors and their own recording formats: the XM125 radar (acconeer-exptool), Acconeer .h5
recordings, the RealSense camera (pyrealsense2). Optional dependencies are imported only when used."""


class RadarFlags:
    """Mixin of A121 frames with ``data_saturated`` and ``calibration_needed``: ``trusted`` is False
    when the data are saturated or the sensor asked for a new calibration; a delayed frame is late,
    not wrong."""

    @property
    def trusted(self) -> bool:
        return radar_trusted(self)


def radar_trusted(frame) -> bool:
    """``frame.trusted`` for any object with the A121 flags (missing flags count as not raised)."""
    return not (getattr(frame, "data_saturated", False) or getattr(frame, "calibration_needed", False))
