# Tracks the camera clock against host time from batch receive stamps (lower envelope of the transfer delay).
"""Camera-to-host clock tracking.

The camera stamps each profile on its own free-running clock; the host only knows when a batch arrived
(``t_rx_s``). The arrival is later than the exposure of the batch's last profile by a transfer latency that
is always positive and jitters (USB/Ethernet scheduling, the host's own load). We therefore estimate

    host_time = a + b * t_cam

from the *lower envelope* of the points (t_cam, t_rx - t_cam): the batches that arrived fastest lie on a
line whose slope is the clock drift and whose intercept is the offset (plus the fixed minimum latency,
which no timing can separate from the offset and which is a configured constant, ``latency_floor_s``).

Memory is bounded: the stream is cut into buckets of ``bucket_s`` seconds of camera time; each keeps only its
fastest point. The drift is the Theil-Sen slope (median of pairwise slopes) through the bucket minima of
the last ``n_buckets`` buckets, so one bucket with a glitch cannot tilt it; the offset is the lowest
residual above that line over the window, ignoring residuals implausibly far below the others (a bad
stamp cannot pull the clock earlier than the other buckets allow).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from appliance.errors import AcquisitionError

BUCKET_S = 0.25  # s of camera time per envelope bucket
N_BUCKETS = 48  # window = N_BUCKETS * BUCKET_S = 12 s
MIN_DRIFT_SPAN_S = 2.0  # s of camera time before the drift is estimated (before that: b = 1)
MAX_DRIFT_PPM = 500.0  # crystals are within +-100 ppm; anything beyond is a fit artefact
OUTLIER_BELOW_S = 0.005  # s: a bucket minimum this far below the median of the others is a bad stamp
CLOCK_JUMP_S = 0.5  # s: t_cam going back or an envelope step this large means the camera clock restarted


@dataclass
class _Bucket:
    index: int
    t_cam_s: float  # relative to the tracker's reference
    delay_s: float  # t_rx - t_cam, relative


class CameraClockTracker:
    """Estimates host_time = a + b * t_cam from (t_cam of a batch's last profile, t_rx of the batch) pairs.

    ``latency_floor_s`` is the known minimum transfer latency (from the camera's documentation or a
    calibration); it is subtracted, so host times refer to the exposure rather than the earliest arrival.
    """

    def __init__(self, *, latency_floor_s: float = 0.0, bucket_s: float = BUCKET_S,
                 n_buckets: int = N_BUCKETS) -> None:
        if latency_floor_s < 0 or bucket_s <= 0 or n_buckets < 2:
            raise AcquisitionError(
                f"clock tracker: invalid parameters latency_floor_s={latency_floor_s}, bucket_s={bucket_s}, "
                f"n_buckets={n_buckets}")
        self.latency_floor_s = float(latency_floor_s)
        self.bucket_s = float(bucket_s)
        self.n_buckets = int(n_buckets)
        self.resets = 0
        self._reset()

    def _reset(self) -> None:
        self._ref_cam: float | None = None
        self._ref_rx = 0.0
        self._buckets: deque[_Bucket] = deque(maxlen=self.n_buckets)
        self._last_cam = -np.inf
        self._slope = 0.0  # b - 1
        self._offset = 0.0  # relative intercept of the delay line
        self.n_observations = 0

    @property
    def ready(self) -> bool:
        return self._ref_cam is not None

    @property
    def drift_ppm(self) -> float:
        return self._slope * 1e6

    def observe(self, t_cam_s: float, t_rx_s: float) -> None:
        """Add one (camera time of the last profile in a batch, host receive time of the batch) pair."""
        t_cam_s = float(t_cam_s)
        t_rx_s = float(t_rx_s)
        if not (np.isfinite(t_cam_s) and np.isfinite(t_rx_s)):
            raise AcquisitionError(f"clock tracker: non-finite time stamp t_cam={t_cam_s} t_rx={t_rx_s}")
        if self._ref_cam is not None and t_cam_s < self._last_cam - CLOCK_JUMP_S:
            self.resets += 1
            self._reset()
        if self._ref_cam is None:
            self._ref_cam = t_cam_s
            self._ref_rx = t_rx_s
        self._last_cam = max(self._last_cam, t_cam_s)
        self.n_observations += 1
        tc = t_cam_s - self._ref_cam
        delay = (t_rx_s - self._ref_rx) - tc
        index = int(np.floor(tc / self.bucket_s))
        if self._buckets and index == self._buckets[-1].index:
            last = self._buckets[-1]
            if delay < last.delay_s:
                last.t_cam_s, last.delay_s = tc, delay
            else:
                return  # a slower arrival than the bucket's best changes nothing
        else:
            if self._buckets and abs(delay - self._predict(tc)) > CLOCK_JUMP_S:
                # The envelope stepped by more than any latency could: the camera clock was reset.
                self.resets += 1
                self._reset()
                self.observe(t_cam_s, t_rx_s)
                return
            self._buckets.append(_Bucket(index, tc, delay))
        self._fit()

    def _predict(self, tc: float) -> float:
        return self._offset + self._slope * tc

    def _fit(self) -> None:
        b = self._buckets
        n = len(b)
        t = np.fromiter((x.t_cam_s for x in b), dtype=np.float64, count=n)
        d = np.fromiter((x.delay_s for x in b), dtype=np.float64, count=n)
        slope = 0.0
        if n >= 4 and t[-1] - t[0] >= MIN_DRIFT_SPAN_S:
            # Theil-Sen over pairs at least a quarter of the window apart (short pairs are all jitter).
            i, j = np.triu_indices(n, k=max(1, n // 4))
            dt = t[j] - t[i]
            ok = dt > 0
            if ok.any():
                slope = float(np.median((d[j] - d[i])[ok] / dt[ok]))
                slope = float(np.clip(slope, -MAX_DRIFT_PPM * 1e-6, MAX_DRIFT_PPM * 1e-6))
        resid = d - slope * t
        if n >= 3:
            floor = np.median(resid) - OUTLIER_BELOW_S
            resid = resid[resid >= floor]
        self._slope = slope
        self._offset = float(resid.min())

    def to_host(self, t_cam_s: float | np.ndarray) -> float | np.ndarray:
        """Host time of camera time(s) ``t_cam_s`` under the current estimate."""
        if self._ref_cam is None:
            raise AcquisitionError("clock tracker: no camera batch seen yet, cannot convert camera time")
        tc = np.asarray(t_cam_s, dtype=np.float64) - self._ref_cam
        host = self._ref_rx + tc * (1.0 + self._slope) + self._offset - self.latency_floor_s
        return float(host) if host.ndim == 0 else host
