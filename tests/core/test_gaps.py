"""Gap refinement (core.Settings.gap_elements): in a gap with light in it (the Cornell box's light
1 cm under the ceiling) elements are split towards a few gap heights, there and nowhere else."""

import numpy as np

import core
from core import mesh as meshm
from core import samples

from scenes import outgoing_power, tray_on_table

LUMA = np.array([0.2126, 0.7152, 0.0722])


def _footprint(scene, names):
    light = scene.corners[scene.object_id == names.index("Light")]
    return light[..., :2].min(axis=(0, 1)), light[..., :2].max(axis=(0, 1))


def test_the_lit_gap_is_split_and_nothing_else():
    scene, names = samples.cornell_box_scene()
    base = core.solve(scene, core.Settings.from_quality("MEDIUM"))
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM", gap_elements=5.0))
    assert base.stats.n_gap_split == 0 and sol.stats.n_gap_split > 0
    assert sol.stats.n_contact_split == 0                 # every split below is the gap's
    assert not sol.stats.warnings, sol.stats.warnings
    mesh = sol._mesh
    leaves = mesh.leaves
    el = mesh.elements
    split = leaves[mesh.element_level[leaves] > 0]
    # Only the ceiling over the light and the light's back, inside the light's outline.
    obj = scene.object_id[el.tri[split]]
    assert set(np.unique(obj)) == {names.index("Ceiling"), names.index("Light")}
    lo, hi = _footprint(scene, names)
    c = el.centroid[split]
    assert np.all((c[:, :2] > lo - 1e-9) & (c[:, :2] < hi + 1e-9))
    assert np.all(c[:, 2] > 2.0 - 0.01 - 1e-9)
    # Each split leaf is at most 5 gap heights long, or a sliver along the rim smaller than a
    # quarter of a 5 cm square (not split into thinner slivers).
    target = 5.0 * 0.01
    size = meshm.longest_edge(el.vertices[split])
    assert np.all((size <= target * (1 + 1e-6)) | (el.area[split] <= 0.25 * target ** 2 * (1 + 1e-6)))
    # Bounded by the contact refinement's bound, and the same light leaves the light.
    assert sol.stats.n_gap_split <= max(0.1 * len(base._mesh.leaves), 1000)
    assert abs(sol.stats.energy_balance) < 5e-3
    assert np.all(np.abs(outgoing_power(sol) / outgoing_power(base) - 1) < 0.01)


def test_the_bound_counts_in_the_estimate():
    scene, _ = samples.cornell_box_scene()
    off = core.estimate(scene, core.Settings.from_quality("MEDIUM"))
    on = core.estimate(scene, core.Settings.from_quality("MEDIUM", gap_elements=5.0))
    assert on["elements"] >= off["elements"] + 3 * 1000
    assert on["bytes"] > off["bytes"]


def test_a_dark_gap_gets_no_gap_splits():
    # A box resting 1 cm above a floor under a lamp: a gap, but no light in it to trap.
    floor = samples.quad([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], (0.5, 0.5, 0.5))
    slab = samples.box((0.0, 0.0, 0.01), (0.5, 0.5, 0.05), 0.0, (0.5, 0.5, 0.5), bottom=True)
    lamp = samples.quad([(-0.2, -0.2, 1.0), (-0.2, 0.2, 1.0), (0.2, 0.2, 1.0), (0.2, -0.2, 1.0)], (0, 0, 0),
                        (5.0, 5.0, 5.0))
    scene, _ = samples.scene_from_objects({"Floor": floor, "Slab": slab, "Lamp": lamp})
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM", gap_elements=5.0))
    assert sol.stats.n_gap_split == 0


def test_light_into_the_gap_under_a_tray_is_not_put_on_the_boxes_beside_it():
    # What the table sends into the gap under the tray and onto the boxes' bottoms over its edge
    # (buried: flat on the tray at their centres) is no near-field error: the table's columns
    # are not scaled up onto the boxes' sides by the tray's edge (they read up to 8x their
    # gathered light, 3.2x at the 95th percentile). (The sides' median stays 13 % over the
    # gather, as before: the table's elements half under the tray count their whole area.)
    # The bounds are on percentiles and a loose maximum: the few sides' elements right over the
    # tray's edge read 2-4x, and which of them reads most depends on ray hits at the edge: the
    # same code and packages gave a maximum under 3.0 on one machine and 3.3 on another.
    scene, names = tray_on_table()
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM"))
    boxes = np.isin(scene.object_id[sol.element_triangle], [i for i, n in enumerate(names) if n.startswith("Box")])
    side = boxes & (np.abs(sol.element_normal[:, 2]) < 0.5)
    x, n = sol.element_vertices[side].mean(axis=1), sol.element_normal[side]
    gathered = core.incoming_at(sol, x + 1e-4 * n, n, part="indirect", final_gather=True) @ LUMA
    ratio = (sol.values("indirect")[side] @ LUMA) / gathered
    assert abs(np.median(ratio) - 1) < 0.2, np.percentile(ratio, [5, 50, 95])
    assert np.percentile(ratio, 95) < 1.7 and np.percentile(ratio, 99) < 2.2 and ratio.max() < 4.5, \
        np.percentile(ratio, [5, 50, 95, 99, 100])
