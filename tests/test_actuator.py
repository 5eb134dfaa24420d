import math

import pytest

from urbop.config import load_config
from urbop.sim.actuator import TiltActuator


def run(act, steps):
    out = []
    for i in range(steps):
        act.step(i)
        out.append(tuple(act.tilt))
    return out


def test_move_mode_takes_targets_at_the_rate_and_moves_in_move_time():
    cfg = load_config(overrides={"actuator.latency_s": 0.0})
    act = TiltActuator(cfg.actuator, cfg.limits, 0.001)
    act.command((0.05, -0.02))
    tilts = run(act, 100)
    act.command((0.0, 0.0))        # newer target: waits for the next pick-up at t = 1/3 s
    tilts += run_from(act, 100, 1000)
    assert tilts[149][0] == pytest.approx(0.025, abs=2e-4)     # halfway through the 0.3 s move
    assert tilts[299] == pytest.approx((0.05, -0.02))
    assert tilts[332] == pytest.approx((0.05, -0.02))
    assert tilts[333 + 149][0] == pytest.approx(0.025, abs=3e-4)
    assert tilts[640] == pytest.approx((0.0, 0.0))
    assert act.targets_taken == 4                               # t = 0, 1/3, 2/3, 1 s


def run_from(act, start, stop):
    out = []
    for i in range(start, stop):
        act.step(i)
        out.append(tuple(act.tilt))
    return out


def test_targets_beyond_the_tilt_limit_are_clamped():
    cfg = load_config()
    act = TiltActuator(cfg.actuator, cfg.limits, 0.001)
    act.command((1.0, -1.0))
    tilts = run(act, 400)
    lim = math.radians(7.0)
    assert max(abs(t[0]) for t in tilts) == pytest.approx(lim)
    assert max(abs(t[1]) for t in tilts) == pytest.approx(lim)


def test_servo_lag_model_tracks_with_the_lookahead_time_constant():
    cfg = load_config(overrides={"actuator.mode": "servo", "actuator.latency_s": 0.0,
                                 "limits.max_tilt_rate_deg_s": 720.0})
    act = TiltActuator(cfg.actuator, cfg.limits, 0.001, servo_response="lag")
    act.command((0.05, 0.0))
    tilts = run(act, 300)
    tau = cfg.actuator.servo_lookahead_s
    assert tilts[int(tau * 1000) - 1][0] == pytest.approx(0.05 * (1 - math.exp(-1)), rel=0.02)
    assert tilts[-1][0] == pytest.approx(0.05, rel=1e-2)


def test_servo_mode_slews_the_sent_target_as_the_live_streamers_envelope():
    """Servo mode (the live path's): the sent target is the streamer's envelope, step by step:
    rate and acceleration limits on the tilt vector over (tick - hand-over), braking to stop at
    the target; the plate follows the sent target through the arm's servo."""
    from urbop.robot.safety import EnvelopeLimits, SafetyEnvelope
    from urbop.sim.actuator import STREAM_HANDOVER_S

    cfg = load_config(overrides={"actuator.mode": "servo"})
    dt = 0.0005
    act = TiltActuator(cfg.actuator, cfg.limits, dt, robot=cfg.robot)
    env = SafetyEnvelope(EnvelopeLimits.from_config(cfg.limits), None)
    target = (math.radians(5.0), math.radians(-3.0))
    act.command(target)
    tick = round(1 / cfg.actuator.servo_rate_hz / dt)
    sent, tilts = [], []
    for i in range(int(0.4 / dt)):
        act.step(i)
        tilts.append(tuple(act.tilt))
        if i % tick == 0:
            sent.append(act.sent_tilt)
            assert act.sent_tilt == env.shape(target, tick * dt - STREAM_HANDOVER_S)
    # The vector's rate limit, at (tick - hand-over) per tick.
    steps = [math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(sent, sent[1:])]
    per_tick = math.radians(cfg.limits.max_tilt_rate_deg_s) * (tick * dt - STREAM_HANDOVER_S)
    assert max(steps) == pytest.approx(per_tick, rel=1e-9)
    assert sent[-1] == pytest.approx(target, abs=1e-12)
    # The plate: behind the sent target (transport, set-point ramp, the servo filter), no
    # overshoot, at the target in the end.
    assert all(abs(t[0]) <= target[0] + 1e-9 for t in tilts)
    assert tilts[-1] == pytest.approx(target, abs=1e-5)


def test_servo_plate_lags_a_ramp_by_transport_ramp_and_filter():
    """On a ramp of sent targets the plate lags by servo_transport_s + the servoj time (the
    set-point's ramp) + 2 / w of the critically damped filter (w from lookahead and gain, as
    the virtual UR3e)."""
    from urbop.robot.streamer import SERVO_T_MAX_S
    from urbop.sim.actuator import SERVO_T_MAX_S as MODELLED_T, servo_arm_lag_s

    assert MODELLED_T == SERVO_T_MAX_S         # the servoj time the streamer really sends

    cfg = load_config(overrides={"actuator.mode": "servo", "limits.max_tilt_accel_deg_s2": 1e5})
    dt = 0.0005
    act = TiltActuator(cfg.actuator, cfg.limits, dt, robot=cfg.robot)
    rate = math.radians(10.0)                  # below the rate limit (and 5 deg in 0.5 s): the sent target is the ramp
    for i in range(int(0.5 / dt)):
        act.command((rate * i * dt, 0.0))
        act.step(i)
    lag = servo_arm_lag_s(cfg.actuator, cfg.robot)
    # The sent target lags the requested ramp by up to one tick (pick-up on the tick grid).
    tick = 1 / cfg.actuator.servo_rate_hz
    t_end = 0.5
    plate_lag = t_end - act.tilt[0] / rate
    assert lag == pytest.approx(0.007 + 0.008 + 2 / ((2 / 0.05) * math.sqrt(2000 / 300)), rel=1e-9)
    assert lag < plate_lag < lag + tick + 1e-3
