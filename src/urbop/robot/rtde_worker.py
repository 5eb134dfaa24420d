"""The process that holds the ur_rtde client: ``python -m urbop.robot.rtde_worker FD``.

ur_rtde 1.6.5 is not safe across a lost connection: its control and receive interfaces each
run a thread that reconnects on its own, and a command sent from another thread meanwhile (a
watchdog kick, a servo target) can enter a second reconnect on the same objects and crash the
process with a segmentation fault. A crash in there must not take the run with it (the run is
what reports the fault, writes the summary and exits cleanly), so the client lives here, in a
process of its own, and :class:`urbop.robot.arm.URRtdeArm` talks to it over a socket pair:
one request, one reply, pickled tuples. If this process dies, the run sees a lost connection.

Requests are ``(op, args, kick)`` (``kick``: kick the RTDE watchdog first, so that a kick
rides along with the next request instead of costing a round trip of its own); replies are ``("ok", value)`` or ``("err", kind, message)``.
This process ignores SIGINT and SIGTERM (Ctrl-C at a terminal reaches the whole process
group: the run must still be able to stop the arm through us), leaves when the socket closes,
and kills itself if its parent disappears while it is stuck inside ur_rtde.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from multiprocessing.connection import Connection

from urbop.realtime import NORMAL_SCHEDULING, request_fifo, restore_scheduling


class Worker:
    def __init__(self) -> None:
        self.c = None      # RTDEControlInterface
        self.r = None      # RTDEReceiveInterface
        self.d = None      # DashboardClient
        self.watchdog_hz = 0.0
        self.reconnects = 0
        self._link_down = False

    # -- ops ------------------------------------------------------------------------------
    def connect(self, host: str, frequency_hz: float, control: bool, timeout_s: float, rt_priority: int) -> str:
        import dashboard_client
        import rtde_receive

        self.d = dashboard_client.DashboardClient(host)
        self.d.connect(int(timeout_s * 1000))
        self.r = rtde_receive.RTDEReceiveInterface(host, frequency_hz)
        if control:
            import rtde_control     # only when needed: a read-only connect (pre-flight) stays quick
            self.c = rtde_control.RTDEControlInterface(host, frequency_hz)
        self._host, self._frequency_hz = host, frequency_hz
        # ur_rtde's own threads made so far keep normal scheduling; the thread that relays the
        # streamer's commands is raised, as the streamer's own thread is. URRtdeArm connects
        # read-only here and makes the control interface afterwards (start_control), from this
        # raised thread: that interface's thread inherits the raise (seen in /proc,
        # tests/test_worker_scheduling.py).
        return request_fifo(rt_priority)

    def start_control(self) -> None:
        """Upload ur_rtde's control program (RTDEControlInterface), after a read-only connect."""
        import rtde_control

        if self.c is None:
            self.c = rtde_control.RTDEControlInterface(self._host, self._frequency_hz)

    def survey(self) -> dict:
        """What the pre-flight reads, through the dashboard and RTDE receive only (nothing is
        uploaded or moved). A dashboard question that fails gives its error text."""
        r, d = self.r, self.d
        out = {"connected": bool(r.isConnected()), "robot_mode": int(r.getRobotMode()),
               "safety_mode": int(r.getSafetyMode()), "runtime_state": int(r.getRuntimeState()),
               "tcp_pose": list(r.getActualTCPPose()), "q": list(r.getActualQ()),
               "payload_kg": float(r.getPayload()), "payload_cog_m": list(r.getPayloadCog())}
        for key, ask in (("remote_control", lambda: bool(d.isInRemoteControl())),
                         ("program_state", lambda: str(d.programState())),
                         ("robot_model", lambda: str(d.getRobotModel()))):
            try:
                out[key] = ask()
            except RuntimeError as exc:
                out[key] = RuntimeError(str(exc))
        out = {k: (f"error: {v}" if isinstance(v, RuntimeError) else v) for k, v in out.items()}
        return out

    def state(self) -> tuple:
        r = self.r
        return (bool(r.isConnected()), list(r.getActualTCPPose()), list(r.getActualQ()), int(r.getRobotMode()),
                int(r.getSafetyMode()), int(r.getRuntimeState()), float(r.getTimestamp()), self.reconnects)

    # Commands reply with the monotonic time they were handed over (CLOCK_MONOTONIC is one
    # clock for every process of the machine, so the caller can compare it with its deadlines).
    def servo(self, pose, time_s, lookahead_s, gain) -> tuple[bool, float]:
        ok = bool(self.c.servoL(pose, 0.0, 0.0, time_s, lookahead_s, gain))
        return ok, time.monotonic()

    def move(self, pose, speed, accel, asynchronous) -> tuple[bool, float]:
        ok = bool(self.c.moveL(pose, speed, accel, asynchronous))
        return ok, time.monotonic()

    def set_watchdog(self, hz) -> bool:
        ok = bool(self.c.setWatchdog(hz))
        if ok:
            self.watchdog_hz = float(hz)
        return ok

    def watch_reconnect(self) -> None:
        """ur_rtde reconnects on its own after a dropped link and uploads its control script
        again, and the new program has no watchdog: seen as the control interface's link coming
        back, the watchdog is set again at once (and counted, for the run's summary)."""
        c = self.c
        if c is None:
            return
        if not c.isConnected():
            self._link_down = True
        elif self._link_down:
            self._link_down = False
            self.reconnects += 1
            if self.watchdog_hz > 0:
                c.setWatchdog(self.watchdog_hz)

    def kick(self) -> None:
        self.c.kickWatchdog()

    def within_limits(self, pose) -> bool:
        return bool(self.c.isPoseWithinSafetyLimits(pose))

    def remote_control(self) -> bool:
        return bool(self.d.isInRemoteControl())

    def stop(self) -> None:
        c = self.c
        if c is None:
            return
        # The stop is not on the streamer's clock (the plate was levelled before it), and each
        # of these calls starts with ur_rtde's wait for the control script's "ready", a loop that
        # never sleeps, reading what the control interface's thread (SCHED_FIFO, as this one)
        # last received: this thread waits at normal scheduling, below the thread it waits on,
        # rather than beside it at the same priority. (Reasoned; the rare "did not answer stop
        # within 3 s" of issue 13 is not reproduced, so not shown to be this.)
        restore_scheduling(NORMAL_SCHEDULING)
        for call in (lambda: c.servoStop(2.0), lambda: c.stopL(2.0), c.stopScript):
            try:
                call()
            except RuntimeError:
                pass   # the connection may already be gone; the program stops with it

    def disconnect(self) -> None:
        for iface in (self.c, self.r, self.d):
            if iface is not None:
                try:
                    iface.disconnect()
                except RuntimeError:
                    pass
        self.c = self.r = self.d = None


OPS = ("connect", "start_control", "survey", "state", "servo", "move", "set_watchdog", "kick", "within_limits", "remote_control",
       "stop", "disconnect")


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            os._exit(3)   # orphaned (the run was killed): never linger holding the robot


def serve(conn: Connection) -> None:
    worker = Worker()
    while True:
        try:
            op, args, kick = conn.recv()
        except (EOFError, OSError):
            break
        try:
            if op not in OPS:
                raise ValueError(f"unknown request {op!r}")
            if worker.c is not None and op not in ("stop", "disconnect"):
                worker.watch_reconnect()
            if kick and worker.c is not None:
                worker.c.kickWatchdog()
            value = getattr(worker, op)(*args)
            reply = ("ok", value)
        except Exception as exc:  # noqa: BLE001 - every failure goes back to the caller as a value
            reply = ("err", exc.__class__.__name__, str(exc))
        try:
            conn.send(reply)
        except OSError:
            break
        if op == "disconnect":
            break
    sys.stdout.flush()
    # Never run ur_rtde's destructors on a connection that may be half dead (see above).
    os._exit(0)


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    fd = int(argv[1])
    threading.Thread(target=_watch_parent, args=(os.getppid(),), daemon=True).start()
    serve(Connection(fd))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
