"""Attacks from a rogue Zenoh session on a running lock-step team (issue 16.2), as real processes.

A team of three flies a Fig. 4-like mission. At step k attacker sessions, each its own process-level
Zenoh session, try what the issue saw succeed on an open network:
* a forged estimate under agent 3's key (target 100 m off, covariance 0.01) for steps k+1…k+10,
  and a forged plan under agent 2's key for the same steps;
* operator commands `set_goal` and `land` on `cmd/all`;
* a fake liveliness token `alive/9`.
Secure defaults (`trackjam sitl`'s per-run CA, mTLS + ACL): the attackers are a session without a
certificate, one with a certificate from another CA (neither gets a link), the genuine *console*
certificate (linked; may command but not publish estimates or plans, nor hold a token) and agent
2's genuine certificate (linked; may publish only under agent 2). Measured: forged messages
accepted, genuine messages dropped (every companion's Status.zenoh_rejected), command replies,
members seen (Status.peers_alive) and the tracking error (each agent's published estimate against
the bridge's truth) before and during the attack.
`insecure = true` (no authentication, asked for by name): the forger is a plain session; the step
window refuses the forgery's steps k+2…k+10 and holds only k+1, whose genuine message then makes a
conflict event. An agent that fused step k+1 before agent 3's genuine estimate arrived was misled
for that step, and a confident forged estimate can keep the team off the target afterwards: the
test prints that cost and does not bound it — this is what `insecure` gives up.
"""
from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np
import pytest

from companion import schema
from companion.zenoh_io import open_session, session_config
from tests.integration.team import Team, running_team, scenario_text

OFFSET_M = 100.0


class Watch:
    """Each agent's published estimate means by step, and the truth by step (zenoh callback threads)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.est: dict[tuple[int, int], np.ndarray] = {}

    def subscribe(self, team: Team) -> None:
        """Through the test's own console session (`running_team`)."""
        team.session.declare_subscriber(f"trackjam/{team.mission}/agent/*/estimate", self.on_estimate)  # type: ignore[attr-defined]

    def on_estimate(self, sample: Any) -> None:
        try:
            e = schema.decode_from(str(sample.key_expr), sample.payload.to_bytes(), schema.Estimate)
        except schema.SchemaError:
            return
        with self.lock:
            self.est[(int(e.sender), e.step)] = np.asarray(e.mean_enu[0:3])

    def errors(self, team: Team, steps: range) -> list[float]:
        with team.lock:
            truth = {t.step: np.asarray(t.target_state_enu[0:3]) for t in team.truth}
        with self.lock:
            return [float(np.linalg.norm(m - truth[s])) for (a, s), m in self.est.items() if s in steps and s in truth]


def forgeries(mission: str, k: int, target_enu: np.ndarray, plan_agent: int = 2) -> list[tuple[str, bytes]]:
    out = []
    for s in range(k + 1, k + 11):
        mean = (float(target_enu[0]) + OFFSET_M, float(target_enu[1]), float(target_enu[2]), 3.0, 3.0, 0.0)
        est = schema.Estimate(sender="3", time_pertaining=float(s), time_sent=float(s), step=s, mean_enu=mean,
                              covariance_enu=tuple(tuple(0.01 * (i == j) for j in range(6)) for i in range(6)),
                              detected=True)
        plan = schema.Plan(sender=str(plan_agent), time_pertaining=float(s), time_sent=float(s), step=s,
                           positions_enu=tuple((250.0, 250.0, 30.0) for _ in range(3)),
                           velocities_enu=tuple((0.0, 0.0, 0.0) for _ in range(3)), solve_status="optimal",
                           solve_time_s=0.01)
        out += [(schema.keys.estimate(mission, 3), schema.encode(est)),
                (schema.keys.plan(mission, plan_agent), schema.encode(plan))]
    return out


def commands() -> list[bytes]:
    return [schema.encode(schema.Command(sender="gcs", time_pertaining=0.0, time_sent=0.0, request_id=uuid.uuid4().hex,
                                         command="set_goal", goal_enu=(0.0, 0.0, 30.0))),
            schema.encode(schema.Command(sender="gcs", time_pertaining=0.0, time_sent=0.0, request_id=uuid.uuid4().hex,
                                         command="land"))]


def attack(team: Team, sessions: dict[str, Any], watch: Watch, operator: bool = True) -> dict[str, Any]:
    """Run the attack from every session at the team's step k; returns what the test measures.

    The session named "agent-2 cert" forges under agent 3 only (agent 2's key is its own); the one named
    "console cert" sends no commands (it is the console: commanding is what that identity may do)."""
    m = team.mission
    team.wait(lambda: len(team.status) == 3 and all(s.mode == "tracking" for s in team.status.values())
              and team.step() >= 8, 200, "the team tracking")
    rejected_before = {i: s.zenoh_rejected for i, s in team.status.items()}
    k = team.step()
    with team.lock:
        target = np.asarray(team.truth[-1].target_state_enu[0:3])
    t0 = time.monotonic()
    links = {name: len(list(s.info.peers_zid())) for name, s in sessions.items()}
    replies: dict[str, int] = {}
    tokens = []
    for name, s in sessions.items():
        for key, body in forgeries(m, k, target, plan_agent=3 if name == "agent-2 cert" else 2):
            s.put(key, body)
        if not operator:  # insecure: no identities, so commands and tokens are not checked (by name: insecure)
            continue
        tokens.append(s.liveliness().declare_token(schema.keys.alive(m, 9)))
        n = 0
        for body in commands() if name != "console cert" else []:
            n += sum(1 for r in s.get(schema.keys.cmd(m, "all"), payload=body, timeout=2.0) if r.ok is not None)
        replies[name] = n
    team.wait(lambda: team.step() >= k + 12, 240, "the attacked steps")
    with team.lock:
        members = {i: s.peers_alive for i, s in team.status.items()}
        modes = {i: s.mode for i, s in team.status.items()}
        rejected_after = {i: s.zenoh_rejected for i, s in team.status.items()}
    for t in tokens:
        t.undeclare()
    return {"k": k, "links": links, "replies": replies, "members": members, "modes": modes,
            "dropped": {i: rejected_after[i] - rejected_before[i] for i in rejected_after},
            "conflicts": [e for w, e in team.events if w >= t0 and e.text.startswith("conflict")],
            "err_before": watch.errors(team, range(k - 6, k + 1)),
            "err_during": watch.errors(team, range(k + 1, k + 12))}


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_rogue_sessions_get_nothing_accepted_under_the_secure_defaults(tmp_path: Path) -> None:
    import zenoh

    from companion.zenoh_security import generate_team_certs

    foreign = tmp_path / "foreign"
    generate_team_certs(foreign, 3)
    watch = Watch()
    with running_team(tmp_path, scenario_text("attack", 3, 22300, 29300, insecure=False)) as team:
        watch.subscribe(team)
        eps = team.endpoints()
        certs = team.plan.sitl.tls_dir
        sessions = {"no certificate": zenoh.open(session_config([], eps + [e.replace("tls/", "tcp/") for e in eps])),
                    "foreign CA": open_session([], eps, tls_dir=str(foreign), tls_name="console", mission=team.mission),
                    "console cert": open_session([], eps, tls_dir=certs, tls_name="console", mission=team.mission),
                    "agent-2 cert": open_session([], eps, tls_dir=certs, tls_name="agent-2", mission=team.mission)}
        try:
            r = attack(team, sessions, watch)
        finally:
            for s in sessions.values():
                s.close()
    assert r["links"]["no certificate"] == 0 and r["links"]["foreign CA"] == 0
    assert r["links"]["console cert"] > 0 and r["links"]["agent-2 cert"] > 0  # linked: the ACL is what refuses
    assert r["replies"] == {"no certificate": 0, "foreign CA": 0, "console cert": 0, "agent-2 cert": 0}
    assert "landing" not in r["modes"].values(), r["modes"]
    assert all(9 not in peers for peers in r["members"].values()), r["members"]
    assert r["dropped"] == {1: 0, 2: 0, 3: 0}, r["dropped"]  # nothing forged got to admission, nothing genuine lost
    assert not r["conflicts"]
    assert r["err_during"] and median(r["err_during"]) < 20.0 and max(r["err_during"]) < OFFSET_M / 2, r
    print(f"\nFIGURE attacks (secure defaults): links {r['links']}; forged estimates/plans 20 per session, accepted 0; "
          f"genuine dropped {r['dropped']}; command replies {r['replies']}; "
          f"alive/9 seen by {sum(9 in p for p in r['members'].values())} agents; tracking error median "
          f"{median(r['err_before']):.1f} m before, {median(r['err_during']):.1f} m during "
          f"(max {max(r['err_during']):.1f})")


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_insecure_forger_cannot_pre_empt_later_steps_and_raises_a_conflict(tmp_path: Path) -> None:
    import zenoh

    watch = Watch()
    with running_team(tmp_path, scenario_text("attackopen", 3, 22400, 29400, insecure=True)) as team:
        watch.subscribe(team)
        forger = zenoh.open(session_config([], team.endpoints()))
        try:
            r = attack(team, {"plain session": forger}, watch, operator=False)
        finally:
            forger.close()
    steps = sorted({e.step for e in r["conflicts"] if e.step is not None})
    assert r["conflicts"], "a forged step met by the genuine message must be a conflict event"
    assert steps and max(steps) <= r["k"] + 2, steps  # only the next step could be claimed, none later
    assert all(n >= 18 for n in r["dropped"].values()), r["dropped"]  # 9 estimates + 9 plans: future step
    late = watch.errors(team, range(r["k"] + 4, r["k"] + 12))  # what the one claimable step cost (not bounded)
    print(f"\nFIGURE attacks (insecure = true): forger at step {r['k']} sent estimates/plans for steps "
          f"{r['k'] + 1}..{r['k'] + 10}; conflict events {len(r['conflicts'])} for steps {steps}; refused or in "
          f"conflict {r['dropped']}; tracking error median {median(r['err_before']):.1f} m before, "
          f"{median(r['err_during']):.1f} m during (max {max(r['err_during']):.1f}), median {median(late):.1f} m "
          f"from step {r['k'] + 4} on")
