"""The instance cases that had no lightmap region before (issue 15): geometry-node instances of
an object (Object Info -> Instance on Points) and of a collection (Collection Info, the collection
holding a nested collection instance), a collection instance nested inside an instanced
collection, and meshes without a material.

One mechanism serves every instance of an object: the instanced object's mesh is laid out once
(its ``Lightmap`` UV map), its region of its set's tile is an Object attribute (its custom
properties), and every *placement* (one top-level instance: an empty's collection instance, or
one instance on a node tree's instance domain) gets its own tile of the atlas through an
Instancer attribute: the empty's custom properties, or the instance-domain attributes that the
"Radiosity Lightmap Instances" modifier stores at the end of the instancer's stack. Probed in
bpy 5.0.1 and 4.5.15 (the same in both): the Instancer attribute of an object placed by a node
tree reads the top-level instance's attribute, also through a Collection Info and through a
collection instance inside it; of an object placed by nested collection instances it reads the
top-level empty's custom property only (so one object placed twice inside one instance cannot
have two regions: shadow only, with that reason).

Each scene puts three copies on a floor under a lamp, the last one under a slab (in shadow).
Checked for each: the panel's plan and the report name what each gets; every copy has its own
region, none overlapping another; the UVs the shader computes from the stored values are the
bake's own; the copy in shadow reads far less light than the lit ones; a failed re-bake puts the
first bake back; Clear restores the file as it was.
"""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from test_hard_cases_bpy import (_box, _grid, _image_props, _lamp, _material, _mesh, _object,  # noqa: E402
                                 _pixels, _raise_on_call, full_state)

X = (-0.5, 0.0, 0.5)          # the copies' x (y = 0); the last one under the slab


def _room(tmp_path):
    """Floor, lamp over the middle copy, and a slab over the last copy (x = 0.5)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    white = _material("White", (0.8,) * 3)
    _object("Floor", _mesh("Floor", *_grid(-1, 1, -1, 1, 4), white))
    _lamp((0.0, 0.0), 0.4, 1.2)
    slab = _object("Slab", _mesh("Slab", *_box((0.3, -0.2, 0.2), (0.7, 0.2, 0.22)), white))
    slab.radiosity.receives_light = False
    _image_props(tmp_path, texels_per_meter=40.0)


def _hidden_collection(name):
    """A collection in the scene but excluded from the view layer (where artists keep the sources
    of a scatter: they show only through the instances)."""
    coll = bpy.data.collections.new(name)
    bpy.context.scene.collection.children.link(coll)
    bpy.context.view_layer.layer_collection.children[name].exclude = True
    return coll


def _points_tree(name, instance_node, ids=False):
    """A node tree: the object's own mesh, plus ``instance_node(nodes)`` (a socket) instanced on
    points at x in X, y = 0, z = 0.0 (Instance on Points). ids : the points get an ``id``
    attribute (1000 - 7 x index; as Distribute Points on Faces gives them ids), which Blender then
    names the instances by (their persistent ids)."""
    ng = bpy.data.node_groups.new(name, 'GeometryNodeTree')
    ng.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    ng.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    n, lk = ng.nodes, ng.links
    gin, gout = n.new("NodeGroupInput"), n.new("NodeGroupOutput")
    line = n.new("GeometryNodeMeshLine")
    line.inputs["Count"].default_value = len(X)
    line.inputs["Start Location"].default_value = (X[0], 0.0, 0.0)
    line.inputs["Offset"].default_value = (X[1] - X[0], 0.0, 0.0)
    inst = n.new("GeometryNodeInstanceOnPoints")
    join = n.new("GeometryNodeJoinGeometry")
    points = line.outputs[0]
    if ids:
        index, times = n.new("GeometryNodeInputIndex"), n.new("ShaderNodeMath")
        times.operation, times.inputs[1].default_value = 'MULTIPLY_ADD', -7.0
        times.inputs[2].default_value = 1000.0
        store = n.new("GeometryNodeStoreNamedAttribute")
        store.data_type, store.domain = 'INT', 'POINT'
        store.inputs["Name"].default_value = "id"
        lk.new(index.outputs[0], times.inputs[0])
        lk.new(points, store.inputs["Geometry"])
        lk.new(times.outputs[0], store.inputs["Value"])
        points = store.outputs[0]
    lk.new(points, inst.inputs["Points"])
    lk.new(instance_node(n), inst.inputs["Instance"])
    lk.new(gin.outputs[0], join.inputs[0])
    lk.new(inst.outputs["Instances"], join.inputs[0])
    lk.new(join.outputs[0], gout.inputs[0])
    return ng


def _scatter_owner(name, ng):
    """The instancer: a small strip of floor (its own mesh) with the node tree ``ng``."""
    owner = _object(name, _mesh(name, *_grid(-0.8, 0.8, 0.6, 0.7, 1, z=0.001), bpy.data.materials["White"]))
    owner.modifiers.new(name, 'NODES').node_group = ng
    return owner


def _cube(name, coll, colour=0.6, size=0.1, z0=0.0):
    """A box of side ``size`` on z = z0 with its own grey material, linked to ``coll``."""
    h = size / 2
    ob = bpy.data.objects.new(name, _mesh(name, *_box((-h, -h, z0), (h, h, z0 + size)),
                                          _material(f"{name} Paint", (colour,) * 3)))
    coll.objects.link(ob)
    return ob


def scene_object_info(tmp_path, ids=False, visible=False):
    """Geometry Nodes: Object Info (As Instance) of 'Pebble' (in an excluded collection) -> Instance
    on Points, three copies (``ids``: points with an id attribute). ``visible`` : 'Pebble' is in the
    scene itself too, at (0, 0.5), and an empty 'Loose Pebble' instances its collection (the pebble
    at (-0.5, -0.5)): both instance kinds of an object that has a lightmap of its own."""
    _room(tmp_path)
    sources = _hidden_collection("Sources")
    pebble = _cube("Pebble", sources)
    if visible:
        bpy.context.scene.collection.objects.link(pebble)
        pebble.location = (0.0, 0.5, 0.0)
        loose = bpy.data.objects.new("Loose Pebble", None)
        loose.instance_type, loose.instance_collection = 'COLLECTION', sources
        loose.location = (-0.5, -1.0, 0.0)             # the instance: at (-0.5, -0.5)
        bpy.context.scene.collection.objects.link(loose)

    def info(n):
        node = n.new("GeometryNodeObjectInfo")
        node.inputs["Object"].default_value = pebble
        node.inputs["As Instance"].default_value = True
        return node.outputs["Geometry"]
    owner = _scatter_owner("Scatter", _points_tree("Scatter", info, ids))
    bpy.context.view_layer.update()
    return owner, ["Pebble"]


def scene_collection_info(tmp_path):
    """Geometry Nodes: Collection Info of 'Kit' (a crate, and an empty instancing the collection
    'Lid' with a lid on top: a collection that itself holds an instance) -> Instance on Points."""
    _room(tmp_path)
    kit = _hidden_collection("Kit")
    _cube("Crate", kit)
    lid_coll = bpy.data.collections.new("Lid")         # not in the scene: instanced only
    _cube("LidTop", lid_coll, colour=0.5, size=0.08, z0=0.1)
    holder = bpy.data.objects.new("LidHolder", None)
    holder.instance_type, holder.instance_collection = 'COLLECTION', lid_coll
    kit.objects.link(holder)

    def info(n):
        node = n.new("GeometryNodeCollectionInfo")
        node.inputs["Collection"].default_value = kit
        return node.outputs[0]
    owner = _scatter_owner("Stacks", _points_tree("Stacks", info))
    bpy.context.view_layer.update()
    return owner, ["Crate", "LidTop"]


def scene_nested_collection(tmp_path):
    """Empties 'Shelf 0..2' instance the collection 'Shelf' (a board, and an empty instancing the
    collection 'Props' with a box): the box is a collection instance nested in an instanced one."""
    _room(tmp_path)
    props = bpy.data.collections.new("Props")
    _cube("Box", props, z0=0.02)
    shelf = bpy.data.collections.new("Shelf")
    board = _cube("Board", shelf, colour=0.7, size=0.14)
    board.scale = (1.0, 1.0, 0.1)
    inner = bpy.data.objects.new("PropsHolder", None)
    inner.instance_type, inner.instance_collection = 'COLLECTION', props
    shelf.objects.link(inner)
    owners = []
    for k, x in enumerate(X):
        e = bpy.data.objects.new(f"Shelf {k}", None)
        e.instance_type, e.instance_collection = 'COLLECTION', shelf
        e.location = (x, 0.0, 0.0)
        bpy.context.scene.collection.objects.link(e)
        owners.append(e)
    bpy.context.view_layer.update()
    return owners, ["Board", "Box"]


# --- What the shader computes ----------------------------------------------------------------------

def _tile_values(job):
    """{(instancer name, top-level persistent id entry or None): (scale (2,), offset (2,), flag)}
    as the shader reads them: an empty's custom properties; a geometry-node instance's instance
    attributes (by the id its copies' persistent ids end with)."""
    from radiosity_addon import lightmap_apply as la
    out = {}
    dg = bpy.context.evaluated_depsgraph_get()
    for exp in job.info.objects:
        if not exp.is_instance:
            continue
        owner = bpy.data.objects[exp.instancer]
        if owner.type == 'EMPTY':
            if la.INST_SCALE_KEY in owner.keys():
                s, o = np.asarray(owner[la.INST_SCALE_KEY]), np.asarray(owner[la.INST_OFFSET_KEY])
                out[(owner.name, None)] = (s[:2], o[:2], s[2])
            continue
        geometry = owner.evaluated_get(dg).evaluated_geometry()     # kept: its points live as long
        points = geometry.instances_pointcloud()
        n = len(points.points)
        vals = []
        for key in (la.INST_SCALE_KEY, la.INST_OFFSET_KEY):
            attr = points.attributes.get(key)
            if attr is None:
                break
            v = np.empty(n * 3, np.float32)
            attr.data.foreach_get("vector", v)
            vals.append(v.reshape(n, 3).astype(np.float64))
        if len(vals) == 2:
            for pid, k in la.instance_index_map(points).items():
                out[(owner.name, pid)] = (vals[0][k, :2], vals[1][k, :2], vals[0][k, 2])
    return out


def shader_uvs(exp, ob, tiles):
    """(n_loops, 2): the atlas UV the hook computes for the exported copy ``exp`` of ``ob``: its
    mesh's Lightmap UV x its Object region, then (an instance) x its placement's tile."""
    from radiosity_addon import lightmap_apply as la
    mesh = ob.data
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    mesh.uv_layers[mesh.get(la.UV_TAG) or la.UV_NAME].uv.foreach_get("vector", uv)
    uv = uv.reshape(-1, 2).astype(np.float64)
    uv = uv * np.asarray(ob[la.SCALE_KEY])[:2] + np.asarray(ob[la.OFFSET_KEY])[:2]
    if not exp.is_instance:
        return uv                                   # the object itself, in the scene too
    owner = bpy.data.objects[exp.instancer]
    key = (owner.name, None if owner.type == 'EMPTY' else exp.persistent_id[-1])
    scale, offset, flag = tiles[key]
    assert flag == 1.0, f"{exp.name} from {key}: no tile"
    return uv * scale + offset


def _bilinear(img, uv):
    px = _pixels(img)[..., 0].astype(np.float64)
    H, W = px.shape
    x, y = np.clip(uv[:, 0] * W - 0.5, 0, W - 1), np.clip(uv[:, 1] * H - 0.5, 0, H - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), W - 2), np.minimum(np.floor(y).astype(int), H - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * px[y0, x0] + fx * (1 - fy) * px[y0, x0 + 1]
            + (1 - fx) * fy * px[y0 + 1, x0] + fx * fy * px[y0 + 1, x0 + 1])


def check_copies(job, output, members):
    """Every exported copy of each member: its own region (the shader's UVs are the bake's, no
    two copies' rectangles overlap, nor the member's own where it is in the scene itself too) and
    its own light (of the copies on the line y = 0, the one under the slab far darker). Returns
    {member: [top light per copy on the line, by x]}."""
    from radiosity_addon import lightmap_apply as la
    layout = output.lightmaps.unwrap
    tiles = _tile_values(job)
    tops = {}
    rects = {}
    for name in members:
        ob = bpy.data.objects[name]
        copies = sorted((o for o in job.info.objects if o.name == name),
                        key=lambda o: (o.matrix_world[1][3], o.matrix_world[0][3]))
        on_line = [o for o in copies if o.is_instance and abs(o.matrix_world[1][3]) < 1e-6]
        assert len(on_line) == len(X), f"{name}: {len(on_line)} copies exported on the line"
        top = [i for p in ob.data.polygons if p.normal.z > 0.9 for i in p.loop_indices]
        light = []
        for exp in copies:
            oid = job.info.objects.index(exp)
            where = f"{name} at ({exp.matrix_world[0][3]:.2f}, {exp.matrix_world[1][3]:.2f})"
            assert oid in layout.object_atlas, f"{where}: not in the layout"
            want, _ = la.loop_uvs(exp, layout, exp.n_loops)
            got = shader_uvs(exp, ob, tiles)
            assert np.abs(got - want).max() < 1e-5, where
            rows = slice(exp.tri_start, exp.tri_end)
            uv = layout.triangle_uv[rows][layout.triangle_atlas[rows] >= 0].reshape(-1, 2)
            rects.setdefault(layout.object_atlas[oid], []).append((where, uv.min(axis=0), uv.max(axis=0)))
            if exp in on_line:
                light.append(float(_bilinear(ob.radiosity.lightmap, got[top]).mean()))
        tops[name] = light
        print(name, "tops", np.round(light, 4))
        assert min(light[:2]) > 2.0 * light[2], f"{name}: the copy in shadow is not darker: {light}"
        assert abs(light[0] / light[1] - 1) > 0.02, f"{name}: two copies at different places read one light"
    for atlas, rs in rects.items():
        for i in range(len(rs)):
            for j in range(i + 1, len(rs)):
                (a, alo, ahi), (b, blo, bhi) = rs[i], rs[j]
                apart = np.any(ahi <= blo + 1e-9) or np.any(bhi <= alo + 1e-9)
                assert apart, f"image {atlas}: {a} and {b} overlap"
    return tops


def render_tops(mat, folder, z):
    """Cycles renders the hook of ``mat`` (its output made the Cycles one, for this check only;
    undone after) from just above height ``z``, orthographic, looking down: the red channel at x
    in X, y = 0. What the shader shows there."""
    from radiosity_addon import lightmap_apply as la
    outputs = [n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial"]
    before = [(n.target, n.is_active_output) for n in outputs]
    for node in outputs:
        node.target = 'CYCLES' if la.TAG in node.keys() else 'EEVEE'
        if la.TAG in node.keys():
            node.is_active_output = True
    scene = bpy.context.scene
    cam_data = bpy.data.cameras.new("Top")
    cam_data.type, cam_data.ortho_scale, cam_data.clip_start = 'ORTHO', 1.5, 0.001
    cam = bpy.data.objects.new("Top", cam_data)
    cam.location = (0.0, 0.0, z + 0.01)             # below the slab: the tops seen from just above
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.engine = 'CYCLES'
    scene.cycles.samples, scene.cycles.filter_width, scene.cycles.device = 4, 0.01, 'CPU'
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 150, 10, 100
    scene.render.image_settings.file_format = 'OPEN_EXR'
    scene.render.filepath = str(folder / "tops.exr")
    images = set(bpy.data.images.keys())
    try:
        bpy.ops.render.render(write_still=True)
        img = bpy.data.images.load(scene.render.filepath)
        px = _pixels(img)
        return np.array([px[5, int(round((x + 0.75) / 1.5 * 150)), 0] for x in X])
    finally:
        for node, (target, active) in zip(outputs, before):
            node.target = target
            if active:
                node.is_active_output = True
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(cam_data)
        for name in set(bpy.data.images.keys()) - images:
            bpy.data.images.remove(bpy.data.images[name])


def check_render(job, member, z, folder, base):
    """What Cycles shows of the hook of ``member``'s material at its copies' top centres matches
    the lightmap there (x its Base Color ``base``): the shader reads each copy's own region."""
    ob = bpy.data.objects[member]
    tiles = _tile_values(job)
    copies = sorted((o for o in job.info.objects if o.is_instance and o.name == member
                     and abs(o.matrix_world[1][3]) < 1e-6), key=lambda o: o.matrix_world[0][3])
    centre = [i for p in ob.data.polygons if p.normal.z > 0.9 for i in p.loop_indices]
    expected = []
    for exp in copies:
        uv = shader_uvs(exp, ob, tiles)[centre].mean(axis=0, keepdims=True)
        expected.append(float(_bilinear(ob.radiosity.lightmap, uv)[0]) * base)
    shown = render_tops(ob.material_slots[0].material, folder, z)
    print(member, "rendered", np.round(shown, 4), "lightmap", np.round(expected, 4))
    assert np.all(np.abs(shown - np.asarray(expected)) < 0.05 * max(expected) + 1e-3), (shown, expected)
    assert min(shown[:2]) > 2.0 * shown[2]


def plan_of(name):
    from radiosity_addon import plan
    return next(i for i in plan.bake_plan(bpy.context) if i.name == name)


def bake_twice_and_clear(job, output, monkeypatch, pristine):
    """A re-bake failing in the write-back leaves the first bake; Clear restores ``pristine``."""
    from radiosity_addon import lightmap_apply as la
    from radiosity_addon import operators
    first = full_state(), [(ob.name, [m.name for m in ob.modifiers]) for ob in bpy.data.objects]
    _raise_on_call(monkeypatch, la, "hook_material", "injected failure", 1, once=True)
    with pytest.raises(operators.BakeFailed):
        operators.finish(bpy.context, job, output)
    monkeypatch.undo()
    assert full_state() == first[0]
    assert [(ob.name, [m.name for m in ob.modifiers]) for ob in bpy.data.objects] == first[1]
    operators.finish(bpy.context, job, output)
    assert full_state() == first[0]
    bpy.ops.radiosity.clear()
    assert full_state() == pristine


def _bake():
    from radiosity_addon import operators
    job = operators.prepare(bpy.context)
    output = operators.compute(job)
    notes = operators.finish(bpy.context, job, output)
    text = "\n".join(notes)
    print(text)
    return job, output, text


@pytest.mark.parametrize("case", ["object_info", "object_info_ids", "object_info_visible", "collection_info"])
def test_geometry_node_instances_of_objects_get_their_own_regions(addon, tmp_path, monkeypatch, case):
    from radiosity_addon import lightmap_apply as la
    if case == "collection_info":
        owner, members = scene_collection_info(tmp_path)
    else:
        owner, members = scene_object_info(tmp_path, ids=case == "object_info_ids",
                                           visible=case == "object_info_visible")
    pristine = full_state()
    item = plan_of(owner.name)
    assert "its 3 geometry-node instances each get their own region" in item.reason, item.reason
    for m in members:
        assert m in item.reason, item.reason
    if case == "object_info_visible":
        assert plan_of("Pebble").kind == "LIGHTMAP"
        loose = plan_of("Loose Pebble")
        assert loose.kind == "INSTANCE_REGION" and "Pebble each get their own region" in loose.reason, loose.reason
    if case == "object_info_ids":        # Blender names these instances by their ids
        dg = bpy.context.evaluated_depsgraph_get()
        assert sorted([p for p in i.persistent_id if p != 2 ** 31 - 1][-1] for i in dg.object_instances
                      if i.is_instance and i.object.name == "Pebble") == [986, 993, 1000]
    job, output, text = _bake()
    assert f"{owner.name}: 3 of its 3 geometry-node instances (of {', '.join(sorted(members))}) each get their " \
           f"own region" in text
    assert "no lightmap" not in text, text
    if case == "object_info_visible":
        assert "Pebble (instance from 'Loose Pebble'): a linked duplicate of 'Pebble' itself, its own region" in text
        assert "Pebble (instance from 'Scatter #2'): a linked duplicate of 'Pebble' itself, its own region" in text
    assert [m.name for m in owner.modifiers] == [owner.name, la.NODES_NAME]
    for m in members:
        assert bpy.data.objects[m].data.uv_layers.keys() == ["Lightmap"]
        assert f"{m} ({owner.name}, 3 instances)" in text          # the summary: instance region
        assert f"shadow only: {m}" not in text
    check_copies(job, output, members)
    # The members' materials read their region (Object) and their instance's tile (Instancer).
    for m in members:
        mat = bpy.data.objects[m].material_slots[0].material
        attrs = {(n.attribute_type, n.attribute_name) for n in mat.node_tree.nodes
                 if n.bl_idname == "ShaderNodeAttribute"}
        assert ('INSTANCER', la.INST_SCALE_KEY) in attrs and ('OBJECT', la.SCALE_KEY) in attrs
    # Cycles, through the hook: each copy shows its own light.
    top, z, base = ("LidTop", 0.18, 0.5) if case == "collection_info" else ("Pebble", 0.1, 0.6)
    state = full_state()
    check_render(job, top, z, tmp_path, base)
    assert full_state() == state
    # A whole new bake of the baked file (its export sees the first bake's modifier): the same.
    job, output, text = _bake()
    assert f"{owner.name}: 3 of its 3 geometry-node instances" in text and "no lightmap" not in text
    check_copies(job, output, members)
    bake_twice_and_clear(job, output, monkeypatch, pristine)


def test_nested_collection_instances_get_their_own_regions(addon, tmp_path, monkeypatch):
    owners, members = scene_nested_collection(tmp_path)
    pristine = full_state()
    item = plan_of("Shelf 0")
    assert item.kind == "INSTANCE_REGION" and "Board, Box each get their own region" in item.reason, item.reason
    job, output, text = _bake()
    assert "no lightmap" not in text, text
    assert "Box (instance from 'Shelf 2')" in text
    check_copies(job, output, members)
    state = full_state()
    check_render(job, "Box", 0.12, tmp_path, 0.6)      # the top-level empty's tile, through the nesting
    assert full_state() == state
    bake_twice_and_clear(job, output, monkeypatch, pristine)


def test_an_object_placed_twice_in_one_instance_is_shadow_only_and_says_why(addon, tmp_path):
    # The collection 'Shelf' holds two instancers of 'Props': every instance of 'Shelf' places the
    # box twice, and the shader reads one value per top-level instance (the empty's custom
    # property): those boxes stay shadow-only; the board still gets its regions.
    owners, members = scene_nested_collection(tmp_path)
    second = bpy.data.objects.new("PropsHolder 2", None)
    second.instance_type, second.instance_collection = 'COLLECTION', bpy.data.collections["Props"]
    second.location = (0.0, 0.2, 0.0)
    bpy.data.collections["Shelf"].objects.link(second)
    bpy.context.view_layer.update()
    item = plan_of("Shelf 0")
    assert "Board each get their own region" in item.reason, item.reason
    assert "Box: shadow only (placed 2 times by each instance" in item.reason, item.reason
    job, output, text = _bake()
    assert "'Box' is placed 2 times by each instance of 'Shelf' (nested instances)" in text, text
    assert "Board (instance from 'Shelf 2')" in text
    board = bpy.data.objects["Board"]
    assert board.radiosity.lightmap is not None


def test_meshes_without_a_material_get_the_bakes_own_material(addon, tmp_path, monkeypatch):
    # Three boxes without a material: 'Bare' (no slots), 'Bare Twin' (a linked duplicate of it, in
    # the shadow of the slab) and 'Empty Slot' (one empty slot). Each gets its lightmap through the
    # bake's own grey Diffuse material (what Cycles renders without one), tagged so Clear removes it.
    from radiosity_addon import lightmap_apply as la
    _room(tmp_path)
    verts, faces = _box((-0.05, -0.05, 0.0), (0.05, 0.05, 0.1))
    bare = bpy.data.meshes.new("Bare")
    bare.from_pydata(verts, [], faces)
    slot = bpy.data.meshes.new("Empty Slot")
    slot.from_pydata(verts, [], faces)
    slot.materials.append(None)
    obs = [_object("Bare", bare), _object("Bare Twin", bare), _object("Empty Slot", slot)]
    for ob, x in zip(obs, (X[0], X[2], X[1])):
        ob.location = (x, 0.0, 0.0)
    bpy.context.view_layer.update()
    pristine = full_state()
    for ob in obs:
        item = plan_of(ob.name)
        assert item.kind in ("LIGHTMAP", "SHARED_REGION") and "no material: the bake gives it one" in item.reason, \
            item.reason
    job, output, text = _bake()
    for ob in obs:
        mat = ob.material_slots[0].material
        assert mat is not None and la.TAG in mat.keys() and mat.name == f"Radiosity Lightmap Default {ob.data.name}"
        assert ob.radiosity.lightmap is not None
    assert "Bare: no material: the bake gave its mesh the material 'Radiosity Lightmap Default Bare'" in text
    assert len(bare.materials) == 1 and len(slot.materials) == 1
    # Cycles sees a grey Diffuse of 0.8 (as without a material); EEVEE the hook.
    mat = bare.materials[0]
    cycles_out = next(n for n in mat.node_tree.nodes
                      if n.bl_idname == "ShaderNodeOutputMaterial" and la.TAG not in n.keys())
    bsdf = cycles_out.inputs["Surface"].links[0].from_node
    assert bsdf.bl_idname == "ShaderNodeBsdfDiffuse" and np.allclose(bsdf.inputs["Color"].default_value[:3], 0.8)
    assert any(n.bl_idname == "ShaderNodeTexImage" and la.TAG in n.keys() for n in mat.node_tree.nodes)
    # Each its own light: the twin in the slab's shadow far darker than 'Bare' in the open.
    from test_hard_cases_bpy import lightmap_at_loops
    top = [i for p in bare.polygons if p.normal.z > 0.9 for i in p.loop_indices]
    lit = []
    for ob in obs[:2]:
        uv = np.empty(len(bare.loops) * 2, np.float32)
        bare.uv_layers["Lightmap"].uv.foreach_get("vector", uv)
        uv = uv.reshape(-1, 2) * np.asarray(ob[la.SCALE_KEY])[:2] + np.asarray(ob[la.OFFSET_KEY])[:2]
        lit.append(float(_bilinear(ob.radiosity.lightmap, uv[top]).mean()))
    print("bare tops", lit)
    assert lit[0] > 2.0 * lit[1]
    assert lightmap_at_loops(obs[2])[top].mean() > 0.01
    bake_twice_and_clear(job, output, monkeypatch, pristine)
    assert "Radiosity Lightmap Default Bare" not in bpy.data.materials


def test_geometry_node_instances_of_a_mesh_without_a_material_get_the_bakes_own(addon, tmp_path, monkeypatch):
    # The node tree of test_node_instances.py without its Set Material: the cubes it instances
    # have no material. The bake's instance modifier gives them its own grey Diffuse (a Set
    # Material node after its stores), whose hook shows each instance its own region; Clear
    # removes the modifier and the material.
    from radiosity_addon import lightmap_apply as la
    from test_node_instances import X as ROW_X
    from test_node_instances import _scene, instance_values
    row, grey = _scene(tmp_path)
    ng = row.modifiers["Row"].node_group
    cube = next(nd for nd in ng.nodes if nd.bl_idname == "GeometryNodeMeshCube")
    inst = next(nd for nd in ng.nodes if nd.bl_idname == "GeometryNodeInstanceOnPoints")
    ng.links.new(cube.outputs["Mesh"], inst.inputs["Instance"])
    ng.nodes.remove(next(nd for nd in ng.nodes if nd.bl_idname == "GeometryNodeSetMaterial"))
    bpy.context.view_layer.update()
    pristine = full_state()
    item = plan_of("Row")
    assert "its 3 geometry-node instances each get their own region (Instancer attributes) (the mesh they " \
           "instance has no material: the bake's instance modifier gives it its own grey one" in item.reason, \
        item.reason
    job, output, text = _bake()
    assert "Row: the mesh its 3 geometry-node instances instance has no material: the bake's instance modifier " \
           "gives it 'Radiosity Lightmap Default Row Instances'" in text, text
    assert "Row: 3 geometry-node instances of one mesh, laid out once" in text
    mat = bpy.data.materials["Radiosity Lightmap Default Row Instances"]
    assert la.TAG in mat.keys() and any(la.TAG in n.keys() for n in mat.node_tree.nodes)
    dg = bpy.context.evaluated_depsgraph_get()
    geometry = row.evaluated_get(dg).evaluated_geometry()
    ref = list(geometry.instance_references())[0]
    assert [m.name for m in ref.mesh.materials if m is not None] == [mat.name]
    scale, offset, pos, uv, top = instance_values(row)
    assert np.allclose(pos[:, 0], ROW_X, atol=1e-6) and len({tuple(np.round(o[:2], 6)) for o in offset}) == 3
    own = np.asarray(row[la.SCALE_KEY][:2]), np.asarray(row[la.OFFSET_KEY][:2])
    # (The image the hook of the bake's material shows: the instances' own, as nothing else uses it.)
    image = next(n.image for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeTexImage")
    lights = [float(_bilinear(image, (uv[top] * own[0] + own[1]) * scale[k, :2] + offset[k, :2]).mean())
              for k in range(3)]
    print("instance tops", np.round(lights, 4))
    assert lights[1] > 1.1 * max(lights[0], lights[2])      # the middle one under the lamp
    assert abs(lights[0] / lights[2] - 1) < 0.05            # the outer two alike
    bake_twice_and_clear(job, output, monkeypatch, pristine)
    assert "Radiosity Lightmap Default Row Instances" not in bpy.data.materials
    assert [m.name for m in row.modifiers] == ["Row"]
