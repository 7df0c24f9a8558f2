"""Degraded links in userspace, for kernels without `tc netem`: loss and delay on every companion link.

Each companion runs in its own network namespace with only a loopback, so its sole way out is
through this module, yet nothing is reconfigured: the same `127.0.0.1:PORT` exists on both sides.

- Zenoh (TCP): `TcpLinkProxy` listens on a port in one namespace and connects to the same port in
  another. Each chunk is cut into 1448-byte segments; a segment is lost with probability `loss` and
  then costs TCP's retransmission timeout (0.2 s, Linux's minimum, doubling per further loss), the
  chunk waits for its slowest segment, and the stream stays in order (head-of-line blocking): what
  20 % netem loss does to a TCP link. Every chunk is also delayed `delay ± jitter` (uniform).
- MAVLink (UDP): `sim_bridge.udp_relay.UdpRelay(..., impair=..., companion_netns=...)` drops each
  datagram with probability `loss` and delays it `delay ± jitter` (datagrams may reorder, as under
  netem); `sim_bridge.udp_relay.ImpairedLinks` puts every companion's links behind both.

`LinkImpairment.enabled` switches the impairment on and off while links stay up.
"""
from __future__ import annotations

import ctypes
import heapq
import itertools
import logging
import math
import queue
import select
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

CLONE_NEWNET = 0x40000000
SEGMENT_BYTES = 1448  # TCP payload per Ethernet-sized segment
RTO_MIN_S = 0.2  # Linux's minimum retransmission timeout


class ImpairError(RuntimeError):
    pass


@dataclass
class LinkImpairment:
    """Loss probability and delay `delay_s ± jitter_s` (uniform); one seeded generator shared by all links."""

    loss: float
    delay_s: float
    jitter_s: float
    rng: np.random.Generator
    enabled: bool = False
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def datagram(self) -> float | None:
        """Delay of one datagram, or None when it is lost."""
        if not self.enabled:
            return 0.0
        with self._lock:
            if self.rng.random() < self.loss:
                return None
            return self._delay()

    def stream_chunk(self, nbytes: int) -> float:
        """Delay of one TCP chunk: the link delay plus the retransmissions of its slowest segment."""
        if not self.enabled:
            return 0.0
        with self._lock:
            worst = 0
            for _ in range(max(1, math.ceil(nbytes / SEGMENT_BYTES))):
                k = 0
                while self.rng.random() < self.loss and k < 6:
                    k += 1
                worst = max(worst, k)
            return self._delay() + RTO_MIN_S * (2 ** worst - 1)

    def _delay(self) -> float:
        return max(0.0, self.delay_s + self.rng.uniform(-self.jitter_s, self.jitter_s))


def socket_in_netns(netns: str | None, kind: int) -> socket.socket:
    """An AF_INET socket of `kind` in the named network namespace (`ip netns`), or in ours for None.

    setns(2) changes only the calling thread, so a short-lived thread enters the namespace and makes
    the socket, which keeps its namespace for life.
    """
    if netns is None:
        return socket.socket(socket.AF_INET, kind)
    box: list[socket.socket | BaseException] = []

    def make() -> None:
        try:
            with open(f"/run/netns/{netns}", "rb") as f:
                if ctypes.CDLL(None, use_errno=True).setns(f.fileno(), CLONE_NEWNET) != 0:
                    raise ImpairError(f"setns {netns}: errno {ctypes.get_errno()}")
            box.append(socket.socket(socket.AF_INET, kind))
        except (OSError, ImpairError) as exc:
            box.append(exc)

    t = threading.Thread(target=make, name=f"setns-{netns}")
    t.start()
    t.join()
    if isinstance(box[0], BaseException):
        raise ImpairError(f"socket in {netns}: {box[0]}")
    return box[0]


class DelayLine:
    """Runs each scheduled call at its due time (monotonic clock), in due order; one thread."""

    def __init__(self, name: str) -> None:
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def at(self, due: float, fn: Callable[[], None]) -> None:
        with self._cv:
            heapq.heappush(self._heap, (due, next(self._seq), fn))
            self._cv.notify()

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (not self._heap or self._heap[0][0] > time.monotonic()):
                    self._cv.wait(None if not self._heap else max(0.0, self._heap[0][0] - time.monotonic()))
                if self._stop:
                    return
                _, _, fn = heapq.heappop(self._heap)
            try:
                fn()
            except OSError as exc:
                log.debug("delayed send: %s", exc)


class TcpLinkProxy:
    """127.0.0.1:`port` in `listen_netns` forwarded to 127.0.0.1:`port` in `target_netns`, impaired both ways."""

    def __init__(self, port: int, impair: LinkImpairment, listen_netns: str | None, target_netns: str | None) -> None:
        self.port, self.impair, self.target_netns = port, impair, target_netns
        self._srv = socket_in_netns(listen_netns, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", port))
        self._srv.listen(16)
        self._stop = threading.Event()
        self._socks: list[socket.socket] = []
        self._lock = threading.Lock()
        self.connections = 0
        self._thread = threading.Thread(target=self._accept, name=f"tcp-proxy-{listen_netns}-{port}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._srv.close()
        with self._lock:
            for s in self._socks:
                _close(s)

    def _accept(self) -> None:
        while not self._stop.is_set():
            if not select.select([self._srv], [], [], 0.2)[0]:
                continue
            try:
                inner, _ = self._srv.accept()
                outer = socket_in_netns(self.target_netns, socket.SOCK_STREAM)
                outer.settimeout(2.0)
                outer.connect(("127.0.0.1", self.port))
            except (OSError, ImpairError) as exc:
                log.debug("proxy %d: %s", self.port, exc)
                _close(inner)
                continue
            with self._lock:
                self._socks += [inner, outer]
                self.connections += 1
            for a, b in ((inner, outer), (outer, inner)):
                q: queue.Queue[tuple[float, bytes]] = queue.Queue()
                threading.Thread(target=self._read, args=(a, q), daemon=True).start()
                threading.Thread(target=self._write, args=(b, q, a), daemon=True).start()

    def _read(self, src: socket.socket, q: queue.Queue[tuple[float, bytes]]) -> None:
        last_due = 0.0
        src.settimeout(0.2)
        while not self._stop.is_set():
            try:
                data = src.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                data = b""
            due = max(last_due, time.monotonic() + self.impair.stream_chunk(len(data)))  # in order
            last_due = due
            q.put((due, data))
            if not data:
                return

    def _write(self, dst: socket.socket, q: queue.Queue[tuple[float, bytes]], src: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                due, data = q.get(timeout=0.2)
            except queue.Empty:
                continue
            if self._stop.wait(max(0.0, due - time.monotonic())):  # the link's delay, not a synchronisation
                return
            try:
                if not data:
                    dst.shutdown(socket.SHUT_WR)
                    return
                dst.sendall(data)
            except OSError:
                _close(dst)
                _close(src)
                return


def _close(s: socket.socket) -> None:
    try:
        s.close()
    except OSError:
        pass


class CompanionNamespaces:
    """One network namespace per companion (`tjimp<id>`), loopback only: links exist only through proxies."""

    def __init__(self, agent_ids: list[int], prefix: str = "tjimp") -> None:
        self.names = {aid: f"{prefix}{aid}" for aid in agent_ids}

    def __enter__(self) -> "CompanionNamespaces":
        try:
            for name in self.names.values():
                subprocess.run(["ip", "netns", "del", name], capture_output=True)
                _ip("netns", "add", name)
                _ip("netns", "exec", name, "ip", "link", "set", "lo", "up")
        except ImpairError:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        for name in self.names.values():
            subprocess.run(["ip", "netns", "del", name], capture_output=True)

    def command(self, aid: int, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[aid], *argv]


def _ip(*args: str) -> None:
    out = subprocess.run(["ip", *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise ImpairError(f"ip {' '.join(args)}: {out.stderr.strip()}")


class ImpairSpecError(ValueError):
    pass


def parse_impair(spec: str, rng: np.random.Generator) -> LinkImpairment:
    """`loss=20,delay=50,jitter=20` (percent, ms, ms; missing keys 0) -> an enabled LinkImpairment."""
    vals = {"loss": 0.0, "delay": 0.0, "jitter": 0.0}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        key, sep, val = item.partition("=")
        if not sep or key not in vals:
            raise ImpairSpecError(f"impair: {item!r} is not loss=PCT, delay=MS or jitter=MS")
        try:
            vals[key] = float(val)
        except ValueError:
            raise ImpairSpecError(f"impair: {key} must be a number, got {val!r}") from None
    if not 0 <= vals["loss"] < 100 or vals["delay"] < 0 or not 0 <= vals["jitter"] <= vals["delay"]:
        raise ImpairSpecError("impair: need 0 <= loss < 100 and 0 <= jitter <= delay")
    return LinkImpairment(vals["loss"] / 100, vals["delay"] / 1000, vals["jitter"] / 1000, rng, enabled=True)
