"""The terminal table of `trackjam gcs status`: the same snapshot the page shows, as plain text. Pure."""
from __future__ import annotations

from typing import Any


def _f(v: Any, fmt: str = "{:.1f}", none: str = "-") -> str:
    return none if v is None else fmt.format(v)


def _yn(v: Any) -> str:
    return "-" if v is None else ("yes" if v else "no")


COLUMNS = ("agent", "card", "companion", "heard s", "mode", "safety", "vehicle", "hb s", "ap mode", "armed",
           "battery", "gps", "link", "position (m)", "from", "step", "solve s", "jam", "intf")


def render(snap: dict[str, Any]) -> str:
    """A fixed-width table, one row per agent, then the estimate, truth, metrics and the last events."""
    rows = [list(COLUMNS)]
    flags: list[str] = []
    for a in snap["agents"]:
        card = a.get("card") or {}
        v = a.get("vehicle") or {}
        pos = card.get("position", a["position"])
        armed = v.get("armed", a["armed"]) if v else a["armed"]
        bat = v.get("battery_fraction") if v and v.get("battery_fraction") is not None else a["battery_fraction"]
        gps = "-" if not v or v.get("gps_fix") is None else f"{v['gps_fix']}D/{v['gps_satellites']}"
        q = v.get("link_quality") if v else None
        rows.append([
            str(a["id"]), (card.get("severity") or a["state"]).upper() if card.get("severity") != "ok" else "ok",
            a["state"], _f(a["status_age_s"]), a["mode"] or "-", a["safety_state"] or "-",
            (v.get("state") or "-") if v else ("none" if a.get("has_link") else "-"),
            _f(v.get("heartbeat_age_s") if v else None), (v.get("mode") or "-") if v else "-", _yn(armed),
            _f(bat, "{:.0%}"), gps, _f(q, "{:.0%}"),
            "-" if pos is None else f"{pos[0]:.0f},{pos[1]:.0f},{pos[2]:.0f}", card.get("position_source") or "-",
            _f(a["last_step"], "{}"), _f(a["solve_time_s"], "{:.3f}"),
            "yes" if a["jamming"] else "no", "yes" if a["interfering"] else "no"])
        flags += [f"agent {a['id']} {f['severity'].upper()}: {f['text']}" for f in card.get("flags", [])
                  if f["severity"] != "info"]
    widths = [max(len(r[i]) for r in rows) for i in range(len(COLUMNS))]
    lines = [f"mission {snap['mission']}" + (f"  step {snap['clock']['step']}  t={snap['clock']['time_s']:.1f} s"
                                            if snap.get("clock") else "")]
    links = snap.get("links")
    if links:
        lines.append(f"links: zenoh {'encrypted' if links['zenoh_encrypted'] else 'NOT encrypted'}, "
                     f"mavlink {'signed' if links['mavlink_signed'] else 'NOT signed'}, "
                     f"console token {'on' if links['token'] else 'off'}")
    run = snap.get("run") or {}
    if run.get("text"):
        lines.append(f"*** {run['text']} ***")
    if snap.get("source"):
        lines.append(f"from: {snap['source']}")
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    if len(rows) == 1:
        lines.append("(no agent heard)")
    lines += flags
    if snap.get("foreign_vehicles"):
        lines.append("foreign system ids on the GCS link (not commanded): "
                     + ", ".join(map(str, snap["foreign_vehicles"])))
    est = snap.get("estimate")
    if est:
        m = est["mean"]
        lines.append(f"target estimate (step {est['step']}, agents {est['agents']}): "
                     f"p=({m[0]:.1f}, {m[1]:.1f}, {m[2]:.1f}) m v=({m[3]:.1f}, {m[4]:.1f}, {m[5]:.1f}) m/s, "
                     f"95% ellipse {est['ellipse']['a']:.1f} x {est['ellipse']['b']:.1f} m"
                     + ("  STALE" if est["stale"] else ""))
    else:
        lines.append("target estimate: none")
    tr = snap.get("truth")
    if tr:
        t = tr["target"]
        lines.append(f"true target (simulation): ({t[0]:.1f}, {t[1]:.1f}, {t[2]:.1f}) m"
                     + ("  landed" if tr["landed"] else ""))
    if snap.get("metrics"):
        last = snap["metrics"][-1]
        lines.append(f"metrics step {last['step']}: detections {last['detections']}, interference {last['interference']}"
                     + (f", tracking error {last['tracking_error_m']:.1f} m" if last["tracking_error_m"] is not None else ""))
    for e in snap.get("events", [])[-5:]:
        lines.append(f"event [{e['source']}] {e['category']}/{e['severity']}: {e['text']}")
    if snap.get("dropped"):
        lines.append(f"dropped messages: {snap['dropped']}")
    return "\n".join(lines)
