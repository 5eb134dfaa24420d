"""Control of the two-servo rig: a Kalman filter per axis with an acceleration-bias state, and
the place / LQR / PID laws on it.

Model per axis (the paper's eqs. 19-20, plus a bias): ``x'' = b theta + d`` with
``b = k g`` (k = 5/7, solid ball: ``b = 7.007 m/s^2/rad`` at g = 9.81) and ``d`` a slowly
varying acceleration (base tilt, cart acceleration, level error) that the filter estimates and
the laws cancel with a tilt ``-d / b``. ``theta`` is the plate tilt the servos *report* (encoder
counts through the linkage), held over a control period.

Through a touch-panel dropout the filter only predicts (its velocity and bias are kept, its
covariance grows), so the command goes on smoothly from the prediction; the first reading
after it is weighed against the grown covariance as any other (no reset, no re-start). From the
dropout's start until the law's output is caught up with again, the command moves towards it
no faster than the plate can follow (bumpless transfer). Lost for longer than ``lost_after_s``: the command ramps to level at
the rate the plate can follow.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from urbop.control.statefb import place_gains
from urbop.sim.plant import G
from urbop.sim.servo_rig.rigfile import RigSpec

XY = tuple[float, float]


def ball_b(k: float = 5.0 / 7.0, g: float = G) -> float:
    """Tilt-to-acceleration gain ``b = k g`` (m/s^2 per rad)."""
    return k * g


def paper_gains(g: float = G, poles: tuple[float, float] = (-1.0, -2.0), k: float = 5.0 / 7.0) -> np.ndarray:
    """``[k_x, k_v]`` of eq. 21: pole placement on ``x'' = (5/7) g theta``."""
    return place_gains(ball_b(k, g), poles)


def discrete_axis(b: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold model of ``[x, v, d]`` with input tilt over ``dt``."""
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    bm = np.array([[0.0], [b], [0.0]])
    m = np.zeros((4, 4))
    m[:3, :3], m[:3, 3:] = a * dt, bm * dt
    e = expm(m)
    return e[:3, :3], e[:3, 3]


def lqr_gains(b: float, dt: float, q: tuple[float, float], r: float) -> np.ndarray:
    """Discrete LQR ``[k_x, k_v]`` for ``[x, v]`` held-tilt model sampled at ``dt``."""
    ad, bd = discrete_axis(b, dt)
    A, B = ad[:2, :2], bd[:2].reshape(2, 1)
    P = solve_discrete_are(A, B, np.diag(q), np.array([[r]]))
    return (np.linalg.solve(B.T @ P @ B + r, B.T @ P @ A))[0]


class AxisFilter:
    """Kalman filter on ``[x, v, d]`` of one axis."""

    def __init__(self, b: float, dt: float, meas_var: float, accel_sigma: float, bias_sigma: float) -> None:
        self.F, self.Bu = discrete_axis(b, dt)
        # White acceleration noise on v (the model's roughness: rolling resistance, the
        # pivot offset) and a random walk on d.
        self.Q = np.diag([0.25 * (accel_sigma * dt * dt) ** 2, (accel_sigma * dt) ** 2, bias_sigma ** 2 * dt])
        self.R = meas_var
        self.x: np.ndarray | None = None
        self.P = np.eye(3)

    def start(self, pos: float) -> None:
        self.x = np.array([pos, 0.0, 0.0])
        self.P = np.diag([self.R, 0.3 ** 2, 0.1 ** 2])

    def predict(self, u: float) -> None:
        assert self.x is not None
        self.x = self.F @ self.x + self.Bu * u
        self.P = self.F @ self.P @ self.F.T + self.Q

    def update(self, z: float) -> None:
        assert self.x is not None
        s = self.P[0, 0] + self.R
        innov = z - self.x[0]
        kg = self.P[:, 0] / s
        self.x = self.x + kg * innov
        self.P = self.P - np.outer(kg, self.P[0, :])


class RigController:
    """place / lqr / pid on the rig; ``update`` once per control period."""

    def __init__(self, kind: str, spec: RigSpec, *, poles: tuple[float, float] | None = None,
                 k: float = 5.0 / 7.0, g: float = G, setpoint: XY = (0.0, 0.0),
                 level_rate_rad_s: float = 1.0) -> None:
        if kind not in ("place", "lqr", "pid"):
            raise ValueError(f"controller {kind!r}: expected place, lqr or pid")
        self.kind, self.spec = kind, spec
        self.dt = 1.0 / spec.control_rate_hz
        self.b = ball_b(k, g)
        self.poles = tuple(poles) if poles is not None else spec.poles
        if kind == "place":
            self.K = place_gains(self.b, self.poles)
        elif kind == "lqr":
            self.K = lqr_gains(self.b, self.dt, spec.lqr_q, spec.lqr_r)
        else:
            self.K = np.array([spec.pid[0], spec.pid[2]])
        self.ki = spec.pid[1]
        var = spec.panel_noise_m ** 2 + max(spec.panel_resolution_m) ** 2 / 12.0
        self.filters = [AxisFilter(self.b, self.dt, var, 0.5, spec.bias_sigma_mps2) for _ in range(2)]
        self.setpoint = setpoint
        self.level_step = level_rate_rad_s * self.dt
        self.integral = [0.0, 0.0]
        self.last_seen_s: float | None = None
        self.cmd: list[float] = [0.0, 0.0]
        self.bridging = False   # in a dropout, or not yet back on the law after one

    def update(self, t_s: float, reading: XY | None, tilt_read: XY) -> XY:
        """Plate tilt command (rad, relative to the base) from the panel reading (m or None)
        and the tilt the servos report (rad)."""
        started = self.filters[0].x is not None
        if started:
            for f, u in zip(self.filters, tilt_read):
                f.predict(u)
        if reading is None and started:
            self.bridging = True
        if reading is not None:
            self.last_seen_s = t_s
            for f, z in zip(self.filters, reading):
                if f.x is None:
                    f.start(z)
                else:
                    f.update(z)
        if self.filters[0].x is None or (self.last_seen_s is not None and
                                         t_s - self.last_seen_s > self.spec.lost_after_s):
            # No ball (never seen, or lost): level the plate at a rate it follows.
            self.cmd = [c - max(-self.level_step, min(self.level_step, c)) for c in self.cmd]
            self.integral = [0.0, 0.0]
            return (self.cmd[0], self.cmd[1])
        out = []
        for i, f in enumerate(self.filters):
            x, v, d = f.x  # type: ignore[misc]
            e = x - self.setpoint[i]
            if self.kind == "pid":
                if reading is not None:
                    self.integral[i] += e * self.dt
                u = -(self.K[0] * e + self.K[1] * v + self.ki * self.integral[i])
            else:
                u = -(self.K[0] * e + self.K[1] * v) - d / self.b
            out.append(max(-self.spec.range_rad, min(self.spec.range_rad, float(u))))
        if self.bridging:
            # Bumpless transfer: through a dropout and after it, the command moves towards the
            # law's output no faster than the plate follows, until it has caught up (the first
            # readings after a dropout correct the predicted velocity in one step, which the
            # law would turn into a command step the servos cannot make).
            gap = [o - c for o, c in zip(out, self.cmd)]
            if reading is not None and max(abs(g) for g in gap) <= self.level_step:
                self.bridging = False
            else:
                out = [c + max(-self.level_step, min(self.level_step, g)) for c, g in zip(self.cmd, gap)]
        self.cmd = out
        return (out[0], out[1])

    def state(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Per axis the filter's ``(x m, v m/s, d m/s^2)`` (NaN before the first reading)."""
        if self.filters[0].x is None:
            return ((math.nan,) * 3, (math.nan,) * 3)  # type: ignore[return-value]
        a, b = (tuple(float(v) for v in f.x) for f in self.filters)  # type: ignore[union-attr]
        return a, b  # type: ignore[return-value]

    def estimate(self) -> XY:
        if self.filters[0].x is None:
            return (math.nan, math.nan)
        return (float(self.filters[0].x[0]), float(self.filters[1].x[0]))

    def describe(self) -> dict[str, Any]:
        g = {"kx_rad_per_m": float(self.K[0]), "kv_rad_s_per_m": float(self.K[1])}
        if self.kind == "pid":
            g = {"kp_rad_per_m": float(self.K[0]), "ki_rad_per_m_s": self.ki, "kd_rad_s_per_m": float(self.K[1])}
        d: dict[str, Any] = {"type": self.kind, "gains": g, "b_mps2_per_rad": self.b,
                             "control_rate_hz": self.spec.control_rate_hz}
        if self.kind == "place":
            d["poles"] = list(self.poles)
        if self.kind == "lqr":
            d["q"], d["r"] = list(self.spec.lqr_q), self.spec.lqr_r
        return d
