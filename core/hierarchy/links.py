"""Links between hierarchy nodes and their refinement by an error oracle (Hanrahan et al. 1991;
clusters as in Smits, Arvo & Greenberg 1994).

A link (r <- s) carries light from source node s to receiver node r. Refinement starts from the
root's link to itself and works on every candidate link of one level at once (arrays, no
per-link Python):
  * a link of a cluster to itself becomes the links among its children (and theirs to
    themselves); a flat surface does not see itself;
  * pairs wholly behind one another's plane carry nothing and are dropped;
  * the oracle estimates the power the link would carry, I_s(-w) P_r(w) / (pi d^2), from the
    source's radiance moments and the receiver's projected area (``tree.basis``), bounded more
    cautiously where the nodes come close (``estimate_links``); a link over ``eps`` is split at
    its larger splittable end;
  * visibility rays between stored sample points of the two ends come first: a wholly occluded
    link that would not split is dropped; a partly occluded one whose estimate is far over
    ``eps`` may split below ``min_edge`` (shadow boundaries, the rim of a light in a gap).
A surface is splittable while its longest edge exceeds ``min_edge``; clusters always are. Links
between unsplittable surfaces that are near take the exact point-to-triangle form factor.

``Links`` holds the final links as arrays (L,): rcv, src, the kernel k (see ``solver``), the
direction w (L, 3) from receiver to source, and V, the visible fraction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import formfactors as ffm
from .. import mesh as meshm
from ..raycast import map_chunks, thread_pool
from ..sampling import norm3
from .tree import CLUSTER, K_SAMPLES, N_MOMENTS, SURFACE, basis, evaluate, magnitude

LUMA = np.array([0.2126, 0.7152, 0.0722])
FINE_LEVELS = 4        # levels below min_edge that links carrying much more than eps may split
FINE_FACTOR = 16.0
UNKNOWN_FACTOR = 0.1   # links of unknown visibility, and cluster links near their other end, are split
                       # while they carry over this x eps


@dataclass
class Links:
    """Final links (L,): rcv, src node ids; k kernel; w (L, 3) unit direction rcv -> src; V visibility."""

    rcv: np.ndarray
    src: np.ndarray
    k: np.ndarray
    w: np.ndarray
    V: np.ndarray

    @classmethod
    def empty(cls) -> "Links":
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros(0))

    def __len__(self) -> int:
        return int(len(self.rcv))

    def take(self, keep) -> "Links":
        return Links(self.rcv[keep], self.src[keep], self.k[keep], self.w[keep], self.V[keep])

    @staticmethod
    def concat(parts) -> "Links":
        parts = [p for p in parts if len(p)]
        if not parts:
            return Links.empty()
        return Links(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("rcv", "src", "k", "w", "V")))


@dataclass
class Oracle:
    """What refinement needs besides the tree: eps (power / pi, in radiance x m^2),
    min_edge (m), near (ratio), rays (visibility rays per link; up to emitter_rays where the
    source emits, ``link_rays``), M_lum (N, 18) luminance radiance moments per node, B_max (N,)
    the largest luminance radiance of a side under each node, emits (N,) bool, max_links, H_rcv
    (N,) luminance H each node is expected to receive, relative (a fraction of it,
    ``tolerance``), src_weight None or (N, K) (``visibility``)."""

    eps: float
    min_edge: float
    near: float
    rays: int
    emitter_rays: int
    M_lum: np.ndarray
    B_max: np.ndarray
    emits: np.ndarray
    max_links: int
    H_rcv: np.ndarray
    relative: float
    src_weight: np.ndarray | None = None

    def tolerance(self, h, r):
        """(n,) the power / pi a link to receivers r (n,) may carry unrefined: eps, or
        ``relative`` of the receiver's own light (area x H_rcv) where that is less, so that a small
        object's light is as well resolved as a wall's (down to eps / 1000)."""
        if self.relative <= 0:
            return np.full(len(r), self.eps)
        own = self.relative * h.area[r] * self.H_rcv[r]
        return np.clip(own, 1e-3 * self.eps, self.eps)


def splittable(h, nodes, min_edge, err=None, eps=None, factor=FINE_FACTOR):
    """(n,) bool: clusters, and surfaces with an edge over ``min_edge``; with ``err`` (n,), also
    surfaces down to min_edge / 2^FINE_LEVELS for links carrying over ``factor`` x ``eps`` (the
    rim of a light 1 cm under a ceiling: there a link's source straddles light and shadow)."""
    ok = (h.kind[nodes] == CLUSTER) | (h.edge[nodes] > min_edge)
    if err is not None:
        ok |= (h.edge[nodes] > min_edge / 2 ** FINE_LEVELS) & (err > factor * eps)
    return ok


def _expand_self(h, nodes):
    """Links among the children of clusters ``nodes`` (and each child's link to itself)."""
    ch = h.children[nodes]                                            # (n, 4)
    a = np.repeat(ch[:, :, None], 4, axis=2)
    b = np.repeat(ch[:, None, :], 4, axis=1)
    ok = (a >= 0) & (b >= 0)
    return a[ok], b[ok]


# Links per chunk of ``estimate_links``: bounds its per-link temporaries (about 1.5 kB a link:
# the nodes' (n, 18) moments, their (n, 3, 3) corners) whatever the number of links.
ESTIMATE_CHUNK = 1 << 17


def estimate_links(h, r, s, M_lum, B_max=None):
    """Geometry and the oracle's power estimate of links r <- s: (w (n, 3), dist (n,), err (n,),
    behind (n,) bool: the pair cannot exchange light, est (n,): err before the inflation).
    Links go in chunks of ``ESTIMATE_CHUNK`` (each link's estimate is its own).

    err is the power / pi the link would carry, I_s(-w) P_r(w) / (pi d^2): the B x F x A of
    Hanrahan et al. (with B_max (N,), the source's intensity taken at its brightest side's
    radiance: a coarse source that holds a bright hidden part, the ceiling over a light, is split
    apart; its samples need not see that part), inflated by
    (d / (d - r_r - r_s))^2 where the nodes come close: then the centre-to-centre estimate no
    longer bounds what their nearest parts exchange (infinite once the bounding spheres meet,
    but never more than the source sends or the receiver could take at the source's radiance).
    """
    n = len(r)
    if n <= ESTIMATE_CHUNK:
        return _estimate_chunk(h, r, s, M_lum, B_max)
    w, dist, err, behind, est = np.empty((n, 3)), np.empty(n), np.empty(n), np.empty(n, bool), np.empty(n)
    for lo in range(0, n, ESTIMATE_CHUNK):
        hi = min(n, lo + ESTIMATE_CHUNK)
        w[lo:hi], dist[lo:hi], err[lo:hi], behind[lo:hi], est[lo:hi] = \
            _estimate_chunk(h, r[lo:hi], s[lo:hi], M_lum, B_max)
    return w, dist, err, behind, est


def _estimate_chunk(h, r, s, M_lum, B_max):
    """``estimate_links`` of one chunk of links r <- s (n,): (w, dist, err, behind, est).
    (Rows of the node arrays are gathered with np.take: the same values as indexing, faster.)"""
    d = np.take(h.centre, s, axis=0) - np.take(h.centre, r, axis=0)
    dist = np.maximum(norm3(d), 1e-9)
    w = d / dist[:, None]
    rs, ss = h.kind[r] == SURFACE, h.kind[s] == SURFACE
    # A one-sided surface sees nothing wholly behind (or in) its plane.
    behind = np.zeros(len(r), bool)
    if rs.any():
        i = np.flatnonzero(rs)
        top = _height_above(h, r[i], s[i])
        behind[i] |= top <= 1e-9 * (h.radius[r[i]] + h.radius[s[i]])
    if ss.any():
        i = np.flatnonzero(ss)
        top = _height_above(h, s[i], r[i])
        behind[i] |= top <= 1e-9 * (h.radius[r[i]] + h.radius[s[i]])
    P_r = np.maximum(evaluate(np.take(h.moments, r, axis=0), w), 0.0)
    P_r = np.where(rs, h.area[r] * np.maximum(np.einsum("ij,ij->i", np.take(h.normal, r, axis=0), w), 0.0), P_r)
    M_s = np.take(M_lum, s, axis=0)
    I_s = np.maximum(evaluate(M_s, -w), 0.0)
    if B_max is not None:
        P_s = np.maximum(evaluate(np.take(h.moments, s, axis=0), -w), 0.0)
        I_s = np.maximum(I_s, B_max[s] * P_s)
    gap = dist - h.radius[r] - h.radius[s]
    # Close pairs: bound with the whole intensity and area (any orientation) over the gap.
    I_all = magnitude(M_s)
    close = gap < dist
    est = I_s * P_r / (np.pi * dist ** 2)
    err = est
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(I_all > 0, I_all * h.area[r] / (np.pi * np.maximum(gap, 0.0) ** 2), 0.0)
    # The bound never exceeds what the pair can exchange at all: all the source sends (I_all),
    # or the receiver's area lit at the source's brightest radiance (F <= 1).
    B_top = I_all / np.maximum(h.area[s], 1e-300) if B_max is None else np.maximum(B_max[s], 0.0)
    bound = np.minimum(bound, np.minimum(I_all, h.area[r] * B_top))
    err = np.where(close & (gap < 0.5 * dist), np.maximum(err, bound), err)
    return w, dist, err, behind, est


def _height_above(h, a, b):
    """(n,) the greatest height of node b above surface a's plane (b's corners if a surface,
    else its bounding sphere)."""
    n, c = np.take(h.normal, a, axis=0), np.take(h.centre, a, axis=0)
    top = np.einsum("ij,ij->i", n, np.take(h.centre, b, axis=0) - c) + h.radius[b]
    sb = h.kind[b] == SURFACE
    if sb.any():
        j = np.flatnonzero(sb)
        top[j] = np.einsum("ikd,id->ik", np.take(h.vertices, b[j], axis=0) - c[j][:, None, :], n[j]).max(axis=1)
    return top


# Rays per batch of links in ``visibility``: bounds its per-ray temporaries (about 300 bytes a
# ray, per thread) whatever the number of links.
VIS_BATCH_RAYS = 1 << 19


def visibility(h, caster, offset, r, s, rays, src_weight=None, return_unknown=False):
    """(n,) visible fraction of links r <- s: ``rays`` (n,) segments between stored samples.

    Each ray counts by how much its pair exchanges, cos at both ends: a cluster's sample on a
    side facing away carries nothing (the kernel's projected areas already leave it out, and
    counting its blocked ray would darken every cluster link by its back-facing share).
    src_weight : None or (N, K) the radiance at each node's samples over their mean (see
    ``sample_weights``): a ray then also counts by the light leaving its source point, so a
    link to a node whose bright part is hidden (the ceiling over a light 1 cm under it) carries
    what its visible part sends, not its mean radiance times its visible area.
    return_unknown : also return (n,) bool, links whose cluster end has no sample facing the
    other (its V says nothing; refinement splits them).
    Links go in batches of whole links of about ``VIS_BATCH_RAYS`` rays, on the caster's
    threads (one batch per thread; in order where see-through triangles draw from the caster's
    random stream): the result does not depend on the batching.
    """
    n = len(r)
    V = np.ones(n)
    unknown = np.zeros(n, bool)
    if n == 0 or caster.empty:
        return (V, unknown) if return_unknown else V
    rays = np.broadcast_to(np.asarray(rays, np.int64), (n,))
    ends = np.cumsum(rays)
    cuts = np.searchsorted(ends, np.arange(VIS_BATCH_RAYS, int(ends[-1]), VIS_BATCH_RAYS), side="right")
    bounds = np.unique(np.concatenate([[0], cuts, [n]]))
    batches = list(zip(bounds[:-1], bounds[1:]))
    parallel = caster.threads > 1 and len(batches) > 1 and getattr(caster, "transparency", None) is None

    def batch(b):
        lo, hi = b
        return _visibility_batch(h, caster, offset, r[lo:hi], s[lo:hi], rays[lo:hi], src_weight,
                                 1 if parallel else caster.threads)

    done = thread_pool(caster.threads).map(batch, batches) if parallel else map(batch, batches)
    for (lo, hi), (V_b, unknown_b) in zip(batches, done):
        V[lo:hi], unknown[lo:hi] = V_b, unknown_b
    return (V, unknown) if return_unknown else V


def _visibility_batch(h, caster, offset, r, s, rays, src_weight, threads):
    """``visibility`` of one batch of links r <- s (n,) with ``rays`` (n,), its rays cast on
    ``threads``: (V (n,), unknown (n,))."""
    n = len(r)
    K = K_SAMPLES
    # A cluster's rays start (end) at its samples on sides facing the other end, so that its
    # back never decides; a cluster with no such sample among its K leaves V unknown.
    d = np.take(h.centre, s, axis=0) - np.take(h.centre, r, axis=0)
    fr = _facing(h, r, d)
    fs = _facing(h, s, -d)
    unknown = ~fr.any(axis=1) | ~fs.any(axis=1)
    fr[unknown] = True
    fs[unknown] = True
    order_r, cr = _facing_first(fr)
    order_s, cs = _facing_first(fs)
    # One row per ray (M = sum of rays): its link li (M,) and its index t (M,) among that link's rays.
    li = np.repeat(np.arange(n), rays)
    t = np.arange(len(li)) - np.repeat(np.cumsum(rays) - rays, rays)
    # Sample pairs of a link: rotated per link through its facing samples at both ends.
    rot = ((r * 7919 + s * 104729) % (K * K))[li]
    c_r, c_s = cr[li, 0], cs[li, 0]
    i_rank = (rot + t) % c_r
    j_rank = (rot // K + 3 * t + t // c_r) % c_s
    # Rows of the flattened (N K, 3) sample arrays (gathered with np.take: the same values as
    # indexing, several times faster).
    ip = r[li] * K + order_r.reshape(-1)[li * K + i_rank]
    jq = s[li] * K + order_s.reshape(-1)[li * K + j_rank]
    pts, nrms = h.samples.reshape(-1, 3), h.sample_normal.reshape(-1, 3)
    p, q = np.take(pts, ip, axis=0), np.take(pts, jq, axis=0)
    npn, nq = np.take(nrms, ip, axis=0), np.take(nrms, jq, axis=0)
    v = q - p
    cos_p, cos_q = np.einsum("ij,ij->i", npn, v), np.einsum("ij,ij->i", nq, v)     # (times |v|)
    # Step both ends off their surfaces, towards each other.
    p = p + offset * np.sign(cos_p)[:, None] * npn
    q = q - offset * np.sign(cos_q)[:, None] * nq
    blocked = caster.occluded_segments(p, q - p, np.full(len(p), 1.0 - 1e-4), threads=threads)
    wt = np.maximum(cos_p, 0.0) * np.maximum(-cos_q, 0.0) / np.maximum(np.einsum("ij,ij->i", v, v), 1e-300)
    w_sum = np.bincount(li, wt, minlength=n)
    lit = ~blocked if src_weight is None else ~blocked * src_weight.reshape(-1)[jq]
    free_w = np.bincount(li, wt * lit, minlength=n)
    free = np.bincount(li, lit, minlength=n)
    # Where no sampled pair faces each other, the plain fraction of free rays; where every ray
    # is free, 1 (the source's mean radiance is then what the receiver sees).
    V = np.where(w_sum > 0, free_w / np.maximum(w_sum, 1e-300), free / np.maximum(rays, 1))
    # (A partly visible source whose bright part is the visible one gives more than V = 1 would,
    # up to twice: beyond that the few samples are not trusted.)
    V = np.where(np.bincount(li, blocked, minlength=n) == 0, 1.0, np.minimum(V, 2.0))
    return V, unknown


def _facing(h, nodes, d):
    """(n, K) bool: samples of ``nodes`` whose side faces direction d (n, 3); every sample of a
    surface node (one plane: the per-ray weights sort out a source partly behind it)."""
    f = np.ones((len(nodes), K_SAMPLES), bool)
    cl = np.flatnonzero(h.kind[nodes] != SURFACE)
    if cl.size:
        f[cl] = np.einsum("nkd,nd->nk", np.take(h.sample_normal, nodes[cl], axis=0), d[cl]) > 0
    return f


def _facing_first(f):
    """(order (n, K), count (n, 1)): each row's sample indices with the facing ones (f (n, K)
    bool) first, in their order, and how many face."""
    count = f.sum(axis=1)[:, None]
    order = np.broadcast_to(np.arange(K_SAMPLES), f.shape).copy()
    # Each sample's place: its rank among the facing ones, or after them among the others
    # (rows where all face, every surface's, keep their order).
    some = np.flatnonzero(count[:, 0] < K_SAMPLES)
    if some.size:
        fs, cs = f[some], count[some]
        place = np.where(fs, np.cumsum(fs, axis=1) - 1, cs + np.cumsum(~fs, axis=1) - 1)
        sub = np.empty(fs.shape, np.int64)
        np.put_along_axis(sub, place, np.broadcast_to(np.arange(K_SAMPLES), fs.shape), axis=1)
        order[some] = sub
    return order, count


def sample_weights(h, B_lum_at):
    """(N, K) luminance radiance at every node's samples over its mean over them (1 where they
    are all dark): B_lum_at(nodes (m,), uv (m, 2)) -> (m,) gives the radiance at points of the
    sides (uv: barycentrics on the side's triangle; nodes: a surface node each point lies in).
    Normalised over the node's own samples, a weight is at most K."""
    N = len(h)
    # A surface node's samples lie in it: the search for their leaves starts there, not at the
    # side's root (a cluster's samples, on its members' sides, start at their roots).
    start = np.where((h.kind == SURFACE)[:, None], np.arange(N)[:, None], h.sample_root)
    Bq = np.maximum(B_lum_at(start.reshape(-1), h.sample_uv.reshape(-1, 2)).reshape(N, K_SAMPLES), 0.0)
    mean = Bq.mean(axis=1, keepdims=True)
    return np.where(mean > 0, Bq / np.maximum(mean, 1e-300), 1.0)


def kernel(h, r, s, w, dist, V, near):
    """(n,) kernel k of final links (see ``solver``): what multiplies the source term.

    surface <- surface: F_rs V, the form factor from r's centre to s (disk formula, Wallace et al.
    1989, or Lambert's exact point-to-triangle formula for ``near`` pairs); surface <- cluster:
    cos_r V / (pi d^2); cluster <- surface: A_s cos_s V / (pi d^2); cluster <- cluster:
    V / (pi d^2). The source term is B_s for a surface source and I_s(-w) for a cluster.
    """
    rs, ss = h.kind[r] == SURFACE, h.kind[s] == SURFACE
    cos_r = np.where(rs, np.maximum(np.einsum("ij,ij->i", np.take(h.normal, r, axis=0), w), 0.0), 1.0)
    cos_s = np.where(ss, np.maximum(np.einsum("ij,ij->i", np.take(h.normal, s, axis=0), -w), 0.0), 1.0)
    A_s = np.where(ss, h.area[s], 1.0)
    d2 = dist ** 2
    k = V * cos_r * cos_s * A_s / (np.pi * d2)
    both = rs & ss
    disk = V * cos_r * cos_s * h.area[s] / (np.pi * d2 + h.area[s])
    k = np.where(both, disk, k)
    # No link gives its receiver more than the source's radiance (F <= 1): a cluster pair
    # accepted close, for the little it carries, has a 1 / d^2 that would otherwise run away.
    P_s = np.where(ss, 1.0, np.maximum(evaluate(np.take(h.moments, s, axis=0), -w), 1e-300))
    k = np.minimum(k, 1.0 / P_s)
    # Close pairs: Lambert's exact point-to-triangle formula, averaged over receiver points.
    exact = np.flatnonzero(both & (near | close_pair(h, r, s, dist)))
    if exact.size:
        k[exact] = V[exact] * close_factor(h, r[exact], s[exact])
    return k


def close_pair(h, r, s, dist):
    """(n,) bool: links whose nodes are within three times their radii's sum (form factors from
    the receiver's centre no longer hold)."""
    return dist < 3.0 * (h.radius[s] + h.radius[r])


# The symmetric 6-point rule of degree 4 over a triangle (Dunavant 1985), positive weights: close
# pairs' form factors are averaged over the receiver with it. (Points skewed towards one corner
# gave the sun room's close pairs 2.4 % less than 16 random points per receiver; this rule 0.5 %.)
_RULE_A, _RULE_B = 0.445948490915965, 0.091576213509771
_RULE_BARY = np.array([[1 - 2 * _RULE_A, _RULE_A, _RULE_A], [_RULE_A, 1 - 2 * _RULE_A, _RULE_A],
                       [_RULE_A, _RULE_A, 1 - 2 * _RULE_A], [1 - 2 * _RULE_B, _RULE_B, _RULE_B],
                       [_RULE_B, 1 - 2 * _RULE_B, _RULE_B], [_RULE_B, _RULE_B, 1 - 2 * _RULE_B]])
_RULE_WEIGHTS = np.array([0.223381589678011] * 3 + [0.109951743655322] * 3)

STEEP_FACTOR = 0.1     # a close pair's form factor differing by this much across the receiver's rule
                       # points is integrated over FINE_POINTS sub-triangles instead


def _sub_centroids(levels):
    """(4^levels, 3) barycentrics of the centroids of a triangle's midpoint subdivision."""
    tris = np.eye(3)[None]
    for _ in range(levels):
        tris = meshm.children(tris)
    return tris.mean(axis=1)


_FINE_BARY = _sub_centroids(3)      # 64 points: the midpoint rule over equal sub-triangles


def close_factor(h, r, s):
    """(n,) form factor from surface receivers r (n,) to surface sources s (n,), unoccluded,
    averaged over the receiver. Integrated over the smaller of the two (reciprocity:
    A_r F_rs = A_s F_sr): a small source 1 cm from a large receiver lights a patch of it that
    the receiver's rule points can all miss (a 0.16 m ceiling piece over a 0.34 m piece of a
    light's back got 0.008 against 0.09)."""
    k = np.empty(len(r))
    rev = h.area[s] < h.area[r]
    k[~rev] = _mean_factor(h, r[~rev], s[~rev])
    k[rev] = _mean_factor(h, s[rev], r[rev]) * h.area[s[rev]] / np.maximum(h.area[r[rev]], 1e-300)
    return k


def _mean_factor(h, a, b):
    """(n,) Lambert's form factor from surface nodes a (n,) to surface nodes b (n,) averaged over
    a: the 6-point rule, or where the point form factor changes much across a (b 1 cm away with
    an edge crossing a: nearly a step) the mean over 64 equal sub-triangles."""
    F = point_factors(h, a, b, np.einsum("pk,nkd->npd", _RULE_BARY, h.vertices[a]))
    k = F @ _RULE_WEIGHTS
    steep = np.flatnonzero(F.max(axis=1) - F.min(axis=1) > STEEP_FACTOR)
    if steep.size:
        pts = np.einsum("pk,nkd->npd", _FINE_BARY, h.vertices[a[steep]])
        k[steep] = point_factors(h, a[steep], b[steep], pts).mean(axis=1)
    return k


# Barycentric weights of the points where a close pair's light is compared across the receiver:
# the centre, the edge midpoints and the corners (a little inside), where it is most unlike.
_SPREAD_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5],
                         [0.9, 0.05, 0.05], [0.05, 0.9, 0.05], [0.05, 0.05, 0.9]])


# (link, point) pairs per chunk of ``point_factors``: bounds the clipped polygons' temporaries
# (about 2 kB a pair) whatever the number of close links.
POINT_CHUNK = 1 << 16


def point_factors(h, r, s, pts):
    """(n, P) Lambert's exact form factor from points pts (n, P, 3) of surface receivers r (n,)
    to surface sources s (n,), unoccluded; zero at points behind the source (a side radiates
    only to its front). Links go in chunks of about ``POINT_CHUNK`` (link, point) pairs (each
    pair's form factor is its own)."""
    n, P = pts.shape[:2]
    per = max(1, POINT_CHUNK // max(P, 1))
    if n > per:
        return np.concatenate([point_factors(h, r[lo:lo + per], s[lo:lo + per], pts[lo:lo + per])
                               for lo in range(0, n, per)])
    rel = h.vertices[s][:, None, :, :] - pts[:, :, None, :]             # (n, P, 3, 3)
    nrm = np.repeat(h.normal[r], P, axis=0)
    F = ffm.lambert_clipped(rel.reshape(-1, 3, 3), nrm).reshape(-1, P)
    front = np.einsum("npd,nd->np", pts - h.vertices[s][:, None, 0, :], h.normal[s]) > 0
    return np.where(front, F, 0.0)




# See ``link_rays``.
EMITTER_RAYS_AT = 4.0

CHUNK = 1 << 14        # links assessed at once per thread (the oracle's and the rays' buffers scale with it)
PARALLEL_MIN = 1 << 10  # links below which a chunk is not split further across threads


def link_chunks(fn, n, caster):
    """[fn(lo, hi) for each chunk of the n links], in order: chunks of at most CHUNK links, on
    the caster's threads (n split evenly across them when fewer than threads x CHUNK, into
    chunks of at least PARALLEL_MIN) unless the caster draws random numbers (see-through
    triangles: their stream is drawn in order). Each link's result is its own, so the results
    do not depend on the chunking."""
    threads = caster.threads if getattr(caster, "transparency", None) is None else 1
    return map_chunks(fn, n, threads, chunk=min(CHUNK, max(PARALLEL_MIN, -(-n // threads))))


def _splits_anyway(h, oracle, r, s, err, tol):
    """(n,) bool: links r <- s (n,) of oracle error err (n,) that ``refine`` splits whatever their
    visibility says: over their tolerance tol (n,), with a source it may split, or a receiver it
    may split and err over eps (so not resolved at the source only). Their rays would go unused."""
    return (err > tol) & (splittable(h, s, oracle.min_edge) |
                          (splittable(h, r, oracle.min_edge) & (err > oracle.eps)))


def link_rays(oracle, s, err, tol):
    """(n,) visibility rays of links from sources s (n,) of oracle error err (n,) and tolerance
    tol (n,): ``rays``, and for an emitting source up to ``emitter_rays`` by the power the link
    carries. Its rays' sampling error, about err / (2 sqrt(n)) where half the pair is hidden,
    stays at what ``emitter_rays`` give a link of tol / EMITTER_RAYS_AT: the many links that carry
    little of an emitter's light do not take the rays of the few whose shadows show."""
    lo = min(int(oracle.rays), int(oracle.emitter_rays))
    n = np.ceil(oracle.emitter_rays * (EMITTER_RAYS_AT * err / np.maximum(tol, 1e-300)) ** 2)
    return np.where(oracle.emits[s], np.clip(n, lo, oracle.emitter_rays), oracle.rays).astype(np.int64)


def _assess(h, caster, offset, oracle, r, s):
    """The oracle and visibility of candidate links r <- s, in ``link_chunks`` (their
    temporaries, about 1 kB per link with its rays, then stay bounded): (keep (n,) bool: not
    wholly behind, and for the kept: w, dist, err, est, V, unknown, rays). Links that split
    whatever their visibility (``_splits_anyway``) cast no rays: V 1, unknown False, rays 0."""
    def chunk(a, b):
        rc, sc = r[a:b], s[a:b]
        w, dist, err, behind, est = estimate_links(h, rc, sc, oracle.M_lum, oracle.B_max)
        k = ~behind
        rc, sc, err = rc[k], sc[k], err[k]
        tol = oracle.tolerance(h, rc)
        rays = link_rays(oracle, sc, err, tol)
        rays[_splits_anyway(h, oracle, rc, sc, err, tol)] = 0
        V, unknown = np.ones(len(rc)), np.zeros(len(rc), bool)
        cast = np.flatnonzero(rays > 0)
        V[cast], unknown[cast] = visibility(h, caster, offset, rc[cast], sc[cast], rays[cast], oracle.src_weight,
                                            return_unknown=True)
        return k, w[k], dist[k], err, est[k], V, unknown, rays

    parts = link_chunks(chunk, len(r), caster)
    if not parts:
        z = np.zeros(0)
        return np.zeros(0, bool), np.zeros((0, 3)), z, z, z, z, np.zeros(0, bool), np.zeros(0, np.int64)
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(8))


def link_errors(h, r, s, M_lum, B_max, threads=1):
    """(n,) the oracle's err (``estimate_links``) of links r <- s (n,), CHUNK at a time on
    ``threads`` threads: its temporaries (the ends' moments, about 0.6 kB a link) stay bounded
    whatever n; each link's err is its own."""
    parts = map_chunks(lambda a, b: _estimate_chunk(h, r[a:b], s[a:b], M_lum, B_max)[2], len(r), threads,
                       chunk=CHUNK)
    return np.concatenate([np.zeros(0)] + parts)


# A sampled refinement (``_resample``) draws a link over its tolerance by x in proportion to
# min(x, SAMPLE_FAVOUR) (x its links' rough power over their tolerance, a guess at the links it
# will become). Measured on the offices at N = 2, 4, 8 (six seeds each, final links of the first
# refinement): drawn in proportion to weight alone, their spread was 8, 11 and 15 %; with 16,
# 4, 4 and 5 %, within 8 % of the unsampled count; unbounded, 3 x too low (x spans decades).
SAMPLE_FAVOUR = 16.0


def _resample(h, oracle, r, s, wt, cap, rng):
    """At most cap = (n_emitting, n_other) of the candidate links r <- s (n,) of weights wt (n,)
    (the links of the full refinement each stands for) per stratum, the sum of the weights kept.

    Clusters' links to themselves (all their members' links to one another) are kept; links with
    an emitting end (they refine far) and the rest are two strata. Each is ordered by x, a rough
    power of its links over their tolerance (the source's brightest radiance x both areas /
    (pi d^2) / ``Oracle.tolerance``: links alike in it refine alike), and drawn systematically
    (one random offset, n equal steps) along the summed q = weight x g, g = min(max(x, 1),
    SAMPLE_FAVOUR), so that links that will refine further are drawn more often: a link drawn k
    times keeps the weight k x step / g. The expected weight of every link is its own
    (unbiased).
    Returns (r, s, wt), the kept links in their order.
    """
    stratum = np.where(r == s, 0, np.where(oracle.emits[r] | oracle.emits[s], 1, 2))
    keep, kw = [np.flatnonzero(stratum == 0)], [wt[stratum == 0]]
    for k, n in ((1, int(cap[0])), (2, int(cap[1]))):
        idx = np.flatnonzero(stratum == k)
        if idx.size <= n:
            keep.append(idx)
            kw.append(wt[idx])
            continue
        d2 = np.maximum(np.sum((h.centre[s[idx]] - h.centre[r[idx]]) ** 2, axis=1), 1e-18)
        over = oracle.B_max[s[idx]] * h.area[r[idx]] * h.area[s[idx]] / (np.pi * d2) / oracle.tolerance(h, r[idx])
        order = np.argsort(over, kind="stable")
        idx, g = idx[order], np.clip(over[order], 1.0, SAMPLE_FAVOUR)
        cw = np.cumsum(wt[idx] * g)
        step = cw[-1] / n
        at = np.minimum(np.searchsorted(cw, (rng.random() + np.arange(n)) * step, side="right"), idx.size - 1)
        drawn, times = np.unique(at, return_counts=True)
        keep.append(idx[drawn])
        kw.append(times * step / g[drawn])
    pick = np.concatenate(keep)
    order = np.argsort(pick, kind="stable")
    return r[pick[order]], s[pick[order]], np.concatenate(kw)[order]


def refine(h, scene, caster, offset, oracle: Oracle, cand_r, cand_s, progress=None, max_rounds=400,
           sample=None):
    """Refine candidate links (cand_r <- cand_s) into final ``Links``; splits surfaces as needed.

    Returns (links, stats) with stats dict(levels, candidates, rays, dropped_behind,
    dropped_occluded, capped) where capped says the link budget stopped the refinement.

    sample : None, or (cap, rng) for a sampled refinement (``estimate``): every level keeps at
    most cap = (n_emitting, n_other) links per stratum (``_resample``), each weighted by the links of the full
    refinement it stands for. What becomes of a link depends only on its two nodes and the
    oracle, so the weighted counts are unbiased estimates of the full refinement's: stats
    then also holds ``links`` (final links), ``nodes`` (surface nodes made) and
    ``peak_candidates`` (the most candidates of one level), all weighted, and the links returned
    are empty (their form factors are not computed).
    """
    r, s = np.asarray(cand_r, np.int64), np.asarray(cand_s, np.int64)
    wt = np.ones(len(r))
    final = []
    n_final = 0
    st = dict(levels=0, candidates=0, rays=0, dropped_behind=0, dropped_occluded=0, capped=False)
    if sample is not None:
        st.update(links=0.0, nodes=0.0, peak_candidates=0.0)
    for level in range(max_rounds):
        if r.size == 0:
            break
        st["levels"] = level + 1
        st["candidates"] += int(r.size)
        if sample is not None:
            st["peak_candidates"] = max(st["peak_candidates"], float(wt.sum()))
            r, s, wt = _resample(h, oracle, r, s, wt, *sample)
        # A cluster's link to itself becomes its children's links; a surface's is dropped.
        same = r == s
        if same.any():
            sc = same & (h.kind[r] == CLUSTER)
            cl = r[sc]
            a, b = _expand_self(h, cl)
            n_each = (h.children[cl] >= 0).sum(axis=1) ** 2
            wt = np.concatenate([wt[~same], np.repeat(wt[sc], n_each)])
            r, s = np.concatenate([r[~same], a]), np.concatenate([s[~same], b])
            same = r == s
            keep_self = same
            r_self, s_self, wt_self = r[keep_self], s[keep_self], wt[keep_self]
            r, s, wt = r[~keep_self], s[~keep_self], wt[~keep_self]
        else:
            r_self = s_self = np.zeros(0, np.int64)
            wt_self = np.zeros(0)
        # The oracle: what each link would carry, and whether its estimate can be trusted; and
        # visibility rays between the ends of the links not wholly behind one another.
        keep, w, dist, err, est, V, unknown, rays = _assess(h, caster, offset, oracle, r, s)
        st["dropped_behind"] += int(np.count_nonzero(~keep))
        r, s, wt = r[keep], s[keep], wt[keep]
        tol = oracle.tolerance(h, r)
        st["rays"] += int(rays.sum())
        # A link whose cluster end had no sample facing the other is split, unless it carries
        # little (a tenth of eps): its rays say nothing.
        # A cluster is one source or receiver only from afar: near another node (their spheres
        # within half their distance) its members see that node each in their own way (a desk's
        # panel sees the floor its top hides), so the link is opened unless it carries next to
        # nothing.
        clu = (h.kind[r] == CLUSTER) | (h.kind[s] == CLUSTER)
        near_cluster = clu & (dist - h.radius[r] - h.radius[s] < 0.5 * dist)
        force = (unknown | near_cluster) & (err > UNKNOWN_FACTOR * tol)
        err = np.where(force, np.maximum(err, 1.01 * tol), err)
        # (A few rays can all miss a partly visible pair: one that would split is never dropped.)
        seen = (V > 0) | (err > tol)
        st["dropped_occluded"] += int(np.count_nonzero(~seen))
        r, s, w, dist, err, est, V, tol, force, wt = (a[seen] for a in (r, s, w, dist, err, est, V, tol, force, wt))
        near = dist < oracle.near * (h.radius[r] + h.radius[s])
        capped = bool(n_final + r.size > oracle.max_links)
        go = not capped
        st["capped"] |= capped
        if capped and (rays == 0).any():
            # Nothing splits now: the links that would have cast no rays become final, and need them.
            rays = rays[seen]
            late = np.flatnonzero(rays == 0)
            rays_late = link_rays(oracle, s[late], err[late], tol[late])
            V[late] = visibility(h, caster, offset, r[late], s[late], rays_late, oracle.src_weight)
            st["rays"] += int(rays_late.sum())
        # Split where the link would carry over eps; where it is partly occluded and its estimate
        # (not the close-pair bound) is much more, down to FINE_LEVELS below min_edge (the rim of
        # a light 1 cm under a ceiling).
        can_r, can_s = splittable(h, r, oracle.min_edge), splittable(h, s, oracle.min_edge)
        partial = V < 1
        can_r |= partial & splittable(h, r, oracle.min_edge, est, tol)
        can_s |= partial & splittable(h, s, oracle.min_edge, est, tol)
        # Where the light a close source gives varies across the receiver by over eps (the
        # ceiling round a light 1 cm under it), the receiver may split below min_edge too.
        # (Only links that would otherwise stop: over eps but at min_edge at both ends.)
        ask = (err > tol) & ~(can_r | can_s)
        steep = np.zeros(len(r))
        steep[ask] = _gradient_power(h, r[ask], s[ask], dist[ask], oracle.B_max) * V[ask]
        can_r |= splittable(h, r, oracle.min_edge, steep, tol, factor=1.0)
        err = np.maximum(err, steep)
        # A link over its receiver's relative share but under eps is resolved at the source
        # only: the receiver's own elements are as fine as eps asks.
        relative_only = (err <= oracle.eps) & ~force
        can_r &= ~relative_only
        split = (can_r | can_s) & (err > tol) & go
        done = np.flatnonzero(~split)
        if done.size and sample is not None:
            # (A sampled refinement only counts its final links: no form factors.)
            st["links"] += float(wt[done].sum())
            n_final += done.size
        elif done.size:
            # (In chunks on the caster's threads: close pairs' exact form factors take a few kB
            # each while computed.)
            r_d, s_d, w_d, dist_d, V_d, near_d = (a[done] for a in (r, s, w, dist, V, near))
            k = np.concatenate([np.zeros(0)] + link_chunks(
                lambda lo, hi: kernel(h, r_d[lo:hi], s_d[lo:hi], w_d[lo:hi], dist_d[lo:hi], V_d[lo:hi],
                                      near_d[lo:hi]), done.size, caster))
            final.append(Links(r_d, s_d, k, w_d, V_d))
            n_final += done.size
        # Split each refined link at its larger splittable end (surfaces get children now).
        sp = np.flatnonzero(split)
        at_r = can_r[sp] & (~can_s[sp] | (h.radius[r[sp]] >= h.radius[s[sp]]))
        end = np.where(at_r, r[sp], s[sp])
        need = np.unique(end[(h.kind[end] == SURFACE) & (h.children[end, 0] < 0)])
        if need.size:
            if sample is not None:
                # A node asked for by m sampled links of weight w stands for about m w links of
                # the full refinement, of which at least one was drawn with 1 - (1 - 1/w)^(m w).
                sf = (h.kind[end] == SURFACE) & (h.children[end, 0] < 0)
                _, inv, m = np.unique(end[sf], return_inverse=True, return_counts=True)
                w_mean = np.bincount(inv, wt[sp][sf]) / m
                seen_p = 1.0 - (1.0 - 1.0 / np.maximum(w_mean, 1.0)) ** (m * w_mean)
                st["nodes"] += 4.0 * float(np.sum(1.0 / np.maximum(seen_p, 1e-12)))
            new = h.split(scene, need)
            # New pieces carry their parent's radiance (per area) and emission until solved.
            par = h.parent[new]
            oracle.M_lum = np.concatenate([oracle.M_lum, oracle.M_lum[par] * (h.area[new] / h.area[par])[:, None]])
            oracle.emits = np.concatenate([oracle.emits, oracle.emits[par]])
            oracle.B_max = np.concatenate([oracle.B_max, oracle.B_max[par]])
            oracle.H_rcv = np.concatenate([oracle.H_rcv, oracle.H_rcv[par]])
            if oracle.src_weight is not None:
                oracle.src_weight = np.concatenate([oracle.src_weight, np.ones((len(new), K_SAMPLES))])
        ch = h.children[end]                                          # (m, 4)
        ok = ch >= 0
        other = np.where(at_r, s[sp], r[sp])
        kids = ch[ok]
        oth = np.repeat(other, ok.sum(axis=1))
        at = np.repeat(at_r, ok.sum(axis=1))
        r_new = np.where(at, kids, oth)
        s_new = np.where(at, oth, kids)
        r = np.concatenate([r_new, r_self])
        s = np.concatenate([s_new, s_self])
        wt = np.concatenate([np.repeat(wt[sp], ok.sum(axis=1)), wt_self])
        if progress is not None:
            progress(level, n_final)
    if r.size:
        st["capped"] = True
    return Links.concat(final), st


def _gradient_power(h, r, s, dist, B_max):
    """(n,) the power / pi by which the light of surface source s would differ across surface
    receiver r: (F_max - F_min) over r's sample points x the source's brightest radiance x r's
    area, for close surface pairs (zero for the rest, whose centre-to-centre kernel holds)."""
    out = np.zeros(len(r))
    i = np.flatnonzero((h.kind[r] == SURFACE) & (h.kind[s] == SURFACE) & close_pair(h, r, s, dist))
    if i.size:
        F = point_factors(h, r[i], s[i], np.einsum("pk,nkd->npd", _SPREAD_BARY, h.vertices[r[i]]))
        out[i] = (F.max(axis=1) - F.min(axis=1)) * B_max[s[i]] * h.area[r[i]]
    return out


def radiance_moments(h, B_surface):
    """(N, 18, C) radiance moments: sum over each node's sides of B A basis(n); B_surface (N, C)
    is every surface node's radiance (clusters' rows ignored)."""
    N = len(h)
    C = B_surface.shape[1]
    M = np.zeros((N, N_MOMENTS, C))
    surf = np.flatnonzero(h.kind == SURFACE)
    M[surf] = h.moments[surf][:, :, None] * B_surface[surf][:, None, :]
    # Clusters are binary: each is the sum of its two children, deepest first.
    for nodes in reversed(h.by_depth()):
        cl = nodes[h.kind[nodes] == CLUSTER]
        if cl.size:
            M[cl] = M[h.children[cl, 0]] + M[h.children[cl, 1]]
    return M


def brightest(h, B_surface):
    """(N,) the largest luminance radiance of a surface node under each node (itself included)."""
    out = np.zeros(len(h))
    surf = h.kind == SURFACE
    out[surf] = B_surface[surf] @ LUMA
    for nodes in reversed(h.by_depth()):
        ch = h.children[nodes]
        has = ch[:, 0] >= 0
        if has.any():
            c = ch[has]
            out[nodes[has]] = np.maximum(out[nodes[has]], np.where(c >= 0, out[np.maximum(c, 0)], 0.0).max(axis=1))
    return out


def luminance_moments(h, B_surface):
    """(N, 18) moments of luminance radiance (``radiance_moments`` weighted by LUMA)."""
    return radiance_moments(h, (B_surface @ LUMA)[:, None])[:, :, 0]


__all__ = ["Links", "Oracle", "refine", "visibility", "kernel", "radiance_moments", "luminance_moments",
           "basis", "splittable", "estimate_links"]
