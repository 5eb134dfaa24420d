import json

import pytest


def summary(cli, tmp_path, *args):
    out = tmp_path / f"run{len(list(tmp_path.iterdir()))}"   # a new folder per run: earlier results are refused
    p = cli("sim", "--no-render", "--seed", "1", "--duration", "4", "--out", str(out), *args)
    assert p.returncode == 0, p.stderr
    return json.loads((out / "summary.json").read_text()), p.stdout


def test_cli_lqr_names_the_controller_and_its_gains_in_si(cli, tmp_path):
    s, stdout = summary(cli, tmp_path, "--controller", "lqr")
    c = s["controller"]
    assert c["type"] == "lqr" and s["settled"]
    assert set(c["gains"]) == {"kx_rad_per_m", "kv_rad_s_per_m", "ku1"}
    assert c["model"]["mode"] == "move" and c["model"]["dt_s"] == pytest.approx(1 / 3)
    assert c["estimator"]["meas_sigma_m"] == 0.001
    assert "gains (SI): kx_rad_per_m" in stdout


def test_cli_mpc_streamed_names_its_plan(cli, tmp_path):
    s, stdout = summary(cli, tmp_path, "--controller", "mpc", "--mode", "servo", "--rate-hz", "30")
    c = s["controller"]
    assert c["type"] == "mpc" and s["settled"]
    assert c["weights"] == {"q_pos_per_m2": 1500.0, "q_vel_s2_per_m2": 20.0, "r_per_rad2": 2.0}
    assert c["model"]["dt_s"] == pytest.approx(1 / 30) and c["constrained_moves"] == 30
    assert "tilt at the end of each period" in c["plan"]


def test_cli_run_refuses_the_mpc_in_one_line(cli, tmp_path):
    for where in (["--sim"], ["--robot-ip", "127.0.0.1"]):
        p = cli("run", *where, "--controller", "mpc", "--mode", "servo", "--out", str(tmp_path / "o"))
        assert p.returncode == 2
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and "--controller mpc is for 'urbop sim' only" in lines[0], p.stderr
        assert not (tmp_path / "o").exists()


def test_cli_place_with_the_papers_poles_and_the_paper_pid_preset(cli, tmp_path):
    s, _ = summary(cli, tmp_path, "--controller", "place", "--poles", "-1,-2")
    b = 3 / 5 * 9.81
    assert s["controller"]["poles_per_s"] == [-1.0, -2.0]
    assert s["controller"]["gains"] == pytest.approx({"kx_rad_per_m": 2 / b, "kv_rad_s_per_m": 3 / b})
    s, stdout = summary(cli, tmp_path, "--preset", "paper")
    assert s["controller"]["preset"] == "paper"
    assert s["controller"]["gains"]["kd_rad_s_per_m"] == pytest.approx(3.7 * 0.068)
    assert "(preset paper)" in stdout


@pytest.mark.parametrize("args, match", [
    (["--poles", "1,2"], "argument --poles: expected P1,P2 (two different negative numbers, 1/s)"),
    (["--poles", "-1,-1", "--controller", "place"], "argument --poles: expected P1,P2"),
    (["--poles", "-1,-2", "--controller", "pid"], "--poles sets the poles of the place controller; the controller is 'pid'"),
    (["--preset", "paper", "--kd", "0.3"], "--preset paper sets the PID gains; it cannot be combined with --kd"),
    (["--preset", "paper", "--controller", "lqr"], "--preset paper sets PID gains, but --controller lqr has none"),
    (["--controller", "mpcc"], "argument --controller: invalid choice: 'mpcc'"),
    (["--controller", "mpc"], "'control.controller' = 'mpc' plans the streamed arm: it needs 'actuator.mode' = 'servo'"),
])
def test_cli_bad_control_flags_are_one_line(cli, tmp_path, args, match):
    p = cli("sim", "--no-render", "--duration", "1", "--out", str(tmp_path / "o"), *args)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0], p.stderr
