"""The two-servo rig's closed loop in simulated time, and its scenarios.

Physics at 1 ms; every control period (``control.rate_hz``): touch-panel reading -> filter ->
law -> plate tilt command -> servo goal in counts through the inverse linkage; the servos move
at their speed; the ball rolls on the plate's world tilt.

Scenarios:

- ``release``: the ball at rest at ``start``, released at t = 0 (the UR3e twin's test).
- ``push``: the ball at rest in the centre, plate level; at ``PUSH_AT_S`` it is pushed on both
  axes (the paper's disturbance test, Fig. 13: about 11 cm per axis). Settling is timed from
  the push.
- ``cart``: the base tilts slowly (5 deg about x over 3 s, back later) and accelerates sideways
  (0.5 m/s^2 on y for 3 s, a cart turning), with a 0.5 s contact loss in the middle of the
  acceleration (the "air bubble" of Fig. 17).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from urbop.control.metrics import RunMetrics, run_metrics
from urbop.loop.schema import SIM_COLUMNS
from urbop.sim import plant
from urbop.sim.servo_rig.control import RigController
from urbop.sim.servo_rig.panel import TouchPanel
from urbop.sim.servo_rig.plant import ServoAxis, ball_step, plate_rate_limit
from urbop.sim.servo_rig.rigfile import RigSpec

SCENARIOS = ("release", "push", "cart")
RIG_COLUMNS = SIM_COLUMNS + ("servo_x_count", "servo_y_count", "base_tilt_x_rad", "base_tilt_y_rad",
                             "base_accel_x_mps2", "base_accel_y_mps2")
# What the rig's loop sees and does at each control period (a run record's steps.csv): the
# touch-panel reading (None on a dropout: ``found`` 0 and why), the tilt the encoders report
# (the controller's exact inputs), the filter's state and the command (its outputs), the
# servo counts, and the truth (ball, plate, base).
RIG_STEP_COLUMNS = ("frame", "t_s", "found", "no_contact", "panel_x_m", "panel_y_m",
                    "tilt_read_x_rad", "tilt_read_y_rad", "est_x_m", "est_y_m", "est_vx_mps", "est_vy_mps",
                    "est_bias_x_mps2", "est_bias_y_mps2", "bridging", "cmd_tilt_x_rad", "cmd_tilt_y_rad",
                    "goal_x_count", "goal_y_count", "servo_x_count", "servo_y_count",
                    "true_x_m", "true_y_m", "true_vx_mps", "true_vy_mps", "plate_tilt_x_rad", "plate_tilt_y_rad",
                    "base_tilt_x_rad", "base_tilt_y_rad", "base_accel_x_mps2", "base_accel_y_mps2")
PUSH_AT_S = 1.0
PUSH_MPS = 0.6         # per axis: with the default poles the ball travels about 11 cm
PHYSICS_DT_S = 1e-3
CART_DROPOUT = (6.0, 6.5)


def _smooth(t: float, t0: float, t1: float) -> float:
    """0 before t0, 1 after t1, a cosine ramp between."""
    if t <= t0:
        return 0.0
    if t >= t1:
        return 1.0
    return 0.5 - 0.5 * math.cos(math.pi * (t - t0) / (t1 - t0))


def cart_base(t: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Base tilt (rad) and acceleration (m/s^2) of the cart scenario at ``t`` (s)."""
    tilt_x = math.radians(5.0) * (_smooth(t, 1.0, 4.0) - _smooth(t, 10.0, 13.0))
    acc_y = 0.5 * (_smooth(t, 5.0, 5.5) - _smooth(t, 8.0, 8.5))
    return (tilt_x, 0.0), (0.0, acc_y)


@dataclass
class RigResult:
    rows: list[dict[str, float]]
    metrics: RunMetrics
    controller: dict[str, Any]
    scenario: str
    fell_off: bool
    fell_off_at_s: float | None
    duration_s: float
    wall_time_s: float
    t0_s: float                   # metrics are timed from here (the push, or 0)
    max_cmd_step_rad: float       # largest change of the command between control periods
    dropout_cmd_step_rad: float | None  # the same, through dropouts until the law is caught up with
    law_cmd_step_rad: float       # the same, outside dropouts (the law's own steps: motion, noise)
    servo_step_rad: float         # the plate tilt the servos surely follow in one period
    interrupted: bool = False     # Ctrl-C (or SIGTERM made one) stopped it; rows up to there
    extra: dict[str, Any] = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        return np.array([r[name] for r in self.rows], dtype=float)


def _step_row(frame: int, t: float, reading, tilt_read, ctl: RigController, cmd, servos, ball, tilt,
              base_tilt, base_acc, panel: TouchPanel) -> dict[str, Any]:
    """One control period as :data:`RIG_STEP_COLUMNS` (SI; NaN where there is no value)."""
    st = ctl.state()
    why = ""
    if reading is None:
        why = "contact lost" if panel.on_panel(ball[0], ball[1]) else "off panel"
    nan = math.nan
    return {"frame": frame, "t_s": t, "found": int(reading is not None), "no_contact": why,
            "panel_x_m": reading[0] if reading is not None else nan,
            "panel_y_m": reading[1] if reading is not None else nan,
            "tilt_read_x_rad": tilt_read[0], "tilt_read_y_rad": tilt_read[1],
            "est_x_m": st[0][0], "est_y_m": st[1][0], "est_vx_mps": st[0][1], "est_vy_mps": st[1][1],
            "est_bias_x_mps2": st[0][2], "est_bias_y_mps2": st[1][2], "bridging": int(ctl.bridging),
            "cmd_tilt_x_rad": cmd[0], "cmd_tilt_y_rad": cmd[1],
            "goal_x_count": servos[0].goal_count, "goal_y_count": servos[1].goal_count,
            "servo_x_count": servos[0].read_count, "servo_y_count": servos[1].read_count,
            "true_x_m": ball[0], "true_y_m": ball[1], "true_vx_mps": ball[2], "true_vy_mps": ball[3],
            "plate_tilt_x_rad": tilt[0], "plate_tilt_y_rad": tilt[1],
            "base_tilt_x_rad": base_tilt[0], "base_tilt_y_rad": base_tilt[1],
            "base_accel_x_mps2": base_acc[0], "base_accel_y_mps2": base_acc[1]}


def simulate_rig(spec: RigSpec, *, controller: str = "place", scenario: str = "release",
                 start_m: tuple[float, float] = (0.08, 0.0), duration_s: float = 10.0, seed: int = 0,
                 poles: tuple[float, float] | None = None, ball_k: float = 5.0 / 7.0,
                 dropouts: tuple[tuple[float, float], ...] = (), steady_window_s: float = 2.0,
                 on_row: Callable[[dict[str, float]], None] | None = None,
                 on_step: Callable[[dict[str, Any]], None] | None = None) -> RigResult:
    """Run the rig's closed loop; ``start_m`` is used by the release scenario only.

    ``on_row`` gets each trajectory.csv row, ``on_step`` each control period's
    :data:`RIG_STEP_COLUMNS` (a run record). Ctrl-C ends the run early (``interrupted``)."""
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario {scenario!r}: expected one of {', '.join(SCENARIOS)}")
    wall0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    drops = tuple(dropouts) + ((CART_DROPOUT,) if scenario == "cart" else ())
    panel = TouchPanel(spec, rng, drops)
    servos = [ServoAxis(spec), ServoAxis(spec)]
    follow = plate_rate_limit(spec)
    ctl = RigController(controller, spec, poles=poles, k=ball_k, level_rate_rad_s=follow)
    p = plant.PlantParams(k=ball_k, half_x_m=spec.panel_size_m[0] / 2, half_y_m=spec.panel_size_m[1] / 2)
    ball: plant.State = (start_m[0], start_m[1], 0.0, 0.0) if scenario == "release" else (0.0, 0.0, 0.0, 0.0)
    steps_per_ctl = max(1, round(1.0 / (spec.control_rate_hz * PHYSICS_DT_S)))
    dt = PHYSICS_DT_S
    n = int(round(duration_s / dt))
    rows: list[dict[str, float]] = []
    prev_tilt = [s.tilt for s in servos]
    prev_rate = [0.0, 0.0]
    prev_base = (0.0, 0.0)
    cmd = (0.0, 0.0)
    prev_cmd: tuple[float, float] | None = None
    max_step = 0.0
    drop_step = 0.0
    free_step = 0.0
    fell_at = None
    pushed = scenario != "push"
    frame = 0
    interrupted = False
    try:
        for i in range(n):
            t = i * dt
            if not pushed and t >= PUSH_AT_S:
                ball = (ball[0], ball[1], ball[2] + PUSH_MPS, ball[3] + PUSH_MPS)
                pushed = True
            base_tilt, base_acc = cart_base(t) if scenario == "cart" else ((0.0, 0.0), (0.0, 0.0))
            if i % steps_per_ctl == 0:
                reading = panel.read(t, ball[0], ball[1])
                tilt_read = (servos[0].tilt_read, servos[1].tilt_read)
                was_bridging = ctl.bridging
                cmd = ctl.update(t, reading, tilt_read)
                if prev_cmd is not None:
                    d_cmd = max(abs(cmd[0] - prev_cmd[0]), abs(cmd[1] - prev_cmd[1]))
                    max_step = max(max_step, d_cmd)
                    if was_bridging or ctl.bridging:
                        drop_step = max(drop_step, d_cmd)
                    else:
                        free_step = max(free_step, d_cmd)
                prev_cmd = cmd
                for s, c in zip(servos, cmd):
                    s.goal_count = s.counts_for_tilt(c)
                est = ctl.estimate()
                row = {c: math.nan for c in RIG_COLUMNS}
                row.update({"frame": frame, "t_s": t, "ball_x_m": ball[0], "ball_y_m": ball[1],
                            "ball_vx_mps": ball[2], "ball_vy_mps": ball[3], "est_x_m": est[0], "est_y_m": est[1],
                            "tilt_x_rad": prev_tilt[0] + base_tilt[0], "tilt_y_rad": prev_tilt[1] + base_tilt[1],
                            "cmd_tilt_x_rad": cmd[0], "cmd_tilt_y_rad": cmd[1], "found": int(reading is not None),
                            "setpoint_x_m": 0.0, "setpoint_y_m": 0.0,
                            "servo_x_count": servos[0].read_count, "servo_y_count": servos[1].read_count,
                            "base_tilt_x_rad": base_tilt[0], "base_tilt_y_rad": base_tilt[1],
                            "base_accel_x_mps2": base_acc[0], "base_accel_y_mps2": base_acc[1]})
                rows.append(row)
                if on_row is not None:
                    on_row(row)
                if on_step is not None:
                    on_step(_step_row(frame, t, reading, tilt_read, ctl, cmd, servos, ball, prev_tilt,
                                      base_tilt, base_acc, panel))
                frame += 1
            for s in servos:
                s.step(dt)
            tilt = [s.tilt for s in servos]
            rate = [(a - b) / dt for a, b in zip(tilt, prev_tilt)]
            accel = [(a - b) / dt for a, b in zip(rate, prev_rate)]
            base_rate = [(a - b) / dt for a, b in zip(base_tilt, prev_base)]
            ball = ball_step(ball, (tilt[0] + base_tilt[0], tilt[1] + base_tilt[1]),
                             (rate[0] + base_rate[0], rate[1] + base_rate[1]), (accel[0], accel[1]),
                             base_acc, dt, p, spec.pivot_offset_m)
            prev_tilt, prev_rate, prev_base = tilt, rate, base_tilt
            if not plant.on_plate(ball, p):
                fell_at = t + dt
                break
    except KeyboardInterrupt:
        interrupted = True
    t0 = PUSH_AT_S if scenario == "push" else 0.0
    t_arr = np.array([r["t_s"] for r in rows])
    sel = t_arr >= t0 - 1e-12
    err = np.array([[r["ball_x_m"], r["ball_y_m"]] for r in rows])[sel]
    m = run_metrics(t_arr[sel] - t0, err, steady_window_s=steady_window_s,
                    ball_lost=fell_at is not None, lost_at_s=fell_at)
    return RigResult(rows=rows, metrics=m, controller=ctl.describe(), scenario=scenario,
                     fell_off=fell_at is not None, fell_off_at_s=fell_at,
                     duration_s=rows[-1]["t_s"] if rows else 0.0, wall_time_s=time.perf_counter() - wall0,
                     t0_s=t0, max_cmd_step_rad=max_step,
                     dropout_cmd_step_rad=drop_step if drops else None, law_cmd_step_rad=free_step,
                     servo_step_rad=follow / spec.control_rate_hz, interrupted=interrupted,
                     extra={"peak_distance_m": float(np.max(np.hypot(err[:, 0], err[:, 1]))) if len(err) else 0.0})
