"""The safety envelope: the one place every tilt and pose passes before it is sent to the arm.

Two layers:

* :meth:`SafetyEnvelope.shape` turns whatever the controller asked for into a tilt the arm may
  take now: clamped to the tilt limit, its rate and its acceleration limited over the time
  since the last command (the caller passes the real elapsed time, not a nominal tick). The
  tilt limit is the plate's **inclination**, the angle between the plate normal and its home
  normal (``asin(hypot(sin tilt_x, sin tilt_y))``), so a diagonal tilt is held to the same
  angle as a tilt along one axis; an optional per-axis limit (``max_tilt_axis_rad``) applies as
  well. Rate and acceleration are limited on the tilt vector (its norm), so two axes moving at
  once do not add up to more than the limit. A non-finite request (a detector returning NaN, a broken
  estimate) is never passed on: the envelope keeps to the last valid request and counts a
  rejection.
* :meth:`SafetyEnvelope.pose` builds the TCP pose for a shaped tilt and checks it: finite, the
  TCP inside the workspace box around home, the plate's tilt within the limit. A pose that
  fails raises :class:`~urbop.errors.SafetyError` and nothing is sent; that can only happen if
  the geometry or the home pose is wrong, so the run stops.
* :func:`inclination_rad` and :func:`clamp_inclination` are the pure pieces of the tilt limit.

Everything is in radians, metres and seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from urbop.config import LimitsConfig
from urbop.errors import SafetyError
from urbop.robot.geometry import PlateGeometry, Pose6


@dataclass(frozen=True)
class EnvelopeLimits:
    max_tilt_rad: float
    max_rate_rad_s: float
    max_accel_rad_s2: float
    workspace_half_m: tuple[float, float, float]
    tilt_margin_rad: float = math.radians(0.05)   # rounding slack for the pose check only
    max_tilt_axis_rad: float = math.inf            # optional per-axis limit, on top of the inclination

    def __post_init__(self) -> None:
        for name in ("max_tilt_rad", "max_rate_rad_s", "max_accel_rad_s2", "max_tilt_axis_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not math.isnan(v) and v > 0
                    and (math.isfinite(v) or name == "max_tilt_axis_rad")):
                raise SafetyError(f"safety limit {name} must be a positive number, got {v!r}")
        if self.max_tilt_rad >= math.pi / 2:
            raise SafetyError(f"safety limit max_tilt_rad must be below 90 deg, got {math.degrees(self.max_tilt_rad):g} deg")
        if len(self.workspace_half_m) != 3 or not all(math.isfinite(v) and v > 0 for v in self.workspace_half_m):
            raise SafetyError(f"workspace_half_m must be 3 positive numbers, got {self.workspace_half_m!r}")

    @classmethod
    def from_config(cls, limits: LimitsConfig) -> "EnvelopeLimits":
        axis = getattr(limits, "max_tilt_axis_deg", 0.0)
        return cls(math.radians(limits.max_tilt_deg), math.radians(limits.max_tilt_rate_deg_s),
                   math.radians(limits.max_tilt_accel_deg_s2),
                   tuple(float(v) for v in limits.workspace_half_m),  # type: ignore[arg-type]
                   max_tilt_axis_rad=math.radians(axis) if axis > 0 else math.inf)


def inclination_rad(tilt_rad: tuple[float, float]) -> float:
    """The plate's inclination for a tilt (rad): the angle between the tilted plate normal
    ``(sin tx, sin ty, .)`` and the home normal."""
    s = math.hypot(math.sin(tilt_rad[0]), math.sin(tilt_rad[1]))
    return math.asin(min(1.0, s))


def clamp_inclination(tilt_rad: tuple[float, float], max_rad: float,
                      max_axis_rad: float = math.inf) -> tuple[float, float]:
    """The tilt nearest in direction to ``tilt_rad`` whose inclination is at most ``max_rad``
    (the normal's in-plane part ``(sin tx, sin ty)`` scaled down, so the direction the plate
    leans is kept), and each axis within ``max_axis_rad``."""
    ax = min(max_axis_rad, max_rad)
    tx = min(ax, max(-ax, float(tilt_rad[0])))
    ty = min(ax, max(-ax, float(tilt_rad[1])))
    sx, sy = math.sin(tx), math.sin(ty)
    s = math.hypot(sx, sy)
    smax = math.sin(max_rad)
    if s <= smax:
        return tx, ty
    k = smax / s
    return math.asin(sx * k), math.asin(sy * k)


def _braking_rate(distance: float, a_dt: float, dt: float) -> float:
    """The largest rate r for this step such that, decelerating by at most ``a_dt`` per step
    afterwards (rates r - a_dt, r - 2 a_dt, ..., then 0), the plate covers at most ``distance``:
    the discrete braking curve, so arrival at a target never needs a harder stop than allowed.

    With m = floor(r / a_dt) the distance covered is dt (r (m + 1) - a_dt m (m + 1) / 2), linear
    in r on each interval [m a_dt, (m + 1) a_dt); the answer is on the interval where the line
    meets ``distance``.
    """
    if distance <= 0.0:
        return 0.0
    m = int(max(0.0, math.sqrt(2.0 * distance / (a_dt * dt)) - 2.0))   # start just below the answer
    while True:
        r = (distance / dt + a_dt * m * (m + 1) / 2.0) / (m + 1)
        if r < (m + 1) * a_dt:
            return r
        m += 1


class SafetyEnvelope:
    """Stateful (it remembers the last tilt and rate it let through)."""

    def __init__(self, limits: EnvelopeLimits, geometry: PlateGeometry | None,
                 initial_tilt_rad: tuple[float, float] = (0.0, 0.0)) -> None:
        # geometry None: the tilt shaping alone (:meth:`shape`), no poses (the twin's servo
        # actuator shapes its targets exactly as the streamer does).
        self.limits = limits
        self.geometry = geometry
        self._home = None if geometry is None else geometry.home_tcp_pose[:3].copy()
        self.tilt = (float(initial_tilt_rad[0]), float(initial_tilt_rad[1]))
        self.rate = (0.0, 0.0)
        self._last_target = self.tilt
        self.rejected = 0          # non-finite requests replaced by a hold
        self.limited = 0           # requests changed by clamping or rate/accel limits
        self.poses_checked = 0

    def reset(self, tilt_rad: tuple[float, float]) -> None:
        """Re-anchor on the tilt the arm really has (e.g. after a reconnect)."""
        self.tilt = (float(tilt_rad[0]), float(tilt_rad[1]))
        self.rate = (0.0, 0.0)
        self._last_target = self.tilt

    def shape(self, target_rad: tuple[float, float], dt_s: float) -> tuple[float, float]:
        """The tilt to send now, ``dt_s`` (s, real elapsed time) after the previous one.

        The target is clamped to the inclination limit (and the per-axis one); the tilt then
        moves towards it along the straight line at a speed (norm of the tilt rate) no more
        than the rate limit and than the speed from which it can still stop at the target under
        the acceleration limit (discrete braking curve); the change of the rate vector is
        limited by the acceleration limit. So the plate approaches a target without overshoot,
        never leans more than the limit and never jerks harder than allowed.
        """
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise SafetyError(f"shape() needs a positive time step, got {dt_s!r}")
        if len(target_rad) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in target_rad):
            self.rejected += 1
            target_rad = self._last_target
        lim = self.limits
        a_dt = lim.max_accel_rad_s2 * dt_s
        want = clamp_inclination((float(target_rad[0]), float(target_rad[1])), lim.max_tilt_rad,
                                 lim.max_tilt_axis_rad)
        ex, ey = want[0] - self.tilt[0], want[1] - self.tilt[1]
        dist = math.hypot(ex, ey)
        if dist > 0.0:
            speed = min(lim.max_rate_rad_s, _braking_rate(dist, a_dt, dt_s), dist / dt_s)
            vx, vy = ex / dist * speed, ey / dist * speed
        else:
            vx = vy = 0.0
        dvx, dvy = vx - self.rate[0], vy - self.rate[1]
        dv = math.hypot(dvx, dvy)
        if dv > a_dt:
            dvx, dvy = dvx * a_dt / dv, dvy * a_dt / dv
        vx, vy = self.rate[0] + dvx, self.rate[1] + dvy
        # (|v| <= the rate limit: it lies between the last rate and the wanted one, both within.)
        new = clamp_inclination((self.tilt[0] + vx * dt_s, self.tilt[1] + vy * dt_s), lim.max_tilt_rad,
                                lim.max_tilt_axis_rad)
        step = math.hypot(new[0] - self.tilt[0], new[1] - self.tilt[1])
        if step > lim.max_rate_rad_s * dt_s:
            # The clamp moved the point; the allowed set is convex (for limits below 45 deg), so
            # shortening the step towards it stays inside.
            k = lim.max_rate_rad_s * dt_s / step
            new = (self.tilt[0] + (new[0] - self.tilt[0]) * k, self.tilt[1] + (new[1] - self.tilt[1]) * k)
        if abs(new[0] - float(target_rad[0])) > 1e-12 or abs(new[1] - float(target_rad[1])) > 1e-12:
            self.limited += 1
        self._last_target = (float(target_rad[0]), float(target_rad[1]))
        self.rate = ((new[0] - self.tilt[0]) / dt_s, (new[1] - self.tilt[1]) / dt_s)
        self.tilt = (new[0], new[1])
        return self.tilt

    def scale_last_step(self, factor: float, dt_s: float, previous: tuple[float, float]) -> tuple[float, float]:
        """Shorten the step just taken from ``previous`` to ``factor`` of itself (the joint-speed
        check found it too fast for the arm); returns the new tilt."""
        f = min(1.0, max(0.0, factor))
        new = (previous[0] + (self.tilt[0] - previous[0]) * f, previous[1] + (self.tilt[1] - previous[1]) * f)
        self.rate = ((new[0] - previous[0]) / dt_s, (new[1] - previous[1]) / dt_s)
        self.tilt = new
        return new

    def pose(self, tilt_rad: tuple[float, float]) -> Pose6:
        """The TCP pose for a (shaped) tilt, checked; raises SafetyError if it is outside."""
        if self.geometry is None:
            raise SafetyError("this envelope has no plate geometry: it shapes tilts only")
        pose = self.geometry.tcp_pose(tilt_rad[0], tilt_rad[1])
        self.check_pose(pose)
        return pose

    def check_pose(self, pose: Pose6) -> None:
        if self._home is None:
            raise SafetyError("this envelope has no plate geometry: it shapes tilts only")
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            raise SafetyError(f"refusing a pose that is not 6 finite numbers: {p.tolist()}")
        off = p[:3] - self._home
        half = self.limits.workspace_half_m
        for axis, name in enumerate("xyz"):
            if abs(off[axis]) > half[axis]:
                raise SafetyError(f"refusing a pose {1000 * off[axis]:+.1f} mm from home along base {name} "
                                  f"(workspace box +-{1000 * half[axis]:.0f} mm): check the tool offset and home pose")
        tx, ty = self.geometry.tilt_of_tcp_pose(p)
        limit = self.limits.max_tilt_rad + self.limits.tilt_margin_rad
        axis = self.limits.max_tilt_axis_rad + self.limits.tilt_margin_rad
        incl = inclination_rad((tx, ty))
        if incl > limit or abs(tx) > axis or abs(ty) > axis:
            raise SafetyError(f"refusing a pose that tilts the plate ({math.degrees(tx):.2f}, "
                              f"{math.degrees(ty):.2f}) deg, an inclination of {math.degrees(incl):.2f} deg, beyond the "
                              f"{math.degrees(self.limits.max_tilt_rad):g} deg limit")
        self.poses_checked += 1

    def extreme_poses(self) -> list[Pose6]:
        """Poses on the edge of the tilt envelope (the limit's circle of inclination, every 45
        deg, clamped to the per-axis limit) and home, for isPoseWithinSafetyLimits before the
        run starts."""
        m = self.limits.max_tilt_rad
        out = [self.geometry.tcp_pose(0.0, 0.0)]
        for k in range(8):
            a = k * math.pi / 4
            sx, sy = math.sin(m) * math.cos(a), math.sin(m) * math.sin(a)
            t = clamp_inclination((math.asin(sx), math.asin(sy)), m, self.limits.max_tilt_axis_rad)
            out.append(self.geometry.tcp_pose(*t))
        return out
