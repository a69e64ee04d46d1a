"""Light at arbitrary surface points (texels): direct per point with shadow rays, indirect smooth.

``incoming_at`` is what lightmaps are made of. Direct light is evaluated exactly at every point:
Lambert's formula to each emitting patch times stratified visibility rays (more rays where a
patch matters more), plus the singular lights and the sky. Indirect light is either interpolated
from the element solution (the reconstruction at element corners) or, with ``final_gather``,
gathered per point from every patch's reflected radiance.
"""

from __future__ import annotations

import numpy as np

from . import formfactors as ffm
from .lights import direct_from_lights
from .scene import InputError

PARTS = ("all", "direct", "indirect")


def _pairs_from_patches(sol, x, nx, cols, samples, values, rng, adaptive=True, far=False):
    """sum_p F(x, p) values_p over patches ``cols`` -> (N, 3), rays spent where they matter.

    A pair's ray budget follows its share of the point's unoccluded light: ``samples`` above
    10 %, a quarter of them above 1 %, two rays below. far : pairs beyond the solve's far_ratio
    patch radii take the far-field kernel (for the indirect gather; direct light stays exact).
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
        kw = dict(far_ratio=sol.settings.far_ratio, far_rays=0) if far else {}
        F0, _ = ffm.form_factor_block(x[rows], nx[rows], verts, nrm, 0, None, sol._caster, sol._offset, rng, th, **kw)
        if not adaptive:
            F, _ = ffm.form_factor_block(x[rows], nx[rows], verts, nrm, samples, None, sol._caster, sol._offset, rng, th)
            out[rows] = F @ val
            continue
        contrib = F0 * val.sum(axis=1)[None, :]
        share = contrib / np.maximum(contrib.sum(axis=1, keepdims=True), 1e-300)
        budgets = [(share > 0.1, samples), ((share > 0.01) & (share <= 0.1), max(2, samples // 4)),
                   (share <= 0.01, 2)]
        F = np.zeros_like(F0)
        xr, nr = x[rows], nx[rows]
        for mask, S in budgets:
            mask &= F0 > 0
            if mask.any():
                if far:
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
        out[rows] = F @ val
        if far and getattr(sol.settings, "near_detail", 0) > 0:
            out[rows] = np.maximum(out[rows] + _near_detail(sol, x[rows], nx[rows], cols, F), 0.0)
    return out


def _near_detail(sol, x, nx, cols, F):
    """(N, 3): what the points gain when the patches ``cols`` close to them give their elements'
    reflected radiance, weighted by each element's share of the light (``formfactors.element_weights``),
    instead of the patch mean (as the solve's near-field detail does). F (N, C): the form factors."""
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
        w = ffm.element_weights(x[rows], nx[rows], c_e[mem], n_e[mem], A_e[mem])
        ok = w.sum(axis=1) > 0
        out[rows[ok]] += F[rows[ok], j][:, None] * (w[ok] @ B_e[mem] - B_p[p][None, :])
    return out


def _locate(sol, x, nx):
    """Triangle, barycentrics and side under each point: a short ray back along -normal."""
    probe = 8.0 * sol._offset
    hit, t, u, v, back = sol._caster_all.intersect(x + probe * nx, -nx, barycentrics=True)
    ok = (hit >= 0) & (t < 4.0 * probe + 1e-3 * sol.scene.diagonal)
    side = np.where(back, -1, 1)
    return np.where(ok, hit, -1), u, v, side


def incoming_at(sol, points, normals, part: str = "all", final_gather: bool = False, direct_samples=None,
                triangles=None, uv=None, seed=None):
    """H (N, 3) = irradiance / pi at surface points: the LIGHT bake value.

    points : (N, 3) m, on surfaces of the solved scene; normals : (N, 3) unit, the lit side.
    part : 'all' | 'direct' | 'indirect'. final_gather : gather indirect per point from the
    patches instead of interpolating the elements. direct_samples : visibility rays per
    (point, emitting patch) (default: max(settings.emitter_rays, 64)). triangles (N,) and uv
    (N, 2) : where the caller knows the triangle under each point (else found by a short ray).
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
        H += _pairs_from_patches(sol, x, nx, emitters, S, sol.patch_emission, rng)
        H += direct_from_lights(sol.scene, sol._caster, x, nx, sol._offset, rng,
                                sol.settings.light_samples, sol.settings.sky_samples)
    if part in ("all", "indirect"):
        if final_gather:
            reflected = np.maximum(sol.patch_radiance - sol.patch_emission, 0.0)
            cols = np.flatnonzero(reflected.max(axis=1) > 0)
            H += _pairs_from_patches(sol, x, nx, cols, sol.settings.rays_per_ff * 4, reflected, rng, far=True)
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
