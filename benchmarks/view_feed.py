"""What urbop's own live-view work costs, without a loop or a browser.

A ViewFeed fed 30 Hz 1080p frames (and a plot sample each) for --seconds, served by the view's
own process (urbop.view.proc.ViewProcess) to a WebSocket client that takes every frame and
answers "drawn" at once (benchmarks/view.py's socket client). Prints the view process's CPU
(from /proc) and this process's (the bridge thread, the feed and the client's thread).

    python benchmarks/view_feed.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from urbop.view.feed import ViewFeed
from urbop.view.proc import ViewProcess
from view import SocketClient


def proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds measured (default 10)")
    a = ap.parse_args()
    if not a.seconds > 0:
        raise SystemExit("--seconds must be > 0")
    feed = ViewFeed("run", {"title": "view_feed", "plate_m": [0.2, 0.13], "setpoint_m": [0, 0], "max_tilt_deg": 7})
    view = ViewProcess(feed)
    url = view.start()
    img = np.random.default_rng(1).integers(0, 255, (1080, 1920, 3)).astype(np.uint8)
    client = SocketClient()
    client.goto(url)
    time.sleep(3.0)                        # the child's imports and the client's connection first
    c0, s0, t0 = proc_cpu_s(view.pid), time.process_time(), time.monotonic()
    fed = 0
    try:
        while time.monotonic() - t0 < a.seconds:
            now = time.monotonic()
            feed.frame(img, now, {"found": True, "u_px": 900.0, "v_px": 500.0, "r_px": 20.0, "reason": ""})
            feed.sample(now - t0, (0.01, 0.0), (0.0, 0.0), (0.0, 0.0), "track")
            fed += 1
            time.sleep(1.0 / 30.0)
        c1, s1, t1 = proc_cpu_s(view.pid), time.process_time(), time.monotonic()
    finally:
        view.close(0.2)
    print(f"{t1 - t0:.1f} s, {fed} frames fed at 30 Hz, {view.frames_shipped} shipped, {client.frames} taken by the client:")
    print(f"  the view's process {(c1 - c0) / (t1 - t0):.3f} cores; this process (bridge, feed, client) "
          f"{(s1 - s0) / (t1 - t0):.3f} cores")


if __name__ == "__main__":
    main()
