"""Going live (issue 11): one clock for every live source, calibrations checked against the
open camera, the pre-flight before any upload, the first-session rig config, the labelled dry
run, and a rehearsal of ``urbop run --robot-ip`` with a video as the camera against the virtual
controller, every motion command it received checked against the envelope.

The robot path is the real one: ur_rtde in its worker process, real loopback sockets, the
virtual controller in another process. Each live test takes a few seconds."""

from __future__ import annotations

import csv
import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from urbop.config import load_config
from urbop.control.controller import make_controller
from urbop.robot.arm import URRtdeArm
from urbop.robot.preflight import run_preflight
from urbop.robot.run import run_loop
from urbop.sim.camera import SyntheticCamera, write_synthetic_calibration
from urbop.sim.vurc.launcher import VurcProcess
from urbop.vision.calibration import load_calibration, load_hsv
from urbop.vision.detector import BallDetector, DetectorConfig
from urbop.vision.sources import CameraSource, CaptureClock, PacedSource, open_live_source, open_source

from conftest import SRC, controller_log, product_twin

# The in-process runs below have the priorities of a user's run (conftest.product_twin and
# URRtdeArm.from_config): the twin at SCHED_FIFO 30, the client's relay thread, the streamer
# and the loop as [robot] asks, where permitted. The pytest process's garbage collector once held
# the interpreter lock 0.5 s in such a run: run_loop collects and freezes the heap first (freeze_heap).

# A 640x360 camera with the first-session envelope (3 deg, 20 deg/s).
SMALL = ("[camera]\nwidth_px = 640\nheight_px = 360\nfx_px = 466.67\nfy_px = 466.67\n"
         "[limits]\nmax_tilt_deg = 3.0\nmax_tilt_rate_deg_s = 20.0\n")
BALL_M = (0.06, 0.01)          # the ball sits here in every frame: off centre along +x
FPS = 30.0


# -- shared material: a recorded video of an off-centre ball, and its calibrations ----------
@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("rig")
    (d / "small.toml").write_text(SMALL)
    cfg = load_config(d / "small.toml")
    cal_path, hsv_path = write_synthetic_calibration(str(d), cfg.camera, cfg.plate, cfg.ball, cfg.render)
    cam = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=4)
    frames = [cam.render([BALL_M], i) for i in range(90)]
    video = d / "ball.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (640, 360))
    for f in frames:
        w.write(f)
    w.release()
    images = d / "images"
    images.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(images / f"{i:04d}.png"), f)
    return {"dir": d, "cfg": cfg, "cal": Path(cal_path), "hsv": Path(hsv_path), "video": video, "images": images,
            "frames": frames}


@pytest.fixture(scope="module")
def vurc():
    with product_twin(pstop_unlock_delay_s=0.0) as v:
        yield v


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(SRC))
    return subprocess.run([sys.executable, "-m", "urbop", *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


def dashboard(host: str, *commands: str) -> list[str]:
    with socket.create_connection((host, 29999), timeout=5) as s:
        f = s.makefile("rw")
        f.readline()
        out = []
        for c in commands:
            f.write(c + "\n")
            f.flush()
            out.append(f.readline().strip())
        return out


def wait_running(v) -> None:
    end = time.monotonic() + 10
    while time.monotonic() < end:
        st = v.faults.state()
        if st["robot_mode_name"] == "RUNNING" and st["safety_mode_name"] == "NORMAL":
            return
        time.sleep(0.05)
    raise AssertionError(f"the virtual controller did not come back: {v.faults.state()}")


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# -- 1. one clock ---------------------------------------------------------------------------
def test_capture_clock_uses_monotonic_driver_stamps_as_they_are():
    c = CaptureClock(latency_s=0.03)
    assert c.capture_time(100.000, 100.012) == 100.000
    assert c.capture_time(100.033, 100.050) == 100.033
    assert c.mode == "driver (monotonic)"


def test_capture_clock_maps_another_clock_by_the_fastest_frame():
    c = CaptureClock(latency_s=0.02)
    epoch = 1.7e9
    # true capture at monotonic 50.0 + k/30; frames arrive 20-60 ms later; the driver stamps
    # on the epoch clock (1.7e9 + true capture time)
    delays = [0.06, 0.045, 0.02, 0.05, 0.03]
    got = [c.capture_time(epoch + 50.0 + k / 30, 50.0 + k / 30 + d) for k, d in enumerate(delays)]
    assert c.mode == "driver (mapped)"
    # from the fastest frame on, the capture time is exact; before it, never later than arrival
    for k in range(2, 5):
        assert abs(got[k] - (50.0 + k / 30)) < 1e-6
    assert all(g <= 50.0 + k / 30 + d for k, (g, d) in enumerate(zip(got, delays)))
    assert got == sorted(got)


def test_capture_clock_without_driver_stamps_is_arrival_minus_latency():
    c = CaptureClock(latency_s=0.033)
    assert c.capture_time(0.0, 10.0) == pytest.approx(9.967)
    assert c.capture_time(math.nan, 10.05) == pytest.approx(10.017)
    assert c.mode == "arrival"


def test_a_video_played_as_a_camera_is_paced_at_its_own_rate_and_rebased(rig):
    t = [1000.0]
    slept = []

    def clock():
        return t[0]

    def sleep(s):
        slept.append(s)
        t[0] += s

    src = PacedSource(open_source(str(rig["video"]), dedupe=False), clock=clock, sleep=sleep)
    frames = [src.read() for _ in range(5)]
    assert [f.t_s for f in frames] == pytest.approx([1000.0 + k / FPS for k in range(5)])
    assert sum(slept) == pytest.approx(4 / FPS)
    t[0] += 0.5                       # the loop stalls for half a second: a camera drops those frames
    f = src.read()
    assert f.dropped_before >= 13 and f.t_s >= t[0] - 1 / FPS
    assert "played as a camera" in src.info.timing
    src.close()


def test_an_image_folder_played_as_a_camera_passes_over_late_frames_without_decoding_them(tmp_path):
    # A loaded machine: every decode takes 50 ms, more than a frame period. Decoding each late
    # frame to skip it, the playback would fall further behind with every frame and run out (a
    # rehearsal once ended before its trial's first frame); unread, it catches up at once.
    from urbop.vision.sources import ImageFolderSource

    img = np.zeros((36, 64, 3), np.uint8)
    for i in range(300):
        cv2.imwrite(str(tmp_path / f"{i:04d}.png"), img)
    t = [50.0]
    decoded = []

    def sleep(s):
        t[0] += s

    inner = ImageFolderSource(tmp_path, fps=30)
    load = inner._load

    def slow_load(f):
        decoded.append(f.name)
        t[0] += 0.05
        return load(f)

    inner._load = slow_load
    src = PacedSource(inner, clock=lambda: t[0], sleep=sleep)
    first = src.read()
    assert first.index == 0
    t[0] += 3.01                       # connecting the arm: the recording plays on, unread
    f = src.read()
    assert f is not None and f.name == "0090.png", f.name if f else None    # the frame due 3.0 s in
    assert decoded == ["0090.png"]     # the 89 frames before it were passed over unread
    assert f.dropped_before == 89 and src.dropped == 89
    g = src.read()                     # the loop keeps up again: the next frame, no drop
    assert g.name == "0091.png" and g.dropped_before == 0
    src.close()


class TimedCapture:
    """A camera through OpenCV's interface that delivers ``frames`` at 30 Hz in real time and
    stamps them on another clock (the epoch, ms) ``delay_s`` before they are handed over, as a
    driver with its own timestamps does; ``stamps=False``: no driver timestamps at all."""

    def __init__(self, frames, delay_s=0.025, stamps=True):
        self.frames, self.delay_s, self.stamps = frames, delay_s, stamps
        self.k = -1
        self.t0 = None
        self.captured = []            # true capture times, monotonic
        h, w = frames[0].shape[:2]
        self.props = {cv2.CAP_PROP_FRAME_WIDTH: float(w), cv2.CAP_PROP_FRAME_HEIGHT: float(h),
                      cv2.CAP_PROP_FPS: FPS, cv2.CAP_PROP_FOURCC: float(cv2.VideoWriter_fourcc(*"MJPG"))}
        self.stamp = 0.0

    def isOpened(self):
        return True

    def release(self):
        pass

    def set(self, prop, value):
        return prop in (cv2.CAP_PROP_FOURCC, cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT, cv2.CAP_PROP_FPS)

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.stamp
        return self.props.get(prop, 0.0)

    def grab(self):
        if self.t0 is None:
            self.t0 = time.monotonic()
        self.k += 1
        if self.k >= len(self.frames):
            return False
        capture = self.t0 + self.k / FPS
        wait = capture + self.delay_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self.captured.append(capture)
        self.stamp = (time.time() - (time.monotonic() - capture)) * 1000.0 if self.stamps else 0.0
        return True

    def retrieve(self):
        return True, self.frames[self.k]


def _live_loop(vurc, rig, source, duration_s: float = 1.2):
    """The live loop with the real ur_rtde arm against the virtual controller."""
    cfg = rig["cfg"]
    cal, hsv = load_calibration(rig["cal"]), load_hsv(rig["hsv"])
    vurc.faults.home()
    arm = URRtdeArm.from_config(vurc.host, cfg)     # as `urbop run` makes it
    arm.open()
    report = run_preflight(arm, cfg)
    assert report.ok, [c.line() for c in report.failed]
    arm.start_control()
    try:
        res = run_loop(cfg, source=source, arm=arm, geometry=report.geometry,
                       detector=BallDetector(DetectorConfig(hsv.hsv, hsv.radius_px)), calibration=cal,
                       controller=make_controller(cfg), duration_s=duration_s)
    finally:
        source.close()
        arm.disconnect()
    assert res.reason in ("duration", "end of source"), f"{res.error}\n{controller_log(vurc)}"
    return res


def _assert_tilts_toward_the_centre_within_a_second(res):
    assert res.reason in ("duration", "end of source"), res.error
    early = [r for r in res.rows if 0.0 <= r["t_s"] <= 1.0]
    assert early, "no frame in the first second"
    # frame times are on the loop's clock: within the run, not thousands of seconds away
    assert all(-0.5 < r["t_s"] < 5.0 for r in res.rows)
    assert all(math.isfinite(r["est_x_m"]) for r in early if r["found"])
    assert min(r["cmd_tilt_x_rad"] for r in early) < -math.radians(0.5)     # toward -x: the centre
    assert np.median(res.frame_age_s) < 0.25


def test_a_video_played_as_a_camera_drives_the_live_loop(vurc, rig):
    res = _live_loop(vurc, rig, open_live_source(str(rig["video"])))
    _assert_tilts_toward_the_centre_within_a_second(res)


def test_an_image_folder_played_as_a_camera_drives_the_live_loop(vurc, rig):
    res = _live_loop(vurc, rig, open_live_source(str(rig["images"]), fps=FPS))
    _assert_tilts_toward_the_centre_within_a_second(res)


@pytest.mark.parametrize("stamps", [True, False], ids=["driver-stamps-on-another-clock", "no-driver-stamps"])
def test_a_camera_drives_the_live_loop_with_capture_times_on_its_clock(vurc, rig, stamps):
    cap = TimedCapture(rig["frames"], delay_s=0.025, stamps=stamps)
    cam = CameraSource(0, capture_factory=lambda dev: cap, latency_s=0.025)
    frames_t = []
    orig = cam.read

    def read():
        f = orig()
        if f is not None:
            frames_t.append(f.t_s)
        return f

    cam.read = read
    res = _live_loop(vurc, rig, cam)
    _assert_tilts_toward_the_centre_within_a_second(res)
    err = np.abs(np.array(frames_t) - np.array(cap.captured[:len(frames_t)]))
    # capture times, not arrival times (25 ms later); loose bounds for a loaded machine
    assert np.median(err) < 0.012
    assert cam.clock.mode == ("driver (mapped)" if stamps else "arrival")


# -- 2. calibrations against the open camera --------------------------------------------------
def test_run_refuses_a_calibration_of_another_resolution_before_the_arm_is_touched(vurc, rig, tmp_path):
    before = vurc.faults.counters()
    p = run_cli("run", "--robot-ip", vurc.host, "--config", str(rig["dir"] / "small.toml"),
                "--calibration", str(SRC.parent / "calibration" / "sim_camera.toml"), "--hsv", str(rig["hsv"]),
                "--camera", str(rig["video"]), "--out", str(tmp_path / "o"), "--quiet")
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and "1920x1080" in p.stderr and "640x360" in p.stderr
    after = vurc.faults.counters()
    assert after["dashboard_commands"] == before["dashboard_commands"]   # not even asked
    assert after["programs_received"] == before["programs_received"]


def test_run_refuses_an_hsv_file_of_another_resolution(vurc, rig, tmp_path):
    p = run_cli("run", "--robot-ip", vurc.host, "--config", str(rig["dir"] / "small.toml"),
                "--calibration", str(rig["cal"]), "--hsv", str(SRC.parent / "calibration" / "sim_hsv.toml"),
                "--camera", str(rig["video"]), "--out", str(tmp_path / "o"), "--quiet")
    assert p.returncode == 2 and p.stderr.count("\n") == 1
    assert "sim_hsv.toml" in p.stderr and "1920x1080" in p.stderr and "640x360" in p.stderr


# -- 3. pre-flight ----------------------------------------------------------------------------
def _refused(vurc, rig, tmp_path, expect: str) -> str:
    programs = len(vurc.faults.programs())
    p = run_cli("run", "--robot-ip", vurc.host, "--config", str(rig["dir"] / "small.toml"),
                "--calibration", str(rig["cal"]), "--hsv", str(rig["hsv"]), "--camera", str(rig["video"]),
                "--out", str(tmp_path / "o"), "--quiet")
    assert p.returncode == 1, (p.stdout, p.stderr)
    assert p.stderr.count("\n") == 1 and expect in p.stderr and "nothing was uploaded" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr
    assert len(vurc.faults.programs()) == programs            # no control program was uploaded
    return p.stderr


def test_preflight_refuses_a_powered_off_arm_before_any_upload(vurc, rig, tmp_path):
    vurc.faults.home()
    dashboard(vurc.host, "power off")
    try:
        err = _refused(vurc, rig, tmp_path, "robot mode: POWER_OFF")
        assert "power on and release the brakes" in err
    finally:
        dashboard(vurc.host, "power on")
        time.sleep(0.5)
        dashboard(vurc.host, "brake release")
        wait_running(vurc)


def test_preflight_refuses_local_control(vurc, rig, tmp_path):
    vurc.faults.home()
    vurc.faults.remote_control(False)
    try:
        _refused(vurc, rig, tmp_path, "remote control: local control: switch the robot to remote control")
    finally:
        vurc.faults.remote_control(True)


def test_preflight_refuses_a_protective_stop(vurc, rig, tmp_path):
    vurc.faults.home()
    vurc.faults.protective_stop()
    try:
        _refused(vurc, rig, tmp_path, "safety mode: PROTECTIVE_STOP")
    finally:
        dashboard(vurc.host, "unlock protective stop")
        wait_running(vurc)


def test_preflight_refuses_a_home_pose_that_is_not_level(vurc, rig, tmp_path):
    q = list(vurc.faults.state()["actual_q"])
    q[4] += math.radians(5.0)          # the wrist turned: the plate tilts by about 5 deg
    vurc.faults.home(q)
    try:
        _refused(vurc, rig, tmp_path, "the plate is not level at the home pose")
    finally:
        vurc.faults.home()


def test_run_check_prints_every_check_and_uploads_nothing(vurc, rig, tmp_path):
    vurc.faults.home()
    programs = len(vurc.faults.programs())
    p = run_cli("run", "--robot-ip", vurc.host, "--check", "--out", str(tmp_path / "c"))
    assert p.returncode == 0, p.stderr
    for name in ("robot mode", "safety mode", "remote control", "program state", "payload", "TCP",
                 "home pose level", "plate centre in the workspace", "envelope corners"):
        assert f"ok    {name}" in p.stdout
    assert json.loads((tmp_path / "c" / "preflight.json").read_text())["ok"] is True
    # two faults at once: one line each, with what to do
    vurc.faults.remote_control(False)
    dashboard(vurc.host, "power off")
    try:
        p = run_cli("run", "--robot-ip", vurc.host, "--check")
        assert p.returncode == 1
        fails = [line for line in p.stdout.splitlines() if "FAIL" in line]
        assert len(fails) == 2 and "POWER_OFF" in fails[0] and "local control" in fails[1]
        assert p.stderr.count("\n") == 1 and "2 of" in p.stderr
    finally:
        vurc.faults.remote_control(True)
        dashboard(vurc.host, "power on")
        time.sleep(0.5)
        dashboard(vurc.host, "brake release")
        wait_running(vurc)
    assert len(vurc.faults.programs()) == programs
    p = run_cli("run", "--robot-ip", vurc.host, "--check", "--record", str(tmp_path / "r"))
    assert p.returncode == 2 and "--record has no meaning" in p.stderr


def test_preflight_checks_the_payload_and_the_tcp(vurc, rig, tmp_path):
    f = tmp_path / "expect.toml"
    f.write_text("[robot]\npayload_kg = 0.8\ntcp_pose = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]\n")
    p = run_cli("run", "--robot-ip", vurc.host, "--check", "--config", str(f))
    assert p.returncode == 1
    fails = [line for line in p.stdout.splitlines() if "FAIL" in line]
    assert len(fails) == 2
    assert "payload: 0.000 kg set on the robot, 0.800 kg expected" in fails[0]
    assert "TCP" in fails[1] and "100.0 mm" in fails[1]


# -- 4. rig config and dry run ----------------------------------------------------------------
def test_init_rig_writes_a_commented_first_session_config(tmp_path):
    p = run_cli("init-rig", str(tmp_path / "rig"), "--tool-offset-mm", "0,5,160", "--camera-px", "1280,720")
    assert p.returncode == 0, p.stderr
    path = tmp_path / "rig" / "rig.toml"
    text = path.read_text()
    assert text.count("#") > 20
    cfg = load_config(path)
    assert cfg.limits.max_tilt_deg == 3.0 and cfg.limits.max_tilt_rate_deg_s == 20.0
    assert cfg.robot.tool_offset_m == pytest.approx((0.0, 0.005, 0.16))
    assert (cfg.camera.width_px, cfg.camera.height_px) == (1280, 720)
    p = run_cli("init-rig", str(tmp_path / "rig"))
    assert p.returncode == 2 and "exists" in p.stderr and p.stderr.count("\n") == 1
    assert path.read_text() == text                             # never silently overwritten
    # sweep and calibrate take it
    p = run_cli("sweep", "--config", str(path), "--set", "kp=0.3", "--seeds", "1", "--duration", "1",
                "--jobs", "1", "--out", str(tmp_path / "sw"))
    assert p.returncode == 0, p.stderr
    p = run_cli("calibrate", "plate", "--help")
    assert "--config" in p.stdout


def test_dry_run_labels_itself_logs_closed_loop_poses_and_plots_them(vurc, rig, tmp_path):
    vurc.faults.home()
    programs, motions = len(vurc.faults.programs()), len(vurc.faults.motions())
    out = tmp_path / "dry"
    p = run_cli("run", "--robot-ip", vurc.host, "--config", str(rig["dir"] / "small.toml"), "--dry-run",
                "--calibration", str(rig["cal"]), "--hsv", str(rig["hsv"]), "--camera", str(rig["video"]),
                "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "DRY RUN" in p.stdout.splitlines()[0] and "[dry run] t" in p.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["dry_run"] is True and s["dry_run_poses"]["inside_envelope"] is True
    assert (out / "dry_run.png").stat().st_size > 10_000
    assert len(vurc.faults.programs()) == programs and len(vurc.faults.motions()) == motions
    # The poses are those of a closed loop: the controller is told its commands act, so with the
    # ball seen still at +60 mm the commanded tilt first points to the centre and then settles
    # (an open loop kept at the edge of the envelope, or swinging, would not).
    ticks = [r for r in rows(out / "ticks.csv") if r["pose_x_m"]]
    t = np.array([float(r["t_s"]) for r in ticks])
    tx = np.array([float(r["commanded_tilt_x_rad"]) for r in ticks])
    t -= t[0]
    assert tx[t < 1.0].min() < -math.radians(1.0)
    # after 2.5 s within 1.5 deg of level, half the 3 deg envelope: measured 0.73-1.003 deg with the
    # learned bias of issue 14 (a recorded ball that never answers the tilt reads as a slope
    # for a while), 0.34-0.36 deg without it; an open loop would sit at the 3 deg edge
    assert np.abs(tx[t > 2.5]).max() < math.radians(1.5)


# -- 5. rehearsal ---------------------------------------------------------------------------
def _plate_tilt_of_pose(pose, home, rpy_deg, offset_m) -> tuple[float, float]:
    """The plate's slope along its x and y axes at ``pose``, relative to ``home`` (an
    independent calculation: rotation matrices from scipy, not urbop's geometry)."""
    R_tp = Rotation.from_euler("xyz", rpy_deg, degrees=True)
    R_home = Rotation.from_rotvec(home[3:]) * R_tp
    R_now = Rotation.from_rotvec(pose[3:]) * R_tp
    n = (R_home.inv() * R_now).apply([0.0, 0.0, 1.0])       # the plate normal in the home plate frame
    return math.asin(max(-1.0, min(1.0, n[0]))), math.asin(max(-1.0, min(1.0, n[1])))


def test_rehearsal_with_a_video_as_the_camera_every_command_inside_the_envelope(vurc, rig, tmp_path):
    p = run_cli("init-rig", str(tmp_path / "rig"), "--camera-px", "640,360")
    assert p.returncode == 0, p.stderr
    cfg_path = tmp_path / "rig" / "rig.toml"
    cfg = load_config(cfg_path)
    vurc.faults.home()
    home = np.array(vurc.faults.state()["actual_TCP_pose"])
    start = len(vurc.faults.motions())
    out = tmp_path / "rehearsal"
    p = run_cli("run", "--robot-ip", vurc.host, "--config", str(cfg_path), "--calibration", str(rig["cal"]),
                "--hsv", str(rig["hsv"]), "--camera", str(rig["video"]), "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    motions = vurc.faults.motions()[start:]
    assert len(motions) > 100 and {m[1] for m in motions} == {"servol"}
    lim = math.radians(cfg.limits.max_tilt_deg) + 1e-6
    half = np.array(cfg.limits.workspace_half_m)
    tilts = []
    for t_ctrl, label, pose, _ in motions:
        pose = np.array(pose)
        assert np.all(np.isfinite(pose))
        tx, ty = _plate_tilt_of_pose(pose, home, cfg.robot.tool_rpy_deg, cfg.robot.tool_offset_m)
        assert abs(tx) <= lim and abs(ty) <= lim, (t_ctrl, math.degrees(tx), math.degrees(ty))
        assert np.all(np.abs(pose[:3] - home[:3]) <= half + 1e-9)
        tilts.append((t_ctrl, tx, ty))
    # the rate over any 0.2 s stays within the envelope's rate (controller time, 2 ms cycles)
    tt = np.array(tilts)
    rate = math.radians(cfg.limits.max_tilt_rate_deg_s)
    j = 0
    for i in range(len(tt)):
        while tt[i, 0] - tt[j, 0] > 0.2:
            j += 1
        dt = tt[i, 0] - tt[j, 0]
        if dt >= 0.1:
            assert np.abs(tt[i, 1:] - tt[j, 1:]).max() <= rate * (dt + 0.01) + 1e-6
    # toward the centre (negative tilt x for a ball at +60 mm) within the first second of motion
    first = tt[tt[:, 0] - tt[0, 0] <= 1.0]
    assert first[:, 1].min() < -math.radians(1.0)
    # what the controller received is what urbop logged as sent
    sent = np.array([[float(r[k]) for k in ("pose_x_m", "pose_y_m", "pose_z_m")]
                     for r in rows(out / "ticks.csv") if r["sent"] == "1"])
    for _, _, pose, _ in motions[:: max(1, len(motions) // 50)]:
        assert np.min(np.abs(sent - np.array(pose[:3])).max(axis=1)) < 1e-9
    s = json.loads((out / "summary.json").read_text())
    assert s["dry_run"] is False and s["camera"]["kind"] == "video" and "played as a camera" in s["camera"]["timing"]
    assert s["capture_to_command_ms"]["median"] < 100
