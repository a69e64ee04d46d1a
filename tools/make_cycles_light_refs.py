"""Bake the Cycles references the light-conversion tests compare against (bpy module).

Every case is one Blender light (or a world) over a white 4 x 4 m plane at z = 0, baked with
Cycles DIFFUSE, Direct + Indirect (no Color), clamping and adaptive sampling off, into a 32 x 32
float image on the plane's 0..1 UV square. Measured on these bakes: Cycles jitters each bake
sample uniformly within +-1/4 texel of the texel centre (whatever the pixel filter's type or
width), and mirrors samples at the receiver's triangle edges, which biases the texels on the
plane's diagonal by ~1%; the tests model the first and leave out the second. Nothing else is in the scene and the world is black
unless the case is about the world, so the bake is exactly the direct light of that one source:
H = irradiance / pi on a white receiver.

Writes tests/data/cycles_light_<case>.npz (texels (32, 32, 3) float32, row 0 = bottom; mask) and
tests/data/cycles_light_refs.json (per case: the light's settings, samples, seconds, Blender
version). The tests rebuild each light with ``build_case`` (shared from here) and compare
``light_convert``'s analytic prediction with these texels.

Usage:  .venv/bin/python tools/make_cycles_light_refs.py [--samples-scale 1.0] [case ...]
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
PLANE_SIZE = 4.0          # metres; the plane spans [-2, 2] x [-2, 2] at z = 0
RESOLUTION = 32           # texels per side

# One entry per reference: the Blender light data (type + attributes), its object transform
# (location, rotation_euler in degrees) and the Cycles samples (noise-free cases need few).
CASES = {
    # Point light, no radius: deterministic, so 16 samples are exact up to texel jitter.
    "point": dict(type="POINT", data=dict(energy=100.0, color=(1.0, 0.6, 0.3), shadow_soft_size=0.0),
                  location=(0.4, -0.3, 1.0), rotation=(0, 0, 0), samples=64),
    # Point light with a radius, soft falloff on (Blender's default) and off (a true sphere).
    "point_radius_soft": dict(type="POINT", data=dict(energy=100.0, shadow_soft_size=0.3,
                                                       use_soft_falloff=True),
                              location=(0.0, 0.0, 1.0), rotation=(0, 0, 0), samples=1024),
    "point_radius_sphere": dict(type="POINT", data=dict(energy=100.0, shadow_soft_size=0.3,
                                                         use_soft_falloff=False),
                                location=(0.0, 0.0, 1.0), rotation=(0, 0, 0), samples=1024),
    # Colour x blackbody temperature x 2^exposure.
    "point_temperature_exposure": dict(type="POINT", data=dict(
        energy=50.0, color=(0.8, 0.9, 1.0), use_temperature=True, temperature=3000.0, exposure=1.3,
        shadow_soft_size=0.0), location=(-0.2, 0.3, 1.5), rotation=(0, 0, 0), samples=64),
    # Spot: cone 70 degrees, blend 0.4, tilted 25 degrees about x so the cone edge crosses the plane.
    "spot": dict(type="SPOT", data=dict(energy=200.0, spot_size=math.radians(70.0), spot_blend=0.4,
                                        shadow_soft_size=0.0, color=(0.9, 1.0, 0.7)),
                 location=(0.0, 0.2, 1.2), rotation=(25.0, 0.0, 0.0), samples=64),
    "spot_hard": dict(type="SPOT", data=dict(energy=200.0, spot_size=math.radians(50.0), spot_blend=0.0,
                                             shadow_soft_size=0.0),
                      location=(0.0, 0.0, 1.5), rotation=(0.0, 0.0, 0.0), samples=1024),
    # Sun: 3 W/m^2, 35 degrees from the zenith; with angle 0 and 20 degrees.
    "sun": dict(type="SUN", data=dict(energy=3.0, angle=0.0, color=(1.0, 0.9, 0.8)),
                location=(0, 0, 3), rotation=(35.0, 0.0, 30.0), samples=16),
    "sun_angle": dict(type="SUN", data=dict(energy=3.0, angle=math.radians(20.0)),
                      location=(0, 0, 3), rotation=(35.0, 0.0, 30.0), samples=256),
    # Area lights 1 m above the plane, facing down (their -Z), each shape, slightly turned.
    "area_square": dict(type="AREA", data=dict(energy=80.0, shape="SQUARE", size=0.6),
                        location=(0.1, 0.0, 1.0), rotation=(0, 0, 20.0), samples=2048),
    "area_rectangle": dict(type="AREA", data=dict(energy=80.0, shape="RECTANGLE", size=0.8, size_y=0.3,
                                                  color=(0.5, 0.8, 1.0)),
                           location=(0.0, 0.0, 0.8), rotation=(20.0, 0.0, 30.0), samples=2048),
    "area_disk": dict(type="AREA", data=dict(energy=80.0, shape="DISK", size=0.6),
                      location=(0.0, 0.0, 1.0), rotation=(0, 0, 0), samples=2048),
    "area_ellipse": dict(type="AREA", data=dict(energy=80.0, shape="ELLIPSE", size=0.8, size_y=0.4),
                         location=(0.0, 0.1, 0.9), rotation=(-15.0, 0.0, 40.0), samples=2048),
    # Normalize off: Power is then per unit area (radiance no longer divided by the area).
    "area_unnormalized": dict(type="AREA", data=dict(energy=80.0, shape="SQUARE", size=0.6,
                                                     normalize=False),
                              location=(0.0, 0.0, 1.0), rotation=(0, 0, 0), samples=2048),
    # Object scale changes an area light's size (and so its radiance, at fixed power).
    "area_scaled": dict(type="AREA", data=dict(energy=80.0, shape="SQUARE", size=0.4),
                        location=(0.0, 0.0, 1.0), rotation=(0, 0, 0), scale=(1.5, 0.75, 1.0),
                        samples=2048),
    # A light shader: an Emission node's Color x Strength multiplies the light's own.
    "point_nodes": dict(type="POINT", data=dict(energy=100.0, shadow_soft_size=0.0),
                        nodes=dict(color=(0.5, 1.0, 0.25), strength=2.0),
                        location=(0.0, 0.0, 1.0), rotation=(0, 0, 0), samples=64),
    # Object ray visibility: a light invisible to diffuse rays does not light a diffuse bake.
    "point_no_diffuse": dict(type="POINT", data=dict(energy=100.0, shadow_soft_size=0.0),
                             object=dict(visible_diffuse=False),
                             location=(0.0, 0.0, 1.0), rotation=(0, 0, 0), samples=16),
    # World: Background colour x strength, seen by the whole upper hemisphere of the plane.
    "world": dict(type="WORLD", data=dict(color=(0.2, 0.4, 0.8), strength=1.5), samples=512),
    # Shadows and interreflection (whole-pipeline tests only, no closed form): a 1 m square
    # blocker 0.4 m above the plane, or the plane as the floor of an open box 1.5 m high.
    "point_blocker": dict(type="POINT", data=dict(energy=100.0, shadow_soft_size=0.0),
                          location=(0.3, 0.2, 1.2), rotation=(0, 0, 0), geometry="blocker",
                          samples=4096),
    "sun_blocker": dict(type="SUN", data=dict(energy=3.0, angle=math.radians(5.0)),
                        location=(0, 0, 3), rotation=(35.0, 0.0, 30.0), geometry="blocker",
                        samples=4096),
    "area_open_box": dict(type="AREA", data=dict(energy=80.0, shape="SQUARE", size=0.6),
                          location=(0.0, 0.0, 1.0), rotation=(0, 0, 0), geometry="open_box",
                          samples=4096),
    "world_open_box": dict(type="WORLD", data=dict(color=(0.2, 0.4, 0.8), strength=1.5),
                           geometry="open_box", samples=4096),
}
BLOCKER_REFLECTANCE = 0.8


def _add_geometry(scene, kind):
    """Extra diffuse geometry (reflectance BLOCKER_REFLECTANCE) for the shadow cases."""
    import bpy

    h = 0.5 * PLANE_SIZE
    if kind == "blocker":
        quads = [[(-0.5, -0.5, 0.4), (0.5, -0.5, 0.4), (0.5, 0.5, 0.4), (-0.5, 0.5, 0.4)]]
    elif kind == "open_box":
        z = 1.5
        quads = [[(-h, -h, 0), (h, -h, 0), (h, -h, z), (-h, -h, z)],
                 [(h, -h, 0), (h, h, 0), (h, h, z), (h, -h, z)],
                 [(h, h, 0), (-h, h, 0), (-h, h, z), (h, h, z)],
                 [(-h, h, 0), (-h, -h, 0), (-h, -h, z), (-h, h, z)]]
    else:
        raise ValueError(f"unknown geometry {kind!r}")
    verts = [v for q in quads for v in q]
    faces = [tuple(range(4 * i, 4 * i + 4)) for i in range(len(quads))]
    mesh = bpy.data.meshes.new(kind)
    mesh.from_pydata(verts, [], faces)
    mat = bpy.data.materials.new("Grey")
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (BLOCKER_REFLECTANCE,) * 3 + (1.0,)
    nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    mesh.materials.append(mat)
    ob = bpy.data.objects.new(kind.title().replace("_", ""), mesh)
    scene.collection.objects.link(ob)


def build_case(name):
    """Reset to an empty file and build case ``name``; return (plane object, light object or None).

    The plane: 4 x 4 m at z = 0, white Diffuse BSDF, UV map "UVMap" spanning 0..1 with
    u along +x and v along +y. The world is black except in the "WORLD" case.
    """
    import bpy

    case = CASES[name]
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from bench.cycles_bake import diffuse_material

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene

    # A white diffuse plane on the 0..1 UV square.
    mesh = bpy.data.meshes.new("Plane")
    h = 0.5 * PLANE_SIZE
    mesh.from_pydata([(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0)], [], [(0, 1, 2, 3)])
    uv = mesh.uv_layers.new(name="UVMap")
    uv.uv.foreach_set("vector", [0, 0, 1, 0, 1, 1, 0, 1])
    plane = bpy.data.objects.new("Plane", mesh)
    scene.collection.objects.link(plane)
    mesh.materials.append(diffuse_material("White"))

    if "geometry" in case:
        _add_geometry(scene, case["geometry"])

    # The world: black, or the case's background colour x strength.
    world = bpy.data.worlds.new("World")
    scene.world = world
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    world.color = (0, 0, 0)
    if case["type"] == "WORLD":
        bg.inputs["Color"].default_value = tuple(case["data"]["color"]) + (1.0,)
        bg.inputs["Strength"].default_value = case["data"]["strength"]
        bpy.context.view_layer.update()
        return plane, None
    bg.inputs["Strength"].default_value = 0.0
    bg.inputs["Color"].default_value = (0, 0, 0, 1)

    # The light, its data attributes set by name, placed by location / rotation / scale.
    ldata = bpy.data.lights.new("Light", case["type"])
    for key, value in case["data"].items():
        setattr(ldata, key, value)
    if "nodes" in case:
        ldata.use_nodes = True
        emission = next(n for n in ldata.node_tree.nodes if n.bl_idname == "ShaderNodeEmission")
        emission.inputs["Color"].default_value = tuple(case["nodes"]["color"]) + (1.0,)
        emission.inputs["Strength"].default_value = case["nodes"]["strength"]
    light = bpy.data.objects.new("Light", ldata)
    for key, value in case.get("object", {}).items():
        setattr(light, key, value)
    scene.collection.objects.link(light)
    light.location = case["location"]
    light.rotation_euler = [math.radians(a) for a in case["rotation"]]
    light.scale = case.get("scale", (1.0, 1.0, 1.0))
    bpy.context.view_layer.update()
    return plane, light


def texel_centres():
    """(RESOLUTION, RESOLUTION, 3) world positions of the texel centres, row 0 = bottom (v = 0)."""
    c = (np.arange(RESOLUTION) + 0.5) / RESOLUTION
    u, v = np.meshgrid(c, c)            # u varies along columns, v along rows
    h = 0.5 * PLANE_SIZE
    return np.stack([-h + PLANE_SIZE * u, -h + PLANE_SIZE * v, np.zeros_like(u)], axis=-1)


def main(argv):
    import bpy

    sys.path.insert(0, str(ROOT))
    from bench.cycles_bake import bake_diffuse

    scale = 1.0
    if "--samples-scale" in argv:
        i = argv.index("--samples-scale")
        scale = float(argv[i + 1])
        argv = argv[:i] + argv[i + 2:]
    names = argv or list(CASES)
    unknown = [n for n in names if n not in CASES]
    if unknown:
        print(f"unknown case(s) {unknown}; known: {list(CASES)}", file=sys.stderr)
        return 2

    DATA.mkdir(parents=True, exist_ok=True)
    index_path = DATA / "cycles_light_refs.json"
    index = json.loads(index_path.read_text()) if index_path.exists() else {}
    for name in names:
        # Build the case and bake it alone; Cycles' own noise is checked by the test's tolerance.
        build_case(name)
        samples = max(1, int(round(CASES[name]["samples"] * scale)))
        res = bake_diffuse(["Plane"], uv_map="UVMap", resolution=RESOLUTION, samples=samples,
                           max_bounces=64, diffuse_bounces=64)
        texels = res.images["Plane"]
        np.savez_compressed(DATA / f"cycles_light_{name}.npz", texels=texels, mask=res.masks["Plane"])
        index[name] = dict(case=CASES[name], samples=samples, seconds=round(res.seconds, 3),
                           blender=bpy.app.version_string, settings=res.settings,
                           plane_size=PLANE_SIZE, resolution=RESOLUTION)
        print(f"{name:28s} {samples:6d} spp {res.seconds:7.2f} s  mean {texels.mean(axis=(0, 1))}",
              flush=True)
    index_path.write_text(json.dumps(index, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
