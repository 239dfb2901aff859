# The scan-file reader against good and malformed files.
from __future__ import annotations

import io
import pickle
import zipfile

import numpy as np
import pytest

from appliance.errors import ScanFileError
from appliance.scanfile import MAX_SCAN_PIXELS, Scan, read_scan, write_scan


def _good(shape=(20, 30)) -> dict:
    r = np.full(shape, 5.0, np.float32)
    r[3, 4] = np.nan
    return {"range_mm": r, "x_pitch_mm": np.float64(0.5), "y_pitch_mm": np.float64(1.4)}


def test_round_trip_keeps_data_and_metadata(tmp_path):
    arrays = _good()
    scan = Scan(arrays["range_mm"], 0.5, 1.4, {"frame": "scanner", "belt_x0_mm": 12.5})
    path = write_scan(tmp_path / "a.npz", scan)
    back = read_scan(path)
    np.testing.assert_array_equal(back.range_mm, scan.range_mm)
    assert (back.x_pitch_mm, back.y_pitch_mm) == (0.5, 1.4)
    assert back.meta["frame"] == "scanner"
    assert back.meta["belt_x0_mm"] == 12.5
    assert not list(tmp_path.glob(".*.tmp")), "temporary file left behind"


@pytest.mark.parametrize(
    ("mutate", "expect"),
    [
        (lambda a: a.pop("range_mm"), "missing key"),
        (lambda a: a.pop("y_pitch_mm"), "missing key"),
        (lambda a: a.update(range_mm=a["range_mm"].astype(np.float64)), "float32"),
        (lambda a: a.update(range_mm=np.zeros(10, np.float32)), "2-D"),
        (lambda a: a.update(range_mm=np.zeros((0, 5), np.float32)), "empty"),
        (lambda a: a.update(x_pitch_mm=np.float64(np.nan)), "positive finite"),
        (lambda a: a.update(x_pitch_mm=np.float64(-1.0)), "positive finite"),
        (lambda a: a.update(y_pitch_mm=np.array([0.5, 0.5])), "scalar"),
    ],
)
def test_malformed_files_are_refused_with_file_named(tmp_path, mutate, expect):
    arrays = _good()
    mutate(arrays)
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(ScanFileError) as info:
        read_scan(path)
    assert str(path) in str(info.value)
    assert expect in str(info.value)


def test_pickle_inside_is_refused(tmp_path):
    arrays = _good()
    arrays["evil"] = np.array([{"a": 1}], dtype=object)
    path = tmp_path / "pickle.npz"
    np.savez(path, **arrays)
    with pytest.raises(ScanFileError, match="refused"):
        read_scan(path)


def test_huge_declared_array_is_refused_without_loading(tmp_path):
    # Build an archive whose range_mm header declares more pixels than the limit, with a tiny body.
    side = int(np.sqrt(MAX_SCAN_PIXELS)) + 10
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f4", "fortran_order": False, "shape": (side, side)}
    )
    path = tmp_path / "huge.npz"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("range_mm.npy", np.lib.format.MAGIC_PREFIX + b"\x01\x00" + header.getvalue()[8:])
        for key in ("x_pitch_mm", "y_pitch_mm"):
            buf = io.BytesIO()
            np.save(buf, np.float64(0.5))
            zf.writestr(key + ".npy", buf.getvalue())
    with pytest.raises(ScanFileError, match="more than"):
        read_scan(path)


@pytest.mark.parametrize("content", [b"", b"not a zip at all", pickle.dumps({"range_mm": 1})])
def test_garbage_files_are_refused(tmp_path, content):
    path = tmp_path / "garbage.npz"
    path.write_bytes(content)
    with pytest.raises(ScanFileError) as info:
        read_scan(path)
    assert str(path) in str(info.value)


def test_truncated_archive_is_refused(tmp_path):
    path = write_scan(tmp_path / "t.npz", Scan(np.random.rand(50, 50).astype(np.float32), 0.5, 0.5))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ScanFileError):
        read_scan(path)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ScanFileError, match="no such scan file"):
        read_scan(tmp_path / "nope.npz")
