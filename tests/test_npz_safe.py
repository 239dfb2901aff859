# The shared safe .npz loader: every refusal kind, checked before anything large is decompressed.
from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest

from firmware_io.runtime.npz_safe import NpzProblem, load_npz

LIMITS = {"max_file_bytes": 10_000_000, "default_max_elements": 1000}


def _kind(path, **kw) -> str:
    with pytest.raises(NpzProblem) as info:
        load_npz(path, **{**LIMITS, **kw})
    return info.value.kind


def test_reads_every_member(tmp_path):
    path = tmp_path / "ok.npz"
    np.savez_compressed(path, a=np.arange(5), b=np.float64(2.5))
    arrays = load_npz(path, **LIMITS)
    assert sorted(arrays) == ["a", "b"]
    np.testing.assert_array_equal(arrays["a"], np.arange(5))


def test_refusals_by_kind(tmp_path):
    assert _kind(tmp_path / "none.npz") == "missing"
    big = tmp_path / "big.npz"
    np.savez(big, a=np.zeros(2000))
    assert _kind(big) == "member_too_big"
    assert _kind(big, max_file_bytes=100) == "too_big"
    load_npz(big, **LIMITS, max_elements={"a": 5000})  # a per-key limit lifts the default
    bare = tmp_path / "bare.npz"
    with open(bare, "wb") as fh:
        np.save(fh, np.zeros(3))
    assert _kind(bare) == "not_npz"
    pickled = tmp_path / "pickle.npz"
    np.savez(pickled, a=np.array([{"x": 1}], dtype=object))
    assert _kind(pickled) == "refused"
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 not really a zip")
    assert _kind(junk) == "damaged"


def test_declared_shape_is_checked_before_decompression(tmp_path):
    # A member whose header claims 10^12 elements but whose body is tiny (a zip bomb's promise).
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False,
                                                  "shape": (1_000_000, 1_000_000)})
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("a.npy", np.lib.format.MAGIC_PREFIX + b"\x01\x00" + header.getvalue()[8:])
    assert _kind(path) == "member_too_big"


def test_required_members_are_named_when_missing(tmp_path):
    p = tmp_path / "a.npz"
    np.savez(p, a=np.zeros(3), b=np.ones(2))
    arrays = load_npz(p, max_file_bytes=1 << 20, default_max_elements=10, required=("a", "b"))
    assert set(arrays) == {"a", "b"}
    with pytest.raises(NpzProblem, match=r"missing key\(s\) c, d; found \['a', 'b'\]") as info:
        load_npz(p, max_file_bytes=1 << 20, default_max_elements=10, required=("a", "c", "d"))
    assert info.value.kind == "keys"
