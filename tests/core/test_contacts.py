"""Contact refinement (core.Settings.contact_levels): elements narrow towards the line where a
small object stands on a surface, and nowhere else."""

import numpy as np
import pytest

import core
from core import samples

from scenes import outgoing_power


def _cube_on_floor(cube=0.05):
    floor = samples.quad([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], (0.5, 0.5, 0.5))
    block = samples.box((0.0, 0.0, 0.0), (cube, cube, cube), 0.0, (0.5, 0.5, 0.5))
    lamp = samples.quad([(-0.2, -0.2, 1.0), (-0.2, 0.2, 1.0), (0.2, 0.2, 1.0), (0.2, -0.2, 1.0)], (0, 0, 0),
                        (5.0, 5.0, 5.0))
    return samples.scene_from_objects({"Floor": floor, "Cube": block, "Lamp": lamp})


def _leaf_levels(sol, scene, object_id):
    mesh = sol._mesh
    leaves = mesh.leaves
    mine = scene.object_id[mesh.elements.tri[leaves]] == object_id
    return mesh.elements, leaves[mine], mesh.element_level[leaves[mine]]


def test_elements_narrow_towards_a_small_cube_foot_and_only_there():
    scene, names = _cube_on_floor()
    base = core.solve(scene, core.Settings.from_quality("MEDIUM", contact_levels=0))
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM", contact_levels=4))
    assert base.stats.n_contact_split == 0 and sol.stats.n_contact_split > 0
    assert not sol.stats.warnings
    # The cube's faces: their deepest elements touch the floor (z = 0), none of the top's split.
    el, leaves, level = _leaf_levels(sol, scene, names.index("Cube"))
    deep = leaves[level == level.max()]
    assert level.max() == 4
    v = el.vertices[deep]
    size = np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2).max(axis=1)
    assert np.all(v[..., 2].min(axis=1) < 3.0 * size)        # within three of their sizes of the floor
    assert v[..., 2].min(axis=1).max() < 0.25 * 0.05
    top = np.abs(el.normal[leaves][:, 2] - 1) < 1e-9
    assert np.all(level[top] == 0)
    # The floor: split only near the cube (within an element size of its outline).
    el, leaves, level = _leaf_levels(sol, scene, names.index("Floor"))
    split = level > 0
    assert split.any()
    reach = 0.025 + sol.settings.element_size * 1.5
    assert np.all(np.abs(el.centroid[leaves[split]][:, :2]).max(axis=1) < reach)
    # The light is conserved either way: total reflected power within 2 %.
    assert np.all(np.abs(outgoing_power(sol) / outgoing_power(base) - 1) < 0.02)


def test_a_room_of_large_objects_gets_no_contact_splits():
    # The Cornell box's boxes are larger than 3 MEDIUM elements: its corners are left to the
    # elements and the lightmap's corner gather.
    scene, _ = samples.cornell_box_scene()
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM"))
    assert sol.stats.n_contact_split == 0


def test_contact_refinement_spends_its_bound_on_the_coarsest_leaves_and_says_so():
    # Many small cubes: the first level would split more than a tenth of the elements (and 1000).
    # It splits its share of the bound, the floor's elements round the cubes (coarse against a
    # 4 cm cube) before the cubes' own faces, and the levels after it theirs.
    objects = {"Floor": samples.quad([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], (0.5, 0.5, 0.5)),
               "Lamp": samples.quad([(-0.2, -0.2, 1.0), (-0.2, 0.2, 1.0), (0.2, 0.2, 1.0), (0.2, -0.2, 1.0)],
                                    (0, 0, 0), (5.0, 5.0, 5.0))}
    for i, x in enumerate(np.linspace(-0.9, 0.9, 10)):
        for j, y in enumerate(np.linspace(-0.9, 0.9, 10)):
            objects[f"C{i}{j}"] = samples.box((x, y, 0.0), (0.04, 0.04, 0.04), 0.0, (0.5, 0.5, 0.5))
    scene, names = samples.scene_from_objects(objects)
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM"))
    assert any("contact refinement reached its bound" in w for w in sol.stats.warnings)
    unsplit = core.solve(scene, core.Settings.from_quality("MEDIUM", contact_levels=0))
    bound = max(int(0.1 * unsplit.stats.n_elements), 1000)
    assert 0.8 * bound <= sol.stats.n_contact_split <= bound
    el, leaves, level = _leaf_levels(sol, scene, names.index("Floor"))
    cube_levels = np.concatenate([_leaf_levels(sol, scene, i)[2] for i, n in enumerate(names) if n.startswith("C")])
    assert level.max() >= 2 and level.max() > cube_levels.max()
    assert np.all(np.isfinite(sol.element_radiance))


def test_an_element_partly_under_a_small_box_is_not_buried_whole():
    # A 5 cm cube centred on a floor element's centre: that element's centre is buried, its
    # corners are not. It stays live and is split; only its children wholly under the cube are
    # buried, so the live floor is the floor minus the cube's footprint (at HIGH on the proximity
    # case the whole element was buried and the cube's foot read 5x Cycles).
    floor = samples.quad([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], (0.5, 0.5, 0.5))
    lamp = samples.quad([(-0.2, -0.2, 1.0), (-0.2, 0.2, 1.0), (0.2, 0.2, 1.0), (0.2, -0.2, 1.0)], (0, 0, 0),
                        (5.0, 5.0, 5.0))
    bare, _ = samples.scene_from_objects({"Floor": floor, "Lamp": lamp})
    settings = core.Settings.from_quality("MEDIUM", diagonal=bare.diagonal)
    probe = core.solve(bare, settings)
    up = (probe.element_normal[:, 2] > 0.5) & (np.abs(probe.element_vertices[:, :, 2]).max(axis=1) < 1e-9)
    centre = probe.element_vertices[np.flatnonzero(up)[0]].mean(axis=0)
    cube = 0.05
    block = samples.box((centre[0], centre[1], 0.0), (cube, cube, cube), 0.0, (0.5, 0.5, 0.5), bottom=True)
    scene, names = samples.scene_from_objects({"Floor": floor, "Lamp": lamp, "Cube": block})
    sol = core.solve(scene, settings)
    mesh = sol._mesh
    leaves = mesh.leaves
    on_floor = (scene.object_id[mesh.elements.tri[leaves]] == names.index("Floor")) & (mesh.elements.normal[leaves][:, 2] > 0.5)
    live_area = float(np.sum(mesh.weight(leaves[on_floor])))
    assert live_area == pytest.approx(4.0 - cube ** 2, abs=cube ** 2)
    assert sol.stats.n_buried > 0 and sol.stats.n_contact_split > 0
