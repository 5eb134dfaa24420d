"""Every user mistake of issue 10's list, run as a user runs it (a subprocess of the CLI): one
line on stderr naming the problem, a non-zero exit, no traceback, and nothing overwritten."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sim-320x180"
SIM_HSV = ROOT / "calibration" / "sim_hsv.toml"
FOOTAGE = ROOT.parent.parent / "shared" / "footage" / "giusenso_green_test2.mp4"
# Unwritable for every user, root included (root ignores file modes): sysfs refuses new entries.
UNWRITABLE = Path("/sys/urbop-test-unwritable/out")
FAST_SIM = ("--no-render", "--duration", "0.3")


def one_line_refusal(p, *needles: str) -> str:
    """The process failed with exactly one stderr line, no traceback, containing ``needles``."""
    assert p.returncode != 0, p.stdout
    assert "Traceback" not in p.stderr and "Traceback" not in p.stdout, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def a_file(path: Path, text: str = "earlier results, keep me\n") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


# -- --out naming an existing file ---------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ["sim", *FAST_SIM],
    ["sweep", "--set", "kp=0.3", "--seeds", "1", "--duration", "0.3"],
    ["replay", str(SAMPLE)],
    ["track", "synthetic", "--frames", "2", "--hsv", str(SIM_HSV)],
    ["run", "--sim", "--duration", "0.3"],
    ["run", "--robot-ip", "127.0.0.1", "--dry-run"],
], ids=["sim", "sweep", "replay", "track", "run-sim", "run"])
def test_out_naming_an_existing_file_is_one_line_and_the_file_is_kept(cli, tmp_path, argv):
    f = a_file(tmp_path / "notes.txt")
    p = cli(*argv, "--out", str(f), cwd=tmp_path, timeout=120)
    assert p.returncode == 2
    one_line_refusal(p, f"--out {f}", "is an existing file; expected a folder")
    assert f.read_text() == "earlier results, keep me\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["notes.txt"]      # no work started, nothing made


def test_calibrate_hsv_out_naming_a_folder_is_one_line(cli, tmp_path):
    folder = tmp_path / "cal"
    keep = a_file(folder / "keep.toml")
    img = tmp_path / "frame.png"
    _write_frame(img)
    p = cli("calibrate", "hsv", str(img), "--circle", "40,30,8", "--out", str(folder))
    assert p.returncode == 2
    one_line_refusal(p, f"--out {folder}: is a folder; expected a file name")
    assert keep.read_text() == "earlier results, keep me\n" and sorted(folder.iterdir()) == [keep]


@pytest.mark.parametrize("kind", ["hsv", "camera", "plate"])
def test_calibrate_refuses_to_overwrite_a_file_unless_told(cli, tmp_path, kind):
    img = tmp_path / "frame.png"
    _write_frame(img)
    target = a_file(tmp_path / "existing.toml")
    argv = {"hsv": ["hsv", str(img), "--circle", "40,30,8"],
            "camera": ["camera", str(img), "--cols", "9", "--rows", "6", "--square-mm", "25"],
            "plate": ["plate", str(img), "--lens", str(ROOT / "calibration" / "sim_camera.toml"), "--aruco"]}[kind]
    p = cli("calibrate", *argv, "--out", str(target))
    assert p.returncode == 2
    one_line_refusal(p, f"--out {target}: exists", "--overwrite")
    assert target.read_text() == "earlier results, keep me\n"


def test_calibrate_hsv_overwrites_only_with_overwrite(cli, tmp_path):
    img = tmp_path / "frame.png"
    _write_frame(img)
    target = a_file(tmp_path / "hsv.toml")
    p = cli("calibrate", "hsv", str(img), "--circle", "40,30,8", "--out", str(target), "--overwrite")
    assert p.returncode == 0, p.stderr
    assert "[hsv]" in target.read_text() and "earlier results" not in target.read_text()


def test_the_readme_calibrate_example_does_not_write_into_calibration(cli, tmp_path):
    """The README's own example writes under out/, and calibration/'s tracked file would be refused."""
    readme = (ROOT / "README.md").read_text()
    line = next(l for l in readme.splitlines() if l.startswith("$ urbop calibrate hsv"))
    out = line.split("--out ")[1].split()[0]
    assert not out.startswith("calibration/"), line
    tracked = ROOT / "calibration" / "footage_green_hsv.toml"
    before = tracked.read_bytes()
    img = tmp_path / "frame.png"
    _write_frame(img)
    p = cli("calibrate", "hsv", str(img), "--circle", "40,30,8", "--out", str(tracked))
    one_line_refusal(p, f"{tracked}: exists", "--overwrite")
    assert tracked.read_bytes() == before


# -- an unwritable output folder ------------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ["sim", *FAST_SIM, "--out", str(UNWRITABLE)],
    ["run", "--sim", "--duration", "0.3", "--out", str(UNWRITABLE)],
    ["calibrate", "hsv", "IMG", "--circle", "40,30,8", "--out", str(UNWRITABLE / "hsv.toml")],
    ["sim", *FAST_SIM, "--out", "FILE/sub"],
    ["calibrate", "hsv", "IMG", "--circle", "40,30,8", "--out", "FILE/hsv.toml"],
], ids=["sim", "run-sim", "calibrate", "sim-under-a-file", "calibrate-under-a-file"])
def test_an_unwritable_output_folder_is_one_line(cli, tmp_path, argv):
    img = tmp_path / "frame.png"
    _write_frame(img)
    f = a_file(tmp_path / "afile")
    argv = [str(img) if a == "IMG" else a.replace("FILE", str(f)) for a in argv]
    p = cli(*argv, timeout=120)
    assert p.returncode == 2
    line = one_line_refusal(p, "--out")
    assert "cannot write there" in line or "is a file, so no folder can be made there" in line, line
    assert f.read_text() == "earlier results, keep me\n"


def test_an_unwritable_record_folder_is_one_line(cli, tmp_path):
    p = cli("sim", *FAST_SIM, "--out", str(tmp_path / "o"), "--record", str(UNWRITABLE))
    one_line_refusal(p, f"--record {UNWRITABLE}", "cannot write there")


# -- earlier results refused unless --overwrite --------------------------------------------------
def test_sim_refuses_earlier_results_and_overwrite_replaces_them(cli, tmp_path):
    out = tmp_path / "o"
    assert cli("sim", *FAST_SIM, "--out", str(out)).returncode == 0
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    p = cli("sim", *FAST_SIM, "--seed", "3", "--out", str(out))
    assert p.returncode == 2
    one_line_refusal(p, f"--out {out}: holds earlier results", "--overwrite")
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before
    p = cli("sim", *FAST_SIM, "--seed", "3", "--out", str(out), "--overwrite")
    assert p.returncode == 0, p.stderr
    assert json.loads((out / "summary.json").read_text())["seed"] == 3


def test_a_folder_of_other_files_is_refused_too(cli, tmp_path):
    keep = a_file(tmp_path / "o" / "thesis.tex")
    p = cli("sim", *FAST_SIM, "--out", str(keep.parent))
    one_line_refusal(p, "holds other files (thesis.tex)")
    # --overwrite replaces urbop's outputs only: the other file stays.
    assert cli("sim", *FAST_SIM, "--out", str(keep.parent), "--overwrite").returncode == 0
    assert keep.read_text() == "earlier results, keep me\n" and (keep.parent / "summary.json").exists()


@pytest.mark.parametrize("argv", [["run", "--sim", "--duration", "0.3"],
                                  ["run", "--robot-ip", "127.0.0.1", "--dry-run"]], ids=["run-sim", "run"])
def test_run_refuses_earlier_results(cli, tmp_path, argv):
    out = tmp_path / "o"
    ticks = a_file(out / "ticks.csv", "t_s\n0.0\n")
    summary = a_file(out / "summary.json", '{"settled": true}\n')
    p = cli(*argv, "--out", str(out), timeout=120)
    assert p.returncode == 2
    one_line_refusal(p, f"--out {out}: holds earlier results", "--overwrite")
    assert ticks.read_text() == "t_s\n0.0\n" and summary.read_text() == '{"settled": true}\n'


def test_replay_refuses_earlier_results_and_overwrite_leaves_no_stale_comparison(cli, tmp_path):
    out = tmp_path / "o"
    assert cli("replay", str(SAMPLE), "--compare", "--out", str(out)).returncode == 0
    assert (out / "compare.csv").exists() and (out / "compare.png").exists()
    stamp = (out / "summary.json").read_bytes()
    p = cli("replay", str(SAMPLE), "--kp", "0.4", "--out", str(out))
    assert p.returncode == 2
    one_line_refusal(p, f"--out {out}: holds earlier results", "--overwrite")
    assert (out / "summary.json").read_bytes() == stamp
    p = cli("replay", str(SAMPLE), "--kp", "0.4", "--out", str(out), "--overwrite")
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert "compare" not in s
    assert sorted(f.name for f in out.iterdir()) == sorted(s["files"])    # no compare.csv/png left over
    assert "compare.csv" not in s["files"]


# -- conflicting or ignored flags ----------------------------------------------------------------
@pytest.mark.parametrize("argv, needle", [
    (["sim", "--kp", "0.3", "--controller", "lqr"], "--kp sets PID gains, but --controller lqr has none"),
    (["sim", "--ki", "0.1", "--kd", "0.2", "--controller", "place"], "--ki, --kd set PID gains, but --controller place"),
    (["replay", str(SAMPLE), "--kp", "0.3", "--controller", "lqr"], "--kp sets PID gains, but --controller lqr"),
    (["run", "--sim", "--kd", "0.3", "--controller", "lqr"], "--kd sets PID gains, but --controller lqr"),
    (["run", "--sim", "--camera", "0"], "--camera 0 is for a live run; --sim uses the synthetic camera"),
    (["run", "--robot-ip", "127.0.0.1", "--sim-host", "127.0.0.5"], "--sim-host is the virtual controller's"),
    (["sim", "--no-render", "--video"], "--video writes the rendered frames, but the run is not rendered"),
    (["track", str(SAMPLE / "frames.csv"), "--hsv", str(SIM_HSV), "--frames", "5"], "--frames sets how many"),
    (["track", "synthetic", "--hsv", str(SIM_HSV), "--fps", "10"], "--fps: for videos and image folders"),
    (["track", "0", "--hsv", str(SIM_HSV), "--fps", "10"], "0: --fps is for video files and image folders"),
    (["track", "/dev/video7", "--hsv", str(SIM_HSV), "--dedupe", "on"], "/dev/video7: --dedupe is for video files"),
    (["replay", str(SAMPLE / "VIDEO"), "--hsv", str(SIM_HSV), "--kp", "0.3"],
     "--kp sets the controller, but without --calibration FILE or --pixel-scale MM_PER_PX no controller runs"),
], ids=["sim-kp-lqr", "sim-gains-place", "replay-kp-lqr", "run-kd-lqr", "run-sim-camera", "run-sim-host",
        "sim-no-render-video", "track-frames", "track-synthetic-fps", "track-camera-fps", "track-camera-dedupe", "replay-video-kp-without-positions"])
def test_conflicting_or_ignored_flags_are_refused(cli, tmp_path, argv, needle):
    video = next(SAMPLE.glob("video.*"))      # the sample record's video, replayed as a plain video
    argv = [str(video) if a.endswith("/VIDEO") else a for a in argv]
    out = tmp_path / "o"
    p = cli(*argv, "--out", str(out), timeout=120)
    assert p.returncode == 2
    one_line_refusal(p, needle)
    assert not out.exists()                                 # refused before any work, nothing made


def test_sim_video_is_written_when_rendered(cli, tmp_path):
    """The other side of the refusal above: with rendering, --video does write video.mp4."""
    out = tmp_path / "o"
    p = cli("sim", "--duration", "0.2", "--video", "--out", str(out), "--config", str(_small_config(tmp_path)))
    assert p.returncode == 0, p.stderr
    assert (out / "video.mp4").stat().st_size > 0 and "video.mp4" in p.stdout


# -- helpers ---------------------------------------------------------------------------------------
def _write_frame(path: Path) -> None:
    import cv2
    import numpy as np

    img = np.full((60, 80, 3), (40, 40, 40), np.uint8)
    cv2.circle(img, (40, 30), 8, (0, 140, 255), -1)
    assert cv2.imwrite(str(path), img)


def _small_config(tmp_path: Path) -> Path:
    cfg = tmp_path / "small.toml"
    cfg.write_text("[camera]\nwidth_px = 320\nheight_px = 180\nfx_px = 233.33\nfy_px = 233.33\n")
    return cfg


def test_a_robot_address_that_does_not_resolve_is_bad_input(cli, tmp_path):
    # Bad input (exit 2, as the README's exit codes say), one line, before anything is written.
    p = cli("run", "--robot-ip", "10.0.0.300", "--out", str(tmp_path / "o"))
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and "does not resolve" in p.stderr and "Traceback" not in p.stderr
