"""Programs the virtual controller runs: ur_rtde's control script, emulated natively, and
anything else, accepted and reported.

The control script ur_rtde uploads (``def rtde_control(): ...``) is a register protocol: the
client writes a command number to ``input_int_register_<off>`` and arguments to the input
double registers; the script answers through ``output_int_register_<off>`` (1 ready, 2 done)
and the output double registers. Rather than hard-code that protocol, :func:`parse_control_script`
reads it from the uploaded text: the register offset the client injected, the set of real-time
commands of the main loop, the command numbers of ``process_cmd`` and what each one does (the
label the script itself prints or comments), the stop-script number and the watchdog action.
:class:`ControlProgram` then runs the script's main loop, one pass per 2 ms cycle, with each
command implemented here against the arm model.
"""

from __future__ import annotations

import ast
import math
import operator
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Sequence

from urbop.sim.vurc import kinematics as kin
from urbop.sim.vurc.arm import JointMove, LinearMove, Motion, Servo, SpeedJ, SpeedL

if TYPE_CHECKING:
    from urbop.sim.vurc.controller import VirtualController


class ScriptError(Exception):
    """A runtime error of the running program (the program stops, as on the real controller)."""


# -- parsing the control script -----------------------------------------------------------
@dataclass(frozen=True)
class ScriptSpec:
    """What the uploaded ur_rtde control script says about its register protocol."""
    name: str
    int_offset: int
    float_offset: int
    realtime: tuple[int, ...]             # commands the main loop runs without the done handshake
    commands: dict[int, str]              # command number -> label (lower case)
    stop_script: int                      # command that ends the script
    watchdog_action: str                  # rtde_set_watchdog action ("stop", "pause", "ignore")
    loaded_message: str = ""              # the script's first textmsg of its main loop

    def summary(self) -> dict:
        return {"name": self.name, "int_offset": self.int_offset, "float_offset": self.float_offset,
                "realtime": list(self.realtime), "commands": {str(k): v for k, v in sorted(self.commands.items())},
                "stop_script": self.stop_script, "watchdog_action": self.watchdog_action,
                "loaded_message": self.loaded_message}


_DEF_RE = re.compile(r"^\s*def\s+(\w+)\s*\(\s*\)\s*:", re.M)
_OFFSET_RE = {kind: re.compile(rf"global\s+reg_offset_{kind}\s*=\s*(?:#[^\n]*\n)?\s*(\d+)")
              for kind in ("int", "float")}
_CMD_RE = re.compile(r"^\s*(?:el)?if\s+cmd\s*==\s*(\d+)\s*:\s*(?:#.*)?$")
_RT_RE = re.compile(r"^\s*if\s+((?:cmd\s*==\s*\d+\s*(?:or\s+)?)+):")


def _block_label(body: list[str]) -> str | None:
    text = "\n".join(body)
    m = re.search(r'exec_stopl_stopj\(\s*cmd\s*,\s*"(\w+)', text)
    if m:
        return m.group(1).lower()
    statements = [s for s in (b.strip() for b in body) if s]
    for s in statements:
        m = re.match(r'textmsg\("([^"]+)"\)', s)
        if m:
            return m.group(1).strip().lower()
        m = re.match(r"#\s*(\w[\w ]*)", s)
        if m:
            label = m.group(1).strip().lower()
            code = [c for c in statements if not c.startswith("#")]
            if code and all(re.fullmatch(r"dummy_op\s*=\s*1", c) for c in code):
                return f"noop:{label}"
            return label
        break
    if "get_inverse_kin(pose)" in text and re.search(r"servo_target\s*=\s*q\b", text):
        return "servol"
    return None


def parse_control_script(text: str) -> ScriptSpec | None:
    """The protocol of an uploaded ur_rtde control script, or None if ``text`` is not one."""
    m = _DEF_RE.search(text)
    if m is None or "def rtde_cmd()" not in text or "def process_cmd(cmd)" not in text:
        return None
    offsets = {}
    for kind, rx in _OFFSET_RE.items():
        om = rx.search(text)
        if om is None:
            return None
        offsets[kind] = int(om.group(1))
    lines = text.splitlines()
    # process_cmd: from its def to the matching "return cmd != N"
    try:
        start = next(i for i, l in enumerate(lines) if re.match(r"\s*def\s+process_cmd\(cmd\)\s*:", l))
    except StopIteration:
        return None
    commands: dict[int, str] = {}
    stop_script = None
    current: int | None = None
    body: list[str] = []
    end = len(lines)
    for i in range(start + 1, len(lines)):
        line = lines[i]
        rm = re.match(r"\s*return\s+cmd\s*!=\s*(\d+)", line)
        if rm:
            stop_script = int(rm.group(1))
            end = i
            break
        cm = _CMD_RE.match(line)
        if cm:
            if current is not None:
                commands[current] = _block_label(body) or f"unlabelled_{current}"
            current, body = int(cm.group(1)), []
        elif re.match(r"\s*if\s+cmd\s*!=", line):
            if current is not None:
                commands[current] = _block_label(body) or f"unlabelled_{current}"
            current = None
        elif current is not None:
            body.append(line)
    if stop_script is None:
        return None
    # main loop: the first "if cmd == a or cmd == b ..." after "cmd = rtde_cmd()"
    realtime: tuple[int, ...] = ()
    loaded = ""
    for i in range(end, len(lines)):
        if not loaded:
            tm = re.match(r'\s*textmsg\("([^"]*)"\)', lines[i])
            if tm:
                loaded = tm.group(1)
        if re.match(r"\s*cmd\s*=\s*rtde_cmd\(\)", lines[i]):
            for j in range(i + 1, min(i + 4, len(lines))):
                rm = _RT_RE.match(lines[j])
                if rm:
                    realtime = tuple(int(n) for n in re.findall(r"\d+", rm.group(1)))
                    break
            break
    wm = re.search(r'rtde_set_watchdog\("input_int_register_\d+"\s*,\s*\w+\s*,\s*"(\w+)"\)', text)
    return ScriptSpec(name=m.group(1), int_offset=offsets["int"], float_offset=offsets["float"],
                      realtime=realtime, commands=commands, stop_script=stop_script,
                      watchdog_action=wm.group(1) if wm else "stop", loaded_message=loaded)


# -- program records ----------------------------------------------------------------------
@dataclass
class ProgramRecord:
    """What arrived on a script port, for the report."""
    kind: str                 # "rtde_control", "program", "secondary", "statement"
    name: str
    port: int
    chars: int
    emulated: bool
    received_cycle: int
    first_line: str
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"kind": self.kind, "name": self.name, "port": self.port, "chars": self.chars,
                "emulated": self.emulated, "received_cycle": self.received_cycle,
                "first_line": self.first_line, "notes": list(self.notes)}


# Commands that move the arm (logged in the controller's motion log).
MOTION_LABELS = frozenset({"movej", "movej_ik", "movel", "movel_fk", "speedj", "speedl", "servoj", "servol"})


# -- the emulated control script ----------------------------------------------------------
class ControlProgram:
    """ur_rtde's control script, run natively: one main-loop pass per controller cycle."""

    def __init__(self, spec: ScriptSpec, ctrl: "VirtualController") -> None:
        self.spec = spec
        self.name = spec.name
        self.ctrl = ctrl
        self.io = spec.int_offset
        self.fo = spec.float_offset
        self.realtime = frozenset(spec.realtime)
        self.handlers: dict[int, Callable[[int], None]] = {}
        self.unsupported: dict[int, str] = {}
        for number, label in spec.commands.items():
            if number == spec.stop_script:
                continue
            h = self._handler_for(label)
            if h is None:
                self.unsupported[number] = label
            else:
                self.handlers[number] = h
        self.executing = False
        self.blocked_on: Motion | None = None     # a synchronous motion of the main thread
        self.move_thread: Motion | None = None
        self.stop_thread: Motion | None = None
        self.stop_type = 0                         # the script's global: 0 = stopj, 1 = stopl
        self.servo: Servo | None = None
        self.speed: Motion | None = None
        self.servo_pending: tuple | None = None
        self.async_wr_count = 0
        self.async_op_id = 0
        self.finished = False
        self._last_rt_args: tuple | None = None
        self._last_rt_regs: tuple | None = None

    # -- script helpers (names follow the script) ----------------------------------------
    def _fi(self, i: int) -> float:
        return self.ctrl.in_double[i + self.fo]

    def _ii(self, i: int) -> int:
        return self.ctrl.in_int[i + self.io]

    def _pose(self, i: int) -> list[float]:
        return [self.ctrl.in_double[i + self.fo + k] for k in range(6)]

    def _out_int(self, i: int, v: int) -> None:
        self.ctrl.out_int[i + self.io] = int(v)

    def _out_pose(self, i: int, pose: Sequence[float]) -> None:
        for k in range(6):
            self.ctrl.out_double[i + self.fo + k] = float(pose[k])

    def _write_async_progress(self, value: int) -> None:
        # bit layout of the script's write_async_progress_register()
        self.async_wr_count += 1
        if self.async_wr_count > 127:
            self.async_wr_count = 0
        if value == 0:
            self.async_op_id += 1
            if self.async_op_id > 127:
                self.async_op_id = 0
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self._out_int(2, reg)

    # -- life cycle -----------------------------------------------------------------------
    def start(self) -> None:
        if self.spec.loaded_message:
            self.ctrl.log_text(self.spec.loaded_message)
        self._write_async_progress(-1)   # reset_async_progress()
        self._out_int(0, 1)              # signal_ready()

    def stop(self) -> None:
        """The program is stopped from outside (dashboard stop, new program, safety)."""
        self.finished = True
        self.move_thread = self.stop_thread = self.blocked_on = None
        self.servo = self.speed = None

    def cycle(self) -> None:
        """One pass of the main loop (``while keep_running: ... sync()``)."""
        if self.finished:
            return
        arm = self.ctrl.arm
        if self.move_thread is not None and (self.move_thread.done or arm.motion is not self.move_thread):
            self.move_thread = None
            self._write_async_progress(-1)
        if self.stop_thread is not None and (self.stop_thread.done or arm.motion is not self.stop_thread):
            self.stop_thread = None
            self._write_async_progress(-1)
        if self.servo is not None:
            self._servo_thread()
        if self.blocked_on is not None:
            if not self.blocked_on.done and arm.motion is self.blocked_on:
                return                       # main thread still inside movel()/stopl() ...
            self.blocked_on = None
            self._out_int(0, 2)              # signal_done_with_cmd() after the blocking call
            return
        cmd = self._ii(0)
        if cmd in self.realtime:
            # a real-time command is processed every pass; it counts as received once per
            # new content of the command registers
            regs = (tuple(self.ctrl.in_int[self.io:self.io + 8]), tuple(self.ctrl.in_double[self.fo:self.fo + 18]))
            if regs != self._last_rt_regs:
                self._last_rt_regs = regs
                self.ctrl.counters["commands"] += 1
                self._log_motion(cmd)
            self._process(cmd)
            if not self.finished:
                self._out_int(0, 1)
        elif cmd == 0:
            self.executing = False
            self._last_rt_regs = None
            self._out_int(0, 1)
        else:
            if not self.executing:
                self.executing = True
                self.ctrl.counters["commands"] += 1
                self._log_motion(cmd)
                self._process(cmd)

    def _log_motion(self, cmd: int) -> None:
        label = self.spec.commands.get(cmd, "")
        if label in MOTION_LABELS:
            # tuples of floats only: the cyclic garbage collector stops tracking them, so a
            # long log (200 000 entries) does not make each full collection of this process
            # traverse it (with lists: 150 ms pauses of the 2 ms loop after some minutes at 500 Hz)
            self.ctrl.motion_log.append((round(self.ctrl.timestamp, 4), label, tuple(self._pose(0)),
                                         tuple(self._fi(6 + k) for k in range(6))))

    def _process(self, cmd: int) -> None:
        ctrl = self.ctrl
        if cmd == self.spec.stop_script:
            ctrl.log_text("Received stop script!")
            ctrl.program_finished(self, "stop script command")
            return
        h = self.handlers.get(cmd)
        if h is None:
            label = self.unsupported.get(cmd, "unknown command")
            raise ScriptError(f"command {cmd} ({label}) is not emulated by the virtual controller")
        h(cmd)
        if self.blocked_on is None and not self.finished and cmd not in self.realtime:
            self._out_int(0, 2)   # signal_done_with_cmd()

    # -- threads --------------------------------------------------------------------------
    def _servo_thread(self) -> None:
        """servo_thread: servoj(servo_target, t) in a loop; each call blocks for t, so a new
        target is taken up when the previous call's time is over."""
        s = self.servo
        if s is None or self.ctrl.arm.motion is not s:
            self.servo = None
            return
        if self.servo_pending is not None and s.ramp_t >= s.ramp_total - 1e-12:
            q, t, lh, g = self.servo_pending
            s.set_target(q, t, lh, g)

    def _stop_async_move(self) -> None:
        if self.move_thread is not None:
            if self.ctrl.arm.motion is self.move_thread:
                self.ctrl.arm.start(None)
            self.move_thread = None
            self._write_async_progress(-1)

    def _start_motion(self, motion: Motion, asynchronous: bool) -> None:
        self._stop_async_move()
        self.servo = self.speed = None
        self.ctrl.arm.start(motion)
        if asynchronous:
            self.move_thread = motion
            self._write_async_progress(0)
        else:
            self.blocked_on = motion

    def _stop_motion(self, decel: float, linear: bool) -> Motion:
        arm = self.ctrl.arm
        m: Motion = SpeedL(arm, [0.0] * 6, decel, stop=True) if linear else SpeedJ(arm, [0.0] * 6, decel, stop=True)
        arm.start(m)
        return m

    # -- command handlers -----------------------------------------------------------------
    def _handler_for(self, label: str) -> Callable[[int], None] | None:
        if label.startswith("noop:"):
            return lambda cmd: None
        table = {
            "movej": self._movej, "movej_ik": self._movej_ik, "movel": self._movel,
            "movel_fk": self._movel_fk, "speedj": self._speedj, "speedl": self._speedl,
            "servoj": self._servoj, "servol": self._servol, "speed_stop": self._speed_stop,
            "servo_stop": self._servo_stop, "stopl": self._stopl_stopj, "stopj": self._stopl_stopj,
            "set_tcp": self._set_tcp, "get_inverse_kin_default": self._ik_default,
            "get_inverse_kin_args": self._ik_args, "get_inverse_kin_has_solution_default": self._ik_has_default,
            "get_inverse_kin_has_solution_args": self._ik_has_args, "protective_stop": self._protective_stop,
            "set_watchdog": self._set_watchdog, "is_pose_within_safety_limits": self._pose_safe,
            "is_joints_within_safety_limits": self._joints_safe, "pose_trans": self._pose_trans,
            "get_tcp_offset": self._get_tcp_offset, "get_forward_kinematics_default": self._fk_default,
            "get_forward_kinematics_args": self._fk_args, "is_steady": self._is_steady,
            "get_actual_tool_flange_pose": self._flange_pose, "get_target_waypoint": self._target_waypoint,
            "get_steptime": self._steptime, "set_payload": self._set_payload,
            "set_target_payload": self._set_payload, "set_gravity": self._set_gravity,
            "zero_ftsensor": lambda cmd: None,
            "force_mode_set_damping": self._store("force_mode_damping"),
            "force_mode_set_gain_scaling": self._store("force_mode_gain_scaling"),
            "get_actual_joint_positions_history": self._q_history,
        }
        return table.get(label)

    def _store(self, attr: str) -> Callable[[int], None]:
        """A setting with no effect on the simulated motion: kept, so it reads back."""
        def handler(cmd: int) -> None:
            setattr(self.ctrl, attr, self._fi(0))
        return handler

    def _q_history(self, cmd: int) -> None:
        steps = self._ii(1)
        hist = self.ctrl.q_history
        if not 0 <= steps < len(hist):
            raise ScriptError(f"get_actual_joint_positions_history({steps}): only the last "
                              f"{len(hist)} cycles are kept")
        self._out_pose(0, hist[-1 - steps])

    def _move_args(self) -> tuple[float, float, bool]:
        return self._fi(6), self._fi(7), self._ii(1) == 1

    def _check_speed(self, v: float, a: float, what: str) -> None:
        if not (v > 0 and a > 0 and math.isfinite(v) and math.isfinite(a)):
            raise ScriptError(f"{what}: speed and acceleration must be positive (got v={v}, a={a})")

    def _ik_or_fail(self, pose: Sequence[float], what: str, qnear: Sequence[float] | None = None) -> list[float]:
        arm = self.ctrl.arm
        q = kin.ik(pose, arm.target_q if qnear is None else qnear, arm.tcp)
        if q is None:
            raise ScriptError(f"{what}: inverse kinematics failed, no solution for pose "
                              f"[{', '.join(f'{v:.4f}' for v in pose)}]")
        return q

    def _movel(self, cmd: int) -> None:
        pose = self._pose(0)
        v, a, asynchronous = self._move_args()
        self._check_speed(v, a, "movel")
        self._ik_or_fail(pose, "movel")
        arm = self.ctrl.arm
        self._start_motion(LinearMove(arm.target_pose, pose, v, a), asynchronous)

    def _movel_fk(self, cmd: int) -> None:
        q = self._pose(0)
        v, a, asynchronous = self._move_args()
        self._check_speed(v, a, "movel_fk")
        arm = self.ctrl.arm
        self._start_motion(LinearMove(arm.target_pose, kin.fk(q, arm.tcp), v, a), asynchronous)

    def _movej(self, cmd: int) -> None:
        q = self._pose(0)
        v, a, asynchronous = self._move_args()
        self._check_speed(v, a, "movej")
        if not kin.joints_within_limits(q):
            raise ScriptError("movej: target joint positions outside the joint range")
        self._start_motion(JointMove(self.ctrl.arm.target_q, q, v, a), asynchronous)

    def _movej_ik(self, cmd: int) -> None:
        pose = self._pose(0)
        v, a, asynchronous = self._move_args()
        self._check_speed(v, a, "movej_ik")
        q = self._ik_or_fail(pose, "movej_ik")
        self._start_motion(JointMove(self.ctrl.arm.target_q, q, v, a), asynchronous)

    def _servoj(self, cmd: int) -> None:
        self._servo_common(self._pose(0))

    def _servol(self, cmd: int) -> None:
        pose = self._pose(0)
        args = (tuple(pose), self._fi(8), self._fi(9), self._fi(10))
        if args == self._last_rt_args and self.servo is not None:
            return                     # same registers as last cycle: the same target
        q = self._ik_or_fail(pose, "servol")
        self._servo_common(q)
        self._last_rt_args = args

    def _servo_common(self, q: Sequence[float]) -> None:
        self.servo_pending = (list(q), self._fi(8), self._fi(9), self._fi(10))
        arm = self.ctrl.arm
        if self.servo is None or arm.motion is not self.servo:
            self._stop_async_move()
            self.speed = None
            self.servo = Servo(arm)
            arm.start(self.servo)
            self._servo_thread()

    def _speedl(self, cmd: int) -> None:
        self._speed_common(linear=True)

    def _speedj(self, cmd: int) -> None:
        self._speed_common(linear=False)

    def _speed_common(self, linear: bool) -> None:
        target = self._pose(0)
        accel = self._fi(6)
        arm = self.ctrl.arm
        m = self.speed
        if m is not None and arm.motion is m and isinstance(m, SpeedL if linear else SpeedJ):
            m.goal = list(target)
            m.accel = max(accel, 1e-6)
            return
        self._stop_async_move()
        self.servo = None
        self.speed = SpeedL(arm, target, accel) if linear else SpeedJ(arm, target, accel)
        arm.start(self.speed)

    def _speed_stop(self, cmd: int) -> None:
        linear = isinstance(self.speed, SpeedL)
        self.speed = None
        self.blocked_on = self._stop_motion(self._fi(0), linear)

    def _servo_stop(self, cmd: int) -> None:
        self.servo = None
        self.servo_pending = None
        self._last_rt_args = None
        self.blocked_on = self._stop_motion(self._fi(0), linear=True)

    def _stopl_stopj(self, cmd: int) -> None:
        # exec_stopl_stopj() of the script, including its use of the global stop_type: a
        # synchronous stop decelerates as the last asynchronous one did (stopj at first).
        decel = self._fi(0)
        asynchronous = self._ii(1) == 1
        stop_move = True
        if self.stop_thread is not None:
            stop_move = False
            self.stop_thread = None
            self._write_async_progress(-1)
        if stop_move:
            self._stop_async_move()
        self.servo = self.speed = None
        if asynchronous:
            self.stop_type = 1
            self.stop_thread = self._stop_motion(decel, linear=True)
            self._write_async_progress(0)
        else:
            self.blocked_on = self._stop_motion(decel, linear=self.stop_type == 1)

    def _set_tcp(self, cmd: int) -> None:
        self.ctrl.arm.set_tcp(self._pose(0))

    def _ik_default(self, cmd: int) -> None:
        self._out_pose(0, self._ik_or_fail(self._pose(0), "get_inverse_kin"))

    def _ik_args(self, cmd: int) -> None:
        pose, qnear = self._pose(0), self._pose(6)
        q = self._ik_or_fail(pose, "get_inverse_kin", qnear)
        self._out_pose(0, q)

    def _ik_has_default(self, cmd: int) -> None:
        arm = self.ctrl.arm
        self._out_int(1, 1 if kin.ik(self._pose(0), arm.target_q, arm.tcp) is not None else 0)

    def _ik_has_args(self, cmd: int) -> None:
        arm = self.ctrl.arm
        self._out_int(1, 1 if kin.ik(self._pose(0), self._pose(6), arm.tcp) is not None else 0)

    def _protective_stop(self, cmd: int) -> None:
        self.ctrl.protective_stop("protective_stop() called by the program")

    def _set_watchdog(self, cmd: int) -> None:
        self.ctrl.set_watchdog(f"input_int_register_{self.io}", self._fi(0), self.spec.watchdog_action)

    def _pose_safe(self, cmd: int) -> None:
        self._out_int(1, 1 if self.ctrl.pose_within_safety_limits(self._pose(0)) else 0)

    def _joints_safe(self, cmd: int) -> None:
        q = self._pose(0)
        ok = kin.joints_within_limits(q) and self.ctrl.arm.limits.pose_inside(kin.fk(q, self.ctrl.arm.tcp))
        self._out_int(1, 1 if ok else 0)

    def _pose_trans(self, cmd: int) -> None:
        self._out_pose(0, kin.pose_trans(self._pose(0), self._pose(6)))

    def _get_tcp_offset(self, cmd: int) -> None:
        self._out_pose(0, self.ctrl.arm.tcp)

    def _fk_default(self, cmd: int) -> None:
        arm = self.ctrl.arm
        self._out_pose(0, kin.fk(arm.actual_q, arm.tcp))

    def _fk_args(self, cmd: int) -> None:
        self._out_pose(0, kin.fk(self._pose(0), self._pose(6)))

    def _is_steady(self, cmd: int) -> None:
        self._out_int(1, 1 if self.ctrl.arm.is_steady() else 0)

    def _flange_pose(self, cmd: int) -> None:
        self._out_pose(0, kin.fk(self.ctrl.arm.actual_q))

    def _target_waypoint(self, cmd: int) -> None:
        arm = self.ctrl.arm
        m = arm.motion
        self._out_pose(0, m.end if isinstance(m, LinearMove) else arm.target_pose)

    def _steptime(self, cmd: int) -> None:
        self.ctrl.out_double[self.fo] = self.ctrl.arm.dt

    def _set_payload(self, cmd: int) -> None:
        mass = self._fi(0)
        cog = [self._fi(1), self._fi(2), self._fi(3)]
        if not (0.0 <= mass <= 5.0):
            raise ScriptError(f"set_payload: mass {mass} kg outside the UR3e's 0-3 kg (+ margin)")
        self.ctrl.payload_kg = mass
        if any(cog):
            self.ctrl.payload_cog_m = cog

    def _set_gravity(self, cmd: int) -> None:
        self.ctrl.gravity = [self._fi(0), self._fi(1), self._fi(2)]


# -- anything else: accepted, reported, and the few plain statements run --------------------
_BIN = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv}


def _number(expr: str) -> float:
    """A literal arithmetic expression (numbers, + - * /, unary minus); ValueError otherwise."""
    def ev(node):
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
            return node.value
        if isinstance(node, ast.BinOp) and type(node.op) in _BIN:
            return _BIN[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = ev(node.operand)
            return -v if isinstance(node.op, ast.USub) else v
        raise ValueError(expr)
    try:
        return ev(ast.parse(expr.strip(), mode="eval").body)
    except (SyntaxError, ZeroDivisionError) as exc:
        raise ValueError(expr) from exc


_CALL_RE = re.compile(r"^(\w+)\s*\((.*)\)\s*$")


class ForeignProgram:
    """A program that is not ur_rtde's control script: it runs its straight-line statements
    that need no motion (textmsg, register writes, digital outputs, sleep, sync) and reports
    every other statement as not emulated; then it ends."""

    def __init__(self, name: str, body: list[str], ctrl: "VirtualController", record: ProgramRecord) -> None:
        self.name = name
        self.ctrl = ctrl
        self.record = record
        self.pending = [l.strip() for l in body if l.strip() and not l.strip().startswith("#")]
        self.finished = False
        self.sleep_cycles = 0

    def start(self) -> None:
        pass

    def stop(self) -> None:
        self.finished = True

    def cycle_all(self) -> None:
        """Run every statement now (a secondary program: sleep and sync do not wait)."""
        while self.pending:
            self._run(self.pending.pop(0))
        self.finished = True

    def cycle(self) -> None:
        if self.finished:
            return
        if self.sleep_cycles > 0:
            self.sleep_cycles -= 1
            return
        while self.pending:
            line = self.pending.pop(0)
            if self._run(line):
                return       # sync()/sleep(): continue next cycle
        self.ctrl.program_finished(self, "end of program")

    def _run(self, line: str) -> bool:
        m = _CALL_RE.match(line)
        ctrl = self.ctrl
        if m:
            fn, args = m.group(1), m.group(2)
            parts = [a.strip() for a in args.split(",")] if args.strip() else []
            try:
                if fn == "textmsg":
                    ctrl.log_text(" ".join(p.strip('"') for p in parts))
                    return False
                if fn == "sync" and not parts:
                    return True
                if fn == "sleep" and len(parts) == 1:
                    self.sleep_cycles = max(0, round(_number(parts[0]) / ctrl.arm.dt) - 1)
                    return True
                if fn == "write_output_integer_register" and len(parts) == 2:
                    ctrl.out_int[int(_number(parts[0]))] = int(_number(parts[1]))
                    return False
                if fn == "write_output_float_register" and len(parts) == 2:
                    ctrl.out_double[int(_number(parts[0]))] = float(_number(parts[1]))
                    return False
                if fn == "set_standard_digital_out" and len(parts) == 2 and parts[1] in ("True", "False"):
                    ctrl.set_digital_out(int(_number(parts[0])), parts[1] == "True")
                    return False
            except (ValueError, IndexError):
                pass
        self.record.notes.append(f"not emulated: {line[:120]}")
        return False
