"""The CLI's way to a running console: its HTTP API on loopback, with the token it wrote at start.

One process owns the GCS MAVLink link (and the console's picture of the team):
`gcs status` and `gcs emergency` ask the running console first and only listen
or command on their own when no console answers.
"""
from __future__ import annotations

import json
import urllib.error
import urllib.request
from typing import Any

from gcs.config import GcsConfig


class ConsoleRefused(RuntimeError):
    """The console answered but refused (bad token, bad request); the message is its reason."""


def base_url(config: GcsConfig) -> str:
    h = config.cfg.http
    host = "127.0.0.1" if h.host in ("0.0.0.0", "::") else h.host
    return f"http://{host}:{h.port}"


def token(config: GcsConfig) -> str | None:
    if config.cfg.token:
        return config.cfg.token
    try:
        return config.token_path.read_text(encoding="utf-8").strip() or None
    except OSError:
        return None


def call(config: GcsConfig, path: str, body: dict[str, Any] | None = None, timeout_s: float = 5.0) -> Any | None:
    """GET (or POST `body` as JSON) `path` on the running console: its JSON answer, or None when none runs."""
    headers = {"Accept": "application/json"}
    t = token(config)
    if t:
        headers["Authorization"] = f"Bearer {t}"
    data = None
    if body is not None:
        data = json.dumps(body).encode()
        headers["Content-Type"] = "application/json"
    req = urllib.request.Request(base_url(config) + path, data=data, headers=headers,
                                 method="POST" if body is not None else "GET")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as r:  # noqa: S310 (our own loopback console)
            return json.loads(r.read().decode())
    except urllib.error.HTTPError as exc:
        hint = f" (its token is not in {config.token_path}: use the config that console was started with)" \
            if exc.code == 401 else ""
        raise ConsoleRefused(f"console at {base_url(config)} refused: {exc.code} "
                             f"{exc.read().decode(errors='replace')[:300]}{hint}") from None
    except (urllib.error.URLError, ConnectionError, TimeoutError) as exc:
        reason = getattr(exc, "reason", exc)
        if isinstance(reason, ConnectionRefusedError) or isinstance(exc, ConnectionRefusedError):
            return None
        if isinstance(reason, TimeoutError) or isinstance(exc, TimeoutError):
            raise ConsoleRefused(f"console at {base_url(config)} did not answer in {timeout_s:.0f} s") from None
        return None
