"""Lightmaps: xatlas unwrap at a texel density, UV rasterisation, leak-free texel evaluation,
dilation, seam stitching and EXR output. Pure NumPy; never imports bpy.

One module per stage; every name is importable from ``core.lightmap`` itself:

* ``settings``: ``LightmapSettings``, ``baked_objects``, ``estimate_lightmaps``, ``check_budget``
* ``atlas``: ``unwrap`` (xatlas), ``unwrap_from_uvs``; ``Unwrap``, ``AtlasLayout``
* ``raster``: ``rasterize`` -> ``TexelSamples``
* ``leaks``: ``fix_leaks``, ``pierced``, ``near_gap``, ``near_corner`` (the probe rays ``_Rays``)
* ``filters``: ``dilate``, ``bilinear_lookup``, ``bilinear_support``, ``seam_edges``, ``stitch_seams``
* ``bake``: ``bake_lightmaps`` -> ``LightmapResult`` of ``Lightmap``; ``KIND_*``
* ``files``: ``write_exr``, ``read_exr``, ``read_exr_attributes``, ``tonemap``, ``write_png``,
  ``write_lightmaps`` (OpenImageIO)

Pipeline (every arrow takes arrays and returns arrays)::

    Scene ──unwrap──▶ Unwrap (per-triangle UVs (T,3,2), atlas sizes)
          ──rasterize──▶ TexelSamples (per atlas: subsample position/normal/triangle per texel)
          ──fix_leaks──▶ samples inside or behind geometry dropped (back faces all round, or
                         inside a closed object by ray parity), the rest kept per texel only
                         where they see the texel's anchor sample (no light through walls)
          ──pierced──▶ samples near a surface that passes through theirs (an intersection line)
          ──core.incoming_at──▶ H per sample (final gather at pierced samples)
          ──average per texel──▶ image (H, W, 3)
          ──fill/dilate──▶ every texel a bilinear lookup inside a chart can touch has a value
          ──stitch_seams──▶ both sides of a UV cut over a smooth surface agree
          ──write_exr──▶ half-float EXR (temporary name, then os.replace)

Conventions
-----------
* Image arrays are (H, W, C) float32 with **row 0 at v = 0** (Blender's ``image.pixels`` order:
  bottom row first). ``write_exr`` flips to the file's top-first order and ``read_exr`` flips back.
* Texel (col i, row j) covers [i, i+1] x [j, j+1] in texel coordinates ``x = u W``, ``y = v H``;
  its centre is (i + 0.5, j + 0.5). A bilinear lookup at (x, y) reads the four texels whose centres
  are within one texel of (x, y) on both axes.
* Values are in Blender emission units: ``LIGHT`` stores H = irradiance / pi (what Cycles' Diffuse
  bake with Direct + Indirect stores), ``COMBINED`` stores emission + reflectance x H.
* Letters: T triangles, S samples, W/H image width/height, C channels (3, linear RGB).
"""

from .atlas import AtlasLayout, Unwrap, unwrap, unwrap_from_uvs
from .bake import (KIND_CARRIED, KIND_COVERED, KIND_EMPTY, KIND_INSIDE, KIND_PADDING, KIND_TOUCHED, Lightmap,
                   LightmapResult, _texture_footprint, bake_lightmaps)
from .files import _oiio, read_exr, read_exr_attributes, tonemap, write_exr, write_lightmaps, write_png
from .filters import bilinear_lookup, bilinear_support, dilate, seam_edges, stitch_seams
from .leaks import _closed_rows, _Rays, fix_leaks, near_corner, near_gap, pierced
from .raster import TexelSamples, _sample_partial_texels, rasterize
from .settings import BAKE_TYPES, LightmapSettings, _name, baked_objects, check_budget, estimate_lightmaps

__all__ = [
    "AtlasLayout", "BAKE_TYPES", "KIND_CARRIED", "KIND_COVERED", "KIND_EMPTY", "KIND_INSIDE", "KIND_PADDING",
    "KIND_TOUCHED", "Lightmap", "LightmapResult", "LightmapSettings", "TexelSamples", "Unwrap", "baked_objects",
    "bake_lightmaps", "bilinear_lookup", "bilinear_support", "check_budget", "dilate", "estimate_lightmaps",
    "fix_leaks", "near_corner", "near_gap", "pierced", "rasterize", "read_exr", "read_exr_attributes",
    "seam_edges", "stitch_seams", "tonemap", "unwrap", "unwrap_from_uvs", "write_exr", "write_lightmaps",
    "write_png",
]
