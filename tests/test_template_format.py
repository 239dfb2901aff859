# Template files with several component kinds (formats 3 and 4), and formats 1 and 2 loading as one kind.
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from appliance.config.profiles import DEFAULT_KIND
from appliance.errors import TemplateError
from appliance.teaching.store import TemplateStore, checksum, read_template_file
from appliance.teaching.template import (
    KIND_FIELDS,
    LearnedComponent,
    StageTemplate,
    Template,
    kind_arrays,
    kinds_from_arrays,
)

PITCH = 0.5


def _component(h: int, w: int, symmetry: int, ref: tuple[float, float]) -> LearnedComponent:
    mask = np.zeros((h, w), bool)
    mask[2:-2, 2:-2] = True
    return LearnedComponent(mask=mask, pitch_mm=PITCH, origin_mm=(10.0, 20.0), ref_xy_mm=ref,
                            symmetry=symmetry, orientation_deg=12.5, thickness_mm=2.0 + h / 100)


def _stage(k: int, kind: str, shape: tuple[int, int]) -> StageTemplate:
    hole = np.zeros(shape, bool)
    hole[5 + 3 * k:15 + 3 * k, 8:20] = True
    return StageTemplate(hole=hole, diff_mm=np.where(hole, 2.0, 0.0).astype(np.float32), x_mm=5.0 + k,
                         y_mm=7.0, theta_deg=10.0 * k, scale=1.0, residual_frac=0.02, threshold_mm=1.0,
                         noise_mm=0.1, component=kind)


def _template(kinds: dict[str, LearnedComponent] | None, stage_kinds: list[str]) -> Template:
    shape = (60, 50)
    sub = np.full(shape, 11.0, np.float32)
    mask = np.zeros(shape, bool)
    mask[5:55, 5:45] = True
    first = next(iter(kinds.values())) if kinds else _component(30, 24, 0, (17.0, 26.0))
    return Template(product="sandwich", pitch_mm=PITCH, substrate_mm=sub, substrate_mask=mask,
                    substrate_origin_mm=(1.0, 2.0),
                    stages=tuple(_stage(k, kind, shape) for k, kind in enumerate(stage_kinds, 1)),
                    component=first, created_unix_s=1.0, source={"substrate": "SUB.npz"}, components=kinds)


KINDS = {"ham": _component(90, 84, 0, (30.0, 40.0)), "cheese": _component(60, 60, 4, (25.0, 35.0)),
         "tomato": _component(34, 30, 0, (18.0, 27.0))}


def test_a_template_without_kinds_has_the_one_kind_component():
    t = _template(None, [DEFAULT_KIND, DEFAULT_KIND])
    assert list(t.components) == [DEFAULT_KIND] and t.components[DEFAULT_KIND] is t.component
    assert t.kinds == (DEFAULT_KIND,) and t.stage_component(2) is t.component


def test_the_first_kind_is_the_component():
    t = _template(KINDS, ["ham", "cheese", "tomato"])
    assert t.component is KINDS["ham"] and t.kinds == ("ham", "cheese", "tomato")
    assert t.stage_component(2) is KINDS["cheese"]


@pytest.mark.parametrize(("kinds", "stage_kinds", "expect"), [
    (KINDS, ["ham", "salami"], "stage 2 added kind 'salami', which is not one of the template's kinds"),
    ({"ham cheese": KINDS["ham"]}, ["ham cheese"], "component kind name 'ham cheese'"),
    ({}, [DEFAULT_KIND], "no component kinds"),
])
def test_inconsistent_kinds_are_refused(kinds, stage_kinds, expect):
    with pytest.raises(TemplateError, match=expect):
        _template(kinds, stage_kinds) if kinds else replace(_template(None, stage_kinds), components={})


def test_component_must_be_the_first_kind():
    t = _template(KINDS, ["ham"])
    with pytest.raises(TemplateError, match="component must be the first kind's"):
        replace(t, component=KINDS["tomato"])


def test_kind_arrays_round_trip_through_a_file(tmp_path):
    t = _template(KINDS, ["ham", "cheese", "tomato", "cheese"])
    arrays = kind_arrays(t)
    assert set(arrays) == set(KIND_FIELDS)
    np.savez_compressed(tmp_path / "k.npz", **arrays)
    with np.load(tmp_path / "k.npz", allow_pickle=False) as npz:
        loaded = {k: npz[k] for k in npz.files}
    for key, (spec, ndim) in KIND_FIELDS.items():
        assert loaded[key].ndim == ndim and (loaded[key].dtype.kind == spec or loaded[key].dtype == spec)
    comps, stage_kinds = kinds_from_arrays(loaded, PITCH, 4)
    assert stage_kinds == ("ham", "cheese", "tomato", "cheese")
    assert list(comps) == ["ham", "cheese", "tomato"]
    for kind, c in comps.items():
        want = KINDS[kind]
        assert np.array_equal(c.mask, want.mask)  # each mask its own shape again, not the padded one
        assert (c.origin_mm, c.ref_xy_mm, c.symmetry) == (want.origin_mm, want.ref_xy_mm, want.symmetry)
        assert c.thickness_mm == want.thickness_mm and c.orientation_deg == want.orientation_deg


def _corrupt(**changes) -> dict[str, np.ndarray]:
    arrays = kind_arrays(_template(KINDS, ["ham", "cheese"]))
    arrays.update({k: np.asarray(v) for k, v in changes.items()})
    return arrays


@pytest.mark.parametrize(("changes", "expect"), [
    ({"component_kinds": np.array([], dtype=np.str_)}, "component_kinds is empty (no kind names)"),
    ({"stage_kinds": np.array(["ham", "salami"])}, "stage 2 names component kind 'salami', which the file "
                                                   "does not hold (ham, cheese, tomato)"),
    ({"component_kinds": np.array(["ham", "ham", "tomato"])}, "component kind names repeat"),
    ({"component_kinds": np.array(["ham", "", "tomato"])}, "component kind name '' is not a kind name"),
    ({"kind_symmetry": np.array([0, 4])}, "'kind_symmetry' has shape (2,), expected (3,)"),
    ({"kind_mask_shapes": np.array([[90, 84], [60, 600], [34, 30]])}, "'cheese': mask shape (60, 600)"),
    ({"stage_kinds": np.array(["ham"])}, "'stage_kinds' has shape (1,), expected (2,)"),
])
def test_corrupt_kind_members_are_one_line_errors(changes, expect):
    with pytest.raises(TemplateError) as info:
        kinds_from_arrays(_corrupt(**changes), PITCH, 2)
    msg = str(info.value)
    assert msg.startswith("corrupt template:") and expect in msg and "\n" not in msg


# Formats 1 to 3, written here with their own writer's layout (the first kind as the component members).
def _old_arrays(t: Template, version: int) -> dict[str, np.ndarray]:
    c = t.component
    arrays = {
        "kind": np.str_("appliance-template"), "format_version": np.int64(version),
        "product": np.str_(t.product), "pitch_mm": np.float64(t.pitch_mm),
        "substrate_mm": t.substrate_mm, "substrate_mask": t.substrate_mask,
        "substrate_origin_mm": np.asarray(t.substrate_origin_mm, np.float64),
        "stage_holes": np.stack([s.hole for s in t.stages]),
        "stage_diff_mm": np.stack([s.diff_mm for s in t.stages]),
        "stage_placements": np.array([[s.x_mm, s.y_mm, s.theta_deg] for s in t.stages], np.float64),
        "stage_fit": np.array([[s.scale, s.residual_frac, s.threshold_mm, s.noise_mm] for s in t.stages]),
        "component_mask": c.mask, "component_origin_mm": np.asarray(c.origin_mm, np.float64),
        "component_ref_mm": np.asarray(c.ref_xy_mm, np.float64), "component_symmetry": np.int64(c.symmetry),
        "component_orientation_deg": np.float64(c.orientation_deg),
        "component_thickness_mm": np.float64(c.thickness_mm), "method": np.str_(t.method),
        "created_unix_s": np.float64(t.created_unix_s), "source_json": np.str_(json.dumps(t.source)),
    }
    if version >= 2:
        arrays["stage_registration_json"] = np.str_(json.dumps([None] * len(t.stages)))
    if version >= 3:
        arrays.update(kind_arrays(t))
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    arrays["checksum"] = np.asarray(np.str_(checksum(arrays)))
    return arrays


@pytest.mark.parametrize("version", [1, 2])
def test_old_formats_load_as_one_kind(tmp_path, version):
    t = _template(None, [DEFAULT_KIND, DEFAULT_KIND])
    path = tmp_path / f"v{version}.template.npz"
    np.savez_compressed(path, **_old_arrays(t, version))
    loaded = read_template_file(path, "sandwich")
    assert list(loaded.components) == [DEFAULT_KIND]
    assert loaded.components[DEFAULT_KIND] is loaded.component
    assert [s.component for s in loaded.stages] == [DEFAULT_KIND, DEFAULT_KIND]
    assert np.array_equal(loaded.component.mask, t.component.mask)
    assert [s.x_mm for s in loaded.stages] == [s.x_mm for s in t.stages]


def test_several_kinds_round_trip_through_the_store(tmp_path):
    t = _template(KINDS, ["ham", "cheese", "tomato"])
    path = TemplateStore(tmp_path).save(t)
    with np.load(path, allow_pickle=False) as npz:
        assert int(npz["format_version"]) == 4
        assert list(npz["component_kinds"]) == ["ham", "cheese", "tomato"]
    loaded = TemplateStore(tmp_path).load("sandwich")
    assert loaded.kinds == ("ham", "cheese", "tomato")
    assert [s.component for s in loaded.stages] == ["ham", "cheese", "tomato"]
    assert loaded.component.mask.shape == KINDS["ham"].mask.shape
    for kind in KINDS:
        assert np.array_equal(loaded.components[kind].mask, KINDS[kind].mask)


def test_a_one_kind_template_round_trips_in_format_4(tmp_path):
    t = _template(None, [DEFAULT_KIND])
    TemplateStore(tmp_path).save(t)
    loaded = TemplateStore(tmp_path).load("sandwich")
    assert loaded.kinds == (DEFAULT_KIND,) and loaded.stages[0].component == DEFAULT_KIND


@pytest.mark.parametrize(("key", "value", "expect"), [
    ("component_kinds", np.array([], dtype=np.str_), "no kind names"),
    ("stage_kinds", np.array(["ham", "salami"]), "stage 2 names component kind 'salami'"),
])
def test_a_corrupt_format_4_file_is_one_line_naming_it(tmp_path, key, value, expect):
    t = _template(KINDS, ["ham", "cheese"])
    path = TemplateStore(tmp_path).save(t)
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays[key] = value
    arrays["checksum"] = np.asarray(np.str_(checksum(arrays)))  # edited consistently: only the kinds are bad
    np.savez_compressed(path, **arrays)
    with pytest.raises(TemplateError) as info:
        TemplateStore(tmp_path).load("sandwich")
    msg = str(info.value)
    assert str(path) in msg and expect in msg and "\n" not in msg


def test_a_format_3_file_with_several_kinds_loads(tmp_path):
    t = _template(KINDS, ["ham", "cheese", "tomato"])
    path = tmp_path / "v3.template.npz"
    np.savez_compressed(path, **_old_arrays(t, 3))
    loaded = read_template_file(path, "sandwich")
    assert loaded.kinds == ("ham", "cheese", "tomato") and loaded.component is loaded.components["ham"]
    assert [s.component for s in loaded.stages] == ["ham", "cheese", "tomato"]
    assert all(s.unknown is None for s in loaded.stages)
