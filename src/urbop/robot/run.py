"""The live loop of ``urbop run``: camera -> detector -> plate metres -> controller -> mailbox,
with the streamer on its own thread taking the newest tilt to the arm.

One function, :func:`run_loop`, serves a real UR3e (camera + ur_rtde) and the simulated twin
(the rig camera + the virtual controller through the same ur_rtde), and the in-process twin
arm in unit tests. It owns the shutdown: whatever ends the run (duration, end of the source,
Ctrl-C, SIGTERM, an error, a lost camera, a lost ball, a fault of the arm), the plate is
levelled first wherever the arm is still reachable (at the envelope's rate, within
``LEVEL_TIMEOUT_S``; a second Ctrl-C skips it), then the streamer is stopped, which stops the
arm (servoStop/stopL, stopScript); the caller disconnects and closes the record.
"""

from __future__ import annotations

import contextlib
import gc
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from urbop.config import Config
from urbop.control.controller import BallController, Measurement
from urbop.errors import RobotError, SafetyError, UrbopError
from urbop.loop.schema import run_frame_row
from urbop.loop.step import LEVEL, TRACK, LoopStep, mailbox_decision
from urbop.robot.arm import Arm
from urbop.robot.geometry import PlateGeometry, tool_offset, pose_to_matrix
from urbop.realtime import RaisedSection
from urbop.robot.safety import EnvelopeLimits, SafetyEnvelope, inclination_rad
from urbop.robot.streamer import Streamer, StreamTiming, TickRecord, TiltMailbox, lateness_stats
from urbop.vision.calibration import PlateCalibration
from urbop.vision.detector import BallDetector
from urbop.vision.sources import FrameSource
from urbop.vision.tracking import locate_on_plate

LEVEL_TIMEOUT_S = 2.0    # levelling before the stop: 7 deg at 5 deg/s would be 1.4 s; at the envelope's rate ~0.2 s


class DryRunBall:
    """In a dry run nothing moves, so the ball the camera sees does not answer the commands. To
    compute the poses a closed-loop run would send, the controller is fed the observed ball plus
    the displacement the commanded tilts would have caused since the run started, from the
    model ``x'' = k g sin(tilt)`` (metres; integrated between frame times, 1 ms steps)."""

    def __init__(self, k: float, g: float = 9.81) -> None:
        self.k, self.g = k, g
        self.d = [0.0, 0.0]          # predicted displacement, m
        self.v = [0.0, 0.0]          # predicted velocity, m/s
        self._t: float | None = None

    def advance(self, t_s: float, tilt_rad: tuple[float, float]) -> None:
        if self._t is not None and t_s > self._t:
            n = max(1, int(math.ceil((t_s - self._t) / 0.001)))
            h = (t_s - self._t) / n
            for axis in (0, 1):
                a = self.k * self.g * math.sin(tilt_rad[axis])
                for _ in range(n):
                    self.v[axis] += a * h
                    self.d[axis] += self.v[axis] * h
        self._t = t_s if self._t is None else max(self._t, t_s)

    def predict(self, xy: tuple[float, float] | None) -> tuple[float, float] | None:
        return None if xy is None else (xy[0] + self.d[0], xy[1] + self.d[1])


class Terminated(Exception):
    """SIGTERM, turned into an exception in the main thread so the shutdown path runs."""


@dataclass
class RunResult:
    reason: str = ""                  # why it ended: duration, interrupted, terminated, error, camera, fell_off
    error: str = ""
    frames: int = 0
    found: int = 0
    dropped: int = 0
    started_s: float = math.nan       # monotonic
    ended_s: float = math.nan
    streamer: dict[str, Any] = field(default_factory=dict)
    processing_s: list[float] = field(default_factory=list)   # frame available -> tilt in the mailbox
    frame_age_s: list[float] = field(default_factory=list)    # capture -> tilt in the mailbox
    rows: list[dict[str, float]] = field(default_factory=list)
    envelope: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.reason in ("duration", "end of source")


def geometry_from_config(cfg: Config, home_pose: np.ndarray) -> PlateGeometry:
    return PlateGeometry.from_home_tcp(pose_to_matrix(home_pose),
                                       tool_offset(tuple(cfg.robot.tool_offset_m), tuple(cfg.robot.tool_rpy_deg)),
                                       pivot=cfg.robot.pivot, ball_radius_m=cfg.ball.radius_m)


def home_geometry(cfg: Config, current_pose: np.ndarray) -> PlateGeometry:
    """The plate geometry around the home pose (configured, or the pose the arm is at), after
    checking that the plate is level there."""
    home = np.asarray(cfg.robot.home_pose if len(cfg.robot.home_pose) == 6 else current_pose, dtype=np.float64)
    geom = geometry_from_config(cfg, home)
    err = math.degrees(geom.level_error_rad(home))
    if err > cfg.robot.level_tolerance_deg:
        raise RobotError(f"the plate is not level at the home pose ({err:.2f} deg off, tolerance "
                         f"{cfg.robot.level_tolerance_deg:g} deg): move the arm so the plate is level, or check "
                         "[robot] tool_rpy_deg / home_pose")
    if len(cfg.robot.home_pose) == 6:
        dist = float(np.linalg.norm(home[:3] - np.asarray(current_pose)[:3]))
        if dist > 0.005:
            raise RobotError(f"the arm is {1000 * dist:.0f} mm from the configured home pose: move it there first "
                             "(urbop never makes large moves on its own)")
    return geom


class StopSignals:
    """Ctrl-C (SIGINT) and SIGTERM for the loops: noted by the handler, raised by :meth:`check`.

    Python raises a signal handler's exception at whatever bytecode the main thread runs next:
    inside a finalizer it is printed and dropped (a run once went on for its whole duration
    after a SIGINT), between a frame's count and its row it leaves the record a row short (a CI:
    31 rows for 32 frames), and inside a queue's or a lock's critical section it can leave a
    lock held for good (a recorded sim once hung after its SIGTERM, its video thread waiting on
    an empty queue and the main thread joining it). So by default the handler only notes the
    signal, and the loop calls :meth:`check` at a frame's boundary, where the exception leaves
    everything whole; the loops never block for long between two checks (a frame period).

    :meth:`raising` is for the waits that have nothing half-done to leave (the join while the
    plate levels after the loop): there a signal raises at once, so a second Ctrl-C cuts the
    levelling short. ``raise_at_once=True`` raises everywhere (the old way; nothing uses it)."""

    def __init__(self, raise_at_once: bool = False) -> None:
        self.received: int | None = None
        self.replaced: dict[int, Any] | None = None     # the handlers install() replaced
        self.raise_at_once = raise_at_once

    @property
    def reason(self) -> str:
        """"interrupted" (SIGINT), "terminated" (SIGTERM), or "" (none yet)."""
        return {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated"}.get(self.received, "")

    def install(self) -> Callable[[], None]:
        """Install the handlers (main thread only); returns a function restoring the old ones."""
        if threading.current_thread() is not threading.main_thread():
            return lambda: None

        def handler(signum, frame):  # noqa: ARG001
            if self.raise_at_once:
                self.received = signum
                self.check()
            elif self.received is None:
                self.received = signum          # only noting: the first signal says why

        old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        self.replaced = old

        def restore() -> None:
            for sig, h in old.items():
                signal.signal(sig, h)
        return restore

    @contextlib.contextmanager
    def raising(self):
        """Within: a signal that comes raises at once (for a wait with nothing half-done)."""
        before, self.raise_at_once = self.raise_at_once, True
        try:
            yield
        finally:
            self.raise_at_once = before

    def check(self) -> None:
        if self.received == signal.SIGINT:
            raise KeyboardInterrupt
        if self.received == signal.SIGTERM:
            raise Terminated()


class SignalsHeld:
    """Ctrl-C and SIGTERM held while a run's outputs are written (after its loop): from
    :meth:`hold` on the first one is noted (and said, on stderr), not raised, so the record,
    the CSVs and summary.json are finished whole; :meth:`release` restores the handlers and
    delivers the noted signal again (its own handler raises then: exit 130 or 143, the outputs
    complete), unless the command is ending on an error anyway. A second one while held raises at once: the way out of a write that hangs.
    Main thread only; elsewhere it holds nothing."""

    def __init__(self, prog: str = "urbop") -> None:
        self.prog = prog
        self.received: int | None = None
        self._restore: Callable[[], None] | None = None

    def hold(self, previous: dict[int, Any] | None = None) -> None:
        """Hold from now on. ``previous``: the handlers to restore at release, when the ones in
        place now are a loop's own (``StopSignals.replaced``): the loop hands over to the hold
        with no moment between them in which a signal would act at once."""
        if self._restore is not None or threading.current_thread() is not threading.main_thread():
            return

        def handler(signum, frame):  # noqa: ARG001
            if self.received is None:
                self.received = signum
                again = "Ctrl-C" if signum == signal.SIGINT else "SIGTERM"
                sys.stderr.write(f"{self.prog}: finishing the run's outputs first ({again} again to abandon them)\n")
                return
            self.release(deliver=False, say=False)
            raise KeyboardInterrupt if signum == signal.SIGINT else Terminated()

        replaced = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        old = dict(previous) if previous is not None else replaced

        def restore() -> None:
            for sig, h in old.items():
                signal.signal(sig, h)
        self._restore = restore

    def release(self, deliver: bool | None = None, say: bool = True) -> None:
        """Restore the handlers; deliver the held signal again if ``deliver`` (None: unless an
        exception is on its way out, in a ``finally``: the error is what ends the command then,
        and its message must not be replaced by "interrupted"; a signal not delivered is said,
        unless ``say`` is False)."""
        if self._restore is None:
            return
        self._restore()
        self._restore = None
        sig, self.received = self.received, None
        if deliver is None:
            deliver = sys.exc_info()[1] is None
        if sig is None:
            return
        if deliver:
            signal.raise_signal(sig)
        elif say:
            # Said, not dropped in silence: the person pressed it, and sees why nothing more came of it.
            name = "Ctrl-C" if sig == signal.SIGINT else "SIGTERM"
            sys.stderr.write(f"{self.prog}: the {name} that came while the outputs were written is not acted on: "
                             "the command ends on its error\n")


_HELD: dict[str, SignalsHeld] = {}


def command_signals_held(prog: str) -> SignalsHeld:
    """The one :class:`SignalsHeld` of a command (``prog``: its name, as its lines say it), made
    on first use: the command's loop hands over to it and its ``finally`` releases the same one."""
    if prog not in _HELD:
        _HELD[prog] = SignalsHeld(prog)
    return _HELD[prog]


def install_sigterm() -> Callable[[], None]:
    """Turn SIGTERM into :class:`Terminated` in the main thread; returns a restore function."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):  # noqa: ARG001
        raise Terminated()

    old = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, old)


def freeze_heap() -> None:
    """Collect the garbage made before the run, and keep what is left out of the run's
    collections (until ``gc.unfreeze()``, which run_loop calls on its way out).

    A garbage collection holds the interpreter lock, and the streamer's thread (whose commands
    kick the robot's 0.5 s watchdog) cannot run meanwhile. Measured in the test session with a
    ``gc.callbacks`` timer: full collections of its heap took 100-450 ms, one collection took
    2.0 s (it ran finalizers: an in-process ur_rtde interface's destructor alone waits 0.5 s
    holding the lock), and in-process live runs went 0.5 s without a command and the
    watchdog stopped them (two suites in a row). Collected here, before the watchdog starts,
    and frozen, the collections during the run see only what the run made."""
    gc.collect()
    gc.freeze()


def _check_corner_with_robot(arm: Arm, pose: np.ndarray, max_tilt_deg: float) -> None:
    """The robot's own verdict on one corner of the envelope. ur_rtde answers False both when
    the pose is outside the limits and when the command did not complete (the control script
    not ready within its 3 s, a protective stop, the program not running), so a False is
    looked into: a stopped arm is named as such, and a verdict is asked for once more before
    the pose is called outside the limits (the same pose always gets the same answer)."""
    for attempt in range(2):
        if arm.is_pose_within_safety_limits(pose):
            return
        problem = arm.state().problem()
        if problem:
            raise RobotError(f"checking the envelope with the robot: {problem}")
        if attempt == 0:
            time.sleep(0.5)
    raise SafetyError(f"the robot says the pose {np.round(pose, 4).tolist()} (a corner of the "
                      f"+-{max_tilt_deg:g} deg envelope) is outside its safety limits")


def run_loop(cfg: Config, *, source: FrameSource, arm: Arm, geometry: PlateGeometry,
             detector: BallDetector, calibration: PlateCalibration, controller: BallController,
             duration_s: float | None, dry_run: bool = False,
             on_frame: Callable[[dict[str, float], Any], None] | None = None,
             on_tick: Callable[[TickRecord], None] | None = None,
             on_event: Callable[[str, dict[str, Any]], None] | None = None,
             status: Callable[[str], None] | None = None, status_interval_s: float = 1.0,
             truth: Callable[[Any], tuple[float, float]] | None = None,
             stop_check: Callable[[], str] | None = None,
             on_started: Callable[[], None] | None = None,
             on_step: Callable[[LoopStep], None] | None = None,
             on_view: Callable[[LoopStep, Any, RunResult], None] | None = None,
             outputs_held: "SignalsHeld | None" = None) -> RunResult:
    """Run until ``duration_s`` (None: until the source ends or Ctrl-C). See the module doc.

    ``on_step`` sees each processed frame as a :class:`~urbop.loop.step.LoopStep` (pixels,
    detection, the exact controller input and output, what went to the mailbox): the run
    record's hook. ``on_view`` sees the same step with the streamer's status and the loop's
    counters (the live view's feed; absent, the loop does no work for a view).
    ``outputs_held``: the loop's signal handlers give way to this hold as it ends (instead of
    the ones it found), so a Ctrl-C after the loop waits for the caller's outputs."""
    result = RunResult()
    event = on_event or (lambda kind, data: None)
    limits = EnvelopeLimits.from_config(cfg.limits)
    envelope = SafetyEnvelope(limits, geometry)
    # Before anything moves: every corner of the tilt envelope must pass our checks and the
    # robot's own safety limits.
    for pose in envelope.extreme_poses():
        envelope.check_pose(pose)
        _check_corner_with_robot(arm, pose, cfg.limits.max_tilt_deg)
    timing = StreamTiming.from_config(cfg.actuator, cfg.robot, cfg.camera.fps)
    mailbox = TiltMailbox()
    streamer = Streamer(arm, envelope, timing, mailbox, stale_frame_s=cfg.robot.stale_frame_s,
                        level_rate_rad_s=math.radians(cfg.robot.level_rate_deg_s), dry_run=dry_run,
                        on_tick=on_tick, rt_priority=cfg.robot.rt_priority)
    controller.reset()
    # First calls build caches (the calibration's lens-correction grid, about 70 ms of Python):
    # do that now, not while the streamer needs the interpreter to keep its deadlines.
    cam = calibration.camera
    calibration.to_plate(cam.width_px / 2.0, cam.height_px / 2.0)
    signals = StopSignals()
    restore = signals.install()
    hold_s = cfg.robot.ball_lost_hold_s
    dry_ball = DryRunBall(cfg.ball.k) if dry_run else None
    last_seen = None
    lost_reported = False
    next_status = 0.0
    freeze_heap()
    raised = RaisedSection(cfg.robot.loop_rt_priority)    # frame -> mailbox, above other programs
    result.started_s = time.monotonic()
    try:
        streamer.start()
        event("started", {"mode": timing.mode, "period_s": timing.period_s, "dry_run": dry_run})
        if on_started is not None:
            on_started()
        while True:
            signals.check()
            if streamer.error is not None:
                raise streamer.error
            if stop_check is not None:
                why = stop_check()
                if why:
                    result.reason = why
                    break
            now = time.monotonic()
            if duration_s is not None and now - result.started_s >= duration_s:
                result.reason = "duration"
                break
            # Raised from the read on: the camera's decode is on the frame's path to the arm, and a
            # loop thread that decodes at normal scheduling beside a browser on 2 busy cores fell
            # to 10-25 Hz (benchmarks/view.py --rig: 75-208 of 241 frames; raised, 240-241).
            raised.enter()
            frame = source.read()
            if frame is None:
                result.reason = "end of source"
                event("camera", {"message": "the frame source ended"})
                break
            t_proc0 = frame.available_s
            if not math.isfinite(t_proc0):
                t_proc0 = time.monotonic()
            # A detection off the plate (plus the ball's radius) is not the ball: "not found".
            det, xy = locate_on_plate(detector.track(frame.image), calibration, detector)
            st = streamer.status
            xy_seen = xy
            if dry_ball is not None:
                dry_ball.advance(frame.t_s, st.applied_tilt_rad)
                xy = dry_ball.predict(xy)
            # Timing for latency compensation: when this runs, when the streamer next takes a
            # target, and what it took last and when (all on the monotonic clock).
            meas = Measurement(frame.t_s, xy, st.applied_tilt_rad, now_s=time.monotonic(),
                               next_pickup_s=_finite_or_none(st.next_pickup_s),
                               target_tilt_rad=st.target_tilt_rad if math.isfinite(st.last_pickup_s) else None,
                               target_taken_s=_finite_or_none(st.last_pickup_s))
            out = controller.update(meas)
            mode, sent_tilt = mailbox_decision(xy is not None, frame.t_s, last_seen, hold_s, out.tilt_rad)
            mailbox.put(sent_tilt, mode, frame.t_s)
            raised.leave()
            if mode == TRACK:
                last_seen = frame.t_s
                if lost_reported:
                    event("ball found", {"t_s": frame.t_s - result.started_s})
                    lost_reported = False
            elif mode == LEVEL and not lost_reported:
                event("ball lost", {"t_s": frame.t_s - result.started_s, "reason": det.reason})
                lost_reported = True
            t_done = time.monotonic()
            result.frames += 1
            result.found += int(det.found)
            dropped = int(frame.dropped_before)
            result.dropped += dropped
            result.processing_s.append(t_done - t_proc0)
            result.frame_age_s.append(t_done - frame.t_s)
            tx, ty = truth(frame) if truth is not None else (math.nan, math.nan)
            row = run_frame_row(frame.index, frame.t_s - result.started_s, det, xy_seen, out, st.applied_tilt_rad,
                                mode, t_done - t_proc0, dropped, (tx, ty))
            result.rows.append(row)
            if on_frame is not None:
                on_frame(row, frame)
            if on_step is not None or on_view is not None:
                step = LoopStep(frame.index, frame.image, det, meas, out, mode, sent_tilt, row)
                if on_step is not None:
                    on_step(step)
                if on_view is not None:
                    on_view(step, st, result)
            if status is not None and t_done >= next_status:
                next_status = t_done + status_interval_s
                status(_status_line(result, row, streamer, t_done))
    except KeyboardInterrupt:
        result.reason = "interrupted"
        event("interrupted", {})
    except Terminated:
        result.reason = "terminated"
        event("terminated", {})
    except UrbopError as exc:
        result.reason = "error"
        result.error = str(exc)
        event("error", {"message": str(exc)})
    finally:
        raised.leave()
        if signals.received is not None and result.reason in ("duration", "end of source"):
            # A signal noted in the last frame, which ended for its own reason before the next
            # check: the run was still stopped by the signal, and says so (exit 130 / 143).
            result.reason = signals.reason
            event(signals.reason, {})
        try:
            try:
                # Every exit levels the plate first where the arm is reachable (the streamer
                # does it, at the envelope's rate, bounded), then stops the arm.
                if not dry_run:
                    if streamer.alive() and result.reason:
                        event("levelling", {"reason": result.reason})
                    with signals.raising():       # a second Ctrl-C cuts the wait short
                        streamer.level(timeout_s=LEVEL_TIMEOUT_S)
                    streamer.stop()
                else:
                    streamer.stop()
            except (KeyboardInterrupt, Terminated):
                # A second Ctrl-C (or a SIGTERM) while levelling: stop at once, where it is.
                streamer.level_report = "levelling cut short by a second interrupt: stopped where it was"
                streamer.levelled = False
                streamer.stop()
                if not result.reason:
                    result.reason = "interrupted"
        finally:
            if outputs_held is not None and signals.replaced is not None:
                outputs_held.hold(previous=signals.replaced)    # from the loop's handlers straight to the hold
            else:
                restore()
            gc.unfreeze()
        result.ended_s = time.monotonic()
        if streamer.error is not None and not result.error:
            result.reason = "error"
            result.error = str(streamer.error)
            event("error", {"message": str(streamer.error)})
        s = streamer.status
        result.streamer = {"mode": timing.mode, "period_s": timing.period_s, "tick_s": timing.tick_s,
                           "command": timing.command, "realtime": streamer.realtime,
                           "client_realtime": getattr(arm, "worker_realtime", ""),
                           "loop_realtime": raised.granted or "not asked (the run ended first)",
                           "first_command_s": streamer.first_command_s,
                           "ticks": s.ticks, "sent": s.sent,
                           "overruns": s.overruns, "lateness": lateness_stats(streamer.lateness_s),
                           "arm_stopped": streamer.stopped_arm and not streamer.abandoned,
                           "arm_unreachable": streamer.abandoned,
                           "levelled": streamer.levelled, "level": streamer.level_report,
                           "final_tilt_deg": [math.degrees(a) for a in s.applied_tilt_rad],
                           "final_inclination_deg": math.degrees(inclination_rad(s.applied_tilt_rad)),
                           "stall_recovered": streamer.stall_recovered,
                           "program_stopped": getattr(arm, "program_stopped", None),
                           "program": getattr(arm, "program_report", ""),
                           "reconnects": getattr(arm, "reconnects", 0),
                           "watchdog_kicks": arm.kick_report() if hasattr(arm, "kick_report") else None,
                           "joint_limited": streamer.joint_limited, "joint_unchecked": streamer.joint_unchecked,
                           "max_joint_speed_ratio": streamer.max_joint_ratio}
        result.envelope = {"rejected": envelope.rejected, "limited": envelope.limited,
                           "poses_checked": envelope.poses_checked}
        event("stopped", {"reason": result.reason, "error": result.error})
    return result


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _status_line(result: RunResult, row: dict[str, float], streamer: Streamer, now: float) -> str:
    elapsed = now - result.started_s
    s = streamer.status
    cam_hz = result.frames / elapsed if elapsed > 0 else 0.0
    arm_hz = s.ticks / elapsed if elapsed > 0 else 0.0
    if row["found"]:
        ball = f"ball ({1000 * row['x_m']:+6.1f}, {1000 * row['y_m']:+6.1f}) mm"
    else:
        ball = "ball  not seen        "
    return (f"t {elapsed:6.1f} s  {ball}  tilt cmd ({math.degrees(row['cmd_tilt_x_rad']):+5.2f}, "
            f"{math.degrees(row['cmd_tilt_y_rad']):+5.2f}) arm ({math.degrees(s.applied_tilt_rad[0]):+5.2f}, "
            f"{math.degrees(s.applied_tilt_rad[1]):+5.2f}) deg  camera {cam_hz:4.1f} Hz  arm {arm_hz:5.1f} Hz  "
            f"dropped {result.dropped}  overruns {s.overruns}  [{row['mailbox_mode']}]")


def print_status(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()
