"""Helpers for MAVLink tests: an in-memory client encoder and decoders, free-port allocation."""
from __future__ import annotations

import os
import socket
from typing import Any

from pymavlink.dialects.v20 import common as M


class Client:
    """A pymavlink encoder whose frames are collected (sans-I/O client)."""

    def __init__(self, sysid: int = 255, compid: int = 190, key: bytes | None = None, timestamp: int = 0) -> None:
        self.frames: list[bytes] = []
        self.mav = M.MAVLink(self, sysid, compid)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = timestamp

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))

    def take(self) -> list[bytes]:
        out, self.frames = self.frames, []
        return out


def decode_all(frames: list[tuple[str, bytes]], link: str | None = "api") -> list[Any]:
    dec = M.MAVLink(None)
    return [dec.decode(bytearray(f)) for name, f in frames if link is None or name == link]


def of_type(msgs: list[Any], name: str) -> list[Any]:
    return [m for m in msgs if m.get_type() == name]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 free right now (bind-checked), from TRACKJAM_TEST_PORT_BASE upward if set."""
    return _free_port(socket.SOCK_DGRAM)


def free_tcp_port() -> int:
    return _free_port(socket.SOCK_STREAM)


_next_offset = 0


def _free_port(kind: int) -> int:
    global _next_offset
    base = int(os.environ.get("TRACKJAM_TEST_PORT_BASE", "0"))
    for _ in range(200):
        port = 0
        if base:
            port = base + _next_offset
            _next_offset += 1
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return int(s.getsockname()[1])
    raise RuntimeError("no free port found")


def free_udp_run(n: int) -> int:
    """First port of n consecutive UDP ports free right now on 127.0.0.1."""
    for _ in range(100):
        first = free_udp_port()
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", first + k))
            return first
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no run of free ports")


def write_scenario(path: "os.PathLike[str]", agents: list[tuple[int, str, tuple[float, float, float]]],
                   api_port_base: int, gcs_port: int | None, extra: str = "", zenoh_port: int | None = None,
                   mission: str = "test", airborne: tuple[int, ...] = (),
                   area: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-300, -300, 0), (400, 400, 100)),
                   bridge_extra: str = "", mission_extra: str = "", target_planner: str = "none") -> str:
    """A scenario file (mission keys + [[agents]] + [bridge]) for tests.

    The target's P1 is off unless asked for: its solver takes most of a core, which starves
    real-time MAVLink tests on a loaded 2-core machine and is not what they test.
    """
    lines = [f'mission = "{mission}"', "dt_s = 1.0", "seed = 1", mission_extra, "",
             "[origin]", "lat_deg = 35.0", "lon_deg = 33.0", "alt_m = 100.0", "",
             "[area]", f"min = {list(map(float, area[0]))}", f"max = {list(map(float, area[1]))}", "",
             "[target]", "mu0 = [95.0, 95.0, 30.0, 3.0, 3.0, 0.0]", "goal_m = [286.0, 282.0, 30.0]", ""]
    for aid, flavour, start in agents:
        lines += ["[[agents]]", f"id = {aid}", f'flavour = "{flavour}"', f"position_m = {list(map(float, start))}",
                  f"airborne = {'true' if aid in airborne else 'false'}", ""]
    lines += ["[bridge]", f'target_planner = "{target_planner}"', bridge_extra, "", "[bridge.mavlink]", f"api_port_base = {api_port_base}",
              f"gcs_port = {gcs_port or 0}", "",
              "[bridge.zenoh]", f'listen = ["tcp/127.0.0.1:{zenoh_port or free_tcp_port()}"]', ""]
    text = "\n".join(lines) + "\n" + extra
    with open(path, "w") as f:
        f.write(text)
    return str(path)
