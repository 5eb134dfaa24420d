"""What the controller knows about the arm's timing, and the tilt it will apply.

The streamer (the simulator's actuator model, or the live streamer thread) takes the newest
tilt from a mailbox at its own pick-up times. A controller that wants to compensate the delay
needs to know when its command will take effect and how the plate moves until then. That
knowledge comes in two parts:

* :class:`ActuatorTiming`, from the configuration: mode, period, move time, latency, servo
  lookahead, rate limit.
* per measurement (:class:`~urbop.control.controller.Measurement`): the tilt the arm reports
  now, the target it took at its last pick-up and when, and its next pick-up time.

From these, :func:`committed_knots` gives the tilt from now until the next pick-up takes effect
and :func:`command_knots` the motion a new command starts then, as piecewise-linear knots
``(t_s, (tilt_x, tilt_y))`` (rad). Nothing here assumes simulated time.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from urbop.config import ActuatorConfig, LimitsConfig, RobotConfig

XY = tuple[float, float]
Knot = tuple[float, XY]

SERVO_PLAN_STEP_S = 0.002   # the servo lag is planned in steps this long

# -- the live path's servo arm (what the twin's servo actuator does, urbop.sim.actuator) -------
SERVO_RESPONSES = ("live", "lag")
SERVO_T_MAX_S = 0.008       # the servoj time the streamer sends: min(tick, this) (urbop.robot.streamer)
# The live streamer judges each servo step over the time since the previous command was handed to
# ur_rtde's worker process (never more than a tick): a tick less that hand-over. Its rate-limited
# steps on the virtual UR3e are 6.7-7.0 ms of rate per 8 ms tick without jitter, and less with it:
# 1.7 ms fits three live runs best (urbop.experiments.servo_twin, machine load about 10). So the
# sent target slews at (tick - hand-over) / tick of the rate limit: about 47 deg/s of 60 at 125 Hz.
STREAM_HANDOVER_S = 0.0017


def servo_filter_w(lookahead_s: float, gain: float) -> float:
    """The virtual UR3e's servo filter frequency (rad/s) for a servoL lookahead and gain, each
    clamped to servoL's range as the arm clamps them (:class:`urbop.sim.vurc.arm.Servo`)."""
    lookahead = min(max(lookahead_s, 0.03), 0.2)
    return (2.0 / lookahead) * math.sqrt(min(max(gain, 100.0), 2000.0) / 300.0)


def servo_arm_lag_s(actuator: ActuatorConfig, robot: RobotConfig = RobotConfig()) -> float:
    """How far the plate lags the sent servo target on a ramp (s): the transport
    (``servo_transport_s``), the set-point's ramp over the servoj time, and the servo filter's
    ``2 / w`` (about 34 ms at 125 Hz with the defaults)."""
    tick = 1.0 / actuator.servo_rate_hz
    return (actuator.servo_transport_s + min(tick, SERVO_T_MAX_S)
            + 2.0 / servo_filter_w(actuator.servo_lookahead_s, robot.servo_gain))


def servo_slew_rate_rad_s(actuator: ActuatorConfig, limits: LimitsConfig) -> float:
    """The rate the live streamer slews the sent target at (rad/s, the tilt vector's): the rate
    limit over (tick - hand-over) per tick, see :data:`STREAM_HANDOVER_S`."""
    tick = 1.0 / actuator.servo_rate_hz
    return math.radians(limits.max_tilt_rate_deg_s) * max(0.0, tick - STREAM_HANDOVER_S) / tick


@dataclass(frozen=True)
class ActuatorTiming:
    mode: str                 # "move" | "servo"
    period_s: float           # between pick-ups
    move_time_s: float        # move mode: each move takes this long
    latency_s: float          # pick-up to motion starting
    lookahead_s: float        # servo mode: first-order time constant
    max_rate_rad_s: float
    max_tilt_rad: float
    # servo mode: False, a first-order lag of ``lookahead_s`` (the lqr's and place's model);
    # True, the live path's arm: the sent target slews at ``max_rate_rad_s`` towards the target
    # and the plate follows it ``latency_s`` later (:func:`servo_slew_timing`; the mpc's model)
    servo_slew: bool = False

    @classmethod
    def from_config(cls, actuator: ActuatorConfig, limits: LimitsConfig) -> "ActuatorTiming":
        hz = actuator.rate_hz if actuator.mode == "move" else actuator.servo_rate_hz
        return cls(actuator.mode, 1.0 / hz, actuator.move_time_s, actuator.latency_s,
                   actuator.servo_lookahead_s, math.radians(limits.max_tilt_rate_deg_s),
                   math.radians(limits.max_tilt_deg))

    def describe(self) -> dict:
        d = {"mode": self.mode, "period_s": self.period_s, "latency_s": self.latency_s}
        if self.mode == "move":
            d["move_time_s"] = self.move_time_s
        elif self.servo_slew:
            d["servo_model"] = "the sent target slews at the rate, the plate follows it latency_s later"
            d["slew_rate_rad_s"] = self.max_rate_rad_s
        else:
            d["lookahead_s"] = self.lookahead_s
        return d


def servo_accel_lag_s(actuator: ActuatorConfig, limits: LimitsConfig) -> float:
    """How far the streamer's sent target falls behind a slew at the full rate while it gets up
    to that rate (s): each tick's rate grows by at most the acceleration limit times the tick's
    judged time (tick - hand-over), so tick k is (1 - v_k / v_max) of a full step short. 21 ms at
    125 Hz (7 ticks to full rate), 7 ms at 30 Hz (two)."""
    tick = 1.0 / actuator.servo_rate_hz
    judged = max(1e-9, tick - STREAM_HANDOVER_S)
    v_max = math.radians(limits.max_tilt_rate_deg_s)
    dv = math.radians(limits.max_tilt_accel_deg_s2) * judged
    if dv <= 0:
        return 0.0
    lag, k = 0.0, 1
    while k * dv < v_max:
        lag += (1.0 - k * dv / v_max) * tick
        k += 1
    return lag


def servo_slew_timing(timing: ActuatorTiming, actuator: ActuatorConfig, limits: LimitsConfig,
                      robot: RobotConfig) -> ActuatorTiming:
    """The live path's servo arm as the controller models it: the streamer slews the sent target
    towards the newest request at :func:`servo_slew_rate_rad_s`, and the plate follows the sent
    target :func:`servo_arm_lag_s` later (the arm's transport, set-point ramp and filter taken
    as a delay, exact on ramps), plus the lag the acceleration limit puts on the start of each
    slew (:func:`servo_accel_lag_s`)."""
    rate = servo_slew_rate_rad_s(actuator, limits)
    start_lag = servo_accel_lag_s(actuator, limits)
    return dataclasses.replace(timing, latency_s=servo_arm_lag_s(actuator, robot) + start_lag,
                               max_rate_rad_s=rate, servo_slew=True)


def _clamp(t: XY, lim: float) -> XY:
    return (min(lim, max(-lim, t[0])), min(lim, max(-lim, t[1])))


def _linear_knots(t0: float, start: XY, target: XY, durations: tuple[float, float]) -> list[Knot]:
    """Each axis linear from ``start`` at ``t0`` to ``target`` in its own duration."""
    d_short, d_long = sorted(durations)
    if d_long <= 0:
        return [(t0, target)]
    out: list[Knot] = []
    if d_long - d_short > 1e-9 and d_short > 0:
        t = t0 + d_short
        mid = []
        for a in (0, 1):
            f = 1.0 if durations[a] <= 0 else min(1.0, (t - t0) / durations[a])
            mid.append(start[a] + f * (target[a] - start[a]))
        out.append((t, (mid[0], mid[1])))
    out.append((t0 + d_long, target))
    return out


def _ramp_knots(t0: float, start: XY, target: XY, timing: ActuatorTiming) -> list[Knot]:
    """A move from ``start`` at ``t0``: linear per axis in the move time, or slower where
    the rate limit binds (the arm then moves at its limit)."""
    d = []
    for a in (0, 1):
        dur = timing.move_time_s
        if timing.max_rate_rad_s > 0:
            dur = max(dur, abs(target[a] - start[a]) / timing.max_rate_rad_s)
        d.append(dur)
    return _linear_knots(t0, start, target, (d[0], d[1]))


def _lag_knots(t0: float, start: XY, target: XY, t_end: float, timing: ActuatorTiming) -> list[Knot]:
    """Servo tracking from ``start`` at ``t0`` towards ``target`` until ``t_end``."""
    out: list[Knot] = []
    tau = timing.lookahead_s
    tilt = list(start)
    t = t0
    while t < t_end - 1e-12:
        h = min(SERVO_PLAN_STEP_S, t_end - t)
        alpha = 1.0 if tau <= 0 else 1.0 - math.exp(-h / tau)
        for a in (0, 1):
            delta = (target[a] - tilt[a]) * alpha
            if timing.max_rate_rad_s > 0:
                lim = timing.max_rate_rad_s * h
                delta = min(lim, max(-lim, delta))
            tilt[a] += delta
        t += h
        out.append((t, (tilt[0], tilt[1])))
        if abs(tilt[0] - target[0]) < 1e-7 and abs(tilt[1] - target[1]) < 1e-7:
            break
    return out


def committed_knots(timing: ActuatorTiming, now_s: float, applied: XY, target: XY | None,
                    target_taken_s: float | None, until_s: float) -> list[Knot]:
    """Tilt knots after ``now_s`` up to ``until_s``, if no new target takes effect before.

    ``applied`` is the tilt reported now; ``target`` the one taken at ``target_taken_s`` (None:
    none taken yet, the plate holds).
    """
    if target is None or target_taken_s is None:
        return [(until_s, applied)] if until_s > now_s else []
    start = target_taken_s + timing.latency_s
    knots: list[Knot] = []
    if timing.mode == "move":
        if now_s < start:
            knots.append((start, applied))
            knots.extend(_ramp_knots(start, applied, target, timing))
        else:
            # Part-way through the move (or done): linear from here, ending when the move
            # ends, or later if the rest is faster than the rate limit allows.
            d = []
            for a in (0, 1):
                rest = max(0.0, start + timing.move_time_s - now_s)
                if timing.max_rate_rad_s > 0:
                    rest = max(rest, abs(target[a] - applied[a]) / timing.max_rate_rad_s)
                d.append(rest)
            knots.extend(k for k in _linear_knots(now_s, applied, target, (d[0], d[1])) if k[0] > now_s)
    elif timing.servo_slew:
        # The streamer has been slewing the sent target towards this target since it first took
        # it (a frame ago or more: it takes it again every tick); the plate, latency behind the
        # sent target, goes on towards it at the rate from where it is.
        # (Per axis at the slew's rate: the streamer's straight line at the vector's rate was
        # tried and did worse in the 30 Hz benchmark, 1 cm worst 1.20 s instead of 0.73 s.)
        knots.extend(_ramp_knots(now_s, applied, target, dataclasses.replace(timing, move_time_s=0.0)))
    else:
        t0 = max(now_s, start)
        if t0 > now_s:
            knots.append((t0, applied))
        knots.extend(_lag_knots(t0, applied, target, until_s, timing))
    knots = [k for k in knots if k[0] <= until_s]
    if not knots or knots[-1][0] < until_s:
        last = knots[-1][1] if knots else applied
        knots.append((until_s, last))
    return knots


def command_knots(timing: ActuatorTiming, start_s: float, from_tilt: XY, command: XY,
                  horizon_s: float) -> list[Knot]:
    """The motion a command taken at a pick-up makes from ``start_s`` (= pick-up + latency)."""
    cmd = _clamp(command, timing.max_tilt_rad)
    if timing.mode == "move":
        return _ramp_knots(start_s, from_tilt, cmd, timing)
    if timing.servo_slew:
        return _ramp_knots(start_s, from_tilt, cmd, dataclasses.replace(timing, move_time_s=0.0))
    return _lag_knots(start_s, from_tilt, cmd, start_s + horizon_s, timing)
