"""The arm as a tilt actuator, in simulated time.

Two modes, as the robot streamer drives the real arm:

* ``move``: every ``1 / rate_hz`` s the newest tilt target is taken from the mailbox; after
  ``latency_s`` the plate moves from where it is to the target at constant rate, taking
  ``move_time_s`` (the paper: 3 Hz, 0.3 s; servoL with ``t = move_time`` behaves like this).
* ``servo`` (``servo_response = "live"``, the default): what the live path does. Every
  ``1 / servo_rate_hz`` s (a streamer tick) the newest target is taken and shaped by the live
  streamer's own :class:`~urbop.robot.safety.SafetyEnvelope` (``robot.servo_ramp_s`` first, as the
  streamer does): the sent target slews towards it at the tilt vector's rate limit, under the
  acceleration limit, braking so as to stop at it. ``servo_transport_s`` later (RTDE transport,
  the controller's cycle, the read-back) the arm's servoL takes the sent target: its set-point
  ramps to it over ``min(tick, 8 ms)`` (the servoj time the streamer sends) and the plate follows
  the set-point through the virtual UR3e's critically damped filter,
  ``w = (2 / lookahead) sqrt(gain / 300)`` (:class:`urbop.sim.vurc.arm.Servo`; lookahead and gain
  clamped to servoL's ranges). ``servo_response = "lag"`` is the older model: the plate tracks
  the target as a first-order lag of ``servo_lookahead_s``, each axis's rate clipped, ``latency_s``
  after the pick-up; it is what :func:`urbop.control.model.servo_model` discretises, and its
  tests use it.

Targets are clamped to the tilt limit here as well, as the arm's envelope would, so a
controller bug can never drive the simulated plate past it. Times are whole physics steps.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from urbop.config import ActuatorConfig, LimitsConfig, RobotConfig
from urbop.control.actuation import (SERVO_RESPONSES, SERVO_T_MAX_S, STREAM_HANDOVER_S,  # noqa: F401
                                     servo_arm_lag_s, servo_filter_w)
from urbop.robot.safety import EnvelopeLimits, SafetyEnvelope


def twin_actuator(cfg, arm_latency_s: float, dt: float, phase_s: float = 0.0) -> "TiltActuator":
    """The twin's arm for a configuration, with its true arm latency (``[mismatch]``; the
    controller keeps the nominal ``latency_s``): in servo mode the difference, true minus
    nominal, is added to the transport before the arm's servo."""
    a = cfg.actuator
    extra = arm_latency_s - a.latency_s
    a = dataclasses.replace(a, latency_s=arm_latency_s, servo_transport_s=max(0.0, a.servo_transport_s + extra))
    return TiltActuator(a, cfg.limits, dt, phase_s=phase_s, robot=cfg.robot)


@dataclass
class TiltActuator:
    cfg: ActuatorConfig
    limits: LimitsConfig
    dt: float
    phase_s: float = 0.0          # time of the first target pick-up
    tilt: list[float] = field(default_factory=lambda: [0.0, 0.0])
    rate: list[float] = field(default_factory=lambda: [0.0, 0.0])
    robot: RobotConfig = field(default_factory=RobotConfig)   # servo gain and ramp of the live streamer
    servo_response: str = "live"  # servo mode: "live" (the streamer and the arm) or "lag" (see module doc)
    stream_handover_s: float = STREAM_HANDOVER_S   # servo mode, live: see STREAM_HANDOVER_S

    def __post_init__(self) -> None:
        if self.servo_response not in SERVO_RESPONSES:
            raise ValueError(f"servo_response must be one of {SERVO_RESPONSES}, got {self.servo_response!r}")
        self._mailbox: tuple[float, float] | None = None
        self._seq = 0
        self._max = math.radians(self.limits.max_tilt_deg)
        self._max_rate = math.radians(self.limits.max_tilt_rate_deg_s)
        hz = self.cfg.rate_hz if self.cfg.mode == "move" else self.cfg.servo_rate_hz
        self._period_steps = max(1, round(1.0 / (hz * self.dt)))
        self._next_pick = max(0, round(self.phase_s / self.dt))
        self._latency_steps = round(self.cfg.latency_s / self.dt)
        self._pending: list[tuple[int, tuple[float, float]]] = []   # (start step, target)
        # move mode: current segment
        self._seg_from = (0.0, 0.0)
        self._seg_to = (0.0, 0.0)
        self._seg_start = 0
        self._seg_steps = 0
        self._servo_target = (0.0, 0.0)
        self.targets_taken = 0
        self.last_target: tuple[float, float] | None = None   # the target taken last ...
        self.last_taken_s: float | None = None                # ... and when (s)
        self._live = self.cfg.mode == "servo" and self.servo_response == "live"
        self.sent_tilt: tuple[float, float] = (0.0, 0.0)   # servo, live: the streamer's last sent target
        if self._live:
            tick = self._period_steps * self.dt
            self._envelope = SafetyEnvelope(EnvelopeLimits.from_config(self.limits), None)
            self._shape_dt = max(1e-6, tick - self.stream_handover_s)
            self._ramp_in_s = self.robot.servo_ramp_s
            self._ramp_from = (0.0, 0.0)
            self._ramp_to = (0.0, 0.0)
            self._ramp_start = 0
            self._ramp_seq = -1
            self._transport_steps = max(0, round(self.cfg.servo_transport_s / self.dt))
            self._sp_steps = max(1, round(min(tick, SERVO_T_MAX_S) / self.dt))   # servoj time t
            self._w = servo_filter_w(self.cfg.servo_lookahead_s, self.robot.servo_gain)
            self._sent: list[tuple[int, tuple[float, float]]] = []   # (arrival step, sent target)
            self._arm_pending: tuple[float, float] | None = None
            self._sp = [0.0, 0.0]          # the arm's servo set-point ...
            self._sp_from = [0.0, 0.0]
            self._sp_goal = [0.0, 0.0]
            self._sp_t = 0                 # ... and its ramp (steps into it)
            self._vel = [0.0, 0.0]         # the filter's rate state

    def command(self, tilt_xy: tuple[float, float]) -> None:
        """Put the newest target in the mailbox (replacing any not yet taken)."""
        self._mailbox = (tilt_xy[0], tilt_xy[1])
        self._seq += 1

    @property
    def next_pickup_s(self) -> float:
        """When the next target will be taken from the mailbox (s, simulated clock)."""
        return self._next_pick * self.dt

    @property
    def target(self) -> tuple[float, float]:
        """The target the arm is moving to now."""
        if self._live:
            return (self._sp_goal[0], self._sp_goal[1])
        return self._seg_to if self.cfg.mode == "move" else self._servo_target

    def step(self, i: int) -> tuple[float, float]:
        """Advance to the end of physics step ``i``; returns the tilt held during the step."""
        if self._live:
            return self._step_live(i)
        if i >= self._next_pick:
            self._next_pick += self._period_steps
            if self._mailbox is not None:
                tx = min(self._max, max(-self._max, self._mailbox[0]))
                ty = min(self._max, max(-self._max, self._mailbox[1]))
                self._pending.append((i + self._latency_steps, (tx, ty)))
                self.targets_taken += 1
                self.last_target, self.last_taken_s = (tx, ty), i * self.dt
        while self._pending and self._pending[0][0] <= i:
            _, target = self._pending.pop(0)
            if self.cfg.mode == "move":
                self._seg_from = (self.tilt[0], self.tilt[1])
                self._seg_to = target
                self._seg_start = i
                self._seg_steps = max(1, round(self.cfg.move_time_s / self.dt))
            else:
                self._servo_target = target
        before = (self.tilt[0], self.tilt[1])
        if self.cfg.mode == "move":
            frac = min(1.0, (i + 1 - self._seg_start) / self._seg_steps) if self._seg_steps else 1.0
            new = [a + (b - a) * frac for a, b in zip(self._seg_from, self._seg_to)]
        else:
            tau = self.cfg.servo_lookahead_s
            alpha = 1.0 if tau <= 0 else 1.0 - math.exp(-self.dt / tau)
            new = [a + (b - a) * alpha for a, b in zip(before, self._servo_target)]
        limit = self._max_rate * self.dt
        for axis in (0, 1):
            delta = min(limit, max(-limit, new[axis] - before[axis]))
            self.tilt[axis] = before[axis] + delta
            self.rate[axis] = delta / self.dt
        return (0.5 * (before[0] + self.tilt[0]), 0.5 * (before[1] + self.tilt[1]))

    def _step_live(self, i: int) -> tuple[float, float]:
        """Servo mode as the live path: the streamer's tick, its envelope, the arm's servo."""
        if i >= self._next_pick:
            # A streamer tick: the newest request, ramped in (robot.servo_ramp_s) and shaped by the
            # envelope over the tick, is sent.
            self._next_pick += self._period_steps
            if self._mailbox is not None:
                req = self._mailbox
                if self._seq != self._ramp_seq:
                    self._ramp_from, self._ramp_to, self._ramp_start = self._envelope.tilt, req, i
                    self._ramp_seq = self._seq
                self.targets_taken += 1
                f = min(1.0, (i - self._ramp_start) * self.dt / self._ramp_in_s) if self._ramp_in_s > 0 else 1.0
                want = (self._ramp_from[0] + (req[0] - self._ramp_from[0]) * f,
                        self._ramp_from[1] + (req[1] - self._ramp_from[1]) * f)
                lim = self._max
                self.last_target = (min(lim, max(-lim, req[0])), min(lim, max(-lim, req[1])))
                self.last_taken_s = i * self.dt
                self.sent_tilt = self._envelope.shape(want, self._shape_dt)
                self._sent.append((i + self._transport_steps, self.sent_tilt))
        while self._sent and self._sent[0][0] <= i:
            self._arm_pending = self._sent.pop(0)[1]
        # The arm's servo thread: a new target is taken when the set-point's ramp is over.
        if self._arm_pending is not None and self._sp_t >= self._sp_steps:
            self._sp_from, self._sp_goal = list(self._sp), list(self._arm_pending)
            self._arm_pending = None
            self._sp_t = 0
        self._sp_t += 1
        if self._sp_t >= self._sp_steps:
            self._sp = list(self._sp_goal)
        else:
            f = self._sp_t / self._sp_steps
            self._sp = [a + f * (b - a) for a, b in zip(self._sp_from, self._sp_goal)]
        before = (self.tilt[0], self.tilt[1])
        w, dt = self._w, self.dt
        for axis in (0, 1):
            acc = w * w * (self._sp[axis] - self.tilt[axis]) - 2.0 * w * self._vel[axis]
            self._vel[axis] += acc * dt
            self.tilt[axis] += self._vel[axis] * dt
            self.rate[axis] = (self.tilt[axis] - before[axis]) / dt
        return (0.5 * (before[0] + self.tilt[0]), 0.5 * (before[1] + self.tilt[1]))
