"""``urbop replay RECORD_OR_VIDEO``: run the detector, estimator and controller again over a
run record (``--record DIR`` of ``urbop sim`` / ``urbop run``) or over a plain video or image
folder, at full speed; write track.csv, commands.csv, summary.json and replay.png, and with
``--compare`` set recorded against recomputed (compare.csv, compare.png)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from urbop import cli


def register(sub: argparse._SubParsersAction) -> None:
    from urbop.commands.flags import add_controller_flags

    p = sub.add_parser("replay", help="replay a run record or a video through the detector and controller",
                       description="Replay RECORD_OR_VIDEO at full speed through the same detector, "
                                   "pixel-to-plate mapping and controller. A run record replays with its own "
                                   "configuration, calibration and HSV unless overridden (--config, --kp..., "
                                   "--calibration, --hsv), feeding the controller the arm state and timing it "
                                   "saw in the run; with unchanged settings the detections and commands come "
                                   "out exactly the same (--compare shows it). A plain video or image folder "
                                   "needs --hsv, and --calibration (plate metres) or --pixel-scale (pixel-derived "
                                   "positions) for the controller. Writes DIR/track.csv, commands.csv, "
                                   "summary.json, replay.png (+ compare.csv, compare.png). A record of the "
                                   "two-servo rig (urbop sim --rig servo-4bar --record) replays its touch-panel "
                                   "readings through the rig's controller (docs/servo-rig.md).")
    p.add_argument("source", metavar="RECORD_OR_VIDEO", help="a record folder, a video file, or an image folder")
    p.add_argument("--out", metavar="DIR", type=Path, help="output folder (default: out/replay-<time>)")
    p.add_argument("--compare", action="store_true",
                   help="compare recorded and recomputed detections and commands, frame by frame")
    p.add_argument("--partial", action="store_true",
                   help="replay what is readable of a damaged record or truncated video (problems are listed)")
    p.add_argument("--calibration", metavar="FILE", type=Path, help="camera/plate calibration (default: the record's)")
    p.add_argument("--hsv", metavar="FILE", type=Path, help="HSV calibration (default: the record's)")
    p.add_argument("--pixel-scale", metavar="MM_PER_PX", type=cli.positive_float,
                   help="plain videos without --calibration: feed the controller positions of the ball from the "
                        "image centre times this scale (pixel-derived, not plate coordinates)")
    p.add_argument("--config", metavar="FILE", type=Path,
                   help="TOML file overriding the configuration (a record's own, or the defaults)")
    add_controller_flags(p)
    p.add_argument("--fps", metavar="HZ", type=cli.positive_float,
                   help="plain videos: frame rate for timestamps when the file's is wrong or absent")
    p.add_argument("--no-dedupe", action="store_true", help="plain videos: treat every decoded frame as new")
    p.add_argument("--max-frames", metavar="N", type=cli.nonneg_int, help="stop after N frames")
    p.add_argument("--no-plots", action="store_true", help="skip replay.png and compare.png")
    from urbop.commands.flags import add_view_flags
    add_view_flags(p, "the replay (paced to the record's or video's own timing, so it can be watched; put --view "
                      "after RECORD_OR_VIDEO)")
    from urbop.outdir import add_overwrite_flag
    add_overwrite_flag(p)
    # add_controller_flags' overrides also read these (replay has no simulated run to set up).
    p.set_defaults(func=run, duration=None, seed=None, start=None)


# Every file `urbop replay` may write into --out: --overwrite removes them all first, so a replay
# without --compare leaves no compare.csv of an earlier one beside its summary.
OUTPUTS = ("track.csv", "commands.csv", "compare.csv", "replay.png", "compare.png", "summary.json")


def _check_out(args: argparse.Namespace) -> Path:
    from urbop.outdir import prepare_out_dir

    out = args.out or _default_out()
    if args.out is not None and Path(args.source).resolve() == args.out.resolve():
        from urbop.errors import OutputError
        raise OutputError(f"--out {args.out} is the replayed source; give the replay a folder of its own")
    return prepare_out_dir(out, OUTPUTS, overwrite=args.overwrite, command="replay")


def run(args: argparse.Namespace) -> int:
    from urbop.record.reader import is_record
    from urbop.record.rig import is_rig_record

    if is_rig_record(args.source):      # the two-servo rig's records: commands/replay_rig.py
        from urbop.commands.replay_rig import run_rig_replay
        return run_rig_replay(args)
    if is_record(args.source):
        return _run_record(args)
    return _run_plain(args)


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    from urbop.commands.flags import overrides_from_args

    o = overrides_from_args(args)
    if args.rate_hz is not None and args.mode is None:
        # Apply --rate-hz to the mode the configuration selects (fixed up once it is known).
        o.pop("actuator.rate_hz", None)
        o["__rate_hz"] = args.rate_hz
    return o


def _check_poles(args: argparse.Namespace, cfg) -> None:
    from urbop.errors import ConfigError

    if args.poles is not None and cfg.control.controller != "place":
        raise ConfigError(f"--poles sets the poles of the place controller; the controller is "
                          f"{cfg.control.controller!r} (add --controller place)")


def _with_rate(o: dict[str, Any], mode: str) -> dict[str, Any]:
    o = dict(o)
    rate = o.pop("__rate_hz", None)
    if rate is not None:
        o["actuator.servo_rate_hz" if mode == "servo" else "actuator.rate_hz"] = rate
    return o


# -- records --------------------------------------------------------------------------------
def _run_record(args: argparse.Namespace) -> int:
    from urbop.control.controller import make_controller
    from urbop.errors import RecordError
    from urbop.progress import Progress
    from urbop.record.reader import open_record, record_calibrations, record_config
    from urbop.record.replay import compare, detector_config_for, replay_record
    from urbop.vision.tracking import check_calibrations_fit

    if args.pixel_scale is not None:
        raise RecordError("--pixel-scale is for plain videos; a record replays with its calibration (or --calibration)")
    if args.fps is not None or args.no_dedupe:
        raise RecordError("--fps and --no-dedupe are for plain videos; a record carries its frames' times")
    rec = open_record(args.source, partial=args.partial)
    o = _overrides(args)
    base = record_config(rec, args.config, {})
    cfg = record_config(rec, args.config, _with_rate(o, base.actuator.mode))
    _check_poles(args, cfg)
    cal, hsv = record_calibrations(rec, args.calibration, args.hsv, need_hsv=rec.video_path is not None)
    detector_cfg = detector_config_for(rec, hsv, cal) if (rec.video_path is not None and hsv is not None) else None
    size = rec.meta.get("video_size_px") or [cfg.camera.width_px, cfg.camera.height_px]
    if detector_cfg is not None:
        check_calibrations_fit(cal, hsv, int(size[0]), int(size[1]), "the record's video")
    controller = make_controller(cfg)
    out = _check_out(args)
    feed, server = _start_view(args, cfg, f"urbop replay of {rec.path.name} ({rec.kind} record)",
                               (cfg.plate.size_x_m * 1000, cfg.plate.size_y_m * 1000), "mm")
    progress = Progress("urbop replay")
    try:
        result = replay_record(rec, calibration=cal, detector_cfg=detector_cfg, controller=controller,
                               hold_s=cfg.robot.ball_lost_hold_s, calibration_overridden=args.calibration is not None,
                               max_frames=args.max_frames, progress=progress.update,
                               on_frame=_ViewPacer(feed, len(rec.frames)) if feed is not None else None)
    finally:
        progress.done()
        _close_view(feed, server)
    if feed is not None:
        result.notes.append("paced to the record's own timing for --view (without --view it runs at full speed)")
    if result.stopped_early.startswith("the video ends"):
        if not args.partial:
            raise RecordError(f"{rec.video_path}: truncated: {result.stopped_early} (--partial replays the "
                              f"{len(result.rows)} readable frames)")
        rec.problems.append(f"{rec.video_path}: {result.stopped_early}: replayed the {len(result.rows)} frames before")
    if not result.rows:
        raise RecordError(f"{rec.path}: nothing could be replayed")
    cmp_summary, cmp_rows = (compare(rec, result) if args.compare else (None, None))
    settings = _settings(args, rec, cfg, cal, hsv, controller)
    summary = _summary(result, cfg, settings, rec=rec, compare_summary=cmp_summary)
    _write(out, result, summary, cfg, cmp_rows, plots=not args.no_plots, title=_title(rec, settings))
    _print(result, summary, out, rec=rec, compare_summary=cmp_summary, plots=not args.no_plots)
    return 130 if result.interrupted else 0


def _settings(args: argparse.Namespace, rec, cfg, cal, hsv, controller) -> dict[str, Any]:
    given = {k: v for k, v in _overrides(args).items()}
    if "__rate_hz" in given:
        given["rate_hz"] = given.pop("__rate_hz")
    changed = []
    if args.calibration is not None:
        changed.append(f"calibration {args.calibration}")
    if args.hsv is not None:
        changed.append(f"hsv {args.hsv}")
    if args.config is not None:
        changed.append(f"config {args.config}")
    changed += [f"{k} = {v}" for k, v in given.items()]
    return {"calibration": str(args.calibration) if args.calibration else (f"the record's ({cal.source})" if rec else None),
            "hsv": str(args.hsv) if args.hsv else (f"the record's ({hsv.source})" if hsv is not None and rec else None),
            "config_file": str(args.config) if args.config else None, "overrides": given,
            "changed": changed, "controller": controller.describe() if controller is not None else None}


# -- plain videos and image folders -------------------------------------------------------------
def _run_plain(args: argparse.Namespace) -> int:
    from urbop.config import load_config
    from urbop.control.controller import make_controller
    from urbop.errors import ConfigError, SourceError
    from urbop.progress import Progress
    from urbop.record.replay import replay_source
    from urbop.vision.calibration import load_calibration, load_hsv
    from urbop.vision.detector import BallDetector, DetectorConfig
    from urbop.vision.sources import open_source
    from urbop.vision.tracking import check_calibrations_fit

    p = Path(args.source)
    if not p.exists():
        raise SourceError(f"{p}: no such record, video file or image folder")
    if args.compare:
        raise ConfigError(f"--compare needs a run record (a folder with meta.json and frames.csv); {p} is a "
                          f"plain video or image folder, with nothing recorded to compare against")
    if args.hsv is None:
        raise ConfigError(f"{p} is not a record: give --hsv FILE (and --calibration FILE or --pixel-scale MM_PER_PX "
                          f"for the controller)")
    if args.calibration is not None and args.pixel_scale is not None:
        raise ConfigError("--calibration gives plate metres; --pixel-scale is only for replaying without one")
    o = _overrides(args)
    base = load_config(args.config)
    cfg = load_config(args.config, _with_rate(o, base.actuator.mode))
    _check_poles(args, cfg)
    hsv = load_hsv(args.hsv)
    cal = load_calibration(args.calibration) if args.calibration else None
    detector = BallDetector(DetectorConfig(hsv.hsv, hsv.radius_px, camera=cal.camera if cal else None,
                                           ball_radius_m=cal.ball_radius_m if cal else 0.0))
    scale = args.pixel_scale / 1000.0 if args.pixel_scale else None
    controller = make_controller(cfg) if (cal is not None or scale is not None) else None
    if controller is None:
        given = [f"--{f.replace('_', '-')}" for f in ("kp", "ki", "kd", "controller", "preset", "poles", "mode", "rate_hz")
                 if getattr(args, f, None) is not None]
        if given:
            # Without plate positions no controller runs: the flags would be silently ignored.
            raise ConfigError(f"{', '.join(given)} set{'s' if len(given) == 1 else ''} the controller, but without "
                              f"--calibration FILE or --pixel-scale MM_PER_PX no controller runs on {p}")
    out = _check_out(args)
    progress = Progress("urbop replay")
    with open_source(str(p), fps=args.fps, dedupe="off" if args.no_dedupe else "auto") as source:
        if source.info.kind not in ("video", "images"):
            raise SourceError(f"{p}: replay takes a record, a video file or an image folder (got a {source.info.kind})")
        check_calibrations_fit(cal, hsv, source.info.width_px, source.info.height_px, source.info.spec)
        info = source.info
        if cal is not None:
            extent, unit = (cfg.plate.size_x_m * 1000, cfg.plate.size_y_m * 1000), "mm"
        elif scale is not None:
            extent, unit = (info.width_px * scale * 1000, info.height_px * scale * 1000), "mm (pixel-derived)"
        else:
            extent, unit = (info.width_px, info.height_px), "px (no positions)"
        feed, server = _start_view(args, cfg, f"urbop replay of {p.name} ({info.kind}, positions "
                                              f"{'plate' if cal else 'pixel-derived' if scale else 'none'})", extent, unit)
        try:
            result = replay_source(source, detector, calibration=cal, pixel_scale_m_per_px=scale,
                                   controller=controller, hold_s=cfg.robot.ball_lost_hold_s,
                                   max_frames=args.max_frames, progress=progress.update,
                                   on_frame=_ViewPacer(feed, info.frame_count or 0) if feed is not None else None)
        finally:
            progress.done()
            _close_view(feed, server)
    if feed is not None:
        result.notes.append("paced to the video's own timing for --view (without --view it runs at full speed)")
    problems: list[str] = []
    if result.stopped_early.startswith("decoded"):
        if not args.partial:
            raise SourceError(f"{p}: {result.stopped_early} (--partial replays the {len(result.rows)} readable frames)")
        problems.append(f"{p}: {result.stopped_early}")
    if not result.rows:
        raise SourceError(f"{p}: no frame could be replayed")
    settings = {"calibration": str(args.calibration) if args.calibration else None, "hsv": str(args.hsv),
                "pixel_scale_mm_per_px": args.pixel_scale, "config_file": str(args.config) if args.config else None,
                "overrides": {k if k != "__rate_hz" else "rate_hz": v for k, v in o.items()},
                "controller": controller.describe() if controller is not None else None, "changed": []}
    summary = _summary(result, cfg, settings, problems=problems)
    title = f"urbop replay: {p.name} ({result.source['kind']}, {result.positions} positions)"
    _write(out, result, summary, cfg, None, plots=not args.no_plots, title=title,
           pixel_extent_m=((source.info.width_px * scale, source.info.height_px * scale) if scale else None))
    _print(result, summary, out, plots=not args.no_plots)
    return 130 if result.interrupted else 0


# -- the live view ------------------------------------------------------------------------------
def _start_view(args: argparse.Namespace, cfg, title: str, extent: tuple[float, float], unit: str):
    from urbop.commands.flags import start_view

    return start_view(args, "replay", {"title": title, "plate_mm": list(extent), "positions_unit": unit,
                                       "setpoint_mm": list(cfg.control.setpoint_mm),
                                       "max_tilt_deg": cfg.limits.max_tilt_deg, "controller": cfg.control.controller},
                      command="urbop replay")


def _close_view(feed, server) -> None:
    from urbop.commands.flags import close_view

    if feed is not None and feed.outcome is None:
        import sys
        exc = sys.exc_info()[1]
        if exc is None:
            stop = " (STOP on the page)" if feed.stop_requested_s is not None else ""
            feed.finish(f"urbop replay ended{stop}: {feed.frames_published} frames shown; the outputs are being "
                        f"written", True)
    close_view(feed, server)


class _ViewPacer:
    """With --view, each replayed frame goes to the page at the record's (or video's) own
    pace: the replay waits until the frame's time has come on the wall clock, so a person can
    watch it (without --view it runs at full speed)."""

    def __init__(self, feed, total: int) -> None:
        self.feed, self.total, self.n = feed, total, 0
        self.t0_wall: float | None = None
        self.t0_media = 0.0

    def __call__(self, image, row: dict[str, Any]) -> None:
        import time

        t = float(row["t_s"])
        now = time.monotonic()
        if self.t0_wall is None:
            self.t0_wall, self.t0_media = now, t
        wait = self.t0_wall + (t - self.t0_media) - now
        if wait > 0:
            time.sleep(min(wait, 1.0))
        self.n += 1
        found = bool(row.get("found"))
        if image is not None:
            self.feed.frame(image, time.monotonic(), {"found": found, "u_px": row.get("u_px"), "v_px": row.get("v_px"),
                                                      "r_px": row.get("r_px"), "reason": row.get("det_reason", "")})
        x, y = row.get("x_m", math.nan), row.get("y_m", math.nan)
        cmd = (row.get("cmd_tilt_x_rad", math.nan), row.get("cmd_tilt_y_rad", math.nan))
        self.feed.sample(t, (x, y), cmd, None, str(row.get("sent_mode", "")))
        self.feed.state({"t_s": t, "mailbox": row.get("sent_mode", ""), "frames": self.n,
                         "progress": f"{self.n}/{self.total} frames" if self.total else f"{self.n} frames"})


# -- outputs ------------------------------------------------------------------------------------
def _default_out() -> Path:
    from urbop.commands.flags import default_out

    return default_out("replay")


def _summary(result, cfg, settings: dict[str, Any], *, rec=None, compare_summary=None,
             problems: list[str] | None = None) -> dict[str, Any]:
    import numpy as np

    from urbop.control.metrics import run_metrics

    rows = result.rows
    found = [r for r in rows if r["found"]]
    s: dict[str, Any] = {
        "source": result.source, "positions": result.positions,
        "positions_note": {"plate": "plate frame, metres (calibration)",
                           "pixel-derived": "offset from the image centre times --pixel-scale (x right, y up): "
                                            "NOT plate coordinates (no lens or plate model)",
                           "none": "no calibration: detections only, no controller"}[result.positions],
        "settings": settings,
        "frames": len(rows), "detections_recomputed": result.recomputed if rec is None else sum(
            1 for r in rows if r["source"] == "video"),
        "detections_from_record": sum(1 for r in rows if r["source"] == "record"),
        "controller_updates": result.distinct,
        "detection_rate": len(found) / len(rows) if rows else 0.0,
        "wall_s": result.wall_s, "setup_s": result.setup_s, "media_s": result.media_s,
        "speed_x_real_time": result.speed_x,
        "decode_s": result.decode_s if rec is not None else None,
        "interrupted": result.interrupted, "stopped_early": result.stopped_early or None,
        "partial_problems": (rec.problems if rec is not None else problems or []),
        "record_notes": (rec.notes if rec is not None else []) + result.notes,
    }
    if rec is not None:
        s["record"] = {k: rec.meta.get(k) for k in ("kind", "urbop_version", "git_revision", "started_utc",
                                                    "complete", "closed", "end_reason", "video", "host")}
    sp = (cfg.control.setpoint_mm[0] / 1000.0, cfg.control.setpoint_mm[1] / 1000.0)
    pos = [r for r in found if math.isfinite(r.get("x_m", math.nan))]
    if pos and result.positions != "none":
        t = np.array([r["t_s"] for r in pos])
        err = np.array([[r["x_m"] - sp[0], r["y_m"] - sp[1]] for r in pos])
        s["measured"] = run_metrics(t, err, steady_window_s=cfg.sim.steady_window_s).to_dict()
    if compare_summary is not None:
        s["compare"] = compare_summary
    return s


def _write(out: Path, result, summary: dict[str, Any], cfg, cmp_rows, *, plots: bool, title: str,
           pixel_extent_m: tuple[float, float] | None = None) -> None:
    from urbop.loop.schema import PIXEL_RENAMES, REPLAY_COMMAND_COLUMNS, REPLAY_TRACK_COLUMNS
    from urbop.record.replay import COMPARED
    from urbop.runio import CsvRowWriter, write_json_atomic

    out.mkdir(parents=True, exist_ok=True)
    pixel = result.positions == "pixel-derived"
    cols = [PIXEL_RENAMES.get(c, c) if pixel else c for c in REPLAY_TRACK_COLUMNS]
    has_controller = bool(result.rows) and "cmd_tilt_x_rad" in result.rows[0]
    with CsvRowWriter(out / "track.csv", cols) as w:
        for r in result.rows:
            w.write({PIXEL_RENAMES.get(k, k) if pixel else k: v for k, v in r.items()})
    files = ["track.csv"]
    if has_controller:
        with CsvRowWriter(out / "commands.csv", REPLAY_COMMAND_COLUMNS) as w:
            for r in result.rows:
                w.write(r)
        files.append("commands.csv")
    if cmp_rows is not None:
        ccols = ["frame", "t_s", "source", "same", "differs_in"] + [f"{p}_{k}" for k in COMPARED for p in ("rec", "new")]
        with CsvRowWriter(out / "compare.csv", ccols) as w:
            for r in cmp_rows:
                w.write(r)
        files.append("compare.csv")
    if plots and result.rows:
        _plot(out / "replay.png", result, cfg, summary, title, pixel_extent_m)
        files.append("replay.png")
        if cmp_rows:
            from urbop.record.plots import compare_plot

            c = summary["compare"]
            compare_plot(out / "compare.png", cmp_rows, title=title + ": recorded vs recomputed",
                         notes=[f"{c['identical_frames']}/{c['frames']} frames identical"])
            files.append("compare.png")
    files.append("summary.json")
    summary["files"] = files
    write_json_atomic(out / "summary.json", summary)


def _plot(path: Path, result, cfg, summary: dict[str, Any], title: str,
          pixel_extent_m: tuple[float, float] | None) -> None:
    import numpy as np

    from urbop.plots import trajectory_plot
    from urbop.runio import fmt_s

    rows = result.rows
    t = np.array([r["t_s"] for r in rows], dtype=np.float64)
    x = np.array([r["x_m"] for r in rows], dtype=np.float64)
    y = np.array([r["y_m"] for r in rows], dtype=np.float64)
    est = cmd = None
    if "cmd_tilt_x_rad" in rows[0]:
        est = (np.array([r["est_x_m"] for r in rows], dtype=np.float64),
               np.array([r["est_y_m"] for r in rows], dtype=np.float64))
        cmd = (np.array([r["cmd_tilt_x_rad"] for r in rows], dtype=np.float64),
               np.array([r["cmd_tilt_y_rad"] for r in rows], dtype=np.float64))
    if result.positions == "none":
        # No plate positions: draw the pixels (in "mm" = px / 1000 on the plot's scale).
        x = np.array([r["u_px"] for r in rows], dtype=np.float64) / 1000.0
        y = -np.array([r["v_px"] for r in rows], dtype=np.float64) / 1000.0
        info = result.source
        extent = (info["width_px"] / 1000.0, info["height_px"] / 1000.0)
        x, y = x - extent[0] / 2.0, y + extent[1] / 2.0
        labels = {"pos_label": "ball {name} (px from the image centre)", "area_label": "path in the image (px)"}
    elif result.positions == "pixel-derived":
        extent = pixel_extent_m
        labels = {"pos_label": "ball {name} (pixel-derived, not plate)", "area_label": "path (pixel-derived)"}
    else:
        extent = (cfg.plate.size_x_m, cfg.plate.size_y_m)
        labels = {"pos_label": "ball {name} (measured)", "area_label": "path on the plate (measured)"}
    m = summary.get("measured") or {}
    notes = [f"{summary['frames']} frames, ball found in {100 * summary['detection_rate']:.1f} %",
             f"replayed at {summary['speed_x_real_time']:.1f} x real time"]
    if m:
        notes += [f"settled to 1 cm: {fmt_s(m.get('settling_time_1cm_s'))}",
                  f"steady |r|: {1000 * m.get('steady_state_error_mean_m', math.nan):.1f} mm"]
    trajectory_plot(path, t, x, y, plate_size_m=extent,
                    setpoint_m=(cfg.control.setpoint_mm[0] / 1e3, cfg.control.setpoint_mm[1] / 1e3),
                    est_x_m=est[0] if est else None, est_y_m=est[1] if est else None, cmd_tilt_rad=cmd,
                    max_tilt_rad=math.radians(cfg.limits.max_tilt_deg), tilt_label="commanded tilt (recomputed)",
                    title=title, notes=notes, est_label="{name} estimated", **labels)


def _title(rec, settings: dict[str, Any]) -> str:
    changed = ", ".join(settings["changed"]) if settings["changed"] else "the record's settings"
    return f"urbop replay: {rec.path.name} ({rec.kind} record) with {changed}"


def _print(result, summary: dict[str, Any], out: Path, *, rec=None, compare_summary=None, plots: bool) -> None:
    src = result.source
    what = f"{rec.path} ({rec.kind} record" + (
        f", {rec.meta['video']['codec']} video" if rec.meta.get("video") else ", no video") + ")" if rec else (
        f"{src['path']} ({src['kind']}, {src['width_px']}x{src['height_px']})")
    print(f"urbop replay: {summary['frames']} frames of {what} in {result.wall_s:.2f} s "
          f"({result.speed_x:.1f} x real time; setup {result.setup_s:.2f} s)"
          + ("   INTERRUPTED" if result.interrupted else ""))
    for note in summary["record_notes"]:
        print(f"  note: {note}")
    for problem in summary["partial_problems"]:
        print(f"  partial: {problem}")
    rec_n, from_rec = summary["detections_recomputed"], summary["detections_from_record"]
    print(f"  detections: {rec_n} recomputed from the pixels" + (f", {from_rec} taken from the record (no pixels)"
                                                                 if from_rec else "")
          + f"; ball found in {100 * summary['detection_rate']:.1f} % of frames")
    s = summary["settings"]
    if rec is not None:
        print("  settings: " + ("the record's own (configuration, calibration, HSV)" if not s["changed"]
                                else "the record's, with " + ", ".join(s["changed"])))
    else:
        print(f"  positions: {result.positions} ({summary['positions_note']})")
    if compare_summary is not None:
        c = compare_summary
        if c["identical"]:
            print(f"  compare: identical: all {c['frames']} frames (detections, positions, estimates and commands, "
                  f"bit for bit)")
        else:
            m = c["max_abs_difference"]
            first = c["first_difference"]
            print(f"  compare: {c['differing_frames']} of {c['frames']} frames differ; detections identical in "
                  f"{c['detections_identical']}, commands in {c['commands_identical']}")
            print(f"    first at frame {first['frame']} (t = {first['t_s']:.3f} s) in {', '.join(first['fields'])}")
            print(f"    max |du| {m['u_px']:.3g} px, |dv| {m['v_px']:.3g} px, |dr| {m['r_px']:.3g} px, "
                  f"|dx| {1e3 * m['x_m']:.3g} mm, |dy| {1e3 * m['y_m']:.3g} mm, |d tilt| "
                  f"{math.degrees(max(m['cmd_tilt_x_rad'], m['cmd_tilt_y_rad'])):.3g} deg; found differs in "
                  f"{c['found_mismatches']} frames, mailbox mode in {c['mode_mismatches']}")
            ranges = ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in c["differing_ranges"])
            more = f" and {c['more_differing_ranges']} more" if c["more_differing_ranges"] else ""
            print(f"    differing frames: {ranges}{more}")
    print(f"  wrote {out}/: {', '.join(summary['files'])}")
