"""core.regions: objects that share a mesh get one unit layout and one atlas region each.

Scene: a 4 x 4 m floor under a 0.5 m emitter at (0, 0, 2), and three copies of one crate mesh
(the same triangles, the same order) at x = -1.5, 0 and 1.5, the middle one under the light. The
crates are laid out as linked duplicates: the atlas UV of every crate's triangle is its mesh's unit
UV times its region's scale plus its offset; no texel belongs to two crates; each crate's light,
baked in its own region, equals a bake of the same crate as an object of its own (the mean
within 1 %), and the crate under the light is brighter than the others.
"""

from __future__ import annotations

import numpy as np

import core
from core import lightmap as lm
from core import regions, samples


def crate_scene():
    crate = samples.box((0.0, 0.0, 0.0), (0.4, 0.4, 0.4), 0.0, (0.7, 0.7, 0.7))
    objects = {"Floor": samples.quad([(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], (0.8,) * 3),
               "Lamp": samples.quad([(-0.25, 0.25, 2), (0.25, 0.25, 2), (0.25, -0.25, 2), (-0.25, -0.25, 2)],
                                    (0, 0, 0), (10.0, 10.0, 10.0))}
    for i, x in enumerate((-1.5, 0.0, 1.5)):
        objects[f"Crate{i}"] = dict(crate, positions=crate["positions"] + [x, 0.0, 0.0])
    return samples.scene_from_objects(objects)[0]


def test_linked_duplicates_get_their_own_regions_of_one_layout():
    scene = crate_scene()
    names = ["Floor", "Lamp", "Crate0", "Crate1", "Crate2"]
    crates = (2, 3, 4)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    st = lm.LightmapSettings(texels_per_meter=24, objects=crates, atlas_groups=(crates,))
    layout, reg = regions.unwrap_shared(scene, st, [crates], names)
    assert sorted(reg) == list(crates)
    a = {layout.object_atlas[o] for o in crates}
    assert len(a) == 1
    atlas = layout.atlases[a.pop()]
    assert max(atlas.width, atlas.height) <= st.max_resolution

    # One unit layout: (uv - offset) / scale is the same for every crate, inside [0, 1].
    unit = []
    for o in crates:
        rows = np.flatnonzero(scene.object_id == o)
        s, off = reg[o][:2], reg[o][2:]
        assert np.all(layout.triangle_atlas[rows] >= 0)
        unit.append((layout.triangle_uv[rows] - off) / s)
    assert np.allclose(unit[0], unit[1], atol=1e-9) and np.allclose(unit[0], unit[2], atol=1e-9)
    assert unit[0].min() >= 0 and unit[0].max() <= 1
    # The regions do not overlap: rasterised, no texel belongs to two crates.
    smp = lm.rasterize(scene, layout, layout.object_atlas[2], supersample=2)
    owner = scene.object_id[smp.triangle]
    pairs = np.unique(np.c_[smp.texel, owner], axis=0)
    assert np.unique(pairs[:, 0]).size == len(pairs)

    # Each crate's light in its region equals its bake as an object of its own.
    shared = lm.bake_lightmaps(sol, scene, st, names, layout=layout)
    alone = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=24, objects=crates), names)
    img = shared.lightmaps[0]
    means = []
    for o in crates:
        mine = (img.kind == lm.KIND_COVERED) & np.isin(img.chart, np.unique(layout.triangle_chart[scene.object_id == o]))
        own = alone.lightmaps[alone.unwrap.object_atlas[o]]
        m_shared = img.image[mine].mean()
        m_alone = own.image[own.kind == lm.KIND_COVERED].mean()
        print(f"crate {o}: shared region {m_shared:.5f}, own image {m_alone:.5f}")
        assert abs(m_shared / m_alone - 1) < 0.01
        means.append(m_shared)
    assert means[1] > 1.3 * max(means[0], means[2])


def test_shared_atlas_with_other_objects_and_max_resolution():
    """The floor shares the crates' image (a shared atlas): its xatlas packing is one more rectangle
    (no region: scale 1 is not needed, its UV is the atlas UV); a low max_resolution lowers the
    density until the image fits, with a warning."""
    scene = crate_scene()
    names = ["Floor", "Lamp", "Crate0", "Crate1", "Crate2"]
    crates = (2, 3, 4)
    st = lm.LightmapSettings(texels_per_meter=24, shared_atlas=True, objects=(0, 2, 3, 4))
    layout, reg = regions.unwrap_shared(scene, st, [crates], names)
    assert sorted(reg) == list(crates)
    assert len({layout.object_atlas[o] for o in (0, 2, 3, 4)}) == 1
    floor = np.flatnonzero(scene.object_id == 0)
    assert np.all(layout.triangle_atlas[floor] >= 0)
    assert layout.triangle_uv.min() >= 0 and layout.triangle_uv.max() <= 1
    smp = lm.rasterize(scene, layout, layout.object_atlas[0], supersample=2)
    pairs = np.unique(np.c_[smp.texel, scene.object_id[smp.triangle]], axis=0)
    assert np.unique(pairs[:, 0]).size == len(pairs)
    small = lm.LightmapSettings(texels_per_meter=24, shared_atlas=True, objects=(0, 2, 3, 4), max_resolution=64)
    layout, _ = regions.unwrap_shared(scene, small, [crates], names)
    a = layout.atlases[layout.object_atlas[0]]
    assert max(a.width, a.height) <= 64
    assert any("lowered" in w for w in layout.warnings)


def test_instance_sets_tile_their_members_once_per_instancer():
    """Two instancers of a collection of two members (a crate and a lid): each member is laid out
    once, packed into one tile (member regions), each instancer gets a tile of the atlas (tile
    regions); an instance's atlas UV is (unit x member scale + member offset) x tile scale + tile
    offset; no texel belongs to two instances; each instance's light equals its own bake's."""
    crate = samples.box((0.0, 0.0, 0.0), (0.4, 0.4, 0.4), 0.0, (0.7, 0.7, 0.7))
    lid = samples.quad([(-0.2, -0.2, 0.45), (0.2, -0.2, 0.45), (0.2, 0.2, 0.45), (-0.2, 0.2, 0.45)], (0.7,) * 3)
    objects = {"Floor": samples.quad([(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], (0.8,) * 3),
               "Lamp": samples.quad([(-0.25, 0.25, 2), (0.25, 0.25, 2), (0.25, -0.25, 2), (-0.25, -0.25, 2)],
                                    (0, 0, 0), (10.0, 10.0, 10.0))}
    for i, x in enumerate((-1.0, 0.0)):
        objects[f"Crate{i}"] = dict(crate, positions=crate["positions"] + [x, 0.0, 0.0])
        objects[f"Lid{i}"] = dict(lid, positions=lid["positions"] + [x, 0.0, 0.0])
    scene, names = samples.scene_from_objects(objects)
    sets = [[[2, 3], [4, 5]]]        # instancer 0: Crate0, Lid0; instancer 1: Crate1, Lid1
    baked = (2, 3, 4, 5)
    st = lm.LightmapSettings(texels_per_meter=24, objects=baked)
    shared = regions.unwrap_shared(scene, st, [], names, instance_sets=sets)
    layout = shared.unwrap
    assert len({layout.object_atlas[o] for o in baked}) == 1
    assert sorted(shared.tile_regions) == [(0, 0), (0, 1)] and sorted(shared.member_regions) == [(0, 0), (0, 1)]
    for i, row in enumerate(sets[0]):
        for j, oid in enumerate(row):
            ms, mo = shared.member_regions[(0, j)][:2], shared.member_regions[(0, j)][2:]
            ts, to = shared.tile_regions[(0, i)][:2], shared.tile_regions[(0, i)][2:]
            assert np.allclose(shared.regions[oid][:2], ms * ts) and np.allclose(shared.regions[oid][2:], mo * ts + to)
    rows = [np.flatnonzero(scene.object_id == o) for o in (2, 4)]
    unit = [(layout.triangle_uv[r] - shared.regions[o][2:]) / shared.regions[o][:2] for r, o in zip(rows, (2, 4))]
    assert np.allclose(unit[0], unit[1], atol=1e-9)
    smp = lm.rasterize(scene, layout, layout.object_atlas[2], supersample=2)
    pairs = np.unique(np.c_[smp.texel, scene.object_id[smp.triangle]], axis=0)
    assert np.unique(pairs[:, 0]).size == len(pairs)
    sol = core.solve(scene, core.Settings.from_quality("PREVIEW"))
    res = lm.bake_lightmaps(sol, scene, st, names, layout=layout)
    alone = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=24, objects=baked), names)
    img = res.lightmaps[0]
    for o in baked:
        mine = (img.kind == lm.KIND_COVERED) & np.isin(img.chart, np.unique(layout.triangle_chart[scene.object_id == o]))
        own = alone.lightmaps[alone.unwrap.object_atlas[o]]
        ratio = img.image[mine].mean() / own.image[own.kind == lm.KIND_COVERED].mean()
        assert abs(ratio - 1) < 0.01, (o, ratio)
