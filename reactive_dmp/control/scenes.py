"""Named obstacle scenes for the simulated loop (world frame, m)."""

from __future__ import annotations

from ..dmp import Primitive
from ..experiments.unseen import SPHERE_RADIUS, unseen_sphere_centers
from ..obstacles import Obstacle, Sphere

__all__ = ["scene_obstacles"]


def scene_obstacles(spec: str, primitive: Primitive) -> dict[str, Obstacle]:
    """Obstacles of a named scene, by id.

    Args:
        spec: ``"none"`` (no obstacle) or ``"unseen:N"``: the paper's unseen setting N (1..63, counting
            from 1 as the paper does), a sphere of radius 0.05 m on the grid around the primitive's path.
        primitive: gives the start and goal the unseen grid is built around.

    Raises:
        ValueError: an unknown scene or a setting number out of range.
    """
    spec = spec.strip().lower()
    if spec in ("none", ""):
        return {}
    kind, _, arg = spec.partition(":")
    if kind == "unseen":
        try:
            n = int(arg)
        except ValueError:
            raise ValueError(f"scene 'unseen:N' needs an integer N, got {arg!r}") from None
        centers = unseen_sphere_centers(primitive.start, primitive.goal)
        if not 1 <= n <= len(centers):
            raise ValueError(f"unseen setting must be in 1..{len(centers)}, got {n}")
        return {f"unseen_{n}": Sphere(position=centers[n - 1], radius=SPHERE_RADIUS)}
    raise ValueError(f"unknown scene {spec!r} (expected 'none' or 'unseen:N')")
