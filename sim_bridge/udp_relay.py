"""A UDP relay on one vehicle's API link, between the bridge and a companion: a wire tap for tests.

    bridge ──▶ vehicle_port (relay) ──▶ companion_port      (telemetry, acks)
    bridge ◀── (relay) ◀── companion                         (setpoints, commands, heartbeats)

Every datagram is forwarded unchanged; the companion's SET_POSITION_TARGET_LOCAL_NED
setpoints are decoded on the way (velocity NED and the wall time they passed), so a test
measures what really left the companion: setpoint speeds against the limit and the largest
gap between setpoints. `inject_to_companion` / `inject_to_bridge` send extra datagrams on
the link (as the vehicle / as the companion would). One thread, `select` on two sockets.
With `impair` (`sim_bridge.impair.LinkImpairment`), each datagram either way is dropped or
delayed; `companion_netns` puts the companion side in that network namespace (same address).
`ImpairedLinks` puts every companion of a SITL run behind such relays and `impair.TcpLinkProxy`s.
"""
from __future__ import annotations

import logging
import select
import socket
import threading
import time
from dataclasses import dataclass, field
import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.impair import CompanionNamespaces, DelayLine, ImpairError, LinkImpairment, TcpLinkProxy, socket_in_netns

log = logging.getLogger(__name__)


@dataclass
class Tap:
    """What the relay saw from the companion (wall time on time.monotonic)."""

    setpoints: list[tuple[float, tuple[float, float, float]]] = field(default_factory=list)
    messages: dict[str, int] = field(default_factory=dict)
    last_setpoint_datagram: bytes = b""  # raw, as it left the companion (for replay tests)
    commands: list[tuple[float, int, float]] = field(default_factory=list)  # (wall, MAV_CMD, param1)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def gaps_s(self, t_from: float = 0.0, t_to: float = float("inf")) -> list[float]:
        """Wall seconds between consecutive setpoints seen in [t_from, t_to]."""
        with self.lock:
            ts = [t for t, _ in self.setpoints if t_from <= t <= t_to]
        return [b - a for a, b in zip(ts, ts[1:])]

    def max_gap_s(self, t_from: float = 0.0, t_to: float = float("inf")) -> float:
        return max(self.gaps_s(t_from, t_to), default=float("inf"))


class UdpRelay:
    def __init__(self, vehicle_port: int, companion_port: int, host: str = "127.0.0.1",
                 companion_host: str | None = None, companion_bind: str | None = None,
                 impair: "LinkImpairment | None" = None, companion_netns: str | None = None) -> None:
        """`companion_host`/`companion_bind`: the companion's address and the local one that reaches it
        (default `host`; differ when the companion runs in another network namespace)."""
        self.host = host
        self.companion_addr = (companion_host or host, companion_port)
        self.vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_sock.bind((host, vehicle_port))
        if companion_netns is not None:
            self.companion_sock = socket_in_netns(companion_netns, socket.SOCK_DGRAM)
        else:
            self.companion_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.companion_sock.bind((companion_bind or host, 0))
        self.bridge_addr: tuple[str, int] | None = None
        self.tap = Tap()
        self.forward_to_companion = True  # False: cut the link (both ways)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"udp-relay-{vehicle_port}", daemon=True)
        self.impair = impair
        self.dropped = 0
        self._line = None
        if impair is not None:
            self._line = DelayLine(f"udp-delay-{vehicle_port}")

    def __enter__(self) -> "UdpRelay":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self._line is not None:
            self._line.close()
        self.vehicle_sock.close()
        self.companion_sock.close()

    def inject_to_companion(self, data: bytes) -> None:
        """A datagram to the companion, from the address its autopilot's traffic comes from."""
        self.companion_sock.sendto(data, self.companion_addr)

    def inject_to_bridge(self, data: bytes) -> None:
        """A datagram to the vehicle's endpoint in the bridge (needs one datagram seen from it first)."""
        if self.bridge_addr is None:
            raise RuntimeError("the bridge has not sent anything yet")
        self.vehicle_sock.sendto(data, self.bridge_addr)

    def _run(self) -> None:
        socks = [self.vehicle_sock, self.companion_sock]
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.1)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65535)
                except OSError as exc:  # ICMP port unreachable while the other side is down
                    log.debug("relay recv: %s", exc)
                    continue
                if not self.forward_to_companion:
                    continue
                try:
                    if s is self.vehicle_sock:
                        self.bridge_addr = addr
                        self._send(self.companion_sock, data, self.companion_addr)
                    elif self.bridge_addr is not None:
                        self._record(data)
                        self._send(self.vehicle_sock, data, self.bridge_addr)
                except OSError as exc:
                    log.debug("relay send: %s", exc)

    def _send(self, sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
        if self.impair is None or self._line is None:
            sock.sendto(data, addr)
            return
        delay = self.impair.datagram()
        if delay is None:
            self.dropped += 1
        elif delay == 0.0:
            sock.sendto(data, addr)
        else:
            self._line.at(time.monotonic() + delay, lambda: sock.sendto(data, addr))

    def _record(self, data: bytes) -> None:
        now = time.monotonic()
        try:
            msgs = self._parser.parse_buffer(data) or []
        except mavlink.MAVError:
            return
        with self.tap.lock:
            for m in msgs:
                name = m.get_type()
                self.tap.messages[name] = self.tap.messages.get(name, 0) + 1
                if name == "SET_POSITION_TARGET_LOCAL_NED":
                    self.tap.setpoints.append((now, (m.vx, m.vy, m.vz)))
                    self.tap.last_setpoint_datagram = data
                elif name == "COMMAND_LONG":
                    self.tap.commands.append((now, m.command, m.param1))


class ImpairedLinks:
    """Every companion in its own namespace, its Zenoh and MAVLink links impaired (`trackjam sitl --impair`).

    `zenoh_ports`: every listen port on the host (bridge, recorder, console) plus, per agent, its own;
    `mavlink_ports`: per agent, the UDP port its companion listens on (the bridge sends there).
    """

    def __init__(self, impair: LinkImpairment, agent_zenoh: dict[int, int], host_zenoh: list[int],
                 mavlink_ports: dict[int, int], prefix: str = "tjimp") -> None:
        self.impair = impair
        self.ns = CompanionNamespaces(sorted(agent_zenoh), prefix)
        self._agent_zenoh, self._host_zenoh, self._mav = agent_zenoh, host_zenoh, mavlink_ports
        self.proxies: list[TcpLinkProxy] = []
        self.relays: dict[int, UdpRelay] = {}

    def __enter__(self) -> "ImpairedLinks":
        self.ns.__enter__()
        try:
            for aid, port in self._agent_zenoh.items():
                n = self.ns.names[aid]
                self.proxies.append(TcpLinkProxy(port, self.impair, listen_netns=None, target_netns=n))
                outs = self._host_zenoh + [p for a, p in self._agent_zenoh.items() if a != aid]
                self.proxies += [TcpLinkProxy(p, self.impair, listen_netns=n, target_netns=None) for p in outs]
                self.relays[aid] = UdpRelay(self._mav[aid], self._mav[aid], impair=self.impair,
                                            companion_netns=n).__enter__()
        except (OSError, ImpairError):
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self.proxies:
            p.close()
        for r in self.relays.values():
            r.close()
        self.ns.__exit__()

    def command(self, aid: int, argv: list[str]) -> list[str]:
        return self.ns.command(aid, argv)

    def summary(self) -> dict[str, float | int]:
        """What the relays saw: setpoints, their largest |velocity component|, datagrams dropped; TCP links."""
        speeds = [float(np.max(np.abs(v))) for r in self.relays.values() for _, v in r.tap.setpoints]
        return {"loss": self.impair.loss, "delay_s": self.impair.delay_s, "jitter_s": self.impair.jitter_s,
                "setpoints": len(speeds), "max_abs_velocity_m_s": max(speeds, default=0.0),
                "mavlink_dropped": sum(r.dropped for r in self.relays.values()),
                "zenoh_tcp_links": sum(p.connections for p in self.proxies)}
