"""The latency calibration's experiment on the twin (``urbop calibrate latency --sim``).

In simulated time, with the twin's truth ([mismatch] applied): the ball at rest at the plate
centre, the arm (the simulated actuator, at its configured mode and rate) given per trial a
tilt step along one axis, the opposite step one pick-up later and level the next, then a rest;
trials alternate axis and sign so the ball stays near the centre. Recorded as a real rig would
record them, on one clock: the targets and when the arm took them, the tilt the arm reports,
and the detections stamped at their *arrival* (capture + the true camera latency) through the
measurement model (projection, detector noise, the calibration's error).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from urbop.config import Config
from urbop.control.latency import AxisRecord
from urbop.sim import plant
from urbop.sim.actuator import twin_actuator
from urbop.sim.camera import synthetic_calibration
from urbop.sim.truth import twin_truth


@dataclass
class LatencyExperiment:
    """Per trial, the record of its axis."""
    trials: list[tuple[int, AxisRecord]]   # (axis 0 = x | 1 = y, record)
    fell_off: bool


def run_twin_experiment(cfg: Config, *, tilt_rad: float, trials: int = 4, rest_s: float = 1.5,
                        seed: int | None = None) -> LatencyExperiment:
    """Run the step trials on the twin (simulated time; the simulator never sleeps)."""
    truth = twin_truth(cfg)
    dt = cfg.sim.physics_dt_s
    rng = np.random.default_rng(cfg.sim.seed if seed is None else seed)
    params = truth.plant_params(cfg)
    cal = synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
    actuator = twin_actuator(cfg, truth.arm_latency_s, dt)
    period = 1.0 / (cfg.actuator.rate_hz if cfg.actuator.mode == "move" else cfg.actuator.servo_rate_hz)
    frame_steps = 1.0 / (cfg.camera.fps * dt)
    lat_steps = int(round(truth.camera_latency_s / dt))
    noise_px = math.hypot(cfg.sim.measurement_noise_px, truth.detector_noise_px)
    state: plant.State = (0.0, 0.0, 0.0, 0.0)
    out: list[tuple[int, AxisRecord]] = []
    i = 0
    frame = 0
    pending: list[tuple[int, float, float]] = []   # (arrival step, x, y) of detections in flight
    fell = False
    trial_len = int(round((4 * period + rest_s) / dt))
    for n in range(trials):
        axis, sign = n % 2, (1.0 if (n // 2) % 2 == 0 else -1.0)
        rec = AxisRecord()
        # Plan: +step, -step, level, each put in the mailbox as soon as the arm has taken the
        # one before (so each is held for exactly one pick-up period; the record says when).
        plan = [sign * tilt_rad, -sign * tilt_rad, 0.0]

        def give(value: float) -> None:
            actuator.command((value, 0.0) if axis == 0 else (0.0, value))

        give(plan.pop(0))
        taken = actuator.targets_taken
        for j in range(trial_len):
            if i >= int(round(frame * frame_steps)):
                x, y = state[0], state[1]
                u, v, _ = cal.to_pixel(x, y)
                u += noise_px * float(rng.standard_normal())
                v += noise_px * float(rng.standard_normal())
                xy = cal.to_plate(u, v)
                if xy is not None and all(math.isfinite(c) for c in xy):
                    mx, my = truth.measured_xy(*xy)
                    pending.append((i + lat_steps, mx, my))
                frame += 1
            while pending and pending[0][0] <= i:
                _, mx, my = pending.pop(0)
                rec.det_t_s.append(i * dt)
                rec.det_pos_m.append(mx if axis == 0 else my)
            tilt = actuator.step(i)
            if actuator.targets_taken != taken:
                taken = actuator.targets_taken
                rec.cmd_t_s.append(actuator.last_taken_s)
                rec.cmd_tilt_rad.append(actuator.last_target[axis])
                if plan:
                    give(plan.pop(0))
            rec.tilt_t_s.append((i + 1) * dt)
            rec.tilt_rad.append(actuator.tilt[axis])
            state = plant.step(state, tilt[0] + truth.level_error_rad[0], tilt[1] + truth.level_error_rad[1],
                               dt, params, actuator.rate[0], actuator.rate[1])
            i += 1
            if not plant.on_plate(state, params):
                fell = True
                break
        out.append((axis, rec))
        if fell:
            break
    return LatencyExperiment(out, fell)
