"""Bake the Cycles reference the Cornell box lightmap test compares against (bpy module).

Builds the Cornell box from ``core.samples.cornell_box()`` in bpy (each wall its own object, a
Principled BSDF with the wall's reflectance as Base Color, the light's radiance as Emission Color
at Strength 1), gives every object a UV map ``Lightmap`` that is exactly the layout
``core.lightmap.unwrap`` makes (per-object atlases at 16 texels/m, default padding), so texels
compare one to one, and bakes Cycles DIFFUSE with Direct + Indirect (the LIGHT value H):
clamping off, adaptive sampling off, 64 bounces, pixel filter Box of width 1 texel (each texel the
average over its own footprint, as our supersampled texels are), CPU.

The bake runs twice with different seeds at half the samples each. Their mean is the reference;
half their difference estimates its own per-texel noise (rms of (A - B) / 2 / mean per object),
so a test can tell our error from Cycles' noise.

Writes
    tests/data/cycles_cornell_lightmap.npz   <object>: (H, W, 3) float32 mean (row 0 = bottom),
                                             <object>__mask: texels the bake wrote,
                                             <object>__half: (A - B) / 2
    tests/data/cycles_cornell_lightmap.json  texels_per_meter, samples (total), seeds, seconds,
                                             Blender version, per-object mean H and noise.

Usage (a few minutes on 2 cores; run it once, in the background):
    .venv/bin/python tools/make_cycles_lightmap_ref.py [--samples 32768] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
TEXELS_PER_METER = 16.0
NAME = "cycles_cornell_lightmap"


def layout_settings():
    """The lightmap settings whose layout the reference is baked on (the test uses the same)."""
    from core.lightmap import LightmapSettings
    return LightmapSettings(texels_per_meter=TEXELS_PER_METER, shared_atlas=False)


def build_cornell(bpy, objects, layout, order):
    """Create one mesh object per Cornell box part with the lightmap layout as UV map 'Lightmap'.

    objects : dict name -> sample object (core.samples); layout : core.lightmap.Unwrap of the scene
    made from ``objects`` in ``order``. Returns {name: (W, H)} image sizes.
    """
    # Start from an empty file: no default cube, camera or light, a black world.
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    world = bpy.data.worlds.new("Black")
    world.use_nodes = True
    bg = world.node_tree.nodes.get("Background")
    if bg is not None:
        bg.inputs["Color"].default_value = (0, 0, 0, 1)
        bg.inputs["Strength"].default_value = 0.0
    scene.world = world
    sizes = {}
    tri_start = 0
    for oid, name in enumerate(order):
        ob_data = objects[name]
        pos = np.asarray(ob_data["positions"], float)
        tris = np.asarray(ob_data["triangles"], int)
        mesh = bpy.data.meshes.new(name)
        mesh.from_pydata(pos.tolist(), [], tris.tolist())
        mesh.update()
        assert len(mesh.polygons) == len(tris)
        # UVs: the unwrap's corner UVs, loop 3t + k is corner k of triangle t (from_pydata order).
        rows = np.arange(tri_start, tri_start + len(tris))
        tri_start += len(tris)
        uv = mesh.uv_layers.new(name="Lightmap")
        uv.uv.foreach_set("vector", layout.triangle_uv[rows].reshape(-1).astype(np.float32))
        ob = bpy.data.objects.new(name, mesh)
        scene.collection.objects.link(ob)
        # Material: Principled BSDF, reflectance as Base Color, radiance as Emission (Strength 1).
        mat = bpy.data.materials.new(name)
        mat.use_nodes = True
        bsdf = mat.node_tree.nodes["Principled BSDF"]
        bsdf.inputs["Base Color"].default_value = (*ob_data["reflectance"], 1.0)
        bsdf.inputs["Roughness"].default_value = 1.0
        if "Specular IOR Level" in bsdf.inputs:
            bsdf.inputs["Specular IOR Level"].default_value = 0.0
        emission = np.asarray(ob_data["emission"], float)
        if emission.max() > 0:
            bsdf.inputs["Emission Color"].default_value = (*emission, 1.0)
            bsdf.inputs["Emission Strength"].default_value = 1.0
        mesh.materials.append(mat)
        a = layout.object_atlas[oid]
        sizes[name] = (layout.atlases[a].width, layout.atlases[a].height)
    return sizes


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=32768, help="total Cycles samples per texel (two halves)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(DATA))
    args = ap.parse_args(argv)

    import bpy
    sys.path.insert(0, str(ROOT))
    from core import lightmap, samples
    from bench.cycles_bake import bake_two_seeds

    # The layout: exactly what core.lightmap.unwrap gives the same scene.
    objects = samples.cornell_box()
    order = list(objects)
    scene_arrays, names = samples.scene_from_objects(objects)
    layout = lightmap.unwrap(scene_arrays, layout_settings(), names)
    sizes = build_cornell(bpy, objects, layout, order)
    bpy.context.scene.cycles.pixel_filter_type = "BOX"

    # Two bakes with different seeds at half the samples each: mean, noise estimate, per-object means.
    arrays, record, results, seconds = bake_two_seeds(
        order, uv_map="Lightmap", resolution=sizes, samples=args.samples, threads=args.threads,
        progress=lambda i, n, nm: print(f"{nm} ({i + 1}/{n})", file=sys.stderr, flush=True),
        log=lambda msg: print(msg, file=sys.stderr, flush=True))
    half = max(1, args.samples // 2)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / f"{NAME}.npz", **arrays)
    meta = dict(texels_per_meter=TEXELS_PER_METER, samples=2 * half, seeds=[1, 2], seconds=seconds,
                threads=args.threads, blender=bpy.app.version_string, settings=results[0].settings,
                pixel_filter="BOX", objects=record)
    (out / f"{NAME}.json").write_text(json.dumps(meta, indent=1))
    print(json.dumps({k: (v["mean"], round(v["texel_noise"], 4)) for k, v in record.items()}, indent=1))
    print(f"wrote {out / NAME}.npz/.json: {2 * half} spp, {seconds:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
