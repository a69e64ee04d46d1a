"""``Solution``: what ``solve`` returns: per-element arrays, reconstruction, and the state to query."""

from __future__ import annotations

import numpy as np

from . import mesh as meshm
from .reconstruct import corner_values, weld_corners

QUANTITIES = ("radiance", "incoming", "direct", "indirect")


class Solution:
    """The radiosity of a scene at its elements (leaves of the two-level mesh).

    Per element (E leaves): element_triangle (E,) int, element_side (E,) int8 (+1 front, -1
    back), element_vertices (E, 3, 3) m, element_normal (E, 3), element_area (E,) m^2,
    element_radiance (E, 3) outgoing radiance with emission (COMBINED), element_incoming (E, 3)
    H = irradiance / pi (LIGHT), element_direct (E, 3) the part of H from emitters, lights, sky.
    patch_radiance (P, 3): the patches' solved outgoing radiance. stats: ``core.Stats``.
    """

    def __init__(self, scene, settings, mesh, ffs, H, H_lights, E_p, shot, stats):
        self.scene, self.settings, self.stats = scene, settings, stats
        self._mesh = mesh
        self._caster, self._caster_all, self._offset = ffs.caster, ffs.caster_all, ffs.offset
        leaves = mesh.leaves
        el = mesh.elements
        self._leaves = leaves
        self.element_triangle = el.tri[leaves]
        self.element_side = el.side[leaves]
        self.element_vertices = el.vertices[leaves]
        self.element_normal = el.normal[leaves]
        self.element_area = el.area[leaves]
        self.element_incoming = H
        rho = scene.reflectance[self.element_triangle]
        emits = (self.element_side > 0) | scene.two_sided[self.element_triangle]
        self.element_emission = np.where(emits[:, None], scene.emission[self.element_triangle], 0.0)
        self.element_radiance = self.element_emission + rho * H
        # The direct part: singular lights + sky, plus every emitting patch's own emission.
        emitters = np.flatnonzero(E_p.max(axis=1) > 0)
        ffs.columns(emitters)
        self.element_direct = H_lights[leaves] + ffs.F[leaves][:, emitters].astype(np.float64) @ E_p[emitters]
        self.patch_radiance = shot.copy()
        self.patch_emission = E_p
        self._patches = mesh.patches
        self._weld = weld_corners(scene, el, leaves)
        self._corner_cache = {}
        # Leaf position of every element id, for looking up located elements.
        self._leaf_pos = np.full(len(el), -1, np.int64)
        self._leaf_pos[leaves] = np.arange(len(leaves))

    @property
    def E(self) -> int:
        return int(len(self.element_triangle))

    def values(self, quantity: str) -> np.ndarray:
        """(E, 3) per-element values of 'radiance' | 'incoming' | 'direct' | 'indirect'."""
        if quantity not in QUANTITIES:
            raise ValueError(f"quantity: expected one of {QUANTITIES}, got {quantity!r}")
        if quantity == "radiance":
            return self.element_radiance
        if quantity == "incoming":
            return self.element_incoming
        if quantity == "direct":
            return self.element_direct
        return np.maximum(self.element_incoming - self.element_direct, 0.0)

    def element_corner_values(self, quantity: str = "radiance") -> np.ndarray:
        """(E, 3, 3) values reconstructed at each element's corners (smooth-surface averages)."""
        if quantity not in self._corner_cache:
            self._corner_cache[quantity] = corner_values(self._weld, self.values(quantity))
        return self._corner_cache[quantity]

    def chosen_side(self) -> np.ndarray:
        """(T,) int8: the side (+1 / -1) whose light is shown per input triangle, 0 if none.

        The front side unless only the back side is active or the back receives more light (a
        plane lit from behind, flipped normals).
        """
        T = self.scene.T
        lum = self.element_incoming.sum(axis=1) * self.element_area
        tot = np.zeros((T, 2))
        np.add.at(tot, (self.element_triangle, (self.element_side < 0).astype(int)), lum)
        has = np.zeros((T, 2), bool)
        has[self.element_triangle, (self.element_side < 0).astype(int)] = True
        side = np.where(has[:, 0], 1, 0).astype(np.int8)
        side[has[:, 1] & (~has[:, 0] | (tot[:, 1] > tot[:, 0]))] = -1
        return side

    def sample(self, triangles, u, v, side, quantity: str = "incoming") -> np.ndarray:
        """(N, 3) smooth values at barycentrics (u, v) (N,) of ``triangles`` (N,) on ``side`` (N,).

        Interpolates the element-corner reconstruction in the leaf element containing each point;
        points on a side without elements get 0.
        """
        triangles = np.asarray(triangles, np.int64)
        side = np.asarray(side)
        sidx = self._mesh.side_lookup[2 * triangles + (side < 0)]
        out = np.zeros((len(triangles), 3))
        ok = np.flatnonzero(sidx >= 0)
        if ok.size:
            elem, _, w = meshm.locate(self._mesh, sidx[ok], np.asarray(u)[ok], np.asarray(v)[ok])
            pos = self._leaf_pos[elem]
            cv = self.element_corner_values(quantity)[pos]
            out[ok] = np.einsum("nk,nkc->nc", w, cv)
        return out

    def triangle_corner_values(self, quantity: str = "radiance") -> np.ndarray:
        """(T, 3, 3) reconstructed values at every input triangle's corners (0 for invalid ones)."""
        T = self.scene.T
        side = self.chosen_side()
        tris = np.repeat(np.arange(T), 3)
        eps = 1e-6
        u = np.tile([eps, 1 - 2 * eps, eps], T)
        v = np.tile([eps, eps, 1 - 2 * eps], T)
        vals = self.sample(tris, u, v, np.repeat(side, 3), quantity).reshape(T, 3, 3)
        vals[side == 0] = 0.0
        return vals

    def element_mesh(self, quantity: str = "radiance"):
        """Element-resolution mesh of the shown sides.

        Returns positions (N, 3) m, faces (F, 3) int, values (N, 3) (corner reconstruction),
        face_triangle (F,) int. Corners are not shared between faces, so values can differ across
        creases; N = 3F.
        """
        side = self.chosen_side()
        keep = np.flatnonzero(self.element_side == side[self.element_triangle])
        verts = self.element_vertices[keep]
        flip = self.element_side[keep] < 0
        verts[flip] = verts[flip][:, ::-1]
        vals = self.element_corner_values(quantity)[keep]
        vals[flip] = vals[flip][:, ::-1]
        F = len(keep)
        return verts.reshape(-1, 3), np.arange(3 * F).reshape(F, 3), vals.reshape(-1, 3), self.element_triangle[keep]
