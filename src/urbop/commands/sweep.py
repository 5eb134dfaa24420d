"""``urbop sweep``: any grid of any controller parameter on the simulated twin, from several
starts and seeds; or ``--preset paper``, the UR3e paper's three one-gain PID sweeps."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from urbop import cli
from urbop.commands.flags import default_out
from urbop.config import load_config
from urbop.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="sweep controller parameters on the simulated twin (grids, starts, seeds)",
        description="Every combination of the --set values, from every start, for every seed (each seed draws "
                    "the detector noise and the arm's phase). Writes results.csv (one row per trial, appended as "
                    "trials finish), summary.json, summary.csv and plots: x and y against time per value, ball "
                    "paths, and a heat map of settling time for two parameters. --preset paper runs the UR3e "
                    "paper's study and writes report.md.")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=START:STOP:N|V1,V2|V",
                   help="a swept parameter (repeatable): kp, ki, kd, deadband, q_pos, q_vel, r, pole1, pole2, "
                        "rate_hz, move_time, or any numeric [control]/[actuator] key")
    p.add_argument("--units", choices=("si", "paper"), default="si",
                   help="units of kp/ki/kd in --set: SI (rad/m, rad/(m s), rad s/m) or the paper's (x 0.068)")
    p.add_argument("--controller", choices=("pid", "lqr", "place", "mpc"),
                   help="controller (default: pid if a PID gain is swept, else the configuration's)")
    p.add_argument("--starts", metavar="corners|center|X,Y;X,Y",
                   help="release points, mm (default: the configuration's sim.start_mm)")
    p.add_argument("--seeds", type=cli.nonneg_int, default=None, metavar="N",
                   help="runs per grid point and start; each seed draws the noise and the arm's phase "
                        "(default 1; 5 with --preset paper)")
    p.add_argument("--phase", type=cli.nonneg_float, metavar="S",
                   help="the arm's first pick-up at this time for every trial (default: drawn per seed)")
    p.add_argument("--preset", choices=("paper",), help="the UR3e paper's study (Kp, Kd, Ki from 0 to 4x its base, "
                                                        "four corners, 5 seeds) with report.md")
    p.add_argument("--config", metavar="FILE", type=Path, help="TOML file overriding the defaults")
    p.add_argument("--duration", metavar="S", type=cli.positive_float, help="simulated seconds per trial (default 10)")
    p.add_argument("--render", action="store_true",
                   help="render and detect every frame (per-trial simulator, slow; default: the batch twin)")
    p.add_argument("--engine", choices=("local", "dask", "ray"), default="local",
                   help="where trials run: local processes (default), or a Dask / Ray cluster (urbop[cluster])")
    p.add_argument("--address", metavar="ADDR", help="a running cluster's scheduler (default: start a local one)")
    p.add_argument("--jobs", type=cli.nonneg_int, default=None, metavar="N",
                   help="local worker processes (default: cores)")
    p.add_argument("--resume", action="store_true", help="continue the stopped sweep in --out")
    p.add_argument("--out", metavar="DIR", type=Path, help="output folder (default: out/sweep-<time>)")
    from urbop.commands.sweep_rig import add_rig_flags
    add_rig_flags(p)          # --rig servo-4bar: commands/sweep_rig.py
    from urbop.commands.sweep_live import add_live_flags
    add_live_flags(p)
    from urbop.commands.flags import add_view_flags
    add_view_flags(p, "the sweep (the results table and the heat map as trials finish)")
    p.set_defaults(func=run)


def _check_out(out: Path, resume: bool) -> None:
    if resume:
        if not (out / "results.csv").exists():
            raise ConfigError(f"--resume: {out} holds no results.csv to continue")
        return
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"--out {out}: folder is not empty (give another --out, or --resume to continue it)")


def run(args: argparse.Namespace) -> int:
    from urbop.commands.sweep_rig import check_not_rig_flags, run_rig_sweep
    from urbop.commands import sweep_live
    from urbop.experiments.sweep import PID_KEYS, make_plan, parse_set, parse_starts

    if getattr(args, "rig", None) == "servo-4bar":
        return run_rig_sweep(args)
    check_not_rig_flags(args)
    live = sweep_live.is_live(args)
    if live:
        sweep_live.check_flags(args)
    elif any(getattr(args, k, None) for k in ("sim_host", "camera", "calibration", "hsv", "place_timeout",
                                               "yes", "quiet")):
        raise ConfigError("--sim-host, --camera, --calibration, --hsv, --place-timeout, --yes and --quiet are for "
                          "a sweep on the arm: add --robot-ip IP or --sim, or drop them")
    if args.seeds is not None and args.seeds < 1:
        raise ConfigError("--seeds must be at least 1")
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError("--jobs must be at least 1")
    if args.address and args.engine == "local":
        raise ConfigError("--address needs --engine dask or --engine ray (the local engine has no cluster)")
    if args.address and args.jobs is not None:
        raise ConfigError("--jobs sizes the local engine or a cluster started here; a running cluster "
                          "(--address) has its own workers: drop --jobs")
    if args.preset:
        if args.sets or args.starts or args.units != "si" or args.controller not in (None, "pid"):
            raise ConfigError("--preset paper sets its own grid, units, starts and controller: "
                              "drop --set, --units, --starts and --controller")
        return _run_paper(args)
    if not args.sets:
        raise ConfigError("nothing to sweep: give --set NAME=START:STOP:N (or V1,V2,... or V), or --preset paper")
    params = [parse_set(s, args.units) for s in args.sets]
    controller = args.controller or ("pid" if any(p.key in PID_KEYS for p in params) else None)
    overrides = {"sim.render": bool(args.render)}
    if controller:
        overrides["control.controller"] = controller
    if args.duration is not None:
        overrides["sim.duration_s"] = args.duration
    cfg = load_config(args.config, overrides)
    if any(p.key in PID_KEYS for p in params) and cfg.control.controller != "pid":
        raise ConfigError(f"--set {params[0].name}: PID gains need --controller pid, not {cfg.control.controller!r}")
    starts = parse_starts(args.starts) if args.starts else ((cfg.sim.start_mm[0], cfg.sim.start_mm[1]),)
    if live:
        sweep_live.check_config(cfg, args)
    plan = make_plan(cfg, params, starts, 1 if args.seeds is None else args.seeds,
                     phase_s=math.nan if live else args.phase,
                     run_on=("virtual arm" if args.sim else "arm") if live else "twin")
    out = args.out or default_out("sweep")
    from urbop.outdir import check_out_dir
    check_out_dir(out)       # a file or an unwritable place
    _check_out(out, args.resume)
    out.mkdir(parents=True, exist_ok=True)
    if live:
        status = sweep_live.run_live_sweep(plan, out, args)
        if status.get("not_started"):
            return sweep_live.exit_code(status)
        _report(plan, out, status, f"{plan.cfg.control.controller} sweep on the {plan.run_on}")
        return sweep_live.exit_code(status)
    status = _execute(plan, out, args, f"urbop sweep ({len(plan.trials)} trials)")
    _report(plan, out, status)
    return 130 if status["interrupted"] else 0


def _execute(plan, out: Path, args: argparse.Namespace, label: str) -> dict:
    return _execute_many([(plan, out)], args, label, [args.resume])[0]


def _execute_many(sweeps, args: argparse.Namespace, label: str, resumes) -> list[dict]:
    import time

    from urbop.experiments.sweep import run_sweeps
    from urbop.progress import Progress

    from urbop.commands.flags import close_view, start_view

    feed, server = start_view(args, "sweep", {"title": label, "controller": sweeps[0][0].controller},
                              command="urbop sweep")
    on_rows = None
    if feed is not None:
        # The page shows the first sweep (of --preset paper's three: the Kp sweep).
        plan0 = sweeps[0][0]
        feed.sweep_setup({"trials": len(plan0.trials), "params": [
            {"name": p.name, "key": p.key, "values": list(p.values_si), "shown": [p.shown(v) for v in p.values_si],
             "unit": p.unit_label} for p in plan0.params]})
        if resumes[0] and (sweeps[0][1] / "results.csv").exists():
            from urbop.experiments.sweep import read_results
            feed.sweep_rows(read_results(sweeps[0][1] / "results.csv"))   # the rows of the run resumed

        def on_rows(k: int, rows: list[dict]) -> None:
            if k == 0:
                feed.sweep_rows(rows)

    progress = Progress(label)
    t0 = time.perf_counter()
    try:
        statuses = run_sweeps(sweeps, engine=args.engine, address=args.address, jobs=args.jobs, resume=resumes,
                              progress=lambda done, total: (progress.update(done / max(1, total)),
                                                            feed.state({"progress": f"{done}/{total} trials"})
                                                            if feed is not None else None),
                              on_rows=on_rows)
        if feed is not None:
            st = statuses[0]
            feed.finish(f"urbop sweep: {sum(s['done'] for s in statuses)}/{sum(s['total'] for s in statuses)} trials "
                        + ("(interrupted: --resume continues it)" if st["interrupted"] else "(complete)")
                        + f"; results in {sweeps[0][1]}", not st["interrupted"])
    finally:
        progress.done()
        close_view(feed, server)
    for st in statuses:
        st["wall_s"] = time.perf_counter() - t0
    return statuses


def write_plots_and_summary_csv(plan, out: Path, traces, summary: list[dict], title: str) -> tuple[list[str], dict]:
    """Per swept parameter the x/y-against-time and path plots, the heat map of the first two
    swept ones, summary.csv; returns the plot files and the outcome counts (any plan: the
    UR3e's and the rig's)."""
    from urbop.experiments.plots import plot_heatmap, plot_paths, plot_time
    from urbop.runio import CsvRowWriter

    plots = []
    for k, p in enumerate(plan.params):
        if len(p.values_si) < 2:
            continue
        if plot_time(out / f"time-{p.name}.png", plan, traces, k, f"{title}: {p.name}"):
            plots.append(f"time-{p.name}.png")
        if plot_paths(out / f"paths-{p.name}.png", plan, traces, k, f"{title}: {p.name}"):
            plots.append(f"paths-{p.name}.png")
    multi = [k for k, p in enumerate(plan.params) if len(p.values_si) >= 2]
    if len(multi) >= 2 and plot_heatmap(out / "heatmap.png", plan, summary, multi[0], multi[1]):
        plots.append("heatmap.png")
    if summary:
        with CsvRowWriter(out / "summary.csv", list(summary[0])) as w:
            for r in summary:
                w.write(r)
    counts = {k: sum(r[k] for r in summary) for k in ("settled", "slow", "limit_cycle", "unstable", "fell_off")}
    return plots, counts


def _report(plan, out: Path, status: dict, title: str | None = None) -> dict:
    """summary.json/csv and the plots from what results.csv holds; prints a short table."""
    from urbop.experiments.sweep import load_traces, read_results, summarise
    from urbop.runio import write_json_atomic

    rows = read_results(out / "results.csv")
    summary = summarise(plan, rows)
    traces = load_traces(out)
    c = plan.cfg
    title = title or f"{c.control.controller} sweep on the twin"
    plots, counts = write_plots_and_summary_csv(plan, out, traces, summary, title)
    write_json_atomic(out / "summary.json", {
        "trials": status["total"], "finished": status["done"], "interrupted": status["interrupted"],
        "complete": status["done"] == status["total"], "wall_s_this_run": status.get("wall_s"),
        "run_on": plan.run_on, "stopped": status.get("stopped") or None, "mismatch": _mismatch(c),
        "controller": c.control.controller, "duration_s": c.sim.duration_s, "render": c.sim.render,
        "actuator": {"mode": c.actuator.mode, "rate_hz": c.actuator.rate_hz}, "outcomes": counts,
        "params": [{"name": p.name, "key": p.key, "values_si": list(p.values_si), "paper_unit": p.paper}
                   for p in plan.params],
        "starts_mm": [list(s) for s in plan.starts_mm], "seeds": len(plan.seeds),
        "metrics": "settled: within 1 cm for the whole last steady_window_s and never off the plate "
                   "(urbop.experiments.metrics)", "summary": summary, "plots": plots})
    state = ("interrupted: --resume continues it" if status["interrupted"] else "complete"
             if status["done"] == status["total"] else "stopped: --resume continues it")
    print(f"urbop sweep: {status['done']}/{status['total']} trials ({status['ran']} run now in "
          f"{status.get('wall_s', math.nan):.1f} s, {state}); {c.control.controller}, {c.sim.duration_s:g} s each")
    names = [p.name for p in plan.params]
    print("  " + "  ".join(f"{n:>9s}" for n in names) + "   settled  slow  cycle  unst  fell  settle 1 cm (median)")
    for r in summary[:40]:
        vals = "  ".join(f"{p.shown(r[p.key]):9.4g}" for p in plan.params)
        ts = "-" if r["settling_time_1cm_median_s"] is None else f"{r['settling_time_1cm_median_s']:.2f} s"
        print(f"  {vals}   {r['settled']:3d}/{r['trials']:<3d} {r['slow']:4d} {r['limit_cycle']:5d} {r['unstable']:5d} "
              f"{r['fell_off']:5d}  {ts:>8s}")
    if len(summary) > 40:
        print(f"  ... {len(summary) - 40} more grid points in summary.csv")
    print(f"  wrote {out}/: results.csv, summary.json" + (", summary.csv" if summary else "")
          + "".join(", " + p for p in plots))
    return {"summary": summary, "plots": plots, "rows": rows}


def _mismatch(cfg) -> dict:
    """The [mismatch] keys set (the twin's truth where it differs from the nominal configuration)."""
    from urbop.commands.sim import mismatch_changes
    return mismatch_changes(cfg)


PAPER_BASE = {"kp": 1.4, "kd": 3.7, "ki": 0.13}
PAPER_FACTORS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0)


def _run_paper(args: argparse.Namespace) -> int:
    from urbop.experiments.report import write_paper_report
    from urbop.experiments.sweep import CORNERS_MM, make_plan, parse_set

    overrides = {"sim.render": bool(args.render), "control.controller": "pid"}
    if args.duration is not None:
        overrides["sim.duration_s"] = args.duration
    cfg = load_config(args.config, overrides)
    seeds = 5 if args.seeds is None else args.seeds
    out = args.out or default_out("sweep-paper")
    if args.resume:
        if not (out / "kp" / "plan.json").exists():
            raise ConfigError(f"--resume: {out} holds no --preset paper sweep to continue")
    else:
        _check_out(out, False)
    out.mkdir(parents=True, exist_ok=True)
    sweeps, resumes = [], []
    for gain in ("kp", "kd", "ki"):
        fixed = [f"{g}={PAPER_BASE[g]}" for g in PAPER_BASE if g != gain]
        # Kd also at 4.5, to test the paper's "Kd 4-5 reduces overshoot" (0.5x steps skip it).
        factors = sorted(PAPER_FACTORS + ((4.5 / 3.7,) if gain == "kd" else ()))
        swept = f"{gain}=" + ",".join(f"{PAPER_BASE[gain] * f:.6g}" for f in factors)
        params = [parse_set(s, "paper") for s in [swept] + fixed]
        sub = out / gain
        resumes.append(args.resume and (sub / "results.csv").exists())
        sub.mkdir(exist_ok=True)
        sweeps.append((make_plan(cfg, params, CORNERS_MM, seeds, phase_s=args.phase), sub))
    # The three sweeps run together: trials of all three share the twin's batches.
    n = sum(len(p.trials) for p, _ in sweeps)
    statuses = _execute_many(sweeps, args, f"urbop sweep --preset paper ({n} trials)", resumes)
    results = {}
    for gain, (plan, sub), status in zip(("kp", "kd", "ki"), sweeps, statuses):
        results[gain] = (plan, _report(plan, sub, status, f"PID, {gain} from 0 to 4x the paper's"), status)
    interrupted = any(st["interrupted"] for st in statuses)
    if not interrupted:
        path = write_paper_report(out, results, cfg)
        print(f"urbop sweep --preset paper: wrote {path}")
        (out / "preset.json").write_text(json.dumps({"preset": "paper", "seeds": seeds}) + "\n")
    return 130 if interrupted else 0
