"""Linked duplicates (objects sharing one mesh, Alt+D) get their own lightmap texels (issue 15),
without making the mesh single-user.

Scene: a 3 x 2 m floor under a small emitter at x = 0, and three "chairs" (one crate mesh, three
objects) at x = -1, 0 and 1, one material for all three. After a bake: the mesh has one
``Lightmap`` UV map (the unit layout), each chair has its own region of one image (custom
properties ``radiosity_lightmap_scale`` / ``_offset``), and the material reads them with Attribute
nodes of type Object. What each chair shows (its region, looked up where the viewport looks) is
its own light: the chair under the emitter is brighter than the two beside it, which match each
other. Cycles evaluating the hooked material per object (an Emit bake of each chair alone) reads
each chair's own region: the Attribute node works per object with one shared material, in both
Blender versions. Clear removes the properties and nodes, a failed re-bake puts them back.
"""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from test_hard_cases_bpy import (_box, _grid, _image_props, _lamp, _material, _mesh, _object, _pixels,  # noqa: E402
                                 _raise_on_call, full_state)

CHAIRS = ("ChairA", "ChairB", "ChairC")


def _room(tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    _object("Floor", _mesh("Floor", *_grid(-1.5, 1.5, -1, 1, 6), _material("White", (0.8,) * 3)))
    _lamp((0.0, 0.0), 0.3, 1.2)
    mesh = _mesh("Chair", *_box((-0.15, -0.15, 0.0), (0.15, 0.15, 0.45)), _material("Wood", (0.6,) * 3))
    chairs = []
    for name, x in zip(CHAIRS, (-1.0, 0.0, 1.0)):
        ob = _object(name, mesh)
        ob.location = (x, 0.0, 0.0)
        chairs.append(ob)
    chairs[2].rotation_euler = (0.0, 0.0, np.pi)      # turned round: still the same light
    _image_props(tmp_path, texels_per_meter=24.0)
    bpy.context.view_layer.update()
    return chairs


def region_values(ob):
    """(n_loops,) red channel of ``ob``'s lightmap at each face corner, looked up as the material
    hook does: the mesh's Lightmap UV times the object's scale plus its offset, bilinear."""
    mesh = ob.data
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    mesh.uv_layers[mesh.get("radiosity_lightmap_uv") or "Lightmap"].uv.foreach_get("vector", uv)
    uv = uv.reshape(-1, 2).astype(np.float64)
    uv = uv * np.asarray(ob["radiosity_lightmap_scale"])[:2] + np.asarray(ob["radiosity_lightmap_offset"])[:2]
    px = _pixels(ob.radiosity.lightmap)[..., 0].astype(np.float64)
    H, W = px.shape
    x, y = np.clip(uv[:, 0] * W - 0.5, 0, W - 1), np.clip(uv[:, 1] * H - 0.5, 0, H - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), W - 2), np.minimum(np.floor(y).astype(int), H - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * px[y0, x0] + fx * (1 - fy) * px[y0, x0 + 1]
            + (1 - fx) * fy * px[y0 + 1, x0] + fx * fy * px[y0 + 1, x0 + 1])


def top_loops(ob):
    mesh = ob.data
    top = [p for p in mesh.polygons if p.normal.z > 0.9][0]
    return list(top.loop_indices)


def test_linked_duplicates_get_their_own_regions(addon, tmp_path, monkeypatch):
    from radiosity_addon import lightmap_apply, operators
    chairs = _room(tmp_path)
    mesh = chairs[0].data
    pristine = full_state(tmp_path)
    notes, _ = operators.bake(bpy.context)
    assert all(ob.data == mesh for ob in chairs) and mesh.users == 3     # still one mesh
    assert mesh.uv_layers.keys() == ["Lightmap"]
    image = chairs[0].radiosity.lightmap
    assert all(ob.radiosity.lightmap == image for ob in chairs)
    regions = [tuple(ob["radiosity_lightmap_offset"]) for ob in chairs]
    assert len(set(regions)) == 3
    text = "\n".join(notes)
    assert "ChairB: linked duplicate of ChairA" in text and "its own region" in text, text
    # The material reads each object's region through Attribute nodes of type Object.
    nodes = [n for n in bpy.data.materials["Wood"].node_tree.nodes if lightmap_apply.TAG in n.keys()]
    attrs = {n.attribute_name: n.attribute_type for n in nodes if n.bl_idname == "ShaderNodeAttribute"}
    assert attrs == {"radiosity_lightmap_scale": 'OBJECT', "radiosity_lightmap_offset": 'OBJECT'}

    # Each chair shows its own light: the one under the lamp is brighter on top, the other two
    # (symmetric about the lamp, one turned round) agree.
    tops = [region_values(ob)[top_loops(ob)].mean() for ob in chairs]
    print("chair tops", tops)
    assert tops[1] > 1.5 * max(tops[0], tops[2])
    assert abs(tops[0] / tops[2] - 1) < 0.05

    # Cycles, evaluating the hooked material per object (the hook's emission on the output Cycles
    # uses), bakes each chair's own region: the Object attribute works with one shared material.
    first = full_state(tmp_path)
    mat = bpy.data.materials["Wood"]
    tree = mat.node_tree
    emit = next(n for n in nodes if n.bl_idname == "ShaderNodeEmission")
    user_out = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial" and n not in nodes)
    old_link = user_out.inputs["Surface"].links[0].from_socket
    tree.links.new(emit.outputs["Emission"], user_out.inputs["Surface"])
    check = bpy.data.images.new("check", 32, 32, float_buffer=True)
    probe = tree.nodes.new("ShaderNodeTexImage")
    probe.image = check
    was_active = tree.nodes.active
    tree.nodes.active = probe
    scene = bpy.context.scene
    first_engine = scene.render.engine
    scene.render.engine = 'CYCLES'
    scene.cycles.samples = 1
    baked = []
    for ob in chairs:
        for other in bpy.context.view_layer.objects:
            other.select_set(other == ob)
        bpy.context.view_layer.objects.active = ob
        check.pixels.foreach_set(np.zeros(32 * 32 * 4, np.float32))
        bpy.ops.object.bake(type='EMIT', target='IMAGE_TEXTURES', margin=0)
        px = _pixels(check)[..., 0]
        # The same lookup as region_values, on the unit layout: texels the bake covered.
        baked.append(px[px > 0].mean())
    # The hook of a Light bake shows H x Base Color (0.6); ours: H at the face corners.
    ours = [0.6 * region_values(ob).mean() for ob in chairs]
    print("cycles emit", baked, "ours", ours)
    for b, o in zip(baked, ours):
        assert abs(b / o - 1) < 0.1
    assert baked[1] > 1.3 * max(baked[0], baked[2])
    tree.links.new(old_link, user_out.inputs["Surface"])
    tree.nodes.remove(probe)
    tree.nodes.active = was_active
    bpy.data.images.remove(check)
    scene.render.engine = first_engine
    assert full_state(tmp_path) == first

    # A re-bake failing while it writes into the .blend puts the regions back.
    _raise_on_call(monkeypatch, lightmap_apply, "hook_material", "injected failure", 1, once=True)
    with pytest.raises(operators.BakeFailed):
        operators.bake(bpy.context)
    monkeypatch.undo()
    assert full_state(tmp_path) == first
    assert [tuple(ob["radiosity_lightmap_offset"]) for ob in chairs] == regions

    # Clear removes exactly what the bake added (the properties too).
    bpy.ops.radiosity.clear()
    after = full_state(tmp_path)
    after.pop("files"), pristine.pop("files")
    assert after == pristine

