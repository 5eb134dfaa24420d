"""Latency calibration from small tilt steps: the estimators (pure functions).

The experiment (``urbop calibrate latency``): the plate starts level with the ball at rest on
it; the arm is given a tilt step and, a moment later, the opposite step, then level again, so
the ball rolls a centimetre or two and stops. Three time series are recorded on one clock:

* the targets handed to the arm and when (``cmd_t_s``, ``cmd_tilt_rad``);
* the tilt the arm reports as applied (``tilt_t_s``, ``tilt_rad``);
* the detections, stamped when they *arrive* (``det_t_s``, ``det_pos_m``), per axis.

Arm latency: the delay ``d`` that best lines up the reported tilt with the modelled response to
the targets (a move from where the plate is to the target at the tilt rate limit, or taking
``move_time_s``, starting ``d`` after the target is taken), by least squares over a grid.

Camera latency: the ball's motion is predicted from the *reported* tilt (x'' = b sin(tilt),
with a free gain for an uncertain inertia and a free rolling-resistance term, both linear), and
the delay ``L`` that best lines the detections up with it, ``pos(t_arrival) = pred(t_arrival - L)``,
is found by least squares over a grid. Ball motion starts only as the plate turns, so the
timing is pinned by the onset and by the reversal.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np


@dataclass
class AxisRecord:
    """One axis of a latency experiment (s, rad, m): the targets and when the arm took them,
    the tilt it reported, the detections and when they were had."""
    cmd_t_s: list[float] = dataclasses.field(default_factory=list)
    cmd_tilt_rad: list[float] = dataclasses.field(default_factory=list)
    tilt_t_s: list[float] = dataclasses.field(default_factory=list)
    tilt_rad: list[float] = dataclasses.field(default_factory=list)
    det_t_s: list[float] = dataclasses.field(default_factory=list)
    det_pos_m: list[float] = dataclasses.field(default_factory=list)


def move_response(t_s: np.ndarray, cmd_t_s: np.ndarray, cmd_tilt_rad: np.ndarray, delay_s: float,
                  move_time_s: float, max_rate_rad_s: float, start_rad: float = 0.0) -> np.ndarray:
    """The tilt (rad) of an arm that, ``delay_s`` after each target is taken, moves from where
    it is to the target in ``move_time_s`` (0: as fast as ``max_rate_rad_s``), rate-limited."""
    out = np.empty_like(t_s, dtype=float)
    seg_t0, seg_from, seg_to = -math.inf, start_rad, start_rad
    k = 0
    order = np.argsort(cmd_t_s)
    starts = cmd_t_s[order] + delay_s
    targets = cmd_tilt_rad[order]
    for i, t in enumerate(t_s):
        while k < len(starts) and starts[k] <= t:
            # The plate is where the current segment has it at this instant.
            seg_from = _seg_value(starts[k], seg_t0, seg_from, seg_to, move_time_s, max_rate_rad_s)
            seg_t0, seg_to = starts[k], targets[k]
            k += 1
        out[i] = _seg_value(t, seg_t0, seg_from, seg_to, move_time_s, max_rate_rad_s)
    return out


def _seg_value(t: float, t0: float, a: float, b: float, move_time_s: float, max_rate: float) -> float:
    if t <= t0 or a == b:
        return a if t <= t0 else b
    span = b - a
    duration = max(move_time_s, abs(span) / max_rate)
    frac = min(1.0, (t - t0) / duration)
    return a + span * frac


def estimate_arm_latency(cmd_t_s: np.ndarray, cmd_tilt_rad: np.ndarray, tilt_t_s: np.ndarray,
                         tilt_rad: np.ndarray, *, move_time_s: float, max_rate_rad_s: float,
                         max_delay_s: float = 0.4, step_s: float = 0.001) -> tuple[float, float]:
    """The arm's latency (s) and the rms residual of the fit (rad), one axis."""
    cmd_t_s, cmd_tilt_rad = np.asarray(cmd_t_s, float), np.asarray(cmd_tilt_rad, float)
    tilt_t_s, tilt_rad = np.asarray(tilt_t_s, float), np.asarray(tilt_rad, float)

    def cost(d: float) -> float:
        pred = move_response(tilt_t_s, cmd_t_s, cmd_tilt_rad, d, move_time_s, max_rate_rad_s,
                             start_rad=float(tilt_rad[0]))
        return float(np.mean((pred - tilt_rad) ** 2))

    d, r = _grid_search(cost, 0.0, max_delay_s, step_s)
    return d, math.sqrt(r)


def _double_integral(t: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and position from acceleration samples (trapezoidal), both zero at t[0]."""
    dt = np.diff(t)
    v = np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * dt)])
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    return v, x


def estimate_camera_latency(tilt_t_s: np.ndarray, tilt_rad: np.ndarray, det_t_s: np.ndarray,
                            det_pos_m: np.ndarray, *, b_mps2_per_rad: float, max_latency_s: float = 0.4,
                            step_s: float = 0.001, moved_m: float = 0.0005) -> tuple[float, float]:
    """The camera's latency (s) and the rms residual of the fit (m), one axis.

    Fitted over the stretch where the ball rolls one way (from when it has moved ``moved_m``
    from rest to its furthest point): there rolling resistance is a constant deceleration, so
    per candidate latency the fit is linear in (position, velocity, constant acceleration, drive
    gain), and neither stiction at the start nor the stop at the end can bias the timing.
    """
    tilt_t_s, tilt_rad = np.asarray(tilt_t_s, float), np.asarray(tilt_rad, float)
    det_t_s, det_pos_m = np.asarray(det_t_s, float), np.asarray(det_pos_m, float)
    if len(det_t_s) < 10:
        return math.nan, math.nan
    rest = float(np.median(det_pos_m[:5]))
    disp = det_pos_m - rest
    peak = int(np.argmax(np.abs(disp)))
    sign = math.copysign(1.0, disp[peak])
    moved = np.nonzero(sign * disp[:peak + 1] > moved_m)[0]
    if len(moved) == 0 or peak - moved[0] < 8:
        return math.nan, math.nan
    window = slice(int(moved[0]), peak + 1)
    t_w, p_w = det_t_s[window], det_pos_m[window]
    h = 0.0005
    grid = np.arange(tilt_t_s[0], tilt_t_s[-1], h)
    _, x_drive = _double_integral(grid, b_mps2_per_rad * np.sin(np.interp(grid, tilt_t_s, tilt_rad)))

    def cost(lat: float) -> float:
        tc = t_w - lat
        if tc[0] < grid[0]:
            return math.inf
        rel = tc - tc[0]
        A = np.column_stack([np.ones(len(tc)), rel, 0.5 * rel * rel, np.interp(tc, grid, x_drive)])
        coef, *_ = np.linalg.lstsq(A, p_w, rcond=None)
        return float(np.mean((A @ coef - p_w) ** 2))

    lat, r = _grid_search(cost, 0.0, max_latency_s, step_s)
    return lat, math.sqrt(r) if math.isfinite(r) else math.nan


def _grid_search(cost, lo: float, hi: float, step_s: float, coarse_s: float = 0.005) -> tuple[float, float]:
    """The minimum of ``cost`` over [lo, hi]: a coarse grid, then ``step_s`` around its best."""
    coarse = [(cost(float(d)), float(d)) for d in np.arange(lo, hi + coarse_s / 2, coarse_s)]
    _, d0 = min(coarse)
    fine = [(cost(float(d)), float(d)) for d in np.arange(max(lo, d0 - 2 * coarse_s), min(hi, d0 + 2 * coarse_s)
                                                            + step_s / 2, step_s)]
    r, d = min(fine + [min(coarse)])
    return d, r


def latency_toml(camera_latency_s: float, arm_latency_s: float, made_by: str, extra: dict) -> str:
    """The latency file: ``camera_latency_s`` and ``arm_latency_s`` (s), and how they were made."""
    import json

    lines = ["# Latencies measured by urbop calibrate latency (s). urbop sim/run --latency FILE puts",
             "# them into the controller's model: [camera] latency_s and [actuator] latency_s.",
             f"camera_latency_s = {camera_latency_s!r}", f"arm_latency_s = {arm_latency_s!r}", "", "[meta]",
             f"made_by = {json.dumps(made_by)}"]
    for k, v in extra.items():
        lines.append(f"{k} = {json.dumps(v)}")
    return "\n".join(lines) + "\n"


def read_latency_file(path) -> tuple[float, float]:
    """``(camera_latency_s, arm_latency_s)`` from a latency file; one-line errors."""
    import tomllib
    from pathlib import Path

    from urbop.errors import CalibrationError

    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"{p}: latency file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{p}: cannot read latency file ({exc.__class__.__name__})") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{p}: not valid TOML ({exc})") from None
    out = []
    for key in ("camera_latency_s", "arm_latency_s"):
        v = data.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= v <= 1.0):
            raise CalibrationError(f"{p}: '{key}' expected a number of seconds in [0, 1], got {v!r} "
                                   f"(make the file with urbop calibrate latency)")
        out.append(float(v))
    unknown = sorted(set(data) - {"camera_latency_s", "arm_latency_s", "meta"})
    if unknown:
        raise CalibrationError(f"{p}: unknown key '{unknown[0]}' (known: camera_latency_s, arm_latency_s, [meta])")
    return out[0], out[1]
