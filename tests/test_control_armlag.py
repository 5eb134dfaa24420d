"""The arm's latency learned in the loop (control/armlag.py), against the twin's arm model."""

import dataclasses
import math

import numpy as np
import pytest

from urbop.config import load_config
from urbop.control.armlag import ArmLatencyLearner, _responses
from urbop.control.latency import move_response
from urbop.sim.actuator import twin_actuator

RATE = math.radians(60.0)


def test_the_vectorised_responses_are_move_response_for_every_delay():
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(40):
        cmd_t = np.cumsum(rng.uniform(0.2, 0.5, 8))
        cmd = rng.uniform(-0.1, 0.1, 8)
        delays = np.arange(0.0, 0.255, 0.005)
        t = np.linspace(cmd_t[0], cmd_t[-1] + 0.5, 80)
        start = rng.uniform(-0.05, 0.05, len(delays))
        move_time = float(rng.choice([0.0, 0.3]))
        got = _responses(delays, t, cmd_t, cmd, start, move_time, RATE)
        for i, d in enumerate(delays):
            ref = move_response(t, cmd_t, cmd, float(d), move_time, RATE, start_rad=float(start[i]))
            worst = max(worst, float(np.max(np.abs(got[i] - ref))))
    assert worst < 1e-12


def _feed(true_latency_s, targets_deg, model_latency_s=0.02, seconds=3.0, still=False):
    """The twin's 3 Hz move arm under a target script, seen as the controller sees it: at each
    30 Hz frame the readback and the target taken last. Returns the learner and when it changed."""
    cfg = load_config()
    dt = 1e-3
    act = twin_actuator(cfg, true_latency_s, dt)
    learner = ArmLatencyLearner(model_latency_s, cfg.actuator.move_time_s, RATE)
    changes = []
    k = 0
    for i in range(int(seconds / dt)):
        t = i * dt
        if i % 33 == 0:
            if not still:
                act.command(tuple(math.radians(a) for a in targets_deg[min(k, len(targets_deg) - 1)]))
                k += 1
            target = act.last_target
            new = learner.observe(t, (act.tilt[0], act.tilt[1]), target, act.last_taken_s)
            if new is not None:
                changes.append((t, new))
        act.step(i)
    return learner, changes


SCRIPT = [(-7, 1)] * 10 + [(5, -2)] * 10 + [(-1, 0.5)] * 10 + [(0.5, 0)] * 100


@pytest.mark.parametrize("truth", [0.05, 0.1, 0.15])
def test_an_arm_slower_than_the_model_is_timed_from_the_runs_first_move(truth):
    learner, changes = _feed(truth, SCRIPT)
    assert changes, learner.last_fit
    t_first, first = changes[0]
    assert first == pytest.approx(truth, abs=0.006)
    assert t_first < 0.7                      # within the first move (the braking needs it)
    assert learner.latency_s == pytest.approx(truth, abs=0.006)


def test_an_arm_as_the_model_says_is_left_alone():
    learner, changes = _feed(0.02, SCRIPT)
    assert changes == [] and learner.fits > 3
    assert learner.latency_s == 0.02


def test_a_plate_at_rest_teaches_nothing():
    learner, changes = _feed(0.1, SCRIPT, still=True)
    assert changes == [] and learner.latency_s == 0.02


def test_the_controller_plans_with_the_learned_latency_and_a_reset_forgets_it():
    from urbop.control.controller import make_controller

    cfg = load_config(None, {"control.controller": "lqr"})
    c = make_controller(cfg)
    assert c.arm_learner is not None and c.timing.latency_s == pytest.approx(0.02)
    K0 = np.array(c.K)
    c.arm_learner.latency_s = 0.1             # as a fit would have it
    c._use_design(dataclasses.replace(c._timing0, latency_s=0.1))
    K1 = np.array(c.K)
    assert c.timing.latency_s == pytest.approx(0.1)
    assert K1.shape != K0.shape or not np.allclose(K1, K0)   # (a longer delay: more past moves in the state)
    assert c.describe()["estimator"]["learned"]["arm_latency_s"] == pytest.approx(0.1)
    c.reset()
    assert c.timing.latency_s == pytest.approx(0.02)
    assert np.array(c.K).shape == K0.shape and np.allclose(np.array(c.K), K0)
    off = make_controller(load_config(None, {"control.controller": "lqr", "control.learn_arm_latency": False}))
    assert off.arm_learner is None
    servo = make_controller(load_config(None, {"control.controller": "lqr", "actuator.mode": "servo"}))
    assert servo.arm_learner is None          # a servo stream is not a sequence of moves to time
