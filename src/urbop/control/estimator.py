"""The ball's state from timestamped detections and the tilt actually applied.

Per axis a Kalman filter on ``[position, velocity]`` (m, m/s; plate frame), optionally with an
unknown constant acceleration ``bias`` (m/s^2: a plate that is not quite level, a calibration
offset). Between detections the state moves under the model

    x'' = b sin(tilt(t)) + k x w(t)^2 + bias - rolling resistance,        b = k g

where ``tilt(t)`` is the tilt the arm applied (a :class:`TiltTimeline` of readbacks and the
arm's known motion between them), integrated exactly for a piecewise-linear tilt. Unmodelled
acceleration is white, piecewise constant over each interval (``accel_sigma_mps2``).

* **Timestamps**: each detection is applied at its capture time; the filter runs behind the
  present by the camera latency and :meth:`BallEstimator.predict` carries it forward.
* **Missed detections** just lengthen the next prediction; after ``lost_timeout_s`` without a
  detection the estimate is declared lost and the next detection starts afresh.
* **Outliers**: a detection whose innovation is beyond ``gate_sigma`` standard deviations (the
  two axes together) is a jump no physics explains and is not used. If ``reacquire_frames``
  detections in a row are rejected, the ball really is elsewhere (picked up, pushed): the
  filter restarts from the last two, with the velocity between them.
* **Prediction** (latency compensation): :meth:`BallEstimator.predict` gives the state at any
  later time through the tilt the arm will apply, without changing the filter.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

XY = tuple[float, float]


@dataclass(frozen=True)
class EstimatorConfig:
    b_mps2_per_rad: float              # k g
    meas_sigma_m: float = 1e-3         # detection noise, 1 sigma per axis
    accel_sigma_mps2: float = 0.03     # unmodelled acceleration, 1 sigma
    init_speed_sigma_mps: float = 0.5  # velocity uncertainty when a track starts
    gate_sigma: float = 6.0
    reacquire_frames: int = 3
    lost_timeout_s: float = 0.5
    estimate_bias: bool = False
    bias_sigma_mps2: float = 0.005     # bias random walk, per sqrt(s)
    bias_init_sigma_mps2: float = 0.1  # bias uncertainty when a track starts
    bias_limit_mps2: float = math.inf  # the bias is kept within +-this (a level error is small)
    rolling_decel_mps2: float = 0.0    # modelled rolling resistance (deceleration, m/s^2)
    rolling_speed_mps: float = 0.005   # the smooth friction of feed-forward and plan fades out below this
    centrifugal_k: float = 0.0         # k of ``k x w^2`` (the plate turning at w); 0: not modelled
    estimate_friction: bool = False    # learn the rolling resistance (starting from rolling_decel_mps2)
    friction_init_sigma_mps2: float = 0.02   # its uncertainty before the first track (1 sigma)
    friction_sigma_mps2: float = 0.0   # how fast it may wander, per sqrt(s) (0: a constant)
    friction_gate_speed_mps: float = 0.02    # it is learned only while the ball is faster than this
    estimate_gain: bool = False        # learn a scale of b (a ball that is not the modelled shell, a scale error)
    gain_init_sigma: float = 0.15      # its uncertainty before the first track (1 sigma, fraction of b)
    gain_limits: tuple[float, float] = (0.6, 1.6)  # the scale is kept within these

    def __post_init__(self) -> None:
        if self.b_mps2_per_rad <= 0:
            raise ValueError(f"b must be positive, got {self.b_mps2_per_rad}")
        if self.meas_sigma_m <= 0 or self.accel_sigma_mps2 < 0 or self.init_speed_sigma_mps <= 0:
            raise ValueError("estimator noise levels must be positive")
        if self.gate_sigma <= 0 or self.reacquire_frames < 1 or self.lost_timeout_s <= 0:
            raise ValueError("gate_sigma, reacquire_frames and lost_timeout_s must be positive")


class TiltTimeline:
    """The tilt applied over time, both axes, as piecewise-linear knots ``(t_s, tx, ty)``.

    Before the first knot and after the last the tilt is held. Knots are kept in time order;
    :meth:`set_from` replaces everything from a time on (a new readback or a new plan).
    """

    def __init__(self) -> None:
        self._t: list[float] = []
        self._x: list[float] = []
        self._y: list[float] = []

    def reset(self) -> None:
        self._t.clear()
        self._x.clear()
        self._y.clear()

    def __len__(self) -> int:
        return len(self._t)

    def set_from(self, t_s: float, tilt: XY) -> None:
        """Drop knots at or after ``t_s`` and add ``(t_s, tilt)``."""
        k = bisect.bisect_left(self._t, t_s)
        del self._t[k:], self._x[k:], self._y[k:]
        self._t.append(t_s)
        self._x.append(tilt[0])
        self._y.append(tilt[1])

    def append(self, t_s: float, tilt: XY) -> None:
        """Add a knot after the last one (a planned motion)."""
        if self._t and t_s < self._t[-1]:
            raise ValueError(f"knot at {t_s} s is before the last knot at {self._t[-1]} s")
        self._t.append(t_s)
        self._x.append(tilt[0])
        self._y.append(tilt[1])

    def prune_before(self, t_s: float) -> None:
        """Forget knots older than needed to evaluate at ``t_s`` and later."""
        k = bisect.bisect_right(self._t, t_s) - 1
        if k > 0:
            del self._t[:k], self._x[:k], self._y[:k]

    def at(self, t_s: float) -> XY:
        if not self._t:
            return (0.0, 0.0)
        k = bisect.bisect_right(self._t, t_s)
        if k == 0:
            return (self._x[0], self._y[0])
        if k == len(self._t):
            return (self._x[-1], self._y[-1])
        t0, t1 = self._t[k - 1], self._t[k]
        f = (t_s - t0) / (t1 - t0) if t1 > t0 else 1.0
        return (self._x[k - 1] + f * (self._x[k] - self._x[k - 1]),
                self._y[k - 1] + f * (self._y[k] - self._y[k - 1]))

    def copy_until(self, t_s: float) -> "TiltTimeline":
        """A copy with the knots up to ``t_s`` (the tilt is then held)."""
        out = TiltTimeline()
        k = bisect.bisect_right(self._t, t_s)
        out._t, out._x, out._y = self._t[:k], self._x[:k], self._y[:k]
        if not out._t or out._t[-1] < t_s:
            out.append(t_s, self.at(t_s))
        return out

    @property
    def last_time_s(self) -> float | None:
        return self._t[-1] if self._t else None

    def drive_integrals(self, t0: float, t1: float, b: float, *, linear: bool = False) -> tuple[XY, XY]:
        """Velocity and position change over ``[t0, t1]`` from ``a = b sin(tilt)``.

        Returns ``((dv_x, dv_y), (dp_x, dp_y))`` with ``dv = int a`` and
        ``dp = int (t1 - s) a(s) ds`` (the position change beyond ``v0 (t1 - t0)``); exact
        when ``sin(tilt)`` is linear between knots, which it is to 1e-3 within 7 degrees.
        ``linear`` uses ``a = b tilt`` (the linearised model) instead.
        """
        if t1 <= t0:
            return (0.0, 0.0), (0.0, 0.0)
        f = (lambda v: b * v) if linear else (lambda v: b * math.sin(v))
        k0 = bisect.bisect_right(self._t, t0)
        k1 = bisect.bisect_left(self._t, t1)
        pts = [t0] + self._t[k0:k1] + [t1]
        dvx = dvy = dpx = dpy = 0.0
        ax0, ay0 = (f(v) for v in self.at(pts[0]))
        for sa, se in zip(pts[:-1], pts[1:]):
            ax1, ay1 = (f(v) for v in self.at(se))
            h = se - sa
            rest = t1 - se
            px = h * (ax0 + ax1) / 2.0
            py = h * (ay0 + ay1) / 2.0
            dvx += px
            dvy += py
            dpx += rest * px + h * h * (2.0 * ax0 + ax1) / 6.0
            dpy += rest * py + h * h * (2.0 * ay0 + ay1) / 6.0
            ax0, ay0 = ax1, ay1
        return (dvx, dvy), (dpx, dpy)


@dataclass(frozen=True)
class BallState:
    """An estimate: position (m), velocity (m/s), bias (m/s^2) per axis, at ``t_s``."""

    t_s: float
    pos_m: XY
    vel_mps: XY
    bias_mps2: XY = (0.0, 0.0)


class BallEstimator:
    """Two Kalman filters (x and y) with joint outlier gating; see the module docstring."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        self.cfg = cfg
        self.n = 2 + int(cfg.estimate_bias) + int(cfg.estimate_friction) + int(cfg.estimate_gain)
        self._ib = 2 if cfg.estimate_bias else None                       # index of the bias
        self._if = 2 + int(cfg.estimate_bias) if cfg.estimate_friction else None   # the rolling resistance
        self._ik = self.n - 1 if cfg.estimate_gain else None             # the scale of b
        self.reset()

    def reset(self) -> None:
        # A factor on the configured rolling resistance that the controller may lower when the
        # ball cycles about its set-point (StateFeedbackController._watch_cycles); 1 after a reset.
        self.friction_scale = 1.0
        self.x = np.zeros((2, self.n))            # per axis: [p, v(, bias)(, rolling resistance)]
        self.P = np.zeros((2, self.n, self.n))
        # The learned rolling resistance (m/s^2) and its variance, per axis: a property of the
        # ball and plate, kept from one track to the next (reset() forgets it).
        self._fric = [(self.cfg.rolling_decel_mps2, self.cfg.friction_init_sigma_mps2 ** 2)] * 2
        self._gain = [(1.0, self.cfg.gain_init_sigma ** 2)] * 2       # likewise the scale of b
        self.t_s: float | None = None             # time of the state (last detection used)
        self.tracking = False
        self._rejected: list[tuple[float, XY]] = []
        self.accepted = 0
        self.last_d2: float | None = None         # the last detection's normalised innovation (2 axes)
        self.outliers = 0
        self.restarts = 0

    # -- model -----------------------------------------------------------------------------
    def rolling(self, vx: float, vy: float) -> XY:
        """Smooth rolling resistance (m/s^2) for feed-forward: ``c g`` against the velocity
        vector, fading out below ``rolling_speed_mps`` so that noise about zero speed does not
        flip it. (The prediction uses the Coulomb model of the plant instead.)"""
        c = self.friction_decel()
        speed = math.hypot(vx, vy)
        if c <= 0 or speed <= 0:
            return (0.0, 0.0)
        scale = -c * math.tanh(speed / self.cfg.rolling_speed_mps) / speed
        return (scale * vx, scale * vy)

    def friction_decel(self) -> float:
        """The rolling resistance (m/s^2) the model uses now: the configured one, or what the
        filter has learned (the mean of the two axes' estimates, never below zero)."""
        if self._if is None:
            return self.cfg.rolling_decel_mps2 * self.friction_scale
        if self.tracking:
            return max(0.0, 0.5 * (float(self.x[0, self._if]) + float(self.x[1, self._if])))
        return max(0.0, 0.5 * (self._fric[0][0] + self._fric[1][0]))

    def gain_scale(self) -> float:
        """The scale of b the model uses now (1 unless it is learned; the two axes' mean)."""
        if self._ik is None:
            return 1.0
        if self.tracking:
            return 0.5 * (float(self.x[0, self._ik]) + float(self.x[1, self._ik]))
        return 0.5 * (self._gain[0][0] + self._gain[1][0])

    def _bias_of(self, x: np.ndarray) -> XY:
        ib = self._ib
        return (float(x[0, ib]), float(x[1, ib])) if ib is not None else (0.0, 0.0)

    def _axis_friction(self, x: np.ndarray) -> tuple[float, float]:
        if self._if is None:
            c = self.cfg.rolling_decel_mps2 * self.friction_scale
            return (c, c)
        return (max(0.0, float(x[0, self._if])), max(0.0, float(x[1, self._if])))

    def _propagate_mean(self, x: np.ndarray, t0: float, t1: float, tilt: TiltTimeline) -> np.ndarray:
        """The state at ``t1`` from ``x`` at ``t0`` under the tilt timeline.

        Rolling resistance is Coulomb friction as in the plant: ``c g`` against the velocity,
        and a ball that it stops (or one at rest whose drive it exceeds) stays put; with the
        centrifugal term it is stepped in pieces of at most 10 ms.
        """
        if t1 <= t0:
            return x.copy()
        cx, cy = self._axis_friction(x)
        c = 0.5 * (cx + cy)
        kc = self.cfg.centrifugal_k
        b = self.cfg.b_mps2_per_rad
        px, vx, py, vy = float(x[0, 0]), float(x[0, 1]), float(x[1, 0]), float(x[1, 1])
        bx, by = self._bias_of(x)
        kx, ky = (float(x[0, self._ik]), float(x[1, self._ik])) if self._ik is not None else (1.0, 1.0)
        pieces = max(1, math.ceil((t1 - t0) / 0.01)) if (c > 0 or kc > 0) else 1
        step = (t1 - t0) / pieces
        ta = t0
        tilt_a = tilt.at(t0)
        for i in range(pieces):
            tb = t1 if i == pieces - 1 else t0 + (i + 1) * step
            h = tb - ta
            tilt_b = tilt.at(tb)
            (dvx, dvy), (dpx, dpy) = tilt.drive_integrals(ta, tb, b)
            dvx, dpx, dvy, dpy = kx * dvx, kx * dpx, ky * dvy, ky * dpy
            ox, oy = bx, by                         # centrifugal and bias accelerations
            if kc > 0:
                wx = (tilt_b[0] - tilt_a[0]) / h
                wy = (tilt_b[1] - tilt_a[1]) / h
                ox += kc * px * wx * wx
                oy += kc * py * wy * wy
            tilt_a, ta = tilt_b, tb
            fx = fy = 0.0
            if c > 0:
                speed = math.hypot(vx, vy)
                ax, ay = dvx / h + ox, dvy / h + oy
                drive = math.hypot(ax, ay)
                if speed <= c * h and drive <= c:
                    # Friction stops the ball within this piece (or holds it at rest).
                    t_stop = speed / c
                    px += 0.5 * vx * t_stop
                    py += 0.5 * vy * t_stop
                    vx = vy = 0.0
                    continue
                if speed > 0:
                    fx, fy = -cx * vx / speed, -cy * vy / speed
                else:
                    fx, fy = -cx * ax / drive, -cy * ay / drive
            ex, ey = ox + fx, oy + fy
            px += vx * h + dpx + 0.5 * ex * h * h
            py += vy * h + dpy + 0.5 * ey * h * h
            vx += dvx + ex * h
            vy += dvy + ey * h
        out = x.copy()
        out[0, 0], out[0, 1], out[1, 0], out[1, 1] = px, vx, py, vy
        return out

    def _transition(self, h: float, speed: float = 0.0, share: XY = (0.0, 0.0),
                    drive: tuple[XY, XY] = ((0.0, 0.0), (0.0, 0.0))) -> tuple[np.ndarray, np.ndarray]:
        """Per axis, the linearised transition over ``h`` and its process noise. ``share`` is
        each axis's part of the direction of travel (``v_a / |v|``): how the rolling resistance
        state acts on that axis (not at all on a ball at rest)."""
        q = self.cfg.accel_sigma_mps2 ** 2
        n = self.n
        F = np.zeros((2, n, n))
        Q = np.zeros((2, n, n))
        for a in (0, 1):
            F[a] = np.eye(n)
            F[a, 0, 1] = h
            Q[a, :2, :2] = q * np.array([[h ** 4 / 4, h ** 3 / 2], [h ** 3 / 2, h * h]])
            if self._ib is not None:
                F[a, 0, self._ib], F[a, 1, self._ib] = 0.5 * h * h, h
                Q[a, self._ib, self._ib] = self.cfg.bias_sigma_mps2 ** 2 * h
            if self._if is not None:
                F[a, 0, self._if], F[a, 1, self._if] = -0.5 * h * h * share[a], -h * share[a]
                if speed > self.cfg.friction_gate_speed_mps:
                    Q[a, self._if, self._if] = self.cfg.friction_sigma_mps2 ** 2 * h
            if self._ik is not None:
                # The drive over the interval at the model's b (``drive``: (dv, dp) per axis).
                F[a, 0, self._ik], F[a, 1, self._ik] = drive[1][a], drive[0][a]
        return F, Q

    def _start(self, t_s: float, pos: XY, vel: XY, vel_sigma: float) -> None:
        r = self.cfg.meas_sigma_m ** 2
        self.x[:] = 0.0
        self.P[:] = 0.0
        for axis in range(2):
            self.x[axis, 0] = pos[axis]
            self.x[axis, 1] = vel[axis]
            self.P[axis, 0, 0] = r
            self.P[axis, 1, 1] = vel_sigma ** 2
            if self._ib is not None:
                self.P[axis, self._ib, self._ib] = self.cfg.bias_init_sigma_mps2 ** 2
            if self._if is not None:
                self.x[axis, self._if], self.P[axis, self._if, self._if] = self._fric[axis]
            if self._ik is not None:
                self.x[axis, self._ik], self.P[axis, self._ik, self._ik] = self._gain[axis]
        self.t_s = t_s
        self.tracking = True
        self._rejected.clear()

    # -- public ----------------------------------------------------------------------------
    def lost(self, now_s: float) -> bool:
        """No usable detection for longer than the timeout (or none yet)."""
        return not self.tracking or self.t_s is None or now_s - self.t_s > self.cfg.lost_timeout_s

    def update(self, t_s: float, xy_m: XY | None, tilt: TiltTimeline, now_s: float | None = None) -> str:
        """Fold in a detection captured at ``t_s``; returns what happened to it.

        ``'start'`` (a new track), ``'accepted'``, ``'outlier'``, ``'restart'`` (re-acquired
        after repeated outliers), ``'missed'`` (no detection), ``'stale'`` (older than the
        state).
        """
        now = t_s if now_s is None else now_s
        if self.tracking and self.t_s is not None and now - self.t_s > self.cfg.lost_timeout_s:
            self.tracking = False
        if xy_m is None:
            return "missed"
        if not self.tracking or self.t_s is None:
            self._start(t_s, xy_m, (0.0, 0.0), self.cfg.init_speed_sigma_mps)
            return "start"
        if t_s < self.t_s:
            return "stale"
        h = t_s - self.t_s
        xp = self._propagate_mean(self.x, self.t_s, t_s, tilt)
        vx0, vy0 = float(self.x[0, 1]), float(self.x[1, 1])
        speed0 = math.hypot(vx0, vy0)
        # The friction state is only observed while the ball rolls fast enough to tell it.
        gate = self.cfg.friction_gate_speed_mps
        share = (vx0 / speed0, vy0 / speed0) if speed0 > gate else (0.0, 0.0)
        drive = (tilt.drive_integrals(self.t_s, t_s, self.cfg.b_mps2_per_rad) if self._ik is not None
                 else ((0.0, 0.0), (0.0, 0.0)))
        F, Q = self._transition(h, speed0, share, drive)
        Pp = np.einsum("aij,ajk,alk->ail", F, self.P, F) + Q
        r = self.cfg.meas_sigma_m ** 2
        innov = np.array([xy_m[0] - xp[0, 0], xy_m[1] - xp[1, 0]])
        s = Pp[:, 0, 0] + r
        d2 = float(np.sum(innov * innov / s))
        self.last_d2 = d2
        if d2 > self.cfg.gate_sigma ** 2:
            self.outliers += 1
            self._rejected.append((t_s, (xy_m[0], xy_m[1])))
            if len(self._rejected) >= self.cfg.reacquire_frames:
                (ta, za), (tb, zb) = self._rejected[-2], self._rejected[-1]
                dt = max(tb - ta, 1e-6)
                vel = ((zb[0] - za[0]) / dt, (zb[1] - za[1]) / dt)
                self._start(tb, zb, vel, math.sqrt(2.0) * self.cfg.meas_sigma_m / dt)
                self.restarts += 1
                return "restart"
            return "outlier"
        self._rejected.clear()
        for axis in range(2):
            P = Pp[axis]
            gain = P[:, 0] / s[axis]
            self.x[axis] = xp[axis] + gain * innov[axis]
            self.P[axis] = P - np.outer(gain, P[0, :])
            if self._if is not None:
                # Never less than none: a negative rolling resistance would push the ball on.
                self.x[axis, self._if] = max(0.0, self.x[axis, self._if])
                self._fric[axis] = (float(self.x[axis, self._if]), float(self.P[axis, self._if, self._if]))
            if self._ib is not None:
                # A plate is not tilted by more than a few degrees by mistake: a ball that does
                # not answer the tilt (held, stuck on a scratch) must not read as an ever
                # steeper slope for the controller to cancel.
                lim = self.cfg.bias_limit_mps2
                self.x[axis, self._ib] = min(lim, max(-lim, self.x[axis, self._ib]))
            if self._ik is not None:
                lo, hi = self.cfg.gain_limits
                self.x[axis, self._ik] = min(hi, max(lo, self.x[axis, self._ik]))
                self._gain[axis] = (float(self.x[axis, self._ik]), float(self.P[axis, self._ik, self._ik]))
        self.t_s = t_s
        self.accepted += 1
        return "accepted"

    def state(self) -> BallState:
        if self.t_s is None:
            raise RuntimeError("the estimator has no state yet")
        return BallState(self.t_s, (float(self.x[0, 0]), float(self.x[1, 0])),
                         (float(self.x[0, 1]), float(self.x[1, 1])), self._bias_of(self.x))

    def predict(self, t_s: float, tilt: TiltTimeline) -> BallState:
        """The state at ``t_s`` (>= the filter's time) through the tilt timeline."""
        if self.t_s is None:
            raise RuntimeError("the estimator has no state yet")
        x = self._propagate_mean(self.x, self.t_s, max(t_s, self.t_s), tilt)
        return BallState(max(t_s, self.t_s), (float(x[0, 0]), float(x[1, 0])),
                         (float(x[0, 1]), float(x[1, 1])), self._bias_of(x))

    def position_sigma_m(self) -> XY:
        return (math.sqrt(max(0.0, self.P[0, 0, 0])), math.sqrt(max(0.0, self.P[1, 0, 0])))
