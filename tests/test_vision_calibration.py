"""Calibrations: lens from rendered chessboards, plate pose from rendered ArUco markers or
corners, HSV from one frame; round trips through the files; bad files are one clear line."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from urbop.config import load_config
from urbop.errors import CalibrationError
from urbop.sim.camera import SyntheticCamera, synthetic_calibration, synthetic_hsv
from urbop.vision.calibrate import (calibrate_lens, hsv_from_circle, plate_corners_m, plate_from_points)
from urbop.vision.calibration import (PlateCalibration, calibration_toml, hsv_toml, load_calibration, load_hsv,
                                      load_lens)
from urbop.vision.camera_model import CameraModel
from urbop.vision.detector import BallDetector, DetectorConfig
from urbop.sim.source import SyntheticSource, lissajous_path

from conftest import in_ci, small_camera_overrides

ROOT = Path(__file__).resolve().parents[1]
K_TRUE = np.array([[500.0, 0.0, 319.5], [0.0, 505.0, 241.0], [0.0, 0.0, 1.0]])
D_TRUE = np.array([-0.12, 0.06, 0.0, 0.0, 0.0])


def render_chessboard(rvec, tvec, cols=9, rows=6, square=0.025, size=(640, 480)) -> np.ndarray:
    """A chessboard of cols x rows inner corners (origin at the first inner corner, in its own
    z = 0 plane, pose rvec/tvec board -> camera) seen through the K_TRUE/D_TRUE lens."""
    w, h = size
    model = CameraModel(K_TRUE, D_TRUE, w, h, rvec, tvec)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xy = model.pixel_to_plane(np.column_stack([u.ravel(), v.ravel()]), 0.0)
    x, y = xy[:, 0] / square, xy[:, 1] / square
    on_board = (x > -2) & (x < cols + 1) & (y > -2) & (y < rows + 1)
    inner = (x > -1) & (x < cols) & (y > -1) & (y < rows)
    black = (np.floor(x).astype(int) + np.floor(y).astype(int)) % 2 == 0
    img = np.full(w * h, 110.0)
    img[on_board] = 235.0
    img[on_board & inner & black] = 25.0
    img = cv2.GaussianBlur(img.reshape(h, w).astype(np.float32), (0, 0), 0.8)
    return cv2.cvtColor(np.clip(img + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def board_poses() -> list[tuple[np.ndarray, np.ndarray]]:
    poses = []
    for ax, ay, az, dx, dy in [(0.0, 0.0, 0.0, 0.0, 0.0), (0.35, 0.0, 0.1, 0.02, 0.0), (-0.35, 0.1, 0.0, -0.02, 0.01),
                               (0.0, 0.4, -0.1, 0.0, -0.02), (0.1, -0.4, 0.2, 0.03, 0.02),
                               (0.2, 0.2, 0.0, -0.1, -0.075), (-0.2, 0.2, 0.1, 0.1, -0.075),
                               (0.2, -0.2, -0.1, -0.1, 0.075), (-0.2, -0.2, 0.0, 0.1, 0.075)]:
        R = cv2.Rodrigues(np.array([ax, ay, az]))[0]
        centre = np.array([4 * 0.025, 2.5 * 0.025, 0.0])      # board centre in board coordinates
        t = np.array([dx, dy, 0.42]) - R @ centre
        poses.append((cv2.Rodrigues(R)[0].ravel(), t))
    return poses


@pytest.fixture(scope="module")
def board_images(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("boards")
    for k, (rv, tv) in enumerate(board_poses()):
        cv2.imwrite(str(folder / f"board{k}.png"), render_chessboard(rv, tv))
    return folder


def test_lens_calibration_recovers_the_known_intrinsics(board_images):
    images = [(str(p), cv2.imread(str(p))) for p in sorted(board_images.glob("*.png"))]
    lens = calibrate_lens(images, 9, 6, 0.025)
    K = lens.camera_matrix
    assert lens.images_used == len(images) and lens.rms_px < 0.3
    assert K[0, 0] == pytest.approx(500.0, rel=0.01) and K[1, 1] == pytest.approx(505.0, rel=0.01)
    assert abs(K[0, 2] - 319.5) < 3 and abs(K[1, 2] - 241.0) < 3
    # k1, k2, k3 trade off against each other; what matters is the mapping they make.
    true = CameraModel(K_TRUE, D_TRUE, 640, 480, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    got = CameraModel(K, lens.distortion, 640, 480, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    gx, gy = np.meshgrid(np.linspace(60, 580, 13), np.linspace(50, 430, 10))   # where the boards were
    rays = true.undistort(np.column_stack([gx.ravel(), gy.ravel()]))
    diff = np.hypot(*(got.distort(rays) - true.distort(rays)).T)
    assert np.median(diff) < 1.0 and diff.max() < 2.0    # the principal point is the least well fixed


def test_urbop_calibrate_camera_writes_a_lens_file(cli, board_images, tmp_path):
    out = tmp_path / "lens.toml"
    p = cli("calibrate", "camera", str(board_images), "--cols", "9", "--rows", "6", "--square-mm", "25",
            "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "9 of 9 images used" in p.stdout
    lens = load_lens(out)
    assert lens.camera_matrix[0, 0] == pytest.approx(500.0, rel=0.01)
    assert (lens.width_px, lens.height_px) == (640, 480)
    assert "calibrate camera" in lens.made_by


def test_too_few_boards_is_one_clear_error(cli, tmp_path):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((120, 160, 3), 128, np.uint8))
    p = cli("calibrate", "camera", str(blank), "--cols", "9", "--rows", "6", "--square-mm", "25",
            "--out", str(tmp_path / "x.toml"))
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "found in 0 of 1 images" in p.stderr


# -- plate ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_1080p(tmp_path_factory):
    cfg = load_config(overrides={"camera.noise_sigma_dn": 1.0})
    cam = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=3)
    folder = tmp_path_factory.mktemp("plate")
    path = folder / "plate.png"
    cv2.imwrite(str(path), cam.render([(0.03, -0.02)]))
    return cfg, cam, synthetic_calibration(cfg.camera, cfg.plate, cfg.ball), path


def _round_trip_mm(exact: PlateCalibration, recovered: PlateCalibration, n: int = 40) -> float:
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(n):
        x, y = rng.uniform(-0.1, 0.1), rng.uniform(-0.065, 0.065)
        u, v, _ = exact.to_pixel(x, y)            # where the ball really shows up
        bx, by = recovered.to_plate(u, v)         # where the recovered calibration puts it
        worst = max(worst, math.hypot(bx - x, by - y) * 1e3)
    return worst


def test_urbop_calibrate_plate_from_aruco_markers_recovers_the_pose(cli, sim_1080p, tmp_path):
    cfg, cam, exact, image = sim_1080p
    out = tmp_path / "cal.toml"
    p = cli("calibrate", "plate", str(image), "--lens", str(ROOT / "calibration" / "sim_camera.toml"),
            "--aruco", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "ArUco 4x4 markers [0, 1, 2, 3] (16 corners" in p.stdout and "mm rms" in p.stdout
    cal = load_calibration(out)
    assert np.allclose(cal.camera.centre_plate_m, exact.camera.centre_plate_m, atol=1e-3)
    assert _round_trip_mm(exact, cal) < 0.5
    text = out.read_text()
    assert "residual_mm_rms" in text and "urbop calibrate plate" in cal.made_by


def test_plate_from_the_four_corners(sim_1080p):
    cfg, cam, exact, image = sim_1080p
    obj = plate_corners_m(cfg.plate.size_x_m, cfg.plate.size_y_m)
    px = exact.camera.project(obj) + np.random.default_rng(1).normal(0, 0.3, size=(4, 2))
    fit = plate_from_points(exact.camera, obj, px, cfg.plate.size_x_m, cfg.plate.size_y_m, cfg.ball.radius_m, "corners")
    assert fit.residual_mm.max() < 0.3
    assert _round_trip_mm(exact, fit.calibration) < 0.5


def test_plate_corners_in_the_wrong_order_are_refused_or_show_a_large_residual(sim_1080p):
    cfg, cam, exact, image = sim_1080p
    obj = plate_corners_m(cfg.plate.size_x_m, cfg.plate.size_y_m)
    px = exact.camera.project(obj)[[1, 0, 3, 2]]     # mirrored
    try:
        fit = plate_from_points(exact.camera, obj, px, cfg.plate.size_x_m, cfg.plate.size_y_m, cfg.ball.radius_m, "x")
    except CalibrationError as exc:
        assert "below the plate" in str(exc) or "could not be solved" in str(exc)
    else:
        assert fit.residual_mm.max() > 5.0


def test_calibration_file_round_trip_keeps_the_mapping(sim_1080p, tmp_path):
    cfg, cam, exact, image = sim_1080p
    path = tmp_path / "c.toml"
    path.write_text(calibration_toml(exact, "test"))
    back = load_calibration(path)
    assert _round_trip_mm(exact, back) < 0.01


# -- HSV ------------------------------------------------------------------------------------------
def test_hsv_from_one_frame_then_tracks_the_rest_of_the_clip(small_cfg):
    src = SyntheticSource(small_cfg, path=lissajous_path(30, 30.0, 0.2, 0.13), seed=2)
    frames = list(src)
    t = frames[0].truth
    fit = hsv_from_circle(frames[0].image, t.u_px, t.v_px, t.r_px)
    assert fit.ball_kept > 0.95 and fit.background_passing < 0.02
    det = BallDetector(DetectorConfig(fit.calibration.hsv, fit.calibration.radius_px))
    errs = []
    for f in frames[1:]:
        d = det.track(f.image)
        assert d.found, d.reason
        errs.append(math.hypot(d.u_px - f.truth.u_px, d.v_px - f.truth.v_px))
    assert np.median(errs) < 0.3


def test_hsv_for_a_red_ball_wraps_through_zero():
    cfg = load_config(overrides={**small_camera_overrides(), "render.ball_bgr": [20, 20, 225]})
    cam = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=1)
    t = cam.truth(0.0, 0.0)
    fit = hsv_from_circle(cam.render([(0.0, 0.0)]), t.u_px, t.v_px, t.r_px)
    assert fit.calibration.hsv.wraps and fit.ball_kept > 0.95


def test_urbop_calibrate_hsv_writes_a_file_and_checks_the_clip(cli, small_cfg, tmp_path):
    src = SyntheticSource(small_cfg, path=lissajous_path(12, 30.0, 0.2, 0.13), seed=2)
    frames = list(src)
    folder = tmp_path / "clip"
    folder.mkdir()
    for f in frames:
        cv2.imwrite(str(folder / f"f{f.index:03d}.png"), f.image)
    t = frames[3].truth
    out = tmp_path / "calibration" / "ball.toml"
    p = cli("calibrate", "hsv", str(folder), "--frame", "3", "--circle", f"{t.u_px:.1f},{t.v_px:.1f},{t.r_px:.1f}",
            "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "check: ball found in 100.0 % of 12 frames" in p.stdout
    hsv = load_hsv(out)
    assert "frame 3" in hsv.made_by and hsv.radius_px[0] < t.r_px < hsv.radius_px[1]


@pytest.mark.parametrize("args, message", [
    (["--circle", "1,2"], "expected U,V,R"),
    (["--circle", "10,10,-3"], "expected U,V,R"),
    (["--circle", "5000,5000,20"], "is not on the"),
    (["--circle", "100,100,20", "--frame", "99"], "has no frame 99"),
])
def test_bad_hsv_calibration_input_is_one_line(cli, tmp_path, args, message):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.full((240, 320, 3), 128, np.uint8))
    p = cli("calibrate", "hsv", str(img), "--out", str(tmp_path / "h.toml"), *args)
    assert p.returncode == 2 and message in p.stderr and p.stderr.count("\n") == 1, p.stderr


# -- bad files ------------------------------------------------------------------------------------
GOOD_HSV = """[meta]
format = "urbop-hsv"
version = 1
made_by = "test"
[hsv]
h_lo = 3
h_hi = 23
s_lo = 117
s_hi = 255
v_lo = 35
v_hi = 255
[ball]
radius_px = [90.0, 160.0]
"""


@pytest.mark.parametrize("text, message", [
    ("this is [not toml", "not valid TOML"),
    (GOOD_HSV.replace('"urbop-hsv"', '"urbop-calibration"'), 'expected [meta] format = "urbop-hsv"'),
    (GOOD_HSV.replace("version = 1", "version = 7"), "unsupported urbop-hsv version 7"),
    (GOOD_HSV.replace("h_hi = 23\n", ""), "missing key 'hsv.h_hi'"),
    (GOOD_HSV.replace("h_hi = 23", "h_hi = 300"), "h_hi must be an integer in [0, 179]"),
    (GOOD_HSV.replace("h_hi = 23", 'h_hi = "x"'), "'hsv.h_hi' must be an integer"),
    (GOOD_HSV.replace("[90.0, 160.0]", "[160.0, 90.0]"), "0 < min < max"),
    (GOOD_HSV.replace("[90.0, 160.0]", "[1.0]"), "'ball.radius_px' must be 2 numbers"),
])
def test_bad_hsv_files_name_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(CalibrationError) as exc:
        load_hsv(path)
    assert message in str(exc.value) and "bad.toml" in str(exc.value)


def test_bad_camera_calibration_files(tmp_path):
    good = (ROOT / "calibration" / "sim_camera.toml").read_text()
    cases = [
        (good.replace("camera_matrix = [[1400.0", "camera_matrix = [[-1400.0"), "positive focal lengths"),
        (good.replace("distortion = [0.06, -0.12, 0.0, 0.0, 0.04]", "distortion = [0.06]"), "'camera.distortion' must be 5 numbers"),
        (good.replace("size_x_m = 0.2", "size_x_m = -0.2"), "'plate.size_x_m' must be positive"),
        (good.replace("tvec = [0.0, 0.0, 0.25]", "tvec = [0.0, 0.0, -0.25]"), "camera is not above the plate"),
        (good.replace("rvec = [3.141592653589793, 0.0, 0.0]\n", ""), "missing key 'plate.rvec'"),
    ]
    for text, message in cases:
        path = tmp_path / "bad.toml"
        path.write_text(text)
        with pytest.raises(CalibrationError, match=None) as exc:
            load_calibration(path)
        assert message in str(exc.value), (message, str(exc.value))
    with pytest.raises(CalibrationError, match="calibration file not found"):
        load_calibration(tmp_path / "nope.toml")
    with pytest.raises(CalibrationError, match='expected \\[meta\\] format = "urbop-lens" or "urbop-calibration"'):
        _lens_from(tmp_path, GOOD_HSV)


def _lens_from(tmp_path: Path, text: str):
    p = tmp_path / "lens.toml"
    p.write_text(text)
    return load_lens(p)


def test_a_bad_calibration_file_on_the_command_line_is_one_line(cli, tmp_path):
    bad = tmp_path / "hsv.toml"
    bad.write_text(GOOD_HSV.replace("version = 1", "version = 2"))
    p = cli("track", "synthetic", "--hsv", str(bad), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "unsupported urbop-hsv version 2" in p.stderr


def test_the_shipped_sim_files_and_the_hsv_writer_agree(tmp_path):
    cfg = load_config()
    exact = synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
    hsv = synthetic_hsv(cfg.render, exact)
    path = tmp_path / "h.toml"
    path.write_text(hsv_toml(hsv, "test", {"frame": 3}))
    back = load_hsv(path)
    assert back.hsv == load_hsv(ROOT / "calibration" / "sim_hsv.toml").hsv == hsv.hsv
    assert back.radius_px == pytest.approx(hsv.radius_px)


def test_lens_calibration_from_rendered_charuco_boards(tmp_path):
    cols, rows, square, marker = 8, 6, 0.03, 0.022
    board = cv2.aruco.CharucoBoard((cols, rows), square, marker, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    ppm = 60 / square                                          # board texture: 60 px per square
    tex = board.generateImage((cols * 60, rows * 60), marginSize=0)
    images = []
    for k, (rv, tv) in enumerate(board_poses()):
        # Same poses as the chessboards, the board centred where the chessboard was.
        R = cv2.Rodrigues(rv)[0]
        t = tv + R @ np.array([4 * 0.025 - cols * square / 2, 2.5 * 0.025 - rows * square / 2, 0.0])
        model = CameraModel(K_TRUE, D_TRUE, 640, 480, rv, t)
        u, v = np.meshgrid(np.arange(640, dtype=np.float64), np.arange(480, dtype=np.float64))
        xy = model.pixel_to_plane(np.column_stack([u.ravel(), v.ravel()]), 0.0)
        mx = (xy[:, 0] * ppm - 0.5).reshape(480, 640).astype(np.float32)
        my = (xy[:, 1] * ppm - 0.5).reshape(480, 640).astype(np.float32)
        img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderValue=200)
        images.append((f"charuco{k}", cv2.cvtColor(cv2.GaussianBlur(img, (0, 0), 0.6), cv2.COLOR_GRAY2BGR)))
    lens = calibrate_lens(images, cols, rows, square, "charuco", marker)
    assert lens.images_used >= 7
    K = lens.camera_matrix
    assert K[0, 0] == pytest.approx(500.0, rel=0.015) and K[1, 1] == pytest.approx(505.0, rel=0.015)
    assert abs(K[0, 2] - 319.5) < 4 and abs(K[1, 2] - 241.0) < 4


def test_pixel_to_plate_gives_plain_floats(sim_1080p):
    # numpy scalars print as "np.float64(...)" in CSV files written with repr().
    cfg, cam, exact, image = sim_1080p
    x, y = exact.to_plate(*exact.to_pixel(0.01, 0.02)[:2])
    assert type(x) is float and type(y) is float


def test_calibrate_hsv_refuses_thresholds_that_pass_the_background_unless_forced(cli, small_cfg, tmp_path):
    cam = SyntheticCamera(small_cfg.camera, small_cfg.plate, small_cfg.ball, small_cfg.render, seed=3)
    img = tmp_path / "frame.png"
    cv2.imwrite(str(img), cam.render([(0.03, -0.02)]))
    out = tmp_path / "h.toml"
    # The circle on the plate, not on the ball: the plate's colour passes most of the frame.
    p = cli("calibrate", "hsv", str(img), "--circle", "100,60,30", "--out", str(out))
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert "of the frame outside the circle" in p.stderr and "--force" in p.stderr
    assert not out.exists()
    p = cli("calibrate", "hsv", str(img), "--circle", "100,60,30", "--out", str(out), "--force")
    assert p.returncode == 0, p.stderr
    assert "WARNING (--force)" in p.stdout and out.exists()
    # On the ball the same frame calibrates without a word.
    t = synthetic_calibration(small_cfg.camera, small_cfg.plate, small_cfg.ball).to_pixel(0.03, -0.02)
    p = cli("calibrate", "hsv", str(img), "--circle", f"{t[0]:.1f},{t[1]:.1f},{t[2]:.1f}", "--out",
            str(tmp_path / "ok.toml"))
    assert p.returncode == 0 and "WARNING" not in p.stdout, p.stderr


def test_calibrate_plate_refuses_a_camera_far_beside_the_plate_unless_forced(cli, sim_1080p, tmp_path):
    cfg, cam, exact, image = sim_1080p
    lens = str(ROOT / "calibration" / "sim_camera.toml")
    out = tmp_path / "cal.toml"
    # Four "corners" clicked in one corner of the picture: the pose puts the camera ~1 m aside.
    corners = ["10,10", "200,10", "200,130", "10,130"]
    p = cli("calibrate", "plate", str(image), "--lens", lens, "--corners", *corners, "--out", str(out))
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert "to the side of the plate centre" in p.stderr and "--force" in p.stderr and not out.exists()
    p = cli("calibrate", "plate", str(image), "--lens", lens, "--corners", *corners, "--out", str(out), "--force")
    assert p.returncode == 0 and "WARNING (--force)" in p.stdout and out.exists(), p.stderr


def test_check_plate_pose_refuses_a_large_residual(sim_1080p):
    from urbop.vision.calibrate import check_plate_pose

    cfg, cam, exact, image = sim_1080p
    obj = plate_corners_m(cfg.plate.size_x_m, cfg.plate.size_y_m)
    pts = np.vstack([obj, [[0.0, 0.0, 0.0]]])
    px = exact.camera.project(pts)
    px[4] += (120.0, 80.0)                       # the fifth point mis-clicked by ~140 px (~25 mm)
    fit = plate_from_points(exact.camera, pts, px, cfg.plate.size_x_m, cfg.plate.size_y_m, cfg.ball.radius_m, "x")
    with pytest.raises(CalibrationError, match="miss the plate by"):
        check_plate_pose(fit)
    good = plate_from_points(exact.camera, obj, exact.camera.project(obj), cfg.plate.size_x_m, cfg.plate.size_y_m,
                             cfg.ball.radius_m, "x")
    check_plate_pose(good)


FOOTAGE_CLIP = next((p for p in (ROOT.parent / "shared" / "footage", ROOT.parents[1] / "shared" / "footage")
                     if p.is_dir()), ROOT.parent / "shared" / "footage") / "giusenso_green_test2.mp4"


@pytest.mark.skipif(not FOOTAGE_CLIP.exists() and not in_ci(), reason=f"real footage not present at {FOOTAGE_CLIP}")
def test_calibrate_hsv_on_the_real_clip_refuses_a_circle_on_the_background(cli, tmp_path):
    out = tmp_path / "h.toml"
    p = cli("calibrate", "hsv", str(FOOTAGE_CLIP), "--circle", "150,120,30", "--out", str(out), "--no-check")
    assert p.returncode == 2 and "of the frame outside the circle" in p.stderr and not out.exists(), p.stderr
