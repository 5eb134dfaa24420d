"""The arm behind one small interface: the ur_rtde implementation that live runs use, and an
in-process twin for fast unit tests of the streamer (:class:`urbop.sim.arm.SimArm`).

:class:`URRtdeArm` is what ``urbop run`` uses, always (against a real UR3e, or the virtual
controller of the simulated twin over loopback). It imports ur_rtde lazily, so everything else
runs without it; the client itself runs in a worker process (see :mod:`urbop.robot.rtde_worker`).

UR codes used here (from the RTDE guide): robot mode 7 = RUNNING; safety mode 1 = NORMAL,
2 = REDUCED, 3 = PROTECTIVE_STOP, 5 = SAFEGUARD_STOP, 6/7 = SYSTEM/ROBOT_EMERGENCY_STOP,
8 = VIOLATION, 9 = FAULT; runtime state 2 = PLAYING.
"""

from __future__ import annotations

import ipaddress
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Protocol

import numpy as np

from urbop.errors import ConfigError, ConnectionLostError, RobotError

ROBOT_MODE_RUNNING = 7
SAFETY_NORMAL, SAFETY_REDUCED, SAFETY_PROTECTIVE_STOP = 1, 2, 3
SAFETY_SAFEGUARD_STOP = 5
EMERGENCY_SAFETY_MODES = (6, 7)
RUNTIME_PLAYING = 2

ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}


@dataclass(frozen=True)
class ArmState:
    t_s: float                      # monotonic time of the reading (this computer's clock)
    tcp_pose: np.ndarray            # (6,) actual TCP pose, base frame
    q_rad: np.ndarray               # (6,) actual joint positions
    robot_mode: int
    safety_mode: int
    runtime_state: int
    controller_time_s: float = math.nan   # the controller's own timestamp
    connected: bool = True

    @property
    def protective_stop(self) -> bool:
        return self.safety_mode in (SAFETY_PROTECTIVE_STOP, SAFETY_SAFEGUARD_STOP)

    @property
    def emergency_stop(self) -> bool:
        return self.safety_mode in EMERGENCY_SAFETY_MODES

    @property
    def ok_to_move(self) -> bool:
        return (self.connected and self.robot_mode == ROBOT_MODE_RUNNING
                and self.safety_mode in (SAFETY_NORMAL, SAFETY_REDUCED))

    def problem(self) -> str:
        """What stops the arm moving, and what to do, or '' if nothing."""
        if not self.connected:
            return "lost the connection to the robot controller"
        if self.emergency_stop:
            return (f"emergency stop ({SAFETY_MODES.get(self.safety_mode, self.safety_mode)}): release the "
                    "e-stop button, then on the pendant power on and release the brakes")
        if self.protective_stop:
            return (f"protective stop ({SAFETY_MODES.get(self.safety_mode, self.safety_mode)}): find the cause, "
                    "then unlock it on the pendant or with the dashboard command 'unlock protective stop'")
        if self.safety_mode not in (SAFETY_NORMAL, SAFETY_REDUCED):
            return f"safety mode {SAFETY_MODES.get(self.safety_mode, self.safety_mode)}: resolve it on the pendant"
        if self.robot_mode != ROBOT_MODE_RUNNING:
            return (f"robot mode {ROBOT_MODES.get(self.robot_mode, self.robot_mode)}, not RUNNING: "
                    "power on and release the brakes on the pendant (or dashboard 'power on', 'brake release')")
        return ""


class Arm(Protocol):
    """What the streamer and the live loop need from an arm, whole: :class:`URRtdeArm` and its
    twin :class:`urbop.sim.arm.SimArm` implement all of it (``tests/test_vurc_arm_contract.py``).

    Errors: a command the robot refuses raises RobotError naming the cause; with the controller
    unreachable ``state()`` reports ``connected=False`` and a command raises ConnectionLostError,
    never another RobotError (ur_rtde may also still accept it); after ``abandon()`` or
    ``disconnect()`` every call raises ConnectionLostError."""

    def connect(self) -> None: ...

    def state(self) -> ArmState: ...

    def preflight(self) -> list[str]: ...        # problems that forbid moving, [] if none

    def start_watchdog(self) -> None: ...        # from now on the program stops unless kicked

    # servo and move return the monotonic time the command went out (None: just now).
    def servo(self, pose: np.ndarray, time_s: float, lookahead_s: float, gain: float) -> float | None: ...

    def move(self, pose: np.ndarray, speed_mps: float, accel_mps2: float) -> float | None: ...

    def kick_watchdog(self) -> None: ...

    def is_pose_within_safety_limits(self, pose: np.ndarray) -> bool: ...

    def stop(self) -> None: ...

    def abandon(self, why: str = "") -> None: ...   # unreachable: send nothing more, let its watchdog stop it

    def disconnect(self) -> None: ...


def check_robot_address(host: str) -> str:
    """A robot address must be an IPv4/IPv6 address or a resolvable host name."""
    try:
        ipaddress.ip_address(host)
        return host
    except ValueError:
        pass
    if not host or any(c.isspace() for c in host):
        raise ConfigError(f"robot address {host!r} is not an IP address or host name")
    try:
        return socket.gethostbyname(host)
    except OSError:
        raise ConfigError(f"robot address {host!r} does not resolve (expected an IP address such as 192.168.1.10)") from None


# Words in ur_rtde's (and its dashboard client's) RuntimeError messages that mean the link is
# gone rather than a command refused: "Timeout connecting to UR dashboard server",
# "open: Already open" (a reconnect racing another), "read: End of file", "Broken pipe".
_LINK_WORDS = ("timeout", "connect", "already open", "end of file", "eof", "broken pipe", "reset by peer",
               "closed", "not connected", "bad file descriptor",
               "operation canceled", "operation aborted")   # boost.asio: the socket was closed under the call


def client_error(op: str, message: str) -> RobotError:
    """What ur_rtde raised for ``op``, as urbop's own error (one line, with ur_rtde's words):
    a ConnectionLostError when the words say the link is gone, else a RobotError."""
    text = " ".join(str(message).split()) or "no message"
    if any(w in text.lower() for w in _LINK_WORDS):
        return ConnectionLostError(f"lost the connection to the robot controller (ur_rtde {op}: {text})")
    return RobotError(f"the robot controller failed {op} (ur_rtde: {text})")


def dashboard_stop(host: str, port: int = 29999, within_s: float = 5.0, step_timeout_s: float = 1.0) -> tuple[bool, str]:
    """Stop the robot program through a fresh dashboard connection, retrying until the
    controller answers or ``within_s`` has passed; then ask ``programState`` to say what is true.

    A plain socket, not ur_rtde's DashboardClient: this runs after ur_rtde failed, and the
    dashboard protocol is one text line each way. Returns (program stopped?, what happened)."""
    end = time.monotonic() + within_s
    last = "no answer"
    tries = 0
    while True:
        tries += 1
        try:
            with socket.create_connection((host, port), timeout=step_timeout_s) as sock:
                sock.settimeout(step_timeout_s)
                f = sock.makefile("rwb")
                f.readline()                                  # the welcome line
                f.write(b"stop\n")
                f.flush()
                answer = f.readline().decode(errors="replace").strip()
                f.write(b"programState\n")
                f.flush()
                state = f.readline().decode(errors="replace").strip()
            if not state:
                raise OSError("the dashboard closed the connection")
            word = state.split()[0].upper()
            if word == "STOPPED":
                return True, (f"sent 'stop' on a fresh dashboard connection ({answer!r}); "
                              f"program state {word or '?'}")
            last = f"'stop' answered {answer!r} but the program state is {state!r}"
        except OSError as exc:
            last = exc.strerror or str(exc) or exc.__class__.__name__
        if time.monotonic() >= end:
            return False, (f"could not stop the robot program through the dashboard within {within_s:g} s "
                           f"({tries} tries; last: {last}): it may still be running, stop it on the pendant")
        time.sleep(0.2)


def probe_port(host: str, port: int, timeout_s: float) -> None:
    """Fail fast, with a clear line, when nothing listens: ur_rtde's own errors are less clear."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        reason = exc.strerror or exc.__class__.__name__
        raise RobotError(f"cannot reach the robot controller at {host}:{port} ({reason}); "
                         "check the address, the cable and that the robot is on") from None


class URRtdeArm:
    """A UR e-Series arm through ur_rtde 1.6.5 (RTDEControlInterface, RTDEReceiveInterface,
    DashboardClient). ``control=False`` connects read-only (no program is uploaded): that is
    what ``--dry-run`` uses.

    The ur_rtde objects live in a process of their own (:mod:`urbop.robot.rtde_worker`): the
    client can crash on a lost connection, and that must end in a clear "lost the connection"
    here, with the run's outputs written, not in a dead process. Calls are serialised (one
    request, one reply); any thread may call. ``log_path`` takes what ur_rtde prints itself."""

    def __init__(self, host: str, frequency_hz: float = 500.0, control: bool = True,
                 watchdog_hz: float = 0.0, connect_timeout_s: float = 5.0, rt_priority: int = 0,
                 log_path: str | os.PathLike | None = None, call_timeout_s: float = 1.0) -> None:
        self.host = check_robot_address(host)
        self.frequency_hz = frequency_hz
        self.control_enabled = control
        self.watchdog_hz = watchdog_hz
        self.connect_timeout_s = connect_timeout_s
        self.rt_priority = rt_priority
        self.log_path = log_path
        self.call_timeout_s = call_timeout_s
        self.commands_sent = 0
        self._last_safety: ArmState | None = None   # the last state read, if it showed a safety stop
        self.worker_realtime = ""
        self._proc: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._dead = ""             # why the worker is gone ("" while it serves)
        self._rpc_lock = threading.Lock()
        self._watchdog_on = False
        self._kick_pending = False
        # When each kick went to the worker and how long its request took: after a watchdog
        # stop this tells whose stall it was (our side not kicking, or the client not answering).
        self._last_kick_s = math.nan
        self.kick_gap_max_s = 0.0          # the longest time between two kicks handed to the worker
        self.kick_call_max_s = 0.0         # the longest round trip of a request carrying a kick
        self.program_stopped: bool | None = None   # after a lost connection: did the dashboard stop it?
        self.program_report = ""                  # what that stop did, for the final message
        self.reconnects = 0                       # ur_rtde's own reconnects seen (watchdog set again each time)
        self._control_started = False

    @classmethod
    def from_config(cls, host: str, cfg, *, control: bool = True,
                    log_path: str | os.PathLike | None = None) -> "URRtdeArm":
        """The arm as ``urbop run`` makes it from a config: its rate, watchdog, connect timeout
        and the client's real-time priority (tests and experiments make it here too, so what
        they run is what a user runs)."""
        r = cfg.robot
        return cls(host, r.rtde_frequency_hz, control=control, watchdog_hz=r.watchdog_hz,
                   connect_timeout_s=r.connect_timeout_s, rt_priority=r.rt_priority, log_path=log_path)

    # -- the worker process -------------------------------------------------------------------
    def _spawn(self) -> None:
        import urbop

        parent, child = socket.socketpair()
        env = dict(os.environ)
        src = str(Path(urbop.__file__).resolve().parents[1])
        env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        log = open(self.log_path, "ab") if self.log_path is not None else None
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "urbop.robot.rtde_worker", str(child.fileno())],
                                          pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL,
                                          stdout=log, stderr=log, env=env, close_fds=True)
        finally:
            child.close()
            if log is not None:
                log.close()
        self._conn = Connection(parent.detach())
        self._dead = ""

    def _gone(self) -> str:
        """Why the worker stopped answering, for the error line."""
        code = None
        if self._proc is not None:
            try:
                code = self._proc.wait(0.5)    # its socket closes a moment before it can be reaped
            except subprocess.TimeoutExpired:
                code = None
        if code is not None and code < 0:
            try:
                return f"its ur_rtde client crashed ({signal.Signals(-code).name})"
            except ValueError:
                return f"its ur_rtde client crashed (signal {-code})"
        return "its ur_rtde client ended" if code is not None else "its ur_rtde client stopped answering"

    def _kill(self, why: str) -> None:
        self._dead = why
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()   # no destructors on a half-dead connection: the robot's watchdog stops it
        if self._proc is not None:
            try:
                self._proc.wait(2.0)
            except subprocess.TimeoutExpired:
                pass
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def _call(self, op: str, *args, timeout_s: float | None = None):
        """One request to the worker. A dead or silent worker is a lost connection."""
        with self._rpc_lock:
            if self._conn is None:
                raise ConnectionLostError(f"lost the connection to the robot controller ({self._dead or 'not connected'})")
            timeout = self.call_timeout_s if timeout_s is None else timeout_s
            try:
                kick, self._kick_pending = self._kick_pending, False
                t_send = time.monotonic()
                if kick:
                    self._note_kick(t_send)
                self._conn.send((op, args, kick))
                if not self._conn.poll(timeout):
                    self._kill(f"it did not answer {op} within {timeout:g} s")
                    raise ConnectionLostError(f"lost the connection to the robot controller ({self._dead})")
                reply = self._conn.recv()
                if kick:
                    self.kick_call_max_s = max(self.kick_call_max_s, time.monotonic() - t_send)
            except (EOFError, OSError):
                self._kill(self._dead or self._gone())
                raise ConnectionLostError(f"lost the connection to the robot controller ({self._dead})") from None
        if reply[0] == "ok":
            return reply[1]
        raise client_error(op, reply[2])    # what ur_rtde raised, as it said it, as one urbop line

    # -- connection ---------------------------------------------------------------------------
    def connect(self) -> None:
        """Connect: dashboard and RTDE receive, then (unless read-only) the control interface,
        which uploads ur_rtde's control program. ``open()`` + ``start_control()`` do the same in
        two steps, with a pre-flight between them."""
        self.open()
        if self.control_enabled:
            self.start_control()

    def open(self) -> None:
        """The read-only part of connecting (dashboard, RTDE receive): nothing is uploaded."""
        self._connect_step("connect", self.host, float(self.frequency_hz), False,
                           float(self.connect_timeout_s), int(self.rt_priority), spawn=True)

    def start_control(self) -> None:
        """Start the control interface (uploads ur_rtde's control program) after :meth:`open`."""
        if self.control_enabled:
            self._control_started = True     # from here on, disconnect goes through ur_rtde
            self._connect_step("start_control", spawn=False)

    def survey(self) -> dict:
        """What the pre-flight needs, read through the dashboard and RTDE receive only
        (:mod:`urbop.robot.preflight`)."""
        return self._call("survey")

    def _connect_step(self, op: str, *args, spawn: bool) -> None:
        if spawn:
            probe_port(self.host, 29999, self.connect_timeout_s)
            probe_port(self.host, 30004, self.connect_timeout_s)
            self._spawn()
        try:
            value = self._call(op, *args, timeout_s=4 * self.connect_timeout_s + 15.0)
            if op == "connect":
                self.worker_realtime = value
        except RuntimeError as exc:
            self.disconnect()
            if isinstance(exc, ConnectionLostError):
                raise RobotError(f"connecting to the robot at {self.host} failed: {exc}") from None
            if "No module named" in str(exc):
                raise RobotError(f"ur_rtde is not installed ({exc}); pip install ur-rtde==1.6.5") from None
            raise RobotError(f"connecting to the robot at {self.host} failed: {exc}") from None

    def preflight(self) -> list[str]:
        """Problems that forbid moving (empty if none): modes, remote control, program."""
        problems = []
        st = self.state()
        if st.problem():
            problems.append(st.problem())
        if self.host not in ("127.0.0.1", "localhost", "::1"):
            try:
                if not self._call("remote_control"):
                    problems.append("the robot is in local control: switch it to remote control on the pendant")
            except ConnectionLostError:
                raise
            except RuntimeError as exc:
                problems.append(f"the dashboard does not answer 'is in remote control' ({exc})")
        return problems

    # -- reading ------------------------------------------------------------------------------
    def state(self) -> ArmState:
        if self._conn is None and not self._dead:
            raise RobotError("not connected")
        connected, tcp, q, robot_mode, safety_mode, runtime_state, stamp, self.reconnects = self._call("state")
        st = ArmState(t_s=time.monotonic(), tcp_pose=np.array(tcp, dtype=np.float64),
                      q_rad=np.array(q, dtype=np.float64), robot_mode=robot_mode, safety_mode=safety_mode,
                      runtime_state=runtime_state, controller_time_s=stamp, connected=connected)
        self._last_safety = st if (st.protective_stop or st.emergency_stop) else None
        return st

    # -- commanding ---------------------------------------------------------------------------
    def _check_control(self) -> None:
        if not self.control_enabled:
            raise RobotError("this arm was connected read-only (dry run): nothing may be commanded")
        # The arm last said it is in a protective or emergency stop: no motion command goes out
        # until a fresh state says otherwise. ur_rtde's control interface reads the program's
        # state on a connection of its own, which can be a few cycles behind the state read here
        # (a loaded machine: servoL accepted after the stop had been read).
        if self._last_safety is not None:
            raise RobotError(self._last_safety.problem())

    def _refused(self, command: str) -> RobotError:
        """Why a command was refused, as specific as the robot's state allows (the state stream
        can show the cause a few cycles after the program stopped: look for up to 0.2 s)."""
        end = time.monotonic() + 0.2
        problem = ""
        while time.monotonic() < end:
            try:
                problem = self.state().problem()
            except RobotError:
                problem = ""
            if problem:
                break
            time.sleep(0.01)
        if problem:
            return ConnectionLostError(problem) if "connection" in problem else RobotError(problem)
        if self._client_reconnected():
            # ur_rtde reconnects by itself after a lost link and then stops the control program
            # it finds running ("A script was running on the controller, killing it!"): the
            # program is not running because the connection was lost.
            return ConnectionLostError(f"lost the connection to the robot controller (ur_rtde reconnected by "
                                       f"itself and stopped the running control program; {command} refused)")
        kicks = ""
        if self._watchdog_on and math.isfinite(self._last_kick_s):
            # The gap still open counts: the streamer sends a tick's command before its kick.
            gap = max(self.kick_gap_max_s, time.monotonic() - self._last_kick_s)
            kicks = (f"; our longest gap between watchdog kicks was {gap:.3f} s, the longest "
                     f"request carrying one {self.kick_call_max_s:.3f} s")
        return RobotError(f"the robot refused {command}: its control program is not running "
                          f"(stopped by the watchdog, a fault, or from the pendant{kicks})")

    def _client_reconnected(self) -> bool:
        """Whether ur_rtde said it lost and re-made its connection (its own words, in the
        log its worker process writes)."""
        if self.log_path is None:
            return False
        try:
            with open(self.log_path, "rb") as fh:
                text = fh.read().decode("utf-8", "replace").lower()
        except OSError:
            return False
        return "reconnecting" in text

    def servo(self, pose: np.ndarray, time_s: float, lookahead_s: float, gain: float) -> float:
        """servoL; returns the monotonic time the command was handed to ur_rtde."""
        self._check_control()
        ok, t_sent = self._call("servo", [float(v) for v in pose], float(time_s), float(lookahead_s), float(gain))
        if not ok:
            raise self._refused("servoL")
        self.commands_sent += 1
        return t_sent

    def move(self, pose: np.ndarray, speed_mps: float, accel_mps2: float) -> float:
        """moveL, asynchronous; returns the monotonic time the command was handed to ur_rtde."""
        self._check_control()
        ok, t_sent = self._call("move", [float(v) for v in pose], float(speed_mps), float(accel_mps2), True)
        if not ok:
            raise self._refused("moveL")
        self.commands_sent += 1
        return t_sent

    def start_watchdog(self) -> None:
        """Arm the RTDE watchdog: from now on the control program stops unless kicked at least
        ``watchdog_hz`` times a second (the streamer kicks on every tick)."""
        if self.control_enabled and self.watchdog_hz > 0:
            if not self._call("set_watchdog", float(self.watchdog_hz)):
                raise RobotError("the robot refused setWatchdog")
            self._watchdog_on = True

    def _note_kick(self, now: float) -> None:
        if math.isfinite(self._last_kick_s) and now - self._last_kick_s > self.kick_gap_max_s:
            self.kick_gap_max_s = now - self._last_kick_s
        self._last_kick_s = now

    def kick_report(self) -> dict:
        """How the watchdog was kicked (for the run's summary, and a watchdog stop's message)."""
        return {"watchdog_hz": self.watchdog_hz if self._watchdog_on else 0.0,
                "longest_gap_s": round(self.kick_gap_max_s, 4),
                "longest_request_s": round(self.kick_call_max_s, 4)}

    def kick_watchdog(self) -> None:
        """Kick the RTDE watchdog. The kick rides along with the next request (the streamer reads
        the arm right after kicking, every tick), so it costs no round trip of its own."""
        if self._watchdog_on:
            self._kick_pending = True

    def is_pose_within_safety_limits(self, pose: np.ndarray) -> bool:
        if not self.control_enabled:
            return True   # dry run: nothing will be sent
        # Before the run, not on the streamer's clock: a loaded controller may take a while.
        return bool(self._call("within_limits", [float(v) for v in pose], timeout_s=5.0))

    def stop(self) -> None:
        """Stop motion and the control program. Safe to call more than once, and after errors.
        Raises ConnectionLostError if the stop could not reach the arm (the worker died or did
        not answer within 3 s): then the robot's watchdog is what stops the program."""
        if not self.control_enabled:
            return
        if self._conn is None:
            if self._dead and self._dead != "disconnected":
                self.stop_program()
                raise ConnectionLostError(f"lost the connection to the robot controller ({self._dead})")
            return
        try:
            self._call("stop", timeout_s=3.0)      # within the streamer's 5 s to stop
        except ConnectionLostError:
            self.stop_program()
            raise
        # ur_rtde may have reconnected on its own and uploaded its script again, and stopScript
        # may have gone to the old link: the program must be seen stopped, else the dashboard stops it.
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            try:
                if self.state().runtime_state != RUNTIME_PLAYING:
                    return
            except RobotError:
                break
            time.sleep(0.05)
        self.stop_program()

    def abandon(self, why: str = "") -> None:
        """The controller is unreachable: send nothing more. The worker is killed without
        touching its interfaces (ur_rtde keeps reconnecting after a lost connection, and
        stopping or disconnecting it meanwhile can crash); the robot's watchdog stops the program."""
        why = self._dead or why or "abandoned after a lost connection"
        self._dead = why
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()          # a call in flight on another thread now sees the end and returns
        if self._rpc_lock.acquire(timeout=3.0):
            try:
                self._kill(why)
            finally:
                self._rpc_lock.release()
        self.stop_program()

    def stop_program(self, within_s: float = 5.0) -> bool | None:
        """After a lost connection: make sure no robot program is left running (ur_rtde may have
        reconnected and uploaded its script again, without our watchdog, before we let go of
        it). The worker is gone by now, so nothing re-uploads it. Idempotent; read-only arms
        upload nothing and need no stop (None)."""
        if not self.control_enabled:
            return None
        if self.program_stopped is None:
            self.program_stopped, self.program_report = dashboard_stop(self.host, within_s=within_s)
        return self.program_stopped

    def disconnect(self) -> None:
        """Disconnect everything and end the worker. Safe to call more than once."""
        if self._conn is not None and not self._control_started:
            # Read-only (pre-flight, dry run): no program to stop, nothing to hand back; closing
            # the sockets is the whole disconnect, without ur_rtde's fixed sleeps (about 1 s).
            with self._rpc_lock:
                self._kill("disconnected")
            return
        if self._conn is not None:
            try:
                self._call("disconnect", timeout_s=10.0)
            except RuntimeError:
                pass
        with self._rpc_lock:
            if self._proc is not None and self._proc.poll() is None:
                try:
                    self._proc.wait(3.0)
                except subprocess.TimeoutExpired:
                    pass
            self._kill(self._dead or "disconnected")
