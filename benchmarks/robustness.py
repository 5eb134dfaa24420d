"""Robustness of the controllers to a twin that differs from their model ([mismatch]).

Base world: the realistic effects of benchmarks/control.py (1 mm detector noise, one frame of
camera latency, rolling resistance 0.002 g, stiction 0.03 m/s^2, thin shell, 7 deg, 60 deg/s),
3 Hz moves of 0.3 s, not rendered, released at rest from (80, 0) mm. The controllers keep the
nominal configuration; each cell changes only the twin's truth ([mismatch]), except the cell
"camera 150 ms known", where the model is told the latency too ([camera] latency_s).

Each cell runs 8 arm phases (the first pick-up spread over one period), seeds 1..8. Reported per
cell and controller: the share of runs that hold the 5 mm band to the end, median and worst
settling time to 1 cm and to 5 mm (last exit from the band; "-" for a run that never holds it:
the worst is then "never"), and the median steady-state error (mean |r| over the last 2 s).

    PYTHONPATH=src python benchmarks/robustness.py [--phases 8] [--duration 5] [--jobs 2]
        [--only lqr,place,pid] [--cells NAME,...] [--png docs/robustness.png] [--json FILE]
        [--set KEY=VALUE ...] [--first-seed N]

Prints one table per controller, then a line per target of issue 14 (met / NOT met, with the
number), and writes the heat map (worst settling to 5 mm per cell and controller).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]

BASE = {"sim.render": False, "sim.measurement_noise_px": 0.0, "sim.measurement_noise_m": 0.001,
        "camera.latency_s": 1.0 / 30.0, "ball.inertia": "thin_shell", "ball.rolling_resistance": 0.002,
        "ball.stiction_mps2": 0.03, "limits.max_tilt_deg": 7.0, "limits.max_tilt_rate_deg_s": 60.0,
        "actuator.mode": "move", "actuator.rate_hz": 3.0, "actuator.move_time_s": 0.3,
        "sim.start_mm": [80.0, 0.0]}

# name -> overrides (mismatch.* is the twin's truth only; anything else changes the model too)
CELLS: dict[str, dict] = {
    "nominal": {},
    "camera 66 ms": {"mismatch.camera_latency_s": 0.066},
    "camera 100 ms": {"mismatch.camera_latency_s": 0.100},
    "camera 150 ms known": {"camera.latency_s": 0.150, "mismatch.camera_latency_s": 0.150},
    "arm 50 ms": {"mismatch.arm_latency_s": 0.050},
    "arm 100 ms": {"mismatch.arm_latency_s": 0.100},
    "friction 0": {"mismatch.rolling_resistance": 0.0},
    "friction 0.006 g": {"mismatch.rolling_resistance": 0.006},
    "solid ball": {"mismatch.ball_inertia": "solid"},
    "level 0.5 deg": {"mismatch.plate_level_error_deg": [0.5, -0.3]},
    "level 1 deg": {"mismatch.plate_level_error_deg": [1.0, 0.6]},
    "cal scale 3 %": {"mismatch.calibration_scale_error": 0.03},
    "cal scale -8 %": {"mismatch.calibration_scale_error": -0.08},
    "cal rot 2 deg": {"mismatch.calibration_rotation_deg": 2.0},
    "cal rot 5 deg": {"mismatch.calibration_rotation_deg": 5.0},
    "noise 2 px": {"mismatch.detector_noise_px": 2.0},
    "noise 6 px": {"mismatch.detector_noise_px": 6.0},
    "combined": {"mismatch.camera_latency_s": 0.100, "mismatch.arm_latency_s": 0.050,
                 "mismatch.rolling_resistance": 0.0, "mismatch.ball_inertia": "solid",
                 "mismatch.plate_level_error_deg": [0.5, -0.3], "mismatch.calibration_scale_error": 0.03,
                 "mismatch.calibration_rotation_deg": 2.0, "mismatch.detector_noise_px": 2.0},
}
CONTROLLERS = ("lqr", "place", "pid")


def _cell(args: tuple[str, str, dict, int, float]) -> dict:
    """All phases of one (controller, cell): one controller built, reset per run."""
    from urbop.config import load_config
    from urbop.control.controller import make_controller
    from urbop.sim.closedloop import simulate
    from urbop.sim.truth import pickup_period_s

    controller, cell, overrides, phases, duration, seed0 = args
    cfg0 = load_config(overrides={**overrides, "control.controller": controller,
                                  "sim.duration_s": duration})
    ctrl = make_controller(cfg0)
    period = pickup_period_s(cfg0)
    runs = []
    for k in range(phases):
        cfg = load_config(overrides={**overrides, "control.controller": controller,
                                     "sim.duration_s": duration, "sim.seed": seed0 + k})
        r = simulate(cfg, controller=ctrl, actuator_phase_s=k * period / phases)
        m = r.metrics
        runs.append({"phase_s": r.actuator_phase_s, "fell": r.fell_off,
                     "s1": m.settling_time_1cm_s if not r.fell_off else None,
                     "s5": m.settling_time_5mm_s if not r.fell_off else None,
                     "steady_m": m.steady_state_error_mean_m})
    return {"controller": controller, "cell": cell, "runs": runs}


def _stats(runs: list[dict]) -> dict:
    inf = math.inf
    s1 = [r["s1"] if r["s1"] is not None else inf for r in runs]
    s5 = [r["s5"] if r["s5"] is not None else inf for r in runs]
    return {"held_5mm": sum(r["s5"] is not None for r in runs) / len(runs),
            "s1_med": statistics.median(s1), "s1_worst": max(s1),
            "s5_med": statistics.median(s5), "s5_worst": max(s5),
            "steady_med_m": statistics.median(r["steady_m"] for r in runs),
            "fell": sum(r["fell"] for r in runs)}


def _fmt(t: float) -> str:
    return "never" if math.isinf(t) else f"{t:.2f}"


def heat_map(path: str, stats: dict, cells: list[str], controllers: list[str], cap_s: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    data = np.array([[min(stats[(c, cell)]["s5_worst"], cap_s) for c in controllers] for cell in cells])
    fig, ax = plt.subplots(figsize=(2.2 + 1.3 * len(controllers), 0.9 + 0.36 * len(cells)))
    im = ax.imshow(data, cmap="RdYlGn_r", vmin=0.5, vmax=cap_s, aspect="auto")
    for i, cell in enumerate(cells):
        for j, c in enumerate(controllers):
            s = stats[(c, cell)]
            txt = f"{_fmt(s['s5_worst'])}\n{100 * s['held_5mm']:.0f} %"
            ax.text(j, i, txt, ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(controllers)), controllers)
    ax.set_yticks(range(len(cells)), cells, fontsize=8)
    ax.set_title("worst settling to 5 mm (s) over 8 phases\nand share holding the 5 mm band", fontsize=9)
    fig.colorbar(im, ax=ax, label=f"s (capped at {cap_s:g}; never = cap)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phases", type=int, default=8)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", default=",".join(CONTROLLERS))
    ap.add_argument("--cells", default=None, help="comma-separated cell names (default: all)")
    ap.add_argument("--png", default="docs/robustness.png")
    ap.add_argument("--json", default=None)
    ap.add_argument("--first-seed", type=int, default=1,
                    help="phase k runs seed FIRST+k (default 1; another value checks a setting on runs it was not chosen on)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a configuration override for every cell (e.g. control.kf_bias=true), as TOML values")
    args = ap.parse_args()
    import tomllib
    for item in args.set:
        key, _, value = item.partition("=")
        BASE[key.strip()] = tomllib.loads(f"v = {value}")["v"]
    controllers = [c for c in args.only.split(",") if c]
    cells = list(CELLS) if args.cells is None else [c.strip() for c in args.cells.split(",")]
    for c in cells:
        if c not in CELLS:
            print(f"robustness.py: unknown cell {c!r} (known: {', '.join(CELLS)})", file=sys.stderr)
            return 2
    work = [(c, cell, {**BASE, **CELLS[cell]}, args.phases, args.duration, args.first_seed)
            for c in controllers for cell in cells]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            results = list(pool.map(_cell, work))
    else:
        results = [_cell(w) for w in work]
    wall = time.perf_counter() - t0
    stats = {(r["controller"], r["cell"]): _stats(r["runs"]) for r in results}
    print(f"robustness: {len(work) * args.phases} runs of {args.duration:g} s in {wall:.0f} s wall "
          f"(3 Hz moves, released at 80 mm, {args.phases} phases, seeds {args.first_seed}.."
          f"{args.first_seed + args.phases - 1})")
    for c in controllers:
        print(f"\n{c}:")
        print(f"  {'cell':22s} {'held 5mm':>8s} {'1cm med':>8s} {'1cm worst':>9s} {'5mm med':>8s} "
              f"{'5mm worst':>9s} {'steady mm':>9s} {'fell':>4s}")
        for cell in cells:
            s = stats[(c, cell)]
            print(f"  {cell:22s} {100 * s['held_5mm']:7.0f}% {_fmt(s['s1_med']):>8s} {_fmt(s['s1_worst']):>9s} "
                  f"{_fmt(s['s5_med']):>8s} {_fmt(s['s5_worst']):>9s} {s['steady_med_m'] * 1e3:9.2f} {s['fell']:4d}")
    if "lqr" in controllers:
        print("\ntargets (issue 14):")
        singles = [cell for cell in cells if cell not in ("nominal", "combined")]
        bad = [cell for cell in singles
               if not (stats[("lqr", cell)]["s1_worst"] <= 2.0 and stats[("lqr", cell)]["held_5mm"] == 1.0)]
        if singles:
            good = len(singles) - len(bad)
            print(f"  LQR every single-mismatch cell: 1 cm <= 2.0 s and holds 5 mm: "
                  f"{'met' if not bad else 'NOT met in ' + ', '.join(bad)} ({good} of {len(singles)} cells met)")
        if "combined" in cells:
            s = stats[("lqr", "combined")]
            print(f"  LQR combined worst case settles (1 cm) <= 3.0 s: {'met' if s['s1_worst'] <= 3.0 else 'NOT met'} "
                  f"(worst {_fmt(s['s1_worst'])} s, held 5 mm {100 * s['held_5mm']:.0f} %)")
        if "nominal" in cells:
            s = stats[("lqr", "nominal")]
            print(f"  LQR 3 Hz nominal 1 cm median <= 0.88 s, worst <= 1.05 s: "
                  f"{'met' if s['s1_med'] <= 0.88 and s['s1_worst'] <= 1.05 else 'NOT met'} "
                  f"(median {_fmt(s['s1_med'])} s, worst {_fmt(s['s1_worst'])} s)")
    if args.png:
        heat_map(args.png, stats, cells, controllers, cap_s=args.duration)
        print(f"\nwrote {args.png}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump([{"controller": c, "cell": cell, **stats[(c, cell)]} for (c, cell) in stats], f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
