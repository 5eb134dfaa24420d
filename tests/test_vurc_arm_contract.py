"""One `Arm` contract, two implementations: the same tests run against the in-process twin
(:class:`urbop.sim.arm.SimArm`) and the real path (:class:`urbop.robot.arm.URRtdeArm`, the
unmodified ur_rtde 1.6.5 client in its worker process, over loopback sockets to the virtual
controller). What the streamer relies on: commands return when they went out, refusals are
RobotError naming the cause, a lost controller is ConnectionLostError, abandon/stop/watchdog
end the program.

The real path gets a fresh virtual controller per test (a protective stop or a killed server
must not leak into the next test); each costs about a second.
"""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest

from urbop.errors import ConnectionLostError, RobotError
from urbop.robot.arm import RUNTIME_PLAYING, SAFETY_PROTECTIVE_STOP, Arm, URRtdeArm
from urbop.sim.arm import SimArm
from urbop.sim.vurc import VurcProcess

# 250 ms: the real path's kick rides on the next request to its worker process, which a busy
# machine can hold up for tens of ms; the test is about the kicks stopping, not about jitter
WATCHDOG_HZ = 4.0


class SimRig:
    def __init__(self, watchdog_hz: float) -> None:
        from urbop.sim.vurc.controller import HOME_DEG
        from urbop.sim.vurc import kinematics as kin
        self.home = np.array(kin.fk([math.radians(d) for d in HOME_DEG]))
        self.arm = SimArm(self.home.copy(), watchdog_hz=watchdog_hz)

    def protective_stop(self) -> None:
        self.arm.safety_mode = SAFETY_PROTECTIVE_STOP

    def lose_controller(self) -> None:
        self.arm.connected = False

    def close(self) -> None:
        self.arm.disconnect()


class RealRig:
    def __init__(self, watchdog_hz: float) -> None:
        self.vurc = VurcProcess().start()
        self.arm = URRtdeArm(self.vurc.host, watchdog_hz=watchdog_hz)
        self.arm.connect()
        self.home = np.array(self.vurc.faults.state()["actual_TCP_pose"])

    def protective_stop(self) -> None:
        self.vurc.faults.protective_stop("contract test")

    def lose_controller(self) -> None:
        self.vurc.stop()

    def close(self) -> None:
        try:
            self.arm.disconnect()
        finally:
            self.vurc.stop()


@pytest.fixture(params=["SimArm", "URRtdeArm+vurc"])
def rig(request):
    r = (SimRig if request.param == "SimArm" else RealRig)(WATCHDOG_HZ)
    yield r
    r.close()


def eventually(cond, timeout_s: float = 2.0, what: str = "condition"):
    t0 = time.monotonic()
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def offset(pose: np.ndarray, dx: float) -> np.ndarray:
    p = pose.copy()
    p[0] += dx
    return p


def test_both_implement_the_protocol_whole():
    members = [n for n in Arm.__dict__ if not n.startswith("_")]
    assert {"preflight", "start_watchdog", "abandon", "kick_watchdog"} <= set(members)
    for cls in (SimArm, URRtdeArm):
        missing = [n for n in members if not callable(getattr(cls, n, None))]
        assert not missing, f"{cls.__name__} lacks {missing}"


def test_a_ready_arm_reads_and_passes_preflight(rig):
    # the receive stream can lag the program start by a few packages on a busy machine
    st = eventually(lambda: (s := rig.arm.state()).runtime_state == RUNTIME_PLAYING and s, timeout_s=1.0,
                    what="the program running")
    assert st.connected and st.ok_to_move and st.problem() == ""
    assert st.runtime_state == RUNTIME_PLAYING
    assert st.tcp_pose.shape == (6,) and np.allclose(st.tcp_pose, rig.home, atol=1e-9)
    assert rig.arm.preflight() == []


def test_servo_returns_when_it_went_out_and_reaches_the_target(rig):
    target = offset(rig.home, 0.005)
    t0 = time.monotonic()
    sent = rig.arm.servo(target, 0.1, 0.1, 300.0)
    assert isinstance(sent, float) and t0 <= sent <= time.monotonic()
    end = time.monotonic() + 0.5
    while time.monotonic() < end:            # keep streaming it, as the streamer does
        rig.arm.kick_watchdog()
        rig.arm.servo(target, 0.1, 0.1, 300.0)
        time.sleep(0.02)
    eventually(lambda: np.linalg.norm(rig.arm.state().tcp_pose[:3] - target[:3]) < 2e-4, what="TCP at the target")


def test_move_reaches_the_target(rig):
    target = offset(rig.home, -0.01)
    sent = rig.arm.move(target, 0.1, 1.0)
    assert isinstance(sent, float)
    eventually(lambda: np.linalg.norm(rig.arm.state().tcp_pose[:3] - target[:3]) < 1e-5, what="move done")


def test_safety_limits_of_poses(rig):
    assert rig.arm.is_pose_within_safety_limits(rig.home) is True
    assert rig.arm.is_pose_within_safety_limits(offset(rig.home, 5.0)) is False
    below = rig.home.copy()
    below[2] = -0.2                          # under the base plane: outside the boundary
    assert rig.arm.is_pose_within_safety_limits(below) is False


def test_a_protective_stop_is_a_refusal_naming_it(rig):
    rig.protective_stop()
    st = eventually(lambda: (s := rig.arm.state()).protective_stop and s, what="protective stop seen")
    assert not st.ok_to_move and "protective stop" in st.problem()
    assert any("protective stop" in p for p in rig.arm.preflight())
    with pytest.raises(RobotError, match="protective stop") as exc:
        rig.arm.servo(rig.home, 0.1, 0.1, 300.0)
    assert not isinstance(exc.value, ConnectionLostError)
    rig.arm.stop()                           # a stop still works (and may be repeated)
    rig.arm.stop()


def test_stop_ends_the_program_and_later_commands_are_refused(rig):
    rig.arm.servo(rig.home, 0.1, 0.1, 300.0)
    rig.arm.stop()
    rig.arm.stop()
    eventually(lambda: rig.arm.state().runtime_state != RUNTIME_PLAYING, what="program stopped")
    with pytest.raises(RobotError, match="not running") as exc:
        rig.arm.servo(rig.home, 0.1, 0.1, 300.0)
    assert not isinstance(exc.value, ConnectionLostError)


def test_the_watchdog_stops_the_program_when_the_kicks_stop(rig):
    rig.arm.start_watchdog()
    for _ in range(10):                      # kicked: the program runs
        rig.arm.kick_watchdog()
        assert rig.arm.state().runtime_state == RUNTIME_PLAYING
        time.sleep(0.02)
    time.sleep(3.0 / WATCHDOG_HZ)            # no kick for three periods
    eventually(lambda: rig.arm.state().runtime_state != RUNTIME_PLAYING, what="watchdog stop")
    with pytest.raises(RobotError, match="not running") as exc:
        rig.arm.servo(rig.home, 0.1, 0.1, 300.0)
    if isinstance(rig, RealRig):
        # the refusal says how long our side went without a kick: here the three periods
        gap = float(re.search(r"longest gap between watchdog kicks was ([0-9.]+) s", str(exc.value)).group(1))
        assert gap >= 3.0 / WATCHDOG_HZ
        assert rig.arm.kick_report()["longest_gap_s"] < 1.0 / WATCHDOG_HZ   # the kicks handed over came on time


def test_a_lost_controller_is_connection_lost(rig):
    rig.arm.servo(rig.home, 0.1, 0.1, 300.0)
    rig.lose_controller()
    eventually(lambda: not rig.arm.state().connected, timeout_s=3.0, what="state shows the lost connection")
    assert "lost the connection" in rig.arm.state().problem()
    # With the controller gone, ur_rtde 1.6.5's servoL still returns True (it reconnects from
    # its own thread), so the real path may accept a command; the streamer goes by state().
    # What a command may raise is ConnectionLostError, never another RobotError (which would
    # make the streamer stop() an arm it cannot reach instead of abandon() it).
    raised = []
    for _ in range(10):
        try:
            rig.arm.servo(rig.home, 0.1, 0.1, 300.0)
        except RobotError as exc:
            raised.append(exc)
        time.sleep(0.02)
    assert all(isinstance(e, ConnectionLostError) and "lost the connection" in str(e) for e in raised), raised
    rig.arm.abandon("contract test")
    with pytest.raises(ConnectionLostError):
        rig.arm.state()


def test_after_abandon_every_call_is_connection_lost(rig):
    rig.arm.abandon("contract test")
    for call in (rig.arm.state, lambda: rig.arm.servo(rig.home, 0.1, 0.1, 300.0),
                 lambda: rig.arm.move(rig.home, 0.1, 1.0), rig.arm.stop):
        with pytest.raises(ConnectionLostError):
            call()
    rig.arm.abandon()                        # safe to repeat
