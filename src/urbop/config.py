"""Typed, frozen configuration loaded from TOML.

The defaults live in ``urbop/data/default.toml`` (documented there, key by key) and in the
dataclasses below, which must agree: a test checks it. A user file overrides any subset of
keys; command-line flags override both. Every key is validated: an unknown key or a value of
the wrong type or range raises :class:`~urbop.errors.ConfigError` naming the key, the file and
what was expected.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from urbop.errors import ConfigError

DEFAULT_CONFIG_PATH = Path(__file__).with_name("data") / "default.toml"


def _f(default: Any, *, lo: float | None = None, hi: float | None = None,
       choices: tuple[Any, ...] | None = None, length: int | None = None,
       lo_open: bool = False) -> Any:
    """A dataclass field with validation metadata (range, choices, tuple length)."""
    meta = {"lo": lo, "hi": hi, "choices": choices, "length": length, "lo_open": lo_open}
    if isinstance(default, (list, tuple)):
        value = tuple(default)
        return field(default_factory=lambda: value, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class PlateConfig:
    size_x_m: float = _f(0.20, lo=0.01, hi=2.0)   # long side, along plate x / image u
    size_y_m: float = _f(0.13, lo=0.01, hi=2.0)   # short side, along plate y / image v


@dataclass(frozen=True)
class BallConfig:
    radius_m: float = _f(0.02, lo=0.001, hi=0.2)
    mass_kg: float = _f(0.0027, lo=1e-5, hi=10.0)
    inertia: str = _f("thin_shell", choices=("thin_shell", "solid", "custom"))
    inertia_factor: float = _f(2.0 / 3.0, lo=0.0, hi=1.0)  # J / (m r^2), used when inertia = "custom"
    rolling_resistance: float = _f(0.002, lo=0.0, hi=0.2)   # deceleration / g while rolling
    stiction_mps2: float = _f(0.0, lo=0.0, hi=2.0)          # a ball at rest stays put below this drive

    @property
    def k(self) -> float:
        """Gain from plate slope to ball acceleration, x'' = k g sin(tilt): 1 / (1 + J/(m r^2))."""
        factor = {"thin_shell": 2.0 / 3.0, "solid": 2.0 / 5.0}.get(self.inertia, self.inertia_factor)
        return 1.0 / (1.0 + factor)


@dataclass(frozen=True)
class CameraConfig:
    width_px: int = _f(1920, lo=64, hi=8192)
    height_px: int = _f(1080, lo=48, hi=8192)
    fps: float = _f(30.0, lo=1.0, hi=1000.0)
    distance_m: float = _f(0.25, lo=0.03, hi=2.0)     # optical centre above the plate surface
    fx_px: float = _f(1400.0, lo=10.0, lo_open=True)
    fy_px: float = _f(1400.0, lo=10.0, lo_open=True)
    cx_px: float = _f(-1.0)                            # -1: image centre
    cy_px: float = _f(-1.0)
    distortion: tuple[float, ...] = _f((0.06, -0.12, 0.0, 0.0, 0.04), length=5)  # k1 k2 p1 p2 k3
    offset_x_m: float = _f(0.0, lo=-0.5, hi=0.5)       # optical centre relative to plate centre
    offset_y_m: float = _f(0.0, lo=-0.5, hi=0.5)
    exposure_s: float = _f(0.008, lo=1e-5, hi=0.1)
    nominal_exposure_s: float = _f(0.008, lo=1e-5, hi=0.1)  # exposure at which the scene is rendered as designed
    noise_sigma_dn: float = _f(2.0, lo=0.0, hi=50.0)   # sensor noise, digital numbers (0-255)
    motion_blur: bool = _f(False)
    latency_s: float = _f(0.0333, lo=0.0, hi=1.0)      # capture to detection available

    @property
    def principal_point_px(self) -> tuple[float, float]:
        cx = (self.width_px - 1) / 2.0 if self.cx_px < 0 else self.cx_px
        cy = (self.height_px - 1) / 2.0 if self.cy_px < 0 else self.cy_px
        return cx, cy


@dataclass(frozen=True)
class RenderConfig:
    ball_bgr: tuple[int, ...] = _f((20, 120, 250), length=3)      # orange ping-pong ball
    plate_bgr: tuple[int, ...] = _f((215, 215, 210), length=3)
    background_bgr: tuple[int, ...] = _f((45, 45, 50), length=3)
    rim_bgr: tuple[int, ...] = _f((90, 90, 90), length=3)
    light_dir: tuple[float, ...] = _f((-0.35, -0.45, 1.0), length=3)  # towards the lamp, plate frame
    specular: float = _f(0.5, lo=0.0, hi=2.0)
    markers: bool = _f(True)                                      # ArUco markers at the plate corners
    marker_size_m: float = _f(0.014, lo=0.002, hi=0.1)
    shadow: bool = _f(True)


@dataclass(frozen=True)
class ControlConfig:
    controller: str = _f("lqr", choices=("pid", "place", "lqr", "mpc"))
    kp_rad_per_m: float = _f(0.20, lo=0.0, hi=50.0)
    ki_rad_per_m_s: float = _f(0.02, lo=0.0, hi=50.0)
    kd_rad_s_per_m: float = _f(0.30, lo=0.0, hi=50.0)
    deadband_m: float = _f(0.002, lo=0.0, hi=0.05)
    derivative_cutoff_hz: float = _f(1.0, lo=0.1, hi=1000.0)
    integral_limit_rad: float = _f(0.02, lo=0.0, hi=0.5)   # anti-windup clamp on the I term
    setpoint_mm: tuple[float, ...] = _f((0.0, 0.0), length=2)
    pid_preset: str = _f("none", choices=("none", "paper"))
    setpoint: str = _f("point", choices=("point", "circle", "figure8"))
    path_radius_mm: float = _f(30.0, lo=0.0, hi=100.0)
    path_period_s: float = _f(6.0, lo=0.1, hi=600.0)
    place_poles_per_s: tuple[float, ...] = _f((-3.0, -4.0), length=2)
    lqr_q_pos_per_m2: float = _f(300.0, lo=0.0, hi=1e9, lo_open=True)
    lqr_q_vel_s2_per_m2: float = _f(3.0, lo=0.0, hi=1e9)
    lqr_servo_q_vel_s2_per_m2: float = _f(10.0, lo=0.0, hi=1e9)   # the same weight in servo mode
    lqr_r_per_rad2: float = _f(4.0, lo=0.0, hi=1e9, lo_open=True)
    lqr_servo_r_per_rad2: float = _f(2.0, lo=0.0, hi=1e9, lo_open=True)   # the same weight in servo mode
    lqr_horizon_s: float = _f(1.0, lo=0.0, hi=10.0)
    mpc_q_pos_per_m2: float = _f(1500.0, lo=0.0, hi=1e9, lo_open=True)
    mpc_q_vel_s2_per_m2: float = _f(20.0, lo=0.0, hi=1e9)
    mpc_r_per_rad2: float = _f(2.0, lo=0.0, hi=1e9, lo_open=True)
    kf_meas_sigma_m: float = _f(0.001, lo=0.0, hi=0.05, lo_open=True)
    kf_accel_sigma_mps2: float = _f(0.03, lo=0.0, hi=100.0)
    kf_init_speed_sigma_mps: float = _f(0.05, lo=0.0, hi=10.0, lo_open=True)
    kf_gate_sigma: float = _f(6.0, lo=1.0, hi=1000.0)
    kf_reacquire_frames: int = _f(3, lo=1, hi=1000)
    kf_bias: bool = _f(True)
    kf_bias_sigma_mps2: float = _f(0.0, lo=0.0, hi=10.0)
    kf_bias_init_sigma_mps2: float = _f(0.03, lo=0.0, hi=10.0)     # the bias's uncertainty when a track starts
    kf_bias_limit_deg: float = _f(2.0, lo=0.0, hi=90.0, lo_open=True)  # the bias is kept within the slope of this tilt
    kf_friction: bool = _f(False)                                   # learn the rolling resistance (from model_rolling_resistance)
    kf_friction_init_sigma: float = _f(0.002, lo=0.0, hi=1.0)       # its uncertainty at the start, as a fraction of g
    kf_friction_sigma: float = _f(0.0, lo=0.0, hi=1.0)              # how fast it may wander (fraction of g per sqrt(s))
    kf_friction_gate_speed_mps: float = _f(0.02, lo=0.0, hi=10.0)   # learned only while the ball is faster than this
    kf_gain: bool = _f(True)                                        # learn a scale of the ball's response to tilt
    kf_gain_init_sigma: float = _f(0.05, lo=0.0, hi=1.0)            # its uncertainty at the start (fraction)
    kf_latency_bank_s: tuple[float, ...] = _f((0.033, 0.067, 0.1), lo=0.0, hi=1.0, length=(0, 1, 2, 3, 4))                 # place/lqr/mpc: filters assuming this much more camera latency too
    learn_arm_latency: bool = _f(True)                              # place/lqr, move mode: learn the arm's latency from its readbacks
    learn_arm_latency_max_s: float = _f(0.25, lo=0.0, hi=1.0, lo_open=True)   # ... up to this
    model_rolling_resistance: float = _f(0.002, lo=0.0, hi=0.2)
    friction_compensation: bool = _f(True)
    rest_band_m: float = _f(0.001, lo=0.0, hi=0.05)        # place/lqr: a ball at rest this close is left alone
    rest_speed_mps: float = _f(0.005, lo=0.0, hi=1.0)
    lost_timeout_s: float = _f(0.5, lo=0.0, hi=60.0, lo_open=True)
    friction_speed_mps: float = _f(0.03, lo=0.0, hi=1.0, lo_open=True)  # modelled friction fades in over this speed
    stuck_integral_rad_per_m_s: float = _f(0.7, lo=0.0, hi=100.0)  # lqr/mpc: tilt learned from the error of a ball at rest (0: off)
    stuck_integral_place_rad_per_m_s: float = _f(2.0, lo=0.0, hi=100.0)  # ... the same for place
    stuck_integral_limit_rad: float = _f(0.03, lo=0.0, hi=0.5)     # ... never more than this
    stuck_speed_mps: float = _f(0.01, lo=0.0, hi=1.0)              # ... learned only while the ball is slower than this
    stuck_band_m: float = _f(0.015, lo=0.0, hi=0.2)                # ... and closer to the set-point than this
    friction_cycle_cut: float = _f(0.3, lo=0.0, hi=1.0)            # place/lqr/mpc: each small cycle about the set-point cuts the modelled friction by this (1: off)


@dataclass(frozen=True)
class ActuatorConfig:
    mode: str = _f("move", choices=("move", "servo"))
    rate_hz: float = _f(3.0, lo=0.1, hi=1000.0)          # new tilt target taken this often (move mode)
    move_time_s: float = _f(0.3, lo=0.0, hi=5.0)         # each move takes this long
    servo_rate_hz: float = _f(125.0, lo=1.0, hi=1000.0)  # servo mode stream rate
    servo_lookahead_s: float = _f(0.05, lo=0.0, hi=1.0)  # servo mode tracking time constant
    latency_s: float = _f(0.02, lo=0.0, hi=1.0)          # target pick-up to the plate moving
    servo_transport_s: float = _f(0.007, lo=0.0, hi=1.0) # servo mode: sent target to the arm's servo (twin, mpc)


@dataclass(frozen=True)
class LimitsConfig:
    max_tilt_deg: float = _f(7.0, lo=0.0, hi=30.0, lo_open=True)
    max_tilt_rate_deg_s: float = _f(60.0, lo=0.0, hi=720.0, lo_open=True)
    max_tilt_accel_deg_s2: float = _f(1500.0, lo=0.0, hi=1e5, lo_open=True)
    workspace_half_m: tuple[float, ...] = _f((0.04, 0.04, 0.04), length=3)  # TCP box around home
    max_tilt_axis_deg: float = _f(0.0, lo=0.0, hi=30.0)  # optional per-axis limit on top of max_tilt_deg (0: none)


@dataclass(frozen=True)
class RobotConfig:
    tool_offset_m: tuple[float, ...] = _f((0.0, 0.0, 0.15), length=3)     # plate centre in the TCP frame
    tool_rpy_deg: tuple[float, ...] = _f((180.0, 0.0, 0.0), length=3)    # plate axes relative to the TCP
    pivot: str = _f("ball", choices=("ball", "plate"))
    home_pose: tuple[float, ...] = _f((), length=None)                   # [] = the pose at start
    level_tolerance_deg: float = _f(1.0, lo=0.0, hi=10.0, lo_open=True)
    rtde_frequency_hz: float = _f(500.0, lo=1.0, hi=500.0)
    move_command: str = _f("ramp", choices=("ramp", "servol", "movel"))
    rt_priority: int = _f(20, lo=0, hi=99)                               # streamer thread SCHED_FIFO (0: off)
    loop_rt_priority: int = _f(10, lo=0, hi=99)                          # the 30 Hz loop's thread, below the streamer (0: off)
    stream_hz: float = _f(125.0, lo=10.0, hi=500.0)                      # ramp streaming and read-back rate
    servo_gain: float = _f(2000.0, lo=100.0, hi=2000.0)                  # servo mode (lookahead: [actuator])
    servo_ramp_s: float = _f(0.0, lo=0.0, hi=1.0)                       # servo mode: ramp each new tilt in
    move_gain: float = _f(2000.0, lo=100.0, hi=2000.0)                   # move mode: follow the 0.3 s ramp tightly
    move_lookahead_s: float = _f(0.03, lo=0.03, hi=0.2)
    watchdog_hz: float = _f(2.0, lo=0.0, hi=500.0)                      # 0 disables the RTDE watchdog
    stale_frame_s: float = _f(0.5, lo=0.05, hi=10.0)                     # no fresh tilt for this long: level
    ball_lost_hold_s: float = _f(0.5, lo=0.0, hi=10.0)                   # then level slowly
    level_rate_deg_s: float = _f(5.0, lo=0.1, hi=60.0)
    connect_timeout_s: float = _f(5.0, lo=0.1, hi=60.0)
    payload_kg: float = _f(-1.0, lo=-1.0, hi=3.0)                      # pre-flight: the payload set on the robot; -1: not checked
    tcp_pose: tuple[float, ...] = _f((0.0, 0.0, 0.0, 0.0, 0.0, 0.0), length=6)  # pre-flight: the active TCP (flange frame, m, rad)


@dataclass(frozen=True)
class SimConfig:
    duration_s: float = _f(10.0, lo=0.0, hi=36000.0, lo_open=True)
    seed: int = _f(0, lo=0)
    physics_dt_s: float = _f(0.001, lo=1e-5, hi=0.01)
    start_mm: tuple[float, ...] = _f((80.0, 0.0), length=2)
    start_velocity_mm_s: tuple[float, ...] = _f((0.0, 0.0), length=2)
    render: bool = _f(True)                      # False: project the ball and add noise, no pixels
    measurement_noise_px: float = _f(0.3, lo=0.0, hi=50.0)  # detector noise when not rendering
    measurement_noise_m: float = _f(0.0, lo=0.0, hi=0.05)   # extra noise on the plate position when not rendering
    level_error_deg: tuple[float, ...] = _f((0.0, 0.0), length=2)  # the arm's "level" is off by this slope
    steady_window_s: float = _f(2.0, lo=0.0, lo_open=True)


@dataclass(frozen=True)
class MismatchConfig:
    """How the simulated twin's world differs from the nominal configuration, which is what the
    controller, the estimator and the calibration believe. Every key at its default means "as
    nominal" (negative latencies and friction: the nominal value; "" inertia: [ball] inertia)."""
    camera_latency_s: float = _f(-1.0, lo=-1.0, hi=1.0)      # true capture-to-detection latency (-1: [camera] latency_s)
    arm_latency_s: float = _f(-1.0, lo=-1.0, hi=1.0)         # true pick-up-to-motion latency (-1: [actuator] latency_s)
    rolling_resistance: float = _f(-1.0, lo=-1.0, hi=0.2)    # true rolling deceleration / g (-1: [ball] rolling_resistance)
    ball_inertia: str = _f("", choices=("", "shell", "solid"))  # true inertia ("": [ball] inertia)
    plate_level_error_deg: tuple[float, ...] = _f((0.0, 0.0), length=2)  # true slope of the "level" plate, added to [sim]'s
    calibration_scale_error: float = _f(0.0, lo=-0.5, hi=0.5)  # the calibration reads distances this fraction too long
    calibration_rotation_deg: float = _f(0.0, lo=-45.0, hi=45.0)  # ... and turned by this angle about the plate centre
    detector_noise_px: float = _f(0.0, lo=0.0, hi=50.0)      # extra detector noise, 1 sigma per axis


VIDEO_CODEC_NAMES = ("huffyuv", "ffv1", "mjpeg")


@dataclass(frozen=True)
class RecordConfig:
    sim_video: str = _f("huffyuv", choices=VIDEO_CODEC_NAMES)     # urbop sim --record (offline: waits for the encoder)
    live_video: str = _f("mjpeg", choices=VIDEO_CODEC_NAMES)      # urbop run --record (never waits: drops are counted)
    queue_frames: int = _f(15, lo=1, hi=10000)                    # frames the video thread may hold
    flush_interval_s: float = _f(1.0, lo=0.05, hi=10.0)           # CSV rows reach the disk at least this often


@dataclass(frozen=True)
class Config:
    plate: PlateConfig = field(default_factory=PlateConfig)
    ball: BallConfig = field(default_factory=BallConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    mismatch: MismatchConfig = field(default_factory=MismatchConfig)

    def replace(self, **sections: Any) -> "Config":
        return dataclasses.replace(self, **sections)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {f.name: _section_to_dict(getattr(self, f.name)) for f in dataclasses.fields(self)}


def config_toml(config: "Config", header: str = "") -> str:
    """The whole configuration as TOML that :func:`load_config` reads back to an equal Config."""
    lines = [f"# {line}" for line in header.splitlines()] + ([""] if header else [])
    for section, keys in config.to_dict().items():
        lines.append(f"[{section}]")
        for key, value in keys.items():
            lines.append(f"{key} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return str(value)
    return "[" + ", ".join(_toml_value(v) for v in value) + "]"


def _section_to_dict(section: Any) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(section):
        v = getattr(section, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def _describe(tp: Any, meta: Mapping[str, Any]) -> str:
    if meta.get("choices"):
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    base = {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(tp)
    if base is None:  # tuple
        inner = typing.get_args(tp)[0]
        kind = "numbers" if inner is float else "integers"
        count = meta["length"] if meta["length"] is not None else "0 or 6"
        if isinstance(count, tuple):
            count = f"{min(count)} to {max(count)}"
        base = f"a list of {count} {kind}"
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and hi is not None:
        base += f" in {'(' if meta.get('lo_open') else '['}{lo}, {hi}]"
    elif lo is not None:
        base += f" {'>' if meta.get('lo_open') else '>='} {lo}"
    return base


def _coerce(value: Any, tp: Any, meta: Mapping[str, Any], where: str) -> Any:
    def bad() -> ConfigError:
        return ConfigError(f"{where}: expected {_describe(tp, meta)}, got {value!r}")

    if tp is bool:
        if not isinstance(value, bool):
            raise bad()
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad()
        out: Any = value
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise bad()
        out = float(value)
    elif tp is str:
        if not isinstance(value, str):
            raise bad()
        out = value
    else:  # tuple[float, ...] / tuple[int, ...]
        inner = typing.get_args(tp)[0]
        allowed = meta["length"] if meta["length"] is not None else (0, 6)
        if not isinstance(value, (list, tuple)) or len(value) not in (allowed if isinstance(allowed, tuple) else (allowed,)):
            raise bad()
        items = []
        for item in value:
            if isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item):
                raise bad()
            if inner is int and not isinstance(item, int):
                raise bad()
            items.append(inner(item))
        return tuple(items)
    if meta.get("choices") and out not in meta["choices"]:
        raise bad()
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (out < lo or (meta.get("lo_open") and out == lo)):
        raise bad()
    if hi is not None and out > hi:
        raise bad()
    return out


def _section_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _build_section(cls: type, base: Any, data: Mapping[str, Any], source: str, section: str) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: [{section}] must be a table, got {data!r}")
    types_ = _section_types(cls)
    metas = {f.name: f.metadata for f in dataclasses.fields(cls)}
    changes = {}
    for key, value in data.items():
        if key not in types_:
            known = ", ".join(sorted(types_))
            raise ConfigError(f"{source}: unknown key '{section}.{key}' (known keys in [{section}]: {known})")
        changes[key] = _coerce(value, types_[key], metas[key], f"{source}: '{section}.{key}'")
    return dataclasses.replace(base, **changes)


def merge(config: Config, data: Mapping[str, Any], source: str) -> Config:
    """Return ``config`` with the sections and keys of ``data`` applied (validated)."""
    sections = {f.name: f for f in dataclasses.fields(Config)}
    changes = {}
    for name, table in data.items():
        if name not in sections:
            known = ", ".join(sorted(sections))
            raise ConfigError(f"{source}: unknown section [{name}] (known sections: {known})")
        current = getattr(config, name)
        changes[name] = _build_section(type(current), current, table, source, name)
    return dataclasses.replace(config, **changes)


def read_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: configuration file not found") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read configuration file ({exc.__class__.__name__})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None


def load_config(path: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> Config:
    """The default configuration, then the file at ``path``, then ``overrides``.

    ``overrides`` maps dotted keys (``"control.kp_rad_per_m"``) to values, as the command line
    produces them.
    """
    return load_config_files([] if path is None else [path], overrides)


# Keys added after records were first written, with the value that does what urbop did before
# the key existed: a record (or any configuration file) that does not name one was made without
# it, and replays as it ran (issue 14's third round turned the learned gain and the latency
# bank on by default). The bias prior was 0.5 b x 2 deg (in rad) of a thin shell before it was a key.
KEYS_ADDED_LATER: dict[str, Any] = {
    "control.kf_gain": False,
    "control.kf_latency_bank_s": [],
    "control.kf_friction": False,
    "control.kf_bias_init_sigma_mps2": 0.5 * 0.6 * 9.81 * math.radians(2.0),
    "control.learn_arm_latency": False,
    "control.kf_bias_limit_deg": 90.0,       # unbounded before: b sin(90 deg) = b is out of reach
}


def keys_missing_from(path: "str | Path", keys: "list[str]") -> list[str]:
    """Which of the dotted ``keys`` the TOML file at ``path`` does not set."""
    table = read_toml(path)
    out = []
    for dotted in keys:
        section, _, key = dotted.partition(".")
        if key not in (table.get(section) or {}):
            out.append(dotted)
    return out


def load_config_files(paths: "list[str | Path]", overrides: Mapping[str, Any] | None = None) -> Config:
    """The defaults, then each file of ``paths`` in turn (later ones win), then ``overrides``.
    (``urbop replay`` layers a record's config.toml, the user's --config and the flags.)"""
    config = merge(Config(), read_toml(DEFAULT_CONFIG_PATH), str(DEFAULT_CONFIG_PATH))
    for path in paths:
        config = merge(config, read_toml(path), str(path))
    if overrides:
        nested: dict[str, dict[str, Any]] = {}
        for dotted, value in overrides.items():
            section, _, key = dotted.partition(".")
            nested.setdefault(section, {})[key] = value
        config = merge(config, nested, "command line")
    _check_consistency(config)
    return config


def _check_consistency(config: Config) -> None:
    sp = config.control.setpoint_mm
    half_x, half_y = config.plate.size_x_m * 500.0, config.plate.size_y_m * 500.0
    if abs(sp[0]) >= half_x or abs(sp[1]) >= half_y:
        raise ConfigError(f"'control.setpoint_mm' {list(sp)} is off the plate "
                          f"(|x| < {half_x:g} mm, |y| < {half_y:g} mm)")
    st = config.sim.start_mm
    if abs(st[0]) >= half_x or abs(st[1]) >= half_y:
        raise ConfigError(f"'sim.start_mm' {list(st)} is off the plate "
                          f"(|x| < {half_x:g} mm, |y| < {half_y:g} mm)")
    c = config.control
    if c.pid_preset != "none" and c.controller != "pid":
        raise ConfigError(f"'control.pid_preset' = {c.pid_preset!r} is a set of PID gains; it needs "
                          f"'control.controller' = 'pid', not {c.controller!r}")
    if c.controller == "mpc" and config.actuator.mode != "servo":
        raise ConfigError("'control.controller' = 'mpc' plans the streamed arm: it needs 'actuator.mode' = "
                          "'servo' (--mode servo), not 'move' (in move mode use lqr, whose plan has the rate limit)")
    if c.controller == "place":
        p1, p2 = c.place_poles_per_s
        if p1 >= 0 or p2 >= 0 or p1 == p2:
            raise ConfigError(f"'control.place_poles_per_s' = {list(c.place_poles_per_s)}: expected two "
                              f"different negative numbers (1/s)")
    if config.actuator.mode == "move" and config.actuator.move_time_s > 1.0 / config.actuator.rate_hz + 1e-9:
        raise ConfigError(f"'actuator.move_time_s' ({config.actuator.move_time_s:g} s) is longer than "
                          f"the period of 'actuator.rate_hz' ({1.0 / config.actuator.rate_hz:g} s)")


def section_field_names(section: type) -> list[str]:
    return [f.name for f in dataclasses.fields(section)]

