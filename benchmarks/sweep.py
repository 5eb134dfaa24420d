"""How many 10-second trials a second the sweep runs, no rendering, on this machine.

    python benchmarks/sweep.py [--repeats 3] [--jobs 2] [--quick]

Prints, side by side (medians over the repeats, and the machine's load average, since a
shared machine's figures depend on it):

1. the per-trial closed-loop simulator (urbop.sim.closedloop.simulate), PID, one process;
2. the batch twin, PID, 256 trials in one process (one numpy batch); and again with every
   ``[mismatch]`` key set (the twin's truth per trial: what a robustness study costs);
3. the paper's study through the sweep engine: 3 gains x 9 values x 4 corners x 5 seeds =
   540 trials of 10 s on ``--jobs`` local processes (plan, chunks, workers, results.csv);
4. the CLI end to end: an 8 x 8 Kp/Kd grid from 4 corners (256 trials) with results.csv and
   the heat map (``urbop sweep ...`` as a user types it, wall clock incl. start-up and plots);
5. the batch twin with the LQR (its real per-trial controller objects), 16 trials.

Targets (issue 15): >= 50 trials/s on 2 cores (540 in under 15 s); 256 via the CLI <= 12 s.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# benchmarks/control.py (until it is renamed) would shadow python-control for the LQR below.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


def _load() -> str:
    try:
        return "load average %.1f %.1f %.1f" % os.getloadavg()
    except OSError:
        return "load average n/a"


def _cpu() -> float:
    """CPU seconds of this process and its finished children (worker processes)."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def per_trial(n: int) -> tuple[float, float]:
    from urbop.config import load_config
    from urbop.sim.closedloop import simulate

    cfg = load_config(None, {"sim.render": False, "control.controller": "pid", "control.pid_preset": "paper"})
    t, c = time.perf_counter(), _cpu()
    for _ in range(n):
        simulate(cfg)
    return n / (time.perf_counter() - t), n / (_cpu() - c)


# Every [mismatch] key set (as tests/test_sweep_batch.py's check against the per-trial simulator).
MISMATCH = {"mismatch.camera_latency_s": 0.08, "mismatch.arm_latency_s": 0.05, "mismatch.rolling_resistance": 0.004,
            "mismatch.ball_inertia": "solid", "mismatch.plate_level_error_deg": [0.3, -0.2],
            "mismatch.calibration_scale_error": 0.03, "mismatch.calibration_rotation_deg": 2.0,
            "mismatch.detector_noise_px": 1.5}


def batch(n: int, controller: str = "pid", mismatch: bool = False) -> tuple[float, float]:
    from urbop.config import load_config
    from urbop.experiments.batch import TrialSpec, measurement_table, run_batch
    from urbop.experiments.sweep import CORNERS_MM, phase_for_seed

    cfg = load_config(None, {"sim.render": False, "control.controller": controller,
                             "control.pid_preset": "paper" if controller == "pid" else "none",
                             **(MISMATCH if mismatch else {})})
    table = measurement_table(cfg)
    specs = [TrialSpec.from_config(cfg, (CORNERS_MM[i % 4][0] / 1e3, CORNERS_MM[i % 4][1] / 1e3), i,
                                   phase_for_seed(i, 1 / 3)) for i in range(n)]
    t, c = time.perf_counter(), _cpu()
    run_batch(specs, table=table)
    return n / (time.perf_counter() - t), n / (_cpu() - c)


def paper_study(jobs: int) -> tuple[float, float, float]:
    from urbop.config import load_config
    from urbop.experiments.sweep import CORNERS_MM, make_plan, parse_set, run_sweeps

    cfg = load_config(None, {"sim.render": False, "control.controller": "pid"})
    base = {"kp": 1.4, "kd": 3.7, "ki": 0.13}
    plans = []
    for g in base:
        sets = [f"{g}=0:{4 * base[g]}:9"] + [f"{o}={base[o]}" for o in base if o != g]
        plans.append(make_plan(cfg, [parse_set(s, "paper") for s in sets], CORNERS_MM, 5))
    tmp = Path(tempfile.mkdtemp(prefix="urbop-bench-sweep-"))
    try:
        t, c = time.perf_counter(), _cpu()
        for k in range(len(plans)):
            (tmp / str(k)).mkdir()
        n = sum(st["done"] for st in run_sweeps([(p, tmp / str(k)) for k, p in enumerate(plans)], jobs=jobs))
        wall = time.perf_counter() - t
        cpu = _cpu() - c
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return n / wall, wall, n / cpu


def cli_grid(jobs: int) -> tuple[float, float]:
    tmp = Path(tempfile.mkdtemp(prefix="urbop-bench-cli-"))
    try:
        t, c = time.perf_counter(), _cpu()
        p = subprocess.run([sys.executable, "-m", "urbop", "sweep", "--set", "kp=0:5.6:8", "--set", "kd=0:14.8:8",
                            "--set", "ki=0.13", "--units", "paper", "--starts", "corners", "--jobs", str(jobs),
                            "--out", str(tmp / "o")], capture_output=True, text=True)
        wall = time.perf_counter() - t
        cpu = _cpu() - c
        if p.returncode != 0 or not (tmp / "o" / "heatmap.png").exists():
            raise SystemExit(f"the CLI sweep failed: {p.stderr.strip()}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return wall, cpu


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="one repeat, smaller per-trial sample")
    a = ap.parse_args()
    reps = 1 if a.quick else a.repeats
    print(f"benchmarks/sweep.py: {os.cpu_count()} cores, {_load()}, {reps} repeat(s), medians")
    print("  wall: trials per second of wall clock on this (shared) machine; cpu: per CPU-second used,")
    print("  which the other processes on a loaded machine do not take away (2 idle cores give ~2x cpu).")

    def med(runs, k):
        return statistics.median(r[k] for r in runs)

    pt = [per_trial(2 if a.quick else 4) for _ in range(reps)]
    print(f"  per-trial simulator, PID, 1 process:          wall {med(pt, 0):7.1f}  cpu {med(pt, 1):7.1f} trials/s")
    bt = [batch(256) for _ in range(reps)]
    print(f"  batch twin, PID, 256 trials, 1 process:       wall {med(bt, 0):7.1f}  cpu {med(bt, 1):7.1f} trials/s"
          f"   ({med(bt, 1) / med(pt, 1):.0f}x the per-trial, cpu)")
    bm = [batch(256, mismatch=True) for _ in range(reps)]
    print(f"  batch twin, PID, 256 trials, every [mismatch]: wall {med(bm, 0):7.1f}  cpu {med(bm, 1):7.1f} trials/s")
    ps = [paper_study(a.jobs) for _ in range(reps)]
    print(f"  paper study, 540 trials, {a.jobs} processes:        wall {med(ps, 0):7.1f}  cpu {med(ps, 2):7.1f} trials/s"
          f"   ({med(ps, 1):.1f} s wall; target >= 50 trials/s, < 15 s)")
    cg = [cli_grid(a.jobs) for _ in range(reps)]
    print(f"  CLI 8x8 Kp/Kd x 4 corners (256), {a.jobs} processes: wall {med(cg, 0):5.1f} s, cpu {med(cg, 1):5.1f} s "
          f"incl. start-up, results.csv, plots (target <= 12 s wall)")
    lq = [batch(16, "lqr") for _ in range(reps)]
    print(f"  batch twin, LQR (real per-trial controller objects), 16 trials: wall {med(lq, 0):5.1f}  "
          f"cpu {med(lq, 1):5.1f} trials/s")
    print(f"  {_load()} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
