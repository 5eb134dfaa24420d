"""Every exit of a live run against the virtual controller through the real ur_rtde client
(issue 18): no robot program left after a dropped connection, the plate levelled before the
stop wherever the arm is reachable (signals, a stall that recovers, the end of the source), no
traceback when the controller is killed, and the envelope in real time between sends.
Repetitions are few here; benchmarks/safety.py repeats each 20 times and prints the figures."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from urbop.config import load_config
from urbop.control.controller import make_controller
from urbop.errors import ConnectionLostError, RobotError
from urbop.robot.arm import client_error
from urbop.sim.arm import SimArm
from urbop.robot.run import home_geometry, run_loop
from urbop.robot.safety import inclination_rad
from urbop.sim.vurc.faults import FaultClient
from urbop.sim.vurc.launcher import VurcProcess, fifo_permitted, free_host

from conftest import SRC, controller_log, product_twin, small_camera_overrides
from test_robot_run import rig_setup
from test_run_sim import rig_parts, rows, start_run, wait_for_rows

# The in-process runs below have the priorities of a user's run (conftest.product_twin and
# URRtdeArm.from_config): the twin at SCHED_FIFO 30, the client's relay thread, the streamer
# and the loop as [robot] asks, where permitted. The pytest process's garbage collector once held
# the interpreter lock 0.5 s in such a run: run_loop collects and freezes the heap first (freeze_heap).
FIFO = fifo_permitted()

LEVEL_DEG = 0.5          # issue 18: every exit with a reachable arm within 0.5 deg of level


def program_state(host: str) -> str:
    """The dashboard's programState, on a fresh connection (as a person at the pendant would see)."""
    with socket.create_connection((host, 29999), timeout=3) as s:
        f = s.makefile("rwb")
        f.readline()
        f.write(b"programState\n")
        f.flush()
        return f.readline().decode().strip()


def started_run(tmp_path: Path, host: str, attempts: int = 1 if FIFO else 3):
    """A ``run --sim`` that has processed 20 frames. Under heavy load the virtual arm can
    protective-stop on its own before that (its servo emulation catching up after being starved
    of CPU: "joint 0 speed 2xx deg/s", while the joint speeds urbop plans stay under half the
    limits, see benchmarks/safety.py); such a start is retried, at most ``attempts`` times, since
    what is tested here is the exit, not the virtual controller's timing."""
    for k in range(attempts):
        (tmp_path / f"try{k}").mkdir()
        p, out = start_run(tmp_path / f"try{k}", host, "--duration", "120")
        try:
            wait_for_rows(out, 20, p)
            return p, out
        except AssertionError as exc:
            if "PROTECTIVE_STOP" not in str(exc) or k == attempts - 1:
                raise
    raise AssertionError("unreachable")


def envelope_figures(out: Path) -> tuple[float, float]:
    """Largest commanded inclination and largest tilt rate between two real sends (rad, rad/s)."""
    sent = [r for r in rows(out / "ticks.csv") if r["sent"] == "1"]
    cmd = np.array([[float(r["commanded_tilt_x_rad"]), float(r["commanded_tilt_y_rad"])] for r in sent])
    t = np.array([float(r["t_s"]) for r in sent])
    gaps = np.diff(t)
    rates = np.hypot(*np.diff(cmd, axis=0).T)[gaps > 0] / gaps[gaps > 0]
    return max(inclination_rad(tuple(c)) for c in cmd), float(rates.max())


@pytest.fixture(scope="module")
def vurc():
    with product_twin() as v:
        yield v


def test_ur_rtde_errors_become_one_urbop_line():
    e = client_error("servo", "Timeout connecting to UR dashboard server.")
    assert isinstance(e, ConnectionLostError) and "Timeout connecting to UR dashboard server" in str(e)
    e = client_error("state", "open: Already open")
    assert isinstance(e, ConnectionLostError) and "open: Already open" in str(e)
    e = client_error("move", "moveL: the pose\nis out of reach")
    assert type(e) is RobotError and "\n" not in str(e) and "the pose is out of reach" in str(e)


def test_a_dropped_connection_leaves_no_robot_program_running(vurc):
    cfg = load_config(overrides=small_camera_overrides())
    for i in range(3):
        with FaultClient(vurc.host) as f:
            f.home()
        time.sleep(0.3)
        arm, recv, geom, rig, src, cal, det = rig_parts(cfg, vurc.host)

        def started() -> None:
            rig.release()
            threading.Timer(0.5 + 0.1 * i, lambda: FaultClient(vurc.host).drop_connections()).start()

        rig.start()
        try:
            res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=det, calibration=cal,
                           controller=make_controller(cfg), duration_s=8.0, on_started=started)
        finally:
            rig.stop()
            try:
                recv.close()
            except RuntimeError:
                pass
            arm.disconnect()
        # ur_rtde often reconnects (and uploads its script again) before urbop sees the link
        # go: then it is a stall whose stream comes back, the arm is reached again and levelled.
        assert res.reason == "error" and ("lost the connection" in res.error or "stream stalled" in res.error), res.error
        if res.streamer["arm_unreachable"]:
            assert res.streamer["program_stopped"] is True, res.streamer["program"]
            assert "sent 'stop' on a fresh dashboard connection" in res.streamer["program"]
        else:
            assert res.streamer["stall_recovered"] is True and res.streamer["arm_stopped"] is True
        assert program_state(vurc.host).startswith("STOPPED"), controller_log(vurc)
        time.sleep(1.0)      # nothing re-uploads a program afterwards
        assert program_state(vurc.host).startswith("STOPPED")


def test_the_end_of_the_source_levels_the_plate_before_the_stop(vurc):
    cfg = load_config(overrides=small_camera_overrides())
    # The source ends at the first frame (from the 10th on) after which the plate is commanded
    # more than `tilted` degrees: so the plate is surely tilted when the source ends, however
    # fast or slow the machine (a source of a fixed 18 frames once ended with the ball already
    # near the centre and the plate at 0.05 deg). (A run whose new control script met the last
    # run's stale stop-script command used to stop under it, "its control program is not
    # running", about once in three suites; fixed in the virtual controller, see
    # tests/test_vurc_ordering.py: such a run now fails here.)
    for tilted in (1.0, 2.5):
        with FaultClient(vurc.host) as f:
            f.home()
        time.sleep(0.3)
        arm, recv, geom, rig, src, cal, det = rig_parts(cfg, vurc.host)
        ticks = []

        class Ending:
            n = 0

            def read(self):
                self.n += 1
                if self.n > 10 and ticks and math.degrees(inclination_rad(ticks[-1].commanded_tilt_rad)) > tilted:
                    return None
                return src.read() if self.n <= 150 else None

            def close(self):
                pass

        rig.start()
        try:
            res = run_loop(cfg, source=Ending(), arm=arm, geometry=geom, detector=det, calibration=cal,
                           controller=make_controller(cfg), duration_s=8.0, on_started=rig.release,
                           on_tick=ticks.append)
        finally:
            rig.stop()
            recv.close()
            arm.disconnect()
        assert res.reason == "end of source", f"{res.error}\n{controller_log(vurc)}"
        assert res.streamer["levelled"] is True, res.streamer["level"]
        # The plate was tilted when the source ended ...
        last_track = max(i for i, t in enumerate(ticks) if t.mode == "track")
        tilts = [math.degrees(inclination_rad(t.commanded_tilt_rad)) for t in ticks[:last_track + 1]]
        assert max(tilts) > tilted and tilts[-1] > LEVEL_DEG, tilts[-5:]
        # ... and the controller itself has it level now.
        pose = vurc.faults.state()["actual_TCP_pose"]
        assert math.degrees(inclination_rad(geom.tilt_of_tcp_pose(pose))) < LEVEL_DEG
        assert program_state(vurc.host).startswith("STOPPED")


@pytest.mark.parametrize("how, code, reason", [
    ("sigint", 130, "interrupted"),
    ("sigterm", 143, "terminated"),
    ("stall", 1, "error"),
])
def test_signals_and_a_recovered_stall_level_the_plate_before_the_stop(tmp_path, how, code, reason):
    cfg = load_config(overrides=small_camera_overrides())
    host = free_host()
    p, out = started_run(tmp_path, host)
    if how == "stall":
        with FaultClient(host) as f:
            f.stall(1.5)
    else:
        p.send_signal(signal.SIGINT if how == "sigint" else signal.SIGTERM)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == code, (stdout, stderr)
    assert "Traceback" not in stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["reason"] == reason and s["settled"] is False       # an aborted run never "settled"
    st = s["streamer"]
    assert st["arm_unreachable"] is False and st["levelled"] is True, st
    assert st["final_inclination_deg"] < LEVEL_DEG
    last = rows(out / "ticks.csv")[-1]
    assert math.degrees(inclination_rad((float(last["applied_tilt_x_rad"]),
                                         float(last["applied_tilt_y_rad"])))) < LEVEL_DEG
    assert "the plate was levelled" in stdout
    if how == "stall":
        assert st["stall_recovered"] is True
        assert [x for x in stderr.splitlines() if x.startswith("urbop run: error:")] == [
            x for x in stderr.splitlines() if "RTDE stream stalled" in x]
    max_incl, max_rate = envelope_figures(out)
    assert max_incl <= math.radians(cfg.limits.max_tilt_deg) + 1e-9
    assert max_rate <= math.radians(cfg.limits.max_tilt_rate_deg_s) * 1.05


def test_a_killed_controller_ends_the_run_with_one_line_and_a_summary(tmp_path):
    host = free_host()
    p, out = started_run(tmp_path, host)
    with FaultClient(host) as f:
        os.kill(f.request("hello")["pid"], signal.SIGKILL)
    stdout, stderr = p.communicate(timeout=90)
    assert p.returncode == 1, (stdout, stderr)
    assert "Traceback" not in stderr
    errors = [x for x in stderr.splitlines() if x.startswith("urbop run: error:")]
    assert len(errors) == 1 and "lost the connection to the robot controller" in errors[0], stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["reason"] == "error" and s["streamer"]["arm_unreachable"] is True
    # Nothing answers, and urbop says so rather than claiming the program stopped.
    assert s["streamer"]["program_stopped"] is False
    assert "it may still be running, stop it on the pendant" in stdout


def test_a_bad_sim_host_is_one_line_and_creates_nothing(tmp_path):
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "urbop", "run", "--sim", "--sim-host", "127.0.7.300", "--out", str(out)],
                       capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(SRC)), timeout=60)
    assert p.returncode != 0 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines() == [
        "urbop run: error: --sim-host must be a loopback IPv4 address (127.x.y.z, each part 0-255), got '127.0.7.300'"]
    assert not out.exists()


def test_a_second_ctrl_c_while_levelling_stops_at_once():
    """An arm that never reaches level: levelling would take its full 2 s; a second Ctrl-C
    during it stops the arm at once, and the summary says the plate was not levelled."""
    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)

    class NeverLevel(SimArm):
        def servo(self, pose, time_s, lookahead_s, gain):
            if abs(geom.tilt_of_tcp_pose(pose)[0]) < abs(geom.tilt_of_tcp_pose(self.state().tcp_pose)[0]):
                return None            # accepts the way back to level, never moves
            return super().servo(pose, time_s, lookahead_s, gain)

    arm = NeverLevel(arm.home_pose)

    class Interrupted:
        n = 0
        at = math.nan

        def read(self):
            self.n += 1
            if self.n == 30:
                Interrupted.at = time.monotonic()
                threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
                raise KeyboardInterrupt     # the first Ctrl-C
            return src.read()

        def close(self):
            pass

    class Off:
        def track(self, image):
            from urbop.vision.detector import Detection
            return Detection(True, 300.0, 100.0, 40.0, 1.0)   # far off centre: a real tilt

    rig.start()
    try:
        res = run_loop(cfg, source=Interrupted(), arm=arm, geometry=geom, detector=Off(), calibration=cal,
                       controller=make_controller(cfg), duration_s=10.0)
    finally:
        rig.stop()
    assert res.reason == "interrupted"
    assert res.streamer["levelled"] is False and "cut short by a second interrupt" in res.streamer["level"]
    assert arm.stopped
    assert res.ended_s - Interrupted.at < 1.2     # 0.2 s to the second Ctrl-C, then at once: not 2 s of levelling
    assert res.streamer["final_inclination_deg"] > 1.0          # it really was tilted: stopped where it was



@pytest.mark.parametrize("sig, reason", [(signal.SIGINT, "interrupted"), (signal.SIGTERM, "terminated")])
def test_a_signal_mid_frame_ends_the_run_at_the_frames_boundary(sig, reason):
    """A signal that comes while a frame's row is being written (here: a record hook that sleeps
    50 ms) ends the run after that row, not inside it: every frame counted is a row written (a
    CI once had 31 rows on disk for 32 frames, the exception raised wherever the main thread
    was; inside a queue's lock such an exception can hang the run for good)."""
    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)
    written = []

    def record(row, frame):
        if len(written) == 10:
            os.kill(os.getpid(), sig)
        time.sleep(0.05)                  # the handler runs in here
        written.append(row)

    rig.start()
    try:
        res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=det, calibration=cal,
                       controller=make_controller(cfg), duration_s=10.0, on_frame=record)
    finally:
        rig.stop()
    assert res.reason == reason
    assert res.frames == len(written) == len(res.rows) == 11
    assert arm.stopped



def test_a_signal_in_the_last_frame_is_not_lost_when_the_source_ends_too():
    """SIGTERM noted while the source hands over its last frame: the run ended at the end of
    the source, but it was terminated, and says so (a handler that only notes must not lose it)."""
    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)

    class Last:
        n = 0

        def read(self):
            self.n += 1
            if self.n == 12:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.02)            # the handler notes it here
                return None                 # ... and the source ends
            return src.read()

        def close(self):
            pass

    rig.start()
    try:
        res = run_loop(cfg, source=Last(), arm=arm, geometry=geom, detector=det, calibration=cal,
                       controller=make_controller(cfg), duration_s=10.0)
    finally:
        rig.stop()
    assert res.reason == "terminated" and res.frames == 11 and arm.stopped


def test_sigusr1_prints_every_threads_stack_and_the_command_goes_on(tmp_path):
    """What a command that does not stop is doing, without a debugger: ``kill -USR1 PID``."""
    from urbop.sim.vurc.launcher import free_host

    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    proc = subprocess.Popen([sys.executable, "-m", "urbop", "vurc", "--host", free_host()], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(3.0)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        assert proc.poll() is None                     # it printed and went on
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "Current thread" in err or "Thread 0x" in err, err
    assert 'File "' in err, err
