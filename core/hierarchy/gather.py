"""Indirect light at surface points from the links of the leaf under each point: the lightmap's
final gather for the hierarchical solution (samples near contacts, intersection lines, corners
and gaps, where a leaf's mean is not the light at the point).

A point on leaf l receives what the solve gave l, in two parts:
  * over the links of l and of its surface ancestors (surface receivers): each evaluated again
    from the point: the kernel from the point (Lambert's exact point-to-triangle formula for
    close pairs, the disk formula beyond; a cluster's intensity towards the point over d^2), and
    for close pairs the visibility from the point, by rays to the source's stored samples; far
    pairs keep their link's visibility;
  * over its cluster ancestors' links: the light the solve pushes down to l from them (one value
    per leaf; those links are far from l by construction).
The source terms are the solved reflected radiance (emission is direct light, not gathered).
Cost: points x the links on their leaf's chain, and rays for the close ones only.
"""

from __future__ import annotations

import numpy as np

from .. import formfactors as ffm
from .links import close_pair, radiance_moments
from .solver import PushPull
from .tree import N_BINS, N_MOMENTS, SURFACE, K_SAMPLES, evaluate

CHUNK_PAIRS = 400_000   # (point, link) pairs evaluated at once


class PointGather:
    """Gather of reflected light at points from the links of a solved hierarchy.

    h : tree.Hierarchy; links : links.Links (the final ones); B, E (N, 3) radiance and emission of
    every surface node (clusters' rows ignored); leaf_scale (N,) the solve's factor on each leaf's
    gathered light (1 where none); caster : the occluders' RayCaster; offset : ray offset (m).
    """

    def __init__(self, h, links, B, E, leaf_scale, caster, offset):
        self.h, self.links, self.caster, self.offset = h, links, caster, offset
        self.N = len(h)
        R = np.maximum(B - E, 0.0)
        R[h.kind != SURFACE] = 0.0
        self.R = R
        self.M = radiance_moments(h, R)
        self.leaf_scale = leaf_scale
        # The links of each receiver node, contiguous.
        self.order = np.argsort(links.rcv, kind="stable")
        self.start = np.searchsorted(links.rcv[self.order], np.arange(self.N + 1))
        # What the cluster ancestors' links push down to every surface node.
        pp = PushPull(h, links, E, np.zeros_like(E))
        _, Q_own = pp.gather(R)
        self.H_clusters = pp.push(np.zeros_like(R), Q_own)

    def chains(self, leaf):
        """(point (m,), node (m,)): every surface node from each point's leaf (P,) up to its side root."""
        h = self.h
        pts, nodes = [np.arange(len(leaf))], [np.asarray(leaf, np.int64)]
        cur, idx = nodes[0], pts[0]
        while cur.size:
            p = h.parent[cur]
            up = (p >= 0) & (h.kind[np.maximum(p, 0)] == SURFACE)
            cur, idx = p[up], idx[up]
            pts.append(idx)
            nodes.append(cur)
        return np.concatenate(pts), np.concatenate(nodes)

    def __call__(self, leaf, x, nx):
        """(P, 3) indirect H (irradiance / pi) at points x (P, 3) m with unit normals nx (P, 3),
        each on leaf node ``leaf`` (P,)."""
        h, L = self.h, self.links
        P = len(leaf)
        out = self.H_clusters[leaf].copy()
        p_of, node = self.chains(leaf)
        n_links = self.start[node + 1] - self.start[node]
        keep = n_links > 0
        p_of, node, n_links = p_of[keep], node[keep], n_links[keep]
        if node.size == 0:
            return out * self.leaf_scale[leaf][:, None]
        # Expand (point, chain node) into (point, link) pairs, a chunk of pairs at a time.
        ends = np.cumsum(n_links)
        lo = 0
        while lo < len(node):
            hi = int(np.searchsorted(ends, ends[lo] - n_links[lo] + CHUNK_PAIRS, side="right"))
            hi = max(hi, lo + 1)
            cnt = n_links[lo:hi]
            first = self.start[node[lo:hi]]
            within = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            link = self.order[np.repeat(first, cnt) + within]
            pt = np.repeat(p_of[lo:hi], cnt)
            H = self._pairs(pt, link, x, nx)
            for c in range(3):
                out[:, c] += np.bincount(pt, H[:, c], minlength=P)
            lo = hi
        return out * self.leaf_scale[leaf][:, None]

    def _pairs(self, pt, link, x, nx):
        """(m, 3) what each (point, link) pair gives the point."""
        h, L = self.h, self.links
        s, r = L.src[link], L.rcv[link]
        xp, n = x[pt], nx[pt]
        d = h.centre[s] - xp
        dist = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        u = d / dist[:, None]
        cos_x = np.maximum(np.einsum("ij,ij->i", n, u), 0.0)
        k = np.zeros(len(link))
        X = np.zeros((len(link), 3))
        V = L.V[link].copy()
        surf = h.kind[s] == SURFACE
        # Surface sources: the disk formula from the point; Lambert's exact formula and the
        # point's own visibility where the pair is close.
        i = np.flatnonzero(surf)
        X[i] = self.R[s[i]]
        cos_s = np.maximum(-np.einsum("ij,ij->i", h.normal[s[i]], u[i]), 0.0)
        k[i] = cos_x[i] * cos_s * h.area[s[i]] / (np.pi * dist[i] ** 2 + h.area[s[i]])
        close = i[close_pair(h, r[i], s[i], np.linalg.norm(h.centre[s[i]] - h.centre[r[i]], axis=1))]
        if close.size:
            rel = h.vertices[s[close]] - xp[close][:, None, :]
            F = ffm.lambert_clipped(rel, n[close])
            front = np.einsum("ij,ij->i", xp[close] - h.vertices[s[close], 0], h.normal[s[close]]) > 0
            k[close] = np.where(front, F, 0.0)
            V[close] = self._visible(xp[close], n[close], s[close])
        # Cluster sources: their intensity towards the point over d^2, at most the source's
        # radiance over its projected area (F <= 1), as the links' kernel.
        j = np.flatnonzero(~surf)
        if j.size:
            wn = -u[j]
            faces = np.einsum("nbd,nd->nb", h.moments[s[j]].reshape(-1, N_BINS, 3), wn) > 0
            D = (faces[:, :, None] * wn[:, None, :]).reshape(-1, N_MOMENTS)
            X[j] = np.maximum(np.einsum("lk,lkc->lc", D, self.M[s[j]]), 0.0)
            P_s = np.maximum(evaluate(h.moments[s[j]], wn), 1e-300)
            k[j] = np.minimum(cos_x[j] / (np.pi * dist[j] ** 2), 1.0 / P_s)
        return X * (k * V)[:, None]

    def _visible(self, x, n, s):
        """(m,) the visible fraction of surface sources s (m,) from points x (m, 3) with normals
        n (m, 3): rays to the source's stored samples, each counting by the cosines at both ends
        (a sample below the point's horizon carries nothing), as ``links.visibility``."""
        h = self.h
        q = h.samples[s].reshape(-1, 3)
        p = np.repeat(x + self.offset * n, K_SAMPLES, axis=0)
        npn = np.repeat(n, K_SAMPLES, axis=0)
        nq = np.repeat(h.normal[s], K_SAMPLES, axis=0)
        v = q - p
        q = q - self.offset * np.sign(np.einsum("ij,ij->i", nq, v))[:, None] * nq
        blocked = self.caster.occluded_segments(p, q - p, np.full(len(p), 1.0 - 1e-4), threads=self.caster.threads)
        u = v / np.maximum(np.linalg.norm(v, axis=1), 1e-300)[:, None]
        wt = (np.maximum(np.einsum("ij,ij->i", npn, u), 0.0) * np.maximum(-np.einsum("ij,ij->i", nq, u), 0.0)
              ).reshape(-1, K_SAMPLES)
        free = (wt * ~blocked.reshape(-1, K_SAMPLES)).sum(axis=1)
        return np.where(wt.sum(axis=1) > 0, free / np.maximum(wt.sum(axis=1), 1e-300), 0.0)
