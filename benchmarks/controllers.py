"""Control performance in `urbop sim` with realistic effects, per controller and arm rate.

Effects: 1 mm detector noise (plate metres, 1 sigma per axis), one frame (1/30 s) of camera
latency, rolling resistance 0.002 g, stiction 0.03 m/s^2, thin-shell ping-pong ball, 7 deg tilt
limit, 60 deg/s rate limit; not rendered (the measurement model), seeded.

Steps: released at rest from 8 cm along x (80, 0) mm and along the diagonal (56.6, 56.6) mm,
over seeds and actuator phases (the arm's first pick-up relative to the release, spread over
one period). Reported: median and worst settling time to 1 cm and to 5 mm (last entry into
the band, staying inside to the end), overshoot, steady-state mean |r| over the last 2 s.

Kicks: ball at rest at the centre, given a speed along x (and along the diagonal); held if it
never leaves the plate and is back within 1 cm for good within 1.5 s, for every phase and
seed. Reported: the largest speed such that it and every smaller speed tried are held.

Rates: 3 Hz moves of 0.3 s (the paper's), and servo streaming at 30 Hz (lookahead 0.05 s).
Controllers: the PID with its best gains for that rate (from ``--tune-pid``; 3 Hz: the
configuration defaults), the constrained LQR (defaults), pole placement (defaults), and in
servo mode the mpc (a plan of tilt ramps at the arm's rate limit, defaults).

    PYTHONPATH=src python benchmarks/controllers.py [--seeds N] [--phases N] [--quick] [--only NAME] [--set K=V]
    PYTHONPATH=src python benchmarks/controllers.py --tune-pid coarse|fine [--rate RATE]
    PYTHONPATH=src taskset -c 0 python benchmarks/controllers.py --timing

Prints one table per rate and a line per target (met or NOT met, with the number).
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import time
from dataclasses import dataclass


import numpy as np

from urbop.config import load_config
from urbop.sim.closedloop import simulate

REALISTIC = {"sim.render": False, "sim.measurement_noise_px": 0.0, "sim.measurement_noise_m": 0.001,
             "camera.latency_s": 1.0 / 30.0, "ball.inertia": "thin_shell", "ball.rolling_resistance": 0.002,
             "ball.stiction_mps2": 0.03, "limits.max_tilt_deg": 7.0, "limits.max_tilt_rate_deg_s": 60.0}
RATES = {
    "3 Hz moves of 0.3 s": {"actuator.mode": "move", "actuator.rate_hz": 3.0, "actuator.move_time_s": 0.3},
    "servo streamed at 30 Hz": {"actuator.mode": "servo", "actuator.servo_rate_hz": 30.0,
                                "actuator.servo_lookahead_s": 0.05},
}
# Best PID gains per rate, from `--tune-pid` (see docs/control.md); 3 Hz = the defaults.
PID_BEST = {
    "3 Hz moves of 0.3 s": {},
    "servo streamed at 30 Hz": {"control.kp_rad_per_m": 1.4, "control.ki_rad_per_m_s": 0.02,
                                "control.kd_rad_s_per_m": 0.75, "control.derivative_cutoff_hz": 5.0},
}
CONTROLLERS = ("pid", "lqr", "place")
SERVO_ONLY = ("mpc",)        # plans the streamed arm only


def controllers_for(rate: str) -> tuple[str, ...]:
    return CONTROLLERS + (SERVO_ONLY if RATES[rate]["actuator.mode"] == "servo" else ())
STARTS_MM = ((80.0, 0.0), (80.0 / math.sqrt(2.0), 80.0 / math.sqrt(2.0)))
KICK_SPEEDS = (0.05, 0.10, 0.125, 0.15, 0.175, 0.20, 0.225, 0.25, 0.275, 0.30, 0.35)


def period_s(rate: str) -> float:
    o = RATES[rate]
    return 1.0 / (o["actuator.rate_hz"] if o["actuator.mode"] == "move" else o["actuator.servo_rate_hz"])


EXTRA: dict = {}             # --set KEY=VALUE: on top of every controller's configuration


def controller_overrides(name: str, rate: str) -> dict:
    o = {"control.controller": name}
    if name == "pid":
        o.update(PID_BEST[rate])
    o.update(EXTRA)
    return o


def run(overrides: dict, rate: str, phase_s: float, **sim) -> object:
    cfg = load_config(overrides={**REALISTIC, **RATES[rate], **overrides,
                                 **{f"sim.{k}": v for k, v in sim.items()}})
    return simulate(cfg, actuator_phase_s=phase_s)


@dataclass
class StepStats:
    runs: int
    fell: int
    s1: list[float]           # inf where not settled
    s5: list[float]
    overshoot_m: list[float]
    steady_m: list[float]


def step_stats(overrides: dict, rate: str, seeds: int, phases: int, duration_s: float = 5.0) -> StepStats:
    s1, s5, ov, ss = [], [], [], []
    fell = 0
    for start, k, seed in itertools.product(STARTS_MM, range(phases), range(1, seeds + 1)):
        r = run(overrides, rate, k * period_s(rate) / phases, start_mm=list(start), seed=seed,
                duration_s=duration_s)
        m = r.metrics
        fell += int(r.fell_off)
        s1.append(math.inf if m.settling_time_1cm_s is None else m.settling_time_1cm_s)
        s5.append(math.inf if m.settling_time_5mm_s is None else m.settling_time_5mm_s)
        ov.append(m.overshoot_m)
        ss.append(math.inf if r.fell_off else m.steady_state_error_mean_m)
    return StepStats(len(s1), fell, s1, s5, ov, ss)


def kick_held(overrides: dict, rate: str, speed: float, direction: tuple[float, float], seeds: int,
              phases: int, back_within_s: float = 1.5) -> bool:
    for k, seed in itertools.product(range(phases), range(1, seeds + 1)):
        r = run(overrides, rate, k * period_s(rate) / phases, start_mm=[0.0, 0.0],
                start_velocity_mm_s=[1000 * speed * direction[0], 1000 * speed * direction[1]],
                seed=seed, duration_s=back_within_s + 1.5)
        if r.fell_off:
            return False
        t = r.column("t_s")
        d = np.hypot(r.column("ball_x_m"), r.column("ball_y_m"))
        outside = np.nonzero(d > 0.01)[0]
        if outside.size and (outside[-1] + 1 >= len(t) or t[outside[-1] + 1] > back_within_s):
            return False
    return True


def largest_kick(overrides: dict, rate: str, direction: tuple[float, float], seeds: int, phases: int) -> float:
    held = 0.0
    for v in KICK_SPEEDS:
        if not kick_held(overrides, rate, v, direction, seeds, phases):
            break
        held = v
    return held


def fmt_s(x: float) -> str:
    return "never" if not math.isfinite(x) else f"{x:.2f}"


PID_GRIDS = {   # (kp rad/m, kd rad s/m, ki rad/(m s), derivative cut-off Hz), deadband 2 mm
    "coarse": {rate: ((0.15, 0.2, 0.25, 0.3, 0.4), (0.15, 0.2, 0.25, 0.3, 0.4), (0.0, 0.02), (1.0, 2.0, 5.0))
               for rate in RATES},
    "fine": {"3 Hz moves of 0.3 s": ((0.15, 0.2, 0.25), (0.25, 0.3, 0.35), (0.0, 0.02), (0.5, 1.0)),
             "servo streamed at 30 Hz": ((0.75, 1.0, 1.4, 2.0, 2.8), (0.4, 0.55, 0.75, 1.0), (0.0, 0.02), (2.0, 5.0))},
}


def tune_pid(rate: str, grid_name: str, seeds: int, phases: int) -> None:
    """Grid over Kp, Kd, Ki and the derivative cut-off (deadband 2 mm); scored on the step set
    by median + 0.5 x worst settling time to 1 cm (never settling counts as 20 s)."""
    grid = list(itertools.product(*PID_GRIDS[grid_name][rate]))
    print(f"PID {grid_name} grid at {rate}: {len(grid)} gain sets x {len(STARTS_MM) * seeds * phases} runs",
          flush=True)
    scored = []
    for kp, kd, ki, fc in grid:
        o = {"control.controller": "pid", "control.kp_rad_per_m": kp, "control.kd_rad_s_per_m": kd,
             "control.ki_rad_per_m_s": ki, "control.derivative_cutoff_hz": fc, "control.deadband_m": 0.002}
        st = step_stats(o, rate, seeds, phases)
        s1 = [min(x, 20.0) for x in st.s1]
        score = statistics.median(s1) + 0.5 * max(s1) + 20.0 * st.fell
        scored.append((score, (kp, ki, kd, fc), st))
    scored.sort(key=lambda a: a[0])
    print("  best (kp rad/m, ki rad/(m s), kd rad s/m, cut-off Hz):")
    for score, g, st in scored[:8]:
        print(f"    {g}: score {score:.2f}, 1 cm median {fmt_s(statistics.median(st.s1))} worst "
              f"{fmt_s(max(st.s1))} s, steady {1e3 * statistics.median(st.steady_m):.2f} mm, fell {st.fell}")


def update_timing(rate: str, repeat: int = 3) -> dict[str, tuple[float, float]]:
    """Wall time of one ``controller.update`` per camera frame (median, 99th percentile, in
    ms) over 10 s runs from 8 cm; pin with ``taskset -c 0`` for one core."""
    from urbop.control.controller import make_controller

    out = {}
    for name in controllers_for(rate):
        # Warm-up: the first run imports python-control and scipy.
        simulate(load_config(overrides={**REALISTIC, **RATES[rate], **controller_overrides(name, rate),
                                        "sim.duration_s": 1.0}))
        times: list[float] = []
        for seed in range(1, repeat + 1):
            cfg = load_config(overrides={**REALISTIC, **RATES[rate], **controller_overrides(name, rate),
                                         "sim.seed": seed})
            ctrl = make_controller(cfg)
            inner = ctrl.update

            def timed(meas, inner=inner):
                t0 = time.perf_counter()
                result = inner(meas)
                times.append(time.perf_counter() - t0)
                return result

            ctrl.update = timed
            simulate(cfg, controller=ctrl)
        times.sort()
        out[name] = (1e3 * statistics.median(times), 1e3 * times[int(0.99 * (len(times) - 1))])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--phases", type=int, default=6)
    ap.add_argument("--quick", action="store_true", help="1 seed, 3 phases, no kicks (a smoke run)")
    ap.add_argument("--tune-pid", choices=tuple(PID_GRIDS), help="grid-search the PID gains instead")
    ap.add_argument("--rate", choices=tuple(RATES), help="only this arm rate")
    ap.add_argument("--timing", action="store_true", help="only the controllers' update time per frame")
    ap.add_argument("--only", choices=CONTROLLERS + SERVO_ONLY, help="one controller (mpc: servo only)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a configuration override for every run (e.g. control.mpc_q_pos_per_m2=2000), as TOML values")
    args = ap.parse_args()
    import tomllib
    for item in args.set:
        key, _, value = item.partition("=")
        EXTRA[key.strip()] = tomllib.loads(f"v = {value}")["v"]
    seeds, phases = (1, 3) if args.quick else (args.seeds, args.phases)
    t0 = time.perf_counter()
    rates = (args.rate,) if args.rate else tuple(RATES)
    if args.timing:
        for rate in rates:
            for name, (med, p99) in update_timing(rate).items():
                print(f"{rate}: {name:6} update per frame: median {med:.3f} ms, 99th percentile {p99:.3f} ms")
        return
    if args.tune_pid:
        for rate in rates:
            tune_pid(rate, args.tune_pid, min(seeds, 2), min(phases, 3))
        print(f"({time.perf_counter() - t0:.0f} s)")
        return
    print(f"urbop control benchmark: {seeds} seeds x {phases} phases x {len(STARTS_MM)} starts per cell; "
          f"effects {REALISTIC}")
    results: dict[tuple[str, str], dict] = {}
    for rate in rates:
        print(f"\n== {rate} ==")
        print(f"{'controller':10} {'1 cm med/worst s':>17} {'5 mm med/worst s':>17} {'overshoot med/max mm':>21} "
              f"{'steady |r| med/max mm':>22} {'kick held x/diag m/s':>21} {'fell':>5}")
        names = controllers_for(rate)
        for name in ((args.only,) if args.only in names else ()) if args.only else names:
            o = controller_overrides(name, rate)
            st = step_stats(o, rate, seeds, phases)
            if args.quick:
                kx = kd = math.nan
            else:
                kx = largest_kick(o, rate, (1.0, 0.0), min(seeds, 2), phases)
                kd = largest_kick(o, rate, (math.sqrt(0.5), math.sqrt(0.5)), min(seeds, 2), phases)
            row = {"s1_med": statistics.median(st.s1), "s1_max": max(st.s1),
                   "s5_med": statistics.median(st.s5), "s5_max": max(st.s5),
                   "ov_med": statistics.median(st.overshoot_m), "ov_max": max(st.overshoot_m),
                   "ss_med": statistics.median(st.steady_m), "ss_max": max(st.steady_m),
                   "kick_x": kx, "kick_diag": kd, "fell": st.fell, "runs": st.runs}
            results[(rate, name)] = row
            print(f"{name:10} {fmt_s(row['s1_med']):>8}/{fmt_s(row['s1_max']):<8} "
                  f"{fmt_s(row['s5_med']):>8}/{fmt_s(row['s5_max']):<8} "
                  f"{1e3 * row['ov_med']:>10.1f}/{1e3 * row['ov_max']:<10.1f} "
                  f"{1e3 * row['ss_med']:>11.2f}/{1e3 * row['ss_max']:<10.2f} "
                  f"{kx:>10.3f}/{kd:<10.3f} {st.fell:>5}", flush=True)
    if not args.quick and not args.only and not args.rate:
        print("\nTargets (model-based controller = lqr):")
        r3 = results[("3 Hz moves of 0.3 s", "lqr")]
        r30 = results[("servo streamed at 30 Hz", "lqr")]
        checks = [
            ("3 Hz: settling to 1 cm, median <= 1.0 s", r3["s1_med"], 1.0),
            ("3 Hz: settling to 1 cm, worst <= 1.3 s", r3["s1_max"], 1.3),
            ("3 Hz: settling to 5 mm, median <= 1.2 s", r3["s5_med"], 1.2),
            ("3 Hz: steady-state mean |r|, median <= 2 mm", 1e3 * r3["ss_med"], 2.0),
            ("3 Hz: every kick up to 0.15 m/s (along x) held, back in 1 cm within 1.5 s", -r3["kick_x"], -0.15),
            ("30 Hz: settling to 1 cm, median <= 0.75 s", r30["s1_med"], 0.75),
            ("30 Hz: settling to 5 mm, median <= 0.85 s", r30["s5_med"], 0.85),
            ("30 Hz: steady-state mean |r|, median <= 0.5 mm", 1e3 * r30["ss_med"], 0.5),
            ("30 Hz: every kick up to 0.25 m/s (along x) held", -r30["kick_x"], -0.25),
        ]
        rm = results.get(("servo streamed at 30 Hz", "mpc"))
        checks.append(("30 Hz (issue 14): lqr settling to 1 cm, median <= 0.63 s", r30["s1_med"], 0.63))
        if rm is not None:
            checks.append(("30 Hz (issue 14): mpc settling to 1 cm, median <= 0.63 s", rm["s1_med"], 0.63))
        for text, value, limit in checks:
            ok = value <= limit + 1e-9
            shown = -value if limit < 0 else value
            print(f"  {'met    ' if ok else 'NOT met'} {text}: {shown:.3g}")
    print(f"\n({time.perf_counter() - t0:.0f} s wall)")


if __name__ == "__main__":
    main()
