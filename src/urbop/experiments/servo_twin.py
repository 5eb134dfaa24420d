"""The twin's servo arm against the live path: one tilt sequence through both.

:func:`live_servo_run` puts a tilt sequence into the live streamer's mailbox at the camera's
frame rate (the live loop's rhythm) while the streamer drives an arm through ur_rtde (the
virtual UR3e on loopback in the tests and the benchmark), and records every tick: when it went
out, its deadline, the target sent and the tilt the arm reported. :func:`twin_servo_run` feeds
the same requests, at the same instants of the streamer's tick grid, to the twin's actuator
(:class:`urbop.sim.actuator.TiltActuator`) and samples its plate tilt and sent target at the
live ticks. :func:`compare` gives the RMS and largest differences.

The plate tilt the ball feels in ``urbop run --sim`` is the arm's reported (actual) TCP pose,
which is what the ticks read back: that is the live truth compared with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from urbop.config import Config

XY = tuple[float, float]


def tilt_sequence(fps: float = 30.0) -> list[XY]:
    """Steps of 5 deg both ways, small steps, two axes on sinusoids, a diagonal step (rad)."""
    d = math.radians
    seq: list[XY] = []
    for v, n in [(5, 12), (-5, 12), (0, 9), (1, 6), (1.5, 6), (0.5, 6), (0, 9)]:
        seq += [(d(v), 0.0)] * n
    for k in range(45):
        seq.append((d(4 * math.sin(2 * math.pi * 1.5 * k / fps)), d(3 * math.cos(2 * math.pi * 1.0 * k / fps))))
    seq += [(d(-3), d(4))] * 12 + [(0.0, 0.0)] * 12
    return seq


@dataclass
class LiveServoRecord:
    tick_s: float                    # the streamer's tick (s)
    grid_t0_s: float                 # monotonic time of tick 0 of its deadline grid
    puts: list[tuple[float, XY]]     # (monotonic time, tilt) put into the mailbox
    t_s: np.ndarray                  # per tick: when the command went out (monotonic)
    sent: np.ndarray                 # (n, 2) the target sent (after the envelope)
    applied: np.ndarray              # (n, 2) the tilt the arm reported
    realtime: str = ""


def live_servo_run(cfg: Config, host: str, sequence: list[XY], fps: float = 30.0,
                   settle_s: float = 0.3) -> LiveServoRecord:
    """Drive the live streamer (servo mode of ``cfg``) on the arm at ``host`` with ``sequence``."""
    import time

    from urbop.robot.arm import URRtdeArm
    from urbop.robot.run import home_geometry
    from urbop.robot.safety import EnvelopeLimits, SafetyEnvelope
    from urbop.robot.streamer import Streamer, StreamTiming, TiltMailbox

    if cfg.actuator.mode != "servo":
        raise ValueError("the servo comparison needs actuator.mode = 'servo'")
    arm = URRtdeArm.from_config(host, cfg)          # as `urbop run` makes it
    arm.connect()
    ticks = []
    try:
        geom = home_geometry(cfg, arm.state().tcp_pose)
        env = SafetyEnvelope(EnvelopeLimits.from_config(cfg.limits), geom)
        timing = StreamTiming.from_config(cfg.actuator, cfg.robot, fps)
        box = TiltMailbox()
        streamer = Streamer(arm, env, timing, box, on_tick=ticks.append, rt_priority=cfg.robot.rt_priority)
        box.put((0.0, 0.0))
        streamer.start()
        try:
            time.sleep(settle_s)
            puts: list[tuple[float, XY]] = []
            t0 = time.monotonic() + 0.01
            for k, tilt in enumerate(sequence):
                due = t0 + k / fps
                while (left := due - time.monotonic()) > 0:
                    time.sleep(min(0.001, left))
                box.put(tilt)
                puts.append((time.monotonic(), tilt))
            time.sleep(settle_s)
        finally:
            streamer.level_and_stop()
        if streamer.error is not None:
            raise streamer.error
    finally:
        arm.disconnect()
    # The grid restarts after the first tick (the program's start-up): tick k >= 1 is due at
    # t0 + k tick.
    grid_t0 = ticks[1].deadline_s - timing.tick_s
    return LiveServoRecord(timing.tick_s, grid_t0, puts, np.array([t.t_s for t in ticks]),
                           np.array([t.commanded_tilt_rad for t in ticks]),
                           np.array([t.applied_tilt_rad for t in ticks]), streamer.realtime)


def twin_servo_run(cfg: Config, rec: LiveServoRecord, dt: float = 0.0005, **actuator_kw) -> tuple[np.ndarray, np.ndarray]:
    """The twin's plate tilt and sent target at the live record's ticks, for the same requests
    at the same instants of the streamer's grid (the twin's pick-ups are the grid's deadlines)."""
    from urbop.sim.actuator import TiltActuator

    act = TiltActuator(cfg.actuator, cfg.limits, dt, robot=cfg.robot, **actuator_kw)
    rel = rec.t_s - rec.grid_t0_s
    n = int(math.ceil(rel.max() / dt)) + 2
    puts = [(int(math.ceil((t - rec.grid_t0_s) / dt)), tilt) for t, tilt in rec.puts]
    act.command((0.0, 0.0))
    tilt = np.zeros((n, 2))
    sent = np.zeros((n, 2))
    j = 0
    for i in range(n):
        while j < len(puts) and puts[j][0] <= i:
            act.command(puts[j][1])
            j += 1
        act.step(i)
        tilt[i] = act.tilt
        sent[i] = act.sent_tilt
    tt = (np.arange(n) + 1) * dt          # the end of each step
    at = lambda a: np.column_stack([np.interp(rel, tt, a[:, 0]), np.interp(rel, tt, a[:, 1])])  # noqa: E731
    return at(tilt), at(sent)


@dataclass(frozen=True)
class Difference:
    rms_deg: float
    max_deg: float
    p95_deg: float


def compare(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> Difference:
    """Per-axis differences of two (n, 2) tilt series (rad), as degrees."""
    e = np.degrees(a - b)
    if mask is not None:
        e = e[mask]
    e = np.abs(e).ravel()
    return Difference(float(np.sqrt(np.mean(e * e))), float(e.max()), float(np.percentile(e, 95)))
