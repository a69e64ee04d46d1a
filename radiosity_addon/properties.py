"""Settings of the bake: ``scene.radiosity`` and ``object.radiosity``.

Every description gives the unit, the range and a typical value. The one place that maps these
properties to ``core.Settings`` is ``solver_settings()`` below.
"""

from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

QUALITY_ITEMS = (
    ('PREVIEW', "Preview", "Coarse elements (scene diagonal / 8), 4 visibility rays: seconds on a room, for "
                           "checking light placement"),
    ('MEDIUM', "Medium", "Elements of diagonal / 16, refinement along contact lines: under a minute on a "
                         "typical room"),
    ('HIGH', "High", "Elements of diagonal / 28, more rays, finer elements in lit gaps"),
    ('PRODUCTION', "Production", "Elements of diagonal / 40, the most rays, for final lightmaps; slowest"),
)

SOLVER_ITEMS = (
    ('AUTO', "Automatic", "Two-level radiosity on rooms, hierarchical radiosity where the two-level mesh would "
                          "be large (over about 150 M element x patch pairs, or over the memory budget): what "
                          "bakes fastest at the preset's accuracy"),
    ('TWO_LEVEL', "Two-Level", "Patches shoot to elements (progressive refinement): the most accurate on rooms "
                               "of up to a few thousand triangles; memory grows as elements x patches"),
    ('HIERARCHICAL', "Hierarchical", "Hierarchical radiosity with clustering: links between groups of objects "
                                     "and pieces of surfaces, memory and time grow with the scene, not its "
                                     "square; for large scenes (tens of thousands of triangles and more)"),
)
SOLVER_METHODS = {'AUTO': "auto", 'TWO_LEVEL': "shooting", 'HIERARCHICAL': "hierarchical"}

TARGET_ITEMS = (
    ('IMAGE_TEXTURES', "Image Textures", "Bake into lightmap images (one EXR per object or a shared atlas) "
                                         "shown through a \"Lightmap\" UV map"),
    ('VERTEX_COLORS', "Color Attributes", "Bake into a FLOAT_COLOR attribute named \"Radiosity\" at the "
                                          "face corners"),
)

BAKE_TYPE_ITEMS = (
    ('LIGHT', "Light", "Incoming light only (irradiance / pi, white-surface units): what Cycles' Diffuse bake "
                       "gives with Direct + Indirect and no Color"),
    ('COMBINED', "Combined", "Outgoing radiance: diffuse color x incoming light, plus emission"),
)

VERTEX_MODE_ITEMS = (
    ('MESH_VERTICES', "Mesh Vertices", "Write the attribute onto each object's own mesh, at its vertices "
                                       "(like Blender 2.4x's \"Replace Meshes\"; coarse meshes show coarse light)"),
    ('ELEMENT_MESH', "Element Mesh", "Add a new object \"<name>_radiosity\" at element resolution in the "
                                     "\"Radiosity Results\" collection; the original stays untouched "
                                     "(like Blender 2.4x's \"Add new Meshes\")"),
)


class RadiositySceneSettings(bpy.types.PropertyGroup):
    """Bake settings of a scene (``scene.radiosity``)."""

    quality: EnumProperty(
        name="Quality", items=QUALITY_ITEMS, default='MEDIUM',
        description="Preset for element size, form-factor rays and convergence; Element Size and "
                    "Tolerance below override it when set. Typical: Preview while lighting, Production "
                    "for the final bake")
    element_size: FloatProperty(
        name="Element Size", default=0.0, min=0.0, soft_max=2.0, subtype='DISTANCE', unit='LENGTH',
        precision=3,
        description="Largest edge of a radiosity element, in metres; 0 lets the quality preset choose from "
                    "the scene's size. Range 0 to a few metres; typical 0.1 m for a room")
    tolerance: FloatProperty(
        name="Tolerance", default=0.0, min=0.0, max=0.5, precision=4, step=0.01,
        description="Stop when the unshot or residual light falls below this fraction of the emitted light "
                    "(unitless); 0 uses the quality preset's value. Range 0 to 0.5; typical 0.001")
    solver: EnumProperty(
        name="Solver", items=SOLVER_ITEMS, default='AUTO',
        description="How the light exchange is solved; Automatic picks by the scene's size (the bake report "
                    "says which ran). Typical: Automatic")
    target: EnumProperty(
        name="Target", items=TARGET_ITEMS, default='IMAGE_TEXTURES',
        description="Where the result goes, in Cycles' bake vocabulary: lightmap images or color attributes "
                    "(one of the two). Typical: Image Textures for game or real-time use, Color Attributes "
                    "for quick previews and finely meshed scenes")
    bake_type: EnumProperty(
        name="Bake Type", items=BAKE_TYPE_ITEMS, default='COMBINED',
        description="Which quantity to store (one of the two): incoming light (Light) or outgoing radiance "
                    "(Combined), both in Blender's emission units (Emission Color x Strength), 0 and up. "
                    "Typical: Combined to show the result directly, Light to multiply by textures later")
    vertex_mode: EnumProperty(
        name="Write To", items=VERTEX_MODE_ITEMS, default='MESH_VERTICES',
        description="For Color Attributes (one of the two): write onto the objects' own meshes, or add new "
                    "meshes at element resolution. Typical: Mesh Vertices for finely meshed objects, Element "
                    "Mesh for coarse ones, instances, curves and text")
    output_dir: StringProperty(
        name="Output Folder", default="//lightmaps/", subtype='DIR_PATH',
        options={'PATH_SUPPORTS_BLEND_RELATIVE'},
        description="Folder for the lightmap EXR files (Image Textures only); \"//\" means relative to the "
                    ".blend file. Files are named <blend name>_<scene>_Lightmap <object>.exr and a bake never "
                    "overwrites a file another .blend or scene wrote. In a file that was never saved (or when "
                    "empty) the lightmaps are packed into the .blend instead. Typical: //lightmaps/")
    pack_lightmaps: BoolProperty(
        name="Pack into .blend", default=False,
        description="Keep the lightmaps as float images packed inside the .blend instead of EXR files in the "
                    "Output Folder (Image Textures only; on/off). A file that was never saved packs anyway; the "
                    "batch command always writes files. Typical: off")
    texels_per_meter: FloatProperty(
        name="Texels per Meter", default=32.0, min=1.0, max=4096.0, soft_max=512.0,
        description="Lightmap density, in texels per metre of surface (Image Textures only). Range 1 to 4096; "
                    "typical 32 for a room, 128 for close-ups")
    max_resolution: IntProperty(
        name="Max Resolution", default=2048, min=64, max=16384,
        description="Largest lightmap width or height, in pixels (Image Textures only); denser objects are "
                    "scaled down to fit. Range 64 to 16384; typical 2048")
    lightmap_padding: IntProperty(
        name="Padding", default=2, min=0, max=64,
        description="Empty texels kept between lightmap charts, in texels (Image Textures only), filled by "
                    "dilation so that filtering does not bleed. Range 0 to 64; typical 2")
    lightmap_supersample: IntProperty(
        name="Supersampling", default=2, min=1, max=8,
        description="Samples per texel along each axis (Image Textures only): 2 means 4 samples per texel. "
                    "Range 1 to 8; typical 2")
    final_gather: BoolProperty(
        name="Final Gather", default=False,
        description="Gather indirect light per texel with rays instead of interpolating the element solution "
                    "(Image Textures only; on/off). Slower, smoother in corners. Typical: off while lighting, "
                    "on for the final bake")
    lightmap_corner_detail: IntProperty(
        name="Corner Detail", default=0, min=0, max=3,
        description="Levels of finer pieces, each gathering its own light, that stand in for the elements "
                    "along concave corners (where walls meet) when texels are much finer than the elements "
                    "(Image Textures only). Range 0 (off) to 3; 2 takes the texels along a room's corners from "
                    "about 10 % too bright to within 1 % at 16 texels/m, and makes the bake slower. Typical: 0, "
                    "or 2 for fine lightmaps of rooms")
    reuse_lightmap_uv: BoolProperty(
        name="Reuse Lightmap UVs", default=False,
        description="Bake onto each object's existing \"Lightmap\" UV map instead of unwrapping it again "
                    "(Image Textures only; on/off). Typical: off; on when a game engine needs the UVs kept")
    lightmap_preview: BoolProperty(
        name="PNG Previews", default=False,
        description="Also write an 8-bit PNG preview beside each EXR lightmap (Image Textures only; on/off). "
                    "Typical: off")
    shared_atlas: BoolProperty(
        name="Shared Atlas", default=False,
        description="Pack all baked objects into one lightmap image instead of one image per object (Image "
                    "Textures only). Typical: off for a few large objects, on for many small ones")


class RadiosityObjectSettings(bpy.types.PropertyGroup):
    """Per-object bake settings (``object.radiosity``)."""

    include: BoolProperty(
        name="Include in Bake", default=True,
        description="Take part in the bake: cast shadows, reflect and receive light (on/off). Typical: on")
    casts_shadows: BoolProperty(
        name="Casts Shadows", default=True,
        description="Block light travelling to other surfaces (on/off); off lets light pass as if the object "
                    "were not there. Typical: on")
    receives_light: BoolProperty(
        name="Receives Light", default=True,
        description="Get radiosity elements, reflect light and get baked results (on/off); off keeps it as a "
                    "pure occluder or emitter. Typical: on")
    two_sided: BoolProperty(
        name="Two-Sided", default=True,
        description="Emit and receive light on both sides of every face, as Cycles does (on); off: only on the "
                    "side the normals point to. Typical: on; off for closed rooms with single-sided walls")
    texels_per_meter: FloatProperty(
        name="Texels per Meter", default=0.0, min=0.0, max=4096.0, soft_max=512.0,
        description="Lightmap density of this object, in texels per metre; 0 uses the scene's value. Range 0 "
                    "to 4096; typical 0 (or 2-4x the scene's value for a hero object)")
    lightmap: PointerProperty(
        name="Lightmap", type=bpy.types.Image,
        description="The lightmap image (linear, float) the last Image Textures bake wrote for this object; "
                    "empty until then. Typical: left to the bake, which sets and replaces it")


def solver_settings(props, core):
    """``core.Settings`` for ``scene.radiosity`` ``props``: the preset plus the user's overrides.

    ``core`` is the core package (passed in so this module stays importable without it).
    """
    settings = core.Settings.from_quality(props.quality, method=SOLVER_METHODS[props.solver])
    # Set the overrides on the preset's instance (not dataclasses.replace) so that the preset's
    # derived fields survive.
    if props.element_size > 0.0:
        settings.element_size = float(props.element_size)
    if props.tolerance > 0.0:
        settings.tolerance = float(props.tolerance)
    return settings


classes = (RadiositySceneSettings, RadiosityObjectSettings)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.radiosity = PointerProperty(type=RadiositySceneSettings)
    bpy.types.Object.radiosity = PointerProperty(type=RadiosityObjectSettings)


def unregister():
    del bpy.types.Object.radiosity
    del bpy.types.Scene.radiosity
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
