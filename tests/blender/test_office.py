"""sample_blends/make_office.py, the scale bench's office: what it promises about its geometry.

The generator empties the file it works in (read_factory_settings), so it runs in a subprocess
(seconds at N = 1); the files it wrote are opened here.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
bmesh = pytest.importorskip("bmesh")

from conftest import ROOT, open_blend  # noqa: E402

BUILD_TWICE = """
import json, sys
sys.path.insert(0, {samples!r})
import make_office
print(json.dumps([make_office.build_office(1, {a!r}), make_office.build_office(1, {b!r})]))
"""


@pytest.fixture(scope="module")
def office_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("office")
    a, b = str(folder / "a.blend"), str(folder / "b.blend")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", BUILD_TWICE.format(samples=str(ROOT / "sample_blends"), a=a, b=b)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return a, b


def _geometry():
    out = {}
    for ob in bpy.context.scene.objects:
        if ob.type == 'MESH':
            co = np.empty(len(ob.data.vertices) * 3)
            ob.data.vertices.foreach_get("co", co)
            out[ob.name] = (np.asarray(ob.matrix_world), co)
    return out


def _closed(mesh):
    bm = bmesh.new()
    bm.from_mesh(mesh)
    try:
        closed = all(len(e.link_faces) == 2 for e in bm.edges)
        euler = len(bm.verts) - len(bm.edges) + len(bm.faces)
    finally:
        bm.free()
    return closed, euler


def test_office_objects_and_materials(office_files):
    open_blend(office_files[0])
    meshes = [ob for ob in bpy.context.scene.objects if ob.type == 'MESH']
    names = {ob.name for ob in meshes}
    assert {"Desk.0.0", "Chair.0.0", "Monitor.0.0", "Plant.0.0", "Panel.0.0", "Floor", "Ceiling",
            "WallSouth", "WallNorth", "WallEast", "WallWest"} <= names
    # Real objects: each its own mesh, no modifiers left (the chair's bevel is in its mesh).
    assert len({ob.data.name for ob in meshes}) == len(meshes)
    assert all(ob.data.users == 1 and not ob.modifiers for ob in meshes)
    plant = bpy.data.objects["Plant.0.0"].data
    plant.calc_loop_triangles()
    assert len(plant.loop_triangles) >= 1000
    # Pure diffuse materials; the panel emits.
    for mat in bpy.data.materials:
        bsdf = next(n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
        assert bsdf.inputs['Specular IOR Level'].default_value == 0.0, mat.name
    panel_mat = bpy.data.objects["Panel.0.0"].active_material
    assert panel_mat.node_tree.nodes["Principled BSDF"].inputs['Emission Strength'].default_value > 0
    # Sun and sky.
    assert any(ob.type == 'LIGHT' and ob.data.type == 'SUN' for ob in bpy.context.scene.objects)
    assert max(bpy.context.scene.world.color) > 0


def test_office_shell_is_closed_boxes_with_windows(office_files):
    open_blend(office_files[0])
    for name in ("Floor", "Ceiling", "WallNorth", "WallEast", "WallWest"):
        assert _closed(bpy.data.objects[name].data) == (True, 2), name      # a closed box
    # The window wall: closed, with one hole through it per cluster column (genus 1: V - E + F = 0).
    assert _closed(bpy.data.objects["WallSouth"].data) == (True, 0)
    # 0.1 m thick: the ceiling box spans 0.1 m in z; the panel hangs 2 cm under its underside.
    z = [v.co.z for v in bpy.data.objects["Ceiling"].data.vertices]
    assert max(z) - min(z) == pytest.approx(0.1)
    panel = bpy.data.objects["Panel.0.0"]
    pz = [(panel.matrix_world @ v.co).z for v in panel.data.vertices]
    assert pz == pytest.approx([min(z) - 0.02] * len(pz))


def test_office_is_deterministic(office_files):
    open_blend(office_files[0])
    first = _geometry()
    open_blend(office_files[1])
    second = _geometry()
    assert first.keys() == second.keys()
    for name, (matrix, co) in first.items():
        assert np.array_equal(matrix, second[name][0]) and np.array_equal(co, second[name][1]), name
