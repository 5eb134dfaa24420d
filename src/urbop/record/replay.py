"""Offline replay: the same detector, pixel-to-plate mapping and controller as the run, over
recorded frames, at full speed (never paced to real time).

* :func:`replay_record` replays a run record. Each frame's pixels go through a detector built
  exactly as the run's (same HSV, radius range and settings, same tracking order); the plate
  position goes into a :class:`~urbop.control.controller.Measurement` carrying everything
  else the controller saw in the run (capture time, the tilt the arm reported, the streamer's
  timing), so that with unchanged settings the detections and commands come out bit for bit
  the same, and with a new detector, calibration or gain they show what that would have done
  *given what the arm did* (the replay is open loop: the recorded arm does not react).
* :func:`replay_source` replays a plain video or image folder through
  :func:`urbop.vision.tracking.track_source`, with a given calibration (or pixel-derived
  positions, clearly labelled), feeding the controller positions and capture times only.
* :func:`compare` sets recorded against recomputed, frame by frame.

What comes out is rows (dicts, SI units); writing files and plots is the command's job.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields, replace
from typing import Any, Callable

from urbop.control.controller import BallController, ControlOutput, Measurement
from urbop.errors import RecordError
from urbop.record.reader import Record, RecordedFrame
from urbop.loop.step import SENT_TO_ACTUATOR, mailbox_decision


# What --compare compares. Exact equality (NaN equals NaN): replay with the record's settings
# must reproduce it bit for bit.
COMPARED = ("found", "u_px", "v_px", "r_px", "x_m", "y_m", "est_x_m", "est_y_m", "cmd_tilt_x_rad",
            "cmd_tilt_y_rad", "sent_mode", "sent_tilt_x_rad", "sent_tilt_y_rad")
DETECTION_FIELDS = ("found", "u_px", "v_px", "r_px")
COMMAND_FIELDS = ("cmd_tilt_x_rad", "cmd_tilt_y_rad", "sent_mode", "sent_tilt_x_rad", "sent_tilt_y_rad")


@dataclass
class ReplayResult:
    rows: list[dict[str, Any]] = field(default_factory=list)
    recomputed: int = 0            # frames whose detection was made again from pixels
    from_record: int = 0           # frames whose detection was taken from the record (no pixels)
    distinct: int = 0              # frames the controller was fed (plain videos skip repeats)
    wall_s: float = 0.0
    media_s: float = 0.0           # time the frames span (last - first capture time + a frame)
    interrupted: bool = False
    stopped_early: str = ""        # why frames were left out (video ended, --max-frames, ...)
    positions: str = "plate"       # plate | pixel-derived | none
    source: dict[str, Any] = field(default_factory=dict)
    decode_s: float = 0.0          # wall time spent reading/decoding frames
    setup_s: float = 0.0           # one-off work before the first frame (calibration caches)
    notes: list[str] = field(default_factory=list)

    @property
    def speed_x(self) -> float:
        """Media time over wall time (how many times faster than real time)."""
        return self.media_s / self.wall_s if self.wall_s > 0 else math.nan


def detector_config_for(rec: Record, hsv: Any, cal: Any) -> Any:
    """The run's detector settings (meta.json) with the HSV calibration to replay with."""
    from urbop.vision.detector import DetectorConfig

    saved = rec.meta.get("detector") or {}
    known = {f.name for f in fields(DetectorConfig)} - {"hsv", "radius_px", "camera"}
    kw = {k: v for k, v in saved.items() if k in known}
    camera = cal.camera if saved.get("camera_model") else None
    try:
        return DetectorConfig(hsv.hsv, hsv.radius_px, camera=camera, **kw)
    except (TypeError, ValueError) as exc:
        raise RecordError(f"{rec.path}/meta.json: detector settings cannot be used ({exc})") from None


def warm_up(calibration: Any) -> float:
    """Build the calibration's caches (its lens-correction grid, about 0.1 s of Python) before
    the frames, as the live loop does; returns the seconds it took (reported as setup)."""
    t = time.perf_counter()
    cam = calibration.camera
    calibration.to_plate(cam.width_px / 2.0, cam.height_px / 2.0)
    return time.perf_counter() - t


def _plate_xy(cal: Any, found: bool, u: float, v: float) -> tuple[float, float] | None:
    """As the loops do it: the calibration's mapping, and no position when it is not finite."""
    if not found:
        return None
    xy = cal.to_plate(u, v)
    if not all(math.isfinite(c) for c in xy):
        return None
    return xy


def replay_record(rec: Record, *, calibration: Any, detector_cfg: Any | None, controller: BallController,
                  hold_s: float, calibration_overridden: bool = False, max_frames: int | None = None,
                  progress: Callable[[float], None] | None = None,
                  on_frame: Callable[[Any, dict[str, Any]], None] | None = None) -> ReplayResult:
    """Replay ``rec`` (see the module doc). ``detector_cfg`` None replays the recorded
    detections (no pixels: a record without video). Ctrl-C stops cleanly (``interrupted``).
    ``on_frame(image, row)`` sees each replayed frame (image None without pixels)."""
    from urbop.vision.detector import BallDetector
    from urbop.vision.sources import VideoFileSource

    res = ReplayResult(source={"kind": "record", "record_kind": rec.kind, "path": str(rec.path),
                               "video": str(rec.video_path) if rec.video_path else None})
    frames = rec.frames if max_frames is None else rec.frames[:max_frames]
    if max_frames is not None and max_frames < len(rec.frames):
        res.stopped_early = f"--max-frames {max_frames}"
    detector = BallDetector(detector_cfg) if detector_cfg is not None and rec.video_path is not None else None
    video = None
    fps = float((rec.meta.get("video") or {}).get("fps") or 30.0)
    # Which rule passed the tilt on: the live streamer's mailbox, or the simulator's actuator
    # (a record without meta.json tells by its rows).
    live = rec.kind.startswith("run") or (rec.kind == "unknown" and bool(frames)
                                          and frames[0].sent_mode in ("track", "hold", "level"))
    controller.reset()
    t0 = rec.t0_s
    res.setup_s = warm_up(calibration)
    wall0 = time.perf_counter()
    next_video = 0
    last_seen: float | None = None
    n = len(frames)
    try:
        if detector is not None:
            td = time.perf_counter()
            video = VideoFileSource(rec.video_path, fps=fps, dedupe=False)
            res.decode_s += time.perf_counter() - td
        for k, f in enumerate(frames):
            image = None
            if video is not None and f.video_frame >= 0:
                td = time.perf_counter()
                got = None
                while next_video <= f.video_frame:
                    got = video.read()
                    if got is None:
                        break
                    next_video += 1
                res.decode_s += time.perf_counter() - td
                if got is None:
                    res.stopped_early = (f"the video ends after {next_video} frames; frames.csv refers to frame "
                                         f"{f.video_frame} (row {k})")
                    break
                image = got.image
            row = _replay_frame(f, image, detector, calibration, calibration_overridden, controller, t0,
                                live, hold_s, last_seen)
            if row["sent_mode"] == "track":
                last_seen = f.t_s
            if image is not None:
                res.recomputed += 1
            else:
                res.from_record += 1
            res.rows.append(row)
            if on_frame is not None:
                on_frame(image, row)
            if progress is not None:
                progress((k + 1) / n)
    except KeyboardInterrupt:
        res.interrupted = True
    finally:
        if video is not None:
            video.close()
    res.wall_s = time.perf_counter() - wall0
    res.distinct = len(res.rows)
    if res.rows:
        res.media_s = res.rows[-1]["t_s"] - res.rows[0]["t_s"] + 1.0 / fps
    res.positions = "plate"
    return res


def _replay_frame(f: RecordedFrame, image: Any, detector: Any, cal: Any, cal_overridden: bool,
                  controller: BallController, t0: float, live: bool, hold_s: float,
                  last_seen: float | None) -> dict[str, Any]:
    if image is not None:
        from urbop.vision.tracking import locate_on_plate
        d, _ = locate_on_plate(detector.track(image), cal, detector)    # as the run's loop does
        found, u, v, r = d.found, d.u_px, d.v_px, d.r_px
        det = {"source": "video", "confidence": d.confidence, "det_mode": d.mode, "det_stage": d.stage,
               "det_reason": d.reason}
        xy = _plate_xy(cal, found, u, v)
    else:
        found, u, v, r = f.found, f.u_px, f.v_px, f.r_px
        det = {"source": "record", "confidence": f.confidence, "det_mode": f.det_mode, "det_stage": "",
               "det_reason": f.det_reason}
        # The recorded position is exactly what the controller got (the simulator's measurement
        # model may have added plate noise to it); a new calibration maps the recorded pixels.
        xy = _plate_xy(cal, found, u, v) if cal_overridden else f.meas.xy_m
    out = controller.update(replace(f.meas, xy_m=xy))
    if live:
        mode, sent = mailbox_decision(xy is not None, f.t_s, last_seen, hold_s, out.tilt_rad)
    else:
        mode, sent = SENT_TO_ACTUATOR, out.tilt_rad
    return {"frame": f.frame, "video_frame": f.video_frame, "t_s": f.t_s - t0, "found": int(found),
            "u_px": u, "v_px": v, "r_px": r, **det, "duplicate_of": "",
            "x_m": xy[0] if xy is not None else math.nan, "y_m": xy[1] if xy is not None else math.nan,
            **_out_cols(out), "sent_mode": mode, "sent_tilt_x_rad": sent[0], "sent_tilt_y_rad": sent[1]}


def _out_cols(out: ControlOutput) -> dict[str, float]:
    return {"est_x_m": out.est_xy_m[0], "est_y_m": out.est_xy_m[1], "est_vx_mps": out.est_v_mps[0],
            "est_vy_mps": out.est_v_mps[1], "cmd_tilt_x_rad": out.tilt_rad[0], "cmd_tilt_y_rad": out.tilt_rad[1]}


def replay_source(source: Any, detector: Any, *, calibration: Any | None, pixel_scale_m_per_px: float | None,
                  controller: BallController | None, hold_s: float, max_frames: int | None = None,
                  progress: Callable[[float], None] | None = None,
                  on_frame: Callable[[Any, dict[str, Any]], None] | None = None) -> ReplayResult:
    """Replay a plain video or image folder. The controller (if any) sees each distinct
    picture once, at its capture time, with no arm state (a level plate, no streamer timing);
    repeats of a picture keep the last command. Positions: plate metres with ``calibration``;
    else, with ``pixel_scale_m_per_px``, the offset from the image centre times that scale
    (x right, y up): *pixel-derived*, not plate coordinates; else none (detections only)."""
    from urbop.vision.tracking import track_source

    info = source.info
    res = ReplayResult(source={"kind": info.kind, "path": info.spec, "width_px": info.width_px,
                               "height_px": info.height_px, "nominal_fps": info.fps,
                               "frame_count": info.frame_count, "timing": info.timing})
    res.positions = "plate" if calibration is not None else ("pixel-derived" if pixel_scale_m_per_px else "none")
    cx, cy = (info.width_px - 1) / 2.0, (info.height_px - 1) / 2.0
    if controller is not None:
        controller.reset()
    state: dict[str, Any] = {"out": None, "last_seen": None}
    if calibration is not None:
        res.setup_s = warm_up(calibration)
    wall0 = time.perf_counter()

    def on_row(row: dict[str, Any]) -> None:
        found = bool(row["found"])
        if calibration is not None:
            xy = (row["x_m"], row["y_m"]) if found and math.isfinite(row["x_m"]) and math.isfinite(row["y_m"]) else None
        elif pixel_scale_m_per_px:
            xy = ((row["u_px"] - cx) * pixel_scale_m_per_px, -(row["v_px"] - cy) * pixel_scale_m_per_px) if found else None
        else:
            xy = None
        out_row: dict[str, Any] = {
            "frame": row["frame"], "video_frame": row["frame"], "t_s": row["t_s"], "source": info.kind,
            "found": row["found"], "u_px": row["u_px"], "v_px": row["v_px"], "r_px": row["r_px"],
            "confidence": row["confidence"], "det_mode": row["mode"], "det_stage": "", "det_reason": row["reason"],
            "duplicate_of": row["duplicate_of"],
            "x_m": xy[0] if xy is not None else math.nan, "y_m": xy[1] if xy is not None else math.nan}
        if controller is not None:
            if row["duplicate_of"] == "" or state["out"] is None:
                out = controller.update(Measurement(row["t_s"], xy))
                mode, sent = mailbox_decision(xy is not None, row["t_s"], state["last_seen"], hold_s, out.tilt_rad)
                if xy is not None:
                    state["last_seen"] = row["t_s"]
                state["out"], state["sent"] = out, (mode, sent)
                res.distinct += 1
            out, (mode, sent) = state["out"], state["sent"]
            out_row.update(_out_cols(out))
            out_row.update({"sent_mode": mode, "sent_tilt_x_rad": sent[0], "sent_tilt_y_rad": sent[1]})
        res.rows.append(out_row)

    summary = track_source(source, detector, calibration, on_row=on_row, progress=progress, max_frames=max_frames,
                           on_frame=(lambda fr, det, row: on_frame(fr.image, res.rows[-1])) if on_frame else None)
    res.interrupted = summary.interrupted
    res.wall_s = time.perf_counter() - wall0
    res.recomputed = summary.frames
    if controller is None:
        res.distinct = summary.distinct_frames
    if res.rows:
        fps = info.fps if info.fps > 0 else 30.0
        res.media_s = res.rows[-1]["t_s"] - res.rows[0]["t_s"] + 1.0 / fps
    missing = (info.frame_count or 0) - summary.frames
    if missing > 0 and not summary.interrupted and (max_frames is None or summary.frames < max_frames):
        what = f"decoded {summary.frames} of the {info.frame_count} frames the container announces"
        if missing > max(2, 0.01 * info.frame_count):
            res.stopped_early = f"{what}: truncated or corrupt"
        else:
            # Containers without a frame index estimate the count from the duration.
            res.notes.append(f"{what} (an estimated count can be off by a frame or two)")
    elif max_frames is not None and summary.frames >= max_frames:
        res.stopped_early = f"--max-frames {max_frames}"
    return res


# -- compare ----------------------------------------------------------------------------------
def _recorded_values(f: RecordedFrame) -> dict[str, Any]:
    xy = f.meas.xy_m
    return {"found": int(f.found), "u_px": f.u_px, "v_px": f.v_px, "r_px": f.r_px,
            "x_m": xy[0] if xy is not None else math.nan, "y_m": xy[1] if xy is not None else math.nan,
            "est_x_m": f.est_xy_m[0], "est_y_m": f.est_xy_m[1],
            "cmd_tilt_x_rad": f.cmd_tilt_rad[0], "cmd_tilt_y_rad": f.cmd_tilt_rad[1],
            "sent_mode": f.sent_mode, "sent_tilt_x_rad": f.sent_tilt_rad[0], "sent_tilt_y_rad": f.sent_tilt_rad[1]}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _absdiff(a: Any, b: Any) -> float:
    """|a - b| for numbers; NaN against a number counts as infinitely different."""
    try:
        fa, fb = float(a), float(b)
    except (TypeError, ValueError):
        return 0.0 if a == b else math.inf
    if math.isnan(fa) and math.isnan(fb):
        return 0.0
    if math.isnan(fa) or math.isnan(fb):
        return math.inf
    return abs(fa - fb)


def compare(rec: Record, result: ReplayResult, max_ranges: int = 20) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Recorded against recomputed, frame by frame (exact: NaN equals NaN).

    Returns the summary (frames compared, how many identical, the first that differs and in
    what, the largest differences, the frame ranges that differ) and one row per frame for
    compare.csv.
    """
    rows: list[dict[str, Any]] = []
    max_abs = {k: 0.0 for k in COMPARED if k not in ("found", "sent_mode")}
    found_mismatch = mode_mismatch = 0
    first: dict[str, Any] | None = None
    ranges: list[list[int]] = []
    identical = 0
    det_identical = cmd_identical = 0
    for f, new in zip(rec.frames, result.rows):
        old = _recorded_values(f)
        diff = [k for k in COMPARED if not _same(old[k], new[k])]
        out = {"frame": f.frame, "t_s": new["t_s"], "source": new["source"], "same": int(not diff),
               "differs_in": " ".join(diff)}
        for k in COMPARED:
            out[f"rec_{k}"] = old[k]
            out[f"new_{k}"] = new[k]
        rows.append(out)
        if not any(k in diff for k in DETECTION_FIELDS):
            det_identical += 1
        if not any(k in diff for k in COMMAND_FIELDS):
            cmd_identical += 1
        if not diff:
            identical += 1
            continue
        if first is None:
            first = {"frame": f.frame, "t_s": new["t_s"], "fields": diff,
                     "recorded": {k: old[k] for k in diff}, "recomputed": {k: new[k] for k in diff}}
        if "found" in diff:
            found_mismatch += 1
        if "sent_mode" in diff:
            mode_mismatch += 1
        for k in max_abs:
            if old["found"] and new["found"] or k.startswith(("cmd", "sent", "est")):
                d = _absdiff(old[k], new[k])
                if math.isfinite(d):
                    max_abs[k] = max(max_abs[k], d)
        k = len(rows) - 1
        if ranges and ranges[-1][2] == k - 1:
            ranges[-1][1], ranges[-1][2] = f.frame, k
        else:
            ranges.append([f.frame, f.frame, k])
    n = len(rows)
    summary = {
        "frames": n, "identical_frames": identical, "differing_frames": n - identical,
        "identical": n > 0 and identical == n,
        "detections_identical": det_identical, "commands_identical": cmd_identical,
        "found_mismatches": found_mismatch, "mode_mismatches": mode_mismatch,
        "first_difference": first, "max_abs_difference": max_abs,
        "differing_ranges": [[a, b] for a, b, _ in ranges[:max_ranges]],
        "more_differing_ranges": max(0, len(ranges) - max_ranges),
        "note": ("exact comparison (bit for bit; NaN equals NaN); the largest differences are over frames "
                 "where both found the ball (pixels, plate) or over all frames (estimates, commands)"),
    }
    return summary, rows
