"""Materials as Cycles sees them: linear texture means, per-texel textures, cut-outs, glass."""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from test_export import export, make_mesh, new_scene, principled, QUAD  # noqa: E402

DARK, LIGHT = 0.15, 0.8        # the checker's two sRGB values


def srgb_to_linear(c):
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def checker_image(name="Checker8", size=64, cells=8, dark=DARK, light=LIGHT):
    """An 8-bit sRGB checker of ``cells`` x ``cells`` squares; returns (image, its byte values)."""
    img = bpy.data.images.new(name, size, size)            # byte buffer, colour space sRGB
    v = np.where(((np.indices((size, size)) // (size // cells)).sum(axis=0) % 2) == 0, dark, light)
    px = np.ones((size, size, 4), np.float32)
    px[:, :, :3] = v[:, :, None]
    img.pixels.foreach_set(px.ravel())
    stored = np.empty(size * size * 4, np.float32)
    img.pixels.foreach_get(stored)                          # what 8 bits kept of 0.15 / 0.8
    return img, stored.reshape(size, size, 4)


def textured_material(name, img, emission_strength=0.0):
    mat, bsdf = principled(name)
    nt = mat.node_tree
    tex = nt.nodes.new('ShaderNodeTexImage')
    tex.image = img
    nt.links.new(tex.outputs['Color'], bsdf.inputs['Base Color'])
    for key in ('Specular IOR Level', 'Roughness'):
        if key in bsdf.inputs:
            bsdf.inputs[key].default_value = 0.0 if key != 'Roughness' else 1.0
    return mat, bsdf, tex


def test_8bit_checker_mean_is_the_linear_mean_as_cycles_bakes_it(addon):
    """A 0.15 / 0.8 sRGB checker: the export's mean albedo is the mean of the linear pixels
    (0.311; the mean of the sRGB values converted is 0.19), and Cycles' Diffuse Color bake of
    the same plane averages to it too."""
    new_scene()
    img, stored = checker_image()
    mat, _, _ = textured_material("CheckerMat", img)
    ob = make_mesh("Plane", *QUAD, mat=mat)
    ob.data.uv_layers.new(name="UVMap")
    uv = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], np.float32)
    ob.data.uv_layers["UVMap"].data.foreach_set("uv", uv.ravel())

    linear_mean = srgb_to_linear(stored[:, :, :3]).mean()
    wrong_mean = srgb_to_linear(stored[:, :, :3].mean())
    assert abs(linear_mean - 0.311) < 0.003 and abs(wrong_mean - 0.19) < 0.01   # the figures

    scene, info = export()
    assert np.allclose(scene.reflectance, linear_mean, atol=1e-4), scene.reflectance[0]

    # Cycles' Diffuse bake with Color only: the albedo per texel, averaged.
    from bench.cycles_bake import bake_diffuse
    res = bake_diffuse([ob], uv_map="UVMap", resolution=32, samples=4, passes=(), with_color=True,
                       threads=2, filter_width=1.0)
    cycles_mean = res.images["Plane"][res.masks["Plane"]].mean()
    assert abs(cycles_mean - linear_mean) < 0.01 * linear_mean, (cycles_mean, linear_mean)
