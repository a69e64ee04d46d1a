"""Form factors measured through ``solve`` against exact answers (FACTS.md, Howell's catalog)."""

import numpy as np
import pytest

import core
from scenes import object_mean, point_to_rect, quads_scene, rect_z, unit_cube_faces

# A black emitter (Le = 1) facing a receiver of reflectance 0.5: receiver radiance = 0.5 F.
PARALLEL = {0.1: 0.826995, 0.5: 0.415253, 1.0: 0.199825, 2.0: 0.068590}


def emitter_receiver(receiver, emitter, **kw):
    return quads_scene([receiver, emitter], [0.5, 0.0], [0.0, 1.0], two_sided=[False, False], **kw)


@pytest.mark.parametrize("d", sorted(PARALLEL))
def test_parallel_unit_squares(d):
    scene = emitter_receiver(rect_z(0, 1, 0, 1, 0), rect_z(0, 1, 0, 1, d, up=False))
    sol = core.solve(scene, core.Settings(element_size=0.1, adaptive=False))
    F = object_mean(sol, scene, 0)[0] / 0.5
    # Exact point-to-patch form factors averaged at element centres (midpoint rule): within 0.5 %.
    assert F == pytest.approx(PARALLEL[d], rel=5e-3)


def test_perpendicular_squares_sharing_an_edge():
    floor = rect_z(0, 1, 0, 1, 0)
    wall = [(0, 0, 0), (0, 1, 0), (0, 1, 1), (0, 0, 1)]              # x = 0, normal +x
    scene = emitter_receiver(floor, wall)
    sol = core.solve(scene, core.Settings(element_size=0.05, adaptive=False))
    # The shared edge makes the integrand singular; midpoint sampling stays within 1 %.
    assert object_mean(sol, scene, 0)[0] / 0.5 == pytest.approx(0.200044, rel=1e-2)


def test_reciprocity_of_perpendicular_rectangles():
    # Howell C-14: a 1 x 1 floor and a 1 wide, 2 tall wall on its edge: F_floor,wall = 0.232853,
    # F_wall,floor = 0.116426, and A_floor F_floor,wall = A_wall F_wall,floor.
    floor = rect_z(0, 1, 0, 1, 0)
    wall = [(0, 0, 0), (0, 1, 0), (0, 1, 2), (0, 0, 2)]
    settings = core.Settings(element_size=0.05, adaptive=False)
    s1 = quads_scene([floor, wall], [0.5, 0.0], [0.0, 1.0], two_sided=[False, False])
    s2 = quads_scene([floor, wall], [0.0, 0.5], [1.0, 0.0], two_sided=[False, False])
    F_floor_wall = object_mean(core.solve(s1, settings), s1, 0)[0] / 0.5
    F_wall_floor = object_mean(core.solve(s2, settings), s2, 1)[0] / 0.5
    assert F_floor_wall == pytest.approx(0.232853, rel=5e-3)
    assert F_wall_floor == pytest.approx(0.116426, rel=5e-3)
    assert 1.0 * F_floor_wall == pytest.approx(2.0 * F_wall_floor, rel=1e-3)


def test_reciprocity_unequal_areas():
    # A 1 x 1 square under a 2 x 2 square one metre up: A1 F12 = A2 F21.
    small = rect_z(0, 1, 0, 1, 0)
    big = rect_z(-0.5, 1.5, -0.5, 1.5, 1.0, up=False)
    settings = core.Settings(element_size=0.05, adaptive=False)
    s1 = quads_scene([small, big], [0.5, 0.0], [0.0, 1.0], two_sided=[False, False])
    s2 = quads_scene([small, big], [0.0, 0.5], [1.0, 0.0], two_sided=[False, False])
    F_small_big = object_mean(core.solve(s1, settings), s1, 0)[0] / 0.5
    F_big_small = object_mean(core.solve(s2, settings), s2, 1)[0] / 0.5
    assert 1.0 * F_small_big == pytest.approx(4.0 * F_big_small, rel=1e-2)


def test_rectangles_1_by_1p5_at_half():
    scene = emitter_receiver(rect_z(0, 1, 0, 1.5, 0), rect_z(0, 1, 0, 1.5, 0.5, up=False))
    sol = core.solve(scene, core.Settings(element_size=0.05, adaptive=False))
    assert object_mean(sol, scene, 0)[0] / 0.5 == pytest.approx(0.475576, rel=5e-3)


@pytest.mark.parametrize("method", ["raycast", "hemicube"])
def test_rows_sum_to_one_in_a_closed_cube(method):
    # Every face emits Le = 1 and is black: each element's incoming H is its form-factor row sum.
    faces = unit_cube_faces()
    scene = quads_scene(faces, [0.0] * 6, [1.0] * 6, two_sided=[False] * 6)
    sol = core.solve(scene, core.Settings(element_size=0.1, adaptive=False, form_factors=method))
    H = sol.element_incoming[:, 0]
    # Hemicube weights sum to 1 by construction; the exact formula closes to the quadrature error.
    tol = 1e-6 if method == "hemicube" else 2e-3
    assert np.average(H, weights=sol.element_area) == pytest.approx(1.0, abs=tol)
    assert np.all(np.abs(H - 1.0) < (1e-6 if method == "hemicube" else 2e-2))


def test_hemicube_matches_exact_parallel_squares():
    scene = emitter_receiver(rect_z(0, 1, 0, 1, 0), rect_z(0, 1, 0, 1, 1.0, up=False))
    sol = core.solve(scene, core.Settings(element_size=0.1, adaptive=False, form_factors="hemicube",
                                          hemicube_resolution=64))
    # Hemicube aliasing at 64 x 64 with random rotation: within 3 % of 0.199825.
    assert object_mean(sol, scene, 0)[0] / 0.5 == pytest.approx(PARALLEL[1.0], rel=3e-2)


def _hole_scene():
    """Emitter 1x1 at z=1 over a receiver at z=0; a black screen at z=0.5 with a 0.5 x 0.5 hole."""
    recv = rect_z(0, 1, 0, 1, 0)
    emit = rect_z(0, 1, 0, 1, 1.0, up=False)
    z = 0.5
    screen = [rect_z(-2, 3, -2, 0.25, z, up=False), rect_z(-2, 3, 0.75, 3, z, up=False),
              rect_z(-2, 0.25, 0.25, 0.75, z, up=False), rect_z(0.75, 3, 0.25, 0.75, z, up=False)]
    return quads_scene([recv, emit] + screen, [0.5, 0.0] + [0.0] * 4, [0.0, 1.0] + [0.0] * 4,
                       two_sided=[False] * 6)


def _hole_error(rays):
    scene = _hole_scene()
    # Centre collocation (direct_points=1): the exact answer below is the point value at centres.
    sol = core.solve(scene, core.Settings(element_size=0.1, adaptive=False, emitter_rays=rays, seed=3,
                                          direct_points=1))
    sel = scene.object_id[sol.element_triangle] == 0
    c = sol.element_vertices[sel].mean(axis=1)
    # Seen from (px, py), the hole projects onto the emitter plane as a square of side 1 centred
    # at 2 (0.5, 0.5) - p; the visible part is its intersection with the emitter [0, 1]^2.
    cx, cy = 1.0 - c[:, 0], 1.0 - c[:, 1]
    x0, x1 = np.maximum(cx - 0.5, 0), np.minimum(cx + 0.5, 1)
    y0, y1 = np.maximum(cy - 0.5, 0), np.minimum(cy + 0.5, 1)
    exact = point_to_rect(c[:, 0], c[:, 1], x0, x1, y0, y1, 1.0)
    got = sol.element_radiance[sel, 0] / 0.5
    return np.sqrt(np.mean((got - exact) ** 2)) / exact.mean()


def test_visibility_error_shrinks_with_rays():
    e_few, e_many = _hole_error(4), _hole_error(256)
    # Stratified visibility: error falls at least like 1 / sqrt(rays): 64x rays -> < 1/3 the error.
    assert e_many < 0.05
    assert e_many < e_few / 3


def test_far_field_kernel_matches_lambert_beyond_three_radii():
    # Receiver points at 3-20 patch radii from random (often elongated) triangles, facing them
    # within about 60 degrees, no occluders: the disk formula at the centre against Lambert's exact
    # one. Measured (2000 pairs): bias -0.6 % at 3-4 radii, -0.05 % beyond 10; 99th percentile
    # 5.2 % at 3-4 radii (grazing pairs, up to 10 %), 0.55 % beyond 10. Single pairs may be off by
    # a few %; what reaches an element is a sum over many patches, where the bias is what counts.
    from core import formfactors as ffm
    from core.raycast import RayCaster
    rng = np.random.default_rng(4)
    n = 600
    tri = rng.normal(size=(n, 3, 3)) * 0.1
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    centre = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
    ratio = rng.uniform(3.0, 20.0, n)
    out = normal + 0.5 * rng.normal(size=(n, 3))
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out *= np.sign(np.einsum("ij,ij->i", out, normal))[:, None]
    x = centre + (radius * ratio)[:, None] * out
    nx = -out + 0.3 * rng.normal(size=(n, 3))
    nx /= np.linalg.norm(nx, axis=1, keepdims=True)
    empty = RayCaster(np.zeros((0, 3, 3)), np.zeros(0, np.int64), np.zeros(3), 1.0)
    err, at = [], []
    for i in range(n):
        args = (x[i:i + 1], nx[i:i + 1], tri[i:i + 1], normal[i:i + 1], 0, None, empty, 1e-6, rng)
        f_exact = ffm.form_factor_block(*args, threads=1)[0][0, 0]
        f_far = ffm.form_factor_block(*args, threads=1, far_ratio=3.0)[0][0, 0]
        if f_exact > 0 and f_far != f_exact:            # pairs that took the far kernel
            err.append(f_far / f_exact - 1)
            at.append(ratio[i])
    err, at = np.array(err), np.array(at)
    assert len(err) > 300
    assert abs(err.mean()) < 0.01
    assert np.percentile(np.abs(err), 99) < 0.06 and np.abs(err).max() < 0.12
    assert np.percentile(np.abs(err[at > 10]), 99) < 0.01


def test_gap_side_is_cut_along_the_outline_in_front():
    # A light 1 cm under a ceiling: the ceiling's tiles follow the light's outline, so no patch
    # is partly over the light and partly beside it.
    from core import mesh as meshm
    ceiling = rect_z(-1, 1, -1, 1, 2.0, up=False)
    light = rect_z(-0.235, 0.235, -0.19, 0.19, 1.99, up=True)
    scene = quads_scene([ceiling, light], [0.5, 0.0], [0.0, 17.0], two_sided=[False, False])
    sol = core.solve(scene, core.Settings(element_size=0.2, adaptive=False))
    pa = sol._patches
    on_ceiling = scene.object_id[pa.tri] == 0
    xy = pa.vertices[on_ceiling][:, :, :2]
    inside = (np.abs(xy[..., 0]) <= 0.235 + 1e-9) & (np.abs(xy[..., 1]) <= 0.19 + 1e-9)
    # Every corner of a ceiling patch over the light's footprint lies inside it (or on its edge).
    centre_in = (np.abs(xy.mean(axis=1)[:, 0]) < 0.235) & (np.abs(xy.mean(axis=1)[:, 1]) < 0.19)
    assert centre_in.any()
    assert inside[centre_in].all()
    # The cut tiles cover the ceiling exactly once.
    assert pa.area[on_ceiling].sum() == pytest.approx(4.0, rel=1e-9)


def test_locate_finds_the_cut_tile_of_any_point():
    from core import mesh as meshm
    from core import samples
    scene, _ = samples.cornell_box_scene()
    tris = np.flatnonzero(scene.valid)
    signs = np.ones(len(tris), np.int8)
    _, tile_side, _ = meshm.tile_grid(scene, tris, 1.2)
    lines = np.array([[[0.3, -1], [0.3, 2]], [[-1, 0.2], [2, 0.25]], [[0, 0.9], [0.9, 0]]])
    cuts = {0: meshm.cut_triangle(lines), 3: meshm.cut_triangle(lines[:1])}
    assert len(cuts[0]) > 6
    fine = np.arange(len(tile_side)) % 2 == 0
    m = meshm.build_two_level(scene, tris, signs, 0.3, 1.2, fine=fine, cuts=cuts)
    rng = np.random.default_rng(1)
    N = 20000
    side = rng.integers(0, len(tris), N)
    side[:6000] = np.repeat([0, 3], 3000)
    a, b = rng.random(N), rng.random(N)
    swap = a + b > 1
    a[swap], b[swap] = 1 - a[swap], 1 - b[swap]
    el, pa, w = meshm.locate(m, side, a, b)
    assert np.all(m.element_patch[el] == pa) and np.all(m.elements.tri[el] == tris[side])
    uv = np.einsum("nk,nkd->nd", w, m.elements.uv[el])
    assert np.abs(uv - np.stack([a, b], 1)).max() < 1e-9
    assert m.elements.area.sum() == pytest.approx(scene.areas[tris].sum(), rel=1e-12)


def test_cut_triangle_tiles_exactly_with_one_orientation():
    # Random lines, some through corners or along edges: the pieces cover the unit triangle
    # exactly once, all with the parent's orientation, none degenerate.
    from core import mesh as meshm
    rng = np.random.default_rng(0)
    for it in range(500):
        lines = rng.random((rng.integers(1, 8), 2, 2)) * 1.4 - 0.2
        if it % 3 == 0:
            lines[0] = [[0, 0], [1, 0]] if it % 2 else [[0, 1], [1, 0]]
            lines[-1, 0] = [0, 0]
        t = meshm.cut_triangle(lines)
        e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        assert area.sum() == pytest.approx(0.5, abs=1e-9)
        assert (area > 1e-9).all()


def test_gap_outline_ignores_edges_shared_inside_the_object_in_front():
    # A light made of 2 x 2 quads has interior edges (some along y, constant x); only its outline
    # may cut the ceiling, so the ceiling gets the same patches as under a one-quad light.
    ceiling = rect_z(-1, 1, -1, 1, 2.0, up=False)
    one = [rect_z(-0.235, 0.235, -0.19, 0.19, 1.99, up=True)]
    four = [rect_z(x0, x1, y0, y1, 1.99, up=True)
            for x0, x1 in ((-0.235, 0.0), (0.0, 0.235)) for y0, y1 in ((-0.19, 0.0), (0.0, 0.19))]
    counts = []
    for lights in (one, four):
        s = quads_scene([ceiling] + lights, [0.5] + [0.0] * len(lights), [0.0] + [17.0] * len(lights),
                        two_sided=[False] * (1 + len(lights)))
        oid = np.r_[np.zeros(2, int), np.ones(s.T - 2, int)]          # the quads are one object
        scene = core.Scene(s.positions, s.triangles, s.reflectance, s.emission, object_id=oid,
                           two_sided=s.two_sided)
        sol = core.solve(scene, core.Settings(element_size=0.2, adaptive=False))
        counts.append(int(np.sum(oid[sol._patches.tri] == 0)))
    assert counts[0] == counts[1]
