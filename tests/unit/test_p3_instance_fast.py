"""`companion.instances.problem_from_json`: the hand-checked fast path builds what the schema builds and
never accepts what the schema rejects."""
import copy
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.instances import InstanceError, P3InstanceIn, _fast, problem_from_json, problem_to_instance

EXAMPLES = sorted((Path(__file__).resolve().parents[2] / "config" / "examples").glob("p3_*.json"))


def _same(a, b) -> None:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert np.array_equal(x, y), f.name
        elif isinstance(x, dict):
            assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x), f.name
        elif isinstance(x, (list, tuple)):
            assert list(x) == list(y), f.name
        else:
            assert x == y, f.name


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_fast_path_builds_the_schema_problem(path: Path) -> None:
    raw = json.loads(path.read_text())
    fast = _fast(raw)
    assert fast is not None
    _same(fast, P3InstanceIn.model_validate(raw).to_problem())


MUTATIONS = [
    ("extra key", lambda r: r.update(bogus=1), "bogus"),
    ("bool as a number", lambda r: r["weights"].update(w2=True), None),
    ("negative weight", lambda r: r["weights"].update(w2=-1.0), "weights.w2"),
    ("horizon too large", lambda r: r.update(horizon=51), "horizon"),
    ("short agent state", lambda r: r.update(agent_state=r["agent_state"][:5]), "agent_state"),
    ("prediction rows", lambda r: r.update(target_prediction=r["target_prediction"][:-1]), "target_prediction"),
    ("bad peer id", lambda r: r["peer_plans"].update({"x": r["target_prediction"]}), "peer_plans"),
    ("eta of 1", lambda r: r.update(eta=1.0), "eta"),
    ("string number", lambda r: r.update(v_max="20"), None),
    ("unordered obstacle", lambda r: r.update(obstacles=[{"min": [1, 1, 1], "max": [0, 2, 2]}]), "obstacles"),
]


@pytest.mark.parametrize("name,mutate,field", MUTATIONS, ids=[m[0] for m in MUTATIONS])
def test_fast_path_leaves_every_doubtful_input_to_the_schema(name, mutate, field) -> None:
    raw = copy.deepcopy(json.loads(EXAMPLES[0].read_text()))
    mutate(raw)
    assert _fast(raw) is None
    if field is None:  # the schema's lax coercion accepts it: the same problem either way
        problem_from_json(raw)
        return
    with pytest.raises(InstanceError, match=field.split(".")[0]):
        problem_from_json(raw)


def test_plan_path_does_not_import_pydantic() -> None:
    code = ("import json, sys; from companion.instances import problem_from_json; "
            f"problem_from_json(json.load(open({str(EXAMPLES[0])!r}))); print('pydantic' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


NEW_KEYS = [("area box", {"area_lo": [-50.0, -50.0, 5.0], "area_hi": [50.0, 50.0, 60.0]}),
            ("min separation", {"min_separation_m": 2.0}), ("inflation", {"obstacle_inflation_m": 0.5}),
            ("segments", {"obstacle_segments": False}), ("tie break", {"tie_break": 1e-6}), ("margin", {"margin": 0.01}),
            ("no envelope", {"envelope": None}), ("discretisation", {"discretisation": "zoh"})]


@pytest.mark.parametrize("name,extra", NEW_KEYS, ids=[k[0] for k in NEW_KEYS])
def test_fields_beyond_the_fast_path_go_through_the_schema(name, extra) -> None:
    raw = {**json.loads(EXAMPLES[0].read_text()), **extra}
    assert _fast(raw) is None
    problem = problem_from_json(raw)
    for k, v in extra.items():
        got = problem.model.discretisation if k == "discretisation" else getattr(problem, k)
        assert (got.tolist() if isinstance(got, np.ndarray) else got) == v, k


def test_absent_fields_are_the_problem_defaults() -> None:
    raw = json.loads(EXAMPLES[0].read_text())
    plain = P3InstanceIn.model_validate(raw).to_problem()
    for f in dataclasses.fields(plain):
        if f.default is not dataclasses.MISSING and f.name not in raw:
            assert getattr(plain, f.name) == f.default, f.name
    assert plain.model.discretisation == dataclasses.fields(plain.model)[3].default


BAD = [("one-sided area", {"area_lo": [0.0, 0.0, 0.0]}, "area_lo"),
       ("empty area", {"area_lo": [0.0, 0.0, 5.0], "area_hi": [1.0, 1.0, 5.0]}, "area_hi"),
       ("negative separation", {"min_separation_m": -1.0}, "min_separation_m"),
       ("number as a flag", {"obstacle_segments": 1}, "obstacle_segments"),
       ("negative tie break", {"tie_break": -1e-6}, "tie_break"),
       ("envelope sides", {"envelope": {"v_max_h": 10, "v_max_up": 3, "v_max_down": 2, "a_max": 5, "sides": 12}},
        "envelope.sides"),
       ("envelope missing limit", {"envelope": {"v_max_h": 10, "v_max_up": 3, "v_max_down": 2}}, "envelope.a_max"),
       ("envelope share", {"envelope": {"v_max_h": 10, "v_max_up": 3, "v_max_down": 2, "a_max": 5, "a_z_share": 1.0}},
        "envelope.a_z_share"),
       ("envelope extra", {"envelope": {"v_max_h": 10, "v_max_up": 3, "v_max_down": 2, "a_max": 5, "vmax": 1}},
        "envelope.vmax")]


@pytest.mark.parametrize("name,extra,field", BAD, ids=[b[0] for b in BAD])
def test_bad_new_fields_are_named(name, extra, field) -> None:
    raw = {**json.loads(EXAMPLES[0].read_text()), **extra}
    with pytest.raises(InstanceError, match=field):
        problem_from_json(raw)


def _variants(base):
    from companion.core.planning.envelope import Envelope

    yield base
    yield dataclasses.replace(base, envelope=None)
    yield dataclasses.replace(base, area_lo=np.array([-80.0, -70.0, 5.0]), area_hi=np.array([90.0, 60.0, 55.5]),
                              min_separation_m=3.5, obstacle_inflation_m=0.25, obstacle_segments=False,
                              tie_break=1e-6, margin=2e-3, relax_m=0.5,
                              model=dataclasses.replace(base.model, discretisation="zoh"))
    yield dataclasses.replace(base, envelope=Envelope(7.5, 2.5, 1.5, 4.0, 16, 0.4))


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_problem_to_instance_round_trips(path: Path) -> None:
    base = problem_from_json(json.loads(path.read_text()))
    for problem in _variants(base):
        back = problem_from_json(json.loads(json.dumps(problem_to_instance(problem))))
        _same(back, problem)
        assert back.model == problem.model and back.envelope == problem.envelope
