"""Results back into Blender for the Color Attributes target, and removal of everything bakes added.

Two ways to write (``scene.radiosity.vertex_mode``):
- 'MESH_VERTICES': a FLOAT_COLOR attribute ``Radiosity`` at the CORNER domain of each object's
  own mesh, from ``sol.triangle_corner_values`` through ``ExportInfo`` loop indices; it becomes
  the active and render colour so it shows in the viewport.
- 'ELEMENT_MESH': a new object ``<name>_radiosity`` per baked object from ``sol.element_mesh``
  (element resolution, world-space vertices, POINT-domain ``Radiosity``), in the collection
  ``Radiosity Results``; the original stays untouched.

Bookkeeping: a bake marks what it created, and only that is ever removed or replaced:
- a mesh whose ``Radiosity`` attribute a bake created carries ``mesh["radiosity_attribute"]``
  (the attribute's name) and the active/render colour names it replaced, to restore on clear;
- result objects and their meshes carry ``["radiosity_result"]``, the results collection carries
  it with the scene's name (each scene has its own; clearing one scene leaves the others').
A ``Radiosity`` attribute the user made (no marker) is never overwritten: that object is skipped
with a note.
"""

from __future__ import annotations

import numpy as np

import bpy

from .export import RESULT_KEY

ATTRIBUTE = "Radiosity"
ATTR_KEY = "radiosity_attribute"
PREV_ACTIVE_KEY = "radiosity_prev_active_color"
PREV_RENDER_KEY = "radiosity_prev_render_color"
COLLECTION = "Radiosity Results"


def quantity_of(bake_type):
    """The Solution quantity for a bake type: LIGHT -> 'incoming' (H), COMBINED -> 'radiance'."""
    return 'incoming' if bake_type == 'LIGHT' else 'radiance'


# --- Removing what bakes added -----------------------------------------------------------------

def _scene_meshes(scene):
    seen = {}
    for ob in scene.objects:
        if ob.type == 'MESH' and ob.data is not None:
            seen[ob.data.name_full] = ob.data
    return list(seen.values())


def remove_vertex_attribute(mesh):
    """Remove the bake's attribute from ``mesh`` and restore the user's active/render colours."""
    if ATTR_KEY not in mesh.keys():
        return False
    name = mesh[ATTR_KEY]
    attr = mesh.color_attributes.get(name)
    if attr is not None:
        mesh.color_attributes.remove(attr)
    colours = mesh.color_attributes
    prev_active = mesh.get(PREV_ACTIVE_KEY, "")
    prev_render = mesh.get(PREV_RENDER_KEY, "")
    if prev_active and colours.get(prev_active) is not None:
        colours.active_color_name = prev_active
    if prev_render and colours.get(prev_render) is not None:
        _set_render_colour(colours, prev_render)
    for key in (ATTR_KEY, PREV_ACTIVE_KEY, PREV_RENDER_KEY):
        if key in mesh.keys():
            del mesh[key]
    return True


def _is_results_collection(coll, scene):
    """A results collection of ``scene`` (the marker holds the scene's name)."""
    return coll.get(RESULT_KEY) == scene.name_full


def remove_result_objects(scene):
    """Remove the objects, meshes and collection an Element Mesh bake of ``scene`` created.

    Returns the number of objects removed. Results of other scenes are left alone.
    """
    objects = [ob for ob in scene.objects if RESULT_KEY in ob.keys()]
    for ob in objects:
        _remove_result_object(ob)
    # A result mesh whose object was never made (a write that failed between the two).
    for mesh in [m for m in bpy.data.meshes if RESULT_KEY in m.keys() and m.users == 0]:
        bpy.data.meshes.remove(mesh)
    _remove_empty_results_collections(scene)
    return len(objects)


def _remove_result_object(ob):
    """Remove a result object, and its mesh once nothing else uses it."""
    mesh = ob.data
    bpy.data.objects.remove(ob, do_unlink=True)
    if mesh is not None and mesh.users == 0 and RESULT_KEY in mesh.keys():
        bpy.data.meshes.remove(mesh)


def _remove_empty_results_collections(scene):
    for coll in [c for c in bpy.data.collections if _is_results_collection(c, scene)]:
        if len(coll.all_objects) == 0 and len(coll.children) == 0:
            bpy.data.collections.remove(coll)


def clear_vertex_results(scene):
    """Remove all Color Attributes outputs (both modes) of earlier bakes. Returns (meshes, objects)."""
    meshes = sum(1 for mesh in _scene_meshes(scene) if remove_vertex_attribute(mesh))
    objects = remove_result_objects(scene)
    return meshes, objects


# --- Writing -----------------------------------------------------------------------------------

def _set_render_colour(colours, name):
    """Make ``name`` the render colour attribute (the camera icon in the UI)."""
    try:
        colours.default_color_name = name
    except (AttributeError, TypeError):
        pass


def _make_active(mesh, attr_name):
    colours = mesh.color_attributes
    colours.active_color_name = attr_name
    _set_render_colour(colours, attr_name)


def write_mesh_vertices(context, info, solution, bake_type):
    """MESH_VERTICES: a CORNER FLOAT_COLOR attribute per writable object. Returns report lines."""
    notes = []
    values = np.asarray(solution.triangle_corner_values(quantity=quantity_of(bake_type)), np.float64)
    values = np.nan_to_num(np.maximum(values, 0.0), nan=0.0, posinf=0.0)
    done = {}
    written = 0
    for eo in info.objects:
        if not eo.writable:
            if not eo.is_light:
                notes.append(f"'{eo.name}' not written: {eo.why_not_writable}; use Write To: Element Mesh")
            continue
        ob = bpy.data.objects.get(eo.name)
        if ob is None or ob.type != 'MESH':
            notes.append(f"'{eo.name}' not written: the object is gone")
            continue
        mesh = ob.data
        if mesh.name_full in done:
            notes.append(f"'{eo.name}' shares its mesh with '{done[mesh.name_full]}': its colours show "
                         f"'{done[mesh.name_full]}''s light (Write To: Element Mesh gives each its own)")
            continue
        existing = mesh.color_attributes.get(ATTRIBUTE)
        if existing is not None and mesh.get(ATTR_KEY) != ATTRIBUTE:
            notes.append(f"'{eo.name}' not written: its mesh already has a '{ATTRIBUTE}' attribute the bake "
                         f"did not make (rename it to bake here)")
            continue
        if len(mesh.loops) != eo.n_loops:
            notes.append(f"'{eo.name}' not written: its mesh changed since the export")
            continue
        done[mesh.name_full] = eo.name
        # One colour per face corner; corners of skipped triangles stay black.
        colours = np.zeros((len(mesh.loops), 4), np.float32)
        colours[:, 3] = 1.0
        vals = values[eo.tri_start:eo.tri_end]
        colours[eo.loop_indices.reshape(-1), :3] = vals.reshape(-1, 3)
        if existing is None:
            mesh[PREV_ACTIVE_KEY] = mesh.color_attributes.active_color_name or ""
            mesh[PREV_RENDER_KEY] = getattr(mesh.color_attributes, "default_color_name", "") or ""
        elif existing.data_type != 'FLOAT_COLOR' or existing.domain != 'CORNER':
            mesh.color_attributes.remove(existing)
            existing = None
        attr = existing or mesh.color_attributes.new(ATTRIBUTE, 'FLOAT_COLOR', 'CORNER')
        mesh[ATTR_KEY] = attr.name
        attr.data.foreach_set("color", colours.ravel())
        _make_active(mesh, attr.name)
        mesh.update()
        written += 1
    notes.insert(0, f"Wrote '{ATTRIBUTE}' on {written} mesh{'es' if written != 1 else ''}")
    return notes


def _results_collection(scene):
    coll = next((c for c in bpy.data.collections if _is_results_collection(c, scene)), None)
    if coll is None:
        coll = bpy.data.collections.new(COLLECTION)
        coll[RESULT_KEY] = scene.name_full
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def _new_mesh(name, positions, faces, values):
    """A mesh from (N, 3) positions, (F, 3) triangles and (N, 3) POINT colours, via foreach_set."""
    mesh = bpy.data.meshes.new(name)
    mesh[RESULT_KEY] = 1                 # first: a failure below still leaves it to the clearing
    N, F = len(positions), len(faces)
    mesh.vertices.add(N)
    mesh.vertices.foreach_set("co", positions.astype(np.float32).ravel())
    mesh.loops.add(3 * F)
    mesh.loops.foreach_set("vertex_index", faces.astype(np.int32).ravel())
    mesh.polygons.add(F)
    mesh.polygons.foreach_set("loop_start", (3 * np.arange(F)).astype(np.int32))
    mesh.polygons.foreach_set("loop_total", np.full(F, 3, np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(F, bool))
    mesh.update(calc_edges=True)
    mesh.validate(clean_customdata=False)
    attr = mesh.color_attributes.new(ATTRIBUTE, 'FLOAT_COLOR', 'POINT')
    rgba = np.ones((N, 4), np.float32)
    rgba[:, :3] = values
    attr.data.foreach_set("color", rgba.ravel())
    _make_active(mesh, attr.name)
    mesh[RESULT_KEY] = 1
    return mesh


def write_element_meshes(context, info, solution, bake_type):
    """ELEMENT_MESH: one new object per baked object at element resolution. Returns report lines."""
    positions, faces, values, face_triangle = solution.element_mesh(quantity=quantity_of(bake_type))
    positions = np.asarray(positions, np.float64)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    values = np.nan_to_num(np.maximum(np.asarray(values, np.float64), 0.0), nan=0.0, posinf=0.0)
    face_triangle = np.asarray(face_triangle, np.int64)
    # Which exported object each face belongs to.
    owner = np.full(info.n_triangles, -1, np.int64)
    for k, eo in enumerate(info.objects):
        owner[eo.tri_start:eo.tri_end] = k
    face_owner = owner[face_triangle]
    coll = _results_collection(context.scene)
    order = np.argsort(face_owner, kind="stable")
    bounds = np.searchsorted(face_owner[order], np.arange(len(info.objects) + 1))
    made = 0
    for k, eo in enumerate(info.objects):
        sel = order[bounds[k]:bounds[k + 1]]
        if len(sel) == 0 or eo.is_light:
            continue
        f = faces[sel]
        used, inverse = np.unique(f, return_inverse=True)
        base = f"{eo.instancer}.{eo.name}" if eo.is_instance else eo.name
        mesh = _new_mesh(f"{base}_radiosity", positions[used], inverse.reshape(-1, 3), values[used])
        ob = bpy.data.objects.new(f"{base}_radiosity", mesh)
        ob[RESULT_KEY] = 1
        if hasattr(ob, "radiosity"):
            ob.radiosity.include = False
        coll.objects.link(ob)
        made += 1
    return [f"Added {made} element mesh{'es' if made != 1 else ''} to the '{coll.name}' collection"]


class _PreviousResults:
    """The Color Attributes outputs of earlier bakes, set aside while a new bake writes its own.

    ``take`` copies every bake-made attribute (values, type, domain, markers, and whether it was
    the active and render colour) and moves the result objects' marker aside, so the new write's
    clearing leaves them (they stay where they are, under their names, until the write is done);
    ``restore`` puts the attributes and markers back after the new write failed and was removed;
    ``discard`` deletes the set-aside objects after it succeeded and gives the new ones their
    names back (they were made while the old ones held them: 'Floor_radiosity.001').
    """

    ASIDE = "radiosity_result_previous"

    def __init__(self, scene):
        self.scene = scene
        self.attributes = []
        self.objects = []

    @classmethod
    def take(cls, scene):
        prev = cls(scene)
        for mesh in _scene_meshes(scene):
            if ATTR_KEY not in mesh.keys():
                continue
            colours = mesh.color_attributes
            attr = colours.get(mesh[ATTR_KEY])
            if attr is None:
                continue
            buf = np.empty(len(attr.data) * 4, np.float32)
            attr.data.foreach_get("color", buf)
            prev.attributes.append(dict(
                mesh=mesh, name=attr.name, data_type=attr.data_type, domain=attr.domain, values=buf,
                props={k: mesh[k] for k in (ATTR_KEY, PREV_ACTIVE_KEY, PREV_RENDER_KEY) if k in mesh.keys()},
                active=colours.active_color_name == attr.name,
                render=getattr(colours, "default_color_name", None) == attr.name))
        for ob in [ob for ob in scene.objects if RESULT_KEY in ob.keys()]:
            ob[cls.ASIDE] = ob[RESULT_KEY]
            del ob[RESULT_KEY]
            prev.objects.append(ob)
        return prev

    def restore(self):
        for ob in self.objects:
            ob[RESULT_KEY] = ob[self.ASIDE]
            del ob[self.ASIDE]
        for a in self.attributes:
            mesh = a["mesh"]
            attr = mesh.color_attributes.new(a["name"], a["data_type"], a["domain"])
            attr.data.foreach_set("color", a["values"])
            for k, v in a["props"].items():
                mesh[k] = v
            if a["active"]:
                mesh.color_attributes.active_color_name = attr.name
            if a["render"]:
                _set_render_colour(mesh.color_attributes, attr.name)
            mesh.update()

    def discard(self):
        for ob in self.objects:
            _remove_result_object(ob)
        _remove_empty_results_collections(self.scene)
        for ob in [ob for ob in self.scene.objects if RESULT_KEY in ob.keys()]:
            for block in (ob, ob.data):
                base, dot, num = block.name.rpartition(".")
                if dot and num.isdigit() and len(num) == 3:
                    block.name = base           # Blender keeps the suffix if the name is taken


def write_vertex_colors(context, info, solution, props):
    """Replace the Color Attributes outputs of earlier bakes with this solution's. Returns notes.

    All or nothing: if the write fails, what it added is removed and the earlier bake's outputs
    are put back as they were, then the error propagates.
    """
    scene = context.scene
    previous = _PreviousResults.take(scene)
    try:
        clear_vertex_results(scene)
        if props.vertex_mode == 'ELEMENT_MESH':
            notes = write_element_meshes(context, info, solution, props.bake_type)
        else:
            notes = write_mesh_vertices(context, info, solution, props.bake_type)
    except BaseException:
        clear_vertex_results(scene)
        previous.restore()
        raise
    previous.discard()
    return notes
