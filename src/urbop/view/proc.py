"""The live view in a process of its own.

The page's work (aiohttp's event loop, the WebSocket traffic, JSON, JPEG encoding, a browser's
requests) runs in a child process, ``python -m urbop.view.proc``, so none of it holds the loop's
interpreter lock: a thread of the loop's process that holds the lock and is preempted by the
browser or another program stalls every other thread of that process, the 30 Hz loop's raised
section included. What is left in the loop's process is :class:`ViewProcess`'s bridge thread:
about ten times a second it reads the feed's news (one short lock) and writes it to a pipe, and
when a page is ready for a picture it downscales the newest frame into a shared memory block
(OpenCV, without the lock) and says so. The loop itself only publishes to the feed, as before.

The link: two pipes of length-prefixed pickles (private to the two processes) and one memfd.
Child to parent: ``ready``/``error`` once, then ``want`` (a page is ready for a frame newer
than a number), ``stop`` (STOP was pressed; answered by ``stop-result``), ``stats`` and
``closed``. Parent to child: ``hello`` (kind, meta), ``news``, ``frame``, ``stop-result``,
``stats?`` and ``close``. The child ignores SIGINT and SIGTERM (a Ctrl-C reaches the whole
process group; the page must still see how the run ended) and ends at ``close`` or when the
pipe from the parent ends (the parent gone, however it went).
"""

from __future__ import annotations

import mmap
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from urbop.errors import ConfigError
from urbop.view.feed import Prescaled, ViewFeed

NEWS_HZ = 10.0                # the page's updates are 10 Hz (server.UPDATE_HZ)
BRIDGE_RT_PRIORITY = 1        # the bridge thread's SCHED_FIFO priority (0: normal scheduling)
START_TIMEOUT_S = 30.0        # the child imports aiohttp, numpy and OpenCV: slow on a loaded machine
REPLY_TIMEOUT_S = 5.0
_LEN = struct.Struct("<I")


def _frame_bytes() -> int:
    from urbop.view.server import FRAME_MAX_WIDTH_PX
    return FRAME_MAX_WIDTH_PX * FRAME_MAX_WIDTH_PX * 4


class _Link:
    """One direction each way: length-prefixed pickles over two pipe ends. ``send`` is
    thread-safe and gives up after ``timeout_s`` (a peer that stopped reading); ``poll``
    returns the messages that have arrived, None once the peer's end is closed."""

    def __init__(self, rfd: int, wfd: int) -> None:
        self.rfd, self.wfd = rfd, wfd
        os.set_blocking(wfd, False)
        self._wlock = threading.Lock()
        self._buf = bytearray()
        self.broken = False

    def send(self, msg: Any, timeout_s: float = REPLY_TIMEOUT_S) -> bool:
        data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
        data = _LEN.pack(len(data)) + data
        deadline = time.monotonic() + timeout_s
        with self._wlock:
            if self.broken:
                return False
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self.wfd, view)
                    view = view[n:]
                    continue
                except BlockingIOError:
                    pass
                except OSError:                  # the peer is gone (EPIPE)
                    self.broken = True
                    return False
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([], [self.wfd], [], left)[1]:
                    self.broken = True           # a partly written message: the link is unusable now
                    return False
            return True

    def poll(self) -> list[Any] | None:
        """Read what is there (call when ``rfd`` is readable)."""
        try:
            chunk = os.read(self.rfd, 1 << 20)
        except BlockingIOError:
            return []
        except OSError:
            return None
        if not chunk:
            return None
        self._buf += chunk
        out = []
        while len(self._buf) >= _LEN.size:
            n = _LEN.unpack_from(self._buf)[0]
            if len(self._buf) < _LEN.size + n:
                break
            out.append(pickle.loads(bytes(self._buf[_LEN.size:_LEN.size + n])))
            del self._buf[:_LEN.size + n]
        return out

    def recv(self, timeout_s: float | None = None) -> list[Any] | None:
        """Wait for at least one message (or the end: None; the time out: [])."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if select.select([self.rfd], [], [], left)[0]:
                got = self.poll()
                if got is None or got:
                    return got
            elif deadline is not None and time.monotonic() >= deadline:
                return []


class ViewProcess:
    """The live view served by a child process (same face as :class:`urbop.view.server.PageServer`):
    ``start()`` returns the URL or raises :class:`ConfigError` in one line; ``close(linger_s)``
    lets connected pages see the outcome, then ends the child; ``stats()`` is the child's
    figures (the last ones it sent, once it has ended)."""

    def __init__(self, feed: ViewFeed, host: str = "127.0.0.1", port: int = 0,
                 bridge_rt_priority: int = BRIDGE_RT_PRIORITY) -> None:
        self.feed = feed
        self.host = host
        self.port = port
        self.bridge_rt_priority = int(bridge_rt_priority)
        self.bridge_scheduling = "not started"
        self.url = ""
        self.pid: int | None = None
        self._proc: subprocess.Popen | None = None
        self._link: _Link | None = None
        self._shm: mmap.mmap | None = None
        self._bridge: threading.Thread | None = None
        self._quit = False
        self._wake_r = self._wake_w = -1
        self._wanted_after: int | None = None     # a page is ready for a frame newer than this
        self._poked = False
        self._stats: dict[str, Any] = {}
        self._stats_got = threading.Event()
        self.frames_shipped = 0
        self.ended_early: str | None = None       # why the child went before close()
        self._counters = (0, 0, 0)                # the feed's news the child has (samples, events, sweep rows)

    # -- life ---------------------------------------------------------------------------------
    def start(self) -> str:
        import importlib.util

        if importlib.util.find_spec("aiohttp") is None:
            raise ConfigError("--view needs the aiohttp package: pip install 'urbop[view]'")
        p2c_r, p2c_w = os.pipe()
        c2p_r, c2p_w = os.pipe()
        memfd = os.memfd_create("urbop-view-frame", os.MFD_CLOEXEC)
        size = _frame_bytes()
        os.ftruncate(memfd, size)
        self._shm = mmap.mmap(memfd, size)
        import urbop

        src = str(Path(urbop.__file__).resolve().parents[1])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([src] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "urbop.view.proc", str(p2c_r), str(c2p_w), str(memfd), self.host, str(self.port)],
                pass_fds=(p2c_r, c2p_w, memfd), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE, env=env, close_fds=True)
        finally:
            for fd in (p2c_r, c2p_w, memfd):
                os.close(fd)
        self.pid = self._proc.pid
        self._link = _Link(c2p_r, p2c_w)
        self._link.send(("hello", self.feed.kind, self.feed.meta))
        got = self._link.recv(START_TIMEOUT_S)
        first = got[0] if got else None
        if not first or first[0] != "ready":
            why = (first[1] if first and first[0] == "error" else
                   f"the view's server process did not start within {START_TIMEOUT_S:.0f} s" if got == [] else
                   "the view's server process ended at its start: " + self._child_stderr_tail())
            self._end_child(kill=True)
            raise ConfigError(why if why.startswith("--view") else f"--view: {why}")
        _, self.url, self.port = first
        # The child's stderr stays open for a traceback it may print later; drained by a thread.
        threading.Thread(target=self._drain_stderr, name="urbop-view-stderr", daemon=True).start()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self.feed.listen(self._on_frame)
        self._bridge = threading.Thread(target=self._run_bridge, name="urbop-view-bridge", daemon=True)
        self._bridge.start()
        return self.url

    def close(self, linger_s: float = 1.5) -> None:
        """Send what is new (the outcome), give connected pages up to ``linger_s`` to receive
        it, then end the child (killed if it does not end)."""
        if self._proc is None or self._bridge is None:
            return
        self._quit = True
        self._poke()
        self._bridge.join(REPLY_TIMEOUT_S)
        self.feed.listen(None)
        link = self._link
        if self._proc.poll() is None and not link.broken:
            link.send(("news", self.feed.news_since(*self._counters)))
            if link.send(("close", float(linger_s))):
                deadline = time.monotonic() + linger_s + REPLY_TIMEOUT_S
                while time.monotonic() < deadline:
                    got = link.recv(max(0.0, deadline - time.monotonic()))
                    if not got:
                        break
                    for msg in got:
                        if msg[0] in ("stats", "closed"):
                            self._stats = msg[1]
                    if any(m[0] == "closed" for m in got):
                        break
        self._end_child(kill=False)
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1
        self._bridge = None

    def _end_child(self, kill: bool) -> None:
        proc = self._proc
        if proc is None:
            return
        for fd in (self._link.rfd, self._link.wfd) if self._link is not None else ():
            try:
                os.close(fd)                  # the child sees the end of its pipe and goes
            except OSError:
                pass
        try:
            proc.wait(0.1 if kill else REPLY_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(REPLY_TIMEOUT_S)
        if self._shm is not None:
            self._shm.close()
            self._shm = None

    def stats(self) -> dict[str, Any]:
        """The child's figures (``frames_sent``, ``page_latency_ms``, ...), asked now if it runs."""
        if self._bridge is not None and self._bridge.is_alive() and self._link is not None:
            self._stats_got.clear()
            if self._link.send(("stats?",)):
                self._stats_got.wait(REPLY_TIMEOUT_S)
        return dict(self._stats, frames_shipped=self.frames_shipped, bridge_scheduling=self.bridge_scheduling)

    # -- the bridge (a thread of the loop's process, at normal scheduling) ----------------------
    def _on_frame(self) -> None:
        """The feed's listener, in the loop's thread: a byte down a pipe when a page waits."""
        if self._wanted_after is not None and not self._poked:
            self._poke()

    def _poke(self) -> None:
        self._poked = True
        try:
            os.write(self._wake_w, b"\0")
        except OSError:                        # full (the bridge is awake anyway) or closed
            pass

    def _run_bridge(self) -> None:
        from urbop.realtime import NORMAL_SCHEDULING, request_fifo, restore_scheduling

        # SCHED_FIFO 1 where permitted: above every normal thread, so that it is never preempted by
        # a browser or any other program while it holds the interpreter lock (the loop's raised
        # path would wait for it: the priority inversion that cost the loop 1.2-1.7x with a page
        # open on a busy machine), and below the loop's path (10) and the streamer (20). Its work
        # is bounded by the page's rates (10 news and at most 10 downscales of 0.4 ms a second).
        restore_scheduling(NORMAL_SCHEDULING)
        self.bridge_scheduling = request_fifo(self.bridge_rt_priority)
        link = self._link
        last_sig: tuple = ()
        period = 1.0 / NEWS_HZ
        next_news = 0.0
        while not self._quit:
            now = time.monotonic()
            if now >= next_news:
                news = self.feed.news_since(*self._counters)
                # The objects themselves, not their id()s (a freed state's id can come back).
                sig = (news["sample_seq"], news["event_seq"], news["sweep_n"], news["state"],
                       news["outcome"], news["stop_requested_s"], news["can_stop"], news["sweep_info"])
                if sig != last_sig:
                    if not link.send(("news", news)):
                        break
                    last_sig = sig
                    self._counters = (news["sample_seq"], news["event_seq"], news["sweep_n"])
                next_news = now + period
            if self._wanted_after is not None:
                latest = self.feed.latest_frame()
                if latest is not None and latest[0] > self._wanted_after:
                    if not self._ship(latest):
                        break
            try:
                ready = select.select([link.rfd, self._wake_r], [], [], max(0.0, next_news - time.monotonic()))[0]
            except (OSError, ValueError):
                break
            if self._wake_r in ready:
                try:
                    os.read(self._wake_r, 4096)
                except OSError:
                    pass
                self._poked = False
            if link.rfd in ready:
                got = link.poll()
                if got is None:
                    self._child_gone()
                    return
                for msg in got:
                    self._from_child(msg)
        if not self._quit:                     # a send failed: the child stopped reading or went
            self._child_gone()

    def _ship(self, latest: tuple) -> bool:
        """The frame downscaled into the shared block, and its numbers to the child."""
        import numpy as np

        from urbop.view.server import downscale, preview_size

        seq, image, capture_s, overlay = latest
        h, w = image.shape[:2]
        tw, th, _ = preview_size(w, h)
        shape = (th, tw) + tuple(image.shape[2:])
        if len(shape) > 3 or (len(shape) == 3 and shape[2] > 4):
            self._wanted_after = seq               # not a picture this page can show
            return True
        out = np.ndarray(shape, np.uint8, buffer=self._shm)
        small, scale = downscale(image, out)
        if small is not out:                       # OpenCV made its own (should not happen)
            out[...] = small
        self._wanted_after = None
        self.frames_shipped += 1
        return self._link.send(("frame", seq, capture_s, dict(overlay), shape, w, h, scale))

    def _from_child(self, msg: tuple) -> None:
        kind = msg[0]
        if kind == "want":
            self._wanted_after = int(msg[1])
        elif kind == "stop":
            self._link.send(("stop-result", self.feed.request_stop()))
        elif kind == "stats":
            self._stats = msg[1]
            self._stats_got.set()

    def _child_gone(self) -> None:
        code = None
        if self._proc is not None:
            try:
                code = self._proc.wait(1.0)     # its pipe ends as it exits: a moment to be reaped
            except subprocess.TimeoutExpired:
                pass
        self.ended_early = f"exit {code}" if code is not None else "its pipe closed"
        self.feed.listen(None)
        sys.stderr.write(f"urbop: the live view's server process ended ({self.ended_early}); the run goes on "
                         f"without it{': ' + self._child_stderr_tail() if code not in (None, 0) else ''}\n")
        sys.stderr.flush()

    # -- the child's stderr -----------------------------------------------------------------------
    _stderr_tail = b""

    def _drain_stderr(self) -> None:
        proc = self._proc
        try:
            for line in proc.stderr:
                self._stderr_tail = (self._stderr_tail + line)[-4000:]
        except (OSError, ValueError):
            pass

    def _child_stderr_tail(self) -> str:
        proc = self._proc
        if proc is not None and proc.stderr is not None and proc.poll() is not None and not self._stderr_tail:
            try:
                self._stderr_tail = proc.stderr.read()[-4000:]
            except (OSError, ValueError):
                pass
        lines = [ln for ln in self._stderr_tail.decode("utf-8", "replace").splitlines() if ln.strip()]
        return lines[-1].strip() if lines else "no message"


# -- the child ------------------------------------------------------------------------------------
def _child(rfd: int, wfd: int, memfd: int, host: str, port: int) -> int:
    import asyncio

    import numpy as np

    from urbop.realtime import NORMAL_SCHEDULING, restore_scheduling
    from urbop.view.server import PageServer

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    restore_scheduling(NORMAL_SCHEDULING)
    link = _Link(rfd, wfd)
    shm = mmap.mmap(memfd, 0, prot=mmap.PROT_READ)
    got = link.recv(START_TIMEOUT_S)
    if not got or got[0][0] != "hello":
        return 2
    _, kind, meta = got[0]
    mirror = ViewFeed(kind, meta)
    pending = got[1:]
    stop_reply: dict[str, Any] = {}
    stop_got = threading.Event()
    wanted = [None]

    def request_stop() -> str:                   # in the server's executor
        stop_got.clear()
        if not link.send(("stop",)) or not stop_got.wait(REPLY_TIMEOUT_S):
            return "no answer from the run"
        return stop_reply.get("result", "no answer from the run")

    def want_frame(seq: int) -> None:            # in the server's event loop: never blocks long
        if wanted[0] != seq:
            wanted[0] = seq
            link.send(("want", seq), timeout_s=1.0)

    page = PageServer(mirror, host, port, request_stop=request_stop, want_frame=want_frame)
    try:
        page.start()
    except ConfigError as exc:
        link.send(("error", str(exc)))
        return 0
    link.send(("ready", page.url, page.port))

    def stats() -> dict[str, Any]:
        async def read() -> dict[str, Any]:
            return page.stats()
        try:
            return asyncio.run_coroutine_threadsafe(read(), page._loop).result(REPLY_TIMEOUT_S)
        except Exception:  # noqa: BLE001 - the server's loop is gone: its last figures are what they are
            return {}

    while True:
        for msg in pending:
            what = msg[0]
            if what == "news":
                mirror.absorb(msg[1])
            elif what == "frame":
                _, seq, capture_s, overlay, shape, w, h, scale = msg
                n = int(np.prod(shape))
                arr = np.frombuffer(shm, np.uint8, n).reshape(shape).copy()
                mirror.mirror_frame(seq, Prescaled(arr, w, h, scale), capture_s, overlay)
                wanted[0] = None
            elif what == "stop-result":
                stop_reply["result"] = msg[1]
                stop_got.set()
            elif what == "stats?":
                link.send(("stats", stats()))
            elif what == "close":
                page.close(linger_s=float(msg[1]))
                link.send(("closed", page.stats()))
                return 0
        pending = link.recv()
        if pending is None:                      # the parent is gone
            page.close(linger_s=0.0)
            return 0


if __name__ == "__main__":
    a = sys.argv[1:]
    sys.exit(_child(int(a[0]), int(a[1]), int(a[2]), a[3], int(a[4])))
