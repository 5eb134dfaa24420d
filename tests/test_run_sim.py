"""The live path through the real ur_rtde client against the virtual controller over loopback:
``urbop run --sim`` as a user runs it, faults of the controller, signals, the envelope under
garbage detections, and rate decoupling. Real sockets, real ur_rtde, real time: each test takes
a few seconds."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from urbop.config import load_config
from urbop.control.controller import make_controller
from urbop.robot.arm import URRtdeArm
from urbop.robot.run import home_geometry, run_loop
from urbop.sim.camera import SyntheticCamera, synthetic_calibration, synthetic_hsv
from urbop.sim.rig import ArmPoseReader, RigCamera, SimRig
from urbop.sim.vurc.faults import FaultClient
from urbop.sim.vurc.launcher import VurcProcess, fifo_permitted, free_host
from urbop.vision.detector import BallDetector, DetectorConfig

from conftest import SRC, controller_log, product_twin, small_camera_overrides
from test_robot_run import GarbageDetector

# The in-process runs below have the priorities of a user's run (conftest.product_twin and
# URRtdeArm.from_config): the twin at SCHED_FIFO 30, the client's relay thread, the streamer
# and the loop as [robot] asks, where permitted. The pytest process's garbage collector once held
# the interpreter lock 0.5 s in such a run: run_loop collects and freezes the heap first (freeze_heap).
FIFO = fifo_permitted()

SMALL = "[camera]\nwidth_px = 640\nheight_px = 360\nfx_px = 466.67\nfy_px = 466.67\n"


def small_config(tmp_path: Path, extra: str = "") -> Path:
    f = tmp_path / "small.toml"
    f.write_text(SMALL + extra)
    return f


def start_run(tmp_path: Path, host: str, *args: str) -> tuple[subprocess.Popen, Path]:
    # The tests that send a signal or a fault after some frames give a long --duration: on a
    # loaded machine the camera may render slower than real time, and a 20 s run once ended by
    # itself (exit 0) just as its SIGINT came.
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(SRC))
    p = subprocess.Popen([sys.executable, "-m", "urbop", "run", "--sim", "--sim-host", host, "--quiet",
                          "--config", str(small_config(tmp_path)), "--out", str(out), *args],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    return p, out


def wait_for_rows(out: Path, n: int, p: subprocess.Popen, timeout_s: float = 120.0) -> None:
    """Until the run has processed n frames (trajectory.csv is written as it goes). Starting a
    run (imports, the virtual controller, ur_rtde's connections) took up to 60 s on a loaded
    2-core machine: the wait is long, and it ends as soon as the rows are there."""
    end = time.monotonic() + timeout_s
    path = out / "trajectory.csv"
    while time.monotonic() < end:
        if p.poll() is not None:
            raise AssertionError(f"the run ended early: {p.communicate()}")
        if path.exists() and path.read_text().count("\n") > n:
            return
        time.sleep(0.05)
    raise AssertionError("the run did not get going")


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def assert_poses_inside_envelope(out: Path, cfg) -> int:
    ticks = [r for r in rows(out / "ticks.csv") if r["sent"] == "1"]
    assert ticks
    first = ticks[0]
    home = np.array([float(first[k]) for k in ("tcp_x_m", "tcp_y_m", "tcp_z_m")])
    lim = math.radians(cfg.limits.max_tilt_deg) + 1e-9
    for r in ticks:
        assert abs(float(r["commanded_tilt_x_rad"])) <= lim and abs(float(r["commanded_tilt_y_rad"])) <= lim
        pos = np.array([float(r[k]) for k in ("pose_x_m", "pose_y_m", "pose_z_m")])
        assert np.all(np.abs(pos - home) <= np.array(cfg.limits.workspace_half_m) + 0.005)
    return len(ticks)


@pytest.mark.realtime
def test_run_sim_balances_the_ball_through_ur_rtde(tmp_path):
    p, out = start_run(tmp_path, free_host(), "--duration", "4")
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 0, stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["reason"] == "duration" and s["fell_off"] is False
    assert s["settled"] is True and s["settling_time_1cm_s"] < 2.0
    assert s["streamer"]["arm_stopped"] is True
    assert s["detection_rate"] > 0.99
    sent = assert_poses_inside_envelope(out, load_config(small_config(tmp_path)))
    assert sent > 300                     # the ramp is streamed at ~125 Hz for 4 s
    assert "settled to 1 cm at" in stdout and "the arm is stopped" in stdout
    assert (out / "trajectory.png").exists()


@pytest.mark.parametrize("fault, message", [
    ("protective_stop", "protective stop (PROTECTIVE_STOP): find the cause, then unlock it"),
    ("emergency_stop", "emergency stop"),
    ("drop", "lost the connection to the robot controller"),
    ("stall", "no fresh data from the robot controller"),
])
def test_every_controller_fault_ends_the_run_with_a_clear_message(tmp_path, fault, message):
    host = free_host()
    p, out = start_run(tmp_path, host, "--duration", "120")
    wait_for_rows(out, 20, p)
    with FaultClient(host) as f:
        {"protective_stop": f.protective_stop, "emergency_stop": f.emergency_stop,
         "drop": f.drop_connections, "stall": lambda: f.stall(1.0)}[fault]()
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 1
    errors = [line for line in stderr.splitlines() if line.startswith("urbop run: error:")]
    assert len(errors) == 1 and message in errors[0], stderr
    assert "Traceback" not in stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["reason"] == "error" and message in s["error"]
    unreachable = fault == "drop"      # a stall that ends within 3 s is waited out, then the plate levelled
    assert s["streamer"]["arm_unreachable"] is unreachable and s["streamer"]["arm_stopped"] is not unreachable
    assert ("could not be reached to stop the arm" in stdout) is unreachable
    events = [json.loads(line)["event"] for line in (out / "events.jsonl").read_text().splitlines()]
    assert events[0] == "started" and "error" in events and events[-1] == "stopped"


def rtde_worker_of(pid: int) -> int:
    """The pid of the run's ur_rtde worker process (a child running urbop.robot.rtde_worker)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid and b"urbop.robot.rtde_worker" in cmdline:
            return int(entry.name)
    raise AssertionError("no ur_rtde worker process found")


def test_a_crash_of_the_ur_rtde_client_is_a_lost_connection_not_a_dead_run(tmp_path):
    """ur_rtde 1.6.5 can segfault when a connection drops while commands are being sent: the
    client lives in a worker process, so a crash there ends the run cleanly, outputs written."""
    p, out = start_run(tmp_path, free_host(), "--duration", "120")
    wait_for_rows(out, 20, p)
    os.kill(rtde_worker_of(p.pid), signal.SIGSEGV)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 1, (stdout, stderr)
    errors = [line for line in stderr.splitlines() if line.startswith("urbop run: error:")]
    assert errors == ["urbop run: error: lost the connection to the robot controller "
                      "(its ur_rtde client crashed (SIGSEGV))"], (stdout, stderr)
    s = json.loads((out / "summary.json").read_text())
    assert s["reason"] == "error" and s["streamer"]["arm_unreachable"] is True, s
    assert len(rows(out / "trajectory.csv")) == s["frames"] >= 20


def test_ctrl_c_at_a_terminal_reaches_every_process_and_still_stops_the_arm(tmp_path):
    """A terminal's Ctrl-C goes to the whole process group (the run, its ur_rtde worker, the
    virtual controller): the worker and the controller must outlive it until the arm is stopped."""
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(SRC))
    p = subprocess.Popen([sys.executable, "-m", "urbop", "run", "--sim", "--quiet", "--duration", "20",
                          "--config", str(small_config(tmp_path)), "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        wait_for_rows(out, 30, p)
        os.killpg(p.pid, signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, (stdout, stderr)
    s = json.loads((out / "summary.json").read_text())
    assert s["reason"] == "interrupted" and s["streamer"]["arm_stopped"] is True, (s, stdout, stderr)
    assert "the arm is stopped" in stdout


@pytest.mark.parametrize("sig, code, reason", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")])
def test_a_signal_mid_run_stops_the_arm_and_leaves_the_outputs_complete(tmp_path, sig, code, reason):
    # A twin controller at normal priority, starved of CPU under load, can protective-stop on its
    # own ("joint 0 speed 2xx deg/s": its servo emulation catching up); where SCHED_FIFO is not
    # permitted such a run is tried again, at most twice: what is tested here is the exit on a
    # signal. Under SCHED_FIFO (run --sim asks for it) the twin is not starved: no retry.
    for attempt in range(3 if not FIFO else 1):
        run_dir = tmp_path / f"try{attempt}"
        run_dir.mkdir()
        p, out = start_run(run_dir, free_host(), "--duration", "120")
        wait_for_rows(out, 30, p)
        p.send_signal(sig)
        stdout, stderr = p.communicate(timeout=60)
        if p.returncode == 1 and "PROTECTIVE_STOP" in stderr and attempt < 2:
            continue
        break
    log = out / "controller_log.txt"
    assert p.returncode == code, stderr + "\ncontroller log (tail):\n" + (
        "".join(log.read_text().splitlines(True)[-15:]) if log.exists() else "(none)")
    assert "Traceback" not in stderr
    assert "Program rtde_control started" in log.read_text()      # the twin's log is kept with the run
    s = json.loads((out / "summary.json").read_text())
    assert s["reason"] == reason and s["streamer"]["arm_stopped"] is True
    frames = rows(out / "trajectory.csv")
    assert len(frames) == s["frames"] >= 30          # every processed frame is on disk
    assert frames[-1]["found"] in ("0", "1")          # the last line is whole
    events = [json.loads(line)["event"] for line in (out / "events.jsonl").read_text().splitlines()]
    assert reason in events and events[-1] == "stopped"


# -- in-process runs against one virtual controller ------------------------------------------
@pytest.fixture(scope="module")
def vurc():
    with product_twin() as v:
        yield v


def rig_parts(cfg, host: str):
    """The parts of an in-process live run, made as ``urbop run --sim`` makes them. The rig
    reads the arm's pose with urbop's own RTDE reader, as run --sim does, not with an
    in-process ur_rtde interface: destroying one holds the interpreter lock for 0.5 s (its
    destructor's fixed wait), and collected as garbage during a later in-process run it once
    silenced that run's streamer long enough for the robot's watchdog to stop it."""
    arm = URRtdeArm.from_config(host, cfg)     # as `urbop run` makes it
    arm.connect()
    recv = ArmPoseReader(host, cfg.robot.rtde_frequency_hz)
    geom = home_geometry(cfg, arm.state().tcp_pose)
    rig = SimRig(cfg, lambda: geom.tilt_of_tcp_pose(recv.pose()), (0.06, 0.0))
    cam = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=3)
    cal = synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
    hsv = synthetic_hsv(cfg.render, cal)
    return arm, recv, geom, rig, RigCamera(rig, cam, cfg.camera.fps), cal, BallDetector(DetectorConfig(hsv.hsv, hsv.radius_px))


def test_garbage_detections_never_leave_the_envelope_on_the_real_client(vurc):
    cfg = load_config(overrides=small_camera_overrides())
    arm, recv, geom, rig, src, cal, _ = rig_parts(cfg, vurc.host)
    ticks = []
    rig.start()
    try:
        res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=GarbageDetector(seed=4), calibration=cal,
                       controller=make_controller(cfg), duration_s=2.5, on_tick=ticks.append)
    finally:
        rig.stop()
        recv.close()
        arm.disconnect()
    assert res.reason == "duration", f"{res.error}\n{controller_log(vurc)}"
    lim = math.radians(cfg.limits.max_tilt_deg) + 1e-9
    home = geom.home_tcp_pose
    sent = [t for t in ticks if t.sent]
    assert len(sent) > 200
    for t in sent:
        tx, ty = geom.tilt_of_tcp_pose(t.pose)
        assert abs(tx) <= lim and abs(ty) <= lim
        assert np.all(np.abs(t.pose[:3] - home[:3]) <= np.array(cfg.limits.workspace_half_m))
    state = vurc.faults.state()
    assert state["safety_mode_name"] == "NORMAL"          # the arm never objected either
    assert vurc.faults.counters()["protective_stops"] == 0


@pytest.mark.realtime
def test_a_slow_camera_does_not_slow_the_streamer(vurc):
    cfg = load_config(overrides=small_camera_overrides())
    arm, recv, geom, rig, src, cal, det = rig_parts(cfg, vurc.host)

    class SlowCamera:
        """A 5 Hz camera (a stalling USB link)."""

        def read(self):
            time.sleep(0.2)
            return src.read()

        def close(self):
            pass

    rig.start()
    try:
        res = run_loop(cfg, source=SlowCamera(), arm=arm, geometry=geom, detector=det, calibration=cal,
                       controller=make_controller(cfg), duration_s=2.0, on_started=rig.release)
    finally:
        rig.stop()
        recv.close()
        arm.disconnect()
    elapsed = res.ended_s - res.started_s
    assert res.frames <= 12                                   # the camera really was slow
    rate_hz = 1.0 / (1.0 / 3.0 / 42)                          # the ramp stream's 126 Hz grid
    # The streamer kept its own grid: its deadlines, run or skipped as late (a loaded machine),
    # cover the whole run; and it ran far more often than the 5 Hz camera (140 ticks for 12
    # frames with the machine's load average at 55; about 250 when idle).
    assert (res.streamer["ticks"] + res.streamer["overruns"]) / elapsed > 0.8 * rate_hz
    assert res.streamer["ticks"] >= 5 * res.frames
    assert res.streamer["lateness"]["p99_s"] < 0.02


def test_a_protective_stop_leaves_the_arm_stopped():
    cfg = load_config(overrides=small_camera_overrides())
    with VurcProcess(host="auto") as own:          # its own controller: this one stays stopped
        arm, recv, geom, rig, src, cal, det = rig_parts(cfg, own.host)

        def started() -> None:
            rig.release()
            threading.Timer(1.0, lambda: FaultClient(own.host).protective_stop()).start()

        rig.start()
        try:
            res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=det, calibration=cal,
                           controller=make_controller(cfg), duration_s=10.0, on_started=started)
        finally:
            rig.stop()
            recv.close()
            arm.disconnect()
        assert res.reason == "error" and "protective stop" in res.error
        assert res.ended_s - res.started_s < 2.0       # seen within a tick, not at the end
        state = own.faults.state()
        assert state["runtime_state_name"] != "PLAYING"           # the program is stopped
        assert max(abs(v) for v in state["actual_TCP_speed"]) < 1e-6


def test_dry_run_uploads_no_program_and_commands_nothing():
    cfg = load_config(overrides=small_camera_overrides())
    with VurcProcess(host="auto") as own:
        arm = URRtdeArm(own.host, control=False)
        arm.connect()
        recv = ArmPoseReader(own.host)
        geom = home_geometry(cfg, arm.state().tcp_pose)
        rig = SimRig(cfg, lambda: geom.tilt_of_tcp_pose(recv.pose()), (0.06, 0.0))
        cam = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=3)
        cal = synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
        hsv = synthetic_hsv(cfg.render, cal)
        ticks = []
        rig.start()
        try:
            res = run_loop(cfg, source=RigCamera(rig, cam, cfg.camera.fps), arm=arm, geometry=geom,
                           detector=BallDetector(DetectorConfig(hsv.hsv, hsv.radius_px)), calibration=cal,
                           controller=make_controller(cfg), duration_s=1.5, dry_run=True, on_tick=ticks.append,
                           on_started=rig.release)
        finally:
            rig.stop()
            recv.close()
            arm.disconnect()
        assert res.reason == "duration"
        assert ticks and all(t.pose is not None and not t.sent for t in ticks)   # poses computed, logged
        assert any(abs(t.commanded_tilt_rad[0]) > 0.01 for t in ticks)           # and they were real moves
        assert own.faults.programs() == []                                        # nothing was uploaded
        assert own.faults.counters()["commands"] == 0
