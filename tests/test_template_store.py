# The template store: round trip, atomic writes interrupted at every step, and refusal of damaged files.
from __future__ import annotations

import io
import os
import zipfile

import numpy as np
import pytest

from appliance.errors import TemplateError
from appliance.teaching import store as store_mod
from appliance.teaching.store import FORMAT_VERSION, TemplateStore, check_label, default_state_dir, to_arrays
from appliance.teaching.template import KIND_FIELDS, LearnedComponent, StageTemplate, Template


def make_template(product: str = "sandwich_a", marker: float = 1.0, n_stages: int = 2) -> Template:
    rng = np.random.default_rng(int(marker * 10))
    shape = (40, 50)
    sub = rng.normal(10.0, 0.1, shape).astype(np.float32)
    sub[0, 0] = np.nan
    mask = np.zeros(shape, bool)
    mask[5:35, 5:45] = True
    stages = []
    for k in range(n_stages):
        hole = np.zeros(shape, bool)
        hole[10 + k:20 + k, 10:20] = True
        stages.append(StageTemplate(hole=hole, diff_mm=np.where(hole, 5.0, 0.0).astype(np.float32),
                                    x_mm=7.0 + k + marker, y_mm=7.5, theta_deg=12.0 * k, scale=1.01,
                                    residual_frac=0.05, threshold_mm=1.5, noise_mm=0.1))
    cmask = np.zeros((12, 12), bool)
    cmask[2:10, 3:9] = True
    comp = LearnedComponent(mask=cmask, pitch_mm=0.5, origin_mm=(20.0, 30.0), ref_xy_mm=(22.75, 32.75),
                            symmetry=2, orientation_deg=90.0, thickness_mm=5.0)
    return Template(product=product, pitch_mm=0.5, substrate_mm=sub, substrate_mask=mask,
                    substrate_origin_mm=(3.0, 4.0), stages=tuple(stages), component=comp,
                    method="improved", created_unix_s=1.7e9 + marker, source={"substrate": "sub.npz"})


def legacy_arrays(t: Template, version: int) -> dict[str, np.ndarray]:
    """``t`` as a format-1, -2 or -3 writer laid it out (re-signed): the first kind's ``component_*``
    members, no unknown pixels; no kind members before 3, no registration record before 2."""
    a = {k: v for k, v in to_arrays(t).items() if k not in ("stage_unknown", "checksum")}
    c = t.component
    a.update(component_mask=np.asarray(c.mask, np.bool_),
             component_origin_mm=np.asarray(c.origin_mm, np.float64),
             component_ref_mm=np.asarray(c.ref_xy_mm, np.float64),
             component_symmetry=np.asarray(np.int64(c.symmetry)),
             component_orientation_deg=np.asarray(np.float64(c.orientation_deg)),
             component_thickness_mm=np.asarray(np.float64(c.thickness_mm)),
             format_version=np.asarray(np.int64(version)))
    if version < 3:
        a = {k: v for k, v in a.items() if k not in KIND_FIELDS}
    if version < 2:
        del a["stage_registration_json"]
    return _resign(a)


def assert_same(a: Template, b: Template) -> None:
    assert a.product == b.product and a.method == b.method and a.created_unix_s == b.created_unix_s
    np.testing.assert_array_equal(a.substrate_mm, b.substrate_mm)
    np.testing.assert_array_equal(a.substrate_mask, b.substrate_mask)
    assert len(a.stages) == len(b.stages)
    for s, t in zip(a.stages, b.stages, strict=True):
        np.testing.assert_array_equal(s.hole, t.hole)
        assert (s.x_mm, s.y_mm, s.theta_deg) == (t.x_mm, t.y_mm, t.theta_deg)
    np.testing.assert_array_equal(a.component.mask, b.component.mask)
    assert a.component.ref_xy_mm == b.component.ref_xy_mm and a.component.symmetry == b.component.symmetry
    assert a.source == b.source


def test_round_trip_and_listing(tmp_path):
    store = TemplateStore(tmp_path)
    t = make_template()
    path = store.save(t)
    assert path == tmp_path / "templates" / "sandwich_a.template.npz"
    assert_same(store.load("sandwich_a"), t)
    assert store.products() == ["sandwich_a"]
    assert not list(path.parent.glob(".*tmp")), "temporary file left behind"


def test_previous_version_kept_and_rollback_swaps(tmp_path):
    store = TemplateStore(tmp_path)
    store.save(make_template(marker=1.0))
    store.save(make_template(marker=2.0))
    assert store.load("sandwich_a").created_unix_s == 1.7e9 + 2.0
    assert store.previous_path_for("sandwich_a").exists()
    store.rollback("sandwich_a")
    assert store.load("sandwich_a").created_unix_s == 1.7e9 + 1.0
    store.rollback("sandwich_a")  # and forward again: rollback keeps what it replaced
    assert store.load("sandwich_a").created_unix_s == 1.7e9 + 2.0


def test_state_dir_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("STATE_DIRECTORY", f"{tmp_path}/a:{tmp_path}/b")
    assert default_state_dir() == tmp_path / "a"
    monkeypatch.delenv("STATE_DIRECTORY")
    assert default_state_dir() == store_mod.Path("state")
    assert TemplateStore().directory == store_mod.Path("state") / "templates"


@pytest.mark.parametrize("label", ["", "a/b", "../x", "a b", "x" * 65, "..", "é"])
def test_bad_labels_refused(label, tmp_path):
    with pytest.raises(TemplateError, match="invalid product label"):
        TemplateStore(tmp_path).path_for(label)
    with pytest.raises(TemplateError):
        check_label(label)


def test_unknown_product(tmp_path):
    with pytest.raises(TemplateError, match="unknown product 'nope'"):
        TemplateStore(tmp_path).load("nope")


# ---------------------------------------------------------------- interrupted writes

class Interrupt(Exception):
    """Stands for a crash at one step of the write."""


STEP_FUNCS = ("fsync", "link", "replace")


def _count_steps(tmp_path, monkeypatch) -> int:
    """How many os.fsync/os.link/os.replace calls one save over an existing template makes."""
    store = TemplateStore(tmp_path / "count")
    store.save(make_template(marker=1.0))
    calls = []
    for name in STEP_FUNCS:
        real = getattr(os, name)

        def spy(*a, _real=real, _name=name, **kw):
            calls.append(_name)
            return _real(*a, **kw)

        monkeypatch.setattr(os, name, spy)
    store.save(make_template(marker=2.0))
    monkeypatch.undo()
    return len(calls)


def test_interrupted_at_every_os_step_leaves_old_or_new(tmp_path, monkeypatch):
    n_steps = _count_steps(tmp_path, monkeypatch)
    assert n_steps >= 5  # fsync file, link, replace prev, replace main, fsync dir
    outcomes = set()
    for k in range(n_steps):
        store = TemplateStore(tmp_path / f"s{k}")
        store.save(make_template(marker=1.0))
        count = [0]
        for name in STEP_FUNCS:
            real = getattr(os, name)

            def failing(*a, _real=real, _count=count, _k=k, **kw):
                _count[0] += 1
                if _count[0] == _k + 1:
                    raise Interrupt(f"crash at step {_k + 1}")
                return _real(*a, **kw)

            monkeypatch.setattr(os, name, failing)
        with pytest.raises(Interrupt):
            store.save(make_template(marker=2.0))
        monkeypatch.undo()
        loaded = store.load("sandwich_a")
        assert loaded.created_unix_s in (1.7e9 + 1.0, 1.7e9 + 2.0)
        outcomes.add(loaded.created_unix_s)
        # firmware_io.runtime.atomic may leave its hard-link staging name (.prev.tmp): harmless, it is
        # recreated by
        # the next save (and rename() between two links of one inode keeps both names). The data file's
        # temporary never survives.
        left = [p.name for p in store.directory.glob(".*.tmp") if not p.name.endswith(".prev.tmp")]
        assert not left, f"step {k + 1}: temporary file left behind: {left}"
        store.save(make_template(marker=3.0))  # and the next save works
        assert store.load("sandwich_a").created_unix_s == 1.7e9 + 3.0
        assert store.load("sandwich_a", allow_previous=True).created_unix_s == 1.7e9 + 3.0
    # Steps before the rename keep the old version, the directory fsync after it already has the new one.
    assert outcomes == {1.7e9 + 1.0, 1.7e9 + 2.0}


@pytest.mark.parametrize("fail_after_bytes", [0, 1, 100, 1000, 5000, 20000])
def test_writer_interrupted_mid_file_keeps_old(tmp_path, monkeypatch, fail_after_bytes):
    store = TemplateStore(tmp_path)
    store.save(make_template(marker=1.0))

    def torn_writer(fh, arrays):
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        fh.write(buf.getvalue()[:fail_after_bytes])
        raise Interrupt("crash while writing")

    monkeypatch.setattr(store_mod, "write_arrays", torn_writer)
    with pytest.raises(Interrupt):
        store.save(make_template(marker=2.0))
    assert store.load("sandwich_a").created_unix_s == 1.7e9 + 1.0


def test_first_write_interrupted_leaves_no_template(tmp_path, monkeypatch):
    store = TemplateStore(tmp_path)
    real = os.replace

    def failing(*a, **kw):
        raise Interrupt("crash before rename")

    monkeypatch.setattr(os, "replace", failing)
    with pytest.raises(Interrupt):
        store.save(make_template())
    monkeypatch.setattr(os, "replace", real)
    with pytest.raises(TemplateError, match="unknown product"):
        store.load("sandwich_a")


def test_stray_temporary_file_from_a_power_cut_is_ignored(tmp_path):
    store = TemplateStore(tmp_path)
    store.save(make_template(marker=1.0))
    (store.directory / ".sandwich_a.template.npz.abc123.tmp").write_bytes(b"PK\x03\x04 half a file")
    assert store.products() == ["sandwich_a"]
    assert store.load("sandwich_a").created_unix_s == 1.7e9 + 1.0


# ---------------------------------------------------------------- damaged files

def _write_raw(path, arrays):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def _resign(arrays):
    arrays = dict(arrays)
    arrays.pop("checksum", None)
    arrays["checksum"] = np.asarray(np.str_(store_mod.checksum(arrays)))
    return arrays


def _damage_cases():
    def truncate(path):
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])

    def flip_byte(path):
        data = bytearray(path.read_bytes())
        data[len(data) // 3] ^= 0xFF
        path.write_bytes(bytes(data))

    def empty(path):
        path.write_bytes(b"")

    def text(path):
        path.write_text("hello, not a template\n")

    def foreign_npz(path):
        _write_raw(path, {"range_mm": np.zeros((3, 3), np.float32), "x_pitch_mm": 0.5, "y_pitch_mm": 0.5})

    def future(path):
        a = to_arrays(make_template())
        a["format_version"] = np.int64(FORMAT_VERSION + 1)
        _write_raw(path, _resign(a))

    def bad_checksum(path):
        a = to_arrays(make_template())
        a["stage_placements"] = a["stage_placements"] + 1.0  # edited, not re-signed
        _write_raw(path, a)

    def missing_key(path):
        a = to_arrays(make_template())
        del a["stage_holes"]
        _write_raw(path, _resign(a))

    def extra_key(path):
        a = to_arrays(make_template())
        a["surprise"] = np.zeros(3)
        _write_raw(path, _resign(a))

    def wrong_dtype(path):
        a = to_arrays(make_template())
        a["substrate_mm"] = a["substrate_mm"].astype(np.float64)
        _write_raw(path, _resign(a))

    def wrong_shape(path):
        a = to_arrays(make_template())
        a["stage_holes"] = a["stage_holes"][:, :-1]
        _write_raw(path, _resign(a))

    def pickled(path):
        a = to_arrays(make_template())
        a["source_json"] = np.array([{"evil": 1}], dtype=object)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:
            np.savez(fh, **a)

    def other_product(path):
        _write_raw(path, to_arrays(make_template(product="other")))

    def bare_npy(path):
        with open(path, "wb") as fh:
            np.save(fh, np.zeros(3))

    return [
        (truncate, "corrupt template"), (flip_byte, "corrupt template"), (empty, "corrupt template"),
        (text, "corrupt template"), (foreign_npz, "not a template"), (future, "newer version"),
        (bad_checksum, "checksum mismatch"), (missing_key, "missing key"), (extra_key, "unexpected key"),
        (wrong_dtype, "'substrate_mm' is float64"), (wrong_shape, "shape"), (pickled, "corrupt template"),
        (other_product, "holds product 'other'"), (bare_npy, "not a template"),
    ]


@pytest.mark.parametrize(("damage", "expect"), _damage_cases(), ids=lambda v: getattr(v, "__name__", v))
def test_damaged_file_gives_one_clear_error(tmp_path, damage, expect):
    store = TemplateStore(tmp_path)
    store.save(make_template())
    path = store.path_for("sandwich_a")
    damage(path)
    with pytest.raises(TemplateError) as info:
        store.load("sandwich_a")
    msg = str(info.value)
    assert str(path) in msg, msg
    assert expect in msg, msg
    assert "\n" not in msg


def test_corrupt_main_with_previous_is_not_silently_replaced(tmp_path):
    store = TemplateStore(tmp_path)
    store.save(make_template(marker=1.0))
    store.save(make_template(marker=2.0))
    path = store.path_for("sandwich_a")
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(TemplateError, match=r"previous version sandwich_a\.template\.npz\.prev exists"):
        store.load("sandwich_a")
    t, used = store.load_with_path("sandwich_a", allow_previous=True)
    assert used.name.endswith(".prev") and t.created_unix_s == 1.7e9 + 1.0
    store.rollback("sandwich_a")
    assert store.load("sandwich_a").created_unix_s == 1.7e9 + 1.0


def test_rollback_refuses_a_damaged_previous(tmp_path):
    store = TemplateStore(tmp_path)
    store.save(make_template(marker=1.0))
    with pytest.raises(TemplateError, match="no previous template"):
        store.rollback("sandwich_a")
    store.save(make_template(marker=2.0))
    prev = store.previous_path_for("sandwich_a")
    prev.write_bytes(b"junk")
    with pytest.raises(TemplateError, match="corrupt template"):
        store.rollback("sandwich_a")
    assert store.load("sandwich_a").created_unix_s == 1.7e9 + 2.0


def test_written_file_is_a_plain_npz_without_pickles(tmp_path):
    store = TemplateStore(tmp_path)
    path = store.save(make_template())
    with zipfile.ZipFile(path) as zf:
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in zf.infolist())
    with np.load(path, allow_pickle=False) as npz:
        assert str(npz["kind"]) == "appliance-template"
        assert int(npz["format_version"]) == FORMAT_VERSION


def test_stage_registration_round_trip_and_version_1_templates_still_load(tmp_path):
    from dataclasses import replace

    from appliance.teaching.template import StageRegistration
    t = make_template()
    reg = StageRegistration(2, -13.25, (166.75,), 1, 4.5, ())
    t = replace(t, stages=(replace(t.stages[0], registration=reg), t.stages[1]))
    store = TemplateStore(tmp_path)
    path = store.save(t)
    back = store.load("sandwich_a")
    assert back.stages[0].registration == reg and back.stages[1].registration is None
    # A version-1 file: no stage registration record (nor component kinds); it loads, its stages without one.
    a = legacy_arrays(make_template(), 1)
    _write_raw(path, a)
    old = store.load("sandwich_a")
    assert_same(old, make_template())
    assert all(s.registration is None for s in old.stages)
    # ... but a version-2 file without it is damaged
    a["format_version"] = np.int64(2)
    _write_raw(path, _resign(a))
    with pytest.raises(TemplateError, match=r"missing key.*stage_registration_json"):
        store.load("sandwich_a")


def _kinds_template() -> Template:
    """make_template with three kinds: ham (the first, Template.component), cheese and tomato."""
    from dataclasses import replace

    t = make_template(n_stages=3)
    cheese_mask = np.zeros((20, 16), bool)
    cheese_mask[1:19, 2:15] = True
    cheese = LearnedComponent(mask=cheese_mask, pitch_mm=0.5, origin_mm=(1.0, 2.0), ref_xy_mm=(5.5, 6.0),
                              symmetry=4, orientation_deg=0.0, thickness_mm=2.5)
    tomato_mask = np.zeros((9, 9), bool)
    tomato_mask[1:8, 1:8] = True
    tomato = LearnedComponent(mask=tomato_mask, pitch_mm=0.5, origin_mm=(0.0, 0.0), ref_xy_mm=(2.0, 2.0),
                              symmetry=0, orientation_deg=0.0, thickness_mm=4.0)
    stages = tuple(replace(st, component=kind) for st, kind in zip(t.stages, ("ham", "cheese", "tomato"),
                                                                   strict=True))
    return replace(t, stages=stages, components={"ham": t.component, "cheese": cheese, "tomato": tomato})


def test_several_kinds_round_trip_and_older_formats_load_as_one_kind(tmp_path):
    t = _kinds_template()
    store = TemplateStore(tmp_path)
    path = store.save(t)
    back = store.load("sandwich_a")
    assert list(back.components) == ["ham", "cheese", "tomato"]
    assert [s.component for s in back.stages] == ["ham", "cheese", "tomato"]
    assert back.component is back.components["ham"]
    for name, c in t.components.items():
        b = back.components[name]
        np.testing.assert_array_equal(b.mask, c.mask)  # each kind's own shape, not the padded one
        assert (b.origin_mm, b.ref_xy_mm, b.symmetry, b.thickness_mm) == (c.origin_mm, c.ref_xy_mm,
                                                                          c.symmetry, c.thickness_mm)
    # A format-2 file (written before kinds were named) loads as one kind, "component", on every stage.
    _write_raw(path, legacy_arrays(make_template(), 2))
    old = store.load("sandwich_a")
    assert list(old.components) == ["component"] and {s.component for s in old.stages} == {"component"}
    # A format-3 file (the first kind also as the component members) loads with every kind.
    _write_raw(path, legacy_arrays(t, 3))
    v3 = store.load("sandwich_a")
    assert list(v3.components) == ["ham", "cheese", "tomato"] and v3.component is v3.components["ham"]
    assert all(s.unknown is None for s in v3.stages)


@pytest.mark.parametrize(("damage", "match"), [
    (lambda a: a.update(stage_kinds=np.array(["ham", "salami", "tomato"])),
     r"stage 2 names component kind 'salami', which the file does not hold \(ham, cheese, tomato\)"),
    (lambda a: a.update(component_kinds=np.array(["ham", "ham", "tomato"])), r"component kind names repeat"),
    (lambda a: a.update(component_kinds=np.array(["ham", ".x", "tomato"])),
     r"component kind name '\.x' is not a kind name"),
    (lambda a: a.update(kind_mask_shapes=np.array([[12, 12], [99, 16], [9, 9]])),
     r"component kind 'cheese': mask shape \(99, 16\) does not fit"),
    (lambda a: a.pop("stage_kinds"), r"missing key\(s\) stage_kinds"),
])
def test_a_corrupt_kind_record_is_one_error_naming_the_file(tmp_path, damage, match):
    store = TemplateStore(tmp_path)
    path = store.save(_kinds_template())
    a = to_arrays(_kinds_template())
    damage(a)
    _write_raw(path, _resign(a))
    with pytest.raises(TemplateError, match=rf"{path}: corrupt template: {match}"):
        store.load("sandwich_a")


def test_a_format_3_file_whose_component_members_differ_from_its_first_kind_is_refused(tmp_path):
    store = TemplateStore(tmp_path)
    path = store.save(_kinds_template())
    a = legacy_arrays(_kinds_template(), 3)
    a["component_symmetry"] = np.asarray(np.int64(3))
    _write_raw(path, _resign(a))
    with pytest.raises(TemplateError, match=rf"{path}: corrupt template: the component members and the first "
                                            r"kind \('ham'\) differ"):
        store.load("sandwich_a")


def test_format_4_keeps_each_stages_unknown_pixels_and_stores_the_first_kind_once(tmp_path):
    from dataclasses import replace

    t = make_template()
    unknown = np.zeros(t.shape, bool)
    unknown[20:24, 10:20] = True
    t = replace(t, stages=(replace(t.stages[0], unknown=unknown), t.stages[1]))
    store = TemplateStore(tmp_path)
    path = store.save(t)
    with np.load(path, allow_pickle=False) as npz:
        assert int(npz["format_version"]) == 4 == FORMAT_VERSION
        assert not any(k.startswith("component_") and k != "component_kinds" for k in npz.files)
        assert npz["stage_unknown"].shape == (2, *t.shape)
    back = store.load("sandwich_a")
    np.testing.assert_array_equal(back.stages[0].unknown, unknown)
    assert back.stages[1].unknown is None
    assert_same(back, t)
    # a stage_unknown of the wrong shape is one line naming the file
    a = to_arrays(t)
    a["stage_unknown"] = a["stage_unknown"][:, :-1]
    _write_raw(path, _resign(a))
    with pytest.raises(TemplateError, match=rf"{path}: corrupt template: key 'stage_unknown' has shape"):
        store.load("sandwich_a")
