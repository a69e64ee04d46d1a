"""Which triangle sides take part (back sides only where light can reach them), which pairs of
sides need visibility rays at all, and the two ray scenes the solvers cast against."""

from __future__ import annotations

import numpy as np

from .. import mesh as meshm
from ..lights import SunLight
from ..raycast import RayCaster
from ..sampling import _cosine_dirs, norm3, stratified_uv


def _emits(scene):
    return scene.emission.max(axis=1) > 0


def ray_casters(scene, s):
    """(caster, caster_all): RayCasters of ``scene``'s occluders (shadow casters; cut-outs and
    glass pass rays through ``scene.textures``) and of everything that can be seen (casts, receives
    or emits: for probes), both in the scene's unit box, on ``s.threads`` threads."""
    seen = np.flatnonzero(scene.valid & (scene.casts_shadows | scene.receives_light | _emits(scene)))
    occ = np.flatnonzero(scene.valid & scene.casts_shadows)
    lo, hi = scene.bounds
    centre, scale = 0.5 * (lo + hi), max(scene.diagonal, 1e-30)
    caster = RayCaster(scene.corners[occ], occ, centre, scale, s.threads, transparency=scene.textures, seed=s.seed)
    return caster, RayCaster(scene.corners[seen], seen, centre, scale, s.threads)


def _directly_lit(scene, caster, x, nx, rng, offset, n_samples=4):
    """(N,) bool: does any of a few shadow rays from points ``x`` (already offset) reach light?

    Rays go to random points of emitting triangles (chosen by area x emission), to every point
    or spot light's position, along every sun, and (with a sky) in a random direction.
    """
    N = len(x)
    lit = np.zeros(N, bool)
    if N == 0:
        return lit
    em = np.flatnonzero(_emits(scene))
    if em.size:
        w = scene.areas[em] * scene.emission[em].sum(axis=1)
        pick = em[rng.choice(em.size, size=(N, n_samples), p=w / w.sum())].reshape(-1)
        uv = stratified_uv(1, len(pick), rng)
        y = meshm.bary_to_points(np.take(scene.corners, pick, axis=0), uv)[:, 0]
        xr = np.repeat(x, n_samples, axis=0)
        d = y - xr
        facing_src = -np.einsum("ij,ij->i", d, np.take(scene.normals, pick, axis=0))
        faces = (facing_src > 0) | scene.two_sided[pick]
        faces &= np.einsum("ij,ij->i", d, np.repeat(nx, n_samples, axis=0)) > 0
        # (Shadow rays only where the two sides face each other.)
        free = np.zeros(len(d), bool)
        free[faces] = ~caster.occluded(xr[faces], d[faces], norm3(d[faces]) - 2 * offset)
        lit |= free.reshape(N, n_samples).any(axis=1)
    far = 4.0 * scene.diagonal
    # (Each light's and the sky's rays only from the points not yet known to be lit; the random
    # numbers are drawn for every point, as before.)
    for light in scene.lights:
        if isinstance(light, SunLight):
            d = np.broadcast_to(-light.direction, (N, 3))
            dist = np.full(N, far)
        else:
            d = light.position - x
            dist = norm3(d) - offset
        todo = np.flatnonzero((np.einsum("ij,ij->i", d, nx) > 0) & ~lit)
        lit[todo] = ~caster.occluded(x[todo], d[todo], dist[todo])
    if scene.sky is not None and scene.sky.radiance.max() > 0:
        dirs = _cosine_dirs(nx, rng)
        todo = np.flatnonzero(~lit)
        lit[todo] = ~caster.occluded(x[todo], dirs[todo], np.full(todo.size, far))
    return lit


# Probes per back side whose shadow rays go first; the rest only for sides none of these reached.
FIRST_PROBES = 4


def _active_sides(scene, caster_all, caster_occ, rng, n_probe=16):
    """Triangle sides that can receive or emit light, back sides pruned: (tri (S,), sign (S,),
    the number of back sides left out).

    Front sides of receivers and emitters are always kept. Each back side of a two-sided
    triangle casts ``n_probe`` cosine-distributed probe rays from stratified points on it.
    """
    cand = np.flatnonzero(scene.valid & (scene.receives_light | _emits(scene)))
    T = scene.T
    # Probe rays from the back of every two-sided candidate: cosine-weighted, stratified points.
    side_ids = 2 * cand[scene.two_sided[cand]] + 1
    tri = side_ids // 2
    sign = np.where(side_ids % 2 == 0, 1.0, -1.0)
    reps = np.repeat(np.arange(len(side_ids)), n_probe)
    uv = stratified_uv(n_probe, len(side_ids), rng)                                    # (n, n_probe, 2)
    pts = meshm.bary_to_points(scene.corners[tri], uv).reshape(-1, 3)
    nrm_side = scene.normals[tri] * sign[:, None]
    nrm = nrm_side[reps]
    dirs = _cosine_dirs(nrm_side, rng, repeat=n_probe)
    off = 1e-5 * scene.diagonal
    hit, _, u_hit, v_hit, back = caster_all.intersect(pts + off * nrm, dirs, barycentrics=True)
    # A back side is kept if it emits, if light reaches its probe points directly, or if its
    # probe rays hit an emitting side or a directly lit point (one bounce); deeper darkness
    # (light only after two or more bounces) is left without back elements. The cheap tests
    # (an emitter hit, the sky) go first; the shadow rays of the others only for sides not yet
    # known to be reached, a few probes per side first (a lit side mostly shows it at once).
    em = _emits(scene)
    reach = np.zeros(2 * T, bool)
    reach[2 * np.flatnonzero(em & scene.two_sided) + 1] = True
    ok = hit >= 0
    hit_emitter = ok & em[np.maximum(hit, 0)] & (~back | scene.two_sided[np.maximum(hit, 0)])
    reach[side_ids[reps[hit_emitter]]] = True
    if scene.sky is not None and scene.sky.radiance.max() > 0:
        reach[side_ids[reps[~ok]]] = True
    sel = np.flatnonzero(ok & ~hit_emitter)
    ht = hit[sel]
    q = meshm.bary_to_points(scene.corners[ht], np.stack([u_hit[sel], v_hit[sel]], 1)[:, None, :])[:, 0]
    qn = scene.normals[ht] * np.where(back[sel], -1.0, 1.0)[:, None]
    probe_index = np.arange(len(reps)) - reps * n_probe
    first = min(n_probe, FIRST_PROBES)
    for lo, hi in ((0, first), (first, n_probe)):
        for rows, x, nx in ((np.arange(len(reps)), pts + off * nrm, nrm), (sel, q + off * qn, qn)):
            todo = (probe_index[rows] >= lo) & (probe_index[rows] < hi) & ~reach[side_ids[reps[rows]]]
            if np.any(todo):
                lit = _directly_lit(scene, caster_occ, x[todo], nx[todo], rng, off)
                reach[side_ids[reps[rows[todo]]][lit]] = True
    front = cand
    back = cand[scene.two_sided[cand] & reach[2 * cand + 1]]
    skipped = int(np.count_nonzero(scene.two_sided[cand])) - len(back)
    tris = np.concatenate([front, back])
    signs = np.concatenate([np.ones(len(front), np.int8), -np.ones(len(back), np.int8)])
    return tris, signs, skipped


def _occlusion_possible(scene, max_triangles=200):
    """(2T, 2T) bool over side ids (2 t + back), or None meaning "always cast visibility rays".

    A pair of sides (a, b) needs visibility rays only if some shadow-casting triangle has a point
    strictly in front of both a's and b's planes (on their lit sides) inside the pair's bounds.
    Checked exactly per edge for scenes up to ``max_triangles`` valid triangles.
    """
    tri = np.flatnonzero(scene.valid)
    if len(tri) > max_triangles:
        return None
    C = scene.corners[tri]                                   # (n, 3, 3)
    nrm = scene.normals[tri]
    n = len(tri)
    eps = 1e-6 * scene.diagonal
    occ = np.flatnonzero(scene.casts_shadows[tri])
    lo, hi = C.min(axis=1), C.max(axis=1)
    out = np.ones((2 * scene.T, 2 * scene.T), bool)
    # Signed heights of every occluder corner over every side's plane: (2n, m, 3).
    planes_n = np.concatenate([nrm, -nrm])
    planes_p = np.concatenate([C[:, 0], C[:, 0]])
    hgt = np.einsum("sd,mkd->smk", planes_n, C[occ]) - np.einsum("sd,sd->s", planes_n, planes_p)[:, None, None]
    sid = np.concatenate([2 * tri, 2 * tri + 1])
    src_tri = np.concatenate([np.arange(n), np.arange(n)])
    for a in range(2 * n):
        ha = hgt[a]                                          # (m, 3)
        hb = hgt                                             # (2n, m, 3)
        # Edge intervals where height > eps, for a and for every b, on each occluder edge.
        P_a, Q_a = ha, np.roll(ha, -1, axis=1)
        P_b, Q_b = hb, np.roll(hb, -1, axis=2)

        def interval(P, Q):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (eps - P) / (Q - P)
            lo_ = np.where(P > eps, 0.0, np.where(Q > eps, t, 2.0))
            hi_ = np.where(Q > eps, 1.0, np.where(P > eps, t, -1.0))
            return lo_, hi_

        la, ua = interval(P_a, Q_a)
        lb, ub = interval(P_b, Q_b)
        overlap = (np.maximum(la[None], lb) < np.minimum(ua[None], ub)).any(axis=2)   # (2n, m)
        # Bounds of the pair: the occluder must overlap them, and be neither triangle itself.
        box_lo = np.minimum(lo[src_tri[a]], lo[src_tri])
        box_hi = np.maximum(hi[src_tri[a]], hi[src_tri])
        inbox = np.all((lo[occ][None] < box_hi[:, None] - eps) & (hi[occ][None] > box_lo[:, None] + eps), axis=2)
        self_ = (occ[None, :] == src_tri[a]) | (occ[None, :] == src_tri[:, None])
        out[sid[a], sid] = (overlap & inbox & ~self_).any(axis=1)
    return out
