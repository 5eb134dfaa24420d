"""urbop sweep through the CLI: grids, starts, seeds, honest metrics, results as trials finish,
--resume, plots, one-line errors."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from urbop.control.pid import PAPER_UNIT_SI
from urbop.experiments.metrics import trial_metrics

SRC = Path(__file__).resolve().parents[1] / "src"


def _rows(path):
    return list(csv.DictReader(open(path)))


def test_cli_sweep_two_gain_grid_from_corners_writes_every_trial_and_a_heat_map(cli, tmp_path):
    out = tmp_path / "sw"
    p = cli("sweep", "--set", "kp=0,2.8", "--set", "kd=3.7,14.8", "--set", "ki=0.13", "--units", "paper",
            "--starts", "corners", "--seeds", "2", "--duration", "6", "--jobs", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr
    rows = _rows(out / "results.csv")
    assert len(rows) == 2 * 2 * 4 * 2
    assert sorted({float(r["kp_paper"]) for r in rows}) == [0.0, 2.8]
    assert sorted({float(r["control.kp_rad_per_m"]) for r in rows}) == pytest.approx([0.0, 2.8 * PAPER_UNIT_SI])
    assert {(float(r["start_x_mm"]), float(r["start_y_mm"])) for r in rows} == {(80, 45), (-80, 45), (-80, -45), (80, -45)}
    # Each seed draws its own arm phase, the same for every grid point.
    phases = {r["seed"]: r["phase_s"] for r in rows}
    assert len(set(phases.values())) == 2
    assert all(r["phase_s"] == phases[r["seed"]] for r in rows)
    by = {}
    for r in rows:
        by.setdefault((float(r["kp_paper"]), float(r["kd_paper"])), []).append(r)
    assert all(r["outcome"] != "settled" for r in by[(0.0, 3.7)])        # no Kp: nothing pulls it in
    assert all(r["outcome"] == "settled" and r["settled"] == "1" for r in by[(2.8, 3.7)])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["finished"] == 32
    for name in ("heatmap.png", "time-kp.png", "time-kd.png", "paths-kp.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"


def test_settled_needs_the_whole_last_two_seconds_in_the_band():
    t = np.arange(0, 10, 1 / 30)
    # Crawls in: inside 1 cm only from 9.2 s on (the old metric called this settled).
    x = np.where(t < 9.2, 0.05 * (1 - t / 9.2) + 0.0099, 0.009)
    m = trial_metrics(t, x, np.zeros_like(t), (0.0, 0.0), 10.0, None)
    assert not m.settled and m.outcome == "slow"
    assert m.settling_time_1cm_s == pytest.approx(t[t >= 9.2][0], abs=0.04)
    # Swings through zero with a constant amplitude: a limit cycle.
    x = 0.008 * np.sin(2 * np.pi * 0.8 * t)
    m = trial_metrics(t, x, np.zeros_like(t), (0.0, 0.0), 10.0, None)
    assert m.settled        # inside 1 cm throughout
    x = 0.02 * np.sin(2 * np.pi * 0.8 * t)
    m = trial_metrics(t, x, np.zeros_like(t), (0.0, 0.0), 10.0, None)
    assert not m.settled and m.outcome == "limit_cycle"
    assert m.limit_cycle_amplitude_m == pytest.approx(0.02, rel=0.02)
    # Growing: unstable; off the plate: fell off, never settled even if the last sample is in.
    x = 0.002 * np.exp(0.4 * t) * np.sin(2 * np.pi * 0.8 * t)
    assert trial_metrics(t, x, np.zeros_like(t), (0.0, 0.0), 10.0, None).outcome == "unstable"
    m = trial_metrics(t[:100], np.zeros(100), np.zeros(100), (0.0, 0.0), 10.0, 3.3)
    assert not m.settled and m.outcome == "fell_off" and m.settling_time_1cm_s is None


# 6 x 4 corners x 30 seeds = 720 trials on one worker: two chunks (512 + 208, the batch twin's
# largest batch is 512), so the interrupt sent when the first chunk's rows appear always lands
# while the second runs (the old 72-trial sweep finished before it on a fast machine).
SWEEP_ARGS = ("--set", "kp=0.15:0.3:6", "--set", "kd=0.3", "--starts", "corners", "--seeds", "30", "--jobs", "1")
N_TRIALS = 720


def _start_sweep(out, *extra):
    env = dict(os.environ, PYTHONPATH=str(SRC))
    return subprocess.Popen([sys.executable, "-m", "urbop", "sweep", *SWEEP_ARGS, "--out", str(out), *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_ctrl_c_keeps_finished_trials_and_resume_runs_only_the_rest(cli, tmp_path):
    out = tmp_path / "sw"
    proc = _start_sweep(out)
    deadline = time.monotonic() + 240
    # Wait for the first chunk's rows (more than the header), then interrupt as a terminal would.
    while time.monotonic() < deadline:
        if (out / "results.csv").exists() and len(_rows(out / "results.csv")) > 0:
            break
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    first = _rows(out / "results.csv")
    assert 0 < len(first) < N_TRIALS, "the sweep finished before the interrupt arrived"
    assert proc.returncode == 130, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["finished"] == len(first)
    p = cli("sweep", *SWEEP_ARGS, "--out", str(out), "--resume")
    assert p.returncode == 0, p.stderr
    rows = _rows(out / "results.csv")
    assert len(rows) == N_TRIALS and sorted(int(r["trial"]) for r in rows) == list(range(N_TRIALS))
    # Rows written before the interrupt are kept as they were.
    assert rows[:len(first)] == first
    assert json.loads((out / "summary.json").read_text())["complete"]


@pytest.mark.parametrize("args, match", [
    (["--set", "kq=1"], "--set kq: unknown parameter"),
    (["--set", "kp=1:2"], "--set kp: expected START:STOP:N"),
    (["--set", "kp=1:2:0"], "--set kp: expected START:STOP:N"),
    (["--set", "controller=1"], "is not a number"),
    (["--set", "kp=-1"], "kp_rad_per_m"),
    (["--set", "q_pos=1", "--units", "paper"], "--units paper: q_pos has no paper unit"),
    (["--set", "kp=1", "--set", "kp=2"], "given more than once"),
    (["--set", "kp=1", "--starts", "300,0"], "--starts: (300, 0) mm is off the plate"),
    (["--set", "kp=1", "--starts", "north"], "--starts: expected corners, center or X_MM,Y_MM"),
    (["--set", "kp=1", "--seeds", "0"], "--seeds must be at least 1"),
    (["--set", "kp=1", "--address", "127.0.0.1:1"], "--address needs --engine dask or --engine ray"),
    (["--set", "kp=1", "--controller", "lqr"], "PID gains need --controller pid"),
    (["--set", "kp=1", "--engine", "dask", "--address", "tcp://127.0.0.1:9", "--jobs", "2"], "drop --jobs"),
    (["--preset", "paper", "--set", "kp=1"], "--preset paper sets its own grid"),
    ([], "nothing to sweep"),
    (["--set", "kp=1", "--resume"], "--resume"),
])
def test_cli_sweep_bad_flags_are_one_line(cli, tmp_path, args, match):
    p = cli("sweep", *args, "--out", str(tmp_path / "o"))
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and match in p.stderr, p.stderr


def test_cli_sweep_refuses_a_non_empty_out_and_a_different_sweep_on_resume(cli, tmp_path):
    out = tmp_path / "o"
    p = cli("sweep", "--set", "kp=0.2", "--duration", "2", "--jobs", "1", "--out", str(out))
    assert p.returncode == 0, p.stderr
    p = cli("sweep", "--set", "kp=0.2", "--duration", "2", "--jobs", "1", "--out", str(out))
    assert p.returncode == 2 and "folder is not empty" in p.stderr
    p = cli("sweep", "--set", "kp=0.3", "--duration", "2", "--jobs", "1", "--out", str(out), "--resume")
    assert p.returncode == 2 and "is a different sweep" in p.stderr


@pytest.mark.slow
def test_cli_sweep_preset_paper_writes_a_report_with_a_verdict_per_finding(cli, tmp_path):
    out = tmp_path / "paper"
    p = cli("sweep", "--preset", "paper", "--seeds", "1", "--duration", "6", "--jobs", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr
    report = (out / "report.md").read_text()
    for finding in ("Kp above ~5.3 loses control", "Kp below ~1.5 is too slow", "Kd below ~3 cannot stabilise",
                    "Kd above ~7 destabilises", "Kd 4-5 reduces overshoot"):
        line = next(ln for ln in report.splitlines() if finding in ln)
        assert any(v in line for v in ("**agrees**", "**does not agree**", "**cannot tell**"))
    for gain, n in (("kp", 9), ("kd", 10), ("ki", 9)):
        rows = _rows(out / gain / "results.csv")
        assert len(rows) == n * 4
        assert f"({gain}/time-{gain}.png)" in report and (out / gain / f"time-{gain}.png").exists()
        assert (out / gain / f"paths-{gain}.png").exists()
    kp_rows = _rows(out / "kp" / "results.csv")
    assert {float(r["kd_paper"]) for r in kp_rows} == {3.7} and {float(r["ki_paper"]) for r in kp_rows} == {0.13}


def test_cli_sweep_render_runs_the_per_trial_simulator_and_agrees_with_the_batch_twin(cli, tmp_path):
    small = tmp_path / "small.toml"
    small.write_text("[camera]\nwidth_px = 640\nheight_px = 360\nfx_px = 466.6667\nfy_px = 466.6667\n")
    common = ("sweep", "--set", "kp=0.3", "--set", "kd=0.3", "--duration", "2", "--jobs", "1", "--config", str(small))
    rendered = cli(*common, "--render", "--out", str(tmp_path / "r"))
    batch = cli(*common, "--out", str(tmp_path / "b"))
    assert rendered.returncode == 0 and batch.returncode == 0, rendered.stderr + batch.stderr
    r = np.load(next((tmp_path / "r" / "traces").glob("*.npz")))["t0"]
    b = np.load(next((tmp_path / "b" / "traces").glob("*.npz")))["t0"]
    assert len(r) == len(b) and np.allclose(r[:, 0], b[:, 0])
    # Rendered detections differ from the measurement model by their pixel error only.
    assert np.abs(r[:, 1:] - b[:, 1:]).max() < 0.003
    assert b[-1, 1] < 0.07        # the ball did move towards the centre


def test_cli_sweep_applies_the_config_mismatch_on_the_batch_twin(cli, tmp_path):
    base = ["sweep", "--set", "kp=1.4", "--set", "kd=3.7", "--set", "ki=0.13", "--units", "paper",
            "--starts", "80,45", "--duration", "4", "--jobs", "1"]
    m = tmp_path / "m.toml"
    m.write_text("[mismatch]\nball_inertia = 'solid'\nplate_level_error_deg = [0.5, 0.0]\ncamera_latency_s = 0.09\n")
    p0 = cli(*base, "--out", str(tmp_path / "nominal"))
    p1 = cli(*base, "--config", str(m), "--out", str(tmp_path / "mismatch"))
    assert p0.returncode == 0 and p1.returncode == 0, p1.stderr
    s = json.loads((tmp_path / "mismatch" / "summary.json").read_text())
    assert s["mismatch"] == {"ball_inertia": "solid", "plate_level_error_deg": [0.5, 0.0], "camera_latency_s": 0.09}
    assert json.loads((tmp_path / "nominal" / "summary.json").read_text())["mismatch"] == {}
    r0, r1 = _rows(tmp_path / "nominal" / "results.csv")[0], _rows(tmp_path / "mismatch" / "results.csv")[0]
    assert abs(float(r0["iae_m_s"]) - float(r1["iae_m_s"])) > 1e-3


@pytest.mark.slow
def test_ctrl_c_in_a_per_trial_sweep_on_one_worker_is_not_a_finished_trial(cli, tmp_path):
    """Trials the batch twin cannot take (here a true arm latency of more than a pick-up
    period) run one by one in the sweep's own process with --jobs 1, in chunks of 4: the
    simulator's own Ctrl-C handling (for `urbop sim`) must not turn a cut-short trial into a row
    and go on."""
    out = tmp_path / "sw"
    env = dict(os.environ, PYTHONPATH=str(SRC))
    cfg = tmp_path / "late.toml"
    cfg.write_text("[mismatch]\narm_latency_s = 0.4\n")
    argv = ("--set", "kp=0.15:0.3:12", "--seeds", "1", "--jobs", "1", "--config", str(cfg))
    proc = subprocess.Popen([sys.executable, "-m", "urbop", "sweep", *argv, "--out", str(out)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "results.csv").exists() and len(_rows(out / "results.csv")) > 0:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    first = _rows(out / "results.csv")
    assert 0 < len(first) < 12
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["finished"] == len(first)


def test_the_plots_skip_a_trial_that_left_no_samples(tmp_path):
    """A trial that ended before its first sample (its trace empty) is left out of the time and
    path plots instead of ending the sweep with a traceback (seen once in a live sweep)."""
    from urbop.experiments.plots import plot_paths, plot_time
    from urbop.experiments.sweep import make_plan, parse_set

    from urbop.config import load_config

    plan = make_plan(load_config(), [parse_set("kp=0.1,0.2")], [(60.0, 0.0)], 1)
    good = np.array([[0.0, 0.06, 0.0], [0.5, 0.03, 0.0], [1.0, 0.0, 0.0]])
    empty = np.zeros((0, 3))
    traces = {plan.trials[0].index: empty, plan.trials[1].index: good}
    assert plot_time(tmp_path / "t.png", plan, traces, 0, "t") and (tmp_path / "t.png").exists()
    assert plot_paths(tmp_path / "p.png", plan, traces, 0, "p") and (tmp_path / "p.png").exists()
    only_empty = {plan.trials[0].index: empty}
    assert not plot_time(tmp_path / "t2.png", plan, only_empty, 0, "t")
    assert not plot_paths(tmp_path / "p2.png", plan, only_empty, 0, "p")
