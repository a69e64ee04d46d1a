"""Look at baked lightmaps: the atlases side by side, and a viewport-style render of the scene.

The render casts one ray per pixel from a pinhole camera, finds the triangle and barycentrics it
hits, turns them into the triangle's lightmap UV and reads the lightmap with bilinear filtering
(as Blender's Image Texture with Linear interpolation does), then shows the outgoing radiance
(reflectance x H + emission for a LIGHT bake; the stored value for COMBINED), tone-mapped. Seams,
leaks and blotches in the lightmaps show up here as they would in the viewport.

Usage (writes test_output/cornell_lightmaps.png and test_output/cornell_view.png)::

    .venv/bin/python tools/lightmap_preview.py [--tpm 16] [--final-gather]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def atlas_sheet(result, scale=6, gap=4):
    """One (H, W, 3) float image with every lightmap of ``result`` side by side (row 0 bottom)."""
    tiles = [np.repeat(np.repeat(lm.image, scale, 0), scale, 1) for lm in result.lightmaps]
    H = max(t.shape[0] for t in tiles)
    W = sum(t.shape[1] for t in tiles) + gap * (len(tiles) - 1)
    sheet = np.zeros((H, W, 3), np.float32)
    x = 0
    for t in tiles:
        sheet[:t.shape[0], x:x + t.shape[1]] = t
        x += t.shape[1] + gap
    return sheet


def render_view(scene, result, eye, target, up=(0, 0, 1), fov_deg=40.0, width=320, height=320,
                bake_type="LIGHT"):
    """(height, width, 3) float radiance image (row 0 bottom) of ``scene`` lit by its lightmaps."""
    from core import lightmap as lm
    from core.raycast import RayCaster

    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, fwd)
    t = np.tan(np.radians(fov_deg) / 2)
    xs = ((np.arange(width) + 0.5) / width * 2 - 1) * t * width / height
    ys = ((np.arange(height) + 0.5) / height * 2 - 1) * t
    X, Y = np.meshgrid(xs, ys)
    dirs = fwd + X.reshape(-1, 1) * right + Y.reshape(-1, 1) * cam_up
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    rows = np.flatnonzero(scene.valid)
    caster = RayCaster(scene.corners[rows], ids=rows)
    hit, _t, u, v, _back = caster.intersect(np.repeat(eye[None], len(dirs), 0), dirs, barycentrics=True)
    img = np.zeros((len(dirs), 3))
    lay = result.unwrap
    for a, lmap in enumerate(result.lightmaps):
        sel = np.flatnonzero((hit >= 0) & (lay.triangle_atlas[np.maximum(hit, 0)] == a))
        tri = hit[sel]
        bary = np.stack([1 - u[sel] - v[sel], u[sel], v[sel]], 1)
        uv = np.einsum("nk,nkd->nd", bary, lay.triangle_uv[tri])
        H = lm.bilinear_lookup(lmap.image, uv)
        img[sel] = scene.emission[tri] + scene.reflectance[tri] * H if bake_type == "LIGHT" else H
    # Triangles without a lightmap (not baked): their emission only.
    none = (hit >= 0) & (lay.triangle_atlas[np.maximum(hit, 0)] < 0)
    img[none] = scene.emission[hit[none]]
    return img.reshape(height, width, 3)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tpm", type=float, default=16.0)
    ap.add_argument("--final-gather", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "test_output"))
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import core
    from core import lightmap as lm, samples

    scene, names = samples.cornell_box_scene()
    t0 = time.perf_counter()
    sol = core.solve(scene)
    t1 = time.perf_counter()
    res = lm.bake_lightmaps(sol, scene, lm.LightmapSettings(texels_per_meter=args.tpm,
                                                            final_gather=args.final_gather), names)
    t2 = time.perf_counter()
    print(f"solve {t1 - t0:.1f} s, lightmaps {t2 - t1:.1f} s ({res.stats['seconds']})")
    os.makedirs(args.out, exist_ok=True)
    lm.write_png(os.path.join(args.out, "cornell_lightmaps.png"), atlas_sheet(res))
    view = render_view(scene, res, eye=(0, -3.9, 1.0), target=(0, 0, 1.0), fov_deg=39.0)
    lm.write_png(os.path.join(args.out, "cornell_view.png"), view, exposure=1.6)
    print("wrote", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
