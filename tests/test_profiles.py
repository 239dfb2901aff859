# Profiles: every file in profiles/ validates; each kind of bad input is refused naming file, table and key.
from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import pytest

from appliance.config.profiles import (
    CellProfile,
    ProductProfile,
    load_all,
    load_cell_profile,
    load_product_profile,
)
from appliance.config.schema import declared_keys
from appliance.errors import ProfileError

PROFILES_DIR = Path(__file__).resolve().parent.parent / "profiles"
ALL_PROFILES = sorted(PROFILES_DIR.glob("*.toml"))
CELL_SIM = PROFILES_DIR / "cell_sim.toml"
PRODUCT_A = PROFILES_DIR / "product_A.toml"


def _edited(tmp_path: Path, source: Path, old: str, new: str) -> Path:
    """A copy of a shipped profile with exactly one textual change (so the refusal is due to that change)."""
    text = source.read_text()
    assert text.count(old) == 1, f"{old!r} must occur exactly once in {source.name}"
    out = tmp_path / source.name
    out.write_text(text.replace(old, new))
    return out


def _refusal(load, path: Path) -> str:
    with pytest.raises(ProfileError) as info:
        load(path)
    return str(info.value)


# ---------------------------------------------------------------- the shipped profiles


def test_profiles_directory_is_not_empty() -> None:
    names = {p.name for p in ALL_PROFILES}
    assert {"cell_sim.toml", "cell_example_real.toml", "product_A.toml", "product_B.toml",
            "product_C.toml"} <= names


@pytest.mark.parametrize("path", ALL_PROFILES, ids=lambda p: p.name)
def test_every_shipped_profile_validates(path: Path) -> None:
    if path.name.startswith("cell_"):
        profile = load_cell_profile(path)
        assert isinstance(profile, CellProfile)
        assert profile.source == str(path)
    else:
        assert path.name.startswith("product_"), "profiles/ holds only cell_*.toml and product_*.toml"
        profile = load_product_profile(path)
        assert isinstance(profile, ProductProfile)
        assert profile.label == path.stem.removeprefix("product_")


def test_load_all_reads_the_directory() -> None:
    profiles = load_all(PROFILES_DIR)
    assert set(profiles.cells) == {"sim", "example_real", "sim_sandwich"}
    assert set(profiles.products) == {"A", "B", "C"}
    sim = profiles.cells["sim"]
    assert sim.encoder.ticks_per_mm == 40.0
    assert sim.can.interface == "virtual"
    assert sim.encoder.node_id != sim.panel.node_id
    assert sim.products_path == PROFILES_DIR
    real = profiles.cells["example_real"]
    assert (real.can.interface, real.can.channel, real.robot.port) == ("socketcan", "can0", "/dev/ttyUSB0")
    assert profiles.products["A"].component.count == 3
    assert profiles.products["B"].substrate.built_on == "A"
    assert profiles.products["B"].component.symmetry == 2


def _keys_in(path: Path) -> set[tuple[str, str]]:
    raw = tomllib.loads(path.read_text())
    found: set[tuple[str, str]] = set()

    def walk(table: dict, where: str) -> None:
        for name, value in table.items():
            sub = f"{where}.{name}" if where else name
            if isinstance(value, dict):
                walk(value, sub)
            elif isinstance(value, list) and value and isinstance(value[0], dict):
                for item in value:
                    walk(item, sub + "[]")
            else:
                found.add((where, name))

    walk(raw, "")
    return found


@pytest.mark.parametrize(("path", "cls", "skip_tables"), [
    (CELL_SIM, CellProfile, ("dispensers[]",)),
    (PROFILES_DIR / "cell_example_real.toml", CellProfile, ("sim", "dispensers[]")),
    (PROFILES_DIR / "cell_sim_sandwich.toml", CellProfile, ("dispenser",)),
    (PRODUCT_A, ProductProfile, ()),
], ids=["cell_sim", "cell_example_real", "cell_sim_sandwich", "product_A"])
def test_reference_profiles_show_every_key(path: Path, cls: type, skip_tables: tuple[str, ...]) -> None:
    # Like Klipper's example configs: these files document every option, so a new key must be added there.
    declared = {(k.table, k.name) for k in declared_keys(cls) if k.table.split(".")[0] not in skip_tables}
    missing = declared - _keys_in(path)
    assert not missing, f"{path.name} does not show: {sorted(missing)}"


def test_declared_keys_describe_themselves() -> None:
    lines = [k.describe() for k in declared_keys(CellProfile)]
    assert "[encoder] ticks_per_mm: a number (> 0; <= 100000), default 40.0" in lines
    assert any(line.startswith("[can] channel: a string") and "required" in line for line in lines)


def test_results_are_frozen_and_typed() -> None:
    cell = load_cell_profile(CELL_SIM)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cell.encoder.ticks_per_mm = 1.0  # type: ignore[misc]
    assert isinstance(cell.encoder.ticks_per_mm, float)
    assert isinstance(cell.encoder.node_id, int)
    product = load_product_profile(PRODUCT_A)
    assert isinstance(product.stages, tuple) and len(product.stages) == 3


def test_integer_is_accepted_for_a_float_key(tmp_path: Path) -> None:
    path = _edited(tmp_path, CELL_SIM, "ticks_per_mm = 40.0", "ticks_per_mm = 25")
    value = load_cell_profile(path).encoder.ticks_per_mm
    assert value == 25.0 and isinstance(value, float)


def test_omitted_optional_table_takes_defaults(tmp_path: Path) -> None:
    text = CELL_SIM.read_text()
    out = tmp_path / "cell_sim.toml"
    out.write_text(text[: text.index("[sim]")])
    cell = load_cell_profile(out)
    assert cell.sim.seed == 0 and cell.sim.pick_fail_rate == 0.0


# ---------------------------------------------------------------- refusals


def test_out_of_range_names_file_table_and_key(tmp_path: Path) -> None:
    path = _edited(tmp_path, CELL_SIM, "ticks_per_mm = 40.0", "ticks_per_mm = -3")
    assert _refusal(load_cell_profile, path) == f"{path}: [encoder] ticks_per_mm = -3 must be > 0"


@pytest.mark.parametrize(("old", "new", "expected"), [
    ("node_id = 10", "node_id = 128", "[encoder] node_id = 128 must be <= 127"),
    ("rate_hz = 1000.0", "rate_hz = 0", "[camera] rate_hz = 0 must be > 0"),
    ("tilt_deg = 35.0", "tilt_deg = 90", "[camera] tilt_deg = 90 must be < 90"),
    ("pick_fail_rate = 0.02", "pick_fail_rate = 1.5", "[sim] pick_fail_rate = 1.5 must be <= 1"),
    ("cycle_ms = 2 ", "cycle_ms = 0 ", "[encoder] cycle_ms = 0 must be >= 1"),
    ('backend = "sim"\nnode_id = 10', 'backend = "usb"\nnode_id = 10',
     '[encoder] backend = "usb" must be one of "sim", "can"'),
    ("bitrate = 500000", "bitrate = 400000", "[can] bitrate = 400000 must be one of"),
    ("belt_variation = 0.1", "belt_variation = nan", "[sim] belt_variation = nan must be a finite number"),
])
def test_out_of_range_and_choices(tmp_path: Path, old: str, new: str, expected: str) -> None:
    message = _refusal(load_cell_profile, _edited(tmp_path, CELL_SIM, old, new))
    assert message.startswith(f"{tmp_path / 'cell_sim.toml'}: {expected}")


def test_unknown_key_in_known_table(tmp_path: Path) -> None:
    path = _edited(tmp_path, CELL_SIM, "ticks_per_mm = 40.0", "tick_per_mm = 40.0")
    message = _refusal(load_cell_profile, path)
    assert message.startswith(f"{path}: [encoder] unknown key 'tick_per_mm'")
    assert "did you mean 'ticks_per_mm'" in message


def test_unknown_key_in_array_of_tables(tmp_path: Path) -> None:
    path = _edited(tmp_path, PRODUCT_A, 'note = "cucumber slice, upper right"', 'nose = "x"')
    assert _refusal(load_product_profile, path).startswith(f"{path}: [stages.2] unknown key 'nose'")


def test_unknown_table(tmp_path: Path) -> None:
    path = _edited(tmp_path, CELL_SIM, "[belt]\n", "[belts]\n")
    message = _refusal(load_cell_profile, path)
    assert message.startswith(f"{path}: unknown table [belts]")
    assert "did you mean 'belt'" in message


def test_unknown_nested_table(tmp_path: Path) -> None:
    path = _edited(tmp_path, CELL_SIM, "[belt]\n", "[robot.gripper]\nvacuum_kpa = 60\n\n[belt]\n")
    assert _refusal(load_cell_profile, path).startswith(f"{path}: unknown table [robot.gripper]")


@pytest.mark.parametrize(("old", "new", "expected"), [
    ("ticks_per_mm = 40.0", 'ticks_per_mm = "40"',
     '[encoder] ticks_per_mm = "40" must be a number, got string'),
    ("node_id = 10", "node_id = 10.5", "[encoder] node_id = 10.5 must be an integer, got float"),
    ("node_id = 10", "node_id = true", "[encoder] node_id = true must be an integer, got boolean"),
    ("cycle_ms = 2 ", "cycle_ms = 2.5 ", "[encoder] cycle_ms = 2.5 must be an integer, got float"),
    ('channel = "appliance-sim"', "channel = 3", "[can] channel = 3 must be a string, got integer"),
])
def test_wrong_type(tmp_path: Path, old: str, new: str, expected: str) -> None:
    message = _refusal(load_cell_profile, _edited(tmp_path, CELL_SIM, old, new))
    assert message == f"{tmp_path / 'cell_sim.toml'}: {expected}"


def test_table_given_as_a_value(tmp_path: Path) -> None:
    text = CELL_SIM.read_text()
    text = text[: text.index("[belt]")] + text[text.index("[calibration]"):]
    path = tmp_path / "cell_sim.toml"
    path.write_text("belt = 100.0\n" + text)
    assert _refusal(load_cell_profile, path) == f"{path}: belt must be a table, got float 100.0"


def test_wrong_type_in_product(tmp_path: Path) -> None:
    path = _edited(tmp_path, PRODUCT_A, "count = 3", 'count = "three"')
    assert _refusal(load_product_profile, path) == (
        f'{path}: [component] count = "three" must be an integer, got string')
    path = _edited(tmp_path, PRODUCT_A, "morph_substrate = true", "morph_substrate = 1")
    expected = "[matching] morph_substrate = 1 must be a boolean, got integer"
    assert expected in _refusal(load_product_profile, path)


@pytest.mark.parametrize(("old", "new", "expected"), [
    ('symmetry = "auto"', "symmetry = 3", '[component] symmetry = 3 must be one of "auto", 0, 1, 2'),
    ('symmetry = "auto"', 'symmetry = "two"', '[component] symmetry = "two" must be one of'),
    ('search = "improved"', 'search = "fast"',
     '[matching] search = "fast" must be one of "improved", "paper"'),
    ('label = "A"', 'label = "../A"', '[product] label = "../A" must match'),
    ("max_residual_fraction = 0.25", "max_residual_fraction = 0",
     "[tolerances] max_residual_fraction = 0 must be > 0"),
    ("count = 3", "count = 2", "stages has 3 entries but [component] count = 2"),
    ("edge_margin_mm = 0.5", "edge_margin_mm = -0.5", "[placement] edge_margin_mm = -0.5 must be >= 0"),
    ("edge_max_shift_mm = 3.0", "edge_max_shift_mm = 0", "[placement] edge_max_shift_mm = 0 must be > 0"),
    ("edge_margin = true", 'edge_margin = "yes"', "[placement] edge_margin = \"yes\" must be a boolean"),
])
def test_product_refusals(tmp_path: Path, old: str, new: str, expected: str) -> None:
    message = _refusal(load_product_profile, _edited(tmp_path, PRODUCT_A, old, new))
    assert message.startswith(f"{tmp_path / 'product_A.toml'}: {expected}")


def test_symmetry_accepts_number_or_auto(tmp_path: Path) -> None:
    path = _edited(tmp_path, PRODUCT_A, 'symmetry = "auto"', "symmetry = 0")
    assert load_product_profile(path).component.symmetry == 0


def test_missing_required_key(tmp_path: Path) -> None:
    path = _edited(tmp_path, CELL_SIM, "node_id = 10\n", "")
    assert _refusal(load_cell_profile, path) == f"{path}: [encoder] node_id is required"
    path = _edited(tmp_path, PRODUCT_A, 'type = "cucumber_slice"\n', "")
    assert _refusal(load_product_profile, path) == f"{path}: [component] type is required"


def test_missing_required_table(tmp_path: Path) -> None:
    text = PRODUCT_A.read_text()
    start, end = text.index("[product]"), text.index("[substrate]")
    path = tmp_path / "product_A.toml"
    path.write_text(text[:start] + text[end:])
    assert _refusal(load_product_profile, path) == f"{path}: missing table [product] (it must set label)"


@pytest.mark.parametrize(("old", "new", "expected"), [
    ("reach_min_mm = 240.0", "reach_min_mm = 790.0",
     "[robot] reach_min_mm = 790.0 must be < reach_max_mm (790)"),
    ("reach_max_mm = 790.0", "reach_max_mm = 900.0",
     "[robot] reach_max_mm = 900.0 must be <= link1_mm + link2_mm (800)"),
    ("heartbeat_timeout_ms = 500.0", "heartbeat_timeout_ms = 150.0",
     "[encoder] heartbeat_timeout_ms = 150.0 must be at least twice heartbeat_producer_ms (200)"),
    ("reach_min_mm = 240.0", "reach_min_mm = 200.0",
     "[robot] reach_min_mm = 200.0 must be >= 232.2, the closest the arm can reach"),
    ("z_travel_mm = 100.0", "z_travel_mm = 250.0", "[robot] z_travel_mm = 250.0 must be <= z_max_mm (200)"),
    ("node_id = 20", "node_id = 10", "[panel] node_id = 10 is already the encoder's node id"),
])
def test_rules_across_keys(tmp_path: Path, old: str, new: str, expected: str) -> None:
    message = _refusal(load_cell_profile, _edited(tmp_path, CELL_SIM, old, new))
    assert message.startswith(f"{tmp_path / 'cell_sim.toml'}: {expected}")


def test_real_backend_needs_its_port(tmp_path: Path) -> None:
    path = _edited(tmp_path, PROFILES_DIR / "cell_example_real.toml", 'port = "/dev/ttyUSB0"', 'port = ""')
    message = _refusal(load_cell_profile, path)
    assert message.startswith(f'{path}: [robot] port = "" must name the serial device')


def test_malformed_toml_reports_line(tmp_path: Path) -> None:
    lines = CELL_SIM.read_text().splitlines(keepends=True)
    bad_line = 30
    lines.insert(bad_line - 1, "ticks_per_mm 40\n")
    path = tmp_path / "cell_sim.toml"
    path.write_text("".join(lines))
    message = _refusal(load_cell_profile, path)
    assert message.startswith(f"{path}: malformed TOML:")
    assert re.search(rf"\bline {bad_line}\b", message), message


def test_duplicate_key_is_malformed(tmp_path: Path) -> None:
    path = _edited(tmp_path, CELL_SIM, "ticks_per_mm = 40.0", "ticks_per_mm = 40.0\nticks_per_mm = 41.0")
    assert "malformed TOML" in _refusal(load_cell_profile, path)


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "cell_none.toml"
    assert _refusal(load_cell_profile, path).startswith(f"{path}: cannot read profile")


# ---------------------------------------------------------------- load_all across files


def _copy_dir(tmp_path: Path) -> Path:
    out = tmp_path / "profiles"
    out.mkdir()
    for p in ALL_PROFILES:
        (out / p.name).write_text(p.read_text())
    return out


def test_load_all_refuses_a_stray_file(tmp_path: Path) -> None:
    root = _copy_dir(tmp_path)
    (root / "notes.toml").write_text('title = "x"\n')
    with pytest.raises(ProfileError, match=r"notes\.toml: profile names must start with"):
        load_all(root)


def test_load_all_refuses_duplicate_labels(tmp_path: Path) -> None:
    root = _copy_dir(tmp_path)
    (root / "product_A2.toml").write_text(PRODUCT_A.read_text())
    with pytest.raises(ProfileError, match=r"product_A2\.toml: \[product\] label = 'A' is already used"):
        load_all(root)


def test_load_all_refuses_unknown_built_on(tmp_path: Path) -> None:
    root = _copy_dir(tmp_path)
    (root / "product_A.toml").unlink()
    with pytest.raises(ProfileError, match=r"product_B\.toml: \[substrate\] built_on = 'A' is not a product"):
        load_all(root)


def test_load_all_stops_at_the_first_bad_file(tmp_path: Path) -> None:
    root = _copy_dir(tmp_path)
    _edited(root, PROFILES_DIR / "product_C.toml", "count = 2", "count = 0")
    with pytest.raises(ProfileError, match=r"product_C\.toml: \[component\] count = 0 must be >= 1"):
        load_all(root)


def test_a_reject_bin_out_of_reach_is_refused_with_its_keys():
    from appliance.config.profiles import RobotSection
    from appliance.config.schema import build_section

    with pytest.raises(ProfileError, match=r"<memory>: reject_x_mm = 100.0 and reject_y_mm = 0 are 100 mm "
                                           r"from the shoulder: .* within \[280, 750\] mm"):
        build_section(RobotSection, {"backend": "sim", "reject_x_mm": 100.0, "reject_y_mm": 0.0})
    ok = build_section(RobotSection, {"backend": "sim", "reject_x_mm": -300.0, "reject_y_mm": 400.0})
    assert ok.reject_xy_robot == (-300.0, 400.0)
    assert build_section(RobotSection, {"backend": "sim"}).reject_xy_robot is None


def test_the_placement_table_is_the_planners_edge_margin(tmp_path: Path) -> None:
    from appliance.teaching.edge_margin import EdgeMargin
    from appliance.teaching.planner import edge_margin_policy

    # The shipped numbers are the planner's own defaults; a product may change them or turn the margin off.
    assert edge_margin_policy(load_product_profile(PRODUCT_A)) == EdgeMargin()
    wider = _edited(tmp_path, PRODUCT_A, "edge_margin_mm = 0.5", "edge_margin_mm = 1.25")
    assert edge_margin_policy(load_product_profile(wider)) == EdgeMargin(margin_mm=1.25)
    off = _edited(tmp_path, PRODUCT_A, "edge_margin = true", "edge_margin = false")
    assert edge_margin_policy(load_product_profile(off)) is None
    text = PRODUCT_A.read_text()
    start = text.index("[placement]")
    omitted = tmp_path / "omitted.toml"
    omitted.write_text(text[:start] + text[text.index("[[stages]]", start):])
    assert edge_margin_policy(load_product_profile(omitted)) == EdgeMargin()


@pytest.mark.parametrize(("old", "new", "expected"), [
    ("host_node_id = 127", "host_node_id = 30",
     "[conveyor] host_node_id = 30 is already the encoder's, the panel's or the drive's node id"),
    ("consumer_heartbeat_ms = 1000", "consumer_heartbeat_ms = 150",
     "[conveyor] consumer_heartbeat_ms = 150 must be at least twice host_heartbeat_ms (100)"),
    ("abort_option = 3", "abort_option = 4", "[conveyor] abort_option = 4 must be one of 0, 1, 2, 3"),
])
def test_the_drives_host_supervision_is_checked(tmp_path: Path, old: str, new: str, expected: str) -> None:
    real = PROFILES_DIR / "cell_example_real.toml"
    assert load_cell_profile(real).conveyor.host_node_id == 127
    message = _refusal(load_cell_profile, _edited(tmp_path, real, old, new))
    assert message.startswith(f"{tmp_path / real.name}: {expected}")


def test_a_listen_only_encoder_needs_its_measuring_range(tmp_path: Path) -> None:
    path = _edited(tmp_path, CELL_SIM, "listen_only = false ", "listen_only = true ")
    assert _refusal(load_cell_profile, path).startswith(
        f"{path}: [encoder] listen_only = true needs measuring_range > 0: a driver that only listens reads "
        "no 6002h from the node")
    path = _edited(tmp_path, _edited(tmp_path, CELL_SIM, "listen_only = false ", "listen_only = true "),
                   "measuring_range = 0 ", "measuring_range = 4096 ")
    encoder = load_cell_profile(path).encoder
    assert (encoder.listen_only, encoder.measuring_range) == (True, 4096)
    assert load_cell_profile(CELL_SIM).encoder.listen_only is False


def test_records_slots_is_checked_and_reaches_the_opcua_server(tmp_path: Path) -> None:
    from appliance.daemon.plant_link import opcua_config

    old = "records_slots = 10 "
    path = _edited(tmp_path, CELL_SIM, old, "records_slots = 0 ")
    assert _refusal(load_cell_profile, path).startswith(f"{path}: [opcua] records_slots = 0 must be >= 1")
    path = _edited(tmp_path, CELL_SIM, old, "records_slots = 25 ")
    cell = load_cell_profile(path)
    assert cell.opcua.records_slots == 25
    assert opcua_config(cell, tmp_path).records_slots == 25
    assert opcua_config(load_cell_profile(CELL_SIM), tmp_path).records_slots == 10
