"""Open Image Denoise on a baked lightmap, as the Cycles-based lightmappers run it (pyoidn).

The Lightmapper for Blender and Bakery denoise each lightmap image whole with OIDN's lightmap
filter (``RTLightmap``, HDR, no albedo or normal images) after filling the texels no chart covers
from their covered neighbours (Cycles' bake margin does that in Blender; Bakery dilates), so
the filter never averages a chart's border with black. ``denoise_lightmap`` does the same: fill
every uncovered texel outward from the covered ones, denoise the whole image, mask back.

Why pyoidn and not Blender's compositor Denoise node: the node runs OIDN's ``RT`` filter only
(inputs Image, Albedo, Normal, HDR, Prefilter, Quality: no lightmap mode), needs a compositing
node tree and a render to run in the bpy module, and would time Blender's compositor with it;
pyoidn binds OIDN 2.x directly and exposes ``RTLightmap``, the filter made for lightmaps that
the lightmappers above use.

Needs the ``pyoidn`` wheel (requirements-bench.txt; ``make bench`` installs it).
"""

from __future__ import annotations

import time

import numpy as np


def fill_uncovered(image, mask):
    """Every texel outside ``mask`` takes the mean of its filled 8-neighbours, ring by ring
    outward from the covered texels, until the image is full (a dilation, as a bake margin).

    image : (H, W, 3) float. mask : (H, W) bool, the covered texels. Returns (H, W, 3) float32;
    an image with no covered texel comes back black.
    """
    from core.lightmap import dilate

    image = np.where(mask[..., None], image, 0.0).astype(np.float32)
    if not mask.any() or mask.all():
        return image
    filled, _ = dilate(image, mask, rings=max(image.shape[:2]))
    return filled.astype(np.float32)


def denoise_lightmap(image, mask, quality="high"):
    """OIDN RTLightmap on one whole lightmap image: fill, denoise, mask back.

    image : (H, W, 3) float, linear HDR light. mask : (H, W) bool, the covered texels.
    Returns ((H, W, 3) float32 with 0 outside the mask, seconds spent in fill + denoise).
    """
    import pyoidn

    t0 = time.perf_counter()
    filled = fill_uncovered(image, mask)
    out = pyoidn.denoise(np.ascontiguousarray(filled), filter_type="RTLightmap", quality=quality)
    out = np.where(mask[..., None], np.asarray(out, np.float32), 0.0).astype(np.float32)
    return out, time.perf_counter() - t0


def denoise_all(images: dict, masks: dict, quality="high"):
    """``denoise_lightmap`` on every image of a bake: ({name: image}, total seconds)."""
    out, seconds = {}, 0.0
    for name, img in images.items():
        out[name], s = denoise_lightmap(img, masks[name], quality)
        seconds += s
    return out, seconds
