"""Sweeps on the two-servo rig (``urbop sweep --rig servo-4bar``): any grid of the rig's
controller parameters, over scenarios, release points and seeds.

The same sweep as the UR3e twin's (:mod:`urbop.experiments.sweep`), with the rig's own parts:

* the **grid**: the rig file's ``[control]`` values (see :data:`RIG_PARAMS`): the place
  controller's poles, the LQR weights, the PID gains, and the control rate, bias random walk
  and lost-contact time; every value is checked before any trial runs;
* the **cases**: each ``--scenario`` (release, push, cart), the release one from every
  ``--starts`` point; **seeds** draw the touch panel's noise;
* each trial is :func:`urbop.sim.servo_rig.loop.simulate_rig` (the rig's loop, one trial at a
  time: it is about 100 x faster than real time already), judged by the UR3e sweep's
  :func:`~urbop.experiments.metrics.trial_metrics` from the ball's true position at every
  control period; the push scenario is timed from the push, as ``urbop sim`` times it.

Results go through the UR3e sweep's writer (:func:`~urbop.experiments.sweep.run_sweeps`:
results.csv appended chunk by chunk, traces/, plan.json with a fingerprint for ``--resume``),
its engines, its summary and its plots: :class:`RigSweepPlan` answers what they ask of a plan.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

import urbop
from urbop.errors import ConfigError
from urbop.experiments.metrics import trial_metrics
from urbop.experiments.sweep import METRIC_COLUMNS, Param, parse_values
from urbop.sim.servo_rig.loop import PUSH_AT_S, SCENARIOS
from urbop.sim.servo_rig.rigfile import RigSpec, spec_to_dict

# name -> (RigSpec field, index in it or None, the controller it belongs to or None, rig-file key,
#          the check a value must pass, what is expected)
RIG_PARAMS: dict[str, tuple[str, int | None, str | None, str, Callable[[float], bool], str]] = {
    "pole1": ("poles", 0, "place", "control.poles[0]", lambda v: v < 0, "a negative (stable) pole, 1/s"),
    "pole2": ("poles", 1, "place", "control.poles[1]", lambda v: v < 0, "a negative (stable) pole, 1/s"),
    "q_pos": ("lqr_q", 0, "lqr", "control.lqr_q[0]", lambda v: v > 0, "a positive weight, 1/m^2"),
    "q_vel": ("lqr_q", 1, "lqr", "control.lqr_q[1]", lambda v: v > 0, "a positive weight, (s/m)^2"),
    "r": ("lqr_r", None, "lqr", "control.lqr_r", lambda v: v > 0, "a positive weight, 1/rad^2"),
    "kp": ("pid", 0, "pid", "control.pid[0]", lambda v: v >= 0, "a gain >= 0, rad/m"),
    "ki": ("pid", 1, "pid", "control.pid[1]", lambda v: v >= 0, "a gain >= 0, rad/(m s)"),
    "kd": ("pid", 2, "pid", "control.pid[2]", lambda v: v >= 0, "a gain >= 0, rad s/m"),
    # The loop steps the physics at 1 ms: a control period must be a whole number of steps.
    "rate_hz": ("control_rate_hz", None, None, "control.rate_hz",
                lambda v: 1.0 <= v <= 1000.0 and abs(1000.0 / v - round(1000.0 / v)) < 1e-9,
                "a control rate whose period is a whole number of 1 ms physics steps (1000, 500, 250, 200, "
                "125, 100, 50, ... Hz)"),
    "bias_sigma": ("bias_sigma_mps2", None, None, "control.bias_sigma_mps2", lambda v: v >= 0,
                   "a random-walk rate >= 0, m/s^2 per sqrt(s)"),
    "lost_after": ("lost_after_s", None, None, "control.lost_after_s", lambda v: v > 0, "a time > 0, s"),
}
STEADY_WINDOW_S = 2.0


def parse_rig_set(text: str) -> Param:
    """One ``--set NAME=...`` of the rig (SI, the rig file's units)."""
    name, eq, rest = text.partition("=")
    name = name.strip()
    if not eq or not name or not rest:
        raise ConfigError(f"--set {text!r}: expected NAME=START:STOP:N, NAME=V1,V2,... or NAME=V")
    if name not in RIG_PARAMS:
        raise ConfigError(f"--set {name}: not a parameter of the servo-4bar rig (known: {', '.join(RIG_PARAMS)})")
    vals = parse_values(rest, f"--set {name}")
    _, _, _, key, ok, expected = RIG_PARAMS[name]
    for v in vals:
        if not ok(v):
            raise ConfigError(f"--set {name}={v:g}: expected {expected} ({key} of the rig file)")
    return Param(name, key, vals, False)


def controller_for(params: Sequence[Param], given: str | None) -> str:
    """The controller the swept parameters belong to (``given``, if consistent with them)."""
    owners = {RIG_PARAMS[p.name][2] for p in params} - {None}
    if len(owners) > 1:
        raise ConfigError(f"--set: {', '.join(p.name for p in params if RIG_PARAMS[p.name][2])} belong to "
                          f"different controllers ({', '.join(sorted(owners))}): sweep one controller at a time")
    owner = next(iter(owners), None)
    if given is not None and owner is not None and given != owner:
        names = [p.name for p in params if RIG_PARAMS[p.name][2] == owner]
        raise ConfigError(f"--set {names[0]}: a parameter of the {owner} controller, but --controller is {given}")
    return given or owner or "place"


def apply_rig_params(spec: RigSpec, values: dict[str, float]) -> RigSpec:
    """``spec`` with the swept values (by parameter name) in place."""
    kw: dict[str, Any] = {}
    for name, v in values.items():
        fld, idx, _, _, _, _ = RIG_PARAMS[name]
        if idx is None:
            kw[fld] = float(v)
        else:
            cur = list(kw.get(fld, getattr(spec, fld)))
            cur[idx] = float(v)
            kw[fld] = tuple(cur)
    return dataclasses.replace(spec, **kw)


@dataclass(frozen=True)
class RigCase:
    scenario: str
    start_mm: tuple[float, float]   # the release point (release); (0, 0) for push and cart

    @property
    def label(self) -> str:
        if self.scenario == "release":
            return f"release from ({self.start_mm[0]:g}, {self.start_mm[1]:g}) mm"
        return f"{self.scenario} scenario"


@dataclass(frozen=True)
class RigTrial:
    index: int
    values: tuple[float, ...]
    case: int
    scenario: str
    start_mm: tuple[float, float]
    seed: int
    phase_s: float = 0.0            # the rig has no arm phase (kept for the shared code's rows)


@dataclass(frozen=True)
class RigTrialSpec:
    """Everything a worker needs to run one trial (picklable)."""
    spec: RigSpec
    controller: str
    scenario: str
    start_m: tuple[float, float]
    duration_s: float
    seed: int


def parse_scenarios(text: str | None) -> tuple[str, ...]:
    if text is None:
        return ("release",)
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in SCENARIOS]
    if not names or bad:
        raise ConfigError(f"--scenario {text!r}: expected one or more of {', '.join(SCENARIOS)}, comma-separated")
    if len(set(names)) != len(names):
        raise ConfigError(f"--scenario {text!r}: a scenario given twice")
    return names


@dataclass(frozen=True)
class RigSweepPlan:
    rig: RigSpec                    # the rig's settings the grid is applied to
    controller: str
    params: tuple[Param, ...]
    cases: tuple[RigCase, ...]
    seeds: tuple[int, ...]
    trials: tuple[RigTrial, ...]
    duration_s: float

    # -- what run_sweeps and the plots ask of a plan (as experiments.sweep.SweepPlan) ------------
    @property
    def starts_mm(self) -> tuple[tuple[float, float], ...]:
        return tuple(c.start_mm for c in self.cases)

    case_noun = "cases"
    steady_window_s = STEADY_WINDOW_S

    def case_index(self, trial: RigTrial) -> int:
        return trial.case

    def case_label(self, k: int) -> str:
        return self.cases[k].label

    @property
    def plate_half_mm(self) -> tuple[float, float]:
        return (self.rig.panel_size_m[0] * 500.0, self.rig.panel_size_m[1] * 500.0)

    def spec_for(self, trial: RigTrial) -> RigSpec:
        return apply_rig_params(self.rig, {p.name: v for p, v in zip(self.params, trial.values)})

    def spec(self, trial: RigTrial) -> RigTrialSpec:
        return RigTrialSpec(self.spec_for(trial), self.controller, trial.scenario,
                            (trial.start_mm[0] / 1e3, trial.start_mm[1] / 1e3), self.duration_s, trial.seed)

    def fingerprint(self) -> str:
        """What must match for ``--resume``: the rig's settings, controller, grid, cases, seeds."""
        rig = spec_to_dict(self.rig)
        rig.pop("source", None)
        blob = json.dumps({"rig": rig, "controller": self.controller, "duration_s": self.duration_s,
                           "params": [(p.key, p.values_si) for p in self.params],
                           "cases": [(c.scenario, c.start_mm) for c in self.cases], "seeds": self.seeds},
                          sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    @property
    def runner(self) -> Callable:
        return run_rig_chunk

    def chunks(self, items: Sequence[tuple[Any, RigTrialSpec]], workers: int, max_chunk: int = 8) -> list:
        """One trial takes ~0.1-0.3 s: small chunks, so progress and Ctrl-C come often."""
        size = max(1, min(max_chunk, math.ceil(len(items) / max(1, workers))))
        return [list(items[k:k + size]) for k in range(0, len(items), size)]

    def columns(self) -> list[str]:
        return (["trial"] + [p.key for p in self.params]
                + ["scenario", "start_x_mm", "start_y_mm", "seed", "controller", "timed_from_s", *METRIC_COLUMNS,
                   "version"])

    def result_row(self, trial: RigTrial, metrics: dict) -> dict:
        row: dict[str, Any] = {"trial": trial.index}
        for p, v in zip(self.params, trial.values):
            row[p.key] = v
        row.update(scenario=trial.scenario, start_x_mm=trial.start_mm[0], start_y_mm=trial.start_mm[1],
                   seed=trial.seed, controller=self.controller,
                   timed_from_s=PUSH_AT_S if trial.scenario == "push" else 0.0, version=urbop.__version__)
        row.update({k: metrics[k] for k in METRIC_COLUMNS})
        return row


# The paper's disturbance test starts from rest in the centre; a release needs a point.
DEFAULT_START_MM = (110.0, 0.0)


def make_rig_plan(spec: RigSpec, params: Sequence[Param], *, controller: str, scenarios: Sequence[str],
                  starts_mm: Sequence[tuple[float, float]] | None, n_seeds: int, duration_s: float) -> RigSweepPlan:
    if n_seeds < 1:
        raise ConfigError("--seeds must be at least 1")
    names = [p.name for p in params]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ConfigError(f"--set: {', '.join(sorted(dup))} given more than once")
    if starts_mm is not None and "release" not in scenarios:
        raise ConfigError(f"--starts sets release points; --scenario {','.join(scenarios)} starts the ball at rest "
                          f"in the centre: drop --starts, or add release to --scenario")
    hx, hy = spec.panel_size_m[0] * 500.0, spec.panel_size_m[1] * 500.0
    starts = tuple(starts_mm) if starts_mm is not None else (DEFAULT_START_MM,)
    for x, y in starts:
        if abs(x) >= hx or abs(y) >= hy:
            raise ConfigError(f"--starts: ({x:g}, {y:g}) mm is off the touch panel (|x| < {hx:.0f}, |y| < {hy:.0f} mm)")
    if "push" in scenarios and duration_s <= PUSH_AT_S + STEADY_WINDOW_S:
        raise ConfigError(f"--duration {duration_s:g}: the push comes at {PUSH_AT_S:g} s; expected more than "
                          f"{PUSH_AT_S + STEADY_WINDOW_S:g} s to judge it")
    cases = tuple(RigCase(s, (float(x), float(y))) for s in scenarios
                  for (x, y) in (starts if s == "release" else ((0.0, 0.0),)))
    grids = np.meshgrid(*[np.array(p.values_si) for p in params], indexing="ij") if params else []
    combos = list(zip(*[g.ravel().tolist() for g in grids])) if params else [()]
    trials = []
    for combo in combos:
        for k, c in enumerate(cases):
            for seed in range(n_seeds):
                trials.append(RigTrial(len(trials), tuple(float(v) for v in combo), k, c.scenario, c.start_mm, seed))
    plan = RigSweepPlan(spec, controller, tuple(params), cases, tuple(range(n_seeds)), tuple(trials), float(duration_s))
    # Every grid point must make a controller: check them all before running any.
    from urbop.sim.servo_rig.control import RigController

    for combo in combos:
        try:
            RigController(controller, apply_rig_params(spec, {p.name: v for p, v in zip(params, combo)}))
        except (ValueError, np.linalg.LinAlgError) as exc:
            values = ", ".join(f"{p.name}={v:g}" for p, v in zip(params, combo))
            raise ConfigError(f"--set {values}: the {controller} controller cannot be made ({exc})") from None
    return plan


def run_rig_trial(s: RigTrialSpec) -> tuple[dict, np.ndarray]:
    """One trial: metrics (timed from the push in the push scenario) and the trace (t, x, y)."""
    from urbop.sim.servo_rig.loop import simulate_rig

    r = simulate_rig(s.spec, controller=s.controller, scenario=s.scenario, start_m=s.start_m,
                     duration_s=s.duration_s, seed=s.seed, steady_window_s=STEADY_WINDOW_S)
    if r.interrupted:
        # The rig's loop ends early on Ctrl-C (for `sim --rig`'s record); in a sweep a cut-short
        # trial is not a result: the interrupt goes on to the sweep, which keeps what finished.
        raise KeyboardInterrupt
    t, x, y = r.column("t_s"), r.column("ball_x_m"), r.column("ball_y_m")
    t0 = r.t0_s
    sel = t >= t0 - 1e-12
    m = trial_metrics(t[sel] - t0, x[sel], y[sel], (0.0, 0.0), s.duration_s - t0,
                      None if r.fell_off_at_s is None else r.fell_off_at_s - t0, window_s=STEADY_WINDOW_S)
    return m.to_dict(), np.stack([t, x, y], axis=1).astype(np.float32)


def run_rig_chunk(work: Sequence[tuple[Any, RigTrialSpec]]) -> list[tuple[Any, dict, np.ndarray]]:
    """Top level so that worker processes and cluster workers can run it."""
    out = []
    for tag, s in work:
        m, tr = run_rig_trial(s)
        out.append((tag, m, tr))
    return out
