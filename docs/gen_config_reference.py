"""Generate docs/configuration.md from the config models, so the reference cannot drift from the code.

    python docs/gen_config_reference.py            # rewrite docs/configuration.md
    python docs/gen_config_reference.py --check    # exit 1 if the committed page differs

Every key of every file a user writes, with its type, bounds, default and the comment next to it
in the model's source (a comment block above the field, or the comment after it).
"""
from __future__ import annotations

import argparse
import inspect
import io
import sys
import tokenize
import typing
from pathlib import Path
from typing import Any

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "configuration.md"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _comments(cls: type[BaseModel]) -> dict[str, str]:
    """field name -> its source comment (the comment block right above it, else the one at the end of its line)."""
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    out: dict[str, str] = {}
    above: list[str] = []
    lines = src.splitlines()
    for line in lines[1:]:
        s = line.strip()
        if s.startswith("#"):  # a comment block right above a field documents it
            above.append(s.lstrip("#:").strip())
            continue
        name = s.split(":", 1)[0].strip() if ":" in s and not s.startswith(("#", "def ", "@", '"')) else ""
        if name.isidentifier() and name in cls.model_fields:
            tail = _trailing_comment(line)
            text = " ".join(above) if above else tail
            if text:
                out[name] = text
        if not s.startswith("#"):
            above = []
    return out


def _trailing_comment(line: str) -> str:
    try:
        for tok in tokenize.generate_tokens(io.StringIO(line.strip() + "\n").readline):
            if tok.type == tokenize.COMMENT:
                return tok.string.lstrip("#").strip()
    except (tokenize.TokenError, IndentationError, SyntaxError):
        return ""
    return ""


def _bounds(metadata: list[Any]) -> str:
    names = {"Gt", "Ge", "Lt", "Le", "Interval"}
    parts = []
    for m in metadata:
        for attr, sym in (("gt", ">"), ("ge", "≥"), ("lt", "<"), ("le", "≤")):
            v = getattr(m, attr, None)
            if v is not None and type(m).__name__ in names:
                parts.append(f"{sym} {v:g}" if isinstance(v, (int, float)) else f"{sym} {v}")
        lo = getattr(m, "min_length", None) if type(m).__name__ == "MinLen" else None
        hi = getattr(m, "max_length", None) if type(m).__name__ == "MaxLen" else None
        if lo:
            parts.append(f"length ≥ {lo}")
        if hi is not None:
            parts.append(f"length ≤ {hi}")
        pattern = getattr(m, "pattern", None)
        if pattern:
            parts.append("matches `" + pattern.replace("|", "\\|") + "`")
        if getattr(m, "strict", None):
            parts.append("strict")
    return ", ".join(parts)


def _same_length(b: str) -> str:
    """'length ≥ 3, length ≤ 3' -> 'length 3'."""
    parts = b.split(", ") if b else []
    lo = [p for p in parts if p.startswith("length ≥ ")]
    hi = [p for p in parts if p.startswith("length ≤ ")]
    if lo and hi and lo[0][9:] == hi[0][9:]:
        parts = [p for p in parts if p not in (lo[0], hi[0])] + [f"length {lo[0][9:]}"]
    return ", ".join(parts)


def _type(ann: Any) -> str:
    origin = typing.get_origin(ann)
    args = typing.get_args(ann)
    if origin is typing.Literal:
        return " \\| ".join(f'`"{a}"`' if isinstance(a, str) else f"`{a}`" for a in args)
    if origin is typing.Annotated:
        inner, *meta = args
        b = _bounds([m for m in meta])
        for m in meta:  # pydantic FieldInfo inside Annotated
            if hasattr(m, "metadata"):
                b = ", ".join(x for x in (b, _bounds(list(m.metadata))) if x)
        b = _same_length(b)
        return _type(inner) + (f" ({b})" if b else "")
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        names = [_type(a) for a in args if a is not type(None)]
        return " or ".join(names) + (" or none" if type(None) in args else "")
    if origin in (list, tuple):
        inner = [a for a in args if a is not Ellipsis]
        return f"list of {_type(inner[0])}" if inner else "list"
    if origin is dict:
        return "table"
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return "table"
    return getattr(ann, "__name__", str(ann))


def _default(field: Any, inherited: Any = PydanticUndefined) -> str:
    if inherited is not PydanticUndefined:
        d = inherited  # the value in the enclosing table's default
    elif field.is_required():
        return "**required**"
    else:
        d = field.default
    if d is PydanticUndefined:
        d = field.default_factory() if field.default_factory else None
    if isinstance(d, BaseModel):
        return "(table)"
    if d is None:
        return "none"
    if isinstance(d, bool):
        return f"`{str(d).lower()}`"
    if isinstance(d, str):
        return f'`"{d}"`'
    if isinstance(d, float):
        return f"`{d:.6g}`"
    if isinstance(d, list):
        return "`[" + ", ".join(f"{x:.6g}" if isinstance(x, float) else repr(x) for x in d) + "]`" if d else "`[]`"
    return f"`{d}`"


def _model_of(ann: Any) -> type[BaseModel] | None:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for a in typing.get_args(ann):
        m = _model_of(a)
        if m is not None:
            return m
    return None


def _rows(cls: type[BaseModel], prefix: str, skip: set[str],
          defaults: BaseModel | None = None) -> list[tuple[str, list[str]]]:
    """(table name, rows) for `cls` and its nested tables, depth first; `defaults`: the table's default value."""
    comments: dict[str, str] = {}
    for base in reversed(cls.__mro__):
        if isinstance(base, type) and issubclass(base, BaseModel) and base is not BaseModel:
            comments.update(_comments(base))
    rows, nested = [], []
    for name, field in cls.model_fields.items():
        if name in skip:
            continue
        key = prefix + name
        sub = _model_of(field.annotation)
        ann = field.annotation
        if field.metadata:
            ann = typing.Annotated[ann, *field.metadata]  # type: ignore[misc]
        if sub is not None and typing.get_origin(field.annotation) in (list, tuple):
            kind = "array of tables"
        elif sub is not None:
            kind = "table"
        else:
            kind = _type(ann)
        doc = comments.get(name, "")
        if not doc and sub is not None and "__doc__" in vars(sub) and sub.__doc__:
            doc = " ".join(sub.__doc__.strip().split("\n\n")[0].split())
        inherited = getattr(defaults, name) if defaults is not None else PydanticUndefined
        rows.append(f"| `{key}` | {kind} | {_default(field, inherited)} | {doc} |")
        if sub is not None:
            value = inherited if inherited is not PydanticUndefined else field.default
            nested.append((sub, key + ".", value if isinstance(value, BaseModel) else None))
    out = [(prefix.rstrip(".") or "(top level)", rows)]
    for sub, p, value in nested:
        out += _rows(sub, p, set(), value)
    return out


def _section(title: str, intro: str, cls: type[BaseModel], skip: set[str] = frozenset()) -> list[str]:  # type: ignore[assignment]
    lines = [f"## {title}", "", intro, ""]
    for table, rows in _rows(cls, "", set(skip)):
        lines += [f"### `{table}`" if table != "(top level)" else "### top level", "",
                  "| key | type | default | meaning |", "|---|---|---|---|", *rows, ""]
    return lines


def generate() -> str:
    from companion.mission import AgentConfigIn, MissionIn
    from sim_bridge.scenario import ScenarioIn

    lines = [
        "# Configuration reference",
        "",
        "Generated from the config models by `docs/gen_config_reference.py` (a test checks that this page",
        "equals its output). Every file is validated at load: an unknown key or value fails with one line",
        "naming the key, with a \"did you mean\" for a near miss (`unknown key planner.backnd (did you mean",
        "planner.backend?)`), and the command exits 2. Defaults not stated in a file are the paper's",
        "Sec. Simulation Setup (`companion/defaults.py`).",
        "",
        "Checked across keys at load: the planner's `agent_vehicle.v_max_m_s` and `u_max_n / mass_kg` within",
        "the `airframe`'s; the floor `safety.min_altitude_m` below the ceiling (`area.max` z minus",
        "`safety.fence_margin_m`) and `takeoff_altitude_m` between them; the fence margin smaller than half",
        "the area; `estimate_max_age_s` and `plan_max_age_s` at least one step; every timeout bounded.",
        "",
    ]
    lines += _section(
        "Mission file",
        "What every drone of a team shares (`companion.mission.MissionIn`); read by `trackjam companion` "
        "through the agent config's `mission_file`. A scenario file is also a mission file.",
        MissionIn)
    lines += _section(
        "Scenario file",
        "One format for `trackjam experiment`, `trackjam sitl` and `trackjam bridge` "
        "(`sim_bridge.scenario.ScenarioIn`): the mission keys above plus these simulation keys, which the "
        "companions skip. `trackjam sitl` flies signed MAVLink over Zenoh mTLS + ACL with a per-run team CA "
        "and key unless `[sitl] insecure = true` or `--insecure`.",
        ScenarioIn, skip=set(MissionIn.model_fields))
    lines += _section(
        "Agent config",
        "What differs per drone (`companion.mission.AgentConfigIn`, e.g. `deploy/etc/agent1.toml`). "
        "Without `insecure = true` the companion refuses to start unless every Zenoh link is mTLS + ACL "
        "(`zenoh.tls_dir`, `tls/` endpoints) and MAVLink is signed (`signing_key_file`), and unless its key "
        "files are readable by their owner only.",
        AgentConfigIn)
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if docs/configuration.md is not up to date")
    args = p.parse_args(argv)
    text = generate()
    if args.check:
        same = PAGE.is_file() and PAGE.read_text(encoding="utf-8") == text
        if not same:
            print(f"{PAGE} is out of date: run python docs/gen_config_reference.py", file=sys.stderr)
        return 0 if same else 1
    PAGE.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
