"""Blender scene to ``core.Scene``, once, with ``foreach_get`` (no Python loops over vertices).

What goes in: every visible mesh-like object instance of the view layer's evaluated depsgraph
(modifiers applied; curves, surfaces, text and metaballs through their evaluated mesh; collection
and geometry-node instances with their own world transforms), whose ``object.radiosity.include``
is on. Hidden objects (eye or camera icon off), excluded collections and earlier bake results
are left out. Mirrored instances (negative determinant) get their winding flipped so that the
normals point where Blender shows them.

Materials give one reflectance and emission per triangle: Principled BSDF Base Color (an image
texture's mean colour when it is textured, reported in ``ExportInfo.notes``), Emission Color x
Emission Strength, Emission shader nodes, Diffuse BSDF, Mix/Add shaders; no material gives
Blender's default grey 0.8. Lights and the world come from ``light_convert`` (another module of
the add-on); without it lights are left out with a warning.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import bpy

from . import get_core, optional_module

GEOMETRY_TYPES = {'MESH', 'CURVE', 'SURFACE', 'FONT', 'META'}
DEFAULT_REFLECTANCE = (0.8, 0.8, 0.8)  # Blender's default surface (no material)
RESULT_KEY = "radiosity_result"  # custom property on datablocks a bake created (see apply.py)
_NO_ID = 2 ** 31 - 1             # an unused entry of DepsgraphObjectInstance.persistent_id


@dataclass
class ExportedObject:
    """One exported object instance and where its triangles went.

    name : the bpy object's name (for an instance: the instanced object's name).
    tri_start, tri_end : its triangles are scene rows [tri_start, tri_end).
    loop_indices : (n, 3) int, the mesh loop (face corner) of each triangle corner, in the
        evaluated mesh; equal to the original mesh's loops when ``writable``.
    polygon_index : (n,) int, the mesh polygon of each triangle.
    writable : True when results can be written onto the original object's own mesh (a real,
        local mesh object whose modifiers keep its topology); False for instances, linked data,
        curves/text and topology-changing modifiers.
    is_instance : an instance from a collection, particles or geometry nodes.
    instancer : the name of the object that made the instance (None if not an instance).
    matrix_world : (4, 4) float, the transform applied to its vertices.
    n_loops : loops of the evaluated mesh. why_not_writable : the reason, in words, when not
        ``writable``. is_light : triangles a lamp became (from light_convert).
    data_name : ``name_full`` of the original object's data (mesh) ('' for lamps): objects with
        the same data and ``writable`` are linked duplicates (their triangles are the same mesh
        triangles in the same order).
    modified : a local mesh object whose modifiers change its topology: its triangles are the
        evaluated mesh's (what the user sees), ``loop_indices`` its loops; results reach it through
        the end of its modifier stack (``lightmap_apply``), never through the original mesh.
    persistent_id : an instance's ``DepsgraphObjectInstance.persistent_id`` without its unused
        entries (int32 max): its index at each level of instancing, the innermost first, so the
        last is its top-level instance index in the instancer (for geometry-node instances, the
        index on the instancer's instance domain; () for objects that are not instances).
    """

    name: str
    tri_start: int
    tri_end: int
    loop_indices: np.ndarray
    polygon_index: np.ndarray
    writable: bool
    is_instance: bool = False
    instancer: str | None = None
    matrix_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    n_loops: int = 0
    why_not_writable: str = ""
    is_light: bool = False
    data_name: str = ""
    modified: bool = False
    persistent_id: tuple = ()


@dataclass
class ExportInfo:
    """What ``export_scene`` did, for write-back and the report.

    objects : list of ExportedObject, in scene row order (object_id = index in this list; lights
        that became triangles are included with ``writable`` False).
    n_nonfinite : triangles skipped because a vertex had NaN or inf coordinates.
    n_triangles : rows of the scene.
    notes : report lines for the user (textured colours, unsupported nodes, skipped lights).
    n_lights : singular lights (point, spot, sun) passed to the core; has_sky : the world counts.
    """

    objects: list = field(default_factory=list)
    n_nonfinite: int = 0
    n_triangles: int = 0
    notes: list = field(default_factory=list)
    n_lights: int = 0
    has_sky: bool = False

    def note(self, text):
        if text not in self.notes:
            self.notes.append(text)


class ExportError(Exception):
    """Nothing usable to export; the message says what the user can change."""


# --- Materials -------------------------------------------------------------------------------

def _srgb_to_linear(c):
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


# Colour spaces whose pixel values are linear already (Blender's OCIO names, 4.5 and 5.0).
_LINEAR_SPACES = ("Linear Rec.709", "Linear", "Working Space", "Linear DCI-P3 D65", "Linear CIE-XYZ E",
                  "Linear CIE-XYZ D65", "Non-Color", "Raw", "Generic Data", "Linear Rec.2020",
                  "Linear FilmLight E-Gamut", "ACEScg", "ACES2065-1")
_SRGB_SPACES = ("sRGB", "sRGB - Texture", "Rec.1886", "Gamma 2.2 Rec.709", "Display P3")


def image_linear(image, warn=None):
    """(H, W, 4) float32 linear RGBA of an image's pixels, row 0 at v = 0 (None if it has no pixels).

    Byte images hold display-encoded values in ``image.pixels``: each pixel is converted to linear
    on its own (as Cycles does before it filters or averages), by the image's colour space: sRGB
    (and the other display spaces, approximated by sRGB: ``warn`` gets a line) or linear / Non-Color
    (as they are). Float images are linear already (Blender converts them when it loads them).
    """
    w, h = image.size[:2]
    channels = image.channels
    if w == 0 or h == 0 or channels < 1:
        return None
    buf = np.empty(w * h * channels, np.float32)
    image.pixels.foreach_get(buf)
    px = buf.reshape(h, w, channels)
    if channels == 1:
        px = np.repeat(px, 3, axis=2)
    if px.shape[2] == 3:
        px = np.concatenate([px, np.ones((h, w, 1), np.float32)], axis=2)
    px = np.ascontiguousarray(px[:, :, :4], np.float32)
    space = image.colorspace_settings.name
    if not image.is_float and space not in _LINEAR_SPACES:
        if space not in _SRGB_SPACES and warn is not None:
            warn(f"the image '{image.name}' is in the colour space '{space}', which the bake reads as sRGB")
        px[:, :, :3] = _srgb_to_linear(px[:, :, :3]).astype(np.float32)
    return px


def _image_mean(image):
    """Mean linear RGB of an image's pixels (None if it has no pixels): every pixel converted to
    linear first, then averaged (a 0.15 / 0.8 sRGB checker: 0.311, not the 0.19 of converting the
    mean)."""
    px = image_linear(image)
    if px is None:
        return None
    return px[:, :, :3].astype(np.float64).mean(axis=(0, 1))


def _upstream(socket):
    """The node feeding ``socket`` (through reroutes), or None."""
    while socket.is_linked:
        link = socket.links[0]
        node = link.from_node
        if node.type != 'REROUTE':
            return node, link.from_socket
        socket = node.inputs[0]
    return None, None


# The material lines of each scene's last export ({scene name: [str]}), for the Materials panel.
LAST_MATERIAL_REPORT: dict = {}


def _material_report_lines(info):
    """The report lines about materials and their textures (one per material; per object where
    an object cannot take its materials' textures)."""
    return [n for n in info.notes if n.startswith("Material '") or "textures" in n or "normal map" in n]


def check_materials(context):
    """Read the materials of every included, visible object as the export does (no bake);
    returns the report lines and keeps them for the Materials panel."""
    info = ExportInfo()
    reader = _MaterialReader(info)
    depsgraph = context.evaluated_depsgraph_get()
    seen = set()
    for inst in depsgraph.object_instances:
        ob = inst.object.original
        if ob.type not in GEOMETRY_TYPES or not _visible(ob, depsgraph.view_layer):
            continue
        rs = getattr(ob, "radiosity", None)
        if rs is not None and not rs.include:
            continue
        for slot in ob.material_slots:
            if slot.material is not None and slot.material.name_full not in seen:
                seen.add(slot.material.name_full)
                reader.material(slot.material)
    lines = _material_report_lines(info)
    LAST_MATERIAL_REPORT[context.scene.name_full] = lines
    return lines


def _textures_module():
    import importlib
    return importlib.import_module(get_core().__name__ + ".textures")


class _Unfollowable(Exception):
    """A node the per-point evaluation cannot follow: (node label, what it feeds)."""


_MIX_BLENDS = ("MIX", "MULTIPLY", "ADD", "SUBTRACT", "SCREEN", "DARKEN", "LIGHTEN", "DIFFERENCE")


class _MaterialReader:
    """Each material as a ``core.textures.Material`` (expressions evaluated per point) and its
    one-value fallback (reflectance (3,), emission (3,)), read once and cached.

    What is followed per point: Image Texture nodes (by UV Map, Texture Coordinate UV /
    Generated / Object, Mapping of Point, Texture or Vector type), RGB and Value nodes, Mix
    (colour) and MixRGB nodes of the blends in ``core.textures.Mix``, Math nodes of
    ``core.textures.Math`` on factors; shaders: Principled BSDF (Base Color, Metallic,
    Transmission Weight, Alpha, Emission Color x Strength, IOR), Diffuse, Emission, Transparent,
    Glass and Refraction BSDFs, Mix and Add shaders (a connected Mix factor too). Anything else
    gives one report line per material naming the node, and the value it falls back to.
    """

    def __init__(self, info):
        self.info = info
        self.cache = {}
        self.images = {}
        self.tx = _textures_module()
        self.problems = {}          # material name -> [what could not be followed]
        self.normals = {}           # material name -> core.textures.NormalMap

    def __call__(self, mat):
        """(reflectance (3,), emission (3,)) of a material: its fallback values."""
        if mat is None:
            return np.array(DEFAULT_REFLECTANCE), np.zeros(3)
        m = self.material(mat)
        albedo, emit, _ = m.fallback()
        return albedo, emit

    def material(self, mat):
        """The ``core.textures.Material`` of a bpy material (cached by name)."""
        key = mat.name_full
        if key not in self.cache:
            self.problems[mat.name] = []
            self.cache[key] = self._read(mat)
            if self.problems[mat.name]:
                self.info.note(f"Material '{mat.name}': " + "; ".join(dict.fromkeys(self.problems[mat.name])))
        return self.cache[key]

    def _problem(self, mat, text):
        self.problems.setdefault(mat.name, []).append(text)

    def _read(self, mat):
        tx = self.tx
        uses_nodes = mat.node_tree is not None and (bpy.app.version >= (5, 0, 0) or mat.use_nodes)
        if not uses_nodes:
            return tx.Material(mat.name, albedo=tx.Const(np.clip(np.array(mat.diffuse_color[:3], float), 0, 1)))
        outputs = [n for n in mat.node_tree.nodes if n.type == 'OUTPUT_MATERIAL']
        active = [n for n in outputs if n.is_active_output and n.target in ('ALL', 'CYCLES')]
        out = (active or [n for n in outputs if n.is_active_output] or outputs or [None])[0]
        if out is None:
            self._problem(mat, "no Material Output, so the default grey")
            return tx.Material(mat.name, albedo=tx.Const(DEFAULT_REFLECTANCE))
        node, _ = _upstream(out.inputs['Surface'])
        if node is None:
            return tx.Material(mat.name)    # nothing connected renders black in Cycles
        albedo, emit, transmit = self._shader(mat, node, depth=0)
        return tx.Material(mat.name, albedo=albedo, emission=emit, transmit=transmit,
                           normal=self.normals.get(mat.name))

    # Expressions -------------------------------------------------------------------------

    def _const(self, value):
        return self.tx.Const(np.asarray(value, np.float64))

    def _one_minus(self, e):
        tx = self.tx
        return tx.Mix(e, tx.Const(np.ones(3)), tx.Const(np.zeros(3)), clamp_factor=False)

    def _times(self, a, b):
        if a is None or b is None:
            return None
        ca, cb = a.constant, b.constant
        if ca is not None and cb is not None:
            return self.tx.Const(ca * cb)
        if (ca is not None and not np.any(ca)) or (cb is not None and not np.any(cb)):
            return self.tx.Const(np.zeros(max(a.k, b.k)))
        return self.tx.Multiply(a, b)

    def _plus(self, a, b):
        if a is None:
            return b
        if b is None:
            return a
        tx = self.tx
        return tx.Mix(tx.Const(1.0), a, b, "ADD", clamp_factor=False)

    def _lerp(self, f, a, b):
        tx = self.tx
        zero = tx.Const(np.zeros(3))
        if a is None and b is None:
            return None
        return tx.Mix(f, a or zero, b or zero, "MIX")

    def _image(self, mat, node, channel, what):
        """An Image Texture node's Color or Alpha output as an expression; its mean where its
        coordinates cannot be followed."""
        tx = self.tx
        img = node.image
        if img is None:
            self._problem(mat, f"the Image Texture '{node.name}' of {what} has no image (Cycles shows magenta): "
                               f"using black")
            return tx.Const(np.zeros(3 if channel == "color" else 1))
        if img.name_full not in self.images:
            warn = []
            px = image_linear(img, warn=warn.append)
            for w in warn:
                self._problem(mat, w)
            self.images[img.name_full] = px
        px = self.images[img.name_full]
        if px is None:
            self._problem(mat, f"the image '{img.name}' of {what} has no pixels: using black")
            return tx.Const(np.zeros(3 if channel == "color" else 1))
        if channel == "alpha" and getattr(img, "alpha_mode", "STRAIGHT") == 'NONE':
            return tx.Const(1.0)
        interpolation = node.interpolation if node.interpolation in ('Closest', 'Linear') else 'Linear'
        extension = node.extension if node.extension in ('REPEAT', 'EXTEND', 'CLIP', 'MIRROR') else 'REPEAT'
        try:
            if img.source == 'TILED':
                raise _Unfollowable("UDIM tiles")
            if node.projection != 'FLAT':
                raise _Unfollowable(f"its {node.projection.lower()} projection")
            vector = self._vector(mat, node.inputs['Vector'])
        except _Unfollowable as why:
            mean = px.reshape(-1, 4).astype(np.float64).mean(axis=0)
            self._problem(mat, f"{what}: the Image Texture '{node.name}' ('{img.name}') through {why} cannot be "
                               f"evaluated per texel: using the image's mean "
                               + (f"colour ({mean[0]:.3f}, {mean[1]:.3f}, {mean[2]:.3f})" if channel == "color"
                                  else f"alpha {mean[3]:.3f}"))
            return tx.Const(mean[:3] if channel == "color" else mean[3:4])
        return tx.ImageTexture(px, vector, interpolation, extension, channel)

    def _vector(self, mat, socket):
        """Texture coordinates feeding an Image Texture's Vector input."""
        tx = self.tx
        if not socket.is_linked:
            return tx.Attribute("uv:")
        node, out = _upstream(socket)
        if node is None:
            return tx.Attribute("uv:")
        if node.type == 'UVMAP':
            return tx.Attribute("uv:" + node.uv_map)
        if node.type == 'TEX_COORD':
            if out.name == 'UV':
                return tx.Attribute("uv:")
            if out.name == 'Generated':
                return tx.Attribute("generated")
            if out.name == 'Object' and node.object is None:
                return tx.Attribute("object")
            raise _Unfollowable(f"the Texture Coordinate output '{out.name}'"
                                + (" of another object" if out.name == 'Object' else ""))
        if node.type == 'MAPPING':
            if node.vector_type == 'NORMAL':
                raise _Unfollowable(f"the Mapping node '{node.name}' of type Normal")
            for key in ('Location', 'Rotation', 'Scale'):
                if key in node.inputs and node.inputs[key].is_linked:
                    raise _Unfollowable(f"the Mapping node '{node.name}' whose {key} is connected")
            inner = self._vector(mat, node.inputs['Vector'])
            import mathutils
            loc = node.inputs['Location'].default_value if 'Location' in node.inputs else (0, 0, 0)
            rot = mathutils.Euler(node.inputs['Rotation'].default_value, 'XYZ').to_matrix().to_4x4()
            scl = mathutils.Matrix.Diagonal((*node.inputs['Scale'].default_value, 1.0))
            M = np.array(mathutils.Matrix.Translation(loc) @ rot @ scl, np.float64)
            if node.vector_type == 'TEXTURE':
                M = np.linalg.inv(M)
            return tx.Affine(inner, M, translate=node.vector_type in ('POINT', 'TEXTURE'))
        raise _Unfollowable(f"the '{node.bl_label}' node '{node.name}'")

    def _colour(self, mat, socket, what):
        """A colour input as an expression (k = 3)."""
        tx = self.tx
        if not socket.is_linked:
            return tx.Const(np.array(socket.default_value[:3], float))
        node, out = _upstream(socket)
        if node is None:
            return tx.Const(np.array(socket.default_value[:3], float))
        if node.type == 'TEX_IMAGE':
            if out.name == 'Alpha':
                a = self._image(mat, node, "alpha", what)
                return tx.Multiply(a, tx.Const(np.ones(3)))
            return self._image(mat, node, "color", what)
        if node.type == 'RGB':
            return tx.Const(np.array(out.default_value[:3], float))
        if node.type == 'VALUE':
            return tx.Const(np.full(3, float(out.default_value)))
        if node.type == 'MIX' and getattr(node, "data_type", "") == 'RGBA' and node.blend_type in _MIX_BLENDS:
            ins = {s.identifier: s for s in node.inputs}
            f = self._value(mat, ins['Factor_Float'], what)
            a = self._colour(mat, ins['A_Color'], what)
            b = self._colour(mat, ins['B_Color'], what)
            return tx.Mix(f, a, b, node.blend_type, clamp=node.clamp_result, clamp_factor=node.clamp_factor)
        if node.type == 'MIX_RGB' and node.blend_type in _MIX_BLENDS:
            f = self._value(mat, node.inputs['Fac'], what)
            a = self._colour(mat, node.inputs['Color1'], what)
            b = self._colour(mat, node.inputs['Color2'], what)
            return tx.Mix(f, a, b, node.blend_type, clamp=node.use_clamp)
        if node.type == 'VECT_MATH' and node.operation == 'MULTIPLY':
            return tx.Multiply(self._colour(mat, node.inputs[0], what), self._colour(mat, node.inputs[1], what))
        self._problem(mat, f"{what} comes from the '{node.bl_label}' node '{node.name}', which the bake cannot "
                           f"evaluate: using the socket's own colour")
        return tx.Const(np.array(socket.default_value[:3], float))

    def _value(self, mat, socket, what):
        """A factor input as an expression (k = 1)."""
        tx = self.tx
        if not socket.is_linked:
            return tx.Const(float(socket.default_value))
        node, out = _upstream(socket)
        if node is None:
            return tx.Const(float(socket.default_value))
        if node.type == 'TEX_IMAGE':
            if out.name == 'Alpha':
                return self._image(mat, node, "alpha", what)
            # A colour into a factor: Blender takes its luminance (Rec.709 weights).
            c = self._image(mat, node, "color", what)
            return tx.Luminance(c) if c.k == 3 else c
        if node.type == 'VALUE':
            return tx.Const(float(out.default_value))
        if node.type == 'MATH' and node.operation in tx.Math.OPS:
            a = self._value(mat, node.inputs[0], what)
            b = self._value(mat, node.inputs[1], what)
            return tx.Math(node.operation, a, b, clamp=node.use_clamp)
        self._problem(mat, f"{what} comes from the '{node.bl_label}' node '{node.name}', which the bake cannot "
                           f"evaluate: using its own value {float(socket.default_value):g}")
        return tx.Const(float(socket.default_value))

    def _normal(self, mat, socket):
        """A tangent-space Normal Map node on a shader's Normal input becomes the material's
        ``normal`` (``core.textures.NormalMap``); anything else there (bump, object-space maps)
        is reported and the bake shades with the mesh's own normals."""
        if socket is None or not socket.is_linked:
            return
        node, _ = _upstream(socket)
        if node is None:
            return
        why = None
        if node.type != 'NORMAL_MAP':
            why = f"the '{node.bl_label}' node '{node.name}' on Normal"
        elif node.space != 'TANGENT':
            why = f"the Normal Map '{node.name}' in {node.space.lower()} space"
        elif node.inputs['Strength'].is_linked:
            why = f"the Normal Map '{node.name}' whose Strength is connected"
        else:
            colour = self._colour(mat, node.inputs['Color'], f"the Normal Map '{node.name}'")
            if colour.constant is not None:
                return
            self.normals.setdefault(mat.name, self.tx.NormalMap(colour, node.inputs['Strength'].default_value,
                                                                "uv:" + node.uv_map))
            return
        self._problem(mat, f"{why} is not used: the bake shades with the mesh's own normals")

    def _shader(self, mat, node, depth):
        """(albedo, emission, transmit) expressions (None: zero) of a shader node, recursing
        through Mix and Add shaders."""
        tx = self.tx
        if depth > 16:
            return None, None, None
        t = node.type
        if t == 'BSDF_PRINCIPLED':
            ins = node.inputs
            base = self._colour(mat, ins['Base Color'], "Base Color")
            metal = self._value(mat, ins['Metallic'], "Metallic")
            trans = self._value(mat, ins['Transmission Weight'], "Transmission Weight") \
                if 'Transmission Weight' in ins else tx.Const(0.0)
            alpha = self._value(mat, ins['Alpha'], "Alpha") if 'Alpha' in ins else tx.Const(1.0)
            ior = float(ins['IOR'].default_value) if 'IOR' in ins else 1.5
            if 'IOR' in ins and ins['IOR'].is_linked:
                self._problem(mat, f"IOR is connected: using {ior:g}")
            self._normal(mat, ins.get('Normal'))
            dielectric = self._one_minus(metal)
            # Metal and transmission take their share away from the diffuse lobe; alpha from all.
            albedo = self._times(self._times(self._times(base, dielectric), self._one_minus(trans)), alpha)
            emit = self._times(self._times(self._colour(mat, ins['Emission Color'], "Emission Color"),
                                           self._value(mat, ins['Emission Strength'], "Emission Strength")), alpha)
            glass = self._times(self._times(base, dielectric), trans)
            if glass.constant is not None and not np.any(glass.constant):
                glass = None                                  # no transmission: opaque
            else:
                glass = self._times(self._times(glass, tx.Fresnel(ior)), alpha)
            cut = None if (alpha.constant is not None and float(alpha.constant[0]) >= 1.0) else self._one_minus(alpha)
            return albedo, emit, self._plus(cut, glass)
        if t == 'EMISSION':
            return None, self._times(self._colour(mat, node.inputs['Color'], "Emission Color"),
                                     self._value(mat, node.inputs['Strength'], "Emission Strength")), None
        if t == 'BSDF_DIFFUSE':
            self._normal(mat, node.inputs.get('Normal'))
            return self._colour(mat, node.inputs['Color'], "Diffuse Color"), None, None
        if t == 'BSDF_TRANSPARENT':
            return None, None, self._colour(mat, node.inputs['Color'], "Transparent Color")
        if t in ('BSDF_GLASS', 'BSDF_REFRACTION'):
            ior = float(node.inputs['IOR'].default_value) if 'IOR' in node.inputs else 1.5
            colour = self._colour(mat, node.inputs['Color'], f"{node.bl_label} Color")
            return None, None, self._times(colour, tx.Fresnel(ior))
        if t in ('MIX_SHADER', 'ADD_SHADER'):
            shaders = [s for s in node.inputs if s.type == 'SHADER']
            parts = []
            for s in shaders[:2]:
                up, _ = _upstream(s)
                parts.append(self._shader(mat, up, depth + 1) if up is not None else (None, None, None))
            while len(parts) < 2:
                parts.append((None, None, None))
            (a0, e0, t0), (a1, e1, t1) = parts
            if t == 'ADD_SHADER':
                return self._plus(a0, a1), self._plus(e0, e1), self._plus(t0, t1)
            f = self._value(mat, node.inputs[0], "Mix Shader factor")
            f = tx.Math("MINIMUM", tx.Math("MAXIMUM", f, tx.Const(0.0)), tx.Const(1.0))
            return self._lerp(f, a0, a1), self._lerp(f, e0, e1), self._lerp(f, t0, t1)
        if t in ('HOLDOUT', 'BSDF_GLOSSY', 'BSDF_ANISOTROPIC', 'BSDF_TRANSLUCENT'):
            self._problem(mat, f"'{node.bl_label}' has no diffuse part: it reflects nothing in the bake")
            return None, None, None
        colour = node.inputs.get('Color') or node.inputs.get('Base Color')
        self._problem(mat, f"the '{node.bl_label}' shader is not supported: "
                           f"{'using its Color input' if colour else 'using the default grey'}")
        if colour is not None and colour.type == 'RGBA':
            return self._colour(mat, colour, "Color"), None, None
        return tx.Const(DEFAULT_REFLECTANCE), None, None


def _tangent_frames(eo, ob, rows, coords, info):
    """Fill coords 'tangent:<map>' (world tangent + bitangent sign, Blender's MikkTSpace) and
    'normal' (world corner normals) for one object's rows, where normal maps need them."""
    keys = [k for k in coords if k.startswith("tangent:")]
    if not keys and "normal" not in coords:
        return
    mesh = ob.data
    loops = np.asarray(eo.loop_indices)
    M = np.asarray(eo.matrix_world, np.float64)[:3, :3]
    Mn = np.linalg.inv(M).T
    n_loops = len(mesh.loops)
    for key in keys or [None]:
        name = key[8:] if key else ""
        layer = mesh.uv_layers.get(name) if name else \
            (next((u for u in mesh.uv_layers if u.active_render), None) or mesh.uv_layers.active)
        try:
            if layer is None:
                raise RuntimeError(f"no UV map '{name or '(active render)'}'")
            mesh.calc_tangents(uvmap=layer.name)
        except RuntimeError as exc:
            info.note(f"'{eo.name}': its normal map needs tangents ({exc}): shaded with its own normals")
            continue
        try:
            t = np.empty(n_loops * 3, np.float32)
            mesh.loops.foreach_get("tangent", t)
            sign = np.empty(n_loops, np.float32)
            mesh.loops.foreach_get("bitangent_sign", sign)
            nrm = np.empty(n_loops * 3, np.float32)
            mesh.loops.foreach_get("normal", nrm)
        finally:
            mesh.free_tangents()
        if key:
            tw = t.reshape(-1, 3).astype(np.float64) @ M.T
            coords[key][rows] = np.c_[tw, sign][loops]
        if "normal" in coords:
            nw = nrm.reshape(-1, 3).astype(np.float64) @ Mn.T
            coords["normal"][rows] = nw[loops]


def _object_textures(context, scene, info, materials):
    """``scene`` again with ``core.textures.SurfaceTextures`` (per-point materials) and each
    textured triangle's reflectance / emission the mean of its texture over the triangle.

    Reads each exported object's own mesh (UV maps, material indices) by the export's loop and
    polygon indices; an object whose evaluated mesh has other loops than its own (modifiers that
    change topology, curves, text) keeps its materials' one-value fallback, with a report line.
    """
    tx = materials.tx
    T = scene.T
    mat_list, mat_index = [], {}
    material = np.full(T, -1, np.int64)
    needed = {}
    per_object = []
    for eo in info.objects:
        if eo.is_light:
            continue
        ob = bpy.data.objects.get(eo.name)
        if ob is None or ob.type != 'MESH':
            continue
        slots = [s.material for s in ob.material_slots]
        mats = [materials.material(m) if m is not None else None for m in slots]
        live = [m is not None and (m.textured or m.transparent or m.normal is not None) for m in mats]
        if not any(live):
            continue
        mesh = ob.data
        n = eo.tri_end - eo.tri_start
        if len(mesh.loops) != eo.n_loops or (n and int(np.max(eo.loop_indices)) >= len(mesh.loops)):
            info.note(f"'{eo.name}': its evaluated mesh differs from its own (modifiers), so its textures are read "
                      f"as one colour each and cut-outs as solid")
            continue
        mi = np.zeros(len(mesh.polygons), np.int32)
        mesh.polygons.foreach_get("material_index", mi)
        slot = np.clip(mi[np.asarray(eo.polygon_index)], 0, max(len(slots) - 1, 0))
        rows = np.arange(eo.tri_start, eo.tri_end)
        for k, m in enumerate(mats):
            if not live[k]:
                continue
            if m.name not in mat_index:
                mat_index[m.name] = len(mat_list)
                mat_list.append(m)
            material[rows[slot == k]] = mat_index[m.name]
        per_object.append((eo, ob, rows))
    if not mat_list:
        return scene

    # Coordinates the expressions read, per triangle corner.
    def keys(e, out):
        if e is None:
            return out
        if isinstance(e, tx.Attribute):
            out.add(e.name)
        if isinstance(e, tx.NormalMap):
            out.update({"tangent:" + e.uv[3:], "normal"})
        for attr in ("inner", "vector", "a", "b", "factor", "colour"):
            sub = getattr(e, attr, None)
            if sub is not None and not isinstance(sub, np.ndarray):
                keys(sub, out)
        return out
    for m in mat_list:
        for e in (m.albedo, m.emission, m.transmit, m.normal):
            keys(e, needed.setdefault("all", set()))
    dims = {"uv": 2, "tangent": 4}
    coords = {k: np.zeros((T, 3, dims.get(k.split(":")[0], 3))) for k in needed.get("all", ())}
    for eo, ob, rows in per_object:
        mesh = ob.data
        loops = np.asarray(eo.loop_indices)
        for key in coords:
            if key.startswith("uv:"):
                name = key[3:]
                layer = mesh.uv_layers.get(name) if name else \
                    next((u for u in mesh.uv_layers if u.active_render), None) or mesh.uv_layers.active
                if layer is None:
                    uses = [i for i, m in enumerate(mat_list) if key in keys(m.albedo, set()) | keys(m.emission, set())
                            | keys(m.transmit, set())]
                    names = sorted({mat_list[i].name for i in np.unique(material[rows]) if i in uses})
                    info.note(f"'{eo.name}': has no UV map '{name or '(active render)'}', which the textures of "
                              f"{', '.join(repr(n) for n in names)} read: each is its mean colour there")
                    material[rows[np.isin(material[rows], uses)]] = -1
                    continue
                uv = np.empty(len(mesh.loops) * 2, np.float32)
                layer.data.foreach_get("uv", uv)
                coords[key][rows] = uv.reshape(-1, 2)[loops]
            elif key.startswith("tangent:") or key == "normal":
                continue                                   # below, with the mesh's tangents
            else:
                M = np.asarray(eo.matrix_world, np.float64)
                inv = np.linalg.inv(M)
                local = scene.corners[rows] @ inv[:3, :3].T + inv[:3, 3]
                if key == "generated":
                    loc = np.array(mesh.texspace_location, np.float64)
                    size = np.maximum(np.abs(np.array(mesh.texspace_size, np.float64)), 1e-12)
                    local = (local - (loc - size)) / (2.0 * size)
                coords[key][rows] = local
        _tangent_frames(eo, ob, rows, coords, info)
    textures = tx.SurfaceTextures(material, mat_list, coords)
    refl, emit, _ = textures.triangle_means(scene)
    return get_core().Scene(scene.positions, scene.triangles, np.clip(refl, 0, 1), np.maximum(emit, 0),
                            object_id=scene.object_id, two_sided=scene.two_sided, casts_shadows=scene.casts_shadows,
                            receives_light=scene.receives_light, lights=scene.lights, sky=scene.sky,
                            textures=textures)


# --- Geometry --------------------------------------------------------------------------------

def _mesh_arrays(mesh):
    """Vertices (V, 3) and loop-triangle arrays of an evaluated mesh, via foreach_get."""
    mesh.calc_loop_triangles()
    V = len(mesh.vertices)
    T = len(mesh.loop_triangles)
    co = np.empty(V * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    tv = np.empty(T * 3, np.int32)
    tl = np.empty(T * 3, np.int32)
    tp = np.empty(T, np.int32)
    tm = np.empty(T, np.int32)
    tris = mesh.loop_triangles
    tris.foreach_get("vertices", tv)
    tris.foreach_get("loops", tl)
    tris.foreach_get("polygon_index", tp)
    tris.foreach_get("material_index", tm)
    return dict(co=co.reshape(V, 3).astype(np.float64), tv=tv.reshape(T, 3), tl=tl.reshape(T, 3), tp=tp,
                tm=tm, n_vertices=V, n_loops=len(mesh.loops), n_polygons=len(mesh.polygons))


def _is_result(ob):
    return RESULT_KEY in ob.keys() or (ob.data is not None and RESULT_KEY in ob.data.keys())


def _visible(ob, view_layer):
    """The user sees the object in the viewport and in renders."""
    try:
        shown = ob.visible_get(view_layer=view_layer)
    except (RuntimeError, TypeError):
        shown = not ob.hide_get()
    return shown and not ob.hide_render


def _writable_reason(orig, arrays):
    """Why the original object's own mesh cannot take per-corner results ('' if it can)."""
    if orig.type != 'MESH':
        return f"'{orig.name}' is a {orig.type.lower()}, not a mesh"
    data = orig.data
    if data.library is not None or orig.library is not None:
        return f"'{orig.name}' is linked from a library"
    if (len(data.vertices), len(data.loops), len(data.polygons)) != \
            (arrays["n_vertices"], arrays["n_loops"], arrays["n_polygons"]):
        return f"the modifiers of '{orig.name}' change its topology"
    return ""


def _convert_lights(light_convert, ob, depsgraph, matrix, info, lights, extra):
    """Append what ``light_convert.convert_light`` gives for ``ob`` to ``lights`` / ``extra``."""
    core = get_core()
    warnings = []
    for item in light_convert.convert_light(ob, depsgraph, matrix=matrix, warnings=warnings) or ():
        if isinstance(item, core.Light):
            lights.append(item)
        elif isinstance(item, dict) and "positions" in item and "triangles" in item:
            extra.append((ob.name, item))
        else:
            info.note(f"Light '{ob.name}': converter returned {type(item).__name__}, which the export does "
                      f"not understand; left out")
    for w in warnings:
        info.note(w)


def export_scene(context, depsgraph=None, progress=None):
    """Export the visible, included objects of ``context``'s view layer to a ``core.Scene``.

    Returns (scene, info): ``core.Scene`` in world space (metres), ``ExportInfo``. Raises
    ``ExportError`` when no triangle is left to bake (message in the user's words).
    progress : callable(fraction, message) or None, called before each object's mesh is read
    ("export: reading 'Name'"); it may raise (a cancel) and the export stops there, having
    changed nothing (each evaluated mesh is freed as soon as it was read).
    """
    core = get_core()
    depsgraph = depsgraph or context.evaluated_depsgraph_get()
    view_layer = depsgraph.view_layer
    info = ExportInfo()
    materials = _MaterialReader(info)
    light_convert = optional_module("light_convert")
    if light_convert is None:
        info.note("The light converter (light_convert) is not installed: lamps and the world are left out")

    pos, tris, refl, emit, oid, two_sided, shadows, receives = [], [], [], [], [], [], [], []
    lights, extra = [], []
    offset = 0
    cache = {}

    def add(arrays, M, name, ob_settings, slot_materials, writable, why, is_instance, instancer, data_name="",
            modified=False, persistent_id=()):
        nonlocal offset
        co, tv, tl, tp, tm = arrays["co"], arrays["tv"], arrays["tl"], arrays["tp"], arrays["tm"]
        if len(tv) == 0:
            return
        # Apply the world transform; a mirrored transform flips the winding to keep normals right.
        P = co @ M[:3, :3].T + M[:3, 3]
        if np.linalg.det(M[:3, :3]) < 0:
            tv, tl = tv[:, ::-1], tl[:, ::-1]
        # Skip triangles touching a vertex with NaN or inf coordinates, and count them.
        bad_v = ~np.isfinite(P).all(axis=1)
        if bad_v.any():
            keep = ~bad_v[tv].any(axis=1)
            info.n_nonfinite += int(np.count_nonzero(~keep))
            tv, tl, tp, tm = tv[keep], tl[keep], tp[keep], tm[keep]
            P = np.where(bad_v[:, None], 0.0, P)
            if len(tv) == 0:
                return
        # Materials per slot, then per triangle through material_index.
        slots = [materials(m) for m in slot_materials] or [materials(None)]
        slot_refl = np.array([s[0] for s in slots])
        slot_emit = np.array([s[1] for s in slots])
        mi = np.clip(tm, 0, len(slots) - 1)
        k = len(info.objects)
        n = len(tv)
        start = sum(len(t) for t in tris)
        pos.append(P)
        tris.append(tv.astype(np.int64) + offset)
        refl.append(slot_refl[mi])
        emit.append(slot_emit[mi])
        oid.append(np.full(n, k, np.int64))
        two_sided.append(np.full(n, ob_settings["two_sided"]))
        shadows.append(np.full(n, ob_settings["casts_shadows"]))
        receives.append(np.full(n, ob_settings["receives_light"]))
        offset += len(P)
        info.objects.append(ExportedObject(
            name=name, tri_start=start, tri_end=start + n, loop_indices=tl.astype(np.int64),
            polygon_index=tp.astype(np.int64), writable=writable, is_instance=is_instance,
            instancer=instancer, matrix_world=M, n_loops=arrays["n_loops"], why_not_writable=why,
            data_name=data_name, modified=modified, persistent_id=tuple(persistent_id)))

    def settings_of(ob):
        rs = getattr(ob, "radiosity", None)
        if rs is None:
            return dict(include=True, two_sided=True, casts_shadows=True, receives_light=True)
        return dict(include=rs.include, two_sided=rs.two_sided, casts_shadows=rs.casts_shadows,
                    receives_light=rs.receives_light)

    for inst in depsgraph.object_instances:
        ob = inst.object
        orig = ob.original
        owner = inst.parent.original if inst.is_instance and inst.parent is not None else orig
        # Leave out what the user hid or excluded, and what an earlier bake created.
        if not _visible(owner, view_layer) or _is_result(orig) or _is_result(owner):
            continue
        if not settings_of(owner)["include"] or (owner != orig and not settings_of(orig)["include"]):
            continue
        # A curve, surface or text object also lists its evaluated mesh as an instance of itself;
        # the object's own to_mesh() below already gives that geometry.
        if inst.is_instance and owner == orig and owner.type in GEOMETRY_TYPES - {'MESH'}:
            continue
        if ob.type == 'LIGHT':
            if light_convert is not None:
                _convert_lights(light_convert, ob, depsgraph, np.array(inst.matrix_world, dtype=np.float64),
                                info, lights, extra)
            continue
        if ob.type not in GEOMETRY_TYPES:
            continue
        M = np.array(inst.matrix_world, dtype=np.float64)
        # Evaluate each distinct (object, data) once; instances reuse the arrays.
        key = (ob.name, ob.data.name if ob.data is not None else None)
        if key not in cache:
            if progress is not None:
                progress(0.0, f"export: reading '{orig.name}'")
            try:
                mesh = ob.to_mesh()
            except RuntimeError as exc:
                info.note(f"'{orig.name}' has no mesh to bake ({exc}); left out")
                mesh = None
            try:
                cache[key] = _mesh_arrays(mesh) if mesh is not None else None
            finally:
                if mesh is not None:
                    ob.to_mesh_clear()
            if cache[key] is not None:
                cache[key]["materials"] = [s.material for s in ob.material_slots]
        arrays = cache[key]
        if arrays is None:
            continue
        modified = False
        if inst.is_instance and owner == orig:
            writable, why = False, f"the geometry-node instances of '{owner.name}'"
        elif inst.is_instance:
            writable, why = False, f"'{orig.name}' is an instance (from '{owner.name}')"
        else:
            why = _writable_reason(orig, arrays)
            writable = not why
            modified = (not writable and orig.type == 'MESH' and orig.library is None
                        and orig.data.library is None)
        add(arrays, M, orig.name, settings_of(orig), arrays["materials"], writable, why,
            bool(inst.is_instance), owner.name if inst.is_instance else None,
            orig.data.name_full if orig.data is not None else "", modified,
            tuple(int(p) for p in inst.persistent_id if int(p) != _NO_ID) if inst.is_instance else ())

    # Lights that the converter turned into emissive triangles (area lights) join as geometry.
    for name, item in extra:
        P = np.asarray(item["positions"], np.float64)
        tv = np.asarray(item["triangles"], np.int64).reshape(-1, 3)
        T = len(tv)
        e = np.broadcast_to(np.asarray(item.get("emission", 0.0), np.float64), (T, 3))
        r = np.broadcast_to(np.asarray(item.get("reflectance", 0.0), np.float64), (T, 3))
        arrays = dict(co=P, tv=tv, tl=np.zeros((T, 3), np.int64), tp=np.zeros(T, np.int64),
                      tm=np.zeros(T, np.int64), n_loops=0)
        k_before = len(refl)
        add(arrays, np.eye(4), name,
            dict(two_sided=bool(np.all(item.get("two_sided", False))),
                 casts_shadows=bool(np.all(item.get("casts_shadows", False))),
                 receives_light=bool(np.all(item.get("receives_light", False)))),
            [None], False, f"'{name}' is a lamp", False, None)
        if len(refl) > k_before:
            refl[-1], emit[-1] = np.array(r), np.array(e)
            info.objects[-1].is_light = True
    info.n_lights = len(lights)

    sky = None
    if light_convert is not None:
        warnings = []
        sky = light_convert.world_sky(context.scene, warnings=warnings)
        for w in warnings:
            info.note(w)
    info.has_sky = sky is not None

    if not tris:
        raise ExportError("Nothing to bake: no visible mesh, curve or text object has 'Include in Bake' on")
    scene = core.Scene(
        np.concatenate(pos), np.concatenate(tris), np.concatenate(refl), np.concatenate(emit),
        object_id=np.concatenate(oid), two_sided=np.concatenate(two_sided),
        casts_shadows=np.concatenate(shadows), receives_light=np.concatenate(receives),
        lights=lights, sky=sky)
    scene = _object_textures(context, scene, info, materials)      # per-point materials
    LAST_MATERIAL_REPORT[context.scene.name_full] = _material_report_lines(info)
    info.n_triangles = scene.T
    if info.n_nonfinite:
        info.note(f"{info.n_nonfinite} triangles with NaN or infinite vertex coordinates were skipped")
    return scene, info
