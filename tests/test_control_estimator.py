"""The Kalman filter and its prediction, against the sim's plant and arm model."""

import math

import numpy as np
import pytest

from urbop.config import load_config
from urbop.control.actuation import ActuatorTiming, command_knots, committed_knots
from urbop.control.estimator import BallEstimator, EstimatorConfig, TiltTimeline
from urbop.control.model import ball_gain
from urbop.sim import plant
from urbop.sim.actuator import TiltActuator

K = 3 / 5
B = ball_gain(K)


def scripted_run(targets_deg, seconds=2.0, rolling=0.002, level_error_rad=(0.0, 0.0), start=(0.06, -0.03, 0.0, 0.0),
                 k=K):
    """The sim's arm (3 Hz moves) and plant under a fixed target script; the truth every ms."""
    cfg = load_config()
    dt = 1e-3
    act = TiltActuator(cfg.actuator, cfg.limits, dt)
    p = plant.PlantParams(k=k, rolling_resistance=rolling, half_x_m=1.0, half_y_m=1.0)
    state = start
    truth = []
    n = round(seconds / dt)
    for i in range(n + 1):
        truth.append((i * dt, *state, act.tilt[0], act.tilt[1]))
        k = i // 333
        if i % 333 == 0 and k < len(targets_deg):
            act.command(tuple(math.radians(a) for a in targets_deg[k]))
        tx, ty = act.step(i)
        state = plant.step(state, tx + level_error_rad[0], ty + level_error_rad[1], dt, p,
                           act.rate[0], act.rate[1])
    return np.array(truth)


def timeline_from(truth, every=10):
    t = TiltTimeline()
    for row in truth[::every]:
        t.append(row[0], (row[5], row[6]))
    return t


SCRIPT = [(-5, 3), (4, -2), (1, 1), (-2, 0.5), (0, 0), (0.5, -0.5)]


def est_cfg(**kw):
    base = dict(b_mps2_per_rad=B, meas_sigma_m=1e-3, accel_sigma_mps2=0.03,
                rolling_decel_mps2=0.002 * 9.81, centrifugal_k=K)
    base.update(kw)
    return EstimatorConfig(**base)


def test_drive_integrals_are_exact_for_a_ramp():
    t = TiltTimeline()
    t.append(0.0, (0.0, 0.0))
    t.append(0.3, (0.1, -0.05))
    (dvx, dvy), (dpx, dpy) = t.drive_integrals(0.0, 0.5, 2.0, linear=True)
    # ramp over 0.3 s then hold 0.2 s, a = 2 * tilt
    v_ramp, x_ramp = 2 * 0.1 * 0.3 / 2, 2 * 0.1 * 0.3 ** 2 / 6
    assert dvx == pytest.approx(v_ramp + 2 * 0.1 * 0.2)
    assert dpx == pytest.approx(x_ramp + v_ramp * 0.2 + 2 * 0.1 * 0.2 ** 2 / 2)
    assert dvy == pytest.approx(-dvx / 2) and dpy == pytest.approx(-dpx / 2)


def test_prediction_through_the_planned_tilt_matches_the_plant():
    truth = scripted_run(SCRIPT, seconds=1.8)
    tl = timeline_from(truth)
    est = BallEstimator(est_cfg())
    # Noise-free detections at 30 Hz up to t = 0.6 s, then predict 0.5 s ahead through two moves.
    for row in truth[:601:33]:
        est.update(row[0], (row[1], row[2]), tl)
    for horizon in (0.1, 0.3, 0.5):
        t_pred = est.t_s + horizon
        i = round(t_pred * 1000)
        pred = est.predict(t_pred, tl)
        assert pred.pos_m == pytest.approx((truth[i, 1], truth[i, 2]), abs=2e-4), horizon
        assert pred.vel_mps == pytest.approx((truth[i, 3], truth[i, 4]), abs=1.5e-3), horizon
    i0, i1 = round(est.t_s * 1000), round((est.t_s + 0.5) * 1000)
    assert math.hypot(truth[i1, 1] - truth[i0, 1], truth[i1, 2] - truth[i0, 2]) > 0.025   # it went far


def test_without_the_models_of_friction_and_rotation_the_prediction_is_worse():
    truth = scripted_run(SCRIPT, seconds=1.8)
    tl = timeline_from(truth)
    errs = []
    for cfg in (est_cfg(), est_cfg(rolling_decel_mps2=0.0, centrifugal_k=0.0)):
        est = BallEstimator(cfg)
        for row in truth[:601:33]:
            est.update(row[0], (row[1], row[2]), tl)
        i = round((est.t_s + 0.5) * 1000)
        pred = est.predict(est.t_s + 0.5, tl)
        errs.append(math.hypot(pred.pos_m[0] - truth[i, 1], pred.pos_m[1] - truth[i, 2]))
    assert errs[1] > 3 * errs[0]


def test_noisy_detections_are_filtered_below_the_noise():
    truth = scripted_run(SCRIPT, seconds=2.0)
    tl = timeline_from(truth)
    rng = np.random.default_rng(1)
    est = BallEstimator(est_cfg())
    errs = []
    for row in truth[::33]:
        z = (row[1] + 1e-3 * rng.standard_normal(), row[2] + 1e-3 * rng.standard_normal())
        assert est.update(row[0], z, tl) in ("start", "accepted")
        if row[0] > 0.3:
            s = est.state()
            errs.append(math.hypot(s.pos_m[0] - row[1], s.pos_m[1] - row[2]))
    rms = math.sqrt(np.mean(np.square(errs)))
    assert rms < 0.7e-3      # below the 1.41 mm of the raw 2-D noise


def test_missed_detections_extend_the_prediction_and_a_long_gap_loses_the_ball():
    truth = scripted_run(SCRIPT, seconds=1.5)
    tl = timeline_from(truth)
    est = BallEstimator(est_cfg(lost_timeout_s=0.5))
    for row in truth[:400:33]:
        est.update(row[0], (row[1], row[2]), tl)
    t_last = est.t_s
    for row in truth[400:700:33]:                      # 0.3 s without the ball
        assert est.update(row[0], None, tl, now_s=row[0]) == "missed"
    assert est.t_s == t_last and not est.lost(0.7)
    row = truth[700]
    pred = est.predict(row[0], tl)
    assert pred.pos_m == pytest.approx((row[1], row[2]), abs=1e-3)
    assert est.update(row[0], (row[1], row[2]), tl) == "accepted"
    assert est.lost(row[0] + 0.6)
    assert est.update(row[0] + 0.6, (0.0, 0.0), tl) == "start"


def test_an_unphysical_jump_is_rejected_and_a_lasting_one_restarts_the_track():
    truth = scripted_run(SCRIPT, seconds=1.5)
    tl = timeline_from(truth)
    est = BallEstimator(est_cfg(reacquire_frames=3))
    for row in truth[:500:33]:
        est.update(row[0], (row[1], row[2]), tl)
    before = est.state()
    row = truth[528]
    assert est.update(row[0], (row[1] + 0.03, row[2]), tl) == "outlier"    # a glitch 3 cm away
    assert est.state() == before
    assert est.update(truth[561][0], (truth[561][1], truth[561][2]), tl) == "accepted"
    # The ball really is somewhere else now (picked up and put down): three in a row.
    statuses = [est.update(truth[i][0], (0.05 + 0.001 * j, 0.02), tl) for j, i in enumerate((594, 627, 660))]
    assert statuses == ["outlier", "outlier", "restart"]
    s = est.state()
    assert s.pos_m == pytest.approx((0.052, 0.02), abs=1e-9)
    assert s.vel_mps[0] == pytest.approx(0.001 / 0.033, rel=0.05)
    assert est.outliers == 4 and est.restarts == 1


def test_bias_state_finds_a_level_error():
    err = (math.radians(0.5), math.radians(-0.3))
    truth = scripted_run(SCRIPT, seconds=4.0, level_error_rad=err)
    tl = timeline_from(truth)
    est = BallEstimator(est_cfg(estimate_bias=True, bias_sigma_mps2=0.005))
    for row in truth[::33]:
        est.update(row[0], (row[1], row[2]), tl)
    bias = est.state().bias_mps2
    expected = (B * math.sin(err[0]), B * math.sin(err[1]))
    assert bias == pytest.approx(expected, rel=0.2)


def test_the_bias_is_kept_within_its_limit_when_the_ball_does_not_answer_the_tilt():
    # A ball held still while the plate tilts 4 deg: to the filter, a slope that cancels the
    # tilt. Unbounded, it takes that slope (b sin 4 deg); with the limit, no more than 2 deg's.
    tl = TiltTimeline()
    tl.append(0.0, (math.radians(4.0), math.radians(-4.0)))
    lim = B * math.sin(math.radians(2.0))
    bounded = BallEstimator(est_cfg(estimate_bias=True, bias_sigma_mps2=0.0, bias_init_sigma_mps2=0.3,
                                    bias_limit_mps2=lim))
    free = BallEstimator(est_cfg(estimate_bias=True, bias_sigma_mps2=0.0, bias_init_sigma_mps2=0.3))
    most = 0.0
    for i in range(90):
        assert free.update(i / 30.0, (0.03, -0.02), tl) in ("start", "accepted")
        bounded.update(i / 30.0, (0.03, -0.02), tl)      # (it may call the held ball an outlier)
        most = max(most, *map(abs, bounded.state().bias_mps2))
    ff = free.state().bias_mps2
    assert ff[0] < -1.5 * lim and ff[1] > 1.5 * lim        # the slope the held ball suggests
    assert most == pytest.approx(lim)                        # reached, and never more
    # The level error it is for is still learned in full (0.5 deg, well inside the limit).
    err = (math.radians(0.5), math.radians(-0.3))
    truth = scripted_run(SCRIPT, seconds=4.0, level_error_rad=err)
    est = BallEstimator(est_cfg(estimate_bias=True, bias_sigma_mps2=0.005, bias_limit_mps2=lim))
    _fold(est, truth, timeline_from(truth))
    assert est.state().bias_mps2 == pytest.approx((B * math.sin(err[0]), B * math.sin(err[1])), rel=0.2)


def _fold(est, truth, tl, every=33, noise_m=0.0, seed=1):
    rng = np.random.default_rng(seed)
    for row in truth[::every]:
        est.update(row[0], (row[1] + noise_m * rng.standard_normal(), row[2] + noise_m * rng.standard_normal()), tl)


def _prediction_error(est, truth, tl, ahead_s=0.5):
    i = round((est.t_s + ahead_s) * 1000)
    pred = est.predict(est.t_s + ahead_s, tl)
    return math.hypot(pred.pos_m[0] - truth[i, 1], pred.pos_m[1] - truth[i, 2])


def test_the_friction_state_learns_a_rolling_resistance_three_times_the_models():
    truth = scripted_run(SCRIPT, seconds=2.0, rolling=0.006)
    tl = timeline_from(truth)
    learned = BallEstimator(est_cfg(estimate_friction=True, friction_init_sigma_mps2=0.002 * 9.81))
    fixed = BallEstimator(est_cfg())
    for est in (learned, fixed):
        _fold(est, truth[:1301], tl, noise_m=1e-3)
    assert learned.friction_decel() == pytest.approx(0.006 * 9.81, rel=0.35)
    assert fixed.friction_decel() == pytest.approx(0.002 * 9.81)
    # ... and predicts the ball better for it
    assert _prediction_error(learned, truth, tl) < 0.5 * _prediction_error(fixed, truth, tl)


def test_the_friction_state_is_not_learned_from_a_ball_at_rest_and_outlives_a_track():
    truth = scripted_run([(0, 0)], seconds=1.0, rolling=0.0, start=(0.02, 0.01, 0.0, 0.0))
    tl = timeline_from(truth)
    est = BallEstimator(est_cfg(estimate_friction=True, friction_init_sigma_mps2=0.02))
    _fold(est, truth, tl, noise_m=1e-3)
    assert est.friction_decel() == pytest.approx(0.002 * 9.81, rel=0.01)   # a ball at rest tells (almost) nothing of it
    # A rolling track teaches it; the next track (the ball put back) starts from what was learned.
    rolling = scripted_run(SCRIPT, seconds=1.4, rolling=0.006)
    tl2 = timeline_from(rolling)
    est2 = BallEstimator(est_cfg(estimate_friction=True, friction_init_sigma_mps2=0.002 * 9.81))
    _fold(est2, rolling, tl2)
    c = est2.friction_decel()
    assert c > 0.004 * 9.81
    assert est2.update(rolling[-1][0] + 1.0, (0.0, 0.0), tl2) == "start"   # lost, then a new track
    assert est2.friction_decel() == pytest.approx(c)
    est2.reset()
    assert est2.friction_decel() == pytest.approx(0.002 * 9.81)


def test_the_gain_state_learns_a_solid_ball_on_a_shell_model():
    truth = scripted_run(SCRIPT, seconds=2.0, k=5 / 7)
    tl = timeline_from(truth)
    est = BallEstimator(est_cfg(estimate_gain=True, gain_init_sigma=0.15))
    assert est.gain_scale() == 1.0
    _fold(est, truth[:1301], tl, noise_m=1e-3)
    assert est.gain_scale() == pytest.approx((5 / 7) / (3 / 5), rel=0.04)
    fixed = BallEstimator(est_cfg())
    _fold(fixed, truth[:1301], tl, noise_m=1e-3)
    assert _prediction_error(est, truth, tl) < 0.5 * _prediction_error(fixed, truth, tl)


def test_the_gain_state_stays_within_its_limits():
    truth = scripted_run(SCRIPT, seconds=2.0, k=5 / 7)
    tl = timeline_from(truth)
    est = BallEstimator(est_cfg(estimate_gain=True, gain_init_sigma=0.5, gain_limits=(0.9, 1.1)))
    _fold(est, truth[:1301], tl)
    assert est.gain_scale() == pytest.approx(1.1)


def test_the_plan_from_the_streamers_report_is_what_the_arm_does():
    # Ask the sim's arm mid-move what it is doing, plan from that, and compare with the arm.
    # (servo: the first-order lag the lqr and place plan with, on the twin's arm of that model;
    # the twin's default servo arm is the live path's, see the next test.)
    for mode in ("move", "servo"):
        over = {"actuator.mode": mode, "actuator.servo_rate_hz": 30.0}
        cfg = load_config(overrides=over)
        timing = ActuatorTiming.from_config(cfg.actuator, cfg.limits)
        dt = 1e-3
        act = TiltActuator(cfg.actuator, cfg.limits, dt, servo_response="lag")
        log = {}
        plan = None
        cmd_after = (math.radians(-4.0), math.radians(2.0))
        for i in range(800):
            if i == 0:
                act.command((math.radians(6.0), math.radians(-3.0)))
            if i == 120:
                now = i * dt
                until = act.next_pickup_s + timing.latency_s
                plan = TiltTimeline()
                plan.append(now, tuple(act.tilt))
                for when, tilt in committed_knots(timing, now, tuple(act.tilt), act.last_target,
                                                  act.last_taken_s, until):
                    plan.append(when, tilt)
                for when, tilt in command_knots(timing, until, plan.at(until), cmd_after, 0.5):
                    if when > plan.last_time_s:
                        plan.append(when, tilt)
                act.command(cmd_after)
            act.step(i)
            log[i + 1] = tuple(act.tilt)
        for i in range(121, 700, 7):
            assert plan.at(i * dt) == pytest.approx(log[i], abs=2e-4), (mode, i)


def _slew_plan_error(hz: float, first_deg, after_deg) -> tuple[float, float]:
    """The mpc's plan of the live servo arm (slew, then the arm's lag as a delay) against the
    twin's live servo arm: rms and largest error (deg) over 0.58 s after a new command."""
    from urbop.control.actuation import servo_slew_timing

    cfg = load_config(overrides={"actuator.mode": "servo", "actuator.servo_rate_hz": hz})
    timing = servo_slew_timing(ActuatorTiming.from_config(cfg.actuator, cfg.limits), cfg.actuator, cfg.limits,
                               cfg.robot)
    dt = 1e-3
    act = TiltActuator(cfg.actuator, cfg.limits, dt, robot=cfg.robot)
    log = {}
    after = tuple(math.radians(v) for v in after_deg)
    for i in range(800):
        if i == 0:
            act.command(tuple(math.radians(v) for v in first_deg))
        if i == 120:
            now = i * dt
            until = act.next_pickup_s + timing.latency_s
            plan = TiltTimeline()
            plan.append(now, tuple(act.tilt))
            for when, tilt in committed_knots(timing, now, tuple(act.tilt), act.last_target, act.last_taken_s, until):
                plan.append(when, tilt)
            for when, tilt in command_knots(timing, until, plan.at(until), after, 0.5):
                if when > plan.last_time_s:
                    plan.append(when, tilt)
            act.command(after)
        act.step(i)
        log[i + 1] = tuple(act.tilt)
    e = np.array([max(abs(a - b) for a, b in zip(plan.at(i * dt), log[i])) for i in range(121, 700)])
    return math.degrees(float(np.sqrt(np.mean(e * e)))), math.degrees(float(e.max()))


def test_the_mpcs_slew_plan_follows_the_live_servo_arm_and_where_it_does_not():
    # The slew at the rate and the lag as a delay (the arm's, and the acceleration's at the start
    # of a slew, servo_accel_lag_s) against the twin's plate. Going on the same way: measured
    # 0.15 / 0.57 deg rms / max at 125 Hz, 0.31 / 1.15 deg at 30 Hz.
    rms, worst = _slew_plan_error(125.0, (3.0, 1.0), (6.0, 2.0))
    assert rms < 0.2 and worst < 0.8, (rms, worst)
    rms, worst = _slew_plan_error(30.0, (3.0, 1.0), (6.0, 2.0))
    assert rms < 0.4 and worst < 1.4, (rms, worst)
    # A reversal along a diagonal: the plan slews each axis at the full rate where the streamer
    # shares it along the straight line, and turns at once where the sent target must stop and
    # turn under the acceleration limit: measured 1.64 / 3.25 deg at 125 Hz, 1.12 / 3.01 deg at
    # 30 Hz. Known (docs/control.md).
    rms, worst = _slew_plan_error(125.0, (6.0, -3.0), (-4.0, 2.0))
    assert rms < 1.9 and worst < 3.6, (rms, worst)
    rms, worst = _slew_plan_error(30.0, (6.0, -3.0), (-4.0, 2.0))
    assert rms < 1.3 and worst < 3.4, (rms, worst)
