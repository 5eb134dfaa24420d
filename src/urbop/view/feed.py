"""The live view's feed: what the loops publish and the page server reads.

A :class:`ViewFeed` holds only the *latest* of everything the page shows, behind one lock
that is held for a few assignments: the newest camera frame (a reference to the loop's own
array, never copied or encoded here: the server downsizes and encodes it in its own thread,
and only when a page is ready for a frame), a bounded ring of plot samples (old ones fall off),
the run's state, the last events, a sweep's result rows, and the outcome. Nothing ever waits
on a reader: a slow page simply sees fewer frames. Times are on the monotonic clock (seconds)
unless named otherwise; tilts in radians, positions in metres.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from itertools import islice
from typing import Any, Callable, Iterable, Mapping

# Plot samples kept for the page (at 30 Hz, 50 s; the page shows the last 20 s).
SAMPLES_KEPT = 1500
EVENTS_KEPT = 50


def _num(v: Any) -> float | None:
    """A JSON-safe number (NaN and infinities become null)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


class Prescaled:
    """A frame already downscaled for the page (in the view's own process), with the camera
    frame's full size, which the detection's pixel numbers refer to."""

    __slots__ = ("array", "full_w", "full_h", "scale")

    def __init__(self, array: Any, full_w: int, full_h: int, scale: float) -> None:
        self.array, self.full_w, self.full_h, self.scale = array, int(full_w), int(full_h), float(scale)


class ViewFeed:
    """Latest-value publisher (thread-safe; writers never block on readers).

    ``kind`` is what is shown: ``run``, ``run-sim``, ``replay``, ``sweep`` or ``record``;
    ``meta`` static facts for the page (title, plate size, set-point, tilt limit)."""

    def __init__(self, kind: str, meta: Mapping[str, Any] | None = None) -> None:
        self.kind = kind
        self.meta: dict[str, Any] = dict(meta or {})
        self._lock = threading.Lock()
        self._frame: tuple[int, Any, float, dict[str, Any]] | None = None   # seq, image, capture_s, overlay
        self._frame_seq = 0
        self._samples: deque[tuple] = deque(maxlen=SAMPLES_KEPT)
        self._sample_seq = 0
        self._state: dict[str, Any] = {}
        self._events: deque[tuple[int, float, str, str]] = deque(maxlen=EVENTS_KEPT)
        self._event_seq = 0
        self._sweep: list[dict[str, Any]] = []
        self._sweep_info: dict[str, Any] = {}
        self.outcome: dict[str, Any] | None = None
        self.frames_published = 0
        # The STOP button: what a press does (set by the command that can stop), and whether it came.
        self._stop_action: Callable[[], None] | None = None
        self.stop_requested_s: float | None = None
        # Told of each new frame (the server: a non-blocking wake-up of its event loop).
        self._listener: Callable[[], None] | None = None
        # A mirror (urbop.view.proc): whether the mirrored feed's page can stop it.
        self.mirrored_can_stop: bool | None = None

    def listen(self, listener: Callable[[], None] | None) -> None:
        """``listener()`` is called, without the lock, after each new frame; it must not block."""
        self._listener = listener

    # -- writers (the loops) -------------------------------------------------------------------
    def frame(self, image: Any, capture_s: float, overlay: Mapping[str, Any] | None = None) -> None:
        """The newest camera frame (BGR array, kept by reference) captured at ``capture_s``
        (monotonic) with the detection to draw (``found``, ``u_px``, ``v_px``, ``r_px``,
        ``reason``, full-resolution pixels)."""
        with self._lock:
            self._frame_seq += 1
            self._frame = (self._frame_seq, image, capture_s, dict(overlay or {}))
            self.frames_published += 1
        if self._listener is not None:
            self._listener()

    def sample(self, t_s: float, xy_m: tuple[float, float] | None, cmd_tilt_rad: tuple[float, float],
               arm_tilt_rad: tuple[float, float] | None, mode: str = "") -> None:
        """A point of the plots: ``t_s`` from the start, the measured ball (None: not seen),
        the commanded and the reported tilt (None: no arm)."""
        x, y = (xy_m if xy_m is not None else (math.nan, math.nan))
        ax, ay = (arm_tilt_rad if arm_tilt_rad is not None else (math.nan, math.nan))
        with self._lock:
            self._sample_seq += 1
            self._samples.append((self._sample_seq, t_s, x, y, cmd_tilt_rad[0], cmd_tilt_rad[1], ax, ay, mode))

    def state(self, values: Mapping[str, Any]) -> None:
        """Replace the run's state panel (mode, rates, overruns, ...)."""
        snapshot = dict(values)
        with self._lock:
            self._state = snapshot

    def event(self, kind: str, text: str = "") -> None:
        with self._lock:
            self._event_seq += 1
            self._events.append((self._event_seq, time.time(), kind, text))

    def sweep_setup(self, info: Mapping[str, Any]) -> None:
        """A sweep's parameters (names, keys, values, units) for the table and the heat map."""
        with self._lock:
            self._sweep_info = dict(info)

    def sweep_rows(self, rows: Iterable[Mapping[str, Any]]) -> None:
        new = [{k: (_num(v) if not isinstance(v, str) else v) for k, v in r.items()} for r in rows]
        with self._lock:
            self._sweep.extend(new)

    def finish(self, outcome: str, ok: bool, **extra: Any) -> None:
        """How it ended, in words (shown on the page)."""
        with self._lock:
            self.outcome = {"text": outcome, "ok": bool(ok), **extra}
        self.event("ended", outcome)

    # -- the STOP button -----------------------------------------------------------------------
    def allow_stop(self, action: Callable[[], None] | None) -> None:
        """``action`` ends the run as Ctrl-C does (None: nothing on the page can stop)."""
        self._stop_action = action

    @property
    def can_stop(self) -> bool:
        return self._stop_action is not None and self.outcome is None

    def request_stop(self) -> str:
        """A press of STOP (from the server's thread): ``stopping``, ``already stopping``,
        ``ended`` or ``nothing to stop``. Only the first press acts, so a second press never
        skips the levelling as a second Ctrl-C would."""
        with self._lock:
            if self.outcome is not None:
                return "ended"
            if self._stop_action is None:
                return "nothing to stop"
            if self.stop_requested_s is not None:
                return "already stopping"
            self.stop_requested_s = time.monotonic()
        self.event("stop", "STOP pressed on the page")
        self._stop_action()
        return "stopping"

    # -- readers (the server) ------------------------------------------------------------------
    def latest_frame(self) -> tuple[int, Any, float, dict[str, Any]] | None:
        with self._lock:
            return self._frame

    def update_since(self, sample_seq: int, event_seq: int, sweep_n: int) -> dict[str, Any]:
        """What a page that has seen up to these counters has not seen yet (JSON-safe)."""
        with self._lock:
            # Sample numbers are consecutive: the new ones are the last n (no scan of the ring
            # while the loop may be waiting for the lock).
            n_new = min(len(self._samples), self._sample_seq - sample_seq)
            samples = list(islice(reversed(self._samples), n_new))[::-1] if n_new > 0 else []
            events = [e for e in self._events if e[0] > event_seq]
            sweep = self._sweep[sweep_n:]
            state = self._state
            outcome = self.outcome
            stop_s = self.stop_requested_s
            sweep_info = self._sweep_info if sweep_n == 0 else None
        return {"type": "update",
                "samples": [[s[0]] + [_num(v) for v in s[1:8]] + [s[8]] for s in samples],
                "events": [{"seq": e[0], "time_unix": e[1], "kind": e[2], "text": e[3]} for e in events],
                "sweep": sweep, "sweep_n": sweep_n + len(sweep), "sweep_info": sweep_info,
                "state": {k: (v if isinstance(v, (str, bool)) or v is None else _num(v)) for k, v in state.items()},
                "outcome": outcome, "stop_requested": stop_s is not None,
                "can_stop": (self._stop_action is not None if self.mirrored_can_stop is None
                             else self.mirrored_can_stop)}

    # -- the mirror in the view's own process (urbop.view.proc) ---------------------------------
    def news_since(self, sample_seq: int, event_seq: int, sweep_n: int) -> dict[str, Any]:
        """What a mirror that has seen up to these counters lacks, raw (picklable, no JSON
        conversion: that is the mirror's server's work, in its own process)."""
        with self._lock:
            n_new = min(len(self._samples), self._sample_seq - sample_seq)
            samples = list(islice(reversed(self._samples), n_new))[::-1] if n_new > 0 else []
            n_ev = min(len(self._events), self._event_seq - event_seq)
            events = list(islice(reversed(self._events), n_ev))[::-1] if n_ev > 0 else []
            return {"samples": samples, "sample_seq": self._sample_seq, "events": events,
                    "event_seq": self._event_seq, "sweep": self._sweep[sweep_n:], "sweep_n": len(self._sweep),
                    "sweep_info": self._sweep_info, "state": self._state, "outcome": self.outcome,
                    "stop_requested_s": self.stop_requested_s, "can_stop": self._stop_action is not None,
                    "frames_published": self.frames_published, "frame_seq": self._frame_seq}

    def absorb(self, news: Mapping[str, Any]) -> None:
        """Apply :meth:`news_since` of the feed this one mirrors (its sequence numbers kept)."""
        with self._lock:
            self._samples.extend(news["samples"])
            self._sample_seq = news["sample_seq"]
            self._events.extend(news["events"])
            self._event_seq = news["event_seq"]
            self._sweep.extend(news["sweep"])
            self._sweep_info = news["sweep_info"]
            self._state = news["state"]
            self.outcome = news["outcome"]
            self.stop_requested_s = news["stop_requested_s"]
            self.frames_published = news["frames_published"]
            self.mirrored_can_stop = bool(news["can_stop"])

    def mirror_frame(self, seq: int, image: Any, capture_s: float, overlay: Mapping[str, Any]) -> None:
        """A frame of the mirrored feed, under its own number (``image``: already downscaled,
        a :class:`Prescaled`)."""
        with self._lock:
            self._frame_seq = seq
            self._frame = (seq, image, capture_s, dict(overlay))
        if self._listener is not None:
            self._listener()

    # -- adapters for the loops' own hooks -------------------------------------------------------
    def loop_step(self, step: Any, status: Any, result: Any) -> None:
        """One frame of the live loop (``urbop run``, as ``run_loop``'s ``on_view``): a
        :class:`urbop.loop.step.LoopStep`, the streamer's status (ticks, overruns, reported
        tilt) and the loop's result so far (counters). A few attribute reads and three short
        locked updates: cheap enough for the 30 Hz thread; the image is kept by reference."""
        det = step.detection
        if step.image is not None:
            overlay = {"found": bool(det.found), "u_px": det.u_px, "v_px": det.v_px, "r_px": det.r_px,
                       "reason": det.reason} if det is not None else {}
            self.frame(step.image, step.meas.t_s, overlay)
        self.sample(step.row.get("t_s", math.nan), step.meas.xy_m, step.out.tilt_rad, status.applied_tilt_rad,
                    step.sent_mode)
        elapsed = time.monotonic() - result.started_s
        frames = result.frames
        self.state({"t_s": elapsed, "mailbox": step.sent_mode,
                    "camera_hz": frames / elapsed if elapsed > 0 else None,
                    "arm_hz": status.ticks / elapsed if elapsed > 0 else None,
                    "ticks": status.ticks, "overruns": status.overruns, "dropped": result.dropped,
                    "frames": frames, "fault": status.error or ""})
