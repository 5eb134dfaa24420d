"""Make the live view's screenshots in docs/ (view-run.png, view-stopped.png, view-sweep.png,
view-record.png) with headless Chromium on real commands:

    python docs/view_screenshots.py
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def start(*args: str) -> tuple[subprocess.Popen, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    p = subprocess.Popen([sys.executable, "-m", "urbop", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, env=env, cwd=ROOT)
    for line in p.stdout:
        m = re.search(r"(http://127\.0\.0\.1:\d+/)", line)
        if m:
            return p, m.group(1)
    raise SystemExit(f"no URL from urbop {' '.join(args)}")


def main() -> None:
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(tempfile.mkdtemp(dir=tmp), executable_path=shutil.which("chromium"),
                                                    args=ARGS, headless=True, viewport={"width": 1300, "height": 900})
        page = ctx.new_page()
        # A run on the twin, seen 1.5 s after the release, then stopped from the page.
        p, url = start("run", "--sim", "--view", "0", "--duration", "60", "--start", "70,-40", "--quiet",
                       "--out", f"{tmp}/run")
        page.goto(url)
        page.wait_for_function("window.urbopView.lastT !== null && window.urbopView.lastT > 1.6", timeout=120_000)
        page.screenshot(path=str(ROOT / "docs" / "view-run.png"), full_page=True)
        time.sleep(2.0)
        page.click("#stop")
        page.wait_for_function("window.urbopView.outcome !== null", timeout=60_000)
        time.sleep(0.3)
        page.screenshot(path=str(ROOT / "docs" / "view-stopped.png"), full_page=True)
        p.wait(60)
        # A sweep filling in.
        p, url = start("sweep", "--set", "kp=0:5.6:8", "--set", "kd=0:14.8:8", "--set", "ki=0.13", "--units", "paper",
                       "--starts", "corners", "--seeds", "2", "--view", "0", "--out", f"{tmp}/sweep")
        page.goto(url)
        page.wait_for_function("window.urbopView.outcome !== null", timeout=600_000)
        page.screenshot(path=str(ROOT / "docs" / "view-sweep.png"), full_page=True)
        p.wait(60)
        # The sample record.
        p, url = start("view", "recordings/sim-320x180", "--once")
        page.goto(url)
        page.wait_for_function("window.urbopView.outcome !== null", timeout=60_000)
        page.screenshot(path=str(ROOT / "docs" / "view-record.png"), full_page=True)
        p.wait(60)
        ctx.close()
    print("wrote docs/view-run.png, view-stopped.png, view-sweep.png, view-record.png")


if __name__ == "__main__":
    main()
