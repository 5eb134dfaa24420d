"""The streamer's longest silence during an in-process run whose process holds garbage with a
slow finalizer, with run_loop's collect-and-freeze before the run (as shipped) and without it,
side by side.

A garbage collection holds the interpreter lock, and the streamer (whose commands kick the
robot's 0.5 s watchdog) cannot run meanwhile. The garbage here is what the test session had:
reference cycles holding in-process ur_rtde receive interfaces (connected to a virtual
controller, then disconnected and dropped), whose destructor waits 0.5 s holding the lock; plus
a large live heap (--objects). The run uses the in-process twin arm (SimArm); what is measured
is the largest gap between two streamer ticks, which is what the watchdog sees.

    python benchmarks/gc_pause.py [--objects 1000000] [--interfaces 2] [--runs 3] [--duration 4]
"""

from __future__ import annotations

import os as _os
import sys as _sys

_HERE = _os.path.dirname(_os.path.abspath(__file__))
_sys.path[:] = [p for p in _sys.path if _os.path.abspath(p or _os.curdir) != _HERE]
_sys.path.insert(0, _os.path.join(_os.path.dirname(_HERE), "src"))

import argparse
import gc
import math
import statistics

import numpy as np

from urbop.config import load_config
from urbop.control.controller import make_controller
from urbop.robot import run as run_module
from urbop.robot.run import home_geometry, run_loop
from urbop.sim.arm import SimArm
from urbop.sim.camera import SyntheticCamera, synthetic_calibration, synthetic_hsv
from urbop.sim.rig import RigCamera, SimRig
from urbop.sim.vurc.launcher import VurcProcess
from urbop.vision.detector import BallDetector, DetectorConfig

HOME = np.array([0.30, -0.10, 0.35, math.pi, 0.0, 0.0])
SMALL = {"camera.width_px": 640, "camera.height_px": 360, "camera.fx_px": 1400.0 / 3, "camera.fy_px": 1400.0 / 3}


def garbage(host: str, n: int) -> None:
    """``n`` reference cycles, each holding a disconnected ur_rtde receive interface, dropped."""
    import rtde_receive

    for _ in range(n):
        r = rtde_receive.RTDEReceiveInterface(host)
        r.disconnect()
        cycle: list = [r]
        cycle.append(cycle)


def one_run(duration_s: float, host: str, interfaces: int) -> tuple[float, int]:
    """(largest gap between streamer ticks in s, full collections during the run)."""
    cfg = load_config(overrides=SMALL)
    garbage(host, interfaces)
    arm = SimArm(HOME.copy())
    geom = home_geometry(cfg, HOME)
    rig = SimRig(cfg, lambda: geom.tilt_of_tcp_pose(arm.state().tcp_pose), (0.06, 0.02))
    cam = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=1)
    cal = synthetic_calibration(cfg.camera, cfg.plate, cfg.ball)
    hsv = synthetic_hsv(cfg.render, cal)
    det = BallDetector(DetectorConfig(hsv.hsv, hsv.radius_px))
    src = RigCamera(rig, cam, cfg.camera.fps)
    ticks: list[float] = []
    full = [0]

    def count(phase, info):
        if phase == "start" and info["generation"] == 2:
            full[0] += 1

    churn: list = []

    def on_frame(row, frame):
        # what a long session keeps making: records that live a while, then go
        churn.append([{"i": i} for i in range(3000)])
        if len(churn) > 20:
            churn.pop(0)

    gc.callbacks.append(count)
    rig.start()
    try:
        run_loop(cfg, source=src, arm=arm, geometry=geom, detector=det, calibration=cal,
                 controller=make_controller(cfg), duration_s=duration_s,
                 on_tick=lambda t: ticks.append(t.t_s), on_frame=on_frame)
    finally:
        rig.stop()
        gc.callbacks.remove(count)
    gaps = np.diff(ticks)
    return float(gaps.max()), full[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=1_000_000, help="tracked objects kept before the runs")
    ap.add_argument("--interfaces", type=int, default=2, help="dropped ur_rtde interfaces in cycles, per run")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=4.0)
    a = ap.parse_args()
    heap = [[i] for i in range(a.objects)]
    t0 = __import__("time").perf_counter()
    gc.collect()
    print(f"heap: {len(gc.get_objects())} tracked objects; one full collection {1e3 * (__import__('time').perf_counter() - t0):.0f} ms")
    shipped = run_module.freeze_heap
    results: dict[str, list[tuple[float, int]]] = {"frozen (shipped)": [], "not frozen": []}
    with VurcProcess(host="auto") as vurc:
        for _ in range(a.runs):                   # interleaved: the same machine state for both
            run_module.freeze_heap = shipped
            results["frozen (shipped)"].append(one_run(a.duration, vurc.host, a.interfaces))
            run_module.freeze_heap = lambda: None
            results["not frozen"].append(one_run(a.duration, vurc.host, a.interfaces))
    run_module.freeze_heap = shipped
    for name, rs in results.items():
        gaps = [g for g, _ in rs]
        print(f"{name:18s} largest streamer gap median {1e3 * statistics.median(gaps):6.1f} ms "
              f"(runs {', '.join(f'{1e3 * g:.0f}' for g in gaps)} ms); full collections per run (the shipped one before the streamer starts) "
              f"{', '.join(str(n) for _, n in rs)}")
    del heap


if __name__ == "__main__":
    main()
