"""The hierarchy's leaves as a ``core.Solution``: element arrays, corner values, ``sample``.

Elements are the leaf surface nodes. Direct light at texels (``core.incoming_at``) integrates the
emitting sides exactly, as with the two-level mesh; their sides are this solution's patches.
Indirect light at a point is interpolated from the leaf under it (corner reconstruction); where
the lightmap asks for a final gather (small objects, near corners, contacts and gaps) it is the
leaf's links evaluated at the point (``gathered_indirect``).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from .. import formfactors as ffm
from ..gather import _locate
from ..reconstruct import corner_values, weld_corners
from ..solution import Solution
from .tree import SURFACE, evaluate, evaluate_spread


class HierarchicalSolution(Solution):
    """A ``Solution`` whose elements are the leaves of a ``tree.Hierarchy`` (see the module
    docstring); ``links`` are the final links, ``hierarchy`` the tree."""

    def __init__(self, scene, settings, h, links, H_leaf, H_direct, B, stats, caster, caster_all, offset,
                 mesh_scene=None, cmap=None, pushpull=None):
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
        # For the per-point gather: the solve's last sweep machinery (its leaf normalisation) and
        # the reflected radiance of every surface node.
        self._pushpull = pushpull
        self._B_reflected = None if pushpull is None else B - pushpull.pull(pushpull.E[leaves])
        self._gather_state = None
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
        """(N, 3) indirect H at points x (N, 3) with unit normals nx, for the final-gather queries
        of ``core.incoming_at``: at points on a leaf that ``near_gap`` marks (a bright surface
        source close to it, so that its light varies inside the leaf) the leaf's links and its
        surface ancestors' evaluated at the point, plus what the clusters above its side receive
        taken at the point's normal; elsewhere the leaf's value interpolated at the point. (The
        point is found by a short ray back along the normal.)

        Per link r <- s: the solve's visibility V and source term (the reflected radiance of a
        surface source, a cluster's intensity towards r), with the kernel from the point
        (``_point_kernel``), times the leaf's normalisation. Without the solve's sweep machinery
        (a solution made by hand), the leaf's interpolated value everywhere."""
        out = np.zeros((len(x), 3))
        tri, u, v, side = _locate(self, x, nx)
        ok = np.flatnonzero(tri >= 0)
        out[ok] = self._sample_mesh(tri[ok], u[ok], v[ok], side[ok], "indirect")
        if self._pushpull is None:
            return out
        h = self.hierarchy
        node = self._root_of[2 * tri[ok] + (side[ok] < 0)]
        ok, root = ok[node >= 0], node[node >= 0]
        leaf, _ = locate_leaf(h, root, u[ok], v[ok])
        near = self._near_leaves()[leaf]
        ok, root, leaf = ok[near], root[near], leaf[near]
        if ok.size == 0:
            return out
        g = self._gather_links()
        xs, ns = x[ok], nx[ok]
        acc = np.zeros((ok.size, 3))
        # Up each point's chain of surface nodes, leaf to side root, in chunks of link pairs.
        cur, at = leaf, np.arange(ok.size)
        while cur.size:
            a, b = g.start[cur], g.start[cur + 1]
            n = b - a
            if n.any():
                pt = np.repeat(at, n)
                li = g.order[np.repeat(a - np.cumsum(n) + n, n) + np.arange(int(n.sum()))]
                for lo in range(0, pt.size, GATHER_CHUNK):
                    p, l = pt[lo:lo + GATHER_CHUNK], li[lo:lo + GATHER_CHUNK]
                    k = self._point_kernel(xs[p], ns[p], l, g)
                    for c in range(3):
                        acc[:, c] += np.bincount(p, k * g.X[l, c], minlength=ok.size)
            up = cur >= h.n_roots
            cur, at = h.parent[cur[up]], at[up]
        # What the clusters above each side root receive, at the point's normal.
        par = h.parent[root]
        cl = np.flatnonzero(par >= 0)
        if cl.size:
            acc[cl] += evaluate_spread(g.Q[par[cl]], g.S[par[cl]], ns[cl])
        out[ok] = acc * self._pushpull.leaf_scale[self._leaf_pos[leaf]][:, None]
        return out

    def _gather_links(self):
        """The per-point gather's state, made once: source terms X (L, 3) of the reflected
        radiance, the surface-receiver links by receiver (order (l,), start (N + 1,)), the binned
        light Q (N, 18, 3), S (N, 6, 3) every cluster receives with its ancestors', and each
        link's cap 1 / P_s (a cluster source's projected area towards the receiver)."""
        if self._gather_state is None:
            pp, L, h = self._pushpull, self.links, self.hierarchy
            X = pp.source_terms(self._B_reflected)
            H_own, Q, S = pp.gather(self._B_reflected)
            pp.push(H_own, Q, S)                      # accumulates Q and S down the clusters
            surf = np.flatnonzero(pp.surf_rcv)
            order = surf[np.argsort(L.rcv[surf], kind="stable")]
            start = np.searchsorted(L.rcv[order], np.arange(len(h) + 1))
            P_s = np.where(h.kind[L.src] == SURFACE, 1.0, np.maximum(evaluate(h.moments[L.src], -L.w), 1e-300))
            self._gather_state = SimpleNamespace(X=X, Q=Q, S=S, order=order, start=start, cap=1.0 / P_s)
        return self._gather_state

    def _point_kernel(self, x, nx, l, g):
        """(m,) kernel of links l (m,) from points x (m, 3) with unit normals nx (m, 3), times the
        link's V: for a surface source the disk formula at its centre, or within three of its
        radii Lambert's exact form factor clipped to the horizon (0 behind its side); for a
        cluster cos / (pi d^2) of its centre, at most the link's cap (as the solve caps it)."""
        h, L = self.hierarchy, self.links
        s = L.src[l]
        d = h.centre[s] - x
        d2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
        cos_r = np.maximum(np.einsum("ij,ij->i", d, nx), 0.0)
        surf = h.kind[s] == SURFACE
        cos_s = np.where(surf, np.maximum(-np.einsum("ij,ij->i", d, h.normal[s]), 0.0), 1.0)
        A = h.area[s]
        k = np.where(surf, cos_r * cos_s / d2 * A / (np.pi * d2 + A),
                     np.minimum(cos_r / (np.pi * d2 * np.sqrt(d2)), g.cap[l]))
        near = np.flatnonzero(surf & (cos_s > 0) & (d2 < 9.0 * h.radius[s] ** 2))
        if near.size:
            k[near] = ffm.lambert_clipped(h.vertices[s[near]] - x[near][:, None, :], nx[near])
        return k * L.V[l]

    def near_gap(self, positions, normals, reach=None) -> np.ndarray:
        """(N,) bool: points (N, 3) with unit normals (N, 3) on a leaf that has, or whose surface
        ancestors have, a link from a bright surface source within three times their radii's sum
        (``links.close_pair``; bright: reflecting more than twice the leaves' area-weighted mean):
        the ceiling over a light 1 cm under it, the floor under a lit shelf. There the light varies
        inside the leaf, and ``gathered_indirect`` keeps its shape. (``reach`` is not used: the
        links say where.)"""
        out = np.zeros(len(positions), bool)
        if self._pushpull is None:
            return out
        near = self._near_leaves()
        tri, u, v, side = _locate(self, positions, normals)
        ok = np.flatnonzero(tri >= 0)
        node = self._root_of[2 * tri[ok] + (side[ok] < 0)]
        ok, node = ok[node >= 0], node[node >= 0]
        if ok.size:
            leaf, _ = locate_leaf(self.hierarchy, node, u[ok], v[ok])
            out[ok] = near[leaf]
        return out

    def _near_leaves(self):
        """(N,) bool, made once: surface nodes with, or under a surface ancestor with, a link from a
        bright surface source within three times their radii's sum (see ``near_gap``)."""
        if getattr(self, "_near_leaf", None) is None:
            h, L = self.hierarchy, self.links
            refl = np.maximum(self._B_reflected, 0.0) @ np.array([0.2126, 0.7152, 0.0722])
            lv = self._leaves
            mean = np.average(refl[lv], weights=np.maximum(h.area[lv], 1e-300))
            s, r = L.src, L.rcv
            cand = np.flatnonzero((h.kind[s] == SURFACE) & (h.kind[r] == SURFACE) & (refl[s] > 2.0 * mean))
            dist = np.linalg.norm(h.centre[s[cand]] - h.centre[r[cand]], axis=1)
            mark = np.zeros(len(h), bool)
            mark[r[cand[dist < 3.0 * (h.radius[s[cand]] + h.radius[r[cand]])]]] = True
            # Down the surface nodes: a node is marked if its surface parent is.
            for nodes in h.by_depth():
                sub = nodes[(h.kind[nodes] == SURFACE) & (h.parent[nodes] >= 0)]
                sub = sub[h.kind[h.parent[sub]] == SURFACE]
                mark[sub] |= mark[h.parent[sub]]
            self._near_leaf = mark
        return self._near_leaf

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


def point_values(scene, h, leaves, values):
    """A function (roots (m,), uv (m, 2)) -> (m, C): ``values`` (L, C) of the ``leaves`` (L,)
    reconstructed at points of the sides (side root node, barycentrics on its triangle), as
    ``HierarchicalSolution.sample`` reconstructs them (welded corners, linear in each leaf)."""
    cells = SimpleNamespace(vertices=h.vertices[leaves], tri=h.tri[leaves], normal=h.normal[leaves],
                            area=h.area[leaves])
    cv = corner_values(weld_corners(scene, cells, np.arange(len(leaves))), values)
    pos = np.full(len(h), -1, np.int64)
    pos[leaves] = np.arange(len(leaves))

    def at(roots, uv):
        # Chunks of points, each located and interpolated alone (bounded temporaries).
        out = np.empty((len(roots), cv.shape[2]))
        for lo in range(0, len(roots), LOCATE_CHUNK):
            hi = min(len(roots), lo + LOCATE_CHUNK)
            leaf, w = locate_leaf(h, roots[lo:hi], uv[lo:hi, 0], uv[lo:hi, 1])
            out[lo:hi] = np.einsum("nk,nkc->nc", w, cv[pos[leaf]])
        return out
    return at


# (point, link) pairs per chunk of the per-point gather (bounds its temporaries, about 1 kB a pair).
GATHER_CHUNK = 1 << 16

# Points per chunk of ``locate_leaf``: bounds its temporaries (about 400 bytes a point) whatever
# the number of points (every node's samples at once: 3.2 M points on the 8 x 8 office).
LOCATE_CHUNK = 1 << 18


def locate_leaf(h, node, u, v):
    """Leaf (n,) under barycentrics (u, v) (n,) of each root side ``node`` (n,), and the point's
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
