"""Coplanar merging (core.merge): fewer triangles, the same surface, the same light."""

import numpy as np
import pytest

import core
from core import samples
from core.merge import merge_coplanar


def grid_quad(n, z=0.0, size=2.0, reflectance=(0.5, 0.5, 0.5), hole=None):
    """An n x n grid of squares (2 triangles each) in the plane z, optionally without the cells
    in ``hole`` (a set of (i, j))."""
    pos, tris = [], []
    h = size / n
    idx = {}
    for i in range(n + 1):
        for j in range(n + 1):
            idx[i, j] = len(pos)
            pos.append((i * h, j * h, z))
    for i in range(n):
        for j in range(n):
            if hole and (i, j) in hole:
                continue
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            tris += [(a, b, c), (a, c, d)]
    T = len(tris)
    return core.Scene(np.array(pos, float), np.array(tris), np.tile(reflectance, (T, 1)), np.zeros((T, 3)))


def test_grid_becomes_two_triangles_of_the_same_area():
    scene = grid_quad(8)
    coarse, cmap = merge_coplanar(scene)
    assert scene.T == 128 and coarse.T == 2
    assert coarse.areas.sum() == pytest.approx(scene.areas.sum(), rel=1e-12)
    assert np.all(cmap.merged)
    assert np.allclose(coarse.normals, scene.normals[0])


def test_grid_with_a_hole_keeps_the_hole():
    hole = {(3, 3), (3, 4), (4, 3), (4, 4)}
    scene = grid_quad(8, hole=hole)
    coarse, cmap = merge_coplanar(scene)
    assert coarse.T < 20
    assert coarse.areas.sum() == pytest.approx(scene.areas.sum(), rel=1e-12)
    # No merged triangle covers the hole's centre (1, 1): rays straight down there miss.
    c = coarse.corners
    p = np.array([1.0, 1.0])
    e0, e1 = c[:, 1, :2] - c[:, 0, :2], c[:, 2, :2] - c[:, 0, :2]
    d = p - c[:, 0, :2]
    det = e0[:, 0] * e1[:, 1] - e0[:, 1] * e1[:, 0]
    u = (d[:, 0] * e1[:, 1] - d[:, 1] * e1[:, 0]) / det
    v = (e0[:, 0] * d[:, 1] - e0[:, 1] * d[:, 0]) / det
    assert not np.any((u > 1e-9) & (v > 1e-9) & (u + v < 1 - 1e-9))


def test_different_materials_and_planes_are_not_merged():
    a = grid_quad(4, reflectance=(0.5, 0.5, 0.5))
    b = grid_quad(4, reflectance=(0.2, 0.5, 0.5))
    c = grid_quad(4, z=0.5)
    pos = np.concatenate([a.positions, b.positions + [2.0, 0, 0], c.positions])
    tris = np.concatenate([a.triangles, b.triangles + len(a.positions), c.triangles + 2 * len(a.positions)])
    refl = np.concatenate([a.reflectance, b.reflectance, c.reflectance])
    scene = core.Scene(pos, tris, refl, np.zeros((len(tris), 3)))
    coarse, cmap = merge_coplanar(scene)
    assert coarse.T == 6                       # three 4x4 grids, two triangles each
    assert len(np.unique(cmap.region)) == 3
    # Every merged triangle carries its region's reflectance.
    assert np.allclose(coarse.reflectance, refl[cmap.rep])


def test_to_coarse_finds_the_same_point():
    scene = grid_quad(6, hole={(2, 2)})
    coarse, cmap = merge_coplanar(scene)
    rng = np.random.default_rng(1)
    tri = rng.integers(0, scene.T, 500)
    uv = rng.random((500, 2))
    uv[uv.sum(1) > 1] = 1 - uv[uv.sum(1) > 1]
    ct, cu, cv = cmap.to_coarse(scene, coarse, tri, uv[:, 0], uv[:, 1])
    c = scene.corners[tri]
    p = c[:, 0] + uv[:, :1] * (c[:, 1] - c[:, 0]) + uv[:, 1:] * (c[:, 2] - c[:, 0])
    cc = coarse.corners[ct]
    q = cc[:, 0] + cu[:, None] * (cc[:, 1] - cc[:, 0]) + cv[:, None] * (cc[:, 2] - cc[:, 0])
    assert np.abs(p - q).max() < 1e-9


def subdivided(scene, levels=2):
    """``scene`` with every triangle cut into 4 by its edge midpoints, ``levels`` times."""
    c, keep = scene.corners, np.arange(scene.T)
    for _ in range(levels):
        m01, m12, m20 = (c[:, 0] + c[:, 1]) / 2, (c[:, 1] + c[:, 2]) / 2, (c[:, 2] + c[:, 0]) / 2
        c = np.concatenate([np.stack(t, 1) for t in ((c[:, 0], m01, m20), (m01, c[:, 1], m12),
                                                      (m20, m12, c[:, 2]), (m01, m12, m20))])
        keep = np.concatenate([keep] * 4)
    T = len(c)
    return core.Scene(c.reshape(-1, 3), np.arange(3 * T).reshape(T, 3), scene.reflectance[keep],
                      scene.emission[keep], object_id=scene.object_id[keep], lights=scene.lights, sky=scene.sky)


def test_merged_solve_of_a_gridded_cornell_box_matches_the_plain_one():
    # The Cornell box with every quad cut into 32 triangles: merging gives back few triangles,
    # about the elements and patches of the plain box, and the same light per object (3 %).
    plain, _ = samples.cornell_box_scene()
    fine = subdivided(plain)
    st = core.Settings.from_quality("PREVIEW", diagonal=plain.diagonal, seed=1)
    a = core.solve(plain, st)
    b = core.solve(fine, st)
    c = core.solve(fine, core.Settings.from_quality("PREVIEW", diagonal=plain.diagonal, seed=1, merge_coplanar=False))
    assert b.stats.n_merged_triangles == fine.T
    assert b.stats.n_patches <= 1.2 * a.stats.n_patches < c.stats.n_patches
    for obj in np.unique(plain.object_id):
        def mean(sol, scene):
            sel = (scene.object_id[sol.element_triangle] == obj) & (sol.element_side > 0)
            return np.average(sol.element_incoming[sel].sum(1), weights=sol.element_area[sel])
        assert mean(b, fine) == pytest.approx(mean(a, plain), rel=0.03)
    # Values come back on the input triangles, for vertex colours and lightmaps alike.
    vals = b.triangle_corner_values("radiance")
    assert vals.shape == (fine.T, 3, 3) and np.all(np.isfinite(vals)) and vals.max() > 0
    assert np.all(b.chosen_side() == 1)
