"""Frame sources behind one interface: a live camera, a video file, a folder of images (and,
under the same :class:`FrameSource` protocol and :class:`Frame` type, the synthetic camera of
the twin, :mod:`urbop.sim.source`).

Every :class:`Frame` carries its decode-order ``index``, a capture timestamp ``t_s`` and the
BGR image. How ``t_s`` is made depends on the source and is stated in ``info.timing``:

* live camera: the capture time on ``time.monotonic()``: the driver's own timestamp mapped to
  the monotonic clock where the driver gives one (V4L2 stamps buffers with CLOCK_MONOTONIC),
  else the arrival time minus the calibrated camera latency (:class:`CaptureClock`);
* a video or image folder *played as a camera* (:class:`PacedSource`, what ``urbop run``
  opens for them): paced at its own frame rate, times rebased to the moment playback starts,
  on ``time.monotonic()``, so the live loop sees it as it would see a camera;
* video file: the container's presentation time of the first decoded copy of the picture.
  Some recorders write each real frame many times (``giusenso_green_test2.mp4`` says 250 fps
  and repeats each picture about 23 times): repeats are detected by comparing thumbnails,
  marked ``duplicate_of`` the frame they repeat, and given that frame's time, so time only
  advances when the picture changes while ``index`` stays the decode order. This is done only
  where the container's timing is implausible (regular repeats in its first frames) or when
  asked (``dedupe="on"``): a plausible stream keeps one timestamp per frame, even when the
  scene is still;
* image folder: no capture times exist, so ``t_s = index / fps`` (30 fps unless told);
* synthetic: simulated time, ``index / fps``, and each frame carries the truth.

A missing or unreadable source raises :class:`~urbop.errors.SourceError` with one line
naming it and what was expected.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Protocol

import cv2
import numpy as np

from urbop.errors import SourceError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


@dataclass(frozen=True)
class Frame:
    index: int                     # 0-based, decode order
    t_s: float                     # capture time, seconds (see the source's info.timing)
    image: np.ndarray              # BGR uint8 (H, W, 3)
    duplicate_of: int | None = None  # index of the earlier frame this one repeats
    name: str = ""                 # file name (image folders)
    truth: Any = None              # the twin's truth: BallTruth (synthetic source), ball (x, y) m (rig camera)
    dropped_before: int = 0        # live sources: frames the reader missed since the last read
    available_s: float = math.nan  # monotonic time the image was ready (NaN: when it was read)


@dataclass(frozen=True)
class SourceInfo:
    kind: str                      # "camera", "video", "images" or "synthetic"
    spec: str
    width_px: int
    height_px: int
    fps: float                     # nominal rate: obtained from the driver, the container, or given
    frame_count: int | None        # None when unknown (a live camera)
    timing: str                    # how t_s is made
    settings: dict[str, Any] = field(default_factory=dict)   # camera: asked / obtained
    notes: tuple[str, ...] = ()


class FrameSource(Protocol):
    info: SourceInfo

    def read(self) -> Frame | None: ...
    def close(self) -> None: ...
    def __enter__(self) -> "FrameSource": ...
    def __exit__(self, *exc: object) -> None: ...
    def __iter__(self) -> Iterator[Frame]: ...


class _Base:
    info: SourceInfo

    def read(self) -> Frame | None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[Frame]:
        while True:
            f = self.read()
            if f is None:
                return
            yield f


# -- repeated pictures ----------------------------------------------------------------------
class RepeatDetector:
    """Decides whether a frame repeats the last distinct picture: the largest difference of
    1/8-size grey thumbnails is at most ``threshold_dn``. Re-encoding leaves a repeated
    picture within 1-3 DN of the original; a real new picture (sensor noise, the ball moving)
    differs by more."""

    def __init__(self, threshold_dn: float = 6.0) -> None:
        self.threshold_dn = threshold_dn
        self._ref: np.ndarray | None = None
        self._ref_index = -1

    def check(self, index: int, image: np.ndarray) -> int | None:
        """``None`` if ``image`` is a new picture (it becomes the reference), else the index
        of the frame it repeats."""
        h, w = image.shape[:2]
        thumb = cv2.resize(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (max(1, w // 8), max(1, h // 8)),
                           interpolation=cv2.INTER_AREA)
        if self._ref is not None and self._ref.shape == thumb.shape \
                and int(cv2.absdiff(thumb, self._ref).max()) <= self.threshold_dn:
            return self._ref_index
        self._ref, self._ref_index = thumb, index
        return None


DEDUPE_MODES = ("auto", "on", "off")


def dedupe_mode(value: bool | str) -> str:
    """``True``/``False`` (older callers) or one of :data:`DEDUPE_MODES`."""
    if value is True:
        return "on"
    if value is False:
        return "off"
    if value in DEDUPE_MODES:
        return str(value)
    raise SourceError(f"dedupe must be one of {', '.join(DEDUPE_MODES)}, got {value!r}")


def container_repeats(runs: list[int]) -> tuple[bool, str]:
    """Whether runs of repeated pictures (lengths, in decode order, of a video's first frames)
    show a container whose nominal rate is implausible: each picture written several times,
    regularly, as a recorder does that writes at a fixed rate above its camera's. A still scene
    in a plausible stream (a ball at rest on a level plate) gives one long irregular run, or
    runs of 1 when anything moves, and is not merged. Returns (merge, why)."""
    frames, distinct = sum(runs), len(runs)
    # The last run may be cut by the end of the probe: judge on the complete ones.
    body = runs[:-1] if distinct > 3 else runs
    med = float(np.median(body)) if body else 0.0
    regular = sum(n for n in body if 0.5 * med <= n <= 1.5 * med) / max(1, sum(body))
    if distinct >= 3 and med >= 3 and frames >= 3 * distinct and regular >= 0.7:
        return True, (f"each picture repeats about {med:.0f} times, regularly (the container's rate is "
                      f"{frames / distinct:.1f} x the rate of distinct pictures): repeats merged")
    return False, (f"{distinct} distinct pictures in the first {frames} frames, no regular repeats: "
                   f"one timestamp per frame")


def _probe_runs(path: Path, frames: int, threshold_dn: float) -> list[int]:
    """Lengths of the runs of repeated pictures in the first ``frames`` frames of a video
    (read with a second capture, so the source's own stays at the start)."""
    cap = cv2.VideoCapture(str(path))
    rd = RepeatDetector(threshold_dn)
    runs: list[int] = []
    try:
        for i in range(frames):
            ok, img = cap.read()
            if not ok or img is None:
                break
            if rd.check(i, img) is None:
                runs.append(1)
            elif runs:
                runs[-1] += 1
    finally:
        cap.release()
    return runs


# -- video file -----------------------------------------------------------------------------
class VideoFileSource(_Base):
    """A video file. ``dedupe``: "on" merges repeated pictures (one time for all copies),
    "off" keeps one timestamp per frame, "auto" (default) merges only where the container's
    timing is implausible (:func:`container_repeats` on its first 2 s, at most 600 frames);
    ``info.settings["dedupe"]`` says which was used and why."""

    def __init__(self, path: str | Path, fps: float | None = None, dedupe: bool | str = "auto",
                 duplicate_threshold_dn: float = 6.0) -> None:
        p = Path(path)
        if not p.exists():
            raise SourceError(f"{p}: no such video file")
        if not p.is_file():
            raise SourceError(f"{p}: not a file")
        cap = cv2.VideoCapture(str(p))
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{p}: cannot open as a video (not a format OpenCV's {_backend_names()} can read)")
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise SourceError(f"{p}: no frame could be decoded (empty or corrupt video)")
        container_fps = float(cap.get(cv2.CAP_PROP_FPS))
        notes = []
        if fps is not None:
            if not (math.isfinite(fps) and fps > 0):
                raise SourceError(f"{p}: frame rate must be a positive number, got {fps!r}")
            rate, timing = float(fps), f"index / {fps:g} fps (given), repeats take the time of the frame they repeat"
            self._use_pts = False
        elif math.isfinite(container_fps) and 0 < container_fps <= 1000:
            rate, timing = container_fps, "container presentation time; repeats take the time of the frame they repeat"
            self._use_pts = True
        else:
            cap.release()
            raise SourceError(f"{p}: the container has no usable frame rate (it says {container_fps!r}); "
                              f"give one (--fps)")
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        h, w = first.shape[:2]
        mode = dedupe_mode(dedupe)
        if mode == "auto":
            probe = int(min(600, max(60, 2.0 * (container_fps if math.isfinite(container_fps) else 30.0))))
            merge, why = container_repeats(_probe_runs(p, probe, duplicate_threshold_dn))
        else:
            merge, why = mode == "on", f"--dedupe {mode}: " + ("repeats merged" if mode == "on" else
                                                                "one timestamp per frame")
        if not merge:
            timing = timing.replace("; repeats take the time of the frame they repeat", "").replace(
                ", repeats take the time of the frame they repeat", "")
        self.info = SourceInfo("video", str(p), w, h, rate, count if count > 0 else None, timing,
                               {"container_fps": container_fps, "backend": cap.getBackendName(),
                                "dedupe": {"mode": mode, "merged": merge, "why": why}}, tuple(notes))
        self._cap = cap
        self._pending: np.ndarray | None = first
        self._index = 0
        self._rate = rate
        self._last_t = -math.inf
        self._repeats = RepeatDetector(duplicate_threshold_dn) if merge else None
        self._times: dict[int, float] = {}
        self.distinct = 0

    def read(self) -> Frame | None:
        if self._cap is None:
            return None
        if self._pending is not None:
            img, self._pending = self._pending, None
        else:
            ok, img = self._cap.read()
            if not ok or img is None:
                return None
        i = self._index
        self._index += 1
        t = i / self._rate
        if self._use_pts:
            pts = float(self._cap.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
            # The position can lag by one frame or be missing with some backends; keep time
            # monotonic and fall back to the nominal rate only for that frame.
            if math.isfinite(pts) and pts >= 0 and (i == 0 or pts > self._last_t):
                t = pts
            self._last_t = max(self._last_t, t)
        dup = self._repeats.check(i, img) if self._repeats is not None else None
        if dup is None:
            self.distinct += 1
            self._times = {i: t}
        else:
            t = self._times.get(dup, t)
        return Frame(i, t, img, dup)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


# -- image folder ---------------------------------------------------------------------------
class ImageFolderSource(_Base):
    """A folder of images in sorted file-name order (or one image file)."""

    def __init__(self, path: str | Path, fps: float | None = None) -> None:
        p = Path(path)
        if not p.exists():
            raise SourceError(f"{p}: no such folder or image file")
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise SourceError(f"{p}: the folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
        else:
            files = [p]
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise SourceError(f"{p}: frame rate must be a positive number, got {fps!r}")
        self._files = files
        self._rate = float(fps) if fps is not None else 30.0
        first = self._load(files[0])
        h, w = first.shape[:2]
        self._first: np.ndarray | None = first
        given = "given" if fps is not None else "assumed: images carry no capture times; give --fps"
        self.info = SourceInfo("images", str(p), w, h, self._rate, len(files),
                               f"index / {self._rate:g} fps ({given})")
        self._index = 0

    @staticmethod
    def _load(f: Path) -> np.ndarray:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise SourceError(f"{f}: cannot read as an image")
        return img

    def read(self) -> Frame | None:
        i = self._index
        if i >= len(self._files):
            return None
        img = self._first if i == 0 and self._first is not None else self._load(self._files[i])
        self._first = None
        self._index += 1
        return Frame(i, i / self._rate, img, None, self._files[i].name)

    def next_time(self) -> float | None:
        """The time of the frame the next read() returns, without reading it (None at the end)."""
        return self._index / self._rate if self._index < len(self._files) else None

    def skip(self) -> None:
        """Pass over the next frame without decoding it."""
        if self._index < len(self._files):
            self._index += 1
            self._first = None


# -- live camera ----------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraRequest:
    """What to ask a camera for. ``exposure`` and ``white_balance_k`` are driver units
    (V4L2: exposure in 100 us steps, white balance in kelvin); None keeps the current value
    but still switches the automatic control off when ``lock_*`` is set."""
    width_px: int = 1920
    height_px: int = 1080
    fps: float = 30.0
    fourcc: str = "MJPG"
    lock_exposure: bool = True
    exposure: float | None = None
    lock_white_balance: bool = True
    white_balance_k: float | None = None


def _fourcc_text(value: float) -> str:
    v = int(value)
    text = "".join(chr((v >> (8 * k)) & 0xFF) for k in range(4))
    return text if text.isprintable() and text.strip() else f"0x{v:08x}"


def negotiate_camera(cap: Any, req: CameraRequest) -> dict[str, Any]:
    """Ask an opened ``cv2.VideoCapture``-like object for ``req`` and read back what it
    actually gives. Returns ``{"asked": ..., "obtained": ..., "refused": [...]}``; a setting
    is refused when the driver says no or reads back something else. Nothing here raises:
    cameras differ in what they allow, and the caller reports what it got.

    The order matters for V4L2: the pixel format before the size, the size before the rate.
    """
    asked: dict[str, Any] = {"fourcc": req.fourcc, "width_px": req.width_px, "height_px": req.height_px,
                             "fps": req.fps}
    refused: list[str] = []

    def put(name: str, prop: int, value: float) -> None:
        if not cap.set(prop, value):
            refused.append(name)

    put("fourcc", cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*req.fourcc))
    put("width_px", cv2.CAP_PROP_FRAME_WIDTH, req.width_px)
    put("height_px", cv2.CAP_PROP_FRAME_HEIGHT, req.height_px)
    put("fps", cv2.CAP_PROP_FPS, req.fps)
    if req.lock_exposure:
        # V4L2 through OpenCV: 1 = manual, 3 = aperture priority (auto); some backends use
        # the old 0.25 / 0.75 encoding, so try that when 1 is refused.
        asked["auto_exposure"] = "off"
        if not cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1) and not cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 0.25):
            refused.append("auto_exposure")
        if req.exposure is not None:
            asked["exposure"] = req.exposure
            put("exposure", cv2.CAP_PROP_EXPOSURE, req.exposure)
    if req.lock_white_balance:
        asked["auto_white_balance"] = "off"
        put("auto_white_balance", cv2.CAP_PROP_AUTO_WB, 0)
        if req.white_balance_k is not None:
            asked["white_balance_k"] = req.white_balance_k
            put("white_balance_k", cv2.CAP_PROP_WB_TEMPERATURE, req.white_balance_k)
    got = {"fourcc": _fourcc_text(cap.get(cv2.CAP_PROP_FOURCC)),
           "width_px": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
           "height_px": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
           "fps": float(cap.get(cv2.CAP_PROP_FPS)),
           "auto_exposure": float(cap.get(cv2.CAP_PROP_AUTO_EXPOSURE)),
           "exposure": float(cap.get(cv2.CAP_PROP_EXPOSURE)),
           "auto_white_balance": float(cap.get(cv2.CAP_PROP_AUTO_WB)),
           "white_balance_k": float(cap.get(cv2.CAP_PROP_WB_TEMPERATURE))}
    for name in ("fourcc", "width_px", "height_px"):
        if got[name] != asked[name] and name not in refused:
            refused.append(name)
    if abs(got["fps"] - req.fps) > 0.5 and "fps" not in refused:
        refused.append("fps")
    if req.lock_exposure and got["auto_exposure"] not in (1.0, 0.25) and "auto_exposure" not in refused:
        refused.append("auto_exposure")
    if req.lock_white_balance and got["auto_white_balance"] != 0.0 and "auto_white_balance" not in refused:
        refused.append("auto_white_balance")
    return {"asked": asked, "obtained": got, "refused": refused}


class CaptureClock:
    """Capture times of a live camera on this machine's ``time.monotonic()`` clock.

    ``driver_s`` is the driver's timestamp of a frame (s; NaN or <= 0 when it gives none),
    ``arrival_s`` the monotonic time the frame was handed over. Three cases:

    * the driver stamps frames on this machine's monotonic clock (V4L2 does: its buffer
      timestamps are CLOCK_MONOTONIC, and OpenCV passes them through ``CAP_PROP_POS_MSEC``):
      recognised when the first stamps lie between ``arrival - 1 s`` and ``arrival``, used as
      they are;
    * the driver stamps frames on another clock (its own counter, the epoch): the offset to the
      monotonic clock is the smallest ``arrival - driver`` seen so far (the frame that came
      through fastest) less the calibrated ``latency_s``, so a late frame keeps its capture time;
    * no (or non-advancing) driver stamps: ``arrival - latency_s``.

    The result never lies after the arrival and never goes backwards.
    """

    def __init__(self, latency_s: float = 0.0) -> None:
        if not (math.isfinite(latency_s) and 0.0 <= latency_s < 1.0):
            raise SourceError(f"camera latency must be within 0..1 s, got {latency_s!r}")
        self.latency_s = float(latency_s)
        self.mode = ""               # "driver (monotonic)", "driver (mapped)" or "arrival"
        self._offset = math.inf      # smallest arrival - driver
        self._last_driver = -math.inf
        self._last_t = -math.inf

    def capture_time(self, driver_s: float, arrival_s: float) -> float:
        usable = math.isfinite(driver_s) and driver_s > 0 and driver_s > self._last_driver
        if usable:
            self._last_driver = driver_s
            if not self.mode:
                self.mode = "driver (monotonic)" if 0.0 <= arrival_s - driver_s < 1.0 else "driver (mapped)"
        elif self.mode.startswith("driver"):
            usable = False           # a stamp that repeats or is missing: this frame by its arrival
        else:
            self.mode = "arrival"
        if usable and self.mode == "driver (monotonic)":
            t = driver_s
        elif usable:
            self._offset = min(self._offset, arrival_s - driver_s)
            t = driver_s + self._offset - self.latency_s
        else:
            t = arrival_s - self.latency_s
        t = min(t, arrival_s)
        t = max(t, self._last_t)
        self._last_t = t
        return t


class CameraSource(_Base):
    """A live camera through ``cv2.VideoCapture`` (index or device path). Frames carry their
    capture time on ``time.monotonic()`` (see :class:`CaptureClock`; ``latency_s`` is the
    calibrated capture-to-arrival latency used where the driver gives no timestamps)."""

    def __init__(self, device: int | str, request: CameraRequest | None = None,
                 capture_factory: Any = None, latency_s: float = 0.0) -> None:
        req = request or CameraRequest()
        if isinstance(device, str) and not os.path.exists(device):
            raise SourceError(f"{device}: no such camera device")
        factory = capture_factory or cv2.VideoCapture
        cap = factory(device)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"camera {device}: cannot be opened (no such camera, or it is busy)")
        settings = negotiate_camera(cap, req)
        got = settings["obtained"]
        self._cap = cap
        self._index = 0
        notes = tuple(f"refused: {name}" for name in settings["refused"])
        self.clock = CaptureClock(latency_s)
        self.info = SourceInfo("camera", str(device), got["width_px"], got["height_px"], got["fps"], None,
                               "capture time on time.monotonic(): the driver's timestamp where it gives one, "
                               f"else the arrival time minus the camera latency ({latency_s * 1000:.1f} ms)",
                               settings, notes)

    def read(self) -> Frame | None:
        if self._cap is None:
            return None
        if not self._cap.grab():
            raise SourceError(f"camera {self.info.spec}: the camera stopped delivering frames")
        arrival = time.monotonic()
        try:
            driver = float(self._cap.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
        except (cv2.error, TypeError, ValueError):
            driver = math.nan
        ok, img = self._cap.retrieve()
        if not ok or img is None:
            raise SourceError(f"camera {self.info.spec}: a frame could not be decoded")
        i = self._index
        self._index += 1
        return Frame(i, self.clock.capture_time(driver, arrival), img, available_s=time.monotonic())

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


# -- a recording played as a camera ---------------------------------------------------------
class PacedSource(_Base):
    """A video file or an image folder played as a live camera: each frame is handed over at
    its own time (the video's presentation times, or ``index / fps`` for images) counted from
    the first read, and carries that time on ``clock`` (``time.monotonic()``): the capture time
    a camera would have given it. That is how a live session is rehearsed without a camera.

    Open the video without merging repeated pictures (``dedupe=False``): every decoded frame is
    then handed over at its own presentation time, as a camera delivers every frame, a still
    scene included. When the loop falls behind, frames whose time has passed by more than a
    frame period are skipped, as a camera drops them, and counted in the next frame's
    ``dropped_before``. A source that can tell a frame's time before decoding it (an image
    folder: ``next_time()`` and ``skip()``) has its late frames passed over unread: decoding
    each one could take longer than a frame period on a loaded machine, and the playback
    would then never catch up."""

    def __init__(self, inner: FrameSource, clock: Any = time.monotonic, sleep: Any = time.sleep) -> None:
        self.inner = inner
        self._clock, self._sleep = clock, sleep
        self._start: float | None = None
        self._media0 = 0.0
        self._index = 0
        self.dropped = 0
        i = inner.info
        self._period = 1.0 / i.fps if i.fps and i.fps > 0 else 1.0 / 30.0
        self.info = SourceInfo(i.kind, i.spec, i.width_px, i.height_px, i.fps, i.frame_count,
                               f"played as a camera: paced at its own rate ({i.timing}), times rebased to the "
                               "start of playback on time.monotonic()", dict(i.settings),
                               i.notes + ("played as a camera",))

    def read(self) -> Frame | None:
        dropped = 0
        peek = getattr(self.inner, "next_time", None)
        while True:
            if self._start is not None and peek is not None:
                t = peek()
                if t is None:
                    return None
                if self._clock() - (self._start + (t - self._media0)) > self._period:
                    self.inner.skip()     # late: dropped unread
                    dropped += 1
                    continue
            f = self.inner.read()
            if f is None:
                return None
            now = self._clock()
            if self._start is None:
                self._start, self._media0 = now, f.t_s
            due = self._start + (f.t_s - self._media0)
            if peek is None and now - due > self._period:
                dropped += 1          # the loop is late: a camera would have dropped this frame
                continue
            if due > now:
                self._sleep(due - now)
            break
        self.dropped += dropped
        i = self._index
        self._index += 1
        return Frame(i, due, f.image, None, f.name, f.truth, dropped, self._clock())

    def close(self) -> None:
        self.inner.close()


# -- opening by name ------------------------------------------------------------------------
def open_source(spec: str, *, fps: float | None = None, dedupe: bool | str = "auto",
                camera_request: CameraRequest | None = None) -> FrameSource:
    """Open a real source by what a user types: a camera index (``0``) or device
    (``/dev/video0``), a folder of images, an image file, or a video file. (The synthetic
    camera is the twin's, :class:`urbop.sim.source.SyntheticSource`; ``urbop track synthetic``
    picks it above both.)"""
    text = str(spec).strip()
    if not text:
        raise SourceError("empty source: expected a video file, an image folder, a camera index or /dev/videoN")
    if text.isdigit() or text.startswith("/dev/video"):
        # A camera stamps every frame at capture and runs at the rate it is asked for: a rate
        # or a repeat rule given for it would be silently ignored, so it is refused.
        given = [f for f, on in (("--fps", fps is not None), ("--dedupe", dedupe != "auto")) if on]
        if given:
            raise SourceError(f"{text}: {' and '.join(given)} {'is' if len(given) == 1 else 'are'} for video files and image folders; a camera "
                              f"stamps each frame at capture (set its rate with [camera] fps in the config)")
        return CameraSource(int(text) if text.isdigit() else text, camera_request)
    p = Path(text)
    if not p.exists():
        raise SourceError(f"{p}: no such file or folder (expected a video file, an image folder, "
                          f"a camera index or /dev/videoN)")
    if p.is_dir() or p.suffix.lower() in IMAGE_SUFFIXES:
        return ImageFolderSource(p, fps)
    return VideoFileSource(p, fps, dedupe)


def open_live_source(spec: str, *, camera_request: CameraRequest | None = None, latency_s: float = 0.0,
                     fps: float | None = None) -> FrameSource:
    """What a live run opens: a camera (index or device) with capture times on the monotonic
    clock, or a video file / image folder played as a camera at its own rate
    (:class:`PacedSource`). Anything else is refused in one line."""
    text = str(spec).strip()
    if text.isdigit() or text.startswith("/dev/video"):
        return CameraSource(int(text) if text.isdigit() else text, camera_request, latency_s=latency_s)
    if text == "synthetic":
        raise SourceError("'synthetic' is not a live camera: use 'urbop run --sim' for the simulated twin")
    # Every decoded frame at its own time: merging repeated pictures is for offline timing.
    inner = open_source(text, fps=fps, dedupe=False)
    return PacedSource(inner)


def _backend_names() -> str:
    try:
        names = [cv2.videoio_registry.getBackendName(b) for b in cv2.videoio_registry.getStreamBackends()]
        return "/".join(names) or "video backends"
    except (AttributeError, cv2.error):
        return "video backends"
