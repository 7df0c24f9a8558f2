"""The wire schema: round trips, and every kind of bad input raises SchemaError."""
from __future__ import annotations

import json

import numpy as np
import pytest

from companion import schema as s
from companion.schema import SchemaError, keys


def _estimate(**kw: object) -> s.Estimate:
    base: dict[str, object] = dict(
        sender="2", time_pertaining=10.0, time_sent=10.2, step=10, mean_enu=(1, 2, 3, 0.1, 0.2, 0.3),
        covariance_enu=tuple(tuple(float(i == j) for j in range(6)) for i in range(6)), detected=True)
    base.update(kw)
    return s.Estimate(**base)  # type: ignore[arg-type]


def _all_messages() -> list[s._Message]:
    common = dict(time_pertaining=3.0, time_sent=3.0)
    return [
        _estimate(),
        s.Plan(sender="1", step=3, positions_enu=((0, 0, 30),) * 5, velocities_enu=((1, 0, 0),) * 5,
               solve_status="optimal", solve_time_s=0.12, **common),
        s.Status(sender="1", mode="tracking", armed=True, autopilot_link_ok=True, peers_alive=(2, 3),
                 position_enu=(1, 2, 30), battery_fraction=0.8, **common),
        s.Event(sender="3", category="safety", severity="warning", text="hold: stale estimate",
                data={"age_s": 2.5, "ok": False}, **common),
        s.Command(sender="gcs", request_id="r-1", command="set_goal", goal_enu=(286, 282, 30), **common),
        s.CommandReply(sender="2", request_id="r-1", command="set_goal", accepted=False, reason="not engaged",
                       **common),
        s.SimClock(sender="bridge", step=3, sim_time_s=3.0, dt_s=1.0, mode="lockstep", **common),
        s.SimRadar(sender="bridge", agent_id=2, step=3, detected=True, measurement=(12.0, 0.5, 1.4), **common),
        s.SimRadar(sender="bridge", agent_id=2, step=3, detected=False, **common),
        s.SimTruth(sender="bridge", step=3, target_state_enu=(1, 2, 3, 4, 5, 6),
                   agents=(s.AgentTruth(agent_id=1, state_enu=(0,) * 6, armed=True, mode="OFFBOARD",
                                        battery_fraction=0.9),), **common),
        s.SimTruthEvents(sender="bridge", step=3, jamming=(1,), interference=((1, 2), (2, 1)), **common),
        s.StepDone(sender="2", step=3, duration_s=0.4, **common),
    ]


@pytest.mark.parametrize("msg", _all_messages(), ids=lambda m: m.kind)
def test_round_trip(msg: s._Message) -> None:
    out = s.decode(s.encode(msg))
    assert out == msg and type(out) is type(msg)


def test_frozen_and_units() -> None:
    e = _estimate()
    with pytest.raises(Exception):
        e.step = 3  # type: ignore[misc]
    assert e.version == s.SCHEMA_VERSION and e.sender_agent_id == 2


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_rejected_at_construction(bad: float) -> None:
    with pytest.raises(ValueError):
        _estimate(mean_enu=(bad, 0, 0, 0, 0, 0))


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_rejected_on_the_wire(token: str) -> None:
    raw = s.encode(_estimate()).decode().replace('"mean_enu":[1.0', f'"mean_enu":[{token}')
    assert token in raw
    with pytest.raises(SchemaError):
        s.decode(raw.encode())


def test_wrong_version_extra_field_unknown_kind() -> None:
    d = json.loads(s.encode(_estimate()))
    for mutate, word in [(lambda d: d.update(version=2), "version"), (lambda d: d.pop("version"), "version"),
                         (lambda d: d.update(colour="red"), "colour"), (lambda d: d.update(kind="nope"), "kind"),
                         (lambda d: d.pop("time_sent"), "time_sent")]:
        dd = dict(d)
        mutate(dd)
        with pytest.raises(SchemaError, match=word):
            s.decode(json.dumps(dd).encode())


def test_truncated_garbage_and_oversize() -> None:
    raw = s.encode(_estimate())
    for cut in (0, 1, len(raw) // 2, len(raw) - 1):
        with pytest.raises(SchemaError):
            s.decode(raw[:cut])
    rng = np.random.default_rng(1)
    for _ in range(50):
        with pytest.raises(SchemaError):
            s.decode(rng.bytes(int(rng.integers(1, 200))))
    for junk in (b"[]", b"3", b'"x"', b"null", b"\xff\xfe"):
        with pytest.raises(SchemaError):
            s.decode(junk)
    with pytest.raises(SchemaError, match="exceeds"):
        s.decode(b" " * (s.MAX_MESSAGE_BYTES + 1))


def test_shape_and_consistency_errors() -> None:
    with pytest.raises(ValueError):
        _estimate(mean_enu=(1, 2, 3))
    P = [[float(i == j) for j in range(6)] for i in range(6)]
    P[0][1] = 0.5
    with pytest.raises(ValueError, match="symmetric"):
        _estimate(covariance_enu=P)
    with pytest.raises(ValueError, match="measurement"):
        s.SimRadar(sender="bridge", agent_id=1, step=0, detected=True, time_pertaining=0, time_sent=0)
    with pytest.raises(ValueError, match="measurement"):
        s.SimRadar(sender="bridge", agent_id=1, step=0, detected=False, measurement=(1, 0, 0),
                   time_pertaining=0, time_sent=0)
    with pytest.raises(ValueError, match="rows"):
        s.Plan(sender="1", step=0, positions_enu=((0, 0, 0),) * 2, velocities_enu=((0, 0, 0),) * 3,
               solve_status="optimal", solve_time_s=0, time_pertaining=0, time_sent=0)
    with pytest.raises(ValueError, match="goal_enu"):
        s.Command(sender="gcs", request_id="a", command="set_goal", time_pertaining=0, time_sent=0)
    with pytest.raises(ValueError):
        _estimate(sender="0")
    with pytest.raises(ValueError):
        _estimate(sender="bridge/../x")


def test_expected_type() -> None:
    with pytest.raises(SchemaError, match="expected Plan"):
        s.decode(s.encode(_estimate()), s.Plan)
    assert isinstance(s.decode(s.encode(_estimate()), s.Estimate), s.Estimate)


def test_keys_and_id_check() -> None:
    e = _estimate(sender="2")
    assert keys.estimate("m1", 2) == "trackjam/m1/agent/2/estimate"
    s.check_key(keys.estimate("m1", 2), e)
    assert isinstance(s.decode_from(keys.estimate("m1", 2), s.encode(e)), s.Estimate)
    with pytest.raises(SchemaError, match="does not match"):
        s.decode_from(keys.estimate("m1", 3), s.encode(e))
    with pytest.raises(SchemaError, match="on a Plan key"):
        s.check_key(keys.plan("m1", 2), e)
    radar = s.SimRadar(sender="bridge", agent_id=2, step=0, detected=False, time_pertaining=0, time_sent=0)
    s.check_key(keys.sim_radar("m1", 2), radar)
    with pytest.raises(SchemaError, match="agent 2 on the key of agent 1"):
        s.check_key(keys.sim_radar("m1", 1), radar)
    spoof = s.SimClock(sender="1", step=0, sim_time_s=0, dt_s=1, mode="lockstep", time_pertaining=0, time_sent=0)
    with pytest.raises(SchemaError, match="not the bridge"):
        s.check_key(keys.sim_clock("m1"), spoof)
    done = s.StepDone(sender="4", step=1, time_pertaining=1, time_sent=1)
    s.check_key(keys.step_done("m1", 4), done)
    with pytest.raises(SchemaError):
        s.check_key(keys.step_done("m1", 5), done)
    assert s.parse_key(keys.cmd("m1", "all")) == ("m1", "cmd", "all")
    assert s.parse_key(keys.alive("m1", 7)) == ("m1", "alive", 7)
    with pytest.raises(SchemaError, match="unknown key"):
        s.parse_key("trackjam/m1/agent/x/estimate")
    for bad in ("a/b", "m*", "", "$x"):
        with pytest.raises(ValueError):
            keys.estimate(bad, 1)
    with pytest.raises(ValueError):
        keys.estimate("m", 0)


_VALUES = ["NaN", "-Infinity", "1e400", "-0", "0", "1", "1.0", "true", "false", "null", '"1"', '"x"', "[]", "{}", "[1, 2]",
           '"' + "y" * 1001 + '"', "01", "1.", ".5", '"\\ud800"', '"\\u00e9"', "256", "-1", "1e-320", "12345678901234567890"]


def _mutations(raw: bytes, rng: np.random.Generator) -> list[bytes]:
    """Byte edits and value swaps of one valid payload: cases the one-pass parser must agree on with the checked path."""
    text = raw.decode()
    out = [raw, raw + b" ", b" " + raw, raw + b"x", raw[:-1], b"\xef\xbb\xbf" + raw, raw.replace(b'"version":1,', b""),
           raw.replace(b'"version":1', b'"version":1.0'), raw.replace(b'"version":1', b'"version":true'),
           raw.replace(b'"version":1', b'"version":"1"'), raw[:-1] + b',"version":2}', b'{"version":2,' + raw[1:]]
    values = [(m.start(), m.end()) for m in __import__("re").finditer(r'(?<=:)(-?[0-9.eE+-]+|true|false|null|"[^"]*")', text)]
    for _ in range(60):
        a, b = values[rng.integers(len(values))]
        out.append((text[:a] + _VALUES[rng.integers(len(_VALUES))] + text[b:]).encode())
    for _ in range(20):
        i = int(rng.integers(len(raw)))
        out.append(raw[:i] + bytes([int(rng.integers(256))]) + raw[i + 1:])
    for _ in range(10):  # a key repeated with another value: the last one counts in both
        a, b = values[rng.integers(len(values))]
        k = text.rfind('"', 0, a - 1)
        key = text[text.rfind('"', 0, k) : a]
        out.append((text[:-1] + "," + key + _VALUES[rng.integers(len(_VALUES))] + "}").encode())
    return out


@pytest.mark.parametrize("msg", _all_messages(), ids=lambda m: m.kind)
def test_one_pass_decode_accepts_what_the_checked_path_accepts(msg: s._Message) -> None:
    """`decode` parses plainly valid payloads in one pass (`_decode_valid`) and sends the rest to the checked path
    (`_decode_checked`, which names the reason): over mutated payloads the result is the same message or the same error."""
    rng = np.random.default_rng(7)
    for raw in _mutations(s.encode(msg), rng):
        try:
            want: object = s._decode_checked(raw, "k")
        except SchemaError as exc:
            want = ("refused", exc.reason)
        except RecursionError:
            continue
        fast = s._decode_valid(raw)
        assert fast is None or (fast == want and type(fast) is type(want)), raw
        try:
            got: object = s.decode(raw, key="k")
        except SchemaError as exc:
            got = ("refused", exc.reason)
        assert got == want and type(got) is type(want), raw


@pytest.mark.parametrize("version", [b"true", b"1.0", b'"1"'])
def test_a_version_that_only_equals_one_is_refused(version: bytes) -> None:
    """JSON `true` == 1 in Python: the version must be the integer itself, on both decode paths."""
    msg = s.SimTick(sender="bridge", time_pertaining=0.1, time_sent=0.1, step=0, substep=1, sim_time_s=0.1)
    bad = s.encode(msg).replace(b'"version":1', b'"version":' + version)
    with pytest.raises(s.SchemaError, match="version"):
        s.decode(bad)
