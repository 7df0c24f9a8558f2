"""The console's web server on a real loopback socket: token, same-origin JSON POSTs, bad input, live push.

A real Zenoh peer publishes one agent's status and answers `cmd/all`; the console
connects to it, as it connects to every companion.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import Iterator
from pathlib import Path

import aiohttp

from companion import schema
from gcs import config as gcs_config
from gcs.server import Console

HTTP, ZPORT = 18540, 18300
TOKEN = "s3cret-token-for-tests"
M = "srvtest"


def _status(t: float) -> bytes:
    return schema.encode(schema.Status(sender="4", time_pertaining=t, time_sent=t, mode="tracking", armed=True,
                                       autopilot_link_ok=True, position_enu=(1.0, 2.0, 3.0)))


@contextlib.contextmanager
def _agent_and_console(cfg: gcs_config.GcsConfig, zport: int) -> Iterator[None]:
    """A Zenoh peer on `zport` publishing agent 4's 2 Hz status, and the console of `cfg` serving in a thread."""
    import threading

    from companion.zenoh_io import open_session

    peer = open_session([f"tcp/127.0.0.1:{zport}"], [])
    pub = peer.declare_publisher(schema.keys.status(M, 4))
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    server = threading.Thread(target=lambda: loop.run_until_complete(Console(cfg).serve(stop)), daemon=True)
    server.start()
    stop_pub = threading.Event()

    def publish() -> None:
        while not stop_pub.wait(0.5):
            pub.put(_status(time.time()))

    pt = threading.Thread(target=publish, daemon=True)
    pt.start()
    try:
        yield
    finally:
        stop_pub.set()
        pt.join()
        loop.call_soon_threadsafe(stop.set)
        server.join(10)
        pub.undeclare()
        peer.close()


def test_console_http_api_auth_validation_and_commands(tmp_path: Path) -> None:
    from companion.zenoh_io import open_session

    cfg = gcs_config.parse({"mission": M, "zenoh": {"connect": [f"tcp/127.0.0.1:{ZPORT}"]},
                            "http": {"bind": f"127.0.0.1:{HTTP}"}, "token": TOKEN, "command_timeout_s": 1.0,
                            "command_attempts": 2}, tmp_path / "gcs.toml")
    peer = open_session([f"tcp/127.0.0.1:{ZPORT}"], [])
    token = peer.liveliness().declare_token(schema.keys.alive(M, 4))
    pub = peer.declare_publisher(schema.keys.status(M, 4))
    answered: list[str] = []

    def on_query(q) -> None:  # agent 4 acks, as a companion does
        cmd = schema.decode(q.payload.to_bytes(), schema.Command)
        answered.append(cmd.request_id)
        q.reply(str(q.key_expr), schema.encode(schema.CommandReply(
            sender="4", time_pertaining=0, time_sent=0, request_id=cmd.request_id, command=cmd.command,
            accepted=cmd.command != "engage", reason="ok" if cmd.command != "engage" else "autopilot link lost")))

    qable = peer.declare_queryable(schema.keys.cmd(M, "all"), on_query)

    async def main() -> None:
        stop = asyncio.Event()
        console = Console(cfg)
        server = asyncio.get_running_loop().create_task(console.serve(stop))
        base = f"http://127.0.0.1:{HTTP}"
        auth = {"Authorization": f"Bearer {TOKEN}"}
        try:
            async with aiohttp.ClientSession() as http:
                for _ in range(100):  # the server task binds its socket
                    try:
                        async with http.get(base + "/") as r:
                            assert r.status == 200 and "Land all" in await r.text()
                            assert "default-src 'self'" in r.headers["Content-Security-Policy"]
                            break
                    except aiohttp.ClientConnectorError:
                        await asyncio.sleep(0.05)
                async with http.get(base + "/static/app.js") as r:
                    assert r.status == 200
                async with http.get(base + "/static/../config.py") as r:
                    assert r.status in (401, 404)  # normalised to /config.py: not a route, and no token
                async with http.get(base + "/api/snapshot") as r:
                    assert r.status == 401
                async with http.get(base + "/api/snapshot", headers={"Authorization": "Bearer wrong"}) as r:
                    assert r.status == 401
                # the live feed: the status published by the peer reaches the WebSocket push
                async with http.ws_connect(base + f"/ws?token={TOKEN}") as ws:
                    deadline = time.monotonic() + 10
                    seen = None
                    while time.monotonic() < deadline and seen is None:
                        pub.put(_status(time.time()))
                        snap = json.loads((await ws.receive(timeout=5)).data)
                        cards = {a["id"]: a for a in snap["agents"]}
                        if 4 in cards and cards[4]["state"] == "ok":
                            seen = cards[4]
                    assert seen is not None and seen["position"] == [1.0, 2.0, 3.0] and seen["alive"] is True
                    assert snap["links"] == {"zenoh_encrypted": False, "mavlink_signed": False, "token": True,
                                             "http_bind": f"127.0.0.1:{HTTP}"}
                    assert snap["run"]["state"] == "live"
                post = base + "/api/command"
                async with http.post(post, data="command=land", headers=auth) as r:
                    assert r.status == 415
                async with http.post(post, json={"command": "land"}, headers=auth | {"Origin": "http://evil.example"}) as r:
                    assert r.status == 403
                async with http.post(post, json={"command": "land"}) as r:  # no token, no Origin
                    assert r.status == 403
                async with http.post(post, json={"command": "land"}, headers={"Origin": base}) as r:
                    assert r.status == 401
                # DNS rebinding: the attacker's name resolves to us, the Host header gives it away
                async with http.get(base + "/", headers={"Host": f"rebind.attacker.test:{HTTP}"}) as r:
                    assert r.status == 421
                async with http.post(post, json={"command": "land"},
                                     headers=auth | {"Host": f"rebind.attacker.test:{HTTP}",
                                                     "Origin": f"http://rebind.attacker.test:{HTTP}"}) as r:
                    assert r.status == 421
                async with http.get(base + "/api/snapshot", headers=auth | {"Origin": "http://evil.example"}) as r:
                    assert r.status == 403
                try:  # a foreign page's WebSocket
                    async with http.ws_connect(base + f"/ws?token={TOKEN}", origin="http://evil.example"):
                        raise AssertionError("cross-origin WebSocket accepted")
                except aiohttp.WSServerHandshakeError as exc:
                    assert exc.status == 403
                async with http.post(post, json={"command": "explode"}, headers=auth) as r:
                    assert r.status == 400 and "unknown command" in await r.text()
                async with http.post(post, json={"command": "land", "target": 999}, headers=auth) as r:
                    assert r.status == 400
                async with http.post(post, json={"command": "set_goal", "goal": [1, "x", 3]}, headers=auth) as r:
                    assert r.status == 400
                async with http.post(post, json={"command": "land", "target": "all"},
                                     headers=auth | {"Origin": base}) as r:
                    body = await r.json()
                    assert r.status == 200 and body["ok"] and body["text"] == "land all: 1/1 accepted", body
                async with http.post(post, json={"command": "engage"}, headers=auth) as r:
                    body = await r.json()
                    assert not body["ok"] and "agent 4 refused: autopilot link lost" in body["text"]
                async with http.post(base + "/api/emergency", json={"action": "land", "target": 1}, headers=auth) as r:
                    assert r.status == 400 and "no emergency link" in await r.text()
                async with http.get(base + "/api/snapshot", headers=auth) as r:
                    texts = [e["text"] for e in (await r.json())["events"]]
                    assert "land all: 1/1 accepted" in texts
        finally:
            stop.set()
            await server

    try:
        asyncio.run(main())
    finally:
        qable.undeclare()
        pub.undeclare()
        token.undeclare()
        peer.close()
    assert len(answered) == 2 and len(set(answered)) == 2  # one query each: every live agent answered at once


def test_the_page_uses_the_token_from_its_address_and_shows_it(tmp_path: Path) -> None:
    """Real browser, token configured: the page takes the token from `#token=`, goes live and shows agent 4."""
    from playwright.sync_api import sync_playwright

    port, zport = HTTP + 1, ZPORT + 1
    cfg = gcs_config.parse({"mission": M, "zenoh": {"connect": [f"tcp/127.0.0.1:{zport}"]},
                            "http": {"bind": f"127.0.0.1:{port}"}, "token": TOKEN}, tmp_path / "gcs.toml")
    with _agent_and_console(cfg, zport):
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=[
                "--no-sandbox", "--disable-background-networking", "--disable-gpu", "--disable-component-update",
                "--no-first-run"])
            page = browser.new_page()
            for _ in range(50):  # the server thread binds its socket
                try:
                    page.goto(f"http://127.0.0.1:{port}/#token={TOKEN}")
                    break
                except Exception as exc:  # playwright's Error: connection refused until the server is up
                    if "ERR_CONNECTION_REFUSED" not in str(exc):
                        raise
                    time.sleep(0.1)
            page.wait_for_selector('.agent-card[data-agent="4"][data-state="ok"]', timeout=15_000)
            assert page.inner_text("#conn") == "live"
            assert page.inner_text("#link-token") == "token auth"
            # without the token the page gets no data (its WebSocket is refused; give it time to try)
            other = browser.new_page()
            other.goto(f"http://127.0.0.1:{port}/")
            other.wait_for_timeout(1500)
            assert other.locator(".agent-card").count() == 0 and other.inner_text("#conn") != "live"
            browser.close()


def test_a_console_makes_a_token_by_default_and_gcs_status_goes_through_it(tmp_path: Path) -> None:
    """No token configured: the console makes one (owner-only file), refuses without it; `gcs status` uses it."""
    import subprocess
    import sys

    port, zport = HTTP + 2, ZPORT + 2
    cfg_path = tmp_path / "gcs.toml"
    cfg_path.write_text(f'mission = "{M}"\nagents = [4, 5]\n[zenoh]\nconnect = ["tcp/127.0.0.1:{zport}"]\n'
                        f'[http]\nbind = "127.0.0.1:{port}"\n')
    cfg = gcs_config.load(cfg_path)
    root = Path(__file__).resolve().parents[2]

    def status() -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "companion.cli.main", "gcs", "status", "--config", str(cfg_path),
                               "--listen", "1"], capture_output=True, text=True, cwd=root, timeout=60)

    nothing = status()  # nobody up: no console, nothing on Zenoh
    assert nothing.returncode == 1 and "(no agent heard)" not in nothing.stdout, nothing.stdout + nothing.stderr
    assert "listened 1 s" in nothing.stdout and "nothing heard from the team yet" in nothing.stdout
    with _agent_and_console(cfg, zport):
        token_file = tmp_path / "gcs.token"
        for _ in range(100):  # the server thread binds and writes its token
            if token_file.exists():
                break
            time.sleep(0.05)
        assert token_file.stat().st_mode & 0o077 == 0
        token = token_file.read_text().strip()
        assert len(token) >= 24

        async def probe() -> tuple[int, int]:
            async with aiohttp.ClientSession() as http:
                async with http.get(f"http://127.0.0.1:{port}/api/snapshot") as r:
                    without = r.status
                async with http.get(f"http://127.0.0.1:{port}/api/snapshot",
                                    headers={"Authorization": f"Bearer {token}"}) as r:
                    with_token = r.status
            return without, with_token

        assert asyncio.run(probe()) == (401, 200)
        time.sleep(1.5)  # a few of agent 4's statuses reach the console
        st = status()
        assert st.returncode == 0, st.stdout + st.stderr
        assert f"from: console at http://127.0.0.1:{port}" in st.stdout
        rows = {line.split()[0]: line.split()[2] for line in st.stdout.splitlines() if line[:1].isdigit()}
        assert rows == {"4": "ok", "5": "unknown"}, st.stdout
    assert not (tmp_path / "gcs.token").exists()  # removed at exit


def test_a_replay_is_badged_offers_no_commands_and_the_timeline_scrubs_back(tmp_path: Path) -> None:
    """`gcs --replay`: REPLAY badge, no command buttons, POSTs refused; one snapshot a second to scrub back to."""
    from playwright.sync_api import sync_playwright

    port, zport = HTTP + 3, ZPORT + 3
    cfg = gcs_config.parse({"mission": M, "zenoh": {"connect": [f"tcp/127.0.0.1:{zport}"]},
                            "http": {"bind": f"127.0.0.1:{port}"}, "token": TOKEN, "replay": True}, tmp_path / "g.toml")
    base = f"http://127.0.0.1:{port}"
    auth = {"Authorization": f"Bearer {TOKEN}"}

    async def http_checks() -> None:
        async with aiohttp.ClientSession() as http:
            for _ in range(100):  # the server thread binds its socket
                try:
                    async with http.get(base + "/api/snapshot", headers=auth) as r:
                        assert (await r.json())["run"]["replay"] is True
                        break
                except aiohttp.ClientConnectorError:
                    await asyncio.sleep(0.05)
            for path, body in (("/api/command", {"command": "land"}), ("/api/emergency", {"action": "land", "target": 4})):
                async with http.post(base + path, json=body, headers=auth) as r:
                    assert r.status == 409 and "replay" in await r.text()
            await asyncio.sleep(2.5)  # two or three timeline snapshots
            async with http.get(base + "/api/history", headers=auth) as r:
                h = await r.json()
            assert h["n"] >= 2 and h["last"]["seq"] - h["first"]["seq"] == h["n"] - 1, h
            async with http.get(base + f"/api/history/{h['first']['seq']}", headers=auth) as r:
                old = await r.json()
                assert r.status == 200 and float(r.headers["X-Snapshot-Age"]) >= 1.0 and old["mission"] == M
            async with http.get(base + "/api/history/999999", headers=auth) as r:
                assert r.status == 404
            async with http.get(base + "/api/history") as r:
                assert r.status == 401

    with _agent_and_console(cfg, zport):
        asyncio.run(http_checks())
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=[
                "--no-sandbox", "--disable-background-networking", "--disable-gpu", "--disable-component-update",
                "--no-first-run"])
            page = browser.new_page(bypass_csp=True)
            page.goto(f"{base}/#token={TOKEN}")
            page.wait_for_selector('.agent-card[data-agent="4"]', timeout=15_000)
            assert page.is_visible("#replay-badge") and page.inner_text("#banner").startswith("REPLAY")
            assert not page.is_visible("#btn-land-all") and not page.is_visible(".agent-card button")
            # scrub back: the banner says REVIEW, Live returns
            page.wait_for_function("Number(document.querySelector('#timeline').max) - "
                                   "Number(document.querySelector('#timeline').min) >= 2", timeout=15_000)
            page.evaluate("() => { const s = document.querySelector('#timeline'); s.value = s.min; "
                          "s.dispatchEvent(new Event('input')); }")
            page.wait_for_selector('#banner[data-kind="review"]', timeout=5_000)
            assert "REVIEW of step" in page.inner_text("#banner")
            page.click("#go-live")
            page.wait_for_selector('#banner[data-kind="replay"]', timeout=5_000)
            browser.close()
