"""Per-person ICP (issue 15): each cloud point goes to the nearest person's current surface only, so that no two
people are fitted to the same points."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def nearest_person(points: np.ndarray, surfaces: list[np.ndarray | None]) -> tuple[np.ndarray, np.ndarray]:
    """The person whose surface is nearest to each point.

    Args:
        points: (N, 3) metres.
        surfaces: per person (M_p, 3) surface points (e.g. the ICP vertices of their current fit), metres; None
            (or no finite point) for a person without a surface (an empty slot).
    Returns:
        owner (N,) int64 index of the nearest person (-1 when no person has a surface) and distance (N,) metres to
        that person's nearest surface point (inf where owner is -1).
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
    dist = np.full((len(surfaces), points.shape[0]), np.inf)
    for p, surf in enumerate(surfaces):
        if surf is None:
            continue
        surf = np.asarray(surf, dtype=np.float64)
        surf = surf[np.all(np.isfinite(surf), axis=1)]
        if surf.size:
            dist[p] = cKDTree(surf).query(points, k=1, workers=1)[0]
    if not dist.size:
        return np.full(points.shape[0], -1, np.int64), np.full(points.shape[0], np.inf)
    owner = np.argmin(dist, axis=0)
    best = dist[owner, np.arange(points.shape[0])]
    return np.where(np.isfinite(best), owner, -1).astype(np.int64), best


def person_shares(
    points: np.ndarray, normals: np.ndarray, surfaces: list[np.ndarray | None]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per person the (points (N_p, 3), normals (N_p, 3)) of the cloud nearest to their surface (`nearest_person`);
    points near nobody (no surface at all) go to nobody."""
    owner, _ = nearest_person(points, surfaces)
    return [(points[owner == p], normals[owner == p]) for p in range(len(surfaces))]


__all__ = ["nearest_person", "person_shares"]
