"""The emergency path: land or return each vehicle directly over MAVLink from the console host. Thin asyncio shell.

Independent of the companions: the console talks to each autopilot on its GCS
link (PX4 SITL convention: every vehicle sends to udp 14550). Several vehicles
may share one ``udpin`` socket, and pymavlink's udpin connection answers only the
last sender, so :class:`gcs.vehicles.MavlinkCore` keeps one reply address per
system id itself. Signed (MAVLink 2) when a key is configured; unsigned input is
then ignored. One process owns the link: a running console, which the CLI's
``gcs emergency`` goes through (see `gcs.client`).

Before a command leaves, the owner's `verify` callback must accept the vehicle
(`gcs.vehicles.verify`: team key, or the mission's area and the companion's
report); the result names the system id, the mode before and after (from the
heartbeats that follow the COMMAND_ACK) and the position.
"""
from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from gcs.config import VehicleLinkIn
from gcs.vehicles import EXPECTED_MODES, M, MavlinkCore, VehicleSeen, Verdict, result_name

log = logging.getLogger(__name__)
ACTIONS = {"land": M.MAV_CMD_NAV_LAND, "return": M.MAV_CMD_NAV_RETURN_TO_LAUNCH}
__all__ = ["ACTIONS", "AckResult", "EmergencyError", "EmergencyLinks", "MavlinkCore"]


class EmergencyError(RuntimeError):
    """The emergency command could not be sent (unknown agent or action); the message says which."""


@dataclass(frozen=True)
class AckResult:
    agent_id: int
    action: str
    accepted: bool
    result: str  # MAV_RESULT name, or "REFUSED" (not this mission's vehicle) / "timeout" / "no link"
    sysid: int | None = None
    mode_before: str | None = None
    mode_after: str | None = None
    position: tuple[float, float, float] | None = None  # mission ENU, m
    reason: str = ""
    mode_reached: bool = False

    def to_json(self) -> dict[str, Any]:
        return {"agent_id": self.agent_id, "action": self.action, "accepted": self.accepted, "result": self.result,
                "sysid": self.sysid, "mode_before": self.mode_before, "mode_after": self.mode_after,
                "position": None if self.position is None else list(self.position), "reason": self.reason,
                "mode_reached": self.mode_reached, "text": self.text()}

    def text(self) -> str:
        """One line for the operator: what was commanded, to which system, and what the vehicle did."""
        head = f"agent {self.agent_id}" + (f" (system {self.sysid})" if self.sysid is not None else "")
        if self.result == "REFUSED":
            return f"{head}: {self.action} REFUSED: {self.reason}"
        out = f"{head}: {self.action} {self.result}"
        if self.mode_before is not None:
            out += f"; mode {self.mode_before} -> {self.mode_after or '?'}"
            if self.accepted and not self.mode_reached:
                out += " (commanded mode NOT reached)"
        if self.position is not None:
            p = self.position
            out += f"; at ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) m ENU"
        return out


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, core: MavlinkCore, now: Callable[[], float], news: asyncio.Event) -> None:
        self.core, self.now, self.news = core, now, news

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        n = self.core.ack_count + self.core.heartbeat_count
        self.core.on_datagram(data, addr, self.now())
        if self.core.ack_count + self.core.heartbeat_count != n:
            self.news.set()

    def error_received(self, exc: Exception) -> None:
        log.debug("emergency link: %s", exc)


Verify = Callable[[int, VehicleSeen | None], Verdict]
Position = Callable[[VehicleSeen], "tuple[float, float, float] | None"]


class EmergencyLinks:
    """One UDP socket per distinct URL; land/return a verified vehicle with retries until its COMMAND_ACK."""

    def __init__(self, vehicles: list[VehicleLinkIn], signing_key: bytes | None,
                 now: Callable[[], float] = time.monotonic) -> None:
        self.vehicles = {v.agent_id: v for v in vehicles}
        self.key = signing_key
        self.now = now
        self.cores: dict[str, MavlinkCore] = {}
        self._transports: dict[str, asyncio.DatagramTransport] = {}
        self._hb_task: asyncio.Task[None] | None = None
        self._news = asyncio.Event()

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        for url in sorted({v.url for v in self.vehicles.values()}):
            kind, host, port = url.split(":")
            core = MavlinkCore(self.key)
            addr = {"local_addr" if kind == "udpin" else "remote_addr": (host, int(port))}
            tr, _ = await loop.create_datagram_endpoint(lambda c=core: _Proto(c, self.now, self._news), **addr)
            self.cores[url], self._transports[url] = core, tr
        self._hb_task = loop.create_task(self._heartbeats())

    async def _heartbeats(self) -> None:
        """1 Hz GCS heartbeat to every known vehicle (an udpout vehicle learns our address from it)."""
        while True:
            for url, tr in self._transports.items():
                core = self.cores[url]
                if url.startswith("udpout"):
                    tr.sendto(core.heartbeat())
                else:
                    for v in core.vehicles.values():
                        if v.address is not None:
                            tr.sendto(core.heartbeat(), v.address)
            await asyncio.sleep(1.0)

    def close(self) -> None:
        if self._hb_task is not None:
            self._hb_task.cancel()
        for tr in self._transports.values():
            tr.close()
        self._transports.clear()

    def seen(self, agent_id: int) -> VehicleSeen | None:
        cfg = self.vehicles.get(agent_id)
        if cfg is None or cfg.url not in self.cores:
            return None
        return self.cores[cfg.url].vehicles.get(cfg.sysid)

    def by_agent(self) -> dict[int, VehicleSeen | None]:
        return {aid: self.seen(aid) for aid in sorted(self.vehicles)}

    def foreign(self) -> list[int]:
        """System ids heard on our sockets that belong to no configured agent."""
        mine = {(c.url, c.sysid) for c in self.vehicles.values()}
        return sorted({s for url, core in self.cores.items() for s, v in core.vehicles.items()
                       if (url, s) not in mine and v.heartbeat_at is not None})

    async def _wait(self, pred: Callable[[], bool], until: float) -> bool:
        while not pred():
            remaining = until - self.now()
            if remaining <= 0:
                return False
            self._news.clear()
            try:  # woken by the datagram callback on an ack or a heartbeat
                await asyncio.wait_for(self._news.wait(), remaining)
            except TimeoutError:
                pass
        return True

    async def command(self, agent_id: int, action: str, verify: Verify, position: Position,
                      timeout_s: float = 3.0, retry_s: float = 0.5, settle_s: float = 3.0) -> AckResult:
        """Land/return one vehicle once `verify` accepts it: re-sent every `retry_s` until its COMMAND_ACK or
        `timeout_s`, then up to `settle_s` of heartbeats for the mode it goes to."""
        if action not in ACTIONS:
            raise EmergencyError(f"unknown emergency action {action!r} (land or return)")
        cfg = self.vehicles.get(agent_id)
        if cfg is None:
            raise EmergencyError(f"agent {agent_id} has no emergency link configured")
        core, tr = self.cores[cfg.url], self._transports[cfg.url]
        v = core.vehicles.get(cfg.sysid)
        verdict = verify(agent_id, v)
        if not verdict.ok:
            return AckResult(agent_id, action, False, "REFUSED", cfg.sysid, v.mode if v else None, None,
                             position(v) if v else None, verdict.reason)
        assert v is not None  # verify accepts only a vehicle it heard
        before = v.mode
        cmd = ACTIONS[action]
        start = self.now()
        core.acks.pop((cfg.sysid, cmd), None)
        confirmation = 0
        ack = None
        while ack is None and self.now() - start < timeout_s:
            frame = core.command_long(cfg.sysid, cfg.component_id, cmd, confirmation)
            if cfg.url.startswith("udpout"):
                tr.sendto(frame)
            elif v.address is not None:
                tr.sendto(frame, v.address)
            confirmation = min(confirmation + 1, 255)
            await self._wait(lambda: (cfg.sysid, cmd) in core.acks, min(self.now() + retry_s, start + timeout_s))
            ack = core.acks.get((cfg.sysid, cmd))
        if ack is None:
            return AckResult(agent_id, action, False, "timeout", cfg.sysid, before, v.mode, position(v), verdict.reason)
        accepted = ack[0] in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS)
        want = EXPECTED_MODES[action]
        reached = v.mode in want
        if accepted:
            ack_at = self.now()
            reached = await self._wait(lambda: v.mode in want and (v.heartbeat_at or 0) >= ack_at - 0.05,
                                       ack_at + settle_s)
        return AckResult(agent_id, action, accepted, result_name(ack[0]), cfg.sysid, before, v.mode, position(v),
                         verdict.reason, reached)

    async def command_all(self, action: str, verify: Verify, position: Position,
                          agent_ids: list[int] | None = None, timeout_s: float = 3.0) -> list[AckResult]:
        ids = sorted(self.vehicles) if agent_ids is None else agent_ids
        return list(await asyncio.gather(*(self.command(i, action, verify, position, timeout_s) for i in ids)))
