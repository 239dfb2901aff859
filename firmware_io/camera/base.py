# The range-camera interface every backend (simulated Ranger, replay, a real camera) implements.
from __future__ import annotations

import abc
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np

# Ranger-style wire format: one uint16 per column; 0 means "no data" (no laser peak found).
NO_DATA_COUNT = 0


@dataclass(frozen=True)
class CameraGeometry:
    """Fixed properties of one camera's profiles.

    Column j of a profile lies at y_scan_mm = j * y_pitch_mm across the belt. Heights are reported on the
    wire as counts: height_mm = (count - z_offset_count) * z_mm_per_count, count 0 = no data.
    """

    n_cols: int
    y_pitch_mm: float
    z_mm_per_count: float
    z_offset_count: int = 41  # count of the belt surface: 2 mm of headroom keeps belt noise signed

    def __post_init__(self) -> None:
        if self.n_cols < 1 or self.y_pitch_mm <= 0 or self.z_mm_per_count <= 0 or self.z_offset_count < 1:
            raise ValueError(f"invalid camera geometry {self}")


@dataclass
class ProfileBatch:
    """A run of consecutive profiles as the camera delivered them in one transfer.

    seq:      uint32[n], the camera's profile counter (a gap means profiles were dropped).
    t_cam_s:  float64[n], exposure time of each profile on the camera's own clock.
    range_mm: float32[n, n_cols], height above the belt, NaN = no data.
    t_rx_s:   host time (the python-can timestamp base, clock.now_s()) at which the batch arrived.
    """

    seq: np.ndarray
    t_cam_s: np.ndarray
    range_mm: np.ndarray
    t_rx_s: float

    def __len__(self) -> int:
        return int(self.seq.shape[0])


def decode_counts(counts: np.ndarray, geometry: CameraGeometry) -> np.ndarray:
    """Wire counts (uint16) to float32 heights in mm, the no-data sentinel to NaN."""
    c = np.asarray(counts)
    out = (c.astype(np.float32) - np.float32(geometry.z_offset_count)) * np.float32(geometry.z_mm_per_count)
    out[c == NO_DATA_COUNT] = np.nan
    return out


def encode_heights(range_mm: np.ndarray, geometry: CameraGeometry) -> np.ndarray:
    """Float heights (NaN = no data) to wire counts; the inverse of decode_counts up to quantisation."""
    h = np.asarray(range_mm, dtype=np.float64)
    counts = np.rint(h / geometry.z_mm_per_count) + geometry.z_offset_count
    valid = np.isfinite(counts)
    # A finite height below the window floor saturates at count 1: it must not turn into "no data".
    counts = np.where(valid, np.clip(np.where(valid, counts, 1), 1, 65535), NO_DATA_COUNT)
    return counts.astype(np.uint16)


class RangeCamera(abc.ABC):
    """A laser-stripe range camera that streams profiles on its own free-running clock."""

    geometry: CameraGeometry

    @abc.abstractmethod
    async def start(self) -> None:
        """Open the device and start acquisition."""

    @abc.abstractmethod
    async def stop(self) -> None:
        """Stop acquisition and release the device; safe to call twice."""

    @abc.abstractmethod
    def batches(self) -> AsyncIterator[ProfileBatch]:
        """Profile batches in camera order until stop(); raises CameraError if the stream fails."""
