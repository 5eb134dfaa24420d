"""The live loop with the in-process twin arm (no sockets): fast checks of the loop logic.
The same loop against the virtual controller through ur_rtde is in test_run_sim.py."""

import math

import numpy as np
import pytest

from urbop.config import load_config
from urbop.control.controller import make_controller
from urbop.errors import RobotError, SafetyError
from urbop.robot.arm import SAFETY_PROTECTIVE_STOP
from urbop.robot.safety import EnvelopeLimits, SafetyEnvelope
from urbop.sim.arm import SimArm
from urbop.robot.run import home_geometry, run_loop
from urbop.sim.camera import SyntheticCamera, synthetic_calibration, synthetic_hsv
from urbop.sim.rig import RigCamera, SimRig
from urbop.vision.detector import BallDetector, Detection, DetectorConfig

from conftest import small_camera_overrides

HOME = np.array([0.30, -0.10, 0.35, math.pi, 0.0, 0.0])


def rig_setup(cfg, start=(0.06, 0.02)):
    arm = SimArm(HOME.copy())
    geom = home_geometry(cfg, HOME)
    rig = SimRig(cfg, lambda: geom.tilt_of_tcp_pose(arm.state().tcp_pose), start)
    cam = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=1)
    cal = synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
    hsv = synthetic_hsv(cfg.render, cal)
    return arm, geom, rig, RigCamera(rig, cam, cfg.camera.fps), cal, BallDetector(DetectorConfig(hsv.hsv, hsv.radius_px))


def run_on_rig(cfg, arm, geom, rig, cal, det, source, *, controller=None, duration_s=10.0, **hooks):
    """run_loop on the in-process twin, the rig's physics running meanwhile."""
    rig.start()
    try:
        return run_loop(cfg, source=source, arm=arm, geometry=geom, detector=det, calibration=cal,
                        controller=controller or make_controller(cfg), duration_s=duration_s, **hooks)
    finally:
        rig.stop()


@pytest.mark.realtime
def test_the_loop_balances_the_ball_and_stops_the_arm():
    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)
    rig.start()
    try:
        res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=det, calibration=cal,
                       controller=make_controller(cfg), duration_s=4.0, truth=lambda f: f.truth,
                       on_started=rig.release)
    finally:
        rig.stop()
    assert res.reason == "duration" and res.error == ""
    assert rig.fell_off_at is None
    final = rig.history[-1]
    assert math.hypot(final.x_m, final.y_m) < 0.01
    assert arm.stopped and res.streamer["arm_stopped"]
    # 120 frames in 4 s; a loaded machine processes fewer and drops the rest (newest frame wins).
    assert res.found == res.frames >= 20 and res.frames + res.dropped > 100, (res.frames, res.dropped)


class GarbageDetector:
    """Returns NaN, wild jumps, off-plate positions and misses: the loop must never let any of it
    take the arm outside the envelope."""

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)
        self.k = 0

    def track(self, image):
        self.k += 1
        kind = self.k % 5
        if kind == 0:
            return Detection(True, math.nan, math.nan, 50.0, 1.0)
        if kind == 1:
            return Detection(False, reason="gone")
        u, v = self.rng.uniform(-5000, 5000, size=2)
        return Detection(True, float(u), float(v), 40.0, 1.0)


def test_garbage_detections_never_take_the_arm_outside_the_envelope():
    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, _ = rig_setup(cfg)
    ticks = []
    rig.start()
    try:
        res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=GarbageDetector(), calibration=cal,
                       controller=make_controller(cfg), duration_s=2.0, on_tick=ticks.append)
    finally:
        rig.stop()
    assert res.reason == "duration"
    sent = [t for t in ticks if t.sent]
    assert sent
    max_tilt = math.radians(cfg.limits.max_tilt_deg)
    for t in sent:
        assert np.all(np.isfinite(t.pose))
        tx, ty = geom.tilt_of_tcp_pose(t.pose)
        assert abs(tx) <= max_tilt + 1e-9 and abs(ty) <= max_tilt + 1e-9
        assert np.all(np.abs(t.pose[:3] - HOME[:3]) <= np.array(cfg.limits.workspace_half_m))
    for _, kind, pose in arm.commands:
        tx, ty = geom.tilt_of_tcp_pose(pose)
        assert abs(tx) <= max_tilt + 1e-9 and abs(ty) <= max_tilt + 1e-9


def test_a_lost_ball_is_held_then_the_plate_is_levelled():
    cfg = load_config(overrides={**small_camera_overrides(), "robot.ball_lost_hold_s": 0.3})
    arm, geom, rig, src, cal, det = rig_setup(cfg)

    class Vanishing:
        def __init__(self):
            self.n = 0

        def track(self, image):
            self.n += 1
            if self.n < 20:
                return Detection(True, 300.0, 100.0, 40.0, 1.0)   # far off centre: a real tilt
            return Detection(False, reason="ball gone")

    ticks, events = [], []
    rig.start()
    try:
        res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=Vanishing(), calibration=cal,
                       controller=make_controller(cfg), duration_s=3.0, on_tick=ticks.append,
                       on_event=lambda k, d: events.append(k))
    finally:
        rig.stop()
    modes = [r["mailbox_mode"] for r in res.rows]
    assert modes[:19] == ["track"] * 19
    assert "hold" in modes and modes[-1] == "level"
    assert "ball lost" in events
    assert max(abs(a) for a in ticks[-1].commanded_tilt_rad) < 1e-6     # level at the end


def test_a_camera_that_dies_mid_run_ends_the_run_and_stops_the_arm():
    from urbop.errors import SourceError
    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)

    class DyingCamera:
        def __init__(self):
            self.n = 0

        def read(self):
            self.n += 1
            if self.n > 15:
                raise SourceError("camera 0: the camera stopped delivering frames")
            return src.read()

        def close(self):
            pass

    events = []
    rig.start()
    try:
        res = run_loop(cfg, source=DyingCamera(), arm=arm, geometry=geom, detector=det, calibration=cal,
                       controller=make_controller(cfg), duration_s=5.0, on_event=lambda k, d: events.append((k, d)))
    finally:
        rig.stop()
    assert res.reason == "error" and "stopped delivering frames" in res.error
    assert res.frames == 15 and arm.stopped
    assert ("error", {"message": "camera 0: the camera stopped delivering frames"}) in events


@pytest.mark.parametrize("sig, reason", [("SIGINT", "interrupted"), ("SIGTERM", "terminated")])
def test_a_signal_whose_exception_a_finalizer_dropped_still_ends_the_run(sig, reason, monkeypatch):
    """Python drops an exception raised inside a finalizer, and a handler that raises would
    raise there (a signal's handler runs at whatever bytecode comes next). The loop's handler
    only notes the signal, so nothing is raised (or dropped) in the finalizer, and the run ends
    at the next frame's boundary, the arm stopped."""
    import os
    import signal
    import sys

    dropped = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_type))
    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)
    signum = getattr(signal, sig)

    class SignalInFinalizer:
        def __del__(self):
            os.kill(os.getpid(), signum)
            for _ in range(10000):      # the handler runs here, inside the finalizer
                pass

    class Camera:
        n = 0

        def read(self):
            self.n += 1
            if self.n == 10:
                SignalInFinalizer()      # made and dropped at once: its finalizer runs now
            return src.read()

        def close(self):
            pass

    res = run_on_rig(cfg, arm, geom, rig, cal, det, Camera(), duration_s=3.0)
    assert dropped == []                      # nothing was raised in the finalizer (the handler only notes)
    assert res.reason == reason and 10 <= res.frames <= 11 and arm.stopped


class _CornerArm(SimArm):
    """A twin arm whose safety verdicts on the envelope's corners are scripted: ur_rtde answers
    False both for a pose outside the limits and for a command that did not complete."""

    def __init__(self, home, answers, stop_on_false=False):
        super().__init__(home)
        self.answers, self.stop_on_false, self.asked = list(answers), stop_on_false, 0

    def is_pose_within_safety_limits(self, pose):
        self.asked += 1
        ok = self.answers.pop(0) if self.answers else True
        if not ok and self.stop_on_false:
            self.safety_mode = SAFETY_PROTECTIVE_STOP
        return ok


def test_the_run_keeps_the_heap_made_before_it_out_of_its_garbage_collections():
    """A full collection walks every tracked object holding the interpreter lock, and the
    streamer (which kicks the robot's 0.5 s watchdog) waits meanwhile: in the test session's
    heap such collections took up to 450 ms. During the run the objects made before it are
    frozen; afterwards they are collected as before."""
    import gc

    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)
    before = [[i] for i in range(200_000)]       # a caller's large heap
    seen = []

    class Camera:
        n = 0

        def read(self):
            self.n += 1
            if self.n == 5:
                seen.append(gc.get_freeze_count())
            return src.read() if self.n <= 20 else None

        def close(self):
            pass

    assert gc.get_freeze_count() == 0
    res = run_on_rig(cfg, arm, geom, rig, cal, det, Camera())
    assert res.reason == "end of source" and arm.stopped
    assert seen and seen[0] >= len(before)       # frozen during the run
    assert gc.get_freeze_count() == 0            # and given back after it


def test_the_path_from_frame_to_mailbox_runs_raised_and_nothing_else_does():
    """[robot] loop_rt_priority: the camera's read (its wait and decode: a loop that decoded at
    normal scheduling fell to 10-25 Hz beside a browser on busy cores), detection and the
    controller run under SCHED_FIFO where the OS permits it; the rest of each frame (the
    record's hooks, which may start threads that would inherit it) and everything after the run
    at the thread's own scheduling."""
    import os

    from urbop.sim.vurc.launcher import fifo_permitted

    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)
    inner = make_controller(cfg)
    in_update, in_hook, in_read = [], [], []

    class Watching:
        def reset(self):
            inner.reset()

        def update(self, meas):
            in_update.append((os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0),
                              os.sched_getparam(0).sched_priority))
            return inner.update(meas)

    def on_frame(row, frame):
        in_hook.append(os.sched_getscheduler(0))

    class Camera:
        n = 0

        def read(self):
            self.n += 1
            in_read.append((os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0),
                            os.sched_getparam(0).sched_priority))
            return src.read() if self.n <= 15 else None

        def close(self):
            pass

    before = os.sched_getscheduler(0)
    res = run_on_rig(cfg, arm, geom, rig, cal, det, Camera(), controller=Watching(), on_frame=on_frame)
    assert res.reason == "end of source" and len(in_update) == 15 and len(in_read) == 16
    assert set(in_hook) == {before} and os.sched_getscheduler(0) == before
    if fifo_permitted():
        assert set(in_update) == set(in_read) == {(os.SCHED_FIFO, cfg.robot.loop_rt_priority)}
        assert res.streamer["loop_realtime"] == f"SCHED_FIFO {cfg.robot.loop_rt_priority}"
    else:
        assert set(in_update) == set(in_read) == {(before, 0)}
        assert res.streamer["loop_realtime"].startswith("not granted")


@pytest.mark.parametrize("answers, stop, error, text", [
    ([False, False], False, SafetyError, "is outside its safety limits"),
    ([False], True, RobotError, "checking the envelope with the robot: protective stop"),
], ids=["outside", "protective-stop"])
def test_a_corner_the_robot_refuses_ends_the_run_before_anything_moves(answers, stop, error, text):
    cfg = load_config(overrides=small_camera_overrides())
    _, geom, _, src, cal, det = rig_setup(cfg)
    arm = _CornerArm(HOME.copy(), answers, stop)
    with pytest.raises(error, match=text):
        run_loop(cfg, source=src, arm=arm, geometry=geom, detector=det, calibration=cal,
                 controller=make_controller(cfg), duration_s=1.0)
    assert arm.commands == []                  # nothing was commanded


def test_a_corner_verdict_that_did_not_complete_is_asked_again():
    """One False (the script was not ready in ur_rtde's 3 s on a starved machine), then the
    true verdict: the run goes on."""
    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)
    arm = _CornerArm(HOME.copy(), [False])
    res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=det, calibration=cal,
                   controller=make_controller(cfg), duration_s=0.3)
    assert res.reason == "duration", res.error
    assert arm.asked == len(SafetyEnvelope(EnvelopeLimits.from_config(cfg.limits), geom).extreme_poses()) + 1


def test_signals_held_while_the_outputs_are_written_act_once_they_are():
    """After the loop, a Ctrl-C or SIGTERM waits for the outputs (SignalsHeld): noted and said,
    delivered again at release; a second one while held raises at once."""
    import os
    import signal

    from urbop.robot.run import SignalsHeld, Terminated, install_sigterm

    restore = install_sigterm()
    try:
        for sig, exc in ((signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, Terminated)):
            held = SignalsHeld("t")
            held.hold()
            os.kill(os.getpid(), sig)
            written = [sum(range(k)) for k in range(20000)]        # the handler runs in here
            assert len(written) == 20000 and held.received == sig  # ... and the work went on
            with pytest.raises(exc):
                held.release()                                     # delivered now
            held = SignalsHeld("t")
            held.hold()
            with pytest.raises(exc):
                os.kill(os.getpid(), sig)
                os.kill(os.getpid(), sig)                          # the second: at once
                for _ in range(20000):
                    pass
            held.release()                                         # nothing left to deliver
        # released: the command's own handlers are back
        with pytest.raises(Terminated):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(20000):
                pass
    finally:
        restore()


def test_the_loop_hands_its_signals_over_to_the_outputs_hold_with_no_gap():
    """A Ctrl-C that comes as the loop ends (here: at its last event) is held for the outputs,
    never raised in between (a CI at load had one land after the loop's handlers were gone and
    before the hold began: "urbop run: interrupted", the outputs unwritten)."""
    import os
    import signal

    from urbop.robot.run import SignalsHeld

    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)
    held = SignalsHeld("t")

    def on_event(kind, data):
        if kind == "stopped":
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(20000):            # the handler runs in here
                pass

    rig.start()
    try:
        res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=det, calibration=cal,
                       controller=make_controller(cfg), duration_s=0.5, on_event=on_event, outputs_held=held)
    finally:
        rig.stop()
    assert res.reason == "duration" and arm.stopped
    assert held.received == signal.SIGINT
    with pytest.raises(KeyboardInterrupt):
        held.release()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler    # the handler before the loop is back
