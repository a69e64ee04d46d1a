"""Surfaces lying flat against each other (``core.mesh.flush_contact``): a box's bottom resting on a
floor gets no light, whatever lies behind the floor. A ray lifted off the bottom by the ray offset
starts under the floor and saw the world: under Blender's default world (0.05 grey) the bottom read
0.05 where Cycles reads 0, and a table's lightmap mean was 6 % above Cycles' (issue 15's office:
chairs +3.0 to +4.7 %, table +4.3 %, bevelled box +3.9 %)."""

import numpy as np

import core
from core import lightmap, samples
from core.lights import Sky
from core.mesh import flush_contact


def _table_on_floor(sky=0.05):
    floor = samples.quad([(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], (0.8, 0.8, 0.8))
    table = samples.box((0.6, 0.0, 0.0), (0.6, 0.6, 0.5), 0.0, (0.55, 0.4, 0.25), bottom=True)
    lamp = samples.quad([(-0.25, -0.25, 2.0), (-0.25, 0.25, 2.0), (0.25, 0.25, 2.0), (0.25, -0.25, 2.0)], (0, 0, 0),
                        (20.0, 20.0, 20.0))
    return samples.scene_from_objects({"Floor": floor, "Table": table, "Lamp": lamp},
                                      sky=Sky(np.full(3, sky)) if sky else None)


def test_the_contact_is_front_against_front_and_only_where_the_faces_overlap():
    scene, names = _table_on_floor()
    bottom = np.flatnonzero((scene.object_id == names.index("Table")) & (scene.normals[:, 2] < -0.9))
    floor = np.flatnonzero(scene.object_id == names.index("Floor"))
    eps = 1e-5 * scene.diagonal
    # The bottom's outer side (down) touches the floor's top; its inner side (up) does not.
    c = scene.corners[bottom].mean(axis=1)
    down = np.tile([0.0, 0.0, -1.0], (len(bottom), 1))
    assert flush_contact(scene, bottom, c, down, eps).all()
    assert not flush_contact(scene, bottom, c, -down, eps).any()
    # The floor: its top under the table is in contact, beside it not; its underside never.
    pts = np.array([[0.6, 0.0, 0.0], [0.6, 0.29, 0.0], [0.0, 0.0, 0.0], [0.6, 0.31, 0.0], [-1.5, 1.5, 0.0]])
    C = scene.corners[floor]
    # Each point's own floor triangle (the floor's two triangles meet along its diagonal, through
    # the third point: a neighbour in the same surface is no contact).
    tri = np.array([floor[int(np.argmin([np.abs(np.cross(c[1] - c[0], p - c[0])[2]) + np.abs(np.cross(c[2] - c[1], p - c[1])[2])
                                         + np.abs(np.cross(c[0] - c[2], p - c[2])[2])
                                         - np.abs(np.cross(c[1] - c[0], c[2] - c[0])[2]) for c in C]))]
                    for p in pts])
    up = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    assert flush_contact(scene, tri, pts, up, eps).tolist() == [True, True, False, False, False]
    assert not flush_contact(scene, tri, pts, -up, eps).any()
    # A millimetre apart is not a contact (that is a gap, for the rays).
    lifted = pts + [0.0, 0.0, 1e-3]
    assert not flush_contact(scene, tri, lifted, up, eps).any()


def test_a_box_bottom_on_a_floor_is_dark_under_a_grey_world():
    # Cycles (bpy 5.0.1, 2 x 128 spp, this scene in Blender) reads the bottom 0.0000 and the top
    # 0.5390; before, our bottom read the world through the floor (0.0500).
    scene, names = _table_on_floor()
    sol = core.solve(scene, core.Settings.from_quality("MEDIUM"))
    table = names.index("Table")
    # The bottom's elements are buried (no light, no part in patch averages), the floor's
    # underside (lit by the world from below) is not.
    mesh = sol._mesh
    leaves = mesh.leaves
    tri = mesh.elements.tri[leaves]
    ms = sol._mscene
    bottom = (ms.object_id[tri] == table) & (mesh.elements.normal[leaves][:, 2] < -0.9)
    under = (ms.object_id[tri] == names.index("Floor")) & (mesh.elements.normal[leaves][:, 2] < -0.9)
    assert bottom.any() and not mesh.element_live[leaves[bottom]].any()
    assert under.any() and mesh.element_live[leaves[under]].all()
    # The bottom's texels: none lit.
    result = lightmap.bake_lightmaps(sol, scene, lightmap.LightmapSettings(texels_per_meter=16, bake_type="LIGHT"),
                                     names=names)
    layout = result.unwrap
    rows = np.flatnonzero((scene.object_id == table) & (scene.normals[:, 2] < -0.9))
    img = result.lightmaps[layout.object_atlas[table]]
    charts = np.unique(layout.triangle_chart[rows])
    on_bottom = np.isin(img.chart, charts) & img.centre_inside
    assert on_bottom.sum() > 50
    assert np.all(img.image[on_bottom] < 1e-3), float(img.image[on_bottom].max())
    top_rows = np.flatnonzero((scene.object_id == table) & (scene.normals[:, 2] > 0.9))
    on_top = np.isin(img.chart, np.unique(layout.triangle_chart[top_rows])) & img.centre_inside \
        & (img.kind == lightmap.KIND_COVERED)
    assert abs(float(img.image[on_top][:, 0].mean()) / 0.5390 - 1) < 0.03
