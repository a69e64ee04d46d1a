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
duplicates, the objects of instanced collections and the geometry-node instances of one mesh a
node tree makes each get their own region of one layout of the shared mesh (``core.regions``;
Object and Instancer attributes in the hook), and objects whose modifiers change the topology get
their UVs through a Geometry Nodes modifier at the end of the stack. Other instances (particles,
geometry-node instances of objects, nested ones), linked data, curves and text cast shadows and
reflect light in the bake like everything else, but get no lightmap; the report names each of
them and says why and what to do.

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

    sets : [[[object id or -1 per member] per instancer] per collection], then one set per
    geometry-nodes instancer (``nodes``): [[object id] per instance]. instancers / members : the
    bpy object names in the same order (for a geometry-nodes set: '<instancer> #<instance index>'
    and the instancer's name). eligible : the object ids in them. why_not : {object id: reason}
    for instances that get none. nodes : [NodeInstances or None] per set (None: a collection)."""

    sets: list
    instancers: list
    members: list
    eligible: set
    why_not: dict
    nodes: list = None

    def collection_sets(self):
        """The indices of the collection-instance sets."""
        return [k for k, n in enumerate(self.nodes or [None] * len(self.sets)) if n is None]


@dataclass
class NodeInstances:
    """The geometry-node instances of one instancer that get lightmap regions.

    instancer : the object whose Geometry Nodes make them. oids : (n,) exported object ids, and
    index : (n,) the top-level instance index of each in the instancer's evaluated geometry (its
    instance domain has ``n_instances``). n_loops : face corners of the one mesh they all
    instance. materials : names of the materials that mesh shows. attributes : the names of that
    mesh's attributes (a lightmap UV map never takes one of them)."""

    instancer: str
    oids: list
    index: list
    n_instances: int
    n_loops: int
    materials: list
    attributes: list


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
        mats = list(dict.fromkeys(mat.name for mat in ref.mesh.materials if mat is not None))
        if not mats:
            refuse("the mesh they instance has no material (a Set Material node gives it one), so nothing "
                   "would show their lightmap")
            continue
        out[name] = NodeInstances(name, list(oids), index, n, loops.pop(), mats,
                                  [a.name for a in ref.mesh.attributes if a.name not in ours])
    return out


def instance_sets(info):
    """The ``InstanceSets`` of an export (computed once, reading bpy: call it first on the main
    thread). A collection instance gets a region when its instancer is an empty instancing a
    collection, the instanced object is a local mesh whose modifiers keep its topology, no
    non-instance object of the bake uses that object or its mesh, and each instancer places each
    object once (not through nested instancing)."""
    cached = getattr(info, "_lightmap_instance_sets", None)
    if cached is not None:
        return cached
    real_objects = {exp.name for exp in info.objects if not exp.is_instance}
    real_meshes = set()
    for exp in info.objects:
        if not exp.is_instance and exp.data_name:
            real_meshes.add(exp.data_name)
    by_coll, why_not, seen, by_nodes = {}, {}, {}, {}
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
            reason = ("an object its Geometry Nodes instance (only a mesh the node tree makes itself gets a region "
                      "per instance)")
        elif owner is None or owner.type != 'EMPTY' or owner.instance_type != 'COLLECTION' or coll is None:
            reason = "not a collection instance"
        elif ob is None or ob.type != 'MESH' or ob.library is not None or ob.data.library is not None:
            reason = "not a local mesh"
        elif exp.n_loops != len(ob.data.loops):
            reason = f"the modifiers of '{ob.name}' change its topology"
        elif ob.name in real_objects or ob.data.name_full in real_meshes:
            reason = f"'{ob.name}' (or its mesh) is also in the scene itself"
        elif ob.name not in coll.all_objects:
            reason = "a nested instance"
        if reason:
            why_not[oid] = reason
            continue
        key = (owner.name, ob.name)
        if key in seen:
            why_not[oid] = why_not[seen[key]] = "a nested instance"
            continue
        seen[key] = oid
        by_coll.setdefault(coll.name_full, {})[key] = oid
    # A mesh has one UV map: instanced objects that share a mesh (with each other) get no region.
    mesh_of = {}
    for pairs in by_coll.values():
        for (_owner, name), _oid in pairs.items():
            mesh_of.setdefault(bpy.data.objects[name].data.name_full, set()).add(name)
    for pairs in by_coll.values():
        for (_owner, name), oid in pairs.items():
            if len(mesh_of[bpy.data.objects[name].data.name_full]) > 1:
                why_not[oid] = "its mesh is shared by other instanced objects"
    sets, instancers, members, eligible, nodes = [], [], [], set(), []
    for coll, pairs in by_coll.items():
        pairs = {k: o for k, o in pairs.items() if o not in why_not}
        if not pairs:
            continue
        owners = sorted({k[0] for k in pairs})
        obs = sorted({k[1] for k in pairs})
        sets.append([[pairs.get((i, m), -1) for m in obs] for i in owners])
        instancers.append(owners)
        members.append(obs)
        nodes.append(None)
        eligible.update(pairs.values())
    # Geometry-node instances: each instance one tile of its instancer's set (one member: the mesh).
    for name, gn in _node_instances(info, by_nodes, why_not).items():
        order = np.argsort(gn.index, kind="stable")
        gn.oids = [gn.oids[i] for i in order]
        gn.index = [gn.index[i] for i in order]
        sets.append([[o] for o in gn.oids])
        instancers.append([f"{name} #{k}" for k in gn.index])
        members.append([name])
        nodes.append(gn)
        eligible.update(gn.oids)
    result = InstanceSets(sets, instancers, members, eligible, why_not, nodes)
    info._lightmap_instance_sets = result
    return result


def instancer_objects(info):
    """The instancer objects of the instances that get regions (``instance_sets``): collection
    instancers, and the objects whose Geometry Nodes make instances."""
    sets = instance_sets(info)
    out = [bpy.data.objects[n] for k in sets.collection_sets() for n in sets.instancers[k]
           if bpy.data.objects.get(n) is not None]
    return out + [bpy.data.objects[gn.instancer] for gn in sets.nodes or () if gn is not None]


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
    for oid, ob in pairs:
        if oid in nodes:             # their UVs live in the node tree's geometry, not in a mesh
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
    that share one mesh (``ExportedObject.data_name``) with the same triangles, in export order, and
    the set of those whose transform mirrors (their triangle corners run the other way)."""
    by_mesh = {}
    for oid in (range(len(info.objects)) if objects is None else objects):
        exp = info.objects[oid]
        if exp.writable and not exp.is_instance and not exp.is_light and exp.data_name:
            by_mesh.setdefault(exp.data_name, []).append(int(oid))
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


def store_instance_regions(owner, gn, uv, uv_name, tiles):
    """Give the geometry-node instances of ``owner`` their lightmap UVs and regions, the user's
    modifiers and data untouched: a Geometry Nodes modifier added at the end of the stack stores,
    on the Instances component only (Separate Components; the owner's own mesh passes as it was),

    - the UV map ``uv_name`` (2D vector on the face corners) of the one mesh they instance, by
      corner index: ``uv`` (n_loops, 2), what the hook's Object attributes (the owner's region)
      take to the mesh's place in its tile;
    - ``INST_SCALE_KEY`` = (su, sv, 1) and ``INST_OFFSET_KEY`` = (ou, ov, 0) on the Instance
      domain, by instance index: ``tiles`` (n_instances, 4) (scale u, v, offset u, v), each
      instance's tile of the atlas, which the hook reads with Attribute nodes of type Instancer.

    The values come from a hidden helper mesh of points (Object Info -> Sample Index -> Store
    Named Attribute). Returns the modifier."""
    n = max(int(gn.n_loops), int(gn.n_instances))
    mesh = bpy.data.meshes.new(f"{NODES_NAME} {owner.name}")
    mesh[TAG] = 1
    mesh.vertices.add(n)
    values = {"uv": np.zeros((n, 3)), "scale": np.zeros((n, 3)), "offset": np.zeros((n, 3))}
    values["uv"][:gn.n_loops, :2] = uv
    values["scale"][:gn.n_instances, :2] = tiles[:, :2]
    values["scale"][:gn.n_instances, 2] = 1.0
    values["offset"][:gn.n_instances, :2] = tiles[:, 2:]
    for key, v in values.items():
        mesh.attributes.new(key, 'FLOAT_VECTOR', 'POINT').data.foreach_set(
            "vector", np.ascontiguousarray(v, np.float32).ravel())
    helper = bpy.data.objects.new(f"{NODES_NAME} {owner.name}", mesh)
    helper[TAG] = 1
    ng = bpy.data.node_groups.new(f"{NODES_NAME} {owner.name}", 'GeometryNodeTree')
    ng[TAG] = 1
    ng[NODES_KEY] = "\n".join(gn.materials)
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
    for k, (key, name, data_type, domain) in enumerate((("uv", uv_name, 'FLOAT2', 'CORNER'),
                                                       ("scale", INST_SCALE_KEY, 'FLOAT_VECTOR', 'INSTANCE'),
                                                       ("offset", INST_OFFSET_KEY, 'FLOAT_VECTOR', 'INSTANCE'))):
        attr, sample, store = _store_sampled(nodes, links, info, index, geometry, key, name,
                                             'POINT', data_type, domain)
        geometry = store.outputs["Geometry"]
        for j, node in enumerate((attr, sample, store)):
            node.location = (400 + 200 * j, -250 * k)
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


def _load_image(name, path, packed_as=None):
    """A float image datablock showing exactly the EXR at ``path`` (linear).

    packed_as : None for an image that points at ``path``; else the file path to show for an
    image packed into the .blend (``path`` is then a temporary file). A packed image, or one that
    replaces a packed one, is always a new datablock (the previous one stays as it was until the
    write-back succeeded: ``_settle_names`` gives the new one its name then)."""
    img = bpy.data.images.get(name)
    if packed_as is None and img is not None and TAG in img.keys() and img.packed_file is None:
        img.filepath = bpy.path.relpath(path) if bpy.data.filepath else path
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
            img.filepath = bpy.path.relpath(path)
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
    """The objects a lightmap bake of ``scene`` can have written on: its objects and the objects of
    the collections they instance (their instances get regions)."""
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

    @classmethod
    def take(cls, objects):
        prev = cls()
        for img in bpy.data.images:
            if TAG in img.keys():
                prev.images[img.name] = (img.filepath, img.use_fake_user)
                img.use_fake_user = True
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

    def restore(self):
        """Put the set-aside bake back (the new one's UVs, hooks and images already removed)."""
        for name, (path, _) in self.images.items():
            img = bpy.data.images.get(name)
            if img is not None and img.packed_file is None:   # packed ones were never touched
                img.filepath = path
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
    seconds = result.stats.get("seconds", {})
    total = sum(seconds.values()) if seconds else 0.0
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
    instances = {}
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
            kinds["instance region"].append(f"{exp.name} ({exp.instancer})")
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
        reasons[why] = reasons.get(why, 0) + 1
    notes = []
    for why, count in reasons.items():
        times = f" ({count} instances)" if count > 1 else ""
        if "geometry-node instances" in why:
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
    instance_images = {layout.object_atlas[o] for o in list(placed) + list(by_nodes) if o in layout.object_atlas}
    bake_type = settings.bake_type
    hooked, written_meshes = {}, {}
    for oid, ob in pairs:
        if oid not in layout.object_atlas:
            notes.append(f"{ob.name}: not in the lightmap layout; skipped")
            continue
        if oid in by_nodes:
            continue                    # written below, through their instancer's node tree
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
                owner = bpy.data.objects[sets.instancers[k][i]]
                t = tile_regions[(k, i)]
                owner[INST_SCALE_KEY] = (float(t[0]), float(t[1]), 1.0)
                owner[INST_OFFSET_KEY] = (float(t[2]), float(t[3]), 0.0)
                if hasattr(owner, "radiosity"):
                    owner.radiosity.lightmap = image
            ob[SCALE_KEY] = (float(r[0]), float(r[1]), 1.0)
            ob[OFFSET_KEY] = (float(r[2]), float(r[3]), 0.0)
        if hasattr(ob, "radiosity"):
            ob.radiosity.lightmap = image
        uv_name = uv_name or ob.data.get(UV_TAG) or UV_NAME
        if not ob.material_slots or all(s.material is None for s in ob.material_slots):
            notes.append(f"{ob.name}: no material, so the lightmap is not shown in the viewport")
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
    store_instance_regions(owner, gn, uv, uv_name, tiles)
    notes = []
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
