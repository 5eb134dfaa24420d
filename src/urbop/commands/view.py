"""``urbop view RECORD``: a finished run record in the browser: its video with the recorded
detections drawn, the ball's path, x, y and the tilts against time, played at the record's own
pace (then again with ``--loop``), its events and how it ended. Nothing can move an arm from
this page: a record has no arm behind it."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from urbop import cli


def register(sub: argparse._SubParsersAction) -> None:
    from urbop.view.server import view_port

    p = sub.add_parser("view", help="show a finished run record in the browser (needs urbop[view])",
                       description="Serve RECORD (a --record folder of sim, run or run --sim) on a loopback "
                                   "address as the live view shows a run: the video with the recorded detections, "
                                   "the ball's path, x, y and the tilts against time, the events and the "
                                   "outcome. Plays at the record's own pace; Ctrl-C quits (exit 130), or "
                                   "--once ends after one playback (exit 0).")
    p.add_argument("record", metavar="RECORD", help="a record folder (meta.json, frames.csv, video)")
    p.add_argument("--port", metavar="PORT", type=view_port, default=0, help="port (default 0: a free one)")
    p.add_argument("--host", metavar="ADDR", default="127.0.0.1",
                   help="loopback address to serve on (127.x.y.z or ::1; default 127.0.0.1)")
    p.add_argument("--speed", metavar="X", type=cli.positive_float, default=1.0,
                   help="playback speed, times real time (default 1)")
    both = p.add_mutually_exclusive_group()
    both.add_argument("--loop", action="store_true", help="play the record again and again until Ctrl-C")
    both.add_argument("--once", action="store_true", help="end after one playback (default: keep serving "
                                                          "the last picture until Ctrl-C)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from urbop.record.reader import open_record, record_config
    from urbop.view.feed import ViewFeed
    from urbop.view.server import check_view_host, make_view_server

    host = check_view_host(args.host, flag="--host")
    rec = open_record(args.record)             # a damaged record is one line, as replay says it
    cfg = record_config(rec, None, {})
    if not rec.frames:
        from urbop.errors import RecordError
        raise RecordError(f"{rec.path}: the record holds no frames to show")
    summary = _read_json(rec.path / "summary.json")
    feed = ViewFeed("record", {"title": f"record {rec.path.name} ({rec.kind}, {len(rec.frames)} frames"
                                        f"{', ' + rec.meta['video']['codec'] + ' video' if rec.meta.get('video') else ', no video'})",
                               "plate_mm": [1000 * cfg.plate.size_x_m, 1000 * cfg.plate.size_y_m],
                               "setpoint_mm": list(cfg.control.setpoint_mm), "max_tilt_deg": cfg.limits.max_tilt_deg,
                               "controller": cfg.control.controller,
                               "actuator": f"{cfg.actuator.mode}"})
    server = make_view_server(feed, host, args.port)
    url = server.start()
    print(f"urbop view: {rec.path} at {url} ({len(rec.frames)} frames at {args.speed:g} x real time; "
          + ("--once: ends after one playback)" if args.once else "Ctrl-C quits)"))
    sys.stdout.flush()
    ended = _ending(rec, summary)
    try:
        while True:
            _play(rec, feed, args.speed)
            if not args.loop:
                break
            feed.event("loop", "playing the record again")
        feed.finish(f"record played: {ended}", bool(rec.meta.get("complete")))
        if args.once:
            return 0
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        return 130
    finally:
        server.close(linger_s=0.5 if args.once else 0.0)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _ending(rec, summary: dict[str, Any]) -> str:
    why = rec.meta.get("end_reason") or summary.get("reason") or "no end recorded"
    done = "complete" if rec.meta.get("complete") else "NOT complete"
    settle = summary.get("settling_time_1cm_s")
    return (f"{done} ({why})" + (f"; settled to 1 cm at {settle:.2f} s" if isinstance(settle, (int, float))
                                 and math.isfinite(settle) else ""))


def _play(rec, feed, speed: float) -> None:
    """One playback: each frame at its recorded time (scaled by ``speed``)."""
    from urbop.vision.sources import VideoFileSource

    fps = float((rec.meta.get("video") or {}).get("fps") or 30.0)
    video = VideoFileSource(rec.video_path, fps=fps, dedupe=False) if rec.video_path is not None else None
    events = _events(rec.path / "events.jsonl")
    t0 = rec.frames[0].t_s
    wall0 = time.monotonic()
    next_video, image = 0, None
    try:
        for k, f in enumerate(rec.frames):
            t = f.t_s - t0
            wait = wall0 + t / speed - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            if video is not None and f.video_frame >= 0:
                while next_video <= f.video_frame:
                    got = video.read()
                    if got is None:
                        video.close()
                        video = None
                        break
                    next_video += 1
                    image = got.image
                if image is not None:
                    feed.frame(image, time.monotonic(), {"found": f.found, "u_px": f.u_px, "v_px": f.v_px,
                                                         "r_px": f.r_px, "reason": f.det_reason})
            while events and (events[0][0] is None or events[0][0] <= t):
                _, kind, text = events.pop(0)
                feed.event(kind, text)
            feed.sample(t, f.meas.xy_m, f.cmd_tilt_rad, f.meas.applied_tilt_rad, f.sent_mode)
            feed.state({"t_s": t, "mailbox": f.sent_mode, "frames": k + 1,
                        "progress": f"{k + 1}/{len(rec.frames)} frames"})
    finally:
        if video is not None:
            video.close()


def _events(path: Path) -> list[tuple[float | None, str, str]]:
    out = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError:
        return out
    for line in lines:
        try:
            e = json.loads(line)
        except ValueError:
            continue
        t = e.get("t_s")
        text = str(e.get("reason") or e.get("message") or "")
        out.append((t if isinstance(t, (int, float)) else None, str(e.get("event", "")), text))
    return out
