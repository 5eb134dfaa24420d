"""The batch twin against the per-trial closed-loop simulator: same trajectories."""

import numpy as np
import pytest

from urbop.config import load_config
from urbop.experiments.batch import MeasurementTable, TrialSpec, measurement_table, run_batch, trial_config
from urbop.sim.camera import synthetic_calibration
from urbop.sim.closedloop import simulate

TOL_M = 1e-5   # 0.01 mm over the whole run (measured: below 1 um)


def _compare(cfg, specs):
    traces = run_batch(specs)
    for spec, tr in zip(specs, traces):
        r = simulate(trial_config(spec.cfg, spec), actuator_phase_s=spec.phase_s)
        x, y = r.column("ball_x_m"), r.column("ball_y_m")
        assert len(x) == len(tr.x_m)
        assert np.allclose(r.column("t_s"), tr.t_s)
        assert np.abs(x - tr.x_m).max() < TOL_M and np.abs(y - tr.y_m).max() < TOL_M
        assert (r.fell_off_at_s is None) == (tr.fell_off_at_s is None)
        if r.fell_off_at_s is not None:
            assert tr.fell_off_at_s == pytest.approx(r.fell_off_at_s)
    return traces


def test_batch_pid_matches_the_per_trial_simulator_over_starts_seeds_phases_and_gains():
    cfg = load_config(None, {"sim.render": False, "sim.duration_s": 5.0, "control.controller": "pid",
                             "control.pid_preset": "paper"})
    import dataclasses
    strong = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, pid_preset="none",
                                 kp_rad_per_m=0.3, ki_rad_per_m_s=0.05, kd_rad_s_per_m=0.25))
    specs = [TrialSpec(cfg, (0.08, 0.0), 0, 0.0), TrialSpec(cfg, (-0.08, 0.05), 1, 0.13),
             TrialSpec(strong, (0.08, -0.05), 2, 0.25), TrialSpec(strong, (-0.07, -0.05), 3, 0.31)]
    traces = _compare(cfg, specs)
    assert not any(t.fell_off for t in traces)


def test_batch_pid_ball_that_falls_off_ends_at_the_same_time():
    cfg = load_config(None, {"sim.render": False, "sim.duration_s": 4.0, "control.controller": "pid",
                             "control.kp_rad_per_m": 0.0, "control.ki_rad_per_m_s": 0.0,
                             "control.kd_rad_s_per_m": 0.0, "sim.level_error_deg": [1.0, 0.0]})
    traces = _compare(cfg, [TrialSpec(cfg, (0.05, 0.0), 0, 0.1), TrialSpec(cfg, (0.0, 0.0), 1, 0.2)])
    assert all(t.fell_off for t in traces)


@pytest.mark.slow
def test_batch_lqr_matches_the_per_trial_simulator():
    cfg = load_config(None, {"sim.render": False, "sim.duration_s": 4.0, "control.controller": "lqr"})
    _compare(cfg, [TrialSpec(cfg, (0.08, 0.0), 0, 0.0), TrialSpec(cfg, (-0.08, 0.05), 5, 0.2)])


def test_measurement_table_reproduces_the_calibration_round_trip():
    cfg = load_config(None, {"sim.render": False})
    cal = synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
    table = measurement_table(cfg)
    rng = np.random.default_rng(4)
    for x, y in rng.uniform((-0.1, -0.065), (0.1, 0.065), size=(6, 2)):
        nu, nv = rng.normal(0, 2.0, 2)
        u, v, _ = cal.to_pixel(x, y)
        exact = cal.to_plate(u + nu, v + nv)
        mx, my = table.measure(np.array([x]), np.array([y]), np.array([nu]), np.array([nv]))
        assert abs(mx[0] - exact[0]) < 2e-6 and abs(my[0] - exact[1]) < 2e-6
    assert isinstance(table, MeasurementTable)


def test_batch_per_trial_world_parameters_match_a_simulator_configured_with_them():
    """The truth fields of TrialSpec (what a [mismatch] section maps onto) do in the batch
    what the same values in the simulator's configuration do (PID: the controller does not
    use them, so the configured simulator is the reference)."""
    import dataclasses

    cfg = load_config(None, {"sim.render": False, "sim.duration_s": 4.0, "control.controller": "pid",
                             "control.pid_preset": "paper"})
    world = dict(k=5 / 7, rolling_resistance=0.004, level_error_rad=(0.004, -0.002),
                 camera_latency_s=0.08, arm_latency_s=0.05, noise_px=1.0)
    nominal = TrialSpec(cfg, (0.07, -0.03), 3, 0.1)
    varied = TrialSpec(cfg, (0.07, -0.03), 3, 0.1, **world)
    got = run_batch([nominal, varied])
    ref_cfg = dataclasses.replace(
        cfg, ball=dataclasses.replace(cfg.ball, inertia="solid", rolling_resistance=0.004),
        camera=dataclasses.replace(cfg.camera, latency_s=0.08),
        actuator=dataclasses.replace(cfg.actuator, latency_s=0.05),
        sim=dataclasses.replace(cfg.sim, level_error_deg=(float(np.degrees(0.004)), float(np.degrees(-0.002))),
                                measurement_noise_px=1.0))
    r = simulate(trial_config(ref_cfg, varied), actuator_phase_s=varied.phase_s)
    x, y = r.column("ball_x_m"), r.column("ball_y_m")
    assert len(x) == len(got[1].x_m)
    assert np.abs(x - got[1].x_m).max() < TOL_M and np.abs(y - got[1].y_m).max() < TOL_M
    assert np.abs(got[0].x_m[-20:] - got[1].x_m[-20:]).max() > 1e-3    # and the world did change the run


MISMATCH = {"mismatch.camera_latency_s": 0.08, "mismatch.arm_latency_s": 0.05, "mismatch.rolling_resistance": 0.004,
            "mismatch.ball_inertia": "solid", "mismatch.plate_level_error_deg": [0.3, -0.2],
            "mismatch.calibration_scale_error": 0.03, "mismatch.calibration_rotation_deg": 2.0,
            "mismatch.detector_noise_px": 1.5}


@pytest.mark.parametrize("controller", ["pid", pytest.param("lqr", marks=pytest.mark.slow)])
def test_batch_twin_under_every_mismatch_key_matches_the_per_trial_simulator(controller):
    """[mismatch] reaches the batch twin through TrialSpec.from_config (as the sweep builds its
    trials) and gives the per-trial simulator's trajectories, to TOL_M over the whole run: the
    controller keeps the nominal model (for the LQR the believed latency, hence the stamp error)."""
    over = {"sim.render": False, "sim.duration_s": 4.0, "control.controller": controller,
            "sim.measurement_noise_m": 0.0002}
    if controller == "pid":
        over["control.pid_preset"] = "paper"
    cfg = load_config(None, {**over, **MISMATCH})
    specs = [TrialSpec.from_config(cfg, (0.07, -0.03), 3, 0.1), TrialSpec.from_config(cfg, (-0.08, 0.045), 4, 0.2)]
    got = _compare(cfg, specs)
    nominal = run_batch([TrialSpec.from_config(load_config(None, over), (0.07, -0.03), 3, 0.1)])[0]
    # ... and the mismatch did change the run (over the whole run: with the arm's latency learned
    # the two end within 0.5 mm of each other)
    n = min(len(nominal.x_m), len(got[0].x_m))           # (a slower camera processes fewer frames)
    assert np.abs(nominal.x_m[:n] - got[0].x_m[:n]).max() > 1e-3


def test_a_mismatch_key_the_batch_twin_does_not_model_is_refused_in_one_line(monkeypatch):
    from urbop.errors import ConfigError
    from urbop.experiments import batch

    monkeypatch.setattr(batch, "BATCH_MISMATCH", tuple(k for k in batch.BATCH_MISMATCH if k != "detector_noise_px"))
    cfg = load_config(None, {"sim.render": False, "mismatch.detector_noise_px": 1.0})
    with pytest.raises(ConfigError, match=r"^\[mismatch\] detector_noise_px: the batch twin does not model it"):
        TrialSpec.from_config(cfg, (0.0, 0.0), 0)
    TrialSpec.from_config(load_config(None, {"sim.render": False}), (0.0, 0.0), 0)   # no mismatch: fine


def test_an_arm_latency_of_a_pick_up_period_runs_on_the_per_trial_simulator():
    from urbop.experiments.batch import supported

    assert supported(load_config(None, {"sim.render": False})) is None
    why = supported(load_config(None, {"sim.render": False, "mismatch.arm_latency_s": 0.4}))
    assert why and "per-trial simulator" in why
