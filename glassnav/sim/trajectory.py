"""Poses along a scene's trajectory: waypoints driven at a constant speed, sampled at the frame rate."""

from __future__ import annotations

import math

import numpy as np

from glassnav.sim.scene import MAX_YAW_RATE_DEG_S, Trajectory, yaw_steps_rad

__all__ = ["MAX_YAW_RATE_DEG_S", "sample"]


def sample(trajectory: Trajectory) -> np.ndarray:
    """(N, 3) poses x m, y m, yaw rad at 1 / rate_hz intervals from the first waypoint, the last
    one at the last whole interval: up to one interval short of the last waypoint, as a recording
    that stops on its last frame.

    Each segment takes as long as its length at ``speed_m_s`` or its heading change at
    MAX_YAW_RATE_DEG_S, whichever is longer (``Trajectory.segment_durations_s``); position and yaw
    are interpolated linearly in time (yaw along the shorter way round).
    """
    w = np.asarray(trajectory.waypoints, dtype=np.float64)
    xy, yaw = w[:, :2], np.radians(w[:, 2])
    dyaw = yaw_steps_rad(trajectory)
    duration = trajectory.segment_durations_s()
    ends = np.concatenate([[0.0], np.cumsum(duration)])
    times = np.arange(0.0, ends[-1] + 1e-9, 1.0 / trajectory.rate_hz)
    seg = np.clip(np.searchsorted(ends, times, side="right") - 1, 0, len(duration) - 1)
    frac = np.where(duration[seg] > 0, (times - ends[seg]) / np.maximum(duration[seg], 1e-12), 1.0)
    frac = np.clip(frac, 0.0, 1.0)[:, None]
    pos = xy[seg] + frac * (xy[seg + 1] - xy[seg])
    heading = yaw[seg] + frac[:, 0] * dyaw[seg]
    heading = (heading + math.pi) % (2 * math.pi) - math.pi
    return np.column_stack([pos, heading])
