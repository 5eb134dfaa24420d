"""The streamer thread's CPU per tick, and what its rotation arithmetic costs.

The streamer (urbop.robot.streamer) shapes a tilt, turns it into a pose, checks the pose's joint
speeds and reads the arm's pose back as a tilt on every tick: 125 Hz in servo mode. Each tick's
CPU time is time the 30 Hz loop waits for the interpreter lock, and a tick that runs long
delays the kick of the robot's watchdog. This runs the real Streamer against the in-process
simulated arm (urbop.sim.arm.SimArm: no sockets, so the figure is the streamer's own work plus
that arm's), fed a moving tilt at 30 Hz, for each arm mode, in two variants side by side,
alternating round by round:

  * now: urbop's own rotation conversions (urbop.robot.rotation) and Jacobian;
  * scipy: the same code with scipy's Rotation for every conversion and np.cross in the
    Jacobian (what the streamer did before 2026-12-25), patched in for the run.

It prints the median over rounds of the streamer thread's CPU per tick (time.thread_time) and
the ratio, and the single conversions' cost.

    python benchmarks/streamer.py [--rounds 5] [--seconds 4]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from contextlib import contextmanager

import numpy as np
from scipy.spatial.transform import Rotation

from urbop.config import load_config
from urbop.robot import geometry, kinematics
from urbop.robot.rotation import matrix_to_rotvec, rotvec_to_matrix
from urbop.robot.run import home_geometry
from urbop.robot.safety import EnvelopeLimits, SafetyEnvelope
from urbop.robot.streamer import TRACK, Streamer, StreamTiming, TiltMailbox
from urbop.sim import arm as sim_arm
from urbop.sim.arm import SimArm

HOME = np.array([0.30, -0.10, 0.35, math.pi, 0.0, 0.0])


def _scipy_to_matrix(rv):
    return Rotation.from_rotvec(np.asarray(rv, dtype=np.float64)).as_matrix()


def _scipy_to_rotvec(R):
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def _jacobian_np_cross(q_rad, point_m):
    T = kinematics.frames(q_rad)
    J = np.empty((6, 6))
    for i in range(6):
        z, o = T[i][:3, 2], T[i][:3, 3]
        J[:3, i] = np.cross(z, point_m - o)
        J[3:, i] = z
    return J


@contextmanager
def scipy_variant():
    """Every conversion the streamer's path makes through scipy, np.cross in the Jacobian."""
    saved = [(m, n, getattr(m, n)) for m in (geometry, kinematics, sim_arm)
             for n in ("rotvec_to_matrix", "matrix_to_rotvec") if hasattr(m, n)]
    saved.append((kinematics, "jacobian_at_point", kinematics.jacobian_at_point))
    try:
        for m, n, _ in saved[:-1]:
            setattr(m, n, _scipy_to_matrix if n == "rotvec_to_matrix" else _scipy_to_rotvec)
        kinematics.jacobian_at_point = _jacobian_np_cross
        yield
    finally:
        for m, n, f in saved:
            setattr(m, n, f)


def one_run(mode: str, seconds: float) -> float:
    """CPU seconds of the streamer's thread per tick."""
    cfg = load_config(overrides={"actuator.mode": mode})
    arm = SimArm(HOME.copy())
    geom = home_geometry(cfg, HOME)
    env = SafetyEnvelope(EnvelopeLimits.from_config(cfg.limits), geom)
    timing = StreamTiming.from_config(cfg.actuator, cfg.robot, cfg.camera.fps)
    box = TiltMailbox()
    st = Streamer(arm, env, timing, box, stale_frame_s=cfg.robot.stale_frame_s,
                  level_rate_rad_s=math.radians(cfg.robot.level_rate_deg_s))
    cpu = {}
    inner = st._loop

    def timed_loop() -> None:
        t0 = time.thread_time()
        try:
            inner()
        finally:
            cpu["s"] = time.thread_time() - t0

    st._loop = timed_loop
    st.start()
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        t = time.monotonic() - t0
        box.put((math.radians(3.0) * math.sin(2.0 * t), math.radians(2.0) * math.cos(3.0 * t)), TRACK, time.monotonic())
        time.sleep(1.0 / 30.0)
    st.stop()
    if st.error is not None:
        raise SystemExit(f"the streamer failed: {st.error}")
    return cpu["s"] / max(1, st.status.ticks)


def per_call_us(fn, arg, n: int = 20000) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn(arg)
    return (time.perf_counter() - t) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5, help="rounds, each one run per mode and variant (default 5)")
    ap.add_argument("--seconds", type=float, default=4.0, help="seconds per run (default 4)")
    a = ap.parse_args()
    if a.rounds < 1 or not a.seconds > 0:
        raise SystemExit("--rounds must be >= 1 and --seconds > 0")
    res: dict[tuple[str, str], list[float]] = {}
    for r in range(a.rounds):
        order = ("now", "scipy") if r % 2 == 0 else ("scipy", "now")
        for mode in ("servo", "move"):
            for variant in order:
                if variant == "scipy":
                    with scipy_variant():
                        v = one_run(mode, a.seconds)
                else:
                    v = one_run(mode, a.seconds)
                res.setdefault((mode, variant), []).append(v)
                print(f"  round {r + 1} {mode:5s} {variant:5s}: {1e3 * v:.3f} ms of CPU per tick", flush=True)
    print(f"\nstreamer thread CPU per tick against the in-process simulated arm, median of {a.rounds} rounds "
          f"of {a.seconds:g} s, alternating:")
    for mode in ("servo", "move"):
        now, old = statistics.median(res[(mode, "now")]), statistics.median(res[(mode, "scipy")])
        rate = 125.0
        print(f"  {mode:5s}: now {1e3 * now:.3f} ms, with scipy's rotations and np.cross {1e3 * old:.3f} ms "
              f"(now {now / old:.2f}x; at {rate:g} Hz {now * rate:.3f} against {old * rate:.3f} of a core)")
    rv = HOME[3:] + np.array([0.01, -0.02, 0.005])
    M = rotvec_to_matrix(rv)
    print("one conversion, us per call:"
          f" rotation vector -> matrix {per_call_us(rotvec_to_matrix, rv):.1f} (scipy {per_call_us(_scipy_to_matrix, rv):.1f}),"
          f" matrix -> rotation vector {per_call_us(matrix_to_rotvec, M):.1f} (scipy {per_call_us(_scipy_to_rotvec, M):.1f})")


if __name__ == "__main__":
    main()
