"""The scene as a structure of arrays, validated once where it enters the core.

Letters mean the same everywhere in ``core``: V vertices, T triangles, E elements, P patches,
R rays, C colour channels (always 3, linear RGB). Lengths are metres; radiance is in Blender's
emission units (Emission Color x Strength), so a Cycles bake of the same scene reads the same
numbers. Radiosity B = pi x L where the classic formulas need it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .lights import Light, Sky


def _as_array(name, value, dtype, shape_tail, length=None):
    """Convert ``value`` to a C-contiguous array of ``dtype`` with shape (N, *shape_tail)."""
    try:
        arr = np.ascontiguousarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: could not convert to {np.dtype(dtype).name} array ({exc})") from None
    expected = ("N",) + tuple(shape_tail) if length is None else (length,) + tuple(shape_tail)
    if arr.ndim != 1 + len(shape_tail) or tuple(arr.shape[1:]) != tuple(shape_tail):
        raise InputError(f"{name}: expected shape {expected}, got {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise InputError(f"{name}: expected shape {expected} (one row per triangle), got {arr.shape}")
    return arr


def _per_triangle_flag(name, value, T, default):
    """A (T,) bool flag array; ``None`` means ``default`` everywhere, a scalar broadcasts."""
    if value is None:
        return np.full(T, default, dtype=bool)
    arr = np.asarray(value)
    if arr.ndim == 0:
        return np.full(T, bool(arr), dtype=bool)
    return _as_array(name, arr, bool, (), length=T)


@dataclass(eq=False)
class Scene:
    """Triangles with their materials and flags, plus the lights that are not geometry.

    Parameters
    ----------
    positions : (V, 3) float, metres, finite.
    triangles : (T, 3) int, indices into ``positions``; T >= 1.
    reflectance : (T, 3) float in [0, 1], diffuse albedo per triangle (linear RGB).
    emission : (T, 3) float >= 0, emitted radiance per triangle (Emission Color x Strength).
    object_id : (T,) int, optional; which object a triangle came from (default 0).
    two_sided : (T,) bool, optional; receives and emits on both sides, as Cycles does (default True).
    casts_shadows : (T,) bool, optional; blocks visibility rays (default True).
    receives_light : (T,) bool, optional; gets elements and reflects light (default True).
    smooth_group : (T,) int, optional; vertex reconstruction averages only across elements whose
        triangles share a group and a vertex (default: the object id).
    lights : sequence of ``core.lights.Light`` (point, spot, sun): singular, direct light only.
    sky : ``core.lights.Sky`` or None, a uniform background radiance.
    textures : ``core.textures.SurfaceTextures`` or None: materials evaluated per point (per-texel
        albedo and emission for COMBINED lightmaps; cut-outs and thin glass that shadow and
        visibility rays pass). ``reflectance`` / ``emission`` stay the per-triangle values the
        solve uses (the add-on sets them to each triangle's mean of the same evaluation).

    Degenerate triangles (zero area or repeated vertices) are legal: they are masked out
    (``valid`` is False for them) and counted in ``n_degenerate``.
    """

    positions: np.ndarray
    triangles: np.ndarray
    reflectance: np.ndarray
    emission: np.ndarray
    object_id: np.ndarray | None = None
    two_sided: np.ndarray | None = None
    casts_shadows: np.ndarray | None = None
    receives_light: np.ndarray | None = None
    smooth_group: np.ndarray | None = None
    lights: tuple = field(default_factory=tuple)
    sky: Sky | None = None
    textures: object | None = None

    def __post_init__(self):
        # Check shapes and dtypes of the geometry first; everything else is per triangle.
        self.positions = _as_array("positions", self.positions, np.float64, (3,))
        if not np.all(np.isfinite(self.positions)):
            bad = int(np.count_nonzero(~np.isfinite(self.positions).all(axis=1)))
            raise InputError(f"positions: expected finite coordinates, got {bad} vertices with NaN or inf")
        tris = np.asarray(self.triangles)
        if tris.size and not np.issubdtype(tris.dtype, np.integer):
            if not np.all(np.equal(np.mod(tris, 1), 0)):
                raise InputError(f"triangles: expected integer indices, got dtype {tris.dtype} with fractions")
        self.triangles = _as_array("triangles", tris, np.int64, (3,))
        T = self.triangles.shape[0]
        V = self.positions.shape[0]
        if T == 0:
            raise InputError("empty scene: expected at least one triangle, got 0")
        lo, hi = int(self.triangles.min()), int(self.triangles.max())
        if lo < 0 or hi >= V:
            raise InputError(f"triangles: indices must lie in [0, {V - 1}] for {V} positions, got range [{lo}, {hi}]")

        # Materials: reflectance is an albedo, emission a non-negative radiance.
        self.reflectance = _as_array("reflectance", self.reflectance, np.float64, (3,), length=T)
        self.emission = _as_array("emission", self.emission, np.float64, (3,), length=T)
        if not np.all(np.isfinite(self.reflectance)) or self.reflectance.min() < 0 or self.reflectance.max() > 1:
            raise InputError(
                f"reflectance: expected values in [0, 1], got range "
                f"[{np.nanmin(self.reflectance):g}, {np.nanmax(self.reflectance):g}]"
                + ("" if np.all(np.isfinite(self.reflectance)) else " with NaN or inf"))
        if not np.all(np.isfinite(self.emission)) or self.emission.min() < 0:
            raise InputError(
                f"emission: expected finite values >= 0, got range "
                f"[{np.nanmin(self.emission):g}, {np.nanmax(self.emission):g}]")

        # Flags and ids, broadcast from scalars where given so.
        self.object_id = (np.zeros(T, np.int64) if self.object_id is None
                          else _as_array("object_id", np.broadcast_to(self.object_id, (T,)), np.int64, (), length=T))
        self.two_sided = _per_triangle_flag("two_sided", self.two_sided, T, True)
        self.casts_shadows = _per_triangle_flag("casts_shadows", self.casts_shadows, T, True)
        self.receives_light = _per_triangle_flag("receives_light", self.receives_light, T, True)
        self.smooth_group = (self.object_id.copy() if self.smooth_group is None
                             else _as_array("smooth_group", np.broadcast_to(self.smooth_group, (T,)), np.int64, (), length=T))
        self.lights = tuple(self.lights)
        for i, light in enumerate(self.lights):
            if not isinstance(light, Light):
                raise InputError(f"lights[{i}]: expected a core.lights light, got {type(light).__name__}")
        if self.sky is not None and not isinstance(self.sky, Sky):
            raise InputError(f"sky: expected core.lights.Sky or None, got {type(self.sky).__name__}")
        if self.textures is not None:
            n = getattr(self.textures, "T", None)
            if n != T or not hasattr(self.textures, "transmittance") or not hasattr(self.textures, "surface"):
                raise InputError(f"textures: expected core.textures.SurfaceTextures for {T} triangles, got "
                                 f"{type(self.textures).__name__}" + (f" for {n}" if n is not None else ""))

        # Mask degenerate triangles: zero area relative to the scene, or repeated indices.
        corners = self.positions[self.triangles]
        corners.setflags(write=False)
        self._corners = corners                 # read by every stage: gathered once
        cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        double_area = np.linalg.norm(cross, axis=1)
        extent = float(np.ptp(self.positions[np.unique(self.triangles)], axis=0).max()) if V else 0.0
        tiny = (extent * 1e-9) ** 2
        self.valid = double_area > tiny
        self.n_degenerate = int(T - np.count_nonzero(self.valid))
        if not self.valid.any():
            raise InputError(f"empty scene: all {T} triangles are degenerate (zero area)")
        with np.errstate(invalid="ignore", divide="ignore"):
            self.normals = np.where(self.valid[:, None], cross / np.maximum(double_area, 1e-300)[:, None], 0.0)
        self.areas = 0.5 * double_area * self.valid
        has_light = (self.emission.max() > 0) or bool(self.lights) or (self.sky is not None and self.sky.radiance.max() > 0)
        self.has_light = bool(has_light)

    @property
    def see_through(self) -> np.ndarray:
        """(T,) bool: triangles that shadow and visibility rays may pass (cut-outs, glass)."""
        if self.textures is None:
            return np.zeros(self.T, bool)
        return self.textures.transparent_triangles()

    @property
    def T(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def corners(self) -> np.ndarray:
        """(T, 3, 3) float: the corner positions of every triangle, metres (read-only)."""
        return self._corners

    def side_emission(self, tri, side) -> np.ndarray:
        """(N, 3) emitted radiance of triangles ``tri`` (N,) on ``side`` (N,) (+1 front, -1 back):
        their emission where that side emits (the front, or both when two-sided), else 0."""
        tri = np.asarray(tri, np.int64)
        on = (np.asarray(side) > 0) | self.two_sided[tri]
        return np.where(on[:, None], self.emission[tri], 0.0)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (lo (3,), hi (3,)) of the valid triangles, metres (computed once:
        the corners are read-only)."""
        if getattr(self, "_bounds", None) is None:
            pts = self.corners[self.valid].reshape(-1, 3)
            self._bounds = (pts.min(axis=0), pts.max(axis=0))
        lo, hi = self._bounds
        return lo.copy(), hi.copy()

    @property
    def diagonal(self) -> float:
        """Length of the bounding-box diagonal of the valid triangles, metres."""
        lo, hi = self.bounds
        return float(np.linalg.norm(hi - lo))

    @property
    def object_sizes(self) -> np.ndarray:
        """(max object_id + 1,) the bounding-box diagonal of each object's valid triangles, metres
        (inf for an object without any; computed once)."""
        if getattr(self, "_object_sizes", None) is None:
            oid = self.object_id[self.valid]
            pts = self.corners[self.valid]
            n_obj = int(self.object_id.max()) + 1 if self.T else 0
            lo = np.full((n_obj, 3), np.inf)
            hi = np.full((n_obj, 3), -np.inf)
            np.minimum.at(lo, oid, pts.min(axis=1))
            np.maximum.at(hi, oid, pts.max(axis=1))
            self._object_sizes = np.where(np.isfinite(lo[:, 0]), np.linalg.norm(hi - lo, axis=1), np.inf)
        return self._object_sizes.copy()

    @property
    def emitted_power(self) -> float:
        """Total emitted flux of the emissive triangles, sum over channels of pi L A (x2 if two-sided)."""
        sides = np.where(self.two_sided, 2.0, 1.0)
        return float(np.pi * np.sum(self.emission.sum(axis=1) * self.areas * sides))
