"""The robot streamer: its own thread, its own rate, the newest tilt.

The vision/control loop puts tilts into a :class:`TiltMailbox` (one slot, always the newest:
nothing queues up). The :class:`Streamer` runs on a grid of absolute deadlines of
``time.monotonic()`` (``t0 + k * tick``, so it never drifts); every ``period`` it *picks up*
the newest tilt, and on every tick it sends what the mode asks through the
:class:`~urbop.robot.safety.SafetyEnvelope`, reads the arm back (so the estimator knows the
tilt really applied, and a fault is seen within a tick), kicks the RTDE watchdog and publishes
a :class:`StreamerStatus`. Neither loop waits on the other.

Modes (``[actuator]`` says what the arm does, the same model the simulator uses; ``[robot]``
says how it is commanded):

* ``move`` (the paper: 3 Hz, moves of 0.3 s). ``move_command = "ramp"`` (default): after each
  pick-up the streamer streams servoL at ``stream_hz`` (about 125 Hz) along a straight ramp
  from the last target to the new one, taking ``move_time_s``: the move starts at the pick-up
  and ends ``move_time_s`` later, as modelled. ``"servol"``: one ``servoL(t = move_time)`` per
  pick-up, as the UR3e paper did; ur_rtde's control program runs servoj in a loop that samples
  its target only every ``t``, so the arm may start a new target up to ``move_time`` late.
  ``"movel"``: one asynchronous moveL per pick-up.
* ``servo``: servoL at ``servo_rate_hz`` (30-500) with lookahead and gain, always towards the
  newest tilt; the arm's lookahead smooths the 30 Hz steps (``servo_ramp_s`` > 0 ramps each
  new tilt in explicitly, at the price of lag the controller does not model).

Fallbacks, all towards a level, still plate: a mailbox entry in ``hold`` mode keeps the tilt;
``level`` (ball lost a while) and a stale mailbox (no fresh tilt for ``stale_frame_s``: the
vision loop stalled or the camera died) level the plate at ``level_rate_deg_s``. Any arm
fault (protective or emergency stop, lost connection, a refused command, a pose outside the
envelope, a read-back that is not finite or not possible) stops the streamer; the error is
kept for the owner to report, and the arm is stopped (servoStop/stopL, stopScript) on the way
out, whatever happened.

Every exit where the arm is reachable levels the plate first (:meth:`Streamer.level_and_stop`:
towards level at the envelope's rate, bounded in time, then stop); a stalled RTDE stream is
waited out for ``stall_recover_s`` and, if it comes back, the plate is levelled before the
stop too. Each send is shaped over the **real** time since the previous command went out
(never more than the nominal tick), so a late tick followed by an on-time one cannot double
the rate; and the joint speeds of every planned step are checked against the UR3e's limits
(with a margin) from the joints the arm reports, the step shortened if they would be exceeded.
Time comes from an injectable ``clock`` (and ``wait``), so tests can count ticks without sleeping.
"""

from __future__ import annotations

import collections
import math
import sys
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from urbop.config import ActuatorConfig, RobotConfig
from urbop.errors import ConnectionLostError, RobotError, UrbopError
from urbop.loop.step import HOLD, LEVEL, TRACK
from urbop.robot.arm import Arm, ArmState
from urbop.robot.kinematics import UR3E_JOINT_SPEED_MAX_RAD_S, joint_speed_ratio, joint_speeds
from urbop.realtime import request_fifo
from urbop.robot.safety import SafetyEnvelope, clamp_inclination, inclination_rad

SERVO_T_MAX_S = 0.008


@dataclass(frozen=True)
class MailboxItem:
    tilt_rad: tuple[float, float]
    mode: str                 # track | hold | level
    t_s: float                # monotonic time it was put
    seq: int
    source_t_s: float = math.nan   # capture time of the frame it came from


class TiltMailbox:
    """One slot holding the newest tilt request; ``put`` never blocks for long."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._lock = threading.Lock()
        self._item: MailboxItem | None = None
        self._seq = 0
        self._clock = clock

    def put(self, tilt_rad: tuple[float, float], mode: str = TRACK, source_t_s: float = math.nan) -> None:
        if mode not in (TRACK, HOLD, LEVEL):
            raise ValueError(f"mailbox mode must be track, hold or level, got {mode!r}")
        with self._lock:
            self._seq += 1
            self._item = MailboxItem((float(tilt_rad[0]), float(tilt_rad[1])), mode, self._clock(),
                                     self._seq, source_t_s)

    def get(self) -> MailboxItem | None:
        with self._lock:
            return self._item


@dataclass(frozen=True)
class StreamerStatus:
    running: bool = False
    ticks: int = 0
    sent: int = 0
    overruns: int = 0
    applied_tilt_rad: tuple[float, float] = (0.0, 0.0)   # from the arm's actual TCP pose
    commanded_tilt_rad: tuple[float, float] = (0.0, 0.0) # what the envelope let through
    requested_tilt_rad: tuple[float, float] = (0.0, 0.0)
    mode: str = TRACK
    next_pickup_s: float = math.nan                      # monotonic time of the next pick-up
    last_pickup_s: float = math.nan                      # when the last target was taken
    target_tilt_rad: tuple[float, float] = (0.0, 0.0)    # the target taken then (clamped to the limit)
    period_s: float = math.nan
    move_time_s: float = math.nan
    last_sent_s: float = math.nan
    arm: ArmState | None = None
    error: str = ""


@dataclass(frozen=True)
class TickRecord:
    """One streamer tick, for the run record: what was asked, sent and read back."""
    t_s: float
    deadline_s: float
    lateness_s: float
    seq: int
    mode: str
    requested_tilt_rad: tuple[float, float]
    commanded_tilt_rad: tuple[float, float]
    pose: np.ndarray | None
    sent: bool
    applied_tilt_rad: tuple[float, float]
    actual_tcp_pose: np.ndarray
    robot_mode: int
    safety_mode: int
    source_t_s: float


@dataclass
class StreamTiming:
    mode: str                   # move | servo (what the arm does)
    period_s: float             # between pick-ups of a new target
    move_time_s: float          # move mode: each move takes this long (servo mode: = period)
    tick_s: float               # the streamer's grid: sends and read-backs
    command: str                # ramp | servol | movel (move mode) or servo
    lookahead_s: float
    gain: float
    ramp_s: float = 1.0 / 30.0  # servo mode: ramp a new tilt in over this long

    @property
    def ticks_per_pickup(self) -> int:
        return max(1, round(self.period_s / self.tick_s))

    @classmethod
    def from_config(cls, actuator: ActuatorConfig, robot: RobotConfig, camera_fps: float) -> "StreamTiming":
        if actuator.mode == "move":
            period = 1.0 / actuator.rate_hz
            n = max(1, math.ceil(period * robot.stream_hz - 1e-9))
            return cls("move", period, actuator.move_time_s, period / n, robot.move_command,
                       robot.move_lookahead_s, robot.move_gain, 1.0 / camera_fps)
        period = 1.0 / actuator.servo_rate_hz
        lookahead = min(0.2, max(0.03, actuator.servo_lookahead_s))   # servoL's allowed range
        return cls("servo", period, period, period, "servo", lookahead, robot.servo_gain, robot.servo_ramp_s)


class Streamer:
    def __init__(self, arm: Arm, envelope: SafetyEnvelope, timing: StreamTiming, mailbox: TiltMailbox, *,
                 stale_frame_s: float = 0.5, level_rate_rad_s: float = math.radians(5.0),
                 dry_run: bool = False, on_tick: Callable[[TickRecord], None] | None = None,
                 arm_stale_s: float = 0.25, rt_priority: int = 0,
                 clock: Callable[[], float] = time.monotonic, wait: Callable[[float], bool] | None = None,
                 joint_speed_max_rad_s: tuple[float, ...] | None = UR3E_JOINT_SPEED_MAX_RAD_S,
                 joint_speed_margin: float = 0.5, stall_recover_s: float = 3.0,
                 level_tolerance_rad: float = math.radians(0.2),
                 read_back_margin_rad: float = math.radians(3.0)) -> None:
        self.arm = arm
        self.envelope = envelope
        self.geometry = envelope.geometry
        self.timing = timing
        self.mailbox = mailbox
        self.stale_frame_s = stale_frame_s
        self.level_rate_rad_s = level_rate_rad_s
        self.dry_run = dry_run
        self.on_tick = on_tick
        self._stop = threading.Event()
        self.clock = clock
        # wait(seconds) -> True if the streamer was asked to stop meanwhile (a fake clock's wait
        # advances the fake time instead of sleeping).
        self._wait = wait if wait is not None else self._stop.wait
        self.joint_speed_max_rad_s = joint_speed_max_rad_s
        self.joint_speed_margin = joint_speed_margin
        self.stall_recover_s = stall_recover_s
        self.level_tolerance_rad = level_tolerance_rad
        self.read_back_margin_rad = read_back_margin_rad
        self.level_still_rad = math.radians(0.01)   # read-back change per tick that counts as still
        self._prev_applied: tuple[float, float] | None = None
        self._leveling = threading.Event()
        self._level_until = math.inf
        self.levelled: bool | None = None     # None: no levelling asked; True/False: level reached in time?
        self.level_report = ""
        self.joint_limited = 0                # steps shortened by the joint-speed check
        self.joint_unchecked = 0              # steps the check could not judge (no joint read-back)
        self.max_joint_ratio = 0.0            # largest planned joint speed / (margin * limit)
        self.stall_recovered = False
        self._stalled = False
        self._last_sent_at = math.nan
        self._last_pose: np.ndarray | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._status = StreamerStatus(period_s=timing.period_s, move_time_s=timing.move_time_s)
        self.error: BaseException | None = None
        self.lateness_s: collections.deque[float] = collections.deque(maxlen=100_000)
        # The move being executed (move mode) or the ramp in of a new tilt (servo mode).
        self._from = (0.0, 0.0)
        self._to = (0.0, 0.0)
        self._t_pick = math.nan
        self._seq = 0
        self._mode = TRACK
        self._source_t = math.nan
        self._ramp_seq = -1
        self.stopped_arm = False
        self.arm_stale_s = arm_stale_s
        self.rt_priority = rt_priority
        self.realtime = "off"          # what the OS granted: "off", "SCHED_FIFO <n>", or why not
        self.first_command_s = math.nan
        self.abandoned = False
        self._last_controller_time = math.nan
        self._last_fresh = clock()

    # -- control --------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("streamer already started")
        # Short GIL slices keep the streamer's deadlines when the vision loop is busy in Python.
        if sys.getswitchinterval() > 0.001:
            sys.setswitchinterval(0.001)
        st = self.arm.state()
        tilt = self._check_read_back(st)
        self.envelope.reset(tilt)
        self._from = self._to = tilt
        with self._lock:
            self._status = replace(self._status, running=True, applied_tilt_rad=tilt, commanded_tilt_rad=tilt,
                                   target_tilt_rad=tilt, arm=st)
        if not self.dry_run:
            self.arm.start_watchdog()
        self._thread = threading.Thread(target=self._run, name="urbop-streamer", daemon=True)
        self._thread.start()

    def level_and_stop(self, timeout_s: float = 2.0) -> None:
        """Level the plate (towards (0, 0) at the envelope's rate), then stop: the exit of every
        run whose arm is reachable. Bounded: after ``timeout_s`` the arm is stopped wherever it
        is, and :attr:`levelled` says so."""
        self.level(timeout_s)
        self.stop()

    def level(self, timeout_s: float = 2.0) -> None:
        """The first half of :meth:`level_and_stop`: ask for the plate level and wait (at most
        ``timeout_s`` plus a stall's recovery) for the thread to leave. Only a join: a
        KeyboardInterrupt meanwhile (a second Ctrl-C) leaves nothing half-done, and is the
        caller's to turn into :meth:`stop` at once."""
        if self.alive() and not self.dry_run and not self._leveling.is_set():
            self._level_until = self.clock() + timeout_s
            self._leveling.set()
        if self._thread is not None:
            # The thread leaves by itself when level (or out of time, or after a stall it waits out).
            self._thread.join(timeout_s + self.stall_recover_s + 1.0)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread; the arm is stopped by the thread on its way out."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                # A call into the arm hangs (the controller went away mid-call): cut the arm off,
                # which ends the call, and report the controller as unreachable.
                why = f"it did not answer within {timeout_s:g} s while the arm was being stopped"
                self.arm.abandon(why)
                self.abandoned = True
                self._thread.join(2.0)
                if not isinstance(self.error, ConnectionLostError):
                    self.error = ConnectionLostError(f"lost the connection to the robot controller ({why})")
                return
        if not self.stopped_arm:
            self._stop_arm()

    @property
    def status(self) -> StreamerStatus:
        with self._lock:
            return self._status

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- the loop -------------------------------------------------------------------------
    def _set_realtime(self) -> None:
        self.realtime = request_fifo(self.rt_priority)

    def _run(self) -> None:
        self._set_realtime()
        try:
            try:
                self._loop()
            except BaseException as exc:  # noqa: BLE001 - kept for the owner, who reports it
                if not isinstance(exc, UrbopError):
                    # Never a traceback: whatever failed in here is a robot error with its words.
                    exc = RobotError(f"the robot streamer failed ({exc.__class__.__name__}: {exc})")
                self.error = exc
                with self._lock:
                    self._status = replace(self._status, running=False, error=str(exc))
                if self._stalled and not self.dry_run and self._wait_for_stream():
                    # The stream came back: the arm is reachable again, so level it before the stop.
                    self.stall_recovered = True
                    if not self._leveling.is_set():
                        self._level_until = self.clock() + 2.0
                        self._leveling.set()
                    try:
                        self._loop()
                    except BaseException as exc2:  # noqa: BLE001 - the first error is the one reported
                        self.level_report = f"levelling after the stall failed: {exc2}"
                        if isinstance(exc2, ConnectionLostError):
                            self.stall_recovered = False
        finally:
            self._stop_arm()
            with self._lock:
                self._status = replace(self._status, running=False)

    def _wait_for_stream(self) -> bool:
        """After a stall: wait up to ``stall_recover_s`` for fresh data from a controller that
        is fit to move (kicking the watchdog meanwhile); True if it came back."""
        end = self.clock() + self.stall_recover_s
        while self.clock() < end:
            self.arm.kick_watchdog()
            try:
                st = self.arm.state()
            except UrbopError:
                return False
            if (math.isfinite(st.controller_time_s) and st.controller_time_s != self._last_controller_time
                    and st.ok_to_move and st.runtime_state == 2):
                self._last_controller_time = st.controller_time_s
                self._last_fresh = self.clock()
                self._stalled = False
                # Re-anchor on where the arm really is (ur_rtde may have reconnected and started
                # its program again from there).
                tilt = self._check_read_back(st)
                self.envelope.reset(tilt)
                self._from = self._to = tilt
                self._last_pose = None
                self._prev_applied = None
                return True
            self._wait(0.02)
        return False

    def _loop(self) -> None:
        tick = self.timing.tick_s
        n = self.timing.ticks_per_pickup
        t0 = self.clock()
        k = 0
        last_pick = -1
        while not self._stop.is_set():
            deadline = t0 + k * tick
            wait = deadline - self.clock()
            if wait > 0 and self._wait(wait):
                break
            now = self.clock()
            overrun = 0
            if now - deadline > tick:
                # Too late for this tick: count it, and rejoin the grid instead of bursting.
                missed = int((now - deadline) // tick)
                overrun = missed
                k += missed
                deadline = t0 + k * tick
            pick_index = k // n
            picked = pick_index > last_pick
            if picked:
                last_pick = pick_index
                if self.timing.command != "servo":   # servo mode follows the mailbox every tick
                    self._pick(now)
            self._tick(now, deadline, overrun, picked, t0 + (pick_index + 1) * n * tick)
            if k == 0:
                # The first command also waits for the robot's program to get going (tens of
                # ms): start the grid after it, so that start-up is not counted as overruns.
                t0 = self.clock()
                if math.isnan(self.first_command_s):
                    self.first_command_s = t0 - now
            k += 1
            if self._leveling.is_set() and self._level_done():
                break

    def _level_done(self) -> bool:
        """While levelling: True when the plate is level (commanded exactly, and read back
        within ``level_tolerance_rad``) or the time is up."""
        st = self.status
        commanded = inclination_rad(st.commanded_tilt_rad)
        applied = inclination_rad(st.applied_tilt_rad)
        prev, self._prev_applied = self._prev_applied, st.applied_tilt_rad
        # Level, and still: an arm that lags its command can read level while still moving, and
        # the stop's deceleration would carry it past (by most of a degree at 20 deg/s).
        still = prev is not None and math.hypot(st.applied_tilt_rad[0] - prev[0],
                                                st.applied_tilt_rad[1] - prev[1]) <= self.level_still_rad
        if commanded < 1e-9 and ((applied <= self.level_tolerance_rad and still) or self.dry_run):
            self.levelled = True
            self.level_report = f"levelled: the arm reads {math.degrees(applied):.2f} deg of inclination"
            return True
        if self.clock() >= self._level_until:
            self.levelled = False
            self.level_report = (f"not level in time: stopped at {math.degrees(applied):.2f} deg of inclination "
                                 f"(commanded {math.degrees(commanded):.2f} deg)")
            return True
        return False

    def _check_read_back(self, st: ArmState) -> tuple[float, float]:
        """The tilt the arm reports, after refusing a read-back that is not finite or not
        possible (far beyond the envelope or the workspace box): a fault of the controller or
        of the link, never something to act on."""
        p = np.asarray(st.tcp_pose, dtype=np.float64)
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            raise RobotError(f"the robot controller reported a TCP pose that is not 6 finite numbers "
                             f"({np.round(p, 4).tolist()}): a fault of the controller or the link; stopping")
        tilt = self.geometry.tilt_of_tcp_pose(p)
        lim = self.envelope.limits
        if self._thread is not None:   # (at start the arm may be anywhere near home; the loop checks that)
            incl = inclination_rad(tilt)
            if incl > lim.max_tilt_rad + self.read_back_margin_rad:
                raise RobotError(f"the robot controller reports the plate at {math.degrees(incl):.1f} deg of inclination, "
                                 f"beyond the {math.degrees(lim.max_tilt_rad):g} deg limit and anything commanded: "
                                 "a fault of the controller, the link or the tool offset; stopping")
            off = np.abs(p[:3] - self.geometry.home_tcp_pose[:3])
            half = np.asarray(lim.workspace_half_m)
            if np.any(off > 2.0 * half):
                raise RobotError(f"the robot controller reports the TCP {1000 * float(off.max()):.0f} mm from home, "
                                 f"far outside the +-{1000 * float(half.max()):.0f} mm workspace box: a fault of the "
                                 "controller or the link; stopping")
        return tilt

    def _pick(self, now: float) -> None:
        """Take the newest request from the mailbox and start the move towards it."""
        item = self.mailbox.get()
        current = self.envelope.tilt
        step = self.level_rate_rad_s * self.timing.period_s
        if self._leveling.is_set():
            target, mode = (0.0, 0.0), LEVEL       # the exit: straight to level, at the envelope's rate
        elif item is None or now - item.t_s > self.stale_frame_s:
            target, mode = _toward_level(current, step), LEVEL
        elif item.mode == HOLD:
            target, mode = current, HOLD
        elif item.mode == LEVEL:
            target, mode = _toward_level(current, step), LEVEL
        else:
            target, mode = item.tilt_rad, TRACK
        lim = self.envelope.limits
        if all(math.isfinite(v) for v in target):
            target = clamp_inclination(target, lim.max_tilt_rad, lim.max_tilt_axis_rad)
        # (A non-finite request is passed on: the envelope refuses it and counts the rejection.)
        self._from, self._to, self._t_pick = current, target, now
        self._mode = mode
        self._seq = item.seq if item is not None else 0
        self._source_t = item.source_t_s if item is not None else math.nan

    def _desired(self, now: float) -> tuple[float, float]:
        """Where the plate should be now: along the move (ramp), at the target (one-shot
        moves), or along the servo mode's ramp towards the newest tilt."""
        t = self.timing
        if self._leveling.is_set():
            self._mode = LEVEL
            return (0.0, 0.0)
        if t.command == "servo":
            item = self.mailbox.get()
            current = self.envelope.tilt
            if item is None or now - item.t_s > self.stale_frame_s or item.mode == LEVEL:
                self._mode = LEVEL
                return _toward_level(current, self.level_rate_rad_s * t.tick_s)
            if item.mode == HOLD:
                self._mode = HOLD
                return current
            self._mode, self._seq, self._source_t = TRACK, item.seq, item.source_t_s
            if item.seq != self._ramp_seq:
                self._from, self._to, self._t_pick, self._ramp_seq = current, item.tilt_rad, now, item.seq
            f = min(1.0, (now - self._t_pick) / t.ramp_s) if t.ramp_s > 0 else 1.0
        elif t.command == "ramp":
            f = min(1.0, (now - self._t_pick) / t.move_time_s) if t.move_time_s > 0 else 1.0
        else:
            return self._to
        return (self._from[0] + (self._to[0] - self._from[0]) * f, self._from[1] + (self._to[1] - self._from[1]) * f)

    def _tick(self, now: float, deadline: float, overrun: int, picked: bool, next_pickup: float) -> None:
        t = self.timing
        send = t.command in ("ramp", "servo") or picked
        requested = commanded = self.envelope.tilt
        pose = None
        sent = False
        out_at = None
        if send:
            requested = self._desired(now)
            # One-shot moves are judged by how fast the arm will really execute them. Either way
            # the step is judged over no more than the real time since the last command went out
            # (this one goes out now or later): a late tick followed by an on-time one must not
            # double the rate between the two sends.
            dt = t.move_time_s if t.command in ("servol", "movel") else t.tick_s
            if math.isfinite(self._last_sent_at):
                dt = min(dt, now - self._last_sent_at)
            dt = max(dt, 1e-6)     # (a floor above the real gap would let the rate exceed the limit)
            previous = self.envelope.tilt
            commanded = self.envelope.shape(requested, dt)
            pose = self.envelope.pose(commanded)       # raises SafetyError: nothing is sent
            pose, commanded = self._check_joint_speeds(pose, commanded, previous, dt)
            if not self.dry_run:
                if t.command == "movel":
                    arm_state = self.status.arm
                    dist = float(np.linalg.norm(pose[:3] - arm_state.tcp_pose[:3])) if arm_state else 0.0
                    speed = max(dist / max(t.move_time_s, 1e-3), 0.005)
                    out_at = self.arm.move(pose, speed, 4.0 * speed / max(t.move_time_s, 1e-3))
                elif t.command == "servol":
                    out_at = self.arm.servo(pose, t.move_time_s, t.lookahead_s, t.gain)
                else:
                    # ur_rtde's program samples the servo target once per servoj time t: keep t
                    # short (<= 8 ms) so a new target is taken at once even when we stream slowly.
                    out_at = self.arm.servo(pose, min(t.tick_s, SERVO_T_MAX_S), t.lookahead_s, t.gain)
                sent = True
            self._last_pose = pose
        self.arm.kick_watchdog()
        # When the command went out. An arm reports it on time.monotonic() (the Arm contract);
        # under an injected clock (tests) only the streamer's own clock is comparable.
        sent_at = out_at if out_at is not None and self.clock is time.monotonic else self.clock()
        if sent or (send and self.dry_run):
            self._last_sent_at = sent_at
        st = self.arm.state()
        applied = self._check_read_back(st)
        if self.dry_run:
            # Nothing moves in a dry run: the loop is told the arm reached the tilt it would
            # have been sent, so the controller (and the poses logged) are those of a closed-loop run.
            applied = commanded if send else self._status.applied_tilt_rad
        if send:
            self.lateness_s.append(sent_at - deadline)
        with self._lock:
            s = self._status
            self._status = replace(
                s, ticks=s.ticks + 1, sent=s.sent + int(sent), overruns=s.overruns + overrun,
                applied_tilt_rad=applied, commanded_tilt_rad=commanded if send else s.commanded_tilt_rad,
                requested_tilt_rad=requested if send else s.requested_tilt_rad, mode=self._mode,
                next_pickup_s=next_pickup,
                last_pickup_s=now if t.command == "servo" else self._t_pick,
                target_tilt_rad=requested if t.command == "servo" else self._to,
                last_sent_s=sent_at if sent else s.last_sent_s, arm=st)
        if send and self.on_tick is not None:
            self.on_tick(TickRecord(sent_at, deadline, sent_at - deadline, self._seq, self._mode, requested, commanded,
                                    pose, sent, applied, st.tcp_pose, st.robot_mode, st.safety_mode, self._source_t))
        problem = st.problem()
        if problem:
            raise ConnectionLostError(problem) if not st.connected else RobotError(problem)
        # A controller that stops streaming leaves the receive side repeating its last state:
        # commanding blind is not allowed.
        if math.isfinite(st.controller_time_s):
            if st.controller_time_s != self._last_controller_time:
                self._last_controller_time = st.controller_time_s
                self._last_fresh = sent_at
            elif sent_at - self._last_fresh > self.arm_stale_s:
                self._stalled = True
                raise ConnectionLostError(f"no fresh data from the robot controller for "
                                          f"{sent_at - self._last_fresh:.2f} s (the RTDE stream stalled)")

    def _check_joint_speeds(self, pose: np.ndarray, commanded: tuple[float, float], previous: tuple[float, float],
                            dt: float) -> tuple[np.ndarray, tuple[float, float]]:
        """The joint speeds of the step from the last pose sent to ``pose`` in ``dt``, from the
        joints the arm last reported: over ``margin`` x the UR3e's limits, the step is
        shortened to fit (counted); with no usable joint read-back it is counted as unchecked."""
        if self.joint_speed_max_rad_s is None or self._last_pose is None:
            return pose, commanded
        st = self.status.arm
        qd = joint_speeds(st.q_rad, self._last_pose, pose, dt) if st is not None else None
        if qd is None:
            self.joint_unchecked += 1
            return pose, commanded
        ratio = joint_speed_ratio(qd, self.joint_speed_max_rad_s, self.joint_speed_margin)
        self.max_joint_ratio = max(self.max_joint_ratio, ratio)
        if ratio <= 1.0:
            return pose, commanded
        self.joint_limited += 1
        # The joint speeds scale with the step (linearised): shorten it to fit, with 1 % to spare.
        commanded = self.envelope.scale_last_step(0.99 / ratio, dt, previous)
        return self.envelope.pose(commanded), commanded

    def _stop_arm(self) -> None:
        if self.stopped_arm:
            return
        self.stopped_arm = True
        if isinstance(self.error, ConnectionLostError) and not self.stall_recovered:
            self.arm.abandon()     # nothing can reach it; its watchdog stops the program
            self.abandoned = True
            return
        try:
            self.arm.stop()
        except ConnectionLostError as exc:
            # The stop did not reach the arm: say so (its watchdog stops the program).
            self.abandoned = True
            if self.error is None:
                self.error = exc
        except UrbopError:
            pass


def _toward_level(current: tuple[float, float], step: float) -> tuple[float, float]:
    return (math.copysign(max(0.0, abs(current[0]) - step), current[0]),
            math.copysign(max(0.0, abs(current[1]) - step), current[1]))


def lateness_stats(samples) -> dict[str, float]:
    """Median, p99 and max of tick lateness (s after the deadline that the command went out)."""
    a = np.asarray(list(samples), dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "median_s": float(np.median(a)), "p99_s": float(np.percentile(a, 99)),
            "max_s": float(a.max())}


