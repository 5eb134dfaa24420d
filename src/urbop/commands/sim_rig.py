"""``urbop sim --rig servo-4bar``: the second paper's two-servo rig in the twin (simulated time).

Kept beside ``commands/sim.py`` (which only dispatches here) so that the UR3e twin's command
stays as it is. Writes summary.json, trajectory.csv and trajectory.png like the UR3e twin.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from urbop.errors import ConfigError
from urbop.runio import fmt_s

OUTPUTS = ("summary.json", "trajectory.csv", "trajectory.png")

# Flags of the UR3e twin that mean nothing on this rig: refused, never silently ignored.
_NOT_ON_RIG = (("config", "--config (the rig reads --rig-file)"), ("latency", "--latency"),
               ("preset", "--preset (the UR3e paper's PID)"), ("mode", "--mode (the arm's streaming)"),
               ("rate_hz", "--rate-hz (the arm's target rate; the rig's is in the rig file)"),
               ("phase", "--phase (the arm's pick-up)"),
               ("record_video", "--record-video (a rig record has no video: its sensor is a touch panel)"))


def check_rig_args(args: argparse.Namespace) -> None:
    for attr, flag in _NOT_ON_RIG:
        if getattr(args, attr, None) is not None:
            raise ConfigError(f"{flag} does not apply to --rig servo-4bar: drop it")
    for attr, flag in (("video", "--video"), ("no_render", "--no-render")):
        if getattr(args, attr, False):
            raise ConfigError(f"{flag}: the servo-4bar rig has no camera (its sensor is a touch panel): drop it")
    scenario = args.scenario or "release"
    if scenario != "release" and args.start is not None:
        raise ConfigError(f"--start sets the release point; --scenario {scenario} starts the ball at rest in "
                          f"the centre: drop one of them")
    controller = _controller(args)
    if args.poles is not None and controller != "place":
        raise ConfigError(f"--poles sets the poles of the place controller; the controller is "
                          f"{controller!r} (add --controller place)")
    gains = [f"--{f}" for f in ("kp", "ki", "kd") if getattr(args, f) is not None]
    if gains and controller != "pid":
        raise ConfigError(f"{', '.join(gains)} set PID gains, but --controller {controller} has none "
                          f"(drop them, or use --controller pid)")


def _controller(args: argparse.Namespace) -> str:
    if args.controller is not None:
        return args.controller
    if any(getattr(args, f) is not None for f in ("kp", "ki", "kd")):
        return "pid"
    return "place"


def run_rig(args: argparse.Namespace) -> int:
    import dataclasses

    from urbop.commands.flags import check_outputs, default_out
    from urbop.sim.servo_rig.rigfile import load_rig

    check_rig_args(args)
    spec = load_rig(args.rig_file)
    if any(getattr(args, f) is not None for f in ("kp", "ki", "kd")):
        kp, ki, kd = spec.pid
        spec = dataclasses.replace(spec, pid=(args.kp if args.kp is not None else kp,
                                              args.ki if args.ki is not None else ki,
                                              args.kd if args.kd is not None else kd))
    scenario = args.scenario or "release"
    start_mm = args.start if args.start is not None else (80.0, 0.0)
    half = (spec.panel_size_m[0] / 2 * 1e3, spec.panel_size_m[1] / 2 * 1e3)
    if abs(start_mm[0]) >= half[0] or abs(start_mm[1]) >= half[1]:
        raise ConfigError(f"--start {start_mm[0]:g},{start_mm[1]:g}: expected a point on the touch panel "
                          f"(|x| < {half[0]:.0f} mm, |y| < {half[1]:.0f} mm)")
    duration = args.duration if args.duration is not None else (16.0 if scenario == "cart" else 10.0)
    out = args.out or default_out("sim")
    record = getattr(args, "record", None)
    check_outputs(out, OUTPUTS, args, record=record, command="sim")
    result = run_rig_and_write(spec, out, record=record, controller=_controller(args), scenario=scenario,
                               start_m=(start_mm[0] / 1e3, start_mm[1] / 1e3), duration_s=duration,
                               seed=args.seed or 0, poles=args.poles)
    print_rig_summary(result, out)
    if "record" in result.extra:
        print(f"  {result.extra['record']}")
    return 130 if result.interrupted else 0


def run_rig_and_write(spec, out: Path, *, record: Path | None = None, **kw: Any):
    """Simulate the rig and write trajectory.csv, summary.json and trajectory.png into ``out``;
    with ``record``, a run record for ``urbop replay`` there (described in ``result.extra``)."""
    from urbop.commands.sim import close_record, close_record_on_error, stop_signals, stop_when_noted
    from urbop.runio import CsvRowWriter, write_json_atomic
    from urbop.sim.servo_rig.loop import RIG_COLUMNS, simulate_rig

    out.mkdir(parents=True, exist_ok=True)
    rec = _open_record(spec, record, kw) if record is not None else None
    signals, restore = stop_signals(rec)
    if rec is not None:
        rec.event("started", {"duration_s": kw.get("duration_s"), "seed": kw.get("seed")}, 0.0)
    try:
        with CsvRowWriter(out / "trajectory.csv", RIG_COLUMNS) as writer:
            result = simulate_rig(spec, on_row=writer.write,
                                  on_step=stop_when_noted(signals, rec.step) if rec is not None else None, **kw)
        summary = rig_summary(result, spec, kw)
        summary["interrupted"] = result.interrupted
        write_json_atomic(out / "summary.json", summary)
        if rec is not None:
            close_record(rec, result, summary, signals)
    finally:
        restore()
        close_record_on_error(rec)
    _plot(result, spec, out / "trajectory.png")
    return result


def _open_record(spec, folder: Path, kw: dict[str, Any]):
    """The rig record's writer, with what a replay needs to rebuild the run's controller."""
    from urbop.record.rig import RigRecordWriter
    from urbop.sim.servo_rig.control import RigController
    from urbop.sim.servo_rig.loop import CART_DROPOUT

    controller = kw.get("controller", "place")
    ball_k = kw.get("ball_k", 5.0 / 7.0)
    ctl = RigController(controller, spec, poles=kw.get("poles"), k=ball_k)
    scenario = kw.get("scenario", "release")
    drops = list(kw.get("dropouts", ())) + ([CART_DROPOUT] if scenario == "cart" else [])
    run = {"controller": controller, "poles": list(ctl.poles) if controller == "place" else None,
           "ball_k": ball_k, "scenario": scenario,
           "start_m": list(kw["start_m"]) if scenario == "release" else [0.0, 0.0],
           "duration_s": kw.get("duration_s"), "seed": kw.get("seed", 0), "dropouts": [list(d) for d in drops]}
    return RigRecordWriter(folder, spec=spec, run=run, controller=ctl.describe())


def rig_summary(result, spec, kw: dict[str, Any]) -> dict[str, Any]:
    m = result.metrics
    lk = spec.linkage
    return {
        "rig": "servo-4bar",
        "scenario": result.scenario,
        "settled": m.settled and not result.fell_off,
        "settling_time_1cm_s": m.settling_time_1cm_s,
        "settling_time_5mm_s": m.settling_time_5mm_s,
        "timed_from_s": result.t0_s,
        "rise_time_s": m.rise_time_s,
        "overshoot_m": m.overshoot_m,
        "peak_distance_m": result.extra["peak_distance_m"],
        "max_distance_after_settle_m": m.max_distance_after_settle_m,
        "steady_state_error_mean_m": m.steady_state_error_mean_m,
        "steady_state_error_rms_m": m.steady_state_error_rms_m,
        "iae_m_s": m.iae_m_s,
        "fell_off": result.fell_off,
        "fell_off_at_s": result.fell_off_at_s,
        "start_m": list(kw["start_m"]) if result.scenario == "release" else [0.0, 0.0],
        "controller": result.controller,
        "command_steps": {"servo_follow_per_period_rad": result.servo_step_rad,
                          "max_through_dropouts_rad": result.dropout_cmd_step_rad,
                          "max_of_law_rad": result.law_cmd_step_rad},
        "linkage_mm": {"L": lk.L * 1e3, "Lc": lk.Lc * 1e3, "Ls": lk.Ls * 1e3, "h": lk.h * 1e3,
                       "L0": lk.L0 * 1e3, "alpha_deg": math.degrees(lk.alpha), "branch": spec.branch},
        "servo": {"speed_rad_s": spec.servo_speed_rad_s, "counts_per_rev": spec.counts_per_rev},
        "plate": {"range_rad": spec.range_rad, "pivot_offset_m": spec.pivot_offset_m,
                  "panel_size_m": list(spec.panel_size_m)},
        "panel": {"rate_hz": spec.panel_rate_hz, "noise_m": spec.panel_noise_m,
                  "resolution_m": list(spec.panel_resolution_m)},
        "ball": {"k": 5.0 / 7.0, "inertia": "solid, J = 2/5 m r^2"},
        "rig_file": spec.source,
        "frames": len(result.rows),
        "seed": kw["seed"],
        "duration_s": result.duration_s,
        "wall_time_s": result.wall_time_s,
    }


def _plot(result, spec, path: Path) -> None:
    from urbop.plots import trajectory_plot

    if not result.rows:
        return
    m = result.metrics
    notes = [f"settled to 1 cm: {fmt_s(m.settling_time_1cm_s)}"
             + (f" after the push at {result.t0_s:g} s" if result.scenario == "push" else ""),
             f"settled to 5 mm: {fmt_s(m.settling_time_5mm_s)}",
             f"peak |r|: {result.extra['peak_distance_m'] * 1e3:.1f} mm"]
    if result.fell_off:
        notes.append(f"FELL OFF at {result.fell_off_at_s:.2f} s")
    g = ", ".join(f"{k.split('_')[0]}={v:.3g}" for k, v in result.controller["gains"].items())
    trajectory_plot(path, result.column("t_s"), result.column("ball_x_m"), result.column("ball_y_m"),
                    plate_size_m=spec.panel_size_m, est_x_m=result.column("est_x_m"),
                    est_y_m=result.column("est_y_m"),
                    cmd_tilt_rad=(result.column("cmd_tilt_x_rad"), result.column("cmd_tilt_y_rad")),
                    max_tilt_rad=spec.range_rad, tilt_label="commanded plate tilt",
                    title=f"urbop sim --rig servo-4bar: {result.controller['type']} ({g}), "
                          f"{result.scenario}", notes=notes, est_label="{name} estimated (touch panel)")


def print_rig_summary(result, out: Path) -> None:
    m = result.metrics
    c = result.controller
    print(f"urbop sim --rig servo-4bar: {result.scenario}, {result.duration_s:.1f} s simulated in "
          f"{result.wall_time_s:.1f} s ({c['type']}, {c['control_rate_hz']:g} Hz)"
          + ("   INTERRUPTED" if result.interrupted else ""))
    print("  gains (SI): " + ", ".join(f"{k} {v:.4g}" for k, v in c["gains"].items())
          + (f"  (poles {c['poles']})" if "poles" in c else ""))
    if result.fell_off:
        print(f"  FAILED: the ball fell off the panel at {result.fell_off_at_s:.2f} s")
    else:
        when = f" after the push at {result.t0_s:g} s" if result.scenario == "push" else ""
        print(f"  settled to 1 cm at {fmt_s(m.settling_time_1cm_s)}{when}, to 5 mm at "
              f"{fmt_s(m.settling_time_5mm_s)}; peak |r| {result.extra['peak_distance_m'] * 1e3:.1f} mm, "
              f"steady |r| mean {m.steady_state_error_mean_m * 1e3:.2f} mm")
    if result.dropout_cmd_step_rad is not None:
        print(f"  through touch-panel dropouts: largest command step {math.degrees(result.dropout_cmd_step_rad):.2f} deg "
              f"(servos follow {math.degrees(result.servo_step_rad):.2f} deg per period)")
    print(f"  wrote {out}/: {', '.join(OUTPUTS)}")
