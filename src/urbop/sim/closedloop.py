"""The closed loop in simulated time.

    synthetic camera -> detector -> pixel-to-plate -> controller -> actuator model -> plant

on one fixed-step clock (``sim.physics_dt_s``). Camera frames, detections arriving after the
camera latency, and the actuator's target pick-ups all fall on whole physics steps; the
simulator never sleeps, so a run is as fast as the machine and, with the same seed, the same
bit for bit.

Without rendering (``sim.render = false``) the detector is replaced by its measurement model:
the exact silhouette centre a perfect detector would see, plus Gaussian pixel noise, still
mapped to the plate through the calibration.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from urbop.config import Config
from urbop.control.controller import BallController, Measurement, make_controller, make_setpoint_from
from urbop.control.metrics import RunMetrics, run_metrics
from urbop.loop.step import SENT_TO_ACTUATOR, LoopStep
from urbop.sim import plant
from urbop.sim.actuator import TiltActuator, twin_actuator
from urbop.loop.schema import sim_row
from urbop.sim.camera import SyntheticCamera, synthetic_calibration, synthetic_hsv
from urbop.sim.truth import TwinTruth, phase_from_seed, pickup_period_s, twin_truth
from urbop.vision.calibration import PlateCalibration
from urbop.vision.detector import BallDetector, DetectorConfig, Detection
from urbop.vision.tracking import locate_on_plate

@dataclass
class SimResult:
    rows: list[dict[str, float]]
    metrics: RunMetrics
    fell_off: bool
    fell_off_at_s: float | None
    interrupted: bool
    duration_s: float          # simulated time actually run
    wall_time_s: float
    detection_rate: float
    controller: dict
    targets_taken: int
    actuator_phase_s: float = 0.0   # the arm's first pick-up (s)
    truth: TwinTruth | None = None  # the world the twin ran (config + [mismatch])
    extra: dict = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        return np.array([r[name] for r in self.rows], dtype=np.float64)


FrameHook = Callable[[int, np.ndarray | None, Detection | None, dict[str, float]], None]


def simulate(cfg: Config, *, controller: BallController | None = None,
             calibration: PlateCalibration | None = None,
             on_frame: FrameHook | None = None, want_frames: bool = False,
             on_row: Callable[[dict[str, float]], None] | None = None,
             progress: Callable[[float], None] | None = None,
             actuator_phase_s: float | None = None,
             on_step: Callable[[LoopStep], None] | None = None) -> SimResult:
    """Run the closed loop for ``cfg.sim.duration_s`` of simulated time.

    ``on_frame(index, frame_or_None, detection_or_None, row)`` sees each processed frame
    (``want_frames`` asks for the pixels even when only the hook needs them); ``on_row``
    sees each row as it is made (for incremental CSV writing); ``progress(fraction)`` is
    called about once per simulated second. ``on_step`` sees each processed frame as a
    :class:`~urbop.loop.step.LoopStep` (pixels, detection, the exact controller input and
    output): the run record's hook. Ctrl-C stops the run cleanly: the result says
    ``interrupted`` and holds everything up to that point.

    The twin runs the world of ``cfg`` with its ``[mismatch]`` applied (:func:`twin_truth`); the
    controller is made from the nominal ``cfg``. ``actuator_phase_s`` is the arm's first
    pick-up; None draws it from ``sim.seed``, uniform over one pick-up period.
    """
    wall0 = time.perf_counter()
    sim = cfg.sim
    dt = sim.physics_dt_s
    rng = np.random.default_rng(sim.seed)
    truth = twin_truth(cfg)
    params = truth.plant_params(cfg)
    if actuator_phase_s is None:
        actuator_phase_s = phase_from_seed(sim.seed, pickup_period_s(cfg))
    cal = calibration or synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
    ctrl = controller or make_controller(cfg)
    path = make_setpoint_from(cfg)
    ctrl.reset()
    # The arm's true latency; the controller keeps the nominal one.
    actuator = twin_actuator(cfg, truth.arm_latency_s, dt, phase_s=actuator_phase_s)
    camera = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=sim.seed) if sim.render else None
    detector = None
    if camera is not None:
        detector = BallDetector(sim_detector_config(cfg, cal))

    state: plant.State = (sim.start_mm[0] / 1000.0, sim.start_mm[1] / 1000.0,
                          sim.start_velocity_mm_s[0] / 1000.0, sim.start_velocity_mm_s[1] / 1000.0)
    level_error = truth.level_error_rad
    n_steps = int(round(sim.duration_s / dt))
    frame_period = 1.0 / cfg.camera.fps
    latency_steps = int(round(truth.camera_latency_s / dt))
    # The controller stamps a detection with arrival - the latency it believes: off by this.
    stamp_error = truth.timestamp_error_s
    exposure = cfg.camera.exposure_s
    blur_samples = 7 if cfg.camera.motion_blur else 1

    rows: list[dict[str, float]] = []
    pending: list[tuple[int, dict[str, float], Measurement, np.ndarray | None, Detection | None]] = []
    cmd = (0.0, 0.0)
    frame_index = 0
    next_frame_step = 0
    found_count = 0
    fell_off_at = None
    interrupted = False
    next_progress = 1.0
    i = 0
    try:
        for i in range(n_steps + 1):
            t = i * dt
            if i == next_frame_step:
                frame, det, row, meas = _capture(
                    frame_index, t, state, actuator, camera, detector, cal, rng, sim.measurement_noise_px,
                    sim.measurement_noise_m, exposure, blur_samples, cmd,
                    want_frames or on_frame is not None or on_step is not None, truth)
                row["setpoint_x_m"], row["setpoint_y_m"] = path.at(t).pos_m
                pending.append((i + latency_steps, row, meas, frame, det))
                frame_index += 1
                next_frame_step = int(round(frame_index * frame_period / dt))
            while pending and pending[0][0] <= i:
                _, row, meas, frame, det = pending.pop(0)
                # What the streamer can tell the controller now: the tilt read back, its
                # next pick-up, and the target it took last.
                meas = Measurement(meas.t_s + stamp_error, meas.xy_m, (actuator.tilt[0], actuator.tilt[1]),
                                   now_s=t, next_pickup_s=actuator.next_pickup_s,
                                   target_tilt_rad=actuator.last_target, target_taken_s=actuator.last_taken_s)
                out = ctrl.update(meas)
                cmd = out.tilt_rad
                actuator.command(cmd)
                row["est_x_m"], row["est_y_m"] = out.est_xy_m
                row["cmd_tilt_x_rad"], row["cmd_tilt_y_rad"] = cmd
                found_count += int(row["found"])
                rows.append(row)
                if on_row is not None:
                    on_row(row)
                if on_frame is not None:
                    on_frame(int(row["frame"]), frame, det, row)
                if on_step is not None:
                    on_step(LoopStep(int(row["frame"]), frame, det, meas, out, SENT_TO_ACTUATOR, cmd, row))
            if i == n_steps:
                break
            tilt_x, tilt_y = actuator.step(i)
            # A level error tilts the whole rig: the camera moves with the plate and does not
            # see it, the ball does.
            state = plant.step(state, tilt_x + level_error[0], tilt_y + level_error[1], dt, params,
                               actuator.rate[0], actuator.rate[1])
            if not plant.on_plate(state, params):
                fell_off_at = (i + 1) * dt
                break
            if progress is not None and t >= next_progress:
                progress(t / sim.duration_s)
                next_progress += 1.0
    except KeyboardInterrupt:
        interrupted = True
    sim_time = min(i * dt, sim.duration_s)
    t_arr = np.array([r["t_s"] for r in rows]) if rows else np.zeros(1)
    err = (np.array([[r["ball_x_m"] - r["setpoint_x_m"], r["ball_y_m"] - r["setpoint_y_m"]] for r in rows])
           if rows else np.zeros((1, 2)))
    metrics = run_metrics(t_arr, err, steady_window_s=sim.steady_window_s,
                          ball_lost=fell_off_at is not None, lost_at_s=fell_off_at)
    return SimResult(rows=rows, metrics=metrics, fell_off=fell_off_at is not None,
                     fell_off_at_s=fell_off_at, interrupted=interrupted, duration_s=sim_time,
                     wall_time_s=time.perf_counter() - wall0,
                     detection_rate=found_count / len(rows) if rows else 0.0,
                     controller=ctrl.describe(), targets_taken=actuator.targets_taken,
                     actuator_phase_s=float(actuator_phase_s), truth=truth)


def sim_detector_config(cfg: Config, cal: PlateCalibration) -> DetectorConfig:
    """The detector the simulator runs on its rendered frames (HSV around the synthetic ball's
    colour, radius range from the calibration); the run record stores it for replay."""
    hsv = synthetic_hsv(cfg.render, cal)
    return DetectorConfig(hsv.hsv, hsv.radius_px)


def _capture(index: int, t: float, state: plant.State, actuator: TiltActuator,
             camera: SyntheticCamera | None, detector: BallDetector | None, cal: PlateCalibration,
             rng: np.random.Generator, noise_px: float, noise_m: float, exposure: float, blur_samples: int,
             cmd: tuple[float, float], keep_frame: bool, truth: TwinTruth):
    x, y, vx, vy = state
    true_u, true_v, _ = cal.to_pixel(x, y)
    frame = None
    det: Detection | None = None
    if camera is not None and detector is not None:
        if blur_samples > 1:
            # Positions over the exposure that ends now (constant velocity within it).
            taus = np.linspace(-exposure, 0.0, blur_samples)
            positions = [(x + vx * tau, y + vy * tau) for tau in taus]
        else:
            positions = [(x, y)]
        frame = camera.render(positions, index)
        det, _ = locate_on_plate(detector.track(frame), cal, detector)   # off the plate: not the ball
        found, u, v, r = det.found, det.u_px, det.v_px, det.r_px
    else:
        u = true_u + noise_px * float(rng.standard_normal())
        v = true_v + noise_px * float(rng.standard_normal())
        r = math.nan
        found = True
    if found and truth.detector_noise_px > 0:
        u += truth.detector_noise_px * float(rng.standard_normal())
        v += truth.detector_noise_px * float(rng.standard_normal())
    xy = cal.to_plate(u, v) if found else None
    if xy is not None:
        # A calibration a little off (scale, rotation) misplaces every detection alike.
        xy = truth.measured_xy(*xy)
    if xy is not None and not all(math.isfinite(c) for c in xy):
        xy, found = None, False
    if xy is not None and camera is None and noise_m > 0:
        # Detector noise stated in plate metres (as a real rig's is measured).
        xy = (xy[0] + noise_m * float(rng.standard_normal()), xy[1] + noise_m * float(rng.standard_normal()))
    row = sim_row(index, t, (x, y, vx, vy), actuator.tilt, cmd, found, (u, v, r), (true_u, true_v))
    meas = Measurement(t, xy)
    return (frame if keep_frame else None), det, row, meas
