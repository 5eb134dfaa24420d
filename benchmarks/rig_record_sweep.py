"""The two-servo rig's records and sweeps: what a record costs, how fast a record replays, how
fast a sweep runs on one and on two workers.

* ``sim``: 10 s of the rig (release from 110 mm, place), without and with ``--record``
  (the same path as the CLI: :func:`urbop.commands.sim_rig.run_rig_and_write`), median wall
  time of N runs and their ratio;
* ``replay``: the recorded 1000 control periods through the rig's controller again
  (:func:`urbop.record.rig.replay_rig`), median wall time and the speed over real time;
* ``sweep``: a 4 x 3 pole grid over release and push (24 trials, 10 s each) through
  :func:`urbop.experiments.sweep.run_sweeps` with 1 and 2 local workers, trials per second.

    .venv/bin/python benchmarks/rig_record_sweep.py [--runs N]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args()
    from urbop.commands.sim_rig import run_rig_and_write
    from urbop.experiments.rig_sweep import make_rig_plan, parse_rig_set
    from urbop.experiments.sweep import run_sweeps
    from urbop.record.rig import make_controller, open_rig_record, replay_rig
    from urbop.sim.servo_rig.rigfile import load_rig

    spec = load_rig()
    kw = dict(controller="place", scenario="release", start_m=(0.11, 0.0), duration_s=10.0, seed=0, poles=None)
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        plain, recorded = [], []
        for k in range(a.runs):
            w = time.perf_counter()
            run_rig_and_write(spec, t / f"a{k}", **kw)
            plain.append(time.perf_counter() - w)
            w = time.perf_counter()
            run_rig_and_write(spec, t / f"b{k}", record=t / f"r{k}", **kw)
            recorded.append(time.perf_counter() - w)
        p, r = statistics.median(plain), statistics.median(recorded)
        print(f"sim 10 s (outputs incl. trajectory.png): {p:.3f} s without a record, {r:.3f} s with "
              f"(median of {a.runs}); ratio {r / p:.2f}")
        rec = open_rig_record(t / "r0")
        walls = []
        for _ in range(a.runs):
            ctl = make_controller(rec)
            w = time.perf_counter()
            replay_rig(rec, ctl)
            walls.append(time.perf_counter() - w)
        rw = statistics.median(walls)
        print(f"replay {len(rec.steps)} control periods ({len(rec.steps) / spec.control_rate_hz:g} s): "
              f"{rw * 1e3:.1f} ms (median of {a.runs}), {len(rec.steps) / spec.control_rate_hz / rw:.0f} x real time")
        params = [parse_rig_set("pole1=-1,-1.5,-2,-3"), parse_rig_set("pole2=-4,-5,-6")]
        plan = make_rig_plan(spec, params, controller="place", scenarios=("release", "push"), starts_mm=None,
                             n_seeds=1, duration_s=10.0)
        rates = {}
        for jobs in (1, 2):
            w = time.perf_counter()
            st = run_sweeps([(plan, t / f"sw{jobs}")], jobs=jobs)[0]
            rates[jobs] = st["done"] / (time.perf_counter() - w)
        print(f"sweep {len(plan.trials)} trials of 10 s: {rates[1]:.1f} trials/s on 1 worker, {rates[2]:.1f} on 2 "
              f"(ratio {rates[2] / rates[1]:.2f})")


if __name__ == "__main__":
    main()
