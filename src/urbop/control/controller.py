"""The controller interface the sim, live runs and replay share, and its factory.

A controller takes one :class:`Measurement` per camera frame (found or not, with its capture
timestamp and the tilt the arm reports as applied) and returns the tilt to command next. The
command goes to the streamer's mailbox; the streamer takes the newest at its own pick-up times.

Timing flows in explicitly, so that nothing assumes simulated time: ``now_s`` is when the
controller runs (capture time + camera latency), ``next_pickup_s`` when the streamer will next
take a target, ``target_tilt_rad``/``target_taken_s`` the target it took last and when. The
arm's period, move time and latency come from the configuration
(:class:`~urbop.control.actuation.ActuatorTiming`). A source that cannot say (e.g. a replay
without timing) leaves them ``None``: the controller then assumes its command is taken now.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Protocol

from urbop.config import Config
from urbop.control.setpoints import Setpoint, make_setpoint
from urbop.errors import ConfigError

if TYPE_CHECKING:
    from urbop.control.estimator import EstimatorConfig

XY = tuple[float, float]


@dataclass(frozen=True)
class Measurement:
    t_s: float                                  # capture time, s (sim clock or monotonic)
    xy_m: tuple[float, float] | None            # ball centre on the plate; None: not found
    applied_tilt_rad: tuple[float, float] = (0.0, 0.0)  # as the arm reports it now
    now_s: float | None = None                  # when the controller runs (None: = t_s)
    next_pickup_s: float | None = None          # the streamer's next pick-up from the mailbox
    target_tilt_rad: tuple[float, float] | None = None  # the target it took at its last pick-up
    target_taken_s: float | None = None         # when it took it


def finite_measurement(meas: Measurement) -> Measurement | None:
    """The measurement with a non-finite ball position turned into "not found"; None when its
    times or tilts are not finite (nothing in it can be used, and no controller state may take
    it in: one NaN in an integrator or a filter would poison every later command)."""
    def finite(v) -> bool:
        return v is None or all(math.isfinite(float(c)) for c in (v if isinstance(v, tuple) else (v,)))

    try:
        ok = (math.isfinite(float(meas.t_s)) and finite(tuple(meas.applied_tilt_rad)) and finite(meas.now_s)
              and finite(meas.next_pickup_s) and finite(meas.target_taken_s)
              and finite(None if meas.target_tilt_rad is None else tuple(meas.target_tilt_rad)))
        xy_ok = meas.xy_m is None or finite(tuple(meas.xy_m))
    except (TypeError, ValueError):
        return None
    if not ok:
        return None
    return meas if xy_ok else replace(meas, xy_m=None)


@dataclass(frozen=True)
class ControlOutput:
    tilt_rad: tuple[float, float]               # command, within the tilt limit
    est_xy_m: tuple[float, float]               # the controller's idea of the ball position
    est_v_mps: tuple[float, float]


class BallController(Protocol):
    name: str

    def reset(self) -> None: ...

    def update(self, meas: Measurement) -> ControlOutput: ...

    def describe(self) -> dict[str, Any]: ...


def make_setpoint_from(cfg: Config) -> Setpoint:
    c = cfg.control
    return make_setpoint(c.setpoint, (c.setpoint_mm[0] / 1000.0, c.setpoint_mm[1] / 1000.0),
                         c.path_radius_mm / 1000.0, c.path_period_s,
                         (cfg.plate.size_x_m / 2.0, cfg.plate.size_y_m / 2.0))


def estimator_config(cfg: Config) -> "EstimatorConfig":
    from urbop.control.estimator import EstimatorConfig

    c = cfg.control
    return EstimatorConfig(
        b_mps2_per_rad=cfg.ball.k * 9.81, meas_sigma_m=c.kf_meas_sigma_m,
        accel_sigma_mps2=c.kf_accel_sigma_mps2, init_speed_sigma_mps=c.kf_init_speed_sigma_mps,
        gate_sigma=c.kf_gate_sigma,
        reacquire_frames=c.kf_reacquire_frames, lost_timeout_s=c.lost_timeout_s,
        estimate_bias=c.kf_bias, bias_sigma_mps2=c.kf_bias_sigma_mps2,
        bias_init_sigma_mps2=c.kf_bias_init_sigma_mps2,
        bias_limit_mps2=cfg.ball.k * 9.81 * math.sin(math.radians(c.kf_bias_limit_deg)),
        estimate_friction=c.kf_friction, friction_init_sigma_mps2=c.kf_friction_init_sigma * 9.81,
        friction_sigma_mps2=c.kf_friction_sigma * 9.81, friction_gate_speed_mps=c.kf_friction_gate_speed_mps,
        estimate_gain=c.kf_gain, gain_init_sigma=c.kf_gain_init_sigma,
        rolling_decel_mps2=c.model_rolling_resistance * 9.81, rolling_speed_mps=c.friction_speed_mps,
        centrifugal_k=cfg.ball.k)


def make_controller(cfg: Config) -> BallController:
    """Build the configured controller (``control.controller``: pid | place | lqr | mpc).

    ``control.pid_preset = 'paper'`` gives the PID the UR3e paper's gains (Kp 1.4, Ki 0.13,
    Kd 3.7) in SI through the fitted paper unit, instead of the three gain keys.
    """
    from urbop.control.actuation import ActuatorTiming

    c = cfg.control
    setpoint = make_setpoint_from(cfg)
    max_tilt = math.radians(cfg.limits.max_tilt_deg)
    if c.controller == "pid":
        from urbop.control.pid import PAPER_GAINS, PidController, PidGains

        preset = None if c.pid_preset == "none" else c.pid_preset
        gains = PAPER_GAINS if preset == "paper" else PidGains(c.kp_rad_per_m, c.ki_rad_per_m_s, c.kd_rad_s_per_m)
        return PidController(gains, max_tilt, c.deadband_m, c.derivative_cutoff_hz, c.integral_limit_rad,
                             setpoint, preset=preset)
    if c.pid_preset != "none":
        raise ConfigError(f"'control.pid_preset' = {c.pid_preset!r} needs controller 'pid', not {c.controller!r}")
    from urbop.control.statefb import StateFeedbackController

    timing = ActuatorTiming.from_config(cfg.actuator, cfg.limits)
    pickup_period_s = timing.period_s
    if timing.mode == "servo" and timing.period_s < 1.0 / cfg.camera.fps:
        # A new command comes once per camera frame, whatever the servo rate: design and plan
        # at the frame period (a 1 s plan at 125 Hz would be 125 moves, ~30 ms per frame).
        timing = dataclasses.replace(timing, period_s=1.0 / cfg.camera.fps)
    if c.controller == "mpc":
        # The mpc plans the live path's servo arm: the streamer's slew, the arm's lag behind it.
        from urbop.control.actuation import servo_slew_timing

        timing = servo_slew_timing(timing, cfg.actuator, cfg.limits, cfg.robot)
    poles = tuple(c.place_poles_per_s)
    if c.controller == "place" and (any(p >= 0 for p in poles) or poles[0] == poles[1]):
        raise ConfigError(f"'control.place_poles_per_s' = {list(poles)}: expected two different "
                          f"negative numbers (1/s)")
    return StateFeedbackController(
        c.controller, cfg.ball.k * 9.81, timing, estimator_config(cfg), place_poles=poles,
        lqr_weights=((c.mpc_q_pos_per_m2, c.mpc_q_vel_s2_per_m2, c.mpc_r_per_rad2) if c.controller == "mpc" else
                     (c.lqr_q_pos_per_m2,
                      c.lqr_servo_q_vel_s2_per_m2 if timing.mode == "servo" else c.lqr_q_vel_s2_per_m2,
                      c.lqr_servo_r_per_rad2 if timing.mode == "servo" else c.lqr_r_per_rad2)), setpoint=setpoint,
        friction_compensation=c.friction_compensation, lqr_horizon_s=c.lqr_horizon_s,
        rest_band_m=c.rest_band_m, rest_speed_mps=c.rest_speed_mps,
        stuck_integral_rad_per_m_s=(c.stuck_integral_place_rad_per_m_s if c.controller == "place"
                                    else c.stuck_integral_rad_per_m_s),
        stuck_integral_limit_rad=c.stuck_integral_limit_rad,
        stuck_speed_mps=c.stuck_speed_mps, stuck_band_m=c.stuck_band_m,
        friction_cycle_cut=c.friction_cycle_cut,
        latency_bank_s=c.kf_latency_bank_s, pickup_period_s=pickup_period_s,
        learn_arm_latency=c.learn_arm_latency, arm_latency_max_s=c.learn_arm_latency_max_s)
