"""The twin's servo arm against the live path (issue 14): one tilt sequence through the live
streamer + ur_rtde + the virtual UR3e (real time) and through ``urbop sim``'s actuator, the
live model and the older first-order lag side by side.

    python benchmarks/servo_twin.py [--runs 3]

Prints per run the RMS / 95th percentile / largest difference of the plate tilt (the arm's
reported pose) and of the sent target, in degrees, and the medians over the runs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))

from urbop.config import load_config  # noqa: E402
from urbop.experiments.servo_twin import compare, live_servo_run, tilt_sequence, twin_servo_run  # noqa: E402
from urbop.sim.vurc.launcher import VurcProcess  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    cfg = load_config(overrides={"actuator.mode": "servo"})
    rows = []
    with VurcProcess(host="auto") as v:
        for k in range(args.runs):
            rec = live_servo_run(cfg, v.host, tilt_sequence())
            skip = (rec.t_s - rec.grid_t0_s) > 0.05
            tilt, sent = twin_servo_run(cfg, rec)
            old, old_sent = twin_servo_run(cfg, rec, servo_response="lag")
            r = (compare(tilt, rec.applied, skip), compare(sent, rec.sent, skip),
                 compare(old, rec.applied, skip), compare(old_sent, rec.sent, skip))
            rows.append(r)
            print(f"run {k + 1} ({len(rec.t_s)} ticks, {rec.realtime or 'normal scheduling'}, load "
                  f"{os.getloadavg()[0]:.1f}): plate tilt live model {r[0].rms_deg:.3f} / {r[0].p95_deg:.3f} / "
                  f"{r[0].max_deg:.3f} deg, old lag model {r[2].rms_deg:.3f} / {r[2].p95_deg:.3f} / {r[2].max_deg:.3f} deg; "
                  f"sent target {r[1].rms_deg:.3f} / {r[1].max_deg:.3f} vs {r[3].rms_deg:.3f} / {r[3].max_deg:.3f} deg",
                  flush=True)
    med = lambda i, f: statistics.median(getattr(r[i], f) for r in rows)  # noqa: E731
    print(f"median over {len(rows)} runs, plate tilt rms / p95 / max (deg): live model "
          f"{med(0, 'rms_deg'):.3f} / {med(0, 'p95_deg'):.3f} / {med(0, 'max_deg'):.3f}, old lag model "
          f"{med(2, 'rms_deg'):.3f} / {med(2, 'p95_deg'):.3f} / {med(2, 'max_deg'):.3f}  "
          f"(ratio {med(2, 'rms_deg') / med(0, 'rms_deg'):.1f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
