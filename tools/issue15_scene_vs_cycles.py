"""Issue 15's "Done when": a furnished room with linked-duplicate chairs, a collection-instanced
shelf (its books a collection instance nested in it), three geometry-nodes scatterings (boxes the
tree makes on a tray; Object Info instances of a pebble on a rug; Collection Info instances of a
crate kit, whose lid is a nested collection instance, on a mat), a bevelled and a subdivided box
and a stool without a material, baked by the add-on (Image Textures, Light) and compared per
object (and per instance) with Cycles' bake of a single-user, applied copy.

The copy: the file as baked, with every instance that got a region made a real object with the
UVs its instance shows (the tray's boxes: the mesh's UVs through the tray's region and the
instance's tile; instances of objects, from empties or node trees, nested or not: a single-user
copy of the object's mesh where the export placed it, its UVs through its object's region and its
placement's tile), the modifiers applied (the bake's own lightmap-UV modifier with them, so each
applied mesh carries the UVs the viewport shows), the chairs' meshes made single-user and each
chair's Lightmap UVs moved into its own region (scale and offset from its custom properties), and
each compared object given its own copy of its materials (without the lightmap hook; the stool
keeps the grey Diffuse the bake gave it). Cycles then bakes Diffuse Direct + Indirect (no Color:
the add-on's Light) of every compared object into an image of its atlas's size on that UV map, so
the texels line up one to one. Figures per object: mean (ours / Cycles - 1) and the project's
texel error (bench/metrics.py: RMSE over the texels both cover / Cycles' mean), with Cycles' own
noise (two seeds at half the samples each) beside it; and both again over the texels wholly
visible (``core.lightmap.Lightmap.valid`` 1: none of their subsamples inside geometry), since at a
box's foot ours shows the visible part's light and Cycles' bake averages the covered part in as
black.

    .venv/bin/python tools/issue15_scene_vs_cycles.py [--samples 1024] [--quality MEDIUM]
                                                       [--solver AUTO|TWO_LEVEL|HIERARCHICAL]
                                                       [--texels-per-meter 16] [--out DIR]
                                                       [--cycles-cache FILE.npz] [--save-texels]

Runs in either venv (bpy 5.0.1 or 4.5.15). Prints one line per object and a summary; writes
``issue15_figures.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import bpy  # noqa: E402


# --- The scene ---------------------------------------------------------------------------------

def _material(name, colour, emission=None):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*colour, 1.0)
    bsdf.inputs["Roughness"].default_value = 1.0
    bsdf.inputs["Specular IOR Level"].default_value = 0.0
    if emission is not None:
        bsdf.inputs["Emission Color"].default_value = (*emission, 1.0)
        bsdf.inputs["Emission Strength"].default_value = 1.0
    return mat


def _mesh(name, parts, mat):
    """A mesh of boxes and quads: parts = [(verts, faces)]."""
    verts, faces = [], []
    for v, f in parts:
        base = len(verts)
        verts += [tuple(map(float, p)) for p in v]
        faces += [[base + i for i in face] for face in f]
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts, [], faces)
    me.update()
    me.materials.append(mat)
    return me


def _box(lo, hi, bottom=True):
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
         (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    f = [(4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    if bottom:
        f.append((0, 3, 2, 1))
    return v, f


def _quad(corners):
    return [tuple(c) for c in corners], [(0, 1, 2, 3)]


def _object(name, mesh, collection=None, location=(0, 0, 0), rotation=0.0):
    ob = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(ob)
    ob.location = location
    ob.rotation_euler = (0.0, 0.0, rotation)
    return ob


def _scatter(ob, density, size, seed=3, material=None, source=None):
    """A Geometry Nodes modifier on ``ob``: its mesh plus ``size`` m cubes (of ``material``)
    scattered over it, as instances; or, with ``source`` (an object or a collection), instances of
    it (Object Info, As Instance / Collection Info -> Instance on Points, random rotation about z)."""
    ng = bpy.data.node_groups.new("Scatter", 'GeometryNodeTree')
    ng.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    ng.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    n, lk = ng.nodes, ng.links
    gin, gout = n.new("NodeGroupInput"), n.new("NodeGroupOutput")
    dist = n.new("GeometryNodeDistributePointsOnFaces")
    dist.distribute_method = 'POISSON'
    dist.inputs["Distance Min"].default_value = 1.6 * size
    dist.inputs["Density Max"].default_value = density
    dist.inputs["Seed"].default_value = seed
    cube = n.new("GeometryNodeMeshCube")
    cube.inputs["Size"].default_value = (size, size, size)
    shift = n.new("GeometryNodeTransform")
    shift.inputs["Translation"].default_value = (0.0, 0.0, size / 2)
    inst = n.new("GeometryNodeInstanceOnPoints")
    join = n.new("GeometryNodeJoinGeometry")
    lk.new(gin.outputs[0], dist.inputs["Mesh"])
    lk.new(dist.outputs["Points"], inst.inputs["Points"])
    lk.new(cube.outputs["Mesh"], shift.inputs["Geometry"])
    if source is not None:
        if isinstance(source, bpy.types.Collection):
            info = n.new("GeometryNodeCollectionInfo")
            info.inputs["Collection"].default_value = source
        else:
            info = n.new("GeometryNodeObjectInfo")
            info.inputs["Object"].default_value = source
            info.inputs["As Instance"].default_value = True
        turn = n.new("FunctionNodeRandomValue")
        turn.data_type = 'FLOAT'
        turn.inputs["Max"].default_value = 6.283
        turn.inputs["Seed"].default_value = seed
        euler = n.new("ShaderNodeCombineXYZ")
        lk.new(turn.outputs[1], euler.inputs["Z"])
        lk.new(euler.outputs[0], inst.inputs["Rotation"])
        lk.new(info.outputs[-1] if isinstance(source, bpy.types.Collection) else info.outputs["Geometry"],
               inst.inputs["Instance"])
    elif material is not None:
        setm = n.new("GeometryNodeSetMaterial")
        setm.inputs["Material"].default_value = material
        lk.new(shift.outputs["Geometry"], setm.inputs["Geometry"])
        lk.new(setm.outputs["Geometry"], inst.inputs["Instance"])
    else:
        lk.new(shift.outputs["Geometry"], inst.inputs["Instance"])
    lk.new(gin.outputs[0], join.inputs[0])
    lk.new(inst.outputs["Instances"], join.inputs[0])
    lk.new(join.outputs[0], gout.inputs[0])
    ob.modifiers.new("Scatter", 'NODES').node_group = ng


def build_office(scatter=True):
    """The test room (5 x 4 x 2.6 m, a 1.2 x 0.6 m ceiling light). Returns {role: [object names]}.
    scatter : the tray on the table scatters 8 cm boxes with geometry nodes (instances)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    world = bpy.data.worlds.new("Black")
    scene.world = world
    white, floor_m, wood, grey = (_material("Wall", (0.8,) * 3), _material("Floor", (0.5, 0.45, 0.4)),
                                  _material("Wood", (0.55, 0.4, 0.25)), _material("Grey", (0.6,) * 3))
    X, Y, Z = 5.0, 4.0, 2.6
    roles = {"plain": [], "duplicates": [], "modified": [], "instances": [], "scattered": [], "no material": []}
    for name, corners, mat in (
            ("Floor", [(0, 0, 0), (X, 0, 0), (X, Y, 0), (0, Y, 0)], floor_m),
            ("Ceiling", [(0, 0, Z), (0, Y, Z), (X, Y, Z), (X, 0, Z)], white),
            ("WallSouth", [(0, 0, 0), (0, 0, Z), (X, 0, Z), (X, 0, 0)], white),
            ("WallNorth", [(0, Y, 0), (X, Y, 0), (X, Y, Z), (0, Y, Z)], white),
            ("WallWest", [(0, 0, 0), (0, Y, 0), (0, Y, Z), (0, 0, Z)], white),
            ("WallEast", [(X, 0, 0), (X, 0, Z), (X, Y, Z), (X, Y, 0)], white)):
        _object(name, _mesh(name, [_quad(corners)], mat))
        roles["plain"].append(name)
    _object("Light", _mesh("Light", [_quad([(2.0, 1.7, Z - 0.05), (2.0, 2.3, Z - 0.05), (3.2, 2.3, Z - 0.05),
                                             (3.2, 1.7, Z - 0.05)])], _material("Glow", (0, 0, 0), (12.0,) * 3)))
    _object("Table", _mesh("Table", [_box((1.8, 1.6, 0.0), (3.0, 2.3, 0.72))], wood))
    roles["plain"].append("Table")
    # Linked duplicates: four chairs, one mesh (seat and back), one material.
    chair = _mesh("Chair", [_box((-0.22, -0.22, 0.0), (0.22, 0.22, 0.45)),
                            _box((-0.22, 0.17, 0.45), (0.22, 0.22, 0.9), bottom=False)], grey)
    for name, loc, rot in (("ChairA", (2.1, 1.2, 0), np.pi), ("ChairB", (2.7, 1.2, 0), np.pi),
                           ("ChairC", (2.1, 2.75, 0), 0.0), ("ChairD", (4.2, 3.2, 0), 0.6)):
        _object(name, chair, location=loc, rotation=rot)
        roles["duplicates"].append(name)
    # A collection-instanced shelf of props, twice along the west wall; its books a collection
    # instance nested in it.
    props = bpy.data.collections.new("ShelfProps")
    books = bpy.data.collections.new("ShelfBooks")
    _object("Board", _mesh("Board", [_box((0.0, 0.0, 0.0), (0.3, 0.9, 1.2))], wood), props)
    _object("Books", _mesh("Books", [_box((0.05, 0.1, 1.2), (0.25, 0.4, 1.45))], grey), books)
    holder = bpy.data.objects.new("BooksHolder", None)
    holder.instance_type, holder.instance_collection = 'COLLECTION', books
    props.objects.link(holder)
    for name, y in (("ShelfA", 0.5), ("ShelfB", 2.4)):
        empty = bpy.data.objects.new(name, None)
        empty.instance_type, empty.instance_collection = 'COLLECTION', props
        empty.location = (0.02, y, 0.0)
        scene.collection.objects.link(empty)
        roles["instances"].append(name)
    # A geometry-nodes scattering of boxes on a tray on the table.
    tray = _object("Tray", _mesh("Tray", [_quad([(2.0, 1.8, 0.721), (2.8, 1.8, 0.721), (2.8, 2.2, 0.721),
                                                  (2.0, 2.2, 0.721)])], grey))
    if scatter:
        _scatter(tray, density=60.0, size=0.08, material=grey)
    roles["scattered"].append("Tray")
    if scatter:
        # Geometry-node instances of an object (Object Info) and of a collection holding a nested
        # instance (Collection Info), on two rugs; their sources in a collection excluded from the
        # view layer (they show through the instances only).
        sources = bpy.data.collections.new("ScatterSources")
        scene.collection.children.link(sources)
        bpy.context.view_layer.layer_collection.children["ScatterSources"].exclude = True
        _object("Pebble", _mesh("Pebble", [_box((-0.06, -0.06, 0.0), (0.06, 0.06, 0.12))], grey), sources)
        kit = bpy.data.collections.new("CrateKit")
        sources.children.link(kit)
        _object("Crate", _mesh("Crate", [_box((-0.1, -0.1, 0.0), (0.1, 0.1, 0.2))], wood), kit)
        lids = bpy.data.collections.new("CrateLids")
        _object("Lid", _mesh("Lid", [_box((-0.07, -0.07, 0.2), (0.07, 0.07, 0.24))], grey), lids)
        lid = bpy.data.objects.new("LidHolder", None)
        lid.instance_type, lid.instance_collection = 'COLLECTION', lids
        kit.objects.link(lid)
        rug = _object("Rug", _mesh("Rug", [_quad([(0.6, 1.5, 0.002), (1.5, 1.5, 0.002), (1.5, 2.3, 0.002),
                                                  (0.6, 2.3, 0.002)])], floor_m))
        _scatter(rug, density=12.0, size=0.15, seed=5, source=bpy.data.objects["Pebble"])
        mat = _object("Mat", _mesh("Mat", [_quad([(0.8, 2.6, 0.002), (1.7, 2.6, 0.002), (1.7, 3.6, 0.002),
                                                  (0.8, 3.6, 0.002)])], floor_m))
        _scatter(mat, density=8.0, size=0.25, seed=7, source=kit)
        roles["scattered"] += ["Rug", "Mat"]
    # A stool without a material (the bake gives it its own grey one).
    stool = bpy.data.meshes.new("Stool")
    v, f = _box((3.2, 3.3, 0.0), (3.6, 3.7, 0.45))
    stool.from_pydata(v, [], f)
    _object("Stool", stool)
    roles["no material"].append("Stool")
    # Modified objects: a bevelled and a subdivided box.
    bev = _object("Bevelled", _mesh("Bevelled", [_box((3.8, 0.6, 0.0), (4.4, 1.2, 0.6))], grey))
    m = bev.modifiers.new("Bevel", 'BEVEL')
    m.width, m.segments = 0.05, 3
    sub = _object("Subdivided", _mesh("Subdivided", [_box((3.9, 1.8, 0.0), (4.5, 2.4, 0.6))], grey))
    m = sub.modifiers.new("Bevel", 'BEVEL')
    m.width = 0.08
    sub.modifiers.new("Subdivision", 'SUBSURF').levels = 2
    roles["modified"] += ["Bevelled", "Subdivided"]
    bpy.context.view_layer.update()
    return roles


# --- The reference: a single-user, applied copy baked by Cycles ---------------------------------------

def realise_node_instances(compared):
    """Each geometry-node instance that got a region becomes a real object '<instancer> #<index>'
    (its mesh: the instanced mesh with the atlas UVs that instance shows, (UV x the instancer's
    scale + offset) x the instance's tile), and the instancers lose their Geometry Nodes (the
    user's and the bake's), so they are plain objects. compared : names, updated in place for the
    keys '<instancer> #<index>'."""
    from mathutils import Matrix
    from radiosity_addon import lightmap_apply as la
    for owner in [ob for ob in bpy.context.view_layer.objects
                  if any(m.name == la.NODES_NAME for m in ob.modifiers)]:
        dg = bpy.context.evaluated_depsgraph_get()
        geometry = owner.evaluated_get(dg).evaluated_geometry()
        points = geometry.instances_pointcloud()
        refs = geometry.instance_references()        # kept: the mesh lives as long as they do
        ref = refs[0].mesh
        n = len(points.points)
        values = {}
        for key in (la.INST_SCALE_KEY, la.INST_OFFSET_KEY):
            v = np.empty(n * 3, np.float32)
            points.attributes[key].data.foreach_get("vector", v)
            values[key] = v.reshape(n, 3)[:, :2].astype(np.float64)
        m = np.empty(n * 16, np.float32)
        points.attributes["instance_transform"].data.foreach_get("value", m)
        transforms = m.reshape(n, 4, 4).transpose(0, 2, 1)
        uv = np.empty(len(ref.loops) * 2, np.float32)
        ref.attributes[la.UV_NAME].data.foreach_get("vector", uv)
        uv = uv.reshape(-1, 2) * np.asarray(owner[la.SCALE_KEY][:2]) + np.asarray(owner[la.OFFSET_KEY][:2])
        co = np.empty(len(ref.vertices) * 3, np.float32)
        ref.vertices.foreach_get("co", co)
        faces = [list(p.vertices) for p in ref.polygons]
        slot_of = np.array([p.material_index for p in ref.polygons], np.int32)
        mats = [mat for mat in ref.materials]
        M = np.asarray(owner.matrix_world)
        # Let go of the evaluated geometry before the scene changes (a later re-evaluation frees it).
        del ref, refs, points, geometry
        for k in range(n):
            key = f"{owner.name} #{k}"
            if key not in compared:
                continue
            me = bpy.data.meshes.new(key)
            me.from_pydata([tuple(map(float, c)) for c in co.reshape(-1, 3)], [], faces)
            for mat in mats:
                me.materials.append(mat)
            me.polygons.foreach_set("material_index", slot_of)
            me.uv_layers.new(name="Lightmap", do_init=False)
            atlas = uv * values[la.INST_SCALE_KEY][k] + values[la.INST_OFFSET_KEY][k]
            me.attributes["Lightmap"].data.foreach_set("vector", atlas.astype(np.float32).ravel())
            ob = bpy.data.objects.new(key, me)
            bpy.context.scene.collection.objects.link(ob)
            ob.matrix_world = Matrix([list(map(float, r)) for r in (M @ transforms[k])])
            compared[compared.index(key)] = ob.name
        for mod in [m for m in owner.modifiers if m.type == 'NODES']:
            owner.modifiers.remove(mod)
    bpy.context.view_layer.update()


def placement_of(info):
    """{object id: (instancer name, top-level instance index or None)} of the exported instances of
    objects that got a region: the empty, or the node tree's instance, whose tile they show."""
    from radiosity_addon import lightmap_apply as la
    sets = la.instance_sets(info)
    out = {oid: sets.placements[k][i] for k in sets.collection_sets() for i, row in enumerate(sets.sets[k])
           for oid in row if oid >= 0}
    out.update({oid: key for oid, (_real, key) in (sets.on_real or {}).items()})   # an object in the scene too
    return out


def realise_object_instances(compared, info):
    """Each instance of an object that got a region (collection instances, nested ones, geometry-node
    instances of objects and collections) becomes a real object named by its key
    '<object> (<instancer>)' or '<object> (<instancer> #<instance index>)': a single-user copy of
    its object's mesh placed where the export placed it, with the UVs the hook shows for that
    instance ((UV x the object's region) x its placement's tile: the empty's custom properties, or
    the instancer's instance attributes). Then the instancers stop instancing (the empties'
    instance type, the Geometry Nodes of objects that instance objects). compared : names, updated
    in place."""
    from mathutils import Matrix
    from radiosity_addon import lightmap_apply as la
    dg = bpy.context.evaluated_depsgraph_get()
    tiles, node_owners, empties = {}, set(), set()
    made = []
    for oid, (name, index) in placement_of(info).items():
        exp, owner = info.objects[oid], bpy.data.objects[name]
        key = f"{exp.name} ({owner.name})" if index is None else f"{exp.name} ({owner.name} #{index})"
        if key not in compared:
            continue
        if (owner.name, index) not in tiles:
            if index is None:
                empties.add(owner.name)
                tiles[(owner.name, None)] = (np.asarray(owner[la.INST_SCALE_KEY][:2]),
                                             np.asarray(owner[la.INST_OFFSET_KEY][:2]))
            else:
                node_owners.add(owner.name)
                geometry = owner.evaluated_get(dg).evaluated_geometry()
                points = geometry.instances_pointcloud()
                n = len(points.points)
                v = {}
                for name in (la.INST_SCALE_KEY, la.INST_OFFSET_KEY):
                    buf = np.empty(n * 3, np.float32)
                    points.attributes[name].data.foreach_get("vector", buf)
                    v[name] = buf.reshape(n, 3)[:, :2].astype(np.float64)
                for k in range(n):
                    tiles[(owner.name, k)] = (v[la.INST_SCALE_KEY][k], v[la.INST_OFFSET_KEY][k])
                del points, geometry
        src = bpy.data.objects[exp.name]
        layer = src.data.get(la.UV_TAG) or "Lightmap"
        uv = np.empty(len(src.data.loops) * 2, np.float32)
        src.data.uv_layers[layer].uv.foreach_get("vector", uv)
        scale, offset = tiles[(owner.name, index)]
        uv = (uv.reshape(-1, 2) * np.asarray(src[la.SCALE_KEY][:2]) + np.asarray(src[la.OFFSET_KEY][:2])) \
            * scale + offset
        made.append((key, src.data, layer, uv, np.asarray(exp.matrix_world, np.float64)))
    for key, mesh, layer, uv, M in made:
        me = mesh.copy()
        me.attributes[layer].data.foreach_set("vector", uv.astype(np.float32).ravel())
        ob = bpy.data.objects.new(key, me)
        bpy.context.scene.collection.objects.link(ob)
        ob.matrix_world = Matrix([list(map(float, r)) for r in M])
        compared[compared.index(key)] = ob.name
    for name in empties:
        bpy.data.objects[name].instance_type = 'NONE'
    for name in node_owners:
        owner = bpy.data.objects[name]
        for mod in [m for m in owner.modifiers if m.type == 'NODES']:
            owner.modifiers.remove(mod)
    bpy.context.view_layer.update()


def realise_copy(compared, info):
    """Turn the baked file into the reference scene (see the module docstring).

    compared : names of the objects to compare (updated in place: an instance's key
    ``'<member> (<instancer>)'`` or ``'<member> (<instancer> #<index>)'`` gets the name of its
    realised copy). info : the bake's ExportInfo (where each instance was placed)."""
    from radiosity_addon import lightmap_apply
    view_layer = bpy.context.view_layer
    realise_object_instances(compared, info)
    realise_node_instances(compared)

    def select(names):
        for ob in view_layer.objects:
            ob.select_set(ob.name in names)
        view_layer.objects.active = bpy.data.objects[names[0]] if names else None

    modified = [ob.name for ob in view_layer.objects if ob.type == 'MESH' and len(ob.modifiers)]
    if modified:
        select(modified)
        bpy.ops.object.convert(target='MESH')
    # Linked duplicates: single-user meshes, each with its region's UVs (written through the
    # attribute: uv_layers[...].uv.foreach_set on a copied mesh writes into the buffer the copy
    # still shares with the original, in bpy 4.5.15 and 5.0.1).
    shared = [ob for ob in view_layer.objects if ob.type == 'MESH' and lightmap_apply.SCALE_KEY in ob.keys()]
    if shared:
        seen = set()
        for ob in shared:
            if ob.data.name_full in seen:
                ob.data = ob.data.copy()
            seen.add(ob.data.name_full)
        for ob in shared:
            layer = ob.data.uv_layers[ob.data.get(lightmap_apply.UV_TAG) or "Lightmap"]
            uv = np.empty(len(ob.data.loops) * 2, np.float32)
            layer.uv.foreach_get("vector", uv)
            uv = uv.reshape(-1, 2) * np.asarray(ob[lightmap_apply.SCALE_KEY][:2]) \
                + np.asarray(ob[lightmap_apply.OFFSET_KEY][:2])
            ob.data.attributes[layer.name].data.foreach_set("vector", uv.astype(np.float32).ravel())
    # Every compared object its own materials, without the hook; a UV map named Lightmap.
    for name in compared:
        ob = bpy.data.objects[name]
        for slot in ob.material_slots:
            if slot.material is None:
                continue
            mat = slot.material.copy()
            lightmap_apply.remove_material_hook(mat)
            if lightmap_apply.TAG in mat.keys():      # the bake's own (a mesh without a material): the user's now
                del mat[lightmap_apply.TAG]
            slot.link = 'OBJECT'
            slot.material = mat
        layer = ob.data.uv_layers.get(ob.data.get(lightmap_apply.UV_TAG) or "Lightmap")
        if layer is None:
            layer = ob.data.uv_layers.get("Lightmap Radiosity")
        layer.name = "Lightmap"
    bpy.context.view_layer.update()


def _object_texels(result, info, oid):
    """(its Lightmap, (H, W) bool): object ``oid``'s image in a lightmap result and the texels of
    its charts whose centres lie on its triangles."""
    layout = result.unwrap
    img = result.lightmaps[layout.object_atlas[oid]]
    exp = info.objects[oid]
    charts = np.unique(layout.triangle_chart[exp.tri_start:exp.tri_end])
    return img, np.isin(img.chart, charts[charts >= 0]) & img.centre_inside


def _object_mean(result, info, oid):
    """Mean of object ``oid``'s covered texels (centres on its triangles) in a lightmap result."""
    from core import lightmap as lm
    img, on = _object_texels(result, info, oid)
    return float(img.image[on & (img.kind == lm.KIND_COVERED)].mean())


def _compared_texels(result, info, oid, refs, name):
    """(mask (H, W), ours (n, 3), Cycles (n, 3), wholly visible (n,) bool): the texels of object
    ``oid`` in a lightmap result that it covers or touches and that Cycles' two bakes ``refs`` of
    object ``name`` cover, their values (Cycles: the mean of the two), and which of them have
    none of their subsamples inside geometry (``Lightmap.valid`` 1)."""
    from core import lightmap as lm
    img, on = _object_texels(result, info, oid)
    mask = on & np.isin(img.kind, (lm.KIND_COVERED, lm.KIND_TOUCHED)) & refs[0].masks[name] & refs[1].masks[name]
    ours = img.image[mask].astype(np.float64)
    theirs = (0.5 * (refs[0].images[name] + refs[1].images[name]))[mask].astype(np.float64)
    # (At a box's foot a texel is not wholly visible: ours shows its visible part's light, Cycles'
    # bake averages the covered part in as black.)
    seen = (img.valid[mask] >= 1.0) if img.valid is not None else np.ones(len(ours), bool)
    return mask, ours, theirs, seen


def _scores(ours, theirs, seen):
    """Texels, mean ours / Cycles and texel error (bench/metrics.py), over all compared texels and
    over the wholly visible ones (``visible_``)."""
    from bench.metrics import relative_rmse
    return dict(texels=len(ours), mean_ratio=float(ours.mean() / theirs.mean()),
                texel_error=relative_rmse(ours, theirs), visible_texels=int(seen.sum()),
                visible_mean_ratio=float(ours[seen].mean() / theirs[seen].mean()),
                visible_texel_error=relative_rmse(ours[seen], theirs[seen]))


def _bake_copy(operators, in_copy):
    """The add-on's bake of the realised copy (the open file): ({object name in the copy: mean
    texel}, {name: object id in that bake}, its LightmapResult)."""
    job = operators.prepare(bpy.context)
    output = operators.compute(job)
    operators.finish(bpy.context, job, output)
    wanted = set(in_copy.values())
    means, oids = {}, {}
    for oid, exp in enumerate(job.info.objects):
        if exp.name in wanted and not exp.is_instance and oid in output.lightmaps.unwrap.object_atlas:
            means[exp.name] = _object_mean(output.lightmaps, job.info, oid)
            oids[exp.name] = oid
    return means, oids, output.lightmaps, job.info


def _cycles_of_copy(oids, result, half, cache):
    """Cycles' two bakes (``_bake_cycles``) of the copy's objects ``oids`` on the UV map the
    add-on's bake of the copy laid out, at its atlases' sizes: texel for texel what that bake
    wrote. Its material hooks are taken out first (the Cycles bake sees the plain materials)."""
    from radiosity_addon import lightmap_apply
    layout = result.unwrap
    sizes = {n: (layout.atlases[layout.object_atlas[o]].width, layout.atlases[layout.object_atlas[o]].height)
             for n, o in oids.items()}
    by_uv = {}
    for name in oids:
        ob = bpy.data.objects[name]
        for slot in ob.material_slots:
            lightmap_apply.remove_material_hook(slot.material)
        by_uv.setdefault(ob.data.get(lightmap_apply.UV_TAG) or "Lightmap", []).append(name)
    return _bake_cycles(by_uv, sizes, half, cache)[0]


def _bake_cycles(by_uv, sizes, half, cache):
    """([BakeResult, BakeResult], seconds baked): Cycles' bakes of the objects ``by_uv`` {UV map:
    object names} at ``sizes`` {name: (W, H)}, seeds 1 and 2 at ``half`` samples each, read from
    ``cache`` when it holds them (0 s), else baked and written there."""
    refs = _cached_cycles(cache, sizes, half)
    if refs:
        return refs, 0.0
    from bench.cycles_bake import BakeResult, bake_diffuse
    seconds = 0.0
    for seed in (1, 2):
        res = BakeResult()
        for uv_map, names in by_uv.items():
            part = bake_diffuse(objects=names, uv_map=uv_map, resolution={n: sizes[n] for n in names}, samples=half,
                                seed=seed, max_bounces=64, diffuse_bounces=64)
            res.images.update(part.images)
            res.masks.update(part.masks)
            seconds += part.seconds
        refs.append(res)
    if cache:
        _save_cycles(cache, refs, sizes, half)
    return refs, seconds


def _cached_cycles(path, sizes, half):
    """Cycles' two bakes from ``path`` (see ``_save_cycles``) as [BakeResult, BakeResult], or []
    when there is no such file or it holds other objects, sizes or samples."""
    if not path or not os.path.exists(path):
        return []
    from bench.cycles_bake import BakeResult
    data = np.load(path, allow_pickle=False)
    record = json.loads(str(data["record"]))
    if record != dict(sizes={k: list(v) for k, v in sizes.items()}, half=half):
        print(f"Cycles cache {path}: other objects, sizes or samples; baking again")
        return []
    refs = []
    for seed in (0, 1):
        res = BakeResult()
        for i, name in enumerate(sizes):
            res.images[name] = data[f"image_{seed}_{i}"]
            res.masks[name] = data[f"mask_{seed}_{i}"]
        refs.append(res)
    print(f"Cycles: read from {path}")
    return refs


def _save_cycles(path, refs, sizes, half):
    """Write Cycles' two bakes (images and masks per object, in ``sizes``' order) to ``path``."""
    arrays = dict(record=json.dumps(dict(sizes={k: list(v) for k, v in sizes.items()}, half=half)))
    for seed, res in enumerate(refs):
        for i, name in enumerate(sizes):
            arrays[f"image_{seed}_{i}"] = res.images[name]
            arrays[f"mask_{seed}_{i}"] = res.masks[name]
    np.savez_compressed(path, **arrays)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=1024, help="Cycles samples per texel (two seeds at half each)")
    ap.add_argument("--quality", default="MEDIUM")
    ap.add_argument("--solver", default="AUTO", choices=["AUTO", "TWO_LEVEL", "HIERARCHICAL"])
    ap.add_argument("--texels-per-meter", type=float, default=16.0)
    ap.add_argument("--out", default=None, help="folder for the .blend files, lightmaps and figures")
    ap.add_argument("--skip-cycles", action="store_true", help="only compare with the add-on's own bake of the copy")
    ap.add_argument("--plain-texels", action="store_true",
                    help="also bake Cycles on the add-on's bake of the copy, for each object's texel error as a "
                         "plain object")
    ap.add_argument("--cycles-cache", default=None,
                    help="an .npz of Cycles' bakes: read when it holds these objects at these sizes and samples, "
                         "else written after baking (the scene and its layout do not depend on the solver)")
    ap.add_argument("--save-texels", action="store_true",
                    help="write texels.npz into --out: per compared object its texels' ours and Cycles' values "
                         "and their (row, column) in the atlas")
    ap.add_argument("--no-scatter", action="store_true",
                    help="leave out the geometry-nodes scatterings (with them, each box on the tray is compared "
                         "as 'Tray #<instance index>', each pebble and crate as '<object> (<rug> #<instance "
                         "index>)': in the copy a real object with the UVs its instance shows)")
    args = ap.parse_args(argv)
    out = args.out or tempfile.mkdtemp(prefix="issue15-")
    os.makedirs(out, exist_ok=True)

    import radiosity_addon
    radiosity_addon.register()
    from radiosity_addon import operators

    roles = build_office(scatter=not args.no_scatter)
    blend = os.path.join(out, "office.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    props = bpy.context.scene.radiosity
    props.target, props.bake_type, props.quality = 'IMAGE_TEXTURES', 'LIGHT', args.quality
    props.solver = args.solver
    props.texels_per_meter = args.texels_per_meter
    t0 = time.perf_counter()
    job = operators.prepare(bpy.context)
    output = operators.compute(job)
    notes = operators.finish(bpy.context, job, output)
    ours_seconds = time.perf_counter() - t0
    bpy.ops.wm.save_mainfile()
    stages = dict(output.solution.stats.seconds)
    stages.update({f"lightmap {k}": v for k, v in output.lightmaps.stats.get("seconds", {}).items()})
    print(f"radiosity bake: {ours_seconds:.1f} s, {output.solution.stats.n_elements} elements; "
          + ", ".join(f"{k} {v:.1f} s" for k, v in stages.items()))
    for line in notes:
        print("  " + line)

    result = output.lightmaps
    layout = result.unwrap
    info = job.info
    compared = {}
    from radiosity_addon import lightmap_apply
    by_nodes = lightmap_apply.node_instance_oids(info)
    placed = placement_of(info)
    for oid, exp in enumerate(info.objects):
        emissive = job.scene.emission[exp.tri_start:exp.tri_end].max() > 0
        if oid in layout.object_atlas and not exp.is_light and not emissive:
            if oid in by_nodes:       # a geometry-node instance: '<instancer> #<instance index>'
                gn = by_nodes[oid]
                compared[f"{gn.instancer} #{gn.index[gn.oids.index(oid)]}"] = oid
            else:
                index = placed.get(oid, (None, None))[1]
                if index is not None:
                    compared[f"{exp.name} ({exp.instancer} #{index})"] = oid
                else:
                    compared[f"{exp.name} ({exp.instancer})" if exp.is_instance else exp.name] = oid
    keys = list(compared)
    names_in_copy = list(keys)
    realise_copy(names_in_copy, info)
    in_copy = dict(zip(keys, names_in_copy))
    bpy.ops.wm.save_as_mainfile(filepath=os.path.join(out, "office_reference.blend"))
    sizes = {in_copy[name]: (layout.atlases[layout.object_atlas[oid]].width,
                             layout.atlases[layout.object_atlas[oid]].height) for name, oid in compared.items()}
    half = max(1, args.samples // 2)
    refs, cycles_seconds = ([], 0.0) if args.skip_cycles else _bake_cycles({"Lightmap": list(sizes)}, sizes, half,
                                                                            args.cycles_cache)
    print(f"Cycles: {cycles_seconds:.1f} s for {2 * half} samples per texel")
    # The add-on's own bake of the copy (every object plain there), after Cycles' (it re-lays out the
    # copy's UVs): isolates the regions, tiles and carried UVs from the solver's own error.
    plain, copy_oids, copy_result, copy_info = _bake_copy(operators, in_copy)
    # Cycles again, on the copy's own bake: each object's texel error as a plain, single-user,
    # applied object (the fair yardstick for the same object baked as a duplicate or instance).
    plain_refs = [] if args.skip_cycles or not args.plain_texels else _cycles_of_copy(
        copy_oids, copy_result, half, args.cycles_cache and args.cycles_cache.replace(".npz", "_copy.npz"))

    figures = {}
    kind_of = {}
    for role, names in roles.items():
        for n in names:
            kind_of[n] = role
    for key in keys:
        if key.endswith(")"):
            kind_of[key] = "node objects" if " #" in key else "instances"
        elif " #" in key:
            kind_of[key] = "node instances"
    texels = {}
    for name, oid in compared.items():
        copy = in_copy[name]
        a = layout.object_atlas[oid]
        own = _object_mean(result, info, oid)
        figures.setdefault(name, {}).update(role=kind_of.get(name, "plain"),
                                            ours_vs_plain_copy=own / plain[copy] if plain.get(copy) else float("nan"))
        if args.skip_cycles:
            continue
        mask, ours, theirs, seen = _compared_texels(result, info, oid, refs, copy)
        noise = float(np.sqrt(np.mean(((refs[0].images[copy] - refs[1].images[copy])[mask] / 2.0) ** 2))
                      / theirs.mean())
        if args.save_texels:
            rows, cols = np.nonzero(mask)
            texels[name] = dict(ours=ours, cycles=theirs, rc=np.stack([rows, cols], 1), atlas=a)
        figures[name].update(cycles_noise=noise, **_scores(ours, theirs, seen))
        if plain_refs and copy in copy_oids:
            plain_scores = _scores(*_compared_texels(copy_result, copy_info, copy_oids[copy], plain_refs, copy)[1:])
            figures[name].update({f"plain_copy_{k}": v for k, v in plain_scores.items()})
    if texels:
        np.savez_compressed(os.path.join(out, "texels.npz"), **{
            f"{i}_{part}": np.asarray(t[part]) for i, t in enumerate(texels.values()) for part in t},
            names=np.array(list(texels)))
    print(f"{'object':20s} {'role':10s} {'vs plain copy':>13s} {'texels':>6s} {'mean':>7s} {'texel err':>9s} "
          f"{'Cycles noise':>12s} | wholly visible texels: {'texels':>6s} {'mean':>7s} {'texel err':>9s}")
    for name, f in figures.items():
        line = f"{name:20s} {f['role']:10s} {100 * (f['ours_vs_plain_copy'] - 1):+12.1f}%"
        if "mean_ratio" in f:
            line += (f" {f['texels']:6d} {100 * (f['mean_ratio'] - 1):+6.1f}% {100 * f['texel_error']:8.1f}% "
                     f"{100 * f['cycles_noise']:11.1f}% | {'':22s} {f['visible_texels']:6d} "
                     f"{100 * (f['visible_mean_ratio'] - 1):+6.1f}% {100 * f['visible_texel_error']:8.1f}%")
        if "plain_copy_texel_error" in f:
            line += (f" | as a plain copy: mean {100 * (f['plain_copy_mean_ratio'] - 1):+5.1f}%, "
                     f"{100 * f['plain_copy_texel_error']:5.1f}% "
                     f"({100 * f['plain_copy_visible_texel_error']:4.1f}% wholly visible), "
                     f"x{f['texel_error'] / f['plain_copy_texel_error']:.2f}")
        print(line)
    if args.skip_cycles:
        special = [abs(f["ours_vs_plain_copy"] - 1) for f in figures.values()
                   if f["role"] not in ("plain", "scattered")]
        print(json.dumps(dict(special_worst_vs_plain_copy=max(special)), indent=1))
        with open(os.path.join(out, "issue15_figures.json"), "w") as fh:
            json.dump(dict(objects=figures), fh, indent=1)
        return 0
    plain_errors = [f["texel_error"] for f in figures.values() if f["role"] == "plain"]
    special = {n: f for n, f in figures.items() if f["role"] != "plain"}
    visible_median = float(np.median([f["visible_texel_error"] for f in figures.values() if f["role"] == "plain"]))
    summary = dict(plain_median_texel_error=float(np.median(plain_errors)),
                   special_worst_mean=max(abs(f["mean_ratio"] - 1) for f in special.values()),
                   special_worst_texel_error_vs_plain=max(f["texel_error"] for f in special.values())
                   / float(np.median(plain_errors)),
                   visible_plain_median_texel_error=visible_median,
                   visible_special_worst_mean=max(abs(f["visible_mean_ratio"] - 1) for f in special.values()),
                   visible_special_worst_texel_error_vs_plain=max(f["visible_texel_error"] for f in special.values())
                   / visible_median,
                   special_worst_texel_error_vs_own_plain_copy=max(
                       (f["texel_error"] / f["plain_copy_texel_error"] for f in special.values()
                        if "plain_copy_texel_error" in f), default=float("nan")),
                   special_worst_vs_plain_copy=max(abs(f["ours_vs_plain_copy"] - 1) for n, f in special.items()
                                                   if f["role"] != "scattered"),
                   ours_seconds=ours_seconds, cycles_seconds=cycles_seconds, samples=2 * half,
                   quality=args.quality, solver=args.solver, texels_per_meter=args.texels_per_meter,
                   bpy=bpy.app.version_string)
    print(json.dumps(summary, indent=1))
    with open(os.path.join(out, "issue15_figures.json"), "w") as fh:
        json.dump(dict(objects=figures, summary=summary), fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
