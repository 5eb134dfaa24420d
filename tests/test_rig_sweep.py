"""``urbop sweep --rig servo-4bar`` through the CLI: grids of the rig's controller parameters over
scenarios and seeds, the UR3e sweep's outputs, Ctrl-C and --resume, one-line refusals."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_pole_grid_over_release_and_push_writes_every_trial_and_agrees_with_sim(cli, tmp_path):
    out = tmp_path / "sw"
    p = cli("sweep", "--rig", "servo-4bar", "--set", "pole1=-1,-2", "--set", "pole2=-4,-6",
            "--scenario", "release,push", "--starts", "110,0", "--jobs", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr
    rows = _rows(out / "results.csv")
    assert len(rows) == 2 * 2 * 2
    assert {r["scenario"] for r in rows} == {"release", "push"} and {r["controller"] for r in rows} == {"place"}
    assert {r["timed_from_s"] for r in rows if r["scenario"] == "push"} == {"1.0"}
    assert all(r["outcome"] == "settled" for r in rows)
    by = {(float(r["control.poles[0]"]), float(r["control.poles[1]"]), r["scenario"]): r for r in rows}
    # Faster poles settle sooner.
    t = {k: float(r["settling_time_1cm_s"]) for k, r in by.items()}
    assert t[(-2, -4, "release")] < t[(-1, -4, "release")] and t[(-2, -6, "push")] < t[(-1, -6, "push")]
    # The same loop as `urbop sim --rig servo-4bar`: the target command gives the same time.
    sim = cli("sim", "--rig", "servo-4bar", "--controller", "place", "--start", "110,0", "--duration", "10",
              "--out", str(tmp_path / "sim"))
    assert sim.returncode == 0, sim.stderr
    s = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert t[(-2, -4, "release")] == s["settling_time_1cm_s"] == 1.48
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rig"] == "servo-4bar" and summary["complete"] and summary["finished"] == 8
    assert [c["scenario"] for c in summary["cases"]] == ["release", "push"]
    assert set(summary["summary_by_scenario"]) == {"release", "push"}
    for name in ("heatmap.png", "time-pole1.png", "time-pole2.png", "paths-pole1.png", "summary.csv"):
        assert (out / name).stat().st_size > 0
    assert "release from (110, 0) mm; push scenario" in p.stdout


@pytest.mark.slow
def test_lqr_weights_and_pid_gains_sweep_their_controllers(cli, tmp_path):
    p = cli("sweep", "--rig", "servo-4bar", "--set", "q_pos=0.2,5", "--set", "r=0.1", "--duration", "6",
            "--jobs", "1", "--out", str(tmp_path / "lqr"))
    assert p.returncode == 0, p.stderr
    rows = _rows(tmp_path / "lqr" / "results.csv")
    assert {r["controller"] for r in rows} == {"lqr"} and len(rows) == 2
    assert rows[0]["iae_m_s"] != rows[1]["iae_m_s"]
    p = cli("sweep", "--rig", "servo-4bar", "--set", "kp=0.5,1.2", "--set", "kd=0.5", "--scenario", "cart",
            "--duration", "6", "--seeds", "2", "--jobs", "2", "--out", str(tmp_path / "pid"))
    assert p.returncode == 0, p.stderr
    rows = _rows(tmp_path / "pid" / "results.csv")
    assert {r["controller"] for r in rows} == {"pid"} and len(rows) == 4
    assert {r["scenario"] for r in rows} == {"cart"} and {r["seed"] for r in rows} == {"0", "1"}


def _start(out):
    env = dict(os.environ, PYTHONPATH=str(SRC))
    return subprocess.Popen([sys.executable, "-m", "urbop", "sweep", "--rig", "servo-4bar",
                             "--set", "pole1=-1:-3:6", "--set", "pole2=-5", "--scenario", "release,push",
                             "--seeds", "3", "--jobs", "1", "--out", str(out)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_ctrl_c_keeps_finished_rig_trials_and_resume_runs_only_the_rest(cli, tmp_path):
    out = tmp_path / "sw"
    proc = _start(out)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "results.csv").exists() and len(_rows(out / "results.csv")) > 0:
            break
        time.sleep(0.05)
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    first = _rows(out / "results.csv")
    # One worker, chunks of 8: the interrupt sent when the first chunk's rows appear lands while
    # the other 28 trials still run.
    assert 0 < len(first) < 36, "the sweep finished before the interrupt arrived"
    assert proc.returncode == 130, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["finished"] == len(first)
    args = ["sweep", "--rig", "servo-4bar", "--set", "pole1=-1:-3:6", "--set", "pole2=-5", "--scenario",
            "release,push", "--seeds", "3", "--jobs", "1", "--out", str(out), "--resume"]
    # Another grid is another sweep.
    p = cli(*[a if a != "pole2=-5" else "pole2=-6" for a in args])
    assert p.returncode == 2 and "is a different sweep" in p.stderr
    p = cli(*args)
    assert p.returncode == 0, p.stderr
    rows = _rows(out / "results.csv")
    assert len(rows) == 36 and sorted(int(r["trial"]) for r in rows) == list(range(36))
    assert rows[:len(first)] == first
    assert json.loads((out / "summary.json").read_text())["complete"]


@pytest.mark.parametrize("args, match", [
    (["--set", "pole1=-1", "--units", "paper"], "--units (the UR3e paper's gain unit) does not apply to --rig"),
    (["--set", "pole1=-1", "--phase", "0.1"], "--phase (the arm's pick-up) does not apply"),
    (["--set", "pole1=-1", "--preset", "paper"], "--preset (the UR3e paper's study) does not apply"),
    (["--set", "pole1=-1", "--config", "x.toml"], "--config (the rig reads --rig-file) does not apply"),
    (["--set", "pole1=-1", "--render"], "--render (the rig has no camera) does not apply"),
    (["--set", "deadband=0.01"], "--set deadband: not a parameter of the servo-4bar rig"),
    (["--set", "pole1=1"], "--set pole1=1: expected a negative (stable) pole"),
    (["--set", "pole1=-1", "--set", "q_pos=1"], "belong to different controllers"),
    (["--set", "pole1=-1", "--controller", "lqr"], "a parameter of the place controller, but --controller is lqr"),
    (["--set", "pole1=-4"], "the place controller cannot be made"),
    (["--set", "rate_hz=300"], "a whole number of 1 ms physics steps"),
    (["--set", "pole1=-1", "--scenario", "warp"], "--scenario 'warp': expected one or more of"),
    (["--set", "pole1=-1", "--scenario", "push", "--starts", "10,0"], "--starts sets release points"),
    (["--set", "pole1=-1", "--starts", "300,0"], "is off the touch panel"),
    (["--set", "pole1=-1", "--scenario", "push", "--duration", "2"], "the push comes at 1 s"),
    (["--set", "pole1=-1", "--rig-file", "nope.toml"], "not found"),
    ([], "nothing to sweep"),
])
def test_rig_sweep_refusals_are_one_line(capsys, tmp_path, args, match):
    from urbop.cli import main

    code = main(["sweep", "--rig", "servo-4bar", *args, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and match in err, err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("flag", [["--scenario", "push"], ["--rig-file", "x.toml"]])
def test_rig_flags_without_the_rig_are_refused(cli, tmp_path, flag):
    p = cli("sweep", "--set", "kp=1", *flag, "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "is for the two-servo rig: add --rig servo-4bar" in p.stderr, p.stderr
