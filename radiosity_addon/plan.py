"""What a bake will do to each object, before it runs: for the panel (``RADIOSITY_PT_bake_objects``).

``bake_plan(context)`` reads the scene's objects (no export, no evaluation: it runs while the panel
draws) and returns one ``PlanItem`` per object the bake sees, saying what it will get and why:

- ``LIGHTMAP``: a lightmap of its own on its own mesh's ``Lightmap`` UV map;
- ``SHARED_REGION``: a linked duplicate (its mesh is shared with other baked objects): the mesh is
  laid out once and the object gets its own region of the image (per-object scale and offset);
- ``MODIFIED``: its modifiers change its topology: baked on the evaluated mesh (what the viewport
  shows), the UVs reaching it through a Geometry Nodes modifier at the end of its stack;
- ``INSTANCE_REGION``: a collection instancer whose instanced objects (nested instances
  followed) are local meshes that are not in the scene themselves, each placed once per instance:
  each instance gets its own region (the object's region of the collection's tile, the
  instancer's tile of the image); the others it places are named with why not;
- ``INSTANCES``: any other collection instancer (its instances are in the solve, get no lightmap);
- an object whose Geometry Nodes make instances says in its reason whether they get regions of
  their own (``node_instances``: instances of one mesh the tree makes, or of objects and
  collections, by the same rules as collection instances) or why not;
- a mesh without a material says the bake gives it its own grey one;
- ``COLOR_ATTRIBUTE`` / ``ELEMENT_MESH``: the Color Attributes target's two ways;
- ``SHADOW_ONLY``: in the solve (casts shadows, reflects light) but gets no result.

The bake's report says what each object got afterwards (``lightmap_apply.apply_lightmaps``); the
panel's list is the same rules read from the objects' settings and the view layer's evaluated
meshes as they are (a modifier that keeps the topology, such as geometry nodes that only add
instances, leaves a plain lightmap).
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy

from .export import _visible
from .lightmap_apply import collection_leaves, reference_leaves

GEOMETRY_TYPES = {'MESH', 'CURVE', 'SURFACE', 'FONT', 'META'}
# Modifiers that (can) change the face corners of a mesh; the others keep the topology.
TOPOLOGY_MODIFIERS = {'ARRAY', 'BEVEL', 'BOOLEAN', 'BUILD', 'DECIMATE', 'EDGE_SPLIT', 'MASK', 'MIRROR',
                      'MULTIRES', 'NODES', 'REMESH', 'SCREW', 'SKIN', 'SOLIDIFY', 'SUBSURF', 'TRIANGULATE',
                      'WELD', 'WIREFRAME', 'EXPLODE', 'FLUID', 'OCEAN', 'PARTICLE_INSTANCE'}

LIGHTMAP, SHARED_REGION, MODIFIED, INSTANCES, COLOR_ATTRIBUTE, ELEMENT_MESH, SHADOW_ONLY, INSTANCE_REGION = (
    "LIGHTMAP", "SHARED_REGION", "MODIFIED", "INSTANCES", "COLOR_ATTRIBUTE", "ELEMENT_MESH", "SHADOW_ONLY",
    "INSTANCE_REGION")
LABELS = {LIGHTMAP: "lightmap", SHARED_REGION: "shared region", MODIFIED: "lightmap (evaluated mesh)",
          INSTANCE_REGION: "instance regions",
          INSTANCES: "instances: shadow only", COLOR_ATTRIBUTE: "colour attribute",
          ELEMENT_MESH: "element mesh", SHADOW_ONLY: "shadow only"}
ICONS = {INSTANCE_REGION: 'OUTLINER_OB_GROUP_INSTANCE', LIGHTMAP: 'IMAGE_DATA', SHARED_REGION: 'LINKED', MODIFIED: 'MODIFIER', INSTANCES: 'OUTLINER_OB_GROUP_INSTANCE',
         COLOR_ATTRIBUTE: 'GROUP_VCOL', ELEMENT_MESH: 'MESH_DATA', SHADOW_ONLY: 'GHOST_ENABLED'}


@dataclass
class PlanItem:
    """One object: ``kind`` (one of the constants above), ``reason`` in words."""

    name: str
    kind: str
    reason: str

    @property
    def label(self):
        return LABELS[self.kind]


def _included(ob):
    rs = getattr(ob, "radiosity", None)
    return rs is None or rs.include


def _receives(ob):
    rs = getattr(ob, "radiosity", None)
    return rs is None or rs.receives_light


def _changes_topology(ob, depsgraph=None):
    """The modifiers of ``ob`` that may change its face corners ([] if none, or if the evaluated mesh
    of ``depsgraph`` shows they do not)."""
    mods = [m for m in ob.modifiers if m.type in TOPOLOGY_MODIFIERS and m.show_viewport and m.show_render
            and not (m.type == 'NODES' and m.node_group is not None and "radiosity_lightmap" in m.node_group.keys())]
    if mods and depsgraph is not None and ob.type == 'MESH' and ob.data is not None:
        try:
            ev = ob.evaluated_get(depsgraph).data     # the evaluated mesh (already there: no evaluation)
        except (RuntimeError, ReferenceError):
            return mods
        if ev is not None and (len(ev.vertices), len(ev.loops), len(ev.polygons)) == \
                (len(ob.data.vertices), len(ob.data.loops), len(ob.data.polygons)):
            return []
    return mods


def _members(leaves, real, depsgraph, alone=False):
    """Which instanced objects get a region per placement: ([names], [(name, why)]) for
    ``leaves`` {object name: times one placement places it}; ``real`` : the names (and mesh
    names) of the objects the bake sees in the scene itself; ``alone`` : every placement places
    one object only (then one that is also in the scene itself gets regions as its linked
    duplicates). The rules of ``lightmap_apply.instance_sets``."""
    fits, left = [], []
    meshes = {}
    for name in leaves:
        o = bpy.data.objects.get(name)
        if o is not None and o.type == 'MESH' and o.data is not None:
            meshes.setdefault(o.data.name_full, []).append(name)
    for name, count in sorted(leaves.items()):
        o = bpy.data.objects.get(name)
        if o is None or o.type != 'MESH' or o.library is not None or o.data.library is not None:
            why = "not a local mesh"
        elif count > 1:
            why = (f"placed {count} times by each instance (nested instances): a shader reads one value per "
                   f"top-level instance")
        elif _changes_topology(o, depsgraph):
            why = "its modifiers change its topology"
        elif alone and name in real and _receives(o):
            fits.append(name)
            continue
        elif name in real or o.data.name_full in real:
            why = ("it (or its mesh) is also in the scene itself, and its instances place other objects too"
                   if name in real else "its mesh is also in the scene itself")
        elif len(meshes[o.data.name_full]) > 1:
            why = "its mesh is shared by other instanced objects"
        else:
            fits.append(name)
            continue
        left.append((name, why))
    return fits, left


def _left_text(left):
    return "; ".join(f"{name}: shadow only ({why})" for name, why in left)


def node_instances(ob, depsgraph, real=frozenset()):
    """(count, reason, members, note): the geometry-node instances the evaluated ``ob`` holds; why
    they (or some of the objects they place) get no regions ('' when all do); the names of the
    objects that get a region per instance ([] for instances of a mesh the node tree makes,
    which get them when ``reason`` is ''); and what the bake adds for them ('' or the material it
    gives a mesh without one). ``real`` : the names of the objects and meshes the bake
    sees in the scene itself. See ``lightmap_apply.instance_sets``, which also matches them to the
    export."""
    if depsgraph is None or not any(m.type == 'NODES' for m in ob.modifiers):
        return 0, "", [], ""
    try:
        geometry = ob.evaluated_get(depsgraph).evaluated_geometry()
    except (RuntimeError, ReferenceError, AttributeError):
        return 0, "", [], ""
    points = geometry.instances_pointcloud()
    n = 0 if points is None else len(points.points)
    if n == 0:
        return 0, "", [], ""
    refs = list(geometry.instance_references())
    made = [r for r in refs if not isinstance(r, bpy.types.ID) and getattr(r, "mesh", None) is not None]
    if not made:
        # Instances of objects and collections (Object Info / Collection Info): their objects'
        # meshes carry the UVs, each instance its tile.
        leaves, alone = {}, True
        for ref in refs:
            found, problem = reference_leaves(ref)
            if problem:
                return n, problem, [], ""
            alone &= len(found) == 1
            for name, count in found.items():
                leaves[name] = max(leaves.get(name, 0), count)
        fits, left = _members(leaves, real, depsgraph, alone)
        if not fits:
            return n, _left_text(left) or "they place no mesh object", [], ""
        return n, _left_text(left), fits, ""
    if len(refs) != 1:
        return n, "instances of several different geometries (a mesh the node tree makes and others)", [], ""
    ref = refs[0]
    nested = ref.instances_pointcloud()
    if nested is not None and len(nested.points) > 0:
        return n, "nested instances inside the mesh its node tree makes", [], ""
    if not any(m is not None and "radiosity_lightmap" not in m.keys() for m in ref.mesh.materials):
        return n, "", [], ("the mesh they instance has no material: the bake's instance modifier gives it its own "
                           "grey one (what Cycles renders without one); Clear removes it")
    return n, "", [], ""


def bake_plan(context):
    """[PlanItem] for the visible, included geometry and collection-instancing objects of the view
    layer, in name order."""
    scene = context.scene
    props = scene.radiosity
    view_layer = context.view_layer
    depsgraph = getattr(view_layer, "depsgraph", None)
    images = props.target == 'IMAGE_TEXTURES'
    obs = [ob for ob in view_layer.objects if _visible(ob, view_layer) and _included(ob)
           and "radiosity_result" not in ob.keys()
           and (ob.type in GEOMETRY_TYPES or (ob.instance_type == 'COLLECTION' and ob.instance_collection))]
    # What the bake sees in the scene itself (instanced objects that are also there get no region).
    real = {o.name for o in obs if o.type in GEOMETRY_TYPES}
    real |= {o.data.name_full for o in obs if o.type == 'MESH' and o.data is not None}
    # Baked objects per mesh, to find linked duplicates.
    users = {}
    for ob in obs:
        if ob.type == 'MESH' and ob.data is not None and _receives(ob) and not _changes_topology(ob, depsgraph):
            users.setdefault(ob.data.name_full, []).append(ob.name)
    items = []
    for ob in sorted(obs, key=lambda o: o.name):
        if ob.instance_type == 'COLLECTION' and ob.instance_collection is not None and ob.type == 'EMPTY':
            coll = ob.instance_collection
            n = len(coll.all_objects)
            if not images and props.vertex_mode == 'ELEMENT_MESH':
                items.append(PlanItem(ob.name, ELEMENT_MESH, f"instances collection '{coll.name}': each instance a "
                                                             f"new object at element resolution"))
                continue
            leaves = collection_leaves(coll)
            fits, left = _members(leaves, real, depsgraph, len(leaves) == 1)
            if images and fits:
                items.append(PlanItem(ob.name, INSTANCE_REGION, f"instances collection '{coll.name}': "
                                      f"{', '.join(fits)} each get their own region per instance "
                                      f"(Object and Instancer attributes)"
                                      + (f"; {_left_text(left)}" if left else "")))
                continue
            items.append(PlanItem(ob.name, INSTANCES, f"instances collection '{coll.name}' ({n} object"
                                  f"{'s' if n != 1 else ''}): they cast shadows and receive light in the solve but "
                                  f"get no lightmap or colour attribute"
                                  + (f" ({_left_text(left)})" if images and left else
                                     " (Blender gives a collection instance no face corners of its own)")
                                  + "; Object > Apply > Make Instances Real to bake them"))
            continue
        if not _receives(ob):
            items.append(PlanItem(ob.name, SHADOW_ONLY, "Receives Light is off: it casts shadows only"))
            continue
        if ob.type != 'MESH':
            what = f"a {ob.type.lower()}, not a mesh"
            if not images and props.vertex_mode == 'ELEMENT_MESH':
                items.append(PlanItem(ob.name, ELEMENT_MESH, f"{what}: a new object at element resolution"))
            else:
                items.append(PlanItem(ob.name, SHADOW_ONLY, f"{what}: no face corners of its own (convert it to a "
                                                            f"mesh, or Color Attributes > Element Mesh)"))
            continue
        if ob.library is not None or (ob.data is not None and ob.data.library is not None):
            items.append(PlanItem(ob.name, SHADOW_ONLY, "linked from a library: make it local to bake it"))
            continue
        mods = _changes_topology(ob, depsgraph)
        if not images:
            if props.vertex_mode == 'ELEMENT_MESH':
                items.append(PlanItem(ob.name, ELEMENT_MESH, "a new object at element resolution; the original "
                                                             "stays as it is"))
            elif mods:
                items.append(PlanItem(ob.name, SHADOW_ONLY, f"its modifiers ({', '.join(m.name for m in mods)}) "
                                                            f"may change its topology: Write To: Element Mesh bakes it"))
            elif len(users.get(ob.data.name_full, ())) > 1:
                first = users[ob.data.name_full][0]
                items.append(PlanItem(ob.name, COLOR_ATTRIBUTE if first == ob.name else SHADOW_ONLY,
                                      f"shares its mesh with {', '.join(n for n in users[ob.data.name_full] if n != ob.name)}"
                                      f": one colour attribute for all (the first's light); Write To: Element Mesh "
                                      f"gives each its own"))
            else:
                items.append(PlanItem(ob.name, COLOR_ATTRIBUTE, "a colour attribute on its own mesh"))
            continue
        # Instances its Geometry Nodes make: each its own region, or shadow only (and why).
        count, why, placed, note = node_instances(ob, depsgraph, real)
        if not count:
            extra = ""
        elif placed:
            extra = (f"; its {count} geometry-node instances each get their own region (Instancer attributes): "
                     f"{', '.join(placed)}" + (f"; {why}" if why else ""))
        elif why:
            extra = f"; its {count} geometry-node instances get no lightmap ({why})"
        else:
            extra = f"; its {count} geometry-node instances each get their own region (Instancer attributes)"
            if note:
                extra += f" ({note})"
        if all(s.material is None or "radiosity_lightmap" in s.material.keys() for s in ob.material_slots):
            extra += (f"; no material: the bake gives it one (a grey Diffuse BSDF, what Cycles renders without "
                      f"one) to show its lightmap; Clear removes it")
        if mods:
            items.append(PlanItem(ob.name, MODIFIED, f"its modifiers ({', '.join(m.name for m in mods)}) change its "
                                                     f"topology: baked as shown, the UVs through a modifier at the end "
                                                     f"of its stack (its mesh is untouched){extra}"))
        elif len(users.get(ob.data.name_full, ())) > 1:
            others = [n for n in users[ob.data.name_full] if n != ob.name]
            items.append(PlanItem(ob.name, SHARED_REGION, f"linked duplicate (mesh '{ob.data.name}' shared with "
                                                          f"{', '.join(others[:3])}{' ...' if len(others) > 3 else ''}): "
                                                          f"its own region of one layout{extra}"))
        else:
            items.append(PlanItem(ob.name, LIGHTMAP, f"its own mesh{extra}"))
    return items
