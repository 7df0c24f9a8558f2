"""Solvers behind one registry. Each takes one generic form and knows no problem:

- form "disjunctive" (`disjunctive.DisjunctiveQP`): `solve(dq, time_limit, hint, qp_limit) -> DisjunctiveOutput`;
- form "miqp" (`miqp.MIQP`): `solve(miqp, time_limit, mip_gap) -> SolverOutput`.

`bnb` (exact structured branch-and-bound, tests/unit/test_bnb.py against SCIP and Gurobi) is the
drones' solver and the default everywhere; SCIP and Gurobi are named cross-checks.
"""
from __future__ import annotations

import importlib
from typing import Any

DEFAULT_BACKEND = "bnb"

# name -> (module:class, form); modules are imported on first use
_REGISTRY: dict[str, tuple[str, str]] = {
    "bnb": ("companion.core.planning.backends.bnb:BnbBackend", "disjunctive"),
    "scip": ("companion.core.planning.backends.scip:ScipBackend", "miqp"),
    "gurobi": ("companion.core.planning.backends.gurobi:GurobiBackend", "miqp"),
}
_CACHE: dict[str, Any] = {}


class BackendUnavailable(RuntimeError):
    """The backend's package is not installed (optional backends only)."""


def available_backends() -> list[str]:
    return sorted(_REGISTRY)


def check_backend(name: str) -> str:
    """`name` if it is a registered backend, else ValueError naming the choices."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown backend {name!r}; choose from {available_backends()}")
    return name


def backend_form(name: str) -> str:
    """The generic form ("disjunctive" or "miqp") the backend solves, without importing it."""
    return _REGISTRY[check_backend(name)][1]


def get_backend(name: str) -> Any:
    """The backend instance (created once); BackendUnavailable when its package is missing."""
    check_backend(name)
    if name not in _CACHE:
        module, cls = _REGISTRY[name][0].split(":")
        try:
            _CACHE[name] = getattr(importlib.import_module(module), cls)()
        except ImportError as exc:
            raise BackendUnavailable(f"backend {name!r} needs a package that is not installed: {exc}") from exc
    return _CACHE[name]
