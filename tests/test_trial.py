# `appliance trial`: test conditions, row sharing, CLI checks, table, progress; Table 2 end to end.
from __future__ import annotations

import itertools
import json
import math
import queue
import re

import numpy as np
import pytest
from trial_helpers import ROW_KEYS, covered, footprint_points, outline_points, parse_trial, run_cli

from appliance.cli import main as cli_main
from firmware_io.sim.commands import trial as trial_cmd
from firmware_io.sim.commands.trial import RowJob, TrialCommandError, _jobs, _share
from firmware_io.sim.plant import items
from firmware_io.sim.trial.progress import Progress
from firmware_io.sim.trial.setups import (
    A_NOMINAL_MM,
    COMPONENT,
    DISPENSER_ITEMS,
    HAND_SIGMA_THETA_DEG,
    HAND_SIGMA_XY_MM,
    LAYOUTS,
    MULTI_KIND_ROWS,
    PAPER_ROWS,
    STAGE_KINDS,
    TRIAL_ROWS,
    SetupError,
    all_rows,
    make_setup,
    trial_rows,
)
from firmware_io.sim.trial.table import format_table

ROWS = all_rows()
ALL_ROWS = trial_rows()  # Table 2's, then the multi-kind sandwich's
TWO_FOLD = {("B", t) for t in ("ctrl", "i", "ii", "iii")} | {("C", "iii")}
MULTI_TWO_FOLD = {("D", t) for t in ("ii", "iii")}  # its ham and cheese count as two-fold, the tomato round
E2E_TIMEOUT_S = 900
SHORT_ROW_TIMEOUT_S = 300


def _nominal_substrate(product: str) -> tuple[items.Item, np.ndarray]:
    """The product's nominal (artificial) substrate and the mask components may lie on: the bread's
    footprint, or the container's bed inside its walls."""
    rng = np.random.default_rng(0)
    if product == "C":
        box = items.lettuce_container(rng, artificial=True)
        return box, box.opaque_mm > 0
    bread = items.bread_slice(rng, artificial=True)
    return bread, bread.footprint


# ---- trial_setups ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("product", ["A", "B", "C"])
def test_every_layout_component_lies_on_its_nominal_substrate(product):
    sub, allowed = _nominal_substrate(product)
    kinds = {COMPONENT[product]} | ({"chicken_strip"} if product == "C" else set())
    for kind in kinds:
        comp = items.make_item(kind, np.random.default_rng(1), artificial=True)
        for pose in LAYOUTS[product]:
            pts = footprint_points(comp, pose)
            off = int(np.count_nonzero(~covered(sub, allowed, pts)))
            assert off == 0, f"{product}: {kind} at {pose} has {off} pixels off the substrate"


@pytest.mark.parametrize("product", ["A", "B", "C"])
def test_layout_components_do_not_overlap_each_other_or_what_lies_there(product):
    rng = np.random.default_rng(2)
    comp = items.make_item(COMPONENT[product], rng, artificial=True)
    laid = [(comp, pose) for pose in LAYOUTS[product]]
    if product == "B":  # A's cucumbers already lie on B's substrate
        laid += [(items.cucumber_slice(rng, artificial=True), pose) for pose in LAYOUTS["A"]]
    for (i, (a, pa)), (j, (b, pb)) in itertools.combinations(enumerate(laid), 2):
        ob, oa = outline_points(b, pb), outline_points(a, pa)
        gap = float(np.min(np.hypot(ob[:, None, 0] - oa[None, :, 0], ob[:, None, 1] - oa[None, :, 1])))
        assert gap > 2.0, f"{product}: items {i} and {j} of the layout are {gap:.2f} mm apart"


@pytest.mark.parametrize("test", ["ctrl", "i", "ii", "iii"])
def test_b_substrates_carry_three_cucumbers_at_a_layout(test):
    setup = make_setup("B", test, seed=3)
    rng = np.random.default_rng(4)
    for _ in range(3):
        sub = setup.substrate(rng)
        assert sub.base.kind == "bread_slice"
        assert len(sub.layers) == 3
        su = sub.base.params["size_u_mm"] / A_NOMINAL_MM
        sv = sub.base.params["size_v_mm"] / A_NOMINAL_MM
        for layer, (u, v, a) in zip(sub.layers, LAYOUTS["A"], strict=True):
            assert layer.item.kind == "cucumber_slice"
            assert layer.item.artificial == (test != "iii")
            tol = 1e-9 if test == "ctrl" else 2.5  # the A station's 0.5 mm scatter, 5 sigma
            assert abs(layer.u_mm - u * su) <= tol and abs(layer.v_mm - v * sv) <= tol
            assert layer.theta_deg == a


@pytest.mark.parametrize("product", ["A", "C"])
def test_a_and_c_substrates_carry_nothing(product):
    setup = make_setup(product, "ii", seed=3)
    assert setup.substrate(np.random.default_rng(5)).layers == ()


@pytest.mark.parametrize("product", ["A", "B"])
def test_test_i_gives_the_same_substrate_every_time(product):
    setup = make_setup(product, "i", seed=7)
    subs = [setup.substrate(np.random.default_rng(k)) for k in range(3)]
    taught, _, _ = setup.teach_example(np.random.default_rng(99))
    subs.append(taught)  # the example is made on that same slice
    first = subs[0]
    for s in subs[1:]:
        assert s.base is not first.base  # a copy per trip: the world frees the rasters of an item gone by
        assert s.base.params == first.base.params
        np.testing.assert_array_equal(s.base.height_mm, first.base.height_mm)
        np.testing.assert_array_equal(s.base.material, first.base.material)
        assert [(la.u_mm, la.v_mm, la.theta_deg) for la in s.layers] == \
               [(la.u_mm, la.v_mm, la.theta_deg) for la in first.layers]
        for la, lb in zip(s.layers, first.layers, strict=True):
            np.testing.assert_array_equal(la.item.height_mm, lb.item.height_mm)
    # another seed is another slice; test ii draws a new slice every time
    other = make_setup(product, "i", seed=8).substrate(np.random.default_rng(0))
    assert other.base.params != first.base.params
    ii = make_setup(product, "ii", seed=7)
    rng = np.random.default_rng(0)
    assert ii.substrate(rng).base.params != ii.substrate(rng).base.params


@pytest.mark.parametrize("product", ["A", "B", "C"])
def test_ctrl_teaches_exactly_on_the_marks(product):
    setup = make_setup(product, "ctrl", seed=1)
    sub, comps, layout = setup.teach_example(np.random.default_rng(11))
    assert layout == LAYOUTS[product]
    assert sub.base.artificial
    assert len(comps) == len(LAYOUTS[product])
    assert all(c.artificial and c.kind == COMPONENT[product] for c in comps)


@pytest.mark.parametrize("product,test", [r for r in ROWS if r[1] != "ctrl"])
def test_other_tests_teach_by_hand_near_the_marks(product, test):
    setup = make_setup(product, test, seed=1)
    _, comps, layout = setup.teach_example(np.random.default_rng(12))
    assert layout != LAYOUTS[product]
    for (u, v, a), (u0, v0, a0) in zip(layout, LAYOUTS[product], strict=True):
        assert math.hypot(u - u0, v - v0) <= 6 * HAND_SIGMA_XY_MM
        assert abs(a - a0) <= 6 * HAND_SIGMA_THETA_DEG
    assert all(c.artificial == (test != "iii") for c in comps)


def test_targets_uv_scales_a_bread_layout_by_the_size_ratio():
    setup = make_setup("A", "ii", seed=1)
    rng = np.random.default_rng(13)
    taught, _, layout = setup.teach_example(rng)
    other = setup.substrate(rng).base
    assert setup.targets_uv(other, layout) == layout  # nothing taught yet: no reference size
    setup.remember_taught(taught)
    ru = other.params["size_u_mm"] / taught.base.params["size_u_mm"]
    rv = other.params["size_v_mm"] / taught.base.params["size_v_mm"]
    assert abs(ru - 1.0) > 1e-4  # natural slices differ in size
    got = setup.targets_uv(other, layout)
    for (u, v, a), (tu, tv, ta) in zip(layout, got, strict=True):
        assert tu == pytest.approx(u * ru) and tv == pytest.approx(v * rv) and ta == a
    assert setup.targets_uv(taught.base, layout) == layout  # ratio 1 on the taught slice


def test_targets_uv_keeps_a_container_layout_unscaled():
    setup = make_setup("C", "ii", seed=1)
    rng = np.random.default_rng(14)
    taught, _, layout = setup.teach_example(rng)
    setup.remember_taught(taught)
    bigger = items.lettuce_container(rng, container_seed=12345)
    assert bigger.params["size_u_mm"] != taught.base.params["size_u_mm"]
    assert setup.targets_uv(bigger, layout) == layout


def test_c_i_is_refused_with_the_reason():
    with pytest.raises(SetupError, match=r"product C has no test i .*salad beds vary"):
        make_setup("C", "i", seed=1)


@pytest.mark.parametrize("product,test,match", [("E", "ii", "unknown product 'E'"),
                                                ("D", "ctrl", "product D has tests ii, iii only"),
                                                ("D", "i", "product D has tests ii, iii only"),
                                                ("A", "iv", "unknown test 'iv'"),
                                                ("a", "ctrl", "unknown product")])
def test_unknown_product_or_test_is_refused(product, test, match):
    with pytest.raises(SetupError, match=match):
        make_setup(product, test, seed=1)


@pytest.mark.parametrize("product,test", ROWS)
def test_components_of_each_row(product, test):
    s = make_setup(product, test, seed=1)
    kind = "chicken_strip" if (product, test) == ("C", "iii") else COMPONENT[product]
    assert s.component_kind == kind
    assert s.component_artificial == (test != "iii") and s.nest == (test != "iii")
    assert s.scaled_layout == (product != "C")
    comp = s.component(np.random.default_rng(0))
    assert comp.kind == kind and comp.artificial == s.component_artificial
    assert comp.symmetry == s.component_symmetry
    assert (comp.symmetry == 2) == ((product, test) in TWO_FOLD)
    assert (comp.symmetry == 0) == (product == "A")


def test_all_rows_are_table_2():
    assert len(ROWS) == 11 and ("C", "i") not in ROWS
    assert list(PAPER_ROWS) == ROWS


# ---- the multi-kind sandwich (product D) -----------------------------------------------------------------

@pytest.mark.parametrize("test", ["ii", "iii"])
def test_the_sandwich_takes_each_stage_from_its_kinds_dispenser(test):
    s = make_setup("D", test, seed=1)
    assert s.multi_kind and s.stage_kinds == ("ham", "cheese", "tomato") == STAGE_KINDS["D"]
    assert s.stage_items == ("ham_slice", "cheese_slice", "tomato_slice")
    assert s.component_artificial == s.nest == (test == "ii") and s.scaled_layout
    rng = np.random.default_rng(3)
    made = {k: make(rng) for k, make in s.dispenser_makers().items()}
    assert {k: m.kind for k, m in made.items()} == {"ham": "ham_slice", "cheese": "cheese_slice",
                                                     "tomato": "tomato_slice"}
    assert all(m.artificial == (test == "ii") for m in made.values())
    sub, comps, layout = s.teach_example(np.random.default_rng(4))
    assert sub.base.kind == "bread_slice" and sub.layers == ()
    assert [c.kind for c in comps] == list(s.stage_items) and len(layout) == 3
    assert all(c.artificial == (test == "ii") for c in comps)


def test_the_sandwich_is_stacked_each_slice_on_the_one_below():
    """Ham wholly on the bread, cheese wholly on the ham, tomato wholly on the cheese (nominal parts)."""
    rng = np.random.default_rng(5)
    bread = items.bread_slice(rng, artificial=True)
    from firmware_io.sim.plant.zoo import GENERATORS
    parts = [GENERATORS[DISPENSER_ITEMS[k]](rng, artificial=True) for k in STAGE_KINDS["D"]]
    below: tuple[items.Item, np.ndarray, tuple[float, float, float]] = (bread, bread.footprint,
                                                                        (0.0, 0.0, 0.0))
    for part, pose in zip(parts, LAYOUTS["D"], strict=True):
        item, mask, (u0, v0, a0) = below
        pts = footprint_points(part, pose)
        # into the frame of the part below (laid at its own pose on the bread)
        c, s_ = math.cos(math.radians(-a0)), math.sin(math.radians(-a0))
        local = np.column_stack((c * (pts[:, 0] - u0) - s_ * (pts[:, 1] - v0),
                                 s_ * (pts[:, 0] - u0) + c * (pts[:, 1] - v0)))
        off = int(np.count_nonzero(~covered(item, mask, local)))
        assert off == 0, f"{part.kind} at {pose}: {off} pixels off the {item.kind} below it"
        below = (part, part.footprint, pose)


def test_a_placed_part_is_scored_only_against_a_target_of_its_kind():
    from firmware_io.sim.plant.world import PlacedItem
    from firmware_io.sim.trial.run import _assign
    from firmware_io.sim.trial.scoring import TargetPose

    rng = np.random.default_rng(6)
    cuc, sau = items.make_item("cucumber_slice", rng), items.make_item("sausage_slice", rng)
    # the sausage lies right on the first target, the cucumber a little off the second
    p_cuc = PlacedItem(1, cuc, 20.0, 0.0, 0.0)
    p_sau = PlacedItem(2, sau, 0.0, 0.0, 0.0)
    targets = [TargetPose(0.0, 0.0, 0.0), TargetPose(25.0, 0.0, 0.0)]
    assert _assign([p_cuc, p_sau], targets) == [p_sau, p_cuc]  # one kind: the nearest wins
    assert _assign([p_cuc, p_sau], targets, ["cucumber_slice", "sausage_slice"]) == [p_cuc, p_sau]
    # a kind that was never placed leaves its target empty rather than taking another kind's part
    assert _assign([p_cuc], targets, ["sausage_slice", "cucumber_slice"]) == [None, p_cuc]


def test_the_sandwich_row_runs_on_the_sandwich_cell_with_a_three_stage_product():
    from firmware_io.sim.trial.run import TrialOptions, trial_cell, trial_product

    cell = trial_cell(TrialOptions("D", "iii", 1))
    assert [d.kind for d in cell.stations] == ["ham", "cheese", "tomato"]
    assert trial_cell(TrialOptions("A", "ii", 1)).stations[0].kind == "component"
    prof = trial_product(make_setup("D", "iii", 1))
    assert prof.label == "D" and prof.component.count == len(prof.stages) == 3
    assert prof.component.symmetry == "auto" and prof.substrate.kind == "bread_slice"


def test_forgetting_a_product_removes_every_kinds_grasp(tmp_path):
    names = ["grasp_D.json", "grasp_D.ham.json", "grasp_D.tomato.json", "grasp_A.json",
             "target_practice.json"]
    for name in names:
        (tmp_path / name).write_text("{}")
    trial_cmd._forget_product(tmp_path, "D")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grasp_A.json"]


# ---- trial_cmd: sharing rows between workers, argument checks -------------------------------------------

def _cost(j: RowJob) -> float:
    return trial_cmd.ROW_FIXED_S + trial_cmd.ROW_S_PER_COMPONENT * j.n * len(LAYOUTS[j.product])


@pytest.mark.parametrize("workers", [1, 2, 3, 4, 11, 20])
@pytest.mark.parametrize("n", [None, 1])
def test_share_keeps_every_row_once_and_balances(workers, n):
    jobs = [RowJob(p, t, n or row["assemblies"]) for (p, t), row in PAPER_ROWS.items()]
    shares = _share(jobs, workers)
    assert len(shares) == min(workers, len(jobs)) and all(shares)
    flat = [j for s in shares for j in s]
    assert sorted(flat, key=jobs.index) == jobs  # each row exactly once
    for s in shares:
        assert s == sorted(s, key=jobs.index)  # Table 2 order within a worker
    loads = [sum(_cost(j) for j in s) for s in shares]
    assert max(loads) - min(loads) <= max(_cost(j) for j in jobs) + 1e-9


def test_share_of_one_row_is_one_worker():
    assert _share([RowJob("A", "ctrl", 3)], 4) == [[RowJob("A", "ctrl", 3)]]


def test_jobs_of_all_and_of_one_row():
    jobs = _jobs(parse_trial(["--all"]))
    assert [(j.product, j.test) for j in jobs] == ALL_ROWS == ROWS + list(MULTI_KIND_ROWS)
    assert [j.n for j in jobs] == [TRIAL_ROWS[r]["assemblies"] for r in ALL_ROWS]
    assert _jobs(parse_trial(["--product", "D", "--test", "iii"])) == [RowJob("D", "iii", 20)]
    assert {j.n for j in _jobs(parse_trial(["--all", "-n", "2"]))} == {2}
    assert _jobs(parse_trial(["--product", "B", "--test", "ii"])) == [RowJob("B", "ii", 50)]
    assert _jobs(parse_trial(["--product", "B", "--test", "ii", "-n", "4"])) == [RowJob("B", "ii", 4)]


@pytest.mark.parametrize("argv,match", [
    (["--all", "--product", "A"], "--all runs every row: leave out --product and --test"),
    (["--all", "--test", "ii"], "--all runs every row"),
    (["--product", "A"], "give --product and --test"),
    (["--test", "ii"], "give --product and --test"),
    ([], "give --product and --test"),
])
def test_jobs_refuses_incomplete_or_mixed_selections(argv, match):
    with pytest.raises(TrialCommandError, match=re.escape(match)):
        _jobs(parse_trial(argv))


def test_jobs_refuses_c_i():
    with pytest.raises(SetupError, match="no test i"):
        _jobs(parse_trial(["--product", "C", "--test", "i"]))


@pytest.mark.parametrize("extra,match", [
    (["-n", "0"], "-n must be at least 1, got 0"),
    (["-n", "-3"], "-n must be at least 1, got -3"),
    (["--time-scale", "0.5"], "--time-scale must be between 1 and 50, got 0.5"),
    (["--time-scale", "51"], "--time-scale must be between 1 and 50, got 51"),
    (["--time-scale", "nan"], "--time-scale must be between 1 and 50, got nan"),
    (["--workers", "0"], "--workers must be at least 1, got 0"),
    (["--pick-fail-rate", "1"], "--pick-fail-rate must be in [0, 1), got 1"),
    (["--pick-fail-rate", "-0.1"], "--pick-fail-rate must be in [0, 1), got -0.1"),
    (["--drop-rate", "1.5"], "--drop-rate must be in [0, 1), got 1.5"),
    (["--drop-rate", "nan"], "--drop-rate must be in [0, 1), got nan"),
])
def test_run_refuses_bad_numbers_before_starting_a_cell(extra, match):
    args = parse_trial(["--product", "A", "--test", "ctrl", "--no-progress", *extra])
    with pytest.raises(TrialCommandError, match=re.escape(match)):
        trial_cmd.run(args)


def test_cli_reports_a_refusal_as_an_error_line(capsys):
    assert cli_main(["trial", "--product", "A", "--test", "ctrl", "-n", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "appliance trial: error: -n must be at least 1, got 0" in err


def test_cli_refuses_c_i_with_the_reason(capsys):
    assert cli_main(["trial", "--product", "C", "--test", "i", "--no-progress"]) == 2
    assert "has no test i" in capsys.readouterr().err


# ---- the table and the progress bar ---------------------------------------------------------------------

def _row(product="B", test="i", **kw):
    row = {"product": product, "test": test, "assemblies": 3, "components_per_assembly": 2,
           "pos_err_mean_mm": 1.234, "pos_err_max_mm": 2.5, "rot_err_mean_deg": 3.21, "rot_err_max_deg": 9.0,
           "scores": [1, 0, 0, 0, 0, 0, 1, 2, 2], "dropped": 1, "paper": PAPER_ROWS.get((product, test))}
    row.update(kw)
    return row


def test_format_table_shows_our_row_and_the_papers():
    text = format_table([_row(), _row("A", "ctrl", components_per_assembly=3, rot_err_mean_deg=None,
                                      rot_err_max_deg=None, scores=[0] * 8 + [9], dropped=0)])
    lines = text.splitlines()
    ours = [ln for ln in lines if re.match(r"B i\s+ours", ln)]
    paper = [lines[lines.index(ours[0]) + 1]]
    assert len(ours) == 1 and paper[0].split()[0] == "paper"
    assert "3 x 2" in ours[0] and "1.23" in ours[0] and "3.21" in ours[0] and "83.3%" in ours[0]
    assert " ".join(f"{c:>3}" for c in [1, 0, 0, 0, 0, 0, 1, 2, 2]) in ours[0]
    p = PAPER_ROWS[("B", "i")]
    assert "25 x 2" in paper[0] and "2.21" in paper[0] and "10.00" in paper[0]
    assert " ".join(f"{c:>3}" for c in p["scores"]) in paper[0]
    # A ctrl: circular components have no rotation error; the paper gives no scores for the row
    a_ours = next(ln for ln in lines if re.match(r"A ctrl\s+ours", ln))
    a_paper = lines[lines.index(a_ours) + 1]
    assert "100.0%" in a_ours and a_ours.split().count("-") == 2
    assert "40 x 3" in a_paper and "1.44" in a_paper and "7.00" in a_paper


def test_format_table_shows_a_failed_row_with_its_error():
    failed_row = {"product": "C", "test": "ii", "error": "assembly refused: practice missed"}
    text = format_table([_row(), failed_row])
    failed = [ln for ln in text.splitlines() if ln.startswith("C ii")]
    assert failed == [f"{'C ii':<9}{'ours':<7}failed: assembly refused: practice missed"]
    assert any(ln.startswith("B i") for ln in text.splitlines())


def test_format_table_of_a_row_without_components():
    text = format_table([_row(assemblies=0, scores=[0] * 9, pos_err_mean_mm=None, pos_err_max_mm=None,
                              rot_err_mean_deg=None, rot_err_max_deg=None, dropped=0)])
    assert "0 x 2" in text


def test_progress_counts_products_and_good_components():
    with Progress(5, enabled=False) as p:
        assert p.sink() is p
        p.put(("phase", "A", "ctrl", "calibrated"))
        p.put(("product", "A", "ctrl", [8, 7, 0]))
        p.put(("product", "A", "ctrl", [6, 5, 8]))
        assert (p.products, p.components, p.good) == (2, 6, 4)
        q: queue.Queue = queue.Queue()
        for ev in (("product", "B", "ii", [8, 8]), ("error", "C", "ii", "refused"),
                   ("phase", "A", "ctrl", "assembled")):
            q.put(ev)
        p.drain(q)
        p.drain(q)  # an empty queue is fine
        assert (p.products, p.components, p.good) == (3, 8, 6)
        assert p.rows == {("A", "ctrl"): "done", ("C", "ii"): "failed"}
        p.put(("phase", "B", "i", "target_practice"))
        assert p.rows[("B", "i")] == "assembling"   # what the row does now, not the phase that ended
        assert p.total == 5


# ---- through the daemon on the simulated cell -------------------------------------------------------------

def _check_row(row: dict, product: str, test: str, n: int) -> None:
    where = f"{product} {test}"
    assert "error" not in row, f"{where} failed: {row.get('error')}"
    missing = [k for k in ROW_KEYS if k not in row]
    assert not missing, f"{where}: keys missing: {missing}"
    k = len(LAYOUTS[product])
    assert (row["product"], row["test"]) == (product, test)
    assert row["assemblies"] == n and row["components_per_assembly"] == k
    sc = row["scores"]
    assert len(sc) == 9 and all(type(c) is int and c >= 0 for c in sc), f"{where}: scores {sc}"
    assert sum(sc) == n * k, f"{where}: scores {sc} for {n} x {k} components"
    assert type(row["dropped"]) is int and row["dropped"] >= 0
    assert 0 <= row["missing"] <= n * k
    assert sc[0] >= row["missing"], f"{where}: a missing component scores 0"
    assert row["paper"] == PAPER_ROWS.get((product, test))
    if product in STAGE_KINDS:  # scored per kind; the inspection station knows one kind only
        assert row["stage_components"] == [DISPENSER_ITEMS[kind] for kind in STAGE_KINDS[product]]
        assert row["inspection"] is None
    placed = row["missing"] < n * k
    assert placed, f"{where}: nothing reached the product (motion: {row.get('motion')})"
    assert (row["pos_err_mean_mm"] is not None) == placed
    assert (row["pos_err_max_mm"] is not None) == placed
    if placed:
        assert 0.0 <= row["pos_err_mean_mm"] <= row["pos_err_max_mm"]
    oriented = placed and product != "A"  # A's cucumber slices are circular
    for key in ("rot_err_mean_deg", "rot_err_max_deg"):
        assert (row[key] is not None) == oriented, f"{where}: {key} = {row[key]}"
    if oriented:
        limit = 90.0 if (product, test) in TWO_FOLD | MULTI_TWO_FOLD else 180.0  # modulo its symmetry
        assert 0.0 <= row["rot_err_mean_deg"] <= row["rot_err_max_deg"] <= limit


@pytest.fixture(scope="module")
def short_row(tmp_path_factory):
    """One short row with --report (pictures on) and --json: one daemon run for the two tests below."""
    report = tmp_path_factory.mktemp("trial-report")
    proc = run_cli(["trial", "--product", "B", "--test", "ctrl", "-n", "1", "--json", "--no-progress",
                    "--report", str(report)], timeout_s=SHORT_ROW_TIMEOUT_S - 20)
    return proc, report


@pytest.mark.timeout(SHORT_ROW_TIMEOUT_S)
def test_one_row_prints_one_json_object(short_row):
    proc, _ = short_row
    assert proc.returncode == 0, proc.stderr[-3000:]
    row = json.loads(proc.stdout)
    assert isinstance(row, dict)
    _check_row(row, "B", "ctrl", 1)
    assert row["time_scale"] == trial_cmd.DEFAULT_TIME_SCALE and row["seed"] == 1
    assert set(row["loop_lag"]) == {"p50_ms", "p99_ms", "max_ms"}
    # The daemon's encoder driver ran (it brought the node up) and says whether the count was ever re-based.
    enc = row["encoder_driver"]
    assert enc["bringups"] >= 1 and enc["rebases_continued"] <= enc["rebases"]
    assert set(enc) >= {"faults_stale", "faults_rx", "reconnects", "rebases", "rebases_continued"}
    assert list(row["phases_s"]) == ["calibrated", "taught", "target_practice", "assembled"]
    assert row["inspection"] is not None and row["inspection"]["n"] == 2
    # every planned placement of the row has an edge-margin status (B: two stages on one product)
    assert sum(row["edge_margin"].values()) == row["assemblies"] * row["components_per_assembly"]
    json.dumps(row, allow_nan=False)  # strict JSON


@pytest.mark.timeout(SHORT_ROW_TIMEOUT_S)
def test_a_report_run_writes_an_html_page_with_pictures(short_row):
    proc, report = short_row
    assert proc.returncode == 0, proc.stderr[-3000:]
    page = report / "index.html"
    assert page.is_file() and f"report written to {page}" in proc.stderr
    html = page.read_text(encoding="utf-8")
    imgs = re.findall(r"<img\b[^>]*>", html)
    assert imgs, "no pictures in the report"
    assert all('src="' in i for i in imgs)
    assert "B" in html and "ctrl" in html


# Two rows, one per spawned cell: the container product taught by hand on artificial substrates, and the
# multi-kind sandwich on natural ones on its own cell; the short row above is B ctrl, on the marks. Product A
# runs through the daemon in most daemon tests.
E2E_ROWS = [("C", "ii"), ("D", "iii")]


@pytest.mark.timeout(E2E_TIMEOUT_S)
def test_rows_run_end_to_end_through_the_daemon_on_two_cells():
    """The parallel path of `appliance trial --all -n 1` (rows shared between two spawned cells, the rows'
    summaries collected) on two rows, at a time scale of 3 rather than the default 5: a CI
    machine may be busier than the one the default was chosen on, and this test is about the rows running
    through the daemon, not about speed. Every row of Table 2 is the `appliance trial --all` benchmark's."""
    assert set(E2E_ROWS) <= set(ALL_ROWS)
    jobs = [RowJob(product, test, 1) for product, test in E2E_ROWS]
    cfg = trial_cmd.RunConfig(seed=1, time_scale=3.0, pick_fail_rate=0.05, drop_rate=None, inspection=True,
                              pictures=False, log=False)
    with Progress(len(jobs), enabled=False) as progress:
        rows = trial_cmd._run_parallel(jobs, cfg, 2, progress)
    summaries = {(r.get("summary", r)["product"], r.get("summary", r)["test"]): r.get("summary", r)
                 for r in rows}
    assert sorted(summaries) == sorted(E2E_ROWS)
    errors = {f"{p} {t}": s["error"] for (p, t), s in summaries.items() if "error" in s}
    assert not errors, f"{len(errors)} of {len(E2E_ROWS)} rows failed: {json.dumps(errors, indent=1)}"
    for (product, test), row in summaries.items():
        _check_row(row, product, test, 1)


def test_a_row_whose_cell_stopped_runs_once_more_and_keeps_the_first_failure(monkeypatch):
    from firmware_io.sim.trial import run as trial_run

    attempts = []

    class FlakyTrial:
        def __init__(self, opts, **kw):
            self.opts = opts

        async def run(self):
            attempts.append(self.opts.state_dir)
            if len(attempts) == 1:
                raise trial_run.TrialError("target practice shot 2: nothing found")
            return trial_run.TrialResult({"product": "A", "test": "ctrl"}, [])

    monkeypatch.setattr(trial_run, "Trial", FlakyTrial)
    cfg = trial_cmd.RunConfig(seed=1, time_scale=1.0, pick_fail_rate=0.05, drop_rate=None, inspection=False,
                              pictures=False, log=False)
    rows = trial_cmd.run_rows([trial_cmd.RowJob("A", "ctrl", 1)], cfg)
    assert len(attempts) == 2 and attempts[0] == attempts[1]      # the same cell's state, run again
    assert rows == [{"summary": {"product": "A", "test": "ctrl",
                                 "retried_after": ["target practice shot 2: nothing found"]}}]

    attempts.clear()

    class BrokenTrial(FlakyTrial):
        async def run(self):
            attempts.append(self.opts.state_dir)
            raise trial_run.TrialError(f"failure {len(attempts)}")

    monkeypatch.setattr(trial_run, "Trial", BrokenTrial)
    rows = trial_cmd.run_rows([trial_cmd.RowJob("A", "ctrl", 1)], cfg)
    assert rows == [{"product": "A", "test": "ctrl", "error": "failure 2", "retried_after": ["failure 1"]}]


def test_only_the_worst_components_keep_a_crop(tmp_path):
    """The trial renders a component's crop only while it is among the WORST_CROPS worst so far."""
    from firmware_io.sim.trial import run as trial_run

    trial = trial_run.Trial(trial_run.TrialOptions("A", "ctrl", 1, state_dir=tmp_path))
    target = trial_run.TargetPose(0.0, 0.0, 0.0)
    made = []
    rng = np.random.default_rng(5)
    for i in range(40):
        score = int(rng.integers(2, 9))
        comp = trial_run.Component(1, i, object(), target, score, "", "", float(rng.uniform(0, 3)), 0.0)
        if trial._enters_worst(comp):
            comp.picture = f"crop {i}"
        made.append(comp)
    kept = [c for c in made if c.picture is not None]
    ranked = sorted(made, key=lambda c: (c.score, -c.pos_err_mm))
    assert len(kept) == trial_run.WORST_CROPS
    assert {id(c) for c in kept} == {id(c) for c in ranked[:trial_run.WORST_CROPS]}
