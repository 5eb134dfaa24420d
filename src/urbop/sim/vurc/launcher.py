"""Start a virtual controller as a separate process, wait until it accepts connections, stop it.

The ur_rtde client holds the GIL while it connects, so the server can never live in the
client's process: :class:`VurcProcess` runs ``python -m urbop vurc`` with the same
interpreter and the same ``urbop`` package as the caller, and never leaks it (SIGTERM, then
SIGKILL; also at interpreter exit).

    with VurcProcess(host="127.0.0.2", polyscope="5.11.1") as vurc:
        rtde_c = rtde_control.RTDEControlInterface(vurc.host)
        vurc.faults.protective_stop()
"""

from __future__ import annotations

import atexit
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
import weakref
from pathlib import Path
from typing import Sequence

import urbop
from urbop.errors import RobotError
from urbop.sim.vurc.faults import FaultClient
from urbop.sim.vurc.server import DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORTS, check_loopback

_LIVE: "weakref.WeakSet[VurcProcess]" = weakref.WeakSet()


def _stop_all_at_exit() -> None:
    for p in list(_LIVE):
        p.stop()


atexit.register(_stop_all_at_exit)


# The SCHED_FIFO priority the twin's controller asks for in `run --sim` and `sweep --sim`
# (where permitted): a real controller runs on its own real-time machine, never starved by the
# client's load. Above urbop's own streamer and ur_rtde worker threads ([robot] rt_priority 20):
# ur_rtde busy-waits for the control script's handshake, and a twin at 10 once took in no input
# for 0.5 s in a full suite (two runs side by side; its watchdog stopped the program). The twin
# sleeps between its 2 ms cycles, so it costs the code under test a fraction of a core.
TWIN_RT_PRIORITY = 30


def fifo_permitted() -> bool:
    """Whether this user may run a server under SCHED_FIFO (``rt_priority``: root or
    CAP_SYS_NICE), asked of a short-lived child so the caller keeps its own scheduling."""
    code = "import os\nos.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))\n"
    try:
        return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def ports_free(host: str, fault_port: int = 30100) -> bool:
    """Whether every port a virtual controller needs can be bound on ``host`` now."""
    socks = []
    try:
        for port in (RTDE_PORT, DASHBOARD_PORT, *SCRIPT_PORTS, fault_port):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            socks.append(s)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def free_host(fault_port: int = 30100, exclude: Sequence[str] = ()) -> str:
    """A loopback address 127.0.x.y (x in 1..250) whose controller ports are all free.

    Starts at a pseudo-random place so that parallel test runs on one machine rarely try
    the same address (127.0.0.x is left to people starting servers by hand)."""
    start = random.Random(os.getpid() ^ time.monotonic_ns()).randrange(250 * 250)
    for k in range(250 * 250):
        n = (start + k) % (250 * 250)
        host = f"127.0.{1 + n // 250}.{2 + n % 250}"
        if host not in exclude and ports_free(host, fault_port):
            return host
    raise RobotError("no loopback address with free controller ports (29999, 30001-30004)")


class VurcProcess:
    """A virtual controller process: ``start()``/``stop()`` or a ``with`` block.

    ``host="auto"`` picks a free loopback address (see :func:`free_host`). Keyword options
    map to ``urbop vurc`` flags: ``home_deg``, ``fault_port``, ``serial``, ``power_off``,
    ``local_control``, ``pstop_unlock_delay_s``, ``tcp_speed_limit_mps``, ``boundary_mm``, ``nice``,
    ``rt_priority``; ``rt_if_permitted`` runs it at normal priority where SCHED_FIFO is not
    permitted (``scheduling`` then says what it got).
    """

    def __init__(self, host: str = "auto", polyscope: str = "5.11.1", *, home_deg: Sequence[float] | None = None,
                 fault_port: int = 30100, serial: str | None = None, power_off: bool = False,
                 local_control: bool = False, pstop_unlock_delay_s: float | None = None,
                 tcp_speed_limit_mps: float | None = None, boundary_mm: Sequence[float] | None = None,
                 nice: int = 0, rt_priority: int = 0, rt_if_permitted: bool = False,
                 startup_timeout_s: float = 20.0) -> None:
        if host != "auto":
            host = check_loopback(host)
        self.requested_host = host
        self.host = host
        self.polyscope = polyscope
        self.fault_port = fault_port
        self.startup_timeout_s = startup_timeout_s
        args = ["--polyscope", polyscope, "--fault-port", str(fault_port), "--quiet", "--exit-with-parent"]
        if home_deg is not None:
            args += ["--home-deg", ",".join(f"{v:g}" for v in home_deg)]
        if serial is not None:
            args += ["--serial", serial]
        if power_off:
            args.append("--power-off")
        if local_control:
            args.append("--local-control")
        if pstop_unlock_delay_s is not None:
            args += ["--pstop-unlock-delay", f"{pstop_unlock_delay_s:g}"]
        if tcp_speed_limit_mps is not None:
            args += ["--tcp-speed-limit", f"{tcp_speed_limit_mps:g}"]
        if boundary_mm is not None:
            args += ["--boundary-mm", ",".join(f"{v:g}" for v in boundary_mm)]
        if nice:
            args += ["--nice", str(int(nice))]
        if rt_priority:
            args += ["--rt-priority", str(int(rt_priority))]
            if rt_if_permitted:
                args.append("--rt-if-permitted")
        self.scheduling = ""            # what the child got, from its hello once it serves
        self._args = args
        self.proc: subprocess.Popen | None = None
        self._stderr = None
        self._faults: FaultClient | None = None

    # -- life cycle -----------------------------------------------------------------------
    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def start(self) -> "VurcProcess":
        if self.proc is not None:
            raise RobotError("this virtual controller is already started")
        tries = 5 if self.requested_host == "auto" else 1
        tried: list[str] = []
        for attempt in range(tries):
            host = free_host(self.fault_port, tried) if self.requested_host == "auto" else self.requested_host
            tried.append(host)
            try:
                self._spawn(host)
                return self
            except _AddressInUse:
                if attempt == tries - 1:
                    raise RobotError(f"virtual controller could not bind its ports on {', '.join(tried)}: "
                                     f"address already in use") from None
        return self

    def _spawn(self, host: str) -> None:
        env = dict(os.environ)
        package_parent = str(Path(urbop.__file__).resolve().parent.parent)
        env["PYTHONPATH"] = package_parent + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._stderr = tempfile.TemporaryFile(mode="w+b")
        cmd = [sys.executable, "-m", "urbop", "vurc", "--host", host, *self._args]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self._stderr, env=env,
                                     # Its own session: a Ctrl-C at the terminal reaches the run,
                                     # which must still stop the arm through this controller.
                                     start_new_session=True)
        self.host = host
        _LIVE.add(self)
        deadline = time.monotonic() + self.startup_timeout_s
        while True:
            code = self.proc.poll()
            if code is not None:
                err = self._read_stderr()
                self._reap()
                if "address already in use" in err:
                    raise _AddressInUse(err)
                last = err.strip().splitlines()[-1] if err.strip() else "(no output)"
                raise RobotError(f"virtual controller on {host} exited with code {code} before accepting "
                                 f"connections: {last}")
            if self._accepting(host):
                return
            if time.monotonic() > deadline:
                err = self._read_stderr()
                self.stop()
                raise RobotError(f"virtual controller on {host} did not accept connections within "
                                 f"{self.startup_timeout_s:g} s" + (f": {err.strip()[-300:]}" if err.strip() else ""))
            time.sleep(0.02)

    def _accepting(self, host: str) -> bool:
        """Whether *our* child serves the ports (another server on the address does not count)."""
        try:
            with socket.create_connection((host, RTDE_PORT), timeout=0.5):
                pass
            with FaultClient(host, self.fault_port, timeout_s=2.0) as f:
                hello = f.request("hello")
            self.scheduling = str(hello.get("scheduling", ""))
            return hello["pid"] == self.proc.pid
        except (OSError, RobotError):
            return False

    def _read_stderr(self) -> str:
        if self._stderr is None:
            return ""
        self._stderr.seek(0)
        return self._stderr.read().decode("utf-8", "replace")

    @property
    def stderr(self) -> str:
        """What the process wrote to stderr so far."""
        return self._read_stderr()

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, wait, then SIGKILL; returns the exit code (None if it was never started)."""
        if self._faults is not None:
            self._faults.close()
            self._faults = None
        if self.proc is None:
            return None
        proc = self.proc
        if proc.poll() is None:
            try:
                os.kill(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout_s)
        code = proc.returncode
        self._reap()
        return code

    def _reap(self) -> None:
        _LIVE.discard(self)
        self.proc = None
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    def __enter__(self) -> "VurcProcess":
        if self.proc is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- the fault side channel -----------------------------------------------------------
    @property
    def faults(self) -> FaultClient:
        """A connected client for the fault side channel (opened on first use)."""
        if self._faults is None or self._faults.closed:
            self._faults = FaultClient(self.host, self.fault_port)
        return self._faults


class _AddressInUse(Exception):
    pass
