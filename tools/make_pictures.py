"""The pictures of the README and docs/ (``make pictures``), made with the bpy module.

For each scene (the Cornell box and the computer room of ``sample_blends/``):

1. Cycles' own render of the scene from a camera this script adds (the sample files are not
   changed: nothing here saves a .blend): CPU, few samples, denoised with OpenImageDenoise, 16
   diffuse bounces. It shows the look; it is not a measurement (bench/ measures).
2. Our bake of a copy of the scene, with the project's own code (``radiosity_addon.operators.bake``,
   what the panel's Bake button and ``blender -c radiosity bake`` run): Image Textures, Combined,
   the given quality and texel density, lightmaps into ``build/pictures/<scene>/lightmaps``.
   Collection instances get no lightmap (README: not supported yet), so the copy first makes them
   real, each with its own mesh, as the bake's report tells a user to do.
3. The same camera rendered by Cycles with every baked material showing its lightmap through
   Emission: the bake hooks an Emission node that reads the lightmap into each material, with an
   EEVEE-only output; here that output is made the only one, so Cycles draws the baked light and
   nothing else (a camera ray meets an emitter and stops: a few samples suffice).
4. ``docs/pictures/<scene>.png``: the two side by side, labelled; and
   ``docs/pictures/lightmap_atlases.png``: a few of the baked lightmaps, tone-mapped, in a grid.

Both renders of a scene go through the same view transform (AgX) and exposure. Every PNG is
reduced to a 256-colour palette so it stays under 300 kB (checked; the script fails if not).

Usage (about 5 minutes on 2 cores)::

    .venv/bin/python tools/make_pictures.py                 # both scenes and the atlas sheet
    .venv/bin/python tools/make_pictures.py cornell_box     # one scene (the sheet needs both)
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

MAX_BYTES = 300 * 1024

#: Per scene: the file, the camera (location, point looked at, lens in mm), the picture size of
#: one panel, the bake's quality and texel density, Cycles' samples for its own render, the
#: exposure of both renders, and the objects whose lightmaps go on the atlas sheet (a name, or
#: (name, title) for an image several objects share).
SCENES = {
    "cornell_box": dict(
        blend="sample_blends/cornell_box.blend", camera=((0.0, -3.9, 1.0), (0.0, 0.0, 1.0), 53.0),
        size=(440, 440), quality="MEDIUM", texels_per_meter=32.0, cycles_samples=32, exposure=0.6,
        atlases=("BackWall", "Floor", "TallBox")),
    "computer_room": dict(
        blend="sample_blends/computer_room.blend", camera=((3.7, -2.8, 2.0), (-1.5, 0.8, 0.7), 20.0),
        size=(560, 380), quality="MEDIUM", texels_per_meter=10.0, cycles_samples=32, exposure=0.0,
        atlases=("Floor", "Ceiling", ("Desk.00", "the 12 desks' shared atlas"))),
}


def log(text):
    print(f"make_pictures: {text}", file=sys.stderr, flush=True)


# --- Blender side -------------------------------------------------------------------------------

def open_scene(spec):
    """Open the sample file (never saved back) and give it this script's camera and render settings."""
    import bpy
    from mathutils import Vector
    bpy.ops.wm.open_mainfile(filepath=str(ROOT / spec["blend"]), load_ui=False)
    scene = bpy.context.scene
    location, look_at, lens = spec["camera"]
    data = bpy.data.cameras.new("PicturesCamera")
    data.lens = lens
    cam = bpy.data.objects.new("PicturesCamera", data)
    cam.location = location
    cam.rotation_euler = (Vector(look_at) - Vector(location)).to_track_quat('-Z', 'Y').to_euler()
    scene.collection.objects.link(cam)
    scene.camera = cam

    r = scene.render
    r.engine = 'CYCLES'
    r.resolution_x, r.resolution_y = spec["size"]
    r.resolution_percentage = 100
    r.threads_mode = 'FIXED'
    r.threads = 2
    r.image_settings.file_format = 'PNG'
    r.image_settings.color_mode = 'RGB'
    r.image_settings.color_depth = '8'
    r.use_compositing = False
    r.use_sequencer = False
    c = scene.cycles
    c.device = 'CPU'
    c.use_denoising = True
    c.denoiser = 'OPENIMAGEDENOISE'
    c.use_adaptive_sampling = False
    c.sample_clamp_direct = 0.0
    c.sample_clamp_indirect = 0.0
    c.max_bounces = 16
    c.diffuse_bounces = 16
    c.glossy_bounces = 4
    c.transmission_bounces = 4
    c.seed = 0
    scene.view_settings.view_transform = 'AgX'
    scene.view_settings.look = 'None'
    scene.view_settings.exposure = spec["exposure"]
    scene.view_settings.gamma = 1.0
    return scene


def render(scene, samples, path):
    import bpy
    scene.cycles.samples = samples
    scene.render.filepath = str(path)
    t0 = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    log(f"rendered {path.name} ({samples} spp) in {time.perf_counter() - t0:.1f} s")


def make_instances_real(scene):
    """Replace every collection instance by real objects, each with its own copy of the mesh."""
    import bpy
    from mathutils import Matrix
    count = 0
    for inst in [ob for ob in scene.objects if ob.instance_type == 'COLLECTION' and ob.instance_collection]:
        coll = inst.instance_collection
        offset = Matrix.Translation(-coll.instance_offset)
        for src in coll.all_objects:
            ob = src.copy()
            if src.data is not None:
                ob.data = src.data.copy()
            ob.name = f"{src.name}.{inst.name.split('.')[-1]}"
            ob.matrix_world = inst.matrix_world @ offset @ src.matrix_world
            scene.collection.objects.link(ob)
            count += 1
        bpy.data.objects.remove(inst)
    return count


def bake(scene, spec, folder):
    """Our bake (the panel's Bake) into ``folder``; returns {object name: (image name, EXR path)}."""
    import bpy
    import radiosity_addon
    if not hasattr(bpy.types, "RADIOSITY_OT_bake"):
        radiosity_addon.register()
    from radiosity_addon import operators
    props = scene.radiosity
    props.target = 'IMAGE_TEXTURES'
    props.bake_type = 'COMBINED'
    props.quality = spec["quality"]
    props.texels_per_meter = spec["texels_per_meter"]
    props.output_dir = str(folder) + os.sep
    t0 = time.perf_counter()
    notes, solution = operators.bake(bpy.context, progress=operators.StderrProgress(prefix="make_pictures bake"))
    for line in notes:
        log(f"bake: {line}")
    log(f"baked {spec['blend']} ({spec['quality']}, {spec['texels_per_meter']:g} texels/m, "
        f"{solution.stats.n_elements} elements) in {time.perf_counter() - t0:.1f} s")
    return {ob.name: (ob.radiosity.lightmap.name, bpy.path.abspath(ob.radiosity.lightmap.filepath))
            for ob in scene.objects
            if ob.type == 'MESH' and ob.radiosity.lightmap is not None}


def show_lightmaps_in_cycles(scene):
    """Make the bake's Emission output (EEVEE-only) the one output of every hooked material."""
    import bpy
    from radiosity_addon.lightmap_apply import TAG
    hooked = 0
    for mat in bpy.data.materials:
        if mat.node_tree is None:
            continue
        nodes = mat.node_tree.nodes
        ours = [n for n in nodes if n.bl_idname == "ShaderNodeOutputMaterial" and TAG in n.keys()]
        if not ours:
            continue
        for n in [n for n in nodes if n.bl_idname == "ShaderNodeOutputMaterial" and TAG not in n.keys()]:
            nodes.remove(n)
        ours[0].target = 'ALL'
        ours[0].is_active_output = True
        hooked += 1
    unbaked = [ob.name for ob in scene.objects if ob.type == 'MESH' and ob.visible_get()
               and ob.radiosity.lightmap is None]
    if unbaked:
        raise RuntimeError(f"objects without a lightmap would show their own material: {unbaked}")
    return hooked


# --- Pictures -----------------------------------------------------------------------------------

def read_png(path):
    from PIL import Image
    return np.asarray(Image.open(path).convert("RGB"))


def save_small_png(fig, path):
    """Save a matplotlib figure as a 256-colour PNG; fail if it is 300 kB or more."""
    import io
    from PIL import Image
    buf = io.BytesIO()
    fig.savefig(buf, format="png", facecolor=fig.get_facecolor())
    buf.seek(0)
    img = Image.open(buf).convert("RGB")
    img = img.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.FLOYDSTEINBERG)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path, optimize=True)
    size = path.stat().st_size
    log(f"wrote {path.relative_to(ROOT)} ({img.width} x {img.height}, {size / 1024:.0f} kB)")
    if size >= MAX_BYTES:
        raise RuntimeError(f"{path} is {size / 1024:.0f} kB, over the 300 kB limit")


def side_by_side(ours, cycles, spec, name, path):
    """Our baked lightmaps (left) beside Cycles' path-traced render (right), labelled."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    w, h = spec["size"]
    dpi = 100
    title_h = 58
    fig = plt.figure(figsize=((2 * w + 30) / dpi, (h + title_h + 10) / dpi), dpi=dpi, facecolor="white")
    labels = (f"Radiosity bake: {spec['quality'].title()}, {spec['texels_per_meter']:g} texels/m\n"
              f"lightmaps shown through Emission",
              f"Cycles path tracing: {spec['cycles_samples']} samples\nper pixel, denoised")
    for i, (img, label) in enumerate(zip((ours, cycles), labels)):
        ax = fig.add_axes([(10 + i * (w + 10)) / (2 * w + 30), 10 / (h + title_h + 10),
                           w / (2 * w + 30), h / (h + title_h + 10)])
        ax.imshow(img, interpolation="nearest")
        ax.set_axis_off()
        ax.set_title(label, fontsize=10.5, pad=5)
    save_small_png(fig, path)
    plt.close(fig)


def tonemap(rgb, exposure=0.0):
    """Linear radiance to display sRGB with a soft shoulder (Reinhard on luminance), in [0, 1]."""
    rgb = np.maximum(np.asarray(rgb, np.float64), 0.0) * 2.0 ** exposure
    lum = rgb @ np.array([0.2126, 0.7152, 0.0722])
    scale = np.where(lum > 0, (lum / (1.0 + lum)) / np.maximum(lum, 1e-12), 0.0)
    out = np.clip(rgb * scale[..., None] * 1.6, 0.0, 1.0)
    return np.where(out <= 0.0031308, 12.92 * out, 1.055 * out ** (1 / 2.4) - 0.055)


def read_exr(path):
    from radiosity_addon.lightmap_apply import ensure_oiio
    ensure_oiio()
    import OpenImageIO as oiio
    buf = oiio.ImageBuf(str(path))
    pixels = buf.get_pixels(oiio.FLOAT)
    if pixels is None or buf.has_error:
        raise OSError(f"cannot read {path}: {buf.geterror()}")
    return np.asarray(pixels)[..., :3]


def atlas_sheet(entries, path):
    """``entries``: (scene name, image name, EXR path); a grid of the tone-mapped lightmaps."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cols = 3
    rows = math.ceil(len(entries) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 2.9, rows * 3.1), dpi=100, facecolor="white")
    for ax in np.ravel(axes):
        ax.set_axis_off()
    for ax, (scene, image, exr) in zip(np.ravel(axes), entries):
        img = read_exr(exr)
        ax.imshow(tonemap(img), interpolation="nearest")
        ax.set_title(f"{scene}: {image}\n{img.shape[1]} x {img.shape[0]} texels", fontsize=9)
    fig.suptitle("Baked lightmaps (Combined, tone-mapped). Black: texels no light reaches (under the "
                 "boxes) and space between charts", fontsize=10)
    fig.tight_layout()
    save_small_png(fig, path)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenes", nargs="*", metavar="SCENE", help=f"some of {', '.join(SCENES)} (default: all)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "pictures"))
    ap.add_argument("--work", default=str(ROOT / "build" / "pictures"))
    args = ap.parse_args(argv)
    args.scenes = args.scenes or list(SCENES)
    unknown = sorted(set(args.scenes) - set(SCENES))
    if unknown:
        ap.error(f"unknown scene(s) {unknown}; expected some of {list(SCENES)}")
    out, work = Path(args.out), Path(args.work)
    t_start = time.perf_counter()
    sheet = []
    for name in args.scenes:
        spec = SCENES[name]
        folder = work / name
        folder.mkdir(parents=True, exist_ok=True)
        # Cycles' own render of the untouched scene.
        scene = open_scene(spec)
        render(scene, spec["cycles_samples"], folder / "cycles.png")
        # Our bake of a copy, shown through Emission.
        scene = open_scene(spec)
        made = make_instances_real(scene)
        if made:
            log(f"{name}: {made} instanced objects made real for the bake")
        lightmaps = bake(scene, spec, folder / "lightmaps")
        hooked = show_lightmaps_in_cycles(scene)
        log(f"{name}: {hooked} materials show their lightmap through Emission")
        scene.cycles.use_denoising = True
        render(scene, 8, folder / "radiosity.png")
        side_by_side(read_png(folder / "radiosity.png"), read_png(folder / "cycles.png"), spec, name,
                     out / f"{name}.png")
        for entry in spec["atlases"]:
            obj, title = entry if isinstance(entry, tuple) else (entry, None)
            image, exr = lightmaps[obj]
            sheet.append((name, title or image, exr))
    if set(args.scenes) == set(SCENES):     # the sheet shows both scenes
        atlas_sheet(sheet, out / "lightmap_atlases.png")
    log(f"done in {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
