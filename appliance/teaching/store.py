# The template store on local flash: one checksummed, compressed file per product, written atomically.
"""Template files.

``<state dir>/templates/<product>.template.npz``: a compressed numpy archive (never pickled) holding

- ``kind`` = "appliance-template" (so a foreign .npz is recognised), ``format_version`` (int),
  ``product`` (the label), ``checksum`` (SHA-256 hex over the canonical bytes of every other member:
  for each key in sorted order, the key, dtype, shape and C-order bytes);
- the template's arrays (see ``FIELDS``).

Format versions: 1 has ``FIELDS_V1``; 2 adds ``stage_registration_json`` (each stage's registration: how
many equally good turns there were and which was taken; a JSON list, one object per stage); 3 adds the
component kinds (appliance.teaching.template.KIND_FIELDS: every kind's name and learned component, and the
kind each stage added); 4 adds ``stage_unknown`` (each stage's pixels its scans did not see) and no longer
writes the first kind a second time as the ``component_*`` members. Every version up to FORMAT_VERSION
loads; a version-1 template's stages have no registration record, a version-1 or -2 template has one kind,
"component", and a template before version 4 records no unknown pixels.

Writes go through firmware_io.runtime.atomic.atomic_write with keep_previous=True, so the version being
replaced stays as ``<file>.prev`` for rollback. Loading refuses anything unexpected with one TemplateError
naming the file and the problem; it never falls back to ``.prev`` on its own.

A label starts with a letter or digit (a leading dot would make a hidden file the listing skips).

Kills: writes and rollbacks hold the directory's lock (``templates/.lock``). Opening a store removes the
temporary files a killed write left (appliance.config.statedir.remove_strays, logged). A rollback first
hard-links the version it goes back to as ``.<file>.rollback``, then makes the current one ``.prev`` and
renames the staged one over the file: killed anywhere, every version is still under a name, and the next
opening finishes the rollback (logged).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from pathlib import Path
from typing import BinaryIO

import numpy as np
import structlog

from appliance.config.statedir import remove_strays, store_lock
from appliance.errors import TemplateError
from appliance.teaching.template import (
    KIND_FIELDS,
    LearnedComponent,
    StageRegistration,
    StageTemplate,
    Template,
    kind_arrays,
    kinds_from_arrays,
)
from firmware_io.runtime.atomic import PREVIOUS_SUFFIX, atomic_write, fsync_dir
from firmware_io.runtime.npz_safe import NpzProblem, load_npz

log = structlog.get_logger(__name__)

KIND = "appliance-template"
FORMAT_VERSION = 4
SUFFIX = ".template.npz"
SUBDIR = "templates"
LABEL_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
LOCK_NAME = ".lock"
ROLLBACK_SUFFIX = ".rollback"  # .<file>.rollback: the version an unfinished rollback goes back to
MAX_TEMPLATE_FILE_BYTES = 256 * 1024 * 1024
MAX_MEMBER_ELEMENTS = 64_000_000  # per array, checked from its header before decompression
MAX_PIXELS = 16_000_000          # per image: a 2 m x 2 m substrate at 0.5 mm
MAX_STAGES = 64
DEFAULT_STATE_DIR = "state"

# key -> (dtype kind or exact dtype, ndim); shapes are cross-checked in _validate_shapes.
FIELDS_V1: dict[str, tuple[str, int]] = {
    "kind": ("U", 0),
    "format_version": ("i", 0),
    "product": ("U", 0),
    "checksum": ("U", 0),
    "pitch_mm": ("f8", 0),
    "substrate_mm": ("f4", 2),
    "substrate_mask": ("b1", 2),
    "substrate_origin_mm": ("f8", 1),
    "stage_holes": ("b1", 3),
    "stage_diff_mm": ("f4", 3),
    "stage_placements": ("f8", 2),     # [n, 3]: x_mm, y_mm, theta_deg
    "stage_fit": ("f8", 2),            # [n, 4]: scale, residual_frac, threshold_mm, noise_mm
    "component_mask": ("b1", 2),
    "component_origin_mm": ("f8", 1),
    "component_ref_mm": ("f8", 1),
    "component_symmetry": ("i", 0),
    "component_orientation_deg": ("f8", 0),
    "component_thickness_mm": ("f8", 0),
    "method": ("U", 0),
    "created_unix_s": ("f8", 0),
    "source_json": ("U", 0),
}
FIELDS_V2: dict[str, tuple[str, int]] = {**FIELDS_V1, "stage_registration_json": ("U", 0)}
FIELDS_V3: dict[str, tuple[str, int]] = {**FIELDS_V2, **KIND_FIELDS}
COMPONENT_FIELDS = tuple(k for k in FIELDS_V1 if k.startswith("component_"))  # the first kind, until 3
FIELDS: dict[str, tuple[str, int]] = {**{k: v for k, v in FIELDS_V3.items() if k not in COMPONENT_FIELDS},
                                      "stage_unknown": ("b1", 3)}  # [n, H, W]
FIELDS_BY_VERSION = {1: FIELDS_V1, 2: FIELDS_V2, 3: FIELDS_V3, 4: FIELDS}


def default_state_dir() -> Path:
    """$STATE_DIRECTORY (systemd's StateDirectory=; the first if several) or ./state."""
    env = os.environ.get("STATE_DIRECTORY", "")
    first = env.split(":")[0].strip()
    return Path(first) if first else Path(DEFAULT_STATE_DIR)


def check_label(product: str) -> str:
    if not isinstance(product, str) or not LABEL_RE.fullmatch(product):
        raise TemplateError(f"invalid product label {product!r}: use 1 to 64 of A-Z a-z 0-9 _ . -, "
                            "starting with a letter or digit")
    return product


def checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        if key == "checksum":
            continue
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode() + b"\0" + a.dtype.str.encode() + b"\0" + repr(a.shape).encode() + b"\0")
        h.update(a.tobytes())
    return h.hexdigest()


def to_arrays(t: Template) -> dict[str, np.ndarray]:
    shape = t.shape
    arrays: dict[str, np.ndarray] = {
        "kind": np.str_(KIND),
        "format_version": np.int64(FORMAT_VERSION),
        "product": np.str_(t.product),
        "pitch_mm": np.float64(t.pitch_mm),
        "substrate_mm": np.ascontiguousarray(t.substrate_mm, np.float32),
        "substrate_mask": np.ascontiguousarray(t.substrate_mask, np.bool_),
        "substrate_origin_mm": np.asarray(t.substrate_origin_mm, np.float64),
        "stage_holes": np.stack([s.hole for s in t.stages]).astype(np.bool_),
        "stage_diff_mm": np.stack([s.diff_mm for s in t.stages]).astype(np.float32),
        "stage_placements": np.array([[s.x_mm, s.y_mm, s.theta_deg] for s in t.stages], np.float64),
        "stage_fit": np.array([[s.scale, s.residual_frac, s.threshold_mm, s.noise_mm] for s in t.stages],
                              np.float64),
        "stage_unknown": np.stack([np.zeros(shape, np.bool_) if s.unknown is None else s.unknown
                                   for s in t.stages]).astype(np.bool_),
        "method": np.str_(t.method),
        "created_unix_s": np.float64(t.created_unix_s),
        "source_json": np.str_(json.dumps(t.source, sort_keys=True, default=str)),
        "stage_registration_json": np.str_(json.dumps(
            [None if s.registration is None else s.registration.to_json() for s in t.stages])),
        **kind_arrays(t),
    }
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    arrays["checksum"] = np.asarray(np.str_(checksum(arrays)))
    return arrays


def write_arrays(fh: BinaryIO, arrays: dict[str, np.ndarray]) -> None:
    np.savez_compressed(fh, **arrays)


def _dtype_ok(a: np.ndarray, spec: str) -> bool:
    if len(spec) == 1:
        return a.dtype.kind == spec
    return a.dtype == np.dtype(spec)


def _validate_shapes(a: dict[str, np.ndarray]) -> str | None:
    shape = a["substrate_mm"].shape
    n = a["stage_holes"].shape[0]
    if not 1 <= shape[0] * shape[1] <= MAX_PIXELS:
        return f"substrate image of shape {shape} is empty or larger than {MAX_PIXELS} pixels"
    if not 1 <= n <= MAX_STAGES:
        return f"{n} stages (1 to {MAX_STAGES} allowed)"
    expected = {
        "substrate_mask": shape, "substrate_origin_mm": (2,), "stage_holes": (n, *shape),
        "stage_diff_mm": (n, *shape), "stage_placements": (n, 3), "stage_fit": (n, 4),
        "component_origin_mm": (2,), "component_ref_mm": (2,), "stage_unknown": (n, *shape),
    }
    for key, want in expected.items():
        if key in a and a[key].shape != want:
            return f"key {key!r} has shape {a[key].shape}, expected {want}"
    if "component_mask" in a:
        cm = a["component_mask"].shape
        if not 1 <= cm[0] * cm[1] <= MAX_PIXELS:
            return f"component mask of shape {cm} is empty or too large"
    return None


def _same_component(a: LearnedComponent, b: LearnedComponent) -> bool:
    return (a.mask.shape == b.mask.shape and bool(np.array_equal(a.mask, b.mask))
            and (a.origin_mm, a.ref_xy_mm, a.symmetry, a.orientation_deg, a.thickness_mm)
            == (b.origin_mm, b.ref_xy_mm, b.symmetry, b.orientation_deg, b.thickness_mm))


def from_arrays(a: dict[str, np.ndarray], where: str) -> Template:
    """Validated arrays -> Template (raises TemplateError naming ``where``)."""
    try:
        source = json.loads(str(a["source_json"]))
    except json.JSONDecodeError as exc:
        raise TemplateError(f"{where}: corrupt template: source_json is not JSON ({exc})") from exc
    pitch = float(a["pitch_mm"])
    holes, diffs = a["stage_holes"], a["stage_diff_mm"]
    n = holes.shape[0]
    registrations: list[StageRegistration | None] = [None] * n
    if "stage_registration_json" in a:
        try:
            raw = json.loads(str(a["stage_registration_json"]))
            if not isinstance(raw, list) or len(raw) != n:
                raise ValueError(f"expected a list of {n} stage records")
            registrations = [None if r is None else StageRegistration.from_json(r) for r in raw]
        except (ValueError, KeyError, TypeError) as exc:
            raise TemplateError(f"{where}: corrupt template: stage_registration_json: {exc}") from exc
    unknown = a.get("stage_unknown")
    stages = tuple(
        StageTemplate(hole=holes[k].copy(), diff_mm=diffs[k].copy(), x_mm=float(p[0]), y_mm=float(p[1]),
                      theta_deg=float(p[2]), scale=float(f[0]), residual_frac=float(f[1]),
                      threshold_mm=float(f[2]), noise_mm=float(f[3]), registration=registrations[k],
                      unknown=None if unknown is None or not unknown[k].any() else unknown[k].copy())
        for k, (p, f) in enumerate(zip(a["stage_placements"], a["stage_fit"], strict=True)))
    components: dict[str, LearnedComponent] | None = None
    if "component_kinds" in a:
        try:
            components, stage_kinds = kinds_from_arrays(a, pitch, n)
        except TemplateError as exc:
            raise TemplateError(f"{where}: {exc}") from exc
        stages = tuple(dataclasses.replace(s, component=kind) for s, kind in zip(stages, stage_kinds,
                                                                                 strict=True))
    comp = None
    if "component_mask" in a:
        comp = LearnedComponent(
            mask=a["component_mask"].copy(), pitch_mm=pitch,
            origin_mm=tuple(float(v) for v in a["component_origin_mm"]),  # type: ignore[arg-type]
            ref_xy_mm=tuple(float(v) for v in a["component_ref_mm"]),  # type: ignore[arg-type]
            symmetry=int(a["component_symmetry"]), orientation_deg=float(a["component_orientation_deg"]),
            thickness_mm=float(a["component_thickness_mm"]))
    if components is not None:
        first_name, first = next(iter(components.items()))
        # Format 3 stores the first kind twice (format 2's members stay what they were): both must say the
        # same, or the file was assembled from two templates.
        if comp is not None and not _same_component(first, comp):
            raise TemplateError(f"{where}: corrupt template: the component members and the first kind "
                                f"({first_name!r}) differ")
        comp = first
    assert comp is not None  # every version's fields hold the component members or the kinds
    try:
        return Template(product=str(a["product"]), pitch_mm=pitch, substrate_mm=a["substrate_mm"].copy(),
                        substrate_mask=a["substrate_mask"].copy(),
                        substrate_origin_mm=tuple(float(v) for v in a["substrate_origin_mm"]),  # type: ignore
                        stages=stages, component=comp, components=components, method=str(a["method"]),
                        created_unix_s=float(a["created_unix_s"]), source=source)
    except TemplateError as exc:
        raise TemplateError(f"{where}: {exc}") from exc


def read_template_file(path: Path, product: str | None = None) -> Template:
    """Read and fully validate one template file."""
    try:
        npz = load_npz(path, max_file_bytes=MAX_TEMPLATE_FILE_BYTES, default_max_elements=MAX_MEMBER_ELEMENTS)
    except NpzProblem as exc:
        if exc.kind == "missing":
            raise TemplateError(f"{path}: no such template file") from exc
        if exc.kind == "not_npz":
            raise TemplateError(f"{path}: not a template (a bare .npy array, not an .npz archive)") from exc
        if exc.kind in ("unreadable", "too_big"):
            raise TemplateError(f"{path}: cannot read template: {exc}") from exc
        raise TemplateError(f"{path}: corrupt template ({exc})") from exc
    keys = set(npz)
    if "kind" not in keys or npz["kind"].dtype.kind != "U" or str(npz["kind"]) != KIND:
        raise TemplateError(f"{path}: not a template (foreign file: no kind = {KIND!r})")
    version = npz["format_version"] if "format_version" in keys else None
    if version is None or version.shape != () or version.dtype.kind not in "iu":
        raise TemplateError(f"{path}: corrupt template: format_version missing or not an integer")
    if int(version) > FORMAT_VERSION:
        raise TemplateError(f"{path}: written by a newer version (template format {int(version)}; "
                            f"this software reads up to {FORMAT_VERSION})")
    if int(version) < 1:
        raise TemplateError(f"{path}: corrupt template: format_version {int(version)}")
    fields = FIELDS_BY_VERSION[int(version)]
    missing = sorted(set(fields) - keys)
    extra = sorted(keys - set(fields))
    if missing:
        raise TemplateError(f"{path}: corrupt template: missing key(s) {', '.join(missing)}")
    if extra:
        raise TemplateError(f"{path}: corrupt template: unexpected key(s) {', '.join(extra)}")
    arrays = {k: npz[k] for k in fields}
    for key, (spec, ndim) in fields.items():
        a = arrays[key]
        if a.ndim != ndim or not _dtype_ok(a, spec):
            raise TemplateError(f"{path}: corrupt template: key {key!r} is {a.dtype} with {a.ndim} "
                                f"dimension(s), expected {spec} with {ndim}")
    if str(arrays["checksum"]) != checksum(arrays):
        raise TemplateError(f"{path}: corrupt template: checksum mismatch (the file was damaged or edited)")
    problem = _validate_shapes(arrays)
    if problem:
        raise TemplateError(f"{path}: corrupt template: {problem}")
    if product is not None and str(arrays["product"]) != product:
        raise TemplateError(f"{path}: holds product {str(arrays['product'])!r}, not {product!r}")
    return from_arrays(arrays, str(path))


class TemplateStore:
    """Templates of every taught product in one state directory. Opening it repairs what a kill left (see
    the module's docstring)."""

    def __init__(self, state_dir: str | os.PathLike[str] | None = None):
        base = Path(state_dir) if state_dir is not None else default_state_dir()
        self.directory = base / SUBDIR
        self.recovered = self.recover()  # what opening repaired (each also logged)

    def path_for(self, product: str) -> Path:
        return self.directory / f"{check_label(product)}{SUFFIX}"

    def previous_path_for(self, product: str) -> Path:
        p = self.path_for(product)
        return p.with_name(p.name + PREVIOUS_SUFFIX)

    def products(self) -> list[str]:
        if not self.directory.is_dir():
            return []
        names = [p.name[: -len(SUFFIX)] for p in self.directory.iterdir()
                 if p.name.endswith(SUFFIX) and not p.name.startswith(".")]
        return sorted(n for n in names if LABEL_RE.fullmatch(n))

    def exists(self, product: str) -> bool:
        return self.path_for(product).is_file()

    def save(self, template: Template) -> Path:
        """Write the product's template atomically and durably; the version it replaces becomes .prev."""
        arrays = to_arrays(template)
        path = self.path_for(template.product)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            with store_lock(self.directory, LOCK_NAME):
                return atomic_write(path, lambda fh: write_arrays(fh, arrays), keep_previous=True)
        except OSError as exc:
            raise TemplateError(f"{path}: cannot write template: {exc.strerror or exc}") from exc

    def load(self, product: str, *, allow_previous: bool = False) -> Template:
        """The product's template. A damaged file is an error even when ``.prev`` exists (the message says
        so); ``allow_previous=True`` then loads the previous version instead."""
        return self.load_with_path(product, allow_previous=allow_previous)[0]

    def load_with_path(self, product: str, *, allow_previous: bool = False) -> tuple[Template, Path]:
        path = self.path_for(product)
        prev = self.previous_path_for(product)
        if not path.exists() and not prev.exists():
            raise TemplateError(f"unknown product {product!r}: no template {path} (teach it first)")
        try:
            if not path.exists():
                raise TemplateError(f"unknown product {product!r}: no template {path}")
            return read_template_file(path, product), path
        except TemplateError as exc:
            if not prev.exists():
                raise
            if not allow_previous:
                raise TemplateError(f"{exc} (the previous version {prev.name} exists and was not used: "
                                    f"roll back to it, or load it explicitly)") from exc
            try:
                return read_template_file(prev, product), prev
            except TemplateError as exc2:
                raise TemplateError(f"{exc}; and the previous version is unusable too: {exc2}") from exc2

    def rollback(self, product: str) -> Path:
        """Make the previous version current (the current one becomes .prev, so this can be undone)."""
        path = self.path_for(product)
        prev = self.previous_path_for(product)
        if not prev.exists():
            raise TemplateError(f"{product!r}: no previous template {prev} to roll back to")
        read_template_file(prev, product)  # never roll back to something that does not load
        try:
            with store_lock(self.directory, LOCK_NAME):
                staged = self._staged_rollback(path)
                staged.unlink(missing_ok=True)
                os.link(prev, staged)
                fsync_dir(self.directory)
                self._finish_rollback(path, staged)
        except OSError as exc:
            raise TemplateError(f"{path}: cannot roll back: {exc.strerror or exc}") from exc
        return path

    @staticmethod
    def _staged_rollback(path: Path) -> Path:
        return path.with_name(f".{path.name}{ROLLBACK_SUFFIX}")

    def _finish_rollback(self, path: Path, staged: Path) -> None:
        """From a staged rollback (``staged`` holds the version to go back to): the current file becomes
        .prev, the staged one the file. Each step can be repeated, so an interrupted run is finished by
        running it again."""
        prev = path.with_name(path.name + PREVIOUS_SUFFIX)
        if path.exists():
            prev_tmp = path.with_name(f".{path.name}{PREVIOUS_SUFFIX}.tmp")
            prev_tmp.unlink(missing_ok=True)
            os.link(path, prev_tmp)
            os.replace(prev_tmp, prev)
            prev_tmp.unlink(missing_ok=True)  # left when path and .prev were already one file
        os.replace(staged, path)
        fsync_dir(self.directory)

    def recover(self) -> list[str]:
        """Finish interrupted rollbacks and remove the temporary files of interrupted writes (each logged);
        returns what was done. A store that cannot be written now is left as it is (logged)."""
        done: list[str] = []
        try:
            staged = sorted(p for p in self.directory.iterdir()
                            if p.name.startswith(".") and p.name.endswith(SUFFIX + ROLLBACK_SUFFIX))
        except OSError:  # absent or unreadable: loading says what is wrong
            return done
        for st in staged:
            path = self.directory / st.name[1:-len(ROLLBACK_SUFFIX)]
            try:
                with store_lock(self.directory, LOCK_NAME, wait=False) as held:
                    if not held or not st.exists():
                        continue
                    self._finish_rollback(path, st)
            except OSError as exc:
                log.warning("templates.rollback_unfinished", path=str(path), reason=exc.strerror or str(exc))
                continue
            log.warning("templates.rollback_finished", path=str(path),
                        reason="a rollback was interrupted; the version it went back to is current")
            done.append(f"finished the rollback of {path}")
        done += [f"removed {p}" for p in remove_strays(self.directory, LOCK_NAME)]
        return done
