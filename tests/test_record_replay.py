"""Replaying run records: exact reproduction with the recorded settings, what an override
changes, records without pixels, the live loop's records, and damaged records (one clear
line; --partial replays what is readable)."""

import json
import math
import shutil

import pytest

from urbop.cli import main
from urbop.commands.sim import run_and_write
from urbop.config import load_config
from urbop.control.controller import make_controller
from urbop.errors import RecordError
from urbop.record.reader import open_record, record_calibrations, record_config
from urbop.record.replay import compare, detector_config_for, replay_record

from conftest import small_camera_overrides

SMALL = small_camera_overrides(6)     # 320x180: fast to render, encode and decode


@pytest.fixture(scope="module")
def sim_record(tmp_path_factory):
    folder = tmp_path_factory.mktemp("simrec")
    cfg = load_config(overrides={**SMALL, "sim.duration_s": 2.0, "sim.start_mm": [60.0, -30.0]})
    run_and_write(cfg, folder / "out", record=folder / "rec")
    return folder / "rec"


def replay(rec_dir, overrides=None, partial=False, calibration=None):
    rec = open_record(rec_dir, partial=partial)
    cfg = record_config(rec, None, overrides or {})
    cal, hsv = record_calibrations(rec, calibration, None, need_hsv=rec.video_path is not None)
    det = detector_config_for(rec, hsv, cal) if rec.video_path is not None else None
    res = replay_record(rec, calibration=cal, detector_cfg=det, controller=make_controller(cfg),
                        hold_s=cfg.robot.ball_lost_hold_s, calibration_overridden=calibration is not None)
    return rec, res, compare(rec, res)[0]


def copy(rec_dir, tmp_path, name="damaged"):
    dst = tmp_path / name
    shutil.copytree(rec_dir, dst)
    return dst


def test_replay_with_the_recorded_settings_reproduces_the_record_exactly(sim_record):
    rec, res, cmp = replay(sim_record)
    assert rec.meta["closed"] and rec.meta["complete"] and rec.lossless
    assert len(res.rows) == 60 and res.recomputed == 60 and res.from_record == 0
    assert cmp["identical"], cmp["first_difference"]
    assert cmp["frames"] == cmp["identical_frames"] == 60
    assert all(v == 0.0 for v in cmp["max_abs_difference"].values())
    assert sum(r["found"] for r in res.rows) == 60


def test_a_new_gain_changes_the_commands_but_not_the_detections(sim_record):
    _, res, cmp = replay(sim_record, {"control.lqr_q_pos_per_m2": 900.0})   # the default controller is the LQR
    assert not cmp["identical"]
    assert cmp["detections_identical"] == cmp["frames"]          # the pixels did not change
    assert cmp["commands_identical"] < cmp["frames"]
    first = cmp["first_difference"]
    assert "cmd_tilt_x_rad" in first["fields"] and "u_px" not in first["fields"]
    assert cmp["max_abs_difference"]["cmd_tilt_x_rad"] > math.radians(0.05)
    assert cmp["max_abs_difference"]["u_px"] == 0.0


def test_a_new_calibration_moves_the_positions_not_the_pixels(sim_record, tmp_path):
    text = (sim_record / "calibration.toml").read_text()
    # The camera 5 mm further away: the same pixels map to other plate positions.
    cal2 = tmp_path / "cal2.toml"
    lines = []
    for line in text.splitlines():
        if line.startswith("tvec = "):
            values = [float(x) for x in line.split("=", 1)[1].strip(" []").split(",")]
            values[2] += 0.005
            line = f"tvec = [{', '.join(repr(v) for v in values)}]"
        lines.append(line)
    cal2.write_text("\n".join(lines) + "\n")
    _, res, cmp = replay(sim_record, calibration=cal2)
    assert cmp["detections_identical"] == cmp["frames"]
    assert cmp["max_abs_difference"]["x_m"] > 1e-4 and cmp["max_abs_difference"]["u_px"] == 0.0


def test_a_record_without_pixels_replays_its_detections_through_the_controller(tmp_path):
    cfg = load_config(overrides={**SMALL, "sim.duration_s": 1.5, "sim.render": False, "sim.measurement_noise_m": 0.001})
    run_and_write(cfg, tmp_path / "out", record=tmp_path / "rec")
    rec, res, cmp = replay(tmp_path / "rec")
    assert rec.video_path is None and rec.meta["video"] is None and rec.meta["detector"] is None
    assert res.from_record == len(res.rows) == 45
    assert cmp["identical"], cmp["first_difference"]      # the plate noise of the model included
    _, _, cmp2 = replay(tmp_path / "rec", {"control.lqr_q_pos_per_m2": 900.0})   # another gain
    assert cmp2["commands_identical"] < cmp2["frames"]


@pytest.mark.realtime
def test_a_live_loop_record_replays_exactly(tmp_path):
    """run_loop (the live path: monotonic clock, streamer timing, mailbox modes) with the
    in-process twin arm, recorded losslessly, replays bit for bit."""
    from test_robot_run import rig_setup

    from urbop.record.writer import RecordWriter
    from urbop.robot.run import run_loop
    from urbop.sim.camera import synthetic_hsv

    cfg = load_config(overrides={**SMALL, "control.controller": "lqr", "record.live_video": "huffyuv"})
    arm, geom, rig, src, cal, det = rig_setup(cfg)
    rec = RecordWriter(tmp_path / "rec", kind="run-sim", cfg=cfg, calibration=cal,
                       hsv=synthetic_hsv(cfg.render, cal),
                       detector_cfg=det.cfg, video=cfg.record.live_video, fps=cfg.camera.fps, blocking_video=False,
                       clock="monotonic", ticks=True)
    rig.start()
    try:
        res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=det, calibration=cal,
                       controller=make_controller(cfg), duration_s=2.0, truth=lambda f: f.truth,
                       on_started=rig.release, on_step=rec.step, on_tick=rec.tick)
    finally:
        rig.stop()
    rec.meta["clock"]["t0_s"] = res.started_s
    rec.close(None, complete=res.ok, end_reason=res.reason)
    r, out, cmp = replay(tmp_path / "rec")
    # 60 frames in 2 s; a loaded machine processes fewer and drops the rest (newest frame wins).
    assert r.meta["video_dropped"] == 0 and len(out.rows) == res.frames >= 10 and res.frames + res.dropped > 40
    assert {f.sent_mode for f in r.frames} >= {"track"}
    assert cmp["identical"], cmp["first_difference"]
    ticks = (tmp_path / "rec" / "ticks.csv").read_text().splitlines()
    assert "tcp_x_m" in ticks[0] and "robot_mode" in ticks[0]
    assert len(ticks) - 1 == res.streamer["sent"] > 40, (len(ticks) - 1, res.streamer["sent"])   # every command sent


# -- damaged records, through the command line (in-process: fast) -------------------------------
def run_replay(capsys, *args):
    code = main(["replay", *map(str, args)])
    out = capsys.readouterr()
    return code, out.out, out.err


def one_line_error(err):
    errors = [ln for ln in err.splitlines() if "error" in ln]
    assert len(errors) == 1 and "Traceback" not in err, err
    return errors[0]


def test_a_truncated_video_is_one_line_and_partial_replays_what_is_readable(sim_record, tmp_path, capsys):
    rec = copy(sim_record, tmp_path)
    video = rec / "video.mkv"
    data = video.read_bytes()
    video.write_bytes(data[: len(data) // 2])
    code, out, err = run_replay(capsys, rec, "--out", tmp_path / "o1")
    assert code == 2
    line = one_line_error(err)
    assert "truncated" in line and "--partial" in line
    assert not (tmp_path / "o1").exists()                      # nothing half-written
    code, out, err = run_replay(capsys, rec, "--partial", "--compare", "--out", tmp_path / "o2")
    assert code == 0, err
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert 10 < s["frames"] < 60 and s["partial_problems"]
    assert s["compare"]["identical"]                           # what was replayed is exact
    assert "partial:" in out


def test_a_missing_video_replays_the_recorded_detections_with_partial(sim_record, tmp_path, capsys):
    rec = copy(sim_record, tmp_path)
    (rec / "video.mkv").unlink()
    code, _, err = run_replay(capsys, rec, "--out", tmp_path / "o1")
    assert code == 2 and "video.mkv: missing" in one_line_error(err)
    code, out, err = run_replay(capsys, rec, "--partial", "--compare", "--out", tmp_path / "o2")
    assert code == 0, err
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert s["detections_from_record"] == 60 and s["compare"]["identical"]


@pytest.mark.parametrize("damage, message", [
    ("meta-json", "meta.json: not valid JSON"),
    ("version", "record format version 99"),
    ("row", "line 11 has"),
    ("not-closed", "died before its record was closed"),
])
def test_damage_is_one_line_and_partial_replays_anyway(sim_record, tmp_path, capsys, damage, message):
    rec = copy(sim_record, tmp_path)
    meta = json.loads((rec / "meta.json").read_text())
    if damage == "meta-json":
        (rec / "meta.json").write_text((rec / "meta.json").read_text()[:40])
    elif damage == "version":
        meta["version"] = 99
        (rec / "meta.json").write_text(json.dumps(meta))
    elif damage == "row":
        lines = (rec / "frames.csv").read_text().splitlines(keepends=True)
        lines[10] = lines[10][: len(lines[10]) // 2] + "\n"
        (rec / "frames.csv").write_text("".join(lines))
    elif damage == "not-closed":
        meta["closed"] = False
        (rec / "meta.json").write_text(json.dumps(meta))
    code, _, err = run_replay(capsys, rec, "--out", tmp_path / "o1")
    assert code == 2
    line = one_line_error(err)
    assert message in line and "--partial" in line
    code, out, err = run_replay(capsys, rec, "--partial", "--out", tmp_path / "o2")
    assert code == 0, err
    assert message.split(":")[0] in out


@pytest.mark.parametrize("damage, message", [
    ("no-frames", "frames.csv: missing"),
    ("config-key", "another urbop version"),
    ("not-a-record", "not a urbop record"),
    ("columns", "lacks the column(s) t_s"),
])
def test_unreplayable_damage_is_one_line_even_with_partial(sim_record, tmp_path, capsys, damage, message):
    rec = copy(sim_record, tmp_path)
    if damage == "no-frames":
        (rec / "frames.csv").unlink()
    elif damage == "config-key":
        (rec / "config.toml").write_text((rec / "config.toml").read_text() + "\n[future]\nkey = 1\n")
    elif damage == "not-a-record":
        meta = json.loads((rec / "meta.json").read_text())
        meta["format"] = "something-else"
        (rec / "meta.json").write_text(json.dumps(meta))
    elif damage == "columns":
        text = (rec / "frames.csv").read_text()
        (rec / "frames.csv").write_text(text.replace(",t_s,", ",time,", 1))
    code, _, err = run_replay(capsys, rec, "--partial", "--out", tmp_path / "o")
    assert code == 2
    assert message in one_line_error(err)


def test_replay_refuses_flags_that_do_not_apply(sim_record, capsys, tmp_path):
    code, _, err = run_replay(capsys, sim_record, "--pixel-scale", "0.5", "--out", tmp_path / "o")
    assert code == 2 and "--pixel-scale is for plain videos" in one_line_error(err)
    code, _, err = run_replay(capsys, tmp_path / "nothing-here", "--out", tmp_path / "o")
    assert code == 2 and "no such record, video file or image folder" in one_line_error(err)


def test_record_helpers_raise_record_errors(tmp_path):
    with pytest.raises(RecordError, match="no such record folder"):
        open_record(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordError, match="not a urbop record"):
        open_record(tmp_path / "empty")


def test_a_record_made_before_the_learned_gain_and_latency_bank_replays_as_it_ran(tmp_path):
    """Issue 14's third round added keys whose defaults change the LQR (the learned gain, the
    latency bank). A record written before them does not name them; replayed, it must get what
    urbop did then, not today's defaults (and the user's flags still win)."""
    import re

    from urbop.config import KEYS_ADDED_LATER

    old = {**SMALL, "sim.duration_s": 2.0, "sim.start_mm": [60.0, -30.0], "control.controller": "lqr",
           **{k: v for k, v in KEYS_ADDED_LATER.items()}}
    run_and_write(load_config(overrides=old), tmp_path / "out", record=tmp_path / "rec")
    conf = tmp_path / "rec" / "config.toml"
    text = conf.read_text()
    for dotted in KEYS_ADDED_LATER:
        key = dotted.split(".", 1)[1]
        text, n = re.subn(rf"(?m)^{key} = .*\n", "", text)
        assert n == 1, key
    conf.write_text(text)                                  # as an older urbop wrote it
    _, _, cmp = replay(tmp_path / "rec")
    assert cmp["identical"], cmp["first_difference"]
    # Today's defaults would not have reproduced it (so the check above can fail):
    _, _, cmp_now = replay(tmp_path / "rec", {"control.kf_gain": True, "control.kf_latency_bank_s": [0.033, 0.067, 0.1]})
    assert not cmp_now["identical"]
