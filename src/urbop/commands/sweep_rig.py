"""``urbop sweep --rig servo-4bar``: a grid of the two-servo rig's controller parameters over
scenarios, release points and seeds (experiments/rig_sweep.py). Kept beside
``commands/sweep.py``, which only registers these flags and dispatches here.

Writes what the UR3e sweep writes (plan.json, results.csv, traces/, summary.json, summary.csv,
time-/paths-NAME.png, heatmap.png) and continues a stopped sweep with ``--resume``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from urbop.errors import ConfigError

# The sweep flags that apply to the rig (every other one, set, is refused in one line).
RIG_FLAGS = {"sets", "controller", "starts", "seeds", "duration", "engine", "address", "jobs", "resume", "out",
             "rig", "scenario", "rig_file"}
_SPELLING = {"sets": "--set"}
_WHY = {"units": "the UR3e paper's gain unit", "phase": "the arm's pick-up", "preset": "the UR3e paper's study",
        "config": "the rig reads --rig-file", "render": "the rig has no camera"}
# argparse's bookkeeping, not flags.
_INTERNAL = {"func", "command", "sweep_parser"}


def add_rig_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", choices=("ur3e", "servo-4bar"),
                   help="ur3e: the UR3e twin (default); servo-4bar: the second paper's two-servo rig (--set "
                        "pole1, pole2, q_pos, q_vel, r, kp, ki, kd, rate_hz, bias_sigma, lost_after)")
    p.add_argument("--scenario", metavar="LIST",
                   help="servo-4bar only: scenarios, comma-separated, from release (at every --starts point), "
                        "push, cart (default release)")
    p.add_argument("--rig-file", metavar="FILE", type=Path,
                   help="servo-4bar only: rig file (default calibration/servo_4bar_rig.toml)")
    # The parser itself, so that the rig can refuse every flag left off its default (also flags
    # added to `urbop sweep` later) without a list to keep in step.
    p.set_defaults(sweep_parser=p)


def check_rig_sweep_args(args: argparse.Namespace) -> None:
    parser = getattr(args, "sweep_parser", None)
    for dest, value in vars(args).items():
        if dest in RIG_FLAGS or dest in _INTERNAL or parser is None:
            continue
        if value != parser.get_default(dest):
            flag = _SPELLING.get(dest, "--" + dest.replace("_", "-"))
            why = f" ({_WHY[dest]})" if dest in _WHY else ""
            raise ConfigError(f"{flag}{why} does not apply to --rig servo-4bar: drop it")


def check_not_rig_flags(args: argparse.Namespace) -> None:
    """The UR3e sweep: the rig's own flags without --rig servo-4bar are refused."""
    for dest in ("scenario", "rig_file"):
        if getattr(args, dest, None) is not None:
            raise ConfigError(f"--{dest.replace('_', '-')} is for the two-servo rig: add --rig servo-4bar")


def run_rig_sweep(args: argparse.Namespace) -> int:
    from urbop.commands.flags import default_out
    from urbop.commands.sweep import _check_out, _execute
    from urbop.experiments.rig_sweep import controller_for, make_rig_plan, parse_rig_set, parse_scenarios
    from urbop.experiments.sweep import parse_starts
    from urbop.outdir import check_out_dir
    from urbop.sim.servo_rig.rigfile import load_rig

    check_rig_sweep_args(args)
    if args.seeds is not None and args.seeds < 1:
        raise ConfigError("--seeds must be at least 1")
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError("--jobs must be at least 1")
    if args.address and args.engine == "local":
        raise ConfigError("--address needs --engine dask or --engine ray (the local engine has no cluster)")
    if not args.sets:
        raise ConfigError("nothing to sweep: give --set NAME=START:STOP:N (or V1,V2,... or V); the rig's "
                          "parameters: pole1, pole2, q_pos, q_vel, r, kp, ki, kd, rate_hz, bias_sigma, lost_after")
    params = [parse_rig_set(s) for s in args.sets]
    controller = controller_for(params, args.controller)
    scenarios = parse_scenarios(args.scenario)
    spec = load_rig(args.rig_file)
    starts = parse_starts(args.starts) if args.starts else None
    duration = args.duration if args.duration is not None else (16.0 if scenarios == ("cart",) else 10.0)
    plan = make_rig_plan(spec, params, controller=controller, scenarios=scenarios, starts_mm=starts,
                         n_seeds=1 if args.seeds is None else args.seeds, duration_s=duration)
    out = args.out or default_out("sweep-rig")
    check_out_dir(out)
    _check_out(out, args.resume)
    out.mkdir(parents=True, exist_ok=True)
    status = _execute(plan, out, args, f"urbop sweep --rig servo-4bar ({len(plan.trials)} trials)")
    report_rig(plan, out, status)
    return 130 if status["interrupted"] else 0


def report_rig(plan, out: Path, status: dict) -> dict:
    """summary.json/csv and the plots from what results.csv holds; prints a short table."""
    from urbop.commands.sweep import write_plots_and_summary_csv
    from urbop.experiments.sweep import load_traces, read_results, summarise
    from urbop.runio import write_json_atomic
    from urbop.sim.servo_rig.rigfile import spec_to_dict

    rows = read_results(out / "results.csv")
    summary = summarise(plan, rows)
    by_scenario = {c: summarise(plan, [r for r in rows if r["scenario"] == c])
                   for c in dict.fromkeys(case.scenario for case in plan.cases)}
    traces = load_traces(out)
    title = f"{plan.controller} sweep on the servo-4bar rig"
    plots, counts = write_plots_and_summary_csv(plan, out, traces, summary, title)
    rig = spec_to_dict(plan.rig)
    write_json_atomic(out / "summary.json", {
        "rig": "servo-4bar", "trials": status["total"], "finished": status["done"],
        "interrupted": status["interrupted"], "complete": status["done"] == status["total"],
        "wall_s_this_run": status.get("wall_s"), "controller": plan.controller, "duration_s": plan.duration_s,
        "outcomes": counts,
        "params": [{"name": p.name, "key": p.key, "values_si": list(p.values_si)} for p in plan.params],
        "cases": [{"scenario": c.scenario, "start_mm": list(c.start_mm)} for c in plan.cases],
        "seeds": len(plan.seeds), "rig_file": plan.rig.source, "rig_control": {
            k: rig[k] for k in ("control_rate_hz", "poles", "lqr_q", "lqr_r", "pid", "bias_sigma_mps2", "lost_after_s")},
        "metrics": "settled: within 1 cm for the whole last 2 s and never off the panel (urbop.experiments.metrics); "
                   "the push scenario is timed from the push (timed_from_s in results.csv)",
        "summary": summary, "summary_by_scenario": by_scenario, "plots": plots})
    state = "interrupted: --resume continues it" if status["interrupted"] else "complete"
    print(f"urbop sweep --rig servo-4bar: {status['done']}/{status['total']} trials ({status['ran']} run now in "
          f"{status.get('wall_s', math.nan):.1f} s, {state}); {plan.controller}, {plan.duration_s:g} s each, "
          f"cases: {'; '.join(c.label for c in plan.cases)}")
    names = [p.name for p in plan.params]
    print("  " + "  ".join(f"{n:>9s}" for n in names) + "   scenario  settled  slow  cycle  unst  fell  settle 1 cm (median)")
    lines = [(sc, r) for sc, rs in by_scenario.items() for r in rs]
    for sc, r in lines[:40]:
        vals = "  ".join(f"{r[p.key]:9.4g}" for p in plan.params)
        ts = "-" if r["settling_time_1cm_median_s"] is None else f"{r['settling_time_1cm_median_s']:.2f} s"
        print(f"  {vals}   {sc:>8s}  {r['settled']:3d}/{r['trials']:<3d} {r['slow']:4d} {r['limit_cycle']:5d} "
              f"{r['unstable']:5d} {r['fell_off']:5d}  {ts:>8s}")
    if len(lines) > 40:
        print(f"  ... {len(lines) - 40} more rows in summary.json")
    print(f"  wrote {out}/: results.csv, summary.json, summary.csv" + "".join(", " + p for p in plots))
    return {"summary": summary, "plots": plots, "rows": rows}
