"""The controller interface: a conformance check run against every controller, the factory, and
each controller settling in the (non-rendered) closed loop."""

import json
import math

import numpy as np
import pytest

from urbop.config import load_config
from urbop.control.controller import ControlOutput, Measurement, make_controller
from urbop.control.pid import PAPER_GAINS, PAPER_UNIT_SI
from urbop.control.statefb import ConstrainedLqr, lqr_design, arm_model, servo_gap_for, servo_step
from urbop.control.actuation import ActuatorTiming
from urbop.errors import ConfigError
from urbop.sim.closedloop import simulate

REALISTIC = {"sim.render": False, "sim.measurement_noise_px": 0.0, "sim.measurement_noise_m": 0.001,
             "camera.latency_s": 1 / 30, "ball.stiction_mps2": 0.03}
SERVO_30 = {"actuator.mode": "servo", "actuator.servo_rate_hz": 30.0}


@pytest.mark.parametrize("name", ["pid", "place", "lqr"])
@pytest.mark.parametrize("mode", [{}, SERVO_30])
def test_every_controller_conforms_to_the_interface(name, mode):
    cfg = load_config(overrides={"control.controller": name, **mode})
    ctrl = make_controller(cfg)
    assert ctrl.name == name
    max_tilt = math.radians(cfg.limits.max_tilt_deg)
    outs = []
    for k in range(40):
        t = k / 30
        xy = None if k in (7, 8) else (0.09 - 0.001 * k, -0.05)   # far off-centre; two misses
        out = ctrl.update(Measurement(t, xy, (0.0, 0.0), now_s=t + 1 / 30,
                                      next_pickup_s=(math.floor(t * 3) + 1) / 3))
        assert isinstance(out, ControlOutput)
        assert all(abs(a) <= max_tilt + 1e-12 for a in out.tilt_rad)
        outs.append(out)
    # Far out along +x and -y: the command tilts towards the centre (negative x, positive y).
    assert outs[5].tilt_rad[0] < 0 and outs[5].tilt_rad[1] > 0
    desc = ctrl.describe()
    json.dumps(desc)                                   # goes into summary.json as it is
    assert desc["type"] == name
    assert desc["gains"] and all(isinstance(v, float) for v in desc["gains"].values())
    assert all(k.endswith(("_per_m", "_per_m_s", "_s_per_m")) or k.startswith(("ku", "ktilt"))
               for k in desc["gains"])            # named with their SI units
    ctrl.reset()
    first = ctrl.update(Measurement(0.0, (0.0, 0.0)))
    assert all(abs(a) < 1e-3 for a in first.tilt_rad)


def test_mpc_conforms_to_the_interface_streamed_and_is_refused_in_move_mode():
    cfg = load_config(overrides={"control.controller": "mpc", **SERVO_30})
    ctrl = make_controller(cfg)
    assert ctrl.name == "mpc"
    max_tilt = math.radians(cfg.limits.max_tilt_deg)
    outs = [ctrl.update(Measurement(k / 30, (0.09 - 0.001 * k, -0.05), (0.0, 0.0), now_s=(k + 1) / 30,
                                    next_pickup_s=(k + 1) / 30)) for k in range(20)]
    assert all(abs(a) <= max_tilt + 1e-12 for o in outs for a in o.tilt_rad)
    assert outs[5].tilt_rad[0] < 0 and outs[5].tilt_rad[1] > 0
    json.dumps(ctrl.describe())
    with pytest.raises(ConfigError, match="'mpc' plans the streamed arm"):
        load_config(overrides={"control.controller": "mpc"})


@pytest.mark.parametrize("step_deg", [0.01, 0.3, 0.8, 1.5, 3.0])
def test_servo_gap_moves_the_twins_sent_target_by_the_planned_step(step_deg):
    """servo_gap_for inverts the live path's servo arm as the twin has it: the streamer's
    envelope slews the sent target towards the request and stops there, so the request is the
    step itself (up to what the slew's rate reaches in the period); the plate then arrives
    there the arm's lag later, without overshoot."""
    from urbop.control.actuation import servo_arm_lag_s, servo_slew_rate_rad_s
    from urbop.sim.actuator import TiltActuator

    cfg = load_config(overrides=SERVO_30)
    T = 1 / 30
    rate = servo_slew_rate_rad_s(cfg.actuator, cfg.limits)
    step = math.radians(step_deg)
    gap = servo_gap_for(step, T, rate)
    assert servo_step(gap, T, rate) == pytest.approx(min(step, rate * T), rel=1e-12)
    dt = 5e-4
    act = TiltActuator(cfg.actuator, cfg.limits, dt, robot=cfg.robot)
    act.command((gap, 0.0))
    sent, plate = [], []
    for i in range(round(0.4 / dt)):
        act.step(i)
        sent.append(act.sent_tilt[0])
        plate.append(act.tilt[0])
    n_T = round(T / dt)
    lag = servo_arm_lag_s(cfg.actuator, cfg.robot)
    if step_deg <= 1.5:
        # Within what the slew reaches from rest in one period (rate and acceleration limits).
        assert sent[n_T - 1] == pytest.approx(step, rel=1e-9)
        assert plate[round((T + lag + 0.03) / dt)] == pytest.approx(step, rel=0.02, abs=1e-5)
    else:
        assert sent[n_T - 1] < step                      # the period's reach: the rest follows
    assert max(sent) == pytest.approx(gap, rel=1e-9)     # never past the request ...
    assert max(plate) <= gap + 1e-9                      # ... nor the plate


def test_model_based_controllers_level_the_plate_when_the_ball_is_lost():
    ctrl = make_controller(load_config(overrides={"control.controller": "lqr", "control.lost_timeout_s": 0.3}))
    out = None
    for k in range(10):
        out = ctrl.update(Measurement(k / 30, (0.05, 0.0), now_s=k / 30 + 0.033))
    assert out.tilt_rad[0] < -0.01
    for k in range(10, 25):
        out = ctrl.update(Measurement(k / 30, None, now_s=k / 30 + 0.033))
    assert out.tilt_rad == (0.0, 0.0) and math.isnan(out.est_xy_m[0])


def test_factory_gains_in_si_and_the_paper_preset():
    d = make_controller(load_config(overrides={"control.controller": "pid", "control.pid_preset": "paper"})).describe()
    assert d["preset"] == "paper" and d["paper_unit_si"] == PAPER_UNIT_SI == 0.068
    assert d["gains"] == pytest.approx({"kp_rad_per_m": 1.4 * 0.068, "ki_rad_per_m_s": 0.13 * 0.068,
                                        "kd_rad_s_per_m": 3.7 * 0.068})
    assert PAPER_GAINS.kp == pytest.approx(0.0952)
    place = make_controller(load_config(overrides={"control.controller": "place",
                                                   "control.place_poles_per_s": [-1.0, -2.0]})).describe()
    b = 3 / 5 * 9.81
    assert place["gains"] == pytest.approx({"kx_rad_per_m": 2 / b, "kv_rad_s_per_m": 3 / b})
    lqr = make_controller(load_config(overrides={"control.controller": "lqr"})).describe()
    assert set(lqr["gains"]) == {"kx_rad_per_m", "kv_rad_s_per_m", "ku1"}
    assert all(math.hypot(*p) < 1 for p in lqr["closed_loop_poles_z"])
    with pytest.raises(ConfigError, match="pid_preset.*needs 'control.controller' = 'pid', not 'lqr'"):
        load_config(overrides={"control.pid_preset": "paper", "control.controller": "lqr"})
    with pytest.raises(ConfigError, match="two different negative numbers"):
        load_config(overrides={"control.controller": "place", "control.place_poles_per_s": [-1.0, 0.5]})


def test_constrained_lqr_equals_lqr_inside_the_limits_and_respects_them_outside():
    cfg = load_config()
    timing = ActuatorTiming.from_config(cfg.actuator, cfg.limits)
    design = lqr_design(arm_model(3 / 5 * 9.81, timing), 300.0, 3.0, 1.0)
    c = ConstrainedLqr.build(design, 3, timing)
    lim = math.radians(7.0)
    small = np.array([0.005, -0.01, 0.002])
    assert c.first_move(small, -lim, lim) == pytest.approx(-float(design.K @ small), rel=1e-6)
    big = np.array([0.08, 0.0, 0.0])
    u = c.solve(big, -lim, lim)
    assert np.all(np.abs(u) <= lim + 1e-9) and u[0] == pytest.approx(-lim)
    # Servo mode at 30 Hz: the planned targets never ask the arm to turn faster than it can.
    cfg30 = load_config(overrides=SERVO_30)
    t30 = ActuatorTiming.from_config(cfg30.actuator, cfg30.limits)
    d30 = lqr_design(arm_model(3 / 5 * 9.81, t30), 300.0, 3.0, 1.0)
    c30 = ConstrainedLqr.build(d30, 30, t30)
    z0 = np.array([0.08, 0.0, 0.0, 0.0])
    u = c30.solve(z0, -lim, lim)
    A, B = d30.model.A, d30.model.B
    z = z0.copy()
    rho = t30.max_rate_rad_s * t30.lookahead_s
    for ui in u:
        assert abs(ui - z[2]) <= rho + 1e-9
        z = A @ z + B[:, 0] * ui


def settle(overrides, phase=0.1, start=(80.0, 0.0), seed=1, duration=5.0):
    cfg = load_config(overrides={**REALISTIC, **overrides, "sim.start_mm": list(start), "sim.seed": seed,
                                 "sim.duration_s": duration})
    return simulate(cfg, actuator_phase_s=phase)


# The arm picks up a new target every 1/3 s (or 1/30 s streamed); where in that period the ball
# is released changes the settling time by up to a factor of two (PID: 1.97-4.33 s). So every
# closed-loop check runs over PHASES phases spread evenly over one pick-up period and bounds the
# median and the worst, each with a stated margin over what was measured (comments: measured
# median / worst over the same phases).
PHASES = 6


def over_phases(overrides, period_s=1 / 3, **kw) -> list:
    return [settle(overrides, phase=k * period_s / PHASES, **kw) for k in range(PHASES)]


@pytest.mark.parametrize("name, median_s, worst_s", [
    ("pid", 2.6, 5.0),       # measured 2.18 / 4.33 s
    ("place", 1.9, 2.2),     # 1.63 / 1.77 s
    ("lqr", 1.1, 1.3),       # 0.95 / 1.10 s
])
def test_each_controller_settles_from_8cm_at_3hz_with_realistic_effects(name, median_s, worst_s):
    runs = over_phases({"control.controller": name})
    for r in runs:
        m = r.metrics
        assert not r.fell_off and m.settled
        d = np.hypot(r.column("ball_x_m"), r.column("ball_y_m"))
        assert d[r.column("t_s") >= m.settling_time_1cm_s].max() <= 0.01
    t = [r.metrics.settling_time_1cm_s for r in runs]
    assert np.median(t) <= median_s and max(t) <= worst_s, t


def test_lqr_streamed_at_30hz_settles_faster_than_at_3hz():
    r3 = over_phases({"control.controller": "lqr"}, start=(56.6, 56.6))
    r30 = over_phases({"control.controller": "lqr", **SERVO_30}, period_s=1 / 30, start=(56.6, 56.6))
    t5 = [r.metrics.settling_time_5mm_s for r in r30]
    # measured 0.97 / 1.00 s on the twin's live-path servo arm (issue 14: the streamer's slew and
    # the arm's servo filter; 0.77 / 0.80 s on the first-order lag it had before, which the
    # live path does not do: tests/test_servo_twin.py)
    assert np.median(t5) <= 1.0 and max(t5) <= 1.05, t5
    ss = [r.metrics.steady_state_error_mean_m for r in r30]
    assert np.median(ss) <= 0.6e-3 and max(ss) <= 0.7e-3, ss          # 0.46 / 0.52 mm
    t1_30 = [r.metrics.settling_time_1cm_s for r in r30]              # 0.68 / 0.70 s
    t1_3 = [r.metrics.settling_time_1cm_s for r in r3]                # 0.90 / 1.20 s
    assert np.median(t1_30) < np.median(t1_3) and max(t1_30) < max(t1_3)


def test_mpc_streamed_at_30hz_settles_sooner_than_the_lqr():
    """Streamed at 30 Hz from 8 cm along x the mpc settles a frame or more before the lqr, on
    the twin's live-path servo arm (the streamer's slew, then the arm's servo)."""
    rm = over_phases({"control.controller": "mpc", **SERVO_30}, period_s=1 / 30)
    rl = over_phases({"control.controller": "lqr", **SERVO_30}, period_s=1 / 30)
    assert all(not r.fell_off and r.metrics.settled for r in rm)
    # measured 0.733 / 0.767 s (mpc) and 0.833 / 0.867 s (lqr) on the twin's live-path servo arm;
    # 0.667 / 0.667 and 0.733 / 0.767 s on the first-order lag it had before issue 14's change
    tm = [r.metrics.settling_time_1cm_s for r in rm]
    tl = [r.metrics.settling_time_1cm_s for r in rl]
    assert np.median(tm) <= 0.75 and max(tm) <= 0.8 and np.median(tm) < np.median(tl) - 0.05, (tm, tl)
    t5 = [r.metrics.settling_time_5mm_s for r in rm]
    assert np.median(t5) <= 0.85, t5                                   # 0.73 s
    ss = [r.metrics.steady_state_error_mean_m for r in rm]
    # 0.61-0.95 mm with the learned bias and gain (issue 14: a plate not level, a solid ball);
    # 0.30-1.22 mm without them
    assert np.median(ss) <= 1.0e-3, ss


def test_lqr_holds_a_kick_from_the_centre():
    runs = over_phases({"control.controller": "lqr", "sim.start_velocity_mm_s": [150.0, 0.0]}, start=(0.0, 0.0),
                       duration=3.0)
    for r in runs:
        assert not r.fell_off
        d = np.hypot(r.column("ball_x_m"), r.column("ball_y_m"))
        assert d.max() > 0.03                                   # it went well out (53-91 mm) ...
        assert d[r.column("t_s") >= 1.5].max() <= 0.01          # ... and was back within 1.5 s (worst 7 mm)


def test_bias_estimation_takes_up_a_level_error():
    over = {"control.controller": "lqr", "sim.level_error_deg": [0.5, -0.3]}
    plain = [r.metrics.steady_state_error_mean_m
             for r in over_phases({**over, "control.kf_bias": False, "control.kf_gain": False})]
    with_bias = [r.metrics.steady_state_error_mean_m for r in over_phases(over)]     # the defaults: on
    assert min(plain) > 10e-3, plain                                    # measured 17.0-18.2 mm
    # measured 2.18 / 3.33 mm with the constant learned bias, gain and latency bank of the defaults
    # (1.74 / 2.75 mm with a wandering bias alone, 1.23 / 1.80 mm before the friction fade-in);
    # 5-15x better than without the bias state either way
    assert np.median(with_bias) <= 2.5e-3 and max(with_bias) <= 3.5e-3, with_bias


def test_lqr_tracks_a_circle():
    runs = over_phases({"control.controller": "lqr", "control.setpoint": "circle", "control.path_radius_mm": 30.0,
                        "control.path_period_s": 6.0}, start=(30.0, 0.0), duration=8.0)
    rms = []
    for r in runs:
        assert not r.fell_off
        err = np.hypot(r.column("ball_x_m") - r.column("setpoint_x_m"), r.column("ball_y_m") - r.column("setpoint_y_m"))
        rms.append(float(np.sqrt(np.mean(err[r.column("t_s") > 2.0] ** 2))))
        radius = np.hypot(r.column("setpoint_x_m"), r.column("setpoint_y_m"))
        assert radius == pytest.approx(0.03)
    assert np.median(rms) <= 4e-3 and max(rms) <= 5e-3, rms             # measured 2.86 / 2.96 mm


def test_lqr_breaks_free_a_ball_held_by_more_friction_than_modelled():
    # The twin's rolling resistance is 3x the model's (benchmarks/robustness.py's base world,
    # its first phase and seed): the linear loop alone leaves the ball at rest about 5 mm short
    # (it needs 0.06 m/s^2 of drive to move); the tilt learned while it sits there frees it.
    # The mechanism alone, with the filter that does not learn a bias, a gain or the latency:
    # with them (the defaults) this phase does not hold 5 mm (benchmarks/robustness.py's cell
    # "friction 0.006 g" holds it in 62-88 % of its phases).
    o = {"control.kf_bias": False, "control.kf_gain": False, "control.kf_latency_bank_s": [],
         "sim.render": False, "sim.measurement_noise_px": 0.0, "sim.measurement_noise_m": 0.001,
         "camera.latency_s": 1.0 / 30.0, "ball.rolling_resistance": 0.002, "ball.stiction_mps2": 0.03,
         "sim.start_mm": [80.0, 0.0], "sim.duration_s": 5.0, "sim.seed": 1,
         "control.controller": "lqr", "mismatch.rolling_resistance": 0.006}
    held = simulate(load_config(overrides=o), actuator_phase_s=0.0)
    stuck = simulate(load_config(overrides={**o, "control.stuck_integral_rad_per_m_s": 0.0}), actuator_phase_s=0.0)
    assert held.metrics.settling_time_5mm_s is not None
    assert stuck.metrics.steady_state_error_mean_m > held.metrics.steady_state_error_mean_m + 0.001
