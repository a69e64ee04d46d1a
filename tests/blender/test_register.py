"""Enabling the add-on by import + register(): what it adds to Blender, and that unregister()
takes all of it away again. (Installing the built zip: test_install.py.)"""

from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy")

TYPES = ("RADIOSITY_OT_bake", "RADIOSITY_OT_clear", "RADIOSITY_PT_bake", "RADIOSITY_PT_bake_images",
         "RADIOSITY_PT_bake_vertex", "RADIOSITY_PT_object")


def test_register_unregister_roundtrip(addon):
    from radiosity_addon import cli
    assert all(hasattr(bpy.types, t) for t in TYPES)
    addon.unregister()
    try:
        assert not any(hasattr(bpy.types, t) for t in TYPES)
        assert not hasattr(bpy.types.Scene, "radiosity") and not hasattr(bpy.types.Object, "radiosity")
        assert cli._handle is None
    finally:
        addon.register()
    assert all(hasattr(bpy.types, t) for t in TYPES) and cli._handle is not None


def test_panels_sit_in_render_and_object_properties(addon):
    assert bpy.types.RADIOSITY_PT_bake.bl_context == "render"
    assert bpy.types.RADIOSITY_PT_object.bl_context == "object"
    assert bpy.types.RADIOSITY_PT_bake.bl_space_type == 'PROPERTIES'


@pytest.mark.parametrize("owner", ["RadiositySceneSettings", "RadiosityObjectSettings"])
def test_every_property_says_range_and_typical_value(addon, owner):
    from radiosity_addon import properties
    props = [p for p in getattr(properties, owner).bl_rna.properties if p.identifier not in ("rna_type", "name")]
    assert props
    for p in props:
        assert "ypical" in p.description, f"{owner}.{p.identifier}: no typical value in {p.description!r}"
        if p.type in ('FLOAT', 'INT'):
            assert "Range" in p.description or "range" in p.description, f"{owner}.{p.identifier}"


def test_settings_map_to_core(addon):
    import core
    from radiosity_addon.properties import solver_settings
    bpy.ops.wm.read_homefile(use_empty=True)
    props = bpy.context.scene.radiosity
    props.quality = 'PREVIEW'
    preview = core.Settings.from_quality('PREVIEW')
    s = solver_settings(props, core)
    assert s.element_size is None and s.tolerance == preview.tolerance
    assert s.rays_per_ff == preview.rays_per_ff
    props.element_size, props.tolerance = 0.25, 0.01
    s = solver_settings(props, core)
    assert s.element_size == pytest.approx(0.25) and s.tolerance == pytest.approx(0.01)
    assert getattr(s, "element_fraction", None) == getattr(preview, "element_fraction", None)
