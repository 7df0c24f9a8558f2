"""The autopilot link's address as one URL string (docs/architecture.md, "Code rules", Configuration), parsed once into what pymavlink takes.

Accepted forms (pymavlink's own and MAVSDK's):
- UDP/TCP: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``udp:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``
  and the MAVSDK spellings ``udpin://HOST:PORT``, ``udp://HOST:PORT`` (listen), ``tcp://HOST:PORT``;
- serial: ``/dev/ttyAMA0:921600``, pymavlink's ``/dev/ttyAMA0,921600``, MAVSDK's ``serial:///dev/ttyAMA0:921600``,
  or a bare device path (``DEFAULT_BAUD``).
A bare device path must be given as such: pymavlink would read ``/dev/x:921600`` as a UDP address.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_BAUD = 57600
MIN_BAUD, MAX_BAUD = 1200, 12_000_000
_NET = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):([^:/\s]+):(\d{1,5})$")


class MavlinkUrlError(ValueError):
    """A MAVLink URL that names no usable link; the message says which part is wrong."""


@dataclass(frozen=True)
class MavlinkUrl:
    kind: str  # "udpin", "udpout", "udp", "tcp", "tcpin" or "serial"
    device: str  # what pymavlink.mavutil.mavlink_connection takes as `device`
    baud: int | None = None  # serial only

    @property
    def is_serial(self) -> bool:
        return self.kind == "serial"

    def __str__(self) -> str:
        return f"{self.device}:{self.baud}" if self.is_serial else self.device


def parse_mavlink_url(url: str) -> MavlinkUrl:
    u = url.strip()
    if u.startswith("serial://") or u.startswith("serial:"):
        return _serial(u.split(":", 1)[1].removeprefix("//"), url)
    if u.startswith("/"):
        return _serial(u, url)
    m = re.match(r"^(udpin|udpout|udp|tcp|tcpin)://(.*)$", u)
    if m:
        scheme = "udpin" if m.group(1) == "udp" else m.group(1)  # MAVSDK's udp:// listens
        u = f"{scheme}:{m.group(2)}"
    m = _NET.match(u)
    if not m:
        raise MavlinkUrlError(f"{url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial "
                              f"device /dev/NAME[:BAUD]")
    port = int(m.group(3))
    if not 1 <= port <= 65535:
        raise MavlinkUrlError(f"{url!r}: port {port} is not in 1..65535")
    return MavlinkUrl(m.group(1), u)


def _serial(rest: str, url: str) -> MavlinkUrl:
    sep = max(rest.rfind(":"), rest.rfind(","))
    device, baud_text = (rest[:sep], rest[sep + 1:]) if sep > 0 else (rest, "")
    if not device.startswith("/") or len(device) < 2 or any(c.isspace() for c in device):
        raise MavlinkUrlError(f"{url!r}: the serial device must be an absolute path such as /dev/ttyAMA0")
    if not baud_text:
        return MavlinkUrl("serial", device, DEFAULT_BAUD)
    if not baud_text.isdigit() or not MIN_BAUD <= int(baud_text) <= MAX_BAUD:
        raise MavlinkUrlError(f"{url!r}: baud rate {baud_text!r} is not an integer in {MIN_BAUD}..{MAX_BAUD}")
    return MavlinkUrl("serial", device, int(baud_text))
