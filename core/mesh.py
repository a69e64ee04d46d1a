"""Elements from triangles: a two-level mesh (patches shoot, elements receive) with adaptive splits.

Every valid triangle side that can receive or emit light is cut by a regular barycentric grid into
m x m patches, and every patch into k x k elements; an element can later be split into 4 children
(midpoint subdivision) where light changes fast, up to a bounded number of levels. Grid cells are
stored by their corners in the triangle's barycentric coordinates (u, v) (point = (1-u-v) c0 +
u c1 + v c2), so a ray hit (triangle, u, v) finds its patch and element by arithmetic alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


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
    """Points (N, ..., 3) from triangle corners (N, 3, 3) and barycentrics uv (N, ..., 2)."""
    shape = (corners.shape[0],) + (1,) * (uv.ndim - 2) + (3,)
    c0 = corners[:, 0].reshape(shape)
    e1 = (corners[:, 1] - corners[:, 0]).reshape(shape)
    e2 = (corners[:, 2] - corners[:, 0]).reshape(shape)
    return c0 + uv[..., 0:1] * e1 + uv[..., 1:2] * e2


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


def subdivision_levels(scene, tris, size):
    """(n,) int >= 1: grid resolution so that cells of triangles ``tris`` have edges <= ``size``
    (a length, or (n,) lengths)."""
    c = scene.corners[tris]
    edges = np.linalg.norm(c - np.roll(c, 1, axis=1), axis=2).max(axis=1)
    return np.maximum(1, np.ceil(edges / size - 1e-9)).astype(np.int64)


@dataclass
class TwoLevelMesh:
    """Patches (shooters) and elements (receivers) of every active triangle side.

    sides_tri (S,), sides_sign (S,): the active triangle sides; side_lookup (2T,): the active
    side of side id 2 t + (back), or -1; patch_m (S,), elem_k (S,): grid
    resolutions; patch_start (S,): first patch of each side; patches: Cells (P); elements: Cells
    (E, leaves and inner nodes); element_patch (E,), element_level (E,), element_children (E,)
    (first of 4 children, -1 for a leaf); base_start (P,): first level-0 element of each patch;
    element_live (E,): False for buried elements (inside closed volumes: under a box standing on a
    floor), which take no part in patch averages. After ``bury``, patches.area is the live area.
    """

    sides_tri: np.ndarray
    sides_sign: np.ndarray
    patch_m: np.ndarray
    elem_k: np.ndarray
    patch_start: np.ndarray
    side_lookup: np.ndarray
    patches: Cells
    elements: Cells
    element_patch: np.ndarray
    element_level: np.ndarray
    element_children: np.ndarray
    base_start: np.ndarray
    element_live: np.ndarray = None

    def weight(self, idx) -> np.ndarray:
        """(len(idx),) m^2: element areas for patch averages; 0 for buried elements."""
        return self.elements.area[idx] * self.element_live[idx]

    @property
    def leaves(self) -> np.ndarray:
        """(E_leaf,) int: indices of the elements that are not split."""
        return np.flatnonzero(self.element_children < 0)


def build_two_level(scene, sides_tri, sides_sign, element_size, patch_size):
    """Cut every active side into patches of edge <= patch_size and elements of edge <= element_size.

    patch_size : a length, or (T,) lengths per triangle (finer patches where surfaces are close).
    """
    ps = np.asarray(patch_size, np.float64)
    m = subdivision_levels(scene, sides_tri, ps if ps.ndim == 0 else ps[sides_tri])
    n = subdivision_levels(scene, sides_tri, element_size)
    k = np.maximum(1, np.ceil(n / m - 1e-9)).astype(np.int64)

    # Patches: the m-grid of each side, grouped by m so each group is one vectorised map.
    p_tri, p_side, p_uv, p_sideidx = [], [], [], []
    for mv in np.unique(m):
        idx = np.flatnonzero(m == mv)
        cells = grid_cells(int(mv))
        p_tri.append(np.repeat(sides_tri[idx], len(cells)))
        p_side.append(np.repeat(sides_sign[idx], len(cells)))
        p_uv.append(np.broadcast_to(cells, (len(idx),) + cells.shape).reshape(-1, 3, 2))
        p_sideidx.append(np.repeat(idx, len(cells)))
    order = np.argsort(np.concatenate(p_sideidx), kind="stable")
    p_tri = np.concatenate(p_tri)[order]
    p_side = np.concatenate(p_side)[order]
    p_uv = np.concatenate(p_uv)[order]
    p_sideidx = np.concatenate(p_sideidx)[order]
    patches = Cells.build(scene, p_tri, p_side, p_uv)
    patch_start = np.concatenate([[0], np.cumsum(m * m)[:-1]])

    # Elements: the k-grid inside each patch, patch by patch, grouped by k.
    pk = k[p_sideidx]
    e_patch, e_uv = [], []
    for kv in np.unique(pk):
        idx = np.flatnonzero(pk == kv)
        cells = grid_cells(int(kv))
        e_patch.append(np.repeat(idx, len(cells)))
        e_uv.append(map_cells(p_uv[idx], cells).reshape(-1, 3, 2))
    order = np.argsort(np.concatenate(e_patch), kind="stable")
    e_patch = np.concatenate(e_patch)[order]
    e_uv = np.concatenate(e_uv)[order]
    elements = Cells.build(scene, p_tri[e_patch], p_side[e_patch], e_uv)
    base_start = np.concatenate([[0], np.cumsum(pk * pk)[:-1]])
    side_lookup = np.full(2 * scene.T, -1, np.int64)
    side_lookup[2 * sides_tri + (sides_sign < 0)] = np.arange(len(sides_tri))
    E = len(elements)
    return TwoLevelMesh(sides_tri=sides_tri, sides_sign=sides_sign, patch_m=m, elem_k=k,
                        patch_start=patch_start, side_lookup=side_lookup, patches=patches,
                        elements=elements, element_patch=e_patch, element_level=np.zeros(E, np.int64),
                        element_children=np.full(E, -1, np.int64), base_start=base_start,
                        element_live=np.ones(E, bool))


_CHILDREN = np.array([[[1, 0, 0], [.5, .5, 0], [.5, 0, .5]],
                      [[.5, .5, 0], [0, 1, 0], [0, .5, .5]],
                      [[.5, 0, .5], [0, .5, .5], [0, 0, 1]],
                      [[0, .5, .5], [.5, 0, .5], [.5, .5, 0]]])  # (4 children, 3 corners, 3 weights)


def split_elements(scene, mesh: TwoLevelMesh, which: np.ndarray) -> np.ndarray:
    """Split leaf elements ``which`` (W,) into 4 children each; returns the new indices (4W,)."""
    which = np.asarray(which, np.int64)
    if which.size == 0:
        return which
    uv = mesh.elements.uv[which]                                   # (W, 3, 2)
    child_uv = np.einsum("ckj,wjd->wckd", _CHILDREN, uv).reshape(-1, 3, 2)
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


def locate(mesh: TwoLevelMesh, side_idx, u, v):
    """Leaf element (N,) and patch (N,) containing barycentrics (u, v) on active sides ``side_idx``.

    side_idx : (N,) int index into mesh.sides_*; u, v : (N,) barycentrics on that side's triangle.
    Returns (element, patch, local) where local (N, 3) are the point's barycentric weights in its
    leaf element's corners.
    """
    m = mesh.patch_m[side_idx]
    cell, a, b = grid_lookup(u, v, m)
    patch = mesh.patch_start[side_idx] + cell
    k = mesh.elem_k[side_idx]
    cell, a, b = grid_lookup(a, b, k)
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


def bury(mesh: TwoLevelMesh, caster_all, rng, offset, n_probe=8):
    """Mark elements buried inside closed volumes and shrink patch areas to their live part.

    An element is buried when every probe ray from its centre meets the back of a side that has
    no elements (the inside of a closed box, the floor under it). Without this, a floor patch
    half under a box would average its dark buried half into the light it shoots, and lose power.
    """
    from .lights import _cosine_dirs
    el = mesh.elements
    idx = mesh.leaves
    reps = np.repeat(idx, n_probe)
    dirs = _cosine_dirs(el.normal[reps], rng)
    hit, _, _, _, back = caster_all.intersect(el.centroid[reps] + offset * el.normal[reps], dirs, barycentrics=True)
    dead_ray = (hit >= 0) & back & (mesh.side_lookup[2 * np.maximum(hit, 0) + 1] < 0)
    buried = dead_ray.reshape(len(idx), n_probe).all(axis=1)
    mesh.element_live[idx[buried]] = False
    live_area = np.bincount(mesh.element_patch[idx], mesh.weight(idx), minlength=len(mesh.patches))
    mesh.patches.area = np.maximum(live_area, 1e-300)
    return int(buried.sum())
