"""An optoNCDT 2300 on loopback TCP: its ASCII commands and its measurement stream.

Two listening sockets on 127.0.0.1 (ephemeral ports): ``command_port`` answers the
protocol of :mod:`drivers.ild_commands` (GETINFO, MEASRATE, OUTPUT, OUTADD_ETH,
MEASTRANSFER, ECHO, LOGIN); ``data_port`` streams measurement blocks to one client at a
time in real time. The sensor's clock (:mod:`drivers.emulators.sensor_clock`) runs from
:meth:`start`: frame k is due at t0 + k / rate on CLOCK_MONOTONIC (re-anchored when
MEASRATE changes), and a packet is sent once its last frame is due, so a client sees the
pacing and bursts of a real link.
A client that connects gets the frames due from then on; its first counter is wherever
the sensor's counter stands.

A client that does not read makes the sends block (TCP back-pressure): frames arrive
late, none is lost. ``send_timeout_s`` drops such a client instead. (How the real sensor
treats a slow client is unverified.)

The error codes and texts (``E32 Wrong command``, ``E33 Wrong parameter``, ``W01`` at
49 kHz) are the emulator's own: the real sensor's numbers are unverified.

Fault injection (thread-safe, effective from the next packet): :meth:`inject_error`,
:meth:`split_packets`, :meth:`join_packets`, :meth:`stall`, :meth:`disconnect`,
:meth:`send_garbage`, :meth:`repeat_packets` (a frozen sensor re-sending its last frame).

``sender="c"`` hands each accepted data connection to a C thread
(:mod:`drivers.emulators.ild_sender`) that sends value k alone in its packet at
t0 + (k - k0) / rate + ``latency_cycles`` periods, from the clock's :meth:`anchor`: a
sensor's timing, without the Python thread's bursts. Its values come from ``source``
(a :class:`~drivers.emulators.ild_sender.Constant`, ``Sine`` or ``Snapshot`` of the
emulated beam; ``position_nm`` is Python and not used), one frame per packet. Of the
faults it supports :meth:`inject_error` and :meth:`disconnect`; the others raise
ConfigError. MEASRATE re-anchors it: the next value it has not measured is measured
then, and the rest follow at the new rate. A client that stops reading fills the socket
buffer: the C sender's send fails (EAGAIN) and the client is dropped (there is no
back-pressure). :meth:`sender_stats` reports the connection's lateness and when its first
value was measured.

For a closed loop over it (tests/test_rig_ethernet_loop.py): take the comedi emulator's
``rtctl_emu_snapshot_now`` as the Snapshot function (the beam brought up to each value's
instant; ``rtctl_emu_snapshot`` is the card's last-call state, which the sender
extrapolates linearly: hundreds of um off after a loop stall of a few ms), and
``rt_priority`` > 0 where the process may: unprivileged beside a spinning loop on 2 cores
the sender's sends were up to ms late. A rig driver that connects at open and then
compiles for minutes is dropped (EAGAIN); drivers.rig reconnects at arm.
"""

from __future__ import annotations

import contextlib
import random
import select
import socket
import threading
import time
from collections.abc import Callable, Iterable
from typing import Literal

from drivers.emulators.ild_sender import Constant, IldSender, SenderStats, Source, load_sender
from drivers.emulators.sensor_clock import MAX_SLEEP_S, SensorClock, locked, stat
from drivers.ild_commands import MEASRATES_KHZ, OUTADD_TOKENS, measrate_token
from drivers.ild_stream import FrameLayout, encode_packet
from rtctl.errors import ConfigError
from rtctl.rt.realtime import set_timer_slack

__all__ = ["Ild2300Emulator"]

_WRONG_COMMAND = "E32 Wrong command"
_WRONG_PARAMETER = "E33 Wrong parameter"
_TOKEN_FIELDS = {token: name for name, token in OUTADD_TOKENS.items()}
_MAX_BATCH = 32  # packets built per pass: a late emulator still sees requests promptly


class Ild2300Emulator(SensorClock):
    """An emulated ILD2300; ``start()`` it or use it as a context manager."""

    def __init__(
        self,
        *,
        layout: FrameLayout | None = None,
        measrate_hz: float = 20_000.0,
        frames_per_packet: int = 1,
        position_nm: Callable[[float], int] | None = None,
        serial: int = 10110002,
        article: int = 4120178,
        measuring_range_mm: float = 20.0,
        counter_start: int = 0,
        echo_input: bool = False,
        send_timeout_s: float | None = None,
        sender: Literal["python", "c"] = "python",
        latency_cycles: int = 2,
        spin_us: float = 0.0,
        source: Source | None = None,
        rt_priority: int = 0,
        sender_cpu: int | None = None,
    ) -> None:
        """``sender``: "python" (this module's thread, in bursts) or "c" (a C thread per
        connection: ``latency_cycles`` periods after each value's measuring instant,
        spinning ``spin_us`` before each instant, values from ``source``; default: the
        middle of the range; ``rt_priority`` > 0: SCHED_FIFO if the process may;
        ``sender_cpu``: the one CPU it runs on, as a sensor's own hardware would)."""
        super().__init__(  # any rate here; MEASRATE offers the sensor's
            measrate_hz=measrate_hz,
            measuring_range_mm=measuring_range_mm,
            position=position_nm,
            mid_range=int(measuring_range_mm * 1e6 / 2),
        )
        if not 1 <= frames_per_packet <= 0xFFFF:
            raise ConfigError("emulator.frames_per_packet", f"1..65535, got {frames_per_packet}")
        if sender not in ("python", "c"):
            raise ConfigError("emulator.sender", f"'python' or 'c', got {sender!r}")
        if sender == "c":
            if frames_per_packet != 1:
                raise ConfigError("emulator.frames_per_packet", "the C sender sends 1 frame")
            if position_nm is not None:
                raise ConfigError("emulator.position_nm", "the C sender takes source=...")
            if not 0 <= latency_cycles <= 4096:
                raise ConfigError("emulator.latency_cycles", f"0..4096, got {latency_cycles}")
            if spin_us < 0:
                raise ConfigError("emulator.spin_us", f"must be >= 0, got {spin_us!r}")
            load_sender()  # compile now: a build error shows here, not in the data thread
        self._sender_kind = sender
        self._latency_cycles = latency_cycles
        self._spin_us = spin_us
        self._rt_priority = rt_priority
        self._sender_cpu = sender_cpu
        self._source: Source = source or Constant(0.0, zero_m=measuring_range_mm * 1e-3 / 2)
        self._sender: IldSender | None = None  # the C sender of the current connection
        self._sender_final: SenderStats | None = None  # the last one's, once closed
        self._layout = layout or FrameLayout(("counter", "distance"))
        self._fpp = frames_per_packet
        self._serial, self._article = serial, article
        self._counter_start = counter_start
        self._echo_input = echo_input  # echo each command line back, as a terminal would
        self._send_timeout_s = send_timeout_s
        self._ack = True  # ECHO ON: acknowledge a setting with "<command> ok"
        self._output = "ETHERNET"
        self._meastransfer = ""
        self._wake_r, self._wake_w = socket.socketpair()
        self._cmd_listener = self._listen()
        self._data_listener = self._listen()
        self._clients: list[socket.socket] = []
        self._data_client: socket.socket | None = None
        self._commands: list[str] = []
        # faults
        self._split: int | None = None
        self._join = 1
        self._garbage = bytearray()
        self._repeat_left = 0
        self._last_packet = b""
        self._drop_client = False
        self._dropped = threading.Event()
        self._rng = random.Random(2300)
        # statistics
        self._frames_sent = 0
        self._packets_sent = 0
        self._sends = 0
        self._packets_repeated = 0

    @staticmethod
    def _listen() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        return s

    # -- lifecycle ---------------------------------------------------------------------
    def _workers(self) -> Iterable[tuple[Callable[[], None], str]]:
        return ((self._serve_commands, "ild-cmd"), (self._serve_data, "ild-data"))

    def _interrupt(self) -> None:
        self._wake_w.send(b"x")
        with self._lock:
            clients = list(self._clients)
        for c in clients:  # unblocks a send or recv in progress
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)

    def _release(self) -> None:
        with self._lock:
            leftover, self._clients = self._clients, []
        for s in (*leftover, self._cmd_listener, self._data_listener, self._wake_r, self._wake_w):
            s.close()

    def stop(self) -> None:
        """Stop both threads and close every socket. Idempotent."""
        self.close()

    # -- properties --------------------------------------------------------------------
    @property
    def command_port(self) -> int:
        return int(self._cmd_listener.getsockname()[1])

    @property
    def data_port(self) -> int:
        return int(self._data_listener.getsockname()[1])

    def _counted(self, attr: str) -> int:
        """A send count: the Python sender's, plus the running C sender's frames."""
        with self._lock:
            count: int = getattr(self, attr)
            sender = self._sender
        return count + (sender.stats().frames_sent if sender is not None else 0)

    @property
    def frames_sent(self) -> int:
        return self._counted("_frames_sent")

    @property
    def packets_sent(self) -> int:
        return self._counted("_packets_sent")

    @property
    def sends(self) -> int:
        """send calls on the data connection (split or joined packets)."""
        return self._counted("_sends")

    def sender_stats(self) -> SenderStats | None:
        """The C sender's statistics: the current connection's, else the last one's;
        None before the first (or with the Python sender)."""
        with self._lock:
            sender, final = self._sender, self._sender_final
        return sender.stats() if sender is not None else final

    @property
    def latency_ns(self) -> int:
        """How long after its measuring instant the C sender sends a value."""
        with self._lock:
            return round(self._latency_cycles * 1e9 / self._rate_hz)

    frames_skipped = stat("_skipped", "Frames the sensor measured during stalls, never sent.")
    packets_repeated = stat("_packets_repeated", "Copies of the packet before (repeat_packets).")
    frame_due_ns = SensorClock.due_ns

    @property
    def commands_received(self) -> list[str]:
        with self._lock:
            return list(self._commands)

    layout = locked[FrameLayout]("_layout", "The values a frame carries (OUTADD_ETH).")

    @property
    def counter_start(self) -> int:
        return self._counter_start

    # -- fault injection ---------------------------------------------------------------
    def inject_error(self, raw_value: int, n_frames: int) -> None:
        """The next ``n_frames`` frames carry ``raw_value`` instead of a distance."""
        with self._lock:
            sender = self._sender
        if sender is not None:
            sender.inject_error(raw_value, n_frames)
        else:  # the Python sender's, or handed to the next C sender
            self._inject(raw_value, n_frames)

    @property
    def errors_left(self) -> int:  # type: ignore[override]
        """Injected error values still to send."""
        with self._lock:
            sender, left = self._sender, self._error_left
        return sender.stats().errors_left if sender is not None else left

    def set_source(self, source: Source) -> None:
        """What the C sender measures, from its next value on (and for later clients):
        e.g. the beam's :class:`~drivers.emulators.ild_sender.Snapshot` once its device is
        open, a :class:`~drivers.emulators.ild_sender.Constant` before the device closes.
        Once this returns the old snapshot function is not running and is not called
        again."""
        if self._sender_kind != "c":
            raise ConfigError("emulator.sender", "set_source needs the C sender")
        with self._lock:
            self._source = source
            sender = self._sender
        if sender is not None:
            sender.set_source(source)

    def _python_only(self, fault: str) -> None:
        if self._sender_kind == "c":
            raise ConfigError("emulator.sender", f"{fault} needs the Python sender")

    def stall(self, seconds: float) -> None:
        self._python_only("stall")
        super().stall(seconds)

    stall.__doc__ = SensorClock.stall.__doc__

    def split_packets(self, chunk_bytes: int | None) -> None:
        """Send each packet in pieces of ``chunk_bytes`` (separate sends); None: whole."""
        if chunk_bytes is not None and chunk_bytes < 1:
            raise ValueError("chunk_bytes must be >= 1 or None")
        self._python_only("split_packets")
        with self._lock:
            self._split = chunk_bytes

    def join_packets(self, n: int) -> None:
        """Send ``n`` packets in one send (1: one send per packet)."""
        if n < 1:
            raise ValueError("n must be >= 1")
        self._python_only("join_packets")
        with self._lock:
            self._join = n

    def repeat_packets(self, n_packets: int) -> None:
        """The next ``n_packets`` packets, sent on time, are copies of the last one sent
        (its counter and values: a sensor whose measurement froze). The sensor's counter
        runs on meanwhile: the first packet after them jumps ahead (the frames are lost)."""
        if n_packets < 0:
            raise ValueError("n_packets must be >= 0")
        self._python_only("repeat_packets")
        with self._lock:
            self._repeat_left = n_packets

    def disconnect(self, timeout_s: float = 2.0) -> bool:
        """Close the data connection (the client sees EOF); True once it is closed."""
        with self._lock:
            conn = self._data_client
            if conn is None:
                return True
            self._dropped.clear()
            self._drop_client = True
        with contextlib.suppress(OSError):  # wakes a send blocked by a slow reader
            conn.shutdown(socket.SHUT_RDWR)
        return self._dropped.wait(timeout_s)

    def send_garbage(self, nbytes: int) -> None:
        """Send ``nbytes`` of noise before the next packet (never containing b"S", so no
        accidental preamble: a reviewer can count the skipped bytes exactly)."""
        self._python_only("send_garbage")
        noise = bytes(self._rng.randrange(0x54, 0x100) for _ in range(nbytes))
        with self._lock:
            self._garbage += noise

    # -- the stream --------------------------------------------------------------------
    def _serve_data(self) -> None:
        set_timer_slack(1)
        pending: list[bytes] = []
        try:
            while not self._stop.is_set():
                if self._data_client is None:
                    pending = []
                    if not self._accept_data():
                        return
                    continue
                if self._sender_kind == "c":
                    self._hand_over(self._data_client)
                    self._close_data_client()
                    continue
                if not self._stream_once(self._data_client, pending):
                    self._close_data_client()
        finally:
            self._close_data_client()

    def _accept_data(self) -> bool:
        readable, _, _ = select.select([self._data_listener, self._wake_r], [], [])
        if self._stop.is_set() or self._data_listener not in readable:
            return not self._stop.is_set()
        conn, _ = self._data_listener.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(self._send_timeout_s)
        with self._lock:
            self._next_k = max(self._next_k, self._values_due(time.monotonic_ns()))
            self._clients.append(conn)
            self._data_client = conn
        return True

    def _hand_over(self, conn: socket.socket) -> None:
        """Let a C sender stream on ``conn`` until the client goes, a send fails,
        :meth:`disconnect` or the stop; then stop and join it (before the socket closes)."""
        with self._lock:
            raw, left = self._error_raw, self._error_left
            self._error_left = 0  # handed over
            sender = IldSender(
                conn.fileno(),
                self._layout,
                (self._t0_ns, self._k0, self._rate_hz),
                first_k=self._next_k,
                latency_cycles=self._latency_cycles,
                spin_us=self._spin_us,
                source=self._source,
                counter_start=self._counter_start,
                order=self._article,
                serial=self._serial,
                error=(raw, left),
                rt_priority=self._rt_priority,
                cpu=self._sender_cpu,
            )
            self._sender = sender
        try:
            while not self._stop.is_set():
                readable, _, _ = select.select([conn, self._wake_r], [], [], MAX_SLEEP_S * 25)
                with self._lock:
                    if self._drop_client:
                        break
                if not sender.running:
                    break  # a send failed: the client is gone or stopped reading
                if conn in readable:
                    try:
                        if not conn.recv(4096, socket.MSG_DONTWAIT):
                            break  # the client closed its end
                    except BlockingIOError:
                        pass
                    except OSError:
                        break
        finally:
            sender.close()
            stats = sender.stats()
            with self._lock:
                self._sender, self._sender_final = None, stats
                self._next_k = max(self._next_k, stats.next_k)
                self._frames_sent += stats.frames_sent
                self._packets_sent += stats.frames_sent
                self._sends += stats.frames_sent
                self._error_left = 0

    def _retime(self, rate_hz: float) -> None:
        """MEASRATE: the C sender, if one runs, measures its next value now and the rest
        at ``rate_hz``; the clock takes the same anchor."""
        with self._lock:
            sender = self._sender
        if sender is None:
            super()._retime(rate_hz)
            return
        now = time.monotonic_ns()
        k0 = sender.retime(now, rate_hz)
        with self._lock:
            self._k0, self._t0_ns, self._rate_hz = k0, now, rate_hz
            self._next_k = max(self._next_k, k0)

    def _close_data_client(self) -> None:
        with self._lock:
            conn, self._data_client = self._data_client, None
            if conn in self._clients:
                self._clients.remove(conn)
            self._drop_client = False
        if conn is not None:
            conn.close()
        self._dropped.set()

    def _stream_once(self, conn: socket.socket, pending: list[bytes]) -> bool:
        """Send what is due, then sleep until the next packet; False drops the client."""
        now = time.monotonic_ns()
        with self._lock:
            if self._drop_client:
                return False
            due = self._due_unless_stalled(now, self._fpp)
            packets: list[bytes] = []
            if due is None:
                wake_ns = self._stall_until_ns
            else:
                while self._next_k + self._fpp <= due and len(packets) < _MAX_BATCH:
                    packets.append(self._packet(self._next_k))
                    self._next_k += self._fpp
                wake_ns = self._due_ns(self._next_k + self._fpp - 1)
            pending.extend(packets)
            garbage, self._garbage = bytes(self._garbage), bytearray()
        try:
            if garbage:
                conn.sendall(garbage)
            while True:
                with self._lock:  # a changed mode applies from the next send
                    join, split = self._join, self._split
                if len(pending) < join:
                    break
                group, pending[:] = pending[:join], pending[join:]
                sends = self._send(conn, b"".join(group), split)
                with self._lock:
                    self._sends += sends
                    self._packets_sent += len(group)
                    self._frames_sent += len(group) * self._fpp
        except OSError:
            return False
        self._sleep_until(wake_ns)
        return True

    @staticmethod
    def _send(conn: socket.socket, data: bytes, split: int | None) -> int:
        if split is None:
            conn.sendall(data)
            return 1
        for i in range(0, len(data), split):
            conn.sendall(data[i : i + split])
        return -(-len(data) // split)

    def _packet(self, k: int) -> bytes:
        """Frames k .. k+fpp-1 as one block (under the lock), or a repeat of the last."""
        if self._repeat_left > 0 and self._last_packet:
            self._repeat_left -= 1
            self._packets_repeated += 1
            return self._last_packet
        distances = []
        for i in range(k, k + self._fpp):
            error = self._take_error()
            distances.append(int(self._position_at(i)) if error is None else error)
        self._last_packet = encode_packet(
            self._layout,
            self._counter_start + k,
            distances,
            order=self._article,
            serial=self._serial,
        )
        return self._last_packet

    # -- the commands ------------------------------------------------------------------
    def _serve_commands(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self._cmd_listener, self._wake_r], [], [])
            if self._stop.is_set():
                return
            if self._cmd_listener in readable:
                conn, _ = self._cmd_listener.accept()
                with self._lock:
                    self._clients.append(conn)
                try:
                    self._converse(conn)
                finally:
                    with self._lock:
                        if conn in self._clients:
                            self._clients.remove(conn)
                    conn.close()

    def _converse(self, conn: socket.socket) -> None:
        data = b""
        while not self._stop.is_set():
            readable, _, _ = select.select([conn, self._wake_r], [], [])
            if conn not in readable:
                return
            try:
                chunk = conn.recv(4096)
            except OSError:
                return
            if not chunk:
                return
            data += chunk
            while b"\n" in data:
                raw, data = data.split(b"\n", 1)
                line = raw.decode("latin-1").strip()
                out = [line] if self._echo_input else []
                out += self._handle(line) if line else []
                reply = "".join(f"{ln}\r\n" for ln in out) + "->"
                try:
                    conn.sendall(reply.encode("latin-1"))
                except OSError:
                    return

    def _handle(self, line: str) -> list[str]:
        name, *args = line.split()
        name = name.upper()
        with self._lock:
            self._commands.append(line)
        handler = {
            "GETINFO": self._cmd_getinfo,
            "MEASRATE": self._cmd_measrate,
            "OUTPUT": self._cmd_output,
            "OUTADD_ETH": self._cmd_outadd,
            "MEASTRANSFER": self._cmd_meastransfer,
            "ECHO": self._cmd_echo,
            "LOGIN": self._cmd_accept,
            "LOGOUT": self._cmd_accept,
        }.get(name)
        if handler is None:
            return [_WRONG_COMMAND]
        reply = handler([a.upper() for a in args])
        if args and not reply and self._ack:
            return [f"{name} ok"]
        return reply

    def _cmd_accept(self, args: list[str]) -> list[str]:
        return []

    def _cmd_getinfo(self, args: list[str]) -> list[str]:
        return [
            "Name: ILD2300",
            f"Serial: {self._serial}",
            "Option: 000",
            f"Article: {self._article}",
            "MAC-Address: 00-0C-12-01-03-04",
            f"Measuring range: {self._range_mm:.2f}mm",
            "Name CalTab: DIFFUSE",
            "Version: emulator",
            "Imagetype: User",
        ]

    def _cmd_measrate(self, args: list[str]) -> list[str]:
        with self._lock:
            if not args:
                return [f"MEASRATE {measrate_token(_nearest_rate(self._rate_hz / 1e3))}"]
        tokens = {measrate_token(r): r for r in MEASRATES_KHZ}
        if len(args) != 1 or args[0] not in tokens:
            return [_WRONG_PARAMETER]
        self._retime(tokens[args[0]] * 1e3)
        return ["W01 Measuring range reduced at 49 kHz"] if args[0] == "49" else []

    def _cmd_output(self, args: list[str]) -> list[str]:
        if not args:
            return [f"OUTPUT {self._output}"]
        if len(args) != 1 or args[0] not in ("NONE", "RS422", "ETHERNET"):
            return [_WRONG_PARAMETER]
        self._output = args[0]
        return []

    def _cmd_outadd(self, args: list[str]) -> list[str]:
        if not args:
            extras = [OUTADD_TOKENS[f] for f in self.layout.fields if f in OUTADD_TOKENS]
            return ["OUTADD_ETH " + (" ".join(extras) or "NONE")]
        if args == ["NONE"]:
            names: list[str] = []
        elif all(a in _TOKEN_FIELDS for a in args):
            names = [_TOKEN_FIELDS[a] for a in args]
        else:
            return [_WRONG_PARAMETER]
        layout = FrameLayout((*names, "distance"), self.layout.counter_bits)
        with self._lock:
            self._layout = layout
        return []

    def _cmd_meastransfer(self, args: list[str]) -> list[str]:
        if not args:
            return [f"MEASTRANSFER {self._meastransfer or f'SERVER/TCP {self.data_port}'}"]
        self._meastransfer = " ".join(args)
        return []

    def _cmd_echo(self, args: list[str]) -> list[str]:
        if args not in (["ON"], ["OFF"]):
            return [_WRONG_PARAMETER]
        self._ack = args == ["ON"]
        return []


def _nearest_rate(khz: float) -> float:
    return min(MEASRATES_KHZ, key=lambda r: abs(r - khz))
