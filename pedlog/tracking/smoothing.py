"""Per-track range smoothing: one filterpy Kalman filter per track, constant velocity on the ground plane.

State x = [x, z, vx, vz] (lateral right and forward position in m, their rates in m/s) in the camera's level frame.
Each frame every filter is predicted over the real dt since its last step (F and Q rebuilt from dt), then updated with
the track's position (R from the detection's radial and lateral sigmas) or with None when the track was not seen.

Each track also learns its person's height. The height-based range rests on a prior (1.70 +- 0.10 m): a 1.55 m
walker is ranged 10% too far in every frame, a bias no filter averages away. Where a frame has both estimates (feet
in view, below the horizon), log(ground range / height range) measures that person's height against the prior; the
track keeps their inverse-variance weighted mean (shrunk towards the prior), rescales its height-based ranges by it,
and re-fuses them with the ground ones before they reach the filter. The ground estimate's error is noise from frame
to frame (pitch bounce, pixel error), so it averages out of the mean where the prior's bias would not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pedlog.lazyimport import deferred_imports
from pedlog.perception.geometry import (
    ANKLE_HEIGHT_M,
    HEAD_POINT_BELOW_TOP_M,
    PERSON_HEIGHT_M,
    PERSON_HEIGHT_SIGMA_M,
    SOURCE_FUSED,
    SOURCE_GROUND,
    SOURCE_HEIGHT,
    fuse_estimates,
)
from pedlog.types import Detections

# filterpy's package __init__ imports all of filterpy, and with it scipy.linalg, scipy.ndimage and (through
# filterpy.stats) scipy.stats: ~2 s at start-up, for a KalmanFilter that needs only numpy. Those modules are deferred
# while filterpy is imported (pedlog.lazyimport), and imported only if a filterpy function that uses them is called
# (KalmanFilter.log_likelihood, Q_discrete_white_noise(order_by_dim=True), filterpy.stats...; nothing this module
# calls). That is exact because, read in filterpy 2.0.0's source (tests/test_startup.py reads it again on every run),
# every name filterpy imports at module level from scipy.linalg (expm, block_diag, inv, cholesky, qr, pinv, the module
# as `linalg`), scipy.ndimage (convolve, shift) and filterpy.stats (logpdf) is used only inside functions. The one
# module-level use, filterpy/stats/stats.py's probe `multivariate_normal.logpdf(1, 1, 1, allow_singular=True)` (is
# scipy older than 0.17?), runs in filterpy.stats, which is why filterpy.stats itself is deferred, and scipy.stats and
# scipy.sparse with it (only filterpy.stats imports them).
FILTERPY_DEFERRED = ("scipy", "scipy.linalg", "scipy.ndimage", "filterpy.stats")
with deferred_imports(FILTERPY_DEFERRED):
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter

# The head-point-to-ankle span of the prior's person, and its relative error: the log units a track learns its
# person's height in.
PRIOR_SPAN_M = PERSON_HEIGHT_M - HEAD_POINT_BELOW_TOP_M - ANKLE_HEIGHT_M
PRIOR_LOG_SIGMA = PERSON_HEIGHT_SIGMA_M / PRIOR_SPAN_M

# Measurements a filter must have taken in (since it started or restarted) before its track reports a range rate and
# a time to collision. A filter starts with its velocity unknown (init_velocity_sigma_mps, 3 m/s); at 10 frames/s and
# 5% range noise at 10 m its velocity sigma is still 2.8 m/s after 2 measurements (the start-up prior speaking: what
# tentative tracks of two detections reported) and has halved, to 1.4 m/s, after 5, falling below 1 m/s after 7. Five
# is where the rate starts to be the pedestrian's; the time to collision also needs the closing to stand out of that
# uncertainty (see update()).
MIN_RATE_UPDATES = 5

# Measurement function H (2, 4): the detection measures position only, z = H x = [x, z].
_H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


@dataclass
class _TrackFilter:
    kf: KalmanFilter
    t_ns: int  # time the filter state refers to
    last_seen_ns: int  # time of its last accepted or rejected measurement
    rejected: int = 0  # measurements rejected in a row by the innovation gate
    updates: int = 1  # measurements taken in since the filter started (the first one included)


@dataclass
class _Stature:
    """What a track's frames say about its person's height: sums over log(ground range / height-prior range)."""

    sum_w: float = 0.0
    sum_wl: float = 0.0

    def correction(self, prior_var: float) -> tuple[float, float]:
        """Return the log factor for the height-prior range and its variance (the prior: 0 +- PRIOR_LOG_SIGMA)."""
        w = self.sum_w + 1.0 / prior_var
        return self.sum_wl / w, 1.0 / w

    def add(self, log_ratio: float, var: float) -> None:
        """Add one frame's log(ground / height-prior range) with its variance."""
        self.sum_w += 1.0 / var
        self.sum_wl += log_ratio / var


def transition(dt: float) -> np.ndarray:
    """Return the constant-velocity state transition F (4, 4) over dt seconds: position += velocity * dt."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    return f


def process_noise(dt: float, accel_sigma_mps2: float) -> np.ndarray:
    """Return Q (4, 4) for white acceleration of sigma accel_sigma_mps2 over dt, state order [x, z, vx, vz].

    Per axis Q = var * [[dt^4/4, dt^3/2], [dt^3/2, dt^2]] (piecewise white acceleration, Bar-Shalom p. 274).
    """
    return Q_discrete_white_noise(dim=2, dt=dt, var=accel_sigma_mps2**2, block_size=2, order_by_dim=False)


def measurement_noise(position: np.ndarray, radial_sigma: float, lateral_sigma: float) -> np.ndarray:
    """Return R (2, 2) in (x, z) for a position (2,) known to radial_sigma along its ray and lateral_sigma across."""
    r = float(np.hypot(position[0], position[1]))
    u_r = np.array([position[0], position[1]]) / r if r > 1e-9 else np.array([0.0, 1.0])  # unit radial (2,)
    u_l = np.array([u_r[1], -u_r[0]])  # unit lateral (2,)
    # R = s_r^2 u_r u_r^T + s_l^2 u_l u_l^T: the range error lies along the ray, the bearing error across it.
    return radial_sigma**2 * np.outer(u_r, u_r) + lateral_sigma**2 * np.outer(u_l, u_l)


class RangeSmoother:
    """Smooth each track's ground position; report its range, range sigma, range rate and time to contact."""

    def __init__(
        self,
        *,
        accel_sigma_mps2: float = 1.5,
        init_velocity_sigma_mps: float = 3.0,
        bearing_sigma_rad: float = 0.005,
        min_sigma_m: float = 0.05,
        max_age_s: float = 1.5,
        gate_nis: float = 25.0,
        max_rejected: int = 3,
        min_closing_speed_mps: float = 0.1,
        min_rate_updates: int = MIN_RATE_UPDATES,
        learn_stature: bool = True,
    ) -> None:
        """Set the process noise, the start-up velocity sigma, the lateral error used when dets carry none, the
        innovation gate (NIS above gate_nis is skipped, max_rejected in a row restarts the filter), how long a
        filter outlives its last measurement, the closing speed below which ttc_s is NaN, the measurements a filter
        needs before its rate is reported, and whether each track learns its person's height (module docstring)."""
        self.accel_sigma_mps2 = float(accel_sigma_mps2)
        self.init_velocity_sigma_mps = float(init_velocity_sigma_mps)
        self.bearing_sigma_rad = float(bearing_sigma_rad)
        self.min_sigma_m = float(min_sigma_m)
        self.max_age_s = float(max_age_s)
        self.gate_nis = float(gate_nis)
        self.max_rejected = int(max_rejected)
        self.min_closing_speed_mps = float(min_closing_speed_mps)
        self.min_rate_updates = int(min_rate_updates)
        self.learn_stature = bool(learn_stature)
        self._filters: dict[int, _TrackFilter] = {}
        self._stature: dict[int, _Stature] = {}

    @property
    def track_ids(self) -> list[int]:
        """Return the ids of the tracks that have a filter now."""
        return list(self._filters)

    def drop(self, track_ids: list[int]) -> None:
        """Forget the filters of these tracks (e.g. Tracker.removed_ids)."""
        for tid in track_ids:
            self._filters.pop(int(tid), None)
            self._stature.pop(int(tid), None)

    def stature_m(self, track_id: int) -> float:
        """Return the person height a track has learnt (the prior, 1.70 m, until it has seen both estimates)."""
        st = self._stature.get(int(track_id))
        if st is None:
            return PERSON_HEIGHT_M
        k, _ = st.correction(PRIOR_LOG_SIGMA**2)
        return PRIOR_SPAN_M * float(np.exp(k)) + HEAD_POINT_BELOW_TOP_M + ANKLE_HEIGHT_M

    def _calibrated(self, tid: int, dets: Detections, i: int) -> tuple[float, float] | None:
        """Return detection i's range and sigma re-derived with its track's learnt height, or None to keep its own.

        Then add its own evidence about the height (after use: a frame does not vouch for itself).
        """
        ex = dets.extra
        need = (
            "range_ground_m", "range_height_m", "range_source", "range_ground_sigma_m", "range_height_noise_sigma_m"
        )
        if not self.learn_stature or any(k not in ex for k in need):
            return None
        r_g, r_h = float(ex["range_ground_m"][i]), float(ex["range_height_m"][i])
        s_g, s_hn = float(ex["range_ground_sigma_m"][i]), float(ex["range_height_noise_sigma_m"][i])
        src = int(ex["range_source"][i])
        st = self._stature.setdefault(tid, _Stature())
        k, var_k = st.correction(PRIOR_LOG_SIGMA**2)
        out: tuple[float, float] | None = None
        if src in (SOURCE_HEIGHT, SOURCE_FUSED) and np.isfinite(r_h) and np.isfinite(s_hn) and r_h > 0:
            r_hc = r_h * float(np.exp(k))
            var_hc = r_hc**2 * (var_k + (s_hn / r_h) ** 2)
            if src == SOURCE_FUSED and np.isfinite(r_g) and np.isfinite(s_g) and s_g > 0:
                r, var = fuse_estimates(r_g, s_g**2, r_hc, var_hc)
                out = (float(r), float(np.sqrt(var)))
            else:
                out = (r_hc, float(np.sqrt(var_hc)))
        elif src == SOURCE_GROUND and np.isfinite(r_g) and np.isfinite(s_g):
            out = (r_g, s_g)
        if src == SOURCE_FUSED and r_g > 0 and r_h > 0 and np.all(np.isfinite([r_g, r_h, s_g, s_hn])):
            var_l = (s_g / r_g) ** 2 + (s_hn / r_h) ** 2
            if var_l > 0:
                st.add(float(np.log(r_g / r_h)), var_l)
        return out

    def _new_filter(self, z: np.ndarray, r: np.ndarray, t_ns: int) -> _TrackFilter:
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([z[0], z[1], 0.0, 0.0])  # state (4,): start at the measurement, at rest
        kf.P = np.zeros((4, 4))  # covariance (4, 4): the position as measured, velocity unknown
        kf.P[:2, :2] = r
        kf.P[2, 2] = kf.P[3, 3] = self.init_velocity_sigma_mps**2
        kf.H = _H.copy()  # (2, 4)
        kf.R = r.copy()  # (2, 2), replaced on every update
        return _TrackFilter(kf, int(t_ns), int(t_ns))

    def update(self, dets: Detections, t_ns: int) -> Detections:
        """Return dets with track_range_m, track_range_sigma_m, range_rate_mps (negative = closing), ttc_s (n,).

        Needs track_id, position_m and range_sigma_m; NaN for detections without a track id or a filter. The range
        rate is reported only for confirmed tracks (dets.confirmed; all tracks when dets carry none) whose filter has
        taken in min_rate_updates measurements; the time to collision only while such a track closes faster than
        min_closing_speed_mps and than its rate's own one-sigma uncertainty, so a track that barely closes (its
        rate's sign still noise) gets none rather than one flickering between none and minutes.
        """
        n = len(dets)
        out = {k: np.full(n, np.nan) for k in ("track_range_m", "track_range_sigma_m", "range_rate_mps", "ttc_s")}
        ids = dets.track_id if dets.track_id is not None else np.full(n, -1, np.int64)
        confirmed = dets.confirmed if dets.confirmed is not None else np.ones(n, bool)
        pos = dets.position_m if dets.position_m is not None else np.full((n, 2), np.nan)
        sig = dets.range_sigma_m if dets.range_sigma_m is not None else np.full(n, np.nan)
        lat = dets.extra.get("lateral_sigma_m")
        if lat is None and dets.range_m is not None:
            lat = np.asarray(dets.range_m, dtype=np.float64) * self.bearing_sigma_rad
        elif lat is None:
            lat = np.hypot(pos[:, 0], pos[:, 1]) * self.bearing_sigma_rad

        # 1. This frame's measurement per track id: position z (2,) and its R (2, 2).
        measured: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        rows: dict[int, list[int]] = {}
        for i in range(n):
            tid = int(ids[i])
            if tid < 0:
                continue
            rows.setdefault(tid, []).append(i)
            if tid in measured:
                continue  # a second detection of one track: keep the first
            z = np.asarray(pos[i], dtype=np.float64)
            s_r, s_l = float(sig[i]), float(lat[i])
            cal = self._calibrated(tid, dets, i)
            if cal is not None and np.isfinite(cal[0]) and np.isfinite(cal[1]) and np.all(np.isfinite(z)):
                r_now = float(np.hypot(z[0], z[1]))
                if r_now > 1e-9:
                    z, s_r = z * (cal[0] / r_now), cal[1]  # the same bearing, the track-calibrated range
            if not (np.all(np.isfinite(z)) and np.isfinite(s_r) and np.isfinite(s_l)):
                continue  # no usable position
            s_r, s_l = max(s_r, self.min_sigma_m), max(s_l, self.min_sigma_m)
            measured[tid] = (z, measurement_noise(z, s_r, s_l))

        # 2. Predict every filter to t_ns, then update with its measurement or with None.
        for tid, tf in self._filters.items():
            dt = max((t_ns - tf.t_ns) * 1e-9, 0.0)  # a timestamp going backwards holds the state still
            tf.kf.predict(F=transition(dt), Q=process_noise(dt, self.accel_sigma_mps2))
            tf.t_ns = max(int(t_ns), tf.t_ns)
            if tid not in measured:
                tf.kf.update(None)
                continue
            z, r = measured[tid]
            # Innovation y = z - H x, S = H P H^T + R; NIS = y^T S^-1 y is chi-square with 2 dof for a good fit.
            y = z - _H @ tf.kf.x
            s = _H @ tf.kf.P @ _H.T + r
            nis = float(y @ np.linalg.solve(s, y))
            tf.last_seen_ns = int(t_ns)
            if nis > self.gate_nis and tf.rejected < self.max_rejected:
                tf.rejected += 1
                tf.kf.update(None)  # an outlier (bad foot point, a swap): coast on the prediction
                continue
            if nis > self.gate_nis:  # the filter, not the measurements, is wrong: start again from here
                self._filters[tid] = self._new_filter(z, r, t_ns)
                continue
            tf.rejected = 0
            tf.updates += 1
            tf.kf.update(z, R=r)

        # 3. New tracks start a filter at their first usable measurement.
        for tid, (z, r) in measured.items():
            if tid not in self._filters:
                self._filters[tid] = self._new_filter(z, r, t_ns)

        # 4. Drop filters of tracks not seen for max_age_s (dead in the tracker, or never coming back).
        for tid in [k for k, tf in self._filters.items() if (t_ns - tf.last_seen_ns) * 1e-9 > self.max_age_s]:
            del self._filters[tid]
            self._stature.pop(tid, None)
        for tid in [k for k in self._stature if k not in self._filters and k not in measured]:
            del self._stature[tid]  # never got a filter (no usable position): nothing to keep

        # 5. Report range r = |(x, z)|, its sigma sqrt(J P J^T) with J = (x/r, z/r, 0, 0), rate dr/dt = (x vx + z vz)/r
        #    with its sigma from the rate's Jacobian (d/dx = (vx - x rate / r) / r, likewise z; d/dvx = x / r, ...).
        for tid, idx in rows.items():
            tf = self._filters.get(tid)
            if tf is None:
                continue
            x, zf, vx, vz = (float(v) for v in tf.kf.x)
            rng = float(np.hypot(x, zf))
            if rng < 1e-9:
                continue
            jac = np.array([x / rng, zf / rng, 0.0, 0.0])
            rate = (x * vx + zf * vz) / rng
            j_rate = np.array([(vx - x * rate / rng) / rng, (vz - zf * rate / rng) / rng, x / rng, zf / rng])
            rate_sigma = float(np.sqrt(max(j_rate @ tf.kf.P @ j_rate, 0.0)))
            closing = -rate >= max(self.min_closing_speed_mps, rate_sigma)
            for i in idx:
                out["track_range_m"][i] = rng
                out["track_range_sigma_m"][i] = float(np.sqrt(max(jac @ tf.kf.P @ jac, 0.0)))
                if bool(confirmed[i]) and tf.updates >= self.min_rate_updates:
                    out["range_rate_mps"][i] = rate
                    out["ttc_s"][i] = rng / -rate if closing else np.nan
        return dets.with_fields(**out)
