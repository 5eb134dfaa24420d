"""The ur_rtde worker's threads, and the stop's waits below the thread they wait on.

ur_rtde waits for its control script's "ready" in a loop that never sleeps, reading what the
control interface's own thread last received. The worker's relay thread runs SCHED_FIFO 20 (as
the streamer does) and the control interface, made from it afterwards, inherits that. At the
same priority, the waiter could hold its core against the thread it waits on; the stop (not on
the streamer's clock: the plate was levelled first) now waits at normal priority. Both ways of
connecting (``connect()``, ``open()`` + ``start_control()``) give the worker the same threads.
"""

from __future__ import annotations

import collections
import os

import pytest

from urbop.robot.arm import URRtdeArm
from urbop.sim.vurc.launcher import VurcProcess, fifo_permitted

pytestmark = pytest.mark.skipif(not fifo_permitted(), reason="SCHED_FIFO is not permitted here (root or CAP_SYS_NICE)")

FLAG = getattr(os, "SCHED_RESET_ON_FORK", 0)


def policies(pid: int) -> tuple[int, collections.Counter]:
    """(the main thread's policy, a count of every thread's (policy, priority))."""
    count = collections.Counter()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            count[(os.sched_getscheduler(int(tid)) & ~FLAG, os.sched_getparam(int(tid)).sched_priority)] += 1
        except OSError:
            pass                      # a thread that ended meanwhile
    return os.sched_getscheduler(pid) & ~FLAG, count


def test_connect_and_open_then_start_control_schedule_the_worker_alike_and_the_stop_waits_at_normal():
    with VurcProcess(host="auto") as v:
        seen = {}
        for way in ("connect", "open+start_control"):
            arm = URRtdeArm(v.host, rt_priority=20)
            try:
                if way == "connect":
                    arm.connect()
                else:
                    arm.open()
                    arm.start_control()
                pid = arm._proc.pid
                main, count = policies(pid)
                assert main == os.SCHED_FIFO and arm.worker_realtime == "SCHED_FIFO 20"
                seen[way] = count
                arm.stop()
                assert policies(pid)[0] == os.SCHED_OTHER      # the stop lowered the waiting thread
            finally:
                arm.disconnect()
        assert seen["connect"] == seen["open+start_control"], seen
        # the control interface's threads are among the raised ones, not only the relay thread
        assert seen["connect"][(os.SCHED_FIFO, 20)] >= 2, seen
