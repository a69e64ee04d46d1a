"""Form factors from receiver points to source patches, and the hemicube done with rays.

``form_factor_block`` is the receiver-sampled method in the spirit of Wallace, Elmquist & Haines
(1989): for each (receiver point, source patch) pair, the unoccluded form factor is exact
(Lambert's point-to-polygon formula, with the source clipped to the receiver's horizon) for
every pair, near or far, so no disk or point approximation ever breaks down when an emitter is
1 cm from a ceiling; it is multiplied by the share of stratified sample rays from the
receiver to the patch that arrive unoccluded, each weighted by its point-to-point kernel
(cos_r cos_s / d^2), cast only where something can occlude.
``hemicube_rows`` is Cohen & Greenberg (1985) with rays: one ray per hemicube cell weighted by
its delta form factor, the cube randomly rotated per receiver against aliasing.
"""

from __future__ import annotations

import numpy as np

from .mesh import bary_to_points
from .raycast import thread_pool
from .sampling import cross3, fixed_frames, hash_uniform, norm3, square_to_triangle, stratified_pattern

# Live pairs per numpy slice: temporaries of a few MB stay in cache.
_SLICE = 16384
# Pairs x rays below which a block runs on one thread: smaller blocks lose more to the GIL (numpy
# and embreex hand it back and forth) than the second core gains.
_SPLIT_WORK = 4_000_000


def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def _vector_sum(rel):
    """(N, 3) (1/2pi) sum_i gamma_i (R_i x R_i+1) / |R_i x R_i+1| over the edges of triangles with
    corners rel (N, 3, 3) relative to a point, gamma_i the angle R_i, R_i+1 (its sign follows the
    corners' winding). Written per component on (N, 3) arrays: several times faster than np.cross
    on (N, 3, 3)."""
    ax, ay, az = rel[:, :, 0], rel[:, :, 1], rel[:, :, 2]
    nxt = [1, 2, 0]
    bx, by, bz = ax[:, nxt], ay[:, nxt], az[:, nxt]
    cx = ay * bz - az * by
    cy = az * bx - ax * bz
    cz = ax * by - ay * bx
    cn = np.sqrt(cx * cx + cy * cy + cz * cz)
    gamma = np.arctan2(cn, ax * bx + ay * by + az * bz)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(cn > 1e-300, gamma / cn, 0.0) / (2.0 * np.pi)
    return np.stack([(g * cx).sum(axis=1), (g * cy).sum(axis=1), (g * cz).sum(axis=1)], axis=1)


def lambert_triangle(rel, normal):
    """Unoccluded point-to-triangle form factors (N,) for triangles wholly above the horizon.

    rel : (N, 3, 3) corners relative to the receiver point; normal : (N, 3) unit receiver normals.
    F = (1/2pi) |sum_i gamma_i n.(R_i x R_i+1) / |R_i x R_i+1||, gamma_i the angle R_i, R_i+1
    (``_vector_sum`` dotted with n).
    """
    return np.minimum(np.abs(_dot(_vector_sum(rel), normal)), 1.0)


def vector_factor(rel):
    """(Phi (N, 3), omega (N,)): the vector form factor and the solid angle of triangles seen from
    a point, corners rel (N, 3, 3) relative to it.

    Phi is ``_vector_sum`` turned to point towards the triangle: a surface of unit normal n with
    the triangle wholly above its horizon has form factor n . Phi (``lambert_triangle``);
    |Phi| <= omega / pi, equal for a small triangle (Phi = omega / pi times its direction). omega
    by Van Oosterom and Strackee (1983): tan(omega / 2) = |R1 . (R2 x R3)| / (r1 r2 r3 +
    (R1.R2) r3 + (R1.R3) r2 + (R2.R3) r1).
    """
    phi = _vector_sum(rel)
    phi *= np.where(_dot(phi, rel.mean(axis=1)) < 0, -1.0, 1.0)[:, None]
    r = norm3(rel)
    num = np.abs(_dot(rel[:, 0], cross3(rel[:, 1], rel[:, 2])))
    den = (r[:, 0] * r[:, 1] * r[:, 2] + _dot(rel[:, 0], rel[:, 1]) * r[:, 2]
           + _dot(rel[:, 0], rel[:, 2]) * r[:, 1] + _dot(rel[:, 1], rel[:, 2]) * r[:, 0])
    return phi, 2.0 * np.arctan2(num, den)


def lambert_clipped(rel, normal):
    """Unoccluded point-to-triangle form factors with the triangle clipped to the horizon.

    rel : (N, 3, 3) triangle corners relative to the receiver point, metres.
    normal : (N, 3) unit receiver normals.
    Returns (N,) form factors in [0, 1]: F = (1/2pi) |sum_i gamma_i n.(R_i x R_i+1)/|R_i x R_i+1||
    over the polygon that remains above the receiver's tangent plane.
    """
    N = rel.shape[0]
    h = _dot(rel, normal[:, None, :])                          # (N, 3) heights above the plane
    inside = h > 0
    # Clip each edge i -> i+1: keep R_i if above, add the crossing point if the edge crosses.
    nxt = np.roll(np.arange(3), -1)
    hn = h[:, nxt]
    cross_edge = inside != inside[:, nxt]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cross_edge, h / (h - hn), 0.0)
    xpt = rel + t[..., None] * (rel[:, nxt] - rel)
    slots = np.empty((N, 6, 3))
    slots[:, 0::2] = rel
    slots[:, 1::2] = xpt
    valid = np.empty((N, 6), bool)
    valid[:, 0::2] = inside
    valid[:, 1::2] = cross_edge
    # Fill skipped slots with the previous kept vertex (a zero-length edge adds nothing).
    idx = np.where(valid, np.arange(6), -1)
    last = idx.max(axis=1)
    ff = np.maximum.accumulate(idx, axis=1)
    ff = np.where(ff < 0, last[:, None], ff)
    poly = np.take_along_axis(slots, np.maximum(ff, 0)[..., None], axis=1)   # (N, 6, 3)
    # Lambert's formula over consecutive vertices; gamma by atan2 for stability near 0 and pi.
    a, b = poly, np.roll(poly, -1, axis=1)
    c = cross3(a, b)
    cn = norm3(c)
    gamma = np.arctan2(cn, _dot(a, b))
    with np.errstate(divide="ignore", invalid="ignore"):
        term = np.where(cn > 1e-300, gamma * _dot(c, normal[:, None, :]) / cn, 0.0)
    F = np.abs(term.sum(axis=1)) / (2.0 * np.pi)
    return np.where(last >= 0, np.minimum(F, 1.0), 0.0)


def element_weights(x, nx, centres, normals, areas):
    """(n, k) unoccluded shares of k small source elements in the light they give n points:
    w_ij = A_j cos_i cos_j / (r^2 (pi r^2 + A_j)) (the disk formula per element), each row
    normalised to sum 1 (all zero when no element is above the point's horizon).

    x, nx : (n, 3) points (m) and unit normals; centres, normals : (k, 3); areas : (k,) m^2.
    """
    r = centres[None, :, :] - x[:, None, :]
    r2 = np.maximum(np.einsum("ijk,ijk->ij", r, r), 1e-300)
    ci = np.maximum(np.einsum("ijk,ik->ij", r, nx), 0.0)
    cj = np.maximum(-np.einsum("ijk,jk->ij", r, normals), 0.0)
    w = areas[None, :] * ci * cj / (r2 * (np.pi * r2 + areas[None, :]))
    tot = w.sum(axis=1, keepdims=True)
    return np.where(tot > 0, w / np.where(tot > 0, tot, 1.0), 0.0)


def far_form_factors(x, nx, src_vertices, src_normal, ratio, floor=0.0):
    """Pairs of receiver points and source triangles far apart, and their unoccluded form factors.

    x : (R, 3) points, metres; nx : (R, 3) their unit normals. src_vertices : (C, 3, 3) triangle
    corners; src_normal : (C, 3) unit normal of each emitting side. ratio : a pair is far when
    the point lies beyond ``ratio`` triangle radii (the largest corner distance from the
    centroid) of the centroid, with every corner above the point's plane and the point more
    than ``floor`` metres in front of the triangle's plane. Returns (seen (R, C) bool: the
    point more than ``floor`` in front and some corner above its plane, the pairs whose form
    factor may be above 0; far (R, C) bool; F (R, C), 0 where not far).

    F is the point form factor A_k cos_r cos_s / (pi d^2) summed over the triangle's four midpoint
    sub-triangles, all by matrix products (no per-pair set-up). Against Lambert's formula over
    random far pairs of a 1.2 x 0.6 m panel's half: beyond 3 radii the mean error is under
    0.1 %, 0.6 % RMS, 3 % at most (one disk formula at the centroid reads 1.2 % low on average
    at 3-4 radii, 0.5 % at 5-6).
    """
    C = len(src_vertices)
    a, b, c = src_vertices[:, 0], src_vertices[:, 1], src_vertices[:, 2]
    centroid = (a + b + c) / 3.0
    rad2 = np.max(np.sum((src_vertices - centroid[:, None, :]) ** 2, axis=2), axis=1)          # (C,)
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    # Every point the kernel needs (the centroid, the four sub-triangles' other centroids: one
    # per corner, (4 v_i + v_j + v_k) / 6 (the middle one is the centroid), then the corners),
    # relative to the block's mean point, in float32: two matrix products give the dot products.
    o = x.mean(axis=0)
    pts = np.concatenate([centroid, (4 * a + b + c) / 6.0, (a + 4 * b + c) / 6.0, (a + b + 4 * c) / 6.0,
                          a, b, c]) - o                                                        # (7C, 3)
    x32, n32, p32 = (x - o).astype(np.float32), nx.astype(np.float32), pts.astype(np.float32)
    h = n32 @ p32.T                                          # (R, 7C): heights over the receiver's
    h -= np.einsum("ij,ij->i", x32, n32)[:, None]            # plane
    q = x32 @ p32[:4 * C].T                                  # (R, 4C): squared distances
    q *= -2.0
    q += np.einsum("ij,ij->i", x32, x32)[:, None]
    q += np.einsum("ij,ij->i", p32[:4 * C], p32[:4 * C])[None, :]
    # Height of the receiver over the source's plane (the same for every point of the triangle).
    ahead = x @ src_normal.T - _dot(centroid, src_normal)[None, :]
    above = h[:, 4 * C:] > 0                                                    # (R, 3C): corners
    seen = (ahead > floor) & (above[:, :C] | above[:, C:2 * C] | above[:, 2 * C:])
    far = seen & (q[:, :C] > (ratio * ratio) * rad2[None, :]) & above[:, :C] & above[:, C:2 * C] & above[:, 2 * C:]
    q *= q
    np.divide(h[:, :4 * C], q, out=q)
    F = q.reshape(len(x), 4, C).sum(axis=1) * ahead * (area / (4.0 * np.pi))[None, :]
    return seen, far, np.where(far, F, 0.0)


def pooled_light(x, nx, src_vertices, F, E, rays, caster, offset, rng):
    """sum_j F_ij V_ij E_j (R, 3): the light points get from many sources through one pool of
    visibility rays each, spent on the sources by their share of the point's light.

    x : (R, 3) points, metres; nx : (R, 3) unit normals. src_vertices : (C, 3, 3) source
    triangles; F : (R, C) their unoccluded form factors from each point (0: not in the pool);
    E : (C, 3) their emitted radiance. rays : (R,) int or one int, visibility rays per point.
    caster : RayCaster of the occluders; offset : ray origin offset, metres.

    A point's K rays are stratified over the cumulative distribution of its sources' light
    s_j = F_ij sum(E_j) (ray k goes to the source where the distribution passes (k + xi) / K, xi
    one uniform shift per point), each to a uniform point of that triangle (kept a few offsets
    inside its outline, as ``_inset_uv``). The estimate sum_j s_j x V_ij E_j / sum(E_j), V_ij the
    kernel-weighted share (k = cos_r cos_s / d^2) of the point's rays to triangle j that arrive,
    as ``form_factor_block``'s: exact where nothing occludes, and near a triangle its near part
    counts as it lights the point. Rays to points below the point's plane (a source crossing
    the horizon, whose F counts only the part above) are left out; a point with none left gets
    no light, as a pair of ``form_factor_block`` whose rays all fall below the horizon (its
    sources barely rise over it: the outside of a sealed room's wall foot, seen from inside,
    had leaked its unoccluded light in).
    """
    R, C = F.shape
    out = np.zeros((R, 3))
    s = F * E.sum(axis=1)[None, :]
    total = s.sum(axis=1)
    K_all = np.broadcast_to(np.asarray(rays, np.int64), (R,))
    rows = np.flatnonzero((total > 0) & (K_all > 0))
    if caster.empty:
        out[rows] = F[rows] @ E
        return out
    if rows.size == 0:
        return out
    n, K = rows.size, K_all[rows]
    # Stratified picks from each row's cumulative distribution, all rows in one sorted array.
    s_rows = np.take(s, rows, axis=0)
    cum = np.cumsum(s_rows, axis=1) / total[rows, None] + np.arange(n)[:, None]
    last = C - 1 - np.argmax(s_rows[:, ::-1] > 0, axis=1)                                     # (n,)
    row = np.repeat(np.arange(n), K)                                                           # (m,) rays
    k = np.arange(row.size) - np.repeat(np.cumsum(K) - K, K)
    u = (k + rng.random(n)[row]) / K[row] + row
    col = np.searchsorted(cum.reshape(-1), u) - row * C
    pick = np.minimum(np.maximum(col, 0), last[row])
    # A uniform point on each picked triangle, as a segment from the lifted origin to it. What
    # depends only on the triangle (its corner, edges, normal, inset and colour) is made once per
    # triangle and gathered per ray. (Rows are gathered with np.take: the same values as
    # indexing, several times faster.)
    a0 = src_vertices[:, 0]
    e1, e2 = src_vertices[:, 1] - a0, src_vertices[:, 2] - a0                                  # (C, 3)
    lam = _inset_fraction(src_vertices, 4.0 * offset)[pick, None]
    uv = (1.0 - lam) * square_to_triangle(rng.random((row.size, 2))) + lam / 3.0
    inv = 1.0 / caster.scale
    off_u = offset * inv
    nr = np.take(nx, rows[row], axis=0)
    target = np.take(a0, pick, axis=0) + uv[:, 0:1] * np.take(e1, pick, axis=0) + uv[:, 1:2] * np.take(e2, pick, axis=0)
    dv = target - np.take(x, rows[row], axis=0)
    vec = dv * inv - off_u * nr
    above = _dot(vec, nr) > -off_u
    d2 = _dot(vec, vec)
    stop = 1.0 - off_u / np.sqrt(np.maximum(d2, 4 * off_u * off_u))
    # (The lifted origin in the unit box made once per point, then gathered per ray.)
    org = np.take((x[rows] - caster.centre) * inv + off_u * nx[rows], row, axis=0)
    occ = caster.occluded_unit(org.astype(np.float32), vec.astype(np.float32), stop.astype(np.float32))
    # Each ray carries its source's colour (E / sum(E)) and its kernel (cos_r cos_s / d^2) over
    # the mean kernel of the point's rays above the horizon to the same triangle: the row's light
    # times the mean. (Weighting by A_j k / (pi F_ij) instead would be unbiased, but no longer
    # exact where nothing occludes: 1.3 % off under a ceiling of 512 emitters.)
    colour = E / np.maximum(E.sum(axis=1, keepdims=True), 1e-300)                             # (C, 3)
    # (cos_s from the triangle's unnormalised normal: a triangle's rays share its scale, which
    # cancels in the ratio below.)
    edge = np.take(np.cross(e1, e2), pick, axis=0)
    dd2 = _dot(dv, dv)
    kern = np.maximum(_dot(dv, nr), 0.0) * np.abs(_dot(dv, edge)) / np.maximum(dd2 * dd2, 1e-300)
    kern = np.where(above, kern, 0.0)
    # (Rays run in order of point and, within a point, of triangle: a group is a run of keys.)
    key = row.astype(np.int64) * C + pick
    group = np.cumsum(np.r_[True, key[1:] != key[:-1]]) - 1
    k_sum = np.bincount(group, kern)
    k_cnt = np.bincount(group, above)
    ratio = np.where(above, kern * k_cnt[group] / np.maximum(k_sum[group], 1e-300), 0.0)
    ratio = np.where(above & (k_sum[group] <= 0), 1.0, ratio)
    w = np.take(colour, pick, axis=0) * (ratio * (above & ~occ))[:, None]
    n_above = np.bincount(row, above, minlength=n)
    lit = np.stack([np.bincount(row, w[:, c], minlength=n) for c in range(3)], axis=1)
    lit *= (total[rows] / np.maximum(n_above, 1))[:, None]
    out[rows] = np.where((n_above > 0)[:, None], lit, 0.0)
    return out


def near_pairs(x, nx, vertices, centroid, far_ratio):
    """(n, C) bool: point/patch pairs close enough that the patch's radiance varies across what
    the point sees of it: within ``far_ratio`` patch radii, or the patch not wholly above the
    point's horizon. x, nx : (n, 3); vertices (C, 3, 3); centroid (C, 3)."""
    rad2 = np.max(np.sum((vertices - centroid[:, None, :]) ** 2, axis=2), axis=1)
    hc = nx @ centroid.T - np.einsum("ij,ij->i", x, nx)[:, None]
    d2 = np.einsum("ij,ij->i", x, x)[:, None] - 2.0 * x @ centroid.T + np.einsum("ij,ij->i", centroid, centroid)[None]
    return (d2 <= far_ratio ** 2 * rad2[None]) | (hc * hc <= rad2[None]) | (hc <= 0)


def form_factor_block(x, nx, src_vertices, src_normal, samples, check, caster, offset, rng, threads=1,
                      row_ids=None, col_ids=None, seed=0, far_ratio=0.0, far_rays=1, mask=None):
    """Form factors F (R, C) from R receiver points to C source patches, with visibility.

    x : (R, 3) receiver points, metres; nx : (R, 3) their unit normals (facing the lit side).
    src_vertices : (C, 3, 3) source patch corners; src_normal : (C, 3) unit normal of the
    emitting side. samples : visibility rays per pair (0: unoccluded form factors). check :
    (R, C) bool or None (all), the pairs that need visibility rays; False where nothing can
    occlude. caster : RayCaster of the occluders; offset : ray origin offset, metres.
    row_ids (R,), col_ids (C,) : stable ids of receivers and sources; with them the sample
    jitter is a function of (seed, receiver, source), not of ``rng`` (order-independent).
    far_ratio : pairs whose distance exceeds far_ratio x the patch's radius, with the patch wholly
    above the receiver's horizon, take the far-field kernel: the disk formula at the patch centre
    (Wallace, Elmquist & Haines 1989; exact on a disk's axis, within about 1 % of Lambert's formula
    beyond 3 radii, see tests/core/test_formfactors.py) and ``far_rays`` visibility rays
    (``_far_visibility``); 0 = every pair exact.
    mask : (R, C) bool or None: only these pairs are evaluated (the others stay 0).
    Returns (F (R, C) float64, rays cast). Rows are split across ``threads`` (numpy and Embree
    both release the GIL).
    """
    R = len(x)
    if threads > 1 and R >= 256 and R * len(src_vertices) * max(int(samples), 1) >= _SPLIT_WORK:
        parts = np.array_split(np.arange(R), threads)
        rngs = rng.spawn(threads)
        res = list(thread_pool(threads).map(lambda a: form_factor_block(
            x[a[0]], nx[a[0]], src_vertices, src_normal, samples,
            None if check is None else check[a[0]], caster, offset, a[1], threads=1,
            row_ids=None if row_ids is None else row_ids[a[0]], col_ids=col_ids, seed=seed,
            far_ratio=far_ratio, far_rays=far_rays, mask=None if mask is None else mask[a[0]]),
            zip(parts, rngs)))
        return np.concatenate([r[0] for r in res]), sum(r[1] for r in res)
    C = len(src_vertices)
    F = np.zeros((R, C))
    if R == 0 or C == 0:
        return F, 0
    # Keep pairs where the receiver lies in front of the emitting side (height ``ahead``).
    centroid = src_vertices.mean(axis=1)
    ahead = x @ src_normal.T - _dot(centroid, src_normal)[None, :]                                 # (R, C)
    front = ahead > offset * 1e-3
    if mask is not None:
        front &= mask
    rays = 0
    near = front
    if far_ratio > 0:
        # Far pairs: beyond far_ratio patch radii, the patch's bounding sphere above the horizon.
        # All by matrix products: hc is the patch centre's height over the receiver's plane.
        rad2 = np.max(np.sum((src_vertices - centroid[:, None, :]) ** 2, axis=2), axis=1)        # (C,)
        hc = nx @ centroid.T - _dot(x, nx)[:, None]
        d2 = _dot(x, x)[:, None] - 2.0 * x @ centroid.T + _dot(centroid, centroid)[None, :]
        far = front & (hc * hc > rad2[None, :]) & (hc > 0) & (d2 > (far_ratio * far_ratio) * rad2[None, :])
        near = front & ~far
        if far.any():
            area = 0.5 * np.linalg.norm(np.cross(src_vertices[:, 1] - src_vertices[:, 0],
                                                 src_vertices[:, 2] - src_vertices[:, 0]), axis=1)
            # Unoccluded: the disk formula at the centre, A cos_r cos_p / (pi r^2 + A), with
            # cos_r = hc / r and cos_p = ahead / r.
            with np.errstate(divide="ignore", invalid="ignore"):
                Ff = np.where(far, area[None, :] * hc * ahead / (d2 * (np.pi * d2 + area[None, :])), 0.0)
            F += Ff
            fi, fc = np.nonzero(far & (Ff > 0) & (True if check is None else check))
            if fi.size and far_rays > 0 and not caster.empty:
                targets = _patch_points(src_vertices, col_ids, seed, offset)
                for lo in range(0, fi.size, 4 * _SLICE):
                    sl = slice(lo, lo + 4 * _SLICE)
                    vis, r = _far_visibility(x, nx, targets, fi[sl], fc[sl], far_rays, caster, offset, rng,
                                             row_ids, col_ids, seed)
                    F[fi[sl], fc[sl]] *= vis
                    rays += r
    ri, ci = np.nonzero(near)
    if ri.size == 0:
        return F, rays
    # Near pairs that see part of the patch: heights of its corners over the receiver's plane.
    hp = np.einsum("nd,nkd->nk", nx[ri], src_vertices[ci]) - _dot(x, nx)[ri, None]                # (n, 3)
    live = hp.max(axis=1) > 0
    ri, ci, hp = ri[live], ci[live], hp[live]
    # Work through the live pairs in cache-sized slices: numpy's temporaries stay in L2.
    f_all = np.empty(ri.size)
    for lo in range(0, ri.size, _SLICE):
        sl = slice(lo, lo + _SLICE)
        f_all[sl], r = _pairs_slice(x, nx, src_vertices, src_normal, hp[sl], ri[sl], ci[sl], samples,
                                     None if check is None else check[ri[sl], ci[sl]], caster, offset, rng,
                                     row_ids, col_ids, seed)
        rays += r
    F[ri, ci] = f_all
    return F, rays


def _pairs_slice(x, nx, src_vertices, src_normal, hp, ri, ci, samples, check, caster, offset, rng, row_ids,
                 col_ids, seed):
    """Form factors (n,) and rays cast for the live pairs (ri, ci) of ``form_factor_block``;
    hp (n, 3): the heights of each pair's patch corners over the receiver's plane."""
    rel = src_vertices[ci] - x[ri, None, :]
    n_r = nx[ri]
    # Exact unoccluded form factors: Lambert's formula, clipped where the patch crosses the horizon.
    hmin = hp.min(axis=1)
    f = lambert_triangle(rel, n_r)
    clip = np.flatnonzero(hmin <= 0)
    if clip.size:
        f[clip] = lambert_clipped(rel[clip], n_r[clip])
    rays = 0
    # Visibility: the share of the point-to-point kernel (cos_r cos_s / d^2) of the stratified
    # sample rays that arrive unoccluded (zero below the receiver's horizon: a sample there would
    # hit its own plane). Near a patch the kernel is far from uniform: a box's side over a sliver
    # of tray 0.72 m long, whose far end lies behind other boxes, got 0.24 from the plain
    # fraction of its rays where cosine rays find 0.40.
    need = f > 0
    if check is not None:
        need &= check
    vis = np.flatnonzero(need)
    if vis.size and samples > 0 and not caster.empty:
        pattern = stratified_pattern(samples)                                  # (S, 2)
        chunk = vis
        rc = rel[chunk]
        # One Cranley-Patterson rotation per pair, keyed by (seed, receiver, source).
        if row_ids is not None and col_ids is not None:
            keys = ((np.uint64(seed) * np.uint64(1_000_003) + np.asarray(row_ids, np.uint64)[ri[chunk]])
                    * np.uint64(10_000_019) + np.asarray(col_ids, np.uint64)[ci[chunk]])
            shift = np.stack([hash_uniform(keys * np.uint64(2)), hash_uniform(keys * np.uint64(2) + np.uint64(1))], 1)
        else:
            shift = rng.random((chunk.size, 2))
        uv = square_to_triangle((pattern[None] + shift[:, None, :]) % 1.0)   # (n, S, 2)
        uv = _inset_uv(uv, rc, 4.0 * offset)
        # Segments in Embree's unit space, float32: from the offset origin to just short of
        # each sample point (no normalisation needed).
        inv = 1.0 / caster.scale
        nrm = n_r[chunk].astype(np.float32)
        org_rel = (offset * inv) * nrm
        rc32 = (rc * inv).astype(np.float32)
        uv32 = uv.astype(np.float32)
        vec = rc32[:, None, 0] + uv32[..., 0:1] * (rc32[:, None, 1] - rc32[:, None, 0]) \
            + uv32[..., 1:2] * (rc32[:, None, 2] - rc32[:, None, 0]) - org_rel[:, None, :]
        org = np.repeat(((x[ri[chunk]] - caster.centre) * inv).astype(np.float32) + org_rel, samples, axis=0)
        d2 = np.einsum("nsd,nsd->ns", vec, vec)
        off_u = np.float32(offset * inv)
        stop = 1.0 - off_u / np.sqrt(np.maximum(d2, 4 * off_u * off_u))
        occ = caster.occluded_unit(org, vec.reshape(-1, 3), stop.reshape(-1)).reshape(chunk.size, samples)
        rays += occ.size
        # Each sample's kernel, from the receiver point itself (the scale cancels in the share).
        pv = (vec + org_rel[:, None, :]).astype(np.float64)
        p2 = np.einsum("nsd,nsd->ns", pv, pv)
        k = np.maximum(np.einsum("nsd,nd->ns", pv, n_r[chunk]), 0.0) \
            * np.maximum(-np.einsum("nsd,nd->ns", pv, src_normal[ci[chunk]]), 0.0) / np.maximum(p2 * p2, 1e-300)
        k_all = k.sum(axis=1)
        f[chunk] *= np.where(k_all > 0, (k * ~occ).sum(axis=1) / np.maximum(k_all, 1e-300),
                             1.0 - occ.mean(axis=1))
    return f, rays


_FAR_POINTS = 16


def _inset_uv(uv, corners, dist):
    """Barycentrics (n, S, 2) moved towards their triangle's centroid so that points on its outline
    end about ``dist`` metres inside it (at most a quarter of the way). corners (n, 3, 3).

    Visibility rays stop a ray offset short of their target; a target on a patch's edge where a
    zero-thickness wall stands on it (the ground outside a room) would let the ray stop before
    the wall and count as unoccluded.
    """
    lam = _inset_fraction(corners, dist)[:, None, None]
    return (1.0 - lam) * uv + lam / 3.0


def _inset_fraction(corners, dist):
    """(n,) how far ``_inset_uv`` moves points of triangles ``corners`` (n, 3, 3) towards their
    centroid: ``dist`` metres over the inradius, at most a quarter."""
    e = corners - np.roll(corners, 1, axis=1)
    perim = norm3(e).sum(axis=1)
    area2 = norm3(cross3(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))
    r_in = area2 / np.maximum(perim, 1e-300)                   # inradius of each triangle
    return np.minimum(0.25, dist / np.maximum(r_in, 1e-300))


def _patch_points(src_vertices, col_ids, seed, offset=0.0):
    """(C, 16, 3) stratified points on each source patch (a 4 x 4 pattern, rotated per patch)."""
    C = len(src_vertices)
    ids = np.arange(C, dtype=np.uint64) if col_ids is None else np.asarray(col_ids, np.uint64)
    key = (np.uint64(seed) * np.uint64(2_654_435_761) + ids) * np.uint64(4)
    shift = np.stack([hash_uniform(key + np.uint64(1)), hash_uniform(key + np.uint64(2))], 1)       # (C, 2)
    uv = square_to_triangle((stratified_pattern(_FAR_POINTS)[None] + shift[:, None, :]) % 1.0)      # (C, 16, 2)
    return bary_to_points(src_vertices, _inset_uv(uv, src_vertices, 4.0 * offset))


def _far_visibility(x, nx, targets, ri, ci, n_rays, caster, offset, rng, row_ids, col_ids, seed):
    """Visible fraction (n,) and rays cast for far pairs (ri, ci): ``n_rays`` rays from each
    receiver to points of the patch's 16-point pattern (``_patch_points``) picked by a hash of
    (seed, receiver, source)."""
    m = min(int(n_rays), _FAR_POINTS)
    if row_ids is not None and col_ids is not None:
        k = (np.asarray(row_ids, np.uint64)[ri] * np.uint64(0x9E3779B97F4A7C15)
             + np.asarray(col_ids, np.uint64)[ci] * np.uint64(0xBF58476D1CE4E5B9) + np.uint64(seed))
        k ^= k >> np.uint64(31)
        k *= np.uint64(0x94D049BB133111EB)
        j0 = (k >> np.uint64(60)).astype(np.int64)
    else:
        j0 = rng.integers(0, _FAR_POINTS, ri.size)
    j = (j0[:, None] + (_FAR_POINTS // m) * np.arange(m)[None, :]) % _FAR_POINTS              # (n, m)
    inv = 1.0 / caster.scale
    off_u = np.float32(offset * inv)
    n_r = nx[ri].astype(np.float32)
    org = ((x[ri] - caster.centre) * inv).astype(np.float32) + off_u * n_r
    vec = ((targets[ci[:, None], j] - x[ri, None, :]) * inv).astype(np.float32) - off_u * n_r[:, None, :]
    d2 = np.einsum("nmd,nmd->nm", vec, vec)
    stop = 1.0 - off_u / np.sqrt(np.maximum(d2, 4 * off_u * off_u))
    occ = caster.occluded_unit(np.repeat(org, m, axis=0), vec.reshape(-1, 3), stop.reshape(-1)).reshape(-1, m)
    return 1.0 - occ.mean(axis=1), occ.size


def hemicube_directions(res: int):
    """Cell directions (C, 3) in the local frame (z = normal) and delta form factors (C,).

    One full top face of res x res cells and four half side faces of res x res/2, as in Cohen &
    Greenberg (1985): top dF = 1 / (pi (x^2 + y^2 + 1)^2) dA; side dF = z / (pi (y^2 + z^2 + 1)^2) dA.
    The weights are normalised so that they sum to exactly 1 (energy conservation).
    """
    c = (np.arange(res) + 0.5) / res * 2.0 - 1.0
    dA = (2.0 / res) ** 2
    X, Y = np.meshgrid(c, c, indexing="ij")
    top = np.stack([X.ravel(), Y.ravel(), np.ones(X.size)], 1)
    w_top = dA / (np.pi * (X.ravel() ** 2 + Y.ravel() ** 2 + 1) ** 2)
    zc = c[c > 0]
    A, Z = np.meshgrid(c, zc, indexing="ij")
    a, z = A.ravel(), Z.ravel()
    w_side = dA * z / (np.pi * (a ** 2 + z ** 2 + 1) ** 2)
    sides = [np.stack([np.ones_like(a), a, z], 1), np.stack([-np.ones_like(a), a, z], 1),
             np.stack([a, np.ones_like(a), z], 1), np.stack([a, -np.ones_like(a), z], 1)]
    dirs = np.concatenate([top] + sides)
    w = np.concatenate([w_top] + [w_side] * 4)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return dirs, w / w.sum()


def along_surface(caster, points, normals, offset, accept, directions=8, turn=None):
    """(N,) bool: does one of ``directions`` rays from each of ``points`` (N, 3) along its surface
    (unit ``normals`` (N, 3); lifted 4 ``offset`` off it; evenly spread, turned by ``turn`` (N,)
    radians) meet a triangle that ``accept(rows, tri, dist)`` takes? ``rows`` index the points
    still open, ``tri`` (>= 0) and ``dist`` (m) are their hits. Directions are tried in order and a
    point stops at its first accepted hit."""
    frames = fixed_frames(normals)
    origin = points + 4.0 * offset * normals
    turn = np.zeros(len(points)) if turn is None else turn
    hit = np.zeros(len(points), bool)
    for k in range(directions):
        todo = np.flatnonzero(~hit)
        ang = turn[todo] + 2 * np.pi * k / directions
        d = np.cos(ang)[:, None] * frames[todo, 0] + np.sin(ang)[:, None] * frames[todo, 1]
        tri, dist = caster.intersect(origin[todo], d)
        ok = tri >= 0
        hit[todo[ok]] = accept(todo[ok], tri[ok], dist[ok])
    return hit


