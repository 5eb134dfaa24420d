"""[mismatch]: the twin's truth apart from the controller's model; the arm's phase from the seed."""

import json
import math

import pytest

from urbop.config import load_config
from urbop.errors import ConfigError
from urbop.sim.closedloop import simulate
from urbop.sim.truth import phase_from_seed, twin_truth

FAST = {"sim.render": False, "sim.duration_s": 2.0}


def test_defaults_are_no_mismatch():
    cfg = load_config()
    t = twin_truth(cfg)
    assert t.camera_latency_s == cfg.camera.latency_s and t.timestamp_error_s == 0.0
    assert t.arm_latency_s == cfg.actuator.latency_s
    assert t.k == cfg.ball.k and t.rolling_resistance == cfg.ball.rolling_resistance
    assert t.measured_xy(0.03, -0.02) == (0.03, -0.02)


def test_truth_resolves_every_key():
    cfg = load_config(overrides={"mismatch.camera_latency_s": 0.12, "mismatch.arm_latency_s": 0.07,
                                 "mismatch.rolling_resistance": 0.0, "mismatch.ball_inertia": "solid",
                                 "mismatch.plate_level_error_deg": [0.5, -1.0], "sim.level_error_deg": [0.25, 0.0],
                                 "mismatch.calibration_scale_error": 0.05, "mismatch.calibration_rotation_deg": 90.0 / 4,
                                 "mismatch.detector_noise_px": 2.0})
    t = twin_truth(cfg)
    assert t.camera_latency_s == 0.12 and t.timestamp_error_s == pytest.approx(0.12 - cfg.camera.latency_s)
    assert t.arm_latency_s == 0.07 and t.k == pytest.approx(5 / 7) and t.rolling_resistance == 0.0
    assert t.level_error_rad == pytest.approx((math.radians(0.75), math.radians(-1.0)))
    x, y = t.measured_xy(0.04, 0.0)
    assert math.hypot(x, y) == pytest.approx(0.042) and math.atan2(y, x) == pytest.approx(math.pi / 8)
    # The controller's model is untouched.
    assert cfg.camera.latency_s == pytest.approx(0.0333) and cfg.ball.k == pytest.approx(0.6)


def test_bad_mismatch_is_one_named_error(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text('[mismatch]\nball_inertia = "marble"\n')
    with pytest.raises(ConfigError, match=r"mismatch.ball_inertia.*'shell', 'solid'"):
        load_config(f)
    f.write_text('[mismatch]\nfriction = 0.1\n')
    with pytest.raises(ConfigError, match=r"unknown key 'mismatch.friction'"):
        load_config(f)


def test_sim_honours_mismatch_and_model_stays_nominal():
    base = simulate(load_config(overrides=FAST), actuator_phase_s=0.1)
    # A camera latency the model does not know, and a level error: the trajectory differs and
    # the run reports the truth it ran with; the controller's description does not change.
    r = simulate(load_config(overrides={**FAST, "mismatch.camera_latency_s": 0.1,
                                        "mismatch.plate_level_error_deg": [1.0, 0.0]}), actuator_phase_s=0.1)
    assert r.truth.camera_latency_s == 0.1 and r.truth.level_error_rad[0] == pytest.approx(math.radians(1.0))
    assert r.controller["gains"] == base.controller["gains"]
    assert r.controller["actuator"] == base.controller["actuator"]
    # The first detection arrives after the true latency.
    assert len(r.rows) < len(base.rows)
    assert r.column("ball_x_m")[-1] != pytest.approx(base.column("ball_x_m")[-1], abs=1e-4)
    # A calibration 10 % long reads every position 10 % long.
    c = simulate(load_config(overrides={**FAST, "sim.measurement_noise_px": 0.0, "mismatch.calibration_scale_error": 0.1}),
                 actuator_phase_s=0.1)
    first = c.rows[0]
    assert first["est_x_m"] == pytest.approx(1.1 * first["ball_x_m"], rel=1e-3)


def test_phase_is_drawn_from_the_seed_and_recorded():
    phases = {phase_from_seed(s, 1 / 3) for s in range(20)}
    assert len(phases) == 20 and all(0 <= p < 1 / 3 for p in phases)
    a = simulate(load_config(overrides={**FAST, "sim.seed": 1}))
    b = simulate(load_config(overrides={**FAST, "sim.seed": 2}))
    assert a.actuator_phase_s == phase_from_seed(1, 1 / 3) and b.actuator_phase_s == phase_from_seed(2, 1 / 3)
    assert a.actuator_phase_s != b.actuator_phase_s


def test_cli_phase_and_mismatch_in_summary(cli, tmp_path):
    conf = tmp_path / "m.toml"
    conf.write_text("[mismatch]\nrolling_resistance = 0.0\n")
    out = tmp_path / "run"
    p = cli("sim", "--no-render", "--duration", "1", "--phase", "0.25", "--config", str(conf), "--out", str(out))
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["rates"]["actuator_phase_s"] == 0.25
    assert s["mismatch"]["config"]["rolling_resistance"] == 0.0 and s["mismatch"]["truth"]["rolling_resistance"] == 0.0
    assert "rolling_resistance = 0.0" in p.stdout
    p = cli("sim", "--no-render", "--phase", "0.5", "--out", str(tmp_path / "x"))
    assert p.returncode != 0 and "--phase 0.5" in p.stderr and "0 <= S < 0.333333" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "x").exists()


def test_run_refuses_mismatch_it_cannot_apply(cli, tmp_path):
    conf = tmp_path / "m.toml"
    conf.write_text("[mismatch]\ncamera_latency_s = 0.1\n")
    p = cli("run", "--sim", "--config", str(conf), "--out", str(tmp_path / "o"))
    assert p.returncode != 0 and "camera_latency_s" in p.stderr and "urbop sim" in p.stderr
    assert "Traceback" not in p.stderr
    p = cli("run", "--robot-ip", "127.0.0.1", "--config", str(conf), "--out", str(tmp_path / "o2"))
    assert p.returncode != 0 and "[mismatch] describes the simulated twin" in p.stderr


# The robustness benchmark's base world (benchmarks/robustness.py), 3 Hz moves of 0.3 s.
ROBUST_BASE = {"sim.render": False, "sim.measurement_noise_px": 0.0, "sim.measurement_noise_m": 0.001,
               "camera.latency_s": 1.0 / 30.0, "ball.rolling_resistance": 0.002, "ball.stiction_mps2": 0.03,
               "sim.start_mm": [80.0, 0.0], "sim.duration_s": 5.0}


def test_a_ball_at_rest_is_not_flung_by_the_first_frames_noise():
    """6 px of extra detector noise (the filter still believes 1 mm), the first pick-up between
    the second and third frame: with a new track's velocity prior of 0.5 m/s the first move
    tilted the plate 7 deg sideways and the ball fell off (issue 14's robustness matrix); with
    0.05 m/s the sideways excursion stays under 40 mm and the ball settles."""
    cfg = load_config(overrides={**ROBUST_BASE, "mismatch.detector_noise_px": 6.0, "sim.seed": 3})
    r = simulate(cfg, actuator_phase_s=(1 / 3) / 4)
    assert not r.fell_off
    assert r.metrics.settling_time_1cm_s is not None and r.metrics.settling_time_1cm_s <= 2.0, r.metrics
    y = [abs(row["ball_y_m"]) for row in r.rows]
    assert max(y) < 0.05, max(y)                          # measured 38 mm (prior 0.5 m/s: off the plate)
    old = simulate(load_config(overrides={**ROBUST_BASE, "mismatch.detector_noise_px": 6.0, "sim.seed": 3,
                                          "control.kf_init_speed_sigma_mps": 0.5}), actuator_phase_s=(1 / 3) / 4)
    assert old.fell_off                                   # the case this guards


def test_lqr_holds_the_5mm_band_with_an_unknown_camera_latency_of_100ms():
    """The model believes one frame (33 ms); the twin's camera delivers 100 ms after capture."""
    # 8 s: with the latency bank the ball is within 1 cm in 1.37-2.00 s, but one phase of the four
    # is outside the 5 mm band at the end of a 5 s run (inside it for good from 5.0 s)
    runs = [simulate(load_config(overrides={**ROBUST_BASE, "mismatch.camera_latency_s": 0.1, "sim.seed": k + 1,
                                            "sim.duration_s": 8.0}),
                     actuator_phase_s=k * (1 / 3) / 4) for k in range(4)]
    t5 = [r.metrics.settling_time_5mm_s for r in runs]
    assert all(not r.fell_off for r in runs) and all(t is not None for t in t5), t5   # measured 2.1-5.0 s


def test_the_latency_bank_finds_an_unknown_camera_latency_and_settles_sooner():
    """The model believes one frame (33 ms); the twin's camera delivers 100 ms after capture.
    The filter that assumes 67 ms more is the one the controller ends up using, and the ball
    settles to 1 cm within 2 s (issue 14); with the configured latency only it takes longer."""
    def runs(extra):
        return [simulate(load_config(overrides={**ROBUST_BASE, "mismatch.camera_latency_s": 0.1, "sim.seed": k + 1,
                                                "control.controller": "lqr", **extra}),
                         actuator_phase_s=k * (1 / 3) / 4) for k in range(4)]
    banked = runs({})
    chosen = [r.controller["estimator"]["learned"]["camera_latency_extra_s"] for r in banked]
    assert chosen == [0.067] * 4, chosen
    t1 = [r.metrics.settling_time_1cm_s for r in banked]
    assert all(t is not None and t <= 2.0 for t in t1), t1               # measured 1.37-2.00 s
    alone = [r.metrics.settling_time_1cm_s for r in runs({"control.kf_latency_bank_s": []})]
    assert all(a is None or a > b for a, b in zip(alone, t1)), (alone, t1)
    # On the nominal world (the latency it believes is the true one) the bank keeps that filter.
    nominal = simulate(load_config(overrides={**ROBUST_BASE, "sim.seed": 1, "control.controller": "lqr"}))
    assert nominal.controller["estimator"]["learned"]["camera_latency_extra_s"] == 0.0


def test_the_learned_gain_finds_a_solid_ball():
    """The model believes a thin shell (b = 3/5 g); the twin's ball is solid (5/7 g, 19 % more).
    With its prior (5 %, so that latency and noise cannot talk it far) the learned scale goes
    about half-way in 5 s (measured 1.087), enough to settle within 2 s; on a shell it stays at 1."""
    def run(extra):
        return simulate(load_config(overrides={**ROBUST_BASE, "sim.seed": 1, "control.controller": "lqr", **extra}))
    solid = run({"mismatch.ball_inertia": "solid"})
    assert 1.05 < solid.controller["estimator"]["learned"]["gain_scale"] < 1.25
    assert solid.metrics.settling_time_1cm_s is not None and solid.metrics.settling_time_1cm_s <= 2.0
    shell = run({})
    assert shell.controller["estimator"]["learned"]["gain_scale"] == pytest.approx(1.0, abs=0.03)


def test_a_ball_cycling_on_a_plate_with_less_friction_than_modelled_has_it_cut():
    """The model believes 0.002 g of rolling resistance; the twin's plate has none. The plan's
    expected braking and the compensation's negative damping kept the LQR's ball in a +-8 mm
    cycle, never in the 5 mm band (issue 14's matrix: 0 % held). Each swing across the set-point
    cuts the modelled friction (``friction_cycle_cut``); the ball then holds the band. With more
    friction than modelled (0.006 g) the ball stops short instead, and nothing is cut."""
    def runs(cell, extra=None):
        return [simulate(load_config(overrides={**ROBUST_BASE, **cell, "sim.seed": k + 1, "control.controller": "lqr",
                                                **(extra or {})}),
                         actuator_phase_s=k * (1 / 3) / 4) for k in range(4)]
    frictionless = {"mismatch.rolling_resistance": 0.0}
    cut = runs(frictionless)
    learned = [r.controller["estimator"]["learned"] for r in cut]
    assert all(x["friction_cuts"] >= 1 and x["friction_scale"] < 0.5 for x in learned), learned
    t5 = [r.metrics.settling_time_5mm_s for r in cut]
    assert all(t is not None for t in t5), t5                      # measured 2.8-3.7 s
    uncut = runs(frictionless, {"control.friction_cycle_cut": 1.0})
    # The cycle this guards against: three of the four never hold the band (the fourth enters it
    # in the run's last 0.4 s, 6 mm mean error); each cut run ends nearer the set-point than its twin.
    assert sum(r.metrics.settling_time_5mm_s is None for r in uncut) >= 3, [r.metrics.settling_time_5mm_s for r in uncut]
    assert all(c.metrics.steady_state_error_mean_m < u.metrics.steady_state_error_mean_m - 0.001
               for c, u in zip(cut, uncut)), [(c.metrics.steady_state_error_mean_m, u.metrics.steady_state_error_mean_m)
                                              for c, u in zip(cut, uncut)]
    assert all(r.controller["estimator"]["learned"]["friction_scale"] == 1.0 for r in uncut)
    stiff = runs({"mismatch.rolling_resistance": 0.006})
    assert [r.controller["estimator"]["learned"]["friction_cuts"] for r in stiff] == [0] * 4
    assert all(r.metrics.settling_time_5mm_s is not None for r in stiff)
