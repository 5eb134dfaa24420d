"""``urbop calibrate latency`` on the arm: the step experiment through the live path.

The experiment is that of the twin (:mod:`urbop.sim.latency`): with the ball at rest on the
level plate, a tilt step along one axis, the opposite step one pick-up later, level the next,
then a rest. Each trial moves the ball 2-3 cm; the next is the same axis the other way (the
way that moves the ball back towards where it was put, as the trial before showed), then the
other axis. Here it
runs as the controller of :func:`urbop.robot.run.run_loop`, so everything a live run has holds
for it: the safety envelope shapes every target, the streamer sends the newest one and the loop
and the arm never wait on each other, and every exit (the end, an error, Ctrl-C, SIGTERM, a lost
ball or camera) levels the plate and stops the arm.

Recorded, as the twin records them, on the monotonic clock:

* the targets and when the arm took them (the streamer's report, seen by the loop);
* the tilt the arm reports, at every streamer tick (``on_tick``);
* the detections, stamped when the loop has them (capture + the camera's latency + detection):
  the latency ``[camera] latency_s`` stands for.

Each step is given as soon as the arm has taken the one before, so each is held for one pick-up
period. Between trials the plate is level and the next trial waits until the ball has been still
(within ``still_m`` for ``settle_s``).
"""

from __future__ import annotations

import math
from typing import Any

from urbop.control.controller import ControlOutput, Measurement
from urbop.control.latency import AxisRecord

XY = tuple[float, float]
NAN2 = (math.nan, math.nan)


class StepExperiment:
    """The latency steps as a :class:`~urbop.control.controller.BallController`."""

    name = "latency steps"

    def __init__(self, tilt_rad: float, trials: int, *, rest_s: float = 1.5, settle_s: float = 0.5,
                 still_m: float = 0.001, wait_s: float = 20.0, max_roll_m: float = 0.04,
                 lost_s: float = 1.0, take_timeout_s: float = 3.0) -> None:
        if not (tilt_rad > 0 and trials >= 1):
            raise ValueError("tilt_rad must be positive and trials at least 1")
        self.tilt_rad, self.trials = float(tilt_rad), int(trials)
        self.rest_s, self.settle_s, self.still_m = rest_s, settle_s, still_m
        self.wait_s, self.max_roll_m, self.lost_s = wait_s, max_roll_m, lost_s
        self.take_timeout_s = take_timeout_s
        self.reset()

    def reset(self) -> None:
        self.reads: list[tuple[float, XY]] = []       # (t, tilt) the arm reported, every tick
        self.taken: list[tuple[float, XY]] = []       # (t, target) the arm took
        self.dets: list[tuple[float, XY]] = []        # (t the loop had it, plate xy)
        self.ages: list[float] = []                   # the loop's time less the frame's stamp, per detection
        self.windows: list[tuple[int, float, float]] = []   # (axis, from, to) of each finished trial
        self.phase = "wait"
        self.error = ""
        self.done = False
        self._want: XY = (0.0, 0.0)
        self._plan: list[XY] = []
        self._given_at = math.nan
        self._phase_t: float | None = None
        self._trial_t0 = math.nan
        self._axis = 0
        self._home: XY | None = None                  # where the ball was put
        self._moved: list[float | None] = [None, None]  # per axis: which way a + step moved the ball
        self._start_at: XY | None = None
        self._sign = 1.0
        self._seen_t: float | None = None
        self._now = math.nan

    # -- run_loop hooks ----------------------------------------------------------------------
    def on_tick(self, rec) -> None:
        """The streamer's tick (its own thread): the tilt the arm reports."""
        self.reads.append((float(rec.t_s), (float(rec.applied_tilt_rad[0]), float(rec.applied_tilt_rad[1]))))

    def stop_check(self) -> str:
        if self.error:
            return "error"
        return "done" if self.done else ""

    def update(self, meas: Measurement) -> ControlOutput:
        now = meas.now_s if meas.now_s is not None else meas.t_s
        self._now = now
        if self._phase_t is None:
            self._phase_t = now
        if meas.target_tilt_rad is not None and meas.target_taken_s is not None and (
                not self.taken or meas.target_taken_s > self.taken[-1][0] + 1e-9):
            self.taken.append((float(meas.target_taken_s),
                               (float(meas.target_tilt_rad[0]), float(meas.target_tilt_rad[1]))))
        xy = meas.xy_m
        if xy is not None:
            self.dets.append((now, (float(xy[0]), float(xy[1]))))
            self.ages.append(now - meas.t_s)    # (the truth where frames carry their capture time: the twin's)
            self._seen_t = now
            if self._home is not None and math.dist(xy, self._home) > self.max_roll_m:
                self.error = (f"the ball rolled {1000 * math.dist(xy, self._home):.0f} mm from where it was put "
                              f"(more than {1000 * self.max_roll_m:.0f} mm): use smaller --tilt-deg than "
                              f"{math.degrees(self.tilt_rad):g}, or a plate with more grip")
        elif self._seen_t is None or now - self._seen_t > self.lost_s:
            if self._seen_t is not None or now - self._phase_t > self.lost_s:
                self.error = f"the ball was not seen for {self.lost_s:g} s: put it on the plate, at rest, in view"
        if not self.error and not self.done:
            self._step(now)
        return ControlOutput(self._want, xy if xy is not None else NAN2, NAN2)

    def describe(self) -> dict[str, Any]:
        return {"type": self.name, "tilt_deg": math.degrees(self.tilt_rad), "trials": self.trials,
                "finished": len(self.windows)}

    # -- the experiment ----------------------------------------------------------------------
    def _taken_since(self, t: float) -> bool:
        """The arm has taken the target given at ``t`` (after it, and that value: a pick-up
        between the measurement and the mailbox took the one before)."""
        if not self.taken or self.taken[-1][0] <= t:
            return False
        v = self.taken[-1][1]
        if max(abs(v[0] - self._want[0]), abs(v[1] - self._want[1])) < math.radians(0.1):
            return True
        # The envelope may have shaped it (a rate or acceleration limit): any new value taken
        # after it was given is it (the fit uses the targets as taken).
        before = self.taken[-2][1] if len(self.taken) > 1 else (0.0, 0.0)
        return max(abs(v[0] - before[0]), abs(v[1] - before[1])) > math.radians(0.01)

    def _still(self, now: float) -> XY | None:
        """Where the ball has been still for settle_s, with the plate level (else None)."""
        recent = [xy for t, xy in self.dets if t >= now - self.settle_s]
        if len(recent) < 5 or not self.dets or self.dets[0][0] > now - self.settle_s:
            return None
        mx = sum(p[0] for p in recent) / len(recent)
        my = sum(p[1] for p in recent) / len(recent)
        if any(math.hypot(p[0] - mx, p[1] - my) > self.still_m for p in recent):
            return None
        level = not self.reads or max(abs(self.reads[-1][1][0]), abs(self.reads[-1][1][1])) < math.radians(0.05)
        return (mx, my) if level else None

    def _step(self, now: float) -> None:
        if self.phase == "wait":
            at = self._still(now)
            if at is None:
                if now - self._phase_t > self.wait_s:
                    self.error = (f"the ball was not still (within {1000 * self.still_m:g} mm for {self.settle_s:g} s, "
                                  f"the plate level) within {self.wait_s:g} s: put it on the plate and let it stop")
                return
            if self._home is None:
                self._home = at
            n = len(self.windows)
            # Two trials per axis, the second the other way: each trial moves the ball 2-3 cm
            # and the next one brings it back, before the other axis (x, -x, y, -y, ...).
            self._axis, sign = (n // 2) % 2, (1.0 if n % 2 == 0 else -1.0)
            a = self._axis
            if self._moved[a] is not None and abs(at[a] - self._home[a]) > 0.005:
                # A ball does not come back by itself: the step that moves it back towards where
                # it was put (which way a step moves it, the last trial on this axis showed).
                sign = -math.copysign(1.0, (at[a] - self._home[a]) * self._moved[a])
            self._start_at = at
            s = sign * self.tilt_rad
            self._sign = sign
            self._plan = [(s, 0.0), (-s, 0.0), (0.0, 0.0)] if self._axis == 0 else [(0.0, s), (0.0, -s), (0.0, 0.0)]
            self._trial_t0 = now
            self._give(now)
            self.phase = "trial"
        elif self.phase == "trial":
            if now - self._given_at > self.take_timeout_s:
                self.error = (f"the arm did not take a step target within {self.take_timeout_s:g} s (is the "
                              f"streamer running at [actuator] rate_hz?)")
                return
            if self._taken_since(self._given_at):
                if self._plan:
                    self._give(now)
                else:
                    self.phase, self._phase_t = "rest", now        # level, taken: the ball rolls on and stops
        elif self.phase == "rest" and now - self._phase_t >= self.rest_s:
            self.windows.append((self._axis, self._trial_t0 - 0.2, now))
            last = [xy for t, xy in self.dets if t >= now - 0.2]
            if last and self._start_at is not None:
                a = self._axis
                d = last[-1][a] - self._start_at[a]
                if abs(d) > 0.001:
                    self._moved[a] = math.copysign(1.0, d * self._sign)   # + : a + step moves the ball +
            self.phase, self._phase_t = "wait", now
            if len(self.windows) >= self.trials:
                self.done = True

    def _give(self, now: float) -> None:
        self._want = self._plan.pop(0)
        self._given_at = now

    # -- the record, per trial ---------------------------------------------------------------
    def records(self) -> list[tuple[int, AxisRecord]]:
        out = []
        for axis, t0, t1 in self.windows:
            rec = AxisRecord()
            for t, v in self.taken:
                if t0 <= t <= t1:
                    rec.cmd_t_s.append(t)
                    rec.cmd_tilt_rad.append(v[axis])
            for t, v in self.reads:
                if t0 <= t <= t1:
                    rec.tilt_t_s.append(t)
                    rec.tilt_rad.append(v[axis])
            for t, xy in self.dets:
                if t0 <= t <= t1:
                    rec.det_t_s.append(t)
                    rec.det_pos_m.append(xy[axis])
            out.append((axis, rec))
        return out
