"""Records of the two-servo rig (``urbop sim --rig servo-4bar --record DIR``) and their replay:
what they hold, bit-for-bit replay on this machine, the stated cross-host tolerance, and bad
or foreign records in one line."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from urbop.cli import main
from urbop.record.rig import CROSS_HOST_TOL, compare_rig, make_controller, open_rig_record, replay_rig

from conftest import SRC

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "rig-cart"


def run_main(capsys, *args):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """A cart run (0.5 s contact loss at 6.0-6.5 s) recorded in this test run."""
    d = tmp_path_factory.mktemp("rigrec")
    code = main(["sim", "--rig", "servo-4bar", "--scenario", "cart", "--duration", "7", "--seed", "3",
                 "--record", str(d / "rec"), "--out", str(d / "sim")])
    assert code == 0
    return d


def test_a_rig_record_holds_what_the_loop_saw_and_did(fresh):
    rec = open_rig_record(fresh / "rec")
    m = rec.meta
    assert m["kind"] == "sim-rig" and m["rig"] == "servo-4bar" and m["closed"] and m["complete"]
    assert m["run"]["scenario"] == "cart" and m["run"]["seed"] == 3 and m["run"]["dropouts"] == [[6.0, 6.5]]
    assert m["steps"] == len(rec.steps) == 700
    lost = [s for s in rec.steps if not s["found"]]
    assert len(lost) == 50 and all(s["no_contact"] == "contact lost" for s in lost)
    assert all(np.isnan(s["panel_x_m"]) for s in lost)
    assert [s["t_s"] for s in lost][0] == 6.0
    # The transfer flag is on through the dropout and for a while after it.
    assert all(s["bridging"] for s in lost)
    # The commands are what the run streamed (trajectory.csv), the truth is the ball's.
    import csv
    with open(fresh / "sim" / "trajectory.csv") as f:
        traj = list(csv.DictReader(f))
    assert [float(r["cmd_tilt_x_rad"]) for r in traj] == [s["cmd_tilt_x_rad"] for s in rec.steps]
    assert [float(r["ball_x_m"]) for r in traj] == [s["true_x_m"] for s in rec.steps]
    assert all(isinstance(s["servo_x_count"], int) and isinstance(s["goal_y_count"], int) for s in rec.steps)
    events = [json.loads(line)["event"] for line in (fresh / "rec" / "events.jsonl").read_text().splitlines()]
    assert events == ["record opened", "started", "contact lost", "contact regained", "stopped", "record closed"]
    assert json.loads((fresh / "rec" / "summary.json").read_text()) == json.loads((fresh / "sim" / "summary.json").read_text())


def test_a_fresh_rig_record_replays_bit_for_bit(capsys, fresh):
    code, out, err = run_main(capsys, "replay", fresh / "rec", "--compare", "--out", fresh / "rp")
    assert code == 0, err
    s = json.loads((fresh / "rp" / "summary.json").read_text())
    c = s["compare"]
    assert c["frames"] == 700 and c["identical"] and c["within_tolerance"], c["first_difference"]
    assert all(d == 0.0 for d in c["max_abs_difference"].values())
    assert "identical: all 700 control periods" in out
    for name in ("commands.csv", "compare.csv", "replay.png", "compare.png", "summary.json"):
        assert (fresh / "rp" / name).stat().st_size > 0


def test_the_sample_rig_record_replays_within_the_cross_host_tolerance(capsys, tmp_path):
    """recordings/rig-cart: bit for bit on the machine that made it, within CROSS_HOST_TOL elsewhere."""
    meta = json.loads((SAMPLE / "meta.json").read_text())
    assert meta["kind"] == "sim-rig" and meta["closed"] and meta["complete"]
    assert sum(f.stat().st_size for f in SAMPLE.iterdir()) < 1e6
    code, out, err = run_main(capsys, "replay", SAMPLE, "--compare", "--no-plots", "--out", tmp_path / "o")
    assert code == 0, err
    c = json.loads((tmp_path / "o" / "summary.json").read_text())["compare"]
    assert c["frames"] == meta["steps"] == 700
    assert c["transfer_flag_mismatches"] == 0 and c["within_tolerance"], c["beyond_tolerance"]
    assert ("identical: all 700" in out) == c["identical"]
    # The tolerance sees a real change: the paper's poles move the command far outside it.
    code, out, err = run_main(capsys, "replay", SAMPLE, "--compare", "--poles", "-1,-2", "--no-plots",
                              "--out", tmp_path / "p")
    assert code == 0, err
    c = json.loads((tmp_path / "p" / "summary.json").read_text())["compare"]
    assert not c["within_tolerance"] and "BEYOND the cross-host tolerance" in out
    assert c["max_abs_difference"]["cmd_tilt_x_rad"] > 1e6 * CROSS_HOST_TOL["cmd_tilt_x_rad"]


@pytest.mark.parametrize("controller", ["place", "lqr", "pid"])
def test_an_emulated_other_machine_stays_far_inside_the_tolerance(tmp_path, controller):
    """Another CPU or BLAS rounds the gains and the filter's matrix products differently by a
    few ulp: every gain and filter matrix moved by up to 4 ulp stays 1000x inside the tolerance,
    with the same transfer flag in every period."""
    assert main(["sim", "--rig", "servo-4bar", "--scenario", "cart", "--controller", controller, "--duration", "8",
                 "--record", str(tmp_path / "rec"), "--out", str(tmp_path / "sim")]) == 0
    rec = open_rig_record(tmp_path / "rec")
    eps = np.finfo(float).eps
    for seed in range(3):
        rng = np.random.default_rng(seed)

        def nudge(a):
            a = np.asarray(a, dtype=float)
            return a * (1.0 + rng.integers(-4, 5, a.shape) * eps)

        ctl = make_controller(rec)
        ctl.K = nudge(ctl.K)
        for f in ctl.filters:
            f.F, f.Bu, f.Q = nudge(f.F), nudge(f.Bu), nudge(f.Q)
        c, _ = compare_rig(rec, replay_rig(rec, ctl))
        assert c["transfer_flag_mismatches"] == 0
        assert not c["identical"]          # the nudge is seen
        for k, d in c["max_abs_difference"].items():
            assert d <= CROSS_HOST_TOL[k] / 1000, (k, d)


def test_sigterm_closes_a_rig_record_and_it_replays_exactly(tmp_path):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "urbop", "sim", "--rig", "servo-4bar", "--duration", "100000",
                             "--record", str(tmp_path / "rec"), "--out", str(tmp_path / "out")],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    steps = tmp_path / "rec" / "steps.csv"
    end = time.monotonic() + 60
    while not (steps.exists() and steps.read_text().count("\n") > 300):
        assert proc.poll() is None and time.monotonic() < end, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "INTERRUPTED" in out
    rec = open_rig_record(tmp_path / "rec")          # closed: no --partial needed
    assert rec.meta["closed"] and not rec.meta["complete"] and rec.meta["end_reason"] == "terminated"
    assert rec.meta["steps"] == len(rec.steps) > 300
    c, _ = compare_rig(rec, replay_rig(rec, make_controller(rec)))
    assert c["identical"]


def _broken(tmp_path, fresh, how):
    d = tmp_path / "bad"
    shutil.copytree(fresh / "rec", d)
    how(d)
    return d


def _meta(d, **kw):
    m = json.loads((d / "meta.json").read_text())
    m.update(kw)
    (d / "meta.json").write_text(json.dumps(m))


@pytest.mark.parametrize("how, message", [
    (lambda d: (d / "rig.json").unlink(), "rig.json: missing"),
    (lambda d: (d / "rig.json").write_text('{"linkage": 1}'), "rig.json: missing key"),
    (lambda d: (d / "rig.json").write_text(json.dumps({**json.loads((d / "rig.json").read_text()), "warp": 9})),
     "unknown key 'warp'"),
    (lambda d: (d / "rig.json").write_text("{not json"), "rig.json: cannot be read as JSON"),
    (lambda d: (d / "steps.csv").unlink(), "steps.csv: missing"),
    (lambda d: (d / "steps.csv").write_text("frame,t_s\n0,0.0\n"), "lacks the column(s) found"),
    (lambda d: (d / "steps.csv").write_text((d / "steps.csv").read_text().replace("\n1,0.01,1,", "\n1,0.01,x,", 1)),
     "line 3: column 'found' holds 'x'"),
    (lambda d: _meta(d, version=99), "rig record version 99"),
    (lambda d: _meta(d, format="someone-elses-log"), "not a servo-4bar rig record (meta.json format 'someone-elses-log'"),
    (lambda d: _meta(d, closed=False), "closed = false"),
    (lambda d: _meta(d, run={}), "lacks the run's controller settings"),
])
def test_bad_rig_records_are_one_line(capsys, tmp_path, fresh, how, message):
    d = _broken(tmp_path, fresh, how)
    code, out, err = run_main(capsys, "replay", d, "--out", tmp_path / "o")
    assert code == 2, (out, err)
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o" / "summary.json").exists()


@pytest.mark.parametrize("flags, message", [
    (["--calibration", "c.toml"], "--calibration (the rig has no camera) does not apply"),
    (["--hsv", "h.toml"], "--hsv (the rig has no camera) does not apply"),
    (["--config", "c.toml"], "--config (the rig's settings are in the record) does not apply"),
    (["--mode", "servo"], "--mode (the arm's streaming) does not apply"),
    (["--no-dedupe"], "--no-dedupe is for plain videos"),
    (["--controller", "lqr", "--poles", "-1,-2"], "--poles sets the poles of the place controller"),
    (["--controller", "place", "--kp", "1"], "--kp set PID gains"),
])
def test_flags_that_mean_nothing_for_a_rig_record_are_refused(capsys, tmp_path, fresh, flags, message):
    code, out, err = run_main(capsys, "replay", fresh / "rec", *flags, "--out", tmp_path / "o")
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_a_record_whose_run_died_replays_with_partial(capsys, tmp_path, fresh):
    def die(d):
        _meta(d, closed=False)
        text = (d / "steps.csv").read_text()
        (d / "steps.csv").write_text(text[:-20])          # the last row cut by the crash
    d = _broken(tmp_path, fresh, die)
    code, out, err = run_main(capsys, "replay", d, "--partial", "--compare", "--no-plots", "--out", tmp_path / "o")
    assert code == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["frames"] == 699 and s["compare"]["identical"]
    assert "partial: " in out and "closed = false" in out and "cut by the crash" in out
    code, out, err = run_main(capsys, "replay", d, "--max-frames", "0", "--out", tmp_path / "z", "--partial")
    assert code == 2 and "nothing to replay" in err and len(err.strip().splitlines()) == 1


def test_a_rig_record_replays_through_another_controller(capsys, tmp_path, fresh):
    code, out, err = run_main(capsys, "replay", fresh / "rec", "--kp", "2.0", "--compare", "--no-plots",
                              "--out", tmp_path / "o")
    assert code == 0, err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["settings"]["controller"]["type"] == "pid"
    assert s["settings"]["controller"]["gains"]["kp_rad_per_m"] == 2.0
    assert s["settings"]["changed"] == ["kp = 2.0", "controller pid"]
    # Same inputs, so the same estimates; other commands.
    c = s["compare"]
    assert c["max_abs_difference"]["est_x_m"] == 0.0 and c["max_abs_difference"]["cmd_tilt_x_rad"] > 1e-3


def test_sim_rig_record_refuses_a_video_codec_and_a_used_folder(cli, tmp_path):
    p = cli("sim", "--rig", "servo-4bar", "--record", str(tmp_path / "r"), "--record-video", "ffv1",
            "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "--record-video (a rig record has no video" in p.stderr
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    p = cli("sim", "--rig", "servo-4bar", "--record", str(tmp_path / "full"), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "is not empty" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "summary.json").exists()
