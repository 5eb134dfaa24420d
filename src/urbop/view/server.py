"""The live view's HTTP server: aiohttp on a loopback address.

:class:`PageServer` serves the page (``static/``, shipped with the package), a WebSocket
``/ws`` that pushes the feed's news about 10 times a second and the newest camera frame as a
downscaled JPEG whenever the page has acknowledged the previous one (so a slow page gets fewer
frames, never a queue), ``/stats.json`` (what was sent, dropped, and the page latency), and
``POST /stop``, the only request that changes anything: it ends the run through the same path
as Ctrl-C. It runs in a thread of its own, and :func:`make_view_server` puts it in a process of
its own (:mod:`urbop.view.proc`), so that nothing of the page's work runs under the loop's
interpreter lock; ``URBOP_VIEW_IN_THREAD=1`` keeps it in the loop's process (for the benchmark's
comparison, ``benchmarks/view.py``).
"""

from __future__ import annotations

import asyncio
import errno
import ipaddress
import json
import math
import os
import threading
import time
from collections import deque
from importlib import resources
from typing import Any

import numpy as np

from urbop.errors import ConfigError
from urbop.view.feed import Prescaled, ViewFeed

FRAME_MAX_WIDTH_PX = 640      # the page's picture (downscaled from the camera's)
# 10 frames and 10 updates a second (the issue allows up to 15 fps): the browser's decoding and
# drawing are the view's cost to a loop on the same machine (benchmarks/view_page.py).
FRAME_MAX_FPS = 10.0
JPEG_QUALITY = 70
UPDATE_HZ = 10.0
ACK_TIMEOUT_S = 2.0           # a page that never acknowledges still gets a frame this often
STATIC_FILES = {"index.html": "text/html", "app.js": "application/javascript",
                "plot.js": "application/javascript", "style.css": "text/css"}


def check_view_host(host: str, flag: str = "--view-host") -> str:
    """``--view-host``: a loopback address only (127.0.0.0/8 or ::1); anything else refused."""
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        addr = None
    if addr is None or not addr.is_loopback:
        raise ConfigError(f"{flag} must be a loopback address (127.x.y.z or ::1): the view serves this "
                          f"machine only; got {host!r}")
    return host


def view_port(text: str) -> int:
    """``--view [PORT]``: 0 (a free port) to 65535."""
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number 0-65535 (0: a free one), got {text!r} (to give "
                                         f"--view no port before a positional argument, put --view after it)") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0-65535 (0: a free one), got {text!r}")
    return v


def _static(name: str) -> bytes:
    return resources.files("urbop.view").joinpath("static", name).read_bytes()


def make_view_server(feed: ViewFeed, host: str = "127.0.0.1", port: int = 0):
    """The live view's server for ``feed``: in a process of its own (:class:`urbop.view.proc.ViewProcess`),
    or with ``URBOP_VIEW_IN_THREAD=1`` a :class:`PageServer` thread in this one
    (``URBOP_VIEW_BRIDGE_RT_PRIORITY``: the bridge thread's SCHED_FIFO priority, default 1, 0 for
    normal scheduling; both switches are for ``benchmarks/view.py``'s comparisons). Both have
    ``start()`` (the URL, or :class:`ConfigError` in one line), ``close(linger_s)``, ``stats()``,
    ``feed``, ``host``, ``port`` and ``url``."""
    if os.environ.get("URBOP_VIEW_IN_THREAD", "") == "1":
        return PageServer(feed, host, port)
    from urbop.view.proc import BRIDGE_RT_PRIORITY, ViewProcess

    prio = os.environ.get("URBOP_VIEW_BRIDGE_RT_PRIORITY", "")
    return ViewProcess(feed, host, port, int(prio) if prio.strip().isdigit() else BRIDGE_RT_PRIORITY)


class PageServer:
    """``start()`` binds (or raises :class:`ConfigError` in one line) and returns the URL;
    ``close()`` lets connected pages see the outcome, then stops the server and its thread.

    ``request_stop``: what STOP does (default ``feed.request_stop``; it may block briefly: it
    runs off the event loop); ``want_frame(seq)``: told, without blocking, that a page is ready
    for a frame newer than ``seq`` and has the newest one (the view's own process asks the loop's
    process for the next frame so; in the loop's process, None: the feed has every frame)."""

    def __init__(self, feed: ViewFeed, host: str = "127.0.0.1", port: int = 0, *,
                 request_stop: Any = None, want_frame: Any = None) -> None:
        self.feed = feed
        self.host = host
        self.port = port
        self._request_stop = request_stop or feed.request_stop
        self._want_frame = want_frame
        self.url = ""
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: Any = None
        self._stopping: asyncio.Event | None = None
        self._clients: set[Any] = set()
        self._outcome_sent: set[int] = set()      # id() of the pages that have the outcome
        self._wakers: set[asyncio.Event] = set()  # one per page: a new frame, or its "drawn"
        self._jpeg_cache: tuple[int, bytes, dict[str, Any]] | None = None
        # Figures for /stats.json and the benchmark.
        self.frames_sent = 0
        self.encode_s: deque[float] = deque(maxlen=2000)
        self.page_latency_s: deque[float] = deque(maxlen=5000)   # capture -> the page's "drawn" reply
        self.pages_seen = 0

    # -- life ---------------------------------------------------------------------------------
    def start(self) -> str:
        try:
            import aiohttp  # noqa: F401
            from aiohttp import web  # noqa: F401
        except ImportError:
            raise ConfigError("--view needs the aiohttp package: pip install 'urbop[view]'") from None
        ready: dict[str, Any] = {}
        started = threading.Event()
        self._thread = threading.Thread(target=self._serve, args=(ready, started), name="urbop-view", daemon=True)
        self._thread.start()
        started.wait(10.0)
        if "error" in ready:
            self._thread.join(2.0)
            raise ready["error"]
        if "url" not in ready:
            raise ConfigError(f"--view: the server on {self.host} did not start within 10 s")
        self.url = ready["url"]
        return self.url

    def _serve(self, ready: dict[str, Any], started: threading.Event) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._bind(ready))
        except OSError as exc:
            in_use = exc.errno == errno.EADDRINUSE
            ready["error"] = ConfigError(
                f"--view {self.port}: " + (f"port {self.port} on {self.host} is already in use; give another "
                                           f"port, or --view 0 for a free one" if in_use else
                                           f"cannot serve on {self.host}:{self.port} ({exc.strerror or exc})"))
            started.set()
            loop.close()
            return
        started.set()
        try:
            loop.run_until_complete(self._stopping.wait())
            loop.run_until_complete(self._runner.cleanup())
        finally:
            loop.close()

    async def _bind(self, ready: dict[str, Any]) -> None:
        from aiohttp import web

        self._stopping = asyncio.Event()
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/stats.json", self._stats)
        app.router.add_get("/favicon.ico", self._no_icon)
        app.router.add_post("/stop", self._stop)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, reuse_address=False)
        try:
            await site.start()
        except OSError:
            await self._runner.cleanup()
            raise
        loop = asyncio.get_running_loop()

        def wake_all() -> None:
            for w in self._wakers:
                w.set()

        def on_frame() -> None:                       # in the loop's thread: never blocks
            try:
                loop.call_soon_threadsafe(wake_all)
            except RuntimeError:                      # the server's loop is closed
                pass

        self.feed.listen(on_frame)
        sock = site._server.sockets[0]                 # the real port when 0 was asked
        self.port = sock.getsockname()[1]
        host = f"[{self.host}]" if ":" in self.host else self.host
        ready["url"] = f"http://{host}:{self.port}/"

    def close(self, linger_s: float = 1.5) -> None:
        """Give connected pages up to ``linger_s`` to receive the outcome, then stop."""
        if self._loop is None or self._thread is None or not self._thread.is_alive():
            return
        t_end = time.monotonic() + linger_s
        while self._clients and time.monotonic() < t_end:
            if all(id(ws) in self._outcome_sent for ws in list(self._clients)):
                break
            time.sleep(0.05)
        loop = self._loop

        async def shut() -> None:
            for ws in list(self._clients):
                await ws.close()
            self._stopping.set()

        try:
            asyncio.run_coroutine_threadsafe(shut(), loop).result(3.0)
        except Exception:  # noqa: BLE001 - the loop is gone already: nothing left to stop
            pass
        self._thread.join(3.0)

    # -- handlers -----------------------------------------------------------------------------
    async def _index(self, request):
        from aiohttp import web
        return web.Response(body=_static("index.html"), content_type="text/html",
                            headers={"Cache-Control": "no-store"})

    async def _static(self, request):
        from aiohttp import web
        name = request.match_info["name"]
        if name not in STATIC_FILES:
            raise web.HTTPNotFound()
        return web.Response(body=_static(name), content_type=STATIC_FILES[name], headers={"Cache-Control": "no-store"})

    async def _no_icon(self, request):
        from aiohttp import web
        return web.Response(status=204)

    async def _stats(self, request):
        from aiohttp import web
        return web.json_response(self.stats())

    async def _stop(self, request):
        """STOP: the one request that acts. A page of another origin cannot send it (the custom
        header makes a cross-origin request need a CORS pre-flight, which this server never grants)."""
        from aiohttp import web
        if request.headers.get("X-Urbop-Stop") != "1":
            return web.json_response({"result": "refused: not sent by the view page"}, status=403)
        result = await asyncio.get_running_loop().run_in_executor(None, self._request_stop)
        return web.json_response({"result": result}, status=200 if result in ("stopping", "already stopping") else 409)

    async def _ws(self, request):
        from aiohttp import WSMsgType, web

        ws = web.WebSocketResponse(heartbeat=None, max_msg_size=1 << 16)
        await ws.prepare(request)
        self._clients.add(ws)
        self.pages_seen += 1
        client = {"acked": True, "sent_seq": 0, "sent_at": 0.0, "capture": {}}
        wake = asyncio.Event()
        self._wakers.add(wake)

        async def reader() -> None:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                try:
                    m = json.loads(msg.data)
                except ValueError:
                    continue
                if m.get("type") == "drawn":
                    seq = int(m.get("seq", -1))
                    cap = client["capture"].pop(seq, None)
                    if cap is not None:
                        self.page_latency_s.append(time.monotonic() - cap)
                    if seq == client["sent_seq"]:
                        client["acked"] = True
                        wake.set()

        read_task = asyncio.ensure_future(reader())
        counters = [0, 0, 0]
        try:
            await ws.send_str(json.dumps({"type": "hello", "kind": self.feed.kind, "meta": self.feed.meta},
                                         allow_nan=False, default=_json_default))
            period = 1.0 / UPDATE_HZ
            min_frame_gap = 1.0 / FRAME_MAX_FPS
            next_update = 0.0
            while not ws.closed and not read_task.done():
                # Woken by a new frame, by the page's "drawn", or when the next update is due: a
                # frame goes out as soon as the page is ready for it (at most FRAME_MAX_FPS a
                # second); the other news UPDATE_HZ times a second.
                now = time.monotonic()
                latest = self.feed.latest_frame()
                can_take = client["acked"] or now - client["sent_at"] > ACK_TIMEOUT_S
                ready = latest is not None and latest[0] != client["sent_seq"] and can_take
                frame_at = client["sent_at"] + min_frame_gap
                # In the view's own process, the next frame is asked for only when the page could
                # be sent it at once, so that it is the newest when it goes (not one that waited
                # here for the page's frame gap).
                asks = self._want_frame is not None and can_take and not ready
                if asks and now >= frame_at:
                    self._want_frame(latest[0] if latest is not None else 0)
                send_frame = ready and now >= frame_at
                if not send_frame and now < next_update:
                    wake.clear()
                    deadline = min(next_update, frame_at) if ready or (asks and now < frame_at) else next_update
                    try:
                        await asyncio.wait_for(wake.wait(), max(0.0, deadline - now))
                    except asyncio.TimeoutError:
                        pass
                    continue
                upd = self.feed.update_since(*counters)
                if upd["samples"]:
                    counters[0] = upd["samples"][-1][0]
                if upd["events"]:
                    counters[1] = upd["events"][-1]["seq"]
                counters[2] = upd["sweep_n"]
                jpeg = None
                if send_frame:
                    seq, jpeg, info = self._jpeg(latest)
                    upd["frame"] = {**info, "seq": seq, "age_ms": 1000 * (time.monotonic() - latest[2])}
                await ws.send_str(json.dumps(upd, allow_nan=False, default=_json_default))
                if jpeg is not None:
                    await ws.send_bytes(jpeg)
                    client["capture"][latest[0]] = latest[2]
                    if len(client["capture"]) > 8:
                        client["capture"].pop(min(client["capture"]))
                    client.update(acked=False, sent_seq=latest[0], sent_at=now)
                    self.frames_sent += 1
                if upd["outcome"] is not None:
                    self._outcome_sent.add(id(ws))
                next_update = now + period
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            read_task.cancel()
            self._wakers.discard(wake)
            self._clients.discard(ws)
            self._outcome_sent.discard(id(ws))
        return ws

    # -- frames -------------------------------------------------------------------------------
    def _jpeg(self, latest: tuple[int, Any, float, dict[str, Any]]) -> tuple[int, bytes, dict[str, Any]]:
        """The frame downscaled and JPEG-encoded (once per frame, whatever the number of pages);
        the detection goes with it as numbers, drawn by the page."""
        seq, image, _, overlay = latest
        if self._jpeg_cache is not None and self._jpeg_cache[0] == seq:
            return self._jpeg_cache
        import cv2

        t0 = time.perf_counter()
        if isinstance(image, Prescaled):                  # downscaled in the loop's process
            small, w, h, scale = image.array, image.full_w, image.full_h, image.scale
        else:
            h, w = image.shape[:2]
            small, scale = downscale(image)
        ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        self.encode_s.append(time.perf_counter() - t0)
        info = {"width_px": int(w), "height_px": int(h), "scale": scale,
                "overlay": {k: (v if isinstance(v, (str, bool)) else (float(v) if v is not None and
                                                                      math.isfinite(float(v)) else None))
                            for k, v in overlay.items()}}
        self._jpeg_cache = (seq, buf.tobytes() if ok else b"", info)
        return self._jpeg_cache

    def stats(self) -> dict[str, Any]:
        lat = sorted(self.page_latency_s)
        enc = sorted(self.encode_s)

        def pct(a: list[float], q: float) -> float | None:
            return 1000 * a[min(len(a) - 1, int(q * (len(a) - 1) + 0.5))] if a else None

        return {"frames_published": self.feed.frames_published, "frames_sent": self.frames_sent,
                "pages_seen": self.pages_seen, "pages_open": len(self._clients),
                "page_latency_ms": {"n": len(lat), "median": pct(lat, 0.5), "p99": pct(lat, 0.99)},
                "encode_ms": {"n": len(enc), "median": pct(enc, 0.5), "p99": pct(enc, 0.99)}}


def preview_size(w: int, h: int) -> tuple[int, int, float]:
    """The page's picture size for a ``w`` x ``h`` frame, and the scale (at most
    FRAME_MAX_WIDTH_PX wide and high; never enlarged)."""
    scale = min(1.0, FRAME_MAX_WIDTH_PX / float(w), FRAME_MAX_WIDTH_PX / float(h))
    return (max(1, round(w * scale)), max(1, round(h * scale)), scale) if scale < 1.0 else (w, h, 1.0)


def downscale(image: Any, out: Any = None) -> tuple[Any, float]:
    """``image`` at the page's size, as uint8 (into ``out`` when given, of that shape)."""
    import cv2

    h, w = image.shape[:2]
    tw, th, scale = preview_size(w, h)
    if image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    if scale < 1.0:
        # INTER_LINEAR: 0.4 ms for 1080p -> 640x360 here, against 2.7 ms for INTER_AREA; a preview
        # (the detection is drawn by the page from the full-resolution numbers) does not need more.
        small = cv2.resize(image, (tw, th), dst=out, interpolation=cv2.INTER_LINEAR)
    elif out is not None:
        out[...] = image
        small = out
    else:
        small = image
    return small, scale


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        v = o.item()
        return v if not isinstance(v, float) or math.isfinite(v) else None
    if isinstance(o, (tuple, set)):
        return list(o)
    return str(o)
