"""Export (bpy -> core.Scene): geometry, transforms, visibility, instances, materials."""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import open_blend, SAMPLES_DIR  # noqa: E402


def new_scene():
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


def make_mesh(name, positions, faces, mat=None):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(positions, [], faces)
    mesh.update()
    if mat is not None:
        mesh.materials.append(mat)
    ob = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def principled(name, base=(0.5, 0.5, 0.5), emission=None, strength=0.0):
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    bsdf.inputs['Base Color'].default_value = (*base, 1.0)
    if emission is not None:
        bsdf.inputs['Emission Color'].default_value = (*emission, 1.0)
    bsdf.inputs['Emission Strength'].default_value = strength
    return mat, bsdf


QUAD = ([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [(0, 1, 2, 3)])


def export(context=None):
    from radiosity_addon import export as ex
    return ex.export_scene(context or bpy.context)


def rows(scene, info, name):
    """Scene rows of every exported object called ``name``."""
    idx = [np.arange(o.tri_start, o.tri_end) for o in info.objects if o.name == name]
    return np.concatenate(idx) if idx else np.zeros(0, int)


def test_cornell_export_matches_core_sample(addon):
    from core import samples
    open_blend(SAMPLES_DIR / "cornell_box.blend")
    scene, info = export()
    objects = samples.cornell_box()
    assert sorted(o.name for o in info.objects) == sorted(objects)
    for o in info.objects:
        ref = objects[o.name]
        r = np.arange(o.tri_start, o.tri_end)
        ref_area = 0.5 * np.linalg.norm(np.cross(*(np.diff(ref["positions"][ref["triangles"]], axis=1)
                                                    .transpose(1, 0, 2))), axis=1).sum()
        assert scene.areas[r].sum() == pytest.approx(ref_area, rel=1e-6)
        assert np.allclose(scene.reflectance[r], ref["reflectance"], atol=1e-6)
        assert np.allclose(scene.emission[r], ref["emission"], rtol=1e-6)
        assert o.writable and not o.is_instance
        # The loops of each triangle are the mesh's own.
        assert o.loop_indices.shape == (len(r), 3) and o.loop_indices.max() < o.n_loops
    assert scene.emitted_power == pytest.approx(samples.cornell_box_scene()[0].emitted_power, rel=1e-6)


def test_world_transform_and_mirrored_normals(addon):
    """white_room's MirroredBlock has scale (-1, 1, 1): its normals must still point outwards."""
    open_blend(SAMPLES_DIR / "white_room.blend")
    scene, info = export()
    for name in ("Block", "MirroredBlock"):
        r = rows(scene, info, name)
        corners = scene.corners[r]
        pts = corners.reshape(-1, 3)
        centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        outward = np.einsum("ij,ij->i", scene.normals[r], corners.mean(axis=1) - centre)
        assert (outward > 0).all(), name
    mirrored = next(o for o in info.objects if o.name == "MirroredBlock")
    assert np.linalg.det(mirrored.matrix_world[:3, :3]) < 0


def test_hidden_excluded_and_not_included_are_left_out(addon):
    open_blend(SAMPLES_DIR / "cornell_box.blend")
    bpy.data.objects["TallBox"].hide_set(True)
    bpy.data.objects["ShortBox"].hide_render = True
    bpy.data.objects["LeftWall"].radiosity.include = False
    coll = bpy.data.collections.new("Excluded")
    bpy.context.scene.collection.children.link(coll)
    floor = bpy.data.objects["Floor"]
    coll.objects.link(floor)
    bpy.context.scene.collection.objects.unlink(floor)
    bpy.context.view_layer.layer_collection.children["Excluded"].exclude = True
    scene, info = export()
    names = {o.name for o in info.objects}
    assert names == {"Ceiling", "BackWall", "RightWall", "Light"}


def test_collection_instances_get_their_own_transforms(addon):
    open_blend(SAMPLES_DIR / "computer_room.blend")
    scene, info = export()
    cases = [o for o in info.objects if o.name == "MonitorCase"]
    assert len(cases) == 12
    assert all(o.is_instance and not o.writable and o.instancer.startswith("Monitor.") for o in cases)
    centres = {tuple(np.round(scene.corners[o.tri_start:o.tri_end].reshape(-1, 3).mean(0), 3)) for o in cases}
    assert len(centres) == 12
    for o in cases:
        inst = bpy.data.objects[o.instancer]
        c = scene.corners[o.tri_start:o.tri_end].reshape(-1, 3).mean(0)
        assert abs(c[0] - inst.location.x) < 0.3 and abs(c[1] - inst.location.y) < 0.4


def test_curves_and_text_through_their_evaluated_mesh(addon):
    open_blend(SAMPLES_DIR / "engine_room.blend")
    scene, info = export()
    for name in ("PipeBend", "Sign"):
        entries = [o for o in info.objects if o.name == name]
        assert len(entries) == 1, f"{name} exported {len(entries)} times"
        assert entries[0].tri_end - entries[0].tri_start > 10
        assert not entries[0].writable


def test_modifiers_applied_and_topology_change_not_writable(addon):
    new_scene()
    mat, _ = principled("Emit", emission=(1, 1, 1), strength=1.0)
    ob = make_mesh("Plane", *QUAD, mat=mat)
    ob.modifiers.new("Subsurf", 'SUBSURF').levels = 2
    scene, info = export()
    (o,) = info.objects
    assert o.tri_end - o.tri_start == 32  # 16 quads after two levels
    assert not o.writable and "topology" in o.why_not_writable


def test_nonfinite_vertices_are_skipped_and_counted(addon):
    new_scene()
    mat, _ = principled("Emit", emission=(1, 1, 1), strength=1.0)
    ob = make_mesh("Grid", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)],
                   [(0, 1, 2, 3), (1, 4, 5, 2)], mat)
    ob.data.vertices[4].co = (math.nan, 0.0, 0.0)
    scene, info = export()
    # The second quad's triangulation has one or two triangles touching vertex 4.
    ob.data.calc_loop_triangles()
    touching = sum(4 in tuple(t.vertices) for t in ob.data.loop_triangles)
    assert info.n_nonfinite == touching >= 1
    assert scene.T == 4 - touching
    assert np.isfinite(scene.positions).all()
    assert any("NaN" in n for n in info.notes)


def test_materials(addon):
    """No material -> 0.8 grey; Principled base and emission; Emission shader; textured base."""
    new_scene()
    make_mesh("NoMaterial", *QUAD)
    plain, _ = principled("Plain", base=(0.2, 0.4, 0.6), emission=(1.0, 0.5, 0.25), strength=4.0)
    ob = make_mesh("Principled", *QUAD, mat=plain)
    ob.location.z = 1
    emit = bpy.data.materials.new("EmissionShader")
    if bpy.app.version < (5, 0, 0):
        emit.use_nodes = True
    nodes, links = emit.node_tree.nodes, emit.node_tree.links
    for n in list(nodes):
        if n.type == 'BSDF_PRINCIPLED':
            nodes.remove(n)
    e = nodes.new('ShaderNodeEmission')
    e.inputs['Color'].default_value = (0.5, 1.0, 0.0, 1.0)
    e.inputs['Strength'].default_value = 3.0
    out = next(n for n in nodes if n.type == 'OUTPUT_MATERIAL')
    links.new(e.outputs[0], out.inputs['Surface'])
    ob = make_mesh("Emitter", *QUAD, mat=emit)
    ob.location.z = 2
    tex, bsdf = principled("Textured")
    img = bpy.data.images.new("Checker", 2, 2, float_buffer=True)
    img.pixels.foreach_set(np.array([1, 0, 0, 1, 0, 1, 0, 1, 0, 0, 1, 1, 1, 1, 1, 1], np.float32))
    node = tex.node_tree.nodes.new('ShaderNodeTexImage')
    node.image = img
    tex.node_tree.links.new(node.outputs['Color'], bsdf.inputs['Base Color'])
    ob = make_mesh("TexturedQuad", *QUAD, mat=tex)
    ob.location.z = 3

    scene, info = export()
    get = {o.name: o.tri_start for o in info.objects}
    assert np.allclose(scene.reflectance[get["NoMaterial"]], 0.8)
    assert np.allclose(scene.emission[get["NoMaterial"]], 0.0)
    assert np.allclose(scene.reflectance[get["Principled"]], (0.2, 0.4, 0.6), atol=1e-6)
    assert np.allclose(scene.emission[get["Principled"]], (4.0, 2.0, 1.0), atol=1e-6)
    assert np.allclose(scene.reflectance[get["Emitter"]], 0.0)
    assert np.allclose(scene.emission[get["Emitter"]], (1.5, 3.0, 0.0), atol=1e-6)
    assert np.allclose(scene.reflectance[get["TexturedQuad"]], (0.5, 0.5, 0.5), atol=1e-6)
    # The quad has no UV map: its texture is read as the image's mean, and the report says so.
    assert any("TexturedQuad" in n and "'Textured'" in n and "mean" in n for n in info.notes), info.notes


def test_nothing_to_export_says_so(addon):
    from radiosity_addon import export as ex
    new_scene()
    with pytest.raises(ex.ExportError, match="Nothing to bake"):
        ex.export_scene(bpy.context)
