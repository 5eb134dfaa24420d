"""The virtual controller takes a register write that comes with a new program in time.

ur_rtde's ``stopScript()`` writes the stop-script command (255) to the command register and
clears it; ``reuploadScript()`` then sends the control script on another socket at once. A
real controller compiles the program before it runs, so the clear is in place by then. The
virtual one used to start the script the moment its last line was read, and about one run in
fifty the clear was taken in after that: the new script met the stale 255 and ended at once
("Received stop script!"; the CI flake of
tests/test_vurc_nohang.py::test_every_dashboard_method_answers, 2 of 100 in a loop of
pause/play/stop/stopScript/reuploadScript against the real ur_rtde client).

Here the server runs in-process and the worst case is forced on every run: the script is
taken in, a controller cycle passes, and only then does the clear arrive.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time

from test_vurc_program import MINI

from urbop.sim.vurc.controller import PLAYING, ControlProgram, VurcOptions
from urbop.sim.vurc.launcher import free_host
from urbop.sim.vurc.rtdeclient import RtdeProbe
from urbop.sim.vurc.server import PROGRAM_START_S, DashboardConn, ScriptConn, Server

REG = "input_int_register_24"      # the command register of the MINI script (offset 24)


def wait_for(pred, timeout=3.0, what=""):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.001)
    raise AssertionError(f"timed out waiting for {what}")


@contextlib.contextmanager
def serving(wrapper):
    """An in-process server on a free loopback address, its selector wrapped by ``wrapper``,
    its loop in a thread; yields (host, server, wrapper)."""
    host = free_host(fault_port=30100)
    server = Server(VurcOptions(host=host))
    w = wrapper(server)
    loop = threading.Thread(target=server.serve_forever, daemon=True)
    loop.start()
    try:
        yield host, server, w
    finally:
        server.running = False
        loop.join(5.0)


class HoldAfterScript:
    """Wraps the server loop's selector: once the script's socket has been read and a
    controller cycle has run since, the loop waits until the test says go."""

    def __init__(self, server: Server) -> None:
        self.server = server
        self.select = server.sel.select
        self.script_read_at_cycle: int | None = None
        self.held = threading.Event()
        self.go = threading.Event()
        server.sel.select = self

    def __call__(self, timeout=None):
        seen = self.script_read_at_cycle
        if seen is not None and not self.go.is_set() and self.server.ctrl.cycles > seen:
            self.held.set()
            self.go.wait(5.0)
        events = self.select(timeout)
        if seen is None and any(isinstance(key.data, ScriptConn) for key, _ in events):
            self.script_read_at_cycle = self.server.ctrl.cycles
        return events


def test_a_register_cleared_right_after_the_script_was_sent_is_in_place_when_it_starts():
    with serving(HoldAfterScript) as (host, server, hold):
        ctrl = server.ctrl
        with RtdeProbe(host) as rtde, socket.create_connection((host, 30003), timeout=3.0) as script:
            assert rtde.negotiate()
            setup = rtde.setup_inputs([REG])
            assert setup.recipe_id > 0, setup
            assert rtde.start()
            rtde.send_inputs(setup.recipe_id, ["INT32"], [255])      # the stop-script command
            wait_for(lambda: ctrl.in_int[24] == 255, what="the stop-script command to arrive")
            sent = time.monotonic()
            script.sendall(MINI.encode())                            # the new script ...
            wait_for(hold.held.is_set, what="the server to take the script in and run a cycle")
            rtde.send_inputs(setup.recipe_id, ["INT32"], [0])        # ... and then the clear
            hold.go.set()
            wait_for(lambda: ctrl.programs, what="the script to start")
            started = time.monotonic()
            time.sleep(0.05)                                          # 25 controller cycles
            log = [text for _, text in ctrl.log]
            assert "Received stop script!" not in log, log[-6:]
            assert isinstance(ctrl.program, ControlProgram) and ctrl.runtime_state == PLAYING, log[-6:]
            assert ctrl.in_int[24] == 0
            assert started - sent >= PROGRAM_START_S


def test_a_stop_while_a_program_is_starting_stops_it_too():
    """ur_rtde re-uploads its script by itself after a lost link; urbop then stops the program
    through a fresh dashboard connection. A stop that comes while the script is still starting
    must leave nothing running afterwards (it once left the script PLAYING)."""
    with serving(HoldAfterScript) as (host, server, hold):
        ctrl = server.ctrl
        with socket.create_connection((host, 29999), timeout=3.0) as dash, \
                socket.create_connection((host, 30003), timeout=3.0) as script:
            f = dash.makefile("rwb")
            f.readline()                                            # the welcome line
            script.sendall(MINI.encode())
            wait_for(hold.held.is_set, what="the server to take the script in and run a cycle")
            assert ctrl.program is None and ctrl.starting           # taken in, not started yet
            f.write(b"stop\n")
            f.flush()
            hold.go.set()
            assert f.readline().decode().strip() == "Stopped"
            time.sleep(2 * PROGRAM_START_S)
            assert ctrl.program is None and not ctrl.starting and ctrl.runtime_state != PLAYING
            assert any("not started: stopped from the dashboard" in text for _, text in ctrl.log)


def accepted(server: Server, kind: str) -> bool:
    """The server loop has accepted a connection of ``kind`` (its set of connections changes
    under the loop thread; a read that met a change just says not yet)."""
    try:
        return any(c.kind == kind for c in list(server.conns))
    except RuntimeError:
        return False


class HoldThenDashboardFirst:
    """Wraps the server loop's selector: held while ``hold`` is set (the client's messages pile
    up); then the dashboard's events come first, the worst order for a stop."""

    def __init__(self, server: Server) -> None:
        self.select = server.sel.select
        self.hold = threading.Event()
        self.held = threading.Event()
        self.go = threading.Event()
        server.sel.select = self

    def __call__(self, timeout=None):
        if self.hold.is_set() and not self.go.is_set():
            self.held.set()
            self.go.wait(5.0)
        events = self.select(timeout)
        return sorted(events, key=lambda e: not isinstance(e[0].data, DashboardConn))


def test_a_stop_read_with_a_script_sent_before_it_stops_that_script():
    """A client that sent a program and died, then urbop's "stop" on a fresh dashboard
    connection: both waiting in one wake-up, the program must not start after the stop."""
    with serving(HoldThenDashboardFirst) as (host, server, order):
        ctrl = server.ctrl
        with socket.create_connection((host, 29999), timeout=3.0) as dash, \
                socket.create_connection((host, 30003), timeout=3.0) as script:
            f = dash.makefile("rwb")
            f.readline()                                            # the welcome line
            # the script's connection accepted first: in one wake-up with a connection still
            # to accept, the stop would come before the program's socket is even known (the
            # CI failure of this test once), which is not the case this test is about
            wait_for(lambda: accepted(server, "script"), what="the script connection to be accepted")
            order.hold.set()
            wait_for(order.held.is_set, what="the server loop to hold")
            script.sendall(MINI.encode())                           # the program, then the stop
            f.write(b"stop\n")
            f.flush()
            order.go.set()
            assert f.readline().decode().strip() == "Stopped"
            time.sleep(2 * PROGRAM_START_S)
            assert ctrl.program is None and ctrl.runtime_state != PLAYING, [t for _, t in ctrl.log][-4:]
