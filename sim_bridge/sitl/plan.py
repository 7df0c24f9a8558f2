"""From one scenario file to the files every SITL process reads, each written by dumping its model.

The scenario (`sim_bridge.scenario.ScenarioIn`) is the one every command reads, so the same
`paper_fig4.toml` runs in process, in SITL and under the standalone bridge. From it we write:
- `scenario.toml` — the same model, with the run's layout filled in (ports, warm-up, lock-step,
  keys): the bridge reads it as a scenario, every companion as its mission file;
- `agents/agentN.toml` — one `companion.mission.AgentConfigIn` per companion.

Secure by default: unless `[sitl] insecure = true` (or `trackjam sitl --insecure`), a run without
its own `tls_dir` / `signing_key_file` gets a fresh team CA and certificates (`certs/`) and a fresh
MAVLink signing key (`keys/mavlink.key`), and flies signed MAVLink over Zenoh mTLS + ACL.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.mission import AgentConfigIn, FieldRadarIn, TrackerIn, ZenohIn
from companion.strict import ConfigError
from sim_bridge.scenario import ScenarioIn, SitlIn, load_scenario
from sim_bridge.sitl.netns import NetnsLayout

#: a scenario that `trackjam sitl` cannot fly; the message names the key (the same class as ConfigError)
ScenarioFileError = ConfigError
TEAM_CERTS = ["ca.pem", "console.pem", "bridge.pem", "recorder.pem"]


@dataclass(frozen=True)
class RunPlan:
    scenario: ScenarioIn  # as the user wrote it (its [sitl] paths resolved)
    sitl: SitlIn  # the run's: tls_dir and signing_key_file set unless insecure
    out_dir: Path
    bridge_file: Path
    mission_file: Path
    agent_files: dict[int, Path]
    bridge_endpoint: str
    recorder_endpoint: str
    netns: NetnsLayout | None = None  # set: companions run in these namespaces

    @property
    def secure(self) -> bool:
        return bool(self.sitl.tls_dir and self.sitl.signing_key_file)

    def security_line(self) -> str:
        """What the run's links are, in one line (the harness prints it before anything starts)."""
        zenoh = f"Zenoh mTLS + ACL (team CA in {self.sitl.tls_dir})" if self.sitl.tls_dir else "Zenoh plain TCP"
        mav = "MAVLink 2 signed" if self.sitl.signing_key_file else "MAVLink unsigned"
        return f"security: {zenoh}; {mav}" + ("" if self.secure else "  [INSECURE: debugging only]")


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
    """A small TOML writer for our config shapes (scalars, arrays, tables, arrays of tables); None is left out."""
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


def dump_model(model: Any) -> str:
    """A config model as the TOML its own loader reads back (None fields are the defaults: left out)."""
    return dump_toml(model.model_dump(mode="json", exclude_none=True))


def _field_radar(sitl: SitlIn, aid: int, host: str) -> dict[str, Any]:
    """The agent config's radar keys: its radar link on this agent's host (the many-hosts layout has no
    loopback between parts); with the field path it listens there for its emulated SAPIENT radar node."""
    f = sitl.field_radar
    radar = FieldRadarIn(listen=f"{host}:{sitl.radar_port_base + aid}", node_id=f"sitl-radar-{aid}",
                         lever_arm_frd_m=list(f.lever_arm_frd_m), mounting_rpy_rad=list(f.mounting_rpy_rad))
    if sitl.radar_path != "sapient":
        return {"radar": radar}
    return {"radar_source": "sapient", "radar": radar}


def load(scenario_path: str | Path) -> ScenarioIn:
    """The scenario, its [sitl] key and certificate paths resolved next to it and checked."""
    p = Path(scenario_path)
    sc = load_scenario(p)
    sitl = sc.sitl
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
        missing = [n for n in TEAM_CERTS + [f"agent-{a.id}.pem" for a in sc.agents] if not (tls / n).is_file()]
        if missing:
            raise ScenarioFileError(f"{p}: sitl.tls_dir: {tls} lacks {missing} (trackjam certs --team N --out DIR)")
        sitl = sitl.model_copy(update={"tls_dir": str(tls)})
    return sc.model_copy(update={"sitl": sitl})


def _secure(sitl: SitlIn, out: Path, n_agents: int) -> SitlIn:
    """The run's own team CA + certificates and signing key where the scenario names none."""
    update: dict[str, str] = {}
    if not sitl.tls_dir:
        from companion.zenoh_security import generate_team_certs

        generate_team_certs(out / "certs", n_agents, days=2)
        update["tls_dir"] = str((out / "certs").resolve())
    if not sitl.signing_key_file:
        from companion.signing import write_signing_key

        update["signing_key_file"] = str(write_signing_key(out / "keys" / "mavlink.key").resolve())
    return sitl.model_copy(update=update)


def prepare(scenario_path: str | Path, out_dir: str | Path, realtime: bool = False,
            insecure: bool = False) -> RunPlan:
    """Write the run's files into `out_dir`; `insecure` (or `[sitl] insecure`): no generated keys."""
    sc = load(scenario_path)
    out = Path(out_dir)
    (out / "agents").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    sitl = sc.sitl.model_copy(update={"insecure": sc.sitl.insecure or insecure})
    if not sitl.insecure:
        sitl = _secure(sitl, out, len(sc.agents))
    zb = sitl.zenoh_port_base
    layout = NetnsLayout.for_run(str(out.resolve()), sitl.netns_subnet, [a.id for a in sc.agents]) if sitl.netns else None
    host = layout.host_ip if layout is not None else "127.0.0.1"

    def agent_host(aid: int) -> str:
        return layout.agent_ip(aid) if layout is not None else "127.0.0.1"

    proto = "tls" if sitl.tls_dir else "tcp"
    bridge_ep = f"{proto}/{host}:{zb}"
    recorder_ep = f"{proto}/{host}:{zb + 200}"
    warm_steps = int(round(sitl.warmup_s / sc.dt_s))
    safety = sc.safety
    if sc.agents[0].airborne and sc.agents[0].position_m[2] > 1.0:  # agents start in the air: "take off" there
        safety = safety.model_copy(update={"takeoff_altitude_m": float(sc.agents[0].position_m[2])})
    b = sc.bridge
    bridge = b.model_copy(update={
        "mavlink": b.mavlink.model_copy(update={"host": host, "api_port_base": sitl.mavlink_port_base,
                                                "gcs_port": sitl.gcs_port, "signing_key_file": sitl.signing_key_file}),
        "zenoh": b.zenoh.model_copy(update={"listen": [bridge_ep], "connect": [], "tls_dir": sitl.tls_dir or None}),
        "lockstep": b.lockstep.model_copy(update={
            "deadline_s": sitl.lockstep_deadline_s, "wait_for_companions": len(sc.agents), "wait_for_recorder": True,
            "start_timeout_s": 60.0, "max_speedup": sitl.max_speedup}),
    })
    agents = [a.model_copy(update={"mavlink_host": agent_host(a.id) if layout is not None else None})
              for a in sc.agents]
    flown = sc.model_copy(update={
        "start_s": warm_steps * sc.dt_s, "safety": safety, "bridge": bridge, "agents": agents, "sitl": sitl,
        "duration_steps": None if sc.duration_steps is None else warm_steps + sc.duration_steps})
    text = dump_model(flown)
    bridge_file = out / "scenario.toml"
    bridge_file.write_text(text, encoding="utf-8")
    load_scenario(bridge_file)  # what the processes will read: validated with the same model before any starts
    agent_files = {}
    for a in sc.agents:
        cfg = AgentConfigIn(
            agent_id=a.id, mission_file=str(bridge_file.resolve()),
            mavlink_url=f"udpin:{agent_host(a.id)}:{sitl.mavlink_port_base + a.id - 1}", flavour=a.flavour,
            system_id=a.sysid, clock="sim", lockstep=not realtime, log_dir=str((out / "logs").resolve()),
            per_solve_budget_s=sitl.per_solve_budget_s, seed=sc.seed, tracker=TrackerIn(enabled=sitl.tracker, solve_in_thread=sitl.tracker_solve_in_thread),
            record_p3=sitl.record_p3,
            signing_key_file=sitl.signing_key_file or None, insecure=sitl.insecure,
            zenoh=ZenohIn(listen=[f"{proto}/{agent_host(a.id)}:{zb + a.id}"], connect=[bridge_ep],
                          tls_dir=sitl.tls_dir or None),
            **_field_radar(sitl, a.id, agent_host(a.id)))
        f = out / "agents" / f"agent{a.id}.toml"
        f.write_text(dump_model(cfg), encoding="utf-8")
        agent_files[a.id] = f
    return RunPlan(sc, sitl, out, bridge_file, bridge_file, agent_files, bridge_ep, recorder_ep, layout)
