"""Learning the arm's latency in the loop, from what the controller already sees.

Every decision the state-feedback controller makes knows the target the arm took last and when
(the streamer's report) and the tilt the arm reports now. A move-mode arm (``moveL`` at a few
hertz) starts each move a fixed delay after it takes the target; the model assumes
``[actuator] latency_s`` (20 ms, the virtual controller's). A real arm's delay may be several
times that, and a plan that expects the plate to move 80 ms before it does keeps the ball in a
limit cycle (issue 14: an unknown 100 ms held the 5 mm band in half the runs; told the truth,
in all).

:class:`ArmLatencyLearner` keeps the last few seconds of targets and readbacks and, about once
a second, finds the delay that best lines the readbacks up with the modelled moves
(:func:`urbop.control.latency.move_response`, the function ``urbop calibrate latency`` fits on
purpose-made steps) over a grid. It proposes a new latency only when the window holds real
moves, the fit explains them well, and it is clearly better than the latency in use; the
controller then plans with it. Moves the plate does not make (a servo stream, a dry run with no
arm) are not fitted.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

XY = tuple[float, float]


class ArmLatencyLearner:
    EVERY_S = 0.5           # a fit about this often for the first EARLY_FITS fits ...
    EARLY_FITS = 4
    LATER_EVERY_S = 3.0     # ... then this often (an arm's latency does not change; a fit costs ~1 ms)
    WINDOW_S = 3.0          # over the targets of this last stretch
    MIN_TARGETS = 1         # ... at least this many
    MIN_SPAN_RAD = math.radians(0.5)   # ... moving the plate by this much in all (a ball at rest: no fit)
    GRID_S = 0.005          # the latencies tried: 0 to max_s in these steps
    BETTER = 0.6            # a new latency's mean square misfit must be under this share of the current's
    MIN_CHANGE_S = 0.015    # ... and differ from it by at least this
    GOOD_FIT = 0.15         # ... and its rms misfit be under this share of the rms of the moves
    EPS_S = 1e-6            # times this close count as equal (a run's clock is a sum of steps: the same
                            # run computed another way must take the same decisions)

    def __init__(self, latency_s: float, move_time_s: float, max_rate_rad_s: float, max_s: float = 0.25) -> None:
        self.latency_s = float(latency_s)
        self.move_time_s = float(move_time_s)
        self.max_rate = float(max_rate_rad_s) if max_rate_rad_s > 0 else math.inf
        # The longest a move at the rate limit takes beyond move_time_s (a full swing, 2 x 7 deg).
        self.max_rate_move_s = 2 * math.radians(7.0) / self.max_rate if math.isfinite(self.max_rate) else 0.0
        self.grid = np.arange(0.0, max_s + self.GRID_S / 2, self.GRID_S)
        self._targets: deque[tuple[float, XY]] = deque()
        self._reads: deque[tuple[float, XY]] = deque()
        self._next_fit: float | None = None
        self.fits = 0
        self.changes = 0
        self.last_fit: dict[str, float] | None = None

    def observe(self, now_s: float, applied: XY, target: XY | None, taken_s: float | None) -> float | None:
        """One decision's view; returns a new latency when one is learned, else None."""
        if target is not None and taken_s is not None and (not self._targets or taken_s > self._targets[-1][0] + 1e-9):
            self._targets.append((float(taken_s), (float(target[0]), float(target[1]))))
        self._reads.append((float(now_s), (float(applied[0]), float(applied[1]))))
        keep = now_s - self.WINDOW_S - self.grid[-1] - self.move_time_s
        while self._reads and self._reads[0][0] < keep:
            self._reads.popleft()
        while len(self._targets) > 1 and self._targets[1][0] < keep:
            self._targets.popleft()
        if self._next_fit is not None and now_s < self._next_fit - self.EPS_S:
            return None
        # Until a first fit could be made, try at every decision (the run's first move is the
        # one to learn from: the braking that follows it needs the latency); then EVERY_S.
        fit = self._fit(now_s)
        if self.fits:
            self._next_fit = now_s + (self.EVERY_S if self.fits < self.EARLY_FITS else self.LATER_EVERY_S)
        return fit

    def _fit(self, now_s: float) -> float | None:
        d_max = float(self.grid[-1])
        e = self.EPS_S
        tg = [(t, v) for t, v in self._targets if t >= now_s - self.WINDOW_S - e]
        if len(tg) < self.MIN_TARGETS or now_s < tg[0][0] + d_max - e:
            return None               # (every latency tried must have had its first move start)
        cmd_t = np.array([t for t, _ in tg])
        cmd = np.array([v for _, v in tg])                # (n, 2)
        all_t = np.array([t for t, _ in self._reads])
        all_v = np.array([v for _, v in self._reads])
        t0 = float(cmd_t[0])
        # Where the first target's move starts from. If the plate was at rest when that target
        # was taken (no earlier move could still be going on: the run's first target, or one
        # long after the one before), it is the tilt then, whatever the latency, and the fit
        # can use the readbacks from then on: the first move of a run is learned from.
        before = [t for t, _ in self._targets if t < t0 - e]
        near = (all_t >= t0 - 0.1 - e) & (all_t <= t0 + e)
        still = (bool(np.any(near)) and float(np.max(np.ptp(all_v[near], axis=0))) < math.radians(0.05)
                 and (not before or t0 - before[-1] > d_max + self.move_time_s + 2 * self.max_rate_move_s))
        if still:
            start_of = np.repeat(all_v[near][-1][None, :], len(self.grid), axis=0)     # (delays, 2)
            first = t0
        else:
            start_of = np.column_stack([np.interp(t0 + self.grid, all_t, all_v[:, a]) for a in (0, 1)])
            first = t0 + d_max
        rd = [(t, v) for t, v in self._reads if t >= first - e]
        if len(rd) < 6:
            return None
        read_t = np.array([t for t, _ in rd])
        read = np.array([v for _, v in rd])               # (m, 2)
        path = np.vstack([start_of[:1], cmd])
        if float(np.sum(np.abs(np.diff(path, axis=0)))) < self.MIN_SPAN_RAD:
            return None               # no move worth the name: nothing to time
        spread = float(np.mean(np.var(read, axis=0)))
        if spread <= 0.0:
            return None

        costs = np.zeros(len(self.grid))
        for a in (0, 1):
            pred = _responses(self.grid, read_t, cmd_t, cmd[:, a], start_of[:, a], self.move_time_s, self.max_rate)
            costs += 0.5 * np.mean((pred - read[None, :, a]) ** 2, axis=1)
        i = int(np.argmin(costs))
        best, best_cost = float(self.grid[i]), float(costs[i])
        j = int(np.argmin(np.abs(self.grid - self.latency_s)))
        current_cost = float(costs[j])
        self.fits += 1
        self.last_fit = {"t_s": now_s, "latency_s": best, "rms_rad": math.sqrt(best_cost),
                         "current_rms_rad": math.sqrt(current_cost), "moves_rms_rad": math.sqrt(spread)}
        if (abs(best - self.latency_s) >= self.MIN_CHANGE_S and best_cost < self.BETTER * current_cost
                and math.sqrt(best_cost) < self.GOOD_FIT * math.sqrt(spread)):
            self.latency_s = best
            self.changes += 1
            return best
        return None


def _responses(delays: np.ndarray, t: np.ndarray, cmd_t: np.ndarray, cmd: np.ndarray, start: np.ndarray,
               move_time_s: float, max_rate: float) -> np.ndarray:
    """:func:`urbop.control.latency.move_response` for every delay of ``delays`` at once
    (``start[i]``: the tilt when the first target's move starts with delay ``delays[i]``), at
    times ``t`` that all lie after the first move's start: shape (delays, times)."""
    n_d, n = len(delays), len(cmd_t)
    frm = np.empty((n_d, n))
    dur = np.empty((n_d, n))
    frm[:, 0] = start
    for k in range(n):
        if k > 0:
            # Where segment k-1 has the plate when segment k starts (the gap between starts is
            # the same for every delay).
            gap = cmd_t[k] - cmd_t[k - 1]
            frm[:, k] = frm[:, k - 1] + (cmd[k - 1] - frm[:, k - 1]) * np.minimum(1.0, gap / np.maximum(dur[:, k - 1], 1e-12))
        dur[:, k] = np.maximum(move_time_s, np.abs(cmd[k] - frm[:, k]) / max_rate)
    rel = t[None, :] - delays[:, None]                       # the times, less each delay
    idx = np.clip(np.searchsorted(cmd_t, rel.ravel(), side="right").reshape(rel.shape) - 1, 0, n - 1)
    rows = np.arange(n_d)[:, None]
    f, d = frm[rows, idx], dur[rows, idx]
    frac = np.minimum(1.0, np.maximum(0.0, rel - cmd_t[idx]) / np.maximum(d, 1e-12))
    return f + (cmd[idx] - f) * frac
