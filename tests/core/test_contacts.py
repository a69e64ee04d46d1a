"""Contact refinement (core.Settings.contact_levels): elements narrow towards the line where a
small object stands on a surface, and nowhere else."""

import numpy as np
import pytest

import core
from core import samples
from core.sampling import _cosine_dirs

from scenes import outgoing_power, tray_on_table

LUMA = np.array([0.2126, 0.7152, 0.0722])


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


def _floor_barycentrics(scene, floor_id, p):
    """(triangle, u, v) of points p (N, 3) on the floor object's triangles (flat, z = 0)."""
    tris = np.flatnonzero(scene.object_id == floor_id)
    c = scene.corners[tris]
    e1, e2, w = c[:, 1] - c[:, 0], c[:, 2] - c[:, 0], p[:, None, :2] - c[None, :, 0, :2]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    u = (w[..., 0] * e2[:, 1] - w[..., 1] * e2[:, 0]) / det
    v = (e1[:, 0] * w[..., 1] - e1[:, 1] * w[..., 0]) / det
    k = ((u >= 0) & (v >= 0) & (u + v <= 1)).argmax(axis=1)
    rows = np.arange(len(p))
    return tris[k], u[rows, k], v[rows, k]


def test_the_floor_beside_turned_crates_is_not_buried():
    # Six 25 cm crates at random turns on a floor of 19 cm elements: floor elements whose centres
    # lie under a crate reach out beside it. Buried whole, that floor showed the crates' faces no
    # light (issue 15's crate on a mat's edge read 4.3 % dark); split where they straddle the
    # crate's outline, only their parts under it are buried. Leaves whose four child centres all
    # lie under a crate stay buried whole and reach out beside it by up to about 4 cm (3.9 cm at
    # most over eight layouts and two mesh probe streams); before, 13-23 floor points 4.5 cm or
    # more beside a crate lay on buried elements, up to 9.5 cm out.
    objects = {"Floor": samples.quad([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], (0.5, 0.5, 0.5)),
               "Lamp": samples.quad([(-0.2, -0.2, 1.0), (-0.2, 0.2, 1.0), (0.2, 0.2, 1.0), (0.2, -0.2, 1.0)],
                                    (0, 0, 0), (5.0, 5.0, 5.0))}
    rng = np.random.default_rng(5)
    crates = []
    for i in range(6):
        c, a = rng.uniform(-0.7, 0.7, 2), rng.uniform(0, 90)
        crates.append((c, np.radians(a)))
        objects[f"Crate{i}"] = samples.box((c[0], c[1], 0.0), (0.25, 0.25, 0.2), a, (0.5, 0.5, 0.5), bottom=True)
    scene, names = samples.scene_from_objects(objects)
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM"))
    assert sol.stats.n_buried > 0
    # Floor points on a 1 cm grid, their distance to the nearest crate's footprint.
    g = np.linspace(-0.99, 0.99, 199)
    x, y = [q.reshape(-1) for q in np.meshgrid(g, g)]
    dist = np.full(x.size, np.inf)
    for c, a in crates:
        lx = np.cos(a) * (x - c[0]) + np.sin(a) * (y - c[1])
        ly = -np.sin(a) * (x - c[0]) + np.cos(a) * (y - c[1])
        dist = np.minimum(dist, np.hypot(np.maximum(np.abs(lx) - 0.125, 0), np.maximum(np.abs(ly) - 0.125, 0)))
    pick = dist > 0.045
    p = np.stack([x[pick], y[pick], np.zeros(pick.sum())], axis=1)
    tri, u, v = _floor_barycentrics(scene, names.index("Floor"), p)
    buried = sol.buried_at(tri, u, v, np.ones(len(p), int))
    assert not buried.any(), f"{int(buried.sum())} of {len(p)} floor points beside the crates are buried"


def _gathered_by_rays(sol, x, n, rays=512, seed=3):
    """(N,) indirect H (luminance) at points x (N, 3) with normals n by brute force: cosine rays,
    the reflected radiance rho x H (``core.incoming_at``) where each lands; the same rays for
    every solution of the scene (its estimate does not depend on the gather's own estimator)."""
    d = _cosine_dirs(n, np.random.default_rng(seed), repeat=rays)
    o = np.repeat(x + 1e-4 * n, rays, axis=0)
    hit, t, u, v, back = sol._caster_all.intersect(o, d, barycentrics=True)
    ok = hit >= 0
    tri = hit[ok]
    q = o[ok] + t[ok, None] * d[ok]
    qn = sol._mscene.normals[tri] * np.where(back[ok], -1.0, 1.0)[:, None]
    H = core.incoming_at(sol, q + 1e-4 * qn, qn, triangles=tri, uv=np.stack([u[ok], v[ok]], 1))
    out = np.zeros((len(o), 3))
    out[ok] = sol._mscene.reflectance[tri] * H
    return (out @ LUMA).reshape(len(x), rays).mean(axis=1)


def test_the_surface_beside_a_plate_lying_on_it_shows_its_own_light():
    # A tray 1 mm over a table: rays along the table pass under it, so only the partly covered
    # test splits the table's elements along its outline. Without it those elements carried the
    # mean of their lit and covered parts, and the boxes on the tray, which see the table beyond
    # its edge, gathered (as their texels do) 2.4 % less indirect light than rays find in a
    # solve with elements of 1/40 of the diagonal; with it 0.2 %.
    scene, names = tray_on_table()
    boxes = [i for i, n in enumerate(names) if n.startswith("Box")]
    rows = np.flatnonzero(np.isin(scene.object_id, boxes) & (np.abs(scene.normals[:, 2]) < 0.5))
    c = scene.corners[rows]
    low = c[np.arange(len(rows)), c[:, :, 2].argmin(axis=1)]
    x, n = 0.5 * (low + c.mean(axis=1)), scene.normals[rows]     # the sides' lower halves
    medium = core.solve(scene, core.Settings.from_quality("MEDIUM"))
    fine = core.solve(scene, core.Settings.from_quality("MEDIUM", element_fraction=1 / 40))
    gathered = core.incoming_at(medium, x + 1e-4 * n, n, part="indirect", final_gather=True) @ LUMA
    assert abs(gathered.sum() / _gathered_by_rays(fine, x, n).sum() - 1) < 0.01
    # The splits are the table's along the tray's outline (and the contact lines'), not the room's.
    mesh = medium._mesh
    split = mesh.leaves[mesh.element_level[mesh.leaves] > 0]
    obj = scene.object_id[mesh.elements.tri[split]]
    walls = [names.index(w) for w in names if w not in ("Table", "Tray", "Panel") and not w.startswith("Box")]
    assert np.isin(names.index("Table"), obj) and not np.isin(obj, walls + [names.index("Panel")]).any()
    table = split[obj == names.index("Table")]
    cx, cy = mesh.elements.centroid[table, 0], mesh.elements.centroid[table, 1]
    out = np.hypot(np.maximum(np.maximum(1.1 - cx, cx - 1.9), 0), np.maximum(np.maximum(1.3 - cy, cy - 1.7), 0))
    assert np.all(out < 0.2)
