"""Zenoh with TLS, mutual authentication and access control (issue 7, "Security").

Certificates from `trackjam certs` (generated into the test's tmp dir, never committed). Real
sessions on loopback: agent-1 listens (tls), agent-2 and the console connect. Asserts: agent-2's
put under its own `agent/2/**` arrives, under `agent/1/**` it is dropped by agent-1's ACL; the
console's `cmd/1` query is answered, agent-2's is not; a session on plain TCP, and one with a
certificate from another CA, are refused (no link). Ordering makes the negative checks exact:
a denied message is sent before an allowed one on the same link, so when the allowed one has
arrived the denied one would have too.
"""
from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from companion.zenoh_io import open_session, session_config
from tests.integration.team import ROOT

ENDPOINT = "tls/127.0.0.1:20500"
M = "tlsacl"


def _until(pred, timeout: float = 10.0) -> bool:  # noqa: ANN001
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_mtls_and_acl_only_the_team_gets_in(tmp_path: Path) -> None:
    import zenoh

    certs, rogue_certs = tmp_path / "certs", tmp_path / "rogue"
    for d in (certs, rogue_certs):
        out = subprocess.run([sys.executable, "-m", "companion.cli.main", "certs", "--team", "2", "--out", str(d)],
                             capture_output=True, text=True, cwd=ROOT)
        assert out.returncode == 0, out.stderr
    assert (certs / "agent-1.key").stat().st_mode & 0o077 == 0  # private keys readable by the owner only
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(s):  # noqa: ANN001
        with lock:
            got.append((str(s.key_expr), s.payload.to_bytes()))

    sessions = []
    try:
        a1 = open_session([ENDPOINT], [], tls_dir=str(certs), tls_name="agent-1", mission=M)
        sessions.append(a1)
        a1.declare_subscriber(f"trackjam/{M}/**", on_sample)
        a1.declare_queryable(f"trackjam/{M}/cmd/1", lambda q: q.reply(str(q.key_expr), b"ack"))
        a2 = open_session([], [ENDPOINT], tls_dir=str(certs), tls_name="agent-2", mission=M)
        console = open_session([], [ENDPOINT], tls_dir=str(certs), tls_name="console", mission=M)
        plain = zenoh.open(session_config([], ["tcp/127.0.0.1:20500", ENDPOINT]))
        rogue = open_session([], [ENDPOINT], tls_dir=str(rogue_certs), tls_name="agent-2", mission=M)
        sessions += [a2, console, plain, rogue]
        assert _until(lambda: len(list(a1.info.peers_zid())) == 2)  # agent-2 and the console
        time.sleep(1.0)  # give the rogue sessions their connection attempts
        assert not list(plain.info.peers_zid()) and not list(rogue.info.peers_zid())
        for s, key, body in [(rogue, "agent/2/plan", b"rogue"), (plain, "agent/2/plan", b"plain"),
                             (a2, "agent/1/plan", b"spoof"), (a2, "sim/clock", b"fake-clock"),
                             (a2, "agent/2/plan", b"own")]:
            s.put(f"trackjam/{M}/{key}", body)
        assert _until(lambda: (f"trackjam/{M}/agent/2/plan", b"own") in got)
        console_replies = [r.ok.payload.to_bytes() for r in console.get(f"trackjam/{M}/cmd/1", timeout=3.0) if r.ok]
        agent_replies = [r.ok.payload.to_bytes() for r in a2.get(f"trackjam/{M}/cmd/1", timeout=3.0) if r.ok]
    finally:
        for s in reversed(sessions):
            s.close()
    with lock:
        bodies = [b for _, b in got]
    assert bodies == [b"own"], got
    assert console_replies == [b"ack"] and agent_replies == []
    print(f"\nFIGURE zenoh mTLS+ACL: 2 rogue sessions (plain TCP, foreign CA) -> 0 links; 5 puts -> 1 delivered "
          f"(own key), 4 refused; cmd query: console answered {len(console_replies)}, agent-2 answered "
          f"{len(agent_replies)}")


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_sitl_team_flies_over_mtls_acl_and_signed_mavlink(tmp_path: Path) -> None:
    """The whole lock-step mission with the field's security on: Zenoh mTLS + ACL and MAVLink signing."""
    import zenoh

    from companion import schema
    from companion.signing import write_signing_key
    from sim_bridge.fault_injection import fault_message
    from tests.integration.team import bridge_counts, running_team, scenario_text

    certs = tmp_path / "certs"
    from companion.zenoh_security import generate_team_certs

    generate_team_certs(certs, 2)
    key = write_signing_key(tmp_path / "team.key")
    text = scenario_text("secure", 2, 20600, 27600, sitl_extra=f'tls_dir = "{certs}"\nsigning_key_file = "{key}"')
    with running_team(tmp_path, text) as team:
        team.wait(lambda: len(team.status) == 2 and all(s.mode == "tracking" for s in team.status.values())
                  and team.step() >= 4, 150, "both tracking over TLS")
        rogue = zenoh.open(session_config([], ["tcp/127.0.0.1:20600", "tls/127.0.0.1:20600"]))
        try:
            fake = schema.SimClock(sender="bridge", time_pertaining=0.0, time_sent=0.0, step=10_000, sim_time_s=1e4,
                                   dt_s=1.0, mode="lockstep")
            rogue.put("trackjam/secure/sim/clock", schema.encode(fake))
            rogue.put("trackjam/secure/sim/fault/1", fault_message(1, heartbeat=False))
            rogue_links = len(list(rogue.info.peers_zid()))
        finally:
            rogue.close()
        step1 = team.step()
        team.wait(lambda: team.step() >= step1 + 4, 120, "4 more steps")
        assert all(s.mode == "tracking" for s in team.status.values())  # no fault got in
        team.stop_bridge()
        mav_rej, zen_rej = bridge_counts(team)
    assert rogue_links == 0 and step1 < 10_000
    assert not mav_rej and not zen_rej, (mav_rej, zen_rej)  # the team's own traffic passes every check
    print(f"\nFIGURE secure SITL: 2 agents tracked over Zenoh mTLS+ACL and signed MAVLink for {team.step()} steps; "
          f"rogue session links 0; bridge rejections {dict(mav_rej) or 0}/{dict(zen_rej) or 0}")


def test_acl_liveliness_only_own_token_and_commands_only_from_the_console(tmp_path: Path) -> None:
    """Issue 16.2 at the session level: tokens `alive/1` and `alive/9` from agent-2, `alive/9` from the console
    never reach agent-1's liveliness subscriber (agent-2's own `alive/2` does); a `cmd/all` query from agent-2
    or the bridge gets no reply, the console's does."""
    from companion.zenoh_security import generate_team_certs

    certs = tmp_path / "certs"
    generate_team_certs(certs, 2)
    seen: list[str] = []
    lock = threading.Lock()

    def on_alive(s):  # noqa: ANN001
        with lock:
            seen.append(str(s.key_expr).rsplit("/", 1)[1])

    ep = "tls/127.0.0.1:20510"
    sessions = []
    try:
        a1 = open_session([ep], [], tls_dir=str(certs), tls_name="agent-1", mission=M)
        sessions.append(a1)
        a1.liveliness().declare_subscriber(f"trackjam/{M}/alive/*", on_alive, history=True)
        a1.declare_queryable(f"trackjam/{M}/cmd/all", lambda q: q.reply(str(q.key_expr), b"ack"))
        a2, console, bridge = (open_session([], [ep], tls_dir=str(certs), tls_name=n, mission=M)
                               for n in ("agent-2", "console", "bridge"))
        sessions += [a2, console, bridge]
        assert _until(lambda: len(list(a1.info.peers_zid())) == 3)
        tokens = [console.liveliness().declare_token(f"trackjam/{M}/alive/9")]
        tokens += [a2.liveliness().declare_token(f"trackjam/{M}/alive/{i}") for i in (1, 9, 2)]
        assert _until(lambda: "2" in seen)
        replies = {name: [r.ok.payload.to_bytes() for r in s.get(f"trackjam/{M}/cmd/all", timeout=2.0) if r.ok]
                   for name, s in (("agent-2", a2), ("bridge", bridge), ("console", console))}
        with lock:
            got = list(seen)
        del tokens
    finally:
        for s in reversed(sessions):
            s.close()
    assert got == ["2"], got
    assert replies == {"agent-2": [], "bridge": [], "console": [b"ack"]}, replies
    print(f"\nFIGURE zenoh ACL: 4 tokens declared (alive/1, alive/9 by agent-2; alive/9 by the console; alive/2) -> "
          f"seen {got}; cmd/all replies {dict((k, len(v)) for k, v in replies.items())}")
