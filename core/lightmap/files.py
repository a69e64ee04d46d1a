"""Lightmap image files through OpenImageIO (imported on first use by ``_oiio``: Blender ships
its own module, and nothing else of the bake needs it).

``write_exr`` writes a half-float EXR atomically (a temporary name, then ``os.replace``);
``read_exr`` and ``read_exr_attributes`` read it back; ``tonemap`` and ``write_png`` make 8-bit
previews; ``write_lightmaps`` writes one file per image of a bake. Arrays are (H, W, C) with row 0
at v = 0 (Blender's ``image.pixels`` order); the files store the top row first.
"""

from __future__ import annotations

import os

import numpy as np

from .bake import LightmapResult


def _oiio():
    import OpenImageIO as oiio
    return oiio


def write_exr(path, image, compression="zip", attributes=None):
    """Write ``image`` (H, W, C) float (row 0 at v = 0) as a half-float EXR, atomically.

    The file is written under a temporary name in the same folder and renamed over ``path`` only
    when complete, so a failed write leaves any previous file intact. Raises OSError on failure.
    attributes : {name: str} extra header attributes (e.g. who wrote the file), read back with
    ``read_exr_attributes``. No write time is recorded, so the same image gives the same bytes.
    """
    oiio = _oiio()
    image = np.ascontiguousarray(np.asarray(image, np.float32)[::-1])
    if image.ndim == 2:
        image = image[..., None]
    H, W, C = image.shape
    if not np.all(np.isfinite(image)):
        raise ValueError(f"write_exr: image has {int(np.count_nonzero(~np.isfinite(image)))} non-finite values")
    spec = oiio.ImageSpec(W, H, C, "half")
    spec.attribute("compression", compression)
    spec.attribute("DateTime", "")      # no write time: the same image gives the same bytes
    for name, value in dict(attributes or {}).items():
        spec.attribute(str(name), str(value))
    return _write_atomically(oiio, path, "exr", spec, image)


def _write_atomically(oiio, path, ext, spec, pixels):
    """Write ``pixels`` (top row first) with ``spec`` to ``path`` under a temporary name in the
    same folder (made if missing), renamed over ``path`` only when complete: a failed write
    leaves any previous file intact. Raises OSError on failure; returns ``path``."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.tmp.{ext}")
    try:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise OSError(f"cannot create {ext.upper()} writer for {tmp}: {oiio.geterror()}")
        if not out.open(tmp, spec):
            raise OSError(f"cannot open {tmp} for writing: {out.geterror()}")
        ok = out.write_image(pixels)
        out.close()
        if not ok:
            raise OSError(f"writing {tmp} failed: {out.geterror()}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def read_exr(path):
    """Read an image file as (H, W, C) float32 with row 0 at v = 0 (Blender's order)."""
    oiio = _oiio()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"cannot read {path}: {oiio.geterror()}")
    try:
        data = inp.read_image("float")
    finally:
        inp.close()
    return np.ascontiguousarray(np.asarray(data, np.float32)[::-1])


def read_exr_attributes(path, names):
    """{name: str} of the header attributes ``names`` of an image file ('' for one not there).
    Raises OSError if the file cannot be read."""
    oiio = _oiio()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"cannot read {path}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        return {name: str(spec.get_string_attribute(name)) for name in names}
    finally:
        inp.close()


def tonemap(image, exposure=None):
    """8-bit sRGB preview (H, W, 3) uint8 of a linear image: scaled so the 99th percentile of the
    non-zero luminance maps to 0.8, Reinhard x / (1 + x) on the scaled value, then sRGB-encoded."""
    img = np.asarray(image, np.float64)[..., :3]
    if exposure is None:
        lum = img.mean(axis=2)
        nz = lum[lum > 0]
        p = float(np.percentile(nz, 99)) if nz.size else 1.0
        exposure = 0.8 * 4.0 / max(p, 1e-12)
    x = img * exposure
    x = x / (1.0 + x)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0), 1 / 2.4) - 0.055)
    return (np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def write_png(path, image, exposure=None, scale=1):
    """Write a tone-mapped preview PNG of ``image`` (row 0 at v = 0; the PNG shows v up), atomically.

    scale : integer nearest-neighbour magnification so small lightmaps are visible.
    """
    oiio = _oiio()
    rgb = tonemap(image, exposure) if np.asarray(image).dtype != np.uint8 else np.asarray(image)
    if scale > 1:
        rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    rgb = np.ascontiguousarray(rgb[::-1])
    H, W = rgb.shape[:2]
    return _write_atomically(oiio, path, "png", oiio.ImageSpec(W, H, rgb.shape[2], "uint8"), rgb)


def write_lightmaps(result: LightmapResult, folder, basename="lightmap", png=False):
    """Write each image of ``result`` as ``<folder>/<basename>_<i>.exr`` (and a preview PNG if asked).

    Returns the list of EXR paths, one per atlas, in order.
    """
    paths = []
    for i, lm in enumerate(result.lightmaps):
        path = os.path.join(folder, f"{basename}_{i}.exr")
        write_exr(path, lm.image)
        if png:
            write_png(os.path.splitext(path)[0] + ".png", lm.image)
        paths.append(path)
    return paths
