"""``Solution``: what ``solve`` returns: per-element arrays, reconstruction, and the state to query."""

from __future__ import annotations

import numpy as np

from . import mesh as meshm
from .gather import incoming_at
from .reconstruct import corner_values, weld_corners

QUANTITIES = ("radiance", "incoming", "direct", "indirect")


class Solution:
    """The radiosity of a scene at its elements (leaves of the two-level mesh).

    Per element (E leaves): element_triangle (E,) int, element_side (E,) int8 (+1 front, -1
    back), element_vertices (E, 3, 3) m, element_normal (E, 3), element_area (E,) m^2,
    element_radiance (E, 3) outgoing radiance with emission (COMBINED), element_incoming (E, 3)
    H = irradiance / pi (LIGHT), element_direct (E, 3) the part of H from emitters, lights, sky.
    patch_radiance (P, 3): the patches' solved outgoing radiance. stats: ``core.Stats``.

    The mesh may lie on a merged copy of the scene (``core.merge``: flat regions triangulated
    afresh); ``scene`` is always the input one, and every triangle index this class takes or
    returns (element_triangle, ``sample``, ``chosen_side``) is an input triangle (for an element
    of a merged region: one triangle of that region, with the same object and attributes).

    gathers_per_point : ``core.incoming_at(..., final_gather=True)`` gathers each point's
    indirect light from the patches (the lightmaps' gather tests pick the samples for it).
    """

    gathers_per_point = True

    def __init__(self, scene, settings, mesh, ffs, H, H_lights, E_p, shot, stats, mesh_scene=None, cmap=None):
        self.scene, self.settings, self.stats = scene, settings, stats
        self._mscene = scene if mesh_scene is None else mesh_scene
        self._cmap = cmap
        self._mesh = mesh
        self._caster, self._caster_all, self._offset = ffs.caster, ffs.caster_all, ffs.offset
        leaves = mesh.leaves
        el = mesh.elements
        self._leaves = leaves
        self._element_ctri = el.tri[leaves]
        self.element_triangle = self._element_ctri if cmap is None else cmap.rep[self._element_ctri]
        self.element_side = el.side[leaves]
        self.element_vertices = el.vertices[leaves]
        self.element_normal = el.normal[leaves]
        self.element_area = el.area[leaves]
        # Buried elements (inside a closed volume, flat against another surface) take no part
        # in the solve, and show no light, as Cycles sees them (a box's bottom on a tray and
        # reaching over its edge showed the table's light, 5-40 x Cycles' dark texels there).
        buried = ~mesh.element_live[leaves]
        H = np.where(buried[:, None], 0.0, H)
        self.element_incoming = H
        ms = self._mscene
        rho = ms.reflectance[self._element_ctri]
        self.element_emission = ms.side_emission(self._element_ctri, self.element_side)
        self.element_radiance = self.element_emission + rho * H
        # The direct part: singular lights + sky, plus every emitting patch's own emission.
        emitters = np.flatnonzero(E_p.max(axis=1) > 0)
        ffs.columns(emitters)
        self.element_direct = np.where(buried[:, None], 0.0, H_lights[leaves] + ffs.F[np.ix_(leaves, emitters)].astype(
            np.float64) @ E_p[emitters])
        self.patch_radiance = shot.copy()
        self.patch_emission = E_p
        self._patches = mesh.patches
        # Corners on a gap's outline are not shared between its inside and the rest.
        gap = getattr(mesh, "patch_gap", None)
        self._weld = weld_corners(ms, el, leaves,
                                  None if gap is None else gap[mesh.element_patch[leaves]].astype(np.int64))
        self._corner_cache = {}
        # Leaf position of every element id, for looking up located elements.
        self._leaf_pos = np.full(len(el), -1, np.int64)
        self._leaf_pos[leaves] = np.arange(len(leaves))

    def _patch_members(self):
        """(order (E,), starts (P + 1,)): leaf positions grouped by patch; patch p's leaves are
        order[starts[p]:starts[p + 1]]."""
        if not hasattr(self, "_members"):
            self._members = self._mesh.members(self._leaves)
        return self._members

    def _element_centres(self) -> np.ndarray:
        """(E, 3) leaf element centroids, m."""
        return self.element_vertices.mean(axis=1)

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

        The front side, as Cycles bakes it, unless it has no elements or is practically unlit
        (< 1e-3 of the back's light) while the back is lit: a plane lit only from behind, a wall
        with flipped normals.
        """
        T = self._mscene.T
        lum = self.element_incoming.sum(axis=1) * self.element_area
        tot = np.zeros((T, 2))
        np.add.at(tot, (self._element_ctri, (self.element_side < 0).astype(int)), lum)
        has = np.zeros((T, 2), bool)
        has[self._element_ctri, (self.element_side < 0).astype(int)] = True
        side = np.where(has[:, 0], 1, 0).astype(np.int8)
        side[has[:, 1] & (~has[:, 0] | (tot[:, 0] < 1e-3 * tot[:, 1]))] = -1
        if self._cmap is None:
            return side
        # Each input triangle shows the side of the merged triangle under its centroid.
        n = self.scene.T
        ctri, _, _ = self._cmap.to_coarse(self.scene, self._mscene, np.arange(n), np.full(n, 1 / 3), np.full(n, 1 / 3))
        return np.where(self.scene.valid, side[ctri], 0).astype(np.int8)

    def sample(self, triangles, u, v, side, quantity: str = "incoming") -> np.ndarray:
        """(N, 3) smooth values at barycentrics (u, v) (N,) of ``triangles`` (N,) on ``side`` (N,).

        Interpolates the element-corner reconstruction in the leaf element containing each point;
        points on a side without elements get 0. ``triangles`` are input triangles.
        """
        if self._cmap is not None:
            triangles, u, v = self._cmap.to_coarse(self.scene, self._mscene, triangles, u, v)
        return self._sample_mesh(triangles, u, v, side, quantity)

    def _leaf_at(self, triangles, u, v, side):
        """(ok (n,) positions among the N points whose side has elements, elem (n,) the leaf
        element under each, w (n, 3) its corner weights there) for barycentrics (u, v) (N,) of
        ``triangles`` (N,) of the scene the mesh lies on, on ``side`` (N,)."""
        triangles = np.asarray(triangles, np.int64)
        sidx = self._mesh.side_lookup[2 * triangles + (np.asarray(side) < 0)]
        ok = np.flatnonzero(sidx >= 0)
        if ok.size == 0:
            return ok, ok, np.zeros((0, 3))
        elem, _, w = meshm.locate(self._mesh, sidx[ok], np.asarray(u)[ok], np.asarray(v)[ok])
        return ok, elem, w

    def _sample_mesh(self, triangles, u, v, side, quantity: str = "incoming") -> np.ndarray:
        """``sample`` on the triangles of the scene the mesh lies on (merged or input)."""
        out = np.zeros((len(triangles), 3))
        ok, elem, w = self._leaf_at(triangles, u, v, side)
        if ok.size:
            cv = self.element_corner_values(quantity)[self._leaf_pos[elem]]
            out[ok] = np.einsum("nk,nkc->nc", w, cv)
        return out

    def buried_at(self, triangles, u, v, side) -> np.ndarray:
        """(N,) bool: the leaf element under barycentrics (u, v) (N,) of input ``triangles`` (N,)
        on ``side`` (N,) is buried (inside a closed volume, flat against another surface: it shows
        no light); False where the side has no elements."""
        out = np.zeros(len(triangles), bool)
        if self._mesh is None:          # (the hierarchy buries nothing)
            return out
        if self._cmap is not None:
            triangles, u, v = self._cmap.to_coarse(self.scene, self._mscene, triangles, u, v)
        ok, elem, _ = self._leaf_at(triangles, u, v, side)
        out[ok] = ~self._mesh.element_live[elem]
        return out

    def triangle_corner_values(self, quantity: str = "radiance", exact: bool = True) -> np.ndarray:
        """(T, 3, 3) values at every input triangle's corners (0 for invalid ones).

        exact : evaluate light at the corner points themselves, as Cycles' vertex bake does:
        direct light with shadow rays there, indirect interpolated from the elements
        (``core.incoming_at``). Otherwise the corner values of the element reconstruction, which
        sit about half an element inside (cheaper, smoother, brighter in corners).
        """
        T = self.scene.T
        side = self.chosen_side()
        tris = np.repeat(np.arange(T), 3)
        eps = 1e-6
        u = np.tile([eps, 1 - 2 * eps, eps], T)
        v = np.tile([eps, eps, 1 - 2 * eps], T)
        sides = np.repeat(side, 3)
        if not exact or quantity not in ("radiance", "incoming"):
            vals = self.sample(tris, u, v, sides, quantity).reshape(T, 3, 3)
            vals[side == 0] = 0.0
            return vals
        vals = np.zeros((3 * T, 3))
        ok = np.flatnonzero((sides != 0) & self.scene.valid[tris])
        if ok.size:
            # Step each corner a few ray offsets into its triangle: exactly on a junction with a
            # wall, every shadow ray would start on that wall's plane and be blocked at t = 0.
            corners = self.scene.corners[tris[ok]]
            bary = meshm.inset_bary(corners, np.eye(3)[ok % 3], 8.0 * self._offset)
            u[ok], v[ok] = bary[:, 1], bary[:, 2]
            pts = np.einsum("nk,nkd->nd", bary, corners)
            nrm = self.scene.normals[tris[ok]] * sides[ok, None]
            H = incoming_at(self, pts, nrm, triangles=tris[ok], uv=bary[:, 1:])
            if quantity == "radiance":
                t = tris[ok]
                H = self.scene.side_emission(t, sides[ok]) + self.scene.reflectance[t] * H
            vals[ok] = H
        return vals.reshape(T, 3, 3)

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
