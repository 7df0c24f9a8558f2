"""Hostile inputs for the running services: Zenoh payloads of every schema type and MAVLink frames.

Every case is built to be invalid for its receiver, so each must be counted exactly once.
Seeded: the same generator gives the same cases.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as M

from companion import schema


@dataclass(frozen=True)
class Case:
    key: str
    payload: bytes
    receiver: str  # "companion" or "bridge"
    label: str


def _base(sender: str = "2", t: float = 1.0) -> dict[str, Any]:
    return {"sender": sender, "time_pertaining": t, "time_sent": t}


def valid_estimate(sender: str, step: int) -> schema.Estimate:
    cov = np.diag([2.0, 2, 2, 0.8, 0.8, 0.8])
    return schema.Estimate(**_base(sender), step=step, mean_enu=(95.0, 95.0, 30.0, 3.0, 3.0, 0.0),
                           covariance_enu=tuple(map(tuple, cov)), detected=False)


def valid_plan(sender: str, step: int, rows: int = 3) -> schema.Plan:
    return schema.Plan(**_base(sender), step=step, positions_enu=tuple((80.0, 70.0 + i, 30.0) for i in range(rows)),
                       velocities_enu=tuple((0.0, 1.0, 0.0) for _ in range(rows)), solve_status="optimal",
                       solve_time_s=0.1)


def _valid_of_each(step: int) -> list[tuple[str, str, schema._Message]]:
    """(key topic, receiver, message) for every payload type a running service reads."""
    return [
        ("agent/2/estimate", "companion", valid_estimate("2", step)),
        ("agent/2/plan", "companion", valid_plan("2", step)),
        ("sim/clock", "companion", schema.SimClock(**_base("bridge"), step=step, sim_time_s=float(step), dt_s=1.0,
                                                   mode="lockstep")),
        ("sim/tick", "companion", schema.SimTick(**_base("bridge"), step=step, substep=1, sim_time_s=step + 0.1)),
        ("sim/radar/1", "companion", schema.SimRadar(**_base("bridge"), agent_id=1, step=step, detected=True,
                                                     measurement=(10.0, 0.1, 1.5))),
        ("sim/step_done/1", "bridge", schema.StepDone(**_base("1"), step=step, duration_s=0.1)),
        ("sim/step_done/1", "bridge", schema.StepDone(**_base("1"), step=step, substep=3, setpoints_sent=7)),
        ("sim/fault/1", "bridge", schema.SimFault(**_base("harness"), agent_id=1, heartbeat=False)),
    ]


def _numeric_paths(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return []
    if isinstance(obj, (int, float)):
        return [path]
    items = obj.items() if isinstance(obj, dict) else enumerate(obj)
    return [p for k, v in items if k != "version" for p in _numeric_paths(v, path + (k,))]


def _set(obj: Any, path: tuple[Any, ...], value: Any) -> Any:
    obj = json.loads(json.dumps(obj))
    cur = obj
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = value
    return obj


def zenoh_cases(mission: str, rng: np.random.Generator, step: int, per_kind: int = 3) -> list[Case]:
    """Random bytes, truncated, wrong types, NaN/inf, huge arrays, old versions and spoofed senders."""
    pre = f"trackjam/{mission}/"
    cases: list[Case] = []
    for topic, receiver, msg in _valid_of_each(step):
        key = pre + topic
        obj = json.loads(schema.encode(msg))
        text = schema.encode(msg)
        for i in range(per_kind):
            cases.append(Case(key, rng.bytes(int(rng.integers(0, 300))), receiver, "random bytes"))
            cut = int(rng.integers(1, len(text) - 1))
            cases.append(Case(key, text[:cut], receiver, "truncated"))
            field = [k for k in obj if k != "version"][int(rng.integers(0, len(obj) - 1))]
            wrong = ["x!", [1, 2], {"a": 1}][i % 3]
            cases.append(Case(key, json.dumps(_set(obj, (field,), wrong)).encode(), receiver, "wrong type"))
            paths = _numeric_paths(obj)
            bad = [math.nan, math.inf, -math.inf][i % 3]
            path = paths[int(rng.integers(0, len(paths)))]
            cases.append(Case(key, json.dumps(_set(obj, path, bad)).encode(), receiver, "NaN/inf"))
            overflow = json.dumps(_set(obj, path, "__BIG__")).replace('"__BIG__"', "1e999")  # parses as inf
            cases.append(Case(key, overflow.encode(), receiver, "NaN/inf"))
        for version in (0, 2, "1"):
            cases.append(Case(key, json.dumps(obj | {"version": version}).encode(), receiver, "old schema version"))
        cases.append(Case(key, json.dumps(obj | {"extra_field": 1}).encode(), receiver, "unknown field"))
    # huge arrays
    plan = json.loads(schema.encode(valid_plan("2", step)))
    cases.append(Case(pre + "agent/2/plan", json.dumps(plan | {"positions_enu": [[1.0, 2.0, 3.0]] * 101,
                                                                "velocities_enu": [[0.0, 0.0, 0.0]] * 101}).encode(),
                      "companion", "huge array"))
    cases.append(Case(pre + "agent/2/plan", json.dumps(plan | {"positions_enu": [[1.0, 2.0, 3.0]] * 60_000}).encode(),
                      "companion", "huge array"))
    est = json.loads(schema.encode(valid_estimate("2", step)))
    cases.append(Case(pre + "agent/2/estimate", json.dumps(est | {"mean_enu": [1.0] * 1000}).encode(), "companion",
                      "huge array"))
    # spoofed or wrong ids
    spoof = [
        ("agent/2/estimate", valid_estimate("3", step)), ("agent/2/plan", valid_plan("bridge", step)),
        ("agent/1/estimate", valid_estimate("1", step)), ("agent/1/plan", valid_plan("1", step)),
        ("sim/radar/1", schema.SimRadar(**_base("bridge"), agent_id=2, step=step, detected=False)),
        ("sim/radar/1", schema.SimRadar(**_base("2"), agent_id=1, step=step, detected=False)),
        ("sim/clock", schema.SimClock(**_base("2"), step=step + 1, sim_time_s=step + 1.0, dt_s=1.0, mode="lockstep")),
        ("agent/2/plan", schema.Estimate(**valid_estimate("2", step).model_dump())),
    ]
    for topic, m in spoof:
        cases.append(Case(pre + topic, schema.encode(m), "companion", "spoofed id"))
    for topic, m in [("sim/step_done/1", schema.StepDone(**_base("2"), step=step)),
                     ("sim/fault/1", schema.SimFault(**_base("gcs"), agent_id=1)),
                     ("sim/fault/1", schema.SimFault(**_base("harness"), agent_id=2))]:
        cases.append(Case(pre + topic, schema.encode(m), "bridge", "spoofed id"))
    # implausible but schema-valid values
    far = valid_plan("2", step + 1).model_copy(update={"positions_enu": ((1e300, 0.0, 30.0),) * 3})
    cases.append(Case(pre + "agent/2/plan", schema.encode(far), "companion", "implausible"))
    cov = [[1.0 if i == j else 5.0 for j in range(6)] for i in range(6)]  # symmetric, not positive definite
    est_bad = json.loads(schema.encode(valid_estimate("2", step))) | {"covariance_enu": cov}
    cases.append(Case(pre + "agent/2/estimate", json.dumps(est_bad).encode(), "companion", "implausible"))
    cases.append(Case(pre + "agent/2/estimate", schema.encode(valid_estimate("2", step + 10_000)), "companion",
                      "future step"))
    cases.append(Case(pre + "sim/step_done/1", schema.encode(schema.StepDone(**_base("1"), step=step + 10_000)),
                      "bridge", "future step"))
    return cases


def replay_cases(mission: str, step: int) -> tuple[list[Case], list[Case]]:
    """(accepted first, then the replays of them that must be dropped)."""
    pre = f"trackjam/{mission}/"
    first = [Case(pre + "agent/2/plan", schema.encode(valid_plan("2", step)), "companion", "first"),
             Case(pre + "agent/2/estimate", schema.encode(valid_estimate("2", step)), "companion", "first")]
    clock0 = schema.SimClock(**_base("bridge"), step=0, sim_time_s=0.0, dt_s=1.0, mode="lockstep")
    replays = [Case(pre + "agent/2/plan", schema.encode(valid_plan("2", step)), "companion", "replayed step"),
               Case(pre + "agent/2/plan", schema.encode(valid_plan("2", max(0, step - 3))), "companion", "replayed step"),
               Case(pre + "agent/2/estimate", schema.encode(valid_estimate("2", step)), "companion", "replayed step"),
               Case(pre + "sim/clock", schema.encode(clock0), "companion", "replayed step")]
    return first, replays


def command_cases() -> list[tuple[bytes, str]]:
    """Query payloads for cmd/<id>: (payload, label); each must be refused with a reason."""
    ok = {"sender": "gcs", "time_pertaining": 0.0, "time_sent": 0.0, "request_id": "fz-1", "command": "hold"}
    return [
        (b"\xff\x00garbage", "random bytes"), (b"", "empty"), (json.dumps(ok)[:-5].encode(), "truncated"),
        (json.dumps(ok | {"command": "selfdestruct"}).encode(), "wrong type"),
        (json.dumps(ok | {"version": 0}).encode(), "old schema version"),
        (json.dumps(ok | {"command": "set_goal", "request_id": "fz-2"}).encode(), "missing argument"),
        (json.dumps(ok | {"command": "set_goal", "request_id": "fz-3", "goal_enu": [1e300, 0.0, 30.0]}).encode(),
         "implausible"),
        (json.dumps(ok | {"command": "set_weights", "request_id": "fz-4",
                          "weights": {"w1": 1e12, "w2": 1.0, "w3": 1.0}}).encode(), "implausible"),
        (json.dumps(ok | {"command": "set_goal", "request_id": "fz-5", "goal_enu": [0.0, 0.0]}).encode(), "wrong type"),
    ]


# ---------------------------------------------------------------- MAVLink


class _Enc:
    def __init__(self, sysid: int, compid: int) -> None:
        self.frames: list[bytes] = []
        self.mav = M.MAVLink(self, sysid, compid)

    def write(self, b: bytes) -> None:
        self.frames.append(bytes(b))

    def one(self, msg: Any) -> bytes:
        self.mav.send(msg)
        return self.frames.pop()


def _bad_crc(frame: bytes) -> bytes:
    b = bytearray(frame)
    b[-1] ^= 0x5A
    return bytes(b)


def no_marker_bytes(rng: np.random.Generator, n: int) -> bytes:
    """Random bytes without a MAVLink start marker (0xFD, 0xFE): each byte is one piece of garbage."""
    b = rng.integers(0, 0xFC, n, dtype=np.uint8)
    return b.tobytes()


def mavlink_to_bridge(rng: np.random.Generator, sysid: int, n: int = 5) -> dict[str, list[bytes]]:
    """Datagrams for a vehicle's endpoint, by the counter each must raise."""
    enc = _Enc(255, 190)
    land = M.MAVLink_command_long_message(sysid, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, math.nan, math.nan, 0)
    vel_mask = 0b0000_1101_1100_0111

    def sp(target: int, vx: float) -> Any:
        return M.MAVLink_set_position_target_local_ned_message(0, target, 1, M.MAV_FRAME_LOCAL_NED, vel_mask,
                                                               0, 0, 0, vx, 0.0, 0.0, 0, 0, 0, 0, 0)
    return {
        "garbage_bytes": [no_marker_bytes(rng, int(rng.integers(1, 200))) for _ in range(n)],
        "bad_frame": [_bad_crc(enc.one(land)) for _ in range(n)],
        "wrong_target": [enc.one(M.MAVLink_command_long_message(99, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0))
                         for _ in range(n)] + [enc.one(sp(99, 1.0)) for _ in range(n)],
        "bad_setpoint_value": [enc.one(sp(sysid, v)) for v in [math.nan, math.inf, -math.inf, 1e6, math.nan][:n]],
    }


def mavlink_to_companion(rng: np.random.Generator, sysid: int, n: int = 5) -> dict[str, list[bytes]]:
    """Datagrams for the companion's autopilot link (as from its autopilot), by the counter each must raise."""
    own, other = _Enc(sysid, 1), _Enc(77, 1)
    far = M.MAVLink_global_position_int_message(0, 10 ** 9, 10 ** 9, 10 ** 6, 0, 0, 0, 0, 0)  # lat 100°: impossible
    hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, M.MAV_STATE_ACTIVE, 3)
    return {
        "bad_crc": [_bad_crc(own.one(hb)) for _ in range(n)],
        "wrong_source": [other.one(hb) for _ in range(n)],
        "bad_values": [own.one(far) for _ in range(n)],
        "bad_data": [no_marker_bytes(rng, int(rng.integers(1, 100))) for _ in range(n)],
    }
