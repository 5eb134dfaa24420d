"""The batch twin: many closed-loop trials stepped together in numpy.

The same loop as :func:`urbop.sim.closedloop.simulate` without rendering (measurement model ->
controller -> actuator -> plant on one fixed physics step), with every trial's state in arrays
of shape ``(N,)`` so that one numpy operation advances all trials. Per physics step the cost is
a fixed number of array operations whatever ``N`` is, so a batch of a few hundred trials costs
about as much as one trial did in the scalar loop.

What is the same as the per-trial simulator, operation for operation where it matters:

* **plant**: :func:`urbop.sim.plant.step` (rolling resistance with stiction and stopping within
  a step, the centrifugal term of the turning plate, a level error the ball feels and the camera
  does not), ended for a trial when it leaves the plate;
* **actuator**: :class:`urbop.sim.actuator.TiltActuator` in move mode (pick-ups every period
  from the trial's phase, latency, constant-rate moves, tilt and rate limits); servo mode, whose
  twin is the live streamer's envelope and the arm's servo filter, runs per trial
  (:func:`supported`);
* **measurement model**: the exact silhouette centre of the ball through the calibration, plus
  Gaussian pixel noise mapped through the inverse calibration, plus plate-metre noise. The maps
  ``to_plate(to_pixel(x, y))`` and its pixel Jacobian are tabulated once per calibration on a
  5 mm grid from the real functions and interpolated bilinearly (residual below 1 um); the
  noise draws are the per-trial simulator's (``default_rng(seed)``, u then v per frame);
* **camera**: frames on the same whole-step grid, each used after its trial's camera latency;
* **controller**: the PID (:class:`urbop.control.pid.AxisPid`) vectorised over trials, with
  deadband, filtered derivative on the measurement, conditional integration and saturation.
  Any other controller (``lqr``, ``place``) runs as the real per-trial object (its own
  Kalman filter and planner) fed from the batched plant: the same trajectories, less speed-up.

Per-trial parameters (arrays) are those a Monte Carlo study of robustness varies: start, seed
(noise), the arm's phase, ball inertia ``k``, rolling resistance, level error, camera and arm
latency, detector noise; gains per trial for the PID. Everything else (camera rate, physics
step, duration, actuator mode and timing, limits, plate) is shared by a batch; trials that
differ there go in different batches (:func:`batch_key`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from urbop.config import Config
from urbop.errors import ConfigError
from urbop.sim.plant import G

_V_REST = 1e-6  # m/s, as urbop.sim.plant


@dataclass(frozen=True)
class TrialSpec:
    """One trial: the nominal configuration the controller believes, and the world's truth.

    ``cfg`` is the configuration of the trial (controller parameters already applied).
    The fields below are the twin's truth where it differs from ``cfg`` (None: as ``cfg``
    says), so that a ``[mismatch]`` section maps onto them one to one.
    """

    cfg: Config
    start_m: tuple[float, float]
    seed: int
    phase_s: float = 0.0                        # time of the arm's first pick-up (s)
    k: float | None = None                      # ball inertia: x'' = k g sin(tilt)
    rolling_resistance: float | None = None     # deceleration / g
    level_error_rad: tuple[float, float] | None = None
    camera_latency_s: float | None = None
    arm_latency_s: float | None = None
    noise_px: float | None = None
    calibration_scale_error: float = 0.0        # measured = (1 + s) R(theta) (the calibration's reading)
    calibration_rotation_rad: float = 0.0
    detector_noise_px: float = 0.0              # extra detector noise, 1 sigma per axis (px)

    @classmethod
    def from_config(cls, cfg: Config, start_m: tuple[float, float], seed: int, phase_s: float = 0.0
                    ) -> "TrialSpec":
        """The trial of ``cfg`` with its ``[mismatch]`` section as the twin's truth (resolved
        by :func:`urbop.sim.truth.twin_truth`, as the per-trial simulator and ``run --sim``
        resolve it). Refuses, in one line, a ``[mismatch]`` key this twin does not model."""
        from urbop.sim.truth import twin_truth

        unknown = unsupported_mismatch(cfg)
        if unknown:
            raise ConfigError(f"[mismatch] {', '.join(unknown)}: the batch twin does not model "
                              f"{'it' if len(unknown) == 1 else 'them'} (it honours {', '.join(BATCH_MISMATCH)}); "
                              "remove it, or add --render to run the per-trial simulator")
        t = twin_truth(cfg)
        return cls(cfg, start_m, seed, phase_s, k=t.k, rolling_resistance=t.rolling_resistance,
                   level_error_rad=t.level_error_rad, camera_latency_s=t.camera_latency_s,
                   arm_latency_s=t.arm_latency_s, calibration_scale_error=t.calibration_scale_error,
                   calibration_rotation_rad=t.calibration_rotation_rad, detector_noise_px=t.detector_noise_px)


# The [mismatch] keys the batch twin honours: all of urbop.config.MismatchConfig's today. A key
# added there later is refused (TrialSpec.from_config) until the batch twin models it.
BATCH_MISMATCH = ("camera_latency_s", "arm_latency_s", "rolling_resistance", "ball_inertia", "plate_level_error_deg",
                  "calibration_scale_error", "calibration_rotation_deg", "detector_noise_px")


def unsupported_mismatch(cfg: Config) -> list[str]:
    """The [mismatch] keys set away from "no mismatch" that the batch twin does not model."""
    from urbop.config import MismatchConfig

    none = MismatchConfig()
    return [f.name for f in dataclasses.fields(MismatchConfig)
            if f.name not in BATCH_MISMATCH and getattr(cfg.mismatch, f.name) != getattr(none, f.name)]


@dataclass
class TrialTrace:
    """What a trial produced: ball truth at each processed frame's capture time."""

    t_s: np.ndarray          # (n,) capture times, s
    x_m: np.ndarray          # (n,) ball centre, plate frame
    y_m: np.ndarray
    setpoint_m: tuple[float, float]
    fell_off_at_s: float | None

    @property
    def fell_off(self) -> bool:
        return self.fell_off_at_s is not None


def batch_key(cfg: Config) -> tuple:
    """What trials of one batch must share (everything not varied per trial)."""
    return (cfg.sim.duration_s, cfg.sim.physics_dt_s, cfg.camera.fps, cfg.actuator,
            cfg.limits.max_tilt_rate_deg_s, cfg.plate, cfg.camera, cfg.ball.radius_m,
            cfg.sim.measurement_noise_m, cfg.control.setpoint_mm, cfg.control.setpoint)


def supported(cfg: Config) -> str | None:
    """None if the batch twin runs this configuration, else why not (the sweep then uses the
    per-trial simulator)."""
    if cfg.sim.render:
        return "rendering (sim.render = true) needs the per-trial simulator"
    if cfg.control.setpoint != "point":
        return f"set-point {cfg.control.setpoint!r}: the batch twin holds a fixed point"
    if cfg.actuator.mode == "servo":
        # The twin's servo arm is the live path's (the streamer's envelope, the arm's servo
        # filter: urbop.sim.actuator); the batch twin has only the older first-order lag.
        return "servo mode (the live path's streamer and servo arm) needs the per-trial simulator"
    from urbop.sim.truth import twin_truth

    a, dt = cfg.actuator, cfg.sim.physics_dt_s
    period = max(1, round(1.0 / ((a.rate_hz if a.mode == "move" else a.servo_rate_hz) * dt)))
    if int(round(twin_truth(cfg).arm_latency_s / dt)) >= period:
        return "an arm latency of a pick-up period or more needs the per-trial simulator"
    return None


# -- measurement model -------------------------------------------------------------------------
@dataclass(frozen=True)
class MeasurementTable:
    """``to_plate(to_pixel(x, y) + n)`` ~ ``(x, y) + e(x, y) + J(x, y) n`` on a grid.

    ``e`` is what the calibration round trip adds (about a micrometre), ``J`` (m/px) the
    derivative of ``to_plate`` with respect to (u, v). The pixel side may come from a different
    (true) camera than the plate side (the believed calibration): a calibration error.
    """

    x0: float
    dx: float
    y0: float
    dy: float
    values: np.ndarray       # (nx, ny, 6): e_x, e_y, du_x, du_y, dv_x, dv_y

    @classmethod
    def build(cls, believed, true=None, half_m: tuple[float, float] = (0.11, 0.075),
              step_m: float = 0.005) -> "MeasurementTable":
        """From the real calibration functions (``PlateCalibration`` objects); ~1 s."""
        true = true or believed
        gx = np.arange(-half_m[0], half_m[0] + 1e-9, step_m)
        gy = np.arange(-half_m[1], half_m[1] + 1e-9, step_m)
        vals = np.zeros((gx.size, gy.size, 6))
        h = 0.5  # px: central differences over one pixel, well inside the map's smooth scale
        for i, x in enumerate(gx):
            for j, y in enumerate(gy):
                u, v, _ = true.to_pixel(float(x), float(y))
                px, py = believed.to_plate(u, v)
                ux0, uy0 = believed.to_plate(u - h, v)
                ux1, uy1 = believed.to_plate(u + h, v)
                vx0, vy0 = believed.to_plate(u, v - h)
                vx1, vy1 = believed.to_plate(u, v + h)
                vals[i, j] = (px - x, py - y, (ux1 - ux0) / (2 * h), (uy1 - uy0) / (2 * h),
                              (vx1 - vx0) / (2 * h), (vy1 - vy0) / (2 * h))
        return cls(float(gx[0]), step_m, float(gy[0]), step_m, vals)

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear interpolation (clamped at the edges); returns (N, 6)."""
        nx, ny = self.values.shape[:2]
        fx = np.clip((x - self.x0) / self.dx, 0.0, nx - 1.000001)
        fy = np.clip((y - self.y0) / self.dy, 0.0, ny - 1.000001)
        i, j = fx.astype(int), fy.astype(int)
        a, b = (fx - i)[:, None], (fy - j)[:, None]
        v = self.values
        return ((1 - a) * (1 - b) * v[i, j] + a * (1 - b) * v[i + 1, j]
                + (1 - a) * b * v[i, j + 1] + a * b * v[i + 1, j + 1])

    def measure(self, x: np.ndarray, y: np.ndarray, nu_px: np.ndarray, nv_px: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """Measured plate position (m) for true ``x, y`` and pixel noise ``nu, nv`` (px)."""
        t = self.at(x, y)
        return (x + t[:, 0] + t[:, 2] * nu_px + t[:, 4] * nv_px,
                y + t[:, 1] + t[:, 3] * nu_px + t[:, 5] * nv_px)


_TABLES: dict = {}


def measurement_table(cfg: Config) -> MeasurementTable:
    """The table for ``cfg``'s synthetic camera (cached per camera, plate and ball)."""
    key = (cfg.camera, cfg.plate, cfg.ball.radius_m)
    table = _TABLES.get(key)
    if table is None:
        from urbop.sim.camera import synthetic_calibration

        cal = synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
        half = (cfg.plate.size_x_m / 2 + 0.01, cfg.plate.size_y_m / 2 + 0.01)
        table = _TABLES[key] = MeasurementTable.build(cal, half_m=half)
    return table


# -- the vectorised PID ------------------------------------------------------------------------
class BatchPid:
    """:class:`urbop.control.pid.AxisPid` for N trials x 2 axes; gains etc. per trial."""

    def __init__(self, cfgs: Sequence[Config]) -> None:
        from urbop.control.pid import PAPER_GAINS

        def col(f):
            return np.array([f(c) for c in cfgs], dtype=float)[:, None]

        paper = [c.control.pid_preset == "paper" for c in cfgs]
        self.kp = np.where(np.array(paper)[:, None], PAPER_GAINS.kp, col(lambda c: c.control.kp_rad_per_m))
        self.ki = np.where(np.array(paper)[:, None], PAPER_GAINS.ki, col(lambda c: c.control.ki_rad_per_m_s))
        self.kd = np.where(np.array(paper)[:, None], PAPER_GAINS.kd, col(lambda c: c.control.kd_rad_s_per_m))
        self.deadband = col(lambda c: c.control.deadband_m)
        self.tau = 1.0 / (2.0 * math.pi * col(lambda c: c.control.derivative_cutoff_hz))
        self.ilim = col(lambda c: c.control.integral_limit_rad)
        self.max = col(lambda c: math.radians(c.limits.max_tilt_deg))
        n = len(cfgs)
        self.i_term = np.zeros((n, 2))
        self.d_f = np.zeros((n, 2))
        self.last_y = np.full((n, 2), np.nan)
        self.last_t = np.full((n, 1), np.nan)
        self.output = np.zeros((n, 2))

    def update(self, mask: np.ndarray, y: np.ndarray, sp: np.ndarray, t_s: float) -> None:
        """Trials in ``mask`` (N,) take the measurement ``y`` (N, 2) captured at ``t_s``."""
        m = mask[:, None]
        error = sp - y
        error_pi = np.where(np.abs(error) <= self.deadband, 0.0, error)
        dt = t_s - self.last_t
        have = np.isfinite(dt) & (dt > 0)
        dts = np.where(have, dt, 1.0)
        raw = (y - self.last_y) / dts
        alpha = dts / (self.tau + dts)
        d_f = np.where(have, self.d_f + alpha * (raw - self.d_f), self.d_f)
        p = self.kp * error_pi
        d = -self.kd * d_f
        cand = np.clip(self.i_term + self.ki * error_pi * dts, -self.ilim, self.ilim)
        unsat = p + cand + d
        growing = ((unsat > self.max) & (cand > self.i_term)) | ((unsat < -self.max) & (cand < self.i_term))
        i_term = np.where(have & (self.ki > 0) & ~growing, cand, self.i_term)
        out = np.clip(p + i_term + d, -self.max, self.max)
        self.d_f = np.where(m, d_f, self.d_f)
        self.i_term = np.where(m, i_term, self.i_term)
        self.output = np.where(m, out, self.output)
        self.last_y = np.where(m, y, self.last_y)
        self.last_t = np.where(m, t_s, self.last_t)


# -- the batch ---------------------------------------------------------------------------------
def run_batch(trials: Sequence[TrialSpec], *, table: MeasurementTable | None = None,
              vectorise_pid: bool = True) -> list[TrialTrace]:
    """Run ``trials`` (which share :func:`batch_key`) together; one trace per trial."""
    if not trials:
        return []
    cfg0 = trials[0].cfg
    key = batch_key(cfg0)
    for t in trials:
        if batch_key(t.cfg) != key:
            raise ValueError("trials of one batch must share batch_key(cfg)")
        why = supported(t.cfg)
        if why:
            raise ValueError(why)
    n = len(trials)
    sim, act = cfg0.sim, cfg0.actuator
    dt = sim.physics_dt_s
    n_steps = int(round(sim.duration_s / dt))
    frame_period = 1.0 / cfg0.camera.fps
    frame_steps = []
    f = 0
    while True:
        s = int(round(f * frame_period / dt))
        if s > n_steps:
            break
        frame_steps.append(s)
        f += 1
    frame_steps_arr = np.array(frame_steps)
    n_frames = len(frame_steps)
    table = table or measurement_table(cfg0)

    def arr(f, default):
        return np.array([default(t) if f(t) is None else f(t) for t in trials], dtype=float)

    k = arr(lambda t: t.k, lambda t: t.cfg.ball.k)
    resist = arr(lambda t: t.rolling_resistance, lambda t: t.cfg.ball.rolling_resistance) * G
    stiction = np.array([t.cfg.ball.stiction_mps2 for t in trials])
    rest_thresh = np.maximum(stiction, resist)
    lvl = np.array([t.level_error_rad if t.level_error_rad is not None else
                    tuple(math.radians(v) for v in t.cfg.sim.level_error_deg) for t in trials], dtype=float)
    cam_lat = np.array([int(round((t.cfg.camera.latency_s if t.camera_latency_s is None
                                   else t.camera_latency_s) / dt)) for t in trials])
    arm_lat = np.array([int(round((t.cfg.actuator.latency_s if t.arm_latency_s is None
                                   else t.arm_latency_s) / dt)) for t in trials])
    noise_px = arr(lambda t: t.noise_px, lambda t: t.cfg.sim.measurement_noise_px)
    noise_m = sim.measurement_noise_m
    # The controller stamps a detection with its arrival less the latency it believes: off by
    # the true latency less the believed one (as the per-trial simulator's stamp error).
    stamp_err = np.array([(t.cfg.camera.latency_s if t.camera_latency_s is None else t.camera_latency_s)
                          - t.cfg.camera.latency_s for t in trials])
    det_noise = np.array([t.detector_noise_px for t in trials], dtype=float)
    cal_s = 1.0 + np.array([t.calibration_scale_error for t in trials], dtype=float)
    cal_c = np.cos([t.calibration_rotation_rad for t in trials])
    cal_n = np.sin([t.calibration_rotation_rad for t in trials])
    cal_off = bool(np.any(cal_s != 1.0) or np.any(cal_n != 0.0))
    hz = act.rate_hz if act.mode == "move" else act.servo_rate_hz
    period = max(1, round(1.0 / (hz * dt)))
    if np.any(arm_lat >= period):
        raise ValueError("the batch twin needs the arm latency below one pick-up period")
    next_pick = np.array([max(0, round(t.phase_s / dt)) for t in trials], dtype=np.int64)
    max_tilt = math.radians(cfg0.limits.max_tilt_deg)
    if any(t.cfg.limits.max_tilt_deg != cfg0.limits.max_tilt_deg for t in trials):
        raise ValueError("trials of one batch must share the tilt limit")
    rate_lim = math.radians(cfg0.limits.max_tilt_rate_deg_s) * dt
    seg_steps = max(1, round(act.move_time_s / dt))
    alpha_servo = 1.0 if act.servo_lookahead_s <= 0 else 1.0 - math.exp(-dt / act.servo_lookahead_s)
    sp = np.array([cfg0.control.setpoint_mm[0] / 1000.0, cfg0.control.setpoint_mm[1] / 1000.0])

    # Noise: the per-trial simulator's draws, in its order per frame: u, v, [the extra detector
    # noise's u, v,] [plate x, plate y]; here as columns u, v, extra u, extra v, x, y (0: not drawn).
    noise = np.zeros((n_frames, n, 6))
    for j, t in enumerate(trials):
        cols_j = [0, 1] + ([2, 3] if det_noise[j] > 0 else []) + ([4, 5] if noise_m > 0 else [])
        noise[:, j, cols_j] = np.random.default_rng(t.seed).standard_normal((n_frames, len(cols_j)))

    # Controllers.
    pid_mask = np.array([vectorise_pid and t.cfg.control.controller == "pid" for t in trials])
    pid = BatchPid([t.cfg for t in trials]) if pid_mask.any() else None
    objects = {}
    if not pid_mask.all():
        from urbop.control.controller import make_controller

        for idx in np.nonzero(~pid_mask)[0]:
            c = make_controller(trials[idx].cfg)
            c.reset()
            objects[int(idx)] = c
    from urbop.control.controller import Measurement

    # State: position and velocity (N, 2), plate frame.
    pos = np.array([t.start_m for t in trials], dtype=float).reshape(n, 2)
    vel = np.array([t.cfg.sim.start_velocity_mm_s for t in trials], dtype=float).reshape(n, 2) / 1000.0
    kc = k[:, None]
    resist_c = resist[:, None]
    any_resist = bool(np.any(resist > 0) or np.any(stiction > 0))
    half = np.array([cfg0.plate.size_x_m / 2.0, cfg0.plate.size_y_m / 2.0])
    tilt = np.zeros((n, 2))
    mailbox = np.zeros((n, 2))
    has_mail = np.zeros(n, dtype=bool)    # a trial's mailbox is empty until its first command
    never = np.iinfo(np.int64).max // 4
    pend_step = np.full(n, never, dtype=np.int64)
    pend_target = np.zeros((n, 2))
    seg_from = np.zeros((n, 2))
    seg_to = np.zeros((n, 2))
    seg_start = np.full(n, -(10 ** 9), dtype=np.int64)
    last_target = np.full((n, 2), np.nan)
    last_taken = np.full(n, np.nan)
    cmd = np.zeros((n, 2))
    alive = np.ones(n, dtype=bool)
    fell_at = np.full(n, np.nan)
    cap = np.zeros((n_frames, n, 2))
    meas = np.zeros((n_frames, n, 2))
    processed = np.zeros((n_frames, n), dtype=bool)
    next_proc = np.zeros(n, dtype=np.int64)   # index of the next frame each trial processes
    frame_steps_pad = np.concatenate([frame_steps_arr, [never]])
    due_step = frame_steps_pad[next_proc] + cam_lat   # when each trial's next frame is due
    next_frame = 0
    cols = np.arange(n)
    next_pick_min = int(next_pick.min())
    pend_min = never
    sp2 = sp[None, :]

    i = 0
    for i in range(n_steps + 1):
        if next_frame < n_frames and i == frame_steps[next_frame]:
            fi = next_frame
            cap[fi] = pos
            nz = noise[fi]
            mx, my = table.measure(pos[:, 0], pos[:, 1], noise_px * nz[:, 0] + det_noise * nz[:, 2],
                                   noise_px * nz[:, 1] + det_noise * nz[:, 3])
            if cal_off:
                # A calibration a little off (scale, rotation about the centre) misplaces every detection.
                mx, my = cal_s * (cal_c * mx - cal_n * my), cal_s * (cal_n * mx + cal_c * my)
            if noise_m > 0:
                mx, my = mx + noise_m * nz[:, 4], my + noise_m * nz[:, 5]
            meas[fi, :, 0], meas[fi, :, 1] = mx, my
            next_frame += 1
            due_step = np.where(next_proc < next_frame, frame_steps_pad[next_proc] + cam_lat, never)
        # Detections whose latency has passed (the same step for all when latencies agree).
        while i >= due_step.min():
            due = (due_step <= i) & alive
            if not due.any():
                due_step = np.where(alive, due_step, never)
                continue
            fidx = np.minimum(next_proc, n_frames - 1)
            if pid is not None:
                for fval in np.unique(fidx[due & pid_mask]):
                    m = due & pid_mask & (fidx == fval)
                    pid.update(m, meas[fval], sp2, float(frame_steps_arr[fval] * dt))
                cmd = np.where((due & pid_mask)[:, None], pid.output, cmd)
            for idx, c in objects.items():
                if not due[idx]:
                    continue
                fv = int(fidx[idx])
                lt = None if not np.isfinite(last_taken[idx]) else (float(last_target[idx, 0]), float(last_target[idx, 1]))
                m_ = Measurement(float(frame_steps_arr[fv] * dt + stamp_err[idx]),
                                 (float(meas[fv, idx, 0]), float(meas[fv, idx, 1])),
                                 (float(tilt[idx, 0]), float(tilt[idx, 1])), now_s=i * dt,
                                 next_pickup_s=float(next_pick[idx]) * dt, target_tilt_rad=lt,
                                 target_taken_s=None if lt is None else float(last_taken[idx]))
                cmd[idx] = c.update(m_).tilt_rad
            processed[fidx[due], cols[due]] = True
            next_proc = np.where(due, next_proc + 1, next_proc)
            due_step = np.where(alive & (next_proc < next_frame), frame_steps_pad[next_proc] + cam_lat, never)
            has_mail = has_mail | due
            mailbox = np.where(due[:, None], cmd, mailbox)
        if i == n_steps:
            break
        # Actuator (TiltActuator.step for all trials); pick-ups come every ~period steps.
        if i >= next_pick_min:
            pick = i >= next_pick
            next_pick = np.where(pick, next_pick + period, next_pick)
            next_pick_min = int(next_pick.min())
            take = pick & has_mail
            if take.any():
                tgt = np.clip(mailbox, -max_tilt, max_tilt)
                pend_step = np.where(take, i + arm_lat, pend_step)
                pend_target = np.where(take[:, None], tgt, pend_target)
                last_target = np.where(take[:, None], tgt, last_target)
                last_taken = np.where(take, i * dt, last_taken)
                pend_min = int(pend_step.min())
        if i >= pend_min:
            start = pend_step <= i
            s2 = start[:, None]
            if act.mode == "move":
                seg_from = np.where(s2, tilt, seg_from)
                seg_start = np.where(start, i, seg_start)
            seg_to = np.where(s2, pend_target, seg_to)
            pend_step = np.where(start, never, pend_step)
            pend_min = int(pend_step.min())
        before = tilt
        if act.mode == "move":
            new = seg_from + (seg_to - seg_from) * np.minimum(1.0, (i + 1 - seg_start) / seg_steps)[:, None]
        else:
            new = before + (seg_to - before) * alpha_servo
        delta = np.clip(new - before, -rate_lim, rate_lim)
        tilt = before + delta
        rate = delta / dt
        # Plant (urbop.sim.plant.step for all trials).
        acc = kc * (G * np.sin(0.5 * (before + tilt) + lvl) + pos * rate * rate)
        if any_resist:
            speed = np.sqrt(vel[:, 0] * vel[:, 0] + vel[:, 1] * vel[:, 1])
            a_drive = np.sqrt(acc[:, 0] * acc[:, 0] + acc[:, 1] * acc[:, 1])
            rest = speed <= _V_REST
            stop = (speed <= resist * dt) & (a_drive <= rest_thresh)
            if rest.any() or stop.any():
                hold = rest & (a_drive <= rest_thresh)
                stop = stop & ~rest
                safe_a = np.where(a_drive > 0, a_drive, 1.0)[:, None]
                safe_s = np.where(rest, 1.0, speed)[:, None]
                acc = acc - resist_c * np.where(rest[:, None], acc / safe_a, vel / safe_s)
                t_stop = (np.where(stop, speed, 0.0) / np.where(resist > 0, resist, 1.0))[:, None]
                s2 = stop[:, None]
                new_pos = np.where(s2, pos + vel * t_stop / 2.0, pos + vel * dt + 0.5 * acc * dt * dt)
                new_vel = np.where(s2, 0.0, vel + acc * dt)
                h2 = hold[:, None]
                pos = np.where(h2, pos, new_pos)
                vel = np.where(h2, 0.0, new_vel)
            else:
                acc = acc - resist_c * vel / speed[:, None]
                pos = pos + vel * dt + 0.5 * acc * dt * dt
                vel = vel + acc * dt
        else:
            pos = pos + vel * dt + 0.5 * acc * dt * dt
            vel = vel + acc * dt
        # A trial off the plate ends (its state goes on, unused, so the batch keeps its shape).
        off = (np.abs(pos) > half).any(axis=1)
        if off.any():
            newly = off & alive
            if newly.any():
                fell_at = np.where(newly, (i + 1) * dt, fell_at)
                alive = alive & ~newly
                due_step = np.where(alive, due_step, never)
                if not alive.any():
                    break
    cap_x, cap_y = cap[:, :, 0], cap[:, :, 1]
    out = []
    times = frame_steps_arr * dt
    for j in range(n):
        sel = processed[:, j]
        out.append(TrialTrace(times[sel], cap_x[sel, j], cap_y[sel, j], (float(sp[0]), float(sp[1])),
                              None if math.isnan(fell_at[j]) else float(fell_at[j])))
    return out


def trial_config(cfg: Config, spec: TrialSpec) -> Config:
    """The configuration of the per-trial simulator that reproduces ``spec`` (for validation
    and for trials the batch twin does not run)."""
    sim = dataclasses.replace(cfg.sim, seed=spec.seed, render=cfg.sim.render,
                              start_mm=(spec.start_m[0] * 1000.0, spec.start_m[1] * 1000.0))
    return dataclasses.replace(cfg, sim=sim)
