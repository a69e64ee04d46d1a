"""Fixtures for the bpy-module tests of the add-on (run in both venvs: bpy 5.0.1 and 4.5.15).

    .venv/bin/python -m pytest tests/blender
    .venv45/bin/python -m pytest tests/blender

One Blender session serves the whole run, so every test opens the file it needs; the add-on is
registered by import + ``register()`` (the installed-zip path is tests/blender/test_install.py,
in subprocesses). Tests never save over the committed sample files.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SAMPLES_DIR = ROOT / "sample_blends"
SAMPLES = ("cornell_box", "sun_room", "computer_room", "museum", "engine_room", "white_room",
           "point_spot_room")


def _bpy():
    return pytest.importorskip("bpy")


@pytest.fixture
def addon():
    """The add-on registered by import + register() (re-registered if another test reset Blender)."""
    bpy = _bpy()
    import radiosity_addon
    if not hasattr(bpy.types, "RADIOSITY_OT_bake") or not hasattr(bpy.types.Scene, "radiosity"):
        radiosity_addon.register()
    return radiosity_addon


def open_blend(path):
    bpy = _bpy()
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    return bpy.context.scene


@pytest.fixture
def sample(addon, tmp_path):
    """``sample(name, **props)``: open a copy of a sample scene and set ``scene.radiosity`` props.

    Defaults for tests: PREVIEW quality, Color Attributes target.
    """
    def _open(name, **props):
        copy = tmp_path / f"{name}.blend"
        shutil.copy(SAMPLES_DIR / f"{name}.blend", copy)
        scene = open_blend(copy)
        settings = dict(quality='PREVIEW', target='VERTEX_COLORS')
        settings.update(props)
        for key, value in settings.items():
            setattr(scene.radiosity, key, value)
        return scene
    return _open


def attribute_values(mesh, name="Radiosity"):
    """(N, 4) float colours of a colour attribute, or None."""
    attr = mesh.color_attributes.get(name)
    if attr is None:
        return None
    buf = np.empty(len(attr.data) * 4, np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)


def snapshot():
    """Everything a bake could add or change, as plain data (compare before/after with ==)."""
    bpy = _bpy()
    state = {}
    for kind in ("objects", "meshes", "materials", "images", "collections", "node_groups", "textures"):
        state[kind] = sorted(d.name_full for d in getattr(bpy.data, kind))
    meshes = {}
    for mesh in bpy.data.meshes:
        colours = mesh.color_attributes
        meshes[mesh.name_full] = dict(
            attributes=sorted((a.name, a.data_type, a.domain) for a in mesh.attributes),
            uv_layers=[uv.name for uv in mesh.uv_layers],
            active_color=colours.active_color_name,
            render_color=getattr(colours, "default_color_name", None),
            keys=sorted(mesh.keys()),
            materials=[m.name_full if m else None for m in mesh.materials],
            n_loops=len(mesh.loops))
    state["mesh_data"] = meshes
    # Blender 4.5 stores registered properties (ob.radiosity) among the custom properties, created
    # on first read; 5.0 keeps them apart. Reading our own settings is not a change of user data.
    state["object_data"] = {ob.name_full: dict(keys=sorted(k for k in ob.keys() if k != "radiosity"),
                                               data=ob.data.name_full if ob.data else None,
                                               slots=[(sl.link, sl.material.name_full if sl.material else None)
                                                      for sl in ob.material_slots],
                                               collections=sorted(c.name_full for c in ob.users_collection))
                            for ob in bpy.data.objects}
    state["material_nodes"] = {m.name_full: sorted((n.bl_idname, n.name) for n in m.node_tree.nodes)
                               for m in bpy.data.materials if m.node_tree is not None}
    state["scene_children"] = {s.name_full: sorted(c.name_full for c in s.collection.children)
                               for s in bpy.data.scenes}
    return state
