"""``urbop replay RECORD`` for a record of the two-servo rig (``urbop sim --rig servo-4bar
--record DIR``): the rig's controller again over the recorded touch-panel readings.

Kept beside ``commands/replay.py`` (which only dispatches here) so that the UR3e replay stays as
it is. Writes commands.csv, summary.json and replay.png, with ``--compare`` compare.csv and
compare.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
from typing import Any

from urbop.errors import RecordError

OUTPUTS = ("commands.csv", "compare.csv", "replay.png", "compare.png", "summary.json")
REPLAY_COLUMNS = ("frame", "t_s", "found", "panel_x_m", "panel_y_m", "est_x_m", "est_y_m", "est_vx_mps",
                  "est_vy_mps", "est_bias_x_mps2", "est_bias_y_mps2", "bridging", "cmd_tilt_x_rad", "cmd_tilt_y_rad",
                  "goal_x_count", "goal_y_count")

# Flags of the UR3e replay that mean nothing for a rig record: refused, never silently ignored.
_NOT_FOR_RIG = (("calibration", "--calibration (the rig has no camera)"), ("hsv", "--hsv (the rig has no camera)"),
                ("pixel_scale", "--pixel-scale"), ("config", "--config (the rig's settings are in the record)"),
                ("fps", "--fps"), ("preset", "--preset (the UR3e paper's PID)"),
                ("mode", "--mode (the arm's streaming)"), ("rate_hz", "--rate-hz (the arm's target rate)"))


def check_rig_replay_args(args: argparse.Namespace) -> None:
    for attr, flag in _NOT_FOR_RIG:
        if getattr(args, attr, None) is not None:
            raise RecordError(f"{flag} does not apply to a servo-4bar rig record: drop it")
    if getattr(args, "no_dedupe", False):
        raise RecordError("--no-dedupe is for plain videos; a rig record has no frames to de-duplicate: drop it")
    controller = _controller(args, None)
    if args.poles is not None and controller not in (None, "place"):
        raise RecordError(f"--poles sets the poles of the place controller; --controller is {controller!r}")
    gains = [f"--{f}" for f in ("kp", "ki", "kd") if getattr(args, f) is not None]
    if gains and controller not in (None, "pid"):
        raise RecordError(f"{', '.join(gains)} set PID gains, but --controller {controller} has none "
                          f"(drop them, or use --controller pid)")


def _controller(args: argparse.Namespace, recorded: str | None) -> str | None:
    if args.controller is not None:
        return args.controller
    if any(getattr(args, f) is not None for f in ("kp", "ki", "kd")):
        return "pid"
    if args.poles is not None:
        return "place"
    return recorded


def run_rig_replay(args: argparse.Namespace) -> int:
    from urbop.record.rig import compare_rig, make_controller, open_rig_record, replay_rig

    check_rig_replay_args(args)
    rec = open_rig_record(args.source, partial=args.partial)
    kind = _controller(args, rec.run["controller"])
    spec = rec.spec
    changed = []
    if any(getattr(args, f) is not None for f in ("kp", "ki", "kd")):
        kp, ki, kd = spec.pid
        spec = dataclasses.replace(spec, pid=(args.kp if args.kp is not None else kp,
                                              args.ki if args.ki is not None else ki,
                                              args.kd if args.kd is not None else kd))
        changed += [f"{f} = {getattr(args, f)}" for f in ("kp", "ki", "kd") if getattr(args, f) is not None]
    if kind != rec.run["controller"]:
        changed.append(f"controller {kind}")
    if args.poles is not None:
        changed.append(f"poles {list(args.poles)}")
    ctl = make_controller(rec, controller=kind, poles=args.poles, spec=spec)
    out = _check_out(args)
    import time

    wall0 = time.perf_counter()
    rows = replay_rig(rec, ctl, max_frames=args.max_frames)
    wall = time.perf_counter() - wall0
    if not rows:
        raise RecordError(f"{rec.path}: nothing to replay (--max-frames {args.max_frames}: expected at least 1)")
    cmp_summary, cmp_rows = compare_rig(rec, rows) if args.compare else (None, None)
    media = rows[-1]["t_s"] - rows[0]["t_s"] + 1.0 / spec.control_rate_hz
    summary: dict[str, Any] = {
        "source": {"kind": "record", "record_kind": rec.meta["kind"], "rig": rec.meta.get("rig"), "path": str(rec.path)},
        "record": {k: rec.meta.get(k) for k in ("urbop_version", "git_revision", "started_utc", "complete", "closed",
                                                "end_reason", "host", "run")},
        "settings": {"changed": changed, "controller": ctl.describe()},
        "frames": len(rows), "contact_rate": sum(r["found"] for r in rows) / len(rows),
        "wall_s": wall, "media_s": media, "speed_x_real_time": media / wall if wall > 0 else math.nan,
        "stopped_early": f"--max-frames {args.max_frames}" if args.max_frames is not None
        and args.max_frames < len(rec.steps) else None,
        "partial_problems": rec.problems, "record_notes": rec.notes,
    }
    if cmp_summary is not None:
        summary["compare"] = cmp_summary
    _write(out, rec, rows, summary, cmp_rows, plots=not args.no_plots, changed=changed)
    _print(rec, summary, out)
    return 0


def _check_out(args: argparse.Namespace) -> Path:
    from urbop.commands.flags import default_out
    from urbop.outdir import prepare_out_dir

    out = args.out or default_out("replay")
    if args.out is not None and Path(args.source).resolve() == args.out.resolve():
        from urbop.errors import OutputError
        raise OutputError(f"--out {args.out} is the replayed record; give the replay a folder of its own")
    return prepare_out_dir(out, OUTPUTS, overwrite=args.overwrite, command="replay")


def _write(out: Path, rec, rows, summary: dict[str, Any], cmp_rows, *, plots: bool, changed) -> None:
    from urbop.record.rig import COMPARED
    from urbop.runio import CsvRowWriter, write_json_atomic

    out.mkdir(parents=True, exist_ok=True)
    files = ["commands.csv"]
    with CsvRowWriter(out / "commands.csv", REPLAY_COLUMNS) as w:
        for r in rows:
            w.write(r)
    if cmp_rows is not None:
        cols = ["frame", "t_s", "same", "differs_in"] + [f"{p}_{k}" for k in COMPARED for p in ("rec", "new")]
        with CsvRowWriter(out / "compare.csv", cols) as w:
            for r in cmp_rows:
                w.write(r)
        files.append("compare.csv")
    title = (f"urbop replay: {rec.path.name} (servo-4bar rig record) with "
             + (", ".join(changed) if changed else "the record's settings"))
    if plots:
        _plot(out / "replay.png", rec, rows, summary, title)
        files.append("replay.png")
        if cmp_rows:
            from urbop.record.plots import compare_plot

            c = summary["compare"]
            compare_plot(out / "compare.png", cmp_rows, title=title + ": recorded vs recomputed",
                         notes=[f"{c['identical_frames']}/{c['frames']} control periods identical"],
                         fields=(("est_x_m", "x estimated", 1e3, "mm"), ("est_y_m", "y estimated", 1e3, "mm"),
                                 ("cmd_tilt_x_rad", "tilt_x command", math.degrees(1.0), "deg"),
                                 ("cmd_tilt_y_rad", "tilt_y command", math.degrees(1.0), "deg")))
            files.append("compare.png")
    files.append("summary.json")
    summary["files"] = files
    write_json_atomic(out / "summary.json", summary)


def _plot(path: Path, rec, rows, summary: dict[str, Any], title: str) -> None:
    import numpy as np

    from urbop.plots import trajectory_plot

    def col(k):
        return np.array([r[k] for r in rows], dtype=np.float64)

    notes = [f"{summary['frames']} control periods, contact in {100 * summary['contact_rate']:.1f} %",
             f"replayed at {summary['speed_x_real_time']:.0f} x real time"]
    trajectory_plot(path, col("t_s"), col("panel_x_m"), col("panel_y_m"), plate_size_m=rec.spec.panel_size_m,
                    est_x_m=col("est_x_m"), est_y_m=col("est_y_m"),
                    cmd_tilt_rad=(col("cmd_tilt_x_rad"), col("cmd_tilt_y_rad")), max_tilt_rad=rec.spec.range_rad,
                    tilt_label="commanded plate tilt (recomputed)", title=title, notes=notes,
                    pos_label="ball {name} (touch panel, recorded)", est_label="{name} estimated (recomputed)",
                    area_label="path on the panel (readings)")


def _print(rec, summary: dict[str, Any], out: Path) -> None:
    run = rec.run
    print(f"urbop replay: {summary['frames']} control periods of {rec.path} (servo-4bar rig record: "
          f"{run['controller']}, {run['scenario']}, seed {run['seed']}) in {summary['wall_s']:.2f} s "
          f"({summary['speed_x_real_time']:.0f} x real time)")
    for note in summary["record_notes"]:
        print(f"  note: {note}")
    for problem in summary["partial_problems"]:
        print(f"  partial: {problem}")
    print(f"  touch panel: contact in {100 * summary['contact_rate']:.1f} % of periods "
          f"({sum(1 for s in rec.steps[:summary['frames']] if not s['found'])} without a reading)")
    ch = summary["settings"]["changed"]
    print("  settings: " + ("the record's own (rig.json, controller)" if not ch else "the record's, with " + ", ".join(ch)))
    c = summary.get("compare")
    if c is not None:
        if c["identical"]:
            print(f"  compare: identical: all {c['frames']} control periods (estimates, transfer flag, commands and "
                  f"servo goals, bit for bit)")
        else:
            m = c["max_abs_difference"]
            print(f"  compare: {c['differing_frames']} of {c['frames']} control periods differ, first at frame "
                  f"{c['first_difference']['frame']} (t = {c['first_difference']['t_s']:.2f} s) in "
                  f"{', '.join(c['first_difference']['fields'])}")
            print(f"    max |d tilt| {math.degrees(max(m['cmd_tilt_x_rad'], m['cmd_tilt_y_rad'])):.3g} deg, "
                  f"|d est| {1e3 * max(m['est_x_m'], m['est_y_m']):.3g} mm; transfer flag differs in "
                  f"{c['transfer_flag_mismatches']} periods; "
                  + f"servo goals differ in {c['goal_count_mismatches']}; "
                  + ("within" if c["within_tolerance"] else "BEYOND") + " the cross-host tolerance (1e-9 SI, same counts)")
    print(f"  wrote {out}/: {', '.join(summary['files'])}")
