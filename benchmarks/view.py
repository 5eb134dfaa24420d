"""What the live view costs the loop, and how late its pictures are, on `urbop run --sim`.

In one run of this script, alternating (so that the machine's load falls on all alike):
  * without --view;
  * with --view and a plain WebSocket client that takes every frame and answers "drawn" at once
    (urbop's own cost: the server's thread, downscaling and encoding, no browser);
  * with --view and a page open in headless Chromium (Debian's chromium, driven by playwright);
and per condition the median over runs of each run's
  * frame-to-command p99 (frame available -> tilt in the mailbox, summary.json processing_ms),
  * streamer lateness p99 (tick deadline -> command handed to ur_rtde),
side by side with the ratio (target: within 10 %), and, with the page, the page latency:
capture of a frame -> the page's "drawn" reply for it (an upper bound on capture -> shown by one
loopback message; /stats.json of the view), median and p99, and the frames the page drew.

    python benchmarks/view.py [--runs 3] [--duration 8]
"""

from __future__ import annotations

import argparse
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
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def browser_executable(chromium: str, nice: int, tmp: str) -> str:
    """``chromium`` itself, or (``nice`` > 0) a wrapper in ``tmp`` that execs it under
    ``nice -n NICE``: a browser started at a lower priority, as a person may start theirs."""
    if nice <= 0:
        return chromium
    wrapper = Path(tmp) / f"chromium-nice{nice}"
    wrapper.write_text(f'#!/bin/sh\nexec nice -n {int(nice)} {chromium} "$@"\n')
    wrapper.chmod(0o755)
    return str(wrapper)


def _tree_cpu_s(root: int, exclude: int | None = None) -> float:
    """CPU seconds (user + system) of the live descendants of ``root`` (not of ``exclude``):
    the browser and playwright's driver, here."""
    ppid: dict[int, int] = {}
    cpu: dict[int, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            fields = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        ppid[int(d)] = int(fields[1])
        cpu[int(d)] = (int(fields[11]) + int(fields[12])) / tick
    total = 0.0
    for pid in cpu:
        q, inside = pid, False
        while q in ppid and q > 1:
            if q == exclude:
                inside = False
                break
            if ppid[q] == root:
                inside = True
                break
            q = ppid[q]
        if inside and pid != exclude:
            total += cpu[pid]
    return total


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


def one_run(duration: float, workdir: Path, tag: str, page) -> dict:
    out = workdir / tag
    cmd = [sys.executable, "-m", "urbop", "run", "--sim", "--quiet", "--duration", str(duration), "--out", str(out)]
    if page is not None:
        cmd += ["--view", "0"]
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    stats: dict = {}
    if page is not None:
        url = None
        for line in p.stdout:
            m = re.search(r"live view at (http://\S+/)", line)
            if m:
                url = m.group(1)
                break
        if url is None:
            raise SystemExit(f"no view URL: {p.stderr.read()}")
        page.goto(url)
        shown0 = 0

        def poll() -> None:
            while p.poll() is None:
                try:
                    with urllib.request.urlopen(url + "stats.json", timeout=1) as r:
                        stats.update(json.loads(r.read()))
                except OSError:
                    pass
                time.sleep(0.5)

        th = threading.Thread(target=poll, daemon=True)
        th.start()
    browser0 = _tree_cpu_s(os.getpid(), exclude=p.pid)
    _, err = p.communicate(timeout=duration + 120)
    browser_s = _tree_cpu_s(os.getpid()) - browser0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if page is not None:
        th.join(2)
        stats["page_frames_drawn"] = page.evaluate("window.urbopView ? window.urbopView.framesShown : 0") - shown0
        page.goto("about:blank")
    if p.returncode != 0:
        return {"failed": f"exit {p.returncode}: {err.strip().splitlines()[-1] if err.strip() else ''}"}
    s = json.loads((out / "summary.json").read_text())
    return {"frame_to_command_p99_ms": s["processing_ms"]["p99"],
            "lateness_p99_ms": 1000 * s["streamer"]["lateness"]["p99_s"],
            "overruns": s["streamer"]["overruns"], "frames": s["frames"], "view": stats,
            # CPU of urbop with its virtual controller and ur_rtde worker, and of the browser, per
            # second of the run (cores busy).
            "urbop_cores": (ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime) / s["duration_s"],
            "browser_cores": browser_s / s["duration_s"] if page is not None else 0.0,
            "load": os.getloadavg()[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="runs per condition (default 3)")
    ap.add_argument("--duration", type=float, default=8.0, help="seconds per run (default 8)")
    a = ap.parse_args()
    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("benchmarks/view.py needs Debian's chromium (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    res: dict[str, list[dict]] = {"without a page": [], "socket client": [], "with a page open": []}
    sock = SocketClient()
    failed: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(tempfile.mkdtemp(dir=tmp), executable_path=chromium,
                                                    args=CHROMIUM_ARGS, headless=True,
                                                    viewport={"width": 1400, "height": 1000})
        page = ctx.new_page()
        for k in range(a.runs):
            for name, pg in (("without a page", None), ("socket client", sock), ("with a page open", page)):
                r = one_run(a.duration, Path(tmp), f"{name.split()[0]}-{name.split()[-1]}-{k}", pg)
                if "failed" in r:
                    failed.setdefault(name, []).append(r["failed"])
                    print(f"  run {k + 1} {name:17s}: FAILED ({r['failed']}); left out of the medians", flush=True)
                    continue
                res[name].append(r)
                v = r["view"]
                lat = (v.get("page_latency_ms") or {})
                print(f"  run {k + 1} {name:17s}: frame-to-command p99 {r['frame_to_command_p99_ms']:5.1f} ms, "
                      f"lateness p99 {r['lateness_p99_ms']:5.2f} ms, overruns {r['overruns']}, urbop "
                      f"{r['urbop_cores']:.2f} cores" + (f", browser {r['browser_cores']:.2f} cores" if pg is page else "")
                      + f", load {r['load']:.1f}"
                      + (f"; page drew {v.get('page_frames_drawn')} frames of {v.get('frames_published')}, latency "
                         f"median {lat.get('median') or float('nan'):.0f} ms p99 {lat.get('p99') or float('nan'):.0f} ms"
                         if pg else ""), flush=True)
        ctx.close()
    med = {name: {k: statistics.median(r[k] for r in rs) for k in ("frame_to_command_p99_ms", "lateness_p99_ms")}
           for name, rs in res.items()}
    base, bare, view = med["without a page"], med["socket client"], med["with a page open"]
    print(f"\nurbop run --sim, {a.runs} runs of {a.duration:g} s per condition (medians of the per-run p99s; "
          f"ratios to 'without a page', target <= 1.10):")
    print(f"  {'':30s} {'without a page':>15s} {'socket client':>14s} {'ratio':>6s} {'page in Chromium':>17s} {'ratio':>6s}")
    for key, label in (("frame_to_command_p99_ms", "frame-to-command p99 (ms)"),
                       ("lateness_p99_ms", "streamer lateness p99 (ms)")):
        print(f"  {label:30s} {base[key]:15.2f} {bare[key]:14.2f} {bare[key] / base[key]:6.2f} {view[key]:17.2f} "
              f"{view[key] / base[key]:6.2f}")
    cores = {name: statistics.median(r["urbop_cores"] for r in rs) for name, rs in res.items()}
    print(f"  {'urbop CPU (cores, incl. vurc)':30s} {cores['without a page']:15.2f} {cores['socket client']:14.2f} "
          f"{cores['socket client'] / cores['without a page']:6.2f} {cores['with a page open']:17.2f} "
          f"{cores['with a page open'] / cores['without a page']:6.2f}")
    print(f"  the browser's own CPU: {statistics.median(r['browser_cores'] for r in res['with a page open']):.2f} cores "
          f"(of the machine's {os.cpu_count()})")
    for name, why in failed.items():
        print(f"  FAILED runs ({name}): {len(why)}: {'; '.join(why)}")
    lats = [r["view"].get("page_latency_ms", {}).get("median") for r in res["with a page open"]]
    lats = [x for x in lats if x is not None]
    drawn = [r["view"].get("page_frames_drawn", 0) / a.duration for r in res["with a page open"]]
    if lats:
        print(f"  page latency, capture -> drawn on the page: median {statistics.median(lats):.0f} ms "
              f"(per run {', '.join(f'{x:.0f}' for x in lats)}; target <= 150 ms); page drew "
              f"{statistics.median(drawn):.1f} frames/s")


if __name__ == "__main__":
    main()
