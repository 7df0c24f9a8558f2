"""Frame conversions for the autopilot link: mission ENU ↔ NED ↔ WGS-84 (docs/architecture.md, "Frames, units, ids").

The mission frame is ENU on the tangent plane at a geodetic origin. Autopilots
speak NED (local) and WGS-84 (global). This is the only module that converts;
the conversion goes through ECEF, so it is exact (not a flat-earth
approximation) and the two directions invert each other to well under a mm.
Latitudes and longitudes are in degrees (as MAVLink carries them, ×1e7),
altitudes are metres above the WGS-84 ellipsoid (MAVLink's `alt` is AMSL; the
bridge and companion use the same convention so they agree).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

#: ENU → NED is a swap of x and y and a sign change of z; it is its own inverse.
_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def enu_to_ned(v_enu: ArrayLike) -> Array:
    """A position or velocity (..., 3) from ENU to NED."""
    v = np.asarray(v_enu, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v_ned: ArrayLike) -> Array:
    """A position or velocity (..., 3) from NED to ENU."""
    v = np.asarray(v_ned, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> Array:
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.array([
        (n + alt_m) * np.cos(lat) * np.cos(lon),
        (n + alt_m) * np.cos(lat) * np.sin(lon),
        (n * (1.0 - WGS84_E2) + alt_m) * np.sin(lat),
    ])


def ecef_to_geodetic(ecef: ArrayLike) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) of an ECEF point, by fixed-point iteration on the latitude (scalar math: fast)."""
    x, y, z = (float(c) for c in ecef)  # type: ignore[union-attr]
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - WGS84_E2))
    alt = 0.0
    for _ in range(6):  # converges to < 1 µm in 3-4 iterations below 10 km altitude
        s = math.sin(lat)
        n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)
        alt = p / math.cos(lat) - n if abs(lat) < math.pi / 4 else z / s - n * (1.0 - WGS84_E2)
        lat_next = math.atan2(z, p * (1.0 - WGS84_E2 * n / (n + alt)))
        if abs(lat_next - lat) < 1e-15:
            lat = lat_next
            break
        lat = lat_next
    return math.degrees(lat), math.degrees(lon), alt


@dataclass(frozen=True)
class GeodeticOrigin:
    """The mission frame's origin; ENU axes point east, north, up at this point."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lat_deg) and -90.0 < self.lat_deg < 90.0):
            raise ValueError(f"lat_deg must be in (-90, 90), got {self.lat_deg}")
        if not (np.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"lon_deg must be in [-180, 180], got {self.lon_deg}")
        if not np.isfinite(self.alt_m):
            raise ValueError(f"alt_m must be finite, got {self.alt_m}")

    @cached_property
    def _origin_ecef(self) -> Array:
        return geodetic_to_ecef(self.lat_deg, self.lon_deg, self.alt_m)

    @cached_property
    def _rot(self) -> Array:
        return self._rotation()

    @cached_property
    def _rot_rows(self) -> tuple[tuple[float, ...], ...]:
        return tuple(tuple(float(c) for c in row) for row in self._rot)

    @cached_property
    def _origin_xyz(self) -> tuple[float, float, float]:
        x, y, z = (float(c) for c in self._origin_ecef)
        return x, y, z

    def _rotation(self) -> Array:
        """Rows are the E, N, U unit vectors in ECEF."""
        lat, lon = np.radians(self.lat_deg), np.radians(self.lon_deg)
        sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
        return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])

    def enu_from_geodetic(self, lat_deg: float, lon_deg: float, alt_m: float) -> Array:
        """Mission ENU position (m) of a WGS-84 point."""
        return self._rot @ (geodetic_to_ecef(lat_deg, lon_deg, alt_m) - self._origin_ecef)

    def geodetic_from_enu(self, enu: ArrayLike) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) of a mission ENU position."""
        e = np.asarray(enu, dtype=float)
        if e.shape != (3,):
            raise ValueError("enu must be a finite 3-vector")
        ex, ey, ez = float(e[0]), float(e[1]), float(e[2])
        if not (math.isfinite(ex) and math.isfinite(ey) and math.isfinite(ez)):
            raise ValueError("enu must be a finite 3-vector")
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._rot_rows
        ox, oy, oz = self._origin_xyz
        # ECEF = origin + Rᵀ e, in scalar arithmetic (this runs at telemetry rate for every vehicle)
        return ecef_to_geodetic((ox + r00 * ex + r10 * ey + r20 * ez, oy + r01 * ex + r11 * ey + r21 * ez,
                                 oz + r02 * ex + r12 * ey + r22 * ez))

    def ned_from_geodetic(self, lat_deg: float, lon_deg: float, alt_m: float) -> Array:
        return enu_to_ned(self.enu_from_geodetic(lat_deg, lon_deg, alt_m))

    def geodetic_from_ned(self, ned: ArrayLike) -> tuple[float, float, float]:
        return self.geodetic_from_enu(ned_to_enu(ned))


def local_ned_to_mission_enu(local_ned: ArrayLike, home_enu: ArrayLike) -> Array:
    """A vehicle's LOCAL_POSITION_NED (origin = its home) to the mission ENU frame."""
    return ned_to_enu(local_ned) + np.asarray(home_enu, dtype=float)


def mission_enu_to_local_ned(enu: ArrayLike, home_enu: ArrayLike) -> Array:
    """Mission ENU to a vehicle's local NED frame whose origin is its home."""
    return enu_to_ned(np.asarray(enu, dtype=float) - np.asarray(home_enu, dtype=float))
