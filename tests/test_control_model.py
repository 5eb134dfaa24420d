"""The axis model, its discretisation and the gain designs, checked against python-control,
closed forms and a step-by-step simulation of the arm model and the plant."""

import math

import control
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from urbop.config import load_config
from urbop.control.model import axis_ss, ball_gain, move_model, plate_ss, servo_model
from urbop.control.statefb import lqr_design, place_gains
from urbop.sim import plant
from urbop.sim.actuator import TiltActuator

B_SHELL = ball_gain(3 / 5)


def test_pole_placement_reproduces_eq_21_of_the_dedicated_rig_paper():
    # Poles [-1, -2] with x'' = 5/7 g theta: the paper prints K = [0.282, 0.425].
    k = place_gains(ball_gain(5 / 7), (-1.0, -2.0))
    assert k == pytest.approx([0.2854, 0.4281], abs=5e-4)
    assert k == pytest.approx([0.282, 0.425], rel=0.015)
    # Closed form for x'' = b u, u = -K x: s^2 + b k_v s + b k_x = (s + 1)(s + 2).
    b = ball_gain(5 / 7)
    assert k == pytest.approx([2.0 / b, 3.0 / b], rel=1e-9)


def test_four_state_model_of_eqs_19_20_places_to_the_block_gain_of_eq_21():
    sys = plate_ss(ball_gain(5 / 7))
    assert sys.nstates == 4 and sys.ninputs == 2 and sys.noutputs == 2
    k4 = control.place(sys.A, sys.B, [-1.0, -2.0, -1.0 + 1e-6, -2.0 + 1e-6])
    k4 = np.asarray(k4)
    assert k4[0, :2] == pytest.approx([0.2854, 0.4281], abs=1e-3)
    assert k4[1, 2:] == pytest.approx([0.2854, 0.4281], abs=1e-3)
    assert np.abs(k4[0, 2:]).max() < 1e-3 and np.abs(k4[1, :2]).max() < 1e-3


def test_place_rejects_unstable_or_wrongly_sized_poles():
    with pytest.raises(ValueError, match="negative"):
        place_gains(B_SHELL, (1.0, -2.0))
    with pytest.raises(ValueError, match="two poles"):
        place_gains(B_SHELL, (-1.0, -2.0, -3.0))


def test_dlqr_gain_matches_the_riccati_equation_solved_independently():
    model = move_model(B_SHELL, 1 / 3, 0.3, 0.004)
    d = lqr_design(model, 300.0, 3.0, 1.0)
    A, B = model.A, model.B
    Q = np.diag([300.0, 3.0, 0.0])
    S = solve_discrete_are(A, B, Q, np.array([[1.0]]))
    K = np.linalg.solve(np.array([[1.0]]) + B.T @ S @ B, B.T @ S @ A)[0]
    assert d.K == pytest.approx(K, rel=1e-6)
    assert np.all(np.abs(np.linalg.eigvals(A - B @ d.K[None, :])) < 1.0)


def test_zero_length_moves_without_delay_are_the_zero_order_hold_of_control_c2d():
    for period in (1 / 3, 1 / 30):
        ref = control.c2d(axis_ss(B_SHELL), period, method="zoh")
        m = move_model(B_SHELL, period, 0.0, 0.0)
        # Move model state [x, v, u_prev]: with a step at the sample the past target is irrelevant.
        assert m.A[:2, :2] == pytest.approx(np.asarray(ref.A))
        assert m.B[:2, 0] == pytest.approx(np.asarray(ref.B)[:, 0])
        assert m.A[:2, 2] == pytest.approx([0.0, 0.0], abs=1e-12)
        s = servo_model(B_SHELL, period, 0.0, 0.0)
        assert s.A == pytest.approx(np.asarray(ref.A)) and s.B == pytest.approx(np.asarray(ref.B))


def test_a_single_ramp_matches_its_closed_form_step_response():
    # One move to 1 rad starting d after the sample, ramping over M: x(T) and v(T) by hand.
    b, T, M, d = B_SHELL, 0.5, 0.3, 0.1
    m = move_model(b, T, M, d)
    x1 = m.A @ np.zeros(m.n_states) + m.B[:, 0] * 1.0
    hold = T - d - M                      # time at 1 rad after the ramp
    v_ramp, x_ramp = b * M / 2, b * M * M / 6
    v = v_ramp + b * hold
    x = x_ramp + v_ramp * hold + b * hold * hold / 2
    assert x1[0] == pytest.approx(x, rel=1e-9)
    assert x1[1] == pytest.approx(v, rel=1e-9)


def simulate_targets(targets, mode, period, move_or_tau, latency, dt=1e-4):
    """The sim's own arm model and (linearised) plant, target by target, sampled at pick-ups."""
    over = {"actuator.mode": mode, "actuator.latency_s": latency, "limits.max_tilt_rate_deg_s": 720.0}
    if mode == "move":
        over.update({"actuator.rate_hz": 1 / period, "actuator.move_time_s": move_or_tau})
    else:
        over.update({"actuator.servo_rate_hz": 1 / period, "actuator.servo_lookahead_s": move_or_tau})
    cfg = load_config(overrides=over)
    # servo: the first-order lag that servo_model discretises (the twin's default servo arm is
    # the live path's, tests/test_servo_twin.py)
    act = TiltActuator(cfg.actuator, cfg.limits, dt, servo_response="lag")
    per = round(period / dt)
    x = v = 0.0
    out = []
    for k, u in enumerate(targets):
        out.append((x, v))
        for i in range(k * per, (k + 1) * per):
            if i == k * per:
                act.command((u, 0.0))
            tilt, _ = act.step(i)
            a = B_SHELL * tilt
            x, v = x + v * dt + 0.5 * a * dt * dt, v + a * dt
    out.append((x, v))
    return np.array(out)


@pytest.mark.parametrize("mode, period, move_or_tau, latency", [
    ("move", 0.25, 0.2, 0.004),       # periods that are whole numbers of 0.1 ms steps
    ("move", 0.25, 0.2, 0.09),        # delay long enough that a move spills into the next period
    ("servo", 0.02, 0.05, 0.004),
    ("servo", 0.02, 0.05, 0.03),      # delay longer than a period
])
def test_discretisation_matches_the_sim_arm_and_plant_step_by_step(mode, period, move_or_tau, latency):
    rng = np.random.default_rng(0)
    targets = rng.uniform(-0.1, 0.1, 8)
    ref = simulate_targets(targets, mode, period, move_or_tau, latency)
    m = (move_model if mode == "move" else servo_model)(B_SHELL, period, move_or_tau, latency)
    z = np.zeros(m.n_states)
    got = [(0.0, 0.0)]
    for u in targets:
        z = m.A @ z + m.B[:, 0] * u
        got.append((z[0], z[1]))
    assert np.abs(np.array(got) - ref).max() < 1e-7
    if latency > period - (move_or_tau if mode == "move" else 0.0):
        assert m.n_past >= 2 or mode == "servo"


def test_discretisation_at_the_papers_rate_with_camera_latency_as_delay_matches_the_sin_plant():
    # 3 Hz (333 steps of 1 ms, as the sim runs it), 0.3 s moves, delay = one camera frame + the
    # arm's latency; the plant is the sim's, with sin(tilt) (the centrifugal term, which the
    # linear model leaves out, is switched off here; the estimator models it).
    period, move, delay = 0.333, 0.3, 1 / 30 + 0.004
    m = move_model(B_SHELL, period, move, delay)
    assert m.n_past == 2                  # the 0.3 s move spills past the next sample
    cfg = load_config(overrides={"actuator.latency_s": delay})
    dt = 1e-3
    act = TiltActuator(cfg.actuator, cfg.limits, dt)
    p = plant.PlantParams(k=3 / 5, half_x_m=1.0, half_y_m=1.0)
    targets = [math.radians(a) for a in (-7, 7, 1, -1, 0.5, 0)]
    state = (0.0, 0.0, 0.0, 0.0)
    z = np.zeros(m.n_states)
    worst = 0.0
    for k, u in enumerate(targets):
        for i in range(k * 333, (k + 1) * 333):
            if i == k * 333:
                act.command((u, 0.0))
            tx, ty = act.step(i)
            state = plant.step(state, tx, ty, dt, p)
        z = m.A @ z + m.B[:, 0] * u
        worst = max(worst, abs(z[0] - state[0]))
    assert abs(state[0]) > 0.05           # the ball went somewhere
    assert worst < 3e-4


def test_model_arguments_are_checked():
    with pytest.raises(ValueError, match="move_time_s"):
        move_model(B_SHELL, 0.1, 0.3)
    with pytest.raises(ValueError, match="period_s"):
        servo_model(B_SHELL, 0.0, 0.05)
    with pytest.raises(ValueError, match="positive"):
        ball_gain(0.0)
