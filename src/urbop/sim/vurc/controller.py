"""The virtual UR3e controller's state and logic, free of sockets.

:class:`VirtualController` holds what a real e-Series controller holds: robot mode, safety
mode, the running program and its runtime state, the RTDE input and output registers, the
I/O, and the arm (:mod:`urbop.sim.vurc.arm`). The server (:mod:`urbop.sim.vurc.server`)
calls :meth:`VirtualController.cycle` every 2 ms, feeds it RTDE input packages, programs
from the script ports and dashboard commands, and reads the outputs back.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from urbop.sim.vurc import kinematics as kin
from urbop.sim.vurc import protocol as P
from urbop.sim.vurc.arm import CYCLE_S, ArmLimits, ArmModel, SpeedJ
from urbop.sim.vurc.program import (ControlProgram, ForeignProgram, ProgramRecord, ScriptError,
                                    parse_control_script)

# robot_mode (RTDE) and the dashboard's names for them
NO_CONTROLLER, DISCONNECTED, CONFIRM_SAFETY, BOOTING, POWER_OFF, POWER_ON, IDLE, BACKDRIVE, RUNNING = range(-1, 8)
ROBOT_MODE_NAMES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
                    4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING"}
# safety_mode (RTDE) and the dashboard's names
NORMAL, REDUCED, PROTECTIVE_STOP, RECOVERY, SAFEGUARD_STOP = 1, 2, 3, 4, 5
SYSTEM_EMERGENCY_STOP, ROBOT_EMERGENCY_STOP, VIOLATION, FAULT = 6, 7, 8, 9
SAFETY_MODE_NAMES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                     6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
# runtime_state
STOPPING, STOPPED, PLAYING, PAUSING, PAUSED, RESUMING = range(6)
RUNTIME_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
# joint_mode values
JOINT_RUNNING, JOINT_IDLE, JOINT_POWER_OFF = 253, 255, 239

HOME_DEG = (0.0, -90.0, 90.0, -90.0, -90.0, 0.0)

# Build number and build date of real PolyScope releases the emulation was checked against.
# A version not listed gets a build number and date in the same format (clients parse the
# number; none of them looks the build up), see :func:`release_build`.
KNOWN_RELEASES: dict[tuple[int, int, int], tuple[int, str]] = {(5, 11, 1): (108318, "Mar 22 2021")}
_MONTHS = ("Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec")


def release_build(major: int, minor: int, bugfix: int) -> tuple[int, str]:
    """(build number, build date as "Mon D YYYY") reported for PolyScope major.minor.bugfix.

    Known releases answer as the real ones; any other version gets a synthetic but plausible
    pair that grows with the version (builds of five or six digits, about two minor
    releases a year), never build 0, which no released controller reports."""
    if (major, minor, bugfix) in KNOWN_RELEASES:
        return KNOWN_RELEASES[(major, minor, bugfix)]
    # anchored on 5.11.1 (build 108318, March 2021): 900 builds and six months a minor release
    build = max(10000, 108318 + 900 * (minor - 11) + 90 * (bugfix - 1))
    month = max(0, 2021 * 12 + 2 + 6 * (minor - 11) + 2 * (bugfix - 1) - 2018 * 12) + 2018 * 12
    return build, f"{_MONTHS[month % 12]} {1 + (7 * minor + bugfix) % 28} {month // 12}"


@dataclass(frozen=True)
class VurcOptions:
    """How a virtual controller is set up (the ``urbop vurc`` flags)."""
    host: str = "127.0.0.1"
    polyscope: tuple[int, int, int, int] = (5, 11, 1, 108318)
    home_q: tuple[float, ...] = tuple(math.radians(d) for d in HOME_DEG)
    serial: str = "20235500001"
    fault_port: int = 30100
    powered: bool = True                  # start RUNNING (False: POWER_OFF, as after boot)
    remote_control: bool = True
    pstop_unlock_delay_s: float = 5.0     # the real controller refuses an unlock within 5 s
    power_on_s: float = 0.3               # POWER_OFF -> IDLE after "power on"
    brake_release_s: float = 0.3          # IDLE -> RUNNING after "brake release"
    limits: ArmLimits = field(default_factory=ArmLimits)

    @property
    def version_text(self) -> str:
        return ".".join(str(v) for v in self.polyscope)

    @property
    def release_date(self) -> str:
        """Build date of the reported version ("Mar 22 2021"), as the dashboard shows it."""
        return release_build(*self.polyscope[:3])[1]


class VirtualController:
    """Everything the controller knows; advanced by :meth:`cycle` every 2 ms."""

    def __init__(self, options: VurcOptions = VurcOptions()) -> None:
        self.options = options
        self.version = options.polyscope
        self.arm = ArmModel(options.home_q, options.limits)
        self.dt = CYCLE_S
        self.cycles = 0
        self.now = 0.0                      # monotonic wall time of the current cycle (server's clock)
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.in_bits = 0                    # input bit registers 0..127 as one integer
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.out_bits = 0
        self.digital_out = 0                # standard (bits 0-7), configurable (8-15), tool (16-17)
        self.analog_out = [0.0, 0.0]
        self.payload_kg = 0.0
        self.payload_cog_m = [0.0, 0.0, 0.0]
        self.gravity = [0.0, 0.0, -9.82]
        self.force_mode_damping = 0.025
        self.force_mode_gain_scaling = 0.5
        self.q_history: deque[list[float]] = deque([list(options.home_q)], maxlen=500)   # actual q per cycle
        self.robot_mode = RUNNING if options.powered else POWER_OFF
        self.safety_mode = NORMAL
        self.remote_control = options.remote_control
        self.program: ControlProgram | ForeignProgram | None = None
        self.runtime_state = STOPPED
        self.loaded_program = "<unnamed>"
        self.secondary_note = ""
        self.pstop_at: float | None = None
        self.pending_mode: tuple[float, int] | None = None      # (time, robot mode to reach)
        self.watchdog: tuple[str, float, str, float] | None = None  # (register, period, action, since)
        self.input_updated: dict[str, float] = {}
        self.owners: dict[str, int] = {}    # input variable -> RTDE connection id that owns it
        self.latency_s = 0.0
        self.delayed: deque[tuple[float, list[tuple[str, Any]]]] = deque()
        self.programs: list[ProgramRecord] = []
        # programs received but not started yet (compiling): (due time, kind, name, text, port)
        self.starting: list[tuple[float, str, str, str, int]] = []
        self.last_spec = None               # ScriptSpec of the last control script received
        self.log: deque[tuple[float, str]] = deque(maxlen=400)
        # Every motion command a control program received (a rehearsal checks each against the
        # envelope): (controller time s, command label, pose or joint target, the 6 registers after).
        self.motion_log: deque[tuple[float, str, tuple[float, ...], tuple[float, ...]]] = deque(maxlen=200_000)
        self.text_out: list[tuple[str, int]] = []     # RTDE text messages to broadcast
        self.counters: dict[str, float] = {
            "cycles": 0, "packets_streamed": 0, "inputs_received": 0, "commands": 0,
            "programs_received": 0, "dashboard_commands": 0, "protective_stops": 0,
            "max_data_gap_s": 0.0, "overruns": 0, "max_cycle_lateness_s": 0.0,
            # stream timing: packages sent more than one cycle after their grid time, and
            # packages never sent because a newer one was due by then (UR's RTDE guide: a
            # controller short of time skips output packages and sends the most recent)
            "late_packages": 0, "skipped_packages": 0, "oversized_inputs": 0,
        }

    # -- time -----------------------------------------------------------------------------
    @property
    def timestamp(self) -> float:
        """Seconds since the controller started (the RTDE ``timestamp``), a whole number of cycles."""
        return self.cycles * self.dt

    def log_text(self, text: str, level: int = P.LEVEL_INFO, rtde: bool = False) -> None:
        self.log.append((round(self.timestamp, 3), text))
        if rtde:
            self.text_out.append((text, level))

    # -- one controller cycle -------------------------------------------------------------
    def cycle(self, now: float) -> None:
        self.now = now
        self.cycles += 1
        self.counters["cycles"] = self.cycles
        while self.delayed and self.delayed[0][0] <= now:
            self._apply_inputs(self.delayed.popleft()[1])
        if self.pending_mode is not None and now >= self.pending_mode[0]:
            self.robot_mode = self.pending_mode[1]
            self.pending_mode = None
        self._check_watchdog(now)
        prog = self.program
        if prog is not None and self.runtime_state == PLAYING:
            try:
                prog.cycle()
            except ScriptError as exc:
                self.program_finished(prog, f"runtime error: {exc}", error=True)
        if self.robot_mode == RUNNING and self.safety_mode == NORMAL:
            violation = self.arm.step()
            if violation is not None:
                self.protective_stop(violation)
        else:
            self.arm.halt()
        self.q_history.append(self.arm.actual_q)

    # -- inputs ---------------------------------------------------------------------------
    def claim_inputs(self, conn_id: int, names: Sequence[str]) -> list[str | None]:
        """Types for an input recipe: the type, ``NOT_FOUND``, or ``IN_USE`` (another
        connection's register). Claims the found ones for ``conn_id`` when none is in use."""
        types: list[str | None] = []
        for n in names:
            typ = P.known(n, P.INPUT_TYPES, self.version)
            if typ is None:
                types.append("NOT_FOUND")
            elif self.owners.get(n, conn_id) != conn_id:
                types.append("IN_USE")
            else:
                types.append(typ)
        if all(t not in ("NOT_FOUND", "IN_USE") for t in types):
            for n in names:
                self.owners[n] = conn_id
        return types

    def release_inputs(self, conn_id: int) -> None:
        for n in [n for n, c in self.owners.items() if c == conn_id]:
            del self.owners[n]

    def receive_inputs(self, values: list[tuple[str, Any]], now: float) -> None:
        """An RTDE input data package (after the optional injected latency)."""
        self.counters["inputs_received"] += 1
        if self.latency_s > 0.0 or self.delayed:
            self.delayed.append((now + self.latency_s, values))
        else:
            self._apply_inputs(values, now)

    def _apply_inputs(self, values: list[tuple[str, Any]], arrived: float = -math.inf) -> None:
        # An input counts as updated when it arrived, not at the last cycle before it was read:
        # a twin woken late (starved of CPU) reads what came meanwhile, then runs the missed
        # cycles, and a register the client kept updating must not look stale to the watchdog
        # in them (a real controller is never starved). A CI at load saw "not updated for
        # 0.500 s" twice; whether the twin or the client had starved, its log did not say (the
        # twin now says when it woke late).
        now = max(self.now, arrived)
        io: dict[str, Any] = {}
        for name, v in values:
            self.input_updated[name] = now
            if name.startswith("input_int_register_"):
                self.in_int[int(name[19:])] = v
            elif name.startswith("input_double_register_"):
                self.in_double[int(name[22:])] = v
            elif name.startswith("input_bit_register"):
                self._set_input_bits(name, v)
            else:
                io[name] = v      # I/O fields act together (a mask and its value)
        if io:
            self._apply_io(io)

    def _set_input_bits(self, name: str, v: Any) -> None:
        if name == "input_bit_registers0_to_31":
            self.in_bits = (self.in_bits & ~0xFFFFFFFF) | int(v)
        elif name == "input_bit_registers32_to_63":
            self.in_bits = (self.in_bits & ~(0xFFFFFFFF << 32)) | (int(v) << 32)
        else:
            i = int(name.rsplit("_", 1)[1])
            self.in_bits = (self.in_bits | (1 << i)) if v else (self.in_bits & ~(1 << i))

    def _apply_io(self, f: dict[str, Any]) -> None:
        for prefix, shift in (("standard_digital_output", 0), ("configurable_digital_output", 8),
                              ("tool_digital_output", 16)):
            if f"{prefix}_mask" in f and prefix in f:
                mask, val = f[f"{prefix}_mask"] << shift, f[prefix] << shift
                self.digital_out = (self.digital_out & ~mask) | (val & mask)
        if f.get("speed_slider_mask") == 1 and "speed_slider_fraction" in f:
            frac = float(f["speed_slider_fraction"])
            self.arm.time_scale = min(1.0, max(0.0, frac))
        if "standard_analog_output_mask" in f:
            m = f["standard_analog_output_mask"]
            for i in range(2):
                key = f"standard_analog_output_{i}"
                if m & (1 << i) and key in f:
                    self.analog_out[i] = float(f[key])

    def set_digital_out(self, n: int, value: bool) -> None:
        if not 0 <= n < 8:
            raise ValueError(n)
        self.digital_out = (self.digital_out | (1 << n)) if value else (self.digital_out & ~(1 << n))

    # -- programs -------------------------------------------------------------------------
    def queue_program(self, due: float, kind: str, name: str, text: str, port: int) -> None:
        """A program that starts at ``due`` (the server's clock) unless a stop comes first."""
        self.starting.append((due, kind, name, text, port))

    def program_due(self, now: float) -> bool:
        return bool(self.starting) and self.starting[0][0] <= now

    def start_queued_program(self) -> ProgramRecord:
        _, kind, name, text, port = self.starting.pop(0)
        return self.receive_program(kind, name, text, port)

    def _cancel_starting(self, why: str) -> bool:
        """A stop also stops the programs still starting (a stop that came while ur_rtde's
        re-uploaded script was compiling left it PLAYING afterwards)."""
        for _, kind, name, _, _ in self.starting:
            if kind != "secondary":
                self.log_text(f"Program {name} not started: {why}")
        had = bool(self.starting)
        self.starting = [p for p in self.starting if p[1] == "secondary"]
        return had

    def receive_program(self, kind: str, name: str, text: str, port: int) -> ProgramRecord:
        """A complete program (``def``/``sec`` block or one bare statement) from a script port."""
        self.counters["programs_received"] += 1
        first = text.strip().splitlines()[0] if text.strip() else ""
        spec = parse_control_script(text) if kind == "program" else None
        if spec is not None:
            self.last_spec = spec
        rec = ProgramRecord(kind="rtde_control" if spec else kind, name=name, port=port, chars=len(text),
                            emulated=spec is not None, received_cycle=self.cycles, first_line=first[:120])
        self.programs.append(rec)
        if len(self.programs) > 100:
            del self.programs[0]
        if kind == "secondary":
            # runs alongside the primary program; it may not move the arm
            body = _block_body(text)
            ForeignProgram(name, body, self, rec).cycle_all()
            rec.notes.append("secondary program run to completion")
            return rec
        if self.robot_mode != RUNNING or self.safety_mode != NORMAL:
            why = (f"robot mode {ROBOT_MODE_NAMES[self.robot_mode]}" if self.robot_mode != RUNNING
                   else f"safety mode {SAFETY_MODE_NAMES[self.safety_mode]}")
            rec.notes.append(f"not started: {why}")
            self.log_text(f"Program {name} not started: {why}")
            return rec
        if self.program is not None:
            self._end_program(self.program)
        if spec is not None:
            prog: ControlProgram | ForeignProgram = ControlProgram(spec, self)
            unsupported = sorted(prog.unsupported.items())
            if unsupported:
                rec.notes.append("commands not emulated: " + ", ".join(f"{n} {l}" for n, l in unsupported))
        else:
            body = _block_body(text) if kind == "program" else [text]
            prog = ForeignProgram(name, body, self, rec)
        self.program = prog
        self.loaded_program = name
        self.runtime_state = PLAYING
        self.log_text(f"Program {name} started")
        prog.start()
        return rec

    def _end_program(self, prog) -> None:
        prog.stop()
        if self.program is prog:
            self.program = None
        self.runtime_state = STOPPED
        self.watchdog = None
        arm = self.arm
        if arm.motion is not None or any(abs(v) > 1e-9 for v in arm.target_qd):
            # stopping a program stops the arm (stopj-like deceleration)
            arm.start(SpeedJ(arm, [0.0] * 6, 10.0, stop=True))

    def program_finished(self, prog, why: str, error: bool = False) -> None:
        if self.program is not prog:
            return
        self._end_program(prog)
        self.log_text(f"Program {getattr(prog, 'name', '?')} stopped: {why}",
                      P.LEVEL_ERROR if error else P.LEVEL_INFO, rtde=error)

    def stop_program(self, why: str) -> bool:
        cancelled = self._cancel_starting(why)
        if self.program is None:
            return cancelled
        self.program_finished(self.program, why)
        return True

    def set_watchdog(self, register: str, min_frequency: float, action: str) -> None:
        if not (min_frequency > 0 and math.isfinite(min_frequency)):
            raise ScriptError(f"rtde_set_watchdog: frequency must be positive, got {min_frequency}")
        self.watchdog = (register, 1.0 / min_frequency, action, self.now)

    def _check_watchdog(self, now: float) -> None:
        wd = self.watchdog
        if wd is None or self.program is None or self.runtime_state != PLAYING:
            return
        register, period, action, since = wd
        last = max(self.input_updated.get(register, since), since)
        if now - last > period and action != "ignore":
            self.watchdog = None
            msg = (f"RTDE input watchdog: {register} not updated for {now - last:.3f} s "
                   f"(minimum {1.0 / period:g} Hz)")
            if action == "pause":
                self.pause(msg)
            else:
                self.program_finished(self.program, msg, error=True)

    def pause(self, why: str) -> bool:
        if self.program is None or self.runtime_state != PLAYING:
            return False
        self.runtime_state = PAUSED
        arm = self.arm
        if arm.motion is not None or any(abs(v) > 1e-9 for v in arm.target_qd):
            arm.start(SpeedJ(arm, [0.0] * 6, 10.0, stop=True))
        self.log_text(f"Program {self.program.name} paused: {why}")
        return True

    def play(self) -> bool:
        if self.program is not None and self.runtime_state == PAUSED and self.robot_mode == RUNNING \
                and self.safety_mode == NORMAL:
            self.runtime_state = PLAYING
            return True
        return False

    # -- safety ---------------------------------------------------------------------------
    def protective_stop(self, reason: str) -> None:
        if self.safety_mode != NORMAL:
            return
        self.counters["protective_stops"] += 1
        self.safety_mode = PROTECTIVE_STOP
        self.pstop_at = self.now
        self.arm.halt()
        self.log_text(f"Protective stop: {reason}", P.LEVEL_ERROR, rtde=True)
        self._cancel_starting("protective stop")
        if self.program is not None:
            self.program_finished(self.program, "protective stop")

    def emergency_stop(self) -> None:
        self.safety_mode = ROBOT_EMERGENCY_STOP
        self.arm.halt()
        self.log_text("Emergency stop pressed", P.LEVEL_ERROR, rtde=True)
        self._cancel_starting("emergency stop")
        if self.program is not None:
            self.program_finished(self.program, "emergency stop")
        self.robot_mode = POWER_OFF
        self.pending_mode = None

    def release_emergency_stop(self) -> bool:
        if self.safety_mode not in (ROBOT_EMERGENCY_STOP, SYSTEM_EMERGENCY_STOP):
            return False
        self.safety_mode = NORMAL
        self.log_text("Emergency stop released")
        return True

    def unlock_protective_stop(self) -> tuple[bool, str]:
        if self.safety_mode != PROTECTIVE_STOP:
            return True, "Protective stop releasing"
        held = self.now - (self.pstop_at or 0.0)
        if held < self.options.pstop_unlock_delay_s:
            return False, ("Cannot unlock protective stop until 5s after occurrence. "
                           "Always inspect cause of protective stop before unlocking")
        self.safety_mode = NORMAL
        self.pstop_at = None
        self.log_text("Protective stop released")
        return True, "Protective stop releasing"

    def pose_within_safety_limits(self, pose: Sequence[float]) -> bool:
        """URScript ``is_within_safety_limits(pose)``: inside the boundary and reachable."""
        if not self.arm.limits.pose_inside(pose):
            return False
        return kin.ik(pose, self.arm.target_q, self.arm.tcp) is not None

    # -- power ----------------------------------------------------------------------------
    def power_on(self) -> None:
        if self.robot_mode in (POWER_OFF, BOOTING) and self.safety_mode not in (ROBOT_EMERGENCY_STOP,
                                                                                 SYSTEM_EMERGENCY_STOP):
            self.robot_mode = BOOTING
            self.pending_mode = (self.now + self.options.power_on_s, IDLE)

    def power_off(self) -> None:
        self._cancel_starting("power off")
        if self.program is not None:
            self.program_finished(self.program, "power off")
        self.arm.halt()
        self.robot_mode = POWER_OFF
        self.pending_mode = None

    def brake_release(self) -> None:
        if self.robot_mode == IDLE and self.safety_mode == NORMAL:
            self.robot_mode = POWER_ON
            self.pending_mode = (self.now + self.options.brake_release_s, RUNNING)

    # -- derived outputs ------------------------------------------------------------------
    @property
    def robot_status_bits(self) -> int:
        bits = 1 if self.robot_mode >= POWER_ON else 0
        if self.runtime_state == PLAYING:
            bits |= 2
        return bits

    @property
    def safety_status_bits(self) -> int:
        m = self.safety_mode
        bits = {NORMAL: 1, REDUCED: 2, PROTECTIVE_STOP: 4, RECOVERY: 8, SAFEGUARD_STOP: 16,
                SYSTEM_EMERGENCY_STOP: 32 | 128, ROBOT_EMERGENCY_STOP: 64 | 128, VIOLATION: 256,
                FAULT: 512}.get(m, 0)
        if m in (PROTECTIVE_STOP, SYSTEM_EMERGENCY_STOP, ROBOT_EMERGENCY_STOP, SAFEGUARD_STOP):
            bits |= 1024          # stopped due to safety
        return bits

    @property
    def joint_mode(self) -> list[int]:
        if self.robot_mode == RUNNING:
            return [JOINT_RUNNING] * 6
        if self.robot_mode in (IDLE, POWER_ON, BOOTING):
            return [JOINT_IDLE] * 6
        return [JOINT_POWER_OFF] * 6

    def state(self) -> dict:
        """A snapshot for the fault channel (SI units, radians)."""
        arm = self.arm
        prog = self.program
        return {
            "timestamp": self.timestamp, "robot_mode": self.robot_mode,
            "robot_mode_name": ROBOT_MODE_NAMES[self.robot_mode], "safety_mode": self.safety_mode,
            "safety_mode_name": SAFETY_MODE_NAMES[self.safety_mode], "runtime_state": self.runtime_state,
            "runtime_state_name": RUNTIME_NAMES[self.runtime_state],
            "program": getattr(prog, "name", None), "emulated": isinstance(prog, ControlProgram),
            "actual_q": list(arm.actual_q), "target_q": list(arm.target_q), "actual_qd": list(arm.actual_qd),
            "actual_TCP_pose": list(arm.actual_pose), "target_TCP_pose": list(arm.target_pose),
            "actual_TCP_speed": list(arm.actual_tcp_speed), "tcp_offset": list(arm.tcp),
            "motion": None if arm.motion is None else arm.motion.name, "steady": arm.is_steady(),
            "watchdog": None if self.watchdog is None else {"register": self.watchdog[0],
                                                              "min_frequency_hz": 1.0 / self.watchdog[1]},
            "latency_s": self.latency_s, "speed_slider": arm.time_scale,
            "digital_out": self.digital_out, "payload_kg": self.payload_kg,
            "out_int": list(self.out_int[:8]), "in_int": list(self.in_int[:8]),
            "stream": {k: self.counters[k] for k in ("overruns", "late_packages", "skipped_packages",
                                                     "max_cycle_lateness_s")},
        }

    # -- RTDE output packing --------------------------------------------------------------
    def output_getter(self, name: str) -> Callable[[], Any]:
        """A function returning the current value of output variable ``name``."""
        arm = self.arm
        simple: dict[str, Callable[[], Any]] = {
            "timestamp": lambda: self.cycles * self.dt,
            "target_q": lambda: arm.target_q, "target_qd": lambda: arm.target_qd,
            "target_qdd": lambda: arm.target_qdd, "actual_q": lambda: arm.actual_q,
            "actual_qd": lambda: arm.actual_qd, "actual_TCP_pose": lambda: arm.actual_pose,
            "actual_TCP_speed": lambda: arm.actual_tcp_speed, "target_TCP_pose": lambda: arm.target_pose,
            "target_TCP_speed": lambda: arm.target_tcp_speed, "robot_mode": lambda: self.robot_mode,
            "joint_mode": lambda: self.joint_mode, "safety_mode": lambda: self.safety_mode,
            "safety_status": lambda: self.safety_mode, "runtime_state": lambda: self.runtime_state,
            "robot_status_bits": lambda: self.robot_status_bits,
            "safety_status_bits": lambda: self.safety_status_bits,
            "speed_scaling": lambda: arm.time_scale if self.robot_mode == RUNNING else 0.0,
            "target_speed_fraction": lambda: arm.time_scale,
            "actual_digital_output_bits": lambda: self.digital_out,
            "actual_digital_input_bits": lambda: 0,
            "standard_analog_output0": lambda: self.analog_out[0],
            "standard_analog_output1": lambda: self.analog_out[1],
            "payload": lambda: self.payload_kg, "payload_cog": lambda: self.payload_cog_m,
            "tcp_offset": lambda: arm.tcp,
            "joint_temperatures": lambda: [30.0] * 6,
            "actual_main_voltage": lambda: 48.0 if self.robot_mode >= POWER_ON else 0.0,
            "actual_robot_voltage": lambda: 48.0 if self.robot_mode >= POWER_ON else 0.0,
            "actual_execution_time": lambda: 0.2,
            "actual_tool_accelerometer": lambda: [0.0, 0.0, 9.82],
            "output_bit_registers0_to_31": lambda: self.out_bits & 0xFFFFFFFF,
            "output_bit_registers32_to_63": lambda: (self.out_bits >> 32) & 0xFFFFFFFF,
            "input_bit_registers0_to_31": lambda: self.in_bits & 0xFFFFFFFF,
            "input_bit_registers32_to_63": lambda: (self.in_bits >> 32) & 0xFFFFFFFF,
            # the elbow joint sits at the origin of DH frame 2 (end of the upper arm)
            "elbow_position": lambda: [kin.fk_frames(arm.actual_q)[1][i][3] for i in range(3)],
        }
        if name in simple:
            return simple[name]
        m = re.fullmatch(r"(output|input)_(int|double)_register_(\d+)", name)
        if m:
            regs = {("output", "int"): self.out_int, ("output", "double"): self.out_double,
                    ("input", "int"): self.in_int, ("input", "double"): self.in_double}[(m.group(1), m.group(2))]
            i = int(m.group(3))
            return lambda: regs[i]
        m = re.fullmatch(r"(output|input)_bit_register_(\d+)", name)
        if m:
            i = int(m.group(2))
            if m.group(1) == "output":
                return lambda: bool((self.out_bits >> i) & 1)
            return lambda: bool((self.in_bits >> i) & 1)
        # Everything else (currents, forces, voltages of the tool, Euromap, ...) is not
        # modelled: a constant zero of the variable's type.
        fmt, n = P.TYPE_FORMATS[P.OUTPUT_TYPES[name]]
        zero: Any = 0.0 if "d" in fmt else (False if fmt == "?" else 0)
        value: Any = zero if n == 1 else [zero] * n
        return lambda: value


def _block_body(text: str) -> list[str]:
    """The statements inside a ``def``/``sec`` block (first line and final ``end`` dropped)."""
    lines = [l for l in text.splitlines() if l.strip()]
    if lines and re.match(r"\s*(def|sec)\s", lines[0]):
        lines = lines[1:]
    if lines and lines[-1].strip() == "end":
        lines = lines[:-1]
    return lines
