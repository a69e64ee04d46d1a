"""Gap cuts (core.Settings.gap_cuts): every side a gap's light lies against is cut along what is
in front of it, whatever the probes happen to draw. A light 5 cm under a ceiling whose diagonal
runs under it is the case: the ceiling triangle holding the smaller part of the light's
footprint went uncut in 1 bake in 20-40, and its straddling patches shot the gap's trapped light
into the room (a furnished office's walls and floor +2 to +12 % in the bake of issue 15, each
time with eight 8 cm boxes on a tray, whose only part was to change the probes' random stream)."""

import numpy as np

import core
from core import mesh as meshm
from core import samples
from core.lights import Sky
from core.raycast import RayCaster
from core.solve import gaps, sides

ROOM = (5.0, 4.0, 2.6)


def _office(n_boxes, sky=0.05):
    """The issue-15 room: 5 x 4 x 2.6 m, a 1.2 x 0.6 m light 5 cm under the ceiling across the
    ceiling's diagonal (its quad is two triangles, split from (0, 0) to (5, 4)), a table under
    it, ``n_boxes`` 8 cm grey boxes in a row along the back wall, and a grey world (Blender's
    default world colour, 0.05) that only the room's outside sees."""
    X, Y, Z = ROOM
    objs = samples.room(ROOM, (0.8, 0.8, 0.8))
    objs["Light"] = samples.quad([(2.0, 1.7, Z - 0.05), (2.0, 2.3, Z - 0.05), (3.2, 2.3, Z - 0.05),
                                  (3.2, 1.7, Z - 0.05)], (0, 0, 0), (12.0,) * 3)
    objs["Table"] = samples.box((2.4, 1.95, 0.0), (1.2, 0.7, 0.72), 0.0, (0.55, 0.4, 0.25), bottom=True)
    for i in range(n_boxes):
        objs[f"Box{i}"] = samples.box((0.3 + 0.15 * i, 3.6, 0.0), (0.08,) * 3, 0.0, (0.6,) * 3, bottom=True)
    return samples.scene_from_objects(objs, sky=Sky(np.full(3, sky)) if sky else None)


def _ceiling_sides_paired_with_the_light(scene, names, seeds):
    """(len(seeds), 2) bool: for each probe stream, whether each ceiling triangle's lit side got a
    gap pair with the light (so that ``_gap_cuts`` cuts it along the light's outline)."""
    s = core.Settings.from_quality("MEDIUM").validated(scene)
    seen = np.flatnonzero(scene.valid)
    lo, hi = scene.bounds
    caster = RayCaster(scene.corners[seen], seen, 0.5 * (lo + hi), scene.diagonal, 1)
    tris, signs, _ = sides._active_sides(scene, caster, caster, np.random.default_rng(0x5EED))
    _, tile_side, tile_uv = meshm.tile_grid(scene, tris, s.patch_size)
    ceiling = [i for i in range(len(tris)) if scene.object_id[tris[i]] == names.index("Ceiling") and signs[i] > 0]
    assert len(ceiling) == 2
    out = []
    for seed in seeds:
        _, pairs = gaps._probe_gaps(scene, caster, s, tris, signs, tile_side, tile_uv,
                                            np.random.default_rng(seed))
        light = scene.object_id[pairs[:, 1]] == names.index("Light")
        out.append([bool(np.any((pairs[:, 0] == side) & light)) for side in ceiling])
    return np.array(out)


def test_both_ceiling_triangles_over_a_light_are_paired_with_it_for_every_probe_stream():
    # Before gaps were mutual, 2 of these 40 streams left the triangle with the smaller part
    # of the light's footprint without a pair (its 16 probe points per tile rarely land far
    # enough inside the footprint for all 16 rays to stay close); the light's back, every point
    # of which lies in the gap, finds both triangles every time.
    scene, names = _office(0)
    paired = _ceiling_sides_paired_with_the_light(scene, names, range(40))
    assert paired.all(), f"streams without a pair: {np.flatnonzero(~paired.all(axis=1)).tolist()}"


def _inner_mean(sol, scene, names, name):
    """Area-weighted mean radiance of an object's front (room-side) elements."""
    sel = (scene.object_id[sol.element_triangle] == names.index(name)) & (sol.element_side > 0)
    v = sol.element_radiance[sel].mean(axis=1)
    return float((v * sol.element_area[sel]).sum() / sol.element_area[sel].sum())


def test_small_boxes_along_a_wall_do_not_brighten_the_room():
    # Twenty 8 cm grey boxes (reflectance 0.6, below the walls' 0.8) add 0.5 m^2 to a room of
    # 87 m^2 and absorb more than the walls they hide: no surface of the room can get brighter
    # for them (beyond the solver's noise, 1 %). This number of boxes drew the probe stream
    # that left a ceiling triangle uncut: the floor read +9.3 %, the walls +4.7 to +8.0 %, the
    # ceiling +3.4 % (MEDIUM).
    base_scene, names0 = _office(0)
    boxed_scene, names1 = _office(20)
    base = core.solve(base_scene, core.Settings.from_quality("MEDIUM"))
    boxed = core.solve(boxed_scene, core.Settings.from_quality("MEDIUM"))
    # The books balance with a sky too: what the sky brings counts as coming in, absorbed or
    # reflected (the absorbed part of it was left out: the grey world read +6 % here).
    for sol in (base, boxed):
        assert abs(sol.stats.energy_balance) < 5e-3, sol.stats.energy_balance
    for name in ("Floor", "Ceiling", "BackWall", "LeftWall", "RightWall", "FrontWall"):
        ratio = _inner_mean(boxed, boxed_scene, names1, name) / _inner_mean(base, base_scene, names0, name)
        assert ratio < 1.01, f"{name}: {100 * (ratio - 1):+.2f} % with the boxes"
        assert ratio > 0.97, f"{name}: {100 * (ratio - 1):+.2f} % with the boxes"
