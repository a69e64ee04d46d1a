"""Gaps with light in them (a light 1 cm under a ceiling): found by probe rays, the sides behind
them cut along the outline of what lies in front, their elements refined."""

from __future__ import annotations

import numpy as np

from .. import mesh as meshm
from ..sampling import _cosine_dirs, stratified_uv
from .settings import _CONTACT_FRACTION, _CONTACT_MIN
from .sides import _emits


# Gap refinement splits an element while it is larger than this fraction of a square of the target
# edge.
_GAP_AREA = 0.25

def _gap_points(scene, caster_all, s, pts, nrm, rng, rays=16):
    """Which points (N,) lie in a gap: all ``rays`` cosine rays from each meet a surface closer
    than a quarter of the patch size (in a 1 cm gap nearly every ray does; at a room's 3-way
    corner at most 3 in 4 can, so all 16 at once happen about 1 % of the time).
    Returns (in_gap (N,), hit, close, back): the triangle each of the N x rays probe rays met,
    whether it was that close, and whether it met that triangle's back side."""
    p = np.repeat(pts, rays, axis=0)
    n = np.repeat(nrm, rays, axis=0)
    off = 1e-5 * scene.diagonal
    hit, dist, _, _, back = caster_all.intersect(p + off * n, _cosine_dirs(n, rng), barycentrics=True)
    close = (hit >= 0) & (dist < 0.25 * s.patch_size)
    return close.reshape(-1, rays).all(axis=1), hit, close, back


def _probe_gaps(scene, caster_all, s, tris, signs, tile_side, tile_uv, rng, n_probe=16, rays=16):
    """Gaps in front of the regular tiles: (gap (n,) bool per tile, pairs (m, 2) of (side index,
    triangle) where a gap point's close rays met that triangle, and where a gap point's close
    rays came from that triangle to the side they met).

    Probe points on every tile cast ``rays`` cosine rays each (``_gap_points``). A gap is mutual:
    the side a close ray met faces the ray's triangle across the same gap, so it gets that pair
    too. Without that, a side whose own probes all missed the gap kept no pair: on a ceiling whose
    diagonal runs under a light 5 cm below it, the triangle holding the smaller part of the light's
    footprint went uncut in 1 bake in 20-40 (16 probe points per 1.7 m tile, each needing all 16
    rays close), and its straddling patches shot the gap's trapped light into the room: +2 to
    +12 % on every wall and the floor of a furnished office. The light's back, whose points all
    lie in the gap, finds both ceiling triangles every time.
    """
    n = len(tile_side)
    if s.patch_size <= s.element_size * 1.0001 or n == 0:
        return np.zeros(n, bool), np.zeros((0, 2), np.int64)
    local = stratified_uv(n_probe, n, rng)                                        # (n, probes, 2)
    c = tile_uv[:, None]                                                           # (n, 1, 3, 2)
    uv = (c[..., 0, :] + local[..., 0:1] * (c[..., 1, :] - c[..., 0, :])
          + local[..., 1:2] * (c[..., 2, :] - c[..., 0, :])).reshape(-1, 2)
    reps = np.repeat(np.arange(n), n_probe)
    tri = tris[tile_side[reps]]
    pts = meshm.bary_to_points(scene.corners[tri], uv[:, None, :])[:, 0]
    nrm = scene.normals[tri] * signs[tile_side[reps], None]
    gap_point, hit, close, back = _gap_points(scene, caster_all, s, pts, nrm, rng, rays)
    close &= np.repeat(gap_point, rays)
    origin_side = np.repeat(tile_side[reps], rays)[close]
    # Each close ray pairs its own side with the triangle it met, and the side it met (when that
    # side is active) with the triangle it came from.
    side_of = np.full(2 * scene.T, -1, np.int64)
    side_of[2 * tris + (signs < 0)] = np.arange(len(tris))
    met = side_of[2 * hit[close] + back[close]]
    mutual = met >= 0
    pairs = np.concatenate([np.stack([origin_side, hit[close]], 1),
                            np.stack([met[mutual], tris[origin_side[mutual]]], 1)])
    pairs = np.unique(pairs.reshape(-1, 2), axis=0)
    return gap_point.reshape(n, n_probe).any(axis=1), pairs


def _gap_patches(scene, caster_all, s, mesh, sides, rng, n_probe=4):
    """(P,) bool: patches of ``sides`` (indices into the active sides) with a probe point in a gap."""
    pa = mesh.patches
    out = np.zeros(len(pa), bool)
    sidx = mesh.side_lookup[2 * pa.tri + (pa.side < 0)]
    cand = np.flatnonzero(np.isin(sidx, sides))
    if cand.size == 0:
        return out
    uv = stratified_uv(n_probe, len(cand), rng)
    pts = meshm.bary_to_points(pa.vertices[cand], uv).reshape(-1, 3)
    g = _gap_points(scene, caster_all, s, pts, np.repeat(pa.normal[cand], n_probe, axis=0), rng)[0]
    out[cand[g.reshape(-1, n_probe).any(axis=1)]] = True
    return out


def _gap_cuts(scene, s, tris, signs, pairs, max_lines=24):
    """({side index: (n, 3, 2) cut pieces in its (u, v)}, {side index: (n,) bool, piece inside the
    outline}, {side index: gap height, m} of the sides with light in their gap): the sides cut
    along the outlines, projected on each gap side, of the
    objects its gap points face (edges of their triangles not perpendicular to the side, used by
    one such triangle only, and within the gap's depth of the side's plane). Sides whose outline
    would take more than ``max_lines`` lines are left out (their tiles get fine patches instead).
    """
    cuts, inside, heights = {}, {}, {}
    depth = 0.25 * s.patch_size
    q = max(scene.diagonal, 1e-30) * 1e-7
    for side in np.unique(pairs[:, 0]):
        t, sign = tris[side], float(signs[side])
        nA = scene.normals[t] * sign
        objs = np.unique(scene.object_id[pairs[pairs[:, 0] == side, 1]])
        cand = np.flatnonzero(np.isin(scene.object_id, objs) & scene.valid & (scene.object_id != scene.object_id[t]))
        cand = cand[np.abs(scene.normals[cand] @ nA) > 0.1]
        if cand.size == 0:
            continue
        A0 = scene.corners[t, 0]
        e1, e2 = scene.corners[t, 1] - A0, scene.corners[t, 2] - A0
        G = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])

        def to_uv(pts):
            """Barycentrics (..., 2) on side triangle t of points (..., 3) in its plane."""
            rhs = np.stack([(pts - A0) @ e1, (pts - A0) @ e2], -1)
            return np.linalg.solve(G, rhs.reshape(-1, 2).T).T.reshape(pts.shape[:-1] + (2,))

        edges = _outline_edges(scene, cand, q)
        height = (edges - A0) @ nA                                                   # (e, 2)
        within = (np.abs(height) <= depth).all(axis=1)
        edges, height = edges[within], height[within]
        if len(edges) == 0 or len(edges) > max_lines:
            continue
        # Project on the side's plane and express in its barycentrics.
        flat = edges - height[..., None] * nA
        uv = to_uv(flat)
        gap_h = np.abs(height).mean(axis=1)                                          # (e,) gap heights
        # Only a gap with light in it needs rims and gap patches: what lies in front emits (a
        # light 1 cm under a ceiling), not a keyboard resting on a desk.
        bright = bool(np.any(_emits(scene)[cand]))
        rim = _rim_lines(s, nA, flat, gap_h, uv, to_uv) if bright else None
        pieces = meshm.cut_triangle(uv, rim=rim)
        if len(pieces) > 1:
            cuts[int(side)] = pieces
            if bright:
                inside[int(side)] = np.array([meshm.inside_outline(p.mean(axis=0), uv) for p in pieces])
                heights[int(side)] = float(np.median(gap_h))
            continue
        # Not cut: the whole side lies in the gap (the back of a light 1 cm under a ceiling).
        # Its own outline is the gap's rim: cut bands along it too.
        own = np.flatnonzero((scene.object_id == scene.object_id[t]) & scene.valid
                             & (np.abs(scene.normals @ nA) > 1 - 1e-6))
        own_edges = _outline_edges(scene, own, q)
        own_h = (own_edges - A0) @ nA
        own_edges = own_edges[(np.abs(own_h) <= 1e-6 * scene.diagonal).all(axis=1)]
        if s.gap_rim <= 0 or len(own_edges) == 0 or len(own_edges) > max_lines or not _emits(scene)[t]:
            continue
        own_uv = to_uv(own_edges)
        h = float(np.median(np.abs((scene.corners[cand].mean(axis=1) - A0) @ nA)))
        rim = _rim_lines(s, nA, own_edges, np.full(len(own_edges), h), own_uv, to_uv)
        pieces = meshm.cut_triangle(np.zeros((0, 2, 2)), rim=rim)
        if len(pieces) > 1:
            cuts[int(side)] = pieces
            inside[int(side)] = np.ones(len(pieces), bool)
            heights[int(side)] = h
    return cuts, inside, heights


def _outline_edges(scene, rows, q):
    """(e, 2, 3) edges of triangles ``rows`` used by one of them only (vertices welded on a grid
    of ``q`` metres): the outline of what they cover."""
    C = scene.corners[rows]                                                          # (c, 3, 3)
    ends = np.stack([C, np.roll(C, -1, axis=1)], 2).reshape(-1, 2, 3)                 # (3c, 2, 3)
    key = np.round(ends / q).astype(np.int64).reshape(-1, 6)
    # Both directions of an edge get one key: its endpoints in lexicographic order.
    d = key[:, :3] - key[:, 3:]
    first = d[np.arange(len(d)), np.argmax(d != 0, axis=1)]
    key = np.where((first > 0)[:, None], np.concatenate([key[:, 3:], key[:, :3]], 1), key)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return ends[cnt[inv.reshape(-1)] == 1]


def _rim_lines(s, nA, flat, gap_h, uv, to_uv):
    """Rim cuts for ``meshm.cut_triangle``: lines parallel to the outline segments ``flat``
    (e, 2, 3) (in the side's plane, normal nA; ``uv`` their barycentrics), ``s.gap_rim`` gap heights
    ``gap_h`` (e,) inside it, with the inside test of that outline; None when gap_rim is 0.
    The light escaping a gap comes from its first few heights, darker than the gap's inside."""
    if s.gap_rim <= 0:
        return None
    along = flat[:, 1] - flat[:, 0]
    m = np.cross(nA, along)
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-300)
    mid_uv = to_uv(0.5 * (flat[:, 0] + flat[:, 1]) + 1e-3 * gap_h[:, None] * m)
    inward = np.array([1.0 if meshm.inside_outline(p, uv) else -1.0 for p in mid_uv])
    shift = (s.gap_rim * gap_h * inward)[:, None, None] * m[:, None, :]
    return to_uv(flat + shift), lambda p, uv=uv: meshm.inside_outline(p, uv)


def _refine_gaps(scene, mesh, lit_gap, gap_heights, gap_elements, levels=2, warnings=None):
    """Split the elements of lit gap patches (``lit_gap`` (P,) bool) until their longest edge is at
    most ``gap_elements`` gap heights; returns how many were split.

    gap_heights : {side index: gap height, m} from ``_gap_cuts``. In a gap with light in it (a
    light 1 cm under a ceiling) the ceiling and the light's back light each other many times
    over (H there is 20 x the room's mean) and the light escapes at the rim, so the radiance
    falls from the middle to the rim over a few gap heights, faster than MEDIUM's elements (0.2 m
    in the Cornell box) follow. Measured there (texel RMSE of the ceiling over the light against
    Cycles, 16 texels/m): 2.0 % without, 0.9 % with (762 more elements). An element long but
    thin (a sliver along the rim) is not split further: 4-way splits keep its shape, and without
    that test the rim slivers made 3700 more elements of 1 cm^2 for 0.8 %. Graded elements (fine
    at the rim only) measured 0.9-2.1 % for as many or more. At most a tenth of the leaves (or
    1000) are split, as contact refinement (``estimate`` counts both); the level that would pass
    that is not made (a warning says so).
    """
    if gap_elements <= 0 or not gap_heights or not lit_gap.any():
        return 0
    total, budget = 0, max(int(_CONTACT_FRACTION * len(mesh.leaves)), _CONTACT_MIN)
    for _ in range(int(levels)):
        leaves = mesh.leaves
        el = mesh.elements
        leaves = leaves[lit_gap[mesh.element_patch[leaves]] & mesh.element_live[leaves]]
        side = mesh.side_lookup[2 * el.tri[leaves] + (el.side[leaves] < 0)]
        target = np.full(len(leaves), np.inf)
        for sd, h in gap_heights.items():
            target[side == sd] = gap_elements * h
        # Long and large: a sliver along the rim is not split into ever thinner slivers.
        split = leaves[(meshm.longest_edge(el.vertices[leaves]) > target) & (el.area[leaves] > _GAP_AREA * target ** 2)]
        if split.size == 0:
            break
        if total + split.size > budget:
            if warnings is not None:
                warnings.append(f"gap refinement stopped at its bound ({total} of {len(mesh.leaves)} elements "
                                f"split: a large emitter very close to a surface; raise gap_elements)")
            break
        meshm.split_elements(scene, mesh, split)
        total += int(split.size)
    return total
