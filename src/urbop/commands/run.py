"""``urbop run``: the live path, on a real UR3e (``--robot-ip``) or on the simulated twin
(``--sim``: the virtual controller on loopback, driven through the same ur_rtde client, with a
synthetic camera whose ball follows the tilt the arm reports)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from urbop.commands.flags import (add_config_flags, add_record_flags, add_view_flags, check_outputs, close_view,
                                  default_out, overrides_from_args, start_view)
from urbop.config import Config, load_config
from urbop.errors import ConfigError, RobotError, UrbopError
from urbop.outdir import add_overwrite_flag
from urbop.runio import fmt_s



def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="balance the ball live: on a UR3e (--robot-ip) or on the simulated twin (--sim)",
                       description="The live loop: camera -> detector -> controller -> streamer -> ur_rtde -> arm. "
                                   "With --sim, a virtual UR3e controller is started on loopback and a synthetic "
                                   "camera sees a ball that follows the tilt the arm reports.")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--robot-ip", metavar="IP", help="the UR3e controller's address")
    where.add_argument("--sim", action="store_true", help="run against the simulated twin (no hardware)")
    add_config_flags(p)
    p.add_argument("--camera", metavar="INDEX_OR_DEVICE", default=None,
                   help="live camera: an index (default 0) or a device path (/dev/video0); or a video file or "
                        "image folder played as a camera at its own frame rate (a rehearsal); not with --sim, "
                        "whose camera is the synthetic one")
    p.add_argument("--calibration", metavar="FILE", type=Path, help="camera/plate calibration (TOML)")
    p.add_argument("--hsv", metavar="FILE", type=Path, help="HSV calibration of the ball (TOML)")
    p.add_argument("--dry-run", action="store_true",
                   help="connect read-only, compute and log the poses a closed-loop run would send (and plot "
                        "them), command nothing")
    p.add_argument("--check", action="store_true",
                   help="with --robot-ip: only the pre-flight (dashboard + RTDE receive: nothing uploaded or "
                        "moved), print every check, exit 0 if all pass")
    p.add_argument("--out", metavar="DIR", type=Path, help="output folder (default: out/run-<time>)")
    p.add_argument("--sim-host", metavar="127.X.Y.Z", default=None,
                   help="loopback address for the virtual controller (default: a free one)")
    p.add_argument("--quiet", action="store_true", help="no live status lines")
    add_record_flags(p, "live_video")
    add_view_flags(p)
    add_overwrite_flag(p)
    p.set_defaults(func=run)


# Every file `urbop run` may write into --out (what --overwrite replaces).
OUTPUTS = ("summary.json", "trajectory.csv", "ticks.csv", "events.jsonl", "trajectory.png", "ur_rtde.log",
           "controller_log.txt")


def _outputs_held():
    """The command's :class:`~urbop.robot.run.SignalsHeld` (robot.run is not imported for
    ``urbop --help``)."""
    from urbop.robot.run import command_signals_held

    return command_signals_held("urbop run")


def run(args: argparse.Namespace) -> int:
    """SIGTERM is an exception for the whole command, not only inside the loop: one that comes
    while connecting still runs every ``finally`` (the arm disconnected, its program stopped)
    and ends in one line with exit 143, never a silent death. Once the loop has ended, a
    Ctrl-C or SIGTERM waits until the outputs are written (:func:`_outputs_held`; a second one
    abandons them)."""
    from urbop.robot.run import Terminated, install_sigterm

    restore = install_sigterm()
    try:
        code = None
        try:
            code = _run(args)
            return code
        finally:
            # A signal held while the outputs were written acts now, unless the run failed: its
            # error (already said, exit 1) is what it ends on.
            _outputs_held().release(deliver=None if not code else False)
    except Terminated:
        sys.stderr.write("urbop run: terminated (SIGTERM) before the loop ran or after it ended\n")
        return 143
    finally:
        restore()


def _run(args: argparse.Namespace) -> int:
    overrides = overrides_from_args(args)
    cfg = load_config(args.config, overrides)
    if getattr(args, "check", False):
        return _run_check(cfg, args)
    if args.duration is None and args.sim:
        cfg = load_config(args.config, {**overrides, "sim.duration_s": 10.0})
    if getattr(args, "record_video", None) is not None and getattr(args, "record", None) is None:
        raise ConfigError("--record-video chooses the codec of a record: add --record DIR")
    if args.sim:
        # Flags the twin would silently ignore: its camera is the synthetic one.
        if args.camera is not None:
            raise ConfigError(f"--camera {args.camera} is for a live run; --sim uses the synthetic camera "
                              f"(drop --camera, or use --robot-ip)")
        if args.sim_host is not None:
            check_sim_host(args.sim_host)          # before anything is created
    elif args.sim_host is not None:
        raise ConfigError("--sim-host is the virtual controller's address with --sim; with --robot-ip it "
                          "would be ignored (drop it)")
    _check_mismatch(cfg, args.sim)
    if getattr(args, "dry_run", False) and cfg.control.learn_arm_latency:
        # Nothing moves in a dry run: the arm is reported at each target as it is taken, which
        # would teach the controller an arm latency of 0. (Set here, so the record and the
        # summary say what ran; the dry run's banner says so.)
        import dataclasses

        cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, learn_arm_latency=False))
    if cfg.control.controller == "mpc":
        # It plans the live path's servo arm (the twin has it since issue 14) and settles in the
        # twin at 125 Hz, but the live runs so far (a loaded machine, frames dropped) are too few
        # to show it settles no worse than the lqr there: see docs/control.md.
        raise ConfigError("--controller mpc is for 'urbop sim' only: on the live path (run, run --sim) it is "
                          "not yet shown to settle as well as the lqr; use lqr")
    out = args.out or default_out("run-sim" if args.sim else "run")
    check_outputs(out, OUTPUTS, args, record=getattr(args, "record", None), command="run")
    out.mkdir(parents=True, exist_ok=True)
    # The view binds before any robot work (a port in use is refused here, with exit 2).
    feed, server = start_view(args, "run-sim" if args.sim else "run", _view_meta(cfg, args), command="urbop run")
    try:
        if args.sim:
            return _run_sim(cfg, args, out, feed)
        return _run_live(cfg, args, out, feed)
    finally:
        close_view(feed, server)


def _view_meta(cfg: Config, args: argparse.Namespace) -> dict[str, Any]:
    rate = cfg.actuator.rate_hz if cfg.actuator.mode == "move" else cfg.actuator.servo_rate_hz
    where = "the simulated twin" if args.sim else f"the UR3e at {args.robot_ip}"
    return {"title": f"urbop run on {where}" + (" (DRY RUN: nothing is sent to the arm)" if args.dry_run else ""),
            "plate_mm": [1000 * cfg.plate.size_x_m, 1000 * cfg.plate.size_y_m],
            "setpoint_mm": list(cfg.control.setpoint_mm), "max_tilt_deg": cfg.limits.max_tilt_deg,
            "actuator": f"{cfg.actuator.mode}, {rate:g} Hz", "controller": cfg.control.controller}


def _view_hooks(feed, writers) -> dict[str, Any]:
    """run_loop's hooks with the live view: the loop's steps and events also go to the feed
    (nothing at all without --view)."""
    if feed is None:
        return {"on_event": writers.event}

    def event(kind: str, data: dict[str, Any]) -> None:
        writers.event(kind, data)
        feed.event(kind, str(data.get("message") or data.get("reason") or data.get("error") or ""))

    return {"on_event": event, "on_view": feed.loop_step}


# The [mismatch] keys the real-time twin of run --sim applies (its physics); the others
# (latencies, calibration, detector noise) are urbop sim's.
RUN_SIM_MISMATCH = ("rolling_resistance", "ball_inertia", "plate_level_error_deg")


def _check_mismatch(cfg: Config, sim: bool) -> None:
    from urbop.commands.sim import mismatch_changes

    changed = mismatch_changes(cfg)
    if changed and not sim:
        raise ConfigError(f"[mismatch] describes the simulated twin; a run on a robot cannot apply it "
                          f"(remove {', '.join(changed)})")
    other = [k for k in changed if k not in RUN_SIM_MISMATCH]
    if other:
        raise ConfigError(f"run --sim applies [mismatch] {', '.join(RUN_SIM_MISMATCH)} only, not "
                          f"{', '.join(other)} (urbop sim applies every key)")


# -- live -----------------------------------------------------------------------------------
def _run_live(cfg: Config, args: argparse.Namespace, out: Path, feed=None) -> int:
    from urbop.control.controller import make_controller
    from urbop.robot.run import print_status, run_loop
    from urbop.vision.calibration import load_calibration, load_hsv
    from urbop.vision.detector import BallDetector, DetectorConfig

    # Cheap checks first: the address, then the files, then the camera and the calibrations
    # against it, then the robot (pre-flight before anything is uploaded).
    arm = _make_arm(args.robot_ip, cfg, args, out)
    if args.calibration is None or args.hsv is None:
        raise ConfigError("a live run needs --calibration FILE and --hsv FILE (see 'urbop calibrate')")
    cal = load_calibration(args.calibration)
    hsv = load_hsv(args.hsv)
    detector = BallDetector(DetectorConfig(hsv.hsv, hsv.radius_px))
    if args.dry_run:
        print("urbop run: DRY RUN: read-only connection, no program is uploaded, nothing is sent to the arm; "
              "the poses a closed-loop run would send are computed, logged (ticks.csv) and plotted (dry_run.png); "
              "the arm's latency is not learned ([control] learn_arm_latency: nothing moves)")
    source = _open_camera(args.camera if args.camera is not None else "0", cfg)
    dry = _DryRunLog() if args.dry_run else None
    try:
        _check_source_calibrations(source, cal, hsv)
        try:
            geom = _connect_and_check(arm, cfg)
        except RobotError as exc:
            _write_failure_summary(out, exc)
            raise
        writers = _Writers(out, cfg, _open_record(args, cfg, "run", cal, hsv, detector, source.info.fps), dry)
        result = None
        try:
            controller = make_controller(cfg)
            status = None if args.quiet else (_dry_status if args.dry_run else print_status)
            result = run_loop(cfg, source=source, arm=arm, geometry=geom, detector=detector, calibration=cal,
                              controller=controller, duration_s=args.duration, dry_run=args.dry_run,
                              on_frame=writers.frame, on_tick=writers.tick, status=status,
                              on_step=writers.step, outputs_held=_outputs_held(), **_view_hooks(feed, writers))
        except UrbopError as exc:
            _write_failure_summary(out, exc)     # (e.g. the controller went away during the pre-flight checks)
            raise
        finally:
            _outputs_held().hold()              # the loop is over: the outputs are finished first
            writers.close(result)
    finally:
        source.close()
        arm.disconnect()
    summary = _summary(cfg, result, None, live=True, controller=controller)
    summary["camera"] = {"spec": source.info.spec, "kind": source.info.kind, "width_px": source.info.width_px,
                         "height_px": source.info.height_px, "fps": source.info.fps, "timing": source.info.timing}
    if dry is not None:
        summary.update(dry.summary(cfg, geom))
        dry.plot(out / "dry_run.png", cfg, geom)
    _view_summary(summary, feed)
    writers.write_summary(summary)
    _finish(out, cfg, result, summary, None, writers.record, feed)
    return _exit_code(result)


def _open_camera(spec: str, cfg: Config):
    """The live camera (an index or a device path), asked for the configured size and rate,
    with capture times on the loop's monotonic clock; or a video file / image folder played as
    a camera at its own rate (a rehearsal). What the source really gives is printed."""
    from urbop.vision.sources import CameraRequest, open_live_source

    req = CameraRequest(width_px=cfg.camera.width_px, height_px=cfg.camera.height_px, fps=cfg.camera.fps)
    source = open_live_source(spec, camera_request=req, latency_s=cfg.camera.latency_s)
    info = source.info
    print(f"camera {info.spec}: {info.width_px}x{info.height_px} at {info.fps:g} Hz ({info.kind})"
          + (f"; {'; '.join(info.notes)}" if getattr(info, "notes", ()) else ""))
    return source


def _check_source_calibrations(source, cal, hsv) -> None:
    """Refuse calibrations made for another resolution than the open source gives, before the
    arm is touched."""
    from urbop.vision.tracking import check_calibrations_fit

    info = source.info
    check_calibrations_fit(cal, hsv, info.width_px, info.height_px, f"the camera ({info.spec})")


# -- pre-flight only ------------------------------------------------------------------------
def _run_check(cfg: Config, args: argparse.Namespace) -> int:
    """``urbop run --robot-ip IP --check``: the pre-flight alone, every check printed."""
    import time

    from urbop.robot.preflight import run_preflight
    from urbop.runio import write_json_atomic

    if args.sim:
        raise ConfigError("--check is the pre-flight of a real robot: use it with --robot-ip IP, not --sim")
    for flag, given in (("--dry-run", args.dry_run), ("--record", getattr(args, "record", None) is not None),
                        ("--duration", args.duration is not None),
                        ("--view", getattr(args, "view", None) is not None or args.view_host is not None)):
        if given:
            raise ConfigError(f"--check runs only the pre-flight and moves nothing: {flag} has no meaning with it")
    t0 = time.monotonic()
    arm = _make_arm(args.robot_ip, cfg, argparse.Namespace(dry_run=True), None)
    lines = []
    if (args.calibration is None) != (args.hsv is None):
        raise ConfigError("give both --calibration FILE and --hsv FILE to check them against the camera, or neither")
    if args.calibration is not None:
        from urbop.vision.calibration import load_calibration, load_hsv
        cal, hsv = load_calibration(args.calibration), load_hsv(args.hsv)
        source = _open_camera(args.camera, cfg)
        try:
            _check_source_calibrations(source, cal, hsv)
        finally:
            source.close()
        lines.append(f"  ok    calibrations: {args.calibration} and {args.hsv} fit the camera's "
                     f"{source.info.width_px}x{source.info.height_px}")
    try:
        arm.open()
        report = run_preflight(arm, cfg)
    finally:
        arm.disconnect()
    took = time.monotonic() - t0
    print(f"urbop run --check: pre-flight of {args.robot_ip} (dashboard + RTDE receive only: nothing uploaded "
          f"or moved) in {took:.2f} s")
    for line in lines + [c.line() for c in report.checks]:
        print(line)
    if args.out is not None:
        if args.out.exists() and not args.out.is_dir():
            raise ConfigError(f"--out {args.out}: exists and is not a folder")
        args.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(args.out / "preflight.json", {**report.as_dict(), "host": args.robot_ip, "took_s": took})
    if not report.ok:
        raise RobotError(f"pre-flight: {len(report.failed)} of {len(report.checks)} checks failed "
                         f"({', '.join(c.name for c in report.failed)}); nothing was uploaded or moved")
    print(f"urbop run --check: all {len(report.checks)} checks passed")
    return 0


# -- the simulated twin ---------------------------------------------------------------------
def _run_sim(cfg: Config, args: argparse.Namespace, out: Path, feed=None) -> int:
    from urbop.control.controller import make_controller
    from urbop.robot.run import print_status, run_loop
    from urbop.sim.camera import SyntheticCamera, synthetic_calibration, synthetic_hsv
    from urbop.sim.rig import ArmPoseReader, RigCamera, SimRig
    from urbop.sim.vurc.launcher import TWIN_RT_PRIORITY, VurcProcess, free_host
    from urbop.vision.calibration import load_calibration, load_hsv
    from urbop.vision.detector import BallDetector, DetectorConfig

    cal = load_calibration(args.calibration) if args.calibration else synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
    hsv = load_hsv(args.hsv) if args.hsv else synthetic_hsv(cfg.render, cal)
    detector = BallDetector(DetectorConfig(hsv.hsv, hsv.radius_px))
    host = check_sim_host(args.sim_host) if args.sim_host else free_host()
    duration = cfg.sim.duration_s
    start = (cfg.sim.start_mm[0] / 1000.0, cfg.sim.start_mm[1] / 1000.0)
    print(f"urbop run --sim: virtual UR3e controller on {host}; camera {cfg.camera.width_px}x{cfg.camera.height_px} "
          f"at {cfg.camera.fps:g} Hz; ball released at ({cfg.sim.start_mm[0]:g}, {cfg.sim.start_mm[1]:g}) mm")
    if args.dry_run:
        print("urbop run: DRY RUN: read-only connection, no program is uploaded, nothing is sent to the arm; "
              "the poses a closed-loop run would send are computed, logged (ticks.csv) and plotted (dry_run.png); "
              "the arm's latency is not learned ([control] learn_arm_latency: nothing moves)")
    dry = _DryRunLog() if args.dry_run else None
    with VurcProcess(host=host, rt_priority=TWIN_RT_PRIORITY, rt_if_permitted=True) as vurc:
        arm = _make_arm(vurc.host, cfg, args, out)
        recv = None
        rig = None
        try:
            try:
                geom = _connect_and_check(arm, cfg)
            except RobotError as exc:
                _write_failure_summary(out, exc)
                raise
            # The rig reads the arm's actual pose on its own connection, as a separate sensor would.
            recv = ArmPoseReader(vurc.host, cfg.robot.rtde_frequency_hz)
            rig = SimRig(cfg, lambda: geom.tilt_of_tcp_pose(recv.pose()), start,
                         (cfg.sim.start_velocity_mm_s[0] / 1000.0, cfg.sim.start_velocity_mm_s[1] / 1000.0))
            camera = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=cfg.sim.seed)
            source = RigCamera(rig, camera, cfg.camera.fps)
            rig.start()
            writers = _Writers(out, cfg, _open_record(args, cfg, "run-sim", cal, hsv, detector, cfg.camera.fps), dry)
            result = None

            def stop_check() -> str:
                if rig.error is not None:
                    raise RobotError(f"the simulated rig failed: {rig.error}")
                if rig.fell_off_at is not None:
                    return "fell_off"
                return ""

            try:
                controller = make_controller(cfg)
                result = run_loop(cfg, source=source, arm=arm, geometry=geom, detector=detector, calibration=cal,
                                  controller=controller, duration_s=duration,
                                  dry_run=args.dry_run, on_frame=writers.frame, on_tick=writers.tick,
                                  **_view_hooks(feed, writers),
                                  status=None if args.quiet else (_dry_status if args.dry_run else print_status),
                                  truth=lambda f: f.truth, stop_check=stop_check, on_started=rig.release,
                                  on_step=writers.step, outputs_held=_outputs_held())
            except UrbopError as exc:
                _write_failure_summary(out, exc)     # (e.g. the controller went away during the pre-flight checks)
                raise
            finally:
                _outputs_held().hold()          # the loop is over: the outputs are finished first
                writers.close(result)
        finally:
            if rig is not None:
                rig.stop()
            if recv is not None:
                recv.close()
            arm.disconnect()
            _save_controller_log(vurc, out)
    summary = _summary(cfg, result, rig, live=False, controller=controller)
    summary["virtual_controller"] = {"host": vurc.host, "scheduling": vurc.scheduling}
    if dry is not None:
        summary.update(dry.summary(cfg, geom))
        dry.plot(out / "dry_run.png", cfg, geom)
    _view_summary(summary, feed)
    writers.write_summary(summary)
    _finish(out, cfg, result, summary, rig, writers.record, feed)
    return _exit_code(result)


def _save_controller_log(vurc, out: Path) -> None:
    """The virtual controller's own log (programs started and stopped, commands it refused,
    protective stops, dashboard actions), as ``controller_log.txt`` beside the run's files:
    what a real controller's log would show after a run. Nothing is lost if it is gone."""
    try:
        entries = vurc.faults.log()
    except RobotError:
        return
    with open(out / "controller_log.txt", "w") as fh:
        fh.write("# controller time s, message (the last 400 messages of urbop's virtual UR3e controller)\n")
        for t, text in entries:
            fh.write(f"{t:.3f} {text}\n")


def check_sim_host(host: str) -> str:
    """--sim-host must be an IPv4 loopback address (the virtual controller serves on loopback only)."""
    import ipaddress

    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        addr = None
    if not isinstance(addr, ipaddress.IPv4Address) or not addr.is_loopback:
        raise ConfigError(f"--sim-host must be a loopback IPv4 address (127.x.y.z, each part 0-255), got {host!r}")
    return host


def _write_failure_summary(out: Path, exc: BaseException) -> None:
    """An error before the loop ran (connecting, pre-flight, home pose): summary.json still
    says what happened, as every run's does."""
    from urbop.runio import write_json_atomic

    write_json_atomic(out / "summary.json", {"reason": "error", "error": str(exc), "frames": 0, "settled": False,
                                             "streamer": {"arm_stopped": False, "arm_unreachable": None}})


def _make_arm(host: str, cfg: Config, args: argparse.Namespace, out: Path | None):
    """The ur_rtde arm (its client runs in a worker process; what ur_rtde prints itself goes
    to OUT/ur_rtde.log, so the terminal keeps urbop's own one-line messages)."""
    from urbop.robot.arm import URRtdeArm

    return URRtdeArm.from_config(host, cfg, control=not args.dry_run,
                                 log_path=out / "ur_rtde.log" if out is not None else None)


def _connect_and_check(arm, cfg: Config):
    """Connect read-only (dashboard, RTDE receive), run the pre-flight, refuse with one line per
    failed check, and only then start the control interface (which uploads ur_rtde's control
    program; not in a dry run). Returns the plate geometry around the (level) home pose."""
    from urbop.robot.preflight import run_preflight

    arm.open()
    report = run_preflight(arm, cfg)
    if not report.ok:
        first, *rest = report.failed
        raise RobotError(f"pre-flight: {first.problem()}" + "".join(f"\n  pre-flight: {c.problem()}" for c in rest)
                         + " (nothing was uploaded or moved)")
    arm.start_control()
    return report.geometry


# -- outputs --------------------------------------------------------------------------------
def _open_record(args: argparse.Namespace, cfg: Config, kind: str, cal, hsv, detector, fps: float):
    """The run record of --record DIR (None without it). A live loop never waits for the
    video encoder: frames it cannot take are dropped and counted."""
    if getattr(args, "record", None) is None:
        return None
    import time

    from urbop.record.writer import RecordWriter

    return RecordWriter(args.record, kind=kind, cfg=cfg, calibration=cal, hsv=hsv, detector_cfg=detector.cfg,
                        video=cfg.record.live_video, fps=fps if fps and fps > 0 else cfg.camera.fps,
                        blocking_video=False, clock="monotonic", t0_s=time.monotonic(), ticks=True,
                        extra_meta={"dry_run": bool(args.dry_run),
                                    "robot": "virtual UR3e (urbop.sim.vurc)" if args.sim else args.robot_ip})


class _DryRunLog:
    """What a dry run would have sent, kept for its summary and plot."""

    def __init__(self) -> None:
        self.t_s: list[float] = []
        self.requested: list[tuple[float, float]] = []
        self.commanded: list[tuple[float, float]] = []
        self.poses: list[list[float]] = []

    def tick(self, rec) -> None:
        if rec.pose is None:
            return
        self.t_s.append(rec.t_s)
        self.requested.append(tuple(rec.requested_tilt_rad))
        self.commanded.append(tuple(rec.commanded_tilt_rad))
        self.poses.append([float(v) for v in rec.pose])

    def summary(self, cfg: Config, geom) -> dict[str, Any]:
        import numpy as np

        out: dict[str, Any] = {"dry_run": True,
                               "dry_run_note": "nothing was sent to the arm: the poses are those a closed-loop run "
                                               "would send, the controller told that the arm reached each "
                                               "commanded tilt; see ticks.csv and dry_run.png"}
        if self.poses:
            home = np.asarray(geom.home_tcp_pose[:3])
            d = np.asarray(self.poses)[:, :3] - home
            c = np.degrees(np.abs(np.asarray(self.commanded)))
            out["dry_run_poses"] = {"n": len(self.poses), "max_tilt_deg": [float(c[:, 0].max()), float(c[:, 1].max())],
                                    "max_tcp_offset_mm": (1000 * np.abs(d).max(axis=0)).tolist(),
                                    "inside_envelope": bool(c.max() <= cfg.limits.max_tilt_deg + 1e-6
                                                            and np.all(np.abs(d) <= np.asarray(cfg.limits.workspace_half_m) + 1e-9))}
        return out

    def plot(self, path: Path, cfg: Config, geom) -> None:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np

        fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(15, 4.5))
        lim = cfg.limits.max_tilt_deg
        if self.poses:
            t = np.asarray(self.t_s) - self.t_s[0]
            req, com = np.degrees(np.asarray(self.requested)), np.degrees(np.asarray(self.commanded))
            a1.plot(t, com[:, 0], label="tilt x commanded")
            a1.plot(t, com[:, 1], label="tilt y commanded")
            a1.plot(t, req[:, 0], ":", label="tilt x asked by the controller")
            a1.plot(t, req[:, 1], ":", label="tilt y asked by the controller")
            d = 1000 * (np.asarray(self.poses)[:, :3] - np.asarray(geom.home_tcp_pose[:3]))
            a2.plot(d[:, 0], d[:, 1], ".-", ms=2, label="TCP (base x, y)")
            a3.plot(t, d[:, 2], label="TCP z")
        for y in (-lim, lim):
            a1.axhline(y, color="r", lw=1)
        a1.set(xlabel="time (s)", ylabel="deg", title=f"tilts (envelope +-{lim:g} deg in red)")
        a1.legend(fontsize=7)
        wx, wy, wz = (1000 * v for v in cfg.limits.workspace_half_m)
        a2.add_patch(plt.Rectangle((-wx, -wy), 2 * wx, 2 * wy, fill=False, color="r", label="workspace box"))
        a2.set(xlabel="x from home (mm)", ylabel="y from home (mm)", title="TCP path, top view (base frame)",
               xlim=(-1.2 * wx, 1.2 * wx), ylim=(-1.2 * wy, 1.2 * wy), aspect="equal")
        a2.legend(fontsize=7)
        for y in (-wz, wz):
            a3.axhline(y, color="r", lw=1)
        a3.set(xlabel="time (s)", ylabel="mm from home", title="TCP height (workspace in red)")
        fig.suptitle("urbop run --dry-run: the poses a closed-loop run would send (nothing was sent)")
        fig.tight_layout()
        fig.savefig(path, dpi=90)
        plt.close(fig)


def _dry_status(line: str) -> None:
    from urbop.robot.run import print_status
    print_status("[dry run] " + line)


class _Writers:
    def __init__(self, out: Path, cfg: Config, record=None, dry: _DryRunLog | None = None) -> None:
        from urbop.loop.schema import RUN_FRAME_COLUMNS, TICK_COLUMNS
        from urbop.runio import CsvRowWriter, JsonLinesWriter

        self.frames = CsvRowWriter(out / "trajectory.csv", RUN_FRAME_COLUMNS)
        self.ticks = CsvRowWriter(out / "ticks.csv", TICK_COLUMNS)
        self.events = JsonLinesWriter(out / "events.jsonl")
        self._t0: float | None = None
        self.record = record
        self.dry = dry

    def frame(self, row: dict[str, float], frame: Any) -> None:
        self.frames.write(row)

    def step(self, step) -> None:
        if self.record is not None:
            self.record.step(step)

    def write_summary(self, summary: dict[str, Any]) -> None:
        if self.record is not None:
            self.record.write_summary(summary)

    def tick(self, rec) -> None:
        if self.record is not None:
            self.record.tick(rec)
        if self.dry is not None:
            self.dry.tick(rec)
        if self._t0 is None:
            self._t0 = rec.t_s
        from urbop.loop.schema import tick_row
        self.ticks.write(tick_row(rec))

    def event(self, kind: str, data: dict[str, Any]) -> None:
        import time
        now = time.monotonic()
        self.events.write({"t_monotonic_s": now, "event": kind, **data})
        if self.record is not None:
            self.record.event(kind, data, now)

    def close(self, result) -> None:
        """After the loop (``result``), or while an exception leaves it (``result`` None): the
        record is closed either way and says how the run ended."""
        for w in (self.frames, self.ticks, self.events):
            w.close()
        if self.record is None:
            return
        if result is None:
            import sys
            exc = sys.exc_info()[1]
            why = "interrupted" if isinstance(exc, KeyboardInterrupt) else f"error: {exc}" if exc else "error"
            self.record.close(complete=False, end_reason=why)
            return
        if math.isfinite(result.started_s):
            self.record.meta["clock"]["t0_s"] = result.started_s
        self.record.close(complete=result.ok, end_reason=result.reason + (f": {result.error}" if result.error else ""))


def _summary(cfg: Config, result, rig, live: bool, controller=None) -> dict[str, Any]:
    import numpy as np

    from urbop.control.metrics import run_metrics

    summary: dict[str, Any] = {"reason": result.reason, "error": result.error or None,
                               "frames": result.frames, "detection_rate": result.found / result.frames if result.frames else 0.0,
                               "dropped_frames": result.dropped, "streamer": result.streamer,
                               "envelope": result.envelope,
                               "controller": controller.describe() if controller is not None else None,
                               "rates": {"camera_hz": cfg.camera.fps, "actuator_mode": cfg.actuator.mode,
                                         "target_rate_hz": (cfg.actuator.rate_hz if cfg.actuator.mode == "move"
                                                            else cfg.actuator.servo_rate_hz),
                                         "move_time_s": cfg.actuator.move_time_s if cfg.actuator.mode == "move" else None,
                                         "move_command": cfg.robot.move_command},
                               "processing_ms": _percentiles(result.processing_s),
                               "capture_to_command_ms": _percentiles(result.frame_age_s),
                               "duration_s": result.ended_s - result.started_s,
                               "live": live, "dry_run": False}
    setpoint = (cfg.control.setpoint_mm[0] / 1000.0, cfg.control.setpoint_mm[1] / 1000.0)
    if rig is not None:
        summary["mismatch"] = {"config": cfg.to_dict()["mismatch"], "truth": rig.truth.describe(),
                               "applied": list(RUN_SIM_MISMATCH)}
    if rig is not None and rig.released_at is not None:
        # Up to the last frame the loop processed: the levelling and stopping after the run are
        # not the controller's doing (they turned a 0.8 mm steady-state error into 2.3 mm).
        t_end = result.started_s + result.rows[-1]["t_s"] if result.rows else math.inf
        h = [s for s in rig.history if rig.released_at <= s.t_s <= t_end]
        if h:
            t = np.array([s.t_s - rig.released_at for s in h])
            err = np.array([[s.x_m - setpoint[0], s.y_m - setpoint[1]] for s in h])
            fell = rig.fell_off_at is not None
            m = run_metrics(t, err, steady_window_s=cfg.sim.steady_window_s, ball_lost=fell,
                            lost_at_s=(rig.fell_off_at - rig.released_at) if fell else None)
            # Settled only for a run that ended normally (duration, end of source) and held the band.
            summary.update({"settled": bool(m.settled and not fell and result.ok), "fell_off": fell,
                            "fell_off_at_s": m.lost_at_s, **{k: v for k, v in m.to_dict().items()
                                                             if k not in ("ball_lost", "lost_at_s", "settled")}})
    elif result.rows:
        rows = [r for r in result.rows if r["found"]]
        if rows:
            t = np.array([r["t_s"] for r in rows])
            err = np.array([[r["x_m"] - setpoint[0], r["y_m"] - setpoint[1]] for r in rows])
            m = run_metrics(t, err, steady_window_s=cfg.sim.steady_window_s)
            summary.update({"measured": m.to_dict()})
    return summary


def _percentiles(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    import numpy as np
    a = np.asarray(values) * 1000.0
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _view_summary(summary: dict[str, Any], feed) -> None:
    if feed is not None:
        summary["view"] = {"stopped_from_page": feed.stop_requested_s is not None,
                           "frames_published": feed.frames_published}
        if feed.stop_requested_s is not None and summary.get("reason") == "interrupted":
            summary["reason_detail"] = "STOP pressed on the live view page (the same path as Ctrl-C)"


def _finish(out: Path, cfg: Config, result, summary: dict[str, Any], rig, record=None, feed=None) -> None:
    from urbop.runio import write_json_atomic

    write_json_atomic(out / "summary.json", summary)
    if rig is not None and rig.history:
        _plot_rig(out / "trajectory.png", cfg, rig, summary)
    if summary.get("dry_run"):
        arm = "DRY RUN: nothing was sent to the arm"
    else:
        arm = arm_state_line(result.streamer)
    stopped = f"stopped ({result.reason}{': ' + result.error if result.error else ''}); {arm}"
    if feed is not None and feed.stop_requested_s is not None:
        stopped = stopped.replace("stopped (interrupted)", "stopped (interrupted: STOP on the view page)", 1)
    print(f"urbop run: {stopped}")
    if "settling_time_1cm_s" in summary:
        if summary.get("fell_off"):
            print(f"  FAILED: the ball fell off the plate at {summary['fell_off_at_s']:.2f} s after release")
        else:
            print(f"  settled to 1 cm at {fmt_s(summary['settling_time_1cm_s'])}, to 5 mm at "
                  f"{fmt_s(summary['settling_time_5mm_s'])} after release; steady-state |r| mean "
                  f"{1000 * summary['steady_state_error_mean_m']:.2f} mm")
    dp = summary.get("dry_run_poses")
    if dp:
        print(f"  DRY RUN: {dp['n']} poses computed, none sent; largest tilt ({dp['max_tilt_deg'][0]:.2f}, "
              f"{dp['max_tilt_deg'][1]:.2f}) deg, TCP within ({', '.join(f'{v:.1f}' for v in dp['max_tcp_offset_mm'])}) mm "
              f"of home; {'all inside' if dp['inside_envelope'] else 'NOT all inside'} the envelope")
    s = result.streamer
    lat = s.get("lateness", {})
    proc = summary.get("processing_ms") or {}
    print(f"  {result.frames} frames, detection {100 * summary['detection_rate']:.1f} %, dropped {result.dropped}; "
          f"streamer {s.get('ticks', 0)} ticks ({s.get('mode')}, {1 / s['period_s']:g} Hz), overruns "
          f"{s.get('overruns', 0)}, lateness p99 {1000 * lat.get('p99_s', math.nan):.2f} ms; "
          f"frame-to-command p99 {proc.get('p99', math.nan):.1f} ms")
    log = out / "ur_rtde.log"
    print(f"  wrote {out}/: summary.json, trajectory.csv, ticks.csv, events.jsonl"
          + (", trajectory.png" if rig is not None else "")
          + (", dry_run.png (the poses a closed-loop run would send)" if summary.get("dry_run") else "")
          + (", ur_rtde.log (what ur_rtde printed)" if log.exists() and log.stat().st_size else "")
          + (", controller_log.txt (the virtual controller's log)" if (out / "controller_log.txt").exists() else ""))
    if record is not None:
        print(f"  {record.describe()}")
    if feed is not None:
        feed.finish(f"urbop run: {stopped}; wrote {out}/summary.json",
                    result.reason != "error" and bool(result.streamer.get("arm_stopped")),
                    reason=result.reason, arm_stopped=bool(result.streamer.get("arm_stopped")))


def arm_state_line(s: dict[str, Any]) -> str:
    """What is true of the arm at the end, in words (from the run's streamer summary)."""
    if s.get("arm_unreachable"):
        program = s.get("program") or ""
        if s.get("program_stopped"):
            return ("the controller could not be reached to stop the arm over RTDE; " + program
                    + ": the robot program is stopped")
        if s.get("program_stopped") is False:
            return "the controller could not be reached to stop the arm; " + program
        return "the controller could not be reached to stop the arm: its RTDE watchdog stops the program"
    if s.get("levelled") is True:
        return f"the plate was levelled ({s.get('final_inclination_deg', math.nan):.2f} deg) and the arm is stopped"
    if s.get("levelled") is False:
        return f"the arm is stopped; {s.get('level') or 'the plate was not levelled'}"
    return "the arm is stopped"


def _plot_rig(path: Path, cfg: Config, rig, summary: dict[str, Any]) -> None:
    import numpy as np

    from urbop.plots import trajectory_plot

    t0 = rig.released_at if rig.released_at is not None else rig.history[0].t_s
    h = [s for s in rig.history if s.t_s >= t0]
    t = np.array([s.t_s - t0 for s in h])
    notes = [f"settled to 1 cm: {fmt_s(summary.get('settling_time_1cm_s'))}",
             f"settled to 5 mm: {fmt_s(summary.get('settling_time_5mm_s'))}"]
    if summary.get("fell_off"):
        notes.append("FELL OFF")
    trajectory_plot(path, t, np.array([s.x_m for s in h]), np.array([s.y_m for s in h]),
                    plate_size_m=(cfg.plate.size_x_m, cfg.plate.size_y_m),
                    cmd_tilt_rad=(np.array([s.tilt_x_rad for s in h]), np.array([s.tilt_y_rad for s in h])),
                    max_tilt_rad=math.radians(cfg.limits.max_tilt_deg),
                    tilt_label="tilt reported by the arm",
                    title="urbop run --sim: ball (true) and the tilt the arm reported", notes=notes)


def _exit_code(result) -> int:
    if result.reason == "interrupted":
        return 130
    if result.reason == "terminated":
        return 143
    if result.reason == "error":
        sys.stderr.write(f"urbop run: error: {result.error}\n")
        return 1
    return 0

