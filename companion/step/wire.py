"""The step machine's publications as Zenoh keys and payloads, and received payloads as its inputs.

The companion service and the wire-mode in-memory transport both go through these two
functions, so a test over the in-memory transport exercises the service's encode/decode.
"""
from __future__ import annotations

from companion import schema
from companion.step.events import Publish

#: payload kinds a step machine takes as `Received`
STEP_MESSAGES = (schema.Estimate, schema.Plan, schema.SimRadar)


def publication(mission: str, agent_id: int, p: Publish) -> tuple[str, bytes]:
    """(key, payload) of agent `agent_id`'s publication `p` (docs/architecture.md "Wire contract")."""
    key = {"estimate": schema.keys.estimate, "plan": schema.keys.plan, "event": schema.keys.event}[p.topic]
    return key(mission, agent_id), schema.encode(p.msg)


def decode_sample(key: str, data: bytes) -> schema._Message:
    """Decode and validate one sample against its key; raises `schema.SchemaError` (drop and count it)."""
    return schema.decode_from(key, data)
