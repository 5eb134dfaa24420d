"""What the live view costs the loop, and how late its pictures are, on `urbop run --sim`.

In one run of this script, alternating (the order turns by one each round, so that the
machine's drifting load falls on all alike), per round one run of each condition (--conditions):
  * none: without --view;
  * socket: with --view and a plain WebSocket client that takes every frame and answers "drawn"
    at once (urbop's own cost: the server's thread, downscaling and encoding, no browser);
  * root: with --view and a page open in headless Chromium (Debian's chromium, driven by
    playwright) started as this script is, by root here: chromium then raises its display
    threads (main, IO, GPU compositor, renderer compositor) to nice -8, above urbop's loop;
  * user: the same browser without CAP_SYS_NICE (setpriv), as a person's browser runs: it
    cannot raise any thread, all stay at the nice it was started with (urbop's);
  * user-nice10: that, started under nice -n 10 (a browser a person starts at low priority);
and per condition the median over runs of each run's
  * frame-to-command p99 (frame available -> tilt in the mailbox, summary.json processing_ms),
  * streamer lateness p99 (tick deadline -> command handed to ur_rtde),
with the median over rounds of the ratio to the same round's run without a page (target: within
10 %), the CPU of urbop and of the browser, the browser threads' nice values, and, with a page,
the page latency: capture of a frame -> the page's "drawn" reply for it (an upper bound on
capture -> shown by one loopback message; /stats.json of the view) and the frames it drew.

With ``--rig``, the runs are ``urbop run --robot-ip`` as on a rig instead: one virtual controller
for the whole benchmark (its own process, SCHED_FIFO 30 where permitted, as a real controller is
its own machine), and as the camera a video of a ball circling the plate (rendered once by the
twin's camera at the config's size, decoded at 30 Hz as a webcam's MJPEG stream is), so no twin
physics, renderer or pose reader shares urbop's process or its interpreter lock.

    python benchmarks/view.py [--runs 3] [--duration 8] [--config FILE] [--rig] [--conditions none,socket,root,user,user-nice10]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def browser_executable(chromium: str, nice: int, tmp: str, as_user: bool = False, cpus: str = "") -> str:
    """``chromium`` itself, or a wrapper in ``tmp`` that execs it under ``nice -n NICE`` and/or
    (``as_user``) without CAP_SYS_NICE. Run by root, chromium raises its display threads (its
    main and IO threads, the GPU process's compositor, each renderer's compositor) to nice -8;
    started by a user without that capability, as a person's browser is, it cannot, and they stay
    at the nice it was started with. ``cpus``: a taskset CPU list the browser is confined to."""
    if nice <= 0 and not as_user and not cpus:
        return chromium
    wrapper = Path(tmp) / f"chromium-nice{nice}{'-user' if as_user else ''}{'-cpu' + cpus if cpus else ''}"
    pre = f"taskset -c {cpus} " if cpus else ""
    pre += "setpriv --bounding-set -sys_nice --inh-caps -sys_nice " if as_user else ""
    pre += f"nice -n {int(nice)} " if nice > 0 else ""
    wrapper.write_text(f'#!/bin/sh\nexec {pre}{chromium} "$@"\n')
    wrapper.chmod(0o755)
    return str(wrapper)


def browser_procs(user_data_dir: str) -> list[int]:
    """The pids of one chromium: the processes whose command line names ``user_data_dir`` (its
    browser process) and their descendants (GPU, network, renderers, zygotes)."""
    ppid: dict[int, int] = {}
    mine: set[int] = set()
    key = f"--user-data-dir={user_data_dir}".encode()
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            ppid[int(d)] = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            if key in Path(f"/proc/{d}/cmdline").read_bytes():
                mine.add(int(d))
        except OSError:
            continue
    out = []
    for pid in ppid:
        q = pid
        while q in ppid and q > 1 and q not in mine:
            q = ppid[q]
        if q in mine:
            out.append(pid)
    return out


def browser_cpu_s(user_data_dir: str) -> dict[int, float]:
    """CPU seconds (user + system) of each process of that chromium."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for pid in browser_procs(user_data_dir):
        try:
            f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[pid] = (int(f[11]) + int(f[12])) / tick
    return out


def chromium_thread_nices(user_data_dir: str) -> dict[int, int]:
    """How many threads of that chromium run at each nice value."""
    out: dict[int, int] = {}
    for pid in browser_procs(user_data_dir):
        try:
            tasks = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for t in tasks:
            try:
                ni = int(Path(f"/proc/{pid}/task/{t}/stat").read_text().rsplit(")", 1)[1].split()[16])
            except (OSError, IndexError, ValueError):
                continue
            out[ni] = out.get(ni, 0) + 1
    return out


class SocketClient:
    """A page without a browser: takes every frame over the view's WebSocket and acknowledges it
    at once (in a thread of this script, with its own event loop)."""

    def __init__(self) -> None:
        self.url = ""
        self.frames = 0
        self._th: threading.Thread | None = None

    def goto(self, url: str) -> None:
        if url == "about:blank":
            if self._th is not None:
                self._th.join(30)
            return
        self.url, self.frames = url, 0
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def evaluate(self, _expr: str) -> int:
        return self.frames

    def _run(self) -> None:
        import asyncio

        import aiohttp

        async def client() -> None:
            async with aiohttp.ClientSession() as s, s.ws_connect(self.url + "ws") as ws:
                header = None
                async for msg in ws:
                    if msg.type == aiohttp.WSMsgType.BINARY and header is not None:
                        self.frames += 1
                        await ws.send_str(json.dumps({"type": "drawn", "seq": header["seq"]}))
                    elif msg.type == aiohttp.WSMsgType.TEXT:
                        header = json.loads(msg.data).get("frame", header)

        try:
            asyncio.run(client())
        except Exception:  # noqa: BLE001 - the run ended and closed the server
            pass


def read_view_url(p: subprocess.Popen) -> str:
    """The live view's URL from a starting `urbop run --view`'s output (or exit saying why not)."""
    for line in p.stdout:
        m = re.search(r"live view at (http://\S+/)", line)
        if m:
            return m.group(1)
    raise SystemExit(f"no view URL: {p.stderr.read()}")


def one_run(duration: float, workdir: Path, tag: str, page, udd: str | None = None, config: str | None = None,
            rig: dict | None = None, extra_env: dict | None = None, hog: str | None = None) -> dict:
    out = workdir / tag
    if rig is None:
        cmd = [sys.executable, "-m", "urbop", "run", "--sim"]
    else:
        rig["vurc"].faults.home()
        cmd = [sys.executable, "-m", "urbop", "run", "--robot-ip", rig["vurc"].host, "--camera", str(rig["video"]),
               "--calibration", str(rig["cal"]), "--hsv", str(rig["hsv"])]
    cmd += ["--quiet", "--duration", str(duration), "--out", str(out)]
    if config:
        cmd += ["--config", config]
    if page is not None:
        cmd += ["--view", "0"]
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"), **(extra_env or {}))
    hog_p = subprocess.Popen([sys.executable, "-c", HOG_CODE[hog]]) if hog else None
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    stats: dict = {}
    if page is not None:
        url = read_view_url(p)
        page.goto(url)
        shown0 = 0

        def poll() -> None:
            t_nice = time.monotonic() + duration / 2
            while p.poll() is None:
                if udd is not None and "chromium_nices" not in stats and time.monotonic() > t_nice:
                    stats["chromium_nices"] = chromium_thread_nices(udd)
                try:
                    with urllib.request.urlopen(url + "stats.json", timeout=1) as r:
                        stats.update(json.loads(r.read()))
                except OSError:
                    pass
                time.sleep(0.5)

        th = threading.Thread(target=poll, daemon=True)
        th.start()
    browser0 = browser_cpu_s(udd) if udd is not None else {}
    _, err = p.communicate(timeout=duration + 120)
    browser1 = browser_cpu_s(udd) if udd is not None else {}
    browser_s = sum(c - browser0.get(pid, 0.0) for pid, c in browser1.items())
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if hog_p is not None:                  # after urbop's CPU is read: the hog's is not urbop's
        hog_p.kill()
        hog_p.wait()
    if page is not None:
        th.join(2)
        stats["page_frames_drawn"] = page.evaluate("window.urbopView ? window.urbopView.framesShown : 0") - shown0
        page.goto("about:blank")
    if p.returncode != 0:
        return {"failed": f"exit {p.returncode}: {err.strip().splitlines()[-1] if err.strip() else ''}"}
    s = json.loads((out / "summary.json").read_text())
    with open(out / "trajectory.csv") as fh:
        proc_ms = [1000 * float(r["processing_s"]) for r in csv.DictReader(fh) if r["processing_s"]]
    with open(out / "ticks.csv") as fh:
        late_ms = [1000 * float(r["lateness_s"]) for r in csv.DictReader(fh) if r["lateness_s"]]
    return {"frame_to_command_p99_ms": s["processing_ms"]["p99"],
            "samples": {"frame_to_command_p99_ms": proc_ms, "lateness_p99_ms": late_ms},
            "lateness_p99_ms": 1000 * s["streamer"]["lateness"]["p99_s"],
            "overruns": s["streamer"]["overruns"], "frames": s["frames"], "view": stats,
            "realtime": (s["streamer"].get("realtime"), s["streamer"].get("client_realtime"),
                         s["streamer"].get("loop_realtime", "not asked"),
                         (s.get("virtual_controller") or {}).get("scheduling", rig["vurc"].scheduling if rig else "?")),
            # CPU of urbop with its virtual controller and ur_rtde worker, and of the browser, per
            # second of the run (cores busy).
            "urbop_cores": (ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime) / s["duration_s"],
            "browser_cores": browser_s / s["duration_s"],
            "load": os.getloadavg()[0]}


def make_rig(tmp: str, config: str | None, duration: float) -> dict:
    """The --rig material: a video of a ball circling the plate at the config's camera size,
    its calibrations, and a virtual controller (started here, stopped by the caller)."""
    import math

    import cv2

    from urbop.config import load_config
    from urbop.sim.camera import SyntheticCamera, write_synthetic_calibration
    from urbop.sim.vurc.launcher import TWIN_RT_PRIORITY, VurcProcess

    cfg = load_config(config)
    d = Path(tempfile.mkdtemp(dir=tmp))
    cal, hsv = write_synthetic_calibration(str(d), cfg.camera, cfg.plate, cfg.ball, cfg.render)
    cam = SyntheticCamera(cfg.camera, cfg.plate, cfg.ball, cfg.render, seed=7)
    fps = cfg.camera.fps
    video = d / "ball.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), fps, (cfg.camera.width_px, cfg.camera.height_px))
    for i in range(int((duration + 3.0) * fps)):
        a = 2 * math.pi * i / (4.0 * fps)                     # once round every 4 s, 3 cm out
        w.write(cam.render([(0.03 * math.cos(a), 0.03 * math.sin(a))], i))
    w.release()
    vurc = VurcProcess(host="auto", rt_priority=TWIN_RT_PRIORITY, rt_if_permitted=True).start()
    return {"video": video, "cal": Path(cal), "hsv": Path(hsv), "vurc": vurc}


CONDITIONS = {   # key: (label, page: None / "socket" / (nice, as_user[, taskset cpus]))
    "none": ("without a page", None),
    "socket": ("socket client", "socket"),
    "root": ("Chromium, root", (0, False)),
    "user": ("Chromium, as a user", (0, True)),
    "user-nice10": ("Chromium, user, nice 10", (10, True)),
    # OpenCV's own worker threads run at normal priority while the loop's path is raised: the
    # same two conditions with OpenCV on the calling thread only (compare them with each other)
    "none-cv1": ("no page, OpenCV 1 thread", None),
    "user-cv1": ("user, OpenCV 1 thread", (0, True)),
    # The view's server in a thread of the loop's process (as before it had a process of its
    # own): its work then runs under the loop's interpreter lock
    "socket-thread": ("socket client, server in the loop's process", "socket"),
    "user-thread": ("Chromium as a user, server in the loop's process", (0, True)),
}
# No page: a program beside the run that takes about as much CPU as the browser does (0.25 of a
# core, 10 ms of every 40), streaming through memory (a 64 MB copy: what a browser's decoding and
# drawing share with a 1080p detection) or computing in its registers (the caches left alone).
# If the first costs the loop what a browser costs and the second does not, the browser's cost is
# the memory both share, which no scheduling within urbop governs.
# The view's bridge thread (in the loop's process) at normal scheduling instead of SCHED_FIFO 1.
CONDITIONS.update({"socket-bnormal": ("socket client, bridge at normal scheduling", "socket"),
                   "user-bnormal": ("Chromium as a user, bridge at normal scheduling", (0, True))})
CONDITION_ENV_EXP = {"socket-bnormal": {"URBOP_VIEW_BRIDGE_RT_PRIORITY": "0"},
                     "user-bnormal": {"URBOP_VIEW_BRIDGE_RT_PRIORITY": "0"}}
# The browser confined to one of the two CPUs (taskset): whether its cost is its sharing a core
# with the loop (its caches, its context switches) or what every core shares (L3, memory).
CONDITIONS.update({"user-cpu0": ("Chromium as a user, on CPU 0 only", (0, True, "0"))})
CONDITIONS.update({"memhog": ("no page, a memory-streaming program 0.25 cores", None),
                   "cpuhog": ("no page, a computing program 0.25 cores", None)})
HOG_CODE = {
    "memhog": "import time, numpy as np\na = np.ones(8 << 20); b = np.empty_like(a)\n"
              "while True:\n t = time.perf_counter()\n while time.perf_counter() - t < 0.010: np.copyto(b, a)\n"
              " time.sleep(0.030)\n",
    "cpuhog": "import time\nwhile True:\n t = time.perf_counter()\n while time.perf_counter() - t < 0.010: pass\n"
              " time.sleep(0.030)\n",
}
CONDITION_ENV = {"none-cv1": {"OPENCV_FOR_THREADS_NUM": "1"}, "user-cv1": {"OPENCV_FOR_THREADS_NUM": "1"},
                 "socket-thread": {"URBOP_VIEW_IN_THREAD": "1"}, "user-thread": {"URBOP_VIEW_IN_THREAD": "1"},
                 **CONDITION_ENV_EXP}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="runs per condition (default 3)")
    ap.add_argument("--duration", type=float, default=8.0, help="seconds per run (default 8)")
    ap.add_argument("--config", help="a config file for the runs (default urbop's: the 1080p twin camera)")
    ap.add_argument("--rig", action="store_true",
                    help="urbop run --robot-ip against one virtual controller, a video as the camera (see above)")
    ap.add_argument("--conditions", default="none,socket,root,user,user-nice10",
                    help="which, in this order, each run: " + ", ".join(f"{k} ({v[0]})" for k, v in CONDITIONS.items())
                         + " (default all; 'none' always first: the ratios are to it)")
    a = ap.parse_args()
    keys = [k.strip() for k in a.conditions.split(",") if k.strip()]
    bad = [k for k in keys if k not in CONDITIONS]
    if bad:
        raise SystemExit(f"--conditions: unknown {', '.join(bad)}; expected some of {', '.join(CONDITIONS)}")
    keys = ["none"] + [k for k in keys if k != "none"]
    chromium = shutil.which("chromium")
    if chromium is None and any(isinstance(CONDITIONS[k][1], tuple) for k in keys):
        raise SystemExit("benchmarks/view.py needs Debian's chromium (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    res: dict[str, list[dict]] = {k: [] for k in keys}
    sock = SocketClient()
    failed: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as pw:
        rig = make_rig(tmp, a.config, a.duration) if a.rig else None
        pages, ctxs, udds = {}, [], {}
        for k in keys:
            spec = CONDITIONS[k][1]
            if spec == "socket":
                pages[k] = sock
            elif isinstance(spec, tuple):
                udds[k] = tempfile.mkdtemp(dir=tmp)
                ctx = pw.chromium.launch_persistent_context(
                    udds[k], executable_path=browser_executable(chromium, spec[0], tmp, spec[1], *spec[2:]),
                    args=CHROMIUM_ARGS, headless=True, viewport={"width": 1400, "height": 1000})
                ctxs.append(ctx)
                pages[k] = ctx.new_page()
            else:
                pages[k] = None
        for run in range(a.runs):
            # The order turns by one each round (the machine's load drifts); round by round each
            # condition is compared with the run without a page of the same round.
            for k in keys[run % len(keys):] + keys[:run % len(keys)]:
                name, pg = CONDITIONS[k][0], pages[k]
                r = one_run(a.duration, Path(tmp), f"{k}-{run}", pg, udds.get(k), a.config, rig, CONDITION_ENV.get(k),
                            k if k in HOG_CODE else None)
                if "failed" in r:
                    failed.setdefault(name, []).append(r["failed"])
                    print(f"  run {run + 1} {name:24s}: FAILED ({r['failed']}); left out of the medians", flush=True)
                    continue
                r["round"] = run
                res[k].append(r)
                v = r["view"]
                lat = (v.get("page_latency_ms") or {})
                nices = v.get("chromium_nices")
                print(f"  run {run + 1} {name:24s}: frame-to-command p99 {r['frame_to_command_p99_ms']:5.1f} ms, "
                      f"lateness p99 {r['lateness_p99_ms']:5.2f} ms, overruns {r['overruns']}, frames {r['frames']}, urbop "
                      f"{r['urbop_cores']:.2f} cores" + (f", browser {r['browser_cores']:.2f} cores"
                                                         if k in udds else "")
                      + f", load {r['load']:.1f}"
                      + (f"; page drew {v.get('page_frames_drawn')} frames of {v.get('frames_published')}, latency "
                         f"median {lat.get('median') or float('nan'):.0f} ms p99 {lat.get('p99') or float('nan'):.0f} ms"
                         if pg else "")
                      + (f"; chromium threads by nice {dict(sorted(nices.items()))}" if nices else ""), flush=True)
        for ctx in ctxs:
            ctx.close()
        if rig is not None:
            rig["vurc"].stop()
    done = [k for k in keys if res[k]]
    if "none" not in done:
        raise SystemExit("no run without a page succeeded: nothing to compare with")
    med = {k: {m: statistics.median(r[m] for r in res[k]) for m in ("frame_to_command_p99_ms", "lateness_p99_ms",
                                                                  "urbop_cores", "browser_cores")} for k in done}
    loads = [r["load"] for k in done for r in res[k]]
    base_of = {r["round"]: r for r in res["none"]}

    def ratio(k: str, m: str) -> float:
        """The median over rounds of this condition's figure over that of the round's run without a page."""
        rs = [r[m] / base_of[r["round"]][m] for r in res[k] if r["round"] in base_of and base_of[r["round"]][m] > 0]
        return statistics.median(rs) if rs else float("nan")

    what = "--robot-ip (a virtual controller) --camera (a video)" if a.rig else "--sim"
    print(f"\nurbop run {what}{' --config ' + a.config if a.config else ''}, {a.runs} runs of {a.duration:g} s per condition, alternating (medians of the per-run "
          f"p99s; in brackets the median over rounds of the ratio to the round's run without a page, target <= 1.10); "
          f"load average {min(loads):.1f}-{max(loads):.1f}:")
    print(f"  {'':30s}" + "".join(f" {CONDITIONS[k][0]:>24s}" for k in done))
    for m, label in (("frame_to_command_p99_ms", "frame-to-command p99 (ms)"),
                     ("lateness_p99_ms", "streamer lateness p99 (ms)"),
                     ("urbop_cores", "urbop CPU (cores, incl. vurc)")):
        print(f"  {label:30s}" + "".join(f" {med[k][m]:>15.2f} ({ratio(k, m):4.2f}x)" for k in done))
    print(f"  {'the browser CPU (cores)':30s}" + "".join(
        f" {med[k]['browser_cores']:>24.2f}" if isinstance(CONDITIONS[k][1], tuple) else f" {'-':>24s}" for k in done))
    # The p99 of one 8 s run rests on its 2-3 slowest of ~240 frames, so the per-round ratios
    # scatter by +-30 %. Pooled: every frame (tick) of a condition's runs, one p99, and the ratio's
    # 90 % interval from resampling the runs of each condition (2000 draws).
    import random

    def p99(xs: list[float]) -> float:
        xs = sorted(xs)
        return xs[min(len(xs) - 1, int(round(0.99 * (len(xs) - 1))))] if xs else float("nan")

    rng = random.Random(1)
    print("  pooled over the runs (p99 of every frame / tick of a condition; ratio to without a page, 90 % interval "
          "from resampling runs):")
    for m, label in (("frame_to_command_p99_ms", "frame-to-command p99 (ms)"), ("lateness_p99_ms", "streamer lateness p99 (ms)")):
        base_runs = [r["samples"][m] for r in res["none"]]
        base = p99([x for run in base_runs for x in run])
        cells = []
        for k in done:
            runs = [r["samples"][m] for r in res[k]]
            v = p99([x for run in runs for x in run])
            if k == "none":
                cells.append(f" {v:>15.2f}         ")
                continue
            draws = sorted(p99([x for run in rng.choices(runs, k=len(runs)) for x in run])
                           / p99([x for run in rng.choices(base_runs, k=len(base_runs)) for x in run])
                           for _ in range(2000))
            cells.append(f" {v:>7.2f} ({v / base:4.2f}x, {draws[100]:4.2f}-{draws[1899]:4.2f})")
        print(f"  {label:30s}" + "".join(cells))
    rt = {r["realtime"] for k in done for r in res[k]}
    print(f"  urbop's streamer thread / ur_rtde worker / the loop's frame-to-mailbox path / the virtual controller got: "
          f"{'; '.join(' / '.join(str(v) for v in r) for r in sorted(rt, key=str))} (the rest of the loop thread "
          f"and the twin's renderer: normal scheduling at this script's nice, {os.nice(0)})")
    for k in done:
        if not isinstance(CONDITIONS[k][1], tuple):
            continue
        nices: dict[int, int] = {}
        for r in res[k]:
            for ni, n in (r["view"].get("chromium_nices") or {}).items():
                nices[ni] = max(nices.get(ni, 0), n)
        lats = [x for x in (r["view"].get("page_latency_ms", {}).get("median") for r in res[k]) if x is not None]
        drawn = [r["view"].get("page_frames_drawn", 0) / a.duration for r in res[k]]
        print(f"  {CONDITIONS[k][0]}: page latency, capture -> drawn, median "
              f"{statistics.median(lats) if lats else float('nan'):.0f} ms (per run {', '.join(f'{x:.0f}' for x in lats)}; "
              f"target <= 150 ms); page drew {statistics.median(drawn):.1f} frames/s; its threads by nice "
              f"{dict(sorted(nices.items()))}")
    for name, why in failed.items():
        print(f"  FAILED runs ({name}): {len(why)}: {'; '.join(why)}")


if __name__ == "__main__":
    main()
