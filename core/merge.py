"""Coplanar merging: a finely triangulated flat surface becomes a few large triangles for the solve.

Modelling tools triangulate a wall as a grid (the Cornell box sample: 906 triangles in 18 planes;
the sun room: 1304 in 16). Elements and patches never span two triangles, so on such meshes the
triangle count, not the element size, sets how many of them there are, and the element x patch
pairs with them. ``merge_coplanar`` finds edge-connected regions of triangles that lie in one
plane and share every per-triangle attribute, traces each region's outline (outer loop and holes),
drops the vertices where the outline runs straight on, and triangulates the polygon again (holes
bridged to the outer loop, then ear clipping that prefers well-shaped ears). The solve meshes the
merged scene; ``CoarseMap`` takes a point given on an input triangle to the merged triangle under
it, so lightmaps and vertex colours, which are laid out on the input triangles, read the solution
there. Regions whose outline the triangulation cannot reproduce exactly (area check) stay as they
were.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sampling import row_ids
from .scene import Scene


@dataclass
class CoarseMap:
    """Input triangles -> merged triangles.

    region (T,) int: the region of every input triangle; region_start (R + 1,): region r's merged
    triangles are region_start[r] .. region_start[r + 1] - 1 (stored region by region); rep (K,)
    int: an input triangle of each merged triangle's region (it has the same attributes and
    object). merged (T,) bool: the input triangle was merged into a larger polygon.
    """

    region: np.ndarray
    region_start: np.ndarray
    rep: np.ndarray
    merged: np.ndarray

    def to_coarse(self, scene: Scene, coarse: Scene, triangles, u, v):
        """(ctri (N,), cu (N,), cv (N,)): the merged triangle under each point (u, v) of input
        ``triangles`` (N,) and its barycentrics there (point = (1-u-v) c0 + u c1 + v c2)."""
        tri = np.asarray(triangles, np.int64)
        u = np.asarray(u, np.float64)
        v = np.asarray(v, np.float64)
        c = scene.corners[tri]
        p = c[:, 0] + u[:, None] * (c[:, 1] - c[:, 0]) + v[:, None] * (c[:, 2] - c[:, 0])
        r = self.region[tri]
        lo, hi = self.region_start[r], self.region_start[r + 1]
        best = np.full(tri.size, -np.inf)
        out_t = lo.copy()
        out_u = np.zeros(tri.size)
        out_v = np.zeros(tri.size)
        for k in range(int((hi - lo).max()) if tri.size else 0):
            sel = np.flatnonzero(hi - lo > k)
            ct = lo[sel] + k
            cu, cv = _barycentric(p[sel], coarse.corners[ct])
            score = np.minimum(np.minimum(cu, cv), 1.0 - cu - cv)
            better = score > best[sel]
            s = sel[better]
            best[s], out_t[s], out_u[s], out_v[s] = score[better], ct[better], cu[better], cv[better]
        # Points on an outline (score slightly below 0 in float) are clamped into the triangle.
        out_u, out_v = np.clip(out_u, 0, 1), np.clip(out_v, 0, 1)
        over = out_u + out_v > 1
        s = np.where(over, out_u + out_v, 1.0)
        return out_t, out_u / s, out_v / s


def _barycentric(p, corners):
    """(u, v) of points p (N, 3) in triangles corners (N, 3, 3), least squares in the plane."""
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    d = p - corners[:, 0]
    a, b, c = np.einsum("ij,ij->i", e1, e1), np.einsum("ij,ij->i", e1, e2), np.einsum("ij,ij->i", e2, e2)
    r1, r2 = np.einsum("ij,ij->i", d, e1), np.einsum("ij,ij->i", d, e2)
    det = np.maximum(a * c - b * b, 1e-300)
    return (c * r1 - b * r2) / det, (a * r2 - b * r1) / det


def _regions(scene: Scene, tol: float):
    """(T,) int region label: edge-connected triangles in one plane with equal attributes
    (-1 for invalid triangles)."""
    T = scene.T
    valid = scene.valid
    n = scene.normals
    c = scene.corners
    offset = np.einsum("ij,ij->i", n, c.mean(axis=1))
    # Attribute and plane keys (normals to 1e-6, plane offsets to tol).
    # See-through triangles (cut-outs, glass) stay as they are: rays look their texture up by
    # the triangle's own barycentrics.
    see = np.where(scene.see_through, np.arange(T), -1)
    attrs = np.c_[scene.object_id, scene.smooth_group, scene.two_sided, scene.casts_shadows, scene.receives_light,
                  see]
    mats = np.c_[scene.reflectance, scene.emission]
    plane = np.c_[np.round(n * 1e6), np.round(offset / tol)]
    key = np.c_[attrs, np.round(mats * 1e9), plane].astype(np.int64)
    key_id = np.where(valid, row_ids(key), -1)
    # Welded vertex ids: positions on a grid of tol.
    q = np.round(scene.positions / tol).astype(np.int64)
    vid = row_ids(q)[scene.triangles]                                                  # (T, 3)
    # Triangles sharing an undirected edge and a key are joined (union-find over edge pairs).
    tids = np.repeat(np.arange(T), 3)
    a, b = vid.reshape(-1), np.roll(vid, -1, axis=1).reshape(-1)
    e = np.c_[key_id[tids], np.minimum(a, b), np.maximum(a, b)]
    ok = key_id[tids] >= 0
    e, tids = e[ok], tids[ok]
    order = np.lexsort(e.T[::-1])
    e, tids = e[order], tids[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    parent = np.arange(T)

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i in np.flatnonzero(same):
        ra, rb = find(tids[i]), find(tids[i + 1])
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    label = np.array([find(t) for t in range(T)])
    return np.where(valid, label, -1), vid


def _loops(tri_vid):
    """Closed boundary loops (lists of welded vertex ids, in winding order) of triangles
    ``tri_vid`` (n, 3), or None when the outline is not a set of simple loops."""
    directed = {}
    for a, b, c in tri_vid:
        for e in ((a, b), (b, c), (c, a)):
            directed[e] = directed.get(e, 0) + 1
    nxt = {}
    for (a, b), k in directed.items():
        if k != 1:
            return None
        if (b, a) in directed:
            continue
        if a in nxt:
            return None                                           # two loops touch at a vertex
        nxt[a] = b
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, x = [], start
        while x not in seen:
            seen.add(x)
            loop.append(x)
            x = nxt.get(x)
            if x is None:
                return None
        if x != start:
            return None
        loops.append(loop)
    return loops


def _area2(p):
    """Twice the signed area of polygon p (n, 2)."""
    x, y = p[:, 0], p[:, 1]
    return float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _drop_collinear(p, eps):
    """Indices of the vertices of loop p (n, 2) where its outline turns."""
    keep = list(range(len(p)))
    changed = True
    while changed and len(keep) > 3:
        changed = False
        q = p[keep]
        prev, nxt = np.roll(q, 1, axis=0), np.roll(q, -1, axis=0)
        d1, d2 = q - prev, nxt - q
        cr = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
        ln = np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1)
        straight = (np.abs(cr) <= eps * ln) & (np.einsum("ij,ij->i", d1, d2) > 0)
        if straight.any():
            i = int(np.flatnonzero(straight)[0])
            del keep[i]
            changed = True
    return keep


def _segments_cross(a, b, c, d):
    """(m,) bool: open segment a-b (2,) properly crosses segments c-d (m, 2) (touching excluded)."""
    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])
    o1, o2 = orient(a, b, c), orient(a, b, d)
    o3, o4 = orient(c, d, a), orient(c, d, b)
    return (o1 * o2 < 0) & (o3 * o4 < 0)


def _bridge(outer, holes, pts):
    """One loop (list of point indices) from an outer loop and holes, each hole joined to the loop
    by a pair of coincident bridge edges between mutually visible vertices."""
    loop = list(outer)
    for hole in sorted(holes, key=lambda h: -pts[h, 0].max()):
        others = [h for h in holes if h is not hole]
        edges = [(loop[i], loop[(i + 1) % len(loop)]) for i in range(len(loop))]
        for h in others:
            edges += [(h[i], h[(i + 1) % len(h)]) for i in range(len(h))]
        edges += [(hole[i], hole[(i + 1) % len(hole)]) for i in range(len(hole))]
        E = np.array(edges)
        c, d = pts[E[:, 0]], pts[E[:, 1]]
        best = None
        for hi, hv in enumerate(hole):
            dist = np.linalg.norm(pts[loop] - pts[hv], axis=1)
            for li in np.argsort(dist):
                lv = loop[li]
                if best is not None and dist[li] >= best[0]:
                    break
                touching = (E[:, 0] == hv) | (E[:, 1] == hv) | (E[:, 0] == lv) | (E[:, 1] == lv)
                cross = _segments_cross(pts[hv], pts[lv], c, d) & ~touching
                if not cross.any():
                    best = (dist[li], hi, li)
                    break
        if best is None:
            return None
        _, hi, li = best
        h = hole[hi:] + hole[:hi] + [hole[hi]]
        loop = loop[:li + 1] + h + loop[li:]
    return loop


def _ear_clip(pts, loop, eps):
    """Triangles (list of index triples) of the simple polygon ``loop`` (CCW, point indices into
    pts (n, 2)); at each step the convex ear with the largest smallest angle is cut. None if stuck."""
    idx = list(loop)
    out = []
    while len(idx) > 3:
        m = len(idx)
        P = pts[idx]
        prev, nxt = np.roll(P, 1, axis=0), np.roll(P, -1, axis=0)
        cr = (P[:, 0] - prev[:, 0]) * (nxt[:, 1] - P[:, 1]) - (P[:, 1] - prev[:, 1]) * (nxt[:, 0] - P[:, 0])
        scale = np.linalg.norm(P - prev, axis=1) * np.linalg.norm(nxt - P, axis=1)
        best, best_q = None, -1.0
        for i in np.flatnonzero(cr > eps * scale):
            a, b, c = P[i - 1], P[i], P[(i + 1) % m]
            # No other vertex (by position) inside or on the ear.
            others = [j for j in range(m) if j not in (i - 1 if i else m - 1, i, (i + 1) % m)]
            Q = P[others]
            Q = Q[~(np.all(Q == a, axis=1) | np.all(Q == b, axis=1)
                    | np.all(Q == c, axis=1))]
            if len(Q):
                w1 = (b[0] - a[0]) * (Q[:, 1] - a[1]) - (b[1] - a[1]) * (Q[:, 0] - a[0])
                w2 = (c[0] - b[0]) * (Q[:, 1] - b[1]) - (c[1] - b[1]) * (Q[:, 0] - b[0])
                w3 = (a[0] - c[0]) * (Q[:, 1] - c[1]) - (a[1] - c[1]) * (Q[:, 0] - c[0])
                tol = -eps * scale[i]
                if np.any((w1 >= tol) & (w2 >= tol) & (w3 >= tol)):
                    continue
            q = _min_angle(a, b, c)
            if q > best_q:
                best, best_q = i, q
        if best is None:
            return None
        i = best
        out.append((idx[i - 1], idx[i], idx[(i + 1) % m]))
        del idx[i]
    out.append(tuple(idx))
    return out


def _min_angle(a, b, c):
    def ang(p, q, r):
        u, w = q - p, r - p
        return np.arctan2(abs(u[0] * w[1] - u[1] * w[0]), u @ w)
    return min(ang(a, b, c), ang(b, c, a), ang(c, a, b))


def _triangulate_region(scene, rows, vid, tol):
    """Corner positions (k, 3, 3) of a triangulation of region ``rows`` (same plane), or None."""
    loops = _loops(vid[rows])
    if not loops:
        return None
    n = scene.normals[rows[0]]
    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    t = np.cross(n, helper)
    t /= np.linalg.norm(t)
    b = np.cross(n, t)
    # 3D position of each welded vertex id, from the triangles' own corners.
    pos = {}
    for r, tri in zip(rows, vid[rows]):
        for k in range(3):
            pos.setdefault(int(tri[k]), scene.corners[r, k])
    ids = sorted({x for lp in loops for x in lp})
    local = {x: i for i, x in enumerate(ids)}
    P3 = np.array([pos[x] for x in ids])
    origin = P3.mean(axis=0)
    pts = np.c_[(P3 - origin) @ t, (P3 - origin) @ b]
    eps = 1e-9
    cleaned = []
    for lp in loops:
        li = [local[x] for x in lp]
        keep = _drop_collinear(pts[li], eps)
        if len(keep) < 3:
            return None
        cleaned.append([li[k] for k in keep])
    areas = [_area2(pts[lp]) for lp in cleaned]
    outer = [lp for lp, a in zip(cleaned, areas) if a > 0]
    holes = [lp for lp, a in zip(cleaned, areas) if a < 0]
    if len(outer) != 1:
        return None
    # Any triangulation of n outline vertices and h holes has n + 2 h - 2 triangles: where that
    # is no fewer than the region has, there is nothing to gain (and clipping is the slow part).
    if sum(len(lp) for lp in cleaned) + 2 * len(holes) - 2 >= len(rows):
        return None
    loop = _bridge(outer[0], holes, pts) if holes else outer[0]
    if loop is None:
        return None
    tris = _ear_clip(pts, loop, eps)
    if tris is None:
        return None
    tris = np.array(tris)
    a2 = np.array([_area2(pts[list(tr)]) for tr in tris])
    want = 2.0 * scene.areas[rows].sum()
    if np.any(a2 <= 0) or abs(a2.sum() - want) > 1e-7 * want + tol * tol:
        return None
    return P3[tris]


def _textures_of(scene, src, merged):
    """The scene's SurfaceTextures for the merged copy: unmerged triangles keep their materials
    (their corners are the input's), merged ones take none (they are opaque: see-through
    triangles are never merged, and per-point albedo is looked up on the input triangles)."""
    if scene.textures is None:
        return None
    tex = scene.textures.take(src)
    new_is_merged = merged[src]
    tex.material[new_is_merged] = -1
    return tex


def merge_coplanar(scene: Scene, min_triangles: int = 3) -> tuple[Scene, CoarseMap]:
    """A scene whose flat regions of ``min_triangles`` or more triangles are triangulated afresh
    with as few triangles as their outline needs, and the map from input triangles to it.

    Regions: edge-connected valid triangles in one plane (normals within 1e-6, offsets within
    1e-7 of the scene diagonal) with equal object, smooth group, flags, reflectance and emission.
    Lights and sky are carried over. A region is kept as it was when its outline is not simple
    loops or the new triangles would not cover exactly its area.
    """
    T = scene.T
    tol = 1e-7 * max(scene.diagonal, 1e-30)
    label, vid = _regions(scene, tol)
    order = np.argsort(label, kind="stable")
    lab_sorted = label[order]
    starts = np.flatnonzero(np.r_[True, lab_sorted[1:] != lab_sorted[:-1]])
    ends = np.r_[starts[1:], T]
    new_corners, new_src, region = [], [], np.full(T, -1, np.int64)
    merged = np.zeros(T, bool)
    counts = []          # triangles per new region, in blocks
    n_regions = 0

    def keep(rows):
        """Triangles ``rows`` carried over as they are, a region each."""
        nonlocal n_regions
        region[rows] = n_regions + np.arange(len(rows))
        n_regions += len(rows)
        new_corners.append(scene.corners[rows])
        new_src.append(rows)
        counts.append(np.ones(len(rows), np.int64))

    def join(rows, tri):
        """Triangles ``rows`` as one region made of the triangles ``tri`` (k, 3, 3)."""
        nonlocal n_regions
        region[rows] = n_regions
        n_regions += 1
        new_corners.append(tri)
        new_src.append(np.full(len(tri), rows[0]))
        counts.append(np.array([len(tri)]))
        merged[rows] = True

    # Regions in label order; the runs between those worth triangulating (valid, of
    # ``min_triangles`` or more) are carried over in one block each.
    big = np.flatnonzero((lab_sorted[starts] >= 0) & (ends - starts >= min_triangles))
    done = 0
    for s, e in zip(starts[big], ends[big]):
        if s > done:
            keep(order[done:s])
        rows = order[s:e]
        tri = _triangulate_region(scene, rows, vid, tol)
        if tri is not None and len(tri) < len(rows):
            join(rows, tri)
        else:
            keep(rows)
        done = e
    if done < T:
        keep(order[done:])
    corners = np.concatenate(new_corners)
    src = np.concatenate(new_src)
    counts = np.concatenate(counts)
    K = len(corners)
    coarse = Scene(positions=corners.reshape(-1, 3), triangles=np.arange(3 * K).reshape(K, 3),
                   reflectance=scene.reflectance[src], emission=scene.emission[src],
                   object_id=scene.object_id[src], two_sided=scene.two_sided[src],
                   casts_shadows=scene.casts_shadows[src], receives_light=scene.receives_light[src],
                   smooth_group=scene.smooth_group[src], lights=scene.lights, sky=scene.sky,
                   textures=_textures_of(scene, src, merged))
    region_start = np.r_[0, np.cumsum(counts)].astype(np.int64)
    cmap = CoarseMap(region=region, region_start=region_start,
                     rep=src.astype(np.int64), merged=merged)
    return coarse, cmap
