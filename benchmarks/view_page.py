"""What the live view's page costs the browser: a profile of one page in headless Chromium.

Runs `urbop run --sim --view 0` with a page open in Debian's chromium (driven by playwright)
and prints, over the run's steady part (from the first frame shown to the end):
  * the WebSocket traffic the page receives: messages per second (text / binary), the JPEG
    frames' rate and size, and the bytes per second;
  * what the page did per second: frames drawn, chart redraws, state-panel updates (the
    page's own counters, window.urbopView);
  * the CPU of Chromium's processes by type (browser, renderer, gpu-process, utility), in
    cores, from /proc/<pid>/stat; with --nice N the browser is started under `nice -n N`.

Counting the WebSocket frames goes through playwright's protocol events, which adds a little
to the browser process's own CPU; the renderer's figure is the page's.

    python benchmarks/view_page.py [--duration 10] [--runs 1] [--nice 0] [--config FILE] [--src DIR ...]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from view import CHROMIUM_ARGS, browser_executable, read_view_url  # noqa: E402


def chromium_cpu_by_type(root: int) -> dict[str, float]:
    """CPU seconds (user + system) of the live chromium descendants of ``root``, by process type."""
    tick = os.sysconf("SC_CLK_TCK")
    ppid: dict[int, int] = {}
    info: dict[int, tuple[float, str]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            # Chromium rewrites its children's command lines as one string (setproctitle).
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").split()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        ppid[int(d)] = int(fields[1])
        exe = os.path.basename(cmd[0].decode(errors="replace")) if cmd and cmd[0] else ""
        if "chrom" not in exe:
            continue
        kind = "browser"
        for a in cmd[1:]:
            if a.startswith(b"--type="):
                kind = a[7:].decode()
                if kind == "utility":
                    for b in cmd[1:]:
                        if b.startswith(b"--utility-sub-type="):
                            kind = "utility " + b.split(b"=", 1)[1].decode().split(".")[-1]
                break
        info[int(d)] = ((int(fields[11]) + int(fields[12])) / tick, kind)
    out: dict[str, float] = {}
    for pid, (cpu, kind) in info.items():
        q = pid
        while q in ppid and q > 1 and q != root:
            q = ppid[q]
        if q == root:
            out[kind] = out.get(kind, 0.0) + cpu
    return out


def profile_once(src: Path, duration: float, nice: int, config: str | None, tmp: str, chromium: str) -> dict:
    """One run of ``urbop run --sim --view`` (urbop from ``src``) with a page open: its figures."""
    from playwright.sync_api import sync_playwright

    cmd = [sys.executable, "-m", "urbop", "run", "--sim", "--quiet", "--duration", str(duration),
           "--out", tempfile.mkdtemp(dir=tmp), "--overwrite", "--view", "0"] + (["--config", config] if config else [])
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONPATH=str(src)))
    url = read_view_url(p)
    ws_log: list[tuple[float, bool, int]] = []        # (monotonic, binary, bytes)
    lock = threading.Lock()

    def on_ws(ws) -> None:
        def got(payload) -> None:
            with lock:
                ws_log.append((time.monotonic(), isinstance(payload, bytes), len(payload)))
        ws.on("framereceived", got)

    samples = []
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            tempfile.mkdtemp(dir=tmp), executable_path=browser_executable(chromium, nice, tmp),
            args=CHROMIUM_ARGS, headless=True, viewport={"width": 1400, "height": 1000})
        page = ctx.new_page()
        page.on("websocket", on_ws)
        page.goto(url)
        page.wait_for_function("window.urbopView && window.urbopView.framesShown >= 1", timeout=120_000)
        t0 = time.monotonic()
        c0 = page.evaluate("Object.assign({}, window.urbopView)")
        cpu0 = chromium_cpu_by_type(os.getpid())
        while p.poll() is None:
            try:
                c1 = page.evaluate("Object.assign({}, window.urbopView)")
                cpu1 = chromium_cpu_by_type(os.getpid())
                t1 = time.monotonic()
            except Exception:  # noqa: BLE001 - the page went away with the server
                break
            if c1.get("outcome"):
                break
            samples.append((t1, c1, cpu1))
            time.sleep(0.5)
        ctx.close()
    _, err = p.communicate(timeout=120)
    if len(samples) < 2:
        raise SystemExit(f"the run ended before the page showed it for a second: {err.strip()[-300:]}")
    t1, c1, cpu1 = samples[-1]
    span = t1 - t0
    with lock:
        log = [e for e in ws_log if t0 <= e[0] <= t1]
    text = [e for e in log if not e[1]]
    binary = [e for e in log if e[1]]
    cores = {k: (cpu1.get(k, 0.0) - cpu0.get(k, 0.0)) / span for k in sorted(set(cpu0) | set(cpu1))}
    page_rates = {key: (c1[key] - c0.get(key, 0)) / span for key in ("framesShown", "chartDraws", "stateUpdates",
                                                                       "updates") if key in c1}
    return {"span_s": span, "text_per_s": len(text) / span, "jpeg_per_s": len(binary) / span,
            "jpeg_kb": statistics.median([e[2] for e in binary]) / 1e3 if binary else 0.0,
            "kb_per_s": sum(e[2] for e in log) / span / 1e3, "page": page_rates, "cores": cores,
            "total_cores": sum(cores.values()), "load": os.getloadavg()[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of each run (default 10)")
    ap.add_argument("--runs", type=int, default=1, help="runs per source tree (default 1)")
    ap.add_argument("--nice", type=int, default=0, help="start chromium under nice -n N (default 0: as a user would)")
    ap.add_argument("--config", help="a config file for the run (default: urbop's defaults, 1080p camera)")
    ap.add_argument("--src", action="append", type=Path,
                    help="urbop's src/ to run (repeat to compare trees, e.g. an older page from `git archive`, "
                         "alternating run by run; default this checkout's)")
    a = ap.parse_args()
    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("benchmarks/view_page.py needs Debian's chromium (apt-get install chromium)")
    srcs = a.src or [ROOT / "src"]
    res: dict[Path, list[dict]] = {s: [] for s in srcs}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(a.runs):
            for src in srcs:
                r = profile_once(src, a.duration, a.nice, a.config, tmp, chromium)
                res[src].append(r)
                print(f"  run {k + 1} {src}: chromium {r['total_cores']:.2f} cores, page drew "
                      f"{r['page'].get('framesShown', 0):.1f} frames/s, load {r['load']:.1f}", flush=True)
    med = statistics.median
    for src, rs in res.items():
        print(f"\n{src}: urbop run --sim --view, a page in headless Chromium (nice {a.nice}), {len(rs)} run(s), "
              f"{med(r['span_s'] for r in rs):.1f} s measured each, medians (load {med(r['load'] for r in rs):.1f}):")
        print(f"  WebSocket to the page: {med(r['text_per_s'] for r in rs):5.1f} text msg/s, "
              f"{med(r['jpeg_per_s'] for r in rs):5.1f} JPEG/s, JPEG {med(r['jpeg_kb'] for r in rs):.1f} kB, "
              f"{med(r['kb_per_s'] for r in rs):.0f} kB/s in all")
        for key, label in (("framesShown", "frames drawn"), ("chartDraws", "chart redraws (all charts)"),
                           ("stateUpdates", "state-panel updates"), ("updates", "update messages handled")):
            vals = [r["page"][key] for r in rs if key in r["page"]]
            if vals:
                print(f"  page: {label:28s} {med(vals):6.1f} /s")
        kinds = sorted({k for r in rs for k in r["cores"]})
        for kind in kinds:
            c = med(r["cores"].get(kind, 0.0) for r in rs)
            if c >= 0.005:
                print(f"  chromium {kind:28s} {c:5.2f} cores")
        tot = [r["total_cores"] for r in rs]
        per_frame = [1000 * r["total_cores"] / r["page"]["framesShown"] for r in rs if r["page"].get("framesShown")]
        print(f"  chromium in all                       {med(tot):5.2f} cores (of {os.cpu_count()}; per run "
              f"{', '.join(f'{x:.2f}' for x in tot)})" + (f", {med(per_frame):.0f} ms of CPU per frame drawn"
                                                         if per_frame else ""))


if __name__ == "__main__":
    main()
