"""Glass-pane tracking over frames: RANSAC plane measurements in, Kalman-filtered pane tracks out.

Per-frame glass masks flicker, so a pane seen in one frame may be missing in the next. Each pane is
tracked as a vertical plane with one filterpy ``ExtendedKalmanFilter``, so a frame that misses it no
longer erodes it; only M frames in which it should have been seen but was not delete it, and the
radar, which sees through an opened door, releases it.

Frames: world, z up (REP 103). A vertical pane is a line on the floor plane: horizontal unit normal
n(theta) = (cos theta, sin theta), offset d with n . x = d on the pane, direction along the pane
t(theta) = (-sin theta, cos theta), extent s in [s0, s1] along t and z in [z0, z1].
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from glassnav.config import TrackerConfig


@dataclass(frozen=True)
class PlaneMeasurement:
    """One vertical pane seen in one frame (world frame).

    theta_rad: yaw of the horizontal unit normal, pointing towards the sensor. d_m: n . x = d on the
    pane. s0_m, s1_m: extent along t = (-sin theta, cos theta). z0_m, z1_m: height extent.
    covariance: (2, 2) of (theta rad, d m). inliers: glass points on the pane.
    """

    theta_rad: float
    d_m: float
    s0_m: float
    s1_m: float
    z0_m: float
    z1_m: float
    covariance: np.ndarray
    inliers: int

    @property
    def z(self) -> np.ndarray:
        return np.array([self.theta_rad, self.d_m])

    def flipped(self) -> "PlaneMeasurement":
        """The same pane with the opposite normal: (theta + pi, -d), s reversed."""
        J = np.diag([1.0, -1.0])
        return PlaneMeasurement(wrap(self.theta_rad + math.pi), -self.d_m, -self.s1_m, -self.s0_m,
                                self.z0_m, self.z1_m, J @ self.covariance @ J, self.inliers)


@dataclass(frozen=True)
class View:
    """Where the camera looked this frame: world x, y (m), yaw (rad), horizontal fov (rad), range (m)."""

    sensor_xy: tuple[float, float]
    yaw: float
    hfov_rad: float
    max_range_m: float


def wrap(angle):
    """Angle(s) in radians -> [-pi, pi)."""
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def normal(theta: float) -> np.ndarray:
    return np.array([math.cos(theta), math.sin(theta)])


def direction(theta: float) -> np.ndarray:
    return np.array([-math.sin(theta), math.cos(theta)])


# ---- per-frame measurement ------------------------------------------------------------------------
def measure_planes(points_world: np.ndarray, sensor_xy, config: TrackerConfig | None = None,
                   frame_points_world: np.ndarray | None = None) -> list[PlaneMeasurement]:
    """Fit up to ``config.max_planes`` vertical panes to glass points.

    points_world: (N, 3) glass points, world frame, m. sensor_xy: (2,) sensor position, fixes the
    normal's sign. frame_points_world: optional (F, 3) points of the panes' frames (real depth) that
    help the fit but count neither as inliers nor towards the extent. Each pane: open3d RANSAC in 3D,
    normal projected to horizontal, then a total-least-squares line refit on the inliers' (x, y).
    """
    import open3d as o3d

    cfg = config or TrackerConfig()
    glass = np.asarray(points_world, np.float64).reshape(-1, 3)
    frame = np.zeros((0, 3)) if frame_points_world is None else np.asarray(frame_points_world, np.float64)
    pts = np.concatenate([glass, frame.reshape(-1, 3)])
    is_glass = np.arange(len(pts)) < len(glass)
    sensor_xy = np.asarray(sensor_xy, np.float64)[:2]
    if cfg.seed is not None:
        o3d.utility.random.seed(cfg.seed)
    out: list[PlaneMeasurement] = []
    for _ in range(2 * cfg.max_planes):  # tilted fits use up attempts too
        if len(out) >= cfg.max_planes or is_glass.sum() < cfg.min_inliers:
            break
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        model, idx = cloud.segment_plane(cfg.ransac_threshold_m, 3, cfg.ransac_iterations)
        idx = np.asarray(idx, np.int64)
        keep = np.ones(len(pts), bool)
        keep[idx] = False
        n3 = np.asarray(model[:3], np.float64)
        if np.hypot(n3[0], n3[1]) >= math.cos(math.radians(cfg.max_tilt_deg)) * np.linalg.norm(n3):
            theta = math.atan2(n3[1], n3[0])
            # Refit as a line in (x, y), twice: RANSAC's 3D inliers of a tilted plane are not the pane's.
            inl = idx
            for _ in range(2):
                if len(inl) < 2:  # the refit lost its inliers: no line
                    break
                theta, d = _line_through(pts[inl, :2], theta)
                dist = np.abs(pts[:, :2] @ normal(theta) - d)
                inl = np.flatnonzero(dist <= cfg.ransac_threshold_m)
            if len(inl) >= 2:
                keep = dist > cfg.ransac_threshold_m
                meas = _measurement(pts[inl], is_glass[inl], theta, sensor_xy, cfg)
                if meas is not None:
                    out.append(meas)
        if keep.all():
            break
        pts, is_glass = pts[keep], is_glass[keep]
    return out


def _near(geometry: np.ndarray, xy: tuple[float, float], within_m: float) -> np.ndarray:
    """(N,) bool: each pane segment ((N, 4) theta, d, s0, s1) comes within ``within_m`` of ``xy``."""
    if not len(geometry):
        return np.zeros(0, bool)
    theta, d, s0, s1 = geometry.T
    n = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    along = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    p = np.asarray(xy, np.float64)
    s = np.clip(along @ p, s0, s1)  # the nearest point of each segment, along its line
    nearest = d[:, None] * n + s[:, None] * along
    return np.hypot(*(nearest - p).T) <= within_m


def _line_through(xy: np.ndarray, theta_hint: float) -> tuple[float, float]:
    """Total least squares line n . x = d through (K, 2) points; normal chosen near theta_hint."""
    c = xy.mean(axis=0)
    dx, dy = (xy - c).T
    sxx, syy, sxy = float(dx @ dx), float(dy @ dy), float(dx @ dy)
    # The scatter matrix's major axis (the line's direction) is at 0.5 atan2(2 sxy, sxx - syy);
    # the normal is perpendicular to it (the smallest eigenvalue, closed form for 2 x 2).
    along = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    n = np.array([-math.sin(along), math.cos(along)])
    if n @ normal(theta_hint) < 0:
        n = -n
    return math.atan2(n[1], n[0]), float(n @ c)


def _measurement(pts: np.ndarray, is_glass: np.ndarray, theta: float, sensor_xy: np.ndarray,
                 cfg: TrackerConfig) -> PlaneMeasurement | None:
    if is_glass.sum() < cfg.min_inliers or len(pts) < 3:
        return None
    xy = pts[:, :2]
    n = normal(theta)
    d = float(xy.mean(axis=0) @ n)
    if sensor_xy @ n < d:  # make the normal point towards the sensor
        theta, d = float(wrap(theta + math.pi)), -d
        n = -n
    t = direction(theta)
    s = xy @ t
    k = len(pts)
    r = xy @ n - d
    sigma2 = max(cfg.covariance_scale * float(r @ r) / max(k - 2, 1), cfg.min_sigma_m ** 2)
    # Pivot at the centroid: the offset there and the angle are independent; d = n . c + e couples in.
    s_c = float(s.mean())
    spread = max(float(((s - s_c) ** 2).sum()), 1e-6)
    var_theta = sigma2 / spread
    var_e = max(sigma2 / k, cfg.min_offset_sigma_m ** 2)
    cov = np.array([[var_theta, s_c * var_theta], [s_c * var_theta, var_e + s_c ** 2 * var_theta]])
    g = pts[is_glass]
    sg = g[:, :2] @ t
    return PlaneMeasurement(float(theta), d, float(sg.min()), float(sg.max()), float(g[:, 2].min()),
                            float(g[:, 2].max()), cov, int(is_glass.sum()))


# ---- tracks ---------------------------------------------------------------------------------------
@dataclass
class Track:
    """One pane over time. State [theta rad, d m] in the filter; extent kept beside it.

    extent: [s0, s1, z0, z1] m, the running min/max of the inliers' projections on the track's line;
    it only grows (a pane that shrank is a pane that was deleted and found again).
    status: "tentative", "confirmed", "deleted" or "released" (the radar saw past it).
    """

    id: int
    kf: ExtendedKalmanFilter
    extent: np.ndarray
    status: str = "tentative"
    hits: int = 1
    misses: int = 0  # consecutive, counted only while the pane should have been seen
    radar_past: int = 0  # consecutive frames the radar saw past the pane
    past_feet_s: list = field(default_factory=list)  # where along the line (m) it did, those frames
    radar_hits: int = 0
    last_hit_frame: int = 0  # the tracker's frame count at the last camera hit

    @property
    def state(self) -> np.ndarray:
        return self.kf.x[:, 0].copy()

    @property
    def covariance(self) -> np.ndarray:
        return self.kf.P.copy()

    @property
    def theta_rad(self) -> float:
        return float(self.kf.x[0, 0])

    @property
    def d_m(self) -> float:
        return float(self.kf.x[1, 0])

    def segment_xy(self, span_s: tuple[float, float] | None = None) -> tuple[tuple[float, float], tuple[float, float]]:
        """The pane's ends on the floor plane, world x, y in m (or those of ``span_s`` along its line)."""
        foot = self.d_m * normal(self.theta_rad)
        t = direction(self.theta_rad)
        s0, s1 = span_s if span_s is not None else (self.extent[0], self.extent[1])
        a, b = foot + s0 * t, foot + s1 * t
        return (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))

    def released_span_s(self, margin_m: float) -> tuple[float, float]:
        """The stretch of the line (s0, s1, m) where the radar saw past the pane, widened by
        ``margin_m`` and kept within the extent: what a release may forget. A smooth pane answers only
        at the radar's specular point, so that is where the evidence is; the rest of the extent (which
        a mask spilling past the pane can stretch) is left to the grid's own per-cell release."""
        feet = self.past_feet_s or [0.5 * (self.extent[0] + self.extent[1])]
        return max(self.extent[0], min(feet) - margin_m), min(self.extent[1], max(feet) + margin_m)

    def quad_world(self) -> np.ndarray:
        """(4, 3) corners, world frame, m: bottom-start, bottom-end, top-end, top-start."""
        (x0, y0), (x1, y1) = self.segment_xy()
        z0, z1 = self.extent[2], self.extent[3]
        return np.array([[x0, y0, z0], [x1, y1, z0], [x1, y1, z1], [x0, y0, z1]])


class GlassPlaneTracker:
    """Tracks vertical glass panes: call :meth:`update` once per frame with that frame's measurements.

    The state is [theta, d]: a vertical pane is a line on the floor plane, which has two degrees of
    freedom, and n . x = d is linear in d and smooth in theta, so the camera measurement is the state
    itself (H = I) and the radar's perpendicular range is a smooth function of it. Extent is not in the
    filter: it is not Gaussian (the camera sees random parts of the pane) and only ever grows.
    The model is constant state with small process noise: panes do not move.
    """

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()
        self.tracks: list[Track] = []
        self.removed: list[Track] = []  # tracks deleted or released by the last update
        self._next_id = 0
        self.frame = 0  # updates so far
        # Per track, aligned with self.tracks and kept up to date by update(), so a frame costs what the
        # panes within its reach cost, not every pane of a long session: (N, 4) theta, d, s0, s1 and
        # (N,) tentative. None: rebuilt from self.tracks when next needed (after restore).
        self._geometry: np.ndarray | None = None
        self._tentative: np.ndarray | None = None
        self._arrays_of: list | None = None  # the list they were built for

    def state(self) -> dict:
        """The live tracks as plain data (JSON-able) for a checkpoint."""
        return {"next_id": self._next_id, "frame": self.frame,
                "tracks": [{"id": t.id, "last_hit_frame": t.last_hit_frame, "x": t.kf.x[:, 0].tolist(), "P": t.kf.P.tolist(), "extent": t.extent.tolist(),
                            "status": t.status, "hits": t.hits, "misses": t.misses, "radar_past": t.radar_past,
                            "past_feet_s": list(t.past_feet_s),
                            "radar_hits": t.radar_hits} for t in self.tracks]}

    def restore(self, state: dict) -> None:
        """Replace the tracks with those of :meth:`state`."""
        tracks = []
        for t in state["tracks"]:
            kf = ExtendedKalmanFilter(dim_x=2, dim_z=2)
            kf.x = np.array(t["x"], np.float64).reshape(2, 1)
            kf.P = np.array(t["P"], np.float64).reshape(2, 2)
            tracks.append(Track(int(t["id"]), kf, np.array(t["extent"], np.float64), status=t["status"],
                                hits=int(t["hits"]), misses=int(t["misses"]), radar_past=int(t["radar_past"]),
                                past_feet_s=[float(v) for v in t.get("past_feet_s", [])],
                                radar_hits=int(t["radar_hits"]), last_hit_frame=int(t.get("last_hit_frame", 0))))
        self.tracks, self.removed, self._next_id = tracks, [], int(state["next_id"])
        self.frame, self._geometry, self._tentative = int(state.get("frame", 0)), None, None

    def confirmed(self, near_xy: tuple[float, float] | None = None, within_m: float | None = None) -> list[Track]:
        """Confirmed tracks; with ``near_xy`` only those whose pane comes within ``within_m`` of it."""
        if near_xy is None or within_m is None:
            return [t for t in self.tracks if t.status == "confirmed"]
        near = np.flatnonzero(_near(self._geometry_of_tracks(), near_xy, within_m))
        return [t for t in (self.tracks[i] for i in near) if t.status == "confirmed"]

    def _geometry_of_tracks(self) -> np.ndarray:
        """(N, 4) theta, d, s0, s1 of every track; rebuilt when ``self.tracks`` was replaced (assign a
        new list to change the tracks from outside: the arrays do not follow a list changed in place)."""
        if self._geometry is None or self._arrays_of is not self.tracks or len(self._geometry) != len(self.tracks):
            self._geometry = np.array([_geometry_row(t) for t in self.tracks], np.float64).reshape(-1, 4)
            self._tentative = np.array([t.status == "tentative" for t in self.tracks], bool)
            self._arrays_of = self.tracks
        return self._geometry

    def update(self, measurements: list[PlaneMeasurement], view: View | None = None,
               radar=None, coarse_edges: bool = False) -> list[Track]:
        """Predict, associate, update, then apply the radar; returns the live tracks.

        view: where the camera looked (None: unknown, no misses counted). radar: a RadarBeam-like
        (origin_m (3,), boresight (3,), ranges_m) in the world frame, or None. coarse_edges: the
        measurements come from the radar prior, whose mask spills past a pane's edges by up to the
        beam's footprint; the radar's evidence then counts only that far inside a track's extent.
        """
        cfg = self.config
        q = np.diag([cfg.process_sigma_theta_rad ** 2, cfg.process_sigma_d_m ** 2])
        # Only panes within reach of this frame's view take part (predict, associate, misses, radar),
        # so the per-frame cost follows the panes nearby, not every pane of a long session. A pane
        # out of reach does not move (it is static), it only waits.
        self.frame += 1
        geometry = self._geometry_of_tracks()
        if view is None:
            near = np.arange(len(self.tracks))
        else:
            near = np.flatnonzero(_near(geometry, view.sensor_xy, view.max_range_m + cfg.max_extent_gap_m))
        active = [self.tracks[i] for i in near]
        for tr in active:
            # The noise is the pane's, about its centre s_c along the line: turning the line by dtheta
            # there moves its offset from the world origin by s_c dtheta (d = n(theta) . p_c).
            g = np.array([[1.0, 0.0], [0.5 * (tr.extent[0] + tr.extent[1]), 1.0]])
            tr.kf.Q = g @ q @ g.T
            tr.kf.predict()
        pairs = self._associate(measurements, active)
        matched = set()
        for ti, mi in pairs:
            tr, m = active[ti], measurements[mi]
            self._camera_update(tr, m)
            matched.add(ti)
        for ti, tr in enumerate(active):
            if ti not in matched and view is not None and self._visible_fraction(tr, view) >= cfg.visible_fraction:
                tr.misses += 1
        new = [self._new_track(measurements[mi]) for mi in sorted(set(range(len(measurements)))
                                                                   - {mi for _, mi in pairs})]
        if radar is not None and cfg.radar_update:
            for tr in active:
                if tr.status == "confirmed":
                    self._radar_update(tr, radar, coarse_edges)
        # Only the tracks in reach changed this frame; a tentative one out of reach may only age out.
        self.removed = []
        keep = np.ones(len(self.tracks), bool)
        for i in np.union1d(near, np.flatnonzero(self._tentative)):
            tr = self.tracks[i]
            if tr.status == "tentative" and tr.hits >= cfg.confirm_hits:
                tr.status = "confirmed"
            limit = cfg.delete_misses if tr.status == "confirmed" else cfg.tentative_misses
            if tr.status != "released" and tr.misses >= limit:
                tr.status = "deleted"
            # A tentative track not seen again for a while is noise, in view or not (out of view it
            # would never count its misses, and a long session would pile them up).
            if tr.status == "tentative" and self.frame - tr.last_hit_frame >= cfg.tentative_max_age_frames:
                tr.status = "deleted"
            if tr.status in ("deleted", "released"):
                self.removed.append(tr)
                keep[i] = False
            geometry[i] = _geometry_row(tr)
            self._tentative[i] = tr.status == "tentative"
        for tr in new:  # with confirm_hits 1 a track is confirmed by the frame that starts it
            if tr.hits >= cfg.confirm_hits:
                tr.status = "confirmed"
        if self.removed:
            self.tracks = self._arrays_of = list(itertools.compress(self.tracks, keep))
            geometry, self._tentative = geometry[keep], self._tentative[keep]
        self.tracks += new
        self._geometry = np.concatenate([geometry, np.array([_geometry_row(t) for t in new]).reshape(-1, 4)])
        self._tentative = np.concatenate([self._tentative, [t.status == "tentative" for t in new]]).astype(bool)
        return list(self.tracks)

    # ---- steps -----------------------------------------------------------------------------------
    def _aligned(self, tr: Track, m: PlaneMeasurement) -> PlaneMeasurement:
        """m with its normal on the track's side (seen from the pane's other side it is flipped)."""
        return m.flipped() if abs(wrap(m.theta_rad - tr.theta_rad)) > math.pi / 2 else m

    def _distance(self, tr: Track, m: PlaneMeasurement) -> float:
        """Squared Mahalanobis distance, or inf when outside the gates."""
        m = self._aligned(tr, m)
        y = np.array([wrap(m.theta_rad - tr.theta_rad), m.d_m - tr.d_m])
        d2 = float(y @ np.linalg.solve(tr.kf.P + m.covariance, y))
        if d2 > self.config.gate_chi2:
            return math.inf
        s0, s1 = self._project_extent(tr, m)
        gap = max(s0 - tr.extent[1], tr.extent[0] - s1, 0.0)
        return d2 if gap <= self.config.max_extent_gap_m else math.inf

    def _associate(self, measurements: list[PlaneMeasurement], tracks: list[Track]) -> list[tuple[int, int]]:
        """Greedy nearest neighbour on gated Mahalanobis distance (few panes per frame); pairs of
        (index in ``tracks``, index in ``measurements``)."""
        cost = np.full((len(tracks), len(measurements)), math.inf)
        for i, tr in enumerate(tracks):
            for j, m in enumerate(measurements):
                cost[i, j] = self._distance(tr, m)
        pairs = []
        while cost.size and np.isfinite(cost).any():
            i, j = np.unravel_index(np.argmin(cost), cost.shape)
            pairs.append((int(i), int(j)))
            cost[i, :] = math.inf
            cost[:, j] = math.inf
        return pairs

    def _project_extent(self, tr: Track, m: PlaneMeasurement) -> tuple[float, float]:
        """The measurement's ends projected on the track's line: (s_min, s_max) m."""
        t, foot = direction(m.theta_rad), m.d_m * normal(m.theta_rad)
        s = [float((foot + s * t) @ direction(tr.theta_rad)) for s in (m.s0_m, m.s1_m)]
        return min(s), max(s)

    def _camera_update(self, tr: Track, m: PlaneMeasurement) -> None:
        m = self._aligned(tr, m)
        ends = tr.segment_xy()
        tr.kf.update(m.z[:, None], HJacobian=lambda x: np.eye(2), Hx=lambda x: x, R=m.covariance,
                     residual=_residual)
        tr.kf.x[0, 0] = wrap(tr.kf.x[0, 0])
        _keep_ends(tr, ends)
        s0, s1 = self._project_extent(tr, m)
        e = tr.extent
        tr.extent = np.array([min(e[0], s0), max(e[1], s1), min(e[2], m.z0_m), max(e[3], m.z1_m)])
        tr.hits += 1
        tr.misses = 0
        tr.last_hit_frame = self.frame

    def _new_track(self, m: PlaneMeasurement) -> Track:
        kf = ExtendedKalmanFilter(dim_x=2, dim_z=2)
        kf.x = m.z[:, None].astype(np.float64)
        kf.P = np.array(m.covariance, np.float64)
        self._next_id += 1
        return Track(self._next_id - 1, kf, np.array([m.s0_m, m.s1_m, m.z0_m, m.z1_m]), last_hit_frame=self.frame)

    def _visible_fraction(self, tr: Track, view: View) -> float:
        """Fraction of the pane's length inside the camera's horizontal fov and range."""
        (x0, y0), (x1, y1) = tr.segment_xy()
        u = np.linspace(0.0, 1.0, 9)[:, None]
        rel = np.array([x0, y0]) + u * np.array([x1 - x0, y1 - y0]) - np.asarray(view.sensor_xy, float)
        bearing = wrap(np.arctan2(rel[:, 1], rel[:, 0]) - view.yaw)
        inside = (np.abs(bearing) <= view.hfov_rad / 2) & (np.hypot(rel[:, 0], rel[:, 1]) <= view.max_range_m)
        return float(inside.mean())

    def _radar_update(self, tr: Track, radar, coarse_edges: bool = False) -> None:
        """Range update from the pane's specular point, or count frames the radar sees past it.

        A pane returns 60 GHz only from the foot of the perpendicular from the radar, at range
        h(x) = |n(theta) . r - d| (r the radar's x, y). That is only used when the foot lies on the
        pane's extent and inside the beam.
        """
        cfg = self.config
        origin = np.asarray(radar.origin_m, np.float64)
        signed = float(normal(tr.theta_rad) @ origin[:2] - tr.d_m)  # > 0 on the normal's side
        rng = abs(signed)
        toward = -math.copysign(1.0, signed) * normal(tr.theta_rad)  # radar -> foot, horizontal
        s_foot = float((origin[:2] + rng * toward) @ direction(tr.theta_rad))
        e, margin = tr.extent, cfg.radar_edge_margin_m
        on_pane = e[0] + margin <= s_foot <= e[1] - margin and e[2] <= origin[2] <= e[3]
        if coarse_edges:  # the extent may overshoot the pane by the beam's half-footprint at this range
            core = max(margin, rng * math.tan(math.radians(cfg.radar_beamwidth_deg / 2)))
            on_core = e[0] + core <= s_foot <= e[1] - core and on_pane
        else:
            on_core = on_pane
        bore = np.asarray(radar.boresight, np.float64)
        cos_off = float(np.r_[toward, 0.0] @ bore) / max(float(np.linalg.norm(bore)), 1e-9)
        in_beam = cos_off >= math.cos(math.radians(cfg.radar_beamwidth_deg / 2))
        in_range = getattr(radar, "min_range_m", 0.0) <= rng <= getattr(radar, "max_range_m", math.inf)
        ranges = np.asarray(radar.ranges_m, np.float64)
        if not (on_pane and in_beam and in_range) or not len(ranges):
            return
        gap = ranges - rng
        if (gap > cfg.release_margin_m).any() and not (np.abs(gap) <= cfg.release_margin_m).any():
            if not on_core:  # maybe past the pane's true edge: no evidence either way
                return
            tr.radar_past += 1
            tr.past_feet_s.append(s_foot)
            if tr.radar_past >= cfg.release_frames:
                tr.status = "released"
            return
        tr.radar_past, tr.past_feet_s = 0, []
        sign = math.copysign(1.0, signed)
        H = np.array([[sign * float(direction(tr.theta_rad) @ origin[:2]), -sign]])
        r2 = cfg.radar_sigma_m ** 2
        nearest = float(ranges[np.argmin(np.abs(gap))])
        if abs(nearest - rng) > cfg.radar_gate_m:
            return
        ends = tr.segment_xy()
        tr.kf.update(np.array([[nearest]]), HJacobian=lambda x: H,
                     Hx=lambda x: np.array([[abs(math.cos(x[0, 0]) * origin[0] + math.sin(x[0, 0]) * origin[1]
                                                 - x[1, 0])]]),
                     R=np.array([[r2]]))
        tr.kf.x[0, 0] = wrap(tr.kf.x[0, 0])
        _keep_ends(tr, ends)
        tr.radar_hits += 1


def _geometry_row(tr: Track) -> tuple[float, float, float, float]:
    return tr.kf.x[0, 0], tr.kf.x[1, 0], tr.extent[0], tr.extent[1]


def _keep_ends(tr: Track, ends_xy) -> None:
    """Re-express the extent on the updated line: the ends stay where they were in the world. The
    extent is along-line coordinates of the track's own angle, which an update has just changed."""
    t = direction(tr.theta_rad)
    s = sorted(float(np.asarray(p) @ t) for p in ends_xy)
    tr.extent = np.array([s[0], s[1], tr.extent[2], tr.extent[3]])


def _residual(z: np.ndarray, hx: np.ndarray) -> np.ndarray:
    y = z - hx
    y[0] = wrap(y[0])
    return y
