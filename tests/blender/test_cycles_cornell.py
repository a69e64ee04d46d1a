"""The Cornell box sample baked to Color Attributes agrees with Cycles' own bake of it.

Reference: tests/data/cycles_cornell_vertex_means.json (tools/make_cycles_vertex_ref.py): Cycles
DIFFUSE, Direct + Indirect (light only, our LIGHT bake type), 8192 samples, clamping and adaptive
sampling off, 64 bounces, into a CORNER colour attribute; the mean over each object's face
corners. Our LIGHT bake at MEDIUM quality, at the same corners, must give each wall's mean
within 10% in every channel.

The ceiling is left out of the comparison: its corner mean is dominated by the one grid vertex
under the light, where Cycles samples the 1 cm gap between light and ceiling point-wise (about
38, FACTS.md) and the radiosity reconstruction averages the elements around it, so the two
corner means measure different things there (its area mean is compared by the core's tests).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import ROOT, attribute_values  # noqa: E402

REFERENCE = ROOT / "tests" / "data" / "cycles_cornell_vertex_means.json"
WALLS = ("Floor", "BackWall", "LeftWall", "RightWall")
TOLERANCE = 0.10


def test_cornell_wall_means_match_cycles(sample):
    ref = json.loads(REFERENCE.read_text())["means"]
    sample("cornell_box", bake_type='LIGHT', vertex_mode='MESH_VERTICES', quality='MEDIUM')
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    errors = {}
    for name in WALLS:
        ours = attribute_values(bpy.data.objects[name].data)[:, :3].mean(axis=0)
        cycles = np.array(ref[name])
        errors[name] = (ours / cycles - 1.0).round(3).tolist()
    worst = max(abs(e) for errs in errors.values() for e in errs)
    assert worst <= TOLERANCE, f"relative error of the corner means per wall (R, G, B): {errors}"
