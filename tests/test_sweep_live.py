"""``urbop sweep --sim`` and ``urbop sweep --robot-ip`` (issue 15, item 7): trials one after
another through the live path of ``urbop run`` (real ur_rtde against the virtual controller on
loopback), rows as trials finish, a lost ball stopping the sweep without a terminal, --resume,
Ctrl-C, a placement timeout, and the flags that have no meaning on an arm. Each trial is ~3 s of
real time plus connecting (a few seconds under load)."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest

from urbop.config import load_config
from urbop.sim.camera import SyntheticCamera, write_synthetic_calibration
from urbop.sim.vurc.launcher import TWIN_RT_PRIORITY, VurcProcess

from conftest import SRC, run_cli, run_cli_with_hook
from test_run_sim import assert_poses_inside_envelope


SMALL = "[camera]\nwidth_px = 640\nheight_px = 360\nfx_px = 466.67\nfy_px = 466.67\n"
# Trial 0 (Kp 70 in the paper's unit) throws the ball off the plate in about a second (the
# batch twin says 1.2 s); trial 1 (Kp 2.8) keeps it on.
GRID = ("--set", "kp=70,2.8", "--set", "kd=3.7", "--set", "ki=0", "--units", "paper", "--starts", "60,0")


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _twin_logs(out: Path) -> str:
    """The virtual controller's log of each trial of a --sim sweep (for failure messages)."""
    return "\n".join(f"{f.parent.name}:\n{f.read_text()}" for f in sorted(out.glob("trials/*/controller_log.txt")))


def _small(tmp_path: Path) -> Path:
    f = tmp_path / "small.toml"
    f.write_text(SMALL)
    return f


def _two_trials(tmp_path: Path, out: Path, duration_s: float) -> list[str]:
    """``urbop sweep --sim`` arguments for two quiet trials (Kp 2.8 and 4.2) of ``duration_s``."""
    return ["sweep", "--config", str(_small(tmp_path)), "--sim", "--quiet", "--set", "kp=2.8,4.2", "--set", "kd=3.7",
            "--units", "paper", "--starts", "60,0", "--duration", f"{duration_s:g}", "--out", str(out)]


def _sweep(tmp_path: Path, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(SRC))
    return subprocess.run([sys.executable, "-m", "urbop", "sweep", "--config", str(_small(tmp_path)), *args],
                          capture_output=True, text=True, env=env, timeout=timeout, stdin=subprocess.DEVNULL)


def _check_trial_stopped_level(trial_dir: Path, cfg) -> dict:
    s = json.loads((trial_dir / "summary.json").read_text())
    assert s["streamer"]["arm_stopped"] is True and s["streamer"]["levelled"] is True, s["streamer"]
    assert s["streamer"]["final_inclination_deg"] < 0.5
    assert_poses_inside_envelope(trial_dir, cfg)
    return s


@pytest.mark.realtime
def test_sweep_sim_stops_at_a_lost_ball_without_a_terminal_and_resume_yes_runs_the_rest(tmp_path):
    out = tmp_path / "sw"
    cfg = load_config(_small(tmp_path))
    p = _sweep(tmp_path, "--sim", "--quiet", *GRID, "--duration", "3", "--out", str(out))
    # No terminal to ask and no --yes: the sweep stops after the trial that lost the ball.
    assert p.returncode == 1, f"stdout:\n{p.stdout}\nstderr:\n{p.stderr}\n{_twin_logs(out)}"
    assert p.stderr.count("\n") == 1 and "lost the ball" in p.stderr and "no terminal" in p.stderr
    assert "--resume" in p.stderr and "Traceback" not in p.stderr
    rows = _rows(out / "results.csv")
    assert [r["trial"] for r in rows] == ["0"]
    r0 = rows[0]
    assert r0["run_on"] == "virtual arm" and r0["fell_off"] == "1" and r0["outcome"] == "fell_off"
    assert 0.3 < float(r0["fell_off_at_s"]) < 2.5        # the batch twin: 1.2 s
    _check_trial_stopped_level(out / "trials" / "0000", cfg)
    s = json.loads((out / "summary.json").read_text())
    assert s["run_on"] == "virtual arm" and s["finished"] == 1 and s["complete"] is False
    assert s["stopped"] == "ball lost"
    # --resume --yes runs only the trial that is left, on the same schema.
    p = _sweep(tmp_path, "--sim", "--quiet", *GRID, "--duration", "3", "--out", str(out), "--resume", "--yes")
    assert p.returncode == 0, f"stdout:\n{p.stdout}\nstderr:\n{p.stderr}\n{_twin_logs(out)}"
    rows = _rows(out / "results.csv")
    assert sorted(r["trial"] for r in rows) == ["0", "1"]
    r1 = next(r for r in rows if r["trial"] == "1")
    assert r1["fell_off"] == "0" and r1["outcome"] != "fell_off" and float(r1["kp_paper"]) == 2.8
    assert "1 trials to run (1 of 2 already in results.csv)" in p.stdout
    s1 = _check_trial_stopped_level(out / "trials" / "0001", cfg)
    # ran its 3 s through with the loop live (about 90 frames idle; a full suite's other worker
    # once left it 57, with 45 dropped): how fast the twin renders is the benchmarks' business
    assert s1["reason"] == "duration" and s1["frames"] > 30
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is True and s["outcomes"]["fell_off"] == 1
    assert (out / "time-kp.png").exists() and (out / "paths-kp.png").exists()
    # A trial's trace (and metrics) end with its last frame, not with the levelling after it.
    from urbop.experiments.sweep import load_traces
    tr = load_traces(out)[1]
    assert 2.5 < tr[-1, 0] <= 3.1 and tr[0, 0] >= 0.0


@pytest.mark.realtime
def test_sweep_sim_asks_on_the_terminal_after_a_lost_ball_and_enter_goes_on(tmp_path):
    import pty

    out = tmp_path / "sw"
    master, slave = pty.openpty()
    try:
        os.write(master, b"\n")          # typed ahead: the answer waits in the terminal until asked
        env = dict(os.environ, PYTHONPATH=str(SRC))
        p = subprocess.run([sys.executable, "-m", "urbop", "sweep", "--config", str(_small(tmp_path)), "--sim",
                            "--quiet", *GRID, "--duration", "3", "--out", str(out)],
                           stdin=slave, capture_output=True, text=True, env=env, timeout=240)
    finally:
        os.close(slave)
        os.close(master)
    assert p.returncode == 0, f"stdout:\n{p.stdout}\nstderr:\n{p.stderr}\n{_twin_logs(out)}"
    assert (out / "trials" / "0000" / "controller_log.txt").exists()
    assert "trial #0 lost the ball: put the ball back; Enter runs the next trial" in p.stdout
    assert sorted(r["trial"] for r in _rows(out / "results.csv")) == ["0", "1"]


@pytest.mark.realtime
def test_sweep_sim_ctrl_c_mid_trial_levels_stops_and_counts_no_row(tmp_path):
    out = tmp_path / "sw"
    cfg = load_config(_small(tmp_path))
    env = dict(os.environ, PYTHONPATH=str(SRC))
    p = subprocess.Popen([sys.executable, "-m", "urbop", *_two_trials(tmp_path, out, 20)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    traj = out / "trials" / "0000" / "trajectory.csv"
    end = time.monotonic() + 120
    while time.monotonic() < end and not (traj.exists() and traj.read_text().count("\n") > 30):
        assert p.poll() is None, p.communicate()
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr
    assert _rows(out / "results.csv") == []                 # an interrupted trial is not a result
    assert "not counted" in stdout and "interrupted: --resume continues it" in stdout
    s = _check_trial_stopped_level(out / "trials" / "0000", cfg)
    assert s["reason"] == "interrupted"
    assert json.loads((out / "summary.json").read_text())["finished"] == 0


def test_sweep_sim_ctrl_c_while_a_trials_outputs_are_written_keeps_the_trial(tmp_path):
    """Trial 1's loop has ended (its "stopped" event is on disk) and a Ctrl-C comes while its
    files are written: it is held and said, the trial's files and its row in results.csv are
    finished, then the sweep stops (exit 130) without starting trial 2; --resume runs only that."""
    out = tmp_path / "sw"
    env = dict(os.environ, PYTHONPATH=str(SRC))
    p = subprocess.Popen([sys.executable, "-m", "urbop", *_two_trials(tmp_path, out, 2)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    events = out / "trials" / "0000" / "events.jsonl"
    end = time.monotonic() + 120
    while not (events.exists() and '"stopped"' in events.read_text()):
        assert p.poll() is None and time.monotonic() < end, p.communicate()
        time.sleep(0.005)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, (stdout, stderr)
    assert "urbop sweep: finishing the run's outputs first (Ctrl-C again to abandon them)" in stderr, stderr
    assert "Traceback" not in stderr
    rows = _rows(out / "results.csv")
    assert [r["trial"] for r in rows] == ["0"], rows          # the finished trial is kept, whole
    s = json.loads((out / "trials" / "0000" / "summary.json").read_text())
    assert s["reason"] == "duration" and s["streamer"]["arm_stopped"] is True
    assert not (out / "trials" / "0001").exists()            # the sweep stopped before the next trial
    assert json.loads((out / "summary.json").read_text())["finished"] == 1


def test_sweep_sim_an_error_while_a_ctrl_c_is_held_is_the_one_reported(tmp_path):
    """A Ctrl-C is held while trial 1's outputs are written and the writing then fails (both sent
    and raised from inside the summary, so they land in that window every time): the sweep stops
    on the error, which it names with exit 1 and --resume, not as "interrupted" (the held signal
    was delivered over the returning error, whose message was lost)."""
    out = tmp_path / "sw"
    p = run_cli_with_hook("urbop.commands.run._summary",
                          "from urbop.errors import RobotError\n"
                          "os.kill(os.getpid(), signal.SIGINT)\n"
                          "raise RobotError('summary.json could not be written (the test says so)')",
                          *_two_trials(tmp_path, out, 2))
    assert p.returncode == 1, (p.returncode, p.stdout, p.stderr)
    assert "urbop sweep: finishing the run's outputs first (Ctrl-C again to abandon them)" in p.stderr, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert "summary.json could not be written (the test says so)" in last and "--resume" in last, p.stderr
    assert "interrupted" not in p.stderr and "Traceback" not in p.stderr, p.stderr
    # the Ctrl-C is not dropped in silence: the line says it came and why it does nothing more
    assert ("urbop sweep: the Ctrl-C that came while the outputs were written is not acted on: "
            "the command ends on its error") in p.stderr, p.stderr
    assert not (out / "trials" / "0001").exists()            # the sweep stopped at the error
    assert json.loads((out / "summary.json").read_text())["finished"] == 0


# -- --robot-ip against the virtual controller, a recorded ball as the camera (a rehearsal) ------
BALL_M = (0.06, 0.01)


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("rehearsal")
    (d / "small.toml").write_text(SMALL)
    cfg = load_config(d / "small.toml")
    cal, hsv = write_synthetic_calibration(str(d), cfg.camera, cfg.plate, cfg.ball, cfg.render)
    cam = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=4)
    images = d / "images"
    images.mkdir()
    # 30 s of a ball at rest at (60, 10) mm. The recording plays from its first read (the wait
    # for rest) and goes on, as a camera does, while the arm is connected and the pre-flight
    # runs: that took 2 s idle, but a loaded CI machine used up 8 s of recording before the
    # trial's first frame. 60 rendered frames (their own noise each), repeated.
    pictures = [cv2.imencode(".png", cam.render([BALL_M], i))[1].tobytes() for i in range(60)]
    for i in range(900):
        (images / f"{i:04d}.png").write_bytes(pictures[i % len(pictures)])
    with VurcProcess(host="auto", rt_priority=TWIN_RT_PRIORITY, rt_if_permitted=True) as v:   # as sweep --sim
        yield {"dir": d, "cfg": cfg, "cal": cal, "hsv": hsv, "images": images, "vurc": v}


def _arm_sweep(r: dict, out: Path, *args: str) -> subprocess.CompletedProcess:
    return run_cli("sweep", "--robot-ip", r["vurc"].host, "--config", str(r["dir"] / "small.toml"),
                   "--calibration", str(r["cal"]), "--hsv", str(r["hsv"]), "--camera", str(r["images"]),
                   "--set", "kp=2.8", "--set", "kd=3.7", "--units", "paper", "--quiet", "--out", str(out), *args,
                   timeout=180)


@pytest.mark.realtime
def test_sweep_robot_ip_waits_for_the_ball_at_rest_then_runs_the_live_path(rehearsal, tmp_path):
    out = tmp_path / "arm"
    programs = len(rehearsal["vurc"].faults.programs())
    p = _arm_sweep(rehearsal, out, "--starts", "60,10", "--duration", "1.2")
    assert p.returncode == 0, (p.stdout, p.stderr)
    assert "ball at rest at (+60" in p.stdout
    rows = _rows(out / "results.csv")
    assert len(rows) == 1 and rows[0]["run_on"] == "arm"
    # The ball of the recording does not answer the tilt: it stays 60 mm out, measured by the tracker.
    assert rows[0]["fell_off"] == "0" and abs(float(rows[0]["steady_state_error_m"]) - 0.0608) < 0.003
    s = _check_trial_stopped_level(out / "trials" / "0000", rehearsal["cfg"])
    assert s["reason"] == "duration" and s["live"] is True
    assert len(rehearsal["vurc"].faults.programs()) == programs + 1       # one trial, one program


@pytest.mark.realtime
def test_a_camera_that_ends_during_a_trial_is_a_one_line_error_and_no_row(rehearsal, tmp_path):
    short = dict(rehearsal, images=tmp_path / "short")
    short["images"].mkdir()
    for f in sorted(rehearsal["images"].iterdir())[:45]:              # 1.5 s: ends inside the 20 s trial
        (short["images"] / f.name).write_bytes(f.read_bytes())
    out = tmp_path / "arm"
    p = _arm_sweep(short, out, "--starts", "60,10", "--duration", "20")
    assert p.returncode == 1, (p.stdout, p.stderr)
    assert p.stderr.count("\n") == 1 and "the camera ended" in p.stderr and "not counted" in p.stderr, p.stderr
    assert "after the ball was seen at rest" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr
    assert not (out / "results.csv").exists() or _rows(out / "results.csv") == []
    _check_trial_stopped_level(out / "trials" / "0000", rehearsal["cfg"])


@pytest.mark.realtime
def test_sweep_robot_ip_placement_timeout_uploads_nothing(rehearsal, tmp_path):
    out = tmp_path / "arm"
    programs = len(rehearsal["vurc"].faults.programs())
    p = _arm_sweep(rehearsal, out, "--starts", "-60,-30", "--place-timeout", "1.5")
    assert p.returncode == 1, (p.stdout, p.stderr)
    assert p.stderr.count("\n") == 1 and "not seen at rest within 15 mm of the start (-60, -30) mm" in p.stderr
    assert "last seen at (60, 10) mm" in p.stderr and "--resume" in p.stderr
    assert len(rehearsal["vurc"].faults.programs()) == programs           # the arm was never connected
    assert _rows(out / "results.csv") == []


@pytest.mark.parametrize("args, match", [
    (["--sim", "--engine", "dask"], "--engine has no meaning with --sim"),
    (["--sim", "--jobs", "2"], "--jobs has no meaning with --sim"),
    (["--sim", "--seeds", "3"], "--seeds has no meaning with --sim"),
    (["--sim", "--phase", "0.1"], "--phase has no meaning with --sim"),
    (["--robot-ip", "127.0.0.9", "--render"], "--render has no meaning with --robot-ip 127.0.0.9"),
    (["--sim", "--camera", "0"], "--camera is for --robot-ip"),
    (["--robot-ip", "127.0.0.9", "--sim-host", "127.0.0.5"], "--sim-host is the virtual controller's"),
    (["--robot-ip", "127.0.0.9"], "needs --calibration FILE and --hsv FILE"),
    (["--robot-ip", "robot 1"], "robot address 'robot 1' is not an IP address or host name"),
    (["--robot-ip", "127.0.0.9", "--calibration", "/no/cal.toml", "--hsv", "/no/hsv.toml"], "/no/cal.toml"),
    (["--yes"], "are for a sweep on the arm"),
    (["--sim", "--sim-host", "10.0.0.1"], "--sim-host must be a loopback IPv4 address"),
])
def test_sweep_on_the_arm_refuses_flags_without_meaning_in_one_line(tmp_path, args, match):
    p = run_cli("sweep", "--set", "kp=1.4", "--units", "paper", "--out", str(tmp_path / "o"), *args)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert p.stderr.count("\n") == 1 and match in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()


def test_sweep_on_the_arm_refuses_preset_and_mismatch(tmp_path):
    p = run_cli("sweep", "--sim", "--preset", "paper", "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "--preset has no meaning with --sim" in p.stderr
    cfg = tmp_path / "m.toml"
    cfg.write_text("[mismatch]\nball_inertia = 'solid'\n")
    p = run_cli("sweep", "--robot-ip", "127.0.0.9", "--config", str(cfg), "--set", "kp=1.4", "--units", "paper",
                "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "a sweep on a robot cannot apply it" in p.stderr, p.stderr
    cfg.write_text("[mismatch]\ncamera_latency_s = 0.05\n")
    p = run_cli("sweep", "--sim", "--config", str(cfg), "--set", "kp=1.4", "--units", "paper",
                "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "which applies [mismatch] rolling_resistance" in p.stderr, p.stderr
    assert "not camera_latency_s" in p.stderr
