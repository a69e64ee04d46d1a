"""Light at arbitrary surface points (texels): direct per point with shadow rays, indirect smooth.

``incoming_at`` is what lightmaps are made of. Direct light is evaluated at every point: from
each emitting patch its unoccluded form factor (Lambert's formula near, a four-point far-field
kernel far), times visibility from stratified rays of its own for the few patches that hold a
large share of the point's light and from one pool of rays, spent by share, for all the others
(``_direct_from_patches``: rays grow with the points, not with points x patches); plus the
singular lights and the sky. Indirect light is either interpolated from the element solution
(the reconstruction at element corners) or, with ``final_gather``, gathered per point from every
patch's reflected radiance.
"""

from __future__ import annotations

import numpy as np

from . import formfactors as ffm
from . import mesh as meshm
from .lights import direct_from_lights
from .raycast import thread_pool
from .scene import InputError

PARTS = ("all", "direct", "indirect")


# Direct light from emitting patches: a pair's share of the point's unoccluded light above which
# it takes its own stratified visibility rays (the rest share one pool of rays per point); the
# pool's rays per point: _POOL_PER_PATCH per pooled patch by the patches' effective number (how
# many equal ones would hold their light; 4 as a patch of 1-10 % had before), within 2 and 16 x
# ``samples``; the distance in triangle radii beyond which the unoccluded form factor is the
# four-point far-field one (``far_form_factors``).
_OWN_SHARE = 0.1
_POOL_PER_PATCH = 4
_POOL_RAYS = (2, 16)
_FAR_RADII = 3.0


def _pool_rays(s, samples):
    """(R,) int: pooled visibility rays per point for the light s (R, C) its pooled sources
    bring: _POOL_PER_PATCH per source by their effective number (sum s)^2 / sum s^2, within
    _POOL_RAYS x ``samples``."""
    n_eff = s.sum(axis=1) ** 2 / np.maximum(np.einsum("ij,ij->i", s, s), 1e-300)
    return np.clip(np.ceil(_POOL_PER_PATCH * n_eff), _POOL_RAYS[0] * samples, _POOL_RAYS[1] * samples).astype(np.int64)


def _direct_from_patches(sol, x, nx, cols, samples, rng):
    """H (N, 3) at points x (N, 3) with unit normals nx from the emitting patches ``cols``.

    Per block of points: (1) the unoccluded form factor of every (point, patch) pair, by the
    far-field kernel beyond ``_FAR_RADII`` radii (``formfactors.far_form_factors``, matrix
    products) and by Lambert's formula (clipped to the horizon) nearer; (2) pairs holding more
    than ``_OWN_SHARE`` of the point's unoccluded light (the lights overhead, whose shadows must
    stay sharp) take Lambert's form factor with ``samples`` stratified visibility rays of their
    own; (3) all other pairs share one pool of rays per point, spent by their share of the
    light (``formfactors.pooled_light``): ``_POOL_PER_PATCH`` per pooled patch by their
    effective number (sum s)^2 / sum s^2, within ``_POOL_RAYS`` x ``samples`` (equal shares of
    1-10 % then have the rays they had as pairs of their own). Cost per point: a few matrix-product terms
    per patch and at most 16 ``samples`` pooled rays, not rays per patch.
    """
    pa = sol._patches
    N = len(x)
    out = np.zeros((N, 3))
    if N == 0 or len(cols) == 0:
        return out
    verts, nrm, E = pa.vertices[cols], pa.normal[cols], sol.patch_emission[cols]
    C = len(cols)
    per = max(64, 250_000 // C)
    blocks = [slice(lo, min(N, lo + per)) for lo in range(0, N, per)]
    caster, off = sol._caster, sol._offset

    centre_h = np.einsum("cd,cd->c", verts.mean(axis=1), nrm)

    def block(args):
        rows, r = args
        xr, nr = x[rows], nx[rows]
        # The patches some point of the block lies in front of (a floor's block: the downward sides).
        live = np.flatnonzero(((xr @ nrm.T) > centre_h[None, :] + off * 1e-3).any(axis=0))
        H = np.zeros((len(xr), 3))
        if live.size == 0:
            return H
        V, n_c, E_c = verts[live], nrm[live], E[live]
        seen, far, F = ffm.far_form_factors(xr, nr, V, n_c, _FAR_RADII, off * 1e-3)
        near = seen & ~far
        if near.any():
            F += ffm.form_factor_block(xr, nr, V, n_c, 0, None, caster, off, r, 1, mask=near)[0]
        s = F * E_c.sum(axis=1)[None, :]
        own = (s > _OWN_SHARE * s.sum(axis=1, keepdims=True)) & (F > 0)
        if own.any():
            # Only the rows and columns with such pairs: the block's set-up is rows x columns.
            r_sel, c_sel = np.flatnonzero(own.any(axis=1)), np.flatnonzero(own.any(axis=0))
            sub = own[np.ix_(r_sel, c_sel)]
            Fo, _ = ffm.form_factor_block(xr[r_sel], nr[r_sel], V[c_sel], n_c[c_sel], samples, None, caster,
                                          off, r, 1, mask=sub)
            H[r_sel] += Fo @ E_c[c_sel]
        rays = _pool_rays(np.where(own, 0.0, s), samples)
        H += ffm.pooled_light(xr, nr, V, np.where(own, 0.0, F), E_c, rays, caster, off, r)
        return H

    jobs = list(zip(blocks, rng.spawn(len(blocks))))
    threads = max(1, int(sol.settings.threads))
    res = map(block, jobs) if threads == 1 or len(jobs) == 1 else thread_pool(threads).map(block, jobs)
    for rows, H in zip(blocks, res):
        out[rows] = H
    return out


def _pairs_from_patches(sol, x, nx, cols, samples, values, rng, detail=None):
    """sum_p F(x, p) values_p over patches ``cols`` -> (N, 3): the final gather of reflected
    light (``values`` (P, 3) per patch), rays spent where they matter.

    A pair's ray budget follows its share of the point's unoccluded light: ``samples`` above
    10 %, a quarter of them above 1 % (pairs beyond the solve's far_ratio patch radii take the
    far-field kernel); the pairs below share one pool of rays per point, spent by their share
    of the light (``formfactors.pooled_light``, as ``_direct_from_patches``' pool; at most the
    two rays per pair they had as pairs of their own), except those near enough for the
    near-field detail, which keep two rays each.
    detail : ``_corner_detail`` or None, for the near-field detail (``_near_detail``).
    """
    pa = sol._patches
    N = len(x)
    out = np.zeros((N, 3))
    if N == 0 or len(cols) == 0:
        return out
    verts, nrm, val = pa.vertices[cols], pa.normal[cols], values[cols]
    per = max(1, 1_000_000 // len(cols))
    th = sol.settings.threads
    for lo in range(0, N, per):
        rows = slice(lo, min(N, lo + per))
        kw = dict(far_ratio=sol.settings.far_ratio, far_rays=0)
        F0, _ = ffm.form_factor_block(x[rows], nx[rows], verts, nrm, 0, None, sol._caster, sol._offset, rng, th, **kw)
        contrib = F0 * val.sum(axis=1)[None, :]
        share = contrib / np.maximum(contrib.sum(axis=1, keepdims=True), 1e-300)
        xr, nr = x[rows], nx[rows]
        # The many pairs of under 1 % each share one pool of rays per point, but not those close
        # enough for the near-field detail (which needs each pair's form factor: the top of a
        # wall under a ceiling point 1 cm from it is darker than its patch's mean).
        near = ffm.near_pairs(xr, nr, verts, pa.centroid[cols], sol.settings.far_ratio)
        small = share <= 0.01
        budgets = [(share > 0.1, samples), ((share > 0.01) & (share <= 0.1), max(2, samples // 4)),
                   (small & near, 2)]
        F = np.zeros_like(F0)
        pool = small & ~near
        Fp = np.where(pool, F0, 0.0)
        rays = np.minimum(_pool_rays(np.where(pool, contrib, 0.0), samples), 2 * np.count_nonzero(Fp, axis=1))
        pooled = ffm.pooled_light(xr, nr, verts, Fp, val, rays, sol._caster, sol._offset, rng)
        for mask, S in budgets:
            mask &= F0 > 0
            if mask.any():
                kw["far_rays"] = S
                # Only the rows and columns the budget touches: the block's dense set-up is
                # R x C, and the larger budgets hold a few patches per point.
                r_sel = np.flatnonzero(mask.any(axis=1))
                c_sel = np.flatnonzero(mask.any(axis=0))
                sub = mask[np.ix_(r_sel, c_sel)]
                Fs, _ = ffm.form_factor_block(xr[r_sel], nr[r_sel], verts[c_sel], nrm[c_sel], S, None, sol._caster,
                                              sol._offset, rng, th, mask=sub, **kw)
                ri, ci = np.nonzero(sub)
                F[r_sel[ri], c_sel[ci]] = Fs[ri, ci]
        out[rows] = F @ val + pooled
        if getattr(sol.settings, "near_detail", 0) > 0:
            out[rows] = np.maximum(out[rows] + _near_detail(sol, x[rows], nx[rows], cols, F, detail), 0.0)
    return out


def _near_detail(sol, x, nx, cols, F, detail=None):
    """(N, 3): what the points gain when the patches ``cols`` close to them give their elements'
    reflected radiance, weighted by each element's share of the light (``formfactors.element_weights``),
    instead of the patch mean (as the solve's near-field detail does). F (N, C): the form factors.
    detail : ``_corner_detail`` or None: elements near a corner take part as their sub-triangles."""
    out = np.zeros((len(x), 3))
    pa = sol._patches
    near = ffm.near_pairs(x, nx, pa.vertices[cols], pa.centroid[cols], sol.settings.far_ratio) & (F > 0)
    if not near.any():
        return out
    order, starts = sol._patch_members()
    B_e = sol.element_radiance - sol.element_emission
    B_p = np.maximum(sol.patch_radiance - sol.patch_emission, 0.0)
    c_e, n_e, A_e = sol._element_centres(), sol.element_normal, sol._mesh.weight(sol._leaves)
    for j in np.flatnonzero(near.any(axis=0)):
        p = cols[j]
        mem = order[starts[p]:starts[p + 1]]
        if mem.size < 2:
            continue
        rows = np.flatnonzero(near[:, j])
        c_m, n_m, A_m, B_m = c_e[mem], n_e[mem], A_e[mem], B_e[mem]
        if detail is not None and detail.has[mem].any():
            sub = detail.has[mem]
            parts = np.concatenate([np.arange(detail.start[q], detail.start[q + 1]) for q in mem[sub]])
            owner = detail.owner[parts]
            c_m = np.concatenate([c_m[~sub], detail.centre[parts]])
            n_m = np.concatenate([n_m[~sub], n_e[owner]])
            A_m = np.concatenate([A_m[~sub], A_e[owner] * detail.fraction[parts]])
            B_m = np.concatenate([B_m[~sub], detail.reflected[parts]])
        w = ffm.element_weights(x[rows], nx[rows], c_m, n_m, A_m)
        ok = w.sum(axis=1) > 0
        out[rows[ok]] += F[rows[ok], j][:, None] * (w[ok] @ B_m - B_p[p][None, :])
    return out


class _CornerDetail:
    """Elements near a corner as sub-triangles with their own gathered radiance (see
    ``_corner_detail``). start (E + 1,): leaf q's sub-triangles are start[q]:start[q + 1] of
    owner (M,), centre (M, 3) m, fraction (M,) of the leaf's area, reflected (M, 3) radiance;
    has (E,) bool: the leaf has any."""

    def __init__(self, start, owner, centre, fraction, reflected):
        self.start, self.owner = start, owner
        self.centre, self.fraction, self.reflected = centre, fraction, reflected
        self.has = np.diff(start) > 0


def _near_a_corner(sol, V, n):
    """(K,) bool: triangles V (K, 3, 3) whose centre is within their size (longest edge) of a
    surface standing on theirs (rays along the surface, as contact refinement probes)."""
    size = meshm.longest_edge(V)
    return ffm.along_surface(sol._caster_all, V.mean(axis=1), n, sol._offset,
                             lambda rows, tri, dist: dist < size[rows])


def _corner_detail(sol, levels, rng):
    """The elements within their size of a surface standing on theirs (a wall's top under the
    ceiling, its foot on the floor) split ``levels`` times, each level only where the piece is
    still that near the corner, and each piece's radiance gathered (reflectance x H by final
    gather, one bounce beyond the solve's element): ``_CornerDetail``, cached per level count.

    Near a concave corner the light on each surface falls off within centimetres, and an element
    there carries its mean: a point on the ceiling 1 cm from a wall saw the wall's top element at
    that mean and read 9-12 % above Cycles (Cornell box, 16 texels/m, MEDIUM); with two levels
    0.8-1.0 %. The pieces' own gather uses the elements, not this detail.
    """
    cache = sol.__dict__.setdefault("_corner_details", {})
    if levels in cache:
        return cache[levels]
    V, n = sol.element_vertices, sol.element_normal
    L = np.flatnonzero(_near_a_corner(sol, V, n) & (sol._mesh.weight(sol._leaves) > 0))
    tri_v, owner, frac = V[L], L, np.ones(len(L))
    for level in range(int(levels)):
        deeper = np.ones(len(owner), bool) if level == 0 else _near_a_corner(sol, tri_v, n[owner])
        kids = meshm.children(tri_v[deeper])
        tri_v = np.concatenate([tri_v[~deeper], kids])
        owner = np.concatenate([owner[~deeper], np.repeat(owner[deeper], 4)])
        frac = np.concatenate([frac[~deeper], np.repeat(frac[deeper] / 4, 4)])
    order = np.argsort(owner, kind="stable")
    tri_v, owner, frac = tri_v[order], owner[order], frac[order]
    centre = tri_v.mean(axis=1)
    nrm = n[owner]
    H = incoming_at(sol, centre, nrm, part="direct") + _gathered(sol, centre, nrm, rng)
    reflected = sol._mscene.reflectance[sol._element_ctri[owner]] * H
    start = np.searchsorted(owner, np.arange(len(V) + 1))
    cache[levels] = _CornerDetail(start, owner, centre, frac, reflected)
    return cache[levels]


def _gathered(sol, x, nx, rng, detail=None):
    """(N, 3) indirect H at points by final gather from every patch's reflected radiance (a
    solution without patches of every surface, the hierarchical one, answers itself)."""
    if hasattr(sol, "gathered_indirect"):
        return sol.gathered_indirect(x, nx)
    reflected = np.maximum(sol.patch_radiance - sol.patch_emission, 0.0)
    cols = np.flatnonzero(reflected.max(axis=1) > 0)
    return _pairs_from_patches(sol, x, nx, cols, sol.settings.rays_per_ff * 4, reflected, rng, detail=detail)


def _locate(sol, x, nx):
    """Triangle, barycentrics and side under each point: a short ray back along -normal."""
    probe = 8.0 * sol._offset
    hit, t, u, v, back = sol._caster_all.intersect(x + probe * nx, -nx, barycentrics=True)
    ok = (hit >= 0) & (t < 4.0 * probe + 1e-3 * sol.scene.diagonal)
    side = np.where(back, -1, 1)
    return np.where(ok, hit, -1), u, v, side


def incoming_at(sol, points, normals, part: str = "all", final_gather: bool = False, direct_samples=None,
                triangles=None, uv=None, seed=None, corner_detail: int = 0):
    """H (N, 3) = irradiance / pi at surface points: the LIGHT bake value.

    points : (N, 3) m, on surfaces of the solved scene; normals : (N, 3) unit, the lit side.
    part : 'all' | 'direct' | 'indirect'. final_gather : gather indirect per point from the
    patches instead of interpolating the elements. direct_samples : visibility rays per
    (point, emitting patch) holding over a tenth of the point's light, the pool of the others
    2-16 times as many per point (``_direct_from_patches``; default: max(settings.emitter_rays, 64)). triangles (N,) and uv
    (N, 2) : where the caller knows the triangle under each point (else found by a short ray).
    corner_detail : with final_gather, elements near a concave corner take part in the near field
    as sub-triangles this many levels deep with their own gathered light (``_corner_detail``;
    0 = the elements as they are).
    """
    if part not in PARTS:
        raise InputError(f"part: expected one of {PARTS}, got {part!r}")
    x = np.ascontiguousarray(points, np.float64)
    nx = np.ascontiguousarray(normals, np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or nx.shape != x.shape:
        raise InputError(f"points and normals: expected two (N, 3) arrays, got {x.shape} and {nx.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(nx))):
        raise InputError("points and normals: expected finite values")
    nx = nx / np.maximum(np.linalg.norm(nx, axis=1, keepdims=True), 1e-300)
    rng = np.random.default_rng(sol.settings.seed + 1 if seed is None else seed)
    S = int(direct_samples or max(sol.settings.emitter_rays, 64))
    H = np.zeros((len(x), 3))
    emitters = np.flatnonzero(sol.patch_emission.max(axis=1) > 0)
    if part in ("all", "direct"):
        H += _direct_from_patches(sol, x, nx, emitters, S, rng)
        H += direct_from_lights(sol.scene, sol._caster, x, nx, sol._offset, rng,
                                sol.settings.light_samples, sol.settings.sky_samples, stratified_sky=True)
    if part in ("all", "indirect"):
        if final_gather:
            detail = _corner_detail(sol, int(corner_detail), rng) \
                if int(corner_detail) > 0 and not hasattr(sol, "gathered_indirect") else None
            H += _gathered(sol, x, nx, rng, detail)
        else:
            if triangles is None:
                # The probe ray finds a triangle of the scene the mesh lies on (merged or input).
                tri, u, v, side = _locate(sol, x, nx)
                ok = tri >= 0
                H[ok] += sol._sample_mesh(tri[ok], u[ok], v[ok], side[ok], "indirect")
            else:
                tri = np.asarray(triangles, np.int64)
                u, v = np.asarray(uv, np.float64)[:, 0], np.asarray(uv, np.float64)[:, 1]
                side = np.where(np.einsum("ij,ij->i", nx, sol.scene.normals[tri]) >= 0, 1, -1)
                H += sol.sample(tri, u, v, side, "indirect")
    return H
