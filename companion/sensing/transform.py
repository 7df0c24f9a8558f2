"""A radar on the drone, in the paper's terms: sensor frame → body → mission ENU, at the measurement's time.

The paper's measurement (eq. measurement_model) is range, azimuth and inclination of the target relative to
the agent, in the world frame. A radar mounted on a drone measures in its own frame, on its own clock, while
the drone tilts and turns. This module makes the one from the other, as pure functions over arrays:

* sensor frame: x along the boresight, y to the right, z down (the body FRD convention, turned by the
  mounting); azimuth α = atan2(y, x), positive to the right; elevation ε positive up;
* body frame FRD, attitude as MAVLink ATTITUDE gives it: roll, pitch, yaw of FRD relative to NED (ZYX);
* mission frame ENU (companion.frames): NED → ENU swaps x/y and flips z.

The target's position is p = p_vehicle + C_enu_ned · R_ned_frd · (lever_arm + R_frd_sensor · ρ u(α, ε)),
its covariance J Σ_s Jᵀ with J = ∂p/∂(ρ, α, ε); the world measurement h(p, s) and its covariance
J_h (J Σ_s Jᵀ) J_hᵀ follow (the filter's Σ for this return). A report older than the step start is used
at its own time (the vehicle's pose interpolated at that time) and carried to the step time along the
target's estimated velocity, its covariance grown by the velocity's uncertainty over the delay.
"""
from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core import radar

Array = NDArray[np.float64]

#: ENU from NED: x_e = y_n, y_e = x_n, z_e = −z_n (its own inverse)
C_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def rotation_zyx(roll: float, pitch: float, yaw: float) -> Array:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll): a vector in the rotated frame → the reference frame."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def sensor_unit(azimuth: float, elevation: float) -> Array:
    """Unit line of sight in the sensor frame (x boresight, y right, z down), elevation positive up."""
    ce = np.cos(elevation)
    return np.array([ce * np.cos(azimuth), ce * np.sin(azimuth), -np.sin(elevation)])


@dataclass(frozen=True)
class Mounting:
    """Where the radar sits on the airframe: lever arm (body FRD, m) and rotation sensor → body (rad, ZYX)."""

    lever_arm_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    def rotation(self) -> Array:
        return rotation_zyx(self.roll_rad, self.pitch_rad, self.yaw_rad)


@dataclass(frozen=True)
class Pose:
    """The vehicle at one instant: position in the mission ENU frame, attitude of FRD relative to NED."""

    time_s: float
    position_enu_m: Array  # (3,)
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    velocity_enu_m_s: Array | None = None  # for carrying the newest pose a little past its time

    def body_to_enu(self) -> Array:
        return C_ENU_NED @ rotation_zyx(self.roll_rad, self.pitch_rad, self.yaw_rad)


def target_position_enu(y_sensor: Array, pose: Pose, mounting: Mounting) -> Array:
    """Target position in ENU from one sensor-frame return [ρ, α, ε]."""
    rho, az, el = (float(v) for v in y_sensor)
    r_body = np.asarray(mounting.lever_arm_frd_m, float) + mounting.rotation() @ (rho * sensor_unit(az, el))
    return np.asarray(pose.position_enu_m, float) + pose.body_to_enu() @ r_body


def sensor_return(target_enu: Array, pose: Pose, mounting: Mounting) -> Array:
    """[ρ, α, ε] in the sensor frame of a target at `target_enu`: the inverse of `target_position_enu`
    (what a radar on this airframe reads; the SITL bridge's field radar)."""
    R_enu_sensor = pose.body_to_enu() @ mounting.rotation()
    origin = np.asarray(pose.position_enu_m, float) + pose.body_to_enu() @ np.asarray(mounting.lever_arm_frd_m, float)
    d = R_enu_sensor.T @ (np.asarray(target_enu, float) - origin)
    return np.array([np.linalg.norm(d), np.arctan2(d[1], d[0]), np.arctan2(-d[2], np.hypot(d[0], d[1]))])


def position_jacobian(y_sensor: Array, pose: Pose, mounting: Mounting) -> Array:
    """∂p_enu/∂(ρ, α, ε) (3×3), for carrying the sensor's noise into the world frame."""
    rho, az, el = (float(v) for v in y_sensor)
    ca, sa, ce, se = np.cos(az), np.sin(az), np.cos(el), np.sin(el)
    d_sensor = np.array([
        [ce * ca, -rho * ce * sa, -rho * se * ca],
        [ce * sa, rho * ce * ca, -rho * se * sa],
        [-se, 0.0, -rho * ce],
    ])
    return pose.body_to_enu() @ mounting.rotation() @ d_sensor


def measurement_jacobian(target_enu: Array, agent_enu: Array) -> Array:
    """∂h/∂p of eq. measurement_model at p (3×3): rows ρ, azimuth θ, inclination φ."""
    d = np.asarray(target_enu, float) - np.asarray(agent_enu, float)
    dx, dy, dz = d
    rh2 = max(dx * dx + dy * dy, 1e-12)
    rh = np.sqrt(rh2)
    rho2 = max(rh2 + dz * dz, 1e-12)
    rho = np.sqrt(rho2)
    return np.array([
        [dx / rho, dy / rho, dz / rho],
        [-dy / rh2, dx / rh2, 0.0],
        [dx * dz / (rh * rho2), dy * dz / (rh * rho2), -rh / rho2],
    ])


class PoseHistory:
    """The vehicle's recent poses (from LOCAL_POSITION_NED and ATTITUDE), looked up at a report's time.

    Position is interpolated linearly; attitude by spherical interpolation of the rotations (a yaw that
    wraps through ±π interpolates the short way). Outside the kept span the nearest pose is not
    extrapolated: `at` returns None, and the caller refuses the report as too old or too new.
    """

    def __init__(self, span_s: float = 5.0, max_len: int = 2000) -> None:
        self.span_s = span_s
        self._poses: deque[Pose] = deque(maxlen=max_len)

    def add(self, pose: Pose) -> None:
        if self._poses and pose.time_s <= self._poses[-1].time_s:
            return  # out of order or repeated: the newer pose is already in
        self._poses.append(pose)
        while self._poses and pose.time_s - self._poses[0].time_s > self.span_s:
            self._poses.popleft()

    def newest_time(self) -> float | None:
        return self._poses[-1].time_s if self._poses else None

    def at(self, t: float, tolerance_s: float = 0.2) -> Pose | None:
        """The pose at t; up to `tolerance_s` past the newest one, that pose carried on at its velocity
        (telemetry at 10 Hz trails a scan by up to 0.1 s), attitude held."""
        if not self._poses:
            return None
        times = [p.time_s for p in self._poses]
        if t < times[0] - tolerance_s or t > times[-1] + tolerance_s:
            return None
        i = bisect.bisect_left(times, t)
        if i <= 0:
            return self._poses[0]
        if i >= len(times):
            last = self._poses[-1]
            if last.velocity_enu_m_s is None:
                return last
            pos = np.asarray(last.position_enu_m, float) + (t - last.time_s) * np.asarray(last.velocity_enu_m_s, float)
            return Pose(t, pos, last.roll_rad, last.pitch_rad, last.yaw_rad, last.velocity_enu_m_s)
        a, b = self._poses[i - 1], self._poses[i]
        f = (t - a.time_s) / (b.time_s - a.time_s)
        pos = (1 - f) * np.asarray(a.position_enu_m, float) + f * np.asarray(b.position_enu_m, float)
        roll, pitch, yaw = _slerp_zyx(a, b, f)
        vel = None if a.velocity_enu_m_s is None or b.velocity_enu_m_s is None else \
            (1 - f) * np.asarray(a.velocity_enu_m_s, float) + f * np.asarray(b.velocity_enu_m_s, float)
        return Pose(t, pos, roll, pitch, yaw, vel)


def _slerp_zyx(a: Pose, b: Pose, f: float) -> tuple[float, float, float]:
    qa, qb = _quat(a), _quat(b)
    if float(qa @ qb) < 0.0:
        qb = -qb
    dot = min(1.0, float(qa @ qb))
    theta = np.arccos(dot)
    if theta < 1e-9:
        q = qa
    else:
        q = (np.sin((1 - f) * theta) * qa + np.sin(f * theta) * qb) / np.sin(theta)
    q = q / np.linalg.norm(q)
    w, x, y, z = q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return float(roll), float(pitch), float(yaw)


def _quat(p: Pose) -> Array:
    cr, sr = np.cos(p.roll_rad / 2), np.sin(p.roll_rad / 2)
    cp, sp = np.cos(p.pitch_rad / 2), np.sin(p.pitch_rad / 2)
    cy, sy = np.cos(p.yaw_rad / 2), np.sin(p.yaw_rad / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


@dataclass(frozen=True)
class WorldReturn:
    """One return in the paper's frame at the step time: y = [ρ, θ, φ] relative to the agent and its Σ."""

    measurement: Array  # (3,)
    Sigma: Array  # (3, 3)
    target_enu_m: Array  # (3,) where the return puts the target at the step time
    position_cov: Array  # (3, 3) its covariance (m²)
    age_s: float  # step time − measurement time


def world_return(
    y_sensor: Array, sigma_sensor: Array, pose_at_measurement: Pose, mounting: Mounting, agent_enu_at_step: Array,
    age_s: float, target_velocity_enu: Array | None = None, target_velocity_cov: Array | None = None,
) -> WorldReturn:
    """One sensor-frame return → the world measurement of eq. measurement_model at the step time.

    `sigma_sensor`: the radar's 1-σ noise of (ρ, α, ε). A return `age_s` old is moved along the target's
    estimated velocity (the prior's), and its position covariance grows by age² · P_vv.
    """
    p = target_position_enu(y_sensor, pose_at_measurement, mounting)
    J = position_jacobian(y_sensor, pose_at_measurement, mounting)
    cov_p = J @ np.diag(np.square(np.asarray(sigma_sensor, float))) @ J.T
    if age_s > 0.0 and target_velocity_enu is not None:
        p = p + age_s * np.asarray(target_velocity_enu, float)
        if target_velocity_cov is not None:
            cov_p = cov_p + age_s**2 * np.asarray(target_velocity_cov, float)
    y = radar.measure(p, agent_enu_at_step)
    Jh = measurement_jacobian(p, agent_enu_at_step)
    Sigma = Jh @ cov_p @ Jh.T
    Sigma = 0.5 * (Sigma + Sigma.T) + 1e-12 * np.eye(3)
    return WorldReturn(y, Sigma, p, cov_p, age_s)


def in_scan_volume(
    points_enu: Array, pose: Pose, mounting: Mounting, max_range_m: float, azimuth_limits_rad: tuple[float, float],
    elevation_limits_rad: tuple[float, float],
) -> NDArray[np.bool_]:
    """Which points (N, 3) a scan covered: the negative information of an empty scan holds only there."""
    R_se = (pose.body_to_enu() @ mounting.rotation()).T  # ENU → sensor
    origin = np.asarray(pose.position_enu_m, float) + pose.body_to_enu() @ np.asarray(mounting.lever_arm_frd_m, float)
    d = (np.asarray(points_enu, float) - origin) @ R_se.T
    rng = np.linalg.norm(d, axis=-1)
    az = np.arctan2(d[..., 1], d[..., 0])
    el = np.arctan2(-d[..., 2], np.hypot(d[..., 0], d[..., 1]))
    a0, a1 = azimuth_limits_rad
    e0, e1 = elevation_limits_rad
    return (rng <= max_range_m) & (az >= a0) & (az <= a1) & (el >= e0) & (el <= e1)
