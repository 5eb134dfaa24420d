"""Reading a run record back (the folder :class:`urbop.record.writer.RecordWriter` makes).

:func:`open_record` checks what a replay depends on and says in one line what is wrong: a
folder that is not a record, a record of another format version, a missing or corrupt file,
a video that holds fewer frames than the rows refer to. With ``partial=True`` it keeps going
where it can and lists each problem in :attr:`Record.problems`; what cannot be replayed
without (no frames.csv, no calibration) still raises.

A record whose run died (``meta.json`` says ``"closed": false``) is readable: its rows were
flushed about every second and its video is cut where the muxer stopped; because its last
frames are missing it replays with ``partial=True``.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from urbop.control.controller import Measurement
from urbop.errors import ConfigError, RecordError
from urbop.loop.schema import RECORD_FRAME_COLUMNS
from urbop.record.writer import RECORD_FORMAT, RECORD_VERSION, VIDEO_CODECS

# Columns without which a record cannot be replayed at all.
REQUIRED_COLUMNS = ("frame", "video_frame", "t_s", "found", "u_px", "v_px", "r_px", "x_m", "y_m",
                    "applied_tilt_x_rad", "applied_tilt_y_rad", "cmd_tilt_x_rad", "cmd_tilt_y_rad")


@dataclass(frozen=True)
class RecordedFrame:
    """One frames.csv row, typed. Times on the record's clock; SI units."""
    frame: int
    video_frame: int                       # -1: not in the video (dropped by the encoder)
    t_s: float
    found: bool                            # the detector's answer
    u_px: float
    v_px: float
    r_px: float
    confidence: float
    det_mode: str
    det_reason: str
    meas: Measurement                      # exactly what the controller was given
    est_xy_m: tuple[float, float]
    est_v_mps: tuple[float, float]
    cmd_tilt_rad: tuple[float, float]      # as the controller computed it
    sent_mode: str
    sent_tilt_rad: tuple[float, float]     # as passed on (mailbox / actuator)
    true_xy_m: tuple[float, float]         # NaN outside the simulator
    setpoint_xy_m: tuple[float, float]


@dataclass
class Record:
    path: Path
    meta: dict[str, Any]
    frames: list[RecordedFrame]
    config_path: Path | None               # None: not readable (then the defaults, with --partial)
    calibration_path: Path | None
    hsv_path: Path | None
    video_path: Path | None                # None: no video (not rendered, or missing with --partial)
    video_frames: int | None               # frames the writer says it wrote (closed records)
    notes: list[str] = field(default_factory=list)     # facts worth telling (incomplete run, ...)
    problems: list[str] = field(default_factory=list)  # what --partial had to skip

    @property
    def kind(self) -> str:
        return str(self.meta.get("kind", "unknown"))

    @property
    def closed(self) -> bool:
        return bool(self.meta.get("closed", False))

    @property
    def t0_s(self) -> float:
        """Origin of the replay's times: the first recorded frame's capture time. (A live run's
        frames carry its source's clock, which for a video file given as the camera is the
        video's own time, not the monotonic clock of meta.json's clock.t0_s.)"""
        return self.frames[0].t_s if self.frames else 0.0

    @property
    def lossless(self) -> bool:
        v = self.meta.get("video") or {}
        return bool(v.get("lossless", False))


def is_record(path: str | Path) -> bool:
    """A folder holding a record (meta.json or frames.csv), as opposed to a folder of images."""
    p = Path(path)
    return p.is_dir() and ((p / "meta.json").exists() or (p / "frames.csv").exists())


def open_record(path: str | Path, *, partial: bool = False) -> Record:
    p = Path(path)
    problems: list[str] = []
    notes: list[str] = []

    def problem(message: str) -> None:
        if not partial:
            raise RecordError(message + " (--partial replays what is readable)")
        problems.append(message)

    if not p.is_dir():
        raise RecordError(f"{p}: no such record folder")
    meta = _read_meta(p, problem)
    files = meta.get("files") if isinstance(meta.get("files"), dict) else {}

    def member(key: str, default: str) -> Path:
        name = files.get(key, default)
        return p / (name if isinstance(name, str) and name and "/" not in name else default)

    # Configuration and calibrations.
    config_path: Path | None = member("config", "config.toml")
    if not config_path.is_file():
        problem(f"{config_path}: missing (the record's configuration); with --partial the defaults are used")
        config_path = None
    cal_path: Path | None = member("calibration", "calibration.toml")
    if not cal_path.is_file():
        cal_path = None    # the caller reports it, unless --calibration replaces it
    hsv_path: Path | None = member("hsv", "hsv.toml")
    if not hsv_path.is_file():
        hsv_path = None

    # The rows.
    frames_path = member("frames", "frames.csv")
    if not frames_path.is_file():
        raise RecordError(f"{frames_path}: missing: the record's frames (timestamps, detections, controller "
                          f"inputs) cannot be replayed without it")
    frames = _read_frames(frames_path, closed=bool(meta.get("closed", False)), problem=problem, notes=notes)
    if not frames:
        raise RecordError(f"{frames_path}: holds no frames")

    # The video.
    video_meta = meta.get("video")
    video_path: Path | None = None
    video_frames: int | None = None
    wants_video = any(f.video_frame >= 0 for f in frames)
    if isinstance(video_meta, dict) or wants_video:
        name = video_meta.get("file") if isinstance(video_meta, dict) else None
        candidates = [p / name] if isinstance(name, str) and name and "/" not in name else [
            p / VIDEO_CODECS[c][1] for c in VIDEO_CODECS]
        video_path = next((c for c in candidates if c.is_file()), None)
        if video_path is None:
            problem(f"{candidates[0]}: missing (the record's video); with --partial the recorded detections "
                    f"are replayed through the controller only")
        elif video_path.stat().st_size == 0:
            problem(f"{video_path}: empty; with --partial the recorded detections are replayed through the "
                    f"controller only")
            video_path = None
    referenced = max((f.video_frame for f in frames), default=-1) + 1
    if video_path is not None and meta.get("closed"):
        vf = meta.get("video_frames")
        video_frames = int(vf) if isinstance(vf, int) else None
        if video_frames is not None and video_frames < referenced:
            notes.append(f"the writer encoded {video_frames} of the {referenced} frames the rows refer to "
                         f"(the encoder failed or fell behind)")
        counted = _container_frame_count(video_path)
        if counted is not None and video_frames is not None and counted < video_frames:
            problem(f"{video_path}: holds {counted} frames but the record wrote {video_frames}: the video is "
                    f"truncated or corrupt")
    if not meta.get("closed", False) and meta:
        problem(f"{p}: the run died before its record was closed (meta.json says closed = false): its last "
                f"rows and video frames may be missing")
    elif meta and not meta.get("complete", False):
        notes.append(f"the run did not run its course: it ended with {meta.get('end_reason')!r}")
    return Record(p, meta, frames, config_path, cal_path, hsv_path, video_path, video_frames, notes, problems)


# -- pieces ---------------------------------------------------------------------------------
def _read_meta(p: Path, problem) -> dict[str, Any]:
    mp = p / "meta.json"
    if not mp.is_file():
        if (p / "frames.csv").is_file():
            problem(f"{mp}: missing (what the record is, its clock, codec and detector settings)")
            return {}
        raise RecordError(f"{p}: not a urbop record (no meta.json or frames.csv)")
    try:
        meta = json.loads(mp.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        problem(f"{mp}: not valid JSON ({exc})")
        return {}
    if not isinstance(meta, dict):
        problem(f"{mp}: expected a JSON object")
        return {}
    if meta.get("format") != RECORD_FORMAT:
        raise RecordError(f"{mp}: not a urbop record (format {meta.get('format')!r}, expected {RECORD_FORMAT!r})")
    version = meta.get("version")
    if version != RECORD_VERSION:
        problem(f"{mp}: record format version {version!r} (written by urbop {meta.get('urbop_version', '?')}); "
                f"this urbop reads version {RECORD_VERSION}")
    return meta


def _cell_float(text: str) -> float:
    return math.nan if text == "" else float(text)


def _cell_opt(text: str) -> float | None:
    return None if text == "" else float(text)


def _read_frames(path: Path, *, closed: bool, problem, notes: list[str]) -> list[RecordedFrame]:
    try:
        raw = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        problem(f"{path}: not UTF-8 text (corrupt)")
        raw = path.read_bytes().decode("utf-8", errors="replace")
    lines = raw.splitlines(keepends=True)
    if not lines:
        raise RecordError(f"{path}: empty (not even a header)")
    header = next(csv.reader([lines[0]]))
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise RecordError(f"{path}: lacks the column(s) {', '.join(missing)} (a record of another version, "
                          f"or not a urbop record)")
    unknown = [c for c in header if c not in RECORD_FRAME_COLUMNS]
    if unknown:
        notes.append(f"frames.csv has columns this urbop does not know: {', '.join(unknown)}")
    body = lines[1:]
    if body and not body[-1].endswith("\n"):
        # A row cut by a crash while it was being written.
        if closed:
            problem(f"{path}: the last row is incomplete although the record was closed (corrupt)")
        else:
            notes.append("the last row of frames.csv was cut by the crash and is ignored")
        body = body[:-1]
    out: list[RecordedFrame] = []
    for lineno, values in enumerate(csv.reader(body), start=2):
        if len(values) != len(header):
            problem(f"{path}: line {lineno} has {len(values)} fields, expected {len(header)} (corrupt)")
            continue
        row = dict(zip(header, values))
        try:
            out.append(_frame(row))
        except (ValueError, KeyError) as exc:
            problem(f"{path}: line {lineno}: {exc} (corrupt)")
    prev = -1
    for f in out:
        if f.video_frame >= 0:
            if f.video_frame <= prev:
                raise RecordError(f"{path}: video_frame {f.video_frame} at frame {f.frame} does not increase "
                                  f"(corrupt)")
            prev = f.video_frame
    return out


def _frame(row: dict[str, str]) -> RecordedFrame:
    def num(name: str) -> float:
        try:
            return _cell_float(row.get(name, ""))
        except ValueError:
            raise ValueError(f"column {name!r} holds {row.get(name)!r}, not a number") from None

    def opt(name: str) -> float | None:
        try:
            return _cell_opt(row.get(name, ""))
        except ValueError:
            raise ValueError(f"column {name!r} holds {row.get(name)!r}, not a number") from None

    def integer(name: str) -> int:
        text = row.get(name, "")
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"column {name!r} holds {text!r}, not a whole number") from None

    x, y = opt("x_m"), opt("y_m")
    xy = (x, y) if x is not None and y is not None else None
    tx, ty = opt("target_tilt_x_rad"), opt("target_tilt_y_rad")
    target = (tx, ty) if tx is not None and ty is not None else None
    t_s = num("t_s")
    if not math.isfinite(t_s):
        raise ValueError("column 't_s' is empty")
    meas = Measurement(t_s, xy, (num("applied_tilt_x_rad"), num("applied_tilt_y_rad")), now_s=opt("now_s"),
                       next_pickup_s=opt("next_pickup_s"), target_tilt_rad=target, target_taken_s=opt("target_taken_s"))
    cmd = (num("cmd_tilt_x_rad"), num("cmd_tilt_y_rad"))
    sent = (num("sent_tilt_x_rad"), num("sent_tilt_y_rad")) if row.get("sent_tilt_x_rad", "") != "" else cmd
    return RecordedFrame(
        frame=integer("frame"), video_frame=integer("video_frame"), t_s=t_s, found=integer("found") != 0,
        u_px=num("u_px"), v_px=num("v_px"), r_px=num("r_px"), confidence=num("confidence"),
        det_mode=row.get("det_mode", ""), det_reason=row.get("det_reason", ""), meas=meas,
        est_xy_m=(num("est_x_m"), num("est_y_m")), est_v_mps=(num("est_vx_mps"), num("est_vy_mps")),
        cmd_tilt_rad=cmd, sent_mode=row.get("sent_mode", ""), sent_tilt_rad=sent,
        true_xy_m=(num("true_x_m"), num("true_y_m")), setpoint_xy_m=(num("setpoint_x_m"), num("setpoint_y_m")))


def _container_frame_count(path: Path) -> int | None:
    """The frame count the container's header announces (None: it does not say)."""
    import cv2

    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    try:
        if not cap.isOpened():
            return 0
        n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        return int(n) if math.isfinite(n) and 0 < n < 1e9 else None
    finally:
        cap.release()


def record_config(rec: Record, extra_file: str | Path | None, overrides: dict[str, Any]) -> Any:
    """The configuration to replay with: the defaults, the record's config.toml, the user's
    --config file, then the flags. A record whose config.toml this urbop cannot read (keys of
    another version) is reported as such."""
    from urbop.config import KEYS_ADDED_LATER, keys_missing_from, load_config_files

    paths: list[Any] = []
    legacy: dict[str, Any] = {}
    if rec.config_path is not None:
        paths.append(rec.config_path)
        try:
            # What the record's urbop did for keys it did not know yet (not what the user's
            # --config or flags say: those still win).
            missing = keys_missing_from(rec.config_path, list(KEYS_ADDED_LATER))
            if extra_file is not None:
                missing = keys_missing_from(extra_file, missing)
        except ConfigError as exc:
            raise RecordError(f"{exc} (the record's configuration or --config)") from None
        legacy = {k: KEYS_ADDED_LATER[k] for k in missing}
    try:
        base = load_config_files(paths, legacy)
    except ConfigError as exc:
        raise RecordError(f"{exc} (the record's configuration: a record of another urbop version?)") from None
    if extra_file is None and not overrides:
        return base
    return load_config_files(paths + ([extra_file] if extra_file is not None else []), {**legacy, **overrides})


def record_calibrations(rec: Record, calibration: str | Path | None, hsv: str | Path | None,
                        need_hsv: bool) -> tuple[Any, Any]:
    """The calibration and HSV files to replay with: the user's, else the record's."""
    from urbop.vision.calibration import load_calibration, load_hsv

    cal_file = calibration or rec.calibration_path
    if cal_file is None:
        raise RecordError(f"{rec.path}/calibration.toml: missing; give --calibration FILE")
    hsv_file = hsv or rec.hsv_path
    if need_hsv and hsv_file is None:
        raise RecordError(f"{rec.path}/hsv.toml: missing; give --hsv FILE")
    cal = load_calibration(cal_file)
    hsv_cal = load_hsv(hsv_file) if hsv_file is not None else None
    return cal, hsv_cal
