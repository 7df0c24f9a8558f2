"""Strict configuration models: the base class, the number types, one loader and one error formatter.

Every config file of the project (mission, agent, scenario, sweep, console, `trackjam plan`
instance) is a frozen pydantic model with ``extra="forbid"`` built on :class:`Strict`. A file
that does not validate fails at load with :class:`ConfigError`: one line that names the file
and each bad key, with a "did you mean" for a misspelt key or enumeration value
(``unknown key planner.backnd (did you mean planner.backend?)``).
"""
from __future__ import annotations

import difflib
import re
import tomllib
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Vec6 = Annotated[list[Finite], Field(min_length=6, max_length=6)]
PosVec3 = Annotated[list[Positive], Field(min_length=3, max_length=3)]
PosVec6 = Annotated[list[Positive], Field(min_length=6, max_length=6)]
Port = Annotated[int, Field(ge=0, le=65535)]
MissionName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$", min_length=1, max_length=64)]

M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message (one line) names the file and the key."""


class Strict(BaseModel):
    """Frozen, no unknown keys, no inf/nan."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def load_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {_one_line(str(exc))}") from None


def validate(model: type[M], data: object, source: str | Path) -> M:
    """`model.model_validate(data)`, or ConfigError naming the source and the bad keys."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{source}: {format_validation_error(exc, model)}") from None


def format_validation_error(exc: Exception, model: type[BaseModel] | None = None, prefix: str = "") -> str:
    """One line, 'key: message' per error joined by '; ', with a did-you-mean where a near miss exists.

    `model` (the validated class) lets an unknown key be matched against the keys its table allows;
    `prefix` is prepended to every key (a table validated on its own, e.g. 'sitl.').
    """
    errors = getattr(exc, "errors", None)
    if errors is None:
        return _one_line(str(exc))
    parts = []
    for e in errors():
        loc = tuple(e["loc"])
        key = prefix + (".".join(str(p) for p in loc) or "(file)")
        if e["type"] == "extra_forbidden":
            hint = ""
            if model is not None:
                allowed = _keys_at(model, loc[:-1])
                hint = _did_you_mean(str(loc[-1]), allowed, prefix + ".".join(str(p) for p in loc[:-1]))
            parts.append(f"unknown key {key}{hint}")
        elif e["type"] in ("literal_error", "enum"):
            choices = re.findall(r"'([^']*)'", str(e.get("ctx", {}).get("expected", "")))
            got = e.get("input")
            near = difflib.get_close_matches(str(got), choices, n=1, cutoff=0.6)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            parts.append(f"{key}: {got!r} is not one of {', '.join(repr(c) for c in choices)}{hint}")
        else:
            msg = e["msg"]
            if msg.startswith("Value error, "):
                msg = msg[len("Value error, "):]
            # a whole-file check (limits against each other) names its keys in the message itself
            parts.append(f"{key}: {msg}" if loc or prefix else msg)
    return _one_line("; ".join(parts))


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """' (did you mean X?)' for the closest of `choices`, or ''."""
    near = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {near[0]}?)" if near else ""


def _did_you_mean(word: str, allowed: list[str], table: str) -> str:
    near = difflib.get_close_matches(word, allowed, n=1, cutoff=0.6)
    if not near:
        return ""
    return f" (did you mean {table + '.' if table else ''}{near[0]}?)"


def _keys_at(model: type[BaseModel], loc: tuple[Any, ...]) -> list[str]:
    """The keys the table at `loc` (a pydantic error location) allows."""
    cur: Any = model
    for part in loc:
        if isinstance(part, int) or cur is None:
            continue
        field = cur.model_fields.get(str(part))
        cur = None if field is None else _model_in(field.annotation)
    if cur is None:
        return []
    return [n for n in cur.model_fields]


def _model_in(annotation: Any) -> type[BaseModel] | None:
    """The BaseModel inside an annotation (through Optional, list, tuple, dict values, Annotated)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        if arg is Ellipsis or arg is type(None):
            continue
        found = _model_in(arg)
        if found is not None:
            return found
    return None


def _one_line(text: str) -> str:
    return " ".join(text.split())


__all__ = ["ConfigError", "Strict", "Finite", "Positive", "NonNeg", "Vec3", "Vec6", "PosVec3", "PosVec6", "Port",
           "MissionName", "load_toml", "validate", "format_validation_error", "did_you_mean"]
