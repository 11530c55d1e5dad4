"""The mock's UDP link: one socket for MAVLink in and out, kernel receive stamps, and the link
faults (``drop_all``, ``delay_s``) with their queues.

Two stamps per datagram. The *read* time is when the mock got round to it (the mock's clock):
every behaviour (offboard-loss failsafe, stream freshness, events) runs on it. The *arrival*
stamp is when the datagram reached the socket, from the kernel (SO_TIMESTAMPNS, moved onto the
monotonic clock); it is recorded with each setpoint (``t_kernel_s``) so that a setpoint-interval
statistic measures the sender, not the mock's own scheduling on a loaded machine (a real PX4
runs on its own MCU). Where the kernel gives no stamp, the arrival stamp is ``None`` and the
caller uses the read time.

Kernel quirks, where they bite:

- Python's socket module does not name SO_TIMESTAMPNS; 35 is its value in asm-generic (x86,
  arm, riscv). The stamp is a CLOCK_REALTIME ``struct timespec`` in ``recvmsg``'s ancillary
  data, so it is moved onto CLOCK_MONOTONIC with an offset read once per drain.
- The first socket to ask for timestamps turns them on through deferred work
  (``net_enable_timestamp``); until that has run, a datagram is stamped when it is *read*.
  ``Link`` therefore waits, with a probe socket of its own (never the MAVLink socket, whose
  datagrams are someone's), until a probe datagram comes back stamped before its read
  (docs/sitl.md has the measurement).
- A stamp older than ``MAX_STAMP_AGE_S`` (or in the future) means the wall clock stepped; such
  a datagram counts as unstamped (``rx_unstamped``).
"""

from __future__ import annotations

import logging
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable

from sitl.clock import Clock

log = logging.getLogger(__name__)

Addr = tuple[str, int]
#: What a drained datagram is handed to: (payload, sender, kernel arrival time or None).
Receiver = Callable[[bytes, Addr, "float | None"], None]

RECV_BYTES = 2048
MAX_DATAGRAMS_PER_WAKE = 256
MAX_STAMP_AGE_S = 5.0
_DELAY_QUEUE_LEN = 100_000
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
_STAMP_WAIT_S = 0.5


def kernel_stamp_ns(ancdata: list[tuple[int, int, bytes]]) -> int | None:
    """The SO_TIMESTAMPNS receive stamp (CLOCK_REALTIME, ns) in ``recvmsg``'s ancillary data."""
    for level, ctype, cdata in ancdata:
        if level == socket.SOL_SOCKET and ctype == _SO_TIMESTAMPNS \
                and len(cdata) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(cdata)
            return sec * 1_000_000_000 + nsec
    return None


def realtime_minus_monotonic_ns() -> int:
    """CLOCK_REALTIME - CLOCK_MONOTONIC now, bracketed by two monotonic reads (the tightest of
    three tries: a preemption between the reads would shift every stamp)."""
    best: tuple[int, int] | None = None
    for _ in range(3):
        m0 = time.monotonic_ns()
        r = time.clock_gettime_ns(time.CLOCK_REALTIME)
        m1 = time.monotonic_ns()
        if best is None or m1 - m0 < best[0]:
            best = (m1 - m0, r - (m0 + m1) // 2)
        if m1 - m0 < 20_000:
            break
    assert best is not None
    return best[1]


def await_kernel_stamping(timeout_s: float = _STAMP_WAIT_S) -> bool:
    """Wait until the kernel really stamps datagrams on arrival (see the module docstring);
    False if it did not within ``timeout_s``. Runs on the host's clock: it probes the kernel."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        rx.bind(("127.0.0.1", 0))
        rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        rx.settimeout(0.05)
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            tx.sendto(b"probe", rx.getsockname())
            time.sleep(0.002)
            try:
                _data, ancdata, _flags, _addr = rx.recvmsg(16, _ANCILLARY_BYTES)
            except OSError:
                continue
            t_read_s = time.monotonic()
            stamp_ns = kernel_stamp_ns(ancdata)
            if stamp_ns is not None and t_read_s - (
                    stamp_ns - realtime_minus_monotonic_ns()) / 1e9 > 0.001:
                return True  # stamped on arrival, 2 ms before the read
    log.info("kernel receive timestamps not live after %.1f s: early setpoints may be "
             "stamped when read", timeout_s)
    return False


class Link:
    """The MAVLink socket, bound at ``host:bind_port``, sending to ``dests``."""

    def __init__(self, host: str, bind_port: int, dests: list[Addr], counters: dict[str, int],
                 clock: Clock, kernel_stamps: bool = True) -> None:
        self.dests = dests
        self.counters = counters
        self.clock = clock
        self.drop_all = False  # fault: nothing in, nothing out
        self.delay_s = 0.0  # fault: one-way latency added to all traffic, both directions
        self._rx_delayed: deque[tuple[float, bytes, Addr]] = deque(maxlen=_DELAY_QUEUE_LEN)
        self._tx_delayed: deque[tuple[float, bytes, list[Addr]]] = deque(maxlen=_DELAY_QUEUE_LEN)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, bind_port))
        self.sock.setblocking(False)
        self.port: int = self.sock.getsockname()[1]
        self.kernel_rx_stamps = kernel_stamps and self._enable_kernel_stamps()

    def _enable_kernel_stamps(self) -> bool:
        if not sys.platform.startswith("linux") or not _ANCILLARY_BYTES:
            return False
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError as e:
            log.info("no kernel receive timestamps (%s): setpoints stamped when read", e)
            return False
        await_kernel_stamping()
        return True

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass

    @property
    def delayed(self) -> bool:
        return bool(self._rx_delayed or self._tx_delayed)

    # --- sending ------------------------------------------------------------------------
    def send(self, buf: bytes, dests: list[Addr] | None = None) -> None:
        """One packed message to ``dests`` (default: the clients), through the delay fault."""
        if self.delay_s > 0.0 or self._tx_delayed:
            self._tx_delayed.append((self.clock() + self.delay_s, buf, dests or self.dests))
            return
        self._sendto(buf, dests or self.dests)

    def _sendto(self, buf: bytes, dests: list[Addr]) -> None:
        for addr in dests:
            try:
                self.sock.sendto(buf, addr)
            except OSError as e:  # nobody listening yet (ICMP refused) is normal
                log.debug("send to %s failed: %s", addr, e)
        self.counters["tx_messages"] += 1

    # --- receiving ----------------------------------------------------------------------
    def _recv(self, rt_minus_mono_ns: int) -> tuple[bytes, Addr, float | None]:
        """One datagram, its sender and its kernel arrival time on the monotonic clock."""
        if not self.kernel_rx_stamps:
            data, addr = self.sock.recvfrom(RECV_BYTES)
            return data, addr, None
        data, ancdata, _flags, addr = self.sock.recvmsg(RECV_BYTES, _ANCILLARY_BYTES)
        stamp_ns = kernel_stamp_ns(ancdata)
        if stamp_ns is not None:
            t_s = (stamp_ns - rt_minus_mono_ns) / 1e9
            # stamps are only on with the host clock (MockPX4), so the clock judges their age
            if 0.0 <= self.clock() - t_s <= MAX_STAMP_AGE_S:
                return data, addr, t_s
        self.counters["rx_unstamped"] += 1
        return data, addr, None

    def drain(self, receive: Receiver) -> None:
        """Read what the socket holds (at most ``MAX_DATAGRAMS_PER_WAKE``), through the faults."""
        offset_ns = realtime_minus_monotonic_ns() if self.kernel_rx_stamps else 0
        for _ in range(MAX_DATAGRAMS_PER_WAKE):
            try:
                data, addr, t_arrival = self._recv(offset_ns)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # e.g. ICMP port unreachable surfaced on Linux
                log.debug("recv: %s", e)
                continue
            if self.drop_all:
                continue
            if self.delay_s > 0.0 or self._rx_delayed:
                # The fault models link latency: it arrives ``delay_s`` after it reached us.
                t0 = self.clock() if t_arrival is None else t_arrival
                self._rx_delayed.append((t0 + self.delay_s, data, addr))
                continue
            receive(data, addr, t_arrival)

    def flush_delayed(self, now_s: float, receive: Receiver) -> None:
        """Fault ``delay``: release what has waited long enough, in order, both directions."""
        while self._rx_delayed and self._rx_delayed[0][0] <= now_s:
            t_due, data, addr = self._rx_delayed.popleft()
            receive(data, addr, t_due)
        while self._tx_delayed and self._tx_delayed[0][0] <= now_s:
            _t, buf, dests = self._tx_delayed.popleft()
            self._sendto(buf, dests)
