"""Headless bakes of every sample scene into Color Attributes, in both write modes.

The operator runs synchronously under the bpy module (bpy.app.background). Quality PREVIEW and a
loose tolerance (0.01) keep the sweep short; the outputs must exist, be finite and non-negative,
and show some light. Accuracy is test_cycles_cornell.py's job.
"""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import SAMPLES, attribute_values, snapshot  # noqa: E402


def check_mesh_vertices(scene, name):
    written = 0
    for ob in scene.objects:
        if ob.type != 'MESH' or not ob.radiosity.include or "radiosity_result" in ob.keys():
            continue
        mesh = ob.data
        values = attribute_values(mesh)
        assert values is not None, f"{name}: {ob.name} got no Radiosity attribute"
        attr = mesh.color_attributes["Radiosity"]
        assert (attr.data_type, attr.domain) == ('FLOAT_COLOR', 'CORNER')
        assert len(values) == len(mesh.loops)
        assert np.isfinite(values).all() and (values[:, :3] >= 0).all()
        assert mesh.color_attributes.active_color_name == "Radiosity"
        assert mesh.color_attributes.default_color_name == "Radiosity"
        written += 1
        if ob.radiosity.receives_light:
            assert values[:, :3].max() > 0, f"{name}: {ob.name} is black"
    assert written > 0
    assert "Radiosity Results" not in bpy.data.collections


def check_element_mesh(name, before):
    coll = bpy.data.collections["Radiosity Results"]
    results = list(coll.objects)
    assert results
    for ob in results:
        assert ob.name.endswith("_radiosity") and "radiosity_result" in ob.keys()
        assert not ob.radiosity.include
        values = attribute_values(ob.data)
        attr = ob.data.color_attributes["Radiosity"]
        assert (attr.data_type, attr.domain) == ('FLOAT_COLOR', 'POINT')
        assert len(values) == len(ob.data.vertices) > 0
        assert np.isfinite(values).all() and (values[:, :3] >= 0).all()
    assert max(attribute_values(ob.data)[:, :3].max() for ob in results) > 0
    # The originals are untouched: every datablock that existed is as it was.
    after = snapshot()
    for key in ("mesh_data", "object_data"):
        for datablock, state in before[key].items():
            assert after[key][datablock] == state, f"{datablock} changed"
    assert set(after["materials"]) == set(before["materials"])
    assert set(after["images"]) == set(before["images"])
    # Instances (computer room monitors) and curves/text (engine room) get element meshes too.
    names = {ob.name for ob in results}
    if name == "computer_room":
        assert sum(n.endswith("MonitorCase_radiosity") for n in names) == 12
    if name == "engine_room":
        assert {"PipeBend_radiosity", "Sign_radiosity"} <= names


@pytest.mark.parametrize("name", SAMPLES)
def test_bake_sample_both_modes(sample, name, monkeypatch):
    """The operator bakes Mesh Vertices; the same solution then goes out as Element Mesh (one
    solve per sample keeps the sweep short) and replaces the first mode's outputs."""
    from radiosity_addon import operators
    scene = sample(name, vertex_mode='MESH_VERTICES', bake_type='COMBINED', tolerance=0.01)
    before = snapshot()
    solved = []
    real = operators.run_solve
    monkeypatch.setattr(operators, "run_solve", lambda *a, **k: solved.append(real(*a, **k)) or solved[-1])
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    check_mesh_vertices(scene, name)

    scene.radiosity.vertex_mode = 'ELEMENT_MESH'
    scene.radiosity.bake_type = 'LIGHT'
    job = operators.prepare(bpy.context)
    operators.finish(bpy.context, job, solved[0])
    assert not any(ob.data.color_attributes.get("Radiosity") for ob in scene.objects
                   if ob.type == 'MESH' and "radiosity_result" not in ob.keys())
    check_element_mesh(name, before)


def test_light_and_combined_from_one_solution(sample, monkeypatch):
    """LIGHT writes H, COMBINED writes emission + reflectance x H: on the Cornell floor (white,
    no emission) COMBINED / LIGHT is the floor's reflectance in every channel."""
    from radiosity_addon import operators
    from core.samples import WHITE
    scene = sample("cornell_box", bake_type='LIGHT', element_size=0.5, tolerance=0.05)
    job = operators.prepare(bpy.context)
    output = operators.compute(job)
    operators.finish(bpy.context, job, output)
    light = attribute_values(bpy.data.objects["Floor"].data)[:, :3].copy()
    job.options.bake_type = 'COMBINED'
    operators.finish(bpy.context, job, output)
    combined = attribute_values(bpy.data.objects["Floor"].data)[:, :3]
    lit = light.max(axis=1) > 1e-4
    assert lit.mean() > 0.9
    assert np.allclose(combined[lit] / light[lit], WHITE, rtol=1e-3)
    # The emitter: COMBINED includes its own radiance (17, 12, 4) on top of the reflected light.
    emitter = attribute_values(bpy.data.objects["Light"].data)[:, :3]
    assert (emitter >= np.array([17.0, 12.0, 4.0]) - 1e-3).all()
