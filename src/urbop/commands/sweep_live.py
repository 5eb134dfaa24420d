"""``urbop sweep --robot-ip IP`` and ``urbop sweep --sim``: a sweep's trials one after another
through the live path of ``urbop run``.

Per trial: the plate is level and nothing runs on the arm while the ball is placed at the
trial's start (:func:`urbop.robot.placement.wait_for_ball`: the tracker sees it at rest there
for 1 s; on the simulated twin the twin holds it there); then the arm is connected, the
pre-flight runs and the control program starts (``commands.run._connect_and_check``), the trial
runs in :func:`urbop.robot.run.run_loop` (the streamer, the safety envelope, levelling and
stopping on every exit) for ``--duration`` with the trial's controller parameters, and the arm
is disconnected. The trial's row goes to results.csv as soon as it ends, in the schema of the
twin's sweeps with ``run_on`` = ``arm`` (or ``virtual arm``); every trial also keeps the files
of a ``urbop run`` in ``trials/NNNN/``.

A trial that loses the ball (the tracker has not seen it for ``[robot] ball_lost_hold_s``, or
on the twin it left the plate) ends there, levelled; before the next one the sweep asks on the
terminal (``--yes``: go on without asking; no terminal and no ``--yes``: stop, ``--resume``
continues). Ctrl-C ends the trial running (levelled, stopped; not counted) and the sweep.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from urbop import cli
from urbop.config import Config
from urbop.errors import ConfigError, RobotError, UrbopError

PLACE_TIMEOUT_S = 120.0


def add_live_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("on the arm (trials one after another through the live path of 'urbop run')")
    where = g.add_mutually_exclusive_group()
    where.add_argument("--robot-ip", metavar="IP", help="run the trials on the UR3e at this address")
    where.add_argument("--sim", action="store_true",
                       help="run them through the same live path on the simulated twin (the virtual controller "
                            "on loopback, ur_rtde, the synthetic camera; the twin places the ball at each start)")
    g.add_argument("--sim-host", metavar="127.X.Y.Z", help="with --sim: the virtual controller's loopback address")
    g.add_argument("--camera", metavar="INDEX_OR_DEVICE", help="with --robot-ip: the camera (default 0)")
    g.add_argument("--calibration", metavar="FILE", type=Path, help="with --robot-ip: camera/plate calibration")
    g.add_argument("--hsv", metavar="FILE", type=Path, help="with --robot-ip: HSV calibration of the ball")
    g.add_argument("--place-timeout", metavar="S", type=cli.positive_float,
                   help=f"how long to wait for the ball to be placed at a trial's start (default {PLACE_TIMEOUT_S:g} s)")
    g.add_argument("--yes", action="store_true", help="after a trial that lost the ball, go on without asking")
    g.add_argument("--quiet", action="store_true", help="no live status lines during a trial")


def is_live(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "robot_ip", None) or getattr(args, "sim", False))


def live_flag(args: argparse.Namespace) -> str:
    return f"--robot-ip {args.robot_ip}" if args.robot_ip else "--sim"


def check_flags(args: argparse.Namespace) -> None:
    """Refuse, in one line, what has no meaning for trials run one after another on an arm."""
    live = live_flag(args)
    refused = [("--engine", args.engine != "local", "trials run one after another on one arm"),
               ("--address", args.address is not None, "trials run one after another on one arm"),
               ("--jobs", args.jobs is not None, "trials run one after another on one arm"),
               ("--render", args.render, "the camera is the real (or the twin's synthetic) one"),
               ("--preset", args.preset is not None, "its 560 trials are a study for the twin; give its --set "
                                                     "values to run some of them on the arm"),
               ("--seeds", args.seeds not in (None, 1), "a seed draws the twin's noise and the arm's phase, which "
                                                        "the arm has of its own; repeat a start in --starts to "
                                                        "repeat a trial"),
               ("--phase", args.phase is not None, "the arm's phase is its own")]
    for flag, given, why in refused:
        if given:
            raise ConfigError(f"{flag} has no meaning with {live}: {why} (drop {flag})")
    if args.robot_ip:
        if args.sim_host is not None:
            raise ConfigError("--sim-host is the virtual controller's address with --sim; with --robot-ip it "
                              "would be ignored (drop it)")
    else:
        for flag, given in (("--camera", args.camera is not None), ("--calibration", args.calibration is not None),
                            ("--hsv", args.hsv is not None)):
            if given:
                raise ConfigError(f"{flag} is for --robot-ip; --sim uses the twin's synthetic camera and its "
                                  f"calibration (drop {flag})")
        if args.sim_host is not None:
            from urbop.commands.run import check_sim_host
            check_sim_host(args.sim_host)
    if args.sim_host is not None and not args.sim:
        raise ConfigError("--sim-host needs --sim")


def check_config(cfg: Config, args: argparse.Namespace) -> None:
    from urbop.commands.run import RUN_SIM_MISMATCH
    from urbop.commands.sim import mismatch_changes

    # As urbop run: no [mismatch] on a robot; with --sim the real-time twin's physics keys only.
    changed = mismatch_changes(cfg)
    if changed and args.robot_ip:
        raise ConfigError(f"[mismatch] describes the simulated twin; a sweep on a robot cannot apply it "
                          f"(remove {', '.join(changed)})")
    other = [k for k in changed if k not in RUN_SIM_MISMATCH]
    if other:
        raise ConfigError(f"sweep --sim runs the live path of run --sim, which applies [mismatch] "
                          f"{', '.join(RUN_SIM_MISMATCH)} only, not {', '.join(other)} (the batch twin, "
                          f"without --sim, applies every key)")
    if args.robot_ip:
        from urbop.robot.arm import check_robot_address
        from urbop.vision.calibration import load_calibration, load_hsv

        # Cheap checks before anything is written or opened: the address, then the files.
        check_robot_address(args.robot_ip)
        if args.calibration is None or args.hsv is None:
            raise ConfigError("a sweep on the arm needs --calibration FILE and --hsv FILE (see 'urbop calibrate')")
        load_calibration(args.calibration)
        load_hsv(args.hsv)


@dataclass
class TrialOutcome:
    reason: str                     # as RunResult.reason, or "ball lost", "placement timeout", "error"
    error: str = ""
    metrics: dict[str, Any] | None = None
    trace: np.ndarray | None = None
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def lost_ball(self) -> bool:
        return bool(self.metrics and self.metrics["fell_off"])


class _Rig:
    """What a whole sweep shares: the camera, detector and calibration; with --sim the virtual
    controller and the reader of the arm's pose (the twin's tilt sensor)."""

    def __init__(self, cfg: Config, args: argparse.Namespace) -> None:
        self.cfg, self.args = cfg, args
        self.sim = bool(args.sim)
        self.vurc = self.recv = self.source = None
        self.geom = None

    def __enter__(self) -> "_Rig":
        from urbop.vision.calibration import load_calibration, load_hsv
        from urbop.vision.detector import DetectorConfig

        cfg, args = self.cfg, self.args
        try:
            if self.sim:
                from urbop.commands.run import check_sim_host
                from urbop.sim.camera import synthetic_calibration, synthetic_hsv
                from urbop.sim.rig import ArmPoseReader
                from urbop.sim.vurc.launcher import TWIN_RT_PRIORITY, VurcProcess, free_host

                self.cal = synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
                self.hsv = synthetic_hsv(cfg.render, self.cal)
                host = check_sim_host(args.sim_host) if args.sim_host else free_host()
                self.vurc = VurcProcess(host=host, rt_priority=TWIN_RT_PRIORITY, rt_if_permitted=True).__enter__()
                self.host = self.vurc.host
                self.recv = ArmPoseReader(self.host, cfg.robot.rtde_frequency_hz)
                print(f"urbop sweep --sim: virtual UR3e controller on {self.host}; camera {cfg.camera.width_px}x"
                      f"{cfg.camera.height_px} at {cfg.camera.fps:g} Hz; the twin places the ball at each start")
            else:
                from urbop.commands.run import _check_source_calibrations, _open_camera
                from urbop.robot.arm import check_robot_address

                self.host = check_robot_address(args.robot_ip)
                self.cal, self.hsv = load_calibration(args.calibration), load_hsv(args.hsv)
                self.source = _open_camera(args.camera if args.camera is not None else "0", cfg)
                _check_source_calibrations(self.source, self.cal, self.hsv)
            self.detector_cfg = DetectorConfig(self.hsv.hsv, self.hsv.radius_px)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self.source is not None:
            self.source.close()
        if self.recv is not None:
            self.recv.close()
        if self.vurc is not None:
            self.vurc.__exit__(None, None, None)

    def tilt(self) -> tuple[float, float]:
        g = self.geom
        return (0.0, 0.0) if g is None else g.tilt_of_tcp_pose(self.recv.pose())


def _outputs_held():
    """The live sweep's :class:`~urbop.robot.run.SignalsHeld`: a Ctrl-C or SIGTERM that comes
    after a trial's loop has ended waits until the trial's files and its row in results.csv are
    written (a finished trial is kept), then stops the sweep; a second one abandons them."""
    from urbop.robot.run import command_signals_held

    return command_signals_held("urbop sweep")


def _trial_line(plan, trial, n: int, total: int) -> str:
    vals = ", ".join(f"{p.name} {p.shown(v):.4g}" for p, v in zip(plan.params, trial.values))
    return (f"trial {n}/{total} (#{trial.index}): {vals}; start ({trial.start_mm[0]:g}, {trial.start_mm[1]:g}) mm")


def run_one(rig: _Rig, cfg: Config, start_mm: tuple[float, float], out: Path, *, place_timeout_s: float,
            quiet: bool) -> TrialOutcome:
    """One trial through the live path (see the module doc); ``out`` gets a urbop run's files."""
    from urbop.commands.run import _connect_and_check, _make_arm, _save_controller_log, _summary, _Writers
    from urbop.control.controller import make_controller
    from urbop.experiments.metrics import trial_metrics
    from urbop.robot.placement import wait_for_ball
    from urbop.robot.run import print_status, run_loop
    from urbop.runio import write_json_atomic
    from urbop.vision.detector import BallDetector

    start_m = (start_mm[0] / 1000.0, start_mm[1] / 1000.0)
    sp = (cfg.control.setpoint_mm[0] / 1000.0, cfg.control.setpoint_mm[1] / 1000.0)
    detector = BallDetector(rig.detector_cfg)
    out.mkdir(parents=True, exist_ok=True)
    sim_rig = None
    source = rig.source
    status = None if quiet else print_status
    try:
        if rig.sim:
            from urbop.sim.camera import SyntheticCamera
            from urbop.sim.rig import RigCamera, SimRig

            # The twin holds the ball at the start until the loop starts (as a hand would).
            sim_rig = SimRig(cfg, rig.tilt, start_m)
            source = RigCamera(sim_rig, SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render,
                                                        seed=cfg.sim.seed), cfg.camera.fps)
            sim_rig.start()
        # Nothing runs on the arm while the ball is placed: it is level (pre-flight checks it) and stopped.
        placed = wait_for_ball(source, detector, rig.cal, start_m, timeout_s=place_timeout_s, status=status)
        at_rest_s = time.monotonic()
        print(f"  ball at rest at ({1000 * placed.xy_m[0]:+.1f}, {1000 * placed.xy_m[1]:+.1f}) mm after "
              f"{placed.waited_s:.1f} s; connecting and running the pre-flight")
        detector = BallDetector(rig.detector_cfg)      # a fresh track for the trial
        arm = _make_arm(rig.host, cfg, argparse.Namespace(dry_run=False), out)
        result = None
        writers = _Writers(out, cfg)
        try:
            rig.geom = geom = _connect_and_check(arm, cfg)
            controller = make_controller(cfg)
            hold_s = cfg.robot.ball_lost_hold_s
            seen = {"t": None}

            def on_frame(row, frame) -> None:
                writers.frame(row, frame)
                if row["found"] or seen["t"] is None:
                    seen["t"] = row["t_s"]
                seen["now"] = row["t_s"]

            def stop_check() -> str:
                if sim_rig is not None:
                    if sim_rig.error is not None:
                        raise RobotError(f"the simulated rig failed: {sim_rig.error}")
                    if sim_rig.fell_off_at is not None:
                        return "fell_off"
                if seen["t"] is not None and seen.get("now", 0.0) - seen["t"] > hold_s:
                    return "ball lost"
                return ""

            result = run_loop(cfg, source=source, arm=arm, geometry=geom, detector=detector, calibration=rig.cal,
                              controller=controller, duration_s=cfg.sim.duration_s, on_frame=on_frame,
                              on_tick=writers.tick, on_event=writers.event, status=status,
                              truth=(lambda f: f.truth) if sim_rig is not None else None, stop_check=stop_check,
                              on_started=sim_rig.release if sim_rig is not None else None,
                              outputs_held=_outputs_held())
        finally:
            _outputs_held().hold()          # the loop is over: the trial's outputs are finished first
            writers.close(result)
            try:
                arm.disconnect()
            finally:
                rig.geom = None
                if rig.vurc is not None:
                    _save_controller_log(rig.vurc, out)    # the twin's own account of the trial
        summary = _summary(cfg, result, sim_rig, live=sim_rig is None, controller=controller)
        summary["start_mm"] = list(start_mm)
        summary["placed_at_mm"] = [1000 * v for v in placed.xy_m]
        write_json_atomic(out / "summary.json", summary)
    finally:
        if sim_rig is not None:
            if source is not None and source is not rig.source:
                source.close()
            sim_rig.stop()
    outcome = TrialOutcome(result.reason, result.error, summary=summary)
    if result.reason == "end of source":
        # A camera that ends during a trial is a fault, not a result (a recording used as the
        # camera once ran out before the trial's first frame: a row of nothing but NaN).
        got = result.rows[-1]["t_s"] if result.rows else 0.0
        setup = result.started_s - at_rest_s
        return TrialOutcome("error", f"the camera ended {got:.1f} s into the trial (of {cfg.sim.duration_s:g} s; "
                                     f"{result.frames} frames; it began {setup:.1f} s after the ball was seen at "
                                     f"rest): the trial is not counted", summary=summary)
    if result.reason in ("interrupted", "terminated", "error"):
        return outcome
    # The trial's trace from its start: the twin's true ball with --sim, the tracked ball on the arm.
    if sim_rig is not None:
        t0 = sim_rig.released_at if sim_rig.released_at is not None else result.started_s
        # Up to the last frame the loop processed: not the levelling and stopping after it.
        t_end = result.started_s + result.rows[-1]["t_s"] if result.rows else t0
        h = [s for s in sim_rig.history if t0 <= s.t_s <= t_end]
        trace = np.array([[s.t_s - t0, s.x_m, s.y_m] for s in h], dtype=float).reshape(-1, 3)
        lost_at = None if sim_rig.fell_off_at is None else sim_rig.fell_off_at - t0
    else:
        seen_rows = [r for r in result.rows if r["found"]]
        trace = np.array([[r["t_s"], r["x_m"], r["y_m"]] for r in seen_rows], dtype=float).reshape(-1, 3)
        lost_at = None
    if sim_rig is not None and not len(trace):
        # No sample of the twin's ball between the release and the last frame: nothing to judge.
        return TrialOutcome("error", f"the trial left no sample of the ball ({result.frames} frames processed, "
                                     f"ended: {result.reason}): the trial is not counted", summary=summary)
    if result.reason == "ball lost":
        lost_at = float(trace[-1, 0]) if len(trace) else 0.0
    m = trial_metrics(trace[:, 0], trace[:, 1], trace[:, 2], sp, cfg.sim.duration_s, lost_at,
                      window_s=cfg.sim.steady_window_s)
    outcome.metrics, outcome.trace = m.to_dict(), trace
    # The sweep's row, beside the run's own summary (the same cut at the last processed frame).
    summary["sweep_trial"] = {"metrics": outcome.metrics, "trace_source": "twin truth" if sim_rig is not None
                              else "tracked ball", "trace_end_s": float(trace[-1, 0]) if len(trace) else None}
    write_json_atomic(out / "summary.json", summary)
    return outcome


def _ask_to_go_on(what: str) -> bool:
    sys.stdout.write(f"  {what}: put the ball back; Enter runs the next trial, q (or Ctrl-D) stops the sweep: ")
    sys.stdout.flush()
    try:
        answer = sys.stdin.readline()
    except KeyboardInterrupt:
        return False
    return bool(answer) and answer.strip().lower() not in ("q", "quit", "n", "no", "stop")


def run_live_sweep(plan, out: Path, args: argparse.Namespace) -> dict:
    """Every trial of ``plan`` not yet in ``out/results.csv``, one after another. Returns the
    status dict of :func:`urbop.experiments.sweep.run_sweeps` plus ``stopped`` (why the sweep
    ended early: ``""``, ``interrupted``, ``terminated``, ``ball lost``, ``error``) and ``error``."""
    from urbop.experiments.sweep import prepare, read_results
    from urbop.robot.run import Terminated, install_sigterm

    t0 = time.perf_counter()
    restore = install_sigterm()
    done: set[int] = set()
    try:
        # The camera (or the virtual controller) first: one that does not open leaves --out as it was.
        with _Rig(plan.cfg, args) as rig:
            done = prepare(plan, out, args.resume)
            stopped, error = _run_trials(rig, plan, out, args, done)
    except (KeyboardInterrupt, Terminated) as exc:
        # Before the first trial started (the virtual controller starting, the camera opening).
        stopped, error = ("interrupted" if isinstance(exc, KeyboardInterrupt) else "terminated"), ""
    finally:
        restore()
    if not (out / "results.csv").exists():
        return {"not_started": True, "stopped": stopped, "error": error}
    on_disk = len({int(r["trial"]) for r in read_results(out / "results.csv")})
    return {"done": on_disk, "total": len(plan.trials), "ran": on_disk - len(done),
            "interrupted": stopped in ("interrupted", "terminated"), "stopped": stopped, "error": error,
            "wall_s": time.perf_counter() - t0}


def _run_trials(rig: _Rig, plan, out: Path, args: argparse.Namespace, done: set[int]) -> tuple[str, str]:
    """The trials not in ``done``; returns (stopped, error) as :func:`run_live_sweep` reports them."""
    from urbop.commands.run import arm_state_line
    from urbop.experiments.sweep import append_trials, columns
    from urbop.robot.run import Terminated

    todo = [t for t in plan.trials if t.index not in done]
    cols = columns(plan)
    place_timeout = args.place_timeout or (10.0 if args.sim else PLACE_TIMEOUT_S)
    print(f"urbop sweep {live_flag(args)}: {len(todo)} trials to run ({len(done)} of {len(plan.trials)} already "
          f"in results.csv), {plan.cfg.sim.duration_s:g} s each, one after another")
    try:
        with open(out / "results.csv", "a", newline="", encoding="utf-8") as f:
            for n, trial in enumerate(todo, 1):
                print(_trial_line(plan, trial, n, len(todo)))
                cfg = plan.spec(trial).cfg
                o = None
                try:
                    try:
                        o = run_one(rig, cfg, trial.start_mm, out / "trials" / f"{trial.index:04d}",
                                    place_timeout_s=place_timeout, quiet=args.quiet)
                    except KeyboardInterrupt:
                        o = TrialOutcome("interrupted")
                    except UrbopError as exc:
                        o = TrialOutcome("error", str(exc))
                    if o.reason in ("interrupted", "terminated", "error"):
                        if o.summary.get("streamer"):
                            print(f"  trial stopped ({o.reason}); {arm_state_line(o.summary['streamer'])}; not counted")
                        return o.reason, o.error
                    append_trials(plan, out, f, [(trial, o.metrics, o.trace)], cols)
                    m = o.metrics
                    ts = m["settling_time_1cm_s"]
                    print(f"  {m['outcome']}" + (f", settled to 1 cm at {ts:.2f} s" if ts is not None else "")
                          + (f", lost the ball at {m['fell_off_at_s']:.2f} s" if m["fell_off"] else "")
                          + f"; steady-state error {1000 * m['steady_state_error_m']:.1f} mm; "
                          + arm_state_line(o.summary.get("streamer", {})))
                finally:
                    # A signal held while the trial's outputs were written acts now: the trial is
                    # kept, the sweep stops (KeyboardInterrupt / Terminated, below); after a trial
                    # that failed, the sweep stops on its error, which is what it reports.
                    _outputs_held().release(deliver=False if o is not None and o.reason == "error" else None)
                if o.lost_ball and n < len(todo):
                    what = f"trial #{trial.index} lost the ball"
                    if args.yes:
                        print(f"  {what}; --yes: going on")
                    elif sys.stdin is not None and sys.stdin.isatty():
                        if not _ask_to_go_on(what):
                            return "ball lost", f"{what}; stopped on the terminal"
                    else:
                        return "ball lost", (f"{what} and there is no terminal to ask whether to go on (--yes goes "
                                             "on without asking)")
    except KeyboardInterrupt:
        return "interrupted", ""
    except Terminated:
        return "terminated", ""
    return "", ""


def exit_code(status: dict) -> int:
    """After the summary is written: 0, or 130/143 after a signal, or the one-line error."""
    if status.get("not_started"):
        sys.stderr.write(f"urbop sweep: {status['stopped']} before the first trial started; nothing was run\n")
    if status["stopped"] == "interrupted":
        return 130
    if status["stopped"] == "terminated":
        return 143
    if status["stopped"] in ("error", "ball lost") and not status.get("not_started"):
        left = status["total"] - status["done"]
        raise RobotError(f"{status['error']}; {status['done']}/{status['total']} trials done, --resume runs the "
                         f"other {left}")
    return 0
