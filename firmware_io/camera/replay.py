# Replay backend: record a camera's profile stream to .npz and play it back as a RangeCamera.
"""Recorded profile streams.

File format (.npz written with numpy, read with allow_pickle=False):

- ``format``: the string "profile-stream"; ``format_version``: int (currently 1).
- ``seq``: uint32 [N], the camera's profile counters; ``t_cam_s``: float64 [N], camera-clock exposure times.
- ``counts``: uint16 [N, n_cols], the wire heights (0 = no data), decoded with the geometry below.
- ``batch_start``: int64 [B], index of each batch's first profile (0 first, strictly increasing, < N);
  ``t_rx_s``: float64 [B], host receive time of each batch (clock.now_s() base, non-decreasing).
- ``n_cols`` (int), ``y_pitch_mm``, ``z_mm_per_count`` (float), ``z_offset_count`` (int): CameraGeometry.

ReplayCamera plays the batches back in order with their recorded stamps. realtime=True paces them by the
recorded t_rx_s deltas from the moment batches() starts; otherwise they come as fast as they are read.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
from collections.abc import AsyncIterator, Iterable
from pathlib import Path

import numpy as np

from firmware_io.camera.base import CameraGeometry, ProfileBatch, RangeCamera, decode_counts, encode_heights
from firmware_io.errors import CameraError
from firmware_io.runtime import clock
from firmware_io.runtime.atomic import atomic_write
from firmware_io.runtime.npz_safe import NpzProblem, load_npz
from firmware_io.runtime.tasks import wait_within

FORMAT_NAME = "profile-stream"
FORMAT_VERSION = 1
MAX_PROFILES = 20_000_000  # 5.5 h at 1 kHz: far beyond any test or benchmark recording
MAX_COUNT_ELEMENTS = 400_000_000  # 800 MB of uint16 once loaded
MAX_FILE_BYTES = 1024 * 1024 * 1024
MAX_COLS = 8192
SCALAR_KEYS = ("n_cols", "y_pitch_mm", "z_mm_per_count", "z_offset_count", "format", "format_version")
ARRAY_KEYS = ("seq", "t_cam_s", "counts", "batch_start", "t_rx_s")


class ReplayFileError(CameraError):
    """A recorded profile stream could not be read or written (the message names the file)."""


def record_batches(path: str | os.PathLike[str], geometry: CameraGeometry,
                   batches: Iterable[ProfileBatch]) -> Path:
    """Write batches (as a camera delivered them) to a recording, atomically; returns the path."""
    p = Path(path)
    seqs, t_cams, counts, starts, t_rxs = [], [], [], [], []
    n = 0
    for k, b in enumerate(batches):
        rng = np.asarray(b.range_mm)
        m = len(b)
        if m < 1 or rng.shape != (m, geometry.n_cols) or np.shape(b.t_cam_s) != (m,):
            raise ReplayFileError(f"{p}: batch {k} has {m} profiles, range_mm {rng.shape}, t_cam_s "
                                  f"{np.shape(b.t_cam_s)}; expected n >= 1, (n, {geometry.n_cols}), (n,)")
        if not math.isfinite(b.t_rx_s):
            raise ReplayFileError(f"{p}: batch {k} has a non-finite t_rx_s {b.t_rx_s!r}")
        seqs.append(np.asarray(b.seq, np.uint32))
        t_cams.append(np.asarray(b.t_cam_s, np.float64))
        counts.append(encode_heights(rng, geometry))
        starts.append(n)
        t_rxs.append(float(b.t_rx_s))
        n += m
    arrays = {
        "format": np.array(FORMAT_NAME),
        "format_version": np.int64(FORMAT_VERSION),
        "seq": np.concatenate(seqs) if seqs else np.zeros(0, np.uint32),
        "t_cam_s": np.concatenate(t_cams) if t_cams else np.zeros(0, np.float64),
        "counts": np.concatenate(counts) if counts else np.zeros((0, geometry.n_cols), np.uint16),
        "batch_start": np.asarray(starts, np.int64),
        "t_rx_s": np.asarray(t_rxs, np.float64),
        "n_cols": np.int64(geometry.n_cols),
        "y_pitch_mm": np.float64(geometry.y_pitch_mm),
        "z_mm_per_count": np.float64(geometry.z_mm_per_count),
        "z_offset_count": np.int64(geometry.z_offset_count),
    }
    try:
        atomic_write(p, lambda fh: np.savez_compressed(fh, **arrays))
    except OSError as exc:
        raise ReplayFileError(f"{p}: cannot write recording: {exc.strerror or exc}") from exc
    return p


def _scalar(p: Path, arrays: dict[str, np.ndarray], key: str, kinds: str) -> float | int | str:
    a = arrays[key]
    if a.shape != () or a.dtype.kind not in kinds:
        raise ReplayFileError(f"{p}: key {key!r} must be a scalar of kind {kinds!r}, got {a.dtype} {a.shape}")
    return a.item()


def _array(p: Path, arrays: dict[str, np.ndarray], key: str, dtype: type, ndim: int) -> np.ndarray:
    a = arrays[key]
    if a.dtype != np.dtype(dtype) or a.ndim != ndim:
        raise ReplayFileError(f"{p}: key {key!r} must be {np.dtype(dtype)} {ndim}-D, got {a.dtype} "
                              f"{a.ndim}-D {a.shape}")
    return a


def load_recording(path: str | os.PathLike[str]) -> tuple[CameraGeometry, list[ProfileBatch]]:
    """Read and validate a recording; any problem raises ReplayFileError naming the file and the fault."""
    p = Path(path)
    try:
        arrays = load_npz(p, max_file_bytes=MAX_FILE_BYTES, default_max_elements=MAX_PROFILES,
                          max_elements={"counts": MAX_COUNT_ELEMENTS}, required=(*SCALAR_KEYS, *ARRAY_KEYS))
    except NpzProblem as exc:
        what = "cannot open recording: no such file" if exc.kind == "missing" else str(exc)
        raise ReplayFileError(f"{p}: {what}") from exc
    return _validate(p, arrays)


def _validate(p: Path, a: dict[str, np.ndarray]) -> tuple[CameraGeometry, list[ProfileBatch]]:
    if _scalar(p, a, "format", "U") != FORMAT_NAME:
        raise ReplayFileError(f"{p}: format is {a['format'].item()!r}, not {FORMAT_NAME!r}")
    version = _scalar(p, a, "format_version", "iu")
    if version != FORMAT_VERSION:
        raise ReplayFileError(f"{p}: format_version {version} is not supported (this reader reads "
                              f"{FORMAT_VERSION})")
    n_cols = _scalar(p, a, "n_cols", "iu")
    if not 1 <= n_cols <= MAX_COLS:
        raise ReplayFileError(f"{p}: n_cols = {n_cols} outside 1..{MAX_COLS}")
    try:
        geometry = CameraGeometry(int(n_cols), float(_scalar(p, a, "y_pitch_mm", "f")),
                                  float(_scalar(p, a, "z_mm_per_count", "f")),
                                  int(_scalar(p, a, "z_offset_count", "iu")))
    except ValueError as exc:
        raise ReplayFileError(f"{p}: invalid geometry: {exc}") from exc
    if not (math.isfinite(geometry.y_pitch_mm) and math.isfinite(geometry.z_mm_per_count)):
        raise ReplayFileError(f"{p}: geometry pitches must be finite, got {geometry}")
    seq = _array(p, a, "seq", np.uint32, 1)
    t_cam = _array(p, a, "t_cam_s", np.float64, 1)
    counts = _array(p, a, "counts", np.uint16, 2)
    starts = _array(p, a, "batch_start", np.int64, 1)
    t_rx = _array(p, a, "t_rx_s", np.float64, 1)
    n = seq.shape[0]
    if t_cam.shape != (n,) or counts.shape != (n, n_cols):
        raise ReplayFileError(f"{p}: seq {seq.shape}, t_cam_s {t_cam.shape} and counts {counts.shape} "
                              f"disagree; expected ({n},), ({n},), ({n}, {n_cols})")
    if t_rx.shape != starts.shape:
        raise ReplayFileError(f"{p}: batch_start {starts.shape} and t_rx_s {t_rx.shape} disagree")
    if n and (starts.size == 0 or starts[0] != 0 or np.any(np.diff(starts) <= 0) or starts[-1] >= n):
        raise ReplayFileError(f"{p}: batch_start must start at 0 and increase strictly below {n}")
    if not n and starts.size:
        raise ReplayFileError(f"{p}: {starts.size} batches but no profiles")
    if not (np.isfinite(t_cam).all() and np.isfinite(t_rx).all()):
        raise ReplayFileError(f"{p}: t_cam_s and t_rx_s must be finite")
    if np.any(np.diff(t_rx) < 0):
        raise ReplayFileError(f"{p}: t_rx_s goes backwards at batch {int(np.argmax(np.diff(t_rx) < 0)) + 1}")
    ends = np.append(starts[1:], n)
    batches = [ProfileBatch(seq=seq[s:e].copy(), t_cam_s=t_cam[s:e].copy(),
                            range_mm=decode_counts(counts[s:e], geometry), t_rx_s=float(r))
               for s, e, r in zip(starts, ends, t_rx, strict=True)]
    return geometry, batches


class ReplayCamera(RangeCamera):
    """Plays back a recording made by record_batches; the stream ends when the recording does."""

    def __init__(self, path: str | os.PathLike[str], *, realtime: bool = False) -> None:
        self.path = Path(path)
        self.realtime = bool(realtime)
        self.geometry, self._batches = load_recording(self.path)
        self._started = False
        self._stopped = asyncio.Event()

    def __len__(self) -> int:
        return len(self._batches)

    async def start(self) -> None:
        self._started = True
        self._stopped = asyncio.Event()

    async def stop(self) -> None:
        self._stopped.set()

    async def batches(self) -> AsyncIterator[ProfileBatch]:  # type: ignore[override]
        """The recorded batches in order; realtime mode waits out the recorded receive-time gaps."""
        if not self._started:
            raise CameraError(f"{self.path}: ReplayCamera.batches(): call start() first")
        wall0 = clock.monotonic_s()
        t_rx0 = self._batches[0].t_rx_s if self._batches else 0.0
        for b in self._batches:
            if self._stopped.is_set():
                return
            delay_s = (wall0 + (b.t_rx_s - t_rx0) - clock.monotonic_s()) if self.realtime else 0.0
            if delay_s > 0:
                with contextlib.suppress(TimeoutError):
                    await wait_within(self._stopped.wait(), delay_s)
                if self._stopped.is_set():
                    return
            else:
                await asyncio.sleep(0)  # let others run between batches of a fast replay
            yield b
