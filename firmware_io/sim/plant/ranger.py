# The simulated IVP Ranger: a free-running laser-profile camera that streams what it sees of the world.
"""SimRanger, a RangeCamera backend for the simulated cell (optics in ranger_optics.py).

Clock. The camera runs on its own free-running clock: profile k (k = 0, 1, ...) is exposed at camera time
t_cam = clock_offset_s + k / rate_hz. The camera clock relates to true time (clock.now_s()) as
t_cam = (t_true - t_ref_s) * (1 + drift_ppm * 1e-6) + clock_offset_s, so a profile's true time is
t_ref_s + k / (rate_hz * (1 + drift)). Profiles are not triggered by the encoder. seq = (seq_start + k) mod
2**32; a dropped profile leaves a gap in seq. Profiles k in [b * batch_size, (b + 1) * batch_size) form
batch b, delivered at t_rx_s = true time of its last delivered profile + a random transfer latency.

Determinism. Every random draw of batch b comes from its own stream seeded by (seed, b), so the same
seed gives the same profiles however the time span is cut into calls (only the in-order clamp of t_rx, which
matters when latency exceeds the batch period, is carried within one call or one realtime stream).

Realtime mode: start() spawns a task that emits each batch at its t_rx_s on the wall clock into a bounded
queue that batches() iterates. Queue overflow policy: when the consumer falls behind and `queue_maxsize`
batches wait, the OLDEST waiting batch is discarded to make room and counted in `overflow_batches` (a
camera's host buffer keeps the newest data); the consumer sees the loss as a seq gap. The camera exposes on
time whatever its host does: when the simulation's own task runs later than `queue_maxsize` batches (a
starved host), the batches beyond that are lost and counted the same way, never imaged late.

Offline mode: profiles_between(t_start_s, t_end_s) returns the same physics without sleeping.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
from collections.abc import AsyncIterator

import numpy as np

from firmware_io.camera.base import CameraGeometry, ProfileBatch, RangeCamera, decode_counts, encode_heights
from firmware_io.errors import CameraError
from firmware_io.runtime import clock
from firmware_io.sim.plant.ranger_optics import (
    RangerOptics,
    SensorModel,
    SurfaceWindow,
    uniforms_kernel,
    warm_up,
)

DEFAULT_N_COLS = 179
DEFAULT_Y_PITCH_MM = 1.4  # the paper's resolution across the belt
DEFAULT_Z_MM_PER_COUNT = 0.05  # 0.8 mm sensor row / 16 sub-pixel steps
TILT_RANGE_DEG = (20.0, 60.0)  # accepted; the cell is designed for 30-45 deg
RATE_RANGE_HZ = (1.0, 50_000.0)
CAMERA_TICK_S = 1e-6  # resolution of the camera's timestamps
DEFAULT_QUEUE_MAXSIZE = 256  # batches: 2.56 s at 1 kHz in batches of 10
DEFAULT_OFFSET_RANGE_S = (2.0, 10.0)  # magnitude of the random clock offset when none is given
MAX_OFFLINE_PROFILES = 5_000_000  # one profiles_between call; about 80 min at 1 kHz
SEQ_MODULUS = 2**32
_SEED_TAG = 0x52414E47  # "RANG": keeps these streams apart from other simulators using the same seed
_SEED_BATCH_BIAS = 2**62  # batch indices may be negative; seed words must not
_MASK64 = 2**64 - 1


@dataclasses.dataclass
class _Plan:
    b: int
    ks: np.ndarray  # profile indices on the camera's grid that were not dropped
    t_true_s: np.ndarray
    t_rx_s: float


class _Failure:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


_END = object()


class SimRanger(RangeCamera):
    """A simulated Ranger looking at `world` (needs .belt.position_mm, .version, .render and .extent_mm).

    Keyword arguments beyond the pinned ones: camera_side ("downstream" or "upstream" of the laser),
    clock_offset_s (default: random, 2-10 s either sign, from seed), drift_ppm, t_ref_s (true time at which
    the camera clock reads clock_offset_s; default: the first time asked for), seq_start, model (SensorModel)
    and queue_maxsize.
    """

    def __init__(self, world, *, geometry: CameraGeometry | None = None, y_col0_mm: float = -125.0,
                 tilt_deg: float = 35.0, rate_hz: float = 1000.0, batch_size: int = 10, seed: int = 0,
                 camera_side: str = "downstream", clock_offset_s: float | None = None,
                 drift_ppm: float = 30.0, t_ref_s: float | None = None, seq_start: int = 0,
                 model: SensorModel | None = None, queue_maxsize: int = DEFAULT_QUEUE_MAXSIZE) -> None:
        if not TILT_RANGE_DEG[0] <= tilt_deg <= TILT_RANGE_DEG[1]:
            raise ValueError(f"SimRanger tilt_deg must be in {TILT_RANGE_DEG} deg, got {tilt_deg!r}")
        if not RATE_RANGE_HZ[0] <= rate_hz <= RATE_RANGE_HZ[1]:
            raise ValueError(f"SimRanger rate_hz must be in {RATE_RANGE_HZ} Hz, got {rate_hz!r}")
        if int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"SimRanger batch_size must be an integer >= 1, got {batch_size!r}")
        if camera_side not in ("downstream", "upstream"):
            raise ValueError(f"SimRanger camera_side must be 'downstream' or 'upstream', got {camera_side!r}")
        if not math.isfinite(drift_ppm) or abs(drift_ppm) > 1000.0:
            raise ValueError(f"SimRanger drift_ppm must be within +-1000, got {drift_ppm!r}")
        if int(queue_maxsize) != queue_maxsize or queue_maxsize < 1:
            raise ValueError(f"SimRanger queue_maxsize must be an integer >= 1, got {queue_maxsize!r}")
        if not math.isfinite(y_col0_mm):
            raise ValueError(f"SimRanger y_col0_mm must be finite, got {y_col0_mm!r}")
        self.world = world
        self.geometry = geometry or CameraGeometry(DEFAULT_N_COLS, DEFAULT_Y_PITCH_MM, DEFAULT_Z_MM_PER_COUNT)
        self.y_col0_mm = float(y_col0_mm)
        self.y_cols_mm = self.y_col0_mm + np.arange(self.geometry.n_cols) * self.geometry.y_pitch_mm
        self.tilt_deg = float(tilt_deg)
        self.camera_side = camera_side
        self.rate_hz = float(rate_hz)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.drift_ppm = float(drift_ppm)
        if clock_offset_s is None:
            g = np.random.default_rng([self.seed, _SEED_TAG])
            clock_offset_s = float(g.uniform(*DEFAULT_OFFSET_RANGE_S) * g.choice([-1.0, 1.0]))
        self.clock_offset_s = float(clock_offset_s)
        self.t_ref_s = None if t_ref_s is None else float(t_ref_s)
        self.seq_start = int(seq_start) % SEQ_MODULUS
        self.model = model or SensorModel()
        self.queue_maxsize = int(queue_maxsize)
        self.optics = RangerOptics(world, self.y_cols_mm, tilt_deg=self.tilt_deg,
                                   camera_downstream=camera_side == "downstream")
        self._drop_bursts: list[tuple[float, int]] = []  # (true time from which, number of profiles)
        self._stalls: list[tuple[float, float]] = []  # true time [from, until) in which nothing is delivered
        self._queue: asyncio.Queue | None = None
        self._task: asyncio.Task | None = None
        self.dropped_profiles = 0  # in the camera (random drops and injected bursts)
        self.overflow_batches = 0  # discarded from the full host queue (realtime mode)
        self.delivered_batches = 0

    # ---- clock ---------------------------------------------------------------------------------------

    @property
    def cam_rate_per_true_s(self) -> float:
        """Profiles per second of true time (the nominal rate seen through the drifting clock)."""
        return self.rate_hz * (1.0 + self.drift_ppm * 1e-6)

    def _ensure_ref(self, t_s: float) -> None:
        if self.t_ref_s is None:
            self.t_ref_s = float(t_s)

    def _k_at_or_after(self, t_true_s: float) -> int:
        assert self.t_ref_s is not None
        return math.ceil((t_true_s - self.t_ref_s) * self.cam_rate_per_true_s - 1e-9)

    def _true_time_s(self, k: np.ndarray | int) -> np.ndarray | float:
        assert self.t_ref_s is not None
        return self.t_ref_s + np.asarray(k, np.float64) / self.cam_rate_per_true_s

    def true_time_of(self, t_cam_s: np.ndarray | float) -> np.ndarray | float:
        """Simulation truth: the true time at which the camera clock read t_cam_s (tests and benchmarks)."""
        if self.t_ref_s is None:
            raise CameraError("SimRanger clock not started yet: no profiles were made")
        return self.t_ref_s + (np.asarray(t_cam_s, np.float64) - self.clock_offset_s) / (
            1.0 + self.drift_ppm * 1e-6)

    # ---- fault injection -----------------------------------------------------------------------------

    def configure(self, **changes: float) -> SensorModel:
        """Change sensor probabilities/magnitudes by SensorModel field name; returns the new model."""
        names = {f.name for f in dataclasses.fields(SensorModel)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise ValueError(f"SimRanger.configure: unknown setting(s) {unknown}; known: {sorted(names)}")
        self.model = dataclasses.replace(self.model, **changes)
        return self.model

    def drop_burst(self, n_profiles: int, t_s: float | None = None) -> None:
        """Drop `n_profiles` consecutive profiles from the first one exposed at or after true time t_s."""
        if int(n_profiles) != n_profiles or n_profiles < 1:
            raise ValueError(f"drop_burst n_profiles must be an integer >= 1, got {n_profiles!r}")
        self._drop_bursts.append((clock.now_s() if t_s is None else float(t_s), int(n_profiles)))

    def stall(self, duration_s: float, t_s: float | None = None) -> None:
        """Hold back delivery from true time t_s for duration_s; held batches then arrive together."""
        if not math.isfinite(duration_s) or duration_s <= 0:
            raise ValueError(f"stall duration_s must be a positive number, got {duration_s!r}")
        t0 = clock.now_s() if t_s is None else float(t_s)
        self._stalls.append((t0, t0 + float(duration_s)))

    # ---- profile synthesis ---------------------------------------------------------------------------

    def _burst_mask(self, ks: np.ndarray) -> np.ndarray:
        hit = np.zeros(ks.shape, bool)
        for t0, n in self._drop_bursts:
            k0 = self._k_at_or_after(t0)
            hit |= (ks >= k0) & (ks < k0 + n)
        return hit

    def _seed32(self, b: int, stream: int) -> int:
        """A 32-bit seed for one random stream of batch b (splitmix64 finaliser over seed, b, stream)."""
        x = 0
        for word in (self.seed, _SEED_TAG, b + _SEED_BATCH_BIAS, stream):
            x = (x ^ (word & _MASK64)) + 0x9E3779B97F4A7C15 & _MASK64
            x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9 & _MASK64
            x = (x ^ (x >> 27)) * 0x94D049BB133111EB & _MASK64
            x ^= x >> 31
        return x & 0xFFFFFFFF

    def _plan(self, b: int, k_lo: int, k_hi: int, last_rx_s: float) -> _Plan | None:
        """Which profiles k_lo..k_hi-1 of batch b survive and when the batch arrives (None: all dropped)."""
        model = self.model
        u = uniforms_kernel(self._seed32(b, 0), self.batch_size + 1)  # drop per profile, then latency
        ks = np.arange(k_lo, k_hi, dtype=np.int64)
        first = k_lo - b * self.batch_size
        keep = u[first:first + ks.size] >= model.drop_prob
        if self._drop_bursts:
            keep &= ~self._burst_mask(ks)
        self.dropped_profiles += int(ks.size - keep.sum())
        if not keep.any():
            return None
        ks = ks[keep]
        t_true = self._true_time_s(ks)
        latency_s = model.latency_min_s + float(u[-1]) * (model.latency_max_s - model.latency_min_s)
        t_rx = float(t_true[-1]) + latency_s
        for s0, s1 in self._stalls:
            if s0 <= t_rx < s1:
                t_rx = s1 + latency_s
        return _Plan(b, ks, t_true, max(t_rx, last_rx_s))

    def _measure(self, plan: _Plan, p_mm: np.ndarray | None = None,
                 window: SurfaceWindow | None = None) -> ProfileBatch:
        """The planned batch's profiles: the world sampled at each profile's exposure time."""
        if p_mm is None:
            p_mm = self.world.belt.position_mm(plan.t_true_s)
        h_mm = self.optics.measure(p_mm, self.model, plan.ks - plan.b * self.batch_size, self.batch_size,
                                   self._seed32(plan.b, 1), window=window)
        counts = encode_heights(h_mm, self.geometry)
        t_cam = np.rint((self.clock_offset_s + plan.ks / self.rate_hz) / CAMERA_TICK_S) * CAMERA_TICK_S
        return ProfileBatch(seq=((self.seq_start + plan.ks) % SEQ_MODULUS).astype(np.uint32), t_cam_s=t_cam,
                            range_mm=decode_counts(counts, self.geometry), t_rx_s=plan.t_rx_s)

    def profiles_between(self, t_start_s: float, t_end_s: float) -> list[ProfileBatch]:
        """Offline: the batches of all profiles exposed at true times in [t_start_s, t_end_s), in order.

        The first and last batch may be partial (only their profiles inside the span).
        """
        if not (math.isfinite(t_start_s) and math.isfinite(t_end_s)) or t_end_s < t_start_s:
            raise ValueError(f"profiles_between needs finite t_start_s <= t_end_s, got {t_start_s}, "
                             f"{t_end_s}")
        self._ensure_ref(t_start_s)
        k_lo, k_hi = self._k_at_or_after(t_start_s), self._k_at_or_after(t_end_s)
        if k_hi - k_lo > MAX_OFFLINE_PROFILES:
            raise ValueError(f"profiles_between: {k_hi - k_lo} profiles asked for, more than the limit of "
                             f"{MAX_OFFLINE_PROFILES}; split the span")
        out: list[ProfileBatch] = []
        last_rx_s = -math.inf
        n_b = self.batch_size
        for b in range(k_lo // n_b, (k_hi - 1) // n_b + 1) if k_hi > k_lo else ():
            plan = self._plan(b, max(k_lo, b * n_b), min(k_hi, (b + 1) * n_b), last_rx_s)
            if plan is not None:
                last_rx_s = plan.t_rx_s
                out.append(self._measure(plan))
        self.delivered_batches += len(out)
        return out

    # ---- realtime mode -------------------------------------------------------------------------------

    async def start(self) -> None:
        """Start the free-running stream on the wall clock (clock.now_s() is true time)."""
        if self._task is not None and not self._task.done():
            raise CameraError("SimRanger.start(): already running")
        await asyncio.to_thread(warm_up)  # not at the first batch, on the event loop
        self._ensure_ref(clock.now_s())
        self._queue = asyncio.Queue(maxsize=self.queue_maxsize + 1)  # +1: room for the end marker
        self._task = asyncio.create_task(self._produce(), name="sim-ranger")

    async def stop(self) -> None:
        """Stop the stream; batches() ends after what is already queued. Safe to call twice."""
        task, self._task = self._task, None
        if task is None:
            return
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        assert self._queue is not None
        self._queue.put_nowait(_END)  # the queue holds one item more than queue_maxsize for this

    def _put(self, item: object) -> None:
        """Queue an item; the bound is queue_maxsize batches, the oldest is discarded when full."""
        q = self._queue
        assert q is not None
        while q.qsize() >= self.queue_maxsize:
            old = q.get_nowait()
            if isinstance(old, ProfileBatch):
                self.overflow_batches += 1
        q.put_nowait(item)

    async def _produce(self) -> None:
        try:
            n_b = self.batch_size
            k = self._k_at_or_after(clock.now_s())
            b = k // n_b
            last_rx_s = -math.inf
            while True:
                # The camera exposes on time whatever its host does: batches this task is too late for
                # beyond what the host queue holds are lost as overflow (a seq gap for the consumer), never
                # imaged late of a belt that has moved on.
                behind_b = self._k_at_or_after(clock.now_s()) // n_b - b
                if behind_b > self.queue_maxsize:
                    lost = behind_b - self.queue_maxsize
                    self.overflow_batches += lost
                    b += lost
                    k = b * n_b
                k_end = (b + 1) * n_b
                plan = self._plan(b, k, k_end, last_rx_s)
                k, b = k_end, b + 1
                if plan is None:
                    continue
                last_rx_s = plan.t_rx_s
                # One wake-up per batch, at its arrival: the world is sampled then, 0.3-3 ms after the
                # exposures, so an item placed meanwhile is seen as a real camera would see it.
                await asyncio.sleep(max(plan.t_rx_s - clock.now_s(), 0.0))
                p_mm = self.world.belt.position_mm(plan.t_true_s)
                window = None
                if self.optics.needs_render(p_mm):
                    # A render takes tens of ms: keep it off the event loop (World is thread-safe), and
                    # measure on what it rendered, the world as it was 0-3 ms after the exposures, even if
                    # the robot placed something meanwhile (rendering again here would be on the loop).
                    window = await asyncio.to_thread(self.optics.prepare, p_mm)
                self._put(self._measure(plan, p_mm, window))
                self.delivered_batches += 1
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self._put(_Failure(exc))
            self._task = None

    async def batches(self) -> AsyncIterator[ProfileBatch]:  # type: ignore[override]
        """Batches in camera order until stop(); CameraError if the simulation itself failed."""
        q = self._queue
        if q is None:
            raise CameraError("SimRanger.batches(): call start() first")
        while True:
            item = await q.get()
            if item is _END:
                return
            if isinstance(item, _Failure):
                raise CameraError(f"simulated Ranger stream failed: {type(item.exc).__name__}: {item.exc}") \
                    from item.exc
            yield item
