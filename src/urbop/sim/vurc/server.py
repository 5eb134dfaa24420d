"""The virtual controller's network side: one thread, one selector, a 500 Hz cycle.

Ports (fixed by the ur_rtde client, hence one loopback address per server): RTDE 30004,
dashboard 29999, script ports 30001-30003 (primary, secondary, real-time), and the fault side
channel (30100 by default). The loop waits on the sockets until the next cycle's absolute
deadline on ``time.monotonic()``; when the deadline has passed it runs the controller cycle(s)
that are due (simulated time stays locked to the wall clock; a late wake-up runs the missed
cycles, counted as overruns) and sends every RTDE connection the data packages that are due.
Nothing here sleeps after work, so a busy cycle shortens the next wait instead of delaying
the stream.
"""

from __future__ import annotations

import errno
import gc
import ipaddress
import json
import math
import os
import re
import selectors
import socket
import struct
import time
from typing import Any, Callable, TextIO

from urbop.errors import RobotError
from urbop.sim.vurc import dashboard
from urbop.sim.vurc import protocol as P
from urbop.sim.vurc.controller import VirtualController, VurcOptions

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORTS = (30001, 30002, 30003)
# A client that stops reading is dropped once this much is queued for it (UR's RTDE guide: the
# controller closes the connection when the client's buffer overflows); about 2 s of the
# default ur_rtde receive recipe at 500 Hz.
MAX_OUTBUF = 1024 * 1024
RTDE_SNDBUF = 256 * 1024
# A late wake-up runs the missed cycles, at most this many (0.5 s); beyond that the missed
# cycles are dropped and the controller's timestamp falls behind the wall clock by as much.
MAX_CATCH_UP_CYCLES = 250
STARVED_LOG_S = 0.1     # a cycle loop this late says so in the controller log ...
STARVED_LOG_EVERY_S = 2.0   # ... at most once in this long (the log keeps its last 400 lines)
# A program received on a script port starts this long after its last line arrived (a real
# controller compiles it first and takes longer; see Server.queue_program).
PROGRAM_START_S = 0.02


def check_loopback(host: str) -> str:
    """``host`` as an IPv4 address in 127.0.0.0/8, or ValueError saying why not."""
    if host == "localhost":
        return "127.0.0.1"
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"{host!r} is not an IPv4 address; the virtual controller binds to a "
                         f"loopback address 127.x.y.z only (e.g. 127.0.0.2)") from None
    if addr.version != 4 or not addr.is_loopback:
        raise ValueError(f"{host} is not a loopback address; the virtual controller binds to "
                         f"127.0.0.0/8 only (e.g. 127.0.0.2)")
    return str(addr)


# -- connections --------------------------------------------------------------------------
class Conn:
    kind = "conn"

    def __init__(self, server: "Server", sock: socket.socket, port: int) -> None:
        self.server = server
        self.sock = sock
        self.port = port
        self.id = server.next_id()
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.closed = False
        self.writing = False

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, data: bytes) -> None:
        if self.closed:
            return
        if not self.outbuf:
            try:
                n = self.sock.send(data)
            except BlockingIOError:
                n = 0
            except OSError:
                self.close("send failed")
                return
            if n == len(data):
                return
            data = data[n:]
        self.outbuf += data
        if len(self.outbuf) > MAX_OUTBUF:
            self.close("client stopped reading")
            return
        if not self.writing:
            self.writing = True
            self.server.sel.modify(self.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, self)

    def on_writable(self) -> None:
        try:
            n = self.sock.send(self.outbuf)
        except BlockingIOError:
            return
        except OSError:
            self.close("send failed")
            return
        del self.outbuf[:n]
        if not self.outbuf and self.writing:
            self.writing = False
            self.server.sel.modify(self.sock, selectors.EVENT_READ, self)

    def on_readable(self) -> bool:
        """Take in one read's worth; False once nothing more is waiting (or the peer is gone)."""
        try:
            data = self.sock.recv(65536, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            data = b""
        if not data:
            self.close("peer closed")
            return False
        self.inbuf += data
        self.handle_input()
        return True

    def read_waiting(self) -> None:
        """Take in everything already in the socket, without waiting."""
        while not self.closed and self.on_readable():
            pass

    def on_open(self) -> None:
        """Called once the connection is registered with the selector."""

    def handle_input(self) -> None:
        raise NotImplementedError

    def close(self, why: str = "") -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.server.sel.unregister(self.sock)
        except (KeyError, ValueError):
            pass
        try:
            self.sock.close()
        except OSError:
            pass
        self.server.conns.discard(self)
        self.on_closed()

    def on_closed(self) -> None:
        pass


class OutputRecipe:
    """One output recipe of one RTDE connection: what to pack and how often."""

    def __init__(self, rid: int, names: list[str], types: list[str], frequency: float,
                 getters: list[Callable[[], Any]]) -> None:
        self.rid = rid
        self.names = names
        self.frequency = frequency
        self.period_cycles = 500.0 / frequency
        st = P.recipe_struct(types)
        self.struct = st
        self.head = P.HEADER.pack(P.HEADER_SIZE + 1 + st.size, P.DATA_PACKAGE) + bytes([rid])
        self.fields = [(g, P.TYPE_FORMATS[t][1]) for g, t in zip(getters, types)]
        self.next_due = 0.0
        self.last_sent: float | None = None

    def pack(self) -> bytes:
        vals: list[Any] = []
        append, extend = vals.append, vals.extend
        for g, n in self.fields:
            if n == 1:
                append(g())
            else:
                extend(g())
        return self.head + self.struct.pack(*vals)


class RtdeConn(Conn):
    kind = "rtde"

    def __init__(self, server: "Server", sock: socket.socket, port: int) -> None:
        super().__init__(server, sock, port)
        self.protocol = 0
        self.outputs: list[OutputRecipe] = []
        self.inputs: dict[int, tuple[list[str], struct.Struct, list[int]]] = {}
        self.started = False
        self.oversize_logged = False

    def handle_input(self) -> None:
        buf = self.inbuf
        while len(buf) >= P.HEADER_SIZE and not self.closed:
            size, ptype = P.HEADER.unpack_from(buf, 0)
            if size < P.HEADER_SIZE:
                self.close(f"malformed RTDE header (size {size})")
                return
            if len(buf) < size:
                return
            payload = bytes(buf[P.HEADER_SIZE:size])
            del buf[:size]
            self.handle_package(ptype, payload)

    def reply(self, ptype: int, payload: bytes) -> None:
        self.send(P.package(ptype, payload))

    def handle_package(self, ptype: int, payload: bytes) -> None:
        ctrl = self.server.ctrl
        if ptype == P.DATA_PACKAGE:
            self.handle_data(payload)
        elif ptype == P.REQUEST_PROTOCOL_VERSION:
            version = struct.unpack(">H", payload[:2])[0] if len(payload) >= 2 else 0
            ok = version in (1, 2)
            if ok:
                self.protocol = version
            self.reply(ptype, bytes([1 if ok else 0]))
        elif ptype == P.GET_URCONTROL_VERSION:
            self.reply(ptype, struct.pack(">IIII", *ctrl.version))
        elif ptype == P.CONTROL_PACKAGE_SETUP_OUTPUTS:
            self.setup_outputs(payload)
        elif ptype == P.CONTROL_PACKAGE_SETUP_INPUTS:
            self.setup_inputs(payload)
        elif ptype == P.CONTROL_PACKAGE_START:
            ok = bool(self.outputs) or bool(self.inputs)
            if ok and not self.started:
                self.started = True
                for r in self.outputs:
                    r.next_due = float(ctrl.cycles + 1)
                    r.last_sent = None
            self.reply(ptype, bytes([1 if ok else 0]))
            self.server.note(f"RTDE connection {self.id}: start ({'accepted' if ok else 'refused: no recipe'})")
        elif ptype == P.CONTROL_PACKAGE_PAUSE:
            self.started = False
            self.reply(ptype, bytes([1]))
        elif ptype == P.TEXT_MESSAGE:
            try:
                msg, src, level = P.parse_text_message(payload)
                ctrl.log_text(f"RTDE client {self.id} ({src}): {msg}")
            except ValueError:
                ctrl.log_text(f"RTDE client {self.id}: malformed text message")
        else:
            ctrl.log_text(f"RTDE client {self.id}: unknown package type {ptype}")

    def setup_outputs(self, payload: bytes) -> None:
        ctrl = self.server.ctrl
        if self.protocol >= 2:
            if len(payload) < 8:
                self.reply(P.CONTROL_PACKAGE_SETUP_OUTPUTS, bytes([0]))
                return
            frequency = struct.unpack(">d", payload[:8])[0]
            names = P.split_names(payload[8:])
        else:
            frequency = 125.0
            names = P.split_names(payload)
        types = [P.known(n, P.OUTPUT_TYPES, ctrl.version) or "NOT_FOUND" for n in names]
        ok = (not self.started and names and "NOT_FOUND" not in types
              and math.isfinite(frequency) and 1.0 <= frequency <= 500.0)
        rid = 0
        if ok:
            rid = len(self.outputs) + 1
            getters = [ctrl.output_getter(n) for n in names]
            self.outputs.append(OutputRecipe(rid, names, types, frequency, getters))
        self.server.record_setup(self.id, "outputs", names, types, rid, frequency)
        self.reply(P.CONTROL_PACKAGE_SETUP_OUTPUTS, bytes([rid]) + ",".join(types).encode())

    def setup_inputs(self, payload: bytes) -> None:
        ctrl = self.server.ctrl
        names = P.split_names(payload)
        # A client that reconnects at once may set up its inputs before this loop has seen
        # its old connection close: look for closed peers before declaring a register in use.
        self.server.reap_closed_rtde(exclude=self)
        types = ctrl.claim_inputs(self.id, names) if not self.started else ["IN_USE"] * len(names)
        rid = 0
        if names and all(t not in ("NOT_FOUND", "IN_USE") for t in types):
            rid = len(self.inputs) + 1
            counts = [P.TYPE_FORMATS[t][1] for t in types]
            self.inputs[rid] = (names, P.recipe_struct(types), counts)
        self.server.record_setup(self.id, "inputs", names, types, rid, None)
        self.reply(P.CONTROL_PACKAGE_SETUP_INPUTS, bytes([rid]) + ",".join(types).encode())

    def handle_data(self, payload: bytes) -> None:
        ctrl = self.server.ctrl
        if not payload:
            return
        recipe = self.inputs.get(payload[0])
        if recipe is None:
            ctrl.log_text(f"RTDE client {self.id}: data package for unknown input recipe {payload[0]}")
            return
        names, st, counts = recipe
        if len(payload) - 1 < st.size:
            ctrl.log_text(f"RTDE client {self.id}: input recipe {payload[0]} package of "
                          f"{len(payload) - 1} bytes, expected {st.size}")
            return
        if len(payload) - 1 > st.size:
            # The recipe's fields are taken from the front and the rest is ignored: ur_rtde
            # 1.6.5 sends getForwardKinematics(q, zero tcp) as twelve values on the six-value
            # recipe of getForwardKinematics(q), and refusing the package left the client
            # waiting its full 300 s. (UR's guide does not say what a real controller does
            # with a longer package; reading it by its recipe is what the recipe defines, and
            # command 44 then reads registers 6-11 as the previous command left them.)
            ctrl.counters["oversized_inputs"] += 1
            if not self.oversize_logged:
                self.oversize_logged = True
                ctrl.log_text(f"RTDE client {self.id}: input recipe {payload[0]} package of "
                              f"{len(payload) - 1} bytes, recipe has {st.size}: extra bytes ignored")
        flat = st.unpack_from(payload, 1)
        values = []
        k = 0
        for name, n in zip(names, counts):
            values.append((name, flat[k] if n == 1 else list(flat[k:k + n])))
            k += n
        ctrl.receive_inputs(values, time.monotonic())

    def on_closed(self) -> None:
        self.server.ctrl.release_inputs(self.id)


class DashboardConn(Conn):
    kind = "dashboard"

    def on_open(self) -> None:
        self.send((dashboard.WELCOME + "\n").encode())

    def handle_input(self) -> None:
        while not self.closed:
            i = self.inbuf.find(b"\n")
            if i < 0:
                if len(self.inbuf) > 65536:
                    self.close("dashboard line too long")
                return
            line = bytes(self.inbuf[:i]).decode("utf-8", "replace")
            del self.inbuf[:i + 1]
            # everything a client sent before this line is taken in first: a program a dying
            # client sent just before urbop's "stop" must be stopped by it, not start after it
            self.server.read_waiting(("rtde", "script"))
            text, action = dashboard.reply(self.server.ctrl, line)
            self.send((text + "\n").encode())
            if action == "close":
                self.close("quit")
            elif action == "shutdown":
                self.server.running = False


_OPENER_RE = re.compile(r"^(def|thread|if|while|for)\b.*:$")


def _code(line: str) -> str:
    """A URScript line without string literals and comment, stripped."""
    return re.sub(r'"[^"]*"', '""', line).split("#", 1)[0].strip()


class ScriptConn(Conn):
    """Primary/secondary/real-time port: URScript arrives as text; a complete top-level
    ``def``/``sec`` block (or a bare statement) is one program."""
    kind = "script"

    def __init__(self, server: "Server", sock: socket.socket, port: int) -> None:
        super().__init__(server, sock, port)
        self.block: list[str] = []
        self.depth = 0
        self.block_kind = ""
        self.block_name = ""

    def handle_input(self) -> None:
        while True:
            i = self.inbuf.find(b"\n")
            if i < 0:
                return
            line = bytes(self.inbuf[:i]).decode("utf-8", "replace").rstrip("\r")
            del self.inbuf[:i + 1]
            self.feed_line(line)

    def feed_line(self, line: str) -> None:
        code = _code(line)
        ctrl = self.server.ctrl
        if self.depth == 0:
            if not code:
                return
            m = re.match(r"^(def|sec)\s+(\w+)\s*\(.*\)\s*:$", code)
            if m:
                self.block = [line]
                self.depth = 1
                self.block_kind = "program" if m.group(1) == "def" else "secondary"
                self.block_name = m.group(2)
                return
            self.server.queue_program("statement", "<statement>", line.strip(), self.port)
            return
        self.block.append(line)
        if code == "end":
            self.depth -= 1
        elif _OPENER_RE.match(code):
            self.depth += 1
        if self.depth == 0:
            text = "\n".join(self.block) + "\n"
            self.block = []
            self.server.queue_program(self.block_kind, self.block_name, text, self.port)

    def on_closed(self) -> None:
        if self.block:
            self.server.ctrl.log_text(f"script port {self.port}: connection closed inside program "
                                      f"{self.block_name} ({len(self.block)} lines), ignored")


class FaultConn(Conn):
    """The fault side channel: one JSON object per line in, one JSON object per line out."""
    kind = "fault"

    def handle_input(self) -> None:
        while not self.closed:
            i = self.inbuf.find(b"\n")
            if i < 0:
                return
            line = bytes(self.inbuf[:i]).decode("utf-8", "replace").strip()
            del self.inbuf[:i + 1]
            if not line:
                continue
            try:
                request = json.loads(line)
                if not isinstance(request, dict) or not isinstance(request.get("cmd"), str):
                    raise ValueError("expected an object with a string 'cmd'")
                answer = self.server.fault(request)
            except (ValueError, TypeError, KeyError) as exc:
                answer = {"ok": False, "error": f"bad request: {exc}"}
            self.send((json.dumps(answer) + "\n").encode())


# -- the server ---------------------------------------------------------------------------
class Server:
    """Listens on the controller's ports of one loopback address and runs the 500 Hz loop."""

    def __init__(self, options: VurcOptions, out: TextIO | None = None, parent_pid: int | None = None,
                 scheduling: str = "normal") -> None:
        self.options = options
        self.parent_pid = parent_pid
        self.host = check_loopback(options.host)
        self.ctrl = VirtualController(options)
        self.sel = selectors.DefaultSelector()
        self.conns: set[Conn] = set()
        self.listeners: list[socket.socket] = []
        self.running = False
        self.stall_until = 0.0
        self._starved_logged = -math.inf
        self._starved_unlogged = 0
        self._ids = 0
        self.out = out
        self.setups: list[dict] = []
        self.scheduling = scheduling        # what the process got (for the side channel's hello)
        self.started_at = time.monotonic()
        kinds: list[tuple[int, type[Conn]]] = [(RTDE_PORT, RtdeConn), (DASHBOARD_PORT, DashboardConn)]
        kinds += [(p, ScriptConn) for p in SCRIPT_PORTS]
        kinds.append((options.fault_port, FaultConn))
        try:
            for port, cls in kinds:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind((self.host, port))
                except OSError as exc:
                    s.close()
                    what = "address already in use" if exc.errno == errno.EADDRINUSE else exc.strerror
                    raise RobotError(f"cannot listen on {self.host}:{port}: {what} (another virtual "
                                     f"controller on this address? use another --host, e.g. 127.0.0.3)") from None
                s.listen(16)
                s.setblocking(False)
                self.listeners.append(s)
                self.sel.register(s, selectors.EVENT_READ, (port, cls))
        except BaseException:
            self.close()
            raise

    def next_id(self) -> int:
        self._ids += 1
        return self._ids

    def reap_closed_rtde(self, exclude: Conn | None = None) -> None:
        """Close RTDE connections whose peer has gone (EOF pending in the socket)."""
        for c in list(self.conns):
            if c.kind != "rtde" or c is exclude or c.closed:
                continue
            try:
                data = c.sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            if not data:
                c.close("peer closed")

    def queue_program(self, kind: str, name: str, text: str, port: int) -> None:
        """A complete program from a script port: it starts PROGRAM_START_S later.

        A real controller compiles a program before it runs, so a register a client writes
        just before or just after sending the program is in place when the program starts.
        ur_rtde relies on that: ``stopScript()`` writes the stop-script command (255) and
        clears it, and ``reuploadScript()`` sends the control script at once on another
        socket. Started the moment its last line was read, the new control script met the
        stale 255 about one run in fifty (the clear was taken in after the script) and ended
        at once ("Received stop script!"). A stop meanwhile (dashboard, safety, power) cancels
        it, as it stops a running one (VirtualController.queue_program)."""
        self.ctrl.queue_program(time.monotonic() + PROGRAM_START_S, kind, name, text, port)

    def start_due_programs(self, now: float) -> None:
        while self.ctrl.program_due(now):
            self.read_waiting(("rtde",))
            self.ctrl.start_queued_program()

    def read_waiting(self, kinds: tuple[str, ...] = ("rtde",)) -> None:
        """Read what the connections of ``kinds`` have waiting, before a program or a dashboard
        command takes effect: the selector lists the sockets of one wake-up in no particular
        order, and a real controller takes each message in the order it came."""
        for c in list(self.conns):
            if c.kind in kinds and not c.closed:
                c.read_waiting()

    def note(self, text: str) -> None:
        self.ctrl.log_text(text)

    def record_setup(self, conn_id: int, kind: str, names: list[str], types: list, rid: int,
                     frequency: float | None) -> None:
        self.setups.append({"conn": conn_id, "kind": kind, "names": names, "types": list(types),
                            "id": rid, "frequency": frequency})
        if len(self.setups) > 400:
            del self.setups[:100]

    # -- accepting ------------------------------------------------------------------------
    def _accept(self, listener: socket.socket, port: int, cls: type[Conn]) -> None:
        try:
            sock, _ = listener.accept()
        except (BlockingIOError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if cls is RtdeConn:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, RTDE_SNDBUF)
        conn = cls(self, sock, port)
        self.conns.add(conn)
        self.sel.register(sock, selectors.EVENT_READ, conn)
        conn.on_open()

    # -- the loop -------------------------------------------------------------------------
    def serve_forever(self) -> None:
        ctrl = self.ctrl
        dt = ctrl.dt
        self.running = True
        gc.collect()
        gc.freeze()              # the long-lived objects stay out of later collections
        if self.out is not None:
            o = self.options
            self.out.write(f"urbop vurc: UR3e virtual controller, PolyScope {o.version_text}, on {self.host}: "
                           f"RTDE {RTDE_PORT}, dashboard {DASHBOARD_PORT}, scripts "
                           f"{SCRIPT_PORTS[0]}-{SCRIPT_PORTS[-1]}, faults {o.fault_port}\n")
            self.out.flush()
        next_tick = time.monotonic() + dt
        monotonic = time.monotonic
        select = self.sel.select
        counters = ctrl.counters
        while self.running:
            timeout = next_tick - monotonic()
            self._handle(select(timeout if timeout > 0 else 0))
            now = monotonic()
            if now < next_tick:
                continue
            late = now - next_tick
            if late > dt:
                # Woken late (starved of CPU, or stopped): what arrived meanwhile is read before
                # the missed cycles run, as a real controller, never starved, would have had it
                # in time (else a watchdog kicked on time looks stale in those cycles).
                self._handle(select(0))
            if self.ctrl.starting:
                self.start_due_programs(now)
            due = int(late / dt) + 1
            if late > counters["max_cycle_lateness_s"]:
                counters["max_cycle_lateness_s"] = late
            if late > STARVED_LOG_S:
                # Said in the controller log, so a failure under load tells whose stall it was
                # (a real controller runs on its own real-time machine and never says this).
                if now - self._starved_logged >= STARVED_LOG_EVERY_S:
                    more = (f"; {self._starved_unlogged} more such since the last said"
                            if self._starved_unlogged else "")
                    ctrl.log_text(f"vurc: its cycle loop woke {late:.3f} s late (the twin starved of CPU{more})")
                    self._starved_logged, self._starved_unlogged = now, 0
                else:
                    self._starved_unlogged += 1
            if due > 1:
                counters["overruns"] += due - 1
            n = min(due, MAX_CATCH_UP_CYCLES)
            final = ctrl.cycles + n
            for k in range(n):
                ctrl.cycle(next_tick + k * dt)
                # packages go out at the cycle of their grid point, also inside a catch-up,
                # so the stream stays on its grid (whole periods) however late the loop woke
                self._stream(now, final, due > 1)
            next_tick += due * dt
            if self.parent_pid is not None and ctrl.cycles % 250 == 0 and os.getppid() != self.parent_pid:
                self.running = False      # the launcher's process is gone: do not linger
        self.close()

    def _handle(self, events) -> None:
        for key, mask in events:
            data = key.data
            if isinstance(data, tuple):
                self._accept(key.fileobj, *data)
                continue
            if mask & selectors.EVENT_READ and not data.closed:
                data.on_readable()
            if mask & selectors.EVENT_WRITE and not data.closed:
                data.on_writable()

    def _stream(self, now: float, final: int, late: bool = False) -> None:
        """Send the data packages due at the current cycle; ``final`` is the last cycle of
        this catch-up burst (a package whose successor is due by then is skipped); ``late``:
        the loop woke more than a cycle after its deadline (what it sends now is late)."""
        ctrl = self.ctrl
        if ctrl.text_out:
            msgs = [P.text_message(t, "vurc", level) for t, level in ctrl.text_out]
            ctrl.text_out.clear()
        else:
            msgs = None
        if now < self.stall_until:
            return
        cycles = ctrl.cycles
        counters = ctrl.counters
        for conn in list(self.conns):
            if conn.kind != "rtde" or not conn.started or conn.closed:
                continue
            if msgs:
                for m in msgs:
                    conn.send(m)
            for r in conn.outputs:
                if cycles < r.next_due - 1e-9:
                    continue
                # Whole periods only: grid points that have a newer one due within this
                # burst (or that passed in a stall) are skipped and counted, never re-anchored.
                skip = math.floor((final - r.next_due) / r.period_cycles)
                if skip > 0:
                    r.next_due += skip * r.period_cycles
                    counters["skipped_packages"] += skip
                while math.ceil(r.next_due - 1e-9) < cycles:     # its grid cycle passed unsent (a stall)
                    r.next_due += r.period_cycles
                    counters["skipped_packages"] += 1
                if cycles < r.next_due - 1e-9:
                    continue
                if late:
                    counters["late_packages"] += 1     # sent more than a cycle after its grid time
                conn.send(r.pack())
                counters["packets_streamed"] += 1
                if r.last_sent is not None:
                    gap = now - r.last_sent
                    if gap > counters["max_data_gap_s"]:
                        counters["max_data_gap_s"] = gap
                r.last_sent = now
                r.next_due += r.period_cycles

    # -- the fault side channel ----------------------------------------------------------
    def fault(self, req: dict) -> dict:
        ctrl = self.ctrl
        cmd = req["cmd"]
        if cmd == "hello":
            return {"ok": True, "pid": os.getpid(), "host": self.host, "polyscope": self.options.version_text,
                    "scheduling": self.scheduling}
        if cmd == "state":
            return {"ok": True, "state": ctrl.state()}
        if cmd == "counters":
            conns = [{"id": c.id, "kind": c.kind, "port": c.port,
                      "started": getattr(c, "started", None),
                      "outputs": [{"id": r.rid, "frequency": r.frequency, "fields": len(r.names)}
                                  for r in getattr(c, "outputs", [])]}
                     for c in sorted(self.conns, key=lambda c: c.id)]
            return {"ok": True, "counters": dict(ctrl.counters), "connections": conns,
                    "uptime_s": time.monotonic() - self.started_at}
        if cmd == "reset_counters":
            # the largest gap ending after this point counts (a stream that is stalled now
            # still shows its gap when it resumes)
            for k in ("max_data_gap_s", "overruns", "max_cycle_lateness_s", "late_packages",
                      "skipped_packages", "oversized_inputs"):
                ctrl.counters[k] = 0
            return {"ok": True}
        if cmd == "protective_stop":
            ctrl.protective_stop(str(req.get("reason", "injected by the fault channel")))
            return {"ok": True}
        if cmd == "emergency_stop":
            ctrl.emergency_stop()
            return {"ok": True}
        if cmd == "release_emergency_stop":
            return {"ok": ctrl.release_emergency_stop()}
        if cmd == "drop_connections":
            kinds = req.get("kinds", ["rtde", "dashboard", "script"])
            dropped = 0
            for c in list(self.conns):
                if c.kind in kinds:
                    c.close("dropped by the fault channel")
                    dropped += 1
            ctrl.log_text(f"fault channel: dropped {dropped} connections ({', '.join(kinds)})")
            return {"ok": True, "dropped": dropped}
        if cmd == "stall":
            s = float(req["seconds"])
            if not (0 <= s <= 60):
                return {"ok": False, "error": "stall seconds must be within 0..60"}
            self.stall_until = time.monotonic() + s
            ctrl.log_text(f"fault channel: data stream stalled for {s:g} s")
            return {"ok": True}
        if cmd == "latency":
            s = float(req["seconds"])
            if not (0 <= s <= 5):
                return {"ok": False, "error": "latency seconds must be within 0..5"}
            ctrl.latency_s = s
            return {"ok": True}
        if cmd == "programs":
            return {"ok": True, "programs": [p.as_dict() for p in ctrl.programs]}
        if cmd == "script_spec":
            spec = ctrl.last_spec
            return {"ok": True, "spec": None if spec is None else spec.summary()}
        if cmd == "setups":
            return {"ok": True, "setups": self.setups}
        if cmd == "log":
            return {"ok": True, "log": [list(e) for e in ctrl.log]}
        if cmd == "motions":
            start = int(req.get("since", 0))
            log = list(ctrl.motion_log)
            return {"ok": True, "motions": [[t, label, target, rest] for t, label, target, rest in log[start:]],
                    "total": len(log)}
        if cmd == "home":
            q = req.get("q", list(self.options.home_q))
            if not ctrl.arm.is_steady():
                return {"ok": False, "error": "the arm is moving"}
            if not (isinstance(q, list) and len(q) == 6):
                return {"ok": False, "error": "q must be 6 joint angles in radians"}
            ctrl.arm.reset([float(v) for v in q])
            return {"ok": True}
        if cmd == "remote_control":
            ctrl.remote_control = bool(req["on"])
            return {"ok": True}
        if cmd == "shutdown":
            self.running = False
            return {"ok": True}
        return {"ok": False, "error": f"unknown command {cmd!r}"}

    def close(self) -> None:
        for c in list(self.conns):
            c.close("server closing")
        for s in self.listeners:
            try:
                self.sel.unregister(s)
            except (KeyError, ValueError):
                pass
            s.close()
        self.listeners = []
