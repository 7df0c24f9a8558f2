"""Zenoh session setup and the one adapter from zenoh's callback threads to asyncio (docs/architecture.md, "Code rules", Thin shells).

SITL default: peer mode, loopback endpoints given explicitly, multicast scouting off.
Imported by the bridge and the services; zenoh itself is imported lazily.
"""
from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Callable, Sequence
from typing import Any

log = logging.getLogger(__name__)


def session_config(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer") -> Any:
    """A zenoh.Config: `mode`, explicit listen/connect endpoints (e.g. "tcp/127.0.0.1:7447"), no scouting."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "true")
    # every sample carries its publisher's HLC timestamp: the preflight's clock-offset check reads them
    conf.insert_json5("timestamping/enabled", "true")
    return conf


def open_session(listen: Sequence[str] = (), connect: Sequence[str] = (), *, tls_dir: str | None = None,
                 tls_name: str = "", mission: str = "") -> Any:
    """A peer session; with `tls_dir` (the team's certificates, `trackjam certs`) TLS-only with mTLS and the
    team ACL presenting certificate `tls_name` (see `companion.zenoh_security`); endpoints must then be tls/..."""
    import zenoh

    conf = session_config(listen, connect)
    if tls_dir:
        from pathlib import Path

        from companion.zenoh_security import TlsIdentity, secure_config

        secure_config(conf, TlsIdentity(Path(tls_dir), tls_name), mission)
    return zenoh.open(conf)


def close_session(session: Any, handles: list[Any]) -> None:
    """Undeclare every subscriber/queryable/token in `handles` (emptied), then close `session` if any."""
    for h in handles:
        try:
            h.undeclare()
        except Exception as exc:  # zenoh raises its own error types on undeclare after close
            log.debug("undeclare: %s", exc)
    handles.clear()
    if session is not None:
        session.close()


def to_loop(loop: asyncio.AbstractEventLoop, handler: Callable[[str, bytes, bool], None]) -> Callable[[Any], None]:
    """A zenoh sample callback that copies (key, payload bytes, is_put) and runs `handler` on `loop`.

    The callback runs on a zenoh thread; nothing but the copy happens there.
    """
    import zenoh

    def callback(sample: Any) -> None:
        try:
            key = str(sample.key_expr)
            data = sample.payload.to_bytes()
            is_put = sample.kind == zenoh.SampleKind.PUT
            loop.call_soon_threadsafe(handler, key, data, is_put)
        except RuntimeError:  # loop already closed during shutdown
            log.debug("sample dropped after loop shutdown")

    return callback


def query(session: Any, key: str, payload: bytes, timeout_s: float = 3.0) -> list[bytes]:
    """Send one query to every matching queryable and collect all replies' payloads.

    Target ALL and consolidation NONE: every companion answers `cmd/all` on the same
    key, and zenoh's default consolidation would keep only one of those replies.
    """
    import zenoh

    replies = session.get(key, payload=payload, timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
    return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
