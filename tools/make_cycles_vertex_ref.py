"""Cycles reference for the Cornell box sample: per-object means of a Diffuse vertex-colour bake.

Bakes sample_blends/cornell_box.blend with Cycles, DIFFUSE with Direct + Indirect (light only, the
radiosity add-on's LIGHT bake type), into a FLOAT_COLOR CORNER attribute on every mesh, with
clamping off, adaptive sampling off and enough bounces; then stores the mean over each object's
face corners in tests/data/cycles_cornell_vertex_means.json. The test compares the add-on's LIGHT
bake at the same corners with these means.

    .venv/bin/python tools/make_cycles_vertex_ref.py [--samples 4096]

Takes about a minute on 2 cores at 4096 samples.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

import bpy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLE = os.path.join(ROOT, "sample_blends", "cornell_box.blend")
OUT = os.path.join(ROOT, "tests", "data", "cycles_cornell_vertex_means.json")


def main(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=4096)
    ap.add_argument("--output", default=OUT)
    ap.add_argument("--bounces", type=int, default=64, help="0 gives direct light only (for diagnosis)")
    args = ap.parse_args(argv)

    bpy.ops.wm.open_mainfile(filepath=SAMPLE)
    scene = bpy.context.scene
    scene.render.engine = 'CYCLES'
    cy = scene.cycles
    cy.device = 'CPU'
    cy.samples = args.samples
    cy.use_adaptive_sampling = False
    cy.sample_clamp_direct = 0.0
    cy.sample_clamp_indirect = 0.0
    cy.max_bounces = cy.diffuse_bounces = args.bounces
    cy.glossy_bounces = cy.transmission_bounces = cy.transparent_max_bounces = 0
    cy.use_denoising = False
    cy.seed = 0
    scene.render.threads_mode = 'FIXED'
    scene.render.threads = 2

    meshes = [ob for ob in scene.objects if ob.type == 'MESH']
    bpy.ops.object.select_all(action='DESELECT')
    for ob in meshes:
        attr = ob.data.color_attributes.new("CyclesRef", 'FLOAT_COLOR', 'CORNER')
        ob.data.color_attributes.active_color = attr
        ob.select_set(True)
    bpy.context.view_layer.objects.active = meshes[0]
    t0 = time.perf_counter()
    bpy.ops.object.bake(type='DIFFUSE', pass_filter={'DIRECT', 'INDIRECT'}, target='VERTEX_COLORS',
                        use_clear=True)
    seconds = time.perf_counter() - t0

    means = {}
    for ob in meshes:
        attr = ob.data.color_attributes["CyclesRef"]
        c = np.empty(len(attr.data) * 4, np.float32)
        attr.data.foreach_get("color", c)
        means[ob.name] = [round(float(v), 6) for v in c.reshape(-1, 4)[:, :3].mean(axis=0)]
        print(f"{ob.name:10s} {means[ob.name]}", file=sys.stderr)
    record = {
        "what": "mean over face corners of a Cycles DIFFUSE bake (DIRECT+INDIRECT, no COLOR) to a "
                "FLOAT_COLOR CORNER attribute, per object of sample_blends/cornell_box.blend",
        "blender": bpy.app.version_string, "samples": args.samples, "seconds": round(seconds, 1),
        "settings": {"adaptive": False, "clamp_direct": 0.0, "clamp_indirect": 0.0,
                     "max_bounces": args.bounces, "diffuse_bounces": args.bounces},
        "means": means,
    }
    os.makedirs(os.path.dirname(args.output), exist_ok=True)
    with open(args.output, "w") as fh:
        json.dump(record, fh, indent=1, sort_keys=True)
    print(f"wrote {args.output} ({seconds:.1f} s bake)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
