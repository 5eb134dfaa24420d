"""Records and replay as a user meets them: the sample record in recordings/, records that
survive Ctrl-C, SIGTERM and SIGKILL, plain videos and image folders, one-line errors."""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from urbop.cli import main
from urbop.record.reader import open_record

from conftest import SRC, run_cli_with_hook

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sim-320x180"
SMALL_TOML = """[camera]
width_px = 320
height_px = 180
fx_px = 233.33333333333334
fy_px = 233.33333333333334
"""


def run_main(capsys, *args):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def spawn(*args, cwd=None):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "urbop", *map(str, args)], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc, timeout):
    """``proc.communicate(timeout)``; a child that overruns is asked for its threads' stacks
    (SIGUSR1: urbop prints them), then killed (no run left loading the machine for the rest of
    the suite), and the failure shows the stacks."""
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"the run did not end within {timeout} s; its threads then:\n{err[-6000:]}") from None


def wait_for_rows(path, n, proc, timeout_s=60.0):
    """Until ``path`` (a CSV flushed about every second) holds ``n`` data rows."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.communicate()}")
        if path.exists() and path.read_text().count("\n") > n:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {n} rows in {timeout_s} s")


# Cross-host tolerances for the sample record: it was made on one CPU, and OpenCV's and NumPy's
# vectorised paths round differently on another (measured on a second host: 113 of 120 frames
# differ, by at most 0.0064 px, 0.0063 mm and 0.00056 deg). Bit-exact comparison stays for a
# record made and replayed on the same machine (test_a_fresh_sim_record_replays_bit_for_bit).
CROSS_HOST_TOL = {"u_px": 1e-2, "v_px": 1e-2, "r_px": 1e-2,            # px
                  "x_m": 1e-5, "y_m": 1e-5, "est_x_m": 1e-5, "est_y_m": 1e-5,   # 0.01 mm
                  **{f"{a}_tilt_{ax}_rad": math.radians(1e-3) for a in ("cmd", "sent") for ax in "xy"}}


def _num(text: str) -> float:
    return math.nan if text in ("", "nan") else float(text)


def largest_differences(compare_csv: Path) -> tuple[dict[str, float], int]:
    """Per compared number, the largest |recorded - recomputed| over all frames of compare.csv
    (NaN against NaN is equal, NaN against a number infinitely different), and how many frames
    differ in 'found' or the mailbox mode (which no tolerance excuses)."""
    import csv

    worst = dict.fromkeys(CROSS_HOST_TOL, 0.0)
    discrete = 0
    with compare_csv.open(newline="") as fh:
        for row in csv.DictReader(fh):
            discrete += row["rec_found"] != row["new_found"] or row["rec_sent_mode"] != row["new_sent_mode"]
            for k in worst:
                a, b = _num(row[f"rec_{k}"]), _num(row[f"new_{k}"])
                d = 0.0 if math.isnan(a) and math.isnan(b) else abs(a - b) if not (math.isnan(a) or math.isnan(b)) \
                    else math.inf
                worst[k] = max(worst[k], d)
    return worst, discrete


def test_the_sample_record_replays_within_the_cross_host_tolerances(capsys, tmp_path):
    """recordings/sim-320x180, made by 'urbop sim --record' on another machine (see
    recordings/README.md): bit for bit on the CPU that made it, within CROSS_HOST_TOL elsewhere."""
    meta = json.loads((SAMPLE / "meta.json").read_text())
    assert meta["kind"] == "sim" and meta["closed"] and meta["complete"] and meta["video"]["lossless"]
    assert sum(f.stat().st_size for f in SAMPLE.iterdir()) < 4e6
    code, out, err = run_main(capsys, "replay", SAMPLE, "--compare", "--out", tmp_path / "o")
    assert code == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["compare"]["frames"] == meta["frames"] == 120
    worst, discrete = largest_differences(tmp_path / "o" / "compare.csv")
    assert discrete == 0
    over = {k: d for k, d in worst.items() if not d <= CROSS_HOST_TOL[k]}
    assert not over, f"beyond the cross-host tolerance: {over}"
    assert ("identical: all 120 frames" in out) == s["compare"]["identical"]
    for name in ("track.csv", "commands.csv", "compare.csv", "replay.png", "compare.png", "summary.json"):
        assert (tmp_path / "o" / name).stat().st_size > 0
    # The tolerances are tight enough to see a real change: another gain is far outside them.
    code, _, err = run_main(capsys, "replay", SAMPLE, "--kp", "0.4", "--compare", "--no-plots", "--out", tmp_path / "kp")
    assert code == 0, err
    worst_kp, _ = largest_differences(tmp_path / "kp" / "compare.csv")
    assert worst_kp["cmd_tilt_x_rad"] > 100 * CROSS_HOST_TOL["cmd_tilt_x_rad"]


def test_a_fresh_sim_record_replays_bit_for_bit(capsys, tmp_path):
    """Recorded and replayed on this machine, in this run, with the sample record's own
    configuration: every detection, position, estimate and command is identical."""
    code, _, err = run_main(capsys, "sim", "--config", ROOT / "recordings" / "sim-small.toml", "--duration", 1.5,
                            "--record", tmp_path / "rec", "--out", tmp_path / "sim")
    assert code == 0, err
    code, out, err = run_main(capsys, "replay", tmp_path / "rec", "--compare", "--no-plots", "--out", tmp_path / "o")
    assert code == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["compare"]["frames"] == 45 and s["compare"]["identical"], s["compare"]["first_difference"]
    assert "identical: all 45 frames" in out
    worst, discrete = largest_differences(tmp_path / "o" / "compare.csv")
    assert discrete == 0 and all(d == 0.0 for d in worst.values()), worst


def test_sigterm_closes_a_sim_record_and_it_replays_exactly(tmp_path):
    (tmp_path / "small.toml").write_text(SMALL_TOML)
    proc = spawn("sim", "--config", tmp_path / "small.toml", "--duration", 600, "--record", tmp_path / "rec",
                 "--out", tmp_path / "out")
    wait_for_rows(tmp_path / "rec" / "frames.csv", 60, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = finish(proc, 60)
    assert proc.returncode == 130, err
    rec = open_record(tmp_path / "rec")            # closed: no --partial needed
    assert rec.meta["closed"] and not rec.meta["complete"] and rec.meta["end_reason"] == "terminated"
    assert rec.meta["video_frames"] == len(rec.frames) >= 60
    code = main(["replay", str(tmp_path / "rec"), "--compare", "--no-plots", "--out", str(tmp_path / "o")])
    assert code == 0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["compare"]["identical"]


def test_a_sigterm_that_comes_inside_a_finalizer_still_ends_a_recorded_sim(tmp_path, monkeypatch):
    """A signal handler that raises lands wherever the main thread is; inside a finalizer the
    exception is dropped (the sim ran its whole 20 s). The recorded sim's handlers only note the
    signal: nothing is raised inside the finalizer, and the sim ends at its next frame, the record
    closed as terminated."""
    from urbop.commands.sim import run_and_write
    from urbop.config import load_config
    from urbop.record.writer import RecordWriter

    (tmp_path / "small.toml").write_text(SMALL_TOML)
    cfg = load_config(tmp_path / "small.toml", overrides={"sim.duration_s": 20.0})
    dropped = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_type))

    class SignalInFinalizer:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10000):      # the handler runs here, inside the finalizer
                pass

    step = RecordWriter.step
    calls = []

    def stepping(self, *a, **k):
        calls.append(1)
        if len(calls) == 10:
            SignalInFinalizer()          # made and dropped at once: its finalizer runs now
        return step(self, *a, **k)

    monkeypatch.setattr(RecordWriter, "step", stepping)
    result = run_and_write(cfg, tmp_path / "out", record=tmp_path / "rec")
    assert dropped == []                                   # nothing raised inside the finalizer
    assert result.interrupted and 10 <= len(calls) <= 12
    rec = open_record(tmp_path / "rec")
    assert rec.meta["closed"] and not rec.meta["complete"] and rec.meta["end_reason"] == "terminated"


def test_a_killed_sim_leaves_a_record_that_replays_with_partial(tmp_path, capsys):
    (tmp_path / "small.toml").write_text(SMALL_TOML)
    proc = spawn("sim", "--config", tmp_path / "small.toml", "--duration", 600, "--record", tmp_path / "rec",
                 "--out", tmp_path / "out")
    wait_for_rows(tmp_path / "rec" / "frames.csv", 60, proc)
    proc.kill()
    proc.communicate(timeout=30)
    meta = json.loads((tmp_path / "rec" / "meta.json").read_text())
    assert meta["closed"] is False
    code, _, err = run_main(capsys, "replay", tmp_path / "rec", "--out", tmp_path / "o1")
    assert code == 2 and "died before its record was closed" in err and "--partial" in err
    assert len(err.strip().splitlines()) == 1
    code, out, err = run_main(capsys, "replay", tmp_path / "rec", "--partial", "--compare", "--no-plots",
                              "--out", tmp_path / "o2")
    assert code == 0, err
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert s["frames"] >= 60 and s["compare"]["identical"]


@pytest.mark.slow
@pytest.mark.realtime
def test_ctrl_c_mid_run_leaves_a_closed_record_of_the_live_path_that_replays_exactly(tmp_path):
    """urbop run --sim (virtual controller, ur_rtde, real time) with a lossless record: SIGINT
    stops the run, the arm and the record cleanly; the replay reproduces every frame."""
    (tmp_path / "small.toml").write_text(SMALL_TOML)
    proc = spawn("run", "--sim", "--config", tmp_path / "small.toml", "--duration", 30, "--quiet",
                 "--record", tmp_path / "rec", "--record-video", "huffyuv", "--out", tmp_path / "out")
    wait_for_rows(tmp_path / "rec" / "frames.csv", 45, proc)
    proc.send_signal(signal.SIGINT)
    out, err = finish(proc, 60)
    assert proc.returncode == 130, err
    rec = open_record(tmp_path / "rec")
    assert rec.meta["kind"] == "run-sim" and rec.meta["closed"] and not rec.meta["complete"]
    assert rec.meta["end_reason"].startswith("interrupted")
    assert (tmp_path / "rec" / "summary.json").exists() and (tmp_path / "rec" / "ticks.csv").exists()
    events = [json.loads(x)["event"] for x in (tmp_path / "rec" / "events.jsonl").read_text().splitlines()]
    assert "interrupted" in events and events[-1] == "record closed"
    code = main(["replay", str(tmp_path / "rec"), "--compare", "--no-plots", "--out", str(tmp_path / "o")])
    assert code == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["frames"] >= 45 and s["compare"]["identical"], s["compare"]["first_difference"]



def test_a_ctrl_c_while_the_outputs_are_written_waits_for_them(tmp_path):
    """The loop has ended (its "stopped" event is on disk) and a Ctrl-C comes while the record,
    the CSVs, summary.json and the plots are written: it is held and said, the outputs are
    finished whole, then it acts (exit 130)."""
    (tmp_path / "small.toml").write_text(SMALL_TOML)
    proc = spawn("run", "--sim", "--config", tmp_path / "small.toml", "--duration", 2, "--quiet",
                 "--record", tmp_path / "rec", "--out", tmp_path / "out")
    events = tmp_path / "out" / "events.jsonl"
    end = time.monotonic() + 90
    while not (events.exists() and '"stopped"' in events.read_text()):
        assert proc.poll() is None and time.monotonic() < end, "the run ended before its loop's end was seen"
        time.sleep(0.005)
    proc.send_signal(signal.SIGINT)
    out, err = finish(proc, 60)
    assert proc.returncode == 130, err
    assert "finishing the run's outputs first (Ctrl-C again to abandon them)" in err, err
    assert "Traceback" not in err
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["reason"] == "duration" and s["streamer"]["arm_stopped"] is True
    with open(tmp_path / "out" / "trajectory.csv") as fh:
        assert len(list(csv.DictReader(fh))) == s["frames"] > 0
    assert (tmp_path / "out" / "trajectory.png").exists()
    rec = open_record(tmp_path / "rec")
    assert rec.meta["closed"] and rec.meta["complete"] and len(rec.frames) == s["frames"]


def test_an_error_while_a_ctrl_c_is_held_is_the_one_reported(tmp_path):
    """A Ctrl-C held while the outputs are written, and the writing then fails (both from inside
    the summary, so they land in that window every time): the run ends on the error, in one line
    with exit 1, not as "interrupted" (the held signal, delivered in a ``finally``, replaced it)."""
    (tmp_path / "small.toml").write_text(SMALL_TOML)
    p = run_cli_with_hook("urbop.commands.run._summary",
                          "from urbop.errors import RobotError\n"
                          "os.kill(os.getpid(), signal.SIGINT)\n"
                          "raise RobotError('the summary could not be made (the test says so)')",
                          "run", "--sim", "--config", str(tmp_path / "small.toml"), "--duration", "1", "--quiet",
                          "--out", str(tmp_path / "out"), timeout=120)
    assert p.returncode == 1, (p.returncode, p.stdout, p.stderr)
    assert "finishing the run's outputs first (Ctrl-C again to abandon them)" in p.stderr, p.stderr
    assert p.stderr.strip().splitlines()[-1] == ("urbop run: error: the summary could not be made "
                                                 "(the test says so)"), p.stderr
    assert "interrupted" not in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert ("urbop run: the Ctrl-C that came while the outputs were written is not acted on: "
            "the command ends on its error") in p.stderr, p.stderr


@pytest.mark.slow
@pytest.mark.realtime
def test_a_killed_live_run_loses_at_most_about_the_last_second(tmp_path, capsys):
    (tmp_path / "small.toml").write_text(SMALL_TOML)
    proc = spawn("run", "--sim", "--config", tmp_path / "small.toml", "--duration", 30, "--quiet",
                 "--record", tmp_path / "rec", "--record-video", "huffyuv", "--out", tmp_path / "out")
    wait_for_rows(tmp_path / "rec" / "frames.csv", 75, proc)
    killed_at = time.monotonic()          # the same clock as the record's t_s (CLOCK_MONOTONIC)
    proc.kill()
    proc.communicate(timeout=30)
    rec = open_record(tmp_path / "rec", partial=True)
    assert not rec.closed and rec.problems
    last = rec.frames[-1].t_s
    # Rows are flushed every second: what is lost is the rows since the last flush (plus a
    # margin for a loaded machine).
    assert killed_at - last < 2.0, killed_at - last
    cap = cv2.VideoCapture(str(rec.video_path))
    in_video = 0
    while cap.read()[0]:
        in_video += 1
    with_pixels = [f for f in rec.frames if 0 <= f.video_frame < in_video]
    assert with_pixels and killed_at - with_pixels[-1].t_s < 2.5
    code, out, err = run_main(capsys, "replay", tmp_path / "rec", "--partial", "--compare", "--no-plots",
                              "--out", tmp_path / "o")
    assert code == 0, err
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["compare"]["identical"]


# -- plain videos and image folders -------------------------------------------------------------
def test_the_real_footage_replays_with_pixel_derived_positions(capsys, tmp_path, footage):
    code, out, err = run_main(capsys, "replay", footage / "giusenso_green_test2.mp4", "--hsv",
                              ROOT / "calibration" / "footage_green_hsv.toml", "--pixel-scale", "0.67",
                              "--max-frames", 700, "--no-plots", "--out", tmp_path / "o")
    assert code == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["positions"] == "pixel-derived" and "NOT plate coordinates" in s["positions_note"]
    assert s["frames"] == 700 and s["detection_rate"] > 0.9 and 20 < s["controller_updates"] < 60
    header = (tmp_path / "o" / "track.csv").read_text().splitlines()[0].split(",")
    assert "x_pix_m" in header and "x_m" not in header
    cmds = (tmp_path / "o" / "commands.csv").read_text().splitlines()
    assert len(cmds) == 701
    assert "pixel-derived" in out


def test_an_image_folder_without_calibration_replays_detections_only(capsys, tmp_path, footage):
    code, out, err = run_main(capsys, "replay", footage / "giusenso_3balls_lighting", "--hsv",
                              ROOT / "calibration" / "footage_3balls_red_hsv.toml", "--out", tmp_path / "o")
    assert code == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["positions"] == "none" and s["frames"] == 7 and s["settings"]["controller"] is None
    assert not (tmp_path / "o" / "commands.csv").exists() and (tmp_path / "o" / "replay.png").exists()


def test_a_truncated_plain_video_is_one_line_and_partial_replays_it(capsys, tmp_path, small_cfg):
    from urbop.sim.camera import SyntheticCamera, synthetic_calibration, synthetic_hsv
    from urbop.vision.calibration import calibration_toml, hsv_toml

    cam = SyntheticCamera(small_cfg.camera, small_cfg.plate, small_cfg.ball, small_cfg.render, seed=3)
    video = tmp_path / "clip.mkv"
    w = cv2.VideoWriter(str(video), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"HFYU"), 30.0,
                        (small_cfg.camera.width_px, small_cfg.camera.height_px))
    for i in range(40):
        w.write(cam.render([(0.05 * np.cos(i / 8), 0.03 * np.sin(i / 8))], i))
    w.release()
    data = video.read_bytes()
    video.write_bytes(data[: int(len(data) * 0.6)])
    cal = synthetic_calibration(small_cfg.camera, small_cfg.plate, small_cfg.ball)
    (tmp_path / "cal.toml").write_text(calibration_toml(cal, "test"))
    (tmp_path / "hsv.toml").write_text(hsv_toml(synthetic_hsv(small_cfg.render, cal), "test"))
    args = ["replay", video, "--hsv", tmp_path / "hsv.toml", "--calibration", tmp_path / "cal.toml", "--no-plots"]
    code, _, err = run_main(capsys, *args, "--out", tmp_path / "o1")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "of the 40 frames the container announces" in err and "--partial" in err
    code, out, err = run_main(capsys, *args, "--partial", "--out", tmp_path / "o2")
    assert code == 0, err
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert 10 < s["frames"] < 40 and s["positions"] == "plate" and s["detection_rate"] == 1.0


@pytest.mark.parametrize("args, message", [
    (["sim", "--record-video", "huffyuv"], "--record-video chooses the codec of a record: add --record DIR"),
    (["sim", "--record-video", "h264"], "invalid choice: 'h264'"),
    (["replay", "{clip}"], "give --hsv FILE"),
    (["replay", "{clip}", "--hsv", "{hsv}", "--compare"], "--compare needs a run record"),
    (["replay", "{clip}", "--hsv", "{hsv}", "--calibration", "{cal}", "--pixel-scale", "1"],
     "--pixel-scale is only for replaying without one"),
])
def test_bad_flags_are_one_line_errors(cli, tmp_path, args, message):
    (tmp_path / "clip.avi").write_bytes(b"")
    hsv = ROOT / "calibration" / "sim_hsv.toml"
    cal = ROOT / "calibration" / "sim_camera.toml"
    args = [a.format(clip=tmp_path / "clip.avi", hsv=hsv, cal=cal) for a in args]
    r = cli(*args, "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and message in r.stderr, r.stderr


def test_recording_into_a_used_folder_is_refused_before_the_run(capsys, tmp_path):
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "notes.txt").write_text("mine")
    code, _, err = run_main(capsys, "sim", "--no-render", "--duration", 1, "--record", tmp_path / "rec",
                            "--out", tmp_path / "o")
    assert code == 2 and "is not empty" in err and (tmp_path / "rec" / "notes.txt").read_text() == "mine"


def test_a_truncated_record_video_is_exactly_one_line_on_stderr(cli, tmp_path):
    """Through a real process: FFmpeg's own complaints must not reach the user either."""
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    data = (rec / "video.mkv").read_bytes()
    (rec / "video.mkv").write_bytes(data[: len(data) // 3])
    r = cli("replay", str(rec), "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "truncated" in r.stderr and "--partial" in r.stderr, r.stderr
