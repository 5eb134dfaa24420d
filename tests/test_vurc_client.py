"""Conformance of the virtual UR3e controller with the real, unmodified ur-rtde 1.6.5 client.

One server process and one set of client interfaces for the module (each client disconnect
costs 0.5 s); tests that break connections on purpose start their own server. Every test
leaves the arm at rest at home with the control script running (``ready`` fixture).
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
import warnings
from pathlib import Path

import pytest

import dashboard_client  # noqa: E402  (ur-rtde is a dependency: its absence must fail, not skip)
import rtde_control  # noqa: E402
import rtde_io  # noqa: E402
import rtde_receive  # noqa: E402

from urbop.sim.vurc import VurcProcess  # noqa: E402
from urbop.sim.vurc.launcher import fifo_permitted  # noqa: E402
from urbop.sim.vurc import kinematics as kin  # noqa: E402
from urbop.sim.vurc.arm import trapezoid_duration  # noqa: E402

GUARD = Path(__file__).with_name("data") / "ur_rtde_1.6.5_interface.json"
PSTOP_DELAY = 0.3


def disconnect_all(*clients) -> None:
    """Disconnect in parallel: each ur_rtde disconnect sleeps 0.5 s (with the GIL released)."""
    threads = [threading.Thread(target=c.disconnect) for c in clients if c is not None]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def wait_for(cond, timeout: float = 3.0, what: str = "condition") -> float:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.002)
    return time.monotonic() - t0


def reached(r, pose, tol: float = 1e-9) -> None:
    """Wait until the receive interface reports the TCP at ``pose`` (the actual pose follows
    the target one cycle later, and each interface has its own stream)."""
    wait_for(lambda: math.dist(r.getActualTCPPose()[:3], pose[:3]) < tol, what=f"TCP at {pose[:3]}")


def recover(c) -> None:
    """Restart the control script after it stopped (protective stop, error, stopScript).

    ur_rtde 1.6.5 does not always clear the command register when a command fails at a
    protective stop, and a fresh control script runs whatever command it finds there (a stale
    servoL: the same protective stop again, or on a real arm a move to the old target). While
    the program is stopped, stopScript() writes the clear command; then re-upload."""
    c.stopScript()
    assert c.reuploadScript()
    wait_for(c.isProgramRunning, what="control script running")


# The timing tests (moveL against its ideal profile, servoL tracking) judge the controller's
# own timing: as a real controller's real-time kernel, the server runs under SCHED_FIFO where
# the user may grant it, so that other jobs on a shared machine do not starve it.
RT_PRIORITY = 10 if fifo_permitted() else 0


@pytest.fixture(scope="module")
def vurc():
    with VurcProcess(pstop_unlock_delay_s=PSTOP_DELAY, rt_priority=RT_PRIORITY) as v:
        yield v


@pytest.fixture(scope="module")
def clients(vurc):
    c = rtde_control.RTDEControlInterface(vurc.host)
    r = rtde_receive.RTDEReceiveInterface(vurc.host)
    io = rtde_io.RTDEIOInterface(vurc.host)
    d = dashboard_client.DashboardClient(vurc.host)
    d.connect()
    yield c, r, io, d
    d.disconnect()
    disconnect_all(c, r, io)


@pytest.fixture
def ready(vurc, clients):
    """The arm at rest at home, safety normal, control script running; restored afterwards."""
    c, r, io, d = clients

    def restore():
        f = vurc.faults
        st = f.state()
        if st["safety_mode"] == 3:
            time.sleep(PSTOP_DELAY + 0.05)
            d.unlockProtectiveStop()
        elif st["safety_mode"] in (6, 7):
            f.release_emergency_stop()
        if f.state()["robot_mode"] != 7:
            d.powerOn()
            wait_for(lambda: f.state()["robot_mode"] == 5, what="IDLE after power on")
            d.brakeRelease()
            wait_for(lambda: f.state()["robot_mode"] == 7, what="RUNNING after brake release")
        f.latency(0.0)
        if not f.state()["steady"]:
            c.stopL(5.0)
            wait_for(lambda: f.state()["steady"], what="arm at rest")
        f.home()
        if not c.isProgramRunning():
            recover(c)
        c.setTcp([0.0] * 6)
        wait_for(lambda: math.dist(r.getActualQ(), vurc.faults.state()["actual_q"]) < 1e-9, what="receive in sync")

    restore()
    yield c, r, io, d
    restore()


def timed_move(r, command, target, tol: float = 1e-5) -> tuple[float, float]:
    """Run ``command()`` (an asynchronous move to ``target``) and time the move in the
    controller's own time: from the last data package that shows the TCP still at its start to
    the first that shows it at rest at ``target``. Returns (duration, resolution) in seconds;
    the resolution is the largest gap between the packages this thread got to read, which grows
    when the machine is loaded (the duration is then over-estimated by at most that much; the
    controller's clock itself stays on the wall clock)."""
    start = r.getActualTCPPose()
    seen: list[float] = []
    t_rest = r.getTimestamp()
    assert command()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        ts, pose, speed = r.getTimestamp(), r.getActualTCPPose(), math.hypot(*r.getActualTCPSpeed()[:3])
        if not seen or ts != seen[-1]:
            seen.append(ts)
        if math.dist(pose[:3], start[:3]) < 1e-12 and speed == 0.0:
            t_rest = ts
        elif math.dist(pose[:3], target[:3]) < tol and speed < 1e-6:
            gaps = [b - a for a, b in zip(seen, seen[1:])]
            return ts - t_rest, max(gaps, default=0.002)
        time.sleep(0.001)
    raise AssertionError(f"the move to {target[:3]} did not end within 30 s")


def home_pose(vurc) -> list[float]:
    return list(vurc.faults.state()["actual_TCP_pose"])


# -- connection ---------------------------------------------------------------------------
@pytest.mark.realtime
def test_interfaces_connect_with_default_flags_and_report_the_arm(vurc, ready):
    c, r, io, d = ready
    assert c.isConnected() and r.isConnected() and io.isConnected()
    assert c.isProgramRunning()
    assert (r.getRobotMode(), r.getSafetyMode(), r.getRuntimeState()) == (7, 1, 2)
    state = vurc.faults.state()
    assert r.getActualQ() == pytest.approx(state["actual_q"])
    assert r.getActualTCPPose() == pytest.approx(kin.fk(r.getActualQ()))
    assert d.polyscopeVersion() == "5.11.1.108318"
    t0 = r.getTimestamp()
    time.sleep(0.2)
    assert r.getTimestamp() - t0 == pytest.approx(0.2, abs=0.05)     # controller time runs with the wall
    assert round(r.getTimestamp() / 0.002, 6).is_integer()           # in whole 2 ms cycles


def test_connect_disconnect_cycles_and_a_second_control_interface_is_refused():
    with VurcProcess() as v:
        for k in range(2):
            c = rtde_control.RTDEControlInterface(v.host)   # the second one replaces the running script
            r = rtde_receive.RTDEReceiveInterface(v.host)
            assert c.isProgramRunning() and r.getRobotMode() == 7
            target = r.getActualTCPPose()
            target[2] += 0.01 * (1 - 2 * k)
            assert c.moveL(target, 0.5, 2.0)
            if k == 1:
                # as on the arm: the input registers belong to the first control interface
                with pytest.raises(RuntimeError, match="input registers are already in use"):
                    rtde_control.RTDEControlInterface(v.host)
            disconnect_all(c, r)


def test_dashboard_pause_play_and_stop(vurc, ready):
    c, r, io, d = ready
    d.pause()
    wait_for(lambda: r.getRuntimeState() == 4, what="PAUSED")
    assert d.programState() == "PAUSED rtde_control"
    d.play()
    wait_for(lambda: r.getRuntimeState() == 2, what="PLAYING")
    wait_for(c.isSteady, timeout=0.5, what="isSteady after resuming")   # the program's register, a cycle on
    d.stop()
    wait_for(lambda: r.getRuntimeState() == 1, what="STOPPED")
    assert not d.running()
    with pytest.raises(RuntimeError, match="Failed to execute: play"):
        d.play()                              # nothing to resume


# -- moveL --------------------------------------------------------------------------------
@pytest.mark.realtime
def test_movel_5cm_is_reported_reached_within_10_percent_of_the_ideal_profile(vurc, ready):
    c, r, io, d = ready
    start = r.getActualTCPPose()
    target = list(start)
    target[0] += 0.05
    ideal = trapezoid_duration(0.05, 0.25, 1.2)
    took, resolution = timed_move(r, lambda: c.moveL(target, 0.25, 1.2, True), target)
    assert 0.9 * ideal <= took <= 1.1 * ideal + resolution, f"{took:.3f} s (+-{resolution:.3f}) vs ideal {ideal:.3f} s"
    reached(r, target)                               # and then exactly there
    # and back, synchronously: moveL returns when the arm is there, not before (on the wall
    # clock: a loaded machine only delays the return)
    t0 = time.monotonic()
    assert c.moveL(start, 0.25, 1.2)
    assert time.monotonic() - t0 >= 0.9 * ideal
    # the controller itself (the receive interface's stream may be a package behind)
    assert vurc.faults.state()["actual_TCP_pose"][:3] == pytest.approx(start[:3], abs=1e-5)
    # ... and the stream, once its next package is in (at load 7.9 the one read straight after
    # moveL returned was the cycle before the end: 37 nm short): the target ends exactly there
    wait_for(lambda: math.dist(r.getTargetTCPPose()[:3], start[:3]) < 1e-9, timeout=0.5,
             what="the streamed target pose back at the start")


def test_movel_speed_is_the_commanded_tool_speed(vurc, ready):
    c, r, io, d = ready
    target = r.getActualTCPPose()
    target[1] += 0.15
    assert c.moveL(target, 0.1, 1.0, True)
    peak = 0.0
    while c.getAsyncOperationProgressEx().isAsyncOperationRunning():
        peak = max(peak, math.hypot(*r.getActualTCPSpeed()[:3]))
        time.sleep(0.005)
    assert peak == pytest.approx(0.1, rel=0.02)


@pytest.mark.realtime
def test_async_movel_reports_progress_and_stopl_stops_it(vurc, ready):
    c, r, io, d = ready
    start = r.getActualTCPPose()
    target = list(start)
    target[2] += 0.1
    assert not c.getAsyncOperationProgressEx().isAsyncOperationRunning()
    assert c.moveL(target, 0.1, 0.5, True)
    assert c.getAsyncOperationProgressEx().isAsyncOperationRunning()
    assert c.getAsyncOperationProgress() >= 0
    assert not c.isSteady()
    time.sleep(0.3)
    c.stopL(2.0)
    wait_for(c.isSteady, what="steady after stopL")
    z = r.getActualTCPPose()[2]
    assert start[2] + 0.005 < z < target[2] - 0.05
    assert not c.getAsyncOperationProgressEx().isAsyncOperationRunning()
    assert c.getAsyncOperationProgress() < 0


def test_a_new_async_move_replaces_the_running_one(vurc, ready):
    c, r, io, d = ready
    start = r.getActualTCPPose()
    a, b = list(start), list(start)
    a[0] += 0.1
    b[1] += 0.03
    assert c.moveL(a, 0.1, 1.0, True)
    time.sleep(0.2)
    assert c.moveL(b, 0.1, 1.0, True)
    wait_for(lambda: not c.getAsyncOperationProgressEx().isAsyncOperationRunning(), what="second move done")
    reached(r, b)


# -- servoL, speedL and stops ---------------------------------------------------------------
@pytest.mark.realtime
def test_servol_at_3hz_with_t_0_3_moves_in_0_3s_and_lags_by_the_lookahead(vurc, ready):
    c, r, io, d = ready
    start = r.getActualTCPPose()
    target = list(start)
    target[1] += 0.01
    t0 = time.monotonic()
    assert c.servoL(target, 0.0, 0.0, 0.3, 0.1, 300)
    time.sleep(0.15 - (time.monotonic() - t0))
    mid = (r.getActualTCPPose()[1] - start[1]) / 0.01
    assert 0.05 < mid < 0.5                     # behind the 0.3 s ramp (0.5 at 0.15 s)
    time.sleep(0.6)
    assert r.getActualTCPPose()[1] == pytest.approx(target[1], abs=2e-4)
    assert c.servoStop()
    wait_for(c.isSteady, what="steady after servoStop")


@pytest.mark.realtime
def test_servol_paced_at_500hz_tracks_a_sine(vurc, ready):
    c, r, io, d = ready
    start = r.getActualTCPPose()
    before = vurc.faults.counters()["inputs_received"]
    errors = []
    n = 250
    for k in range(n):
        t_cycle = c.initPeriod()
        pose = list(start)
        pose[0] += 0.01 * math.sin(2 * math.pi * k / 250)
        assert c.servoL(pose, 0.0, 0.0, 0.002, 0.03, 2000)
        if k > 100:
            errors.append(abs(r.getActualTCPPose()[0] - pose[0]))
        c.waitPeriod(t_cycle)
    received = vurc.faults.counters()["inputs_received"] - before
    assert received >= n
    # 1 Hz sine of 1 cm (up to 63 mm/s), stiff servo: a few ms behind. On a loaded machine this
    # client's 2 ms pacing slips now and then (one 4.3 mm error at load average 22, the rest
    # 0.9-1.4 mm): the median stays tight, the worst allows a 95 ms slip.
    assert sorted(errors)[len(errors) // 2] < 0.002 and max(errors) < 0.006, (sorted(errors)[len(errors) // 2], max(errors))
    assert c.servoStop(4.0)
    wait_for(c.isSteady, what="steady after servoStop")


@pytest.mark.realtime
def test_speedl_moves_at_the_commanded_speed_and_speedstop_stops(vurc, ready):
    c, r, io, d = ready
    z0 = r.getActualTCPPose()[2]
    assert c.speedL([0.0, 0.0, 0.02, 0.0, 0.0, 0.0], 0.5, 0.0)
    time.sleep(0.3)
    assert r.getActualTCPSpeed()[2] == pytest.approx(0.02, abs=1e-6)
    assert c.speedStop(0.5)
    wait_for(c.isSteady, what="steady after speedStop")
    assert r.getActualTCPPose()[2] - z0 == pytest.approx(0.02 * 0.3, abs=0.003)


def test_stopscript_stops_the_program_and_reupload_restarts_it(vurc, ready):
    c, r, io, d = ready
    c.stopScript()
    assert not c.isProgramRunning()
    wait_for(lambda: r.getRuntimeState() == 1, what="receive interface to see STOPPED")
    assert not c.moveL(r.getActualTCPPose(), 0.25, 1.2)       # nothing runs the command
    assert c.reuploadScript()
    wait_for(c.isProgramRunning, what="script running again")
    assert d.programState() == "PLAYING rtde_control"


# -- queries --------------------------------------------------------------------------------
def test_get_inverse_kinematics(vurc, ready):
    c, r, io, d = ready
    q = r.getActualQ()
    pose = r.getActualTCPPose()
    assert c.getInverseKinematics(pose) == pytest.approx(q, abs=1e-9)
    near = [v + 0.01 for v in q]
    other = list(pose)
    other[2] -= 0.05
    sol = c.getInverseKinematics(other, near)
    assert kin.fk(sol) == pytest.approx(other, abs=1e-9)
    # no solution: the script raises a runtime error and stops, as on the arm
    assert c.getInverseKinematics([1.0, 0.0, 0.2, 0.0, 3.14, 0.0]) == []
    assert not c.isProgramRunning()
    assert any("inverse kinematics failed" in t for _, t in vurc.faults.log())


def test_is_steady(vurc, ready):
    c, r, io, d = ready
    assert c.isSteady()
    target = r.getActualTCPPose()
    target[0] -= 0.02
    assert c.moveL(target, 0.2, 1.0, True)
    assert not c.isSteady()
    wait_for(c.isSteady, what="steady after the move")


def test_set_tcp_shifts_the_reported_pose(vurc, ready):
    c, r, io, d = ready
    flange = r.getActualTCPPose()
    assert c.setTcp([0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
    wait_for(lambda: abs(r.getActualTCPPose()[2] - (flange[2] - 0.15)) < 1e-9, what="TCP pose moved")
    assert r.getActualTCPPose()[:2] == pytest.approx(flange[:2])
    assert c.getTCPOffset() == pytest.approx([0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
    # moves are now of the TCP: tilt the "plate" 5 deg about the TCP, which stays put
    tcp = r.getActualTCPPose()
    R = kin.rotvec_to_matrix(*tcp[3:])
    tilt = kin.rotvec_to_matrix(math.radians(5), 0.0, 0.0)
    Rn = [[sum(tilt[i][k] * R[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    tilted = tcp[:3] + kin.matrix_to_rotvec(Rn)
    assert c.moveL(tilted, 0.25, 1.2)
    # The TCP's position stays put through this move: wait for the orientation too (the receive
    # interface's stream can be a few cycles behind moveL's return on a loaded machine).
    wait_for(lambda: kin.pose_error(r.getActualTCPPose(), tilted)[1] < 1e-6, what="TCP tilted")
    assert r.getActualTCPPose()[:3] == pytest.approx(tcp[:3], abs=1e-9)


def test_is_pose_within_safety_limits(vurc, ready):
    c, r, io, d = ready
    pose = r.getActualTCPPose()
    assert c.isPoseWithinSafetyLimits(pose)
    below = list(pose)
    below[2] = -0.05                                  # under the table plane
    assert not c.isPoseWithinSafetyLimits(below)
    assert not c.isPoseWithinSafetyLimits([0.55, 0.0, 0.3, 0.0, 3.14, 0.0])   # inside the box, out of reach
    assert c.isProgramRunning()


# -- watchdog -------------------------------------------------------------------------------
@pytest.mark.realtime
def test_the_program_stops_when_the_watchdog_kicks_stop(vurc, ready):
    c, r, io, d = ready
    assert c.setWatchdog(25.0)                         # kicks needed every 40 ms
    for _ in range(15):
        assert c.kickWatchdog()
        time.sleep(0.01)
    assert c.isProgramRunning()
    t = wait_for(lambda: not c.isProgramRunning(), timeout=1.0, what="watchdog to stop the program")
    assert t < 0.3
    assert any("watchdog" in text for _, text in vurc.faults.log())



def test_a_twin_starved_of_cpu_does_not_blame_the_client_for_its_own_stall(vurc, ready):
    """The twin stopped (SIGSTOP) for 0.8 s while the client kicks the 2 Hz watchdog at 20 Hz:
    the kicks wait in the socket, and a real controller, never starved, would have taken them in
    on time. The program runs on; the controller log says the twin woke late; the watchdog still
    stops the program once the kicks really stop. (Before: the queued kicks were stamped with the
    last cycle before the stall, and the watchdog stopped the program.)"""
    c, r, io, d = ready
    n0 = len(vurc.faults.log())
    assert c.setWatchdog(2.0)
    stop = threading.Event()

    def kick():
        while not stop.is_set():
            c.kickWatchdog()
            time.sleep(0.05)

    kicker = threading.Thread(target=kick, daemon=True)
    kicker.start()
    try:
        time.sleep(0.3)
        os.kill(vurc.pid, signal.SIGSTOP)
        try:
            time.sleep(0.8)
        finally:
            os.kill(vurc.pid, signal.SIGCONT)
        time.sleep(0.3)
        assert c.isProgramRunning(), vurc.faults.log()[n0:]
    finally:
        stop.set()
        kicker.join(2.0)
    log = [t for _, t in vurc.faults.log()[n0:]]
    assert any("woke" in t and "late (the twin starved of CPU" in t for t in log), log
    assert not any("watchdog" in t for t in log), log
    wait_for(lambda: not c.isProgramRunning(), timeout=2.0, what="the watchdog to stop the program")


# -- safety ---------------------------------------------------------------------------------
def test_a_servo_command_over_the_joint_speed_limit_is_a_protective_stop(vurc, ready):
    c, r, io, d = ready
    far = r.getActualTCPPose()
    far[0] += 0.15                                   # 15 cm within 2 ms
    c.servoL(far, 0.0, 0.0, 0.002, 0.03, 2000)
    wait_for(lambda: r.getSafetyMode() == 3, what="protective stop")
    assert r.isProtectiveStopped()
    # The control interface reads its own stream (its own thread): it may see it a cycle later.
    wait_for(lambda: not c.isProgramRunning(), timeout=0.5, what="the program to stop with the protective stop")
    assert any("Protective stop" in t and "speed" in t for _, t in vurc.faults.log())
    assert not c.moveL(r.getActualTCPPose(), 0.25, 1.2)
    with pytest.raises(RuntimeError, match="Cannot unlock protective stop until 5s"):
        d.unlockProtectiveStop()
    time.sleep(PSTOP_DELAY + 0.05)
    d.unlockProtectiveStop()
    assert d.safetystatus() == "Safetystatus: NORMAL"
    recover(c)
    target = r.getActualTCPPose()
    target[2] += 0.01
    assert c.moveL(target, 0.25, 1.2)


def test_a_move_out_of_the_safety_boundary_is_a_protective_stop(vurc, ready):
    c, r, io, d = ready
    low = r.getActualTCPPose()
    low[2] = -0.02
    assert not c.moveL(low, 0.25, 1.2)
    wait_for(lambda: r.getSafetyMode() == 3, what="protective stop")
    assert r.getActualTCPPose()[2] >= 0.0


def test_injected_protective_stop_fails_the_running_command(vurc, ready):
    c, r, io, d = ready
    target = r.getActualTCPPose()
    target[0] += 0.1
    timer = threading.Timer(0.15, vurc.faults.protective_stop)
    timer.start()
    assert not c.moveL(target, 0.1, 1.0)             # synchronous: returns False at the stop
    timer.join()
    wait_for(r.isProtectiveStopped, what="protective stop")
    assert math.hypot(*r.getActualTCPSpeed()[:3]) == 0.0


def test_emergency_stop_and_the_operator_recovery(vurc, ready):
    c, r, io, d = ready
    vurc.faults.emergency_stop()
    wait_for(r.isEmergencyStopped, what="emergency stop")
    wait_for(lambda: not c.isProgramRunning(), what="the control interface to see the program stop")
    assert r.getSafetyMode() == 7
    assert d.robotmode() == "Robotmode: POWER_OFF"
    vurc.faults.release_emergency_stop()
    d.closeSafetyPopup()
    d.powerOn()
    wait_for(lambda: d.robotmode() == "Robotmode: IDLE", what="IDLE after power on")
    d.brakeRelease()
    wait_for(lambda: r.getRobotMode() == 7, what="RUNNING after brake release")
    recover(c)


# -- IO interface ---------------------------------------------------------------------------
@pytest.mark.realtime
def test_io_interface_outputs_registers_and_speed_slider(vurc, ready):
    c, r, io, d = ready
    assert io.setStandardDigitalOut(2, True)
    wait_for(lambda: r.getActualDigitalOutputBits() & 4, what="digital out 2")
    assert r.getDigitalOutState(2)
    assert io.setStandardDigitalOut(2, False)
    wait_for(lambda: not r.getDigitalOutState(2), what="digital out 2 off")
    assert io.setInputIntRegister(18, 77) and io.setInputDoubleRegister(19, 1.5)
    wait_for(lambda: vurc.faults.state()["in_int"] is not None and
             vurc.faults.request("state")["state"]["in_int"][0] == 0, what="state")
    assert io.setSpeedSlider(0.5)
    wait_for(lambda: r.getSpeedScaling() == 0.5, what="speed scaling 0.5")
    target = r.getActualTCPPose()
    target[0] += 0.05
    took, resolution = timed_move(r, lambda: c.moveL(target, 0.25, 1.2, True), target)
    ideal = 2 * trapezoid_duration(0.05, 0.25, 1.2)                 # half speed, half acceleration
    assert 0.9 * ideal <= took <= 1.1 * ideal + resolution, f"{took:.3f} s (+-{resolution:.3f}) vs {ideal:.3f} s"
    assert io.setSpeedSlider(1.0)


# -- faults ---------------------------------------------------------------------------------
@pytest.mark.realtime
def test_command_latency_delays_every_command(vurc, ready):
    c, r, io, d = ready

    def timed() -> float:
        t0 = time.monotonic()
        assert c.isSteady()
        return time.monotonic() - t0

    fast = min(timed() for _ in range(3))    # the best of three: a busy machine only adds time
    vurc.faults.latency(0.05)
    slow = timed()
    vurc.faults.latency(0.0)
    assert slow >= 0.05 > fast


@pytest.mark.realtime
def test_a_short_stall_shows_in_the_gap_counter_and_the_clients_stay(vurc, ready):
    c, r, io, d = ready
    vurc.faults.reset_counters()
    vurc.faults.stall(0.4)
    time.sleep(0.05)                                    # a package may still be in flight
    t0 = r.getTimestamp()
    time.sleep(0.2)
    assert r.getTimestamp() == t0                       # nothing arrives during the stall
    time.sleep(0.25)
    assert r.getTimestamp() > t0
    gap = vurc.faults.counters()["max_data_gap_s"]
    assert 0.35 < gap < 0.6
    assert c.isConnected() and r.isConnected() and c.isSteady()
    vurc.faults.reset_counters()


# ur_rtde 1.6.5's control interface reconnects by itself after a lost connection, but its
# receive thread never clears its should_reconnect flag, so it goes on reconnecting; calling
# disconnect() meanwhile races with the reconnecting thread and can crash the process. So the
# client that suffers the drop runs in a child process, and a fresh client checks the arm after.
DROP_CLIENT = """
import json, math, os, sys, time
import rtde_control, rtde_receive
from urbop.sim.vurc import FaultClient
host, port = sys.argv[1], int(sys.argv[2])
faults = FaultClient(host, port)
c = rtde_control.RTDEControlInterface(host)
r = rtde_receive.RTDEReceiveInterface(host)
out = {"start": r.getActualTCPPose()}
programs = faults.counters()["programs_received"]
out["dropped"] = faults.drop_connections()
t0 = time.monotonic()
while r.isConnected() and time.monotonic() - t0 < 3:
    time.sleep(0.005)
out["receive_saw_drop"] = not r.isConnected()
out["receive_reconnected"] = r.reconnect() and r.isConnected()
out["same_pose"] = max(abs(a - b) for a, b in zip(r.getActualTCPPose(), out["start"]))
t0 = time.monotonic()
while faults.counters()["programs_received"] == programs and time.monotonic() - t0 < 3:
    time.sleep(0.005)
out["control_reuploaded"] = faults.counters()["programs_received"] > programs
print(json.dumps(out), flush=True)
os._exit(0)
"""


def test_reconnect_after_dropped_connections():
    import subprocess
    import sys

    with VurcProcess() as v:
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
        res = subprocess.run([sys.executable, "-c", DROP_CLIENT, v.host, str(v.fault_port)],
                             capture_output=True, text=True, timeout=60, env=env)
        if res.returncode == -signal.SIGSEGV:
            # ur_rtde 1.6.5's own reconnecting thread crashed the client once in about twenty
            # clean-clone suites (idle machine; "Robot is disconnected, reconnecting..." then
            # SIGSEGV): the client's bug, not the controller's. The same drop is tried once more
            # on a fresh client, which must then come through; a second crash fails the test.
            warnings.warn(f"ur_rtde's client crashed (SIGSEGV) reconnecting after a drop; tried again:\n"
                          f"{res.stderr[-600:]}")
            res = subprocess.run([sys.executable, "-c", DROP_CLIENT, v.host, str(v.fault_port)],
                                 capture_output=True, text=True, timeout=60, env=env)
        assert res.returncode == 0, res.stderr[-2000:]
        # ur_rtde's own reconnecting thread prints to stdout ("Reconnecting..."), at load once
        # after the client's result line: the result is the last line that is a JSON object.
        results = [line for line in res.stdout.splitlines() if line.startswith("{")]
        assert results, res.stdout[-2000:]
        out = json.loads(results[-1])
        assert out["dropped"] >= 4
        assert out["receive_saw_drop"] and out["receive_reconnected"] and out["same_pose"] == 0.0
        assert out["control_reuploaded"]          # the control interface came back by itself
        # after the drop a new client finds the arm where it was and drives it
        c = rtde_control.RTDEControlInterface(v.host)
        r = rtde_receive.RTDEReceiveInterface(v.host)
        assert r.getActualTCPPose() == pytest.approx(out["start"])
        target = list(out["start"])
        target[2] += 0.02
        assert c.moveL(target, 0.25, 1.2)
        reached(r, target)
        disconnect_all(c, r)


def test_a_stall_longer_than_the_client_timeout_drops_the_receive_interface():
    with VurcProcess() as v:
        r = rtde_receive.RTDEReceiveInterface(v.host)
        v.faults.stall(3.0)                          # ur_rtde gives up after 2.5 s without data
        wait_for(lambda: not r.isConnected(), timeout=5.0, what="receive interface to give up")
        time.sleep(0.6)
        assert r.reconnect()
        assert r.isConnected()
        r.disconnect()


# -- several versions and servers -----------------------------------------------------------
def test_parallel_servers_with_different_versions():
    with VurcProcess(polyscope="5.4.3") as old, VurcProcess(polyscope="5.11.1") as new:
        assert old.host != new.host
        r_old = rtde_receive.RTDEReceiveInterface(old.host)
        r_new = rtde_receive.RTDEReceiveInterface(new.host)
        c_old = rtde_control.RTDEControlInterface(old.host)
        names_old = [s["names"] for s in old.faults.setups() if s["kind"] == "outputs"][0]
        names_new = [s["names"] for s in new.faults.setups() if s["kind"] == "outputs"][0]
        assert "payload_inertia" in names_new and "ft_raw_wrench" in names_new
        assert "payload_inertia" not in names_old and "ft_raw_wrench" not in names_old
        target = r_old.getActualTCPPose()
        target[1] += 0.01
        assert c_old.moveL(target, 0.25, 1.2)
        assert r_new.getActualTCPPose() != pytest.approx(target)      # the other arm did not move
        disconnect_all(r_old, r_new, c_old)


def test_upper_range_registers_follow_the_offset_in_the_uploaded_script():
    flags = rtde_control.RTDEControlInterface.Flags
    with VurcProcess() as v:
        c = rtde_control.RTDEControlInterface(
            v.host, -1.0, flags.FLAG_UPLOAD_SCRIPT | flags.FLAG_UPPER_RANGE_REGISTERS)
        spec = v.faults.script_spec()
        assert (spec["int_offset"], spec["float_offset"]) == (24, 24)
        inputs = [s["names"] for s in v.faults.setups() if s["kind"] == "inputs"]
        assert inputs[0][0] == "input_int_register_24"
        pose = v.faults.state()["actual_TCP_pose"]
        target = list(pose)
        target[1] -= 0.02
        assert c.moveL(target, 0.25, 1.2)
        assert v.faults.state()["target_TCP_pose"][1] == pytest.approx(target[1], abs=1e-9)
        assert c.getInverseKinematics(target) == pytest.approx(v.faults.state()["target_q"], abs=1e-9)
        c.disconnect()


def test_local_control_is_refused_on_a_non_localhost_address():
    with VurcProcess(local_control=True) as v:
        with pytest.raises(RuntimeError, match="remote control"):
            rtde_control.RTDEControlInterface(v.host)


# -- guard: the client's script and recipes -------------------------------------------------
def test_uploaded_script_and_recipes_match_the_saved_copy(vurc, clients):
    """A ur-rtde upgrade changes the control script or the recipes: this catches it.

    Regenerate with URBOP_UPDATE_VURC_GUARD=1 after checking the emulation still fits."""
    spec = vurc.faults.script_spec()
    setups = vurc.faults.setups()
    conns = {}
    for s in setups:
        conns.setdefault(s["conn"], []).append(s)
    recipes = []
    for conn_setups in conns.values():
        outs = [s["names"] for s in conn_setups if s["kind"] == "outputs"]
        ins = [s["names"] for s in conn_setups if s["kind"] == "inputs"]
        recipes.append({"outputs": outs, "inputs": ins})
    current = {"ur_rtde": "1.6.5", "polyscope": "5.11.1", "script": spec,
               "control_interface": next(r for r in recipes if len(r["inputs"]) > 20),
               "receive_interface": next(r for r in recipes if r["outputs"] and not r["inputs"]
                                         and "actual_q" in r["outputs"][0]),
               "io_interface": next(r for r in recipes if r["inputs"] and not r["outputs"])}
    if os.environ.get("URBOP_UPDATE_VURC_GUARD") == "1":
        GUARD.parent.mkdir(exist_ok=True)
        GUARD.write_text(json.dumps(current, indent=1) + "\n")
    saved = json.loads(GUARD.read_text())
    assert current["script"]["realtime"] == saved["script"]["realtime"]
    assert current["script"]["commands"] == saved["script"]["commands"]
    assert current == saved
    assert len(current["control_interface"]["inputs"]) == 23
