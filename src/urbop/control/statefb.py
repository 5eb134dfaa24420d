"""State feedback: pole placement (continuous, as the dedicated-rig paper) and discrete LQR on
the arm's delayed discrete model, both fed by the Kalman filter with latency compensation.

Design functions are pure and return values; :class:`StateFeedbackController` holds the
run-time state (filter, tilt timeline, past targets).

**place** -- ``K = place(A, B, poles)`` on one axis of eqs. 19-20 (``x'' = b tilt``), as the
paper did (poles [-1, -2] with ``b = 5/7 g`` give its eq. 21). A continuous law needs the tilt
to follow ``-K x`` at once; the arm instead ramps to a target after a pick-up. The controller
therefore applies the law at the middle of the move that its command will make (pick-up +
latency + half the move time, or + the servo lookahead), on the state predicted to then, and
accounts for its own move's effect up to that instant exactly (a linear equation in the new
target).

**lqr** -- ``K = dlqr(model, Q, R)`` on :func:`urbop.control.model.move_model` /
:func:`servo_model` sampled at the pick-ups, with the actuator latency as delay. The camera
latency and the wait from the newest frame to the pick-up (different for every frame) are
covered by predicting the estimate to the pick-up instant, which is what the delayed model's
transition would do.

Both saturate the command at the tilt limit, add the feed-forward tilt of the set-point path's
acceleration and the tilt that cancels an estimated bias, and level the plate when the ball is
lost.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Sequence

import control
import numpy as np

from urbop.control.actuation import ActuatorTiming, command_knots, committed_knots
from urbop.control.armlag import ArmLatencyLearner
from urbop.control.controller import ControlOutput, Measurement, finite_measurement
from urbop.control.estimator import BallEstimator, EstimatorConfig, TiltTimeline
from urbop.control.model import DiscreteAxisModel, axis_ss, move_model, servo_model
from urbop.control.setpoints import FixedPoint, Setpoint

XY = tuple[float, float]


# -- design (pure) -------------------------------------------------------------------------
def place_gains(b: float, poles: Sequence[float]) -> np.ndarray:
    """``[k_x (rad/m), k_v (rad s/m)]`` placing the closed-loop poles of ``x'' = b u``,
    ``u = -K [x, v]`` at ``poles`` (1/s), by ``control.place``."""
    if len(poles) != 2:
        raise ValueError(f"one axis has two poles, got {list(poles)}")
    if any(p >= 0 for p in poles):
        raise ValueError(f"poles must be negative (stable), got {list(poles)}")
    sys = axis_ss(b)
    return np.asarray(control.place(sys.A, sys.B, list(poles)), dtype=float)[0]


def arm_model(b: float, timing: ActuatorTiming) -> DiscreteAxisModel:
    """The axis sampled at the arm's pick-ups, the actuator latency as delay."""
    if timing.mode == "move":
        return move_model(b, timing.period_s, timing.move_time_s, timing.latency_s)
    return servo_model(b, timing.period_s, timing.lookahead_s, timing.latency_s)


@dataclass(frozen=True)
class LqrDesign:
    model: DiscreteAxisModel
    K: np.ndarray            # (n,) on the model's state
    S: np.ndarray            # Riccati solution
    poles: np.ndarray        # closed-loop eigenvalues (z-plane)
    q_pos: float
    q_vel: float
    r_tilt: float


def lqr_design(model: DiscreteAxisModel, q_pos: float, q_vel: float, r_tilt: float) -> LqrDesign:
    """``control.dlqr`` with ``Q = diag(q_pos, q_vel, 0, ...)`` (1/m^2, s^2/m^2) and ``R = r_tilt``
    (1/rad^2) on the discrete model."""
    if q_pos <= 0 or q_vel < 0 or r_tilt <= 0:
        raise ValueError(f"LQR weights: q_pos > 0, q_vel >= 0, r_tilt > 0; got {q_pos}, {q_vel}, {r_tilt}")
    n = model.n_states
    Q = np.zeros((n, n))
    Q[0, 0], Q[1, 1] = q_pos, q_vel
    K, S, E = control.dlqr(model.A, model.B, Q, np.array([[r_tilt]]))
    return LqrDesign(model, np.asarray(K, dtype=float)[0], np.asarray(S), np.asarray(E), q_pos, q_vel, r_tilt)


def ldp_lsq(R_inv: np.ndarray, GR_inv: np.ndarray, c: np.ndarray, h: np.ndarray) -> np.ndarray | None:
    """``min |R u - c|^2`` subject to ``G u <= h``, for upper-triangular invertible ``R``.

    By the substitution ``y = R u - c`` it is the least-distance problem ``min |y|`` with
    ``-G R^-1 y >= G R^-1 c - h``, solved as non-negative least squares (Lawson and Hanson,
    Solving Least Squares Problems, ch. 23) with ``scipy.optimize.nnls``. Returns None if
    the constraints cannot all hold.
    """
    from scipy.optimize import nnls

    E = -GR_inv
    f = GR_inv @ c - h
    n = E.shape[1]
    A = np.vstack([E.T, f[None, :]])
    e = np.zeros(n + 1)
    e[n] = 1.0
    lam, _ = nnls(A, e, maxiter=50 * A.shape[1])
    r = A @ lam - e
    if abs(r[n]) < 1e-12:
        return None
    y = -r[:n] / r[n]
    return R_inv @ (y + c)


@dataclass(frozen=True)
class ConstrainedLqr:
    """The LQR cost over ``n_moves`` pick-ups with the arm's limits as hard constraints, and
    the dlqr cost-to-go ``S`` after them (so it equals plain LQR whenever none is active).

    Constraints per planned target ``u_i``: the tilt limit (a box, given per call because
    feed-forward and integral action take part of it), and the rate limit where it could bind:
    in servo mode the arm turns at ``(u - tilt) / lookahead``, so ``|u_i - tilt_i| <= rate
    lookahead`` keeps it within its rate limit and the linear model exact; in move mode
    ``|u_i - u_{i-1}| <= rate move_time``. Cost ``|M u - (-Mz z0 - Md d)|^2``; solved by
    :func:`ldp_lsq`.
    """

    n_moves: int
    M: np.ndarray            # (rows, n_moves)
    Mz: np.ndarray           # (rows, n_states)
    Md: np.ndarray           # (rows, n_moves): a known acceleration per period (m/s^2)
    traj_u: np.ndarray       # (n_moves, n_moves): velocity at the start of each period ...
    traj_z: np.ndarray       # (n_moves, n_states)  ... from u and z0 ...
    traj_d: np.ndarray       # (n_moves, n_moves)   ... and the known accelerations
    Q_t: np.ndarray          # Q^T of M = Q R
    R_inv: np.ndarray
    G: np.ndarray            # rate rows: G_rate u <= rate_h + rate_Hz z0 (box rows added per call)
    rate_h: np.ndarray
    rate_Hz: np.ndarray

    @classmethod
    def build(cls, design: LqrDesign, n_moves: int, timing: ActuatorTiming | None = None) -> "ConstrainedLqr":
        if n_moves < 1:
            raise ValueError(f"n_moves must be >= 1, got {n_moves}")
        A, B = design.model.A, design.model.B
        n = A.shape[0]
        T = design.model.dt_s
        # A constant acceleration d over one period moves [x, v] by [d T^2 / 2, d T].
        E = np.zeros((n, 1))
        E[0, 0], E[1, 0] = 0.5 * T * T, T
        Q = np.zeros((n, n))
        Q[0, 0], Q[1, 1] = design.q_pos, design.q_vel
        wq = np.sqrt(Q)
        # S is symmetric positive semi-definite; a tiny ridge makes its Cholesky factor exist.
        ws = np.linalg.cholesky(design.S + 1e-12 * np.eye(n)).T
        powers = [np.eye(n)]
        for _ in range(n_moves):
            powers.append(A @ powers[-1])
        rows_m, rows_z, rows_d = [], [], []
        tu, tz, td = np.zeros((n_moves, n_moves)), np.zeros((n_moves, n)), np.zeros((n_moves, n_moves))
        gz = [np.zeros((n, n_moves))]          # state i = powers[i] z0 + gz[i] u
        for i in range(1, n_moves + 1):
            g = np.zeros((n, n_moves))
            gd = np.zeros((n, n_moves))
            for j in range(i):
                g[:, j] = (powers[i - 1 - j] @ B)[:, 0]
                gd[:, j] = (powers[i - 1 - j] @ E)[:, 0]
            gz.append(g)
            w = wq if i < n_moves else ws
            rows_m.append(w @ g)
            rows_z.append(w @ powers[i])
            rows_d.append(w @ gd)
            if i < n_moves:
                tu[i], tz[i], td[i] = g[1], powers[i][1], gd[1]
        tz[0] = powers[0][1]
        rows_m.append(math.sqrt(design.r_tilt) * np.eye(n_moves))
        rows_z.append(np.zeros((n_moves, n)))
        rows_d.append(np.zeros((n_moves, n_moves)))
        M = np.vstack(rows_m)
        q, r = np.linalg.qr(M)
        # Rate rows.
        g_rows, h_rows, hz_rows = [], [], []
        if timing is not None and timing.max_rate_rad_s > 0:
            span = 2.0 * timing.max_tilt_rad
            model = design.model
            if timing.mode == "servo" and model.has_tilt_state and timing.max_rate_rad_s * timing.lookahead_s < span:
                rho = timing.max_rate_rad_s * timing.lookahead_s
                for i in range(n_moves):
                    e_u = np.zeros(n_moves)
                    e_u[i] = 1.0
                    diff_u = e_u - gz[i][2]          # u_i - tilt_i, the u part
                    diff_z = -powers[i][2]           # ... and the z0 part
                    g_rows += [diff_u, -diff_u]
                    h_rows += [rho, rho]
                    hz_rows += [-diff_z, diff_z]
            elif timing.mode == "move" and timing.max_rate_rad_s * timing.move_time_s < span:
                rho = timing.max_rate_rad_s * max(timing.move_time_s, 1e-9)
                for i in range(n_moves):
                    diff_u = np.zeros(n_moves)
                    diff_u[i] = 1.0
                    diff_z = np.zeros(n)
                    if i == 0:
                        diff_z[2] = -1.0             # u_0 - u_{-1}, u_{-1} = z0[2]
                    else:
                        diff_u[i - 1] = -1.0
                    g_rows += [diff_u, -diff_u]
                    h_rows += [rho, rho]
                    hz_rows += [-diff_z, diff_z]
        G = np.array(g_rows).reshape(-1, n_moves)
        return cls(n_moves, M, np.vstack(rows_z), np.vstack(rows_d), tu, tz, td, q.T,
                   np.linalg.inv(r), G, np.array(h_rows, dtype=float), np.array(hz_rows).reshape(-1, n))

    def solve(self, z0: np.ndarray, lo: float, hi: float, d: np.ndarray | None = None) -> np.ndarray:
        """The optimal constrained target sequence from state ``z0`` (targets within
        ``[lo, hi]``), with known accelerations ``d`` (m/s^2, one per period; None: none)."""
        if lo >= hi:
            return np.full(self.n_moves, 0.5 * (lo + hi))
        rhs = -self.Mz @ z0
        if d is not None:
            rhs = rhs - self.Md @ d
        c = self.Q_t @ rhs
        eye = np.eye(self.n_moves)
        box_G = np.vstack([eye, -eye])
        box_h = np.concatenate([np.full(self.n_moves, hi), np.full(self.n_moves, -lo)])
        if len(self.G):
            G = np.vstack([box_G, self.G])
            h = np.concatenate([box_h, self.rate_h + self.rate_Hz @ z0])
            u = ldp_lsq(self.R_inv, G @ self.R_inv, c, h)
            if u is not None:
                return u
            # The rate limit cannot hold from here (the plate is already turning faster
            # than it allows); plan within the tilt limit alone.
        u = ldp_lsq(self.R_inv, box_G @ self.R_inv, c, box_h)
        if u is None:
            raise RuntimeError("the tilt-limit box has no solution; lo < hi was checked")
        return u

    def first_move(self, z0: np.ndarray, lo: float, hi: float,
                   decel_mps2: float = 0.0, speed_scale_mps: float = 0.01) -> float:
        """The first target of the optimal constrained sequence from state ``z0``.

        ``decel_mps2`` is a known deceleration opposing the ball's velocity along this axis
        (its share of the rolling resistance): the plan is solved once with it along the
        present velocity, and once more along the velocities that plan predicts.
        """
        if decel_mps2 <= 0:
            return float(self.solve(z0, lo, hi)[0])
        v0 = float(z0[1])
        d = np.full(self.n_moves, -decel_mps2 * math.tanh(v0 / speed_scale_mps))
        u = self.solve(z0, lo, hi, d)
        v = self.traj_u @ u + self.traj_z @ z0 + self.traj_d @ d
        d = -decel_mps2 * np.tanh(v / speed_scale_mps)
        return float(self.solve(z0, lo, hi, d)[0])


def unit_move_response(b: float, timing: ActuatorTiming, lead_s: float) -> tuple[float, float]:
    """Position (m) and velocity (m/s) at ``lead_s`` after a move from 0 to 1 rad begins
    (linearised, no rate limit): what a new command adds to the state at that instant."""
    unlimited = ActuatorTiming(timing.mode, timing.period_s, timing.move_time_s, timing.latency_s,
                               timing.lookahead_s, 0.0, math.inf)
    t = TiltTimeline()
    t.append(0.0, (0.0, 0.0))
    for when, tilt in command_knots(unlimited, 0.0, (0.0, 0.0), (1.0, 0.0), lead_s):
        t.append(when, tilt)
    (dv, _), (dp, _) = t.drive_integrals(0.0, lead_s, b, linear=True)
    return dp, dv



def servo_step(gap: float, period_s: float, max_rate: float) -> float:
    """How far the live path's sent servo target moves in ``period_s`` towards a request ``gap``
    away (rad): the streamer slews it at ``max_rate`` and stops at the request (the plate
    follows the sent target the arm's lag later, :func:`urbop.control.actuation.servo_arm_lag_s`)."""
    g = abs(gap)
    moved = g if max_rate <= 0 else min(g, max_rate * period_s)
    return math.copysign(moved, gap)


def servo_gap_for(step: float, period_s: float, max_rate: float) -> float:
    """The request (rad from the sent target) that moves the sent target by ``step`` in
    ``period_s``: the step itself, the inverse of :func:`servo_step` where it is reachable (a
    request further off would carry the slew on past the plan); a step beyond the rate's reach
    gets the reach, which keeps the slew at its rate the whole period."""
    if max_rate <= 0:
        return step
    return math.copysign(min(abs(step), max_rate * period_s), step)


# -- run time ------------------------------------------------------------------------------
class StateFeedbackController:
    """``place`` or ``lqr`` with the Kalman filter and latency compensation (see module doc)."""

    def __init__(self, kind: str, b: float, timing: ActuatorTiming, est: EstimatorConfig, *,
                 place_poles: Sequence[float] = (-1.0, -2.0), lqr_weights: tuple[float, float, float] = (300.0, 3.0, 1.0),
                 setpoint: Setpoint | None = None, friction_compensation: bool = True,
                 lqr_horizon_s: float = 0.0, rest_band_m: float = 0.0, rest_speed_mps: float = 0.0,
                 stuck_integral_rad_per_m_s: float = 0.0, stuck_integral_limit_rad: float = 0.0,
                 stuck_speed_mps: float = 0.01, stuck_band_m: float = 0.015,
                 friction_cycle_cut: float = 1.0,
                 latency_bank_s: Sequence[float] = (),
                 pickup_period_s: float | None = None, learn_arm_latency: bool = False,
                 arm_latency_max_s: float = 0.25) -> None:
        if kind not in ("place", "lqr", "mpc"):
            raise ValueError(f"kind must be 'place', 'lqr' or 'mpc', got {kind!r}")
        if kind == "mpc" and timing.mode != "servo":
            raise ValueError("kind 'mpc' plans the streamed (servo) mode; in move mode the lqr's plan "
                             "already has the rate limit exactly")
        self.name = kind
        self.b = b
        self.timing = timing
        self._timing0 = timing
        self.est_cfg = est
        self.max_tilt = timing.max_tilt_rad
        self.setpoint: Setpoint = setpoint or FixedPoint()
        self._place_poles = place_poles
        self._lqr_weights = lqr_weights
        self._lqr_horizon_s = lqr_horizon_s
        self._designs: dict[float, tuple] = {}
        # A move-mode arm's latency, learned from its readbacks (lqr, place; see control/armlag.py).
        self.arm_learner: ArmLatencyLearner | None = None
        if learn_arm_latency and timing.mode == "move" and kind in ("lqr", "place"):
            self.arm_learner = ArmLatencyLearner(timing.latency_s, timing.move_time_s, timing.max_rate_rad_s,
                                                 arm_latency_max_s)
        if kind in ("place", "lqr"):
            self._use_design(timing)
        elif kind == "mpc":
            # The plan's decision is the tilt at the end of each period, reached by a ramp from
            # where it is (a move of one period, no delay: the state is predicted to the
            # instant the command takes effect); the rate limit is |u_i - u_(i-1)| <= rate T,
            # with the rate the live streamer slews its sent target at, and the command sent is
            # the request that moves the sent target that far in the period (:func:`servo_gap_for`);
            # the plate follows the sent target the arm's lag later (``timing.latency_s``, see
            # :func:`urbop.control.actuation.servo_slew_timing`).
            T = timing.period_s
            ramp = dataclasses.replace(timing, mode="move", move_time_s=T, latency_s=0.0)
            self.design = lqr_design(move_model(b, T, T, 0.0), *lqr_weights)
            self.K = self.design.K
            self.lead_s = 0.0
            n_moves = max(1, math.ceil(lqr_horizon_s / T - 1e-9)) if lqr_horizon_s > 0 else 1
            self.constrained = ConstrainedLqr.build(self.design, n_moves, ramp)
        self.friction_compensation = friction_compensation
        self.rest_band_m = rest_band_m
        self.rest_speed_mps = rest_speed_mps
        self.stuck_gain = stuck_integral_rad_per_m_s
        self.stuck_limit = stuck_integral_limit_rad
        self.stuck_speed_mps = stuck_speed_mps
        self.stuck_band_m = stuck_band_m
        self.friction_cycle_cut = friction_cycle_cut
        # The streamer's own pick-up period (servo mode may stream faster than the frames come):
        # the mpc holds each target from its pick-up to the pick-up after the next frame.
        self.pickup_period_s = pickup_period_s if pickup_period_s else timing.period_s
        # A bank of filters that differ only in how much more camera latency than configured
        # they assume (the first assumes none more); the one whose detections surprise it least
        # (normalised innovations, smoothed over ~0.7 s) is the one the controller uses.
        self._bank = [(0.0, BallEstimator(est))] + [(float(x), BallEstimator(est)) for x in latency_bank_s if x > 0]
        self._chosen = 0
        self.timeline = TiltTimeline()
        self.reset()

    def _use_design(self, timing: ActuatorTiming) -> None:
        """The place or lqr design for ``timing`` (its arm latency), built once per latency."""
        key = round(timing.latency_s, 4)
        if key not in self._designs:
            b = self.b
            if self.name == "place":
                poles = tuple(float(p) for p in self._place_poles)
                lead = timing.move_time_s / 2.0 if timing.mode == "move" else timing.lookahead_s
                self._designs[key] = (poles, place_gains(b, poles), lead, unit_move_response(b, timing, lead), None, None)
            else:
                design = lqr_design(arm_model(b, timing), *self._lqr_weights)
                h = self._lqr_horizon_s
                n_moves = math.ceil(h / timing.period_s - 1e-9) if h > 0 else 0
                constrained = ConstrainedLqr.build(design, n_moves, timing) if n_moves else None
                self._designs[key] = (None, design.K, 0.0, None, design, constrained)
        poles, K, lead, g, design, constrained = self._designs[key]
        if poles is not None:
            self.poles = poles
            self._g = g
        self.K, self.lead_s = K, lead
        self.design: LqrDesign | None = design
        self.constrained: ConstrainedLqr | None = constrained
        self.timing = timing

    def _learn_arm_latency(self, now: float, applied: XY, target, taken) -> None:
        new = self.arm_learner.observe(now, applied, target, taken)
        if new is not None:
            self._use_design(dataclasses.replace(self._timing0, latency_s=new))

    def reset(self) -> None:
        if self.arm_learner is not None:
            # A run starts from the configured latency (each run's result its own).
            self.arm_learner = ArmLatencyLearner(self._timing0.latency_s, self._timing0.move_time_s,
                                                 self._timing0.max_rate_rad_s, float(self.arm_learner.grid[-1]))
            self._use_design(self._timing0)
        for _, e in self._bank:
            e.reset()
        self._chosen = 0
        self._nis = [math.nan] * len(self._bank)
        self.timeline.reset()
        self._t0: float | None = None
        self._targets: list[tuple[float, XY]] = []    # (taken at, target) of the arm
        self._ff_by_pickup: list[tuple[float, XY]] = []  # feed-forward tilt of each decision
        self.decisions = 0
        self._last_out = ControlOutput((0.0, 0.0), (math.nan, math.nan), (math.nan, math.nan))
        self.rejected = 0
        self._stuck = [0.0, 0.0]          # the learned tilt offset (rad), see _stuck_offset
        self._stuck_t: float | None = None
        self._side = [0, 0]               # per axis: which side of the set-point the ball is on (_watch_cycles)
        self._peak = [0.0, 0.0]           # ... how far off it the ball got on that side
        self._crossings = [0, 0]
        self.friction_scale = 1.0         # the modelled rolling resistance's factor, 1 until a cycle cuts it
        self.friction_cuts = 0

    def update(self, meas: Measurement) -> ControlOutput:
        checked = finite_measurement(meas)
        if checked is None:
            # Non-finite times or tilts: refused whole, the estimator and timeline untouched.
            self.rejected += 1
            return self._last_out
        self._last_out = self._update(checked)
        return self._last_out

    def _update(self, meas: Measurement) -> ControlOutput:
        now = meas.t_s if meas.now_s is None else meas.now_s
        if self._t0 is None:
            self._t0 = meas.t_s
        applied = (float(meas.applied_tilt_rad[0]), float(meas.applied_tilt_rad[1]))
        target = meas.target_tilt_rad
        taken = meas.target_taken_s
        if target is not None and taken is not None and (not self._targets or taken > self._targets[-1][0] + 1e-9):
            self._targets.append((taken, (float(target[0]), float(target[1]))))
            del self._targets[:-4]
        if self.arm_learner is not None:
            self._learn_arm_latency(now, applied, target, taken)
        # The tilt timeline: what the arm did up to now (the previous plan, ending at the
        # readback), then what it is committed to until the next pick-up takes effect.
        self.timeline.set_from(now, applied)
        pickup = meas.next_pickup_s if meas.next_pickup_s is not None else now
        pickup = max(pickup, now)
        t_eff = pickup + self.timing.latency_s
        for when, tilt in committed_knots(self.timing, now, applied, target, taken, t_eff):
            if when > now:
                self.timeline.append(when, tilt)
        self._update_bank(meas, now)
        if self.estimator.lost(now) or self.estimator.t_s is None:
            # No ball (or a stale one): level the plate; the next detection starts a new track.
            return ControlOutput((0.0, 0.0), (math.nan, math.nan), (math.nan, math.nan))
        est_now = self.estimator.state()
        u_from = self.timeline.at(t_eff)
        offset = self._stuck_offset(now, est_now)
        # The learned offset stands in for a force the model does not know: lqr and mpc take it
        # as part of the feed-forward, so that their tilt states (the plate's tilt, the moves
        # before) are measured from it. Added after the plan, as before 2026-12-25, the plate's
        # offset tilt read to them as a deviation to undo: the LQR commanded up to 1.3 deg away
        # from a ball held 5 mm short, against the integral. place has no tilt state.
        if self.name == "lqr":
            raw = self._lqr_command(pickup, t_eff, u_from, offset)
        elif self.name == "mpc":
            raw = self._mpc_command(now, pickup, t_eff, u_from, offset)
        else:
            raw = self._place_command(t_eff, u_from)
            raw = (raw[0] + offset[0], raw[1] + offset[1])
        self._watch_cycles(now, est_now)
        cmd = (min(self.max_tilt, max(-self.max_tilt, raw[0])), min(self.max_tilt, max(-self.max_tilt, raw[1])))
        if self._at_rest(now, est_now):
            # The ball sits (rolling resistance holds it) close enough to a fixed set-point: a
            # plate that is level for it (the feed-forward cancels an estimated bias) keeps it
            # there; commanding more only makes the plate hunt.
            ff = self._ff_tilt(now, est_now.bias_mps2, (0.0, 0.0))
            ff = (ff[0] + offset[0], ff[1] + offset[1])
            cmd = (min(self.max_tilt, max(-self.max_tilt, ff[0])), min(self.max_tilt, max(-self.max_tilt, ff[1])))
        self.decisions += 1
        horizon = self.timing.period_s
        for when, tilt in command_knots(self.timing, t_eff, u_from, cmd, horizon):
            if when > (self.timeline.last_time_s or -math.inf):
                self.timeline.append(when, tilt)
        # Forget what no prediction will need again.
        oldest = min((e.t_s for _, e in self._bank if e.t_s is not None), default=now)
        self.timeline.prune_before(min(oldest, now) - 0.05)
        return ControlOutput(cmd, est_now.pos_m, est_now.vel_mps)

    BANK_ALPHA = 0.05          # the innovations' smoothing per detection (~0.7 s at 30 Hz)
    BANK_SWITCH_RATIO = 0.7    # switch filters when another is this much less surprised (0.5, 0.35: slower
                               # to leave a wrong latency, camera 100 ms then 2.1-3.0 s)

    @property
    def estimator(self) -> BallEstimator:
        return self._bank[self._chosen][1]

    @property
    def assumed_extra_latency_s(self) -> float:
        """How much more camera latency than configured the filter in use assumes."""
        return self._bank[self._chosen][0]

    def _update_bank(self, meas: Measurement, now: float) -> None:
        alpha = self.BANK_ALPHA
        for i, (extra, e) in enumerate(self._bank):
            status = e.update(meas.t_s - extra, meas.xy_m, self.timeline, now)
            if status == "start":
                self._nis[i] = math.nan           # a new track: every filter starts afresh
                continue
            if status == "accepted" and e.last_d2 is not None:
                d2 = min(e.last_d2, 50.0)         # one wild frame must not decide it
            elif status in ("outlier", "restart"):
                d2 = 50.0                         # a filter that had to reject or restart was wrong
            else:
                continue
            prev = self._nis[i]
            self._nis[i] = d2 if math.isnan(prev) else (1 - alpha) * prev + alpha * d2
        if len(self._bank) > 1:
            cur = self._nis[self._chosen]
            best = min(range(len(self._bank)), key=lambda i: math.inf if math.isnan(self._nis[i]) else self._nis[i])
            if not math.isnan(self._nis[best]) and not math.isnan(cur) and self._nis[best] < self.BANK_SWITCH_RATIO * cur:
                self._chosen = best

    CYCLE_HYSTERESIS_M = 0.002        # the ball changes side of the set-point when it is this far past it
    CYCLE_PEAK_M = (0.005, 0.02)      # a swing that peaked this far off counts as a cycle (nearer: noise; further:
                                      # the loop's own transient)

    def _watch_cycles(self, now: float, est) -> None:
        """Cut the modelled rolling resistance when the ball swings across a fixed set-point.

        The model's rolling resistance is the only thing it assumes that can feed energy into the
        loop: the plan counts on a braking that a plate with less friction does not give, and the
        compensation adds, near rest, negative damping; on a frictionless plate the LQR then keeps
        the ball in a +-10 mm cycle, never in the 5 mm band. That cycle is the signature: the ball
        crosses the set-point after a swing of 5-20 mm (the first crossing, the end of the
        approach, does not count). Each such crossing multiplies the modelled resistance, in every
        filter of the bank and in the plan, by ``friction_cycle_cut``. A plate with more friction
        than modelled stops the ball short instead (no crossing: the stuck integral's case), so
        this never raises it. Kept for the run (the plate does not change); ``reset`` restores it."""
        if self.friction_cycle_cut >= 1.0 or not isinstance(self.setpoint, FixedPoint):
            return
        ref = self.setpoint.at(self._rel(now))
        lo, hi = self.CYCLE_PEAK_M
        for a in (0, 1):
            err = est.pos_m[a] - ref.pos_m[a]
            side = 1 if err > self.CYCLE_HYSTERESIS_M else (-1 if err < -self.CYCLE_HYSTERESIS_M else 0)
            if side and self._side[a] and side != self._side[a]:
                self._crossings[a] += 1
                if self._crossings[a] > 1 and lo < self._peak[a] < hi:
                    self.friction_scale *= self.friction_cycle_cut
                    self.friction_cuts += 1
                    for _, e in self._bank:
                        e.friction_scale = self.friction_scale
                self._peak[a] = 0.0
            if side:
                self._side[a] = side
            self._peak[a] = max(self._peak[a], abs(err))

    def _stuck_offset(self, now: float, est) -> XY:
        """A tilt offset integrated from the position error only while the ball is (nearly) at
        rest off a fixed set-point: it breaks a ball free that more rolling resistance than the
        model knows holds short of the set-point, and learns a plate that is not quite level.
        Frozen while the ball rolls, so it cannot wind up against the linear loop's own motion
        (no limit cycle from it there) or mistake a wrong inertia for a slope."""
        dt = 0.0 if self._stuck_t is None else max(0.0, now - self._stuck_t)
        self._stuck_t = now
        if self.stuck_gain <= 0 or not isinstance(self.setpoint, FixedPoint):
            return (self._stuck[0], self._stuck[1])
        if math.hypot(*est.vel_mps) < self.stuck_speed_mps:
            ref = self.setpoint.at(self._rel(now))
            for a in (0, 1):
                err = est.pos_m[a] - ref.pos_m[a]
                # Only near the set-point: a ball at rest far away (held before release) is
                # the loop's job, not a stuck one.
                if self.rest_band_m < abs(err) < self.stuck_band_m:
                    v = self._stuck[a] - self.stuck_gain * err * dt
                    self._stuck[a] = min(self.stuck_limit, max(-self.stuck_limit, v))
        return (self._stuck[0], self._stuck[1])

    def _at_rest(self, now: float, est) -> bool:
        if self.rest_band_m <= 0 or not isinstance(self.setpoint, FixedPoint):
            return False
        ref = self.setpoint.at(self._rel(now))
        dist = math.hypot(est.pos_m[0] - ref.pos_m[0], est.pos_m[1] - ref.pos_m[1])
        return dist <= self.rest_band_m and math.hypot(*est.vel_mps) <= self.rest_speed_mps

    def _rel(self, t_s: float) -> float:
        return t_s - (self._t0 or 0.0)

    def _ff_tilt(self, t_s: float, bias: XY, vel: XY) -> XY:
        """Feed-forward tilt: what the path's acceleration needs, minus the estimated bias,
        plus (with friction compensation) what cancels the modelled rolling resistance for a
        ball moving at ``vel``, so the linear design sees the frictionless plant it assumes."""
        acc = self.setpoint.at(self._rel(t_s)).acc_mps2
        out = []
        roll = (0.0, 0.0)
        if self.friction_compensation and self.constrained is None:
            # (The constrained LQR plans with the friction instead.)
            roll = self.estimator.rolling(vel[0], vel[1])
        b = self.b * self.estimator.gain_scale()
        for a in (0, 1):
            need = acc[a] - bias[a] - roll[a]
            out.append(math.asin(max(-1.0, min(1.0, need / b))))
        return (out[0], out[1])

    def _decel_shares(self, vel: XY) -> XY:
        """Each axis's share of the rolling resistance the plan models, by the direction of travel."""
        c = self.estimator.friction_decel() if self.friction_compensation else 0.0
        speed = math.hypot(*vel)
        if speed > 1e-9:
            return (c * abs(vel[0]) / speed, c * abs(vel[1]) / speed)
        return (c / math.sqrt(2.0), c / math.sqrt(2.0))

    def _lqr_command(self, pickup: float, t_eff: float, u_from: XY, offset: XY = (0.0, 0.0)) -> XY:
        st = self.estimator.predict(pickup, self.timeline)
        ref = self.setpoint.at(self._rel(pickup))
        model = self.design.model
        ff = self._ff_tilt(pickup + self.timing.latency_s + self.timing.period_s / 2.0, st.bias_mps2, st.vel_mps)
        ff = (ff[0] + offset[0], ff[1] + offset[1])
        ff_prev = next((f for when, f in reversed(self._ff_by_pickup) if when < pickup - 1e-9), ff)
        past = self._past_targets(pickup, model.n_past, u_from)
        tilt_now = self.timeline.at(pickup)
        decel = self._decel_shares(st.vel_mps)
        # The design's plant is b tilt; with a learned scale k of b it is designed for the tilt
        # times k, and the move asked of the arm is the design's divided by k.
        kap = self.estimator.gain_scale()
        cmd = []
        for a in (0, 1):
            z = [st.pos_m[a] - ref.pos_m[a], st.vel_mps[a] - ref.vel_mps[a]]
            if model.has_tilt_state:
                z.append(kap * (tilt_now[a] - ff_prev[a]))
            z.extend(kap * (p[a] - ff_prev[a]) for p in past)
            zv = np.asarray(z)
            if self.constrained is not None:
                # The bound on the feedback part: the tilt limit less the feed-forward.
                offset = ff[a]
                u = self.constrained.first_move(zv, kap * (-self.max_tilt - offset), kap * (self.max_tilt - offset),
                                                decel[a], self.est_cfg.rolling_speed_mps) / kap
            else:
                u = -float(self.K @ zv) / kap
            cmd.append(ff[a] + u)
        if self._ff_by_pickup and abs(self._ff_by_pickup[-1][0] - pickup) < 1e-9:
            self._ff_by_pickup[-1] = (pickup, ff)
        else:
            self._ff_by_pickup.append((pickup, ff))
            del self._ff_by_pickup[:-3]
        return (cmd[0], cmd[1])

    def _mpc_command(self, now: float, pickup: float, t_eff: float, u_from: XY, offset: XY = (0.0, 0.0)) -> XY:
        """The servo target for the plan of tilts at the end of each period (see __init__).

        The target acts from ``t_eff`` until the next frame's command takes effect: the first
        pick-up after the next frame arrives (one frame period from now), on the streamer's
        pick-up grid. With pick-ups faster than the frames that hold is 32 or 40 ms at 125 Hz,
        not the plan's 33.3 ms; the step asked of the arm is the plan's ramp over that hold."""
        T = self.timing.period_s
        P = self.pickup_period_s
        k = max(0, math.ceil((now + T - pickup) / P - 1e-9))
        hold = max(P, pickup + k * P - pickup) if P < T - 1e-9 else T
        st = self.estimator.predict(t_eff, self.timeline)
        ref = self.setpoint.at(self._rel(t_eff))
        ff = self._ff_tilt(t_eff + T / 2.0, st.bias_mps2, st.vel_mps)
        ff = (ff[0] + offset[0], ff[1] + offset[1])
        decel = self._decel_shares(st.vel_mps)
        kap = self.estimator.gain_scale()      # as in _lqr_command
        cmd = []
        for a in (0, 1):
            z = np.array([st.pos_m[a] - ref.pos_m[a], st.vel_mps[a] - ref.vel_mps[a], kap * (u_from[a] - ff[a])])
            u = ff[a] + self.constrained.first_move(z, kap * (-self.max_tilt - ff[a]), kap * (self.max_tilt - ff[a]),
                                                    decel[a], self.est_cfg.rolling_speed_mps) / kap
            gap = servo_gap_for((u - u_from[a]) * hold / T, hold, self.timing.max_rate_rad_s)
            cmd.append(u_from[a] + gap)
        return (cmd[0], cmd[1])

    def _past_targets(self, pickup: float, n: int, u_from: XY) -> list[XY]:
        """``u_{k-1}, ..., u_{k-n}``: the targets taken before this pick-up, newest first.

        In move mode the newest is where the plate will be when the move starts (the
        timeline's value, which also reflects a move cut short); in servo mode it is the
        target being tracked.
        """
        taken = [t for when, t in reversed(self._targets) if when < pickup - 1e-9]
        if self.timing.mode == "move":
            past = [u_from] + taken[1:]
        else:
            past = taken or [u_from]
        while len(past) < n:
            past.append(past[-1])
        return past[:n]

    def _place_command(self, t_eff: float, u_from: XY) -> XY:
        t_c = t_eff + self.lead_s
        # The state at t_c if the plate held u_from after t_eff ...
        hold = self.timeline.copy_until(t_eff)
        st = self.estimator.predict(t_c, hold)
        ref = self.setpoint.at(self._rel(t_c))
        ff = self._ff_tilt(t_c, st.bias_mps2, st.vel_mps)
        kap = self.estimator.gain_scale()      # a learned scale of b: the plant's response is k times
        gp, gv = kap * self._g[0], kap * self._g[1]
        kx, kv = float(self.K[0]) / kap, float(self.K[1]) / kap
        cmd = []
        for a in (0, 1):
            ex = st.pos_m[a] - ref.pos_m[a]
            ev = st.vel_mps[a] - ref.vel_mps[a]
            # ... plus the effect of moving to u instead: u = ff - K (e + g (u - u_from)).
            u = (ff[a] - kx * (ex - gp * u_from[a]) - kv * (ev - gv * u_from[a])) / (1.0 + kx * gp + kv * gv)
            cmd.append(u)
        return (cmd[0], cmd[1])

    def describe(self) -> dict[str, Any]:
        e = self.est_cfg
        d: dict[str, Any] = {"type": self.name}
        if self.name == "mpc":
            d["plan"] = ("tilt at the end of each period (a ramp per period, |step| <= rate x period) over "
                         f"{self.constrained.n_moves} periods, sent as the servo target that turns the arm so far")
        if self.name == "place":
            d["gains"] = {"kx_rad_per_m": float(self.K[0]), "kv_rad_s_per_m": float(self.K[1])}
            d["poles_per_s"] = list(self.poles)
            d["applied_at"] = f"pick-up + latency + {self.lead_s:g} s (middle of the move)"
        else:
            names = list(self.design.model.sys.state_labels)
            d["gains"] = {}
            for name, k in zip(names, self.K):
                key = {"x": "kx_rad_per_m", "v": "kv_rad_s_per_m", "tilt": "ktilt"}.get(name, "k" + name.replace("u_k-", "u"))
                d["gains"][key] = float(k)
            d["weights"] = {"q_pos_per_m2": self.design.q_pos, "q_vel_s2_per_m2": self.design.q_vel,
                            "r_per_rad2": self.design.r_tilt}
            d["model"] = {"mode": self.design.model.mode, "dt_s": self.design.model.dt_s,
                          "delay_s": self.design.model.delay_s, "states": names}
            d["closed_loop_poles_z"] = [[float(p.real), float(p.imag)] for p in self.design.poles]
            d["constrained_moves"] = self.constrained.n_moves if self.constrained is not None else 0
        d["max_tilt_rad"] = self.max_tilt
        d["b_mps2_per_rad"] = self.b
        d["actuator"] = self.timing.describe()
        d["estimator"] = {"meas_sigma_m": e.meas_sigma_m, "accel_sigma_mps2": e.accel_sigma_mps2,
                          "gate_sigma": e.gate_sigma, "bias": e.estimate_bias,
                          "rolling_decel_mps2": e.rolling_decel_mps2, "lost_timeout_s": e.lost_timeout_s,
                          "accepted": self.estimator.accepted, "outliers": self.estimator.outliers,
                          "restarts": self.estimator.restarts,
                          # what the filter in use has learned (with the run's end: what a real rig is like)
                          "learned": {"camera_latency_extra_s": self.assumed_extra_latency_s,
                                      "latency_bank_s": [x for x, _ in self._bank],
                                      "gain_scale": self.estimator.gain_scale() if e.estimate_gain else None,
                                      "rolling_decel_mps2": self.estimator.friction_decel() if e.estimate_friction else None,
                                      "friction_scale": self.friction_scale,
                                      "friction_cuts": self.friction_cuts,
                                      "arm_latency_s": self.timing.latency_s if self.arm_learner is not None else None,
                                      "arm_latency_fits": (self.arm_learner.fits, self.arm_learner.changes)
                                      if self.arm_learner is not None else None,
                                      "bias_mps2": (list(self.estimator.state().bias_mps2)
                                                    if e.estimate_bias and self.estimator.t_s is not None else None)}}
        d["setpoint"] = self.setpoint.describe()
        return d
