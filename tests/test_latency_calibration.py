"""urbop calibrate latency against the twin: it recovers the [mismatch] latencies it was not told;
and the rig's procedure, through the live path and the virtual controller."""

import math
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import SRC, run_cli_with_hook

from urbop.config import load_config
from urbop.control.latency import estimate_arm_latency, estimate_camera_latency, read_latency_file
from urbop.errors import CalibrationError
from urbop.sim.latency import run_twin_experiment


@pytest.mark.parametrize("camera_s,arm_s", [(0.05, 0.02), (0.11, 0.06), (0.16, 0.1)])
def test_twin_latencies_recovered_within_10_ms(camera_s, arm_s):
    # The nominal model believes one frame and 20 ms; the twin's truth differs, with stiction
    # and a stronger rolling resistance the estimator does not know either.
    cfg = load_config(overrides={"mismatch.camera_latency_s": camera_s, "mismatch.arm_latency_s": arm_s,
                                 "mismatch.rolling_resistance": 0.004, "ball.stiction_mps2": 0.03,
                                 "sim.seed": 3})
    ex = run_twin_experiment(cfg, tilt_rad=math.radians(3.0), trials=4)
    assert not ex.fell_off
    cams, arms = [], []
    for _, r in ex.trials:
        arms.append(estimate_arm_latency(np.array(r.cmd_t_s), np.array(r.cmd_tilt_rad), np.array(r.tilt_t_s),
                                         np.array(r.tilt_rad), move_time_s=0.3, max_rate_rad_s=math.radians(60))[0])
        cams.append(estimate_camera_latency(np.array(r.tilt_t_s), np.array(r.tilt_rad), np.array(r.det_t_s),
                                            np.array(r.det_pos_m), b_mps2_per_rad=cfg.ball.k * 9.81)[0])
    assert float(np.median(cams)) == pytest.approx(camera_s, abs=0.010)
    assert float(np.median(arms)) == pytest.approx(arm_s, abs=0.010)


def test_cli_writes_the_file_and_sim_uses_it(cli, tmp_path):
    conf = tmp_path / "twin.toml"
    conf.write_text("[mismatch]\ncamera_latency_s = 0.11\narm_latency_s = 0.05\n")
    out = tmp_path / "latency.toml"
    p = cli("calibrate", "latency", "--sim", "--config", str(conf), "--trials", "4", "--out", str(out))
    assert p.returncode == 0, p.stderr
    cam, arm = read_latency_file(out)
    assert cam == pytest.approx(0.11, abs=0.010) and arm == pytest.approx(0.05, abs=0.010)
    # Never a silent overwrite.
    p = cli("calibrate", "latency", "--sim", "--config", str(conf), "--out", str(out))
    assert p.returncode != 0 and "exists" in p.stderr and "Traceback" not in p.stderr
    # The model of a sim takes it.
    run = tmp_path / "run"
    p = cli("sim", "--no-render", "--duration", "1", "--config", str(conf), "--latency", str(out), "--out", str(run))
    assert p.returncode == 0, p.stderr
    import json
    s = json.loads((run / "summary.json").read_text())
    assert s["controller"]["actuator"]["latency_s"] == pytest.approx(arm)
    assert s["mismatch"]["truth"]["camera_latency_s"] == 0.11
    assert s["mismatch"]["truth"]["model_camera_latency_s"] == pytest.approx(cam)


def test_bad_latency_file_is_one_line(cli, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("camera_latency_s = 'slow'\narm_latency_s = 0.02\n")
    with pytest.raises(CalibrationError, match="camera_latency_s"):
        read_latency_file(bad)
    p = cli("sim", "--no-render", "--duration", "0.5", "--latency", str(bad), "--out", str(tmp_path / "o"))
    assert p.returncode != 0 and "camera_latency_s" in p.stderr and "Traceback" not in p.stderr
    p = cli("calibrate", "latency", "--out", str(tmp_path / "x.toml"))
    assert p.returncode != 0 and "needs --robot-ip IP (on the rig) or --sim" in p.stderr


# -- the rig's procedure: the live path, rehearsed through the virtual controller ------------
SMALL_CAMERA = "[camera]\nwidth_px = 640\nheight_px = 360\nfx_px = 466.67\nfy_px = 466.67\n"   # the tests' 640x360


@pytest.mark.realtime
def test_the_rigs_procedure_through_the_virtual_controller_recovers_the_cameras_latency(cli, tmp_path):
    # The live path: ur_rtde against urbop's virtual controller on loopback, the twin's ball
    # following the arm's reported pose, its camera handing each frame over 110 ms late. What
    # the loop sees as the detection's age (capture to detection, with rendering) is the truth.
    conf = tmp_path / "twin.toml"
    conf.write_text(SMALL_CAMERA + "[mismatch]\ncamera_latency_s = 0.11\n")
    out = tmp_path / "latency.toml"
    p = cli("calibrate", "latency", "--sim", "--vurc", "--config", str(conf), "--trials", "4", "--out", str(out),
            timeout=240)
    assert p.returncode == 0, (p.stdout, p.stderr)
    assert "the plate was levelled and the arm stopped" in p.stdout, p.stdout
    m = re.search(r"the detection in the loop ([0-9.]+) ms after it .*10-90 % ([0-9.]+)-([0-9.]+) ms", p.stdout)
    age, p10, p90 = (float(v) / 1000.0 for v in m.groups())
    cam, arm = read_latency_file(out)
    assert age >= 0.11, p.stdout                             # 110 ms + rendering, detection, queueing
    # What this test holds: the rig's procedure, end to end through ur_rtde, gives a camera
    # latency of the right order (the 110 ms hand-over delay, within 30 ms below, up to the 90 %
    # detection age + 30 ms above). It does not hold the 10 ms: with 4 trials inside a
    # running suite the median scattered (98.5 ms against a 123.7 ms median age in one clean-clone
    # CI, one trial far off; 117 and 163 ms against 150 and 137 ms with two suites at once). The
    # 10 ms figures (8 trials, idle: -0.8 to +5.3 ms) are measured in docs/control.md, not here.
    assert 0.08 <= cam <= p90 + 0.030, p.stdout
    # The virtual controller's moveL (a trapezoid, taken by its program a cycle or two late):
    # measured 29-32 ms, as the in-loop learner's 35 ms (docs/control.md).
    assert 0.015 < arm < 0.05, p.stdout
    assert "on the virtual controller" in out.read_text()


@pytest.mark.realtime
def test_a_ball_that_rolls_off_stops_the_calibration_level_and_writes_nothing(cli, tmp_path):
    conf = tmp_path / "tilted.toml"
    conf.write_text(SMALL_CAMERA + "[mismatch]\nplate_level_error_deg = [3.0, 0.0]\n")
    out = tmp_path / "latency.toml"
    p = cli("calibrate", "latency", "--sim", "--vurc", "--config", str(conf), "--out", str(out), timeout=240)
    assert p.returncode == 2, (p.stdout, p.stderr)                 # (a calibration error, as with --sim)
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
    assert "nothing written" in p.stderr and "levelled and the arm stopped" in p.stderr, p.stderr
    assert not out.exists()


@pytest.mark.realtime
def test_ctrl_c_during_the_calibration_levels_stops_and_writes_nothing(tmp_path):
    conf = tmp_path / "small.toml"
    conf.write_text(SMALL_CAMERA)
    out = tmp_path / "latency.toml"
    env = dict(os.environ, PYTHONPATH=str(SRC))
    proc = subprocess.Popen([sys.executable, "-m", "urbop", "calibrate", "latency", "--sim", "--vurc", "--config",
                             str(conf), "--trials", "8", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()          # printed before connecting; the steps follow
        assert "trials of 3 deg steps" in line, line
        line = proc.stdout.readline()          # the first trial is done: the loop is running
        assert "trial 1 of 8 done" in line, (line, proc.communicate())
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, (stdout, stderr)
    assert "interrupted" in stderr and "levelled and the arm stopped" in stderr and "nothing written" in stderr, stderr
    assert "Traceback" not in stderr
    assert not out.exists()


@pytest.mark.realtime
def test_a_ctrl_c_after_the_trials_waits_for_the_file(tmp_path):
    """The experiment's loop has ended and a Ctrl-C comes while its trials are estimated (sent
    by the process to itself from inside the estimate, so that it lands in that window every
    time): it is held and said, the file is written, then it acts (exit 130)."""
    conf = tmp_path / "small.toml"
    conf.write_text(SMALL_CAMERA)
    out = tmp_path / "latency.toml"
    p = _calibrate_with_a_signal_from("urbop.commands.calibrate._estimate", signal.SIGINT, conf, out)
    assert p.returncode == 130, (p.stdout, p.stderr)
    assert "urbop calibrate latency: finishing the run's outputs first (Ctrl-C again to abandon them)" in p.stderr
    assert "Traceback" not in p.stderr, p.stderr
    assert "wrote " in p.stdout and "the plate was levelled and the arm stopped" in p.stdout, p.stdout
    cam, arm = read_latency_file(out)
    # The file is whole and says something physical. Its values are the detections' true age,
    # which load lengthens (0.40 s in a CI run beside two busy processes, under 0.3 s idle):
    # their accuracy is the other tests' business, this one's is the held signal.
    assert 0.0 < cam < 2.0 and 0.0 < arm < 1.0, (cam, arm)


def _calibrate_with_a_signal_from(where: str, sig: int, conf, out) -> subprocess.CompletedProcess:
    """calibrate latency --sim --vurc in a child that sends itself ``sig`` from inside ``where``
    (a module attribute the command looks up when it gets there), so it lands in that window;
    the virtual controllers' pids at that moment go to ``out``.vurc."""
    hook = ("from urbop.sim.vurc.launcher import _LIVE\n"
            f"open({str(out) + '.vurc'!r}, 'w').write(' '.join(str(v.pid) for v in _LIVE))\n"
            f"os.kill(os.getpid(), {int(sig)})")
    return run_cli_with_hook(where, hook, "calibrate", "latency", "--sim", "--vurc", "--config", str(conf),
                             "--trials", "3", "--out", str(out))


@pytest.mark.realtime
def test_a_sigterm_after_the_trials_writes_the_file_and_exits_143(tmp_path):
    """As a Ctrl-C: held while the trials are estimated and the file written; then the command
    ends in one line with exit 143 (it died of the signal, silently, before)."""
    conf = tmp_path / "small.toml"
    conf.write_text(SMALL_CAMERA)
    out = tmp_path / "latency.toml"
    p = _calibrate_with_a_signal_from("urbop.commands.calibrate._estimate", signal.SIGTERM, conf, out)
    assert p.returncode == 143, (p.returncode, p.stdout, p.stderr)
    assert "urbop calibrate latency: finishing the run's outputs first (SIGTERM again to abandon them)" in p.stderr
    assert "urbop calibrate latency: terminated (SIGTERM)" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr, p.stderr
    assert "the plate was levelled and the arm stopped" in p.stdout, p.stdout
    cam, arm = read_latency_file(out)
    # The file is whole and says something physical. Its values are the detections' true age,
    # which load lengthens (0.40 s in a CI run beside two busy processes, under 0.3 s idle):
    # their accuracy is the other tests' business, this one's is the held signal.
    assert 0.0 < cam < 2.0 and 0.0 < arm < 1.0, (cam, arm)


@pytest.mark.realtime
def test_a_sigterm_while_connecting_ends_in_one_line_with_the_arm_let_go(tmp_path):
    """A SIGTERM while the arm is being connected and checked (before the experiment's loop)
    runs every ``finally``: the arm disconnected, the virtual controller shut down, one line,
    exit 143, no file (it killed the process where it stood before, and left the virtual
    controller, in a session of its own, serving on loopback)."""
    conf = tmp_path / "small.toml"
    conf.write_text(SMALL_CAMERA)
    out = tmp_path / "latency.toml"
    p = _calibrate_with_a_signal_from("urbop.commands.run._connect_and_check", signal.SIGTERM, conf, out)
    assert p.returncode == 143, (p.returncode, p.stdout, p.stderr)
    assert p.stderr.strip().splitlines()[-1].startswith("urbop calibrate latency: terminated (SIGTERM)"), p.stderr
    assert "Traceback" not in p.stderr, p.stderr
    assert not out.exists()
    pids = [int(x) for x in (tmp_path / "latency.toml.vurc").read_text().split()]
    assert pids, "the hook saw no virtual controller"
    deadline = time.monotonic() + 10.0
    alive = pids
    while alive and time.monotonic() < deadline:
        alive = [pid for pid in pids if os.path.exists(f"/proc/{pid}") and
                 open(f"/proc/{pid}/stat").read().split(")")[-1].split()[0] != "Z"]
        time.sleep(0.1)
    for pid in alive:
        os.kill(pid, signal.SIGKILL)
    assert not alive, f"virtual controller(s) {alive} outlived the command"


@pytest.mark.parametrize("args, match", [
    (["--sim", "--robot-ip", "127.0.0.9"], "choose one"),
    (["--vurc"], "--vurc is for --sim"),
    (["--robot-ip", "127.0.0.9"], "needs --calibration FILE and --hsv FILE"),
    (["--robot-ip", "robot 1", "--calibration", "c.toml", "--hsv", "h.toml"], "not an IP address"),
    (["--sim", "--vurc", "--seed", "3"], "--seed is for --sim"),
    (["--sim", "--camera", "0"], "for --robot-ip"),
    (["--sim", "--vurc", "--camera", "0"], "--camera is for --robot-ip"),
])
def test_calibrate_latency_refuses_flags_without_meaning_in_one_line(cli, tmp_path, args, match):
    p = cli("calibrate", "latency", "--out", str(tmp_path / "l.toml"), *args)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert p.stderr.count("\n") == 1 and match in p.stderr, p.stderr
    assert not (tmp_path / "l.toml").exists()


def test_a_calibration_on_the_robot_refuses_a_mismatch_section(cli, tmp_path):
    conf = tmp_path / "m.toml"
    conf.write_text("[mismatch]\ncamera_latency_s = 0.1\n")
    p = cli("calibrate", "latency", "--robot-ip", "127.0.0.9", "--calibration", "c.toml", "--hsv", "h.toml",
            "--config", str(conf), "--out", str(tmp_path / "l.toml"))
    assert p.returncode == 2 and "a calibration on a robot cannot apply it" in p.stderr, p.stderr
    conf.write_text("[mismatch]\narm_latency_s = 0.1\n")
    p = cli("calibrate", "latency", "--sim", "--vurc", "--config", str(conf), "--out", str(tmp_path / "l.toml"))
    assert p.returncode == 2 and "the virtual controller's arm is its own" in p.stderr, p.stderr
