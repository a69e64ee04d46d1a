"""Lightmaps back into Blender (the Image Textures target), and their removal.

A bake of lightmaps is four steps, split so the slow one needs no bpy:

1. ``lightmap_settings(context, info, props)`` (main thread): the ``core.lightmap.LightmapSettings``
   from ``scene.radiosity`` and each object's overrides, the atlas groups (objects that share a
   material share an image, since one Image Texture node serves all its users) and, when the
   user asked to reuse an existing ``Lightmap`` UV map, its UVs.
2. ``bake_texels(solution, settings, info, progress, cancel)`` (pure core, may run on a worker
   thread): unwrap, rasterise, leak tests, light per texel, dilation, seams.
3. ``stage_files(result, folder, info)``: one half-float EXR per image with OpenImageIO, all
   written under temporary names first and moved into place together (``StagedFiles.commit``),
   keeping the previous files until the write-back succeeded: a failure or a cancel at any point
   leaves the previous set of files as it was, and no temporary file behind.
4. ``apply_lightmaps(...)`` (main thread) runs whatever of 1-3 was not done yet, then replaces what
   the last bake wrote: the UV map ``Lightmap`` (through ``ExportInfo.loop_indices``; the user's
   UV maps are never touched), one float image per atlas loaded back from its EXR (Blender's own
   EXR save would store sRGB-encoded values: FACTS.md), ``object.radiosity.lightmap``, and the
   material hook. If that fails, what it added is removed and the previous files and the previous
   bake's UVs, images and hooks are put back.

Lightmaps go to mesh objects, and to the instances whose mesh the bake can give UVs: linked
duplicates, the objects that collection instances and geometry-node instances place (Object Info
/ Collection Info, nested collection instances too) and the geometry-node instances of one mesh a
node tree makes each get their own region of one layout of the shared mesh (``core.regions``;
Object and Instancer attributes in the hook: ``instance_sets``), and objects whose modifiers
change the topology get their UVs through a Geometry Nodes modifier at the end of the stack. A
mesh without a material gets the bake's own grey one (``default_material``). Other instances
(particles, an object placed twice by one top-level instance, instanced objects that are also in
the scene itself), linked data, curves and text cast shadows and reflect light in the bake like
everything else, but get no lightmap; the report names each of them and says why and what to do.

The material hook adds nodes only: UV Map -> Image Texture (Linear, Extend) [-> x Base Color for
``LIGHT``] -> Emission -> a Material Output whose target is EEVEE. Blender prefers an output with
the exact target over an 'All' output, so EEVEE and the Material Preview show the baked light while
Cycles still renders the user's material, whose nodes and links stay as they were. Everything a
bake added carries the custom property ``radiosity_lightmap`` and ``clear_lightmaps`` removes
exactly that. A re-bake is all or nothing: the previous bake's UV maps, hooks, pointers and images
are recorded before it writes and put back if it fails (``_PreviousLightmaps``).
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass

import numpy as np

import bpy

from . import get_core

TAG = "radiosity_lightmap"          # custom property on every node, image and UV map a bake added
UV_NAME = "Lightmap"
UV_TAG = "radiosity_lightmap_uv"    # mesh custom property: the name of the UV map a bake created
PREV_ACTIVE_NODE = "radiosity_prev_active_node"
NODE_PREFIX = "Radiosity Lightmap"
SCALE_KEY = "radiosity_lightmap_scale"    # object property (su, sv, 1): its region's size in the atlas
OFFSET_KEY = "radiosity_lightmap_offset"  # object property (ou, ov, 0): its region's corner in the atlas
INST_SCALE_KEY = "radiosity_lightmap_instance_scale"    # instancer property (su, sv, 1): its tile's size
INST_OFFSET_KEY = "radiosity_lightmap_instance_offset"  # instancer property (ou, ov, 0): its tile's corner
REGION_KEYS = (SCALE_KEY, OFFSET_KEY, INST_SCALE_KEY, INST_OFFSET_KEY)
OWNER_BLEND = "radiosity:blend"     # EXR header: the .blend that wrote the file, relative to the file's folder
OWNER_SCENE = "radiosity:scene"     # EXR header: the scene of that .blend


class LightmapError(Exception):
    """Something the user can fix; the message says what and how."""


def _error(message):
    """The operator's BakeError when available (it reports and cancels), else LightmapError."""
    try:
        from .operators import BakeError
        return BakeError(message)
    except ImportError:  # pragma: no cover - operators is always there in the add-on
        return LightmapError(message)


def _lightmap_core():
    core = get_core()
    return core, __import__(core.__name__ + ".lightmap", fromlist=["lightmap"])


def ensure_oiio():
    """Make ``import OpenImageIO`` work: Blender's bundled module (inside Blender it is on sys.path;
    in the bpy module it sits in bpy/<version>/python/lib/python3.x/site-packages), else PyPI's."""
    try:
        import OpenImageIO  # noqa: F401
        return
    except ImportError:
        pass
    version = "%d.%d" % bpy.app.version[:2]
    base = os.path.dirname(bpy.__file__)
    py = "python%d.%d" % sys.version_info[:2]
    for cand in (os.path.join(base, version, "python", "lib", py, "site-packages"),
                 os.path.join(base, version, "python", "lib", "site-packages")):
        if os.path.isdir(os.path.join(cand, "OpenImageIO")) and cand not in sys.path:
            sys.path.append(cand)
    try:
        import OpenImageIO  # noqa: F401
    except ImportError:
        raise _error("OpenImageIO is not available: Blender ships it; outside Blender install the "
                     "'openimageio' package") from None


# --- Settings (main thread) ---------------------------------------------------------------------

def _baked_objects(info, scene):
    """[(object id, bpy object)] of the exported objects that can take a lightmap: their own mesh,
    or (``ExportedObject.modified``) the end of their modifier stack."""
    out = []
    instances = instance_sets(info).eligible
    for oid, exp in enumerate(info.objects):
        if getattr(exp, "is_light", False) or not (exp.writable or getattr(exp, "modified", False)
                                                   or oid in instances):
            continue
        ob = bpy.data.objects.get(exp.name)
        if ob is None or ob.type != 'MESH':
            continue
        rows = slice(exp.tri_start, exp.tri_end)
        if not (scene.receives_light[rows] & scene.valid[rows]).any():
            continue
        out.append((oid, ob))
    return out


@dataclass
class InstanceSets:
    """Collection instances that get lightmap regions (``core.regions`` instance sets).

    sets : [[[object id or -1 per member] per placement] per set of instanced objects], then one set
    per geometry-nodes instancer of a mesh its tree makes (``nodes``): [[object id] per instance].
    instancers / members : the names in the same order (a placement: its instancer's name, or
    '<instancer> #<instance index>' for a geometry-node instance; for a ``nodes`` set the member is
    the instancer). eligible : the object ids in them. why_not : {object id: reason} for instances
    that get none. nodes : [NodeInstances or None] per set (None: instanced objects).
    placements : per set, per row, (instancer name, top-level instance index, or None for an
    empty's collection instance): where the shader's per-instance value of that row lives.
    node_counts : {instancer name: instances on its instance domain} for the geometry-nodes
    instancers of objects and collections (their tiles are stored there). on_real : {object id:
    (the id of the object it instances, (instancer name, index or None))} for instances of an
    object that is in the scene itself too, each placed alone: linked duplicates of it
    (``duplicate_groups``), their tiles mapping its region onto theirs."""

    sets: list
    instancers: list
    members: list
    eligible: set
    why_not: dict
    nodes: list = None
    placements: list = None
    node_counts: dict = None
    on_real: dict = None

    def collection_sets(self):
        """The indices of the sets of instanced objects (not ``nodes`` sets)."""
        return [k for k, n in enumerate(self.nodes or [None] * len(self.sets)) if n is None]


@dataclass
class NodeInstances:
    """The geometry-node instances of one instancer that get lightmap regions.

    instancer : the object whose Geometry Nodes make them. oids : (n,) exported object ids, and
    index : (n,) the top-level instance index of each in the instancer's evaluated geometry (its
    instance domain has ``n_instances``). n_loops : face corners of the one mesh they all
    instance. materials : names of the materials that mesh shows. attributes : the names of that
    mesh's attributes (a lightmap UV map never takes one of them). needs_material : the mesh has
    no material: the bake's instance modifier gives it its own (``default_node_material``)."""

    instancer: str
    oids: list
    index: list
    n_instances: int
    n_loops: int
    materials: list
    attributes: list
    needs_material: bool = False


def _node_instances(info, candidates, why_not):
    """``NodeInstances`` per instancer of geometry-node instances: {instancer name: NodeInstances},
    reasons into ``why_not``. ``candidates`` : {instancer name: [object ids]}.

    An instancer's instances get regions when it is a local object with a Geometry Nodes
    modifier, every top-level instance of its evaluated geometry instances one and the same
    mesh geometry (not an object or a collection, and no nested instances; the bake stores the
    lightmap UVs on that geometry and the regions on the instance domain), and every exported
    instance is one of them (matched by its transform)."""
    out = {}
    if not candidates:
        return out
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for name, oids in candidates.items():
        owner = bpy.data.objects.get(name)

        def refuse(reason, oids=oids):
            for o in oids:
                why_not[o] = reason
        if owner is None or owner.library is not None or not any(m.type == 'NODES' for m in owner.modifiers):
            refuse("not made by a local object's Geometry Nodes")
            continue
        geometry = owner.evaluated_get(depsgraph).evaluated_geometry()
        points = geometry.instances_pointcloud()
        refs = list(geometry.instance_references())
        if points is None or len(points.points) == 0 or len(refs) != 1:
            refuse("its instances are of several different geometries" if refs else "no instances found")
            continue
        ref = refs[0]
        if isinstance(ref, bpy.types.ID) or getattr(ref, "mesh", None) is None:
            refuse("its instances are of an object or collection, not of geometry made by the node tree "
                   "(use a collection instance, or realise them)")
            continue
        nested = ref.instances_pointcloud()
        if nested is not None and len(nested.points) > 0:
            refuse("nested instances")
            continue
        n = len(points.points)
        m = np.empty(n * 16, np.float32)
        points.attributes["instance_transform"].data.foreach_get("value", m)
        world = np.asarray(owner.matrix_world, np.float64) @ m.reshape(n, 4, 4).transpose(0, 2, 1)
        index, ok = [], True
        for o in oids:
            diff = np.abs(world - np.asarray(info.objects[o].matrix_world, np.float64)).reshape(n, -1).max(axis=1)
            k = int(np.argmin(diff))
            ok &= bool(diff[k] <= 1e-5 * (1.0 + np.abs(world[k]).max())) and k not in index
            index.append(k)
        loops = {int(info.objects[o].n_loops) for o in oids}
        first = np.asarray(info.objects[oids[0]].loop_indices)
        same = all(np.array_equal(np.asarray(info.objects[o].loop_indices), first) for o in oids)
        if not ok or len(loops) != 1 or not same:
            refuse("its exported instances do not match its evaluated instances one to one")
            continue
        # Attributes an earlier bake's instance modifier stored are ours to replace.
        ours = {node.inputs["Name"].default_value for mod in _carry_modifiers(owner) if owner.type == 'MESH'
                for node in mod.node_group.nodes if node.bl_idname == "GeometryNodeStoreNamedAttribute"}
        # The materials the mesh itself has (Set Material): without one Cycles and EEVEE show the
        # default surface, not the owner's material.
        # (A mesh without any gets the bake's own: ``default_node_material``.)
        mats = list(dict.fromkeys(mat.name for mat in ref.mesh.materials
                                  if mat is not None and TAG not in mat.keys()))
        out[name] = NodeInstances(name, list(oids), index, n, loops.pop(), mats,
                                  [a.name for a in ref.mesh.attributes if a.name not in ours], not mats)
    return out


MAX_NESTING = 8     # Blender's MAX_DUPLI_RECUR: instancing deeper than this shows nothing


def collection_leaves(coll, depth=0):
    """{object name: how many times one instance of ``coll`` places it}: its objects and, through
    the collection instancers among them (nested instances), theirs. Objects whose own Geometry
    Nodes or particles make instances inside it are counted as themselves only (what they make is
    not known without evaluating them)."""
    out = {}
    if coll is None or depth >= MAX_NESTING:
        return out
    for ob in coll.all_objects:
        if ob.instance_type == 'COLLECTION' and ob.instance_collection is not None:
            for name, n in collection_leaves(ob.instance_collection, depth + 1).items():
                out[name] = out.get(name, 0) + n
        elif ob.type in ('MESH', 'CURVE', 'SURFACE', 'FONT', 'META'):
            out[ob.name] = out.get(ob.name, 0) + 1
    return out


def reference_leaves(ref, depth=0):
    """What one geometry-node instance of ``ref`` (an item of ``GeometrySet.instance_references()``:
    an Object, a Collection, or a GeometrySet) places: ({object name: count}, problem). ``problem``
    is '' or, in words, why its copies cannot have regions: geometry the node tree makes itself
    (a mesh, curves, points) beside the instanced objects, or nesting deeper than Blender shows."""
    if depth >= MAX_NESTING:
        return {}, "instances nested deeper than Blender shows"
    if isinstance(ref, bpy.types.Collection):
        return collection_leaves(ref, depth + 1), ""
    if isinstance(ref, bpy.types.Object):
        if ref.instance_type == 'COLLECTION' and ref.instance_collection is not None:
            return collection_leaves(ref.instance_collection, depth + 1), ""
        return {ref.name: 1}, ""
    for kind in ("mesh", "curves", "pointcloud"):
        if getattr(ref, kind, None) is not None:
            return {}, "geometry its node tree makes itself beside instanced objects"
    points = ref.instances_pointcloud()
    if points is None or len(points.points) == 0:
        return {}, ""
    refs = list(ref.instance_references())
    index = _reference_index(points)
    out = {}
    for j in index:
        leaves, problem = reference_leaves(refs[j], depth + 1)
        if problem:
            return {}, problem
        for name, n in leaves.items():
            out[name] = out.get(name, 0) + n
    return out, ""


def _reference_index(points):
    """(n,) int: which of its geometry's ``instance_references()`` each instance of ``points``
    (``GeometrySet.instances_pointcloud()``) places."""
    n = len(points.points)
    attr = points.attributes.get(".reference_index")
    if attr is None:
        return np.zeros(n, np.int64)
    out = np.empty(n, np.int32)
    attr.data.foreach_get("value", out)
    return out.astype(np.int64)


def instance_index_map(points):
    """{top-level entry of a persistent id: instance index} of the instances ``points``
    (``GeometrySet.instances_pointcloud()``): Blender names an instance by its ``id`` attribute
    where it has one (Distribute Points on Faces makes one; Instance on Points passes it on), else
    by its index. Ids that repeat are left out (those instances cannot be told apart)."""
    n = len(points.points)
    attr = points.attributes.get("id")
    if attr is None or attr.data_type != 'INT':
        return {k: k for k in range(n)}
    ids = np.empty(n, np.int32)
    attr.data.foreach_get("value", ids)
    values, counts = np.unique(ids, return_counts=True)
    unique = set(values[counts == 1].tolist())
    return {int(i): k for k, i in enumerate(ids.tolist()) if i in unique}


def _instance_transforms(points):
    """(n, 4, 4) float64: each instance's transform in its instancer's space (column vectors)."""
    n = len(points.points)
    m = np.empty(n * 16, np.float32)
    points.attributes["instance_transform"].data.foreach_get("value", m)
    return m.reshape(n, 4, 4).transpose(0, 2, 1).astype(np.float64)


def _member_reason(exp, ob, real_objects, real_meshes):
    """Why an instanced object cannot be a member of an instance set ('' if it can)."""
    if ob is None or ob.type != 'MESH' or ob.library is not None or ob.data.library is not None:
        return "not a local mesh"
    if exp.n_loops != len(ob.data.loops):
        return f"the modifiers of '{ob.name}' change its topology"
    if ob.name in real_objects:
        return (f"'{ob.name}' is also in the scene itself, and its instances place other objects too (hide it, or "
                f"keep it in a collection excluded from the view layer, and its instances get regions)")
    if ob.data.name_full in real_meshes:
        return (f"the mesh of '{ob.name}' is also in the scene itself, on another object (a linked duplicate; "
                f"instance that object instead, or give this one its own mesh)")
    return ""


def _on_real(exp, ob, alone, real_oids):
    """The object id of the object ``exp`` instances when it is also in the scene itself with a
    lightmap of its own (a local mesh receiving light, its modifiers keeping its topology) and the
    instance places nothing else (``alone``), else None. Such an instance is a linked duplicate of
    it: a region of the same layout, reached through its instance's tile, which maps the object's
    own region onto the instance's (its Object attributes are the object's)."""
    if not alone or not real_oids or ob is None or ob.name not in real_oids:
        return None
    if ob.type != 'MESH' or ob.library is not None or ob.data.library is not None or \
            exp.n_loops != len(ob.data.loops):
        return None
    rs = getattr(ob, "radiosity", None)
    if rs is not None and not rs.receives_light:
        return None
    return real_oids[ob.name]


def _node_id_instances(info, candidates, why_not, real_objects, real_meshes, placements, real_oids=None,
                       on_real=None):
    """The geometry-node instances of objects and collections (Object Info / Collection Info ->
    Instance on Points): each exported instance matched to its top-level instance index (by the
    last entry of its persistent id: ``instance_index_map``), checked against the instancer's evaluated geometry, and
    added to ``placements`` {(instancer name, instance index): {member name: object id}}.
    Returns {instancer name: number of top-level instances}; reasons into ``why_not``. An instance
    that places only one object, which is in the scene itself too (``real_oids`` {name: object
    id}), goes into ``on_real`` {object id: (that object's id, (instancer name, index))} instead.

    Every copy of an object placed through one top-level instance reads the same instance
    attribute (the shader's Instancer type finds the top-level instance's attribute first), so a
    member placed twice by one instance (through nesting) gets no region; nor do instances of
    geometry the node tree makes beside objects."""
    out = {}
    if not candidates:
        return out
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for name, oids in candidates.items():
        owner = bpy.data.objects.get(name)

        def refuse(reason, some=None, oids=oids):
            for o in (oids if some is None else some):
                why_not[o] = reason
        if owner is None or owner.library is not None or owner.type != 'MESH':
            refuse("an object the Geometry Nodes of a linked or non-mesh object instance")
            continue
        geometry = owner.evaluated_get(depsgraph).evaluated_geometry()
        points = geometry.instances_pointcloud()
        if points is None or len(points.points) == 0:
            refuse("no instances found in its instancer's evaluated geometry")
            continue
        refs = list(geometry.instance_references())
        index = _reference_index(points)
        world = np.asarray(owner.matrix_world, np.float64) @ _instance_transforms(points)
        n = len(points.points)
        by_id = instance_index_map(points)
        leaves_of = {}
        # Which exported instance is which top-level instance, and where it sits inside it.
        rel, ok = {}, []
        for o in oids:
            exp = info.objects[o]
            ob = bpy.data.objects.get(exp.name)
            k = by_id.get(exp.persistent_id[-1], -1) if exp.persistent_id else -1
            if not 0 <= k < n:
                refuse("it is not one of its instancer's evaluated instances (or shares its id attribute with "
                       "another)", [o])
                continue
            j = int(index[k])
            if j not in leaves_of:
                leaves_of[j] = reference_leaves(refs[j])
            leaves, problem = leaves_of[j]
            reason = problem or ("" if exp.name in leaves else
                                 "made by Geometry Nodes or particles inside what its instancer's node tree instances")
            if not reason and leaves[exp.name] > 1:
                reason = (f"'{exp.name}' is placed {leaves[exp.name]} times by each instance of '{name}' (nested "
                          f"instances): a shader reads one value per top-level instance, so those copies cannot "
                          f"each have a region")
            real = _on_real(exp, ob, leaves == {exp.name: 1}, real_oids) if not reason else None
            reason = reason or ("" if real is not None else _member_reason(exp, ob, real_objects, real_meshes))
            if reason:
                refuse(reason, [o])
                continue
            inside = np.linalg.solve(world[k], np.asarray(exp.matrix_world, np.float64))
            rel.setdefault((j, exp.name), []).append(inside)
            ok.append((o, k))
        # The same reference places each member at the same place inside every instance of it.
        for o, k in ok:
            exp = info.objects[o]
            first = rel[(int(index[k]), exp.name)][0]
            inside = np.linalg.solve(world[k], np.asarray(exp.matrix_world, np.float64))
            key = (name, int(k))
            taken = exp.name in placements.get(key, {}) or any(v[1] == key for v in (on_real or {}).values())
            if np.abs(inside - first).max() > 1e-4 * (1.0 + np.abs(first).max()) or taken:
                refuse("its exported instances do not match its instancer's evaluated instances one to one", [o])
                continue
            real = _on_real(exp, bpy.data.objects.get(exp.name), True, real_oids)
            if real is not None and leaves_of[int(index[k])][0] == {exp.name: 1}:
                on_real[o] = (real, key)
                continue
            placements.setdefault(key, {})[exp.name] = o
        out[name] = n
    return out


def instance_sets(info):
    """The ``InstanceSets`` of an export (computed once, reading bpy: call it first on the main
    thread).

    Instances of objects (collection instancers, and Geometry Nodes instancing objects or
    collections) get regions as *placements*: a placement is one top-level instance (an empty's
    collection instance, or one instance of a node tree's instance domain), the shader's one
    per-instance value (Instancer attribute: the empty's custom property, the instance domain's
    attribute). Its members are the local mesh objects it places, each once (nested collection
    instances included), whose modifiers keep their topology and that no non-instance object of
    the bake uses (nor their mesh). Placements that share a member form one instance set (the
    members' regions of its tile are Object attributes, one value per object)."""
    cached = getattr(info, "_lightmap_instance_sets", None)
    if cached is not None:
        return cached
    real_objects = {exp.name for exp in info.objects if not exp.is_instance}
    real_meshes = set()
    for exp in info.objects:
        if not exp.is_instance and exp.data_name:
            real_meshes.add(exp.data_name)
    why_not, by_nodes, by_node_ids, on_real = {}, {}, {}, {}
    placements = {}          # (instancer name, instance index or None): {member name: object id}
    real_oids = {exp.name: oid for oid, exp in enumerate(info.objects)
                 if not exp.is_instance and exp.writable and not getattr(exp, "is_light", False)}
    leaves_of = {}
    for oid, exp in enumerate(info.objects):
        if not exp.is_instance or getattr(exp, "is_light", False):
            continue
        owner = bpy.data.objects.get(exp.instancer or "")
        ob = bpy.data.objects.get(exp.name)
        coll = getattr(owner, "instance_collection", None)
        reason = ""
        if owner is not None and owner.type != 'EMPTY' and exp.name == owner.name:
            by_nodes.setdefault(owner.name, []).append(oid)     # geometry made by its node tree
            continue
        if owner is not None and owner.type != 'EMPTY' and any(m.type == 'NODES' for m in owner.modifiers):
            by_node_ids.setdefault(owner.name, []).append(oid)  # objects its node tree instances
            continue
        if owner is None or owner.type != 'EMPTY' or owner.instance_type != 'COLLECTION' or coll is None:
            reason = "not a collection instance"
        else:
            if coll.name_full not in leaves_of:
                leaves_of[coll.name_full] = collection_leaves(coll)
            leaves = leaves_of[coll.name_full]
            if exp.name not in leaves:
                reason = (f"made by Geometry Nodes or particles inside the instanced collection '{coll.name}' "
                          f"(a shader reads their instance attributes there, one value for every copy of the "
                          f"collection)")
            elif leaves[exp.name] > 1:
                reason = (f"'{exp.name}' is placed {leaves[exp.name]} times by each instance of '{coll.name}' "
                          f"(nested instances): a shader reads one value per top-level instance (the "
                          f"instancer's custom property), so those copies cannot each have a region")
        key = (owner.name if owner is not None else "", None)
        real = None if reason else _on_real(exp, ob, leaves_of.get(getattr(coll, "name_full", None)) ==
                                            {exp.name: 1}, real_oids)
        if real is not None and not any(v[1] == key for v in on_real.values()):
            on_real[oid] = (real, key)
            continue
        reason = reason or _member_reason(exp, ob, real_objects, real_meshes)
        if not reason and exp.name in placements.get(key, {}):
            reason = "a nested instance"
            why_not[placements[key].pop(exp.name)] = reason
        if reason:
            why_not[oid] = reason
            continue
        placements.setdefault(key, {})[exp.name] = oid
    node_counts = _node_id_instances(info, by_node_ids, why_not, real_objects, real_meshes, placements, real_oids,
                                     on_real)
    # A mesh has one UV map: instanced objects that share a mesh (with each other) get no region.
    mesh_of = {}
    for members in placements.values():
        for name in members:
            mesh_of.setdefault(bpy.data.objects[name].data.name_full, set()).add(name)
    for members in placements.values():
        for name, oid in list(members.items()):
            if len(mesh_of[bpy.data.objects[name].data.name_full]) > 1:
                why_not[oid] = "its mesh is shared by other instanced objects"
                del members[name]
    # Placements that share a member are one set (union-find over members).
    parent = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a
    for members in placements.values():
        names = sorted(members)
        for m in names[1:]:
            parent[find(m)] = find(names[0])
    groups = {}
    for key in sorted(placements, key=lambda k: (k[0], -1 if k[1] is None else k[1])):
        members = placements[key]
        if members:
            groups.setdefault(find(next(iter(members))), []).append(key)
    sets, instancers, members_out, eligible, nodes, where = [], [], [], set(), [], []
    for keys in groups.values():
        obs = sorted({m for key in keys for m in placements[key]})
        sets.append([[placements[key].get(m, -1) for m in obs] for key in keys])
        instancers.append([name if k is None else f"{name} #{k}" for name, k in keys])
        members_out.append(obs)
        nodes.append(None)
        where.append(list(keys))
        eligible.update(o for key in keys for o in placements[key].values())
    # Geometry-node instances of a mesh the tree makes: each instance one tile of its instancer's
    # set (one member: the mesh; its UVs and tiles stored by the node tree).
    for name, gn in _node_instances(info, by_nodes, why_not).items():
        order = np.argsort(gn.index, kind="stable")
        gn.oids = [gn.oids[i] for i in order]
        gn.index = [gn.index[i] for i in order]
        sets.append([[o] for o in gn.oids])
        instancers.append([f"{name} #{k}" for k in gn.index])
        members_out.append([name])
        nodes.append(gn)
        where.append([(name, int(k)) for k in gn.index])
        eligible.update(gn.oids)
    eligible.update(on_real)
    result = InstanceSets(sets, instancers, members_out, eligible, why_not, nodes, where, node_counts, on_real)
    info._lightmap_instance_sets = result
    return result


def instancer_objects(info):
    """The instancer objects of the instances that get regions (``instance_sets``): collection
    instancers, and the objects whose Geometry Nodes make instances."""
    sets = instance_sets(info)
    names = [name for k in sets.collection_sets() for name, _ in sets.placements[k]]
    names += [gn.instancer for gn in sets.nodes or () if gn is not None]
    names += [name for _real, (name, _index) in (sets.on_real or {}).values()]
    return [bpy.data.objects[n] for n in dict.fromkeys(names) if bpy.data.objects.get(n) is not None]


def node_instance_oids(info):
    """{object id: NodeInstances} of the geometry-node instances that get regions."""
    return {o: gn for gn in instance_sets(info).nodes or () if gn is not None for o in gn.oids}


def _materials_of(pairs, info):
    """{object id: [material]} of ``pairs``: an object's slots, a geometry-node instance's the
    materials of the mesh it instances."""
    nodes = node_instance_oids(info) if info is not None else {}
    out = {}
    for oid, ob in pairs:
        if oid in nodes:
            out[oid] = [bpy.data.materials.get(m) for m in nodes[oid].materials]
        else:
            out[oid] = [slot.material for slot in ob.material_slots]
    return out


def _material_groups(pairs, info=None):
    """Groups of object ids whose objects share a material (union-find over materials)."""
    parent = {oid: oid for oid, _ in pairs}
    materials = _materials_of(pairs, info)

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    owner = {}
    for oid, ob in pairs:
        for mat in materials[oid]:
            if mat is None:
                continue
            if mat.name_full in owner:
                parent[find(oid)] = find(owner[mat.name_full])
            else:
                owner[mat.name_full] = oid
    groups = {}
    for oid, _ in pairs:
        groups.setdefault(find(oid), []).append(oid)
    return tuple(tuple(g) for g in groups.values() if len(g) > 1)


def lightmap_settings(context, info, props, scene=None):
    """``core.lightmap.LightmapSettings`` for this bake, read from ``props`` (scene.radiosity) and the
    objects' own settings. Reads bpy: call it on the main thread."""
    core, lm = _lightmap_core()
    pairs = _baked_objects(info, scene) if scene is not None else []
    overrides = {}
    for oid, ob in pairs:
        tpm = float(getattr(getattr(ob, "radiosity", None), "texels_per_meter", 0.0) or 0.0)
        if tpm > 0:
            overrides[oid] = tpm
    shared = bool(getattr(props, "shared_atlas", False))
    settings = lm.LightmapSettings(
        texels_per_meter=float(getattr(props, "texels_per_meter", 16.0) or 16.0),
        max_resolution=int(getattr(props, "max_resolution", 2048) or 2048),
        padding=int(getattr(props, "lightmap_padding", 2) or 2),
        shared_atlas=shared,
        atlas_groups=None if shared else _material_groups(pairs, info),
        object_texels_per_meter=overrides,
        supersample=int(getattr(props, "lightmap_supersample", 2) or 2),
        bake_type=str(getattr(props, "bake_type", "LIGHT")),
        final_gather=bool(getattr(props, "final_gather", False)),
        corner_detail=int(getattr(props, "lightmap_corner_detail", 0) or 0),
        memory_budget=int(getattr(props, "lightmap_memory_budget", 0) or 2 * 1024 ** 3),
        objects=tuple(oid for oid, _ in pairs),
    )
    return settings


def existing_uvs(info, scene, pairs):
    """{object id: (n, 3, 2) UVs} from each object's own ``Lightmap`` UV map (for reuse)."""
    out = {}
    nodes = node_instance_oids(info)
    on_real = instance_sets(info).on_real or {}
    for oid, ob in pairs:
        if oid in nodes or oid in on_real:  # their UVs: the node tree's geometry; the object's own
            continue
        layer = ob.data.uv_layers.get(UV_NAME)
        exp = info.objects[oid]
        if layer is None or getattr(exp, "modified", False):   # the mesh's UVs are not the evaluated mesh's
            continue
        uv = np.empty(len(ob.data.loops) * 2, np.float32)
        layer.uv.foreach_get("vector", uv)
        out[oid] = uv.reshape(-1, 2)[exp.loop_indices].astype(np.float64)
    return out


def check_lightmap_budget(context, scene, info, props):
    """Refuse (raise BakeError) before the solve when the lightmaps would not fit the memory budget.

    Returns a report line with the estimate. ``scene`` is the exported core.Scene.
    """
    core, lm = _lightmap_core()
    settings = lightmap_settings(context, info, props, scene)
    names = [o.name for o in info.objects]
    try:
        est = lm.check_budget(scene, settings, names)
    except core.InputError as exc:
        raise _error(f"Lightmaps too large: {exc}") from None
    return f"Lightmaps: about {est['texels']:,} texels, {est['bytes'] / 2 ** 20:.0f} MiB"


# --- Texels (pure) ------------------------------------------------------------------------------

def bake_texels(solution, settings, info, uvs=None, progress=None, cancel=None):
    """``core.lightmap.bake_lightmaps`` of ``solution``; touches no bpy (worker-thread safe).

    uvs : {object id: (n, 3, 2)} to bake on the user's own UVs instead of an xatlas unwrap.
    """
    _core, lm = _lightmap_core()
    scene = solution.scene
    names = [o.name for o in info.objects]
    polygons = polygon_ids(info, scene.T)
    if uvs:
        layout = lm.unwrap_from_uvs(scene, settings, uvs, names)
        rest = [o for o in settings.objects or () if o not in uvs]
        if rest:
            import dataclasses
            other = lm.unwrap(scene, dataclasses.replace(settings, objects=tuple(rest)), names, polygons)
            layout = _merge_layouts(layout, other)
        regions = {}
        shared = None
    else:
        dups, _ = duplicate_groups(info, settings.objects)
        mirrored = {oid for oid, exp in enumerate(info.objects)
                    if np.linalg.det(np.asarray(exp.matrix_world)[:3, :3]) < 0}
        sets = getattr(info, "_lightmap_instance_sets", None)
        shared = _regions_module().unwrap_shared(scene, settings, dups, names, polygons, mirrored,
                                                 unwrapper=lm.unwrap, instance_sets=sets.sets if sets else ())
        layout, regions = shared
    result = lm.bake_lightmaps(solution, scene, settings, names, layout=layout, progress=progress, cancel=cancel)
    result.regions = regions
    result.member_regions = shared.member_regions if shared is not None else {}
    result.tile_regions = shared.tile_regions if shared is not None else {}
    return result


def _regions_module():
    core = get_core()
    return __import__(core.__name__ + ".regions", fromlist=["regions"])


def duplicate_groups(info, objects=None):
    """Linked duplicates among the exported objects ``objects`` (ids; None: all): lists of object ids
    that share one mesh (``ExportedObject.data_name``) with the same triangles, in export order (the
    instances of ``InstanceSets.on_real`` with the object they instance), and the set of those whose
    transform mirrors (their triangle corners run the other way)."""
    by_mesh = {}
    wanted = range(len(info.objects)) if objects is None else objects
    for oid in wanted:
        exp = info.objects[oid]
        if exp.writable and not exp.is_instance and not exp.is_light and exp.data_name:
            by_mesh.setdefault(exp.data_name, []).append(int(oid))
    # Instances of an object that is in the scene itself too are duplicates of it.
    on_real = getattr(getattr(info, "_lightmap_instance_sets", None), "on_real", None) or {}
    for oid in wanted:
        if int(oid) in on_real and info.objects[on_real[int(oid)][0]].data_name in by_mesh:
            by_mesh[info.objects[on_real[int(oid)][0]].data_name].append(int(oid))
    groups, mirrored = [], set()
    for oids in by_mesh.values():
        first = np.sort(np.asarray(info.objects[oids[0]].loop_indices), axis=1)
        same = [o for o in oids if np.array_equal(np.sort(np.asarray(info.objects[o].loop_indices), axis=1), first)]
        if len(same) > 1:
            groups.append(same)
            mirrored.update(o for o in same if np.linalg.det(np.asarray(info.objects[o].matrix_world)[:3, :3]) < 0)
    return groups, mirrored


def polygon_ids(info, T):
    """(T,) int: the mesh polygon of every scene triangle (-1 for rows no object owns)."""
    out = np.full(T, -1, np.int64)
    for exp in info.objects:
        out[exp.tri_start:exp.tri_end] = np.asarray(exp.polygon_index, np.int64)
    return out


def _merge_layouts(a, b):
    """One Unwrap of two that cover different objects."""
    _core, lm = _lightmap_core()
    n = len(a.atlases)
    atlas = np.where(b.triangle_atlas >= 0, b.triangle_atlas + n, a.triangle_atlas)
    uv = np.where((b.triangle_atlas >= 0)[:, None, None], b.triangle_uv, a.triangle_uv)
    base = int(a.triangle_chart.max()) + 1
    chart = np.where(b.triangle_chart >= 0, b.triangle_chart + base, a.triangle_chart)
    oa = dict(a.object_atlas)
    oa.update({k: v + n for k, v in b.object_atlas.items()})
    tpm = dict(a.texels_per_meter)
    tpm.update(b.texels_per_meter)
    return lm.Unwrap(a.atlases + b.atlases, atlas, uv, chart, oa, tpm, a.warnings + b.warnings)


def _safe(name):
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "lightmap"


def _same_path(a, b):
    return os.path.normcase(os.path.realpath(a)) == os.path.normcase(os.path.realpath(b))


@dataclass
class Owner:
    """Whose lightmap files a bake writes: the .blend (absolute path; '' while it was never saved)
    and the scene. Every file name starts with ``prefix`` (``<blend name>_<scene>_``), and every EXR
    records its owner in its header (``OWNER_BLEND``, relative to the file's folder so that a project
    folder can move, and ``OWNER_SCENE``); a bake overwrites only files whose header names it."""

    blend: str
    scene: str

    @property
    def prefix(self):
        stem = os.path.splitext(os.path.basename(self.blend))[0] if self.blend else "untitled"
        return _safe(f"{stem}_{self.scene}") + "_"

    def attributes(self, folder):
        """The EXR header attributes of a file of this owner written into ``folder``."""
        blend = ""
        if self.blend:
            try:
                blend = os.path.relpath(os.path.abspath(self.blend), os.path.abspath(folder))
            except ValueError:       # another drive on Windows
                blend = os.path.abspath(self.blend)
        return {OWNER_BLEND: blend.replace(os.sep, "/"), OWNER_SCENE: self.scene}

    def describe(self):
        where = f"'{self.blend}'" if self.blend else "an unsaved .blend"
        return f"{where}, scene '{self.scene}'"


def this_owner(context, blend_path=None):
    """The Owner of a bake of ``context.scene`` saved as ``blend_path`` (default: the open file)."""
    blend = bpy.data.filepath if blend_path is None else blend_path
    return Owner(os.path.abspath(blend) if blend else "", context.scene.name)


def file_owner(path):
    """(blend path or '', scene) a lightmap file records (the blend resolved against the file's
    folder), or None when the file records none (not written by a bake, or unreadable). A PNG
    preview belongs to whoever owns the EXR beside it."""
    _core, lm = _lightmap_core()
    if path.lower().endswith(".png"):
        exr = os.path.splitext(path)[0] + ".exr"
        return file_owner(exr) if os.path.isfile(exr) else None
    try:
        ensure_oiio()
        attrs = lm.read_exr_attributes(path, (OWNER_BLEND, OWNER_SCENE))
    except (OSError, Exception):  # noqa: BLE001 - a file we cannot read is not ours
        return None
    if not attrs[OWNER_SCENE]:
        return None
    blend = attrs[OWNER_BLEND]
    if blend:
        blend = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(path)), blend))
    return blend, attrs[OWNER_SCENE]


def _images_pointing_at(path):
    return any(TAG in img.keys() and img.packed_file is None and img.filepath
               and _same_path(bpy.path.abspath(img.filepath), path) for img in bpy.data.images)


def check_owner(path, owner):
    """Refuse (BakeError) to overwrite ``path`` unless a bake of ``owner`` wrote it: its header names
    the same .blend and scene (for a file written while the .blend was unsaved, the scene and an
    image of this file showing it)."""
    if not os.path.lexists(path):
        return
    found = file_owner(path)
    if found is not None:
        blend, scene = found
        if scene == owner.scene:
            if blend and owner.blend and _same_path(blend, owner.blend):
                return
            if not blend and _images_pointing_at(path):
                return
        who = f"'{blend}', scene '{scene}'" if blend else f"an unsaved .blend, scene '{scene}'"
        why = f"it belongs to {who}"
    else:
        why = "no radiosity bake recorded itself as its owner (it is not a lightmap this add-on wrote)"
    raise _error(f"Lightmap file {path} already exists and {why}; this bake ({owner.describe()}) never "
                 f"overwrites another file's lightmaps: choose another Output Folder, or move that file away")


@dataclass
class Storage:
    """Where a bake's lightmaps go. mode 'FILES': EXRs in ``folder`` (absolute); 'PACK': float images
    packed into the .blend (``folder`` is None), with ``display_folder`` as their file path for a
    later *Unpack Resources*. reason : in words, for the panel and the report."""

    mode: str
    folder: str | None
    display_folder: str
    reason: str


def storage(props, blend_path, force_files=False):
    """The ``Storage`` of a bake with scene settings ``props`` in a .blend at ``blend_path`` ('' if
    never saved). Files where a folder exists: an absolute Output Folder, or one relative to a saved
    .blend; packed when the user asked (Pack into .blend) or the .blend was never saved and the
    folder is relative to it (or empty). ``force_files`` (the batch command) refuses instead of packing."""
    raw = (getattr(props, "output_dir", "") or "").strip()
    relative = not raw or raw.startswith("//") or not os.path.isabs(raw)
    display = raw or "//lightmaps/"
    packed_asked = bool(getattr(props, "pack_lightmaps", False)) and not force_files
    if packed_asked:
        return Storage('PACK', None, display, "Pack into .blend is on")
    if not relative:
        return Storage('FILES', raw, raw, f"written to {raw}")
    if blend_path:
        rel = raw[2:] if raw.startswith("//") else raw
        folder = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(blend_path)), rel or "lightmaps"))
        return Storage('FILES', folder, display, f"written to {folder}")
    if force_files:
        raise _error(f"Save the .blend file first: the output folder '{raw}' is relative to it (or choose an "
                     f"absolute output folder)")
    return Storage('PACK', None, display, "packed into the .blend: it was never saved, and the output folder "
                                          f"'{display}' is relative to it (save it first to write files)")


def image_names(result, info):
    """One datablock/file name per image: ``Lightmap <object>`` alone, ``Lightmap Atlas <i>`` shared."""
    names = []
    for i, lmap in enumerate(result.lightmaps):
        if len(lmap.objects) == 1:
            names.append(f"{UV_NAME} {info.objects[lmap.objects[0]].name}")
        else:
            names.append(f"{UV_NAME} Atlas {i}")
    return names


class StagedFiles:
    """New lightmap files written under temporary names beside their final ones, moved into place
    together by ``commit`` (previous files are kept aside until ``finish``, put back by
    ``rollback``). ``paths``: the final paths of the images, in order."""

    def __init__(self, folder):
        self.folder = folder
        self.made_folder = not os.path.isdir(folder)
        self.paths = []
        self._staged = []     # (temporary, final)
        self._moved = []      # [final, previous file's temporary name or None, new file in place]

    def _temp(self, final, kind):
        base, ext = os.path.splitext(os.path.basename(final))
        return os.path.join(os.path.dirname(final), f".{base}{ext}.radiosity-{os.getpid()}-{kind}{ext}")

    def write(self, final, writer):
        """writer(path) writes the file; here it writes the temporary one."""
        temp = self._temp(final, "new")
        self._staged.append((temp, final))
        writer(temp)

    def commit(self):
        """Move every new file into place (the previous ones aside); all or none."""
        try:
            for temp, final in self._staged:
                previous = None
                if os.path.lexists(final):
                    previous = self._temp(final, "old")
                    os.replace(final, previous)
                self._moved.append([final, previous, False])
                os.replace(temp, final)
                self._moved[-1][2] = True
            self._staged = []
        except BaseException:
            self.rollback()
            raise

    def rollback(self):
        """Put the previous files back, remove the new and the temporary ones (best effort: the
        first error is raised after everything else was tried)."""
        first = None
        for final, previous, placed in reversed(self._moved):
            try:
                if previous is not None:
                    os.replace(previous, final)
                elif placed and os.path.lexists(final):
                    os.remove(final)
            except OSError as exc:
                first = first or exc
        self._moved = []
        for temp, _ in self._staged:
            try:
                if os.path.lexists(temp):
                    os.remove(temp)
            except OSError as exc:
                first = first or exc
        self._staged = []
        if self.made_folder:
            try:
                os.rmdir(self.folder)       # only if empty: ours, created by this bake
            except OSError:
                pass
        if first is not None:
            raise first

    def finish(self):
        """The write-back succeeded: drop the previous files kept aside."""
        for _final, previous, _placed in self._moved:
            if previous is not None and os.path.lexists(previous):
                try:
                    os.remove(previous)
                except OSError:
                    pass
        self._moved = []


def file_paths(result, folder, info, owner, preview=False):
    """The final paths of ``result``'s files in ``folder``: (EXR paths, all paths incl. previews)."""
    exrs = [os.path.join(folder, owner.prefix + _safe(name) + ".exr") for name in image_names(result, info)]
    every = list(exrs) + ([os.path.splitext(p)[0] + ".png" for p in exrs] if preview else [])
    return exrs, every


def stage_files(result, folder, info, preview=False, progress=None, owner=None):
    """Write every image of ``result`` as a half-float EXR (and a PNG preview) under a temporary
    name in ``folder``; returns the ``StagedFiles`` (commit them to put them in place).

    owner : the ``Owner`` of the files (default: an unsaved .blend's scene 'Scene'): file names
    start with its prefix, each EXR records it, and an existing file another owner wrote is
    refused (BakeError naming the file and its owner) before anything is written.
    progress(fraction, message) is called before each image (it may raise core.Cancelled); on any
    error or cancel the temporary files are removed and nothing in ``folder`` changed."""
    ensure_oiio()
    _core, lm = _lightmap_core()
    owner = owner or Owner("", "Scene")
    names = image_names(result, info)
    exrs, every = file_paths(result, folder, info, owner, preview)
    for path in every:
        check_owner(path, owner)
    attributes = owner.attributes(folder)
    staged = StagedFiles(folder)
    try:
        for i, (name, lmap, path) in enumerate(zip(names, result.lightmaps, exrs)):
            if progress is not None:
                progress(1.0, f"write-back: writing lightmap {i + 1}/{len(names)} ({name})")
            try:
                staged.write(path, lambda p, img=lmap.image: lm.write_exr(p, img, attributes=attributes))
                if preview:
                    staged.write(os.path.splitext(path)[0] + ".png", lambda p, img=lmap.image: lm.write_png(p, img))
            except (OSError, ValueError) as exc:
                raise _error(f"Could not write the lightmap {path}: {exc}") from None
            staged.paths.append(path)
    except BaseException:
        staged.rollback()
        raise
    return staged


def write_files(result, folder, info, preview=False, owner=None):
    """Write every image of ``result`` as a half-float EXR into ``folder``, all or none; returns
    the paths."""
    staged = stage_files(result, folder, info, preview, owner=owner)
    try:
        staged.commit()
    except OSError as exc:
        raise _error(f"Could not write the lightmaps into {folder}: {exc}") from None
    staged.finish()
    return staged.paths


# --- Write-back (main thread) -------------------------------------------------------------------

def _uv_layer(mesh, reuse):
    """The UV map to write: ours (created or from the last bake), or the user's if ``reuse``."""
    layers = mesh.uv_layers
    ours = mesh.get(UV_TAG)
    if ours and layers.get(ours) is not None:
        return layers[ours], False
    existing = layers.get(UV_NAME)
    if existing is not None:
        if reuse:
            return existing, True
        name = f"{UV_NAME} Radiosity"
        layer = layers.get(name) or layers.new(name=name, do_init=False)
    else:
        layer = layers.new(name=UV_NAME, do_init=False)
    mesh[UV_TAG] = layer.name
    return layer, False


def write_uvs(ob, exp, layout, oid, reuse=False, region=None):
    """Write the layout's UVs of object ``oid`` into its mesh's lightmap UV map; returns
    (layer name, number of face corners whose triangles disagreed about their UV).
    region : (4,) (scale u, v, offset u, v) of a linked duplicate's region: the mesh gets the
    unit layout ``(atlas uv - offset) / scale``, which every object using the mesh shares."""
    mesh = ob.data
    layer, is_user = _uv_layer(mesh, reuse)
    if is_user:
        return layer.name, 0
    uv, conflicts = loop_uvs(exp, layout, len(mesh.loops), region)
    set_uvs(mesh, layer.name, uv)
    return layer.name, conflicts


def set_uvs(mesh, name, uv):
    """Write (n_loops, 2) UVs into ``mesh``'s UV map ``name`` through its attribute. (A mesh copied
    with ``Mesh.copy()`` shares its UV buffer with the original until one is written, and
    ``uv_layers[name].uv.foreach_set`` writes into the shared buffer, changing the copy too, in both
    bpy 4.5.15 and 5.0.1; the attribute API un-shares it first. The bake writes only UV maps it has
    just created, so this is a precaution.)"""
    mesh.attributes[name].data.foreach_set("vector", np.ascontiguousarray(uv, np.float32).reshape(-1))


def loop_uvs(exp, layout, n_loops, region=None):
    """(n_loops, 2) UV per face corner of exported object ``exp`` from the layout (the unit layout
    for a ``region``), and the number of corners whose triangles disagreed about their UV."""
    rows = np.arange(exp.tri_start, exp.tri_end)
    uv = np.zeros((n_loops, 2), np.float64)
    loops = np.asarray(exp.loop_indices).reshape(-1)
    tri_uv = layout.triangle_uv[rows].reshape(-1, 2)
    if region is not None:
        tri_uv = (tri_uv - np.asarray(region[2:])) / np.asarray(region[:2])
    baked = np.repeat(layout.triangle_atlas[rows] >= 0, 3)
    # A polygon's corners are shared by its triangles: the first baked triangle's UV wins, and
    # corners another triangle wanted elsewhere are counted.
    order = np.argsort(~baked, kind="stable")
    lo, first = np.unique(loops[order], return_index=True)
    pick = order[first]
    uv[lo] = tri_uv[pick]
    conflicts = int(np.count_nonzero(baked & (np.abs(uv[loops] - tri_uv).max(axis=1) > 1e-6)))
    return uv, conflicts


# --- Modified objects: the UVs through the end of the modifier stack ------------------------------

CARRY_NAME = "Radiosity Lightmap UV"    # the modifier, its node group and the helper object


def carry_name(ob):
    """The UV map name a modified object's lightmap UVs get on its evaluated mesh: ``Lightmap``
    unless the user's mesh has a map of that name."""
    return UV_NAME if ob.data.uv_layers.get(UV_NAME) is None else f"{UV_NAME} Radiosity"


def _carry_modifiers(ob):
    return [m for m in ob.modifiers if m.type == 'NODES' and m.node_group is not None
            and TAG in m.node_group.keys()]


def carry_uvs(ob, exp, layout, oid, depsgraph):
    """Give the evaluated mesh of a modified object (modifiers that change its topology) the
    layout's UVs, the mesh itself untouched: a helper object holds a copy of the evaluated mesh
    with the UVs per face corner, and a Geometry Nodes modifier added at the end of the stack
    copies them onto the evaluated mesh by corner index (Object Info -> Sample Index -> Store
    Named Attribute, 2D vector on the face corners: a UV map). Returns (UV map name, conflicts).
    Raises LightmapError if the evaluated mesh no longer has the exported corner count."""
    name = carry_name(ob)
    mesh = bpy.data.meshes.new_from_object(ob.evaluated_get(depsgraph))
    mesh.name = f"{CARRY_NAME} {ob.name}"
    mesh[TAG] = 1
    if len(mesh.loops) != exp.n_loops:
        n = len(mesh.loops)
        bpy.data.meshes.remove(mesh)
        raise LightmapError(f"{ob.name}: its evaluated mesh has {n} face corners, the bake exported "
                            f"{exp.n_loops}; did its modifiers change during the bake? Bake again")
    uv, conflicts = loop_uvs(exp, layout, exp.n_loops)
    for layer in list(mesh.uv_layers):
        mesh.uv_layers.remove(layer)
    mesh.materials.clear()
    mesh.uv_layers.new(name=name, do_init=False)
    set_uvs(mesh, name, uv)
    helper = bpy.data.objects.new(f"{CARRY_NAME} {ob.name}", mesh)
    helper[TAG] = 1
    ng = bpy.data.node_groups.new(f"{CARRY_NAME} {ob.name}", 'GeometryNodeTree')
    ng[TAG] = 1
    ng.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    ng.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    nodes, links = ng.nodes, ng.links
    gin, gout = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    info = nodes.new("GeometryNodeObjectInfo")
    info.inputs["Object"].default_value = helper
    index = nodes.new("GeometryNodeInputIndex")
    attr, sample, store = _store_sampled(nodes, links, info, index, gin.outputs[0], name, name,
                                         'CORNER', 'FLOAT2', 'CORNER')
    links.new(store.outputs["Geometry"], gout.inputs[0])
    for k, node in enumerate((gin, info, attr, index, sample, store, gout)):
        node.location = (200 * k, 0)
    mod = ob.modifiers.new(CARRY_NAME, 'NODES')
    mod.node_group = ng
    return name, conflicts


def _store_sampled(nodes, links, info, index, geometry, key, name, sample_domain, data_type, domain):
    """Nodes that store on ``geometry`` (an output socket) the attribute ``name`` (``data_type``
    on ``domain``), each element taking the 3D vector attribute ``key`` of the Object Info
    ``info``'s geometry at its own index (on ``sample_domain``). Returns the (Named Attribute,
    Sample Index, Store Named Attribute) nodes."""
    attr = nodes.new("GeometryNodeInputNamedAttribute")
    attr.data_type = 'FLOAT_VECTOR'
    attr.inputs["Name"].default_value = key
    sample = nodes.new("GeometryNodeSampleIndex")
    sample.data_type, sample.domain = 'FLOAT_VECTOR', sample_domain
    store = nodes.new("GeometryNodeStoreNamedAttribute")
    store.data_type, store.domain = data_type, domain
    store.inputs["Name"].default_value = name
    links.new(info.outputs["Geometry"], sample.inputs["Geometry"])
    links.new(attr.outputs["Attribute"], sample.inputs["Value"])
    links.new(index.outputs["Index"], sample.inputs["Index"])
    links.new(geometry, store.inputs["Geometry"])
    links.new(sample.outputs[0], store.inputs["Value"])
    return attr, sample, store


def remove_carry(ob):
    """Remove the lightmap UV modifier of ``ob`` (the node group and helper go once unused)."""
    found = False
    for mod in _carry_modifiers(ob):
        ob.modifiers.remove(mod)
        found = True
    return found


def _settle_carry_names(objects):
    """After a re-bake: the new modifier's node group, helper object and mesh take the plain names
    once the previous bake's are gone."""
    for ob in objects:
        if ob.type != 'MESH':
            continue
        for mod in _carry_modifiers(ob):
            ng = mod.node_group
            want = f"{NODES_NAME if NODES_KEY in ng.keys() else CARRY_NAME} {ob.name}"
            info = next((n for n in ng.nodes if n.bl_idname == "GeometryNodeObjectInfo"), None)
            helper = info.inputs["Object"].default_value if info is not None else None
            for block, coll in ((ng, bpy.data.node_groups), (helper, bpy.data.objects),
                                (getattr(helper, "data", None), bpy.data.meshes)):
                if block is not None and block.name != want and coll.get(want) is None:
                    block.name = want


def _drop_unused_carry_data():
    for ng in [g for g in bpy.data.node_groups if TAG in g.keys() and g.users == 0]:
        bpy.data.node_groups.remove(ng)
    for helper in [o for o in bpy.data.objects if TAG in o.keys() and o.users == 0]:
        bpy.data.objects.remove(helper)
    for mesh in [m for m in bpy.data.meshes if TAG in m.keys() and m.users == 0]:
        bpy.data.meshes.remove(mesh)


# --- Geometry-node instances: the regions through the instance domain -----------------------------

NODES_NAME = "Radiosity Lightmap Instances"   # the modifier, its node group and its helper object
NODES_KEY = "radiosity_lightmap_materials"    # node-group property: the materials its instances show
MEMBERS_KEY = "radiosity_lightmap_members"    # node-group property: the objects its instances place


def store_instance_regions(owner, n_instances, tiles, n_loops=0, uv=None, uv_name=None, materials=(), members=(),
                           set_material=None):
    """Give the geometry-node instances of ``owner`` their lightmap regions, the user's modifiers
    and data untouched: a Geometry Nodes modifier added at the end of the stack stores, on the
    Instances component only (Separate Components; the owner's own mesh passes as it was),

    - ``INST_SCALE_KEY`` = (su, sv, 1) and ``INST_OFFSET_KEY`` = (ou, ov, 0) on the Instance
      domain, by instance index: ``tiles`` (n_instances, 4) (scale u, v, offset u, v), each
      instance's tile of the atlas, which the hook reads with Attribute nodes of type Instancer
      (a row of zeros: no tile, the third component 0);
    - for instances of one mesh the tree makes (``uv`` given): the UV map ``uv_name`` (2D vector
      on the face corners) of that mesh, by corner index: ``uv`` (n_loops, 2), what the hook's
      Object attributes (the owner's region) take to the mesh's place in its tile. Instances of
      objects need none: their own meshes carry the UVs.

    ``set_material`` : a material (the bake's own) that a Set Material node gives the instanced
    mesh, which has none. ``materials`` : the names of the materials the instanced mesh shows,
    ``members`` : the names of the instanced objects whose UVs and regions the bake wrote; both
    recorded on the node group
    (``NODES_KEY``, ``MEMBERS_KEY``) for Clear and re-bakes. The values come from a hidden helper
    mesh of points (Object Info -> Sample Index -> Store Named Attribute). Returns the modifier."""
    tiles = np.asarray(tiles, np.float64).reshape(n_instances, 4)
    n = max(int(n_loops), int(n_instances), 1)
    mesh = bpy.data.meshes.new(f"{NODES_NAME} {owner.name}")
    mesh[TAG] = 1
    mesh.vertices.add(n)
    values = {"scale": np.zeros((n, 3)), "offset": np.zeros((n, 3))}
    if uv is not None:
        values["uv"] = np.zeros((n, 3))
        values["uv"][:n_loops, :2] = uv
    values["scale"][:n_instances, :2] = tiles[:, :2]
    values["scale"][:n_instances, 2] = np.any(tiles[:, :2] > 0, axis=1)
    values["offset"][:n_instances, :2] = tiles[:, 2:]
    for key, v in values.items():
        mesh.attributes.new(key, 'FLOAT_VECTOR', 'POINT').data.foreach_set(
            "vector", np.ascontiguousarray(v, np.float32).ravel())
    helper = bpy.data.objects.new(f"{NODES_NAME} {owner.name}", mesh)
    helper[TAG] = 1
    ng = bpy.data.node_groups.new(f"{NODES_NAME} {owner.name}", 'GeometryNodeTree')
    ng[TAG] = 1
    ng[NODES_KEY] = "\n".join(materials)
    ng[MEMBERS_KEY] = "\n".join(members)
    ng.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    ng.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    nodes, links = ng.nodes, ng.links
    gin, gout = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    split = nodes.new("GeometryNodeSeparateComponents")
    join = nodes.new("GeometryNodeJoinGeometry")
    info = nodes.new("GeometryNodeObjectInfo")
    info.inputs["Object"].default_value = helper
    index = nodes.new("GeometryNodeInputIndex")
    links.new(gin.outputs[0], split.inputs[0])
    geometry = split.outputs["Instances"]
    stores = [("scale", INST_SCALE_KEY, 'FLOAT_VECTOR', 'INSTANCE'),
              ("offset", INST_OFFSET_KEY, 'FLOAT_VECTOR', 'INSTANCE')]
    if uv is not None:
        stores.insert(0, ("uv", uv_name, 'FLOAT2', 'CORNER'))
    for k, (key, name, data_type, domain) in enumerate(stores):
        attr, sample, store = _store_sampled(nodes, links, info, index, geometry, key, name,
                                             'POINT', data_type, domain)
        geometry = store.outputs["Geometry"]
        for j, node in enumerate((attr, sample, store)):
            node.location = (400 + 200 * j, -250 * k)
    if set_material is not None:
        setm = nodes.new("GeometryNodeSetMaterial")
        setm.inputs["Material"].default_value = set_material
        setm.location = (1000, 250)
        links.new(geometry, setm.inputs["Geometry"])
        geometry = setm.outputs["Geometry"]
    # Everything but the instances passes as it was; the instances join it again.
    for socket in split.outputs:
        if socket.name != "Instances":
            links.new(socket, join.inputs[0])
    links.new(geometry, join.inputs[0])
    links.new(join.outputs[0], gout.inputs[0])
    for node, x in ((gin, 0), (split, 200), (info, 200), (index, 200), (join, 1100), (gout, 1300)):
        node.location = (x, node.location.y)
    mod = owner.modifiers.new(NODES_NAME, 'NODES')
    mod.node_group = ng
    return mod


def _instance_hook_materials(ob):
    """The materials the geometry-node instances of ``ob`` show, as its instance modifiers record."""
    names = []
    for mod in _carry_modifiers(ob):
        names += [n for n in str(mod.node_group.get(NODES_KEY, "")).split("\n") if n]
    return [bpy.data.materials[n] for n in names if bpy.data.materials.get(n) is not None]


# --- Meshes without a material: the bake's own material shows their lightmap ----------------------

DEFAULT_MAT_KEY = "radiosity_lightmap_default_material"   # mesh / object property: the slots a bake filled
DEFAULT_GREY = 0.8                                        # Cycles' surface without a material


def _default_material_name(mesh):
    return f"{NODE_PREFIX} Default {mesh.name}"


def _default_material_named(name):
    """The bake's own material ``name`` (made, or the existing one a previous bake made): a grey
    Diffuse BSDF of ``DEFAULT_GREY`` on an output for all engines, tagged ``TAG``."""
    mat = bpy.data.materials.get(name)
    if mat is not None and TAG in mat.keys():
        return mat
    mat = bpy.data.materials.new(name)
    mat[TAG] = 1
    if bpy.app.version < (5, 0, 0) or mat.node_tree is None:
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    for node in list(nodes):
        nodes.remove(node)
    bsdf = nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (DEFAULT_GREY, DEFAULT_GREY, DEFAULT_GREY, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.0
    out = nodes.new("ShaderNodeOutputMaterial")
    out.target = 'ALL'
    out.location = (300, 0)
    mat.node_tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    mat.diffuse_color = (DEFAULT_GREY, DEFAULT_GREY, DEFAULT_GREY, 1.0)
    return mat


def default_material(ob):
    """Give a mesh object without any material (no slots, or only empty ones) the bake's own
    material, so that its lightmap can be shown: a Diffuse BSDF of grey ``DEFAULT_GREY`` on an
    output for all engines (what Cycles renders where there is no material; the export reads the
    same reflectance), tagged ``TAG``, one per mesh (named ``Radiosity Lightmap Default <mesh>``;
    an existing one of a previous bake is reused). With no slots it is appended to the mesh's
    materials; empty slots get it, each where its link points (the mesh, or the object). What was
    filled is recorded in ``DEFAULT_MAT_KEY`` on the mesh and on the object ('append', or
    'fill:<slot indices>') for ``remove_default_material``. Returns the material."""
    mesh = ob.data
    mat = _default_material_named(_default_material_name(mesh))
    if not ob.material_slots:
        mesh.materials.append(mat)
        mesh[DEFAULT_MAT_KEY] = "append"
        return mat
    filled = {"DATA": [], "OBJECT": []}
    for i, slot in enumerate(ob.material_slots):
        if slot.material is None:
            filled[slot.link].append(i)
            if slot.link == 'OBJECT':
                slot.material = mat
            else:
                mesh.materials[i] = mat
    for holder, kind in ((mesh, "DATA"), (ob, "OBJECT")):
        if filled[kind]:
            holder[DEFAULT_MAT_KEY] = "fill:" + ",".join(map(str, filled[kind]))
    return mat


def _default_spec(holder):
    """(kind, slot indices) a bake recorded in ``DEFAULT_MAT_KEY`` (None if nothing)."""
    spec = holder.get(DEFAULT_MAT_KEY)
    if spec is None:
        return None
    kind, _, rest = str(spec).partition(":")
    return kind, [int(i) for i in rest.split(",") if i]


def remove_default_material(ob):
    """Undo ``default_material`` on ``ob`` and its mesh (only slots that still hold the bake's
    material). True if anything was recorded."""
    found = False
    mesh = ob.data
    for holder in (mesh, ob):
        spec = _default_spec(holder)
        if spec is None:
            continue
        found = True
        kind, slots = spec
        if kind == "append":
            n = len(mesh.materials)
            if n == 1 and mesh.materials[0] is not None and TAG in mesh.materials[0].keys():
                mesh.materials.clear()      # (pop leaves the objects an empty slot: clear empties theirs too)
            elif n and mesh.materials[n - 1] is not None and TAG in mesh.materials[n - 1].keys():
                mesh.materials.pop(index=n - 1)
        else:
            for i in slots:
                if holder is mesh and i < len(mesh.materials):
                    if mesh.materials[i] is not None and TAG in mesh.materials[i].keys():
                        mesh.materials[i] = None
                elif holder is ob and i < len(ob.material_slots):
                    m = ob.material_slots[i].material
                    if m is not None and TAG in m.keys():
                        ob.material_slots[i].material = None
        del holder[DEFAULT_MAT_KEY]
    return found


def _restore_default_material(ob, specs):
    """Put back what ``default_material`` had filled (``specs``: {'mesh'|'object': (kind, slots,
    material name)}), as ``_PreviousLightmaps.restore`` does after a failed re-bake."""
    mesh = ob.data
    for where, (kind, slots, name) in specs.items():
        mat = bpy.data.materials.get(name)
        if mat is None:
            continue
        holder = mesh if where == "mesh" else ob
        if kind == "append":
            mesh.materials.append(mat)
            mesh[DEFAULT_MAT_KEY] = "append"
            continue
        for i in slots:
            if where == "mesh" and i < len(mesh.materials) and mesh.materials[i] is None:
                mesh.materials[i] = mat
            elif where == "object" and i < len(ob.material_slots) and ob.material_slots[i].material is None:
                ob.material_slots[i].material = mat
        holder[DEFAULT_MAT_KEY] = "fill:" + ",".join(map(str, slots))


def _drop_unused_default_materials():
    for mat in [m for m in bpy.data.materials if TAG in m.keys() and m.users == 0]:
        bpy.data.materials.remove(mat)


def _load_image(name, path, packed_as=None):
    """A float image datablock showing exactly the EXR at ``path`` (linear).

    packed_as : None for an image that points at ``path``; else the file path to show for an
    image packed into the .blend (``path`` is then a temporary file). A packed image, or one that
    replaces a packed one, is always a new datablock (the previous one stays as it was until the
    write-back succeeded: ``_settle_names`` gives the new one its name then)."""
    img = bpy.data.images.get(name)
    if packed_as is None and img is not None and TAG in img.keys() and img.packed_file is None:
        img.filepath_raw = bpy.path.relpath(path) if bpy.data.filepath else path
        img.reload()
        return img
    img = bpy.data.images.load(path, check_existing=False)
    img.name = name
    img[TAG] = 1
    if packed_as is not None:
        img.pack()
        img.filepath_raw = packed_as
    elif bpy.data.filepath:
        try:
            # The same file, relative: filepath_raw, not filepath, which reloads the image it
            # was just loaded as (bpy 4.5.15 once crashed in that reload after a Cycles bake).
            img.filepath_raw = bpy.path.relpath(path)
        except ValueError:  # another drive on Windows
            pass
    return img


def _settle_names(images, names):
    """Give each new image its wanted name once the previous bake's image of that name is gone."""
    for img, name in zip(images, names):
        if img.name != name and bpy.data.images.get(name) is None:
            img.name = name


def _tag(node, label):
    node[TAG] = 1
    node.name = f"{NODE_PREFIX} {label}"
    node.label = f"Lightmap {label}"
    return node


def _socket(sockets, identifier):
    """A node socket by its identifier (the Mix node has several sockets of one name)."""
    return next(s for s in sockets if s.identifier == identifier)


def _principled(tree):
    for node in tree.nodes:
        if node.bl_idname == "ShaderNodeBsdfPrincipled" and TAG not in node.keys():
            return node
    return None



def _scale_offset(nodes, links, vector, attribute_type, scale_key, offset_key, labels, at, math_at):
    """A Vector Math node giving ``vector`` (a socket) x scale + offset, the two read by Attribute
    nodes of ``attribute_type`` ('OBJECT' or 'INSTANCER') named scale_key / offset_key; labels
    (scale, offset, math); the attributes at ``at`` and 200 below it, the math at ``math_at``.
    Returns (the scale Attribute node, the Vector Math node)."""
    scale = _tag(nodes.new("ShaderNodeAttribute"), labels[0])
    offset = _tag(nodes.new("ShaderNodeAttribute"), labels[1])
    for node, key, dy in ((scale, scale_key, 0), (offset, offset_key, -200)):
        node.attribute_type = attribute_type
        node.attribute_name = key
        node.location = (at[0], at[1] + dy)
    fit = _tag(nodes.new("ShaderNodeVectorMath"), labels[2])
    fit.operation = 'MULTIPLY_ADD'
    fit.location = math_at
    links.new(vector, fit.inputs[0])
    links.new(scale.outputs["Vector"], fit.inputs[1])
    links.new(offset.outputs["Vector"], fit.inputs[2])
    return scale, fit

def hook_material(mat, image, uv_name, bake_type, regions=False, instances=False):
    """Add the lightmap display nodes to ``mat`` (added nodes only, all tagged).

    regions : the image holds regions of linked duplicates: the UV goes through each object's own
    scale and offset (Attribute nodes of type Object reading ``SCALE_KEY`` / ``OFFSET_KEY``, set on
    every object the image serves), so one material shows each object its own region.
    instances : the image holds collection instances' tiles: that region is then placed in the
    instancer's tile (Attribute nodes of type Instancer, ``INST_SCALE_KEY`` / ``INST_OFFSET_KEY``;
    where there is no instancer the attribute reads 0 and its third component, 1 on every
    instancer, leaves the object's region as it is)."""
    if mat is None or mat.node_tree is None:
        return False
    tree = mat.node_tree
    remove_material_hook(mat)
    nodes, links = tree.nodes, tree.links
    x0 = min((n.location.x for n in nodes), default=0.0) - 900.0
    y0 = min((n.location.y for n in nodes), default=0.0) - 400.0
    uvn = _tag(nodes.new("ShaderNodeUVMap"), "UV")
    uvn.uv_map = uv_name
    uvn.location = (x0, y0)
    tex = _tag(nodes.new("ShaderNodeTexImage"), "Image")
    tex.image = image
    tex.interpolation = 'Linear'
    tex.extension = 'EXTEND'
    tex.location = (x0 + 200, y0)
    if regions:
        _, fit = _scale_offset(nodes, links, uvn.outputs["UV"], 'OBJECT', SCALE_KEY, OFFSET_KEY,
                               ("Region Scale", "Region Offset", "Region"), (x0, y0 - 200), (x0 + 100, y0 - 100))
        if instances:
            iscale, tile = _scale_offset(nodes, links, fit.outputs["Vector"], 'INSTANCER', INST_SCALE_KEY,
                                         INST_OFFSET_KEY, ("Instance Scale", "Instance Offset", "Tile"),
                                         (x0 + 100, y0 - 400), (x0 + 250, y0 - 300))
            present = _tag(nodes.new("ShaderNodeSeparateXYZ"), "Has Instancer")
            present.location = (x0 + 250, y0 - 500)
            links.new(iscale.outputs["Vector"], present.inputs[0])
            pick = _tag(nodes.new("ShaderNodeMix"), "Instance or Object")
            pick.data_type = 'VECTOR'
            pick.location = (x0 + 400, y0 - 200)
            links.new(present.outputs["Z"], _socket(pick.inputs, "Factor_Float"))
            links.new(fit.outputs["Vector"], _socket(pick.inputs, "A_Vector"))
            links.new(tile.outputs["Vector"], _socket(pick.inputs, "B_Vector"))
            links.new(_socket(pick.outputs, "Result_Vector"), tex.inputs["Vector"])
        else:
            links.new(fit.outputs["Vector"], tex.inputs["Vector"])
    else:
        links.new(uvn.outputs["UV"], tex.inputs["Vector"])
    colour = tex.outputs["Color"]
    if bake_type == 'LIGHT':
        # Light only: the viewport shows base colour x H, with the material's own Base Color.
        mix = _tag(nodes.new("ShaderNodeMix"), "x Base Color")
        mix.data_type = 'RGBA'
        mix.blend_type = 'MULTIPLY'
        mix.location = (x0 + 500, y0)
        _socket(mix.inputs, "Factor_Float").default_value = 1.0
        links.new(colour, _socket(mix.inputs, "A_Color"))
        bsdf = _principled(tree)
        base = bsdf.inputs["Base Color"] if bsdf is not None else None
        if base is not None and base.is_linked:
            links.new(base.links[0].from_socket, _socket(mix.inputs, "B_Color"))
        elif base is not None:
            _socket(mix.inputs, "B_Color").default_value = base.default_value
        else:
            _socket(mix.inputs, "B_Color").default_value = (0.8, 0.8, 0.8, 1.0)
        colour = _socket(mix.outputs, "Result_Color")
    emit = _tag(nodes.new("ShaderNodeEmission"), "Emission")
    emit.location = (x0 + 700, y0)
    links.new(colour, emit.inputs["Color"])
    out = _tag(nodes.new("ShaderNodeOutputMaterial"), "Output")
    out.target = 'EEVEE'
    out.location = (x0 + 900, y0)
    links.new(emit.outputs["Emission"], out.inputs["Surface"])
    # The Image Texture becomes the active node so Solid mode's Texture colour shows it too.
    prev = nodes.active
    mat[PREV_ACTIVE_NODE] = prev.name if prev is not None else ""
    nodes.active = tex
    return True


def remove_material_hook(mat):
    """Remove the nodes a bake added to ``mat`` and restore its active node. True if any."""
    if mat is None or mat.node_tree is None:
        return False
    nodes = mat.node_tree.nodes
    ours = [n for n in nodes if TAG in n.keys()]
    for n in ours:
        nodes.remove(n)
    prev = mat.get(PREV_ACTIVE_NODE)
    if prev is not None:
        if prev and nodes.get(prev) is not None:
            nodes.active = nodes[prev]
        del mat[PREV_ACTIVE_NODE]
    return bool(ours)


def scene_targets(scene):
    """The objects a lightmap bake of ``scene`` can have written on: its objects, the objects of
    the collections they instance (nested too) and the objects their geometry-node instances
    place (recorded by the bake's instance modifier): their instances get regions."""
    out, seen = [], set()
    todo = list(scene.objects)
    while todo:
        ob = todo.pop()
        if ob.name_full in seen:
            continue
        seen.add(ob.name_full)
        out.append(ob)
        coll = ob.instance_collection if ob.instance_type == 'COLLECTION' else None
        if coll is not None:
            todo.extend(coll.all_objects)
        if ob.type == 'MESH':           # the objects its geometry-node instances place, as recorded
            for mod in _carry_modifiers(ob):
                todo.extend(bpy.data.objects[n] for n in str(mod.node_group.get(MEMBERS_KEY, "")).split("\n")
                            if n and bpy.data.objects.get(n) is not None)
    return out


def clear_lightmaps(objects):
    """Remove everything lightmap bakes added to ``objects``: UV maps, material nodes, the
    ``object.radiosity.lightmap`` pointer, and lightmap images nothing uses any more."""
    done_mats, done_meshes = set(), set()
    for ob in objects:
        settings = getattr(ob, "radiosity", None)
        if settings is not None and getattr(settings, "lightmap", None) is not None:
            settings.lightmap = None
        for key in REGION_KEYS:
            if key in ob.keys():
                del ob[key]
        if ob.type != 'MESH' or ob.data is None:
            continue
        for mat in _instance_hook_materials(ob):
            if mat.name_full not in done_mats:
                done_mats.add(mat.name_full)
                remove_material_hook(mat)
        remove_carry(ob)
        for slot in ob.material_slots:      # the hook of the bake's own material goes with it
            if slot.material is not None and TAG in slot.material.keys() and slot.material.name_full not in done_mats:
                done_mats.add(slot.material.name_full)
                remove_material_hook(slot.material)
        remove_default_material(ob)
        mesh = ob.data
        if mesh.name_full not in done_meshes:
            done_meshes.add(mesh.name_full)
            name = mesh.get(UV_TAG)
            if name:
                layer = mesh.uv_layers.get(name)
                if layer is not None:
                    mesh.uv_layers.remove(layer)
                del mesh[UV_TAG]
        for slot in ob.material_slots:
            mat = slot.material
            if mat is not None and mat.name_full not in done_mats:
                done_mats.add(mat.name_full)
                remove_material_hook(mat)
    for img in [i for i in bpy.data.images if TAG in i.keys()]:
        if img.users == 0:
            bpy.data.images.remove(img)
    _drop_unused_carry_data()
    _drop_unused_default_materials()


class _PreviousLightmaps:
    """What earlier bakes wrote on the baked objects, set aside while a new bake writes its own.

    ``take`` records each object's lightmap pointer, each mesh's bake-made UV map (name, values,
    whether it was the active or render map), each material's hook (image, UV map, bake type)
    and every lightmap image (where it points), and gives those images a fake user so the new
    write's clearing keeps them. ``restore`` (after the new write failed and was removed, and the
    previous files were put back) re-creates them as they were and reloads the images from their
    files; ``discard`` (after it succeeded) drops the fake users and the images nothing uses.
    """

    def __init__(self):
        self.pointers, self.uvs, self.hooks, self.images, self.regions = {}, {}, {}, {}, {}
        self.carries = {}    # object name: [(node group, its fake user, modifier name)] of its lightmap modifiers
        self.defaults = {}   # object name: {'mesh'|'object': (kind, slots, material name)} (default_material)
        self.default_fake = {}   # the bake's own materials: their fake user before

    @classmethod
    def take(cls, objects):
        prev = cls()
        for img in bpy.data.images:
            if TAG in img.keys():
                prev.images[img.name] = (img.filepath, img.use_fake_user)
                img.use_fake_user = True
        for mat in bpy.data.materials:
            if TAG in mat.keys():
                prev.default_fake[mat.name] = mat.use_fake_user
                mat.use_fake_user = True
        seen = set()
        for ob in objects:
            if ob.name_full in seen:        # an instancer is also a baked object: recorded once
                continue
            seen.add(ob.name_full)
            settings = getattr(ob, "radiosity", None)
            if settings is not None and getattr(settings, "lightmap", None) is not None:
                prev.pointers[ob.name] = settings.lightmap.name
            keys = {key: tuple(ob[key]) for key in REGION_KEYS if key in ob.keys()}
            if keys:
                prev.regions[ob.name] = keys
            if ob.type == 'MESH':
                mods = _carry_modifiers(ob)
                if mods:
                    prev.carries[ob.name] = [(m.node_group.name, m.node_group.use_fake_user, m.name) for m in mods]
                    for m in mods:
                        m.node_group.use_fake_user = True   # kept (with its helper) while the new bake writes
            if ob.type != 'MESH' or ob.data is None:
                continue
            mesh = ob.data
            specs = {}
            for where, holder in (("mesh", mesh), ("object", ob)):
                spec = _default_spec(holder)
                if spec is not None:
                    specs[where] = (*spec, _default_material_name(mesh))
            if specs:
                prev.defaults[ob.name] = specs
            layer = mesh.uv_layers.get(mesh.get(UV_TAG) or "")
            if layer is not None and mesh.name_full not in prev.uvs:
                buf = np.empty(len(mesh.loops) * 2, np.float32)
                layer.uv.foreach_get("vector", buf)
                active = mesh.uv_layers.active
                render = next((lay.name for lay in mesh.uv_layers if lay.active_render), None)
                prev.uvs[mesh.name_full] = (layer.name, buf, active.name if active else None, render)
            for mat in [slot.material for slot in ob.material_slots] + _instance_hook_materials(ob):
                if mat is None or mat.node_tree is None or mat.name_full in prev.hooks:
                    continue
                ours = [n for n in mat.node_tree.nodes if TAG in n.keys()]
                tex = next((n for n in ours if n.bl_idname == "ShaderNodeTexImage"), None)
                uvn = next((n for n in ours if n.bl_idname == "ShaderNodeUVMap"), None)
                if tex is None or tex.image is None or uvn is None:
                    continue
                light = any(n.bl_idname == "ShaderNodeMix" and n.data_type == 'RGBA' for n in ours)
                regions = any(n.bl_idname == "ShaderNodeAttribute" for n in ours)
                instances = any(n.bl_idname == "ShaderNodeAttribute" and n.attribute_type == 'INSTANCER' for n in ours)
                prev.hooks[mat.name_full] = (tex.image.name, uvn.uv_map, 'LIGHT' if light else 'COMBINED', regions,
                                             instances)
        return prev

    def _release_images(self):
        for name, (_, fake) in self.images.items():
            img = bpy.data.images.get(name)
            if img is not None:
                img.use_fake_user = fake
        for groups in self.carries.values():
            for name, fake, _mod in groups:
                ng = bpy.data.node_groups.get(name)
                if ng is not None:
                    ng.use_fake_user = fake
        for name, fake in self.default_fake.items():
            mat = bpy.data.materials.get(name)
            if mat is not None:
                mat.use_fake_user = fake

    def restore(self):
        """Put the set-aside bake back (the new one's UVs, hooks and images already removed)."""
        for name, (path, _) in self.images.items():
            img = bpy.data.images.get(name)
            if img is not None and img.packed_file is None:   # packed ones were never touched
                img.filepath_raw = path
                img.reload()
        for mesh_name, (layer_name, buf, active, render) in self.uvs.items():
            mesh = bpy.data.meshes.get(mesh_name)
            if mesh is None:
                continue
            layer = mesh.uv_layers.get(layer_name) or mesh.uv_layers.new(name=layer_name, do_init=False)
            set_uvs(mesh, layer.name, buf)
            mesh[UV_TAG] = layer.name
            if active is not None and mesh.uv_layers.get(active) is not None:
                mesh.uv_layers.active = mesh.uv_layers[active]
            if render is not None and mesh.uv_layers.get(render) is not None:
                mesh.uv_layers[render].active_render = True
        done = set()
        for ob_name, specs in self.defaults.items():
            ob = bpy.data.objects.get(ob_name)
            if ob is not None and ob.data is not None:
                if ob.data.name_full in done:       # a mesh's slots are filled once
                    specs = {k: v for k, v in specs.items() if k != "mesh"}
                done.add(ob.data.name_full)
                _restore_default_material(ob, specs)
        for mat_name, (image, uv_name, bake_type, regions, instances) in self.hooks.items():
            mat, img = bpy.data.materials.get(mat_name), bpy.data.images.get(image)
            if mat is not None and img is not None:
                hook_material(mat, img, uv_name, bake_type, regions, instances)
        for ob_name, keys in self.regions.items():
            ob = bpy.data.objects.get(ob_name)
            if ob is not None:
                for key, value in keys.items():
                    ob[key] = value
        for ob_name, groups in self.carries.items():
            ob = bpy.data.objects.get(ob_name)
            for name, _fake, mod_name in groups:
                ng = bpy.data.node_groups.get(name)
                if ob is not None and ng is not None:
                    ob.modifiers.new(mod_name, 'NODES').node_group = ng
        for ob_name, image in self.pointers.items():
            ob, img = bpy.data.objects.get(ob_name), bpy.data.images.get(image)
            if ob is not None and img is not None:
                ob.radiosity.lightmap = img
        self._release_images()

    def discard(self):
        """The new bake stands: the set-aside images lose their fake user, unused ones go."""
        self._release_images()
        for img in [i for i in bpy.data.images if TAG in i.keys()]:
            if img.users == 0:
                bpy.data.images.remove(img)
        _drop_unused_carry_data()
        _drop_unused_default_materials()


def apply_lightmaps(context, export_info, solution, props, result=None, settings=None, paths=None,
                    progress=None, cancel=None, blend_path=None, force_files=False):
    """Bake (if ``result`` is None) and write lightmaps into the file; returns report lines.

    export_info : radiosity_addon.export.ExportInfo of the bake. solution : core.Solution.
    props : scene.radiosity. result / settings / paths : from ``bake_texels`` / ``lightmap_settings``
    / ``write_files`` when the caller ran them already (e.g. bake_texels on the worker thread).
    blend_path : the .blend the result will be saved as (default: the open file; the batch command
    passes its output file): it owns the files (``Owner``) and places a relative Output Folder.
    force_files : write files even where the bake would pack the images (``storage``).
    Raises BakeError on what the user can fix (budget, unwritable folder); nothing in the file
    or the folder changes before every EXR is written, and a failure after that removes what this
    call added and puts the previous bake back, files and .blend (``_PreviousLightmaps``): all or
    nothing. progress(fraction, message) gets the write-back
    steps before that point only (it may raise core.Cancelled to stop).
    """
    core, lm = _lightmap_core()
    scene = solution.scene
    pairs = _baked_objects(export_info, scene)
    notes = _not_baked_notes(export_info, scene, {oid for oid, _ in pairs})
    targets = [ob for _, ob in pairs] + instancer_objects(export_info)
    if not pairs:
        raise _error("Nothing to bake into lightmaps: no included mesh object of its own (instances, "
                     "curves and linked data cannot get a UV map) receives light")
    if settings is None:
        settings = lightmap_settings(context, export_info, props, scene)
    reuse = bool(getattr(props, "reuse_lightmap_uv", False))

    # The texels (pure core) unless the caller baked them already.
    if result is None:
        uvs = existing_uvs(export_info, scene, pairs) if reuse else None
        try:
            result = bake_texels(solution, settings, export_info, uvs, progress, cancel)
        except core.InputError as exc:
            raise _error(f"Lightmaps: {exc}") from None
    notes += list(result.warnings)

    # Files first, under temporary names: nothing changes unless every EXR was written. Packed
    # images are written the same way into a temporary folder, and packed from there.
    staged = None
    owner = this_owner(context, blend_path)
    where = storage(props, owner.blend, force_files)
    packed_as, scratch = None, None
    if paths is None:
        folder = where.folder
        if where.mode == 'PACK':
            scratch = folder = tempfile.mkdtemp(prefix="radiosity-lightmaps-")
        try:
            staged = stage_files(result, folder, export_info, progress=progress, owner=owner,
                                 preview=bool(getattr(props, "lightmap_preview", False)) and scratch is None)
        except BaseException:
            if scratch is not None:
                shutil.rmtree(scratch, ignore_errors=True)
            raise
        paths = staged.paths
        if scratch is not None:
            shown = where.display_folder.replace("\\", "/")
            packed_as = [shown.rstrip("/") + "/" + os.path.basename(p) for p in paths]
    previous = None                 # set once the .blend is about to change
    try:
        if progress is not None:
            progress(1.0, "write-back: updating the .blend file")     # the last moment to cancel
        if staged is not None:
            try:
                staged.commit()
            except OSError as exc:
                raise _error(f"Could not write the lightmaps into {staged.folder}: {exc}") from None
        previous = _PreviousLightmaps.take(targets)
        lines, images = _write_back(export_info, result, settings, pairs, paths, reuse, packed_as)
        notes += lines
    except BaseException as exc:
        if previous is not None:
            clear_lightmaps(targets)                   # what this call added
        if staged is not None:
            staged.rollback()                          # the previous files back
        if previous is not None:
            try:
                previous.restore()                     # and the previous bake in the .blend
            except Exception as again:  # noqa: BLE001 - the first error is the one to report
                exc.add_note(f"putting the previous lightmaps back failed too ({type(again).__name__}: {again}); "
                             f"their files are intact: bake again or Clear Results")
        raise
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    previous.discard()
    _settle_names(images, image_names(result, export_info))
    _settle_carry_names([ob for _, ob in pairs])
    if staged is not None:
        staged.finish()
    # (The stages' seconds are summed over the threads that ran them: the wall time is the bake's.)
    seconds = result.stats.get("seconds", {})
    total = result.stats.get("wall_seconds", sum(seconds.values()) if seconds else 0.0)
    if packed_as is not None:
        where_text = f"{where.reason}; File > External Data > Unpack Resources writes them to {where.display_folder}"
    else:
        where_text = f"written to {os.path.dirname(paths[0]) if paths else '?'} (files of {owner.describe()})"
    notes.append(f"Lightmaps: {len(paths)} image(s), {result.stats.get('texels', 0):,} texels, "
                 f"{total:.1f} s, {where_text}")
    notes.append(object_summary(export_info, scene, pairs, getattr(result, "regions", None) or {}))
    return notes


def object_summary(info, scene, pairs, regions):
    """One report line: what each exported object got, by kind (the panel's words, ``plan``)."""
    kinds = {"lightmap": [], "shared region": [], "instance region": [], "lightmap (evaluated mesh)": [],
             "shadow only": []}
    baked = {oid for oid, _ in pairs}
    instances, placed = {}, {}
    by_nodes = node_instance_oids(info)
    for oid, exp in enumerate(info.objects):
        if getattr(exp, "is_light", False):
            continue
        if oid in baked and oid in by_nodes:
            gn = by_nodes[oid]
            if oid == gn.oids[0]:
                kinds["instance region"].append(f"{gn.instancer} (its {len(gn.oids)} geometry-node instances)")
            continue
        if oid in baked and exp.is_instance:
            key = f"{exp.name} ({exp.instancer})"
            placed[key] = placed.get(key, 0) + 1
            if placed[key] == 1:
                kinds["instance region"].append(key)
            continue
        if oid in baked:
            kind = ("shared region" if oid in regions else
                    "lightmap (evaluated mesh)" if getattr(exp, "modified", False) else "lightmap")
            kinds[kind].append(exp.name)
        elif exp.is_instance:
            instances.setdefault(exp.instancer, []).append(exp.name)
        else:
            kinds["shadow only"].append(exp.name)
    kinds["shadow only"] += [f"{who} (its geometry-node instances)" if set(names) == {who} else
                             f"{who} (instances of {', '.join(sorted(set(names)))})" for who, names in instances.items()]
    kinds["instance region"] = [f"{k[:-1]}, {placed[k]} instances)" if placed.get(k, 1) > 1 else k
                                for k in kinds["instance region"]]
    parts = [f"{kind}: {', '.join(names)}" for kind, names in kinds.items() if names]
    return "Objects: " + "; ".join(parts)


def _not_baked_notes(info, scene, baked=()):
    """One report line per reason an exported object gets no lightmap (instances, curves, linked
    data, topology-changing modifiers), naming the objects."""
    reasons = {}
    why_not = instance_sets(info).why_not
    for oid, exp in enumerate(info.objects):
        if exp.writable or getattr(exp, "is_light", False) or getattr(exp, "modified", False) or oid in baked:
            continue
        rows = slice(exp.tri_start, exp.tri_end)
        if not (scene.receives_light[rows] & scene.valid[rows]).any():
            continue
        why = exp.why_not_writable or f"'{exp.name}' has no mesh of its own"
        if oid in why_not:
            why = f"{why}, {why_not[oid]}"
        owner = bpy.data.objects.get(exp.instancer or "") if exp.is_instance else None
        by_nodes = owner is not None and owner.type != 'EMPTY'
        count, _ = reasons.get(why, (0, by_nodes))
        reasons[why] = (count + 1, by_nodes)
    notes = []
    for why, (count, by_nodes) in reasons.items():
        times = f" ({count} instances)" if count > 1 else ""
        if by_nodes and "geometry-node instances" not in why:       # objects a node tree instances
            fix = ("to bake them as they are, realise them (a Realize Instances node, or Object > Convert > "
                   "Mesh)")
        elif "geometry-node instances" in why:
            fix = ("to bake them, realise them (a Realize Instances node, or Object > Convert > Mesh), or let the "
                   "node tree instance one mesh it makes itself (then each instance gets its own region)")
        elif "instance" in why:
            fix = "to bake it, make it real first (Object > Apply > Make Instances Real)"
        elif "modifiers" in why:
            fix = "apply the modifiers to bake it"
        elif "linked" in why:
            fix = "make it local to bake it"
        else:
            fix = "convert it to a mesh to bake it"
        notes.append(f"{why}{times}: it casts shadows and reflects light in the bake but gets no lightmap; {fix} "
                     f"(or bake Color Attributes > Element Mesh)")
    return notes


def _write_back(export_info, result, settings, pairs, paths, reuse, packed_as=None):
    """The .blend part of ``apply_lightmaps``: replace what the last bake wrote on ``pairs``' objects
    with this result's UVs, images and material hooks. Returns (report lines, the images).
    packed_as : per image, the file path a packed image shows (None: images point at ``paths``)."""
    notes = []
    sets = instance_sets(export_info)
    clear_lightmaps([ob for _, ob in pairs] + instancer_objects(export_info))
    names = image_names(result, export_info)
    images = [_load_image(n, p, None if packed_as is None else packed_as[i])
              for i, (n, p) in enumerate(zip(names, paths))]
    layout = result.unwrap
    depsgraph = bpy.context.evaluated_depsgraph_get() if any(
        getattr(export_info.objects[oid], "modified", False) for oid, _ in pairs) else None
    regions = getattr(result, "regions", None) or {}
    region_images = {layout.object_atlas[o] for o in regions if o in layout.object_atlas}
    member_regions = getattr(result, "member_regions", None) or {}
    tile_regions = getattr(result, "tile_regions", None) or {}
    placed = {oid: (k, i, j) for k in sets.collection_sets() for i, row in enumerate(sets.sets[k])
              for j, oid in enumerate(row) if oid >= 0 and (k, i) in tile_regions}
    by_nodes = node_instance_oids(export_info)
    on_real = sets.on_real or {}
    instance_images = {layout.object_atlas[o] for o in list(placed) + list(by_nodes) + list(on_real)
                       if o in layout.object_atlas}
    bake_type = settings.bake_type
    hooked, written_meshes = {}, {}
    node_tiles, node_members = {}, {}     # geometry-nodes instancer: {instance index: tile}, {member names}
    for oid, ob in pairs:
        if oid not in layout.object_atlas:
            notes.append(f"{ob.name}: not in the lightmap layout; skipped")
            continue
        if oid in by_nodes:
            continue                    # written below, through their instancer's node tree
        if oid in on_real:
            continue                    # below: a tile mapping its object's region onto its own
        exp = export_info.objects[oid]
        mesh_name = ob.data.name_full
        region = regions.get(oid)
        uv_name = None
        if getattr(exp, "modified", False):
            uv_name, conflicts = carry_uvs(ob, exp, layout, oid, depsgraph)
            notes.append(f"{ob.name}: its modifiers change its topology: baked as shown (the evaluated mesh, "
                         f"{exp.tri_end - exp.tri_start:,} triangles); the lightmap UVs reach it through the "
                         f"'{CARRY_NAME}' Geometry Nodes modifier at the end of its stack (its mesh is untouched)")
        elif mesh_name in written_meshes:
            if oid in placed:
                k, i, j = placed[oid]
                notes.append(f"{ob.name} (instance from '{sets.instancers[k][i]}'): its own region of "
                             f"'{names[layout.object_atlas[oid]]}' (tile {i + 1} of {len(sets.sets[k])})")
            elif region is not None:
                notes.append(f"{ob.name}: linked duplicate of {written_meshes[mesh_name]} (mesh '{ob.data.name}'): "
                             f"its own region of '{names[layout.object_atlas[oid]]}'")
            else:
                notes.append(f"{ob.name}: shares its mesh with {written_meshes[mesh_name]}, whose lightmap UVs it "
                             f"shows")
        else:
            uv_name, conflicts = write_uvs(ob, exp, layout, oid, reuse, region)
            written_meshes[mesh_name] = ob.name
            if oid in placed:
                k, i, j = placed[oid]
                notes.append(f"{ob.name} (instance from '{sets.instancers[k][i]}'): mesh '{ob.data.name}' laid out "
                             f"once; each instance its own region of '{names[layout.object_atlas[oid]]}' (tile {i + 1} "
                             f"of {len(sets.sets[k])}, through the instancer's "
                             f"{INST_SCALE_KEY} / {INST_OFFSET_KEY})")
            elif region is not None:
                notes.append(f"{ob.name}: mesh '{ob.data.name}' shared by linked duplicates: one lightmap UV layout, "
                             f"each object its own region of '{names[layout.object_atlas[oid]]}'")
            if conflicts:
                notes.append(f"{ob.name}: {conflicts} face corners lie on a lightmap chart border inside a polygon; "
                             f"triangulate the mesh for exact lightmap UVs there")
        image = images[layout.object_atlas[oid]]
        if layout.object_atlas[oid] in region_images:
            # Every object an image with regions serves reads its own scale and offset; an instanced
            # object its region of its collection's tile, each instancer its tile.
            r = region if region is not None else (1.0, 1.0, 0.0, 0.0)
            if oid in placed:
                k, i, j = placed[oid]
                r = member_regions[(k, j)]
                name, index = sets.placements[k][i]
                t = tile_regions[(k, i)]
                if index is None:           # an empty's collection instance: its custom properties
                    owner = bpy.data.objects[name]
                    owner[INST_SCALE_KEY] = (float(t[0]), float(t[1]), 1.0)
                    owner[INST_OFFSET_KEY] = (float(t[2]), float(t[3]), 0.0)
                    if hasattr(owner, "radiosity"):
                        owner.radiosity.lightmap = image
                else:                       # a geometry-node instance: its instance domain, below
                    node_tiles.setdefault(name, {})[index] = t
                    node_members.setdefault(name, set()).add(ob.name)
            ob[SCALE_KEY] = (float(r[0]), float(r[1]), 1.0)
            ob[OFFSET_KEY] = (float(r[2]), float(r[3]), 0.0)
        if hasattr(ob, "radiosity"):
            ob.radiosity.lightmap = image
        uv_name = uv_name or ob.data.get(UV_TAG) or UV_NAME
        if not ob.material_slots or all(s.material is None for s in ob.material_slots):
            mat = default_material(ob)
            notes.append(f"{ob.name}: no material: the bake gave its mesh the material '{mat.name}' (a grey "
                         f"Diffuse BSDF of {DEFAULT_GREY}, what Cycles renders without one) to show its lightmap; "
                         f"Clear removes it")
        for slot in ob.material_slots:
            mat = slot.material
            if mat is None:
                continue
            if mat.name_full in hooked:
                if hooked[mat.name_full][0] != image.name:
                    notes.append(f"{mat.name}: shared by objects with different lightmaps; it shows the one of "
                                 f"{hooked[mat.name_full][1]} (bake them into one image: Shared Atlas)")
                continue
            hooked[mat.name_full] = (image.name, ob.name, uv_name)
            if not hook_material(mat, image, uv_name, bake_type, layout.object_atlas[oid] in region_images,
                                 layout.object_atlas[oid] in instance_images):
                notes.append(f"{mat.name}: not a node material; lightmap not shown")
    for k, gn in enumerate(sets.nodes or ()):
        if gn is not None:
            notes += _write_node_instances(k, gn, export_info, layout, regions, member_regions, tile_regions,
                                           images, names, hooked, bake_type)
    # Instances of an object that is in the scene itself: duplicates of it, each region reached
    # from the object's own region (its Object attributes) through its instance's tile.
    for oid, (real, (name, index)) in on_real.items():
        exp = export_info.objects[oid]
        if oid not in regions or real not in regions:
            notes.append(f"{exp.name} (instance from '{name}'): not laid out as a region of '{exp.name}' (Reuse "
                         f"Lightmap UVs lays out no instances); skipped")
            continue
        own, mine = np.asarray(regions[real], np.float64), np.asarray(regions[oid], np.float64)
        scale = mine[:2] / own[:2]
        tile = np.r_[scale, mine[2:] - own[2:] * scale]
        where = name if index is None else f"{name} #{index}"
        notes.append(f"{exp.name} (instance from '{where}'): a linked duplicate of '{exp.name}' itself, its own "
                     f"region of '{names[layout.object_atlas[oid]]}' (through the tile of its instance)")
        if index is None:
            owner = bpy.data.objects[name]
            owner[INST_SCALE_KEY] = (float(tile[0]), float(tile[1]), 1.0)
            owner[INST_OFFSET_KEY] = (float(tile[2]), float(tile[3]), 0.0)
        else:
            node_tiles.setdefault(name, {})[index] = tile
            node_members.setdefault(name, set()).add(exp.name)
    for name, tiles_at in node_tiles.items():
        owner = bpy.data.objects[name]
        n = int(sets.node_counts[name])
        tiles = np.zeros((n, 4))
        tiles[np.fromiter(tiles_at, np.int64)] = list(tiles_at.values())
        store_instance_regions(owner, n, tiles, members=sorted(node_members[name]))
        notes.append(f"{name}: {len(tiles_at)} of its {n} geometry-node instances (of "
                     f"{', '.join(sorted(node_members[name]))}) each get their own region (the instance attributes "
                     f"{INST_SCALE_KEY} / {INST_OFFSET_KEY}, stored by the '{NODES_NAME}' Geometry Nodes modifier at "
                     f"the end of its stack, read by the members' materials as Instancer attributes)")
    return notes, images


def _write_node_instances(k, gn, info, layout, regions, member_regions, tile_regions, images, names, hooked,
                          bake_type):
    """The write-back of instance set ``k``, the geometry-node instances ``gn``: their UVs and
    regions through ``store_instance_regions``, and the hooks of their materials. Returns report
    lines."""
    owner = bpy.data.objects[gn.instancer]
    first = gn.oids[0]
    count = f"{len(gn.oids)} geometry-node instance{'s' if len(gn.oids) > 1 else ''}"
    if first not in layout.object_atlas or first not in regions or (k, 0) not in member_regions \
            or any((k, i) not in tile_regions for i in range(len(gn.oids))):
        return [f"{owner.name}: its {count} are not in the lightmap layout (Reuse Lightmap UVs lays out no "
                f"instances); skipped"]
    image = images[layout.object_atlas[first]]
    # The UV map name the material's hook reads, unless the instanced mesh has an attribute of it.
    uv_name = next((hooked[m][2] for m in gn.materials if m in hooked), None) or UV_NAME
    if uv_name in gn.attributes:
        return [f"{owner.name}: the mesh its {count} instance already has an attribute '{uv_name}'; they get no "
                f"lightmap (rename it)"]
    # Where the hook's Object attributes (the owner's own region; identity when it has none) take
    # the stored UVs: to the mesh's place in its tile. The tile of each instance is its own.
    if SCALE_KEY not in owner.keys():
        owner[SCALE_KEY], owner[OFFSET_KEY] = (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)
    own_scale, own_offset = np.asarray(owner[SCALE_KEY][:2]), np.asarray(owner[OFFSET_KEY][:2])
    unit, _ = loop_uvs(info.objects[first], layout, gn.n_loops, regions[first])
    m = np.asarray(member_regions[(k, 0)], np.float64)
    uv = (unit * m[:2] + m[2:] - own_offset) / own_scale
    tiles = np.zeros((gn.n_instances, 4))
    tiles[np.asarray(gn.index)] = [tile_regions[(k, i)] for i in range(len(gn.oids))]
    notes = []
    set_material = None
    if gn.needs_material:
        set_material = _default_material_named(f"{NODE_PREFIX} Default {owner.name} Instances")
        gn.materials = [set_material.name]
        notes.append(f"{owner.name}: the mesh its {count} instance has no material: the bake's instance modifier "
                     f"gives it '{set_material.name}' (a grey Diffuse BSDF of {DEFAULT_GREY}, what Cycles renders "
                     f"without one) to show their lightmap; Clear removes it")
    store_instance_regions(owner, gn.n_instances, tiles, gn.n_loops, uv, uv_name, gn.materials,
                           set_material=set_material)
    for name in gn.materials:
        mat = bpy.data.materials.get(name)
        if mat is None:
            continue
        if name in hooked:
            if hooked[name][0] != image.name:
                notes.append(f"{name}: shared by objects with different lightmaps; it shows the one of "
                             f"{hooked[name][1]}, not that of the instances of {owner.name}")
            continue
        hooked[name] = (image.name, owner.name, uv_name)
        if not hook_material(mat, image, uv_name, bake_type, True, True):
            notes.append(f"{name}: not a node material; lightmap not shown")
    notes.append(f"{owner.name}: {count} of one mesh, laid out once; each instance its own region of "
                 f"'{names[layout.object_atlas[first]]}' (through the instance attributes {INST_SCALE_KEY} / "
                 f"{INST_OFFSET_KEY}, stored by the '{NODES_NAME}' Geometry Nodes modifier at the end of its stack)")
    return notes
