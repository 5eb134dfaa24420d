"""A late controller cycle does not make the virtual arm jump (issue 13).

The server runs one cycle every 2 ms on the wall clock; when the process gets no CPU for a
while it runs the missed cycles at once when it wakes. The servo targets a client streamed in
the meantime used to be applied all at the first of those cycles: several periods of motion in
one 8 ms servo step, and the arm's own speed check protective-stopped it ("joint 0 speed 2xx
deg/s") although no target was ever too fast for the real time between the client's sends.
Here the server is frozen deterministically (SIGSTOP for 40 ms, again and again) while the real
ur_rtde client streams servoL at 125 Hz at 44 % of the base joint's speed limit; and once
more with the machine loaded by two busy processes.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time

import pytest

rtde_control = pytest.importorskip("rtde_control")
import rtde_receive  # noqa: E402

from urbop.sim.vurc import VurcProcess  # noqa: E402
from urbop.sim.vurc import kinematics as kin  # noqa: E402

from test_vurc_stream import busy_processes  # noqa: E402

PERIOD_S = 0.008                  # the streamer's servo tick (servoL t = 8 ms)
SPEED_RAD_S = math.radians(80)    # base joint, 44 % of its 180 deg/s limit
SECONDS = 1.2


@pytest.fixture
def vurc():
    # a fresh controller per test: a protective stop in one leaves nothing behind for the other
    with VurcProcess(host="auto") as v:
        yield v


class Freezer(threading.Thread):
    """Stops the server process for ``freeze_s`` every ``every_s`` (SIGSTOP/SIGCONT by its PID)."""

    def __init__(self, pid: int, freeze_s: float = 0.04, every_s: float = 0.15) -> None:
        super().__init__(daemon=True)
        self.pid, self.freeze_s, self.every_s = pid, freeze_s, every_s
        self.done = threading.Event()
        self.freezes = 0

    def run(self) -> None:
        while not self.done.wait(self.every_s):
            os.kill(self.pid, signal.SIGSTOP)
            try:
                time.sleep(self.freeze_s)
            finally:
                os.kill(self.pid, signal.SIGCONT)
            self.freezes += 1


def sweep_base_joint(vurc, during=None, speed_rad_s: float = SPEED_RAD_S) -> dict:
    """Stream servoL (t 8 ms, lookahead 0.03 s, gain 2000: the streamer's move-mode settings)
    turning the base joint at SPEED_RAD_S for SECONDS, with ``during`` (a context manager)
    around the stream. Each step is shaped as urbop's streamer shapes its sends: over the real
    time since the previous send, never more than one period (a late send of this client falls
    behind instead of jumping)."""
    vurc.faults.home()
    c = rtde_control.RTDEControlInterface(vurc.host)
    r = rtde_receive.RTDEReceiveInterface(vurc.host)
    try:
        q = r.getActualQ()
        vurc.faults.reset_counters()
        stops_before = vurc.faults.counters()["protective_stops"]
        speeds: list[float] = []
        with during if during is not None else _nothing():
            t0 = last = time.monotonic()
            k = 0
            while True:
                now = time.monotonic()
                q[0] += speed_rad_s * min(PERIOD_S, now - last)
                last = now
                ok = c.servoL(kin.fk(q), 0.0, 0.0, PERIOD_S, 0.03, 2000)
                assert ok, (f"servoL refused at {now - t0:.3f} s: {vurc.faults.state()['safety_mode_name']}",
                            [e[1] for e in vurc.faults.log()][-3:], vurc.faults.counters())
                speeds.append(abs(r.getActualQd()[0]))
                if now - t0 >= SECONDS:
                    break
                k += 1
                time.sleep(max(0.0, t0 + k * PERIOD_S - time.monotonic()))
        time.sleep(0.15)                         # settle on the last target (lookahead 0.03 s)
        st = vurc.faults.state()
        counters = vurc.faults.counters()
        final_q0 = r.getActualQ()[0]
        stamps = [m[0] for m in vurc.faults.motions() if m[1] == "servol"]
        c.servoStop(4.0)
        return {"state": st, "counters": counters, "stops": counters["protective_stops"] - stops_before,
                "q_error": final_q0 - q[0], "speeds": speeds, "speed": speed_rad_s,
                "gaps": [b - a for a, b in zip(stamps, stamps[1:])],
                "log": [e for e in vurc.faults.log() if "Protective" in e[1]]}
    finally:
        c.stopScript()
        c.disconnect()
        r.disconnect()


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class _frozen:
    def __init__(self, pid: int) -> None:
        self.freezer = Freezer(pid)

    def __enter__(self):
        self.freezer.start()
        return self.freezer

    def __exit__(self, *exc):
        self.freezer.done.set()
        self.freezer.join(2.0)
        return False


def check(res: dict, what: str) -> None:
    assert res["stops"] == 0, f"{what}: the arm protective-stopped on its own: {res['log']}"
    assert res["state"]["safety_mode_name"] == "NORMAL" and res["state"]["runtime_state_name"] == "PLAYING", what
    # the catch-up followed the stream: the arm ends where the last target was
    assert abs(res["q_error"]) < math.radians(0.5), f"{what}: base joint {math.degrees(res['q_error']):.2f} deg off"
    # and it never ran away: at most twice the commanded speed (the script's servo thread takes
    # the newest target once per servoj time t, so a target that arrives while the previous
    # servoj still runs is overtaken by the next one: two steps in one t, on a real arm too)
    assert max(res["speeds"]) < 2.0 * res["speed"], f"{what}: {math.degrees(max(res['speeds'])):.0f} deg/s"


def test_a_frozen_controller_catches_up_without_a_jump(vurc):
    """Seven freezes of 40 ms. A freeze whose servo targets all took effect in one cycle shows
    in the motion log (controller time of each new target) as a gap of over 30 ms between two
    targets, spread ones as the usual 8 ms. The old timing left such a gap at every freeze.
    The targets ur_rtde's kernel holds back until the server acknowledges are not always in
    by the end of the late read (a race with TCP's delayed acknowledgement: 3 of about 400
    freezes measured), so one such freeze is allowed; the stream runs at 28 % of the joint's limit,
    where one jump of five periods does not protective-stop the arm (at 44 % it does)."""
    freeze = _frozen(vurc.pid)
    res = sweep_base_joint(vurc, freeze, speed_rad_s=math.radians(50))
    # the freezes happened and the server saw them as late cycles
    assert freeze.freezer.freezes >= 5
    assert res["counters"]["max_cycle_lateness_s"] >= 0.03 and res["counters"]["overruns"] >= 5 * 15, res["counters"]
    jumps = [g for g in res["gaps"] if g > 0.03]
    assert len(jumps) <= 1, f"{len(jumps)} of {freeze.freezer.freezes} freezes made a jump: {jumps}"
    check(res, f"server frozen 40 ms every 150 ms ({freeze.freezer.freezes} times)")


def test_servol_with_two_busy_processes_does_not_protective_stop(vurc):
    with busy_processes(2):
        load = os.getloadavg()[0]
        res = sweep_base_joint(vurc)
    check(res, f"two busy processes (load {load:.1f}, worst cycle lateness "
               f"{1e3 * res['counters']['max_cycle_lateness_s']:.1f} ms)")


def test_the_watchdog_counts_the_kicks_sent_while_the_controller_was_frozen(vurc):
    """RTDE watchdog at 2 Hz (urbop's default), kicked at 125 Hz throughout; the server frozen
    once for 0.7 s (beyond the 0.5 s a late wake catches up on). The kicks that arrived while it
    was frozen used to take effect at the cycle before the freeze, so the catch-up saw the
    register unwritten for over 0.5 s and the watchdog stopped the program under a client that
    never stopped kicking ("refused servoL: its control program is not running")."""
    c = rtde_control.RTDEControlInterface(vurc.host)
    try:
        assert c.setWatchdog(2.0)
        t0 = time.monotonic()
        k = 0
        frozen = False
        while time.monotonic() - t0 < 2.0:
            if not frozen and time.monotonic() - t0 > 0.5:
                frozen = True
                threading.Thread(target=_freeze_once, args=(vurc.pid, 0.7), daemon=True).start()
            assert c.kickWatchdog(), [e[1] for e in vurc.faults.log()][-4:]
            k += 1
            time.sleep(max(0.0, t0 + k * PERIOD_S - time.monotonic()))
        counters = vurc.faults.counters()
        log = [e[1] for e in vurc.faults.log()]
        assert counters["max_cycle_lateness_s"] >= 0.6, counters
        assert not [e for e in log if "watchdog" in e], log[-6:]
        assert c.isProgramRunning() and vurc.faults.state()["runtime_state_name"] == "PLAYING", log[-6:]
    finally:
        c.stopScript()
        c.disconnect()


def _freeze_once(pid: int, seconds: float) -> None:
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def test_the_inputs_of_a_late_wake_are_spread_in_order_over_its_cycles():
    """The timing rule itself, in-process (no sockets read): a wake on time applies what it
    read at the next cycle; a late one spreads each connection's packages evenly, in order,
    over the cycles about to run, the last in the last, and no package before an earlier one."""
    from urbop.sim.vurc.controller import VurcOptions
    from urbop.sim.vurc.launcher import free_host
    from urbop.sim.vurc.server import Server

    server = Server(VurcOptions(host=free_host()))
    try:
        ctrl = server.ctrl
        dt = ctrl.dt
        applied: list[tuple[int, int]] = []        # (cycle, value written)
        # on time: one cycle due, both packages at it
        server.inbox = [(1, [("input_int_register_30", 1)]), (1, [("input_int_register_30", 2)])]
        server._time_inputs(read_at=1.0005, next_tick=1.002, n=1)
        ctrl.cycle(1.002)
        assert ctrl.in_int[30] == 2 and not ctrl.delayed
        # late: 10 cycles due, connection 1 sent 5 packages, connection 2 one
        server.inbox = [(1, [("input_int_register_30", v)]) for v in range(10, 15)]
        server.inbox.insert(2, (2, [("input_int_register_31", 99)]))
        server._time_inputs(read_at=1.03, next_tick=1.004, n=10)
        for k in range(10):
            ctrl.cycle(1.004 + k * dt)
            applied.append((k, ctrl.in_int[30]))
            if k < 9:
                assert ctrl.in_int[31] != 99          # connection 2's only package: the last cycle
        assert ctrl.in_int[31] == 99 and not ctrl.delayed
        # two cycles apart each, in order, the last in the last cycle
        first_seen = {v: min(k for k, w in applied if w == v) for v in range(10, 15)}
        assert [first_seen[v] for v in range(10, 15)] == [1, 3, 5, 7, 9], applied
    finally:
        server.close()
