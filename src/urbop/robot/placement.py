"""Waiting for the ball to be placed at a trial's start (``urbop sweep --robot-ip`` / ``--sim``).

Between trials of a sweep on the arm the plate is level, the arm is stopped and no program runs:
someone (or, on the simulated twin, the twin itself) puts the ball down at the next start. The
trial begins when the tracker sees the ball **at rest near the start**: every detection of the
last ``still_s`` seconds within ``near_m`` of the start and within ``still_m`` of their mean,
with no frame missing the ball in between. ``timeout_s`` bounds the wait.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

from urbop.errors import UrbopError
from urbop.vision.calibration import PlateCalibration
from urbop.vision.detector import BallDetector
from urbop.vision.sources import FrameSource
from urbop.vision.tracking import locate_on_plate

NEAR_M = 0.015      # how far from the start a placed ball may rest
STILL_M = 0.002     # how far its detections may spread while it rests (detector noise is ~0.3 mm)
STILL_S = 1.0       # for how long


class PlacementTimeout(UrbopError):
    """The ball was not seen at rest near the start within the timeout."""


@dataclass
class Placement:
    xy_m: tuple[float, float]      # where the ball rests (mean of the last still_s)
    waited_s: float
    frames: int


def wait_for_ball(source: FrameSource, detector: BallDetector, calibration: PlateCalibration,
                  start_m: tuple[float, float], *, timeout_s: float, near_m: float = NEAR_M,
                  still_m: float = STILL_M, still_s: float = STILL_S,
                  status: Callable[[str], None] | None = None, status_interval_s: float = 2.0) -> Placement:
    """Read frames until the ball has rested near ``start_m`` for ``still_s``; see the module doc.
    Raises :class:`PlacementTimeout` (naming where the ball was last seen) after ``timeout_s``,
    and lets KeyboardInterrupt through (nothing moves while this waits)."""
    t0 = time.monotonic()
    window: list[tuple[float, float, float]] = []    # (t, x, y) of the current run of detections
    last_xy: tuple[float, float] | None = None
    frames = 0
    next_status = t0 + status_interval_s
    while True:
        now = time.monotonic()
        if now - t0 > timeout_s:
            where = ("not seen" if last_xy is None else
                     f"last seen at ({1000 * last_xy[0]:.0f}, {1000 * last_xy[1]:.0f}) mm")
            raise PlacementTimeout(f"the ball was not seen at rest within {1000 * near_m:.0f} mm of the start "
                                   f"({1000 * start_m[0]:.0f}, {1000 * start_m[1]:.0f}) mm for {still_s:g} s "
                                   f"within {timeout_s:g} s (the ball: {where})")
        frame = source.read()
        if frame is None:
            raise UrbopError("the camera ended while waiting for the ball to be placed")
        frames += 1
        _, xy = locate_on_plate(detector.track(frame.image), calibration, detector)
        if xy is None or math.hypot(xy[0] - start_m[0], xy[1] - start_m[1]) > near_m:
            window.clear()
        else:
            window.append((frame.t_s, xy[0], xy[1]))
            mx = sum(w[1] for w in window) / len(window)
            my = sum(w[2] for w in window) / len(window)
            # A moving ball: start the window again from the newest detection.
            while window and max(math.hypot(w[1] - mx, w[2] - my) for w in window) > still_m:
                window.pop(0)
                if window:
                    mx = sum(w[1] for w in window) / len(window)
                    my = sum(w[2] for w in window) / len(window)
            if window and window[-1][0] - window[0][0] >= still_s:
                return Placement((mx, my), time.monotonic() - t0, frames)
        if xy is not None:
            last_xy = xy
        if status is not None and now >= next_status:
            next_status = now + status_interval_s
            where = "not seen" if xy is None else f"at ({1000 * xy[0]:+.0f}, {1000 * xy[1]:+.0f}) mm"
            status(f"  waiting for the ball at ({1000 * start_m[0]:+.0f}, {1000 * start_m[1]:+.0f}) mm: "
                   f"ball {where}, {now - t0:.0f} of {timeout_s:g} s")
