"""Rasterisation in UV space: the subsamples of the texels of one image.

``rasterize`` lays supersample^2 subsamples over every texel the image's triangles cover (over the
central ``footprint`` of the texel, and with ``centre_triangle`` only on the triangle under its
centre, as Cycles' bake) and one sample at the chart's nearest point in texels that only bilinear
lookups inside a chart touch. It returns ``TexelSamples``: per sample (S,) its texel, triangle,
barycentrics (S, 3), position (S, 3) m and normal (S, 3); per texel (H, W) masks, chart and size in
metres. The 2-D helpers work on texel coordinates (n, 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..mesh import inset_bary
from ..scene import Scene
from .atlas import Unwrap


@dataclass
class TexelSamples:
    """Subsamples of the texels of one image, and per-texel masks.

    texel : (S,) int, flat texel index row * W + col. triangle : (S,) int, scene triangle.
    bary : (S, 3) float, barycentrics in that triangle. position : (S, 3) m. normal : (S, 3) unit,
    the triangle's face normal (the side the texel stores). clamped : (S,) bool, True for a sample
    at the nearest point of a triangle to the centre of a texel that no triangle covers but a
    bilinear lookup inside a chart touches.
    texel_chart : (H, W) int, the chart each texel belongs to (-1: none touches it).
    centre_inside : (H, W) bool, the texel's centre as Blender's bake rasteriser places it, the
        point (0.501, 0.502) into the texel, lies on a triangle: the texels a Cycles bake of the
        same layout writes itself rather than by its margin.
    touched : (H, W) bool, texels some bilinear lookup inside a triangle reads.
    texel_size : (H, W) float, metres per texel of the chart there (0 where untouched).
    xy : (S, 2) float, each sample's position in texel coordinates.
    """

    width: int
    height: int
    texel: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    clamped: np.ndarray
    texel_chart: np.ndarray
    centre_inside: np.ndarray
    touched: np.ndarray
    texel_size: np.ndarray
    xy: np.ndarray


def _pairs_in_boxes(lo, hi, chunk=2_000_000):
    """Yield (tri_rows, ix, iy) for every integer cell of each box [lo, hi) (inclusive lo, exclusive hi).

    lo, hi : (n, 2) int. Chunks keep each yield under about ``chunk`` cells.
    """
    size = np.maximum(hi - lo, 0)
    count = size[:, 0] * size[:, 1]
    start = 0
    n = len(count)
    while start < n:
        csum = np.cumsum(count[start:])
        stop = start + max(1, int(np.searchsorted(csum, chunk, side="right")))
        rows = np.arange(start, stop)
        cnt = count[rows]
        rep = np.repeat(rows, cnt)
        if rep.size:
            first = np.repeat(np.cumsum(cnt) - cnt, cnt)
            k = np.arange(rep.size) - first
            w = size[rep, 0]
            yield rep, lo[rep, 0] + k % w, lo[rep, 1] + k // w
        start = stop


def _barycentric(p, a, b, c):
    """Barycentrics (n, 3) of 2-D points p (n, 2) in triangles (a, b, c) (n, 2) each."""
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    den = np.where(np.abs(den) < 1e-300, 1e-300, den)
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    return np.stack([1.0 - l1 - l2, l1, l2], axis=1)


def _closest_on_triangle(p, a, b, c):
    """Closest points (n, 2) and their barycentrics (n, 3) on 2-D triangles to points p (n, 2)."""
    best = np.full(len(p), np.inf)
    out_b = np.zeros((len(p), 3))
    # Inside: the point itself.
    bary = _barycentric(p, a, b, c)
    inside = (bary >= 0).all(axis=1)
    best[inside] = 0.0
    out_b[inside] = bary[inside]
    # Otherwise the nearest point on one of the three edges.
    corners = (a, b, c)
    for e in range(3):
        i, j = e, (e + 1) % 3
        pa, pb = corners[i], corners[j]
        d = pb - pa
        t = np.clip(((p - pa) * d).sum(1) / np.maximum((d * d).sum(1), 1e-300), 0.0, 1.0)
        q = pa + t[:, None] * d
        dist = ((p - q) ** 2).sum(1)
        better = (dist < best) & ~inside
        best = np.where(better, dist, best)
        eb = np.zeros((len(p), 3))
        eb[:, i] = 1.0 - t
        eb[:, j] = t
        out_b[better] = eb[better]
    return out_b, np.sqrt(best)


def _box_overlaps_triangle(cx, cy, half, a, b, c):
    """(n,) bool: axis-aligned squares (centre cx, cy, half-size ``half``) overlap 2-D triangles."""
    # Separating axes: the two box axes and the three edge normals.
    xs = np.stack([a[:, 0], b[:, 0], c[:, 0]], 1)
    ys = np.stack([a[:, 1], b[:, 1], c[:, 1]], 1)
    ok = (xs.min(1) <= cx + half) & (xs.max(1) >= cx - half) & (ys.min(1) <= cy + half) & (ys.max(1) >= cy - half)
    pts = (a, b, c)
    for e in range(3):
        p0, p1, p2 = pts[e], pts[(e + 1) % 3], pts[(e + 2) % 3]
        nx, ny = -(p1[:, 1] - p0[:, 1]), p1[:, 0] - p0[:, 0]
        tri_side = nx * (p2[:, 0] - p0[:, 0]) + ny * (p2[:, 1] - p0[:, 1])
        sign = np.where(tri_side >= 0, 1.0, -1.0)
        # Support of the box in the direction pointing away from the triangle.
        centre = nx * (cx - p0[:, 0]) + ny * (cy - p0[:, 1])
        reach = half * (np.abs(nx) + np.abs(ny))
        ok &= sign * centre >= -reach - 1e-12
    return ok


def _sample_partial_texels(texels, tris, W, uv, S, footprint):
    """Subsamples of the part of each texel's footprint that its centre's triangle covers.

    texels (n,) flat texel indices, tris (n,) their centres' triangles (rows of ``uv``), uv (T, 3, 2)
    texel coordinates, S the regular grid's side, footprint as in ``rasterize``. The part is found
    on a 4S x 4S grid over the footprint; then a G x G grid is laid over its bounding box, G the
    smallest of S..4S that puts at least S^2 points inside (4S: all that land). A strip half a
    texel wide so gets S^2 points spread over it, not two of the regular grid's.
    Returns (texel (m,), triangle (m,), bary (m, 3)).
    """
    a, b, c = uv[tris, 0], uv[tris, 1], uv[tris, 2]
    iy, ix = np.divmod(texels, W)
    lo_f, hi_f = 0.5 - 0.5 * footprint, 0.5 + 0.5 * footprint

    def grid(x0, x1, y0, y1, G, which):
        t = (np.arange(G) + 0.5) / G
        gx = x0[:, None, None] + (x1 - x0)[:, None, None] * t[None, None, :]
        gy = y0[:, None, None] + (y1 - y0)[:, None, None] * t[None, :, None]
        pts = np.stack(np.broadcast_arrays(gx, gy), -1).reshape(len(x0), G * G, 2)
        rep = np.repeat(which, G * G)
        bary = _barycentric(pts.reshape(-1, 2), a[rep], b[rep], c[rep])
        return bary.reshape(len(x0), G * G, 3), (bary >= -1e-9).all(axis=1).reshape(len(x0), G * G), pts

    # The covered part's bounding box, from a fine grid over the footprint.
    F = 4 * S
    _, inside, pts = grid(ix + lo_f, ix + hi_f, iy + lo_f, iy + hi_f, F, np.arange(len(texels)))
    h = 0.5 * footprint / F
    # (Texels none of whose grid points land inside get infinite bounds; they are dropped below.)
    lo_pts = np.where(inside[..., None], pts, np.inf).min(axis=1)
    hi_pts = np.where(inside[..., None], pts, -np.inf).max(axis=1)
    x0 = np.clip(lo_pts[:, 0] - h, ix + lo_f, ix + hi_f)
    x1 = np.clip(hi_pts[:, 0] + h, ix + lo_f, ix + hi_f)
    y0 = np.clip(lo_pts[:, 1] - h, iy + lo_f, iy + hi_f)
    y1 = np.clip(hi_pts[:, 1] + h, iy + lo_f, iy + hi_f)
    found = inside.any(axis=1)
    out_t, out_tri, out_b = [], [], []
    todo = np.flatnonzero(found)
    for G in range(S, 4 * S + 1):
        if todo.size == 0:
            break
        bary, ins, _ = grid(x0[todo], x1[todo], y0[todo], y1[todo], G, todo)
        done = (ins.sum(axis=1) >= S * S) | (G == 4 * S)
        r, k = np.nonzero(ins & done[:, None])
        out_t.append(texels[todo][r])
        out_tri.append(tris[todo][r])
        out_b.append(bary[r, k])
        todo = todo[~done]
    if not out_t:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(out_t), np.concatenate(out_tri), np.concatenate(out_b)


def rasterize(scene: Scene, layout: Unwrap, atlas_index: int, supersample: int = 2,
              footprint: float = 1.0, centre_triangle: bool = False) -> TexelSamples:
    """Subsample every texel of image ``atlas_index`` that its triangles cover or bilinear lookups touch.

    Covered texels get supersample^2 regular subsamples over the central ``footprint`` fraction of
    the texel (1: the whole texel; 0.5: the middle half, +-1/4 texel, as Cycles' bake jitters)
    and keep those inside a triangle (``centre_triangle``: only those inside the triangle under
    the texel's centre, as Cycles' bake; a texel left with at most one of them samples that
    triangle's part of the footprint on its own grid, ``_sample_partial_texels``); texels that
    no subsample lands in but a bilinear lookup inside a triangle touches get one sample at the
    point of the chart nearest to their centre.
    """
    W, H = layout.atlases[atlas_index].width, layout.atlases[atlas_index].height
    rows = np.flatnonzero(layout.triangle_atlas == atlas_index)
    uv = layout.triangle_uv[rows] * [W, H]                  # (n, 3, 2) texel coordinates
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    corners3 = scene.corners[rows]
    S = int(supersample)
    offsets = 0.5 + footprint * ((np.arange(S) + 0.5) / S - 0.5)
    ox, oy = [o.reshape(-1) for o in np.meshgrid(offsets, offsets)]

    # Metres per texel of each triangle (area ratio), for the leak rays' offsets.
    uv_area = 0.5 * np.abs((b - a)[:, 0] * (c - a)[:, 1] - (c - a)[:, 0] * (b - a)[:, 1])
    tri_texel_size = np.sqrt(scene.areas[rows] / np.maximum(uv_area, 1e-30))

    # Covered texels: subsamples strictly inside a triangle (edges shared, so ties both count).
    lo = np.floor(uv.min(axis=1)).astype(np.int64)
    hi = np.ceil(uv.max(axis=1)).astype(np.int64)
    lo = np.clip(lo, 0, [W, H])
    hi = np.clip(hi, 0, [W, H])
    s_tri, s_texel, s_bary = [], [], []
    centre_inside = np.zeros(H * W, bool)
    # The triangle under each texel's centre (-1: none) and how deep inside it the centre lies.
    centre_tri = np.full(H * W, -1, np.int64)
    centre_depth = np.full(H * W, -np.inf)
    centre_bary = np.zeros((H * W, 3))
    for rep, ix, iy in _pairs_in_boxes(lo, hi, chunk=max(1, 2_000_000 // (S * S))):
        for k in range(S * S):
            p = np.stack([ix + ox[k], iy + oy[k]], 1)
            bary = _barycentric(p, a[rep], b[rep], c[rep])
            inside = (bary >= -1e-9).all(axis=1)
            s_tri.append(rep[inside])
            s_texel.append((iy * W + ix)[inside])
            s_bary.append(bary[inside])
        # Blender's bake rasteriser takes the point (0.501, 0.502) into the texel as its centre
        # (bake.cc: "a small offset to the UVs" so that a centre is never on two triangles).
        centre = np.stack([ix + 0.501, iy + 0.502], 1)
        bc = _barycentric(centre, a[rep], b[rep], c[rep])
        depth = bc.min(axis=1)
        inside_c = depth >= -1e-9
        flat_c = (iy * W + ix)[inside_c]
        centre_inside[flat_c] = True
        # Deepest first so that the last write per texel is its deepest triangle.
        order = np.argsort(depth[inside_c])
        flat_o, rep_o, d_o = flat_c[order], rep[inside_c][order], depth[inside_c][order]
        deeper = d_o > centre_depth[flat_o]
        centre_tri[flat_o[deeper]] = rep_o[deeper]
        centre_bary[flat_o[deeper]] = bc[inside_c][order][deeper]
        centre_depth[flat_o[deeper]] = d_o[deeper]
    s_tri = np.concatenate(s_tri) if s_tri else np.zeros(0, np.int64)
    s_texel = np.concatenate(s_texel) if s_texel else np.zeros(0, np.int64)
    s_bary = np.concatenate(s_bary) if s_bary else np.zeros((0, 3))
    if centre_triangle:
        # As Cycles' bake: a texel whose centre lies on a triangle samples that triangle only
        # (its jitter retries until it lands there), and its centre if no subsample does.
        own = centre_tri[s_texel]
        keep = (own < 0) | (own == s_tri)
        s_tri, s_texel, s_bary = s_tri[keep], s_texel[keep], s_bary[keep]
        # Texels left with at most one subsample (the centre's triangle covers a sliver of the
        # footprint: a thin strip, a chart's corner) sample that sliver alone, so their value is
        # a mean over it, not one point (sun room, a table leg's 4 cm faces: 31 % -> 10 %). Not
        # for texels with two or more: their extra points would land on the contact lines along
        # chart borders, where the gathered light is least accurate (computer room desks under
        # their keyboards: 7.1 % -> 10.5 % when every partial texel was resampled).
        counts = np.bincount(s_texel, minlength=H * W)
        sparse = np.flatnonzero((centre_tri >= 0) & (counts <= min(1, S * S - 1)))
        if sparse.size:
            texel_f, tri_f, bary_f = _sample_partial_texels(sparse, centre_tri[sparse], W, uv, S, footprint)
            n_new = np.bincount(texel_f, minlength=H * W)
            redo = sparse[n_new[sparse] > counts[sparse]]
            drop = np.isin(s_texel, redo)
            take = np.isin(texel_f, redo)
            s_tri = np.concatenate([s_tri[~drop], tri_f[take]])
            s_texel = np.concatenate([s_texel[~drop], texel_f[take]])
            s_bary = np.concatenate([s_bary[~drop], bary_f[take]])
        lonely = np.flatnonzero(centre_tri >= 0)
        lonely = lonely[np.bincount(s_texel, minlength=H * W)[lonely] == 0]
        s_tri = np.concatenate([s_tri, centre_tri[lonely]])
        s_texel = np.concatenate([s_texel, lonely])
        s_bary = np.concatenate([s_bary, centre_bary[lonely]])
    covered = np.zeros(H * W, bool)
    covered[s_texel] = True

    # Touched texels: the 2x2-texel square around the centre overlaps a triangle.
    lo_t = np.clip(np.floor(uv.min(axis=1) - 1.0).astype(np.int64), 0, [W, H])
    hi_t = np.clip(np.ceil(uv.max(axis=1) + 1.0).astype(np.int64), 0, [W, H])
    touched = np.zeros(H * W, bool)
    best_dist = np.full(H * W, np.inf)
    best_tri = np.full(H * W, -1, np.int64)
    best_bary = np.zeros((H * W, 3))
    for rep, ix, iy in _pairs_in_boxes(lo_t, hi_t):
        cx, cy = ix + 0.5, iy + 0.5
        hit = _box_overlaps_triangle(cx, cy, 1.0, a[rep], b[rep], c[rep])
        rep, ix, iy, cx, cy = rep[hit], ix[hit], iy[hit], cx[hit], cy[hit]
        flat = iy * W + ix
        touched[flat] = True
        # Nearest triangle of all touching ones to the centre of each texel.
        bary, dist = _closest_on_triangle(np.stack([cx, cy], 1), a[rep], b[rep], c[rep])
        order = np.lexsort((dist, flat))
        flat_o, first = np.unique(flat[order], return_index=True)
        pick = order[first]
        better = dist[pick] < best_dist[flat_o]
        tgt = flat_o[better]
        best_dist[tgt] = dist[pick][better]
        best_tri[tgt] = rep[pick][better]
        best_bary[tgt] = bary[pick][better]

    # Texels touched but not covered: one sample at the chart's nearest point to the centre.
    extra = np.flatnonzero(touched & ~covered & (best_tri >= 0))
    all_tri = np.concatenate([s_tri, best_tri[extra]])
    all_texel = np.concatenate([s_texel, extra])
    all_bary = np.concatenate([s_bary, best_bary[extra]])
    clamped = np.concatenate([np.zeros(len(s_tri), bool), np.ones(len(extra), bool)])
    all_bary = np.clip(all_bary, 0.0, 1.0)
    all_bary /= all_bary.sum(axis=1, keepdims=True)
    # Inset every sample a hair towards its triangle's centroid: a sample exactly on an edge where
    # another surface meets this one (a wall on a floor) is otherwise on both at once.
    all_bary = inset_bary(corners3[all_tri], all_bary, 2e-4 * max(scene.diagonal, 1e-12))
    position = np.einsum("sk,skd->sd", all_bary, corners3[all_tri])
    normal = scene.normals[rows[all_tri]]
    xy = np.einsum("sk,skd->sd", all_bary, uv[all_tri])

    # Per-texel chart and size: from the nearest touching triangle.
    chart = np.full(H * W, -1, np.int64)
    size = np.zeros(H * W)
    has = best_tri >= 0
    chart[has] = layout.triangle_chart[rows[best_tri[has]]]
    size[has] = tri_texel_size[best_tri[has]]
    return TexelSamples(W, H, all_texel, rows[all_tri], all_bary, position, normal, clamped,
                        chart.reshape(H, W), centre_inside.reshape(H, W), touched.reshape(H, W),
                        size.reshape(H, W), xy)
