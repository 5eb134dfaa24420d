"""``urbop calibrate hsv|camera|plate``: make the calibration files (TOML, under calibration/
by convention), each recording in ``[meta] made_by`` how it was made."""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path

from urbop import cli
from urbop.errors import CalibrationError
from urbop.outdir import add_overwrite_flag, prepare_out_file


def _circle(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(p) for p in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values) or values[2] <= 0:
        raise argparse.ArgumentTypeError(f"expected U,V,R in pixels (R > 0), got {text!r}")
    return values  # type: ignore[return-value]


def _point(text: str) -> tuple[float, float]:
    try:
        values = tuple(float(p) for p in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected U,V in pixels, got {text!r}")
    return values  # type: ignore[return-value]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="make HSV, lens and plate calibration files",
                       description="Make calibration files: 'hsv' (ball colour from one frame), "
                                   "'camera' (lens from chessboard or ChArUco images), 'plate' (plate "
                                   "pose from its corners or its ArUco corner markers).")
    kinds = p.add_subparsers(dest="kind", metavar="KIND", parser_class=cli.OneLineParser)
    kinds.required = True

    h = kinds.add_parser("hsv", help="HSV bounds from the ball's circle in one frame",
                         description="Derive HSV bounds and the radius range from the pixels inside the "
                                     "ball's circle in frame N, write them, then track the ball through "
                                     "the rest of the clip and report how often it was found.")
    h.add_argument("source", metavar="VIDEO_OR_IMAGE", help="video file, image, or image folder")
    h.add_argument("--frame", metavar="N", type=cli.nonneg_int, default=0, help="frame (decode order) or image index (default 0)")
    h.add_argument("--circle", metavar="U,V,R", type=_circle, required=True, help="the ball's circle in that frame, pixels")
    h.add_argument("--out", metavar="FILE", type=Path, required=True, help="HSV calibration file to write")
    h.add_argument("--no-check", action="store_true", help="do not track the clip afterwards")
    add_overwrite_flag(h, "an existing --out file")
    h.add_argument("--force", action="store_true",
                   help="write thresholds even when they pass more than 5 %% of the frame outside the circle")
    h.set_defaults(func=run_hsv)

    c = kinds.add_parser("camera", help="lens intrinsics and distortion from board images",
                         description="cv2.calibrateCamera on chessboard (inner corners COLS x ROWS) or "
                                     "ChArUco (squares COLS x ROWS) images; writes a lens file.")
    c.add_argument("images", metavar="IMAGES", nargs="+", help="image files, or folders of images")
    c.add_argument("--board", choices=("chessboard", "charuco"), default="chessboard")
    c.add_argument("--cols", type=cli.nonneg_int, required=True, help="chessboard: inner corners across; charuco: squares across")
    c.add_argument("--rows", type=cli.nonneg_int, required=True, help="chessboard: inner corners down; charuco: squares down")
    c.add_argument("--square-mm", type=cli.positive_float, required=True, help="square side, mm")
    c.add_argument("--marker-mm", type=cli.positive_float, help="ChArUco marker side, mm")
    c.add_argument("--fit-k3", action="store_true", help="also fit k3 (default 0: only with boards reaching the corners)")
    c.add_argument("--out", metavar="FILE", type=Path, required=True, help="lens file to write")
    add_overwrite_flag(c, "an existing --out file")
    c.set_defaults(func=run_camera)

    q = kinds.add_parser("plate", help="plate pose from its corners or its corner ArUco markers",
                         description="Solve the plate's pose in the camera frame from the four plate "
                                     "corners (--corners, image order TL TR BR BL = plate (-x,+y) (+x,+y) "
                                     "(+x,-y) (-x,-y)) or from ArUco 4x4 markers ids 0-3 in the corners "
                                     "(--aruco); report the residual in mm; write a camera calibration.")
    q.add_argument("image", metavar="IMAGE", help="an image (or a video: its frame --frame) of the plate")
    q.add_argument("--lens", metavar="FILE", type=Path, required=True, help="lens file (or a camera calibration)")
    g = q.add_mutually_exclusive_group(required=True)
    g.add_argument("--corners", metavar="U,V", type=_point, nargs=4, help="the four plate corners in pixels")
    g.add_argument("--aruco", action="store_true", help="find ArUco 4x4 markers ids 0-3 in the plate corners")
    q.add_argument("--frame", metavar="N", type=cli.nonneg_int, default=0, help="frame of a video (default 0)")
    q.add_argument("--plate-mm", metavar="X,Y", type=cli.pair_mm, default=None, help="plate size (default from the config)")
    q.add_argument("--ball-mm", metavar="D", type=cli.positive_float, default=None, help="ball diameter (default from the config)")
    q.add_argument("--marker-mm", metavar="S", type=cli.positive_float, default=None,
                   help="marker side (default: render.marker_size_m of the config)")
    q.add_argument("--marker-inset-mm", metavar="D", type=cli.nonneg_float, default=3.0,
                   help="gap between a marker and the plate edges (default 3)")
    q.add_argument("--out", metavar="FILE", type=Path, required=True, help="camera calibration file to write")
    q.add_argument("--config", metavar="FILE", type=Path,
                   help="rig configuration (urbop init-rig): plate size, ball, marker size")
    add_overwrite_flag(q, "an existing --out file")
    q.add_argument("--force", action="store_true",
                   help="write a pose that looks wrong (camera behind or far beside the plate, residual > 3 mm)")
    q.set_defaults(func=run_plate)

    la = kinds.add_parser("latency", help="camera and arm latency from small tilt steps",
                          description="Command small tilt steps (the ball at rest on the plate) and fit, from "
                                      "the arm's reported tilt and the ball's detections, the arm's latency "
                                      "(target pick-up to plate moving) and the camera's (capture to "
                                      "detection); write them as a TOML file that 'urbop sim/run --latency "
                                      "FILE' puts into the controller's model. --robot-ip: on the rig (the "
                                      "ball at rest near the plate's centre; the live path: envelope, "
                                      "levelling and stop on every exit). --sim: against the twin (its "
                                      "[mismatch] latencies are the truth to recover); --sim --vurc: the rig's "
                                      "procedure rehearsed through the virtual controller and the twin's camera.")
    la.add_argument("--sim", action="store_true", help="run the experiment on the simulated twin")
    la.add_argument("--robot-ip", metavar="IP", help="run it on the arm at this address (with --camera, "
                    "--calibration, --hsv)")
    la.add_argument("--vurc", action="store_true", help="with --sim: the rig's procedure through urbop's "
                    "virtual UR controller (ur_rtde over loopback) and the twin's camera")
    la.add_argument("--camera", metavar="SPEC", help="--robot-ip: camera index or /dev/videoN (default 0)")
    la.add_argument("--calibration", metavar="FILE", type=Path, help="--robot-ip: the plate calibration")
    la.add_argument("--hsv", metavar="FILE", type=Path, help="--robot-ip: the ball's HSV calibration")
    la.add_argument("--config", metavar="FILE", type=Path, help="TOML file overriding the defaults")
    la.add_argument("--out", metavar="FILE", type=Path, default=Path("calibration/latency.toml"),
                    help="latency file to write (default calibration/latency.toml)")
    la.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    la.add_argument("--tilt-deg", metavar="DEG", type=cli.positive_float, default=3.0,
                    help="size of the tilt steps (default 3; within [limits] max_tilt_deg)")
    la.add_argument("--trials", metavar="N", type=cli.nonneg_int, default=8,
                    help="step trials, alternating axis and sign (default 8; the median is kept)")
    la.add_argument("--seed", metavar="N", type=cli.nonneg_int, default=None, help="--sim: random seed")
    la.set_defaults(func=run_latency)


def _command_line() -> str:
    return "urbop " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def _read_frame(spec: str, index: int):
    from urbop.errors import SourceError
    from urbop.vision.sources import open_source

    with open_source(spec, dedupe=False) as src:
        for f in src:
            if f.index == index:
                return f, src.info
    raise SourceError(f"{spec}: has no frame {index}")


# -- hsv ------------------------------------------------------------------------------------
def run_hsv(args: argparse.Namespace) -> int:
    from urbop.runio import write_text_atomic
    from urbop.vision.calibrate import check_hsv_fit, hsv_from_circle
    from urbop.vision.calibration import hsv_toml
    from urbop.vision.detector import BallDetector, DetectorConfig
    from urbop.vision.sources import open_source
    from urbop.vision.tracking import track_source

    prepare_out_file(args.out, overwrite=args.overwrite)
    frame, info = _read_frame(args.source, args.frame)
    u, v, r = args.circle
    made_by = f"urbop calibrate hsv: pixels inside circle ({u:g}, {v:g}, {r:g}) px of frame {args.frame} of {args.source}; {_command_line()}"
    fit = hsv_from_circle(frame.image, u, v, r, made_by=made_by)
    forced = ""
    try:
        check_hsv_fit(fit)
    except CalibrationError as exc:
        if not args.force:
            raise
        forced = str(exc).split(" (--force")[0]
    h = fit.calibration.hsv
    extra = {"source": str(args.source), "frame": args.frame, "circle_px": [u, v, r],
             "ball_pixels_kept": round(fit.ball_kept, 4), "background_passing": round(fit.background_passing, 5)}
    write_text_atomic(args.out, hsv_toml(fit.calibration, made_by, extra))
    print(f"urbop calibrate hsv: H {h.h_lo}-{h.h_hi}{' (wraps through 0)' if h.wraps else ''}, "
          f"S {h.s_lo}-{h.s_hi}, V {h.v_lo}-{h.v_hi}; radius {fit.calibration.radius_px[0]:.1f}-"
          f"{fit.calibration.radius_px[1]:.1f} px")
    print(f"  {100 * fit.ball_kept:.1f} % of the ball's {fit.ball_pixels} pixels inside, "
          f"{100 * fit.background_passing:.2f} % of the rest of the frame")
    if forced:
        print(f"  WARNING (--force): {forced}")
    if not args.no_check and (info.frame_count or 1) > 1:
        det = BallDetector(DetectorConfig(h, fit.calibration.radius_px))
        with open_source(args.source) as src:
            s = track_source(src, det).as_dict()
        print(f"  check: ball found in {100 * s['detection_rate']:.1f} % of {s['frames']} frames "
              f"({100 * s['detection_rate_distinct']:.1f} % of {s['distinct_frames']} distinct pictures)")
    print(f"  wrote {args.out}")
    return 0


# -- camera ---------------------------------------------------------------------------------
def run_camera(args: argparse.Namespace) -> int:
    import cv2

    from urbop.errors import SourceError
    from urbop.vision.calibrate import calibrate_lens
    from urbop.runio import write_text_atomic
    from urbop.vision.calibration import Lens, lens_toml
    from urbop.vision.sources import IMAGE_SUFFIXES

    prepare_out_file(args.out, overwrite=args.overwrite)
    files: list[Path] = []
    for item in args.images:
        p = Path(item)
        if p.is_dir():
            files += sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        elif p.is_file():
            files.append(p)
        else:
            raise SourceError(f"{p}: no such image file or folder")
    images = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise SourceError(f"{f}: cannot read as an image")
        images.append((str(f), img))
    if args.cols < 2 or args.rows < 2:
        raise CalibrationError("--cols and --rows must be at least 2")
    marker = args.marker_mm / 1000.0 if args.marker_mm else None
    res = calibrate_lens(images, args.cols, args.rows, args.square_mm / 1000.0, args.board, marker, fit_k3=args.fit_k3)
    made_by = (f"urbop calibrate camera: cv2.calibrateCamera on {res.images_used} {args.board} images "
               f"({args.cols}x{args.rows}, {args.square_mm:g} mm squares), rms {res.rms_px:.3f} px; {_command_line()}")
    lens = Lens(res.camera_matrix, res.distortion, res.width_px, res.height_px)
    write_text_atomic(args.out, lens_toml(lens, made_by, {"rms_px": res.rms_px, "images_used": res.images_used}))
    K = res.camera_matrix
    print(f"urbop calibrate camera: {res.images_used} of {len(images)} images used, reprojection rms {res.rms_px:.3f} px")
    print(f"  fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} px; "
          f"k1 k2 p1 p2 k3 = {' '.join(f'{d:+.4f}' for d in res.distortion)}")
    for name in res.images_rejected:
        print(f"  board not found in {name}")
    print(f"  wrote {args.out}")
    return 0


# -- plate ----------------------------------------------------------------------------------
def run_plate(args: argparse.Namespace) -> int:
    import numpy as np

    from urbop.config import load_config
    from urbop.runio import write_text_atomic
    from urbop.vision.calibrate import (check_plate_pose, detect_markers, marker_corners_m, plate_corners_m,
                                        plate_from_points)
    from urbop.vision.calibration import calibration_toml, load_lens

    prepare_out_file(args.out, overwrite=args.overwrite)
    if args.out.resolve() == args.lens.resolve():
        from urbop.errors import OutputError
        raise OutputError(f"--out {args.out} is the --lens file; write the plate calibration to a file of its own")
    cfg = load_config(args.config)
    lens = load_lens(args.lens)
    frame, info = _read_frame(args.image, args.frame)
    if (info.width_px, info.height_px) != (lens.width_px, lens.height_px):
        raise CalibrationError(f"{args.lens}: the lens is for {lens.width_px}x{lens.height_px} images, "
                               f"but {args.image} is {info.width_px}x{info.height_px}")
    sx, sy = (args.plate_mm[0] / 1000.0, args.plate_mm[1] / 1000.0) if args.plate_mm else (cfg.plate.size_x_m, cfg.plate.size_y_m)
    if sx <= 0 or sy <= 0:
        raise CalibrationError("--plate-mm must be two positive numbers")
    ball_r = args.ball_mm / 2000.0 if args.ball_mm else cfg.ball.radius_m
    if args.aruco:
        from urbop.sim.camera import MARKER_IDS
        size = args.marker_mm / 1000.0 if args.marker_mm else cfg.render.marker_size_m
        inset = size / 2.0 + args.marker_inset_mm / 1000.0
        hx, hy = sx / 2.0 - inset, sy / 2.0 - inset
        centres = [(-hx, hy), (hx, hy), (hx, -hy), (-hx, -hy)]
        found = detect_markers(frame.image, MARKER_IDS)
        missing = [i for i in MARKER_IDS if i not in found]
        if len(found) < 2:
            raise CalibrationError(f"{args.image}: found {len(found)} of the ArUco markers {list(MARKER_IDS)} "
                                   f"(4x4_50); need at least 2")
        obj = np.vstack([marker_corners_m([centres[MARKER_IDS.index(i)]], size) for i in sorted(found)])
        img = np.vstack([found[i] for i in sorted(found)])
        method = f"ArUco 4x4 markers {sorted(found)} ({len(obj)} corners, {size * 1000:g} mm)"
        if missing:
            method += f"; missing {missing}"
    else:
        obj = plate_corners_m(sx, sy)
        img = np.array(args.corners, dtype=np.float64)
        method = "four plate corners given by hand"
    made_by = f"urbop calibrate plate: cv2.solvePnP from {method} in {args.image}, lens {args.lens}; {_command_line()}"
    fit = plate_from_points(lens, obj, img, sx, sy, ball_r, method, made_by)
    forced = ""
    try:
        check_plate_pose(fit)
    except CalibrationError as exc:
        if not args.force:
            raise
        forced = str(exc).split(" (--force")[0]
    cal = fit.calibration
    res = fit.residual_mm
    extra = {"plate": {"residual_mm_rms": float(np.sqrt(np.mean(res ** 2))), "residual_mm_max": float(res.max()),
                       "points": fit.points}}
    write_text_atomic(args.out, calibration_toml(cal, made_by, extra))
    c = cal.camera.centre_plate_m
    print(f"urbop calibrate plate: {method}")
    print(f"  camera at ({c[0] * 1e3:+.1f}, {c[1] * 1e3:+.1f}, {c[2] * 1e3:.1f}) mm in the plate frame; "
          f"residual on the plate {np.sqrt(np.mean(res ** 2)):.3f} mm rms, {res.max():.3f} mm max over {fit.points} points")
    if forced:
        print(f"  WARNING (--force): {forced}")
    print(f"  wrote {args.out}")
    return 0


# -- latency --------------------------------------------------------------------------------
def run_latency(args: argparse.Namespace) -> int:
    from urbop.config import load_config
    from urbop.errors import ConfigError

    cfg = load_config(args.config)
    if args.sim and args.robot_ip:
        raise ConfigError("--sim and --robot-ip: choose one (the twin, or the arm at that address)")
    if args.vurc and not args.sim:
        raise ConfigError("--vurc is for --sim (the virtual controller stands in for the arm); with --robot-ip "
                          "the arm is real")
    if not args.sim and not args.robot_ip:
        raise ConfigError("urbop calibrate latency needs --robot-ip IP (on the rig) or --sim (the twin; "
                          "--sim --vurc rehearses the rig's procedure)")
    live = bool(args.robot_ip) or args.vurc
    if args.sim and not args.vurc:
        given = [f for f, v in (("--camera", args.camera), ("--calibration", args.calibration),
                                ("--hsv", args.hsv)) if v is not None]
        if given:
            raise ConfigError(f"{', '.join(given)}: for --robot-ip (or --sim --vurc); --sim uses the twin's "
                              f"measurement model")
    if live and args.seed is not None:
        raise ConfigError("--seed is for --sim (the twin in simulated time); a run through a controller has "
                          "no seed to set")
    if args.sim and args.camera is not None:
        raise ConfigError("--camera is for --robot-ip; --sim --vurc uses the twin's camera")
    if args.tilt_deg > cfg.limits.max_tilt_deg:
        raise ConfigError(f"--tilt-deg {args.tilt_deg:g}: expected at most [limits] max_tilt_deg "
                          f"({cfg.limits.max_tilt_deg:g})")
    if args.trials < 1:
        raise ConfigError("--trials 0: expected at least 1 trial")
    if args.out.exists() and not args.overwrite:
        raise ConfigError(f"{args.out}: exists (add --overwrite to replace it)")
    if args.out.parent and not args.out.parent.is_dir():
        raise ConfigError(f"{args.out}: its folder {args.out.parent} does not exist")
    if live:
        return _latency_live(cfg, args)
    return _latency_twin(cfg, args)


def _estimate(cfg, trials) -> tuple[list[float], list[float]]:
    """Per trial, the camera's and the arm's latency (the camera's only where the ball rolled far
    enough to time it)."""
    import numpy as np

    from urbop.control.latency import estimate_arm_latency, estimate_camera_latency

    cams, arms = [], []
    for axis, r in trials:
        if len(r.cmd_t_s) < 1 or len(r.tilt_t_s) < 10:
            continue
        arm, _ = estimate_arm_latency(np.array(r.cmd_t_s), np.array(r.cmd_tilt_rad), np.array(r.tilt_t_s),
                                      np.array(r.tilt_rad), move_time_s=cfg.actuator.move_time_s
                                      if cfg.actuator.mode == "move" else 0.0,
                                      max_rate_rad_s=math.radians(cfg.limits.max_tilt_rate_deg_s))
        cam, _ = estimate_camera_latency(np.array(r.tilt_t_s), np.array(r.tilt_rad), np.array(r.det_t_s),
                                         np.array(r.det_pos_m), b_mps2_per_rad=cfg.ball.k * 9.81)
        arms.append(arm)
        if math.isfinite(cam):
            cams.append(cam)
    return cams, arms


def _latency_twin(cfg, args: argparse.Namespace) -> int:
    import statistics

    from urbop.control.latency import latency_toml
    from urbop.runio import write_text_atomic
    from urbop.sim.latency import run_twin_experiment
    from urbop.sim.truth import twin_truth

    ex = run_twin_experiment(cfg, tilt_rad=math.radians(args.tilt_deg), trials=args.trials, seed=args.seed)
    if ex.fell_off:
        raise CalibrationError(f"the ball rolled off the plate during trial {len(ex.trials)}: use smaller "
                               f"--tilt-deg than {args.tilt_deg:g}")
    cams, arms = _estimate(cfg, ex.trials)
    if not cams:
        raise CalibrationError("the ball did not roll far enough in any trial to time the camera: use larger "
                               f"--tilt-deg than {args.tilt_deg:g}")
    cam, arm = statistics.median(cams), statistics.median(arms)
    truth = twin_truth(cfg)
    made_by = (f"urbop calibrate latency --sim: {len(ex.trials)} trials of {args.tilt_deg:g} deg steps on the "
               f"twin; {_command_line()}")
    extra = {"trials": len(ex.trials), "tilt_deg": args.tilt_deg,
             "camera_latency_per_trial_s": [round(c, 4) for c in cams],
             "arm_latency_per_trial_s": [round(a, 4) for a in arms],
             "twin_camera_latency_s": truth.camera_latency_s, "twin_arm_latency_s": truth.arm_latency_s}
    write_text_atomic(args.out, latency_toml(cam, arm, made_by, extra))
    spread = (max(cams) - min(cams)) * 1e3
    print(f"urbop calibrate latency: camera {cam * 1e3:.1f} ms (trials spread {spread:.1f} ms), "
          f"arm {arm * 1e3:.1f} ms, from {len(ex.trials)} trials of {args.tilt_deg:g} deg on the twin")
    print(f"  the twin's truth: camera {truth.camera_latency_s * 1e3:.1f} ms, arm {truth.arm_latency_s * 1e3:.1f} ms "
          f"(error {1e3 * (cam - truth.camera_latency_s):+.1f} / {1e3 * (arm - truth.arm_latency_s):+.1f} ms)")
    print(f"  wrote {args.out} (use it with: urbop sim --latency {args.out}, urbop run --latency {args.out})")
    return 0


def _latency_live(cfg, args: argparse.Namespace) -> int:
    """The step experiment through the live path: on the arm at --robot-ip with a camera, or
    (--sim --vurc) through the virtual controller with the twin's camera, whose [mismatch]
    camera_latency_s delays each frame. A Ctrl-C or SIGTERM after the experiment's loop has
    ended (while the arm is disconnected, the trials estimated, the file written) waits for the
    file, then acts: finished trials are not thrown away; a second one abandons them. SIGTERM
    is an exception for the whole command (as in ``urbop run``): one while the arm is connected
    and checked runs every ``finally`` (the arm disconnected, the virtual controller stopped) and
    ends in one line with exit 143."""
    from urbop.robot.run import SignalsHeld, Terminated, install_sigterm

    held = SignalsHeld("urbop calibrate latency")
    restore = install_sigterm()
    try:
        try:
            return _latency_live_held(cfg, args, held)
        finally:
            held.release()          # a signal held while the file was written acts now
    except Terminated:
        sys.stderr.write("urbop calibrate latency: terminated (SIGTERM) before the experiment's loop ran "
                         "or after it ended\n")
        return 143
    finally:
        restore()


def _latency_live_held(cfg, args: argparse.Namespace, held) -> int:
    import statistics

    from urbop.commands.run import (RUN_SIM_MISMATCH, _check_source_calibrations, _connect_and_check,
                                    _make_arm, _open_camera, check_sim_host)
    from urbop.commands.sim import mismatch_changes
    from urbop.control.latency import latency_toml
    from urbop.errors import ConfigError, RobotError
    from urbop.robot.latency_steps import StepExperiment
    from urbop.robot.run import run_loop
    from urbop.runio import write_text_atomic
    from urbop.vision.calibration import load_calibration, load_hsv
    from urbop.vision.detector import BallDetector, DetectorConfig

    changed = mismatch_changes(cfg)
    if args.robot_ip:
        from urbop.robot.arm import check_robot_address

        check_robot_address(args.robot_ip)
        if changed:
            raise ConfigError(f"[mismatch] describes the simulated twin; a calibration on a robot cannot apply it "
                              f"(remove {', '.join(changed)})")
        if args.calibration is None or args.hsv is None:
            raise ConfigError("urbop calibrate latency --robot-ip needs --calibration FILE and --hsv FILE "
                              "(see 'urbop calibrate plate' and 'urbop calibrate hsv')")
        cal, hsv = load_calibration(args.calibration), load_hsv(args.hsv)    # before anything is said or opened
    else:
        other = [k for k in changed if k not in RUN_SIM_MISMATCH + ("camera_latency_s",)]
        if other:
            raise ConfigError(f"--sim --vurc applies [mismatch] camera_latency_s, {', '.join(RUN_SIM_MISMATCH)} "
                              f"only, not {', '.join(other)} (the virtual controller's arm is its own; "
                              f"--sim alone applies every key)")
    exp = StepExperiment(math.radians(args.tilt_deg), args.trials)
    where = "the arm at " + args.robot_ip if args.robot_ip else "the virtual controller and the twin's camera"
    print(f"urbop calibrate latency: {args.trials} trials of {args.tilt_deg:g} deg steps on {where}; put the "
          f"ball at rest near the plate's centre (Ctrl-C levels the plate and stops)")
    geom_box = {}

    def run(arm, source, cal, detector, on_started=None, extra_stop=None):
        geom = _connect_and_check(arm, cfg)
        geom_box["geom"] = geom

        said = 0

        def stop_check() -> str:
            nonlocal said
            if len(exp.windows) > said:            # progress: a line per finished trial
                said = len(exp.windows)
                print(f"  trial {said} of {args.trials} done", flush=True)
            if extra_stop is not None:
                why = extra_stop()
                if why:
                    return why
            return exp.stop_check()

        return run_loop(cfg, source=source, arm=arm, geometry=geom, detector=detector, calibration=cal,
                        controller=exp, duration_s=None, on_tick=exp.on_tick, stop_check=stop_check,
                        on_started=on_started, status=None, outputs_held=held)

    log_args = argparse.Namespace(dry_run=False)
    truth_line = ""
    if args.robot_ip:
        arm = _make_arm(args.robot_ip, cfg, log_args, None)
        detector = BallDetector(DetectorConfig(hsv.hsv, hsv.radius_px))
        source = _open_camera(args.camera if args.camera is not None else "0", cfg)
        try:
            _check_source_calibrations(source, cal, hsv)
            try:
                result = run(arm, source, cal, detector)
            finally:
                arm.disconnect()
        finally:
            source.close()
    else:
        from urbop.sim.camera import SyntheticCamera, synthetic_calibration, synthetic_hsv
        from urbop.sim.rig import ArmPoseReader, RigCamera, SimRig
        from urbop.sim.truth import twin_truth
        from urbop.sim.vurc.launcher import TWIN_RT_PRIORITY, VurcProcess, free_host

        cal = load_calibration(args.calibration) if args.calibration else synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
        hsv = load_hsv(args.hsv) if args.hsv else synthetic_hsv(cfg.render, cal)
        detector = BallDetector(DetectorConfig(hsv.hsv, hsv.radius_px))
        cam_truth = twin_truth(cfg).camera_latency_s
        with VurcProcess(host=check_sim_host(free_host()), rt_priority=TWIN_RT_PRIORITY, rt_if_permitted=True) as vurc:
            arm = _make_arm(vurc.host, cfg, log_args, None)
            recv = rig = None
            try:
                # The rig's ball follows the arm's actual pose, read on its own connection.
                recv = ArmPoseReader(vurc.host, cfg.robot.rtde_frequency_hz)
                rig = SimRig(cfg, lambda: geom_box["geom"].tilt_of_tcp_pose(recv.pose()) if "geom" in geom_box
                             else (0.0, 0.0), (0.0, 0.0))
                source = RigCamera(rig, SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render,
                                                        seed=cfg.sim.seed), cfg.camera.fps, latency_s=cam_truth)
                rig.start()
                rig.release()

                def rig_stop() -> str:
                    if rig.error is not None:
                        raise RobotError(f"the simulated rig failed: {rig.error}")
                    return "fell_off" if rig.fell_off_at is not None else ""

                result = run(arm, source, cal, detector, extra_stop=rig_stop)
            finally:
                if rig is not None:
                    rig.stop()
                if recv is not None:
                    recv.close()
                arm.disconnect()
        ages = sorted(exp.ages)
        age = ages[len(ages) // 2] if ages else math.nan
        p10, p90 = (ages[len(ages) // 10], ages[(9 * len(ages)) // 10]) if ages else (math.nan, math.nan)
        truth_line = (f"  the twin's truth: each frame handed over {cam_truth * 1e3:.1f} ms after its capture, the "
                      f"detection in the loop {age * 1e3:.1f} ms after it (median, with rendering and detection; "
                      f"10-90 % {p10 * 1e3:.1f}-{p90 * 1e3:.1f} ms); the virtual controller's arm is its own")
    s = result.streamer
    tail = ("the plate was levelled and the arm stopped" if s.get("levelled") and s.get("arm_stopped")
            else f"levelled {s.get('levelled')}, arm stopped {s.get('arm_stopped')}: {s.get('level', '')}")
    if result.reason in ("interrupted", "terminated"):
        sys.stderr.write(f"urbop calibrate latency: {result.reason} after {len(exp.windows)} of {args.trials} "
                         f"trials; {tail}; nothing written\n")
        return 130 if result.reason == "interrupted" else 143
    if result.reason == "error" and result.error:
        raise RobotError(f"{result.error} ({tail}; nothing written)")
    if exp.error:
        raise CalibrationError(f"{exp.error} ({tail}; nothing written)")
    if result.reason == "fell_off":
        raise CalibrationError(f"the ball rolled off the plate in trial {len(exp.windows) + 1}: use smaller "
                               f"--tilt-deg than {args.tilt_deg:g} ({tail}; nothing written)")
    if result.reason != "done":
        raise CalibrationError(f"the experiment stopped ({result.reason}) after {len(exp.windows)} of "
                               f"{args.trials} trials ({tail}; nothing written)")
    cams, arms = _estimate(cfg, exp.records())
    if not cams or not arms:
        raise CalibrationError("the ball did not roll far enough in any trial to time the camera: use larger "
                               f"--tilt-deg than {args.tilt_deg:g}")
    cam, arm_lat = statistics.median(cams), statistics.median(arms)
    made_by = (f"urbop calibrate latency on {where}: {len(exp.windows)} trials of {args.tilt_deg:g} deg steps; "
               f"{_command_line()}")
    extra = {"trials": len(exp.windows), "tilt_deg": args.tilt_deg,
             "camera_latency_per_trial_s": [round(c, 4) for c in cams],
             "arm_latency_per_trial_s": [round(a, 4) for a in arms]}
    write_text_atomic(args.out, latency_toml(cam, arm_lat, made_by, extra))
    spread = (max(cams) - min(cams)) * 1e3
    print(f"urbop calibrate latency: camera {cam * 1e3:.1f} ms (trials spread {spread:.1f} ms), arm "
          f"{arm_lat * 1e3:.1f} ms (spread {(max(arms) - min(arms)) * 1e3:.1f} ms), from {len(exp.windows)} trials; {tail}")
    if truth_line:
        print(truth_line)
    print(f"  wrote {args.out} (use it with: urbop run --latency {args.out}, urbop sim --latency {args.out})")
    return 0
