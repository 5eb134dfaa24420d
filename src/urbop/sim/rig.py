"""The simulated rig for live-path runs (``urbop run --sim``): ball physics in real time,
driven by the tilt the arm *reports* (its actual TCP pose, read over RTDE from the virtual
controller), seen by the synthetic camera at its frame rate.

So the whole chain of a live run is real except the physics and the pixels: frames come with
monotonic capture timestamps, the detector and controller run as on the robot, the streamer
commands the (virtual) arm through ur_rtde, and the plate tilt that moves the ball is the one
the arm really reached.

Threads: :class:`SimRig` runs the physics on its own thread (sub-stepped at ``physics_dt_s``
up to the wall clock, about every millisecond). :class:`RigCamera` is a frame source: ``read()``
waits for the next frame deadline of a fixed grid, renders the ball where it is then, and
returns the frame; if the reader is late by whole frames they are counted as dropped, as a
real camera's driver would drop them.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable


from urbop.config import Config
from urbop.sim import plant
from urbop.sim.camera import SyntheticCamera
from urbop.vision.sources import Frame, SourceInfo, _Base


@dataclass
class RigSample:
    t_s: float
    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    tilt_x_rad: float
    tilt_y_rad: float


class SimRig:
    """Real-time ball physics following a tilt source.

    ``tilt_source()`` returns the plate's current tilt (rad), e.g. from the arm's actual TCP
    pose through the plate geometry; it is called from the physics thread only.
    """

    def __init__(self, cfg: Config, tilt_source: Callable[[], tuple[float, float]],
                 start_xy_m: tuple[float, float], start_v_mps: tuple[float, float] = (0.0, 0.0),
                 history_hz: float = 200.0) -> None:
        self.cfg = cfg
        from urbop.sim.truth import twin_truth

        # The twin's world: [mismatch] applied (inertia, friction, level error); the controller
        # keeps the nominal configuration.
        self.truth = twin_truth(cfg)
        self.params = self.truth.plant_params(cfg)
        self._level = self.truth.level_error_rad
        self.tilt_source = tilt_source
        self._state: plant.State = (start_xy_m[0], start_xy_m[1], start_v_mps[0], start_v_mps[1])
        self._tilt = (0.0, 0.0)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.fell_off_at: float | None = None
        self.released_at: float | None = None
        self._history_period = 1.0 / history_hz
        self.history: list[RigSample] = []
        self.error: BaseException | None = None
        self._hold = True   # the ball is held at the start point until release()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="urbop-sim-rig", daemon=True)
        self._thread.start()

    def release(self) -> None:
        """Let go of the ball (it is held at its start point until then)."""
        with self._lock:
            self._hold = False
            self.released_at = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def state_at(self, t_s: float) -> tuple[float, float]:
        """The ball's (x, y) at ``t_s`` (monotonic) from the history, linear between samples
        (the current state if ``t_s`` is newer than the last sample)."""
        h = self.history
        if not h or t_s >= h[-1].t_s:
            state, _ = self.snapshot()
            return (state[0], state[1])
        lo, hi = 0, len(h) - 1
        if t_s <= h[0].t_s:
            return (h[0].x_m, h[0].y_m)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if h[mid].t_s <= t_s:
                lo = mid
            else:
                hi = mid
        a, b = h[lo], h[hi]
        f = (t_s - a.t_s) / (b.t_s - a.t_s) if b.t_s > a.t_s else 0.0
        return (a.x_m + (b.x_m - a.x_m) * f, a.y_m + (b.y_m - a.y_m) * f)

    def snapshot(self) -> tuple[plant.State, tuple[float, float]]:
        with self._lock:
            return self._state, self._tilt

    def _run(self) -> None:
        dt = self.cfg.sim.physics_dt_s
        last = time.monotonic()
        prev_tilt = None
        next_hist = last
        try:
            while not self._stop.is_set():
                time.sleep(0.0005)
                now = time.monotonic()
                tilt = self.tilt_source()
                span = now - last
                if prev_tilt is None:
                    prev_tilt = tilt
                rate = ((tilt[0] - prev_tilt[0]) / span, (tilt[1] - prev_tilt[1]) / span) if span > 0 else (0.0, 0.0)
                n = int(span / dt)
                with self._lock:
                    state = self._state
                    hold = self._hold
                for k in range(n):
                    if hold or self.fell_off_at is not None:
                        break
                    f = (k + 0.5) / n
                    tx = prev_tilt[0] + (tilt[0] - prev_tilt[0]) * f
                    ty = prev_tilt[1] + (tilt[1] - prev_tilt[1]) * f
                    state = plant.step(state, tx + self._level[0], ty + self._level[1], dt, self.params,
                                       rate[0], rate[1])
                    if not plant.on_plate(state, self.params):
                        self.fell_off_at = last + (k + 1) * dt
                        break
                last += n * dt
                with self._lock:
                    self._state = state
                    self._tilt = tilt
                prev_tilt = tilt
                if now >= next_hist:
                    next_hist += self._history_period
                    self.history.append(RigSample(now, state[0], state[1], state[2], state[3], tilt[0], tilt[1]))
        except BaseException as exc:  # noqa: BLE001 - reported by the owner
            self.error = exc


class RigCamera(_Base):
    """A live-like frame source over a :class:`SimRig`: frames paced on the monotonic clock,
    whose ``truth`` is the true ball (x, y) in plate metres."""

    def __init__(self, rig: SimRig, camera: SyntheticCamera, fps: float, latency_s: float = 0.0) -> None:
        self.rig = rig
        self.camera = camera
        self.period = 1.0 / fps
        # > 0: each frame is handed over this long after its capture (a webcam's pipeline), showing
        # the ball where the rig's history had it then.
        self.latency_s = float(latency_s)
        self._t0: float | None = None
        self._k = 0
        self.dropped = 0
        self.frames = 0
        self.info = SourceInfo("synthetic", "simulated rig camera", camera.width, camera.height, fps, None,
                               "monotonic: time.monotonic() at the end of the exposure")

    def read(self) -> Frame | None:
        if self.latency_s > 0:
            return self._read_late()
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        deadline = self._t0 + self._k * self.period
        dropped = 0
        if now - deadline > self.period:
            dropped = int((now - deadline) // self.period)
            self._k += dropped
            deadline = self._t0 + self._k * self.period
        wait = deadline - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        t = time.monotonic()
        state, _ = self.rig.snapshot()
        on = self.rig.fell_off_at is None
        image = self.camera.render([(state[0], state[1])] if on else None, self._k)
        frame = Frame(self._k, t, image, truth=(state[0], state[1]), dropped_before=dropped,
                      available_s=time.monotonic())
        self._k += 1
        self.dropped += dropped
        self.frames += 1
        return frame

    def _read_late(self) -> Frame | None:
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now - self.latency_s             # the first frame was captured a latency ago
        due = self._t0 + self._k * self.period + self.latency_s
        dropped = 0
        if now - due > self.period:
            dropped = int((now - due) // self.period)
            self._k += dropped
            due = self._t0 + self._k * self.period + self.latency_s
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        captured = due - self.latency_s
        x, y = self.rig.state_at(captured)
        on = self.rig.fell_off_at is None or self.rig.fell_off_at > captured
        image = self.camera.render([(x, y)] if on else None, self._k)
        frame = Frame(self._k, captured, image, truth=(x, y), dropped_before=dropped, available_s=time.monotonic())
        self._k += 1
        self.dropped += dropped
        self.frames += 1
        return frame

    def close(self) -> None:
        return None



class ArmPoseReader:
    """The arm's actual TCP pose, read on a connection of its own (as a separate sensor
    would), with the project's plain RTDE client rather than ur_rtde: ur_rtde's interfaces
    can crash their process when the controller drops the connection, and the rig lives in
    the run's process. If the stream ends, the last pose stays (the run reports the fault)."""

    def __init__(self, host: str, frequency_hz: float = 500.0, timeout_s: float = 3.0) -> None:
        from urbop.sim.vurc.rtdeclient import RtdeProbe

        self._probe = RtdeProbe(host, timeout_s=timeout_s)
        self._probe.negotiate()
        if not self._probe.setup_outputs(["actual_TCP_pose"], frequency_hz).recipe_id:
            raise RuntimeError("the controller does not offer actual_TCP_pose")
        self._probe.start()
        _, first = self._probe.next_data()
        self._pose = list(first["actual_TCP_pose"])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="arm-pose-reader", daemon=True)
        self._thread.start()

    def pose(self) -> list[float]:
        return self._pose

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                _, data = self._probe.next_data()
                self._pose = list(data["actual_TCP_pose"])
        except Exception:  # noqa: BLE001 - a dropped or stalled stream: keep the last pose
            pass

    def close(self) -> None:
        self._stop.set()
        self._probe.close()
        self._thread.join(2.0)
