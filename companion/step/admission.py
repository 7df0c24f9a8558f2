"""Admission of peers' estimates and plans and of radar reports (pure; no I/O).

Schema validity is checked on decode (`companion.schema`); here the receiver decides
whether a valid message is usable now:
- spoofed sender: a message under our own id from another session;
- step window: a peer's estimate or plan counts only for the step in progress, `current - 1`
  (a peer a little behind) to `current + PEER_STEPS_AHEAD` (a peer whose tick came first). A
  message for a later step is refused, so a forger cannot pre-empt the genuine messages of
  future steps; radar reports keep the wider `plausibility.MAX_STEPS_AHEAD`;
- replay: the same content again for an agent and step is dropped (an older plan than
  the newest held is kept for its step, but the newest stays the one predicted from);
- conflict: a second, *different* message of one agent for one step is an
  equivocation. Neither is believed for that step (the agent is left out of the
  fusion and its plan predicted), and the conflict is reported as an event;
- plausibility (`companion.plausibility`): finite but absurd values.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from companion import plausibility, schema

#: how many steps back the store keeps estimates and plans
KEEP_STEPS = 3
#: how far ahead of our step a peer's estimate or plan may be: its tick for the next step may come before ours
#: (lock-step: the bridge's clock reaches the team one by one; field: clocks agree within the preflight's offset)
PEER_STEPS_AHEAD = 1


def _content(msg: schema.Estimate | schema.Plan) -> dict[str, Any]:
    """What a message says, without when it was sent (a re-send of the same data is a replay, not a conflict)."""
    return msg.model_dump(exclude={"time_sent"})


@dataclass(frozen=True)
class Verdict:
    """`accepted`; else `reason` (drop counter and log). `conflict`: an equivocation (also an event)."""

    accepted: bool
    reason: str = ""
    conflict: bool = False


ACCEPT = Verdict(True)


@dataclass
class PeerStore:
    """Peers' accepted estimates and plans by step, the newest plan of each, and the conflicted (step, agent)."""

    own_id: int
    bounds: plausibility.Bounds
    estimates: dict[int, dict[int, schema.Estimate]] = field(default_factory=dict)
    plans: dict[int, dict[int, schema.Plan]] = field(default_factory=dict)
    last_plan: dict[int, schema.Plan] = field(default_factory=dict)
    radar: dict[int, schema.SimRadar] = field(default_factory=dict)
    conflicted: set[tuple[str, int, int]] = field(default_factory=set)  # (kind, step, agent)

    def _window(self, what: str, step: int, current: int | None, ahead: int | None = None) -> str | None:
        if plausibility.step_window(step, current) is not None or \
                (ahead is not None and current is not None and step > current + ahead):
            return f"future step: {what} for step {step} at step {current}"
        if current is not None and step < current - 1:
            return f"stale step: {what} for step {step} at step {current}"
        return None

    def admit(self, msg: schema.Estimate | schema.Plan | schema.SimRadar, current: int | None) -> Verdict:
        """Check `msg` against the store for our current step (None before the first step) and keep it if usable."""
        if isinstance(msg, schema.SimRadar):
            if (why := self._window("radar", msg.step, current)) is not None:
                return Verdict(False, why)
            if current is not None and msg.step < current:
                return Verdict(False, f"stale step: radar {msg.step} at step {current}")
            self.radar[msg.step] = msg
            return ACCEPT
        sid = msg.sender_agent_id
        if sid is None:
            return Verdict(False, f"no sender id: {msg.kind} from {msg.sender}")
        if sid == self.own_id:
            return Verdict(False, f"spoofed sender: {msg.kind} under our own id {self.own_id} from another session")
        if (why := self._window(f"{msg.kind} of agent {sid}", msg.step, current, PEER_STEPS_AHEAD)) is not None:
            return Verdict(False, why)
        if isinstance(msg, schema.Estimate):
            return self._admit_one("estimate", self.estimates, msg, sid, plausibility.estimate_problem(msg, self.bounds))
        prev = self.last_plan.get(sid)
        # a plan older than the newest held is kept for its own step (the window already refuses stale replays)
        # but does not replace the newest: a plan claimed for the next step cannot make the genuine one dropped
        v = self._admit_one("plan", self.plans, msg, sid, plausibility.plan_problem(msg, self.bounds))
        if v.accepted and (prev is None or msg.step >= prev.step):
            self.last_plan[sid] = msg
        elif v.conflict and prev is not None and prev.step == msg.step:
            del self.last_plan[sid]  # an equivocating agent's plan is predicted from neither version
        return v

    def _admit_one(self, kind: str, store: dict[int, dict[int, Any]], msg: schema.Estimate | schema.Plan,
                   sid: int, problem: str | None) -> Verdict:
        if (kind, msg.step, sid) in self.conflicted:
            return Verdict(False, f"conflict: {kind} of agent {sid} for step {msg.step} already in conflict")
        if problem is not None:
            return Verdict(False, problem)
        held = store.get(msg.step, {}).get(sid)
        if held is not None:
            if _content(held) == _content(msg):
                return Verdict(False, f"replayed step: second {kind} of agent {sid} for step {msg.step}")
            self.conflicted.add((kind, msg.step, sid))
            del store[msg.step][sid]
            return Verdict(False, f"conflict: two different {kind}s of agent {sid} for step {msg.step}", conflict=True)
        store.setdefault(msg.step, {})[sid] = msg
        return ACCEPT

    def settled(self, kind: str, step: int, sid: int) -> bool:
        """Nothing more to wait for from `sid` at `step`: its message is here, or it was in conflict."""
        store = self.estimates if kind == "estimate" else self.plans
        return sid in store.get(step, {}) or (kind, step, sid) in self.conflicted

    def estimate(self, step: int, sid: int) -> schema.Estimate | None:
        return self.estimates.get(step, {}).get(sid)

    def plan(self, step: int, sid: int) -> schema.Plan | None:
        return self.plans.get(step, {}).get(sid)

    def forget_before(self, step: int) -> None:
        """Housekeeping after step `step`: estimates and plans older than KEEP_STEPS, radar before the step."""
        for d in (self.estimates, self.plans):
            for k in [k for k in d if k < step - KEEP_STEPS]:
                del d[k]
        for k in [k for k in self.radar if k <= step]:
            del self.radar[k]
        self.conflicted = {c for c in self.conflicted if c[1] >= step - KEEP_STEPS}
