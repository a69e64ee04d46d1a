"""The scene's hierarchy: clusters above the triangle sides, each side's subdivision below.

One node index space holds both kinds. Surface nodes are pieces of one triangle side (the side's
root is the whole triangle; a surface node splits into its four midpoint children on demand).
Cluster nodes form a binary bounding-volume tree over the side roots, built top-down by median
splits of the roots' centroids along each group's longest axis, one level of the tree at a time
with array operations (no per-node Python).

Per node (N): kind (N,) int8 (CLUSTER | SURFACE), centre (N, 3) m (area-weighted centroid),
radius (N,) m (bounding sphere about the centre), area (N,) m^2 (sum over the node's sides),
parent (N,) (-1 at the root), depth (N,), children (N, 4) (-1 padded; clusters have 2, split
surfaces 4). Surface nodes also have tri (N,) input triangle, side (N,) +1 / -1, vertices
(N, 3, 3) m, normal (N, 3) (the side's, unit), uv (N, 3, 2) barycentrics of the corners on their
triangle. Every node has ``moments`` (N, 18) of its sides' projected area (``basis``) and
``samples`` (N, K, 3) points on its surfaces with their normals ``sample_normal`` (N, K, 3), for
visibility rays, and where each lies: ``sample_root`` (N, K) the root node of its side and
``sample_uv`` (N, K, 2) its barycentrics on that triangle (to look up the radiance there).
Surface nodes keep ``side_root`` (N,), the root of their side.
"""

from __future__ import annotations

import numpy as np

from .. import mesh as meshm
from ..sampling import norm3, square_to_triangle, stratified_pattern

CLUSTER, SURFACE = 0, 1
K_SAMPLES = 8          # stored sample points per node (visibility rays pick among them)


N_BINS = 6                 # orientation bins of the projected-area representation
N_MOMENTS = 3 * N_BINS


def bin_of(n: np.ndarray) -> np.ndarray:
    """(N,) orientation bin of unit vectors n (N, 3): 2 x dominant axis + (its component < 0)."""
    a = np.argmax(np.abs(n), axis=1)
    return 2 * a + (n[np.arange(len(n)), a] < 0)


def basis(w: np.ndarray) -> np.ndarray:
    """(N, 18) unit vectors w (N, 3) placed in their orientation bin (6 bins x 3 components).

    A set of sides with normals n_k and areas A_k projects sum_k A_k max(0, n_k.w) towards w.
    Grouping the sides by orientation bin (the dominant axis of the normal, with its sign) and
    summing each group's vector area a_b = sum A_k n_k, the projection is sum_b max(0, a_b.w):
    exact while the sides of one bin are all on the same side of w's horizon (always, for sides
    of one normal per bin: walls, floors, boxes at any rotation about one axis; a wall's two
    sides fall in opposite bins). Linear in the members, so a cluster's ``moments`` (its vector
    areas, flattened) are the sum of its children's. The same form accumulates a cluster's
    incoming light by direction (``solver``), evaluated at each member's normal.
    """
    w = np.asarray(w, np.float64)
    out = np.zeros((len(w), N_BINS, 3))
    out[np.arange(len(w)), bin_of(w)] = w
    return out.reshape(len(w), N_MOMENTS)


def evaluate(m: np.ndarray, w: np.ndarray) -> np.ndarray:
    """m (N, 18[, C]) binned vectors at unit directions w (N, 3) -> (N[, C]): sum_b max(0, m_b.w)."""
    if m.ndim == 3:
        d = np.einsum("nbdc,nd->nbc", m.reshape(len(m), N_BINS, 3, m.shape[2]), w)
    else:
        d = np.einsum("nbd,nd->nb", m.reshape(len(m), N_BINS, 3), w)
    return np.maximum(d, 0.0).sum(axis=1)


def evaluate_spread(m: np.ndarray, s: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Incoming light binned as vectors m (N, 18, C) with per-bin scalar sums s (N, 6, C), at unit
    normals w (N, 3) -> (N, C): sum over bins of the clamped-cosine response to each bin's light.

    A bin holding light from directions w_i with weights q_i has V = sum q_i w_i and S = sum q_i;
    a surface of normal n receives sum q_i max(0, n . w_i). ``evaluate`` takes max(0, n . V), exact
    only while every w_i of the bin lies on the same side of the surface's horizon: light spread
    over a wide cone (a floor under a plant, a wall beside a monitor) reaches a surface tilted
    across it through the part of the cone above its horizon, which the vector sum cancels (on
    random normals, 13 % low under a uniform hemisphere, 17 % under a uniform sphere, up to all
    of it at a surface perpendicular to the bin's axis). Here each bin's light is taken as a
    uniform cap about V's direction whose mean cosine |V| / S = (1 + cos a) / 2 gives its
    half-angle a: with u = n . V / |V|, the response is |V| u where the cap is wholly above the
    horizon (u >= sin a), 0 wholly below (u <= -sin a), and |V| (u + sin a)^2 / (4 sin a) between
    (value and slope continuous). A collimated bin (|V| = S) is ``evaluate``'s. Measured over
    random normals against the exact sum: within 1.3 % on average and 1.5-3.3 % RMS per surface
    for caps of 30 and 60 degrees, a hemisphere, a tilted hemisphere, a sphere and two caps.
    """
    n, C = len(m), m.shape[2]
    V = m.reshape(n, N_BINS, 3, C)
    Vn = np.sqrt(np.einsum("nbdc,nbdc->nbc", V, V))                                      # (N, 6, C)
    d = np.einsum("nbdc,nd->nbc", V, w)
    u = d / np.maximum(Vn, 1e-300)
    ca = np.clip(2.0 * Vn / np.maximum(s, 1e-300) - 1.0, -1.0, 1.0)
    sa = np.sqrt(np.maximum(1.0 - ca * ca, 0.0))
    soft = (u + sa) ** 2 / np.maximum(4.0 * sa, 1e-300)
    h = np.where(u >= sa, u, np.where(u <= -sa, 0.0, soft))
    return (Vn * h).sum(axis=1)


def magnitude(m: np.ndarray) -> np.ndarray:
    """(N[, C]) sum over bins of |m_b|: the projected area (or intensity) bound in any direction."""
    if m.ndim == 3:
        return np.linalg.norm(m.reshape(len(m), N_BINS, 3, m.shape[2]), axis=2).sum(axis=1)
    return norm3(m.reshape(len(m), N_BINS, 3)).sum(axis=1)


class Hierarchy:
    """Clusters and surface nodes of a scene's active triangle sides (see the module docstring).

    Build with ``Hierarchy.build(scene, tris, signs, rng)``; split surfaces with ``split``.
    ``n_roots`` side roots come first (node i < n_roots is side (tris[i], signs[i])), then the
    clusters (the last cluster built is ``root``), then surface children in the order made.
    """

    def __init__(self):
        self._n = 0
        self._cap = 0

    # -- storage -----------------------------------------------------------------------------

    _FIELDS = dict(kind=((), np.int8, 0), centre=((3,), np.float64, 0.0), radius=((), np.float64, 0.0),
                   area=((), np.float64, 0.0), parent=((), np.int64, -1), depth=((), np.int64, 0),
                   children=((4,), np.int64, -1), tri=((), np.int64, -1), side=((), np.int8, 0),
                   vertices=((3, 3), np.float64, 0.0), normal=((3,), np.float64, 0.0),
                   uv=((3, 2), np.float64, 0.0), moments=((N_MOMENTS,), np.float64, 0.0),
                   samples=((K_SAMPLES, 3), np.float64, 0.0), sample_normal=((K_SAMPLES, 3), np.float64, 0.0),
                   sample_root=((K_SAMPLES,), np.int64, -1), sample_uv=((K_SAMPLES, 2), np.float64, 0.0),
                   side_root=((), np.int64, -1), edge=((), np.float64, 0.0))

    def _grow(self, n_new: int) -> np.ndarray:
        """Reserve ``n_new`` nodes; returns their indices."""
        need = self._n + n_new
        if need > self._cap:
            cap = max(need, int(self._cap * 1.5) + 1024)
            for name, (shape, dtype, fill) in self._FIELDS.items():
                arr = np.full((cap,) + shape, fill, dtype)
                if self._cap:
                    arr[:self._n] = getattr(self, "_" + name)[:self._n]
                setattr(self, "_" + name, arr)
            self._cap = cap
        idx = np.arange(self._n, need)
        self._n = need
        return idx

    def __len__(self) -> int:
        return self._n

    def __getattr__(self, name):
        # Node arrays are views of the first len(self) rows of their storage.
        if name in Hierarchy._FIELDS:
            return self.__dict__["_" + name][:self.__dict__["_n"]]
        raise AttributeError(name)

    # -- construction ------------------------------------------------------------------------

    @classmethod
    def build(cls, scene, tris, signs, rng) -> "Hierarchy":
        """The hierarchy of sides (tris (S,), signs (S,) +1 / -1) of ``scene``: roots, then clusters."""
        h = cls()
        tris = np.asarray(tris, np.int64)
        signs = np.asarray(signs, np.int8)
        S = len(tris)
        if S == 0:
            raise ValueError("hierarchy: expected at least one triangle side, got none")
        roots = h._grow(S)
        uv = np.broadcast_to(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), (S, 3, 2))
        h._set_surfaces(scene, roots, tris, signs, uv, depth=np.zeros(S, np.int64), side_root=roots)
        h.n_roots = S
        h._build_clusters(roots, rng)
        h._set_depths()
        return h

    def _set_surfaces(self, scene, idx, tris, signs, uv, depth, side_root):
        """Fill surface nodes ``idx`` from their triangle, side, corner barycentrics uv (n, 3, 2)
        and the root node of their side (n,)."""
        corners = scene.corners[tris]                                    # (n, 3, 3)
        w = np.concatenate([1.0 - uv.sum(axis=2, keepdims=True), uv], axis=2)   # (n, 3 corners, 3 weights)
        verts = np.einsum("nkj,njd->nkd", w, corners)
        n = scene.normals[tris] * signs[:, None].astype(np.float64)
        area = scene.areas[tris] * np.abs(np.linalg.det(np.concatenate([uv, np.ones((len(idx), 3, 1))], axis=2)))
        centre = verts.mean(axis=1)
        self._kind[idx] = SURFACE
        self._tri[idx] = tris
        self._side[idx] = signs
        self._uv[idx] = uv
        self._vertices[idx] = verts
        self._normal[idx] = n
        self._area[idx] = area
        self._centre[idx] = centre
        self._radius[idx] = np.linalg.norm(verts - centre[:, None], axis=2).max(axis=1)
        self._edge[idx] = meshm.longest_edge(verts)
        self._depth[idx] = depth
        self._moments[idx] = area[:, None] * basis(n)
        # Stratified points over the piece, the same pattern for every node (cheap, order-free).
        bary = _SAMPLE_BARY                                              # (K, 3)
        self._samples[idx] = np.einsum("kj,njd->nkd", bary, verts)
        self._sample_normal[idx] = n[:, None, :]
        self._side_root[idx] = side_root
        self._sample_root[idx] = np.asarray(side_root)[:, None]
        self._sample_uv[idx] = np.einsum("kj,njd->nkd", bary, uv)

    def _build_clusters(self, roots, rng) -> int:
        """Binary tree over ``roots``: median splits along each group's longest axis, level by level.

        Each level's groups are contiguous ranges [start, end) of one permutation of the roots; a
        group of one root is that root, a larger one becomes a cluster whose two halves (after
        sorting the group along its longest centroid axis) are the next level's groups.
        Returns the root node.
        """
        order = roots.copy()
        st, en = np.array([0]), np.array([len(order)])
        par, slot = np.array([-1]), np.array([0])
        root = None
        while st.size:
            # The groups' nodes: single roots as they are, new clusters for the rest.
            single = (en - st) == 1
            nodes = np.empty(len(st), np.int64)
            nodes[single] = order[st[single]]
            big = np.flatnonzero(~single)
            if big.size:
                nodes[big] = self._grow(big.size)
                self._kind[nodes[big]] = CLUSTER
            if root is None:
                root = int(nodes[0])
            has_p = par >= 0
            self._parent[nodes[has_p]] = par[has_p]
            self._children[par[has_p], slot[has_p]] = nodes[has_p]
            if big.size == 0:
                break
            # Sort every cluster's range along its longest centroid axis, then halve it.
            bs, be = st[big], en[big]
            lens = be - bs
            offs = np.r_[0, np.cumsum(lens)[:-1]]
            seg = np.repeat(np.arange(big.size), lens)
            pos = np.repeat(bs - offs, lens) + np.arange(int(lens.sum()))
            c = self.centre[order[pos]]
            extent = np.maximum.reduceat(c, offs, axis=0) - np.minimum.reduceat(c, offs, axis=0)
            key = c[np.arange(len(pos)), np.argmax(extent, axis=1)[seg]]
            order[pos] = order[pos[np.lexsort((key, seg))]]
            mid = bs + lens // 2
            st, en = np.concatenate([bs, mid]), np.concatenate([mid, be])
            par = np.concatenate([nodes[big], nodes[big]])
            slot = np.concatenate([np.zeros(big.size, np.int64), np.ones(big.size, np.int64)])
        self.root = root
        self._aggregate_clusters(rng)
        return root

    def _set_depths(self):
        """depth of every node from its parent's, top down (parents are made before children)."""
        order = self._topological()
        for lvl in order[1:]:
            self._depth[lvl] = self._depth[self._parent[lvl]] + 1

    def _topological(self) -> list:
        """Node index arrays by depth from the root (BFS levels)."""
        levels = [np.array([self.root])]
        while True:
            ch = self.children[levels[-1]].reshape(-1)
            ch = ch[ch >= 0]
            if ch.size == 0:
                return levels
            levels.append(ch)

    def _aggregate_clusters(self, rng):
        """Cluster geometry from the children, bottom up: area, centre, radius, moments, samples."""
        levels = self._topological()
        for nodes in reversed(levels):
            cl = nodes[self.kind[nodes] == CLUSTER]
            if cl.size == 0:
                continue
            ch = self.children[cl]                                 # (n, 4)
            ok = ch >= 0
            chs = np.where(ok, ch, 0)
            a = np.where(ok, self.area[chs], 0.0)
            A = a.sum(axis=1)
            self._area[cl] = A
            cen = np.einsum("nk,nkd->nd", a, self.centre[chs]) / np.maximum(A, 1e-300)[:, None]
            self._centre[cl] = cen
            reach = np.linalg.norm(self.centre[chs] - cen[:, None], axis=2) + self.radius[chs]
            self._radius[cl] = np.where(ok, reach, 0.0).max(axis=1)
            self._edge[cl] = 2.0 * self._radius[cl]
            self._moments[cl] = np.einsum("nk,nkm->nm", ok.astype(np.float64), self.moments[chs])
            self._draw_samples(cl, a, rng)

    def _draw_samples(self, nodes, weight, rng):
        """Give ``nodes`` K samples (points, normals, and where they lie: side root and
        barycentrics) drawn from their children's with probability ``weight`` (n, 4)."""
        ch = self.children[nodes]
        chs = np.where(ch >= 0, ch, 0)
        p = np.where(ch >= 0, weight, 0.0)
        p = p / np.maximum(p.sum(axis=1, keepdims=True), 1e-300)
        pick = _draw(p, K_SAMPLES, rng)                            # (n, K) child slot
        which = rng.integers(0, K_SAMPLES, size=pick.shape)
        src = chs[np.arange(len(nodes))[:, None], pick]
        for name in ("samples", "sample_normal", "sample_root", "sample_uv"):
            getattr(self, "_" + name)[nodes] = getattr(self, name)[src, which]

    # -- subdivision -------------------------------------------------------------------------

    def split(self, scene, nodes) -> np.ndarray:
        """Split surface nodes ``nodes`` (W,) without children into four midpoint children each.

        Returns the new node indices (4W,), children of nodes[i] at 4i..4i+3.
        """
        nodes = np.asarray(nodes, np.int64)
        nodes = nodes[(self.kind[nodes] == SURFACE) & (self.children[nodes, 0] < 0)]
        if nodes.size == 0:
            return nodes
        new = self._grow(4 * len(nodes))
        child_uv = meshm.children(self.uv[nodes])                     # (4W, 3, 2)
        self._set_surfaces(scene, new, np.repeat(self.tri[nodes], 4), np.repeat(self.side[nodes], 4), child_uv,
                           depth=np.repeat(self.depth[nodes] + 1, 4), side_root=np.repeat(self.side_root[nodes], 4))
        self._parent[new] = np.repeat(nodes, 4)
        self._children[nodes] = new.reshape(-1, 4)
        return new

    def truncate(self, n: int) -> None:
        """Take back every split made since the tree had ``n`` nodes: the nodes from n on are
        dropped (their rows back to their fill values) and the nodes they split lose their
        children."""
        if n >= self._n:
            return
        for name, (_, _, fill) in self._FIELDS.items():
            getattr(self, "_" + name)[n:self._n] = fill
        ch = self._children[:n]
        ch[ch >= n] = -1
        self._n = n

    def leaves(self) -> np.ndarray:
        """(L,) surface nodes without children."""
        return np.flatnonzero((self.kind == SURFACE) & (self.children[:, 0] < 0))

    def by_depth(self) -> list:
        """[(nodes at depth d)] for d = 0, 1, ..., every node once."""
        d = self.depth
        order = np.argsort(d, kind="stable")
        bounds = np.searchsorted(d[order], np.arange(int(d.max()) + 2))
        return [order[bounds[i]:bounds[i + 1]] for i in range(len(bounds) - 1)]


def _draw(p, K, rng):
    """(n, K) indices drawn from each row's distribution p (n, m)."""
    cdf = np.cumsum(p, axis=1)
    cdf[:, -1] = 1.0
    u = rng.random((len(p), K))
    return np.minimum((u[:, :, None] > cdf[:, None, :]).sum(axis=2), p.shape[1] - 1)


def _sample_pattern(K):
    """(K, 3) barycentric weights of K stratified, fixed points inside a triangle, ordered so
    that the first K / 2 are spread over it with their mean near the centroid (a node's direct
    light and probe rays use the first few: in stratum order they leaned towards one corner)."""
    from itertools import combinations

    uv = square_to_triangle(stratified_pattern(K))
    bary = np.concatenate([1.0 - uv.sum(axis=1, keepdims=True), uv], axis=1)

    def lean(c):
        # Distance of the subset's mean from the centroid, less a fifth of its closest pair's distance.
        pts = bary[list(c)]
        close = min(np.linalg.norm(pts[i] - pts[j]) for i, j in combinations(range(len(c)), 2))
        return np.abs(pts.mean(axis=0) - 1.0 / 3.0).sum() - 0.2 * close

    first = list(min(combinations(range(K), K // 2), key=lean))
    return bary[first + [i for i in range(K) if i not in first]]


_SAMPLE_BARY = _sample_pattern(K_SAMPLES)
