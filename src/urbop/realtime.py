"""Real-time scheduling for the threads that talk to the arm (kept free of heavy imports: the
ur_rtde worker process uses it too)."""

from __future__ import annotations

import os

NORMAL_SCHEDULING = (getattr(os, "SCHED_OTHER", 0), 0)    # for restore_scheduling: lower a thread to normal


def request_fifo(priority: int, reset_on_fork: bool = False) -> str:
    """Ask SCHED_FIFO at ``priority`` for the calling thread (Linux: pid 0 is the calling
    thread only) and say what was obtained; 0 or less asks nothing. ``reset_on_fork``: child
    processes the thread starts do not inherit it."""
    if priority <= 0:
        return "off"
    try:
        flag = getattr(os, "SCHED_RESET_ON_FORK", 0) if reset_on_fork else 0
        os.sched_setscheduler(0, os.SCHED_FIFO | flag, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (AttributeError, OSError) as exc:
        return f"not granted ({exc.__class__.__name__}: normal scheduling)"


class RaisedSection:
    """SCHED_FIFO at ``priority`` for the calling thread between :meth:`enter` and
    :meth:`leave`, and its own scheduling again outside.

    For the 30 Hz loop: the path from reading a frame to the tilt in the mailbox (the camera's
    wait and decode, detection, the controller) runs raised, so that another program on the
    machine (a browser showing the live view, say) cannot take the core from it; the rest of each
    frame (the record, the view, status lines) runs as before. Raised per section rather than for the whole run, because
    threads and processes inherit their creator's scheduling, and the record's video encoder
    thread, made at the first frame, must not run at the loop's priority. Asked once: if the OS
    refuses, the loop runs as before and ``granted`` says why."""

    def __init__(self, priority: int) -> None:
        self.priority = int(priority)
        self.saved = current_scheduling()
        self.granted = "off" if self.priority <= 0 or self.saved is None else ""
        self._raised = False

    def enter(self) -> None:
        if self.granted and not self.granted.startswith("SCHED_FIFO"):
            return                      # off, or refused once
        self.granted = request_fifo(self.priority, reset_on_fork=True)
        self._raised = self.granted.startswith("SCHED_FIFO")

    def leave(self) -> None:
        if self._raised:
            self._raised = False
            restore_scheduling(self.saved)


def current_scheduling() -> tuple[int, int] | None:
    """The calling thread's (policy, priority), to give back with :func:`restore_scheduling`;
    None where the OS has no such calls."""
    try:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        return None


def restore_scheduling(saved: tuple[int, int] | None) -> None:
    """Give the calling thread back what :func:`current_scheduling` saw (lowering is always
    permitted)."""
    if saved is None:
        return
    try:
        os.sched_setscheduler(0, saved[0], os.sched_param(saved[1]))
    except (AttributeError, OSError):
        pass
