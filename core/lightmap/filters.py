"""Filters on lightmap images (H, W, C), row 0 at v = 0: dilation, bilinear lookups and seams.

``dilate`` grows filled texels ring by ring into their neighbours (within a region, within a
chart); ``bilinear_lookup`` samples an image as Blender's Image Texture does, and
``bilinear_support`` / ``_lookup_support`` say which texels such lookups read. ``seam_edges`` finds
UV cuts over smooth surfaces; ``stitch_seams`` makes both sides of them agree under bilinear
lookup (least squares by conjugate gradients).
"""

from __future__ import annotations

import numpy as np

from ..sampling import row_ids
from ..scene import Scene
from .atlas import Unwrap


_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _shift(a, dy, dx, fill):
    """a shifted by (dy, dx) (out[y, x] = a[y - dy, x - dx]), ``fill`` where it moves in from outside."""
    out = np.full_like(a, fill)
    H, W = a.shape[:2]
    ys_d = slice(max(dy, 0), H + min(dy, 0))
    ys_s = slice(max(-dy, 0), H + min(-dy, 0))
    xs_d = slice(max(dx, 0), W + min(dx, 0))
    xs_s = slice(max(-dx, 0), W + min(-dx, 0))
    out[ys_d, xs_d] = a[ys_s, xs_s]
    return out


def dilate(image, filled, rings, region=None, chart=None):
    """Grow ``filled`` texels of ``image`` by ``rings`` 8-neighbour rings; returns (image, filled).

    image : (H, W, C) float. filled : (H, W) bool. region : (H, W) bool, only these texels may be
    filled (None: all). chart : (H, W) int, if given a texel takes only neighbours of its own chart.
    Each new texel is the mean of its filled neighbours.
    """
    image = image.copy()
    filled = filled.copy()
    for _ring in range(int(rings)):
        acc = np.zeros_like(image)
        cnt = np.zeros(filled.shape)
        for dy, dx in _NEIGHBOURS:
            f = _shift(filled, dy, dx, False)
            if chart is not None:
                f &= _shift(chart, dy, dx, -2) == chart
            acc += np.where(f[..., None], _shift(image, dy, dx, 0.0), 0.0)
            cnt += f
        new = ~filled & (cnt > 0)
        if region is not None:
            new &= region
        if not new.any():
            break
        image[new] = acc[new] / cnt[new, None]
        filled = filled | new
    return image, filled


def _lookup_support(xy, W, H, margin=0.0):
    """(H, W) bool: texels a bilinear lookup within ``margin`` texels of any point xy (N, 2) reads."""
    out = np.zeros(H * W, bool)
    for dy in (-2, -1, 0, 1):
        for dx in (-2, -1, 0, 1):
            i = np.floor(xy[:, 0]).astype(np.int64) + dx
            j = np.floor(xy[:, 1]).astype(np.int64) + dy
            ok = ((np.abs(xy[:, 0] - (i + 0.5)) < 1 + margin) & (np.abs(xy[:, 1] - (j + 0.5)) < 1 + margin)
                  & (i >= 0) & (i < W) & (j >= 0) & (j < H))
            out[j[ok] * W + i[ok]] = True
    return out.reshape(H, W)


def bilinear_support(layout: Unwrap, atlas_index: int, points_per_texel: int = 4, rng=None):
    """(H, W) bool: texels read by bilinear lookups at random points inside the image's triangles.

    A test helper and a check: ``points_per_texel`` random points per texel of triangle area.
    """
    rng = rng or np.random.default_rng(0)
    W, H = layout.atlases[atlas_index].width, layout.atlases[atlas_index].height
    rows = np.flatnonzero(layout.triangle_atlas == atlas_index)
    uv = layout.triangle_uv[rows] * [W, H]
    area = 0.5 * np.abs(np.cross(uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]))
    n = np.maximum(4, np.ceil(area * points_per_texel)).astype(np.int64)
    tri = np.repeat(np.arange(len(rows)), n)
    r1, r2 = rng.random(tri.size), rng.random(tri.size)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    p = np.einsum("sk,skd->sd", bary, uv[tri])
    x0 = np.floor(p[:, 0] - 0.5).astype(np.int64)
    y0 = np.floor(p[:, 1] - 0.5).astype(np.int64)
    support = np.zeros((H, W), bool)
    for dy in (0, 1):
        for dx in (0, 1):
            support[np.clip(y0 + dy, 0, H - 1), np.clip(x0 + dx, 0, W - 1)] = True
    return support


def bilinear_lookup(image, uv):
    """Bilinear samples (N, C) of ``image`` (H, W, C) at ``uv`` (N, 2) in [0, 1], edges clamped
    (Blender's Image Texture with extension 'EXTEND', interpolation 'Linear')."""
    H, W = image.shape[:2]
    x = uv[:, 0] * W - 0.5
    y = uv[:, 1] * H - 0.5
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    xa, xb = np.clip(x0, 0, W - 1), np.clip(x0 + 1, 0, W - 1)
    ya, yb = np.clip(y0, 0, H - 1), np.clip(y0 + 1, 0, H - 1)
    return ((1 - fx) * (1 - fy) * image[ya, xa] + fx * (1 - fy) * image[ya, xb]
            + (1 - fx) * fy * image[yb, xa] + fx * fy * image[yb, xb])


# ---------------------------------------------------------------------------------------------
# Seams
# ---------------------------------------------------------------------------------------------

def seam_edges(scene: Scene, layout: Unwrap, atlas_index: int, max_angle_deg: float = 30.0):
    """Pairs of UV edges that are one 3-D edge over a smooth surface, cut apart in UV.

    Returns (uv_a (M, 2, 2), uv_b (M, 2, 2)) texel-coordinate end points of matching edges, where
    uv_a[m, k] and uv_b[m, k] are the same 3-D point. Edges match by vertex index (or by rounded
    position, so split vertices count too); only pairs whose face normals differ by less than
    ``max_angle_deg`` and whose UVs differ are seams.
    """
    W, H = layout.atlases[atlas_index].width, layout.atlases[atlas_index].height
    rows = np.flatnonzero(layout.triangle_atlas == atlas_index)
    if rows.size == 0:
        return np.zeros((0, 2, 2)), np.zeros((0, 2, 2))
    # Weld vertices by position so split vertices still match.
    corners = scene.corners[rows].reshape(-1, 3)
    q = np.round(corners / max(scene.diagonal, 1e-12) * 2 ** 20).astype(np.int64)
    vid = row_ids(q).reshape(-1, 3)
    uv = layout.triangle_uv[rows] * [W, H]
    e_tri = np.repeat(np.arange(len(rows)), 3)
    e_k = np.tile(np.arange(3), len(rows))
    va, vb = vid[e_tri, e_k], vid[e_tri, (e_k + 1) % 3]
    lo, hi = np.minimum(va, vb), np.maximum(va, vb)
    flip = va > vb
    key = lo * (vid.max() + 1) + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    i, j = order[same], order[same + 1]
    # One seam candidate per pair of half-edges on the same 3-D edge.
    def ends(e):
        p0 = uv[e_tri[e], e_k[e]]
        p1 = uv[e_tri[e], (e_k[e] + 1) % 3]
        f = flip[e][:, None]
        return np.stack([np.where(f, p1, p0), np.where(f, p0, p1)], 1)
    ua, ub = ends(i), ends(j)
    na, nb = scene.normals[rows[e_tri[i]]], scene.normals[rows[e_tri[j]]]
    smooth = np.einsum("md,md->m", na, nb) >= np.cos(np.radians(max_angle_deg))
    cut = np.abs(ua - ub).max(axis=(1, 2)) > 1e-4
    sel = smooth & cut & (scene.object_id[rows[e_tri[i]]] == scene.object_id[rows[e_tri[j]]])
    return ua[sel], ub[sel]


def _bilinear_stencil(p, W, H):
    """Texel flat indices (N, 4) and weights (N, 4) of bilinear lookups at texel coordinates p (N, 2)."""
    x, y = p[:, 0] - 0.5, p[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    xs = [np.clip(x0, 0, W - 1), np.clip(x0 + 1, 0, W - 1)]
    ys = [np.clip(y0, 0, H - 1), np.clip(y0 + 1, 0, H - 1)]
    idx = np.stack([ys[0] * W + xs[0], ys[0] * W + xs[1], ys[1] * W + xs[0], ys[1] * W + xs[1]], 1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    return idx, w


def stitch_seams(image, confidence, uv_a, uv_b, strength=4.0, iterations=200):
    """Least-squares texel values that make both sides of each seam agree under bilinear lookup.

    Minimises sum_t c_t (x_t - x0_t)^2 + strength sum_s (bilinear_a(x) - bilinear_b(x))^2 over the
    texels the seams' lookups read, by conjugate gradients (the other texels stay fixed). Seam
    sample points are spaced at most half a texel apart.
    image : (H, W, C); confidence : (H, W) weights c_t (1 for evaluated texels, small for filled).
    Returns the new image and the RMS mismatch along the seams before and after.
    """
    H, W, C = image.shape
    if len(uv_a) == 0:
        return image, 0.0, 0.0
    # Sample each seam edge at points at most half a texel apart on either side.
    la = np.linalg.norm(uv_a[:, 1] - uv_a[:, 0], axis=1)
    lb = np.linalg.norm(uv_b[:, 1] - uv_b[:, 0], axis=1)
    n = np.maximum(2, np.ceil(2 * np.maximum(la, lb)).astype(np.int64) + 1)
    e = np.repeat(np.arange(len(uv_a)), n)
    t = (np.arange(e.size) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n - 1, n)
    pa = uv_a[e, 0] + t[:, None] * (uv_a[e, 1] - uv_a[e, 0])
    pb = uv_b[e, 0] + t[:, None] * (uv_b[e, 1] - uv_b[e, 0])
    ia, wa = _bilinear_stencil(pa, W, H)
    ib, wb = _bilinear_stencil(pb, W, H)
    cols = np.concatenate([ia, ib], 1)                       # (N, 8)
    vals = np.concatenate([wa, -wb], 1)
    var, local = np.unique(cols, return_inverse=True)        # the free texels
    local = local.reshape(cols.shape)
    flat = image.reshape(-1, C).astype(np.float64)
    x0 = flat[var]
    c = np.maximum(confidence.reshape(-1)[var].astype(np.float64), 1e-3)

    def residual(x):
        return np.einsum("nk,nkc->nc", vals, x[local])       # (N, C) mismatch per seam point

    def apply(x):
        # (diag(c) + strength D^T D) x
        r = residual(x)
        out = c[:, None] * x
        np.add.at(out, local.reshape(-1), (strength * vals[..., None] * r[:, None, :]).reshape(-1, C))
        return out

    before = float(np.sqrt(np.mean(residual(x0) ** 2)))
    rhs = c[:, None] * x0
    x = x0.copy()
    r = rhs - apply(x)
    p = r.copy()
    rs = (r * r).sum(0)
    for _ in range(int(iterations)):
        Ap = apply(p)
        alpha = rs / np.maximum((p * Ap).sum(0), 1e-300)
        x += alpha * p
        r -= alpha * Ap
        rs_new = (r * r).sum(0)
        if np.all(rs_new <= 1e-14 * np.maximum((rhs * rhs).sum(0), 1e-300)):
            break
        p = r + (rs_new / np.maximum(rs, 1e-300)) * p
        rs = rs_new
    after = float(np.sqrt(np.mean(residual(x) ** 2)))
    flat = flat.copy()
    flat[var] = np.maximum(x, 0.0)
    return flat.reshape(H, W, C).astype(image.dtype), before, after
