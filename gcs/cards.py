"""One agent's card from its two sources of truth: the companion's Zenoh status and the autopilot's own MAVLink. Pure.

The companion says what it intends (mode "tracking", its safety state); the
autopilot says what the vehicle does (LAND, disarmed, where it is). A card shows
both and flags where they disagree, so an operator never reads a green card for
a vehicle that is coming down. A lost companion leaves the vehicle on the map
from MAVLink; a lost vehicle link is an alarm whatever the companion says.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from gcs.vehicles import COMPANION_MODES, EXPECTED_MODES

#: a commanded mode not seen on the heartbeat this long after the command is flagged
COMMAND_GRACE_S = 3.0
#: companion and autopilot positions further apart than this disagree
POSITION_TOLERANCE_M = 10.0


@dataclass(frozen=True)
class Card:
    severity: str  # "ok" / "warning" / "alarm" / "unknown"
    flags: tuple[tuple[str, str], ...]  # (severity, text), worst first
    position: list[float] | None  # where the map draws the agent
    position_source: str | None  # "companion" / "mavlink" / None

    def to_json(self) -> dict[str, Any]:
        return {"severity": self.severity, "flags": [{"severity": s, "text": t} for s, t in self.flags],
                "position": self.position, "position_source": self.position_source}


def judge(companion: dict[str, Any], vehicle: dict[str, Any] | None, has_link: bool,
          commanded: tuple[str, float, bool] | None, verdict: tuple[bool, str] | None, now: float,
          position_gap_m: float | None = None) -> Card:
    """`companion`: the card's companion fields (state, mode, armed, position); `vehicle`: `VehicleSeen.to_json`.

    `has_link`: the console has a MAVLink link configured for this agent; `commanded`:
    the last emergency action, when, and whether the vehicle has been seen in its mode since; `verdict`: whether the vehicle is verified as
    this mission's (`gcs.vehicles.verify`); `position_gap_m`: how far the companion's
    position is from where the vehicle said it was when the companion reported (None: not comparable).
    """
    flags: list[tuple[str, str]] = []
    c_state = companion["state"]
    c_fresh = c_state == "ok"
    v_state = vehicle["state"] if vehicle is not None else "unknown"
    v_fresh = v_state == "ok"
    if has_link:
        if v_state == "lost":
            flags.append(("alarm", f"VEHICLE LINK LOST: no heartbeat for {vehicle['heartbeat_age_s']:.0f} s"
                          if vehicle else "VEHICLE LINK LOST"))
        elif v_state == "unknown":
            flags.append(("alarm" if c_state != "unknown" else "warning", "no MAVLink heartbeat from the vehicle"))
        elif v_state == "stale":
            flags.append(("warning", f"vehicle heartbeat late ({vehicle['heartbeat_age_s']:.1f} s)"
                          if vehicle else "vehicle heartbeat late"))
    if c_state == "lost":
        if v_fresh:
            flags.append(("alarm", "COMPANION LOST: vehicle shown from MAVLink; emergency commands work"))
        else:
            flags.append(("alarm", "COMPANION LOST"))
    elif c_state == "stale":
        flags.append(("warning", "companion status late"))
    if c_fresh and v_fresh and vehicle is not None:
        mode, vmode = str(companion.get("mode") or ""), vehicle["mode"]
        if mode == "tracking" and vmode not in COMPANION_MODES:
            flags.append(("alarm", f"companion says tracking, autopilot in {vmode.upper()}"))
        if companion.get("armed") is not None and companion["armed"] != vehicle["armed"]:
            flags.append(("warning", f"armed: companion {'yes' if companion['armed'] else 'no'}, "
                                     f"autopilot {'yes' if vehicle['armed'] else 'no'}"))
        if position_gap_m is not None and position_gap_m > POSITION_TOLERANCE_M:
            flags.append(("warning", f"positions differ by {position_gap_m:.0f} m (companion vs autopilot)"))
    if commanded is not None and vehicle is not None:
        action, at, reached = commanded
        want = EXPECTED_MODES.get(action, ())
        if vehicle["mode"] in want:
            flags.append(("info", f"autopilot in {vehicle['mode'].upper()} as commanded ({action})"))
        elif reached and not vehicle["armed"]:
            flags.append(("info", f"down and disarmed after the commanded {action.upper()}"))
        elif reached:
            flags.append(("warning", f"left the commanded {action.upper()}: autopilot in {vehicle['mode'].upper()}"))
        elif now - at > COMMAND_GRACE_S:
            flags.append(("alarm", f"commanded {action.upper()} not reached: autopilot in {vehicle['mode'].upper()}"))
    if verdict is not None and not verdict[0] and v_state in ("ok", "stale"):
        flags.append(("alarm", f"vehicle not verified: {verdict[1]}"))
    order = {"alarm": 0, "warning": 1, "info": 2}
    flags.sort(key=lambda f: order[f[0]])
    if c_fresh and companion.get("position") is not None:
        pos, src = companion["position"], "companion"
    elif vehicle is not None and vehicle.get("position") is not None and v_state != "unknown":
        pos, src = vehicle["position"], "mavlink"
    else:
        pos, src = companion.get("position"), "companion" if companion.get("position") is not None else None
    if any(s == "alarm" for s, _ in flags):
        sev = "alarm"
    elif any(s == "warning" for s, _ in flags):
        sev = "warning"
    elif c_state == "unknown" and v_state == "unknown":
        sev = "unknown"
    else:
        sev = "ok"
    return Card(sev, tuple(flags), None if pos is None else list(pos), src)
