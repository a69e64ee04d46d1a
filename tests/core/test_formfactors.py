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
    sol = core.solve(scene, core.Settings(element_size=0.1, adaptive=False, emitter_rays=rays, seed=3))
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
