# Safe reading of .npz archives from disk: size limits checked before decompression, never a pickle.
"""One loader for every .npz format of the project (scan files, templates, recorded camera streams).

It refuses, with an NpzProblem saying what is wrong (without the path: callers add the path and their own
wording): a missing or unreadable file, anything but a regular file (a FIFO would block the read for ever),
a file over the byte limit, a bare .npy array, a member that is not a .npy array (a raw or nested member), a
member whose declared shape exceeds its element limit or whose uncompressed size exceeds what that shape
can need (both checked from the zip directory and the .npy header, before anything is decompressed), a
pickled object array, and a damaged archive. Callers then check keys, dtypes and shapes of their format.
"""

from __future__ import annotations

import os
import stat
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

MAX_ITEM_BYTES = 16          # complex128, the widest plain dtype numpy writes without a pickle
HEADER_BYTES = 64 * 1024     # a .npy header (magic, dict, padding), with room to spare


class NpzProblem(ValueError):
    """Why an archive cannot be read. ``kind`` is one of: missing, unreadable, too_big, not_npz,
    member_too_big, refused, damaged."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def member_shape(npz: np.lib.npyio.NpzFile, key: str) -> tuple[int, ...] | None:
    """Shape declared in a member's .npy header, read without loading its data (None if unreadable)."""
    try:
        with npz.zip.open(key + ".npy") as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, _, _ = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, _, _ = np.lib.format.read_array_header_2_0(fh)
            return tuple(int(s) for s in shape)
    except (KeyError, ValueError, OSError, zipfile.BadZipFile):
        return None


def load_npz(path: str | os.PathLike[str], *, max_file_bytes: int, default_max_elements: int,
             max_elements: Mapping[str, int] | None = None,
             required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Every member of the archive as an array; raises NpzProblem for anything unsafe or damaged, or for a
    `required` member that is not there (kind "keys")."""
    p = Path(path)
    limits = max_elements or {}
    try:
        st = p.stat()
    except FileNotFoundError:
        raise NpzProblem("missing", "no such file") from None
    except OSError as exc:
        raise NpzProblem("unreadable", f"cannot read: {exc.strerror or exc}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise NpzProblem("unreadable", "not a regular file")
    size = st.st_size
    if size > max_file_bytes:
        raise NpzProblem("too_big", f"file is {size} bytes, more than the limit of {max_file_bytes}")
    try:
        loaded = np.load(p, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise NpzProblem("not_npz", "not an .npz archive (a bare .npy array?)")
        with loaded as npz:
            _check_members(npz, limits, default_max_elements)
            for key in npz.files:
                shape = member_shape(npz, key)
                limit = limits.get(key, default_max_elements)
                if shape is not None and int(np.prod(shape, dtype=np.int64)) > limit:
                    raise NpzProblem("member_too_big",
                                     f"key {key!r} has shape {shape}, more than {limit} elements")
            arrays = {key: npz[key] for key in npz.files}
    except NpzProblem:
        raise
    except ValueError as exc:
        # numpy raises ValueError for pickled object arrays under allow_pickle=False, and damaged headers.
        raise NpzProblem("refused", f"refused: {exc}") from exc
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, KeyError) as exc:
        raise NpzProblem("damaged", f"not a readable .npz archive ({type(exc).__name__}: {exc})") from exc
    missing = [k for k in required if k not in arrays]
    if missing:
        raise NpzProblem("keys", f"missing key(s) {', '.join(missing)}; found {sorted(arrays)}")
    return arrays


def _check_members(npz: np.lib.npyio.NpzFile, limits: Mapping[str, int], default_max_elements: int) -> None:
    """Every member a .npy array whose uncompressed size its element limit bounds (zip directory only)."""
    for info in npz.zip.infolist():
        name = info.filename
        if info.is_dir() or not name.endswith(".npy") or "/" in name:
            raise NpzProblem("refused", f"member {name!r} is not a .npy array")
        key = name[: -len(".npy")]
        limit = limits.get(key, default_max_elements)
        if info.file_size > limit * MAX_ITEM_BYTES + HEADER_BYTES:
            raise NpzProblem("member_too_big", f"key {key!r} is {info.file_size} bytes uncompressed, more "
                             f"than {limit} elements can need")
