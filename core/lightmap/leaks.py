"""Leak tests with the lightmap's own probe rays (``_Rays``, an Embree scene of the shadow-casting
triangles; light transport goes through ``core.incoming_at``).

``fix_leaks`` drops samples inside or behind geometry and samples cut off from their texel's
anchor (no light through walls); ``pierced``, ``near_gap`` and ``near_corner`` pick the samples
whose indirect light is gathered instead of interpolated (next to a line where another surface
passes through, a lit gap, a concave corner). Per-sample arrays in and out: positions (S, 3) m,
unit normals (S, 3), (S,) bool masks.
"""

from __future__ import annotations

import numpy as np

from ..mesh import flush_contact
from ..raycast import map_chunks
from ..sampling import row_ids
from ..scene import Scene
from .raster import TexelSamples
from .settings import LightmapSettings


# Rays per chunk of a ``_Rays`` query on its threads; rays of the inside tests per query.
_CHUNK = 1 << 15
_CHUNK_RAYS = 1 << 20


class _Rays:
    """Embree scene of the shadow-casting triangles (or of ``rows``), shifted to its centre for
    float32 precision; queries of many rays run in chunks on ``threads`` threads."""

    def __init__(self, scene: Scene, rows=None, threads=1):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.threads = max(1, int(threads))
        self.rows = np.flatnonzero(scene.valid & scene.casts_shadows) if rows is None else np.asarray(rows)
        lo, hi = scene.bounds
        self.centre = 0.5 * (lo + hi)
        self.eps = max(scene.diagonal, 1e-9) * 1e-5
        self.normals = scene.normals
        # Emitting triangles (their back faces do not make a sample inside), made once per bake.
        e = scene.emission
        self.emissive = np.maximum(np.maximum(e[:, 0], e[:, 1]), e[:, 2]) > 0
        self._scene = None
        if len(self.rows):
            self._scene = rtcore_scene.EmbreeScene()
            soup = np.ascontiguousarray(scene.corners[self.rows] - self.centre, np.float32)
            TriangleMesh(self._scene, soup)
            # Commit the scene now (Embree does at the first query), from one thread.
            self._scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32), query="OCCLUDED")

    def closed_objects(self, scene: Scene):
        """A _Rays of only the closed objects among these triangles (``_closed_rows``), or None;
        built once and kept (the bake shares one _Rays across its images)."""
        if not hasattr(self, "_closed"):
            rows = _closed_rows(scene, self.rows)
            self._closed = _Rays(scene, rows, self.threads) if rows.size else None
        return self._closed

    def first_hit(self, origins, dirs):
        """(tri (R,) int scene row or -1, t (R,) float) of the first hits."""
        R = len(origins)
        if self._scene is None or R == 0:
            return np.full(R, -1, np.int64), np.full(R, np.inf)
        o = np.ascontiguousarray(origins - self.centre, np.float32)
        d = np.ascontiguousarray(dirs, np.float32)

        def run(lo, hi):
            out = self._scene.run(o[lo:hi], d[lo:hi], output=1)
            return out["primID"].astype(np.int64), out["tfar"].astype(np.float64)

        parts = map_chunks(run, R, self.threads, _CHUNK)
        prim = np.concatenate([p[0] for p in parts])
        tri = np.where(prim >= 0, self.rows[np.maximum(prim, 0)], -1)
        return tri, np.where(prim >= 0, np.concatenate([p[1] for p in parts]), np.inf)

    def occluded(self, origins, dirs, dists):
        """(R,) bool: something blocks the ray before ``dists``."""
        R = len(origins)
        if self._scene is None or R == 0:
            return np.zeros(R, bool)
        o = np.ascontiguousarray(origins - self.centre, np.float32)
        d = np.ascontiguousarray(dirs, np.float32)
        far = np.ascontiguousarray(np.broadcast_to(dists, (R,)), np.float32)

        def run(lo, hi):
            return self._scene.run(o[lo:hi], d[lo:hi], query="OCCLUDED", dists=far[lo:hi].copy()) == 0

        return np.concatenate(map_chunks(run, R, self.threads, _CHUNK))


def _frame(n):
    """Orthonormal tangents (t, b) for unit normals n (S, 3) (Duff et al. 2017)."""
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    bb = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * bb, -sign * n[:, 0]], 1)
    b = np.stack([bb, sign + n[:, 1] ** 2 * a, -n[:, 1]], 1)
    return t, b


def _closed_rows(scene: Scene, rows: np.ndarray) -> np.ndarray:
    """The subset of ``rows`` whose objects are closed, consistently oriented surfaces.

    Corners are welded by position (1e-7 of the scene's size); an object is closed when each of
    its directed edges occurs once and its reverse once (every edge between exactly two
    triangles that wind it oppositely): a box with its bottom, a merged room, not a lone plane.
    """
    rows = np.asarray(rows, np.int64)
    if rows.size == 0:
        return rows
    q = max(scene.diagonal, 1e-30) * 1e-7
    vid = row_ids(np.round(scene.corners[rows].reshape(-1, 3) / q).astype(np.int64)).reshape(-1, 3)
    _, obj = np.unique(scene.object_id[rows], return_inverse=True)
    nv = int(vid.max()) + 1
    a, b = vid.reshape(-1), np.roll(vid, -1, axis=1).reshape(-1)
    o = np.repeat(obj, 3)
    proper = a != b
    fwd = np.stack([o * nv + a, b], 1)
    rev = np.stack([o * nv + b, a], 1)
    ids = row_ids(np.concatenate([fwd, rev]))
    fwd_id, rev_id = ids[:len(fwd)], ids[len(fwd):]
    counts = np.bincount(fwd_id, minlength=int(ids.max()) + 1)
    has_rev = counts[rev_id] == 1
    edge_ok = (counts[fwd_id] == 1) & has_rev
    bad = np.zeros(int(obj.max()) + 1, bool)
    np.logical_or.at(bad, o[proper], ~edge_ok[proper])
    return rows[~bad[obj]]


def _buried(scene: Scene, closed: _Rays, origin, dirs, max_hits=64):
    """(R,) bool: the ray from ``origin`` (R, 3) along unit ``dirs`` crosses the surface of some
    closed object of ``closed`` an odd number of times, the first time from its back: the
    origin lies in that object's solid (parity, so planes crossing the solid do not matter)."""
    R = len(origin)
    out = np.zeros(R, bool)
    if closed._scene is None or R == 0:
        return out
    rec_ray, rec_obj, rec_back = [], [], []
    live = np.arange(R)
    o = origin.copy()
    for _step in range(max_hits):
        tri, t = closed.first_hit(np.take(o, live, axis=0), np.take(dirs, live, axis=0))
        hit = np.flatnonzero(tri >= 0)
        if hit.size == 0:
            break
        live, tri, t = live[hit], tri[hit], t[hit]
        rec_ray.append(live)
        rec_obj.append(scene.object_id[tri])
        d_live = np.take(dirs, live, axis=0)
        rec_back.append(np.einsum("rd,rd->r", d_live, np.take(scene.normals, tri, axis=0)) > 0)
        o[live] = np.take(o, live, axis=0) + (t + closed.eps)[:, None] * d_live
    if not rec_ray:
        return out
    ray, obj, back = np.concatenate(rec_ray), np.concatenate(rec_obj), np.concatenate(rec_back)
    key = ray.astype(np.int64) * (int(scene.object_id.max()) + 1) + obj
    # np.unique's first index is the earliest crossing of that object (hits were recorded in order).
    _, first, count = np.unique(key, return_index=True, return_counts=True)
    inside = (count % 2 == 1) & back[first]
    out[ray[first[inside]]] = True
    return out


def fix_leaks(scene: Scene, samples: TexelSamples, settings: LightmapSettings, rays: _Rays | None = None):
    """(S,) bool keep-mask: False for samples inside or behind geometry, or cut off from their texel.

    Three tests, all with rays (after tests 1 and 2, a texel with fewer than ``valid_fraction`` of
    its samples left loses them all and goes to the fill):
    1. Inside: ``leak_rays`` stratified cosine rays over the sample's front hemisphere; if at least
       ``backface_fraction`` of them hit back faces of non-emissive triangles, the sample lies inside
       geometry (under a box standing on it, inside a wall crossing it) and is dropped. The rays
       of the grid's diagonal cells go first (4 of 16): a sample none of which meets a back face
       (nor leaves a closed solid, test 2) is outside and casts no more (most samples: the test's
       rays drop to about a quarter).
    2. Inside a closed object: the same rays, counted against the closed objects alone (see
       ``_closed_rows``); a sample is dropped when at least ``backface_fraction`` of them leave
       some closed object's solid (an odd number of crossings, the first from its back). This
       catches what test 1 misses when another surface passes through the solid: a box sunk into
       a floor and through a wall shows the floor sample under it the wall's front face inside.
    3. Coherence: each texel's anchor is its kept sample nearest the texel centre; another sample of
       the texel is kept only if the segment between the two, lifted half a texel off the surface,
       is free (a thin wall standing on a floor cuts its texels in two; only the anchor's side counts).
    Before 3, samples lying flat against another surface (``mesh.flush_contact``: a box's bottom
    on a floor, whose rays, lifted off it, start under the floor) are dropped too.
    """
    S = len(samples.texel)
    keep = np.ones(S, bool)
    if S == 0 or not settings.leak_fix:
        return keep
    rays = rays or _Rays(scene)
    rng = np.random.default_rng(settings.seed)
    K = settings.leak_rays

    # Inside test: stratified cosine directions (a g x g grid of radius and turn cells),
    # jittered per sample and direction.
    g = int(np.ceil(np.sqrt(K)))
    jj, ii = np.divmod(np.arange(K), g)
    jitter = rng.random((K, 2, S))
    n = samples.normal
    t, b = _frame(n)
    emissive = rays.emissive
    origin = samples.position + rays.eps * n
    closed = rays.closed_objects(scene)

    def count(rows, ks):
        """(back (r,), buried (r,)) int: how many of directions ``ks`` from ``rows`` meet a back
        face / leave a closed solid. All directions' rays go in one query (the walk through the
        closed objects takes a dozen rounds of hits, whatever the number of rays), for about
        _CHUNK_RAYS rays at a time."""
        ks = np.asarray(ks)
        step = max(1, _CHUNK_RAYS // max(len(ks), 1))
        if len(rows) > step:
            parts = [count(rows[lo:lo + step], ks) for lo in range(0, len(rows), step)]
            return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        u1 = (ii[ks, None] + jitter[ks, 0][:, rows]) / g                                  # (k, r)
        u2 = (jj[ks, None] + jitter[ks, 1][:, rows]) / int(np.ceil(K / g))
        r, phi = np.sqrt(u1).reshape(-1, 1), 2 * np.pi * u2.reshape(-1, 1)
        z = np.sqrt(np.maximum(0.0, 1.0 - u1)).reshape(-1, 1)
        # (Rows are gathered with np.take: the same values as indexing, several times faster.)
        t_r, b_r, n_r = (np.tile(np.take(a, rows, axis=0), (len(ks), 1)) for a in (t, b, n))
        d = r * np.cos(phi) * t_r + r * np.sin(phi) * b_r + z * n_r
        o = np.tile(np.take(origin, rows, axis=0), (len(ks), 1))
        tri, _ = rays.first_hit(o, d)
        hit = np.flatnonzero(tri >= 0)
        is_back = np.zeros(len(o), bool)
        is_back[hit] = (np.einsum("sd,sd->s", np.take(d, hit, axis=0), np.take(rays.normals, tri[hit], axis=0)) > 0) \
            & ~emissive[tri[hit]]
        buried = _buried(scene, closed, o, d) if closed is not None else np.zeros(len(o), bool)
        shape = (len(ks), len(rows))
        return is_back.reshape(shape).sum(axis=0), buried.reshape(shape).sum(axis=0)

    # The diagonal cells first (one per ring of radius and per turn): a sample none of whose
    # rays there meets a back face or leaves a closed solid is outside and casts no more.
    back, buried = count(np.arange(S), np.flatnonzero(ii == jj))
    doubt = np.flatnonzero((back > 0) | (buried > 0))
    if doubt.size:
        more_back, more_buried = count(doubt, np.flatnonzero(ii != jj))
        back[doubt] += more_back
        buried[doubt] += more_buried
    keep = (back < settings.backface_fraction * K) & (buried < settings.backface_fraction * K)
    # Flat against another surface (a box's bottom on a floor): the rays start beyond it.
    idx = np.flatnonzero(keep)
    keep[idx] = ~flush_contact(scene, samples.triangle[idx], samples.position[idx], n[idx], rays.eps)
    if settings.valid_fraction > 0:
        # A texel whose samples lie mostly inside geometry is left to the fill, as one whose
        # samples all do: a sliver of visible floor at a cabinet's foot would set it alone.
        n_all = np.bincount(samples.texel, minlength=samples.width * samples.height)
        n_kept = np.bincount(samples.texel[keep], minlength=samples.width * samples.height)
        keep &= (n_kept >= settings.valid_fraction * np.maximum(n_all, 1))[samples.texel]

    # Coherence: each texel's anchor is its kept sample nearest the texel centre.
    W = samples.width
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return keep
    tex = samples.texel[idx]
    centre = np.stack([tex % W + 0.5, tex // W + 0.5], 1)
    dist = np.linalg.norm(samples.xy[idx] - centre, axis=1)
    order = np.lexsort((dist, tex))
    tex_o = tex[order]
    first = np.r_[True, tex_o[1:] != tex_o[:-1]]
    anchor_of_texel = np.full(samples.width * samples.height, -1, np.int64)
    anchor_of_texel[tex_o[first]] = idx[order[first]]
    others = idx[anchor_of_texel[tex] != idx]
    if others.size:
        anc = anchor_of_texel[samples.texel[others]]
        size = samples.texel_size.reshape(-1)[samples.texel[others]]
        lift = np.maximum(0.5 * size, 4 * rays.eps)
        p0 = samples.position[anc] + lift[:, None] * samples.normal[anc]
        p1 = samples.position[others] + lift[:, None] * samples.normal[others]
        seg = p1 - p0
        length = np.linalg.norm(seg, axis=1)
        ok = length > 1e-12
        dirs = np.where(ok[:, None], seg / np.maximum(length, 1e-300)[:, None], n[others])
        blocked = rays.occluded(p0, dirs, np.where(ok, length, 0.0))
        keep[others[blocked & ok]] = False
    return keep


def near_gap(solution, positions, normals, reach, chunk: int = 4096) -> np.ndarray:
    """(N,) bool: points within ``reach`` metres (scalar or (N,); plus the patch's radius) of a bright patch inside
    a gap, on a surface facing the same way (solution._mesh.patch_gap; none without it).

    Bright: reflecting more than twice the area-weighted mean of the patches that do not emit (the
    ceiling over a light 1 cm under it); a dark gap (the floor under a box resting on it) has no
    light to escape. positions (N, 3) m, normals (N, 3) unit: surface points, as given to
    core.incoming_at.
    """
    out = np.zeros(len(positions), bool)
    mesh = getattr(solution, "_mesh", None)
    gap = getattr(mesh, "patch_gap", None)
    if gap is None or not np.any(gap):
        return out
    pa = mesh.patches
    refl = np.maximum(solution.patch_radiance - solution.patch_emission, 0.0).sum(axis=1)
    dark = solution.patch_emission.max(axis=1) <= 0
    mean = np.average(refl[dark], weights=pa.area[dark]) if dark.any() else 0.0
    g = np.flatnonzero(gap & (refl > 2.0 * mean))
    if g.size == 0:
        return out
    c, n = pa.centroid[g], pa.normal[g]
    rad = np.linalg.norm(pa.vertices[g] - c[:, None], axis=2).max(axis=1)
    reach = np.broadcast_to(np.asarray(reach, np.float64), (len(positions),))
    for lo in range(0, len(positions), chunk):
        sl = slice(lo, lo + chunk)
        d2 = np.sum((positions[sl, None, :] - c[None]) ** 2, axis=2)
        facing = normals[sl] @ n.T > 0.9
        out[sl] = np.any((d2 < (rad[None] + reach[sl, None]) ** 2) & facing, axis=1)
    return out


def near_corner(scene: Scene, positions, normals, reach, rays: _Rays | None = None, directions: int = 8,
                seed: int = 0) -> np.ndarray:
    """(N,) bool: surface points within ``reach`` metres (scalar or (N,)) of a surface that stands
    on theirs: some segment along the point's surface, just above it (4 ray epsilons), meets a
    surface within ``reach`` (a concave corner between two walls, the foot of a box on a floor).

    positions, normals : (N, 3) m and unit normals (the lit side). ``directions`` segments per
    point, evenly spread and randomly turned per point.
    """
    N = len(positions)
    reach = np.broadcast_to(np.asarray(reach, np.float64), (N,))
    hit = np.zeros(N, bool)
    if N == 0:
        return hit
    rays = rays or _Rays(scene)
    rng = np.random.default_rng(seed)
    n = np.asarray(normals, np.float64)
    t, b = _frame(n)
    p = np.asarray(positions, np.float64) + 4.0 * rays.eps * n
    turn = rng.random(N) * 2 * np.pi / directions
    for k in range(directions):
        todo = np.flatnonzero(~hit & (reach > 0))
        if todo.size == 0:
            break
        ang = turn[todo] + 2 * np.pi * k / directions
        d = np.cos(ang)[:, None] * t[todo] + np.sin(ang)[:, None] * b[todo]
        hit[todo] = rays.occluded(p[todo], d, reach[todo])
    return hit


def pierced(scene: Scene, samples: TexelSamples, keep: np.ndarray, reach: float, rays: _Rays | None = None,
            directions: int = 8, seed: int = 0) -> np.ndarray:
    """(S,) bool: kept samples within ``reach`` metres of a line where another surface passes
    through theirs (a box sunk into the floor, a beam through a wall).

    From each sample, ``directions`` segments of length ``reach`` run along its surface (evenly
    spread, randomly turned per sample), once just above it and once just below it (4 ray
    epsilons off). A surface that passes through blocks the same direction on both sides, and
    the sample's own surface goes on beyond it (a short probe across the surface there finds the
    sample's own object). Not counted: a surface that stands on the sample's (a wall on a floor,
    a box resting on it: one side only) and a surface the sample's ends on (the side of a box
    resting on the floor: nothing of the box beyond the floor).
    """
    S = len(samples.texel)
    out = np.zeros(S, bool)
    idx = np.flatnonzero(keep)
    if idx.size == 0 or reach <= 0:
        return out
    rays = rays or _Rays(scene)
    rng = np.random.default_rng(seed)
    n = samples.normal[idx]
    t, b = _frame(n)
    lift = 4.0 * rays.eps
    p = samples.position[idx]
    own = scene.object_id[samples.triangle[idx]]
    turn = rng.random(idx.size) * 2 * np.pi / directions
    both = np.zeros(idx.size, bool)
    for k in range(directions):
        todo = np.flatnonzero(~both)
        if todo.size == 0:
            break
        ang = turn[todo] + 2 * np.pi * k / directions
        d = np.cos(ang)[:, None] * t[todo] + np.sin(ang)[:, None] * b[todo]
        tri, dist = rays.first_hit(p[todo] + lift * n[todo], d)
        up = (tri >= 0) & (dist < reach)
        sel, d, dist = todo[up], d[up], dist[up]
        if sel.size == 0:
            continue
        down = rays.occluded(p[sel] - lift * n[sel], d, np.full(sel.size, float(reach)))
        sel, d, dist = sel[down], d[down], dist[down]
        if sel.size == 0:
            continue
        # Does the sample's own surface go on beyond the blocker? Probe across it just past it.
        q = p[sel] + (dist + 4.0 * rays.eps)[:, None] * d + 2.0 * lift * n[sel]
        tri_q, dist_q = rays.first_hit(q, -n[sel])
        goes_on = (tri_q >= 0) & (dist_q < 4.0 * lift) & (scene.object_id[np.maximum(tri_q, 0)] == own[sel])
        both[sel[goes_on]] = True
    out[idx] = both
    return out
