"""The in-process twin of the ur_rtde arm (:class:`urbop.robot.arm.URRtdeArm`), for fast unit
tests of the streamer and the live loop: no sockets, no ur_rtde.

It keeps the same contract as the real path (``tests/test_vurc_arm_contract.py`` runs one set of
tests against both): commands return the monotonic time they went out; a refused command
raises :class:`RobotError` naming the cause (protective stop, program stopped by the watchdog
or by ``stop()``); with the connection lost ``state()`` reports ``connected=False`` and
commands raise :class:`ConnectionLostError` (the real path raises nothing else, though ur_rtde
may still accept a command); after ``abandon()`` or ``disconnect()`` every call raises
ConnectionLostError.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from urbop.errors import ConnectionLostError, RobotError
from urbop.robot.arm import ROBOT_MODE_RUNNING, RUNTIME_PLAYING, SAFETY_NORMAL, SAFETY_REDUCED, ArmState
from urbop.robot.rotation import matrix_to_rotvec, rotvec_to_matrix

RUNTIME_STOPPED = 1
# The virtual controller's default safety boundary for the TCP (base frame, m) and a reach
# from the shoulder (0.152 m above the base) that covers the UR3e's 0.5 m plus a short tool:
# an approximation of "reachable" for a twin without kinematics.
BOUNDARY_MIN_M = (-0.6, -0.6, 0.0)
BOUNDARY_MAX_M = (0.6, 0.6, 0.8)
SHOULDER_M = (0.0, 0.0, 0.152)
REACH_M = 0.65


@dataclass
class SimArm:
    """An in-process twin of :class:`URRtdeArm`: servo commands move the TCP linearly to the
    target over ``time_s`` (in real time), move commands at ``speed_mps``. Faults are set
    directly (``safety_mode``, ``robot_mode``, ``connected``, ``remote_control``,
    ``fail_after_commands``: the connection is lost at that command)."""
    home_pose: np.ndarray
    robot_mode: int = ROBOT_MODE_RUNNING
    safety_mode: int = SAFETY_NORMAL
    connected: bool = True
    fail_after_commands: int | None = None
    watchdog_hz: float = 0.0             # as URRtdeArm: 0 = no watchdog
    remote_control: bool = True
    commands: list[tuple[float, str, np.ndarray]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.home_pose = np.asarray(self.home_pose, dtype=np.float64)
        self._lock = threading.Lock()
        self._from = self.home_pose.copy()
        self._to = self.home_pose.copy()
        self._t0 = time.monotonic()
        self._dur = 0.0
        self.stopped = False              # the control program does not run (stop(), watchdog)
        self.kicks = 0
        self._watchdog_on = False
        self._last_kick = time.monotonic()
        self._gone = ""                   # why every call fails ("" while usable)

    def connect(self) -> None:
        return None

    def _pose_at(self, t: float) -> np.ndarray:
        if self._dur <= 0:
            return self._to.copy()
        f = min(1.0, max(0.0, (t - self._t0) / self._dur))
        # Position linearly, orientation along the shortest rotation (rotation vectors near
        # pi have two spellings; interpolating their components would swing the tool around).
        r0 = rotvec_to_matrix(self._from[3:])
        rel = matrix_to_rotvec(r0.T @ rotvec_to_matrix(self._to[3:]))
        out = np.empty(6)
        out[:3] = self._from[:3] + (self._to[:3] - self._from[:3]) * f
        out[3:] = matrix_to_rotvec(r0 @ rotvec_to_matrix(rel * f))
        return out

    def _check_reachable(self) -> None:
        if self._gone:
            raise ConnectionLostError(f"lost the connection to the robot controller ({self._gone})")

    def _watchdog(self, now: float) -> None:
        """The robot's watchdog: the program stops when the kicks stop for 1 / watchdog_hz s."""
        if self._watchdog_on and not self.stopped and now - self._last_kick > 1.0 / self.watchdog_hz:
            self._halt(now)

    def _halt(self, now: float) -> None:
        self._from = self._to = self._pose_at(now)
        self._dur = 0.0
        self.stopped = True

    def _snapshot(self, now: float) -> ArmState:
        return ArmState(now, self._pose_at(now), np.zeros(6), self.robot_mode, self.safety_mode,
                        RUNTIME_PLAYING if not self.stopped else RUNTIME_STOPPED, now, self.connected)

    def state(self) -> ArmState:
        with self._lock:
            self._check_reachable()
            now = time.monotonic()
            self._watchdog(now)
            return self._snapshot(now)

    def preflight(self) -> list[str]:
        """Problems that forbid moving (empty if none), as URRtdeArm.preflight."""
        problem = self.state().problem()
        problems = [problem] if problem else []
        if not self.remote_control:
            problems.append("the robot is in local control: switch it to remote control on the pendant")
        return problems

    def _command(self, kind: str, pose: np.ndarray, duration: float) -> float:
        with self._lock:
            self._check_reachable()
            if not self.connected:
                raise ConnectionLostError("lost the connection to the robot controller")
            if self.fail_after_commands is not None and len(self.commands) >= self.fail_after_commands:
                self.connected = False
                raise ConnectionLostError("lost the connection to the robot controller")
            now = time.monotonic()
            self._watchdog(now)
            if self.safety_mode not in (SAFETY_NORMAL, SAFETY_REDUCED) or self.robot_mode != ROBOT_MODE_RUNNING:
                self._halt(now)           # a protective stop halts the arm and its program
                # the cause as the real path names it (its modes only: no pose needed)
                raise RobotError(ArmState(now, self._to, self._to, self.robot_mode, self.safety_mode,
                                          RUNTIME_STOPPED, now, self.connected).problem())
            if self.stopped:
                raise RobotError(f"the robot refused {kind}: its control program is not running "
                                 "(stopped by the watchdog, a fault, or from the pendant)")
            self.commands.append((now, kind, np.array(pose, dtype=np.float64)))
            self._from = self._pose_at(now)
            self._to = np.array(pose, dtype=np.float64)
            self._t0 = now
            self._dur = duration
            return now

    def servo(self, pose: np.ndarray, time_s: float, lookahead_s: float, gain: float) -> float:
        return self._command("servoL", pose, time_s)

    def move(self, pose: np.ndarray, speed_mps: float, accel_mps2: float) -> float:
        with self._lock:
            dist = float(np.linalg.norm(np.asarray(pose)[:3] - self._pose_at(time.monotonic())[:3]))
        return self._command("moveL", pose, max(dist / max(speed_mps, 1e-6), 0.05))

    def start_watchdog(self) -> None:
        if self.watchdog_hz > 0:
            with self._lock:
                self._check_reachable()
                self._watchdog_on = True
                self._last_kick = time.monotonic()

    def kick_watchdog(self) -> None:
        self.kicks += 1
        self._last_kick = time.monotonic()

    def is_pose_within_safety_limits(self, pose: np.ndarray) -> bool:
        self._check_reachable()
        p = np.asarray(pose, dtype=np.float64)[:3]
        inside = all(lo <= v <= hi for lo, v, hi in zip(BOUNDARY_MIN_M, p, BOUNDARY_MAX_M))
        return bool(inside and np.linalg.norm(p - np.asarray(SHOULDER_M)) <= REACH_M)

    def stop(self) -> None:
        """Stop motion and the program; safe to call more than once. Raises ConnectionLostError
        when the arm cannot be reached (as URRtdeArm)."""
        with self._lock:
            if self._gone and self._gone != "disconnected":
                raise ConnectionLostError(f"lost the connection to the robot controller ({self._gone})")
            if self._gone:
                return
            if not self.connected:
                raise ConnectionLostError("lost the connection to the robot controller (the stop did not reach the arm)")
            self._halt(time.monotonic())

    def disconnect(self) -> None:
        with self._lock:
            self.connected = False
            self._gone = self._gone or "disconnected"

    def abandon(self, why: str = "") -> None:
        """As a real arm whose link died: nothing more is sent; the robot-side watchdog stops it."""
        with self._lock:
            self._halt(time.monotonic())
            self.connected = False
            self._gone = self._gone if self._gone and self._gone != "disconnected" else (
                why or "abandoned after a lost connection")
