"""Obstacles: spheres, boxes, cylinders and raw point clouds.

Every obstacle gives the point set the coupling features use (``points``, world frame, m), the
true signed distance from query points to its surface (``signed_distance``: negative inside) and
whether query points are in it (``contains``: what a hit means).
Poses are a position (m, world) and a unit quaternion in (w, x, y, z) order: rotation to the world
frame from the obstacle's own frame.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .frames import as_point, matrix_to_quat_wxyz, quat_wxyz_to_matrix

_IDENTITY_WXYZ = (1.0, 0.0, 0.0, 0.0)
#: m; a sparse cloud's spacing says nothing of its surface, so a path is "through" it only this close
MAX_SURFACE_GAP_M = 0.01
_SAME_MARKER_M = 1e-3  # m; closer points are one marker seen twice (frames of a static object stacked)
_GAP_NEIGHBOURS = 16  # neighbours searched for a distinct one (a marker repeated in up to 16 frames)


def _hull_facets(points: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """(F, 4) outward facet planes ``n.x + b <= 0`` inside of the points' convex hull, or None where the
    points span no volume (fewer than 4, or all on a plane or a line)."""
    if points.shape[0] < 4:
        return None
    from scipy.spatial import ConvexHull, QhullError

    try:
        return ConvexHull(points).equations
    except QhullError:
        return None


def _inside_facets(query: NDArray[np.float64], facets: NDArray[np.float64], chunk: int = 256) -> NDArray[np.bool_]:
    """Whether each (Q, 3) query point lies on the inner side of every (F, 4) facet plane. In chunks of
    facets, dropping the points a chunk already puts outside: a hull of 2,000 points has 4,000 facets."""
    inside = np.ones(len(query), dtype=bool)
    live = np.arange(len(query))
    for k in range(0, len(facets), chunk):
        if live.size == 0:
            break
        f = facets[k:k + chunk]
        ok = np.all(query[live] @ f[:, :3].T + f[:, 3] <= 1e-12, axis=1)
        inside[live[~ok]] = False
        live = live[ok]
    return inside


#: most voxels the enclosed-volume grid of a point cloud may take (64^3). A closed scan of the 4,096
#: points an upload may hold needs about 30 a side (its spacing grows with its size); a cloud that
#: needs more (thin lines or clusters far apart) encloses nothing, and its convex hull is used.
MAX_VOLUME_VOXELS = 64**3


@dataclass(frozen=True)
class _EnclosedVolume:
    """What a dense, closed scan encloses, on a voxel grid whose voxel (i, j, k) has its low corner at
    ``origin + (i, j, k) * size``: ``core`` lies wholly inside, ``band`` is the shell the points mark,
    which straddles their surface. Unlike the convex hull it keeps a concave object's notches out."""

    origin: NDArray[np.float64]
    size: float
    core: NDArray[np.bool_]
    band: NDArray[np.bool_]

    def lookup(self, query: NDArray[np.float64]) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """(in the core, in the band) for each (Q, 3) query point."""
        idx = np.floor((query - self.origin) / self.size).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < np.array(self.core.shape)), axis=1)
        core, band = np.zeros(len(query), dtype=bool), np.zeros(len(query), dtype=bool)
        cells = tuple(idx[ok].T)
        core[ok], band[ok] = self.core[cells], self.band[cells]
        return core, band


def _enclosed_volume(points: NDArray[np.float64], spacing: float) -> _EnclosedVolume | None:
    """The volume a cloud's points close off, or None where they close off none: an open sheet, or
    markers too sparse for their spacing to bridge (a few markers on a convex object: the hull's case).

    Voxels twice the spacing are marked where a point falls and grown by one voxel, so neighbouring
    points make a shell without holes (the band, about three spacings either side of the surface);
    what that shell encloses (``binary_fill_holes``) is the core.
    """
    if spacing <= 0:
        return None
    from scipy.ndimage import binary_dilation, binary_fill_holes

    size = 2.0 * spacing
    origin = points.min(axis=0) - 2 * size
    idx = np.floor((points - origin) / size).astype(np.int64)
    shape = idx.max(axis=0) + 3
    if np.prod(shape.astype(float)) > MAX_VOLUME_VOXELS:
        return None
    band = np.zeros(tuple(shape), dtype=bool)
    band[tuple(idx.T)] = True
    band = binary_dilation(band, structure=np.ones((3, 3, 3), dtype=bool))
    core = binary_fill_holes(band) & ~band
    return _EnclosedVolume(origin, size, core, band) if core.any() else None


def _positive(value: float, name: str) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value}")
    return value


def _quat(value: ArrayLike) -> NDArray[np.float64]:
    q = np.asarray(value, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
        raise ValueError(f"wxyz must be a finite non-zero quaternion of shape (4,), got {q.tolist()}")
    norm = np.linalg.norm(q)
    if not np.isfinite(norm):  # [1e200, 0, 0, 0]: its norm overflows; scaled to about 1 first
        q = q / np.max(np.abs(q))
        norm = np.linalg.norm(q)
    # only then: scaling every quaternion first changed a rotated cube's points by an ulp, and with them
    # the chaotic LM training's nets (the report's models no longer came out of the same demonstrations)
    return q / norm


def reference_sphere_points(center: ArrayLike, radius: float) -> NDArray[np.float64]:
    """The reference code's 35-point sphere cloud (REFERENCE §8).

    Polar angles {pi/5, 2pi/5, 3pi/5, 4pi/5} x 8 azimuths (0, pi/4, ... 7pi/4), then both poles, then
    the centre. Returns (35, 3) points, world frame, m.
    """
    c = as_point(center, "center")
    r = _positive(radius, "radius")
    polar = np.pi * np.arange(1, 5) / 5.0
    azimuth = 2.0 * np.pi * np.arange(8) / 8.0
    pol, az = np.meshgrid(polar, azimuth, indexing="ij")
    shell = np.stack([np.sin(pol) * np.cos(az), np.sin(pol) * np.sin(az), np.cos(pol)], -1).reshape(-1, 3)
    unit = np.vstack([shell, [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    return np.vstack([c + r * unit, c[None]])


class Obstacle(ABC):
    """An obstacle in the world frame."""

    kind: ClassVar[str]

    @abstractmethod
    def points(self) -> NDArray[np.float64]:
        """(P, 3) points representing the obstacle for the coupling features, world frame, m."""

    @abstractmethod
    def signed_distance(self, query: ArrayLike) -> NDArray[np.float64]:
        """Signed distance (...,) in m from query points (..., 3) to the surface; negative inside."""

    @abstractmethod
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description; ``obstacle_from_dict`` inverts it."""

    @property
    def center(self) -> NDArray[np.float64]:
        """(3,) the obstacle's centre, world frame, m."""
        return self.points().mean(axis=0)

    def contains(self, query: ArrayLike, distance: ArrayLike | None = None) -> NDArray[np.bool_]:
        """Whether query points (..., 3) are in the obstacle or on its surface (a hit); ``distance``: their
        :meth:`signed_distance`, where the caller has it already."""
        d = self.signed_distance(query) if distance is None else np.asarray(distance, dtype=float)
        return d <= 0.0

    @abstractmethod
    def moved(self, position: ArrayLike | None = None, wxyz: ArrayLike | None = None) -> Obstacle:
        """A copy at a new pose (world frame); ``None`` keeps that part of the pose."""


@dataclass(frozen=True)
class _Posed(Obstacle):
    position: NDArray[np.float64]
    wxyz: NDArray[np.float64] = field(default_factory=lambda: np.array(_IDENTITY_WXYZ))

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", as_point(self.position, "position"))
        object.__setattr__(self, "wxyz", _quat(self.wxyz))

    @property
    def rotation(self) -> NDArray[np.float64]:
        """(3, 3) rotation to the world frame from the obstacle frame."""
        return quat_wxyz_to_matrix(self.wxyz)

    @property
    def center(self) -> NDArray[np.float64]:
        return self.position.copy()

    def _to_own_frame(self, query: ArrayLike) -> NDArray[np.float64]:
        q = np.asarray(query, dtype=float)
        if q.shape[-1:] != (3,):
            raise ValueError(f"query points must have shape (..., 3), got {q.shape}")
        return (q - self.position) @ self.rotation

    def _to_world(self, local: NDArray[np.float64]) -> NDArray[np.float64]:
        return local @ self.rotation.T + self.position

    def moved(self, position: ArrayLike | None = None, wxyz: ArrayLike | None = None) -> Obstacle:
        return replace(
            self,
            position=self.position if position is None else np.asarray(position, dtype=float),
            wxyz=self.wxyz if wxyz is None else np.asarray(wxyz, dtype=float),
        )

    def _pose_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "position": self.position.tolist(), "wxyz": self.wxyz.tolist()}


@dataclass(frozen=True)
class Sphere(_Posed):
    """A sphere of ``radius`` m; its feature points are the reference's 35-point cloud."""

    radius: float = 0.05
    kind: ClassVar[str] = "sphere"

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))

    def points(self) -> NDArray[np.float64]:
        return reference_sphere_points(self.position, self.radius)

    def signed_distance(self, query: ArrayLike) -> NDArray[np.float64]:
        q = np.asarray(query, dtype=float)
        return np.linalg.norm(q - self.position, axis=-1) - self.radius

    def to_dict(self) -> dict[str, Any]:
        return {**self._pose_dict(), "radius": self.radius}


@dataclass(frozen=True)
class Box(_Posed):
    """A box with full edge lengths ``size`` (3,) m along its own axes."""

    size: NDArray[np.float64] = field(default_factory=lambda: np.array([0.1, 0.1, 0.1]))
    points_per_edge: int = 4
    kind: ClassVar[str] = "box"

    def __post_init__(self) -> None:
        super().__post_init__()
        size = np.asarray(self.size, dtype=float)
        if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
            raise ValueError(f"size must be three positive finite lengths, got {size.tolist()}")
        object.__setattr__(self, "size", size)
        if int(self.points_per_edge) < 2:
            raise ValueError("points_per_edge must be at least 2")

    def points(self) -> NDArray[np.float64]:
        # A grid on each face (corners, edges and face interiors) plus the centre.
        n = int(self.points_per_edge)
        u = np.linspace(-0.5, 0.5, n)
        grid = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3)
        on_surface = np.any(np.isclose(np.abs(grid), 0.5), axis=1)
        local = np.vstack([grid[on_surface] * self.size, np.zeros((1, 3))])
        return self._to_world(local)

    def signed_distance(self, query: ArrayLike) -> NDArray[np.float64]:
        d = np.abs(self._to_own_frame(query)) - 0.5 * self.size
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=-1)
        inside = np.minimum(np.max(d, axis=-1), 0.0)
        return outside + inside

    def to_dict(self) -> dict[str, Any]:
        return {**self._pose_dict(), "size": self.size.tolist()}


@dataclass(frozen=True)
class Cylinder(_Posed):
    """A capped cylinder of ``radius`` and ``height`` m along its own z-axis, centred at its position."""

    radius: float = 0.025
    height: float = 0.19
    rings: int = 5
    points_per_ring: int = 6
    kind: ClassVar[str] = "cylinder"

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))
        object.__setattr__(self, "height", _positive(self.height, "height"))
        if int(self.rings) < 2 or int(self.points_per_ring) < 3:
            raise ValueError("rings must be >= 2 and points_per_ring >= 3")

    def points(self) -> NDArray[np.float64]:
        # Rings on the mantle (including both rims), the two cap centres and the axis midpoint.
        zs = np.linspace(-0.5, 0.5, int(self.rings)) * self.height
        az = 2.0 * np.pi * np.arange(int(self.points_per_ring)) / int(self.points_per_ring)
        zz, aa = np.meshgrid(zs, az, indexing="ij")
        mantle = np.stack([self.radius * np.cos(aa), self.radius * np.sin(aa), zz], -1).reshape(-1, 3)
        axis = np.array([[0.0, 0.0, -0.5 * self.height], [0.0, 0.0, 0.5 * self.height], [0.0, 0.0, 0.0]])
        return self._to_world(np.vstack([mantle, axis]))

    def signed_distance(self, query: ArrayLike) -> NDArray[np.float64]:
        q = self._to_own_frame(query)
        d_radial = np.linalg.norm(q[..., :2], axis=-1) - self.radius
        d_axial = np.abs(q[..., 2]) - 0.5 * self.height
        d = np.stack([d_radial, d_axial], -1)
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=-1)
        inside = np.minimum(np.max(d, axis=-1), 0.0)
        return outside + inside

    def to_dict(self) -> dict[str, Any]:
        return {**self._pose_dict(), "radius": self.radius, "height": self.height}


@dataclass(frozen=True)
class PointCloud(Obstacle):
    """An obstacle known only as measured points (e.g. motion-capture markers), world frame, m.

    Its signed distance is the distance to the nearest point (a point cloud has no inside).
    """

    cloud: NDArray[np.float64]
    kind: ClassVar[str] = "points"

    def __post_init__(self) -> None:
        pts = np.asarray(self.cloud, dtype=float)
        if pts.size == 0:
            raise ValueError("obstacle has no points")
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"obstacle points must have shape (P, 3), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("obstacle points must be finite")
        object.__setattr__(self, "cloud", pts)

    def points(self) -> NDArray[np.float64]:
        return self.cloud.copy()

    def signed_distance(self, query: ArrayLike) -> NDArray[np.float64]:
        q = np.asarray(query, dtype=float)
        if q.shape[-1:] != (3,):
            raise ValueError(f"query points must have shape (..., 3), got {q.shape}")
        # a k-d tree: the all-pairs distances of a 484-step path to 2,000 points took 100 ms
        d, _ = self._tree().query(q.reshape(-1, 3))
        return np.asarray(d, dtype=float).reshape(q.shape[:-1])

    def _tree(self) -> Any:
        tree = self.__dict__.get("_kdtree")
        if tree is None:
            from scipy.spatial import cKDTree

            tree = cKDTree(self.cloud)
            object.__setattr__(self, "_kdtree", tree)  # frozen: a cache, not part of the value
        return tree

    def contains(self, query: ArrayLike, distance: ArrayLike | None = None) -> NDArray[np.bool_]:
        """Points have no inside, so the distance to the nearest one never says that a path went
        through the object they sample. A query point is in the cloud where it is closer to a point
        than the points' own spacing (:meth:`surface_gap`: through a sampled wall or sheet), or inside
        what they enclose: for a dense scan that closes off a volume, that volume on a voxel grid, so a
        concave object's notches stay outside beyond about three spacings from its walls; otherwise the
        points' convex hull (a few markers on a convex object's surface)."""
        q = np.asarray(query, dtype=float)
        flat = q.reshape(-1, 3)
        d = self.signed_distance(flat) if distance is None else np.asarray(distance, dtype=float).reshape(-1)
        near = d <= self.surface_gap()
        volume = self._volume()
        if volume is not None:
            core, undecided = volume.lookup(flat)
            near |= core
            # which side of the surface a point in the band lies the voxels cannot tell; the hull can,
            # but for a notch's walls only, where it errs towards a hit
        else:
            c = self.cloud.mean(axis=0)
            reach = float(np.max(np.linalg.norm(self.cloud - c, axis=1)))
            undecided = np.linalg.norm(flat - c, axis=1) <= reach  # the rest lie outside the hull
        maybe = np.flatnonzero(~near & undecided)
        facets = self._facets() if maybe.size else None
        if facets is not None:
            near[maybe] = _inside_facets(flat[maybe], facets)
        return near.reshape(q.shape[:-1])

    def _facets(self) -> NDArray[np.float64] | None:
        if "_hull" not in self.__dict__:
            object.__setattr__(self, "_hull", _hull_facets(self.cloud))  # frozen: a cache, as _tree's
        return self.__dict__["_hull"]

    def _volume(self) -> _EnclosedVolume | None:
        if "_enclosed" not in self.__dict__:  # frozen: a cache, as _tree's
            object.__setattr__(self, "_enclosed", _enclosed_volume(self.cloud, self.spacing()))
        return self.__dict__["_enclosed"]

    def spacing(self) -> float:
        """The median distance from a point to its nearest distinct neighbour (farther than 1 mm: the
        same marker in another capture frame is no neighbour); 0 for a single point."""
        if "_spacing" in self.__dict__:  # frozen: a cache, as _tree's
            return self.__dict__["_spacing"]
        n = self.cloud.shape[0]
        spacing = 0.0
        if n >= 2:
            d, _ = self._tree().query(self.cloud, k=min(n, _GAP_NEIGHBOURS + 1))
            d = np.where(d[:, 1:] > _SAME_MARKER_M, d[:, 1:], np.inf).min(axis=1)
            d = d[np.isfinite(d)]
            spacing = float(np.median(d)) if d.size else 0.0
        object.__setattr__(self, "_spacing", spacing)
        return spacing

    def surface_gap(self) -> float:
        """:meth:`spacing`, at most 1 cm: how close a path may pass a point before it counts as going
        through the sampled surface."""
        return min(self.spacing(), MAX_SURFACE_GAP_M)

    def moved(self, position: ArrayLike | None = None, wxyz: ArrayLike | None = None) -> Obstacle:
        c = self.cloud.mean(axis=0)
        rot = np.eye(3) if wxyz is None else quat_wxyz_to_matrix(_quat(wxyz))
        target = c if position is None else as_point(position, "position")
        return PointCloud((self.cloud - c) @ rot.T + target)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "points": self.cloud.tolist()}


OBSTACLE_KINDS: dict[str, type[Obstacle]] = {
    "sphere": Sphere,
    "box": Box,
    "cube": Box,
    "cylinder": Cylinder,
    "points": PointCloud,
}


_POSE_FIELDS = {"kind", "position", "wxyz"}
_OBSTACLE_FIELDS: dict[str, set[str]] = {
    "points": {"kind", "points"}, "sphere": _POSE_FIELDS | {"radius"}, "box": _POSE_FIELDS | {"size"},
    "cube": _POSE_FIELDS | {"size"}, "cylinder": _POSE_FIELDS | {"radius", "height"},
}


def is_number(value: Any) -> bool:
    """A real number, not a string or a bool (which ``float()`` takes too)."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool | np.bool_)


def check_numbers(value: Any, what: str) -> None:
    """ValueError unless ``value`` is a number or (nested) sequence of numbers: float() and numpy
    would read "0.05" and true as numbers, so a quoted radius came through as one."""
    stack = [value]
    while stack:
        item = stack.pop()
        kind = type(item)
        if kind is float or kind is int:
            continue
        if kind is list or kind is tuple:  # identity tests first: a 4,096-point cloud takes ~1 ms
            stack.extend(x for x in item if type(x) is not float and type(x) is not int)
        elif isinstance(item, np.ndarray):
            if item.dtype.kind not in "fiu":
                raise ValueError(f"{what} must hold numbers only, got an array of {item.dtype}")
        elif isinstance(item, list | tuple):
            stack.extend(item)
        elif not is_number(item):
            raise ValueError(f"{what} must hold numbers only, found {item!r}")


def obstacle_from_dict(data: dict[str, Any]) -> Obstacle:
    """Build an obstacle from its ``to_dict`` form; raises ValueError naming a bad or missing field."""
    if not isinstance(data, dict):
        raise ValueError(f"obstacle must be an object, got {type(data).__name__}")
    kind = data.get("kind")
    if kind not in OBSTACLE_KINDS:
        raise ValueError(f"obstacle kind must be one of {sorted(OBSTACLE_KINDS)}, got {kind!r}")
    # a misspelt size ("radus") would otherwise leave the default size in place without a word
    unknown = sorted(set(data) - _OBSTACLE_FIELDS[kind])
    if unknown:
        raise ValueError(f"obstacle of kind {kind!r} has no field(s) {unknown}; it takes "
                         f"{sorted(_OBSTACLE_FIELDS[kind])}")
    for name in ("position", "wxyz", "size", "radius", "height", "points"):
        if data.get(name) is not None:
            check_numbers(data[name], f"obstacle of kind {kind!r}: {name}")
    if kind == "points":
        if "points" not in data:
            raise ValueError("obstacle of kind 'points' needs 'points'")
        return PointCloud(np.asarray(data["points"], dtype=float))
    if "position" not in data:
        raise ValueError(f"obstacle of kind {kind!r} needs 'position'")
    # no default size: a forgotten radius would plan around a 5 cm sphere the caller never described
    needed = {"sphere": ("radius",), "box": ("size",), "cube": ("size",), "cylinder": ("radius", "height")}[kind]
    missing = [name for name in needed if data.get(name) is None]
    if missing:
        raise ValueError(f"obstacle of kind {kind!r} needs {' and '.join(map(repr, missing))}")
    pose = {"position": np.asarray(data["position"], dtype=float),
            "wxyz": np.asarray(data.get("wxyz", _IDENTITY_WXYZ), dtype=float)}
    try:
        if kind == "sphere":
            return Sphere(**pose, radius=float(data["radius"]))
        if kind in ("box", "cube"):
            return Box(**pose, size=np.asarray(data["size"], dtype=float))
        return Cylinder(**pose, radius=float(data["radius"]), height=float(data["height"]))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"obstacle of kind {kind!r}: {exc}") from exc


def obstacle_from_rotation(kind: str, position: ArrayLike, rotation: ArrayLike, **size: Any) -> Obstacle:
    """Convenience: an obstacle posed by a rotation matrix instead of a quaternion."""
    return obstacle_from_dict({"kind": kind, "position": np.asarray(position, dtype=float).tolist(),
                               "wxyz": matrix_to_quat_wxyz(rotation).tolist(), **size})
