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

from companion.instances import InstanceError, P3InstanceIn, _fast, problem_from_json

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
