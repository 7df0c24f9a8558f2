"""The console's web surface rules: Host (DNS rebinding), Origin (cross-site requests), token. Pure.

A page on another site can make the operator's browser talk to the console:
with DNS rebinding its own name resolves to 127.0.0.1, so the request carries a
foreign ``Host``; a plain cross-site form or fetch carries a foreign ``Origin``.
The console answers only requests addressed to one of its own host names, and
takes state-changing requests and WebSockets only from its own origin. Browsers
always send ``Origin`` on those; a request without one (a CLI) must carry the
token, which the console requires by default.
"""
from __future__ import annotations

import ipaddress

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")


def own_hosts(bind_host: str, port: int, extra: list[str] | tuple[str, ...] = ()) -> frozenset[str]:
    """Host header values (host:port) the console answers: its bind address, loopback names when bound there."""
    hosts = {f"{bind_host}:{port}"} | {h.lower() for h in extra}
    try:
        ip = ipaddress.ip_address(bind_host)
        loop, wildcard = ip.is_loopback, ip.is_unspecified
    except ValueError:
        loop, wildcard = bind_host == "localhost", False
    if loop or wildcard:
        hosts |= {f"{h}:{port}" for h in LOOPBACK_NAMES}
    if wildcard:
        hosts.discard(f"{bind_host}:{port}")
    return frozenset(h.lower() for h in hosts)


def refusal(method: str, path: str, host: str | None, origin: str | None, sec_fetch_site: str | None,
            hosts: frozenset[str], authorized: bool, token_required: bool) -> tuple[int, str] | None:
    """(HTTP status, reason) to refuse the request with, or None to serve it.

    `authorized`: it carries the right token; `token_required`: the console runs with one.
    """
    if host is None or host.lower() not in hosts:
        return 421, f"Host {host!r} is not this console's address (DNS rebinding refused)"
    if path.startswith("/static/") or (path == "/" and method == "GET"):
        return None  # the page itself carries no data; everything it shows comes over /ws and /api
    state_changing = method not in ("GET", "HEAD", "OPTIONS") or path == "/ws"
    if origin is not None and origin != "null":
        if origin.split("://", 1)[-1].lower() not in hosts:
            return 403, f"Origin {origin!r} is not this console's: cross-origin request refused"
    elif state_changing and (origin == "null" or not authorized):
        return 403, "no Origin and no token: refused"
    if sec_fetch_site is not None and sec_fetch_site not in ("same-origin", "none") and state_changing:
        return 403, f"Sec-Fetch-Site {sec_fetch_site}: cross-site request refused"
    if token_required and not authorized:
        return 401, "token required"
    return None
