"""Polytopes of the paper: the sensing dodecahedron and cuboid obstacles.

A polytope is a pair (A, B) of outward unit normals (n, 3) and offsets (n,):
a point p is inside when A p <= B (Sec. Obstacle Model).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

GOLDEN_RATIO = (1.0 + np.sqrt(5.0)) / 2.0


def dodecahedron_vertices(radius: float) -> Array:
    """The 20 vertices of the regular dodecahedron of circumradius R (eq. dodecahedron_construction)."""
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    a = radius / np.sqrt(3.0)
    g = GOLDEN_RATIO
    verts = [(sx * a, sy * a, sz * a) for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]
    for s1 in (1, -1):
        for s2 in (1, -1):
            verts.append((0.0, s1 * g * a, s2 * a / g))  # rectangle on yz
            verts.append((s1 * a / g, 0.0, s2 * g * a))  # rectangle on xz
            verts.append((s1 * g * a, s2 * a / g, 0.0))  # rectangle on xy
    return np.array(verts, dtype=float)


def dodecahedron_halfspaces(radius: float) -> tuple[Array, Array]:
    """(D, C): 12 outward unit face normals and offsets with D p <= C inside.

    The face normals of this dodecahedron point at the vertices of the dual
    icosahedron, the cyclic permutations of (0, ±1, ±φ); each offset is the
    support value max_v D_l·v over the vertices, so every face holds 5 vertices.
    """
    g = GOLDEN_RATIO
    normals = []
    for s1 in (1, -1):
        for s2 in (1, -1):
            normals.append((0.0, s1 * 1.0, s2 * g))
            normals.append((s1 * 1.0, s2 * g, 0.0))
            normals.append((s2 * g, 0.0, s1 * 1.0))
    D = np.array(normals, dtype=float)
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    C = (D @ dodecahedron_vertices(radius).T).max(axis=1)
    return D, C


def dodecahedron_inradius_ratio() -> float:
    """Inradius / circumradius of the regular dodecahedron (≈ 0.7947)."""
    D, C = dodecahedron_halfspaces(1.0)
    return float(C.min())


def circumscribing_dodecahedron_halfspaces(radius: float) -> tuple[Array, Array]:
    """Same normals, scaled so the sphere of radius R is inscribed (keep-out use, docs/architecture.md, "Sensing polytopes")."""
    D, _ = dodecahedron_halfspaces(radius)
    return D, np.full(12, float(radius))


@dataclass(frozen=True)
class Cuboid:
    """An axis-aligned rectangular cuboid obstacle from its min and max corners."""

    min_corner: tuple[float, float, float]
    max_corner: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo = np.asarray(self.min_corner, dtype=float)
        hi = np.asarray(self.max_corner, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError("cuboid corners must have 3 coordinates")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("cuboid corners must be finite")
        if not np.all(hi > lo):
            raise ValueError(f"cuboid max corner {self.max_corner} must exceed min corner {self.min_corner}")

    def halfspaces(self) -> tuple[Array, Array]:
        return cuboid_halfspaces(np.asarray(self.min_corner, float), np.asarray(self.max_corner, float))


def cuboid_halfspaces(min_corner: Array, max_corner: Array) -> tuple[Array, Array]:
    """(A, B) of a cuboid: 6 outward unit normals ±e_i and offsets."""
    A = np.vstack([np.eye(3), -np.eye(3)])
    B = np.concatenate([np.asarray(max_corner, float), -np.asarray(min_corner, float)])
    return A, B


def inside(A: Array, B: Array, points: Array, center: Array | None = None, tol: float = 0.0) -> NDArray[np.bool_]:
    """Whether points (..., 3) lie inside the polytope {p : A (p - center) <= B + tol}.

    With tol < 0 this tests strict interiority by a margin.
    """
    pts = np.asarray(points, dtype=float)
    if center is not None:
        pts = pts - np.asarray(center, dtype=float)
    return np.all(pts @ A.T <= B + tol, axis=-1)


def max_violation(A: Array, B: Array, points: Array, center: Array | None = None) -> Array:
    """max_l (A_l (p - center) - B_l): negative inside, positive outside (signed face distance for unit normals)."""
    pts = np.asarray(points, dtype=float)
    if center is not None:
        pts = pts - np.asarray(center, dtype=float)
    return np.max(pts @ A.T - B, axis=-1)
