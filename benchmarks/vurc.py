"""Benchmark of the virtual UR3e controller driven by the real ur-rtde 1.6.5 client.

Prints, with medians where repeated:
  * connect times of RTDEReceiveInterface, RTDEControlInterface (fresh, and with the control
    script already running) and RTDEIOInterface;
  * moveL round trip: a 5 cm synchronous moveL (call to return) and an asynchronous one until
    the receive interface reports it reached, against the ideal trapezoid's duration; the
    round trip of a non-real-time command (isSteady);
  * servoL paced at 500 Hz with initPeriod()/waitPeriod() for --duration seconds: the rate the
    client achieved, the rate of commands the server received, the server's CPU share (of one
    core) and the client's;
  * during that same run, the largest gap between RTDE data packages as a separate process
    receiving them sees it (and as the server counts it), and the stream's grid: the share of
    controller-timestamp steps that are exactly one period, any that are not whole periods,
    and the late and skipped packages the server counted;
  * with --runs N, the servoL run N times and a table of the issue's targets per run
    (servoL >= 490 Hz, server < 40 % of a core, largest data gap < 20 ms).

    PYTHONPATH=src python benchmarks/vurc.py [--duration 60] [--runs 5] [--server-cpu N] [--nice N] [--rt-priority N]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import statistics
import time
from pathlib import Path

from urbop.realtime import request_fifo
from urbop.sim.vurc import VurcProcess
from urbop.sim.vurc.arm import trapezoid_duration
from urbop.sim.vurc.rtdeclient import RtdeProbe


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def probe_gaps(host: str, seconds: float, out: "mp.Queue", rt_priority: int = 0) -> None:
    """Separate process: receive 500 Hz data packages for ``seconds``, report the gaps."""
    request_fifo(rt_priority)
    with RtdeProbe(host) as p:
        p.negotiate()
        p.setup_outputs(["timestamp"], 500.0)
        p.start()
        t_end = time.monotonic() + seconds
        last = None
        gaps = []
        stamps = []
        n = 0
        while True:
            t, data = p.next_data()
            stamps.append(data["timestamp"])
            if last is not None:
                gaps.append(t - last)
            last = t
            n += 1
            if t >= t_end:
                break
    gaps.sort()
    steps = [(b - a) / 0.002 for a, b in zip(stamps, stamps[1:])]
    out.put({"packages": n, "max_gap_s": gaps[-1], "p999_gap_s": gaps[int(0.999 * (len(gaps) - 1))],
             "over_20ms": sum(g > 0.020 for g in gaps), "over_5ms": sum(g > 0.005 for g in gaps),
             "exact_steps": sum(abs(x - 1) < 1e-6 for x in steps) / len(steps),
             "off_grid_steps": sum(abs(x - round(x)) > 1e-6 or x < 0.5 for x in steps)})


def servo_run(vurc, c, home, duration: float, client_rt_priority: int = 0) -> dict:
    """servoL paced at 500 Hz for ``duration`` s with a separate process receiving the 500 Hz
    stream; prints the run's figures and returns them."""
    host = vurc.host
    faults = vurc.faults
    queue: mp.Queue = mp.get_context("spawn").Queue()
    prober = mp.get_context("spawn").Process(target=probe_gaps, args=(host, duration, queue, client_rt_priority))
    prober.start()
    time.sleep(1.0)                     # let the probe connect and start
    faults.reset_counters()
    before = faults.counters()
    cpu0, cli0, t_wall0 = cpu_seconds(vurc.pid), time.process_time(), time.perf_counter()
    n = 0
    t_end = time.perf_counter() + duration
    while time.perf_counter() < t_end:
        t_cycle = c.initPeriod()
        phase = 2 * math.pi * 0.5 * n * 0.002
        pose = list(home)
        pose[1] += 0.01 * math.sin(phase)
        c.servoL(pose, 0.0, 0.0, 0.002, 0.1, 300)
        c.waitPeriod(t_cycle)
        n += 1
    wall = time.perf_counter() - t_wall0
    cpu = cpu_seconds(vurc.pid) - cpu0
    cli = time.process_time() - cli0
    after = faults.counters()
    c.servoStop()
    prober.join(duration + 30)
    gaps = queue.get(timeout=5)
    received = after["inputs_received"] - before["inputs_received"]
    print(f"servoL paced at 500 Hz for {wall:.1f} s: client achieved {n / wall:.1f} Hz, "
          f"server received {received / wall:.1f} commands/s")
    print(f"  server CPU {100 * cpu / wall:.1f} % of one core; client process CPU {100 * cli / wall:.1f} %")
    print(f"  data stream (separate receiving process, 500 Hz): {gaps['packages']} packages, max gap "
          f"{gaps['max_gap_s'] * 1e3:.1f} ms, 99.9th percentile {gaps['p999_gap_s'] * 1e3:.2f} ms, "
          f"{gaps['over_5ms']} gaps > 5 ms, {gaps['over_20ms']} > 20 ms")
    print(f"  stream grid: {100 * gaps['exact_steps']:.2f} % of timestamp steps exactly 2 ms, "
          f"{gaps['off_grid_steps']} not whole periods; server counted {after['late_packages']:.0f} late and "
          f"{after['skipped_packages']:.0f} skipped packages")
    print(f"  server: max gap between packages of one recipe {after['max_data_gap_s'] * 1e3:.1f} ms, "
          f"{after['overruns']:.0f} overrun cycles, worst cycle lateness {after['max_cycle_lateness_s'] * 1e3:.1f} ms")
    return {"rate_hz": n / wall, "cpu_pct": 100 * cpu / wall, "gap_ms": gaps["max_gap_s"] * 1e3,
            "server_gap_ms": after["max_data_gap_s"] * 1e3, "exact": gaps["exact_steps"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of 500 Hz servoL streaming")
    ap.add_argument("--repeat", type=int, default=5, help="repetitions of the connect and moveL timings")
    ap.add_argument("--runs", type=int, default=1, help="servoL runs of --duration s each (targets per run)")
    ap.add_argument("--server-cpu", type=int, default=None, help="pin the server process to this CPU")
    ap.add_argument("--nice", type=int, default=0, help="niceness change for the server (urbop vurc --nice)")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority for the server (urbop vurc --rt-priority)")
    ap.add_argument("--client-rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority for the clients (this process's ur_rtde interfaces and the "
                         "receiving process), as urbop's own ur_rtde worker asks ([robot] rt_priority 20)")
    args = ap.parse_args()
    if args.client_rt_priority:
        print(f"clients: {request_fifo(args.client_rt_priority)} (ur_rtde's threads inherit it)")

    import rtde_control
    import rtde_io
    import rtde_receive

    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())} ({os.cpu_count()} CPUs)")
    with VurcProcess(nice=args.nice, rt_priority=args.rt_priority) as vurc:
        host = vurc.host
        if args.server_cpu is not None:
            os.sched_setaffinity(vurc.pid, {args.server_cpu})
        policy = {os.SCHED_OTHER: "normal", os.SCHED_FIFO: "SCHED_FIFO"}.get(os.sched_getscheduler(vurc.pid), "other")
        print(f"virtual controller on {host}, pid {vurc.pid}, nice {os.getpriority(os.PRIO_PROCESS, vurc.pid)}, "
              f"scheduling {policy}"
              + (f", pinned to CPU {args.server_cpu}" if args.server_cpu is not None else ""))

        # -- connect times ------------------------------------------------------------
        def timed(make):
            t0 = time.perf_counter()
            obj = make()
            return time.perf_counter() - t0, obj

        recv_t, ctrl_fresh, ctrl_running, io_t = [], [], [], []
        for _ in range(args.repeat):
            dt, r = timed(lambda: rtde_receive.RTDEReceiveInterface(host))
            recv_t.append(dt)
            r.disconnect()
            dt, c = timed(lambda: rtde_control.RTDEControlInterface(host))
            ctrl_fresh.append(dt)
            c.disconnect()                        # the control script keeps running
            dt, c = timed(lambda: rtde_control.RTDEControlInterface(host))
            ctrl_running.append(dt)
            c.stopScript()
            c.disconnect()
            dt, io = timed(lambda: rtde_io.RTDEIOInterface(host))
            io_t.append(dt)
            io.disconnect()
        ms = lambda v: f"median {statistics.median(v) * 1e3:.1f} ms (min {min(v) * 1e3:.1f}, max {max(v) * 1e3:.1f})"
        print(f"connect RTDEReceiveInterface:                 {ms(recv_t)}")
        print(f"connect RTDEControlInterface, fresh:          {ms(ctrl_fresh)}")
        print(f"connect RTDEControlInterface, script running: {ms(ctrl_running)}")
        print(f"connect RTDEIOInterface:                      {ms(io_t)}")

        c = rtde_control.RTDEControlInterface(host)
        r = rtde_receive.RTDEReceiveInterface(host)
        home = r.getActualTCPPose()

        # -- moveL round trip -------------------------------------------------------------
        v, a, d = 0.25, 1.2, 0.05
        ideal = trapezoid_duration(d, v, a)     # 5 cm is a triangular profile at these limits
        sync_t, async_t = [], []
        for k in range(args.repeat):
            target = list(home)
            target[0] += d
            t0 = time.perf_counter()
            ok = c.moveL(target, v, a)
            sync_t.append(time.perf_counter() - t0)
            assert ok, "moveL failed"
            t0 = time.perf_counter()
            c.moveL(home, v, a, True)
            while True:
                p, s = r.getActualTCPPose(), r.getActualTCPSpeed()
                if math.dist(p[:3], home[:3]) < 1e-5 and math.hypot(*s[:3]) < 1e-4:
                    break
                time.sleep(0.0005)
            async_t.append(time.perf_counter() - t0)
        steady_t = []
        for _ in range(100):
            t0 = time.perf_counter()
            c.isSteady()
            steady_t.append(time.perf_counter() - t0)
        print(f"moveL 5 cm at 0.25 m/s, 1.2 m/s^2: ideal (triangular) profile {ideal * 1e3:.1f} ms")
        print(f"  synchronous moveL, call to return:          {ms(sync_t)}  "
              f"({(statistics.median(sync_t) / ideal - 1) * 100:+.1f} % vs ideal)")
        print(f"  asynchronous moveL, until receive reports it: {ms(async_t)}  "
              f"({(statistics.median(async_t) / ideal - 1) * 100:+.1f} % vs ideal)")
        print(f"  non-real-time command round trip (isSteady):  {ms(steady_t)}")

        # -- servoL at 500 Hz, with a separate process measuring the data stream -----------
        results = []
        for run in range(args.runs):
            results.append(servo_run(vurc, c, home, args.duration, args.client_rt_priority))
            print(f"run {run + 1}: load average {os.getloadavg()[0]:.2f}")
        if args.runs > 1:
            print(f"targets (servoL >= 490 Hz, server < 40 % of a core, largest data gap < 20 ms) per run:")
            print("  run  servoL Hz  server CPU %  max gap ms (receiver / server)  exact 2 ms steps  met")
            met = 0
            for k, res in enumerate(results, 1):
                ok = res["rate_hz"] >= 490 and res["cpu_pct"] < 40 and res["gap_ms"] < 20
                met += ok
                print(f"  {k:3d}  {res['rate_hz']:9.1f}  {res['cpu_pct']:12.1f}  {res['gap_ms']:12.1f} / "
                      f"{res['server_gap_ms']:5.1f}          {100 * res['exact']:6.2f} %       {'yes' if ok else 'NO'}")
            print(f"  targets met in {met} of {args.runs} runs; medians: {statistics.median(r['rate_hz'] for r in results):.1f} Hz, "
                  f"{statistics.median(r['cpu_pct'] for r in results):.1f} % CPU, "
                  f"{statistics.median(r['gap_ms'] for r in results):.1f} ms largest gap")
        c.stopScript()
        c.disconnect()
        r.disconnect()
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
