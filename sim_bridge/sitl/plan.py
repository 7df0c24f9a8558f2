"""From one scenario file to the files every SITL process reads.

The scenario is the experiments' format (`sim_bridge.experiment.scenario`),
so the same `paper_fig4.toml` runs in process or in SITL. Two optional tables
only SITL reads: `[sitl]` (flavours, ports, warm-up, lock-step deadline) and
`[safety]` (handed to the companions' mission file). From it we write:
- `scenario.toml` — the mission (what every companion reads, `companion.mission`) plus the
  simulation keys the bridge reads (`sim_bridge.scenario`): one file, two readers;
- `agents/agentN.toml` — one per companion.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError

from companion.instances import format_validation_error
from companion.mission import SafetyIn, Strict
from sim_bridge.experiment.scenario import ScenarioIn
from sim_bridge.sitl.netns import NetnsLayout

Port = Annotated[int, Field(ge=1024, le=65000)]


class SitlIn(Strict):
    flavours: list[Literal["px4", "ardupilot"]] = []  # per agent in file order; missing -> "px4"
    airborne: bool = True  # agents start hovering at their scenario positions (the paper's t = 0)
    warmup_s: Annotated[float, Field(ge=0, le=120)] = 6.0  # the target holds while the team engages
    mavlink_port_base: Port = 14540
    gcs_port: Annotated[int, Field(ge=0, le=65000)] = 14550
    zenoh_port_base: Port = 7447  # bridge listens here, companion i on base + i, recorder on base + 200
    lockstep_deadline_s: Annotated[float, Field(gt=0, le=60)] = 10.0
    max_speedup: Annotated[float, Field(ge=0, le=1e6)] = 0.0  # lock-step at most this × real time (0: unpaced)
    per_solve_budget_s: Annotated[float, Field(gt=0, le=10)] = 0.5
    #: MAVLink 2 signing on every companion <-> autopilot link (32 raw bytes or 64 hex digits; relative to
    #: the scenario file). Empty: unsigned.
    signing_key_file: str = ""
    #: Zenoh TLS-only with mTLS and the team ACL: the team's certificates (`trackjam certs`, relative to the
    #: scenario file). Empty: plain TCP on loopback.
    tls_dir: str = ""
    # the many-hosts layout: each companion in its own network namespace on a veth bridge (needs root)
    netns: bool = False
    netns_subnet: Annotated[str, Field(pattern=r"^(10|172\.(1[6-9]|2[0-9]|3[01])|192\.168)(\.\d{1,3}){1,2}$")] = "10.77.0"
    console_port: Port = 8080  # `trackjam sitl --console`: the console's HTTP port on 127.0.0.1
    #: free space the run directory needs at start (recording, logs, tlogs); less is an error before any part starts
    min_free_mb: Annotated[float, Field(ge=0, le=1e6)] = 50.0


class ScenarioFileError(ValueError):
    pass


@dataclass(frozen=True)
class RunPlan:
    scenario: ScenarioIn
    sitl: SitlIn
    out_dir: Path
    bridge_file: Path
    mission_file: Path
    agent_files: dict[int, Path]
    bridge_endpoint: str
    recorder_endpoint: str
    netns: NetnsLayout | None = None  # set: companions run in these namespaces


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(data: dict[str, Any]) -> str:
    """A small TOML writer for our config shapes (scalars, arrays, tables, arrays of tables)."""
    lines: list[str] = []

    def table(prefix: str, d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if v is not None and not isinstance(v, dict)
                   and not (isinstance(v, list) and v and isinstance(v[0], dict))}
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                lines.append(f"\n[{prefix}{k}]")
                table(f"{prefix}{k}.", v)
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    lines.append(f"\n[[{prefix}{k}]]")
                    table(f"{prefix}{k}.", item)

    table("", data)
    return "\n".join(lines) + "\n"


def load(scenario_path: str | Path) -> tuple[ScenarioIn, SitlIn, SafetyIn, dict[str, Any]]:
    p = Path(scenario_path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ScenarioFileError(f"{p}: {exc}") from None
    sitl_raw, safety_raw = raw.pop("sitl", {}), raw.pop("safety", {})
    try:
        sc = ScenarioIn.model_validate(raw)
    except ValidationError as exc:
        raise ScenarioFileError(f"{p}: {format_validation_error(exc)}") from None
    try:
        sitl = SitlIn.model_validate(sitl_raw)
    except ValidationError as exc:
        raise ScenarioFileError(f"{p}: sitl.{format_validation_error(exc)}") from None
    try:
        safety = SafetyIn.model_validate(safety_raw)
    except ValidationError as exc:
        raise ScenarioFileError(f"{p}: safety.{format_validation_error(exc)}") from None
    if sitl.signing_key_file:
        from companion.signing import SigningKeyError, load_signing_key

        key_path = (p.parent / sitl.signing_key_file).resolve()
        try:
            load_signing_key(key_path)
        except SigningKeyError as exc:
            raise ScenarioFileError(f"{p}: sitl.signing_key_file: {exc}") from None
        sitl = sitl.model_copy(update={"signing_key_file": str(key_path)})
    if sitl.tls_dir:
        tls = (p.parent / sitl.tls_dir).resolve()
        missing = [n for n in ["ca.pem", "console.pem", "bridge.pem", "recorder.pem"]
                   + [f"agent-{a.id}.pem" for a in sc.agents] if not (tls / n).is_file()]
        if missing:
            raise ScenarioFileError(f"{p}: sitl.tls_dir: {tls} lacks {missing} (trackjam certs --team N --out DIR)")
        sitl = sitl.model_copy(update={"tls_dir": str(tls)})
    if sitl.flavours and len(sitl.flavours) != len(sc.agents):
        raise ScenarioFileError(f"{p}: sitl.flavours has {len(sitl.flavours)} entries for {len(sc.agents)} agents")
    return sc, sitl, safety, raw


def prepare(scenario_path: str | Path, out_dir: str | Path, realtime: bool = False) -> RunPlan:
    sc, sitl, safety, raw = load(scenario_path)
    out = Path(out_dir)
    (out / "agents").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    origin = sc.origin.model_dump() if sc.origin is not None else {"lat_deg": 35.1456, "lon_deg": 33.4105, "alt_m": 150.0}
    zb = sitl.zenoh_port_base
    layout = NetnsLayout.for_run(str(out.resolve()), sitl.netns_subnet, [a.id for a in sc.agents]) if sitl.netns else None
    host = layout.host_ip if layout is not None else "127.0.0.1"

    def agent_host(aid: int) -> str:
        return layout.agent_ip(aid) if layout is not None else "127.0.0.1"

    proto = "tls" if sitl.tls_dir else "tcp"
    bridge_ep = f"{proto}/{host}:{zb}"
    recorder_ep = f"{proto}/{host}:{zb + 200}"
    warm_steps = int(round(sitl.warmup_s / sc.dt_s))
    flavours = sitl.flavours or ["px4"] * len(sc.agents)
    # One file serves both: the bridge reads mission + simulation keys, the companions skip the latter.
    mission = {k: v for k, v in raw.items() if k not in ("schema_version", "description", "seed", "duration_steps", "agents")}
    mission["origin"] = origin
    mission["start_s"] = warm_steps * sc.dt_s
    safety_d = safety.model_dump()
    if sc.agents[0].position_m[2] > 1.0:  # agents start in the air: "take off" to their altitude
        safety_d["takeoff_altitude_m"] = float(sc.agents[0].position_m[2])
    mission["safety"] = safety_d
    scenario = dict(mission)
    scenario.update({
        "seed": sc.seed, "duration_steps": warm_steps + sc.duration_steps,
        "agents": [{"id": a.id, "start_enu": list(a.position_m), "flavour": flavours[k], "airborne": sitl.airborne,
                    "mavlink_host": agent_host(a.id) if layout is not None else None}
                   for k, a in enumerate(sc.agents)],
        "bridge": {"geofence_action": "hold",
                   "mavlink": {"host": host, "api_port_base": sitl.mavlink_port_base, "gcs_port": sitl.gcs_port,
                               "signing_key_file": sitl.signing_key_file},
                   "zenoh": {"listen": [bridge_ep], "tls_dir": sitl.tls_dir or None},
                   "lockstep": {"deadline_s": sitl.lockstep_deadline_s, "wait_for_companions": len(sc.agents), "wait_for_recorder": True,
                                "start_timeout_s": 60.0, "max_speedup": sitl.max_speedup}},
    })
    bridge_file = out / "scenario.toml"
    bridge_file.write_text(dump_toml(scenario), encoding="utf-8")
    mission_file = bridge_file
    agent_files = {}
    for k, a in enumerate(sc.agents):
        cfg = {"agent_id": a.id, "mission_file": str(mission_file.resolve()),
               "mavlink_url": f"udpin:{agent_host(a.id)}:{sitl.mavlink_port_base + a.id - 1}",
               "flavour": flavours[k], "clock": "sim", "lockstep": not realtime, "log_dir": str((out / "logs").resolve()),
               "per_solve_budget_s": sitl.per_solve_budget_s, "seed": sc.seed,
               "signing_key_file": sitl.signing_key_file or None,
               "zenoh": {"listen": [f"{proto}/{agent_host(a.id)}:{zb + a.id}"], "connect": [bridge_ep],
                         "tls_dir": sitl.tls_dir or None}}
        f = out / "agents" / f"agent{a.id}.toml"
        f.write_text(dump_toml(cfg), encoding="utf-8")
        agent_files[a.id] = f
    return RunPlan(sc, sitl, out, bridge_file, mission_file, agent_files, bridge_ep, recorder_ep, layout)
