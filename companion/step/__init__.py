"""One agent's step as a sans-I/O state machine, and what drives it without a network.

- `machine.StepMachine`: the step protocol (ticks, radar, peers, liveliness, slots, solves,
  fallbacks, commands) → actions;
- `admission.PeerStore`: which peers' messages are usable (replay, staleness, spoofing,
  step window, conflicts, plausibility);
- `events`: the machine's typed inputs and actions;
- `wire`: publications as Zenoh key + payload, payloads back as inputs;
- `team.InMemoryTeam`: N machines over an in-memory transport (the experiment runner, tests).
"""
