"""``urbop sim``: the closed loop on the simulated twin, in simulated time."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from typing import TYPE_CHECKING

from urbop import cli
from urbop.config import Config, load_config
from urbop.commands.flags import add_config_flags, add_record_flags, check_outputs, default_out, overrides_from_args
from urbop.errors import ConfigError
from urbop.outdir import add_overwrite_flag
from urbop.runio import fmt_s

if TYPE_CHECKING:  # the heavy modules (OpenCV, matplotlib) load only when a command runs
    from urbop.sim.closedloop import SimResult


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="run the closed loop on the simulated twin (simulated time)",
                       description="Synthetic camera -> detector -> controller -> arm model -> ball "
                                   "physics, on a seeded fixed-step clock. Writes summary.json, "
                                   "trajectory.csv and trajectory.png into --out.")
    add_config_flags(p)
    p.add_argument("--out", metavar="DIR", type=Path, help="output folder (default: out/sim-<time>)")
    p.add_argument("--video", action="store_true", help="also write video.mp4 with the detection drawn")
    p.add_argument("--no-render", action="store_true",
                   help="skip the pixels: project the ball and add detector noise (much faster)")
    p.add_argument("--phase", metavar="S", type=cli.nonneg_float,
                   help="the arm's first target pick-up, in s within one pick-up period (default: drawn "
                        "from the seed, uniform over the period)")
    add_record_flags(p, "sim_video")
    add_overwrite_flag(p)
    p.add_argument("--rig", choices=("ur3e", "servo-4bar"),
                   help="ur3e: the UR3e twin (default); servo-4bar: the two-servo rig of the second paper")
    p.add_argument("--scenario", choices=("release", "push", "cart"),
                   help="servo-4bar only: release at --start (default), push (ball at rest in the centre "
                        "pushed ~11 cm), cart (slow base tilt, acceleration, a touch-panel dropout)")
    p.add_argument("--rig-file", metavar="FILE", type=Path,
                   help="servo-4bar only: rig file (default calibration/servo_4bar_rig.toml)")
    p.set_defaults(func=run)


# Every file `urbop sim` may write into --out (what --overwrite replaces).
OUTPUTS = ("summary.json", "trajectory.csv", "trajectory.png", "video.mp4")


def run(args: argparse.Namespace) -> int:
    if getattr(args, "rig", None) == "servo-4bar":
        from urbop.commands.sim_rig import run_rig
        return run_rig(args)
    for flag in ("scenario", "rig_file"):
        if getattr(args, flag, None) is not None:
            raise ConfigError(f"--{flag.replace('_', '-')} is for the two-servo rig: add --rig servo-4bar")
    overrides = overrides_from_args(args)
    cfg = load_config(args.config, overrides)
    if args.rate_hz is not None and cfg.actuator.mode == "servo" and args.mode is None:
        # --rate-hz went to the move rate, but the file selects servo mode: apply it there.
        cfg = load_config(args.config, {**{k: v for k, v in overrides.items() if k != "actuator.rate_hz"},
                                        "actuator.servo_rate_hz": args.rate_hz})
    if getattr(args, "poles", None) is not None and cfg.control.controller != "place":
        raise ConfigError(f"--poles sets the poles of the place controller; the controller is "
                          f"{cfg.control.controller!r} (add --controller place)")
    if getattr(args, "record_video", None) is not None and getattr(args, "record", None) is None:
        raise ConfigError("--record-video chooses the codec of a record: add --record DIR")
    phase = getattr(args, "phase", None)
    if phase is not None:
        from urbop.sim.truth import pickup_period_s
        period = pickup_period_s(cfg)
        if phase >= period:
            raise ConfigError(f"--phase {phase:g}: expected a time within one pick-up period, "
                              f"0 <= S < {period:g} s ({cfg.actuator.mode} mode)")
    if args.video and not cfg.sim.render:
        raise ConfigError("--video writes the rendered frames, but the run is not rendered "
                          "(--no-render or sim.render = false): drop one of them")
    out = args.out or default_out("sim")
    record = getattr(args, "record", None)
    check_outputs(out, OUTPUTS, args, record=record, command="sim")
    result = run_and_write(cfg, out, video=args.video, record=record, phase_s=phase)
    print_summary(result, cfg, out, wrote_video=args.video)
    if "record" in result.extra:
        print(f"  {result.extra['record']}")
    return 130 if result.interrupted else 0


def run_and_write(cfg: Config, out: Path, *, video: bool = False, record: Path | None = None,
                  phase_s: float | None = None) -> "SimResult":
    """Run the simulation, writing trajectory.csv, summary.json and trajectory.png into ``out``
    (and video.mp4 with ``video``; a run record into ``record``, described in one line in
    ``result.extra["record"]``). ``phase_s``: the arm's first pick-up (None: from the seed)."""
    from urbop.progress import Progress
    from urbop.runio import CsvRowWriter, write_json_atomic
    from urbop.loop.schema import SIM_COLUMNS
    from urbop.sim.closedloop import simulate
    from urbop.video import VideoSink, annotate

    out.mkdir(parents=True, exist_ok=True)
    rec, calibration = _open_record(cfg, record) if record is not None else (None, None)
    progress = Progress("urbop sim")
    sink = VideoSink(out / "video.mp4", cfg.camera.fps) if video else None

    def on_frame(index, frame, det, row):
        if sink is not None and frame is not None:
            lines = [f"t = {row['t_s']:6.2f} s   frame {index}",
                     f"ball ({row['ball_x_m'] * 1e3:+6.1f}, {row['ball_y_m'] * 1e3:+6.1f}) mm   "
                     f"tilt ({math.degrees(row['tilt_x_rad']):+5.2f}, {math.degrees(row['tilt_y_rad']):+5.2f}) deg",
                     "detected" if row["found"] else f"not found: {det.reason if det else ''}"]
            sink.write(annotate(frame, bool(row["found"]), row["u_px"], row["v_px"], row["r_px"], lines,
                                (row["true_u_px"], row["true_v_px"])))

    signals, restore = stop_signals(rec)
    if rec is not None:
        rec.event("started", {"duration_s": cfg.sim.duration_s, "seed": cfg.sim.seed}, 0.0)
    try:
        with CsvRowWriter(out / "trajectory.csv", SIM_COLUMNS) as writer:
            try:
                result = simulate(cfg, on_row=writer.write, on_frame=on_frame if sink is not None else None,
                                  progress=stop_when_noted(signals, progress.update), calibration=calibration,
                                  on_step=stop_when_noted(signals, rec.step) if rec is not None else None,
                                  actuator_phase_s=phase_s)
            finally:
                if sink is not None:
                    sink.close()
                progress.done()
        summary = summary_dict(result, cfg)
        write_json_atomic(out / "summary.json", summary)
        if rec is not None:
            close_record(rec, result, summary, signals)
    finally:
        restore()
        close_record_on_error(rec)
    _plot(result, cfg, out / "trajectory.png")
    return result


def close_record(rec, result, summary: dict, signals) -> None:
    """A simulation's record, closed at its end: why it ended (fell off, duration, Ctrl-C or
    SIGTERM), the summary, complete unless interrupted (also for the servo rig's sim)."""
    if result.fell_off:
        rec.event("ball fell off", {}, result.fell_off_at_s)
    reason = (signals.reason or "interrupted") if result.interrupted else (
        "fell off" if result.fell_off else "duration")
    rec.event("stopped", {"reason": reason}, result.duration_s)
    rec.close(summary, complete=not result.interrupted, end_reason=reason)
    result.extra["record"] = rec.describe()


def close_record_on_error(rec) -> None:
    """In a ``finally``: a record still open has an exception on its way out; the record says
    so and stays readable."""
    if rec is not None and not rec.closed:
        import sys
        exc = sys.exc_info()[1]
        rec.close(complete=False, end_reason=f"error: {exc}" if exc else "error")


def _open_record(cfg: Config, folder: Path):
    """A RecordWriter for a simulated run, and the calibration the run must use with it."""
    from urbop.record.writer import RecordWriter
    from urbop.sim.camera import synthetic_calibration, synthetic_hsv
    from urbop.sim.closedloop import sim_detector_config

    cal = synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
    rendered = cfg.sim.render
    rec = RecordWriter(folder, kind="sim", cfg=cfg, calibration=cal,
                       hsv=synthetic_hsv(cfg.render, cal) if rendered else None,
                       detector_cfg=sim_detector_config(cfg, cal) if rendered else None,
                       video=cfg.record.sim_video if rendered else None, fps=cfg.camera.fps,
                       blocking_video=True, clock="simulated", t0_s=0.0, ball_events=True,
                       extra_meta={"seed": cfg.sim.seed, "rendered": rendered})
    return rec, cal


def stop_signals(rec):
    """While a record is being written, Ctrl-C and SIGTERM stop the simulation at its next frame
    (so the record is closed and says which): the handlers only note the signal
    (``StopSignals(raise_at_once=False)``), and :func:`stop_when_noted` looks at the note.
    Returns (the signals, a function restoring the old handlers)."""
    from urbop.robot.run import StopSignals

    signals = StopSignals(raise_at_once=False)
    return signals, (signals.install() if rec is not None else (lambda: None))


def stop_when_noted(signals, hook):
    """``hook``, preceded by a look at the noted signals: with one noted, the simulation stops
    there (KeyboardInterrupt, which the simulation loops catch) at a frame's boundary."""
    def call(*a):
        if signals.received is not None:
            raise KeyboardInterrupt
        return hook(*a)
    return call


def summary_dict(result: "SimResult", cfg: Config) -> dict[str, Any]:
    m = result.metrics
    a = cfg.actuator
    return {
        "settled": m.settled and not result.fell_off,
        "settling_time_1cm_s": m.settling_time_1cm_s,
        "settling_time_5mm_s": m.settling_time_5mm_s,
        "rise_time_s": m.rise_time_s,
        "overshoot_m": m.overshoot_m,
        "overshoot_pct": m.overshoot_pct,
        "steady_state_error_mean_m": m.steady_state_error_mean_m,
        "steady_state_error_rms_m": m.steady_state_error_rms_m,
        "steady_window_s": cfg.sim.steady_window_s,
        "iae_m_s": m.iae_m_s,
        "itae_m_s2": m.itae_m_s2,
        "fell_off": result.fell_off,
        "fell_off_at_s": result.fell_off_at_s,
        "interrupted": result.interrupted,
        "initial_distance_m": m.initial_distance_m,
        "start_m": [cfg.sim.start_mm[0] / 1000.0, cfg.sim.start_mm[1] / 1000.0],
        "setpoint_m": [cfg.control.setpoint_mm[0] / 1000.0, cfg.control.setpoint_mm[1] / 1000.0],
        "controller": result.controller,
        "rates": {"camera_hz": cfg.camera.fps, "actuator_mode": a.mode,
                  "target_rate_hz": a.rate_hz if a.mode == "move" else a.servo_rate_hz,
                  "move_time_s": a.move_time_s if a.mode == "move" else None,
                  "servo_lookahead_s": a.servo_lookahead_s if a.mode == "servo" else None,
                  "targets_taken": result.targets_taken,
                  "actuator_phase_s": result.actuator_phase_s},
        "limits": {"max_tilt_rad": math.radians(cfg.limits.max_tilt_deg),
                   "max_tilt_rate_rad_s": math.radians(cfg.limits.max_tilt_rate_deg_s)},
        "ball": {"inertia": cfg.ball.inertia, "k": cfg.ball.k, "radius_m": cfg.ball.radius_m},
        "rendered": cfg.sim.render,
        "camera_px": [cfg.camera.width_px, cfg.camera.height_px],
        "detection_rate": result.detection_rate,
        "frames": len(result.rows),
        "seed": cfg.sim.seed,
        # How the twin's world differed from what the controller believed (the [mismatch]
        # section as given, and the truth it resolved to).
        "mismatch": {"config": cfg.to_dict()["mismatch"],
                     "truth": result.truth.describe() if result.truth is not None else None},
        "duration_s": result.duration_s,
        "wall_time_s": result.wall_time_s,
    }


def _plot(result: "SimResult", cfg: Config, path: Path) -> None:
    from urbop.plots import trajectory_plot

    if not result.rows:
        return
    m = result.metrics
    notes = [f"settled to 1 cm: {fmt_s(m.settling_time_1cm_s)}",
             f"settled to 5 mm: {fmt_s(m.settling_time_5mm_s)}",
             f"overshoot: {m.overshoot_m * 1e3:.1f} mm",
             f"steady |r|: {m.steady_state_error_mean_m * 1e3:.1f} mm"]
    if result.fell_off:
        notes.append(f"FELL OFF at {result.fell_off_at_s:.2f} s")
    g = result.controller.get("gains", {})
    gains = ", ".join(f"{k.split('_')[0]}={v:.3g}" for k, v in g.items())
    title = (f"urbop sim: {result.controller.get('type', '?')} ({gains}), "
             f"{cfg.actuator.mode} {cfg.actuator.rate_hz if cfg.actuator.mode == 'move' else cfg.actuator.servo_rate_hz:g} Hz, "
             f"seed {cfg.sim.seed}")
    trajectory_plot(path, result.column("t_s"), result.column("ball_x_m"), result.column("ball_y_m"),
                    plate_size_m=(cfg.plate.size_x_m, cfg.plate.size_y_m),
                    setpoint_m=(cfg.control.setpoint_mm[0] / 1e3, cfg.control.setpoint_mm[1] / 1e3),
                    est_x_m=result.column("est_x_m"), est_y_m=result.column("est_y_m"),
                    cmd_tilt_rad=(result.column("cmd_tilt_x_rad"), result.column("cmd_tilt_y_rad")),
                    max_tilt_rad=math.radians(cfg.limits.max_tilt_deg), title=title, notes=notes)


def mismatch_changes(cfg: Config) -> dict[str, Any]:
    """The [mismatch] keys that differ from no mismatch (for one-line reports)."""
    from urbop.config import MismatchConfig

    given, none = cfg.to_dict()["mismatch"], Config(mismatch=MismatchConfig()).to_dict()["mismatch"]
    return {k: v for k, v in given.items() if v != none[k]}


def print_summary(result: "SimResult", cfg: Config, out: Path, wrote_video: bool = False) -> None:
    m = result.metrics
    a = cfg.actuator
    rate = f"{a.rate_hz:g} Hz moves of {a.move_time_s:g} s" if a.mode == "move" else f"servo at {a.servo_rate_hz:g} Hz"
    pix = f"{cfg.camera.width_px}x{cfg.camera.height_px} rendered" if cfg.sim.render else "not rendered"
    print(f"urbop sim: {result.duration_s:.1f} s simulated in {result.wall_time_s:.1f} s "
          f"({result.controller.get('type')}, {rate}, camera {cfg.camera.fps:g} Hz {pix})")
    gains = result.controller.get("gains", {})
    print("  gains (SI): " + ", ".join(f"{k} {v:.4g}" for k, v in gains.items())
          + (f"  (preset {result.controller['preset']})" if result.controller.get("preset") else ""))
    sx, sy = cfg.sim.start_mm
    if result.fell_off:
        print(f"  FAILED: the ball fell off the plate at {result.fell_off_at_s:.2f} s (start {sx:g},{sy:g} mm)")
    else:
        print(f"  start ({sx:g}, {sy:g}) mm: settled to 1 cm at {fmt_s(m.settling_time_1cm_s)}, "
              f"to 5 mm at {fmt_s(m.settling_time_5mm_s)}")
    print(f"  overshoot {m.overshoot_m * 1e3:.1f} mm ({m.overshoot_pct:.0f} %), steady-state |r| mean "
          f"{m.steady_state_error_mean_m * 1e3:.2f} mm, rms {m.steady_state_error_rms_m * 1e3:.2f} mm "
          f"(last {cfg.sim.steady_window_s:g} s)")
    changed = mismatch_changes(cfg)
    print(f"  arm's first pick-up at {result.actuator_phase_s * 1e3:.0f} ms"
          + (f"; twin with [mismatch] {', '.join(f'{k} = {v}' for k, v in changed.items())}" if changed else ""))
    print(f"  detection {100 * result.detection_rate:.1f} % of {len(result.rows)} frames"
          + ("   INTERRUPTED" if result.interrupted else ""))
    files = ["summary.json", "trajectory.csv", "trajectory.png"] + (["video.mp4"] if wrote_video else [])
    print(f"  wrote {out}/: {', '.join(files)}")
