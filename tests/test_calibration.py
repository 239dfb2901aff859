# Calibration: the fit recovers known transforms from noisy points, refuses degenerate sets; strict file.
from __future__ import annotations

import hashlib
import json
import math
import os
import time

import numpy as np
import pytest
from calibration_rig import FAST, TARGETS_ROBOT_XY, Cell

from appliance.calibration import Calibration, CalibrationError, CalibrationStore, fit, umeyama
from appliance.calibration.procedure import calibrate, target_tool_yaws
from appliance.calibration.store import KIND, MAX_FILE_BYTES, read_calibration_file
from appliance.frames import Frames
from firmware_io.sim.plant.robot import RobotMount

TPM = 40.0


def _rot(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s], [s, c]])


def _targets(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.column_stack([rng.uniform(120, 450, n), rng.uniform(40, 220, n)])


@pytest.mark.parametrize("rot_deg, reflect, scale_u", [(0.0, True, 1.0), (180.0, True, 1.012),
                                                         (63.0, False, 0.995), (-150.0, False, 1.0)])
def test_fit_recovers_a_known_transform_from_noisy_points(rot_deg, reflect, scale_u):
    rng = np.random.default_rng(int(rot_deg) % 101)
    a_true = _rot(rot_deg) @ (np.diag([1.0, -1.0]) if reflect else np.eye(2)) @ np.diag([scale_u, 1.0])
    t_true = np.array([-700.0, 575.0])
    uv = _targets(12, rng)
    noise_mm = 0.2
    xy = uv @ a_true.T + t_true + rng.normal(0.0, noise_mm, uv.shape)
    cal = fit(uv, xy, ticks_per_mm=TPM)
    assert cal.model == "affine" and cal.n_targets == 12 and cal.dof == 18
    f = cal.frames
    np.testing.assert_allclose(f.matrix, a_true, atol=0.005)
    np.testing.assert_allclose(f.translation, t_true, atol=1.5)
    # The transform is good where it matters: inside the target area, well under a millimetre.
    probe = _targets(50, np.random.default_rng(9))
    got = np.column_stack(f.conveyor_to_robot(probe[:, 0], probe[:, 1]))
    assert np.abs(got - (probe @ a_true.T + t_true)).max() < 0.45
    assert 0.5 * noise_mm < cal.rms_mm < 1.5 * noise_mm and cal.max_mm >= cal.rms_mm
    assert cal.rigid.reflected == reflect
    assert (cal.rigid.rotation_deg - rot_deg + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=0.2)
    assert f.corrected_ticks_per_mm == pytest.approx(TPM / scale_u, rel=0.003)
    summary = cal.summary()
    assert summary["targets"] == 12 and len(summary["residuals_mm"]) == 12


def test_similarity_model_and_umeyama_with_reflection():
    rng = np.random.default_rng(4)
    uv = _targets(5, rng)
    q_true = _rot(30.0) @ np.diag([1.0, -1.0])
    xy = uv @ (1.001 * q_true).T + np.array([10.0, -20.0])
    q, s, t = umeyama(uv, xy)
    np.testing.assert_allclose(q, q_true, atol=1e-9)
    assert s == pytest.approx(1.001) and np.allclose(t, [10.0, -20.0])
    # Without reflection Umeyama cannot fit a mirrored set: the residual shows it.
    q2, s2, t2 = umeyama(uv, xy, allow_reflection=False)
    assert np.linalg.det(q2) > 0 and np.abs(uv @ (s2 * q2).T + t2 - xy).max() > 10.0
    cal = fit(uv, xy, ticks_per_mm=TPM, model="similarity")
    assert cal.rigid.reflected and cal.rigid.rotation_deg == pytest.approx(30.0)
    assert cal.max_mm < 1e-9 and cal.dof == 6
    tri = np.array([[150.0, 50.0], [400.0, 80.0], [260.0, 210.0]])
    three = fit(tri, tri @ q_true.T, ticks_per_mm=TPM)
    assert three.model == "similarity"  # 3 targets: an affine fit would be exact and say nothing


def test_degenerate_and_bad_target_sets_are_refused():
    rng = np.random.default_rng(5)
    uv = _targets(6, rng)
    xy = uv @ np.diag([1.0, -1.0]).T
    with pytest.raises(CalibrationError, match="2 target"):
        fit(uv[:2], xy[:2], ticks_per_mm=TPM)
    line = np.column_stack([np.linspace(100, 400, 5), 100.0 + np.linspace(0, 3, 5)])
    with pytest.raises(CalibrationError, match="on a line"):
        fit(line, line, ticks_per_mm=TPM)
    with pytest.raises(CalibrationError, match="6 measured points for 5"):
        fit(uv, xy[:5], ticks_per_mm=TPM)
    bad = uv.copy()
    bad[2, 1] = np.nan
    with pytest.raises(CalibrationError, match=r"target\(s\) \[3\]"):
        fit(bad, xy, ticks_per_mm=TPM)
    with pytest.raises(CalibrationError, match="unknown model"):
        fit(uv, xy, ticks_per_mm=TPM, model="projective")


def test_check_names_the_worst_target():
    rng = np.random.default_rng(6)
    uv = _targets(8, rng)
    xy = uv @ np.diag([1.0, -1.0]).T + 5.0
    xy[4] += (8.0, -6.0)  # one target was knocked
    cal = fit(uv, xy, ticks_per_mm=TPM)
    with pytest.raises(CalibrationError, match="target 5 is"):
        cal.check(max_residual_mm=1.0)
    cal.check(max_residual_mm=10.0)


# ---- the file ------------------------------------------------------------------------------------------

def _cal() -> Calibration:
    rng = np.random.default_rng(7)
    uv = _targets(6, rng)
    xy = uv @ (_rot(180.0) @ np.diag([1.0, -1.0])).T + (-700.0, 575.0) + rng.normal(0, 0.1, uv.shape)
    return fit(uv, xy, ticks_per_mm=TPM, source={"note": "synthetic", "seed": np.int64(7)})


def test_store_round_trip_keeps_previous(tmp_path):
    store = CalibrationStore(tmp_path)
    assert not store.exists()
    with pytest.raises(CalibrationError, match="no calibration stored"):
        store.load()
    first = _cal()
    store.save(first)
    back = store.load()
    assert back.frames == first.frames and back.residuals_mm == first.residuals_mm
    assert back.rigid == first.rigid and back.source == {"note": "synthetic", "seed": 7}
    second = fit(np.array(first.conveyor_uv_mm), np.array(first.robot_xy_mm) + 1.0, ticks_per_mm=TPM)
    store.save(second)
    assert store.load().frames == second.frames
    assert store.load(previous=True).frames == first.frames


@pytest.mark.parametrize(("make", "message"), [
    (lambda p: os.mkfifo(p), "cannot read calibration file: not a regular file"),
    (lambda p: p.write_bytes(b" " * (MAX_FILE_BYTES + 1)), "is too large for a calibration file (at most"),
    (lambda p: p.write_bytes(b'{"kind": "\xff"}'), "not UTF-8 text (invalid start byte at byte 10)"),
    (lambda p: p.mkdir(), "cannot read calibration file: not a regular file"),
], ids=["fifo", "huge", "not-utf8", "directory"])
def test_a_calibration_file_that_is_not_one_is_refused_at_once(tmp_path, make, message):
    path = tmp_path / "calibration.json"
    make(path)
    t0 = time.monotonic()
    with pytest.raises(CalibrationError) as info:
        read_calibration_file(path)
    assert str(info.value).startswith(f"{path}: ") and message in str(info.value)
    assert time.monotonic() - t0 < 1.0  # a FIFO is not opened (the read would wait for a writer)


def _damage(path, change) -> None:
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize("change, problem", [
    (lambda d: d.update(kind="appliance-template"), "not a calibration file"),
    (lambda d: d.update(format_version=99), "newer than"),
    (lambda d: d["calibration"].update(rms_mm=0.001), "checksum mismatch"),
    (lambda d: d["calibration"].pop("dof"), "lacks dof"),
    (lambda d: d["calibration"].update(extra=1), "unknown key"),
    (lambda d: d.pop("checksum"), "lacks checksum"),
])
def test_strict_loading_names_file_and_problem(tmp_path, change, problem):
    store = CalibrationStore(tmp_path)
    store.save(_cal())
    _damage(store.path, change)
    with pytest.raises(CalibrationError, match=problem) as info:
        store.load()
    assert str(store.path) in str(info.value)


def test_loading_refuses_garbage_and_bad_values_even_with_a_fresh_checksum(tmp_path):
    p = tmp_path / "calibration.json"
    p.write_bytes(b"\x00\xffnot json")
    with pytest.raises(CalibrationError, match=r"not UTF-8 text|not JSON"):
        read_calibration_file(p)
    p.write_text("[1, 2]")
    with pytest.raises(CalibrationError, match="must be an object"):
        read_calibration_file(p)
    # A singular matrix with a recomputed checksum: the checksum is right, the content is not.
    from appliance.calibration.store import _canonical, to_json
    doc = to_json(_cal())
    doc["calibration"]["frames"]["a"] = [[1.0, 2.0], [2.0, 4.0]]
    doc["checksum"] = hashlib.sha256(_canonical(doc["calibration"])).hexdigest()
    p.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match="singular"):
        read_calibration_file(p)
    assert doc["kind"] == KIND


def test_frames_from_the_stored_calibration_map_points_like_the_fit(tmp_path):
    cal = _cal()
    CalibrationStore(tmp_path).save(cal)
    f: Frames = CalibrationStore(tmp_path).load().frames
    uv = np.array(cal.conveyor_uv_mm)
    got = np.column_stack(f.conveyor_to_robot(uv[:, 0], uv[:, 1]))
    err = np.linalg.norm(got - np.array(cal.robot_xy_mm), axis=1)
    np.testing.assert_allclose(err, cal.residuals_mm, atol=1e-9)


# ---- a real run: SimRobot on a pty, real-time scanning rig, simulated conveyor drive -----------------------

@pytest.mark.asyncio
async def test_calibration_on_the_simulated_cell_recovers_the_mount():
    t_start = time.perf_counter()
    async with Cell(["target"] * len(TARGETS_ROBOT_XY)) as cell:
        # The nominal mount from the profile is off by a few mm and a degree: the calibration measures it.
        guess = Frames.from_mount(-695.0, 455.0, 179.0, y_col0_mm=cell.rig.y_col0_mm, ticks_per_mm=TPM)
        yaws = target_tool_yaws(TARGETS_ROBOT_XY)  # what the daemon does: the fit measures the offset
        poses = [(x, y, yaw) for (x, y), yaw in zip(TARGETS_ROBOT_XY, yaws, strict=True)]
        cal = await calibrate(cell.link, cell.conveyor, cell.next_scan, targets_robot_xy=poses,
                              latest_sample=cell.latest_sample, ticks_per_mm=TPM, guess=guess,
                              rearm_scanner=cell.rearm, max_residual_mm=1.0, **FAST)
        mount: RobotMount = cell.sim.mount
        placed_yaws = [float(args[2]) for _, verb, args in cell.sim.executed if verb == "PLACE_TRACK"]
        assert placed_yaws == pytest.approx(yaws)
        assert cal.tool_yaw_deg == tuple(yaws) and cal.target_offset_tool_mm is not None
        # The rig's jig has no bias: what the fit finds is the targets' presentation noise (0.2 mm sigma).
        assert math.hypot(*cal.target_offset_tool_mm) < 0.6 and cal.dof == 2 * len(poses) - 8
        assert cell.rearms == 1 and len(cell.rig.world.items) == len(TARGETS_ROBOT_XY)
    truth = Frames.from_mount(mount.gx_mm, mount.gy_mm, mount.yaw_deg, y_col0_mm=-125.0, ticks_per_mm=TPM)
    f = cal.frames
    print(f"\ncalibration on the sim cell: {cal.summary()} in {time.perf_counter() - t_start:.1f} s")
    assert cal.n_targets == len(TARGETS_ROBOT_XY) and cal.rms_mm < 0.7
    assert f.belt_forward_deg == pytest.approx(truth.belt_forward_deg, abs=0.3)
    assert f.orientation_sign == truth.orientation_sign
    assert f.corrected_ticks_per_mm == pytest.approx(TPM, rel=0.005)
    # Over the workspace the fitted map agrees with the sim's true mount to well under a millimetre.
    rng = np.random.default_rng(1)
    uv = np.column_stack([rng.uniform(150, 400, 30), rng.uniform(50, 200, 30)])
    got = np.column_stack(f.conveyor_to_robot(uv[:, 0], uv[:, 1]))
    want = np.column_stack(truth.conveyor_to_robot(uv[:, 0], uv[:, 1]))
    assert np.linalg.norm(got - want, axis=1).max() < 1.0


@pytest.mark.asyncio
async def test_calibration_reports_a_wrong_ticks_per_mm_and_the_corrected_value():
    host_tpm = 40.4  # the profile says 40.4 ticks per mm; the encoder really gives 40.0
    async with Cell(["target"] * len(TARGETS_ROBOT_XY), host_ticks_per_mm=host_tpm, seed=5) as cell:
        guess = Frames.from_mount(-700.0, 450.0, 180.0, y_col0_mm=cell.rig.y_col0_mm, ticks_per_mm=host_tpm)
        cal = await calibrate(cell.link, cell.conveyor, cell.next_scan, targets_robot_xy=TARGETS_ROBOT_XY,
                              latest_sample=cell.latest_sample, ticks_per_mm=host_tpm, guess=guess,
                              rearm_scanner=cell.rearm, max_residual_mm=1.0, **FAST)
    summary = cal.summary()
    print(f"\nwrong ticks_per_mm: {summary}")
    assert summary["ticks_per_mm_used"] == host_tpm
    # The belt moved 1 % further than the counts said. Each target carries ~0.2 mm of placement noise
    # (dispenser, repeatability), which over a 250 mm x 130 mm pattern allows a few 0.1 % of scale error.
    assert cal.frames.scale_u == pytest.approx(host_tpm / 40.0, abs=0.004)
    assert cal.frames.scale_v == pytest.approx(1.0, abs=0.006)
    assert cal.frames.corrected_ticks_per_mm == pytest.approx(40.0, abs=0.16)
    assert cal.frames.set_belt_args()[1] == pytest.approx(cal.frames.corrected_ticks_per_mm)


# ---- procedure pieces that must fail cleanly ---------------------------------------------------------------

def test_targets_are_matched_to_the_nearest_blob_and_a_missing_one_is_named():
    from appliance.calibration.procedure import Blob, ProcedureError, match_targets

    predicted = np.array([[100.0, 50.0], [160.0, 120.0], [220.0, 60.0]])
    blobs = [Blob(221.0, 61.0, 960.0), Blob(99.0, 52.0, 960.0), Blob(158.5, 121.0, 960.0),
             Blob(400.0, 9.0, 500.0)]
    assert match_targets(predicted, blobs) == [1, 2, 0]
    with pytest.raises(ProcedureError, match=r"target\(s\) \[2\] not seen"):
        match_targets(predicted, [blobs[0], blobs[1]])
    with pytest.raises(ProcedureError, match="rearm_scanner"):
        match_targets(predicted, [])


class _DeadDrive:
    """A conveyor drive that accepts commands and moves nothing."""

    def __init__(self) -> None:
        self.speeds: list[float] = []

    async def set_speed(self, speed_mm_s: float) -> None:
        self.speeds.append(speed_mm_s)

    async def stop(self) -> None:
        self.speeds.append(0.0)


@pytest.mark.asyncio
async def test_a_belt_that_does_not_move_or_an_encoder_that_is_silent_is_an_error(monkeypatch):
    from appliance.calibration import procedure as P
    from firmware_io.encoder.base import EncoderSample

    monkeypatch.setattr(P, "TRAVEL_SLACK_S", 0.2)
    monkeypatch.setattr(P, "ENCODER_WAIT_S", 0.1)
    drive = _DeadDrive()
    fresh = lambda: EncoderSample(time.time(), 1000)  # noqa: E731  the belt stands still for ever
    with pytest.raises(P.ProcedureError, match="did not travel 100 mm"):
        await P.travel_to(drive, fresh, 1000 - 4000, 1000.0, TPM, "carrying back")
    assert drive.speeds[0] == -1000.0 and drive.speeds[-1] == 0.0  # reversed, then stopped despite the error
    stale = lambda: EncoderSample(time.time() - 5.0, 1000)  # noqa: E731
    with pytest.raises(P.ProcedureError, match="no fresh encoder sample"):
        await P.wait_standstill(stale)
    with pytest.raises(P.ProcedureError, match="none yet"):
        await P.wait_standstill(lambda: None)


@pytest.mark.asyncio
async def test_sim_conveyor_drive_ramps_the_belt_and_refuses_nonsense():
    from firmware_io.conveyor import ConveyorError
    from firmware_io.sim.plant.belt import Belt
    from firmware_io.sim.plant.conveyor import SimConveyorDrive

    t0 = time.time()
    belt = Belt(t0, 100.0, accel_mm_s2=1000.0)
    drive = SimConveyorDrive(belt)
    await drive.set_speed(-200.0)
    t_cmd = drive.commands[-1][0]
    assert drive.commanded_mm_s == -200.0 and drive.ramp_s == pytest.approx(0.2)
    assert float(belt.speed_mm_s(t_cmd + 0.35)) == pytest.approx(-200.0)  # 300 mm/s of change at 1000 mm/s^2
    await drive.stop()
    assert float(belt.speed_mm_s(drive.commands[-1][0] + 0.25)) == pytest.approx(0.0)
    for bad in (float("nan"), 5000.0):
        with pytest.raises(ConveyorError, match="mm/s"):
            await drive.set_speed(bad)


# ---- the target's offset on the tool (targets at tool yaw 0 and 180) -------------------------------------

@pytest.mark.parametrize("model", ["affine", "similarity"])
def test_fit_recovers_the_targets_offset_on_the_tool_and_the_transform(model):
    rng = np.random.default_rng(11)
    stretch = np.diag([1.006, 0.997]) if model == "affine" else np.eye(2)
    a_true = _rot(180.0) @ np.diag([1.0, -1.0]) @ stretch
    t_true = np.array([-700.0, 575.0])
    uv = _targets(8, rng)
    yaw = np.array(target_tool_yaws(uv @ a_true.T + t_true))
    assert sorted(yaw) == [0.0] * 4 + [180.0] * 4
    delta_tool = np.array([0.28, -0.23])  # where the jig puts the target's centre, tool frame
    centres = uv @ a_true.T + t_true  # where the targets really lay
    xy = centres - np.array([_rot(y) @ delta_tool for y in yaw]) + rng.normal(0.0, 0.03, uv.shape)
    cal = fit(uv, xy, ticks_per_mm=TPM, model=model, tool_yaw_deg=yaw)
    assert cal.target_offset_tool_mm == pytest.approx(tuple(delta_tool), abs=0.05)
    assert cal.dof == 16 - (6 if model == "affine" else 4) - 2 and cal.rms_mm < 0.06
    assert cal.offset_gain is not None and cal.offset_gain < 0.5
    probe = _targets(30, np.random.default_rng(2))
    got = np.column_stack(cal.frames.conveyor_to_robot(probe[:, 0], probe[:, 1]))
    assert np.abs(got - (probe @ a_true.T + t_true)).max() < 0.08  # the frames are free of the offset
    assert len(cal.loo_mm) == 8 and max(cal.loo_mm) < 0.2
    s = cal.summary()
    assert s["target_offset_tool_mm"] == pytest.approx(list(delta_tool), abs=0.05)
    assert s["tool_yaw_deg"] == list(yaw)
    # Without the yaws the offset is left in the residuals (R(yaw) delta is +-delta).
    assert fit(uv, xy, ticks_per_mm=TPM, model=model).rms_mm > 0.3
    # Every target at yaw 0 (as before): the fit cannot tell the offset, the frames carry all of it.
    old = fit(uv, centres - delta_tool, ticks_per_mm=TPM, model=model, tool_yaw_deg=[0.0] * 8)
    got_old = np.column_stack(old.frames.conveyor_to_robot(probe[:, 0], probe[:, 1]))
    assert old.target_offset_tool_mm is None and old.rms_mm < 1e-6
    off = got_old - (probe @ a_true.T + t_true)
    np.testing.assert_allclose(off, np.tile(-delta_tool, (30, 1)), atol=1e-6)


def test_all_targets_at_one_yaw_fit_no_offset_and_a_yaw_pattern_along_the_layout_is_refused():
    rng = np.random.default_rng(12)
    uv = _targets(6, rng)
    xy = uv @ np.diag([1.0, -1.0]).T + 5.0
    same = fit(uv, xy, ticks_per_mm=TPM, tool_yaw_deg=[90.0] * 6)
    assert same.target_offset_tool_mm is None and same.dof == 6 and same.tool_yaw_deg == (90.0,) * 6
    # The turned targets exactly on one side of the pattern: the offset is the transform's gradient.
    order = np.argsort(uv[:, 0])
    yaw = np.zeros(6)
    yaw[order[3:]] = 180.0
    line_uv = np.column_stack([uv[:, 0], np.where(yaw > 0, 200.0, 60.0)])
    with pytest.raises(CalibrationError, match="do not determine the target's offset"):
        fit(line_uv, line_uv @ np.diag([1.0, -1.0]).T, ticks_per_mm=TPM, tool_yaw_deg=yaw)
    with pytest.raises(CalibrationError, match="one yaw per target"):
        fit(uv, xy, ticks_per_mm=TPM, tool_yaw_deg=[0.0, 180.0])


def test_target_tool_yaws_turns_half_spread_over_the_pattern():
    from appliance.calibration.fit import offset_gain

    yaws = target_tool_yaws(TARGETS_ROBOT_XY)
    assert sorted(yaws) == [0.0, 0.0, 0.0, 180.0, 180.0]
    assert offset_gain(TARGETS_ROBOT_XY, yaws) < 0.7
    with pytest.raises(CalibrationError, match="at least 3"):
        target_tool_yaws(TARGETS_ROBOT_XY[:2])
    # Three or four targets (the reach can leave so few): every one at yaw 0, fitted without the offset,
    # decided before the robot moves; mixed yaws on so few points do not determine it (inf, no exception).
    for n in (3, 4):
        few = TARGETS_ROBOT_XY[:n]
        assert target_tool_yaws(few) == [0.0] * n
        assert offset_gain(few, [0.0, 180.0, 0.0, 180.0][:n]) == math.inf
        uv = np.asarray(few, float) @ np.diag([1.0, -1.0]).T + 3.0
        cal = fit(uv, few, ticks_per_mm=TPM, tool_yaw_deg=target_tool_yaws(few))
        assert cal.target_offset_tool_mm is None and cal.rms_mm < 1e-6


def test_a_format_1_calibration_file_still_loads(tmp_path):
    from appliance.calibration.store import _canonical, to_json

    doc = to_json(_cal())
    for key in ("tool_yaw_deg", "target_offset_tool_mm", "offset_gain"):
        doc["calibration"].pop(key)  # what the software before the offset fit wrote
    doc["format_version"] = 1
    doc["checksum"] = hashlib.sha256(_canonical(doc["calibration"])).hexdigest()
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(doc))
    back = read_calibration_file(p)
    assert back.frames == _cal().frames and back.target_offset_tool_mm is None and back.tool_yaw_deg == ()
    # Format 2 keys in a format 1 file are unknown there.
    doc["calibration"]["offset_gain"] = None
    doc["checksum"] = hashlib.sha256(_canonical(doc["calibration"])).hexdigest()
    p.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match="unknown key"):
        read_calibration_file(p)


def test_the_offset_survives_the_file(tmp_path):
    rng = np.random.default_rng(13)
    uv = _targets(6, rng)
    yaw = [0.0, 180.0, 180.0, 0.0, 0.0, 180.0]
    xy = uv @ np.diag([1.0, -1.0]).T + 5.0 - np.array([_rot(y) @ (0.3, 0.1) for y in yaw])
    cal = fit(uv, xy, ticks_per_mm=TPM, tool_yaw_deg=yaw)
    store = CalibrationStore(tmp_path)
    store.save(cal)
    back = store.load()
    assert back.target_offset_tool_mm == cal.target_offset_tool_mm and back.tool_yaw_deg == tuple(yaw)
    assert back.offset_gain == cal.offset_gain and back.frames == cal.frames
    doc = json.loads(store.path.read_text())
    doc["calibration"]["target_offset_tool_mm"] = [0.3]
    from appliance.calibration.store import _canonical
    doc["checksum"] = hashlib.sha256(_canonical(doc["calibration"])).hexdigest()
    store.path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match="target_offset_tool_mm must be"):
        store.load()


class _UnsyncedFor:
    """The link, but its first `refusals` places are refused as a CountSyncedRobot refuses them just after
    a new encoder driver started (no offset to the controller's count until the next PONG)."""

    def __init__(self, link, refusals: int) -> None:
        self._link, self.refusals, self.refused = link, refusals, 0

    def __getattr__(self, name):
        return getattr(self._link, name)

    async def place(self, *args, **kwargs):
        from appliance.motion.count_sync import CountSyncError

        if self.refused < self.refusals:
            self.refused += 1
            raise CountSyncError("the robot controller's encoder count is not synchronised with the "
                                 "host's (a new encoder driver counts from the position value afresh); the "
                                 "next PONG synchronises it")
        return await self._link.place(*args, **kwargs)


@pytest.mark.asyncio
async def test_a_place_refused_for_want_of_a_count_sync_waits_for_it_with_the_part_held():
    async with Cell(["target"] * len(TARGETS_ROBOT_XY)) as cell:
        guess = Frames.from_mount(-695.0, 455.0, 179.0, y_col0_mm=cell.rig.y_col0_mm, ticks_per_mm=TPM)
        poses = [(x, y, yaw) for (x, y), yaw in zip(TARGETS_ROBOT_XY, target_tool_yaws(TARGETS_ROBOT_XY),
                                                     strict=True)]
        robot = _UnsyncedFor(cell.link, refusals=2)
        cal = await calibrate(robot, cell.conveyor, cell.next_scan, targets_robot_xy=poses,
                              latest_sample=cell.latest_sample, ticks_per_mm=TPM, guess=guess,
                              rearm_scanner=cell.rearm, max_residual_mm=1.0, **FAST)
        verbs = [verb for _, verb, _ in cell.sim.executed]
        # Each target picked once: the refused place was tried again with the part still held.
        assert robot.refused == 2 and verbs.count("PICK") == verbs.count("PLACE_TRACK") == len(poses)
    assert cal.n_targets == len(poses) and cal.rms_mm < 0.7


@pytest.mark.asyncio
async def test_a_count_sync_that_never_comes_fails_the_procedure_naming_the_target(monkeypatch):
    from appliance.calibration import procedure

    monkeypatch.setattr(procedure, "COUNT_SYNC_WAIT_S", 0.3)
    async with Cell(["target"] * len(TARGETS_ROBOT_XY)) as cell:
        guess = Frames.from_mount(-695.0, 455.0, 179.0, y_col0_mm=cell.rig.y_col0_mm, ticks_per_mm=TPM)
        with pytest.raises(procedure.ProcedureError, match=r"calibration target 1: placing at .* failed: "
                                                           r"the robot controller's encoder count is not"):
            await calibrate(_UnsyncedFor(cell.link, refusals=10**6), cell.conveyor, cell.next_scan,
                            targets_robot_xy=TARGETS_ROBOT_XY, latest_sample=cell.latest_sample,
                            ticks_per_mm=TPM, guess=guess, rearm_scanner=cell.rearm, **FAST)
