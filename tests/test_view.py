"""The live view (``--view``, ``urbop view``): the feed drops and never queues, the server binds
loopback only and refuses what it must in one line, STOP is its only acting request, and, in a
real headless Chromium, a page on ``urbop run --sim --view 0`` shows frames and a moving plot
and its STOP button ends the run with the arm stopped and summary.json written."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SRC, in_ci
from test_run_sim import small_config
from urbop.view.feed import SAMPLES_KEPT, ViewFeed

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


# -- the feed ---------------------------------------------------------------------------------
def test_the_feed_keeps_only_the_latest_frame_and_a_bounded_ring_of_samples():
    feed = ViewFeed("run")
    images = [np.full((4, 4, 3), k, np.uint8) for k in range(5)]
    for k, im in enumerate(images):
        feed.frame(im, 10.0 + k, {"found": True, "u_px": 1.0})
    seq, image, capture_s, overlay = feed.latest_frame()
    assert seq == 5 and image is images[-1] and capture_s == 14.0 and overlay["found"] is True   # a reference, no copy
    for k in range(SAMPLES_KEPT + 10):
        feed.sample(k / 30, (0.01 * k, float("nan")), (0.1, 0.2), None, "track")
    u = feed.update_since(0, 0, 0)
    assert len(u["samples"]) == SAMPLES_KEPT                  # the oldest fell off
    assert u["samples"][-1][0] == SAMPLES_KEPT + 10
    assert u["samples"][-1][3] is None and u["samples"][-1][6] is None    # NaN -> null (JSON-safe)
    json.dumps(u, allow_nan=False)
    again = feed.update_since(u["samples"][-1][0], 0, 0)
    assert again["samples"] == []


def test_stop_acts_once_and_not_after_the_end():
    feed = ViewFeed("run")
    assert feed.request_stop() == "nothing to stop"
    presses = []
    feed.allow_stop(lambda: presses.append(1))
    assert feed.request_stop() == "stopping"
    assert feed.request_stop() == "already stopping"         # a second press never skips the levelling
    assert presses == [1]
    feed.finish("stopped", True)
    assert feed.request_stop() == "ended"


# -- the server (no browser) ------------------------------------------------------------------
def _get(url: str, method: str = "GET", headers: dict | None = None) -> tuple[int, bytes]:
    req = urllib.request.Request(url, method=method, headers=headers or {}, data=b"" if method == "POST" else None)
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def _stoppable_server():
    """A started view server on a feed whose STOP sets the returned event."""
    pytest.importorskip("aiohttp")
    from urbop.view.server import make_view_server

    feed = ViewFeed("run", {"title": "t"})
    pressed = threading.Event()
    feed.allow_stop(pressed.set)
    server = make_view_server(feed, "127.0.0.1", 0)
    return feed, pressed, server, server.start()


def test_the_server_serves_the_page_from_the_package_and_only_stop_acts():
    feed, pressed, server, url = _stoppable_server()
    try:
        assert re.fullmatch(r"http://127\.0\.0\.1:\d+/", url) and server.port != 0
        status, body = _get(url)
        assert status == 200 and b"/static/app.js" in body and b"/static/plot.js" in body
        for name in ("app.js", "plot.js", "style.css"):
            status, body = _get(url + "static/" + name)
            assert status == 200 and len(body) > 500, name
        assert b"http" not in _get(url + "static/plot.js")[1]      # no CDN, nothing fetched
        assert _get(url + "static/../feed.py")[0] == 404
        # Nothing but /stop takes a POST; /stop without the page's header is refused.
        assert _get(url, "POST")[0] == 405
        assert _get(url + "stats.json", "POST")[0] == 405
        assert _get(url + "stop", "POST")[0] == 403 and not pressed.is_set()
        status, body = _get(url + "stop", "POST", {"X-Urbop-Stop": "1"})
        assert status == 200 and json.loads(body)["result"] == "stopping" and pressed.is_set()
        assert json.loads(_get(url + "stop", "POST", {"X-Urbop-Stop": "1"})[1])["result"] == "already stopping"
        assert json.loads(_get(url + "stats.json")[1])["frames_sent"] == 0
    finally:
        server.close(linger_s=0)
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", server.port), timeout=1).close()


def test_a_frame_reaches_a_websocket_client_downscaled_and_only_after_the_previous_was_drawn():
    aiohttp = pytest.importorskip("aiohttp")
    import asyncio

    import cv2

    from urbop.view.server import make_view_server

    feed = ViewFeed("run")
    server = make_view_server(feed, "127.0.0.1", 0)
    url = server.start()
    feed.frame(np.zeros((1080, 1920, 3), np.uint8), time.monotonic(), {"found": False, "reason": "no blob"})

    async def client() -> tuple[dict, bytes, int]:
        async with aiohttp.ClientSession() as s, s.ws_connect(url + "ws") as ws:
            hello = json.loads((await ws.receive()).data)
            assert hello["type"] == "hello"
            header = None
            while header is None:
                m = json.loads((await ws.receive()).data)
                header = m.get("frame")
            jpeg = (await ws.receive()).data
            # Not acknowledged: a newer frame is not sent (for a while), only updates.
            feed.frame(np.zeros((1080, 1920, 3), np.uint8), time.monotonic(), {})
            more = 0
            for _ in range(6):
                m = await ws.receive()
                assert m.type == aiohttp.WSMsgType.TEXT and "frame" not in json.loads(m.data)
                more += 1
            await ws.send_str(json.dumps({"type": "drawn", "seq": header["seq"]}))
            while True:
                m = await ws.receive()
                if m.type == aiohttp.WSMsgType.TEXT and "frame" in json.loads(m.data):
                    return header, jpeg, more

    try:
        header, jpeg, more = asyncio.run(asyncio.wait_for(client(), 20))
    finally:
        server.close(linger_s=0)
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (360, 640, 3)
    assert header["width_px"] == 1920 and header["overlay"] == {"found": False, "reason": "no blob"}
    assert server.stats()["page_latency_ms"]["n"] == 1


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:                                   # a zombie (ended, not yet reaped) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except (OSError, IndexError):
        return False


def test_the_page_is_served_by_a_process_of_its_own_that_a_ctrl_c_does_not_end():
    """Nothing of the page's work runs in the loop's process (only the bridge thread); a SIGINT
    that reaches the view's process (Ctrl-C goes to the whole process group) leaves it serving,
    and the parent's STOP path still answers through it."""
    feed, pressed, server, url = _stoppable_server()
    try:
        assert server.pid is not None and server.pid != os.getpid() and _alive(server.pid)
        names = {t.name: t for t in threading.enumerate()}
        assert "urbop-view-bridge" in names and "urbop-view" not in names
        # The bridge runs SCHED_FIFO 1 where permitted (never preempted by a browser while it
        # holds the interpreter lock), else at normal scheduling, and says which.
        got = server.stats()["bridge_scheduling"]
        policy = os.sched_getscheduler(names["urbop-view-bridge"].native_id)
        if got == "SCHED_FIFO 1":
            assert policy == os.SCHED_FIFO and os.sched_getparam(names["urbop-view-bridge"].native_id).sched_priority == 1
        else:
            assert got.startswith("not granted") and policy == os.SCHED_OTHER, got
        os.kill(server.pid, signal.SIGINT)
        time.sleep(0.3)
        assert _alive(server.pid) and _get(url)[0] == 200
        status, body = _get(url + "stop", "POST", {"X-Urbop-Stop": "1"})
        assert status == 200 and json.loads(body)["result"] == "stopping" and pressed.is_set()
        feed.finish("stopped", True)
        for k in range(40):                  # the outcome reaches the view's process within ~0.1 s
            if json.loads(_get(url + "stop", "POST", {"X-Urbop-Stop": "1"})[1])["result"] == "ended":
                break
            time.sleep(0.05)
        else:
            pytest.fail("the view's process never learnt that the run had ended")
    finally:
        server.close(linger_s=0)
    assert not _alive(server.pid)


def test_a_view_process_that_dies_leaves_the_loop_publishing_and_says_so(capfd):
    pytest.importorskip("aiohttp")
    from urbop.view.server import make_view_server

    feed = ViewFeed("run")
    server = make_view_server(feed, "127.0.0.1", 0)
    server.start()
    os.kill(server.pid, signal.SIGKILL)
    t_end = time.monotonic() + 10
    while server.ended_early is None and time.monotonic() < t_end:
        feed.frame(np.zeros((48, 64, 3), np.uint8), time.monotonic(), {})      # the loop goes on
        feed.sample(0.0, (0.0, 0.0), (0.0, 0.0), None, "track")
        time.sleep(0.02)
    assert server.ended_early == "exit -9"
    assert "the live view's server process ended (exit -9); the run goes on without it" in capfd.readouterr().err
    feed.frame(np.zeros((48, 64, 3), np.uint8), time.monotonic(), {})
    server.close(linger_s=0)                  # no hang, no error


def test_the_view_process_ends_when_the_process_that_started_it_is_killed(tmp_path):
    """However the loop's process goes (SIGKILL here: no close, no finally), its view's
    process sees its pipe end and goes too: nothing is left serving the port."""
    pytest.importorskip("aiohttp")
    code = ("import os, sys, time\n"
            "from urbop.view.feed import ViewFeed\n"
            "from urbop.view.server import make_view_server\n"
            "s = make_view_server(ViewFeed('run'), '127.0.0.1', 0)\n"
            "s.start()\n"
            "print(s.pid, s.port, flush=True)\n"
            "time.sleep(60)\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONPATH=str(SRC)))
    try:
        line = p.stdout.readline()
        pid, port = (int(v) for v in line.split())
        assert _alive(pid)
        p.kill()
        p.wait(10)
        t_end = time.monotonic() + 10
        while _alive(pid) and time.monotonic() < t_end:
            time.sleep(0.05)
        assert not _alive(pid), "the view's process outlived the process that started it"
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
    finally:
        p.kill()
        p.wait(10)


# -- the command line -------------------------------------------------------------------------
@pytest.mark.parametrize("args, needle", [
    (["run", "--sim", "--view", "0", "--view-host", "10.1.2.3"], "--view-host must be a loopback address"),
    (["run", "--sim", "--view", "0", "--view-host", "localhost"], "--view-host must be a loopback address"),
    (["run", "--sim", "--view-host", "127.0.0.1"], "--view-host sets where --view serves"),
    (["run", "--sim", "--view", "70000"], "expected a port number 0-65535"),
    (["view", "recordings/sim-320x180", "--host", "0.0.0.0"], "--host must be a loopback address"),
])
def test_view_flags_that_are_wrong_are_one_line_and_exit_2(cli, tmp_path, args, needle):
    r = cli(*args, "--out", str(tmp_path / "out"), cwd=ROOT) if args[0] == "run" else cli(*args, cwd=ROOT)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert "virtual UR3e" not in r.stdout


def test_a_port_in_use_is_refused_before_any_robot_work(cli, tmp_path):
    pytest.importorskip("aiohttp")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        t0 = time.monotonic()
        r = cli("run", "--sim", "--view", str(port), "--out", str(tmp_path / "out"), timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert f"port {port} on 127.0.0.1 is already in use" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "virtual UR3e controller" not in r.stdout       # nothing was started
    assert not (tmp_path / "out" / "summary.json").exists()
    assert time.monotonic() - t0 < 30


# -- a real browser -------------------------------------------------------------------------
def _chromium_or_skip() -> str:
    if CHROMIUM is None:
        installable = shutil.which("apt-get") is not None and os.geteuid() == 0
        if in_ci() and installable:
            pytest.fail("CI=true and apt-get is usable, but chromium is not installed (.ci/run installs it: "
                        "apt-get install -y chromium) for the live view's browser test")
        pytest.skip("LIVE VIEW BROWSER TEST NOT RUN: chromium is not installed (apt-get install chromium; "
                    "the Python playwright package drives it by its path, never 'playwright install')")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        if in_ci():
            pytest.fail("CI=true but the playwright package is missing (it is in the test extra)")
        pytest.skip("LIVE VIEW BROWSER TEST NOT RUN: the playwright package is missing (pip install -e '.[test]')")
    pytest.importorskip("aiohttp")
    return CHROMIUM


@pytest.mark.slow
def test_a_page_in_chromium_shows_the_run_and_its_stop_button_stops_the_arm(tmp_path):
    chromium = _chromium_or_skip()
    from playwright.sync_api import sync_playwright

    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(SRC))
    # The small camera of the other live-path tests: at the default 1920x1080 a loaded 2-core
    # machine rendered 6 frames in 1.7 s and the ball fell off before STOP was pressed.
    p = subprocess.Popen([sys.executable, "-m", "urbop", "run", "--sim", "--view", "0", "--duration", "120",
                          "--config", str(small_config(tmp_path)),
                          "--quiet", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env, start_new_session=True)
    try:
        url = None
        t_end = time.monotonic() + 60
        while url is None and time.monotonic() < t_end:
            line = p.stdout.readline()
            if not line:
                break
            m = re.search(r"live view at (http://127\.0\.0\.1:\d+/)", line)
            url = m.group(1) if m else None
        assert url, f"no URL printed: {p.stderr.read() if p.poll() is not None else ''}"
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(tempfile.mkdtemp(dir=tmp_path), executable_path=chromium,
                                                        args=CHROMIUM_ARGS, headless=True)
            try:
                page = ctx.new_page()
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(url)
                # The run starts after the page is served (virtual controller, pre-flight): wait
                # for the first frame, then frames and a moving plot must come within 5 s.
                page.wait_for_function("window.urbopView && window.urbopView.framesShown >= 1", timeout=90_000)
                t0 = page.evaluate("window.urbopView.lastT")
                n0 = page.evaluate("window.urbopView.framesShown")
                page.wait_for_function(f"window.urbopView.framesShown >= {n0 + 5} && "
                                       f"window.urbopView.lastT > {t0 if t0 is not None else -1} + 1.0", timeout=5_000)
                assert page.locator("#det").inner_text().startswith(("found", "not found"))
                assert not page.locator("#stop").is_disabled()
                page.click("#stop")
                page.wait_for_function("window.urbopView.outcome !== null", timeout=30_000)
                outcome = page.evaluate("window.urbopView.outcome")
                shown = page.locator("#outcome").inner_text()
                assert errors == [], errors
            finally:
                ctx.close()
        rc = p.wait(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert rc == 130, p.stderr.read()                            # as after Ctrl-C
    assert "STOP on the view page" in outcome["text"] and "the arm is stopped" in outcome["text"]
    assert outcome["ok"] is True and outcome["arm_stopped"] is True and shown == outcome["text"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reason"] == "interrupted" and summary["view"]["stopped_from_page"] is True
    assert summary["streamer"]["arm_stopped"] is True and summary["streamer"]["levelled"] is True
    events = [json.loads(line)["event"] for line in (out / "events.jsonl").read_text().splitlines()]
    assert events[-3:] == ["interrupted", "levelling", "stopped"]


# -- replay, sweep and a finished record feed the page too ---------------------------------------
def _watch(args: list[str], timeout_s: float = 120.0) -> tuple[subprocess.CompletedProcess, dict]:
    """Run ``urbop ARGS``, connect a WebSocket client to the printed URL as soon as it appears,
    acknowledge every frame, and collect what the page would get until the outcome comes."""
    aiohttp = pytest.importorskip("aiohttp")
    import asyncio

    env = dict(os.environ, PYTHONPATH=str(SRC))
    p = subprocess.Popen([sys.executable, "-m", "urbop", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env, cwd=ROOT)
    seen = {"frames": 0, "samples": 0, "sweep": 0, "outcome": None, "hello": None}
    try:
        url = None
        for line in p.stdout:
            m = re.search(r"(http://127\.0\.0\.1:\d+/)", line)
            if m:
                url = m.group(1)
                break
        assert url, p.stderr.read()

        async def client() -> None:
            async with aiohttp.ClientSession() as s, s.ws_connect(url + "ws") as ws:
                seen["hello"] = json.loads((await ws.receive()).data)
                header = None
                async for msg in ws:
                    if msg.type == aiohttp.WSMsgType.BINARY:
                        seen["frames"] += 1
                        await ws.send_str(json.dumps({"type": "drawn", "seq": header["seq"]}))
                        continue
                    u = json.loads(msg.data)
                    header = u.get("frame", header)
                    seen["samples"] += len(u["samples"])
                    seen["sweep"] += len(u["sweep"])
                    if u["outcome"] is not None:
                        seen["outcome"] = u["outcome"]
                        return

        asyncio.run(asyncio.wait_for(client(), timeout_s))
        stdout, stderr = p.communicate(timeout=timeout_s)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr), seen


@pytest.mark.slow
def test_replay_with_view_is_paced_and_shows_frames(tmp_path):
    r, seen = _watch(["replay", "recordings/sim-320x180", "--view", "0", "--out", str(tmp_path / "out")])
    assert r.returncode == 0, r.stderr
    assert seen["hello"]["kind"] == "replay" and seen["frames"] >= 10 and seen["samples"] >= 100
    assert "urbop replay ended" in seen["outcome"]["text"]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["wall_s"] >= 3.0          # 120 frames of a 4 s record, paced (full speed: ~0.2 s)
    assert any("paced" in n for n in summary["record_notes"])


@pytest.mark.slow
def test_sweep_with_view_sends_every_result_row(tmp_path):
    r, seen = _watch(["sweep", "--set", "kp=0.5:3:8", "--set", "kd=0.5:3:8", "--controller", "pid",
                      "--starts", "corners", "--view", "--out", str(tmp_path / "sw")], timeout_s=300)
    assert r.returncode == 0, r.stderr
    assert seen["hello"]["kind"] == "sweep" and seen["sweep"] == 256
    assert seen["outcome"]["text"].startswith("urbop sweep: 256/256 trials (complete)")


def test_urbop_view_plays_a_finished_record_once(tmp_path):
    r, seen = _watch(["view", "recordings/sim-320x180", "--once", "--speed", "4"])
    assert r.returncode == 0, r.stderr
    assert seen["hello"]["kind"] == "record" and seen["frames"] >= 5 and seen["samples"] == 120
    assert seen["outcome"]["text"] == "record played: complete (duration); settled to 1 cm at 2.17 s"


# -- the loop's hook --------------------------------------------------------------------------
def test_the_live_loop_publishes_every_frame_to_the_feed_and_nothing_without_view():
    """run_loop(on_view=feed.loop_step) with the in-process twin arm: each processed frame is
    published (by reference), each gives a plot sample with the reported tilt; without --view the
    command gives the loop no view hook at all."""
    import argparse
    import types

    from test_robot_run import rig_setup

    from conftest import small_camera_overrides
    from urbop.commands.flags import start_view
    from urbop.commands.run import _view_hooks
    from urbop.config import load_config
    from urbop.control.controller import make_controller
    from urbop.robot.run import run_loop

    writers = types.SimpleNamespace(event=lambda kind, data: None)
    assert _view_hooks(None, writers) == {"on_event": writers.event}
    assert start_view(argparse.Namespace(view=None, view_host=None), "run", {}, command="urbop run") == (None, None)

    cfg = load_config(overrides=small_camera_overrides())
    arm, geom, rig, src, cal, det = rig_setup(cfg)
    feed = ViewFeed("run-sim")
    images = []
    rig.start()
    try:
        res = run_loop(cfg, source=src, arm=arm, geometry=geom, detector=det, calibration=cal,
                       controller=make_controller(cfg), duration_s=1.5, on_started=rig.release,
                       on_step=lambda step: images.append(step.image), **_view_hooks(feed, writers))
    finally:
        rig.stop()
    assert res.reason == "duration" and arm.stopped
    assert feed.frames_published == res.frames == len(images) > 5
    assert feed.latest_frame()[1] is images[-1]
    u = feed.update_since(0, 0, 0)
    assert len(u["samples"]) == res.frames
    assert any(s[6] is not None and abs(s[6]) > 1e-4 for s in u["samples"])      # the tilt the arm reported
    assert u["state"]["frames"] == res.frames and u["state"]["mailbox"] in ("track", "hold", "level")
    assert [e["kind"] for e in u["events"]][:1] == ["started"] and u["events"][-1]["kind"] == "stopped"
