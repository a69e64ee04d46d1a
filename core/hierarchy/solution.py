"""The hierarchy's leaves as a ``core.Solution``: element arrays, corner values, ``sample``.

Elements are the leaf surface nodes. Direct light at texels (``core.incoming_at``) integrates the
emitting sides exactly, as with the two-level mesh; their sides are this solution's patches.
Indirect light at a point is interpolated from the leaf under it (corner reconstruction), also
where the lightmap asks for a final gather (near corners, contacts and gaps).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from ..gather import _locate
from ..raycast import map_chunks
from ..reconstruct import corner_values, weld_corners
from ..solution import Solution
from .tree import SURFACE


class HierarchicalSolution(Solution):
    """A ``Solution`` whose elements are the leaves of a ``tree.Hierarchy`` (see the module
    docstring); ``links`` are the final links, ``hierarchy`` the tree. Its final gather is the
    leaf's value (``gathered_indirect``), so lightmaps pick no samples to gather."""

    gathers_per_point = False

    def __init__(self, scene, settings, h, links, H_leaf, H_direct, B, stats, caster, caster_all, offset,
                 mesh_scene=None, cmap=None):
        self.scene, self.settings, self.stats = scene, settings, stats
        self._mscene = scene if mesh_scene is None else mesh_scene
        self._cmap = cmap
        self._mesh = None
        self._caster, self._caster_all, self._offset = caster, caster_all, offset
        self.hierarchy, self.links = h, links
        leaves = h.leaves()
        self._leaves = leaves
        self._element_ctri = h.tri[leaves]
        self.element_triangle = self._element_ctri if cmap is None else cmap.rep[self._element_ctri]
        self.element_side = h.side[leaves].astype(np.int8)
        self.element_vertices = h.vertices[leaves]
        self.element_normal = h.normal[leaves]
        self.element_area = h.area[leaves]
        self.element_incoming = H_leaf
        ms = self._mscene
        self.element_emission = ms.side_emission(self._element_ctri, self.element_side)
        self.element_radiance = self.element_emission + ms.reflectance[self._element_ctri] * H_leaf
        self.element_direct = np.minimum(H_direct, H_leaf)
        # The emitting sides are the patches direct light integrates over, per texel.
        roots = np.arange(h.n_roots)
        E_root = ms.side_emission(h.tri[roots], h.side[roots])
        em = roots[E_root.max(axis=1) > 0]
        self._patches = SimpleNamespace(vertices=h.vertices[em], normal=h.normal[em], centroid=h.centre[em],
                                        area=h.area[em], tri=h.tri[em], side=h.side[em])
        self.patch_emission = E_root[em]
        self.patch_radiance = B[em]
        cells = SimpleNamespace(vertices=self.element_vertices, tri=self._element_ctri,
                                normal=self.element_normal, area=self.element_area)
        self._weld = weld_corners(ms, cells, np.arange(len(leaves)))
        self._corner_cache = {}
        self._leaf_pos = np.full(len(h), -1, np.int64)
        self._leaf_pos[leaves] = np.arange(len(leaves))
        # The root node of each (triangle, side) of the mesh scene.
        self._root_of = np.full(2 * ms.T, -1, np.int64)
        r = np.arange(h.n_roots)
        self._root_of[2 * h.tri[r] + (h.side[r] < 0)] = r

    def _patch_members(self):
        raise NotImplementedError("the hierarchical solution has no patches of elements")

    def gathered_indirect(self, x, nx) -> np.ndarray:
        """(N, 3) indirect H at points x (N, 3) with normals nx, for the final-gather queries of
        ``core.incoming_at``: interpolated from the leaf under each point (found by a short ray
        back along the normal). The links are not evaluated per point: a texel's gather is its
        leaf's value (evaluating every gathered texel's links cost more than the rest of the
        lightmap stage on the offices; docs/architecture.md)."""
        out = np.zeros((len(x), 3))
        tri, u, v, side = _locate(self, x, nx)
        ok = tri >= 0
        out[ok] = self._sample_mesh(tri[ok], u[ok], v[ok], side[ok], "indirect")
        return out

    def _sample_mesh(self, triangles, u, v, side, quantity: str = "incoming") -> np.ndarray:
        """``sample`` on the mesh scene's triangles: descend from each side's root to its leaf."""
        triangles = np.asarray(triangles, np.int64)
        side = np.asarray(side)
        node = self._root_of[2 * triangles + (side < 0)]
        out = np.zeros((len(triangles), 3))
        ok = np.flatnonzero(node >= 0)
        if ok.size == 0:
            return out
        leaf, w = locate_leaf(self.hierarchy, node[ok], np.asarray(u, np.float64)[ok], np.asarray(v, np.float64)[ok])
        cv = self.element_corner_values(quantity)[self._leaf_pos[leaf]]
        out[ok] = np.einsum("nk,nkc->nc", w, cv)
        return out


def point_values(scene, h, leaves, values, threads=1):
    """A function (nodes (m,), uv (m, 2)) -> (m, C): ``values`` (L, C) of the ``leaves`` (L,)
    reconstructed at points of the sides (a surface node each lies in, its side root or one
    below, and barycentrics on the side's triangle), as
    ``HierarchicalSolution.sample`` reconstructs them (welded corners, linear in each leaf)."""
    cells = SimpleNamespace(vertices=h.vertices[leaves], tri=h.tri[leaves], normal=h.normal[leaves],
                            area=h.area[leaves])
    cv = corner_values(weld_corners(scene, cells, np.arange(len(leaves))), values)
    pos = np.full(len(h), -1, np.int64)
    pos[leaves] = np.arange(len(leaves))

    def at(nodes, uv):
        # Chunks of points, each located and interpolated alone (bounded temporaries), on
        # ``threads`` threads.
        def chunk(lo, hi):
            leaf, w = _locate_chunk(h, nodes[lo:hi], uv[lo:hi, 0], uv[lo:hi, 1])
            return np.einsum("nk,nkc->nc", w, cv[pos[leaf]])
        return np.concatenate([np.zeros((0, cv.shape[2]))] + map_chunks(chunk, len(nodes), threads,
                                                                         chunk=LOCATE_CHUNK))
    return at


# Points per chunk of ``locate_leaf``: bounds its temporaries (about 400 bytes a point) whatever
# the number of points (every node's samples at once: 3.2 M points on the 8 x 8 office).
LOCATE_CHUNK = 1 << 18


def locate_leaf(h, node, u, v):
    """Leaf (n,) under barycentrics (u, v) (n,) on each side's triangle of the points, each in
    the surface node ``node`` (n,) (its side root or one below), and the point's
    barycentric weights (n, 3) in that leaf's corners; in chunks of ``LOCATE_CHUNK`` points (each
    point's answer is its own)."""
    node = np.asarray(node, np.int64)
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    n = len(node)
    if n <= LOCATE_CHUNK:
        return _locate_chunk(h, node, u, v)
    leaf, w = np.empty(n, np.int64), np.empty((n, 3))
    for lo in range(0, n, LOCATE_CHUNK):
        hi = min(n, lo + LOCATE_CHUNK)
        leaf[lo:hi], w[lo:hi] = _locate_chunk(h, node[lo:hi], u[lo:hi], v[lo:hi])
    return leaf, w


def _locate_chunk(h, node, u, v):
    """``locate_leaf`` of one chunk of points: (leaf (n,), weights (n, 3))."""
    node = node.copy()
    p = np.stack([u, v], axis=1)
    for _ in range(64):
        ch = h.children[node, 0]
        go = np.flatnonzero((ch >= 0) & (h.kind[node] == SURFACE))
        if go.size == 0:
            break
        w = _weights(h.uv[node[go]], p[go])
        # Midpoint children: corner i's child where its weight is over one half, else the middle.
        pick = np.where(w[:, 0] >= 0.5, 0, np.where(w[:, 1] >= 0.5, 1, np.where(w[:, 2] >= 0.5, 2, 3)))
        node[go] = h.children[node[go], pick]
    w = np.clip(_weights(h.uv[node], p), 0.0, None)
    return node, w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)


def _weights(tri_uv, p):
    """(n, 3) barycentric weights of 2-D points p (n, 2) in triangles tri_uv (n, 3, 2)."""
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    den = np.where(np.abs(den) > 1e-300, den, 1e-300)
    wb = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    wc = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    return np.stack([1.0 - wb - wc, wb, wc], axis=1)
