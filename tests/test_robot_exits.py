"""Safety on every tick and every exit, with the in-process twin arm: the streamer on an
injected clock (counting without sleeping; a late tick), the joint-speed check against an
independent inverse kinematics, levelling before the stop, and read-backs that are not true.
The same against the virtual controller through ur_rtde is in test_run_exits.py."""

import math
import threading
import time

import numpy as np
import pytest

from scipy.spatial.transform import Rotation

from urbop.errors import RobotError
from urbop.sim.arm import SimArm
from urbop.robot.geometry import PlateGeometry, pose_to_matrix, tool_offset
from urbop.robot.kinematics import joint_speed_ratio, joint_speeds
from urbop.robot.safety import SafetyEnvelope, inclination_rad
from urbop.robot.streamer import StreamTiming, Streamer, TiltMailbox
from urbop.sim.vurc import kinematics as vk

from test_robot_safety import GEOM, HOME, LIM, MAX, envelope


class FakeClock:
    """Time that moves only when the streamer waits (plus whatever a test adds): ticks can be
    counted exactly, on a loaded machine too. Stops the streamer at ``end_s``."""

    def __init__(self, end_s: float, late: dict[int, float] | None = None) -> None:
        self.t = 1000.0
        self.end = self.t + end_s
        self.late = late or {}       # wait call number -> extra seconds it oversleeps
        self.calls = 0
        self.stop = threading.Event()
        self.lock = threading.Lock()

    def __call__(self) -> float:
        with self.lock:
            return self.t

    def wait(self, seconds: float) -> bool:
        with self.lock:
            self.calls += 1
            self.t += max(0.0, seconds) + self.late.get(self.calls, 0.0)
            if self.t >= self.end:
                self.stop.set()
        return self.stop.is_set()


def servo_streamer(clock, arm=None, hz=125.0, **kw):
    period = 1.0 / hz
    timing = StreamTiming("servo", period, period, period, "servo", 0.1, 300, ramp_s=0.0)
    box = TiltMailbox(clock=clock)
    ticks = []
    s = Streamer(arm or SimArm(HOME.copy()), envelope(), timing, box, on_tick=ticks.append, clock=clock,
                 wait=clock.wait, stale_frame_s=100.0, **kw)
    return s, box, ticks


def run_until_clock_ends(s, clock):
    s.start()
    s._thread.join(60)
    assert not s.alive()
    s.stop()


def test_the_streamer_counts_ticks_on_its_clock_without_sleeping():
    clock = FakeClock(end_s=1.0)
    s, box, ticks = servo_streamer(clock)
    box.put((0.02, -0.01))
    run_until_clock_ends(s, clock)
    assert s.error is None
    # 1 s of a 125 Hz grid: 125 ticks (the end falls on the 126th deadline), none late.
    assert len(ticks) in (125, 126) and s.status.overruns == 0
    assert ticks[-1].commanded_tilt_rad == pytest.approx((0.02, -0.01))


@pytest.mark.parametrize("late_s", [0.005, 0.00795])
def test_the_rate_limit_holds_between_real_sends_after_a_late_tick(late_s):
    """A tick 5 ms late, then one on time: 3 ms apart. Shaped over the nominal 8 ms tick the
    step between the two sends was 2.7 x the rate limit; over the real time it is within it.
    (7.95 ms late: the next send 50 us later, below any floor on the time step.)"""
    late = {k: late_s for k in range(10, 200, 7)}
    clock = FakeClock(end_s=1.0, late=late)
    s, box, ticks = servo_streamer(clock)
    box.put((MAX, -MAX))                      # far: rate-limited all the way
    run_until_clock_ends(s, clock)
    sent = [t for t in ticks if t.sent]
    gaps = np.diff([t.t_s for t in sent])
    assert gaps.min() < 0.004 if late_s < 0.006 else gaps.min() < 1e-4   # the late ticks really bunched the sends
    steps = np.hypot(*np.diff(np.array([t.commanded_tilt_rad for t in sent]), axis=0).T)
    rates = steps / gaps
    assert rates.max() <= LIM.max_rate_rad_s * (1 + 1e-9)
    assert rates.max() > 0.9 * LIM.max_rate_rad_s        # and it was at the limit, not idle
    assert max(inclination_rad(t.commanded_tilt_rad) for t in sent) <= MAX + 1e-12


def test_joint_speeds_match_an_independent_inverse_kinematics():
    q0 = [math.radians(d) for d in (10.0, -80.0, 85.0, -95.0, -90.0, 20.0)]
    tcp = (0.0, 0.0, 0.05, 0.0, 0.0, 0.0)
    a = np.array(vk.fk(q0, tcp))
    b = a.copy()
    b[:3] += (0.002, -0.001, 0.0015)
    b[3:] = (Rotation.from_rotvec([0.004, 0.0, 0.0]) * Rotation.from_rotvec(a[3:])).as_rotvec()  # turn about base x
    dt = 0.01
    qa, qb = vk.ik(list(a), q0, tcp), vk.ik(list(b), q0, tcp)
    want = (np.array(qb) - np.array(qa)) / dt
    got = joint_speeds(np.array(qa), a, b, dt)
    assert got is not None
    assert np.allclose(got, want, rtol=0.02, atol=0.02 * np.abs(want).max())
    assert joint_speed_ratio(got, margin=1.0) == pytest.approx(np.max(np.abs(want) / np.array(vk.JOINT_SPEED_MAX)),
                                                               rel=0.03)
    assert joint_speeds(np.zeros(6), a, b, dt) is None     # stretched out: singular, no estimate


class JointArm(SimArm):
    """The twin with joints: it reports the inverse kinematics of its pose (as a UR does)."""

    def __post_init__(self):
        super().__post_init__()
        self.q = [math.radians(d) for d in (10.0, -80.0, 85.0, -95.0, -90.0, 20.0)]

    def state(self):
        st = super().state()
        q = vk.ik(list(st.tcp_pose), self.q)
        if q is not None:
            self.q = q
        return type(st)(st.t_s, st.tcp_pose, np.array(self.q), st.robot_mode, st.safety_mode, st.runtime_state,
                        st.controller_time_s, st.connected)


def test_steps_too_fast_for_the_joints_are_shortened_before_sending():
    q_home = [math.radians(d) for d in (10.0, -80.0, 85.0, -95.0, -90.0, 20.0)]
    home = np.array(vk.fk(q_home))
    clock = FakeClock(end_s=0.5)
    arm = JointArm(home.copy())
    geom = PlateGeometry.from_home_tcp(pose_to_matrix(home), tool_offset((0, 0, 0.15), (180, 0, 0)), pivot="ball")
    period = 1.0 / 125
    timing = StreamTiming("servo", period, period, period, "servo", 0.1, 300, ramp_s=0.0)
    box = TiltMailbox(clock=clock)
    ticks = []
    # A margin so small that the 60 deg/s tilt rate is too fast for the joints.
    s = Streamer(arm, SafetyEnvelope(LIM, geom), timing, box, on_tick=ticks.append, clock=clock, wait=clock.wait,
                 stale_frame_s=100.0, joint_speed_margin=0.02)
    box.put((MAX, 0.0))
    run_until_clock_ends(s, clock)
    assert s.error is None and s.joint_limited > 5 and s.joint_unchecked == 0
    sent = [t for t in ticks if t.sent]
    q = q_home
    checked = 0
    for prev, cur in zip(sent, sent[1:]):
        # Judged independently: joint displacement by the vurc's inverse kinematics over the
        # real time between the two sends.
        qa, qb = vk.ik(list(prev.pose), q), vk.ik(list(cur.pose), q)
        q = qb
        ratio = float(np.max(np.abs((np.array(qb) - np.array(qa)) / (cur.t_s - prev.t_s))
                             / (0.02 * np.array(vk.JOINT_SPEED_MAX))))
        assert ratio <= 1.05
        checked += 1
    assert checked > 50


def test_level_and_stop_levels_the_plate_before_stopping():
    s, box, ticks = servo_streamer(FakeClock(end_s=1e9))
    s.clock = time.monotonic              # real time for this one: SimArm moves in real time
    s._wait = s._stop.wait
    s.mailbox = box = TiltMailbox()
    box.put((MAX, MAX))
    s.start()
    try:
        deadline = time.monotonic() + 5.0
        while inclination_rad(s.status.applied_tilt_rad) < MAX - math.radians(0.1):
            assert time.monotonic() < deadline
            time.sleep(0.01)
    finally:
        s.level_and_stop(timeout_s=2.0)
    assert s.levelled is True and s.arm.stopped
    final = GEOM.tilt_of_tcp_pose(s.arm.state().tcp_pose)
    assert math.degrees(inclination_rad(final)) < 0.5
    # Levelled at the envelope's rate: 7 deg at 60 deg/s is 15 ticks of 8 ms, plus braking and
    # the wait for a still arm; counted in ticks (a loaded machine makes ticks late, not more).
    level_ticks = [t for t in ticks if t.mode == "level"]
    assert 15 <= len(level_ticks) < 60
    assert level_ticks[-1].t_s - level_ticks[0].t_s < 2.0 + 0.5     # and within the bound


def test_a_level_that_is_not_reached_in_time_says_so():
    class StuckArm(SimArm):
        def servo(self, pose, time_s, lookahead_s, gain):
            return None                                   # accepts, never moves

    arm = StuckArm(HOME.copy())
    arm._to = GEOM.tcp_pose(math.radians(3), 0.0)         # it stands tilted
    arm._from = arm._to.copy()
    s, box, ticks = servo_streamer(FakeClock(end_s=1e9), arm=arm)
    s.clock = time.monotonic
    s._wait = s._stop.wait
    s.mailbox = TiltMailbox()
    s.start()
    s.level_and_stop(timeout_s=0.3)
    assert s.levelled is False and "not level in time" in s.level_report and "3.00 deg" in s.level_report


@pytest.mark.parametrize("bad", ["nan", "absurd"])
def test_a_read_back_that_cannot_be_true_is_a_fault_with_one_line(bad):
    class LyingArm(SimArm):
        n = 0

        def state(self):
            st = super().state()
            self.n += 1
            if self.n > 20:
                pose = st.tcp_pose.copy()
                if bad == "nan":
                    pose[4] = math.nan
                else:
                    pose[:] = GEOM.tcp_pose(math.radians(40), 0.0)    # 40 deg: nothing commanded that
                st = type(st)(st.t_s, pose, st.q_rad, st.robot_mode, st.safety_mode, st.runtime_state,
                              st.controller_time_s, st.connected)
            return st

    clock = FakeClock(end_s=1.0)
    s, box, ticks = servo_streamer(clock, arm=LyingArm(HOME.copy()))
    box.put((0.01, 0.0))
    run_until_clock_ends(s, clock)
    assert isinstance(s.error, RobotError)
    msg = str(s.error)
    assert "\n" not in msg
    assert ("not 6 finite numbers" in msg) if bad == "nan" else ("40.0 deg of inclination" in msg)
    assert len(ticks) == 19 and s.arm.stopped      # (the 20th read-back was at start)


@pytest.mark.parametrize("log, lost", [
    ("RTDEControlInterface: Robot is disconnected, reconnecting...\n", True),
    ("", False),
])
def test_a_refusal_after_ur_rtde_reconnected_by_itself_is_a_lost_connection(tmp_path, log, lost):
    """ur_rtde reconnects on its own after a lost link and stops the control program it then
    finds running; a command refused because of that is the lost connection, not a stop from
    the pendant (seen on the twin when a dropped link raced urbop's next servoL)."""
    from urbop.errors import ConnectionLostError
    from urbop.robot.arm import ArmState, URRtdeArm

    path = tmp_path / "ur_rtde.log"
    path.write_text(log)
    arm = URRtdeArm("127.0.0.1", log_path=path)       # never connected: only the verdict is asked
    stopped = ArmState(t_s=0.0, tcp_pose=np.zeros(6), q_rad=np.zeros(6), robot_mode=7, safety_mode=1,
                       runtime_state=1)            # connected, running, normal: the program stopped
    arm.state = lambda: stopped
    err = arm._refused("servoL")
    assert isinstance(err, ConnectionLostError) is lost
    assert ("reconnected by itself" in str(err)) is lost and "servoL" in str(err)
