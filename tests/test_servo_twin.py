"""The twin's servo arm is the live path's: one tilt sequence through ``urbop sim``'s actuator
and through the live streamer + ur_rtde + the virtual UR3e (real time, loopback). The plate
tilt compared is the arm's reported pose, what the ball follows in ``urbop run --sim``."""

from __future__ import annotations

import pytest

from urbop.config import load_config
from urbop.experiments.servo_twin import compare, live_servo_run, tilt_sequence, twin_servo_run
from urbop.sim.vurc.launcher import TWIN_RT_PRIORITY, VurcProcess


@pytest.mark.realtime
def test_the_twins_servo_arm_follows_the_live_streamer_and_virtual_arm():
    cfg = load_config(overrides={"actuator.mode": "servo"})
    # the twin as run --sim starts it (SCHED_FIFO where permitted; at normal priority a full
    # suite once starved it into a protective stop of its own)
    with VurcProcess(host="auto", rt_priority=TWIN_RT_PRIORITY, rt_if_permitted=True) as v:
        rec = live_servo_run(cfg, v.host, tilt_sequence())
    assert len(rec.t_s) > 400                     # ~4.9 s of 125 Hz ticks
    skip = (rec.t_s - rec.grid_t0_s) > 0.05
    tilt, sent = twin_servo_run(cfg, rec)
    old_tilt, _ = twin_servo_run(cfg, rec, servo_response="lag")
    plate = compare(tilt, rec.applied, skip)
    target = compare(sent, rec.sent, skip)
    before = compare(old_tilt, rec.applied, skip)
    msg = f"plate {plate}, sent {target}, old lag model {before}, {rec.realtime}"
    # The sequence swings the plate 2 deg rms, 5 deg steps at the rate limit. The twin's plate
    # differs from the live one by what the streamer sent (the live streamer shapes each tick
    # over its real elapsed time, and its tick jitter grows with the machine's load; the twin
    # ticks on its grid) plus the arm model's own error. Idle: plate 0.05-0.11, sent 0.06-0.13
    # deg rms; three runs at load 10: 0.12-0.30; one CI at load 2.6: plate 0.44 (the old
    # first-order lag model: 0.65-0.88). So the arm model is judged by the plate's difference
    # beyond the sent one, and the streamer's emulation by the sent one.
    assert plate.rms_deg - target.rms_deg < 0.15, msg
    assert target.rms_deg < 0.5, msg
    assert plate.rms_deg < 0.6 * before.rms_deg, msg
    assert plate.p95_deg < 1.0, msg
