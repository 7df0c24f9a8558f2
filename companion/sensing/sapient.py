"""SAPIENT (BSI Flex 335 v2.0) on the wire: a counter-UAS sensor's scans in, `schema.RadarScan` out (sans-I/O).

Why SAPIENT and not ASTERIX CAT-048: CAT-048 is the air-traffic radar report — slant range in 1/256 NM
(7.2 m) and 3D height in 25 ft steps, no per-return noise and no scan volume — coarser than the 20 m
sensing range of the paper's agents. SAPIENT is the UK/NATO counter-UAS sensor interface: protobuf messages
with range, azimuth and elevation in SI units and their errors (`RangeBearing`), the sensor's current field
of view (`StatusReport.field_of_view`), and UTC timestamps — what the filter needs, including the volume
that an empty scan covered. The bindings are the `sapient-msg` package (the standard's .proto files).

Framing (TCP byte stream): each message is a 4-byte little-endian unsigned length and the serialised
`SapientMessage`. Profile used here, so that "scanned and found nothing" is explicit:

* one scan = zero or more `DetectionReport`s, then one `StatusReport` whose `field_of_view` is a
  `RangeBearingCone` (datum PLATFORM: angles in the radar's own frame, the mounting is configured on the
  companion), all with the same `SapientMessage.timestamp` — the scan's measurement time;
* the status report closes the scan: with no detections before it, it is an empty scan;
* only the configured `node_id` is accepted; everything else is refused and counted.
"""
from __future__ import annotations

import math
import struct
from collections import Counter
from dataclasses import dataclass, field

from google.protobuf.message import DecodeError
from pydantic import ValidationError

from companion import schema

#: larger frames are refused (a scan report is a few hundred bytes)
MAX_FRAME_BYTES = 64 * 1024
#: detections held waiting for their scan's status report
MAX_OPEN_DETECTIONS = 64


def _pb():  # the bindings load on first use: the companion imports them only with radar_source = "sapient"
    from sapient_msg import bsi_flex_335_v2_0 as pb

    return pb


def frame(payload: bytes) -> bytes:
    return struct.pack("<I", len(payload)) + payload


def _stamp(msg, t: float) -> None:  # noqa: ANN001 (protobuf message)
    sec = math.floor(t)
    msg.timestamp.seconds = int(sec)
    msg.timestamp.nanos = int(round((t - sec) * 1e9)) % 1_000_000_000


def encode_scan(scan: schema.RadarScan, node_id: str) -> bytes:
    """The frames of one scan (a radar driver's or the SITL bridge's side)."""
    pb = _pb()
    out = []
    for i, d in enumerate(scan.detections):
        m = pb.SapientMessage(node_id=node_id)
        _stamp(m, scan.time_pertaining)
        rep = m.detection_report
        rep.report_id = f"{scan.sensor}-{scan.time_pertaining:.6f}-{i}"
        rep.object_id = f"{scan.sensor}-obj-{i}"
        rb = rep.range_bearing
        rb.range, rb.azimuth, rb.elevation = d.range_m, d.azimuth_rad, d.elevation_rad
        rb.range_error, rb.azimuth_error, rb.elevation_error = d.sigma_range_m, d.sigma_azimuth_rad, d.sigma_elevation_rad
        rb.coordinate_system = pb.RangeBearingCoordinateSystem.Value("RANGE_BEARING_COORDINATE_SYSTEM_RADIANS_M")
        rb.datum = pb.RangeBearingDatum.Value("RANGE_BEARING_DATUM_PLATFORM")
        out.append(frame(m.SerializeToString()))
    m = pb.SapientMessage(node_id=node_id)
    _stamp(m, scan.time_pertaining)
    st = m.status_report
    st.report_id = f"{scan.sensor}-{scan.time_pertaining:.6f}-status"
    st.system = pb.StatusReport.System.Value("SYSTEM_OK")
    st.info = pb.StatusReport.Info.Value("INFO_NEW")
    st.mode = "scan"
    v = scan.volume
    cone = st.field_of_view.range_bearing
    cone.azimuth = math.degrees(0.5 * (v.azimuth_min_rad + v.azimuth_max_rad))
    cone.elevation = math.degrees(0.5 * (v.elevation_min_rad + v.elevation_max_rad))
    cone.range = v.max_range_m
    cone.horizontal_extent = math.degrees(v.azimuth_max_rad - v.azimuth_min_rad)
    cone.vertical_extent = math.degrees(v.elevation_max_rad - v.elevation_min_rad)
    cone.coordinate_system = pb.RangeBearingCoordinateSystem.Value("RANGE_BEARING_COORDINATE_SYSTEM_DEGREES_M")
    cone.datum = pb.RangeBearingDatum.Value("RANGE_BEARING_DATUM_PLATFORM")
    out.append(frame(m.SerializeToString()))
    return b"".join(out)


_UNITS = {  # coordinate system -> (angle factor to rad, range factor to m)
    "RANGE_BEARING_COORDINATE_SYSTEM_DEGREES_M": (math.pi / 180.0, 1.0),
    "RANGE_BEARING_COORDINATE_SYSTEM_RADIANS_M": (1.0, 1.0),
    "RANGE_BEARING_COORDINATE_SYSTEM_DEGREES_KM": (math.pi / 180.0, 1000.0),
    "RANGE_BEARING_COORDINATE_SYSTEM_RADIANS_KM": (1.0, 1000.0),
}


class SapientError(ValueError):
    """One refused message; `reason` is the counter's key."""


@dataclass
class SapientDecoder:
    """Bytes of one TCP connection in, completed scans out; nothing it refuses is fatal except a broken stream.

    `broken` is set when the length prefix is impossible (0 or above MAX_FRAME_BYTES): a length-prefixed
    stream cannot resynchronise, so the shell closes the connection and the driver reconnects.
    """

    node_id: str
    agent_id: int
    sensor: str = "sapient"
    refused: Counter[str] = field(default_factory=Counter)
    broken: bool = False
    _buf: bytearray = field(default_factory=bytearray)
    _open: list[tuple[float, schema.RadarDetection]] = field(default_factory=list)

    def feed(self, data: bytes) -> list[schema.RadarScan]:
        if self.broken:
            return []
        self._buf += data
        scans: list[schema.RadarScan] = []
        while len(self._buf) >= 4:
            (n,) = struct.unpack_from("<I", self._buf)
            if n == 0 or n > MAX_FRAME_BYTES:
                self.refused["bad frame length"] += 1
                self.broken = True
                self._buf.clear()
                return scans
            if len(self._buf) < 4 + n:
                break
            payload = bytes(self._buf[4:4 + n])
            del self._buf[:4 + n]
            try:
                scan = self._message(payload)
            except SapientError as exc:
                self.refused[str(exc)[:80]] += 1
                continue
            if scan is not None:
                scans.append(scan)
        return scans

    def _message(self, payload: bytes) -> schema.RadarScan | None:
        pb = _pb()
        m = pb.SapientMessage()
        try:
            m.ParseFromString(payload)
        except DecodeError:
            raise SapientError("not a SAPIENT message") from None
        if m.node_id != self.node_id:
            raise SapientError("unknown node_id")
        if not m.HasField("timestamp"):
            raise SapientError("no timestamp")
        t = m.timestamp.seconds + 1e-9 * m.timestamp.nanos
        if not math.isfinite(t) or t < 0:
            raise SapientError("bad timestamp")
        which = m.WhichOneof("content")
        if which == "detection_report":
            self._detection(t, m.detection_report)
            return None
        if which == "status_report":
            return self._close_scan(t, m.status_report)
        raise SapientError(f"unused content {which}")

    def _detection(self, t: float, rep) -> None:  # noqa: ANN001
        pb = _pb()
        if rep.WhichOneof("location_oneof") != "range_bearing":
            raise SapientError("detection without range_bearing")
        rb = rep.range_bearing
        units = _UNITS.get(pb.RangeBearingCoordinateSystem.Name(rb.coordinate_system))
        if units is None:
            raise SapientError("range_bearing without units")
        if rb.datum != pb.RangeBearingDatum.Value("RANGE_BEARING_DATUM_PLATFORM"):
            raise SapientError("range_bearing datum is not PLATFORM")
        for name in ("range", "azimuth", "elevation", "range_error", "azimuth_error", "elevation_error"):
            if not rb.HasField(name):
                raise SapientError(f"range_bearing without {name}")
        a, r = units
        try:
            det = schema.RadarDetection(
                range_m=rb.range * r, azimuth_rad=_wrap(rb.azimuth * a), elevation_rad=rb.elevation * a,
                sigma_range_m=rb.range_error * r, sigma_azimuth_rad=rb.azimuth_error * a,
                sigma_elevation_rad=rb.elevation_error * a)
        except ValidationError as exc:
            raise SapientError(f"bad detection: {exc.errors()[0]['loc'][0]}") from None
        if len(self._open) >= MAX_OPEN_DETECTIONS:
            raise SapientError("too many detections without a status report")
        self._open.append((t, det))

    def _close_scan(self, t: float, st) -> schema.RadarScan:  # noqa: ANN001
        pb = _pb()
        dets = tuple(d for (td, d) in self._open if abs(td - t) < 1e-6)
        stale = len(self._open) - len(dets)
        self._open.clear()
        if stale:
            self.refused["detection of another scan"] += stale
        if not st.HasField("field_of_view") or st.field_of_view.WhichOneof("fov_oneof") != "range_bearing":
            raise SapientError("status report without a range_bearing field of view")
        cone = st.field_of_view.range_bearing
        units = _UNITS.get(pb.RangeBearingCoordinateSystem.Name(cone.coordinate_system))
        if units is None:
            raise SapientError("field of view without units")
        a, r = units
        az, el, h, v = cone.azimuth * a, cone.elevation * a, cone.horizontal_extent * a, cone.vertical_extent * a
        vals = (az, el, h, v, cone.range * r)
        if not all(math.isfinite(x) for x in vals) or h < 0 or v < 0:
            raise SapientError("bad field of view")
        try:
            volume = schema.ScanVolume(
                max_range_m=cone.range * r,
                azimuth_min_rad=max(-math.pi, az - h / 2), azimuth_max_rad=min(math.pi, az + h / 2),
                elevation_min_rad=max(-math.pi / 2, el - v / 2), elevation_max_rad=min(math.pi / 2, el + v / 2))
            return schema.RadarScan(sender=str(self.agent_id), time_pertaining=t, time_sent=t, sensor=self.sensor,
                                    volume=volume, detections=dets)
        except ValidationError as exc:
            raise SapientError(f"bad scan: {exc.errors()[0]['loc']}") from None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
