"""From a field radar's scans to what one filter step takes (sans-I/O: scans with their poses in, a verdict out).

Per step the companion holds the scans that arrived since the last one and the vehicle's recent poses
(from the autopilot's telemetry, on the mission clock). The newest scan whose
measurement time lies in (t − max_age, t + tolerance] decides:

* a scan with returns: the return nearest (Mahalanobis, in the world frame) to the prior's predicted
  position is the measurement; the others are counted as clutter. It becomes the paper's y with its own Σ
  (``transform.world_return``), taken at its own time with the pose of that time;
* an empty scan: "not detected", and the negative information holds only inside the volume it covered;
* no scan in the window (radar silent, late, or its clock off): no information at all — the filter keeps
  its predicted prior instead of reading silence as "not there" (which would push the estimate away).

:func:`filter_inputs` turns the verdict into the particle filter's (y, Σ, covered) (eq. particle_filter's g
with a per-return Σ and the scanned volume in place of the whole sphere of radius R).
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion import schema
from companion.core.estimation.particle_filter import Covered
from companion.sensing.transform import Mounting, Pose, PoseHistory, WorldReturn, in_scan_volume, world_return

Array = NDArray[np.float64]


@dataclass(frozen=True)
class StepRadar:
    """What the radar says about one step."""

    kind: Literal["detected", "empty", "none"]
    ret: WorldReturn | None = None  # present iff detected
    scan: schema.RadarScan | None = None  # the scan used (detected / empty)
    pose: Pose | None = None  # the vehicle at the scan's time
    clutter: int = 0  # other returns of the scan
    reason: str = ""  # for "none": why no scan was used


@dataclass
class FieldRadarState:
    """Scans received and not yet used, the vehicle's recent poses; counters of what was refused and why."""

    pending: list[schema.RadarScan] = field(default_factory=list)
    poses: PoseHistory = field(default_factory=PoseHistory)
    refused: dict[str, int] = field(default_factory=dict)

    def refuse(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1


def ready_for(state: FieldRadarState, step_time: float, tolerance_s: float = 0.05) -> bool:
    """A scan measured at or after the step start is in, and poses up to its time (lock-step waits for both,
    as for the simulated radar: telemetry and scans come over different links)."""
    scans = [s for s in state.pending if s.time_pertaining >= step_time - tolerance_s]
    newest = state.poses.newest_time()
    return bool(scans) and newest is not None and newest >= max(s.time_pertaining for s in scans) - 0.1


def select(
    state: FieldRadarState, mounting: Mounting, step_time: float, agent_enu: Array,
    prior_mean: Array, prior_cov: Array, max_age_s: float, tolerance_s: float = 0.05,
) -> StepRadar:
    """The step's radar verdict from the pending scans; the pending list is emptied."""
    scans, state.pending = state.pending, []
    usable = [s for s in scans if step_time - max_age_s < s.time_pertaining <= step_time + tolerance_s]
    for s in scans:
        if not step_time - max_age_s < s.time_pertaining <= step_time + tolerance_s:
            state.refuse("scan outside the step window" if s.time_pertaining <= step_time else "scan from the future")
    if not usable:
        return StepRadar("none", reason="no scan in the step window")
    scan = max(usable, key=lambda s: s.time_pertaining)
    pose = state.poses.at(scan.time_pertaining)
    if pose is None:
        state.refuse("no vehicle pose at the scan time")
        return StepRadar("none", reason="no vehicle pose at the scan time")
    if not scan.detections:
        return StepRadar("empty", scan=scan, pose=pose)
    age = max(0.0, step_time - scan.time_pertaining)
    mean, cov = np.asarray(prior_mean, float), np.asarray(prior_cov, float)
    best: tuple[float, WorldReturn] | None = None
    for d in scan.detections:
        r = world_return(
            np.array([d.range_m, d.azimuth_rad, d.elevation_rad]),
            np.array([d.sigma_range_m, d.sigma_azimuth_rad, d.sigma_elevation_rad]),
            pose, mounting, agent_enu, age, mean[3:6], cov[3:6, 3:6],
        )
        S = cov[0:3, 0:3] + r.position_cov
        e = r.target_enu_m - mean[0:3]
        m2 = float(e @ np.linalg.solve(S, e))
        if best is None or m2 < best[0]:
            best = (m2, r)
    assert best is not None
    return StepRadar("detected", ret=best[1], scan=scan, pose=pose, clutter=len(scan.detections) - 1)


def filter_inputs(verdict: StepRadar, mounting: Mounting) -> tuple[Array | None, Array | None, Covered | None]:
    """(y, Σ, covered) for the particle filter: a return with its own Σ; an empty scan's miss only inside
    the volume it covered; no scan: a miss nowhere (the predicted prior is kept)."""
    if verdict.kind == "detected":
        assert verdict.ret is not None
        return verdict.ret.measurement, verdict.ret.Sigma, None
    if verdict.kind == "empty":
        assert verdict.scan is not None and verdict.pose is not None
        v, pose = verdict.scan.volume, verdict.pose

        def covered(points: Array) -> NDArray[np.bool_]:
            return in_scan_volume(points, pose, mounting, v.max_range_m, (v.azimuth_min_rad, v.azimuth_max_rad),
                                  (v.elevation_min_rad, v.elevation_max_rad))
        return None, None, covered
    return None, None, lambda points: np.zeros(len(points), dtype=bool)


def accept(state: FieldRadarState, scans: Iterable[schema.RadarScan]) -> None:
    """Queue decoded scans for the next step (bounded: a flooding driver cannot grow memory)."""
    for s in scans:
        if len(state.pending) >= 256:
            state.refuse("too many scans pending")
            continue
        state.pending.append(s)
