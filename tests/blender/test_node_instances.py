"""Geometry-node instances get their own lightmap regions (issue 15): the mesh they instance is
laid out once, each instance gets its own tile of the atlas, and the material reads it through
Attribute nodes of type Instancer on the instance attributes a Geometry Nodes modifier, added at
the end of the instancer's stack, stores (looked up by instance index from a hidden helper).

Scene: a floor under a lamp at x = 0 and a 'Row' object whose node tree puts three 0.1 m cubes
(Set Material 'Grey') on a line at x = -0.4, 0, 0.4 beside its own strip of floor. Checked: the
report and the panel say so; the user's modifier and meshes are untouched; the three instances
have three tiles; a Cycles render of the hook shows each cube top its own light (the outer two
alike, the middle one brighter), as the lightmap holds it at that instance's region; a re-bake
replaces the modifier, a failed one puts the previous bake back, Clear removes all of it.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from test_hard_cases_bpy import (_grid, _image_props, _lamp, _material, _mesh, _object, _pixels,  # noqa: E402
                                 _raise_on_call, full_state)

X = (-0.4, 0.0, 0.4)


def _row_modifier(ob, mat):
    """The user's Geometry Nodes: ``ob``'s own mesh, plus 0.1 m cubes of ``mat`` at x in X, y = 0."""
    ng = bpy.data.node_groups.new("Row", 'GeometryNodeTree')
    ng.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    ng.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    n, lk = ng.nodes, ng.links
    gin, gout = n.new("NodeGroupInput"), n.new("NodeGroupOutput")
    line = n.new("GeometryNodeMeshLine")
    line.inputs["Count"].default_value = len(X)
    line.inputs["Start Location"].default_value = (X[0], 0.0, 0.05)
    line.inputs["Offset"].default_value = (X[1] - X[0], 0.0, 0.0)
    cube = n.new("GeometryNodeMeshCube")
    cube.inputs["Size"].default_value = (0.1, 0.1, 0.1)
    setm = n.new("GeometryNodeSetMaterial")
    setm.inputs["Material"].default_value = mat
    inst = n.new("GeometryNodeInstanceOnPoints")
    join = n.new("GeometryNodeJoinGeometry")
    lk.new(cube.outputs["Mesh"], setm.inputs["Geometry"])
    lk.new(line.outputs[0], inst.inputs["Points"])
    lk.new(setm.outputs[0], inst.inputs["Instance"])
    lk.new(gin.outputs[0], join.inputs[0])
    lk.new(inst.outputs["Instances"], join.inputs[0])
    lk.new(join.outputs[0], gout.inputs[0])
    ob.modifiers.new("Row", 'NODES').node_group = ng


def _scene(tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    _object("Floor", _mesh("Floor", *_grid(-1, 1, -1, 1, 4), _material("White", (0.8,) * 3)))
    _lamp((0.0, 0.0), 0.4, 1.2)
    grey = _material("Grey", (0.6,) * 3)
    row = _object("Row", _mesh("Row", *_grid(-0.6, 0.6, -0.3, -0.2, 1, z=0.001), grey))
    _row_modifier(row, grey)
    _image_props(tmp_path, texels_per_meter=40.0)
    bpy.context.view_layer.update()
    return row, grey


def modifiers():
    return {ob.name: [(m.name, m.type) for m in ob.modifiers] for ob in bpy.data.objects}


def user_tree():
    """The user's node group as plain data (nodes, links, inputs' values)."""
    ng = bpy.data.node_groups["Row"]
    return (sorted((nd.bl_idname, nd.name) for nd in ng.nodes),
            sorted((lk.from_node.name, lk.from_socket.identifier, lk.to_node.name, lk.to_socket.identifier)
                   for lk in ng.links))


def instance_values(ob):
    """(scale (n, 3), offset (n, 3), positions (n, 3)) of the evaluated instances of ``ob``, and the
    evaluated lightmap UVs (n_loops, 2) of the mesh they instance with its top face's corners."""
    from radiosity_addon import lightmap_apply as la
    dg = bpy.context.evaluated_depsgraph_get()
    geometry = ob.evaluated_get(dg).evaluated_geometry()
    points = geometry.instances_pointcloud()
    n = len(points.points)
    out = []
    for key in (la.INST_SCALE_KEY, la.INST_OFFSET_KEY):
        v = np.empty(n * 3, np.float32)
        points.attributes[key].data.foreach_get("vector", v)
        out.append(v.reshape(n, 3).astype(np.float64))
    m = np.empty(n * 16, np.float32)
    points.attributes["instance_transform"].data.foreach_get("value", m)
    out.append(m.reshape(n, 4, 4)[:, 3, :3].astype(np.float64))
    refs = geometry.instance_references()       # kept: the mesh lives as long as they do
    mesh = refs[0].mesh
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    mesh.attributes["Lightmap"].data.foreach_get("vector", uv)
    top = [i for p in mesh.polygons if p.normal.z > 0.9 for i in p.loop_indices]
    return (*out, uv.reshape(-1, 2).astype(np.float64), top)


def render_tops(mat, folder):
    """Cycles renders the hook of ``mat`` (its output made the Cycles one, for this check only),
    from above under the lamp: the red channel at each cube's centre."""
    from radiosity_addon import lightmap_apply as la
    for node in mat.node_tree.nodes:
        if node.bl_idname == "ShaderNodeOutputMaterial":
            node.target = 'CYCLES' if la.TAG in node.keys() else 'EEVEE'
            if la.TAG in node.keys():
                node.is_active_output = True
    scene = bpy.context.scene
    cam_data = bpy.data.cameras.new("Top")
    cam_data.type, cam_data.ortho_scale = 'ORTHO', 1.2
    cam = bpy.data.objects.new("Top", cam_data)
    cam.location = (0.0, 0.0, 1.0)                  # under the lamp, looking down
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.engine = 'CYCLES'
    scene.cycles.samples, scene.cycles.filter_width, scene.cycles.device = 4, 0.01, 'CPU'
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 120, 20, 100
    scene.render.image_settings.file_format = 'OPEN_EXR'
    scene.render.filepath = os.path.join(str(folder), "tops.exr")
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(scene.render.filepath)
    px = _pixels(img)
    return np.array([px[10, int(round((x + 0.6) / 1.2 * 120)), 0] for x in X])


def test_geometry_node_instances_get_their_own_regions(addon, tmp_path, monkeypatch):
    from radiosity_addon import lightmap_apply as la
    from radiosity_addon import operators, plan
    row, grey = _scene(tmp_path)
    pristine, pristine_mods, pristine_tree = full_state(), modifiers(), user_tree()
    item = next(i for i in plan.bake_plan(bpy.context) if i.name == "Row")
    assert "3 geometry-node instances each get their own region" in item.reason, item.reason

    job = operators.prepare(bpy.context)
    output = operators.compute(job)
    notes = operators.finish(bpy.context, job, output)
    text = "\n".join(notes)
    print(text)
    assert "Row: 3 geometry-node instances of one mesh, laid out once; each instance its own region" in text
    assert "instance region: Row (its 3 geometry-node instances)" in text
    assert "no lightmap" not in text
    # The user's modifier and node tree as they were, ours at the end of the stack; meshes untouched.
    assert [m.name for m in row.modifiers] == ["Row", la.NODES_NAME]
    assert user_tree() == pristine_tree

    # Three instances, three tiles (scale z = 1 marks an instance), each at its own place.
    scale, offset, pos, uv, top = instance_values(row)
    assert np.allclose(pos[:, 0], X, atol=1e-6)
    assert np.all(scale[:, 2] == 1.0) and np.all(scale[:, :2] > 0)
    assert len({tuple(np.round(o[:2], 6)) for o in offset}) == 3
    # The tiles are the layout's: instance k's top in the atlas is where the bake put its texels.
    layout = output.lightmaps.unwrap
    inst = [k for k, o in enumerate(job.info.objects) if o.is_instance and o.instancer == "Row"]
    assert len(inst) == 3
    own = np.asarray(row[la.SCALE_KEY][:2]), np.asarray(row[la.OFFSET_KEY][:2])
    for k, oid in enumerate(sorted(inst, key=lambda o: job.info.objects[o].matrix_world[0][3])):
        exp = job.info.objects[oid]
        want, _ = la.loop_uvs(exp, layout, exp.n_loops)
        got = (uv * own[0] + own[1]) * scale[k, :2] + offset[k, :2]
        assert np.abs(got - want).max() < 1e-5, f"instance {k}"

    # What the shader shows: each top its own light, as the lightmap holds it at its region.
    img = row.radiosity.lightmap
    px = _pixels(img)[..., 0].astype(np.float64)
    H, W = px.shape
    centre = (uv[top].mean(axis=0) * own[0] + own[1]) * scale[:, :2] + offset[:, :2]
    expected = px[(centre[:, 1] * H).astype(int), (centre[:, 0] * W).astype(int)] * 0.6    # LIGHT x Base Color
    images_before = set(bpy.data.images.keys())
    shown = render_tops(grey, tmp_path)
    print("tops: rendered", np.round(shown, 4), "lightmap", np.round(expected, 4))
    assert np.all(np.abs(shown / expected - 1) < 0.05)
    assert abs(shown[0] / shown[2] - 1) < 0.05 and shown[1] > 1.1 * max(shown[0], shown[2])
    for node in grey.node_tree.nodes:           # the check's changes undone
        if node.bl_idname == "ShaderNodeOutputMaterial":
            node.target = 'EEVEE' if la.TAG in node.keys() else 'ALL'
            node.is_active_output = la.TAG not in node.keys()
    bpy.data.objects.remove(bpy.data.objects["Top"])
    bpy.data.cameras.remove(bpy.data.cameras["Top"])
    for name in set(bpy.data.images.keys()) - images_before:
        bpy.data.images.remove(bpy.data.images[name])
    first = full_state(), modifiers()

    # A re-bake failing while it writes into the .blend puts the previous bake back, modifier included.
    _raise_on_call(monkeypatch, la, "hook_material", "injected failure", 1, once=True)
    with pytest.raises(operators.BakeFailed):
        operators.finish(bpy.context, job, output)
    monkeypatch.undo()
    assert full_state() == first[0] and modifiers() == first[1]
    assert np.allclose(instance_values(row)[1], offset)
    # A re-bake replaces it (one modifier, its helper and group under their own names).
    operators.finish(bpy.context, job, output)
    assert modifiers() == first[1] and full_state() == first[0]
    # Clear removes all of it.
    bpy.ops.radiosity.clear()
    assert full_state() == pristine and modifiers() == pristine_mods and user_tree() == pristine_tree


def test_instances_of_an_object_also_in_the_scene_are_its_linked_duplicates(addon, tmp_path):
    # The node tree instances an object (Object Info, As Instance) that is also in the scene
    # itself, where it is baked with a lightmap of its own: its instances are its linked
    # duplicates (regions of one layout of its mesh), each reached from the object's own region
    # through its instance's tile; the panel and the report say so. (Objects that are only
    # instanced, collections and nesting: test_instance_cases.py.)
    from radiosity_addon import lightmap_apply as la
    from radiosity_addon import operators, plan
    row, grey = _scene(tmp_path)
    src = _object("Source", _mesh("Source", *_grid(-0.05, 0.05, -0.05, 0.05, 1, z=0.0), grey))
    src.location = (0.0, 0.8, 0.0)
    ng = row.modifiers["Row"].node_group
    info = ng.nodes.new("GeometryNodeObjectInfo")
    info.inputs["Object"].default_value = src
    info.inputs["As Instance"].default_value = True
    inst = next(nd for nd in ng.nodes if nd.bl_idname == "GeometryNodeInstanceOnPoints")
    ng.links.new(info.outputs["Geometry"], inst.inputs["Instance"])
    bpy.context.view_layer.update()
    pristine = full_state()
    item = next(i for i in plan.bake_plan(bpy.context) if i.name == "Row")
    assert "its 3 geometry-node instances each get their own region (Instancer attributes): Source" in item.reason, \
        item.reason
    notes, _ = operators.bake(bpy.context)
    text = "\n".join(notes)
    print(text)
    assert [m.name for m in row.modifiers] == ["Row", la.NODES_NAME]
    for k in range(3):
        assert f"Source (instance from 'Row #{k}'): a linked duplicate of 'Source' itself, its own region" in text
    assert "no lightmap" not in text, text
    # The object's region and the three instances' (its region through their tiles): four, apart.
    dg = bpy.context.evaluated_depsgraph_get()
    geometry = row.evaluated_get(dg).evaluated_geometry()
    points = geometry.instances_pointcloud()
    scale, offset = (np.empty((len(points.points), 3), np.float32) for _ in range(2))
    points.attributes[la.INST_SCALE_KEY].data.foreach_get("vector", scale.ravel())
    points.attributes[la.INST_OFFSET_KEY].data.foreach_get("vector", offset.ravel())
    s0, o0 = np.asarray(src[la.SCALE_KEY][:2]), np.asarray(src[la.OFFSET_KEY][:2])
    boxes = [(o0, o0 + s0)] + [(o0 * scale[k, :2] + offset[k, :2], (o0 + s0) * scale[k, :2] + offset[k, :2])
                               for k in range(3)]
    assert np.all(scale[:, 2] == 1.0)
    for a in range(4):
        for b in range(a + 1, 4):
            assert np.any(boxes[a][1] <= boxes[b][0] + 1e-9) or np.any(boxes[b][1] <= boxes[a][0] + 1e-9), (a, b)
    bpy.ops.radiosity.clear()
    assert full_state() == pristine and [m.name for m in row.modifiers] == ["Row"]
