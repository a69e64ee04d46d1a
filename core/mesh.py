"""Elements from triangles: a two-level mesh (patches shoot, elements receive) with adaptive splits.

Every valid triangle side that can receive or emit light is cut by a regular barycentric grid into
t x t tiles; a tile is one patch of k x k elements, or where surfaces are close, k x k patches of one
element each; an element can later be split into 4 children
(midpoint subdivision) where light changes fast, up to a bounded number of levels. Grid cells are
stored by their corners in the triangle's barycentric coordinates (u, v) (point = (1-u-v) c0 +
u c1 + v c2), so a ray hit (triangle, u, v) finds its patch and element by arithmetic alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .sampling import _cosine_dirs


@lru_cache(maxsize=64)
def grid_cells(n: int) -> np.ndarray:
    """(n*n, 3, 2) float: corners (u, v) of a regular n-grid on the unit triangle, in lookup order.

    Up cells (i, j), i + j <= n-1: corners (i,j), (i+1,j), (i,j+1); then down cells, i + j <= n-2:
    (i+1,j), (i+1,j+1), (i,j+1); all divided by n. ``grid_lookup`` inverts this order.
    """
    up = [((i, j), (i + 1, j), (i, j + 1)) for i in range(n) for j in range(n - i)]
    down = [((i + 1, j), (i + 1, j + 1), (i, j + 1)) for i in range(n - 1) for j in range(n - 1 - i)]
    cells = np.array(up + down, dtype=np.float64).reshape(-1, 3, 2) / n
    cells.setflags(write=False)
    return cells


def grid_lookup(u, v, n):
    """Cell index (N,) int in ``grid_cells(n)`` order and the local (a, b) (N,) within the cell.

    u, v : (N,) barycentrics; n : (N,) int grid resolution per point. Points on or slightly
    outside the triangle's border are clamped to the nearest cell.
    """
    n = np.asarray(n, np.int64)
    su, sv = np.clip(u, 0, 1) * n, np.clip(v, 0, 1) * n
    i = np.clip(np.floor(su), 0, n - 1).astype(np.int64)
    j = np.clip(np.floor(sv), 0, n - 1).astype(np.int64)
    fu, fv = su - i, sv - j
    down = (fu + fv >= 1.0) & (i + j <= n - 2)
    # Clamp points just outside the hypotenuse back into the last up cell of their row.
    over = ~down & (i + j > n - 1)
    j = np.where(over, n - 1 - i, j)
    fv = np.where(over, np.clip(sv - j, 0, 1 - fu), fv)
    up_index = i * n - (i * (i - 1)) // 2 + j
    down_index = n * (n + 1) // 2 + i * (n - 1) - (i * (i - 1)) // 2 + j
    index = np.where(down, down_index, up_index)
    a = np.where(down, fu + fv - 1.0, fu)
    b = np.where(down, 1.0 - fu, fv)
    return index, np.clip(a, 0, 1), np.clip(b, 0, 1)


def map_cells(parent: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Corners of ``local`` cells (L, 3, 2) placed in each ``parent`` cell (N, 3, 2) -> (N, L, 3, 2)."""
    c0 = parent[:, None, None, 0, :]
    e1 = (parent[:, 1] - parent[:, 0])[:, None, None, :]
    e2 = (parent[:, 2] - parent[:, 0])[:, None, None, :]
    return c0 + local[None, :, :, 0:1] * e1 + local[None, :, :, 1:2] * e2


def bary_to_points(corners: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Points (N, ..., 3) from triangle corners (N, 3, 3) and barycentrics uv (N, ..., 2):
    c0 + u (c1 - c0) + v (c2 - c0), one coordinate at a time (numpy's loops then run along the
    points, not over three coordinates: several times faster, the same values bit for bit)."""
    shape = (corners.shape[0],) + (1,) * (uv.ndim - 2)
    u, v = uv[..., 0], uv[..., 1]
    out = np.empty(np.broadcast_shapes(shape, u.shape) + (3,))
    for c in range(3):
        c0 = corners[:, 0, c]
        e1 = (corners[:, 1, c] - c0).reshape(shape)
        e2 = (corners[:, 2, c] - c0).reshape(shape)
        out[..., c] = c0.reshape(shape) + u * e1 + v * e2
    return out


def inset_bary(corners: np.ndarray, bary: np.ndarray, dist) -> np.ndarray:
    """Barycentrics (N, 3) of points ``bary`` (N, 3) on triangles ``corners`` (N, 3, 3) moved
    ``dist`` metres towards each triangle's centroid (at most a quarter of the way there).

    Rays from a point exactly on a junction (a wall's foot line, a corner) start on the other
    surface's plane; a few ray offsets inside, they do not.
    """
    pos = np.einsum("nk,nkd->nd", bary, corners)
    reach = np.linalg.norm(corners.mean(axis=1) - pos, axis=1)
    lam = np.minimum(0.25, dist / np.maximum(reach, 1e-300))[:, None]
    return (1.0 - lam) * bary + lam / 3.0


@dataclass
class Cells:
    """A set of triangle-side cells (patches or elements). N cells.

    tri (N,) int input triangle; side (N,) int8 +1 front / -1 back; uv (N, 3, 2) corners in the
    triangle's barycentrics; vertices (N, 3, 3) metres; normal (N, 3) unit, facing the lit side;
    centroid (N, 3); area (N,) m^2.
    """

    tri: np.ndarray
    side: np.ndarray
    uv: np.ndarray
    vertices: np.ndarray
    normal: np.ndarray
    centroid: np.ndarray
    area: np.ndarray

    @classmethod
    def build(cls, scene, tri, side, uv):
        corners = scene.corners[tri]
        vertices = bary_to_points(corners, uv)
        normal = scene.normals[tri] * side[:, None]
        # Area scales with the cell's share of the triangle's barycentric area (1/2).
        e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        frac = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        return cls(tri=tri, side=side.astype(np.int8), uv=uv, vertices=vertices, normal=normal,
                   centroid=vertices.mean(axis=1), area=scene.areas[tri] * frac)

    def __len__(self):
        return int(self.tri.shape[0])


def longest_edge(corners: np.ndarray) -> np.ndarray:
    """(N,) m: the longest edge of each triangle ``corners`` (N, 3, 3)."""
    return np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)


def subdivision_levels(scene, tris, size):
    """(n,) int >= 1: grid resolution so that cells of triangles ``tris`` have edges <= ``size``
    (a length, or (n,) lengths)."""
    edges = longest_edge(scene.corners[tris])
    return np.maximum(1, np.ceil(edges / size - 1e-9)).astype(np.int64)


@dataclass
class TwoLevelMesh:
    """Patches (shooters) and elements (receivers) of every active triangle side.

    Each side is cut into tiles: a regular t-grid (the patch size), or, where another surface lies
    close in front (an emitter 1 cm under a ceiling), triangles cut along its outline
    (``cut_triangle``) so no shooter straddles it. A tile carries a q-grid of patches, each a
    patch_k-grid of elements (regular tiles: one patch of k x k elements, or k x k patches of one
    element each where a gap was too intricate to cut along).

    sides_tri (S,), sides_sign (S,): the active triangle sides; side_lookup (2T,): the active
    side of side id 2 t + (back), or -1; tile_t (S,) (0 for a side cut along a gap's outline),
    elem_k (S,): grid resolutions; tile_start (S,): first tile of each side; tile_uv (n_tiles, 3,
    2): tile corners in the side triangle's (u, v); tile_q (n_tiles,): patches along a tile's edge;
    tile_patch_start (n_tiles,): first patch of each tile; patch_k (P,): elements along a
    patch's edge; patches: Cells (P); elements: Cells (E, leaves and inner nodes); element_patch
    (E,), element_level (E,), element_children (E,) (first of 4 children, -1 for a leaf);
    base_start (P,): first level-0 element of each patch; element_live (E,): False for buried
    elements (inside closed volumes: under a box standing on a floor), which take no part in patch
    averages. After ``bury``, patches.area is the live area. patch_gap (P,) bool or None: patches
    inside a gap (set by the solve; their corners are not welded to the rest).
    """

    sides_tri: np.ndarray
    sides_sign: np.ndarray
    tile_t: np.ndarray
    elem_k: np.ndarray
    tile_start: np.ndarray
    tile_q: np.ndarray
    tile_uv: np.ndarray
    tile_patch_start: np.ndarray
    patch_k: np.ndarray
    side_lookup: np.ndarray
    patches: Cells
    elements: Cells
    element_patch: np.ndarray
    element_level: np.ndarray
    element_children: np.ndarray
    base_start: np.ndarray
    element_live: np.ndarray = None
    patch_gap: np.ndarray = None

    def weight(self, idx) -> np.ndarray:
        """(len(idx),) m^2: element areas for patch averages; 0 for buried elements."""
        return self.elements.area[idx] * self.element_live[idx]

    def members(self, leaves) -> tuple[np.ndarray, np.ndarray]:
        """(order (L,), starts (P + 1,)): positions in ``leaves`` (L,) grouped by patch; patch p's
        are order[starts[p]:starts[p + 1]]."""
        ep = self.element_patch[leaves]
        order = np.argsort(ep, kind="stable")
        return order, np.searchsorted(ep[order], np.arange(len(self.patches) + 1))

    @property
    def leaves(self) -> np.ndarray:
        """(E_leaf,) int: indices of the elements that are not split."""
        return np.flatnonzero(self.element_children < 0)


def _grid_children(parent_uv, levels):
    """Cells of a levels[i]-grid inside each parent cell i, parent by parent: (owner (N,), uv (N, 3, 2))."""
    owner, uv = [], []
    for lv in np.unique(levels):
        idx = np.flatnonzero(levels == lv)
        cells = grid_cells(int(lv))
        owner.append(np.repeat(idx, len(cells)))
        uv.append(map_cells(parent_uv[idx], cells).reshape(-1, 3, 2))
    order = np.argsort(np.concatenate(owner), kind="stable")
    return np.concatenate(owner)[order], np.concatenate(uv)[order]


def tile_grid(scene, sides_tri, patch_size):
    """Regular tiles of every side: (t (S,), tile_side (n,), tile_uv (n, 3, 2)), edges <= patch_size."""
    t = subdivision_levels(scene, sides_tri, patch_size)
    unit = np.broadcast_to(_UNIT, (len(sides_tri), 3, 2))
    tile_side, tile_uv = _grid_children(unit, t)
    return t, tile_side, tile_uv


_UNIT = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])


def _clip(poly, s, keep_positive):
    """The part of convex polygon ``poly`` (n, 2) where the signed distances ``s`` (n,) have the kept sign."""
    s = s if keep_positive else -s
    out = []
    for i in range(len(poly)):
        j = (i + 1) % len(poly)
        if s[i] >= 0:
            out.append(poly[i])
        if (s[i] >= 0) != (s[j] >= 0):
            out.append(poly[i] + (poly[j] - poly[i]) * (s[i] / (s[i] - s[j])))
    return np.array(out)


def _poly_area(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _split(polys, lines, min_area):
    """Convex polygons (list of (n, 2)) cut along every line (L, 2, 2) that crosses them, unless a
    part would be smaller than ``min_area``."""
    for p, q in np.asarray(lines, np.float64).reshape(-1, 2, 2):
        d = q - p
        length = float(np.hypot(d[0], d[1]))
        if length < 1e-12:
            continue
        nrm = np.array([-d[1], d[0]]) / length
        c = float(nrm @ p)
        nxt = []
        for poly in polys:
            sd = poly @ nrm - c
            if sd.max() <= 1e-9 or sd.min() >= -1e-9:
                nxt.append(poly)
                continue
            a, b = _clip(poly, sd, True), _clip(poly, sd, False)
            if len(a) < 3 or len(b) < 3 or min(_poly_area(a), _poly_area(b)) < min_area:
                nxt.append(poly)
            else:
                nxt += [a, b]
        polys = nxt
    return polys


def inside_outline(point, segments):
    """Is ``point`` (2,) inside the closed outline made of ``segments`` (L, 2, 2)? (even-odd rule)"""
    a, b = segments[:, 0], segments[:, 1]
    up = (a[:, 1] > point[1]) != (b[:, 1] > point[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a[:, 0] + (point[1] - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return bool(np.count_nonzero(up & (x > point[0])) % 2)


def cut_triangle(lines, min_area=1e-6, rim=None):
    """Triangles (n, 3, 2) in (u, v) tiling the unit triangle cut along ``lines`` (L, 2, 2).

    Each line (two points) splits every convex piece it crosses in two, unless a part would be
    smaller than ``min_area`` (of the unit triangle's 1/2); the convex pieces are fanned into
    triangles with the parent's orientation. rim : (lines (K, 2, 2), inside(point (2,)) -> bool)
    or None: pieces whose centroid is inside are cut along those lines too.
    """
    polys = _split([_UNIT.copy()], lines, min_area)
    if rim is not None:
        # Rim bands: pieces inside the outline are cut again along lines parallel to it.
        rim_lines, inside = rim
        polys = [q for poly in polys
                 for q in (_split([poly], rim_lines, min_area) if inside(poly.mean(axis=0)) else [poly])]
    tris = []
    for poly in polys:
        # Drop repeated and collinear corners (a line through a corner), then fan.
        keep = [pt for i, pt in enumerate(poly) if np.hypot(*(pt - poly[i - 1])) > 1e-12]
        pts = [pt for i, pt in enumerate(keep)
               if abs(np.cross(pt - keep[i - 1], keep[(i + 1) % len(keep)] - pt)) > 1e-12]
        tris += [np.stack([pts[0], pts[i], pts[i + 1]]) for i in range(1, len(pts) - 1)]
    return np.array(tris).reshape(-1, 3, 2)


def _local_in_tiles(uv, tile_uv):
    """Best tile (n,) among ``tile_uv`` (m, 3, 2) for points ``uv`` (n, 2), and local (a, b) in it."""
    c0 = tile_uv[:, 0]
    e1, e2 = tile_uv[:, 1] - c0, tile_uv[:, 2] - c0
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    det = np.where(np.abs(det) > 1e-300, det, 1e-300)
    d = uv[:, None, :] - c0[None]                                                   # (n, m, 2)
    a = (d[..., 0] * e2[None, :, 1] - d[..., 1] * e2[None, :, 0]) / det[None]
    b = (e1[None, :, 0] * d[..., 1] - e1[None, :, 1] * d[..., 0]) / det[None]
    best = np.nan_to_num(np.minimum(np.minimum(a, b), 1.0 - a - b), nan=-np.inf).argmax(axis=1)
    rows = np.arange(len(uv))
    return best, a[rows, best], b[rows, best]


def build_two_level(scene, sides_tri, sides_sign, element_size, patch_size, fine=None, cuts=None):
    """Cut every active side into tiles of edge <= patch_size and elements of edge <= element_size.

    fine : None or (n,) bool over ``tile_grid``'s tiles: regular tiles whose patches are cut down
    to single elements (a gap too intricate to cut along). cuts : None or {side index: (L, 2, 2)
    lines in its (u, v)}: those sides are tiled by ``cut_triangle`` instead of the regular grid,
    so that no patch straddles the outline of a surface lying close in front (a light 1 cm under a
    ceiling), each tile with its own patch and element grids.
    """
    S = len(sides_tri)
    cuts = cuts or {}
    t, g_side, g_uv = tile_grid(scene, sides_tri, patch_size)
    n = subdivision_levels(scene, sides_tri, element_size)
    k = np.maximum(1, np.ceil(n / t - 1e-9)).astype(np.int64)
    g_fine = np.zeros(len(g_side), bool) if fine is None else np.asarray(fine, bool)
    is_cut = np.zeros(S, bool)
    is_cut[list(cuts)] = True

    # Tiles: the regular grid of uncut sides, the cut pieces of the others, grouped by side.
    keep = ~is_cut[g_side]
    c_side = [np.full(len(cuts[i]), i) for i in sorted(cuts)]
    c_uv = [cuts[i] for i in sorted(cuts)]
    tile_side = np.concatenate([g_side[keep]] + c_side).astype(np.int64)
    tile_uv = np.concatenate([g_uv[keep]] + c_uv).reshape(-1, 3, 2)
    tile_fine = np.concatenate([g_fine[keep], np.zeros(len(tile_side) - int(keep.sum()), bool)])
    order = np.argsort(tile_side, kind="stable")
    tile_side, tile_uv, tile_fine = tile_side[order], tile_uv[order], tile_fine[order]
    tile_start = np.searchsorted(tile_side, np.arange(S))

    # Patches per tile edge (q) and elements per patch edge (patch_k): regular tiles keep the
    # side's grids; a cut tile sizes its own from its longest edge.
    tri = sides_tri[tile_side]
    corners = bary_to_points(scene.corners[tri], tile_uv)
    edge = longest_edge(corners)
    cut_tile = is_cut[tile_side]
    q_cut = np.maximum(1, np.ceil(edge / patch_size - 1e-9)).astype(np.int64)
    k_cut = np.maximum(1, np.ceil(edge / element_size / q_cut - 1e-9)).astype(np.int64)
    tile_q = np.where(cut_tile, q_cut, np.where(tile_fine, k[tile_side], 1))
    tile_k = np.where(cut_tile, k_cut, np.where(tile_fine, 1, k[tile_side]))

    # Patches: the q-grid of each tile.
    p_tile, p_uv = _grid_children(tile_uv, tile_q)
    p_sideidx = tile_side[p_tile]
    p_tri, p_side = sides_tri[p_sideidx], sides_sign[p_sideidx]
    patches = Cells.build(scene, p_tri, p_side, p_uv)
    tile_patch_start = np.concatenate([[0], np.cumsum(tile_q * tile_q)[:-1]])
    patch_k = tile_k[p_tile]

    # Elements: the patch_k-grid inside each patch.
    e_patch, e_uv = _grid_children(p_uv, patch_k)
    elements = Cells.build(scene, p_tri[e_patch], p_side[e_patch], e_uv)
    base_start = np.concatenate([[0], np.cumsum(patch_k * patch_k)[:-1]])
    side_lookup = np.full(2 * scene.T, -1, np.int64)
    side_lookup[2 * sides_tri + (sides_sign < 0)] = np.arange(S)
    E = len(elements)
    return TwoLevelMesh(sides_tri=sides_tri, sides_sign=sides_sign, tile_t=np.where(is_cut, 0, t), elem_k=k,
                        tile_start=tile_start, tile_q=tile_q, tile_uv=tile_uv, tile_patch_start=tile_patch_start,
                        patch_k=patch_k, side_lookup=side_lookup, patches=patches, elements=elements,
                        element_patch=e_patch, element_level=np.zeros(E, np.int64),
                        element_children=np.full(E, -1, np.int64), base_start=base_start,
                        element_live=np.ones(E, bool))


_CHILDREN = np.array([[[1, 0, 0], [.5, .5, 0], [.5, 0, .5]],
                      [[.5, .5, 0], [0, 1, 0], [0, .5, .5]],
                      [[.5, 0, .5], [0, .5, .5], [0, 0, 1]],
                      [[0, .5, .5], [.5, 0, .5], [.5, .5, 0]]])  # (4 children, 3 corners, 3 weights)


def children(corners: np.ndarray) -> np.ndarray:
    """(4W, 3, D): the four midpoint children of each triangle ``corners`` (W, 3, D), in
    ``_CHILDREN`` order (barycentric (D = 2) or positions (D = 3))."""
    return np.einsum("ckj,wjd->wckd", _CHILDREN, corners).reshape(-1, 3, corners.shape[-1])


def split_elements(scene, mesh: TwoLevelMesh, which: np.ndarray) -> np.ndarray:
    """Split leaf elements ``which`` (W,) into 4 children each; returns the new indices (4W,)."""
    which = np.asarray(which, np.int64)
    if which.size == 0:
        return which
    uv = mesh.elements.uv[which]                                   # (W, 3, 2)
    child_uv = children(uv)
    start = len(mesh.elements)
    new = Cells.build(scene, np.repeat(mesh.elements.tri[which], 4), np.repeat(mesh.elements.side[which], 4), child_uv)
    el = mesh.elements
    mesh.elements = Cells(*(np.concatenate([getattr(el, f), getattr(new, f)]) for f in
                            ("tri", "side", "uv", "vertices", "normal", "centroid", "area")))
    mesh.element_patch = np.concatenate([mesh.element_patch, np.repeat(mesh.element_patch[which], 4)])
    mesh.element_level = np.concatenate([mesh.element_level, np.repeat(mesh.element_level[which] + 1, 4)])
    mesh.element_children = np.concatenate([mesh.element_children, np.full(4 * len(which), -1, np.int64)])
    mesh.element_live = np.concatenate([mesh.element_live, np.repeat(mesh.element_live[which], 4)])
    mesh.element_children[which] = start + 4 * np.arange(len(which))
    return np.arange(start, start + 4 * len(which))


def _fold(a, b):
    """Local coordinates clamped into the unit triangle (points a hair outside their tile)."""
    a, b = np.clip(a, 0.0, 1.0), np.clip(b, 0.0, 1.0)
    over = a + b > 1.0
    s = np.where(over, a + b, 1.0)
    return a / s, b / s


def locate(mesh: TwoLevelMesh, side_idx, u, v):
    """Leaf element (N,) and patch (N,) containing barycentrics (u, v) on active sides ``side_idx``.

    side_idx : (N,) int index into mesh.sides_*; u, v : (N,) barycentrics on that side's triangle.
    Returns (element, patch, local) where local (N, 3) are the point's barycentric weights in its
    leaf element's corners.
    """
    side_idx = np.asarray(side_idx, np.int64)
    t = mesh.tile_t[side_idx]
    cell, a, b = grid_lookup(u, v, np.maximum(t, 1))
    tile = mesh.tile_start[side_idx] + cell
    # Cut sides: the tile containing the point, by its barycentrics in each of the side's tiles.
    for sd in np.unique(side_idx[t == 0]):
        rows = np.flatnonzero(side_idx == sd)
        lo = mesh.tile_start[sd]
        hi = mesh.tile_start[sd + 1] if sd + 1 < len(mesh.tile_start) else len(mesh.tile_q)
        best, a[rows], b[rows] = _local_in_tiles(np.stack([np.asarray(u)[rows], np.asarray(v)[rows]], 1),
                                                 mesh.tile_uv[lo:hi])
        tile[rows] = lo + best
        a[rows], b[rows] = _fold(a[rows], b[rows])
    cell, a, b = grid_lookup(a, b, mesh.tile_q[tile])
    patch = mesh.tile_patch_start[tile] + cell
    cell, a, b = grid_lookup(a, b, mesh.patch_k[patch])
    element = mesh.base_start[patch] + cell
    w = np.stack([1.0 - a - b, a, b], axis=1)
    # Descend the split tree: a child is chosen by the largest weight (> 1/2) or the middle one.
    # Corner child c (corners c, and the midpoints towards the others, in _CHILDREN order) gets
    # weights 2 x_j with 1 subtracted at slot c; the middle child (m12, m20, m01) gets 1 - 2 x_j.
    for _ in range(int(mesh.element_level.max(initial=0)) + 1):
        child = mesh.element_children[element]
        inner = child >= 0
        if not inner.any():
            break
        x = w[inner]
        corner = np.where(x.max(axis=1) > 0.5, x.argmax(axis=1), 3)
        nw = np.where(corner[:, None] == 3, 1.0 - 2.0 * x, 2.0 * x)
        rows = np.flatnonzero(corner < 3)
        nw[rows, corner[rows]] -= 1.0
        w[inner] = np.clip(nw, 0.0, 1.0)
        element = element.copy()
        element[inner] = child[inner] + corner
    return element, patch, w


def flush_contact(scene, tri, points, normals, eps):
    """(N,) bool: points (N, 3) m on triangles ``tri`` (N,) whose side facing ``normals`` (N, 3)
    lies flat against another triangle: one in the same plane (within ``eps`` m) whose front faces
    that side (its normal opposite to it), that casts shadows, and that covers the point. A box's
    bottom resting on a floor, and the floor under it: no light reaches either (Cycles' rays from
    there meet the other surface at once), but a ray lifted off by the ray offset starts beyond
    the other surface and sees what lies behind it (the world under the floor: the bottoms of the
    furniture of issue 15's office read the grey world's 0.05 through the floor, +3 to +5 % on
    those objects' lightmap means). The floor's underside and the box's inside are not in contact
    (front against front only).
    """
    tri = np.asarray(tri, np.int64)
    x = np.asarray(points, np.float64).reshape(-1, 3)
    m = np.asarray(normals, np.float64).reshape(-1, 3)
    out = np.zeros(len(x), bool)
    cand = np.flatnonzero(scene.valid & scene.casts_shadows & ~scene.see_through)
    if len(x) == 0 or cand.size == 0:
        return out
    # Planes keyed by (normal on a 1e-3 grid, offset on an eps grid), packed into one int64; a
    # point looks up the plane with the opposite normal through itself, under both neighbouring
    # offset keys.
    def pack(nrm, d):
        q = np.round(nrm * 1e3).astype(np.int64) + 1000                      # 0 .. 2000
        return ((q[:, 0] * 2001 + q[:, 1]) * 2001 + q[:, 2]) * (1 << 24) + (d.astype(np.int64) & ((1 << 24) - 1))

    # The triangles' keys, sorted, are kept on the scene per eps (a lightmap bake asks once per image).
    planes = scene.__dict__.setdefault("_flush_planes", {})
    if eps not in planes:
        n_c = scene.normals[cand]
        key_c = pack(n_c, np.round(np.einsum("td,td->t", n_c, scene.corners[cand, 0]) / eps))
        order_c = np.argsort(key_c, kind="stable")
        planes[eps] = order_c, key_c[order_c]
    order_c, sorted_c = planes[eps]
    want_d = np.einsum("nd,nd->n", -m, x) / eps
    for k_d in (np.floor(want_d), np.ceil(want_d)):
        key_x = pack(-m, k_d)
        lo_x = np.searchsorted(sorted_c, key_x, side="left")
        hi_x = np.searchsorted(sorted_c, key_x, side="right")
        todo = np.flatnonzero(~out & (hi_x > lo_x))
        if todo.size == 0:
            continue
        todo = todo[np.argsort(key_x[todo], kind="stable")]
        bounds = np.flatnonzero(np.r_[True, key_x[todo][1:] != key_x[todo][:-1], True])
        for a, b in zip(bounds[:-1], bounds[1:]):
            rows_all = todo[a:b]
            others = cand[order_c[lo_x[rows_all[0]]:hi_x[rows_all[0]]]]
            # In blocks of at most 2 M (point, triangle) pairs.
            per = max(1, 2_000_000 // len(others))
            for lo in range(0, len(rows_all), per):
                rows = rows_all[lo:lo + per]
                out[rows] = _covered(scene, tri[rows], x[rows], others, eps)
    return out


def _covered(scene, own, x, others, eps):
    """(r,) bool: points ``x`` (r, 3) lie within ``eps`` m of the plane of, and inside, one of
    the triangles ``others`` (q,) that is not part of their own triangle's surface (``own`` (r,)).

    Only (point, triangle) pairs whose extents overlap are tested: a sweep along the axis the
    points spread most on pairs each point with the triangles whose extent there, widened by
    ``eps``, holds it (a floor's points against the feet of the furniture standing on it were
    every point against every foot).
    """
    C = scene.corners[others]                                        # (q, 3, 3)
    r, q = len(x), len(others)
    pad = eps + 1e-6 * max(scene.diagonal, 1e-30)
    ax = int(np.argmax(np.ptp(x, axis=0))) if r > 1 else 0
    lo, hi = C[:, :, ax].min(axis=1) - pad, C[:, :, ax].max(axis=1) + pad
    ext = hi - lo
    # Triangles far longer than most (a wall's top under a whole ceiling) pair with every point.
    big = ext > 4.0 * np.median(ext)
    pi_big = np.repeat(np.arange(r), int(big.sum()))
    qi_big = np.tile(np.flatnonzero(big), r)
    small = np.flatnonzero(~big)
    order = small[np.argsort(lo[small], kind="stable")]
    lo_s = lo[order]
    reach = float(ext[small].max()) if small.size else 0.0
    xa = x[:, ax]
    start = np.searchsorted(lo_s, xa - reach, side="left")
    stop = np.searchsorted(lo_s, xa, side="right")
    count = stop - start
    pi = np.repeat(np.arange(r), count)
    qi = order[start[pi] + np.arange(pi.size) - np.repeat(np.cumsum(count) - count, count)]
    pi, qi = np.concatenate([pi, pi_big]), np.concatenate([qi, qi_big])
    # The other two axes' extents as well, then the exact test on the pairs left.
    for k in range(3):
        ok = (C[qi, :, k].min(axis=1) - pad <= x[pi, k]) & (x[pi, k] <= C[qi, :, k].max(axis=1) + pad)
        pi, qi = pi[ok], qi[ok]
    out = np.zeros(r, bool)
    if pi.size:
        out[pi[_covers(scene, own[pi], x[pi], others[qi], C[qi], eps)]] = True
    return out


def _covers(scene, own, x, other, C, eps):
    """(n,) bool per pair: point x (n, 3) lies within ``eps`` m of the plane of triangle ``other``
    (n,) with corners C (n, 3, 3) and inside it, and that triangle is not part of the surface of
    the point's own triangle ``own`` (n,) (a neighbour of its triangle in the same object, facing
    the same way, meets it along an edge only)."""
    e1, e2 = C[:, 1] - C[:, 0], C[:, 2] - C[:, 0]
    w = x - C[:, 0]
    g11, g12, g22 = (np.einsum("nd,nd->n", e1, e1), np.einsum("nd,nd->n", e1, e2),
                     np.einsum("nd,nd->n", e2, e2))
    det = np.maximum(g11 * g22 - g12 * g12, 1e-300)
    a, b = np.einsum("nd,nd->n", w, e1), np.einsum("nd,nd->n", w, e2)
    u, v = (g22 * a - g12 * b) / det, (g11 * b - g12 * a) / det
    tol = 1e-9
    same_surface = (scene.object_id[other] == scene.object_id[own]) \
        & (np.einsum("nd,nd->n", scene.normals[own], scene.normals[other]) > 0)
    flat = np.abs(np.einsum("nd,nd->n", w, scene.normals[other])) <= eps
    return (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol) & flat & ~same_surface & (other != own)


def buried_points(mesh: TwoLevelMesh, caster_all, rng, offset, tri, points, normals, n_probe=8, scene=None):
    """(N,) bool: is each point (N, 3) m on triangle ``tri`` (N,), on the side its unit normal
    (N, 3) faces, buried (``bury``'s test): every one of ``n_probe`` cosine rays from it, lifted
    ``offset`` m, meets the back of a side without elements (inside a closed box, the floor under
    it), or, with ``scene``, the point lies flat against another surface (``flush_contact``)."""
    reps = np.repeat(np.arange(len(points)), n_probe)
    dirs = _cosine_dirs(normals[reps], rng)
    hit, _, _, _, back = caster_all.intersect(points[reps] + offset * normals[reps], dirs, barycentrics=True)
    dead_ray = (hit >= 0) & back & (mesh.side_lookup[2 * np.maximum(hit, 0) + 1] < 0)
    buried = dead_ray.reshape(len(points), n_probe).all(axis=1)
    # Flat against another surface (a box's bottom on a floor): no probe ray can tell, its origin
    # is lifted beyond that surface.
    if scene is not None:
        buried |= flush_contact(scene, tri, points, normals, offset)
    return buried


def bury(mesh: TwoLevelMesh, caster_all, rng, offset, n_probe=8, leaves=None, scene=None):
    """Mark elements buried inside closed volumes and shrink patch areas to their live part;
    returns how many of ``leaves`` (default: every leaf) were buried.

    With ``scene`` (the mesh's scene), an element whose centre lies flat against another surface
    (``flush_contact``: a box's bottom on a floor) is buried too.

    An element is buried when every probe ray from its centre meets the back of a side that has
    no elements (the inside of a closed box, the floor under it). Without this, a floor patch
    half under a box would average its dark buried half into the light it shoots, and lose power.
    An element whose centre is under a small box but which reaches out from under it is split by
    contact refinement, and its children are tested again (``leaves``).
    """
    el = mesh.elements
    idx = mesh.leaves if leaves is None else np.asarray(leaves, np.int64)
    buried = buried_points(mesh, caster_all, rng, offset, el.tri[idx], el.centroid[idx], el.normal[idx], n_probe,
                           scene)
    mesh.element_live[idx] = ~buried
    every = mesh.leaves
    live_area = np.bincount(mesh.element_patch[every], mesh.weight(every), minlength=len(mesh.patches))
    mesh.patches.area = np.maximum(live_area, 1e-300)
    return int(buried.sum())
