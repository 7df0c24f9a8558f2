"""`trackjam sitl --console`: the operator console's config for one run, pointing at the run's endpoints.

The console has no Zenoh listen endpoint: it connects to the bridge and to every
companion directly. Its emergency links listen on the bridge's GCS port (every
vehicle sends its GCS link there, PX4 SITL convention) when the run has one.
"""
from __future__ import annotations

from pathlib import Path

from sim_bridge.sitl.plan import RunPlan, dump_toml


def write_console_config(plan: RunPlan, http_port: int | None = None) -> Path:
    """Write `gcs.toml` into the run directory and return its path."""
    zb = plan.sitl.zenoh_port_base
    ns = plan.netns  # the many-hosts layout: companions in namespaces, the console on the host side

    def agent_host(aid: int) -> str:
        return ns.agent_ip(aid) if ns is not None else "127.0.0.1"

    from gcs.config import ZenohIn as ConsoleZenohIn

    proto = plan.bridge_endpoint.split("/", 1)[0]
    zenoh: dict[str, object] = {
        "connect": [plan.bridge_endpoint] + [f"{proto}/{agent_host(a.id)}:{zb + a.id}" for a in plan.scenario.agents]}
    if plan.sitl.tls_dir and "tls_dir" in ConsoleZenohIn.model_fields:  # the console presents "console"
        zenoh["tls_dir"] = plan.sitl.tls_dir
    cfg: dict[str, object] = {
        "mission": plan.scenario.mission,
        "mission_file": str(plan.mission_file.resolve()),
        "zenoh": zenoh,
        "agents": [a.id for a in plan.scenario.agents],
        "http": {"bind": f"127.0.0.1:{http_port or plan.sitl.console_port}"},
    }
    if plan.sitl.signing_key_file:
        cfg["signing_key_file"] = plan.sitl.signing_key_file  # the emergency links sign as the team does
    if plan.sitl.gcs_port:
        gcs_host = ns.host_ip if ns is not None else "127.0.0.1"
        cfg["emergency"] = [{"agent_id": a.id, "url": f"udpin:{gcs_host}:{plan.sitl.gcs_port}"}
                            for a in plan.scenario.agents]
    path = plan.out_dir / "gcs.toml"
    path.write_text(dump_toml(cfg), encoding="utf-8")
    return path


def console_argv(python: list[str], config: Path) -> list[str]:
    return python + ["companion.cli.main", "--log-level", "INFO", "gcs", "--config", str(config)]
