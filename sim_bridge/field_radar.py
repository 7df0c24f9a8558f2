"""The SITL bridge's field radar: the radar the drone carries, emulated in its own frame, sent as SAPIENT.

Where `world.radar_readings` hands the companion the paper's world-frame measurement directly, this path
makes what a mounted radar reads: the target seen from the sensor's position (vehicle position plus the
lever arm turned by the vehicle's attitude), in the sensor frame, with the sensor's noise, inside the
volume it scans — and an explicit empty scan when the target is not there. The companion then has to undo
mounting, attitude and latency itself (companion.sensing), so SITL flies the field path end to end.
"""
from __future__ import annotations

import logging
import socket

import numpy as np
from numpy.typing import NDArray

from companion import schema
from companion.sensing import sapient
from companion.sensing.transform import Mounting, Pose, sensor_return

Array = NDArray[np.float64]
log = logging.getLogger(__name__)


def simulate_scan(
    t: float, agent_id: int, target_enu: Array, pose: Pose, mounting: Mounting, volume: schema.ScanVolume,
    detection_range_m: float, sigma_sensor: Array, rng: np.random.Generator, sensor: str = "sitl-radar",
) -> schema.RadarScan:
    """One scan at time t: a noisy return when the target is inside the volume and within range, else empty."""
    y = sensor_return(target_enu, pose, mounting)
    inside = (y[0] <= min(detection_range_m, volume.max_range_m)
              and volume.azimuth_min_rad <= y[1] <= volume.azimuth_max_rad
              and volume.elevation_min_rad <= y[2] <= volume.elevation_max_rad)
    dets: tuple[schema.RadarDetection, ...] = ()
    if inside:
        s = np.asarray(sigma_sensor, float)
        z = y + rng.standard_normal(3) * s
        z[0] = max(z[0], 1e-3)
        z[1] = (z[1] + np.pi) % (2 * np.pi) - np.pi
        z[2] = float(np.clip(z[2], -np.pi / 2, np.pi / 2))
        dets = (schema.RadarDetection(range_m=float(z[0]), azimuth_rad=float(z[1]), elevation_rad=float(z[2]),
                                      sigma_range_m=float(s[0]), sigma_azimuth_rad=float(s[1]),
                                      sigma_elevation_rad=float(s[2])),)
    return schema.RadarScan(sender=str(agent_id), time_pertaining=t, time_sent=t, sensor=sensor, volume=volume,
                            detections=dets)


class SapientSender:
    """One TCP connection from the emulated radar (a SAPIENT sensor node) to its companion; reconnects.

    Sends never block the bridge: a companion that is not listening yet or has gone costs one dropped scan.
    """

    def __init__(self, host: str, port: int, node_id: str) -> None:
        self.addr = (host, port)
        self.node_id = node_id
        self.sent = 0
        self.dropped = 0
        self._sock: socket.socket | None = None

    def send(self, scan: schema.RadarScan) -> None:
        data = sapient.encode_scan(scan, self.node_id)
        for _attempt in (0, 1):
            if self._sock is None:
                try:
                    self._sock = socket.create_connection(self.addr, timeout=0.2)
                    self._sock.setblocking(False)
                except OSError:
                    self._sock = None
                    self.dropped += 1
                    return
            try:
                self._sock.sendall(data)
                self.sent += 1
                return
            except (BlockingIOError, OSError):
                self.close()
        self.dropped += 1

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
