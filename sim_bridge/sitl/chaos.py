"""Chaos actions for `trackjam sitl --chaos SPEC`: faults a user can inject into a SITL run.

SPEC is one or more actions separated by ';', each ``name:key=value,...``:

Steps count from the end of the warm-up (mission step 0 is the paper's t = 0), as the progress
lines and the report count them; `chaos.jsonl` also gives the bridge clock's step (`clock_step`).

* ``kill:agent=2,at=10,restart=5`` — SIGKILL companion 2's process group at mission step 10 and
  start it again 5 steps later (``restart`` omitted: it stays dead). The run
  goes on: a killed companion is not a failed run.
* ``heartbeat:agent=1,at=8,for=4`` — the bridge silences vehicle 1's HEARTBEAT for 4 steps.
* ``deny:agent=1,at=8,for=4`` — vehicle 1 denies every command for 4 steps.

The plan is pure (step in, actions out); the harness does the signalling and publishing.
"""
from __future__ import annotations

from dataclasses import dataclass, field


class ChaosSpecError(ValueError):
    """A --chaos spec that does not parse; the message names the bad part."""


@dataclass(frozen=True)
class ChaosAction:
    name: str  # kill | heartbeat | deny
    agent: int
    at_step: int
    restart_after: int | None = None  # kill: steps until the restart
    duration: int | None = None  # heartbeat / deny: steps the fault lasts


@dataclass(frozen=True)
class Due:
    """What the harness must do now: kill/start a companion, or set a vehicle's faults."""

    kind: str  # "kill" | "start" | "fault"
    agent: int
    heartbeat: bool = True
    deny_commands: bool = False


_KEYS = {"kill": {"agent", "at", "restart"}, "heartbeat": {"agent", "at", "for"}, "deny": {"agent", "at", "for"}}


def parse_chaos(spec: str) -> list[ChaosAction]:
    actions = []
    for part in filter(None, (p.strip() for p in spec.split(";"))):
        name, _, args = part.partition(":")
        if name not in _KEYS:
            raise ChaosSpecError(f"chaos action {name!r}: expected one of {sorted(_KEYS)}")
        kv: dict[str, int] = {}
        for item in filter(None, args.split(",")):
            k, eq, v = item.partition("=")
            if not eq or k not in _KEYS[name]:
                raise ChaosSpecError(f"chaos {name}: bad argument {item!r} (keys: {sorted(_KEYS[name])})")
            try:
                kv[k] = int(v)
            except ValueError:
                raise ChaosSpecError(f"chaos {name}: {k}={v!r} is not an integer") from None
            if kv[k] < (1 if k in ("agent", "for") else 0):
                raise ChaosSpecError(f"chaos {name}: {k}={v} out of range")
        if "agent" not in kv or "at" not in kv:
            raise ChaosSpecError(f"chaos {name}: needs agent= and at=")
        actions.append(ChaosAction(name, kv["agent"], kv["at"], kv.get("restart"),
                                   kv.get("for", 1) if name != "kill" else None))
    return actions


@dataclass
class ChaosPlan:
    """Turns the mission clock into due actions, each exactly once."""

    actions: list[ChaosAction]
    _fired: set[tuple[int, str]] = field(default_factory=set)

    def killed(self) -> set[int]:
        """Agents the plan has killed and not restarted (yet)."""
        out = set()
        for i, a in enumerate(self.actions):
            if a.name == "kill" and (i, "kill") in self._fired and (i, "start") not in self._fired:
                out.add(a.agent)
        return out

    def due(self, step: int) -> list[Due]:
        out: list[Due] = []
        for i, a in enumerate(self.actions):
            if a.name == "kill":
                if step >= a.at_step and (i, "kill") not in self._fired:
                    self._fired.add((i, "kill"))
                    out.append(Due("kill", a.agent))
                if a.restart_after is not None and step >= a.at_step + a.restart_after \
                        and (i, "kill") in self._fired and (i, "start") not in self._fired:
                    self._fired.add((i, "start"))
                    out.append(Due("start", a.agent))
                continue
            hb, deny = a.name != "heartbeat", a.name == "deny"
            if step >= a.at_step and (i, "on") not in self._fired:
                self._fired.add((i, "on"))
                out.append(Due("fault", a.agent, heartbeat=hb, deny_commands=deny))
            if step >= a.at_step + (a.duration or 1) and (i, "off") not in self._fired:
                self._fired.add((i, "off"))
                out.append(Due("fault", a.agent))
        return out
