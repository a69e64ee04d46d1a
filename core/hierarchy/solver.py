"""Gathering over links with push-pull (Hanrahan, Salzman & Aupperle 1991), one sweep as arrays.

A sweep, given every surface node's radiance B (N, C):
  * source terms X (L, C): B_s for a surface source; for a cluster source its radiant intensity
    towards the receiver, I_s(-w): the sum of its radiance moments M_s (``cluster_moments``)
    dotted with -w over the orientation bins whose vector area faces -w (fixed per link by the
    geometry, so the sweep is one product per link), clamped at 0;
  * gather: a surface receiver adds k X to its H (H = irradiance / pi); a cluster receiver adds
    k X basis(w) to its binned form Q (N, 18, C) of incoming light (``tree.basis``) and k X to
    the bin's sum S (N, 6, C); from a surface source, the triangle's vector form factor and solid
    angle / pi from the cluster's centre (times V) stand for k w and k;
  * push, top down: a cluster's Q and S go to its children; a surface under a cluster takes Q at
    its normal, each bin spread as its S says (``tree.evaluate_spread``); a surface's H goes to
    its children;
  * at the leaves B = E + rho (H + H_lights); pull, bottom up: a surface's B is the area-weighted
    mean of its children's.
Plain sweeps from B = E converge like the scene's albedo to the power of the sweep count;
``PushPull.solve`` starts each sweep from the best mix of the last few (Anderson acceleration).
"""

from __future__ import annotations

import numpy as np

from ..formfactors import vector_factor
from ..raycast import thread_pool
from .tree import CLUSTER, N_BINS, N_MOMENTS, SURFACE, bin_of, evaluate_spread

ANDERSON_DEPTH = 6   # past sweeps combined (2 x (ANDERSON_DEPTH + 1) leaf arrays kept)


class PushPull:
    """The sweep machinery of one hierarchy and its links (precomputed index structure)."""

    def __init__(self, h, links, emission, reflectance):
        """emission, reflectance (N, C): per surface node (clusters' rows ignored)."""
        self.h, self.links = h, links
        self.N = len(h)
        self.E, self.rho = emission, reflectance
        rcv, src = links.rcv, links.src
        self.surf_src = h.kind[src] == SURFACE
        self.surf_rcv = h.kind[rcv] == SURFACE
        # Cluster receivers add X g into the bin of g, three entries of Q per link, and X g_s into
        # the bin's scalar sum S (N, 6, C): g = k w and g_s = k for a cluster source; for a surface
        # source, whose triangle may fill a wide cone seen from the cluster (the floor under a
        # plant), its vector form factor and solid angle / pi from the cluster's centre, times V
        # (``formfactors.vector_factor``: the same k w and k for a small, far source).
        cr = np.flatnonzero(~self.surf_rcv)
        self._cr = cr
        # Q and S have rows for the clusters only (half the nodes; the sweep's largest buffers):
        # row cpos[node] of a cluster node.
        clusters = np.flatnonzero(h.kind == CLUSTER)
        self.n_clusters = len(clusters)
        cpos = np.full(self.N, -1, np.int64)
        cpos[clusters] = np.arange(len(clusters))
        g = links.k[cr][:, None] * links.w[cr]
        g_s = links.k[cr].copy()
        ss = np.flatnonzero(self.surf_src[cr])
        if ss.size:
            l = cr[ss]
            phi, omega = vector_factor(h.vertices[src[l]] - h.centre[rcv[l]][:, None, :])
            g[ss] = links.V[l][:, None] * phi
            g_s[ss] = links.V[l] * omega / np.pi
        b = bin_of(np.where(np.any(g != 0, axis=1)[:, None], g, links.w[cr]))
        col = 3 * b[:, None] + np.arange(3)[None, :]                          # (l, 3)
        self._q_index = (cpos[links.rcv[cr]][:, None] * N_MOMENTS + col).reshape(-1)
        self._s_index = cpos[links.rcv[cr]] * N_BINS + b
        self._q_weight = g.reshape(-1)
        self._s_weight = g_s
        self._sr = np.flatnonzero(self.surf_rcv)
        self._sr_rcv = rcv[self._sr]
        self._index = {}
        self.levels = h.by_depth()
        # The clusters of each level with their two children, deepest last (their moments are
        # summed bottom up).
        self._cluster_levels = []
        for lvl in self.levels:
            cl = lvl[h.kind[lvl] == CLUSTER]
            self._cluster_levels.append((cl, h.children[cl, 0], h.children[cl, 1]))
        # Each level below the root for ``push``: (clusters under a cluster and their parents, as
        # rows of Q and S; surfaces under a cluster, their parents' rows of Q and S and their
        # normals; surfaces under a surface, their parents).
        self._push_levels = []
        for nodes in self.levels[1:]:
            pc = h.kind[h.parent[nodes]] == CLUSTER
            a, b = nodes[pc], nodes[~pc]
            ac, asf = a[h.kind[a] == CLUSTER], a[h.kind[a] == SURFACE]
            self._push_levels.append((cpos[ac], cpos[h.parent[ac]], asf, cpos[h.parent[asf]], h.normal[asf], b,
                                      h.parent[b]))
        self._M = {}                                  # moments buffers by (buffer, channels)
        self.threads = 1                              # for ``leaf_light``'s channels
        self.leaves = h.leaves()
        self.is_leaf = np.zeros(self.N, bool)
        self.is_leaf[self.leaves] = True
        # Cluster sources: I_s(-w) = D . M_s, D (l, 18) holding -w in each bin whose vector area
        # faces it (``tree.evaluate`` with the bins' signs taken from the geometry).
        cs = np.flatnonzero(~self.surf_src)
        self._cs = cs
        self._cs_src = src[cs]
        wn = -links.w[cs]
        faces = np.einsum("nbd,nd->nb", h.moments[src[cs]].reshape(-1, N_BINS, 3), wn) > 0
        # (l, 1, 18): one row vector per link, for a stacked matrix product with its M_s (18, C).
        self._cs_dir = (faces[:, :, None] * wn[:, None, :]).reshape(-1, 1, N_MOMENTS)
        self.any_cluster_src = bool(cs.size)
        # Per-leaf factor on the gathered light (``normalise``); 1 until set.
        self.leaf_scale = np.ones(len(self.leaves))
        # The leaves whose light some link carries (they, an ancestor or a cluster above them is
        # a link's source): the sweeps' convergence is measured on their power.
        sends = np.zeros(self.N, bool)
        sends[src] = True
        for nodes in self.levels[1:]:
            sends[nodes] |= sends[h.parent[nodes]]
        self.exchanges = sends[self.leaves]

    def normalise(self, enclosed):
        """Make the form factors of every leaf that probe rays found ``enclosed`` (Lv,) bool (a
        closed room) sum to 1, where they are within 20-25 % of it: furnace-exact closed rooms.

        The sum is one gather of radiance 1 from every surface. It departs from 1 because each
        link's kernel is evaluated at its receiver's centre (a leaf sees its ancestors' links as
        their centres saw them) and clusters' intensities are second-order expansions.
        """
        ones = np.ones((self.N, 1))
        F_sum = self.push(*self.gather(ones))[self.leaves, 0]
        # Only a kernel error is corrected: enclosed leaves whose links fall far short are buried
        # (under a box), and ones far over inherit partly visible links from coarse ancestors (the
        # ceiling over a light 1 cm under it): both are left as they are.
        scale = np.where(enclosed & (F_sum > 0.8) & (F_sum < 1.25), 1.0 / np.maximum(F_sum, 1e-12), 1.0)
        self.leaf_scale = np.where(F_sum > 0, scale, 1.0)
        return F_sum

    def _indices(self, C):
        """(rows of H_own (n_sr C,), rows of Q_own (3 n_cr C,), rows of S_own (n_cr C,)) in the
        flattened (N C,), (K 18 C,) and (K 6 C,) arrays that ``gather`` adds into (K clusters),
        for C channels (made once per C)."""
        if C not in self._index:
            ch = np.arange(C)
            self._index[C] = ((self._sr_rcv[:, None] * C + ch).reshape(-1),
                              (self._q_index[:, None] * C + ch).reshape(-1),
                              (self._s_index[:, None] * C + ch).reshape(-1))
        return self._index[C]

    def gather(self, B, buffer=0):
        """(H_own (N, C), Q_own (K, 18, C), S_own (K, 6, C)): what each node receives directly
        over its links (a cluster, row ``cpos`` of the K clusters: binned by direction, as
        vectors and as sums). buffer: which of the moments' buffers to use (``cluster_moments``:
        one per thread)."""
        L = self.links
        N, C, K = self.N, B.shape[1], self.n_clusters
        X = self.source_terms(B, buffer)
        KX = X * L.k[:, None]
        # Every channel in one sum: link contributions added per (node, channel) in link order.
        h_rows, q_rows, s_rows = self._indices(C)
        H_own = np.bincount(h_rows, np.take(KX, self._sr, axis=0).reshape(-1), minlength=N * C).reshape(N, C)
        if self._cr.size:
            X_c = np.take(X, self._cr, axis=0)
            q_w = self._q_weight[:, None] * np.repeat(X_c, 3, axis=0)
            Q_own = np.bincount(q_rows, q_w.reshape(-1), minlength=K * N_MOMENTS * C).reshape(K, N_MOMENTS, C)
            S_own = np.bincount(s_rows, (self._s_weight[:, None] * X_c).reshape(-1),
                                minlength=K * N_BINS * C).reshape(K, N_BINS, C)
        else:
            Q_own, S_own = np.zeros((K, N_MOMENTS, C)), np.zeros((K, N_BINS, C))
        return H_own, Q_own, S_own

    def source_terms(self, B, buffer=0):
        """(L, C) what each link's source sends, given every surface node's radiance B (N, C):
        B_s for a surface source, for a cluster its intensity towards the receiver (the module's
        docstring)."""
        # (Rows are gathered with np.take: the same values as indexing, several times faster; the
        # stacked product (l, 1, 18) @ (l, 18, C) is faster than the same sum by einsum.)
        X = np.take(B, self.links.src, axis=0)
        if self.any_cluster_src:
            M = self.cluster_moments(B, buffer)
            X[self._cs] = np.maximum(np.matmul(self._cs_dir, np.take(M, self._cs_src, axis=0))[:, 0], 0.0)
        return X

    def cluster_moments(self, B, buffer=0):
        """(N, 18, C) radiance moments (``links.radiance_moments``) of every cluster and side root;
        the rows of other surface nodes are not kept (a cluster source's intensity needs only
        its own). One buffer per ``buffer`` and channel count, reused by every sweep."""
        h = self.h
        C = B.shape[1]
        M = self._M.get((buffer, C))
        if M is None:
            M = self._M[(buffer, C)] = np.zeros((self.N, N_MOMENTS, C))
        nr = h.n_roots
        M[:nr] = h.moments[:nr][:, :, None] * B[:nr][:, None, :]
        for cl, c0, c1 in reversed(self._cluster_levels):
            if cl.size:
                M[cl] = np.take(M, c0, axis=0) + np.take(M, c1, axis=0)
        return M

    def push(self, H_own, Q_own, S_own):
        """(N, C) H accumulated down to every surface node (its own links plus its ancestors').

        Q_own and S_own (rows: the clusters) are accumulated in place (their rows end as each
        cluster's form with its ancestors'). A surface under a cluster takes the form at its
        normal with each bin's spread (``tree.evaluate_spread``).
        """
        H = H_own.astype(np.float64)          # (a copy; bincount of no links gives integers)
        Q, S = Q_own, S_own
        for ac, p_ac, asf, p_asf, n_asf, b, p_b in self._push_levels:
            # Under a cluster: clusters add its form, surfaces take it at their normal.
            if ac.size:
                Q[ac] += np.take(Q, p_ac, axis=0)
                S[ac] += np.take(S, p_ac, axis=0)
            if asf.size:
                H[asf] += evaluate_spread(np.take(Q, p_asf, axis=0), np.take(S, p_asf, axis=0), n_asf)
            # Under a surface: its H.
            if b.size:
                H[b] += np.take(H, p_b, axis=0)
        return H

    def pull(self, B_leaf_nodes):
        """(N, C) radiance of every surface node from its leaves' (rows of ``leaves``)."""
        h = self.h
        C = B_leaf_nodes.shape[1]
        B = np.zeros((self.N, C))
        B[self.leaves] = B_leaf_nodes
        for nodes in reversed(self.levels):
            inner = nodes[(h.kind[nodes] == SURFACE) & ~self.is_leaf[nodes]]
            if inner.size == 0:
                continue
            ch = h.children[inner]
            a = h.area[ch]
            B[inner] = np.einsum("nk,nkc->nc", a, np.take(B, ch, axis=0)) / np.maximum(a.sum(axis=1), 1e-300)[:, None]
        return B

    def leaf_light(self, B_leaf):
        """(Lv, C) light one sweep gathers at the leaves (H, without the singular lights) from
        the leaves' radiance B_leaf (Lv, C): pull, gather, push, times ``leaf_scale``.

        One channel at a time, each on its own contiguous arrays, the channels on ``threads``
        threads: the 8 x 8 office's sweep took 0.82 s with the three channels interleaved in
        every array, 0.43 s channel by channel on one thread and 0.33 s on two."""
        C = B_leaf.shape[1]
        self._indices(1)                              # (made before the threads share it)

        def channel(c):
            b = np.ascontiguousarray(B_leaf[:, c:c + 1])
            return self.push(*self.gather(self.pull(b), buffer=c))[self.leaves, 0]

        threads = min(int(self.threads), C)
        cols = thread_pool(threads).map(channel, range(C)) if threads > 1 else map(channel, range(C))
        return np.stack(list(cols), axis=1) * self.leaf_scale[:, None]

    def solve(self, H_lights_leaf, tolerance=1e-3, max_sweeps=200, B0=None, progress=None, rate=None):
        """Radiance at the leaves: the fixed point of the sweep B -> E + rho (H_lights + K B), K B
        the light gathered from B (``leaf_light``), by Anderson acceleration. H_lights_leaf (Lv,
        C): singular lights + sky at the leaves; B0 (N, C) or None (start from E + rho H_lights);
        rate: q (below) as an earlier solve of nearly the same links measured it (``self.rate``
        after a solve), or None.

        Returns (H_leaf (Lv, C) incoming, B (N, C) radiance, sweeps, residual, converged): the
        residual is the reflected power still to come, estimated from the last sweep's change,
        over the emitted-plus-lit power of the leaves whose light some link carries (``exchanges``).

        Plain (Jacobi) sweeps converge like q^n, q the largest eigenvalue of rho K (about the
        scene's mean albedo: 20 sweeps for 1e-3 at q = 0.7). Each sweep here starts instead from
        the combination of the last ANDERSON_DEPTH sweeps' results whose changes cancel best
        (Anderson 1965; Walker & Ni 2011: for a linear map, GMRES), per channel, the leaves'
        areas weighing the least squares: about half the sweeps. K is linear but for the clamp of
        cluster sources' intensities and the spread of clusters' light by bin, which this needs
        no linearisation for. What is still to come after the sweep from x is about its change
        times q / (1 - q); q is the largest real eigenvalue of rho K as the recent sweeps saw it
        (their results' differences over their starts'; before there are two, ``rate`` or 0.95),
        kept as ``self.rate``. Leaves no link carries light from (a roof seeing only sky) are
        left out of the reference: their sunlit power is large and reaches nothing.
        """
        lv = self.leaves
        E_l, rho_l = self.E[lv], self.rho[lv]
        A_l = self.h.area[lv]
        b = E_l + rho_l * H_lights_leaf
        x = b.copy() if B0 is None else B0[lv].copy()
        A_x = np.where(self.exchanges, A_l, 0.0)
        ref = float(np.sum(A_x[:, None] * b)) or 1.0
        mix = _Mixing(A_l[:, None] / max(float(A_l.sum()), 1e-300), ANDERSON_DEPTH)
        residual, sweeps, converged = np.inf, 0, False
        best = np.inf
        for sweeps in range(1, max_sweeps + 1):
            H_x = self.leaf_light(x)
            g = b + rho_l * H_x
            f = g - x
            change = float(np.sum(A_x[:, None] * np.abs(f)))
            # A sweep that raised the change well over the best so far restarts from plain sweeps.
            if change > 10.0 * best:
                mix = _Mixing(mix.w, ANDERSON_DEPTH)
            best = min(best, change)
            mix.add(g, f)
            q = mix.rate() if mix.m >= 2 else (0.95 if rate is None else min(max(float(rate), 0.0), 0.95))
            residual = change * q / (1.0 - q) / ref
            if not np.isfinite(residual):
                raise FloatingPointError(f"hierarchical solve diverged at sweep {sweeps} (residual {residual})")
            if progress is not None:
                progress(sweeps, residual)
            if residual < tolerance:
                converged = True
                break
            x = mix.next_start(g, f)
        # The last sweep's result: H and B agree with each other.
        self.rate = q
        H_leaf = H_x + H_lights_leaf
        B = self.pull(b + rho_l * H_x)
        return H_leaf, B, sweeps, residual, converged


class _Mixing:
    """The last ``depth`` sweeps' differences for Anderson mixing (``PushPull.solve``): dG_i and
    dF_i (Lv, C), the changes from one sweep's result g and change f to the next's, and their
    inner products per channel weighted by w (Lv, 1), kept up to date one sweep at a time (each
    sweep adds a row and a column of FF, GG and FG, (C, m, m); FG[i, j] = <dF_i, dG_j>)."""

    def __init__(self, w, depth):
        self.w, self.depth = w, int(depth)
        self.last = None
        self.dG, self.dF = [], []
        self.FF = self.GG = self.FG = None

    @property
    def m(self):
        return len(self.dG)

    def _ip(self, a, b):
        return np.einsum("lc,lc->c", a * self.w, b)

    def add(self, g, f):
        """Take one sweep's result g and change f (Lv, C)."""
        if self.last is not None:
            dg, df = g - self.last[0], f - self.last[1]
            if self.m == self.depth:
                del self.dG[0], self.dF[0]
                self.FF, self.GG, self.FG = (a[:, 1:, 1:] for a in (self.FF, self.GG, self.FG))
            self.dG.append(dg)
            self.dF.append(df)
            m, C = self.m, g.shape[1]
            FF, GG, FG = (np.zeros((C, m, m)) for _ in range(3))
            if m > 1:
                FF[:, :-1, :-1], GG[:, :-1, :-1], FG[:, :-1, :-1] = self.FF, self.GG, self.FG
            for j in range(m):
                FF[:, -1, j] = FF[:, j, -1] = self._ip(df, self.dF[j])
                GG[:, -1, j] = GG[:, j, -1] = self._ip(dg, self.dG[j])
                FG[:, -1, j] = self._ip(df, self.dG[j])
                FG[:, j, -1] = self._ip(self.dF[j], dg)
            self.FF, self.GG, self.FG = FF, GG, FG
        self.last = (g, f)

    def next_start(self, g, f):
        """(Lv, C) the next sweep's start: g minus the differences dG by the weights gamma (per
        channel) whose dF best cancel f (least squares from the normal equations; singular values
        under 1e-10 of the largest dropped: nearly dependent differences near convergence)."""
        if self.m == 0:
            return g
        rhs = np.stack([self._ip(d, f) for d in self.dF], axis=1)                   # (C, m)
        gamma = np.stack([_pinv(self.FF[c]) @ rhs[c] for c in range(len(rhs))])
        out = g.copy()
        for j, d in enumerate(self.dG):
            out -= d * gamma[:, j]
        return out

    def rate(self):
        """The largest real part among the eigenvalues of the m x m map that took the starts'
        differences dX = dG - dF to the results' dG (least squares per channel), clamped to
        [0, 0.95]: the rate at which plain sweeps would still converge."""
        XG = self.GG - self.FG
        XX = XG - np.transpose(self.FG, (0, 2, 1)) + self.FF
        q = max(float(np.linalg.eigvals(_pinv(XX[c]) @ XG[c]).real.max()) for c in range(len(XX)))
        return min(max(q, 0.0), 0.95)


def _pinv(G):
    """Pseudo-inverse of a symmetric Gram matrix, singular values under 1e-10 of the largest
    dropped."""
    return np.linalg.pinv(G, rcond=1e-10, hermitian=True)
