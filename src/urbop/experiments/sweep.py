"""Sweeps: any grid of any controller parameter, from several starts and seeds, on the twin.

A sweep is the product of

* a **grid**: one or more parameters (``--set NAME=START:STOP:N``, ``NAME=V1,V2,...`` or
  ``NAME=V``), each a numeric key of the configuration's ``[control]`` or ``[actuator]``
  section (PID gains, deadband, LQR weights, place poles, rates; see :data:`ALIASES`);
* **starts**: release points on the plate (the paper's four corners, the centre, or a list);
* **seeds**: each seed draws the detector noise and the arm's phase (the time of its first
  pick-up, uniform over one pick-up period), so that a sweep is also over the arm's timing.

Trials run on the batch twin (:mod:`urbop.experiments.batch`) in chunks spread over an engine
(:mod:`urbop.experiments.engines`); each chunk's rows are appended to ``results.csv`` as it
finishes, so a stopped sweep keeps every finished trial and ``--resume`` runs only the rest.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

import urbop
from urbop.config import ActuatorConfig, Config, ControlConfig
from urbop.control.pid import PAPER_GAINS, PAPER_UNIT_SI
from urbop.errors import ConfigError
from urbop.experiments.batch import TrialSpec, TrialTrace, batch_key, run_batch, supported, trial_config
from urbop.experiments.metrics import TrialMetrics, trial_metrics

# Short names for the parameters people sweep; any other numeric [control] key works by its
# own name (``lqr_q_pos_per_m2``) and any [control] / [actuator] key as ``section.key``.
ALIASES: dict[str, str] = {
    "kp": "control.kp_rad_per_m", "ki": "control.ki_rad_per_m_s", "kd": "control.kd_rad_s_per_m",
    "deadband": "control.deadband_m", "d_cutoff": "control.derivative_cutoff_hz",
    "q_pos": "control.lqr_q_pos_per_m2", "q_vel": "control.lqr_q_vel_s2_per_m2", "r": "control.lqr_r_per_rad2",
    "pole1": "control.place_poles_per_s[0]", "pole2": "control.place_poles_per_s[1]",
    "rate_hz": "actuator.rate_hz", "move_time": "actuator.move_time_s", "servo_rate_hz": "actuator.servo_rate_hz",
}
PAPER_UNIT_KEYS = {"control.kp_rad_per_m", "control.ki_rad_per_m_s", "control.kd_rad_s_per_m"}
SECTIONS = {"control": ControlConfig, "actuator": ActuatorConfig}
PID_KEYS = PAPER_UNIT_KEYS

# The paper's corners: the ball's centre a ball radius (20 mm) in from both edges.
CORNERS_MM = ((80.0, 45.0), (-80.0, 45.0), (-80.0, -45.0), (80.0, -45.0))


@dataclass(frozen=True)
class Param:
    name: str               # as the user typed it (kp)
    key: str                # control.kp_rad_per_m, or control.place_poles_per_s[0]
    values_si: tuple[float, ...]
    paper: bool = False     # given in the paper's unit (value / PAPER_UNIT_SI shown)

    def shown(self, v_si: float) -> float:
        return v_si / PAPER_UNIT_SI if self.paper else v_si

    @property
    def unit_label(self) -> str:
        return "paper unit" if self.paper else self.key.rsplit("_", 1)[-1] if "_" in self.key else "SI"


def resolve_key(name: str) -> str:
    """The configuration key of a parameter name; ConfigError naming what is known."""
    key = ALIASES.get(name, name)
    if "." not in key:
        key = "control." + key
    section, _, field_name = key.partition(".")
    field_name = field_name.split("[")[0]
    cls = SECTIONS.get(section)
    known = ", ".join(sorted(ALIASES)) + ", or any numeric [control]/[actuator] key"
    if cls is None or field_name not in {f.name for f in dataclasses.fields(cls)}:
        raise ConfigError(f"--set {name}: unknown parameter (known: {known})")
    tp = typing.get_type_hints(cls)[field_name]
    if tp not in (float, int) and not key.endswith("]"):
        raise ConfigError(f"--set {name}: '{section}.{field_name}' is not a number (expected one of: {known})")
    return key


def parse_values(text: str, what: str) -> tuple[float, ...]:
    """``START:STOP:N`` (N evenly spaced, ends included), ``V1,V2,...`` or ``V``."""
    try:
        if ":" in text:
            a, b, n = text.split(":")
            count = int(n)
            if count < 1:
                raise ValueError
            vals = tuple(float(v) for v in np.linspace(float(a), float(b), count))
        else:
            vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{what}: expected START:STOP:N (N >= 1), V1,V2,... or V, got {text!r}") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"{what}: expected finite numbers, got {text!r}")
    return vals


def parse_set(text: str, units: str = "si") -> Param:
    """One ``--set NAME=...``; ``units='paper'`` reads PID gains in the paper's unit."""
    name, eq, rest = text.partition("=")
    name = name.strip()
    if not eq or not name or not rest:
        raise ConfigError(f"--set {text!r}: expected NAME=START:STOP:N, NAME=V1,V2,... or NAME=V")
    key = resolve_key(name)
    vals = parse_values(rest, f"--set {name}")
    paper = units == "paper" and key in PAPER_UNIT_KEYS
    if units == "paper" and not paper:
        raise ConfigError(f"--units paper: {name} has no paper unit (only kp, ki and kd have)")
    si = tuple(v * PAPER_UNIT_SI for v in vals) if paper else vals
    return Param(name, key, si, paper)


def parse_starts(text: str) -> tuple[tuple[float, float], ...]:
    """``corners`` | ``center`` | ``X,Y;X,Y;...`` (mm); returns mm pairs."""
    t = text.strip().lower()
    if t == "corners":
        return CORNERS_MM
    if t in ("center", "centre"):
        return ((0.0, 0.0),)
    out = []
    for part in text.split(";"):
        try:
            x, y = (float(v) for v in part.split(","))
        except ValueError:
            raise ConfigError(f"--starts: expected corners, center or X_MM,Y_MM;X_MM,Y_MM;..., got {text!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ConfigError(f"--starts: expected finite millimetres, got {part!r}")
        out.append((x, y))
    return tuple(out)


def pickup_period_s(cfg: Config) -> float:
    a = cfg.actuator
    return 1.0 / (a.rate_hz if a.mode == "move" else a.servo_rate_hz)


def phase_for_seed(seed: int, period_s: float) -> float:
    """The arm's first pick-up for a seed: uniform over one pick-up period (s)."""
    return float(np.random.default_rng([int(seed), 0x5EED]).uniform(0.0, period_s))


def apply_params(cfg: Config, values: dict[str, float]) -> Config:
    """``cfg`` with parameter values (by key) applied and validated as a config file's would be."""
    from urbop.config import merge

    nested: dict[str, dict[str, Any]] = {}
    for key, v in values.items():
        section, _, name = key.partition(".")
        if name.endswith("]"):
            name, idx = name[:-1].split("[")
            current = list(nested.get(section, {}).get(name, getattr(getattr(cfg, section), name)))
            current[int(idx)] = v
            nested.setdefault(section, {})[name] = current
        else:
            tp = typing.get_type_hints(SECTIONS[section])[name]
            nested.setdefault(section, {})[name] = int(round(v)) if tp is int else v
    if any(k in PID_KEYS for k in values) and cfg.control.pid_preset == "paper":
        # The preset would replace the swept gains: start from its values, as explicit gains.
        c = nested.setdefault("control", {})
        c.setdefault("kp_rad_per_m", PAPER_GAINS.kp)
        c.setdefault("ki_rad_per_m_s", PAPER_GAINS.ki)
        c.setdefault("kd_rad_s_per_m", PAPER_GAINS.kd)
        c["pid_preset"] = "none"
    return merge(cfg, nested, "--set")


@dataclass(frozen=True)
class Trial:
    index: int
    values: tuple[float, ...]           # one per grid parameter, SI
    start_mm: tuple[float, float]
    seed: int
    phase_s: float


@dataclass(frozen=True)
class SweepPlan:
    cfg: Config
    params: tuple[Param, ...]
    starts_mm: tuple[tuple[float, float], ...]
    seeds: tuple[int, ...]
    trials: tuple[Trial, ...]
    # Where the trials run: "twin" (the batch twin or the per-trial simulator), "arm" (a UR3e,
    # one after another through the live path) or "virtual arm" (that path on the simulated twin).
    run_on: str = "twin"

    def spec(self, trial: Trial) -> TrialSpec:
        cfg = apply_params(self.cfg, {p.key: v for p, v in zip(self.params, trial.values)})
        start = (trial.start_mm[0] / 1000.0, trial.start_mm[1] / 1000.0)
        if supported(cfg) is None:
            # The batch twin: [mismatch] as the trial's truth (refused in one line if it cannot).
            return TrialSpec.from_config(cfg, start, trial.seed, trial.phase_s)
        return TrialSpec(cfg, start, trial.seed, trial.phase_s)   # the per-trial simulator applies it itself

    def fingerprint(self) -> str:
        """What must match for ``--resume`` to continue this sweep."""
        what = {"config": self.cfg.to_dict(), "params": [(p.key, p.values_si) for p in self.params],
                "starts": self.starts_mm, "seeds": self.seeds}
        if self.run_on != "twin":      # (twin sweeps keep the fingerprint they always had)
            what["run_on"] = self.run_on
        blob = json.dumps(what, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    # What run_sweeps and the plots ask of a plan; the two-servo rig's plan
    # (experiments/rig_sweep.py) answers the same for its trials.
    @property
    def runner(self) -> Callable:
        """The top-level function a worker runs on one chunk."""
        return run_chunk

    def chunks(self, items: Sequence[tuple[Any, TrialSpec]], workers: int) -> list:
        return chunks(items, workers)

    @property
    def controller(self) -> str:
        """The controller every trial runs (the rig's plan has the same attribute)."""
        return self.cfg.control.controller

    def columns(self) -> list[str]:
        return columns(self)

    def result_row(self, trial: Trial, metrics: dict) -> dict:
        return result_row(self, trial, metrics)

    def case_index(self, trial: Trial) -> int:
        """Which of ``starts_mm`` the trial starts from."""
        return self.starts_mm.index(trial.start_mm)

    def case_label(self, k: int) -> str:
        s = self.starts_mm[k]
        return f"from ({s[0]:g}, {s[1]:g}) mm"

    case_noun = "starts"

    @property
    def plate_half_mm(self) -> tuple[float, float]:
        return (self.cfg.plate.size_x_m * 500.0, self.cfg.plate.size_y_m * 500.0)

    @property
    def duration_s(self) -> float:
        return self.cfg.sim.duration_s

    @property
    def steady_window_s(self) -> float:
        return self.cfg.sim.steady_window_s


def make_plan(cfg: Config, params: Sequence[Param], starts_mm: Sequence[tuple[float, float]],
              n_seeds: int, *, phase_s: float | None = None, run_on: str = "twin") -> SweepPlan:
    if n_seeds < 1:
        raise ConfigError("--seeds must be at least 1")
    keys = [p.key for p in params]
    dup = {k for k in keys if keys.count(k) > 1}
    if dup:
        raise ConfigError(f"--set: {', '.join(sorted(dup))} given more than once")
    hx, hy = cfg.plate.size_x_m * 500.0, cfg.plate.size_y_m * 500.0
    for x, y in starts_mm:
        if abs(x) > hx or abs(y) > hy:
            raise ConfigError(f"--starts: ({x:g}, {y:g}) mm is off the plate (|x| <= {hx:g}, |y| <= {hy:g} mm)")
    # Every grid value must make a valid configuration: check them all before running any.
    for p in params:
        for v in p.values_si:
            apply_params(cfg, {p.key: v})
    if supported(cfg) is None:
        TrialSpec.from_config(cfg, (0.0, 0.0), 0)     # a [mismatch] the batch twin cannot model: refused now
    period = pickup_period_s(cfg)
    grids = np.meshgrid(*[np.array(p.values_si) for p in params], indexing="ij") if params else []
    combos = list(zip(*[g.ravel().tolist() for g in grids])) if params else [()]
    trials = []
    for combo in combos:
        for s in starts_mm:
            for seed in range(n_seeds):
                ph = phase_for_seed(seed, period) if phase_s is None else phase_s
                trials.append(Trial(len(trials), tuple(float(v) for v in combo), (float(s[0]), float(s[1])), seed, ph))
    return SweepPlan(cfg, tuple(params), tuple((float(a), float(b)) for a, b in starts_mm),
                     tuple(range(n_seeds)), tuple(trials), run_on)


# -- running -----------------------------------------------------------------------------------
def run_chunk(work: tuple[Sequence[tuple[Any, TrialSpec]], Any]) -> list[tuple[Any, dict, np.ndarray]]:
    """Run trials ``(tag, spec)`` of one batch key with a measurement table (None: build it);
    returns (tag, metrics, trace (n, 3) float32 of t, x, y). Top level so that worker
    processes and cluster workers can run it."""
    specs, table = work
    batched = [(i, s) for i, s in specs if supported(s.cfg) is None]
    single = [(i, s) for i, s in specs if supported(s.cfg) is not None]
    out = []
    if batched:
        traces = run_batch([s for _, s in batched], table=table)
        out += [(i, s, tr) for (i, s), tr in zip(batched, traces)]
    for i, s in single:
        from urbop.sim.closedloop import simulate

        r = simulate(trial_config(s.cfg, s), actuator_phase_s=s.phase_s)
        if r.interrupted:
            # simulate() ends early on Ctrl-C (for `urbop sim`); in a sweep a cut-short trial is
            # not a result: the interrupt goes on to the sweep, which keeps what finished.
            raise KeyboardInterrupt
        sp = (s.cfg.control.setpoint_mm[0] / 1000.0, s.cfg.control.setpoint_mm[1] / 1000.0)
        out.append((i, s, TrialTrace(r.column("t_s"), r.column("ball_x_m"), r.column("ball_y_m"), sp, r.fell_off_at_s)))
    results = []
    for i, s, tr in out:
        m = trial_metrics(tr.t_s, tr.x_m, tr.y_m, tr.setpoint_m, s.cfg.sim.duration_s, tr.fell_off_at_s,
                          window_s=s.cfg.sim.steady_window_s)
        results.append((i, m.to_dict(), np.stack([tr.t_s, tr.x_m, tr.y_m], axis=1).astype(np.float32)))
    return results


PER_TRIAL_CHUNK = 4


def chunks(items: Sequence[tuple[Any, TrialSpec]], workers: int, max_chunk: int = 512
           ) -> list[tuple[list[tuple[Any, TrialSpec]], Any]]:
    """Trials grouped by batch key and cut into one chunk per worker (at most ``max_chunk``
    trials: a batch's cost is mostly per step, not per trial, so big batches are cheap); each
    chunk carries its measurement table, built here once rather than in every worker."""
    from urbop.experiments.batch import measurement_table

    groups: dict[Any, list[tuple[Any, TrialSpec]]] = {}
    for tag, spec in items:
        groups.setdefault(batch_key(spec.cfg), []).append((tag, spec))
    out = []
    for group in groups.values():
        cfg = group[0][1].cfg
        batched = supported(cfg) is None
        table = measurement_table(cfg) if batched else None
        # Only the PID is vectorised; other controllers (real per-trial objects, ~0.1 s a trial)
        # and trials the batch twin cannot take go in small chunks, so that rows reach
        # results.csv (and Ctrl-C keeps them) as they finish.
        cap = max_chunk if batched and cfg.control.controller == "pid" else (16 if batched else PER_TRIAL_CHUNK)
        size = max(1, min(cap, math.ceil(len(group) / max(1, workers))))
        out += [(group[k:k + size], table) for k in range(0, len(group), size)]
    return out


METRIC_COLUMNS = ("outcome", "settled", "fell_off", "fell_off_at_s", "settling_time_1cm_s", "settling_time_5mm_s",
                  "overshoot_m", "steady_state_error_m", "iae_m_s", "limit_cycle_amplitude_m")


def columns(plan: SweepPlan) -> list[str]:
    cols = ["trial"]
    for p in plan.params:
        cols.append(p.key)
        if p.paper:
            cols.append(p.name + "_paper")
    return cols + ["start_x_mm", "start_y_mm", "seed", "phase_s", "controller", *METRIC_COLUMNS, "version", "run_on"]


def result_row(plan: SweepPlan, trial: Trial, metrics: dict) -> dict:
    row: dict[str, Any] = {"trial": trial.index}
    for p, v in zip(plan.params, trial.values):
        row[p.key] = v
        if p.paper:
            row[p.name + "_paper"] = round(p.shown(v), 12)
    row.update(start_x_mm=trial.start_mm[0], start_y_mm=trial.start_mm[1], seed=trial.seed,
               phase_s=round(trial.phase_s, 6), controller=plan.cfg.control.controller, version=urbop.__version__,
               run_on=plan.run_on)
    row.update({k: metrics[k] for k in METRIC_COLUMNS})
    return row


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else repr(v))
    return str(v)


def read_results(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def prepare(plan: SweepPlan, out: Path, resume: bool) -> set[int]:
    """Start ``out`` (plan.json, results.csv header) or check it for ``--resume``; returns the
    trials already done."""
    results_path = out / "results.csv"
    meta_path = out / "plan.json"
    if resume:
        if not meta_path.exists() or not results_path.exists():
            raise ConfigError(f"--resume: {out} holds no sweep to resume (no plan.json and results.csv)")
        meta = json.loads(meta_path.read_text())
        if meta.get("fingerprint") != plan.fingerprint():
            raise ConfigError(f"--resume: {out} is a different sweep (its grid, starts, seeds or configuration "
                              f"differ from these flags); give the same flags, or another --out")
        # Rows are written a chunk at a time in one write, so there is no partial row.
        return {int(r["trial"]) for r in read_results(results_path)}
    from urbop.runio import write_json_atomic

    (out / "traces").mkdir(parents=True, exist_ok=True)
    write_json_atomic(meta_path, {"fingerprint": plan.fingerprint(), "trials": len(plan.trials),
                                  "params": [{"name": p.name, "key": p.key, "values_si": list(p.values_si),
                                              "paper_unit": p.paper} for p in plan.params],
                                  "starts_mm": [list(s) for s in plan.starts_mm], "seeds": len(plan.seeds),
                                  "version": urbop.__version__})
    with open(results_path, "w", newline="", encoding="utf-8") as f:
        csv.writer(f).writerow(plan.columns())
    return set()


def append_trials(plan: SweepPlan, out: Path, results_file, done: Sequence[tuple[Trial, dict, np.ndarray]],
                  cols: Sequence[str] | None = None) -> list[dict]:
    """Finished trials (trial, metrics, trace (n, 3) of t, x, y) onto disk: traces first, to
    ``traces/``, then their rows appended to ``results.csv`` (open in ``results_file``) in one
    write, so that a row on disk is a finished trial and an interrupt leaves no partial row.
    Returns the rows written."""
    if not done:
        return []
    cols = cols or plan.columns()
    first = min(t.index for t, _, _ in done)
    np.savez_compressed(out / "traces" / f"trials-{first:06d}.npz", index=np.array([t.index for t, _, _ in done]),
                        **{f"t{t.index}": np.asarray(tr, dtype=np.float32) for t, _, tr in done})
    buf = io.StringIO()
    rows = [plan.result_row(t, m) for t, m, _ in done]
    csv.writer(buf).writerows([[_cell(r.get(c)) for c in cols] for r in rows])
    results_file.write(buf.getvalue())   # one write: an interrupt lands before or after it
    results_file.flush()
    os.fsync(results_file.fileno())
    return rows


def run_sweeps(sweeps: Sequence[tuple[SweepPlan, Path]], *, engine: str = "local", address: str | None = None,
               jobs: int | None = None, resume: Sequence[bool] | bool = False,
               progress: Callable[[int, int], None] | None = None,
               on_rows: Callable[[int, list[dict]], None] | None = None) -> list[dict]:
    """Run several sweeps (plan, output folder) together: trials of all of them that share a
    batch key are stepped in the same batches. Per sweep, the trials not yet in
    ``results.csv`` run; rows are appended chunk by chunk (traces first, to ``traces/``), so a
    row on disk is a finished trial. Ctrl-C stops the engine: what finished is on disk, and
    ``--resume`` runs the rest. ``on_rows(k, rows)`` sees the result rows of sweep ``k`` once
    they are on disk (the live view). Returns one status dict per sweep."""
    from urbop.experiments.engines import make_engine

    resumes = [resume] * len(sweeps) if isinstance(resume, bool) else list(resume)
    done_sets = [prepare(plan, out, r) for (plan, out), r in zip(sweeps, resumes)]
    items = [((k, t.index), plan.spec(t)) for k, ((plan, _), done) in enumerate(zip(sweeps, done_sets))
             for t in plan.trials if t.index not in done]
    plan0 = sweeps[0][0]
    if any(type(plan) is not type(plan0) for plan, _ in sweeps):
        raise ValueError("sweeps run together must be of one kind (one chunker and runner)")
    total = sum(len(plan.trials) for plan, _ in sweeps)
    n_done = sum(len(d) for d in done_sets)
    if progress:
        progress(n_done, total)
    by_index = [{t.index: t for t in plan.trials} for plan, _ in sweeps]
    cols = [plan.columns() for plan, _ in sweeps]
    interrupted = False
    eng = make_engine(engine, address=address, jobs=jobs)
    files = [open(out / "results.csv", "a", newline="", encoding="utf-8") for _, out in sweeps]
    try:
        for results in eng.map_unordered(plan0.runner, plan0.chunks(items, eng.workers)):
            for k, (plan, out) in enumerate(sweeps):
                mine = [(i, m, tr) for (kk, i), m, tr in results if kk == k]
                if not mine:
                    continue
                rows = append_trials(plan, out, files[k], [(by_index[k][i], m, tr) for i, m, tr in mine], cols[k])
                n_done += len(mine)
                if on_rows is not None:
                    on_rows(k, rows)
            if progress:
                progress(n_done, total)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        for f in files:
            f.close()
        eng.close()
    statuses = []
    for (plan, out), done in zip(sweeps, done_sets):
        # Count what is on disk (an interrupt may land between a chunk's write and the count).
        on_disk = len({int(r["trial"]) for r in read_results(out / "results.csv")})
        statuses.append({"done": on_disk, "total": len(plan.trials), "ran": on_disk - len(done),
                         "interrupted": interrupted})
    return statuses


def run_sweep(plan: SweepPlan, out: Path, **kwargs) -> dict:
    """One sweep; see :func:`run_sweeps`."""
    return run_sweeps([(plan, out)], **kwargs)[0]


def load_traces(out: Path) -> dict[int, np.ndarray]:
    traces: dict[int, np.ndarray] = {}
    for p in sorted((out / "traces").glob("trials-*.npz")):
        with np.load(p) as z:
            names = set(z.files)
            for i in z["index"]:
                if f"t{int(i)}" in names:      # a chunk cut short by Ctrl-C lists trials it lacks
                    traces[int(i)] = z[f"t{int(i)}"]
    return traces


# -- summary -----------------------------------------------------------------------------------
def _f(v: str) -> float | None:
    return None if v in ("", None) else float(v)


def summarise(plan: SweepPlan, rows: Iterable[dict]) -> list[dict]:
    """Per grid point: trials, settled / fell off / limit cycle counts, median and worst
    settling time to 1 cm (over the trials that settled; None if not all did)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        key = tuple(round(float(r[p.key]), 12) for p in plan.params)
        groups.setdefault(key, []).append(r)
    out = []
    for key in sorted(groups):
        rs = groups[key]
        ts = [_f(r["settling_time_1cm_s"]) for r in rs if r["settled"] == "1"]
        outcomes = [r["outcome"] for r in rs]
        entry: dict[str, Any] = {p.key: v for p, v in zip(plan.params, key)}
        for p, v in zip(plan.params, key):
            if p.paper:
                entry[p.name + "_paper"] = round(p.shown(v), 9)
        entry.update(trials=len(rs), settled=outcomes.count("settled"), slow=outcomes.count("slow"),
                     limit_cycle=outcomes.count("limit_cycle"), unstable=outcomes.count("unstable"),
                     fell_off=outcomes.count("fell_off"),
                     settling_time_1cm_median_s=float(np.median(ts)) if ts and len(ts) == len(rs) else None,
                     settling_time_1cm_worst_s=float(max(ts)) if ts and len(ts) == len(rs) else None,
                     overshoot_median_m=float(np.median([float(r["overshoot_m"]) for r in rs])),
                     steady_state_error_median_m=float(np.nanmedian([float(r["steady_state_error_m"]) for r in rs])),
                     limit_cycle_amplitude_median_m=float(np.median([float(r["limit_cycle_amplitude_m"]) for r in rs])),
                     outcome=max(("fell_off", "unstable", "limit_cycle", "slow", "settled"), key=outcomes.count))
        out.append(entry)
    return out
