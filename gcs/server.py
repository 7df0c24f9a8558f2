"""`trackjam gcs`: the web console — one static page fed over a WebSocket, commands over JSON POSTs. Thin.

Routes: ``/`` the page, ``/static/*`` its script and style, ``/ws`` the live
snapshot stream (pushed at `push_rate_hz`), ``/api/snapshot``, ``/api/command``
(team commands over Zenoh, re-sent until every live agent answered) and
``/api/emergency`` (land/return straight over MAVLink, to verified vehicles only:
the console owns the GCS MAVLink link, and `trackjam gcs emergency` comes here).
Every request must be addressed to the console's own host name (DNS rebinding)
and, if it has an Origin, come from the console's own origin (`gcs.websec`).
A token is made at start unless the config gives one or says ``no_token``; it is
printed with the page's address and written to the token file for the CLI.
Every route but the page and its static files needs it (``Authorization: Bearer``
or ``?token=``); POSTs must be JSON.
"""
from __future__ import annotations

import asyncio
import hmac
import json
import logging
import os
import secrets
import time
from collections import deque
from importlib import resources
from typing import Any

from aiohttp import WSMsgType, web

from gcs import commands, websec
from gcs.config import GcsConfig
from gcs.emergency import EmergencyError, EmergencyLinks
from gcs.feed import ZenohFeed, new_model
from gcs.model import TeamModel
from gcs.vehicles import VehicleSeen

log = logging.getLogger(__name__)
#: the review timeline keeps this many one-second snapshots (30 min)
HISTORY_LEN = 1800
HISTORY_METRIC_ROWS = 60
STATIC = resources.files("gcs") / "static"
STATIC_FILES = {"app.js": "application/javascript", "style.css": "text/css"}
#: the page loads nothing from elsewhere and cannot be framed (a command console must not be clickjacked)
PAGE_HEADERS = {"Content-Security-Policy": "default-src 'self'; connect-src 'self'; img-src 'self' data:; "
                                           "frame-ancestors 'none'",
                "X-Frame-Options": "DENY", "Cache-Control": "no-store"}


def write_token(path: os.PathLike[str] | str, token: str) -> None:
    """The token for the CLI, readable by the owner only."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")


class Console:
    def __init__(self, config: GcsConfig) -> None:
        self.config = config
        c = config.cfg
        self.model: TeamModel = new_model(config)
        self.feed = ZenohFeed(config, self.model)
        self.emergency = EmergencyLinks(list(c.emergency), config.signing_key)
        self.ids = commands.RequestIds()
        self.sockets: set[web.WebSocketResponse] = set()
        self.token: str | None = c.token or (None if c.no_token else secrets.token_urlsafe(24))
        self.hosts = websec.own_hosts(c.http.host, c.http.port, c.allowed_hosts)
        self.refused = 0
        #: one snapshot a second for the review timeline: (sequence number, console time, JSON text)
        self.history: deque[tuple[int, float, str]] = deque(maxlen=HISTORY_LEN)
        self._history_seq = 0

    # ------------------------------------------------------------------ auth
    def authorized(self, request: web.Request) -> bool:
        if self.token is None:
            return True
        given = request.query.get("token", "")
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            given = auth[7:]
        return hmac.compare_digest(given.encode(), self.token.encode())

    @web.middleware
    async def guard(self, request: web.Request, handler: Any) -> web.StreamResponse:
        """Host, Origin and token rules (`gcs.websec.refusal`) before any route."""
        h = request.headers
        why = websec.refusal(request.method, request.path, h.get("Host"), h.get("Origin"), h.get("Sec-Fetch-Site"),
                             self.hosts, self.authorized(request), self.token is not None)
        if why is not None:
            self.refused += 1
            log.warning("refused %s %s from %s: %s", request.method, request.path, request.remote, why[1])
            raise _refuse(*why)
        return await handler(request)

    def _check_post(self, request: web.Request) -> None:
        if request.content_type != "application/json":
            raise web.HTTPUnsupportedMediaType(text="JSON body expected")
        if self.model.replay:
            raise web.HTTPConflict(text="this console shows a replay: it sends no commands")

    def vehicles(self) -> dict[int, VehicleSeen | None]:
        return self.emergency.by_agent()

    # ------------------------------------------------------------------ routes
    async def index(self, request: web.Request) -> web.Response:
        return web.Response(text=(STATIC / "index.html").read_text(encoding="utf-8"), content_type="text/html",
                            headers=PAGE_HEADERS)

    async def static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in STATIC_FILES:
            raise web.HTTPNotFound()
        return web.Response(text=(STATIC / name).read_text(encoding="utf-8"), content_type=STATIC_FILES[name],
                            headers=PAGE_HEADERS)

    def snapshot(self, events_after: int = 0) -> dict[str, Any]:
        snap = self.model.snapshot(time.monotonic(), events_after, self.vehicles())
        snap["links"] = self.config.links() | {"token": self.token is not None}
        snap["foreign_vehicles"] = self.emergency.foreign()
        snap["web_refused"] = self.refused
        return snap

    async def api_snapshot(self, request: web.Request) -> web.Response:
        return web.json_response(self.snapshot())

    async def _record(self) -> None:
        """One snapshot a second into the review timeline (no events; the last minute of metrics)."""
        while True:
            snap = self.snapshot(events_after=1 << 62)
            snap["metrics"] = snap["metrics"][-HISTORY_METRIC_ROWS:]
            self._history_seq += 1
            self.history.append((self._history_seq, snap["now"], json.dumps(snap)))
            await asyncio.sleep(1.0)

    async def api_history(self, request: web.Request) -> web.Response:
        """The timeline's extent: first and last sequence numbers, and the mission step and time of each end."""
        if not self.history:
            return web.json_response({"first": None, "last": None, "n": 0})

        def end(item: tuple[int, float, str]) -> dict[str, Any]:
            snap = json.loads(item[2])
            c = snap.get("clock") or {}
            return {"seq": item[0], "age_s": time.monotonic() - item[1], "step": c.get("step")}

        return web.json_response({"first": end(self.history[0]), "last": end(self.history[-1]), "n": len(self.history)})

    async def api_history_at(self, request: web.Request) -> web.Response:
        try:
            seq = int(request.match_info["seq"])
        except ValueError:
            raise web.HTTPBadRequest(text="sequence number expected") from None
        if not self.history or not self.history[0][0] <= seq <= self.history[-1][0]:
            raise web.HTTPNotFound(text=f"no snapshot {seq} in the timeline")
        item = self.history[seq - self.history[0][0]]
        return web.Response(text=item[2], content_type="application/json",
                            headers={"X-Snapshot-Age": f"{time.monotonic() - item[1]:.3f}"})

    async def ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        self.sockets.add(ws)
        period = 1.0 / self.config.cfg.push_rate_hz
        last_seq = 0
        reader = asyncio.get_running_loop().create_task(self._drain(ws))
        try:
            while not ws.closed:
                snap = self.snapshot(last_seq)
                if snap["events"]:
                    last_seq = snap["events"][-1]["seq"]
                await ws.send_str(json.dumps(snap))
                await asyncio.sleep(period)
        except (ConnectionResetError, RuntimeError) as exc:
            log.debug("websocket closed: %s", exc)
        finally:
            reader.cancel()
            self.sockets.discard(ws)
        return ws

    async def _drain(self, ws: web.WebSocketResponse) -> None:
        async for msg in ws:  # the page sends nothing; read so close frames are seen
            if msg.type == WSMsgType.ERROR:
                break

    async def _body(self, request: web.Request) -> dict[str, Any]:
        self._check_post(request)
        try:
            body = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise web.HTTPBadRequest(text="body is not JSON") from None
        if not isinstance(body, dict):
            raise web.HTTPBadRequest(text="body must be a JSON object")
        return body

    @staticmethod
    def _target(body: dict[str, Any]) -> commands.Target:
        t = body.get("target", "all")
        if t == "all":
            return "all"
        try:
            aid = int(t)
        except (TypeError, ValueError):
            raise web.HTTPBadRequest(text=f"target must be 'all' or an agent id, not {t!r}") from None
        if not 1 <= aid <= 255:
            raise web.HTTPBadRequest(text=f"agent id {aid} is not in 1..255")
        return aid

    async def api_command(self, request: web.Request) -> web.Response:
        body = await self._body(request)
        target = self._target(body)
        try:
            cmd = commands.build(str(body.get("command", "")), self.ids(), time.time(), body.get("goal"),
                                 body.get("weights"))
        except commands.CommandError as exc:
            raise web.HTTPBadRequest(text=str(exc)) from None
        c = self.config.cfg
        expected = self.model.live_ids()
        query = commands.zenoh_query(self.feed.session)
        rnd = await asyncio.get_running_loop().run_in_executor(
            None, commands.send, query, c.mission, target, cmd, expected, c.command_attempts, c.command_timeout_s)
        text = rnd.text()
        now = time.monotonic()
        self.model.log(now, "console", "command", "info" if rnd.ok else "error", text)
        if cmd.command == "set_goal" and cmd.goal_enu is not None and any(r.accepted for r in rnd.replies.values()):
            self.model.on_goal_set(tuple(cmd.goal_enu), now)  # type: ignore[arg-type]
        return web.json_response(rnd.summary() | {"text": text})

    async def api_emergency(self, request: web.Request) -> web.Response:
        body = await self._body(request)
        target = self._target(body)
        action = str(body.get("action", ""))
        if body.get("mission", self.config.cfg.mission) != self.config.cfg.mission:
            raise web.HTTPConflict(text=f"this console flies mission {self.config.cfg.mission!r}, "
                                        f"not {body.get('mission')!r}: refused")
        try:
            timeout_s = float(body.get("timeout_s", 3.0))
        except (TypeError, ValueError):
            raise web.HTTPBadRequest(text="timeout_s must be a number") from None
        if not 0 < timeout_s <= 30:
            raise web.HTTPBadRequest(text="timeout_s must be in (0, 30]")
        verify = lambda aid, v: self.model.verify_vehicle(aid, v, time.monotonic())  # noqa: E731
        g = self.model.geometry
        position = lambda v: v.enu(g.origin)  # noqa: E731
        try:
            if target == "all":
                results = await self.emergency.command_all(action, verify, position, timeout_s=timeout_s)
            else:
                results = [await self.emergency.command(target, action, verify, position, timeout_s=timeout_s)]
        except EmergencyError as exc:
            raise web.HTTPBadRequest(text=str(exc)) from None
        now = time.monotonic()
        for r in results:
            if r.accepted:
                self.model.on_emergency(r.agent_id, action, now)
            self.model.log(now, "console", "command", "warning" if r.accepted else "error", f"emergency {r.text()}")
        ok = bool(results) and all(r.accepted for r in results)
        text = f"emergency {action}: " + "; ".join(r.text() for r in results)
        return web.json_response({"ok": ok, "text": text, "results": [r.to_json() for r in results]})

    # ------------------------------------------------------------------ life cycle
    def app(self) -> web.Application:
        app = web.Application(client_max_size=64 * 1024, middlewares=[self.guard])
        app.add_routes([web.get("/", self.index), web.get("/static/{name}", self.static),
                        web.get("/ws", self.ws), web.get("/api/snapshot", self.api_snapshot),
                        web.get("/api/history", self.api_history), web.get("/api/history/{seq}", self.api_history_at),
                        web.post("/api/command", self.api_command), web.post("/api/emergency", self.api_emergency)])
        return app

    async def serve(self, stop: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        self.feed.open(loop)
        await self.emergency.open()
        recorder = loop.create_task(self._record())
        runner = web.AppRunner(self.app())
        await runner.setup()
        h = self.config.cfg.http
        site = web.TCPSite(runner, h.host, h.port)
        try:
            await site.start()
            if self.token is not None and self.config.cfg.token is None:
                write_token(self.config.token_path, self.token)
            made = self.token is not None and self.config.cfg.token is None
            where = f"http://{h.bind}/" + (f"#token={self.token}" if made else "")
            log.warning("console at %s (mission %s%s)", where, self.config.cfg.mission,
                        f"; token in {self.config.token_path}" if made else "")
            await stop.wait()
        finally:
            if self.token is not None and self.config.cfg.token is None:
                self.config.token_path.unlink(missing_ok=True)
            recorder.cancel()
            for ws in list(self.sockets):
                await ws.close()
            await runner.cleanup()
            self.emergency.close()
            self.feed.close()


def _refuse(status: int, text: str) -> web.HTTPException:
    cls = {401: web.HTTPUnauthorized, 403: web.HTTPForbidden, 421: web.HTTPMisdirectedRequest}[status]
    return cls(text=text)
