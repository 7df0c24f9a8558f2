"""Ports a SITL run will bind, checked before any part starts: a clash is one line naming the port and its holder.

Two missions on the same ports would otherwise end in the first part's bind error (a recorder
traceback from zenoh's Rust core). The holder is found the way `ss -p` finds it: the socket's inode
in /proc/net/{tcp,udp}[6], then the process whose /proc/PID/fd links to that inode.
"""
from __future__ import annotations

import errno
import os
import socket
from dataclasses import dataclass
from pathlib import Path


TRACKJAM_COMMANDS = {"bridge", "companion", "gcs", "sitl", "experiment", "replay", "report", "plan", "bench", "certs"}


class PortInUseError(RuntimeError):
    """A port the run needs is taken; the message names the port, its role and the process holding it."""


@dataclass(frozen=True)
class Need:
    port: int
    proto: str  # "tcp" | "udp"
    role: str  # e.g. "the bridge's Zenoh port ([sitl] zenoh_port_base)"
    host: str = "127.0.0.1"


def _free(need: Need) -> bool:
    kind = socket.SOCK_STREAM if need.proto == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, kind) as s:
        if need.proto == "tcp":
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a TIME_WAIT socket is not a holder
        try:
            s.bind((need.host, need.port))
        except OSError as exc:
            if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                return False
            raise
    return True


def _inodes(port: int, proto: str) -> set[str]:
    found = set()
    for name in (proto, proto + "6"):
        try:
            lines = Path(f"/proc/net/{name}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) > 9 and int(f[1].rsplit(":", 1)[1], 16) == port and (proto == "udp" or f[3] == "0A"):
                found.add(f[9])
    return found


def _describe(pid: int) -> str:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return "?"
    argv = [a for a in argv if a]
    for i, a in enumerate(argv):
        if a == "companion.cli.main" or a.endswith("/trackjam"):
            sub = next((b for b in argv[i + 1:] if b in TRACKJAM_COMMANDS), "")
            return f"trackjam {sub}".strip()
        if a == "sim_bridge.recorder":
            return "trackjam recorder"
    return " ".join(Path(argv[0]).name if k == 0 else a for k, a in enumerate(argv[:3])) if argv else "?"


def holder(port: int, proto: str) -> str:
    """'PID 1234 (trackjam bridge)', or 'another process' when /proc does not tell (another user, a namespace)."""
    inodes = _inodes(port, proto)
    if inodes:
        for pid_dir in Path("/proc").iterdir():
            if not pid_dir.name.isdigit():
                continue
            try:
                for fd in (pid_dir / "fd").iterdir():
                    link = os.readlink(fd)
                    if link.startswith("socket:[") and link[8:-1] in inodes:
                        return f"PID {pid_dir.name} ({_describe(int(pid_dir.name))})"
            except OSError:
                continue
    return "another process"


def check_ports(needs: list[Need]) -> None:
    """Raise PortInUseError for the first port that cannot be bound."""
    for n in needs:
        if not _free(n):
            raise PortInUseError(f"port {n.port} ({n.proto.upper()}) is in use by {holder(n.port, n.proto)}: "
                                 f"it is {n.role}; stop that process or move the run's ports in [sitl]")


def sitl_needs(zenoh_port_base: int, mavlink_port_base: int, agent_ids: list[int],
               console_port: int | None = None) -> list[Need]:
    """What `trackjam sitl` binds on loopback (see sim_bridge/sitl/plan.py for the layout)."""
    needs = [Need(zenoh_port_base, "tcp", "the bridge's Zenoh port ([sitl] zenoh_port_base)"),
             Need(zenoh_port_base + 200, "tcp", "the recorder's Zenoh port ([sitl] zenoh_port_base + 200)")]
    needs += [Need(zenoh_port_base + a, "tcp", f"companion {a}'s Zenoh port ([sitl] zenoh_port_base + {a})")
              for a in agent_ids]
    needs += [Need(mavlink_port_base + a - 1, "udp", f"vehicle {a}'s MAVLink API port ([sitl] mavlink_port_base + {a - 1})")
              for a in agent_ids]
    if console_port is not None:
        needs.append(Need(console_port, "tcp", "the console's web port ([sitl] console_port)"))
    return needs
